//! The protocol on a real Slurm: a one-node cluster on this machine (scripts/slurm-node.sh:
//! munged, slurmctld and slurmd, the machine's real CPU count), the tiny point-mass matrix
//! (configs/matrices/tiny-pointmass.toml: 2 explorers × 2 tasks × 2 seeds, 4 pre-trainings then
//! 8 fine-tunes) submitted as two job arrays, the fine-tuning array after the pre-training one.
//! One fine-tuning task is requeued while it runs (`scontrol requeue`: Slurm kills it and queues
//! it again, as preemption does); it must resume from its checkpoint and end with the result the
//! same run gives uninterrupted. The daemons are stopped by their pid files however the test ends.
//!
//! Needs root and scripts/setup-slurm.sh's packages (scripts/setup.sh installs them); set
//! REVERIE_SKIP_SLURM=1 to skip it on a machine without them.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use reverie::protocol::results::{checkpoint_frames, Row, Table};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The cluster; stopped on drop.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let port = 17000 + (std::process::id() % 2000) * 2;
        let out = Command::new("bash")
            .arg(repo().join("scripts/slurm-node.sh"))
            .arg("start")
            .arg(dir)
            .env("REVERIE_SLURM_PORT", port.to_string())
            .output()
            .unwrap();
        let c = Cluster {
            dir: dir.to_path_buf(),
            conf: dir.join("slurm.conf"),
        };
        assert!(
            out.status.success(),
            "the one-node cluster did not start (root and scripts/setup-slurm.sh's packages are \
             needed; REVERIE_SKIP_SLURM=1 skips this test):\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        c
    }

    fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn run(&self, program: &str, args: &[&str]) -> String {
        let out = self.cmd(program).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{program} {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(repo().join("scripts/slurm-node.sh"))
            .arg("stop")
            .arg(&self.dir)
            .status();
    }
}

fn result(r: &Row) -> (String, String, u64, u64, Vec<(u64, f64)>) {
    (
        r.spec.clone(),
        r.config_hash.clone(),
        r.frames,
        r.updates,
        r.evals.clone(),
    )
}

#[test]
fn a_matrix_runs_on_a_one_node_slurm_and_a_requeued_task_resumes() {
    if std::env::var_os("REVERIE_SKIP_SLURM").is_some_and(|v| v == "1") {
        eprintln!("REVERIE_SKIP_SLURM=1: skipped");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&tmp.path().join("slurm"));
    let root = tmp.path().join("study");
    let out = cluster
        .cmd(env!("CARGO_BIN_EXE_reverie"))
        .args(["protocol", "slurm"])
        .arg(repo().join("configs/matrices/tiny-pointmass.toml"))
        .arg("--root")
        .arg(&root)
        .args(["--cpus", "1", "--submit"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let jobs: Vec<String> = text
        .lines()
        .find_map(|l| l.strip_prefix("submitted job(s) "))
        .expect("the job ids")
        .split(", ")
        .map(String::from)
        .collect();
    assert_eq!(jobs.len(), 2, "{text}");
    let script = std::fs::read_to_string(root.join("slurm/finetune.sbatch")).unwrap();
    assert!(
        script.contains("#SBATCH --array=0-7") && script.contains("#SBATCH --requeue"),
        "{script}"
    );

    // Requeue fine-tuning task 0 while it runs, between two checkpoints.
    let plan = reverie::protocol::runner::Root::new(&root).plan().unwrap();
    let target = plan
        .stage(reverie::protocol::matrix::Stage::Finetune)
        .next()
        .unwrap()
        .clone();
    let run_dir = root.join("runs").join(&target.id);
    let start = Instant::now();
    let at = loop {
        if let Ok(Some(f)) = checkpoint_frames(&run_dir) {
            if (200..target.frames).contains(&f) {
                break f;
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "{} never reached a checkpoint before its end; squeue:\n{}",
            target.id,
            cluster.run("squeue", &[])
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let task = format!("{}_0", jobs[1]);
    cluster.run("scontrol", &["requeue", &task]);
    // A requeued job waits ~2 minutes before it may start again; let it start now.
    let (start, mut pending) = (Instant::now(), false);
    while start.elapsed() < Duration::from_secs(180) {
        let state = cluster.run("squeue", &["-h", "-j", &task, "-o", "%T"]);
        if state.trim() != "PENDING" {
            if pending {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        pending = true;
        let _ = cluster
            .cmd("scontrol")
            .args(["update", &format!("jobid={task}"), "StartTime=now"])
            .output();
        std::thread::sleep(Duration::from_millis(500));
    }

    // Everything ends.
    let start = Instant::now();
    loop {
        let q = cluster.run("squeue", &["-h"]);
        if q.trim().is_empty() {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(900) && !q.contains("DependencyNeverSatisfied"),
            "the study did not finish:\n{q}"
        );
        std::thread::sleep(Duration::from_secs(1));
    }
    let rows = Table::new(&root.join("results.csv")).rows().unwrap();
    let mut ids: Vec<&str> = rows.iter().map(|r| r.id.as_str()).collect();
    ids.sort();
    let mut want: Vec<&str> = plan.runs.iter().map(|r| r.id.as_str()).collect();
    want.sort();
    assert_eq!(ids, want, "every run has its row");
    let log =
        std::fs::read_to_string(root.join("logs").join(format!("{}.log", target.id))).unwrap();
    assert!(
        log.contains("resumed"),
        "{} was requeued at {at} frames and started again instead of resuming:\n{log}",
        target.id
    );
    let status = Command::new(env!("CARGO_BIN_EXE_reverie"))
        .args(["protocol", "status"])
        .arg(&root)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&status.stdout).contains("12 runs: 12 done"));

    // The requeued run's result is the uninterrupted run's: the same run executed here from
    // the same snapshot, in a second root.
    let other = tmp.path().join("other");
    let (pre, _) = target.needs.clone().unwrap();
    std::fs::create_dir_all(other.join("runs/pretrain")).unwrap();
    std::fs::copy(root.join("plan.json"), other.join("plan.json")).unwrap();
    let copied = Command::new("cp")
        .arg("-r")
        .arg(root.join("runs").join(&pre))
        .arg(other.join("runs/pretrain"))
        .status()
        .unwrap();
    assert!(copied.success());
    let out = Command::new(env!("CARGO_BIN_EXE_reverie"))
        .args(["protocol", "exec"])
        .arg(&other)
        .args(["--id", &target.id, "--threads", "1"])
        .env("CANDLE_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let alone = Table::new(&other.join("results.csv")).rows().unwrap();
    let requeued = rows.iter().find(|r| r.id == target.id).unwrap();
    assert_eq!(
        result(&alone[0]),
        result(requeued),
        "requeued at {at} frames, resumed, and not the uninterrupted result"
    );
    drop(cluster);
}
