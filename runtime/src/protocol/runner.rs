//! Executing a plan: one run at a time per worker, as a child `reverie pretrain|finetune`
//! process, with skip-if-done and resume; the same [`exec`] serves the local runner and each
//! Slurm array task.
//!
//! A study root holds `plan.json` (the expanded matrix), `results.csv`, `runs/<id>/` (run
//! folders) and `logs/<id>.log` (each run's stderr, appended across attempts). A run is done
//! when the table has its row with its spec; a run folder whose checkpoint reached the run's
//! frames is done but for its row (added without training again); any other folder with a
//! checkpoint resumes from it (exact resume), so a killed or requeued run loses at most the
//! frames since its last checkpoint. While a run executes, its folder's `.protocol.lock` is held,
//! so two runners never train one run at once.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Condvar, Mutex};

use anyhow::{bail, Context, Result};

use super::matrix::{Plan, Run};
use super::results::{checkpoint_frames, Row, Table};
use crate::files::atomic_write;

/// The folders and files of a study.
pub struct Root {
    pub dir: PathBuf,
}

/// Where a run stands.
#[derive(Debug, Clone, PartialEq)]
pub enum Status {
    Done(Box<Row>),
    /// A process holds the run's lock.
    Running {
        frames: Option<u64>,
    },
    /// A folder with a checkpoint at these frames, nothing running it.
    Partial {
        frames: u64,
    },
    /// Not started; its pre-training is done (or it needs none).
    Ready,
    /// Not started; waiting for its pre-training.
    Waiting,
}

impl Status {
    pub fn word(&self) -> &'static str {
        match self {
            Status::Done(_) => "done",
            Status::Running { .. } => "running",
            Status::Partial { .. } => "partial",
            Status::Ready => "ready",
            Status::Waiting => "waiting",
        }
    }
}

impl Root {
    pub fn new(dir: &Path) -> Self {
        Root {
            dir: dir.to_path_buf(),
        }
    }

    pub fn plan_path(&self) -> PathBuf {
        self.dir.join("plan.json")
    }

    pub fn table(&self) -> Table {
        Table::new(&self.dir.join("results.csv"))
    }

    pub fn run_dir(&self, id: &str) -> PathBuf {
        self.dir.join("runs").join(id)
    }

    pub fn log_path(&self, id: &str) -> PathBuf {
        self.dir.join("logs").join(format!("{id}.log"))
    }

    /// Writes `plan` into the root. A root that holds a plan already keeps its runs' specs: a
    /// run of the same id with other arguments is refused (the folder holds the other run).
    pub fn init(&self, plan: &Plan) -> Result<()> {
        std::fs::create_dir_all(self.dir.join("runs"))
            .with_context(|| format!("creating {}", self.dir.display()))?;
        std::fs::create_dir_all(self.dir.join("logs"))?;
        if self.plan_path().exists() {
            let old = self.plan()?;
            for r in &plan.runs {
                if let Some(o) = old.get(&r.id) {
                    if o.spec_hash() != r.spec_hash() {
                        bail!(
                            "{} already plans {} with other arguments ({} there, {} here); \
                             use another root for the changed matrix, or remove runs/{} first",
                            self.dir.display(),
                            r.id,
                            o.args.join(" "),
                            r.args.join(" "),
                            r.id
                        );
                    }
                }
            }
        }
        atomic_write(
            &self.plan_path(),
            serde_json::to_string_pretty(plan)?.as_bytes(),
        )
    }

    /// The root's plan.
    pub fn plan(&self) -> Result<Plan> {
        let p = self.plan_path();
        let text = std::fs::read_to_string(&p).with_context(|| {
            format!(
                "reading {} (is {} a study root? `reverie protocol run` or `slurm` writes it)",
                p.display(),
                self.dir.display()
            )
        })?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
    }

    /// The finished rows of this plan's runs (a row of another spec does not count), by id.
    fn done(&self, plan: &Plan) -> Result<HashMap<String, Row>> {
        let mut done = HashMap::new();
        for row in self.table().rows()? {
            if plan.get(&row.id).is_some_and(|r| r.spec_hash() == row.spec) {
                done.insert(row.id.clone(), row);
            }
        }
        Ok(done)
    }

