//! `reverie protocol`: a study matrix planned, run on this machine or on Slurm, read back and
//! reported (crate::protocol does the work).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Subcommand;

use super::Cli;
use crate::protocol::matrix::{Matrix, Plan, Stage};
use crate::protocol::runner::{exec, run_local, ExecOptions, Root, Status};
use crate::protocol::slurm::{self, SlurmOptions};
use crate::protocol::{estimate, report};

#[derive(Subcommand, Debug)]
pub(super) enum ProtocolCommand {
    /// Expand a matrix into its runs and dependencies and print them with a compute estimate.
    Plan {
        matrix: PathBuf,
        /// Also write the plan into this study root (what `run` and `slurm` do first).
        #[arg(long, value_name = "DIR")]
        root: Option<PathBuf>,
        /// Print one `reverie` command per run instead (the job list), in dependency order.
        #[arg(long)]
        commands: bool,
    },
    /// Run the plan on this machine, N runs at a time; done runs are skipped, stopped ones resume.
    Run {
        /// The matrix (absent: the plan already in --root).
        matrix: Option<PathBuf>,
        #[arg(long, value_name = "DIR")]
        root: PathBuf,
        /// Runs at a time.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// Threads per run (default: the matrix's `threads`, else this machine's cores / jobs).
        #[arg(long)]
        threads: Option<usize>,
        /// Where the runs train: cpu, cuda or cuda:N (a build with `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Execute one run of a study root to its end (what each Slurm array task runs).
    Exec {
        root: PathBuf,
        /// The run's id (`reverie protocol status` lists them).
        #[arg(long, conflicts_with_all = ["stage", "index"])]
        id: Option<String>,
        /// With --index: the index-th run of this stage (pretrain or finetune).
        #[arg(long, requires = "index")]
        stage: Option<String>,
        #[arg(long, requires = "stage")]
        index: Option<usize>,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Where the runs train: cpu, cuda or cuda:N (a build with `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Write the plan as Slurm job arrays (pre-training, then fine-tuning after it) and submit.
    Slurm {
        matrix: PathBuf,
        /// The study root: a folder every node sees (a shared file system).
        #[arg(long, value_name = "DIR")]
        root: PathBuf,
        /// CPUs per array task (the run's threads).
        #[arg(long, default_value_t = 2)]
        cpus: usize,
        /// Memory per task in MiB (0: the partition's default).
        #[arg(long, default_value_t = 0)]
        mem: u64,
        #[arg(long, default_value = "")]
        partition: String,
        /// Time limit per task (e.g. 2-00:00:00).
        #[arg(long, default_value = "")]
        time: String,
        /// An extra #SBATCH option, e.g. --sbatch=--gres=gpu:1 (repeatable).
        #[arg(long = "sbatch", value_name = "OPTION", allow_hyphen_values = true)]
        sbatch: Vec<String>,
        /// Submit with sbatch after writing (otherwise: run <root>/slurm/submit.sh yourself).
        #[arg(long)]
        submit: bool,
        /// Where the runs train: cpu, cuda or cuda:N (a build with `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Where every run of a study root stands.
    Status { root: PathBuf },
    /// The latent dynamics discrepancy (paper Eq. 1) between a snapshot and a fine-tune from it
    /// (fine-tuned with `--set agent.model.freeze_decoder=true`), along an oracle's episodes.
    Discrepancy {
        /// The pre-training snapshot (or checkpoint) the fine-tune started from.
        #[arg(long, value_name = "DIR")]
        pretrained: PathBuf,
        /// The fine-tuned run (its newest checkpoint) or checkpoint; its env is the task's.
        #[arg(long, value_name = "DIR")]
        finetuned: PathBuf,
        /// A checkpoint that does the task (e.g. a `reverie train` run on it), served noise-free.
        #[arg(long, value_name = "DIR")]
        oracle: PathBuf,
        /// Oracle episodes (the paper: 30).
        #[arg(long, default_value_t = 30)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// The intrinsic reward a pre-training snapshot's explorer gives an oracle's episodes (paper
    /// Table 1: correlated with fine-tuned performance across tasks by `correlate`).
    Intrinsic {
        /// The pre-training snapshot (its world model and its explorer's state).
        #[arg(long, value_name = "DIR")]
        snapshot: PathBuf,
        /// A checkpoint that does the task, served noise-free on its own env and task.
        #[arg(long, value_name = "DIR")]
        oracle: PathBuf,
        #[arg(long, default_value_t = 30)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Pearson's r and its two-sided p-value between two columns of a CSV file (a header line,
    /// then one row per point), e.g. discrepancy against the zero-shot / fine-tuned ratio.
    Correlate {
        csv: PathBuf,
        #[arg(long)]
        x: String,
        #[arg(long)]
        y: String,
    },
    /// Normalised scores and the paper's figures from a study root's results table.
    Report {
        root: PathBuf,
        /// Output folder (default <root>/report).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
}

pub(super) fn run(cli: &Cli, c: &ProtocolCommand) -> Result<()> {
    match c {
        ProtocolCommand::Plan {
            matrix,
            root,
            commands,
        } => {
            let plan = Matrix::load(matrix)?.expand()?;
            if let Some(r) = root {
                Root::new(r).init(&plan)?;
            }
            if *commands {
                print_commands(&plan)?;
            } else {
                print_plan(&plan, root.as_deref())?;
            }
            Ok(())
        }
        ProtocolCommand::Run {
            matrix,
            root,
            jobs,
            threads,
            device,
        } => {
            let root = Root::new(root);
            let plan = match matrix {
                Some(m) => {
                    let plan = Matrix::load(m)?.expand()?;
                    root.init(&plan)?;
                    plan
                }
                None => root.plan()?,
            };
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            let threads = threads
                .or(plan.matrix.threads)
                .unwrap_or((cores / jobs.max(&1)).max(1));
            let opts = exec_options(cli, threads, device)?;
            eprintln!(
                "protocol: {} runs in {}, {jobs} at a time, {threads} thread(s) each",
                plan.runs.len(),
                root.dir.display()
            );
            let report = |line: &str| eprintln!("[{}] {line}", clock());
            let s = run_local(&root, &plan, *jobs, &opts, &report)?;
            eprintln!(
                "protocol: {} done before, {} finished now, {} failed, {} not started (a run they need failed)",
                s.done_before,
                s.finished.len(),
                s.failed.len(),
                s.blocked.len()
            );
            if !s.failed.is_empty() {
                let ids: Vec<&str> = s.failed.iter().map(|(id, _)| id.as_str()).collect();
                bail!(
                    "{} run(s) failed: {} (their logs are in {}; fix the cause and run again: \
                     finished runs are kept, stopped ones resume)",
                    ids.len(),
                    ids.join(", "),
                    root.dir.join("logs").display()
                );
            }
            Ok(())
        }
        ProtocolCommand::Exec {
            root,
            id,
            stage,
            index,
            threads,
            device,
        } => {
            let root = Root::new(root);
            let plan = root.plan()?;
            let id = match (id, stage, index) {
                (Some(id), _, _) => id.clone(),
                (None, Some(s), Some(i)) => {
                    slurm::task_run(&plan, parse_stage(s)?, *i, &root.dir)?.to_string()
                }
                _ => bail!("name the run: --id ID, or --stage pretrain|finetune --index I"),
            };
            let row = exec(&root, &plan, &id, &exec_options(cli, *threads, device)?)?;
            println!(
                "{id}: {} frames, {} updates, {:.0} s{}",
                row.frames,
                row.updates,
                row.wall_s,
                row.final_eval()
                    .map_or(String::new(), |v| format!(", final eval {v:.1}"))
            );
            Ok(())
        }
        ProtocolCommand::Slurm {
            matrix,
            root,
            cpus,
            mem,
            partition,
            time,
            sbatch,
            submit,
            device,
        } => {
            std::fs::create_dir_all(root)
                .with_context(|| format!("creating {}", root.display()))?;
            let root = Root::new(&root.canonicalize()?);
            let plan = Matrix::load(matrix)?.expand()?;
            root.init(&plan)?;
            let o = SlurmOptions {
                exe: std::env::current_exe()?,
                cpus: *cpus,
                mem_mb: *mem,
                partition: partition.clone(),
                time: time.clone(),
                extra: sbatch.clone(),
                global_args: global_args(cli)?,
                device: device.clone(),
            };
            let w = slurm::write(&root, &plan, &o)?;
            for p in [&w.pretrain, &w.finetune].into_iter().flatten() {
                println!("wrote {}", p.display());
            }
            println!("wrote {}", w.submit.display());
            if *submit {
                let ids = slurm::submit(&w)?;
                println!("submitted job(s) {}", ids.join(", "));
            }
            Ok(())
        }
        ProtocolCommand::Status { root } => print_status(&Root::new(root)),
        ProtocolCommand::Discrepancy {
            pretrained,
            finetuned,
            oracle,
            episodes,
            seed,
        } => discrepancy(cli, pretrained, finetuned, oracle, *episodes, *seed),
        ProtocolCommand::Intrinsic {
            snapshot,
            oracle,
            episodes,
            seed,
        } => intrinsic(cli, snapshot, oracle, *episodes, *seed),
        ProtocolCommand::Correlate { csv, x, y } => correlate(csv, x, y),
        ProtocolCommand::Report { root, out } => {
            let root = Root::new(root);
            let plan = root.plan()?;
            let rows = root.table().rows()?;
            let out = out.clone().unwrap_or_else(|| root.dir.join("report"));
            let w = report::write(&plan.matrix, &rows, &out)?;
            println!("wrote {}", w.markdown.display());
            for f in &w.figures {
                println!("wrote {}", f.display());
            }
            Ok(())
        }
    }
}

fn parse_stage(s: &str) -> Result<Stage> {
    match s {
        "pretrain" => Ok(Stage::Pretrain),
        "finetune" => Ok(Stage::Finetune),
        _ => bail!("--stage {s}: expected pretrain or finetune"),
    }
}

fn clock() -> String {
    let s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    format!("{:02}:{:02}:{:02}", s / 3600 % 24, s / 60 % 60, s % 60)
}

/// The plugin folders of this invocation, absolute, for the child processes.
fn global_args(cli: &Cli) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for p in &cli.plugin_path {
        let abs = p
            .canonicalize()
            .with_context(|| format!("--plugin-path {}", p.display()))?;
        out.extend(["--plugin-path".into(), abs.display().to_string()]);
    }
    Ok(out)
}

fn exec_options(cli: &Cli, threads: usize, device: &str) -> Result<ExecOptions> {
    // Refused here, before any run starts, rather than by every run.
    reverie_nn::device::parse(device).map_err(|e| anyhow::anyhow!("--device: {e}"))?;
    Ok(ExecOptions {
        exe: std::env::current_exe().context("finding the reverie executable")?,
        threads,
        global_args: global_args(cli)?,
        device: device.to_string(),
    })
}

fn hours(s: f64) -> String {
    if s < 36_000.0 {
        format!("{:.1} h", s / 3600.0)
    } else {
        format!("{:.0} h", s / 3600.0)
    }
}

fn print_plan(plan: &Plan, root: Option<&Path>) -> Result<()> {
    let rows = match root {
        Some(r) => Root::new(r).table().rows()?,
        None => vec![],
    };
    let est = estimate::estimate(plan, &rows)?;
    let m = &plan.matrix;
    println!(
        "{}: preset {}{}, {} pre-training and {} fine-tuning runs",
        if m.name.is_empty() { "matrix" } else { &m.name },
        m.preset,
        m.obs.as_ref().map_or(String::new(), |o| format!(", {o}")),
        plan.stage(Stage::Pretrain).count(),
        plan.stage(Stage::Finetune).count()
    );
    println!(
        "{:<58} {:>9} {:>8} {:>9}  needs",
        "run", "frames", "updates", "estimate"
    );
    for (r, (u, s)) in plan.runs.iter().zip(&est) {
        println!(
            "{:<58} {:>9} {:>8} {:>9}  {}",
            r.id,
            r.frames,
            u,
            s.map_or("?".into(), hours),
            r.needs
                .as_ref()
                .map_or(String::new(), |(p, f)| format!("{p} @ {f}"))
        );
    }
    println!("compute, from measured seconds per update (wall time of whole runs):");
    for stage in [Stage::Pretrain, Stage::Finetune] {
        let mut seen: Vec<String> = Vec::new();
        for r in plan.stage(stage) {
            if let Some((s, from)) = estimate::seconds_per_update(plan, r, &rows) {
                let line = format!(
                    "  {} {}: {s:.2} s/update — {from}",
                    stage.name(),
                    r.cell.planner
                );
                if !seen.contains(&line) {
                    println!("{line}");
                    seen.push(line);
                }
            }
        }
    }
    let known: f64 = est.iter().filter_map(|e| e.1).sum();
    let unknown = est.iter().filter(|e| e.1.is_none()).count();
    let threads =
        plan.matrix
            .threads
            .unwrap_or_else(|| if plan.matrix.preset == "cpu" { 2 } else { 1 });
    println!(
        "  total: {} of runs one after another on this machine's kind of CPU ({} CPU-hours at {threads} \
         thread(s) per run){}",
        hours(known),
        hours(known * threads as f64).trim_end_matches(" h"),
        if unknown > 0 {
            format!("; {unknown} run(s) without a measured figure for preset {}", plan.matrix.preset)
        } else {
            String::new()
        }
    );
    let secs: Vec<Option<f64>> = est.iter().map(|e| e.1).collect();
    let at_once: Vec<String> = [2, 4, 16, 64]
        .iter()
        .map(|&j| {
            format!(
                "{j} at a time {}",
                hours(estimate::makespan(plan, &secs, j))
            )
        })
        .collect();
    println!(
        "  wall time, runs scheduled as `run` does: {}",
        at_once.join(", ")
    );
    println!(
        "  GPU-hours: no measured figure (no GPU has been lent to this project; \
         scripts/gpu-checks.sh times an update on one)"
    );
    Ok(())
}

fn print_commands(plan: &Plan) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let mut lines = vec![format!(
        "# {} runs; ROOT is the study root, a fine-tune's --from its pre-training's snapshot",
        plan.runs.len()
    )];
    for r in &plan.runs {
        let from = r.needs.as_ref().map_or(String::new(), |(p, f)| {
            format!(" --from ROOT/runs/{p}/snapshots/<first at or after {f}>")
        });
        let args: Vec<String> = r
            .args
            .iter()
            .map(|a| {
                if a.contains([' ', '"', '[']) {
                    format!("'{a}'")
                } else {
                    a.clone()
                }
            })
            .collect();
        lines.push(format!(
            "reverie {} {} --run ROOT/runs/{}{from}",
            r.stage.name(),
            args.join(" "),
            r.id
        ));
    }
    for l in lines {
        // A closed pipe (`| head`) ends the listing quietly.
        match writeln!(out, "{l}") {
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
            r => r?,
        }
    }
    Ok(())
}

fn print_status(root: &Root) -> Result<()> {
    let plan = root.plan()?;
    let status = root.status(&plan)?;
    let mut counts: Vec<(&str, usize)> = Vec::new();
    for (r, st) in &status {
        let detail = match st {
            Status::Done(row) => format!(
                "{} frames, {:.0} s{}",
                row.frames,
                row.wall_s,
                row.final_eval()
                    .map_or(String::new(), |v| format!(", final eval {v:.1}"))
            ),
            Status::Running { frames } => frames.map_or("no checkpoint yet".into(), |f| {
                format!("checkpoint at {f} of {} frames", r.frames)
            }),
            Status::Partial { frames } => format!("checkpoint at {frames} of {} frames", r.frames),
            Status::Ready => String::new(),
            Status::Waiting => format!("needs {}", r.needs.as_ref().map_or("", |n| n.0.as_str())),
        };
        println!("{:<8} {:<58} {detail}", st.word(), r.id);
        match counts.iter_mut().find(|c| c.0 == st.word()) {
            Some(c) => c.1 += 1,
            None => counts.push((st.word(), 1)),
        }
    }
    let c: Vec<String> = counts.iter().map(|(w, n)| format!("{n} {w}")).collect();
    println!(
        "{}: {} runs: {}",
        root.dir.display(),
        status.len(),
        c.join(", ")
    );
    Ok(())
}

fn discrepancy(
    cli: &Cli,
    pretrained: &Path,
    finetuned: &Path,
    oracle: &Path,
    episodes: usize,
    seed: u64,
) -> Result<()> {
    use crate::protocol::analysis::{dynamics_discrepancy, oracle_episodes, Learner};
    use crate::protocol::scores::mean_std;
    if episodes == 0 {
        bail!("--episodes 0: give at least one oracle episode");
    }
    let pt = Learner::open(pretrained)?;
    let ft = Learner::open(finetuned)?;
    if !ft.cfg.agent.model.freeze_decoder {
        bail!(
            "{} was fine-tuned with its decoder training, so its latent space may have drifted \
             from the snapshot's and the two dynamics are not comparable (paper §4.3); fine-tune \
             with --set agent.model.freeze_decoder=true",
            ft.file.display()
        );
    }
    let (env, env_config) = ft.cfg.env_plugin()?;
    let registry = cli.registry()?;
    let eps = oracle_episodes(&registry, oracle, Some((&env, &env_config)), episodes, seed)?;
    let d = dynamics_discrepancy(&pt, &ft, &eps, seed)?;
    let returns: Vec<f64> = eps.iter().map(|e| e.ret).collect();
    let (dm, ds) = mean_std(&d);
    let (rm, rs) = mean_std(&returns);
    println!(
        "latent dynamics discrepancy of {} against {} on {} ({} oracle episodes of {}, return \
         {rm:.1} ± {rs:.1}): {dm:.5} ± {ds:.5} nats per step (JS, mean over latent groups)",
        ft.file.display(),
        pt.file.display(),
        ft.cfg.env.id,
        eps.len(),
        oracle.display()
    );
    Ok(())
}

fn intrinsic(cli: &Cli, snapshot: &Path, oracle: &Path, episodes: usize, seed: u64) -> Result<()> {
    use crate::protocol::analysis::{intrinsic_rewards, oracle_episodes, Learner};
    use crate::protocol::scores::mean_std;
    if episodes == 0 {
        bail!("--episodes 0: give at least one oracle episode");
    }
    let pt = Learner::open(snapshot)?;
    let registry = cli.registry()?;
    // On the oracle's own env and task.
    let eps = oracle_episodes(&registry, oracle, None, episodes, seed)?;
    let (id, r) = intrinsic_rewards(&registry, snapshot, &pt, &eps, seed)?;
    let (m, s) = mean_std(&r);
    let returns: Vec<f64> = eps.iter().map(|e| e.ret).collect();
    let (rm, rs) = mean_std(&returns);
    println!(
        "intrinsic reward of {id} ({}) on {} oracle episodes of {} (return {rm:.1} ± {rs:.1}): \
         {m:.6e} ± {s:.6e} per step",
        pt.file.display(),
        eps.len(),
        oracle.display()
    );
    Ok(())
}

fn correlate(csv: &Path, x: &str, y: &str) -> Result<()> {
    let text =
        std::fs::read_to_string(csv).with_context(|| format!("reading {}", csv.display()))?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header: Vec<&str> = lines
        .next()
        .with_context(|| format!("{} is empty", csv.display()))?
        .split(',')
        .map(str::trim)
        .collect();
    let col = |name: &str| {
        header.iter().position(|h| *h == name).with_context(|| {
            format!(
                "{} has no column `{name}` (it has {})",
                csv.display(),
                header.join(", ")
            )
        })
    };
    let (ix, iy) = (col(x)?, col(y)?);
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for (i, l) in lines.enumerate() {
        let f: Vec<&str> = l.split(',').map(str::trim).collect();
        let num = |j: usize| -> Result<f64> {
            let v = f.get(j).copied().unwrap_or("");
            v.parse().with_context(|| {
                format!(
                    "{} row {}: `{v}` in column {} is not a number",
                    csv.display(),
                    i + 2,
                    header[j]
                )
            })
        };
        xs.push(num(ix)?);
        ys.push(num(iy)?);
    }
    match crate::protocol::scores::pearson(&xs, &ys) {
        Some((r, p)) => println!(
            "{x} ~ {y}: Pearson r = {r:.3}, two-sided p = {p:.3} (n = {})",
            xs.len()
        ),
        None => bail!(
            "Pearson's r needs at least 3 rows and neither column constant; {} has {} row(s)",
            csv.display(),
            xs.len()
        ),
    }
    Ok(())
}
