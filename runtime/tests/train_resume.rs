//! Kill a training run with SIGKILL and resume it: the resumed run must end exactly where an
//! uninterrupted run ends (same weights bit for bit, same episode and eval returns), i.e. the
//! kill loses at most the in-flight episode, which is replayed identically.
//!
//! Runs the `reverie` binary (it finds the point-mass plugin next to itself in target/<profile>/,
//! so `cargo build --workspace` must have run, as scripts/test.sh does).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

fn reverie() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_reverie"))
}

const ARGS: &[&str] = &[
    "train",
    "--preset",
    "tiny",
    "--env",
    "pointmass",
    "--quiet",
    "--frames",
    "1400",
    "--set",
    "train.num_seed_frames=600",
    "--set",
    "train.checkpoint_every_frames=200",
    "--set",
    "train.eval_every_frames=600",
    "--set",
    "train.num_eval_episodes=1",
    "--set",
    "train.batch_size=4",
    "--set",
    "train.batch_length=16",
    "--set",
    "replay.minlen=16",
    "--set",
    "agent.behavior.imag_horizon=5",
];

fn command(dir: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(reverie());
    c.args(ARGS)
        .arg("--run")
        .arg(dir)
        .args(extra)
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

fn run_to_end(dir: &Path, extra: &[&str]) {
    let out = command(dir, extra).output().expect("run reverie");
    assert!(
        out.status.success(),
        "reverie train failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn latest_frames(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("ckpt/LATEST"))
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(0)
}

/// Records without wall-clock fields.
fn records(dir: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("wall_s");
            v
        })
        .collect()
}

#[test]
fn sigkill_and_resume_matches_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    run_to_end(&a, &[]);

    // Run B: kill it once a checkpoint past the seed phase exists and it is into the next
    // episode (updates running), then resume.
    let mut child = command(&b, &[]).spawn().unwrap();
    let t0 = Instant::now();
    while latest_frames(&b) < 800 {
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "no checkpoint appeared"
        );
        if let Some(st) = child.try_wait().unwrap() {
            panic!("run finished before it could be killed: {st}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let ck = latest_frames(&b);
    std::thread::sleep(Duration::from_millis(300));
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    assert!(latest_frames(&b) < 1400, "the run had already finished");
    let lines_at_kill = std::fs::read_to_string(b.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    run_to_end(&b, &["--resume"]);
    assert!(latest_frames(&b) >= 1400);

    let (ra, rb) = (records(&a), records(&b));
    assert!(lines_at_kill > 0 && ck >= 800);
    assert_eq!(ra.len(), rb.len(), "different number of metric records");
    for (x, y) in ra.iter().zip(&rb) {
        assert_eq!(x, y, "metric records differ after resume");
    }
    let load = |d: &Path| {
        let p = d
            .join("ckpt")
            .join(format!("{:010}", latest_frames(d)))
            .join("agent.safetensors");
        candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap()
    };
    let (wa, wb) = (load(&a), load(&b));
    assert_eq!(wa.len(), wb.len());
    for (name, x) in &wa {
        let y = &wb[name];
        let x: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            x == y,
            "{name} differs between the killed+resumed and the uninterrupted run"
        );
    }
}