    /// Every run of the plan with where it stands.
    pub fn status(&self, plan: &Plan) -> Result<Vec<(Run, Status)>> {
        let done = self.done(plan)?;
        let mut out = Vec::new();
        for r in &plan.runs {
            let dir = self.run_dir(&r.id);
            let st = if let Some(row) = done.get(&r.id) {
                Status::Done(Box::new(row.clone()))
            } else if is_locked(&dir)? {
                Status::Running {
                    frames: checkpoint_frames(&dir).ok().flatten(),
                }
            } else if let Some(frames) = checkpoint_frames(&dir)? {
                Status::Partial { frames }
            } else if r.needs.as_ref().is_none_or(|(p, _)| done.contains_key(p)) {
                Status::Ready
            } else {
                Status::Waiting
            };
            out.push((r.clone(), st));
        }
        Ok(out)
    }

    /// The snapshot folder a fine-tune starts from: the pre-training's first snapshot at or
    /// after the frames asked (snapshots are taken at the first episode end past them).
    pub fn snapshot(&self, pretrain: &str, frames: u64) -> Result<PathBuf> {
        let dir = self.run_dir(pretrain).join("snapshots");
        let mut found: Vec<(u64, PathBuf)> = match std::fs::read_dir(&dir) {
            Ok(entries) => entries
                .filter_map(|e| e.ok())
                .filter_map(|e| {
                    let n: u64 = e.file_name().to_str()?.parse().ok()?;
                    Some((n, e.path()))
                })
                .filter(|(n, _)| *n >= frames)
                .collect(),
            Err(_) => vec![],
        };
        found.sort();
        match found.into_iter().next() {
            Some((_, p)) => Ok(p),
            None => bail!(
                "the pre-training {pretrain} has no snapshot at {frames} frames or after in {}; \
                 it must finish first (`reverie protocol status {}`)",
                dir.display(),
                self.dir.display()
            ),
        }
    }
}

/// Whether another process holds the run folder's lock.
fn is_locked(dir: &Path) -> Result<bool> {
    let p = dir.join(".protocol.lock");
    if !p.exists() {
        return Ok(false);
    }
    let f = File::open(&p).with_context(|| format!("opening {}", p.display()))?;
    Ok(match f.try_lock() {
        Ok(()) => false,
        Err(std::fs::TryLockError::WouldBlock) => true,
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("locking {}", p.display()))
        }
    })
}

/// How a run's process is started.
#[derive(Debug, Clone)]
pub struct ExecOptions {
    /// The `reverie` binary.
    pub exe: PathBuf,
    /// `RAYON_NUM_THREADS` of the run.
    pub threads: usize,
    /// Extra global arguments (`--plugin-path ...`).
    pub global_args: Vec<String>,
    /// Where the runs train (`--device`: cpu, cuda, cuda:N; a run may resume on another).
    pub device: String,
}

/// Executes one run to its end (or adds the row of a folder that already reached it) and
/// appends its row; a run whose row is in the table is left alone. Returns the row.
pub fn exec(root: &Root, plan: &Plan, id: &str, opts: &ExecOptions) -> Result<Row> {
    let run = plan
        .get(id)
        .with_context(|| format!("{} has no run {id}", root.plan_path().display()))?;
    if let Some(row) = root.done(plan)?.remove(id) {
        return Ok(row);
    }
    let dir = root.run_dir(id);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let lock_path = dir.join(".protocol.lock");
    let lock =
        File::create(&lock_path).with_context(|| format!("creating {}", lock_path.display()))?;
    match lock.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => bail!(
            "{id} is being trained by another process (it holds {}); wait for it or stop it",
            lock_path.display()
        ),
        Err(std::fs::TryLockError::Error(e)) => return Err(e).context("locking the run"),
    }
    // The folder's spec: a folder made by another spec is never resumed as this run.
    let spec_path = dir.join("protocol.spec");
    let spec = format!("{}\n{}\n", run.spec_hash(), run.args.join(" "));
    match std::fs::read_to_string(&spec_path) {
        Ok(old) if old != spec => bail!(
            "{} was made by another spec:\n  {}\nnot this run's:\n  {}\nremove the folder to \
             train it again",
            dir.display(),
            old.trim(),
            spec.trim()
        ),
        Ok(_) => {}
        Err(_) => atomic_write(&spec_path, spec.as_bytes())?,
    }
    let reached = checkpoint_frames(&dir)?.is_some_and(|f| f >= run.frames);
    if !reached {
        let mut cmd = Command::new(&opts.exe);
        cmd.args(&opts.global_args)
            .arg(run.stage.name())
            .args(&run.args);
        cmd.arg("--run").arg(&dir).arg("--quiet");
        cmd.arg("--device").arg(&opts.device);
        if let Some((pre, frames)) = &run.needs {
            cmd.arg("--from").arg(root.snapshot(pre, *frames)?);
        }
        if checkpoint_frames(&dir)?.is_some() {
            cmd.arg("--resume");
        }
        let log_path = root.log_path(id);
        std::fs::create_dir_all(log_path.parent().expect("logs/<id>.log has a folder"))?;
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        cmd.env("RAYON_NUM_THREADS", opts.threads.to_string())
            .env("CANDLE_NUM_THREADS", "1")
            // The child holds the lock too (its stdin is the lock file, which it never reads):
            // a runner killed alone leaves its run locked until the run's process ends.
            .stdin(Stdio::from(lock.try_clone()?))
            .stdout(log.try_clone()?)
            .stderr(log);
        let status = cmd
            .status()
            .with_context(|| format!("starting {}", opts.exe.display()))?;
        if !status.success() {
            let text = std::fs::read_to_string(&log_path).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(5).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            bail!(
                "{id} failed ({status}); the last lines of {}:\n  {}",
                log_path.display(),
                tail.join("\n  ")
            );
        }
        let frames = checkpoint_frames(&dir)?.unwrap_or(0);
        if frames < run.frames {
            bail!(
                "{id} ended at {frames} frames of {}: see {}",
                run.frames,
                log_path.display()
            );
        }
    }
    let row = Row::from_run_dir(run, &dir)?;
    root.table().append(&row)?;
    Ok(row)
}

/// What a local run did.
#[derive(Debug, Default)]
pub struct Summary {
    pub done_before: usize,
    pub finished: Vec<String>,
    pub failed: Vec<(String, String)>,
    /// Runs not started because a run they need failed.
    pub blocked: Vec<String>,
}

/// Runs every run of the plan that is not done on this machine, `jobs` at a time, a fine-tune
/// once its pre-training is done; a failed run's dependents are not started, the others go on.
pub fn run_local(
    root: &Root,
    plan: &Plan,
    jobs: usize,
    opts: &ExecOptions,
    report: &(dyn Fn(&str) + Sync),
) -> Result<Summary> {
    let done = root.done(plan)?;
    struct Queue {
        todo: Vec<Run>,
        finished: HashSet<String>,
        failed: HashSet<String>,
        running: usize,
        summary: Summary,
    }
    let state = Mutex::new(Queue {
        todo: plan
            .runs
            .iter()
            .filter(|r| !done.contains_key(&r.id))
            .cloned()
            .collect(),
        finished: done.keys().cloned().collect(),
        failed: HashSet::new(),
        running: 0,
        summary: Summary {
            done_before: done.len(),
            ..Default::default()
        },
    });
    let changed = Condvar::new();
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1) {
            s.spawn(|| loop {
                let run = {
                    let mut g = state.lock().unwrap();
                    loop {
                        // Runs whose pre-training failed will never start.
                        let q = &mut *g;
                        let (blocked, keep): (Vec<Run>, Vec<Run>) =
                            q.todo.drain(..).partition(|r| {
                                r.needs.as_ref().is_some_and(|(p, _)| q.failed.contains(p))
                            });
                        q.todo = keep;
                        for b in blocked {
                            g.failed.insert(b.id.clone());
                            g.summary.blocked.push(b.id);
                        }
                        let ready = g.todo.iter().position(|r| {
                            r.needs.as_ref().is_none_or(|(p, _)| g.finished.contains(p))
                        });
                        if let Some(i) = ready {
                            g.running += 1;
                            break Some(g.todo.remove(i));
                        }
                        if g.todo.is_empty() || g.running == 0 {
                            break None;
                        }
                        g = changed.wait(g).unwrap();
                    }
                };
                let Some(run) = run else {
                    changed.notify_all();
                    return;
                };
                report(&format!("start {}", run.id));
                let started = std::time::Instant::now();
                let result = exec(root, plan, &run.id, opts);
                let mut g = state.lock().unwrap();
                g.running -= 1;
                match result {
                    Ok(row) => {
                        report(&format!(
                            "done {} in {:.0} s{}",
                            run.id,
                            started.elapsed().as_secs_f64(),
                            row.final_eval()
                                .map_or(String::new(), |v| format!(", final eval {v:.1}"))
                        ));
                        g.finished.insert(run.id.clone());
                        g.summary.finished.push(run.id);
                    }
                    Err(e) => {
                        report(&format!("FAILED {}: {e:#}", run.id));
                        g.failed.insert(run.id.clone());
                        g.summary.failed.push((run.id, format!("{e:#}")));
                    }
                }
                drop(g);
                changed.notify_all();
            });
        }
    });
    let g = state.into_inner().unwrap();
    let mut summary = g.summary;
    // Anything left could not start: its pre-training is not in this plan's results.
    summary.blocked.extend(g.todo.into_iter().map(|r| r.id));
    Ok(summary)
}
