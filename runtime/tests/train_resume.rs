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

const COMMON: &[&str] = &[
    "--preset",
    "tiny",
    "--env",
    "pointmass",
    "--quiet",
    "--set",
    "train.num_seed_frames=600",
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

/// 1400 frames (7 episodes of 200), a checkpoint after every episode.
const SHORT: &[&str] = &[
    "train",
    "--frames",
    "1400",
    "--set",
    "train.checkpoint_every_frames=200",
    "--set",
    "train.eval_every_frames=600",
];

/// 1600 frames, a checkpoint every 3 episodes, a replay of 3 episodes (300 steps): the checkpoint
/// at 600 indexes episodes 0-2, and episode 3 (frame 800) evicts episode 0 before the next one.
const EVICTING: &[&str] = &[
    "train",
    "--frames",
    "1600",
    "--set",
    "train.checkpoint_every_frames=600",
    "--set",
    "train.eval_every_frames=800",
    "--set",
    "replay.capacity=300",
];

/// Pre-training with the LBS explorer (networks, optimiser and state of its own), 1400 frames,
/// a checkpoint after every episode and a snapshot at 800.
const PRETRAIN: &[&str] = &[
    "pretrain",
    "--explorer",
    "lbs",
    "--frames",
    "1400",
    "--set",
    "train.checkpoint_every_frames=200",
    "--set",
    "explore.snapshots=[800]",
    "--set",
    "explore.config=\"layers = 2\\nunits = 32\"",
];

fn command(dir: &Path, run: &[&str], extra: &[&str]) -> Command {
    let mut c = Command::new(reverie());
    c.args(run)
        .args(COMMON)
        .arg("--run")
        .arg(dir)
        .args(extra)
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

fn run_to_end(dir: &Path, run: &[&str], extra: &[&str]) {
    let out = command(dir, run, extra).output().expect("run reverie");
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

/// Starts a run in `dir`, waits until `ready(dir)`, lets it go on 300 ms (into the next episode,
/// updates running) and SIGKILLs it.
fn kill_when(dir: &Path, run: &[&str], ready: impl Fn(&Path) -> bool) {
    kill_after(dir, run, ready, Duration::from_millis(300));
}

/// [`kill_when`] with the delay between `ready` and the kill given.
fn kill_after(dir: &Path, run: &[&str], ready: impl Fn(&Path) -> bool, delay: Duration) {
    let mut child = command(dir, run, &[]).spawn().unwrap();
    let t0 = Instant::now();
    while !ready(dir) {
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "the kill point was never reached"
        );
        if let Some(st) = child.try_wait().unwrap() {
            panic!("run finished before it could be killed: {st}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(delay);
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
}

/// Same metric records (wall clock aside) and bit-identical final weights.
fn assert_same_run(a: &Path, b: &Path) {
    let (ra, rb) = (records(a), records(b));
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
    let (wa, wb) = (load(a), load(b));
    assert_eq!(wa.len(), wb.len());
    let explorer = |d: &Path| {
        let p = d
            .join("ckpt")
            .join(format!("{:010}", latest_frames(d)))
            .join("state.safetensors");
        let s = candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap();
        s.get("explorer_state").map(|t| t.to_vec1::<u8>().unwrap())
    };
    assert!(
        explorer(a) == explorer(b),
        "the explorer's state differs between the killed+resumed and the uninterrupted run"
    );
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

fn replay_files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir.join("replay"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    v.sort();
    v
}

#[test]
fn sigkill_and_resume_matches_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    run_to_end(&a, SHORT, &[]);

    // Kill B once a checkpoint past the seed phase exists and it is into the next episode.
    kill_when(&b, SHORT, |d| latest_frames(d) >= 800);
    assert!(latest_frames(&b) < 1400, "the run had already finished");
    let lines_at_kill = std::fs::read_to_string(b.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert!(lines_at_kill > 0);
    run_to_end(&b, SHORT, &["--resume"]);
    assert!(latest_frames(&b) >= 1400);
    assert_same_run(&a, &b);
    // compute.jsonl alone grows on resume: a line for the start and one for the resume (from
    // the checkpoint's frame on).
    let starts: Vec<serde_json::Value> = std::fs::read_to_string(b.join("compute.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(starts.len(), 2, "{starts:?}");
    assert_eq!(starts[0]["frame"], 0);
    assert!(starts[1]["frame"].as_u64().unwrap() >= 800, "{starts:?}");
    assert!(
        starts.iter().all(|s| s["precision"] == "fp32"),
        "{starts:?}"
    );

    // A flag that would change the stored config is refused with the diff, not dropped.
    let out = command(&b, SHORT, &["--resume", "--seed", "5"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "resume with another seed ran");
    assert!(
        err.contains("- train.seed = 1") && err.contains("+ train.seed = 5"),
        "{err}"
    );
}

/// 1400 frames, a checkpoint every 800: the first at 800, after four episodes of 200 frames
/// (updates from frame 400) stored without one.
const SOAK: &[&str] = &[
    "train",
    "--frames",
    "1400",
    "--set",
    "train.checkpoint_every_frames=800",
    "--set",
    "train.eval_every_frames=600",
];

/// The soak test's short form (`scripts/soak.sh` runs the long one): a SIGKILL before the first
/// checkpoint (two episodes and their records stored), after which the run starts again in the
/// same folder, then SIGKILLs at seeded random moments (while a checkpoint is written, during
/// updates), each followed by a resume; the run still ends bit-identical to an uninterrupted one.
#[test]
fn sigkills_at_random_moments_resume_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let t0 = Instant::now();
    run_to_end(&a, SOAK, &[]);
    let whole = t0.elapsed();
    // At once: episodes without updates take milliseconds, and the checkpoint is two away.
    let second = |d: &Path| d.join("replay/ep_00000001.bin").exists();
    kill_after(&b, SOAK, second, Duration::ZERO);
    assert!(
        !b.join("ckpt/LATEST").exists(),
        "killed after the first checkpoint: the restart from nothing was not tested"
    );
    let mut rng = 0x50a4_u64;
    let mut kills = 1;
    let ended = loop {
        let extra: &[&str] = if b.join("ckpt/LATEST").exists() {
            &["--resume"]
        } else {
            &[]
        };
        if kills == 5 {
            run_to_end(&b, SOAK, extra);
            break true;
        }
        // A delay uniform in [0.1, 0.35] of the uninterrupted run's wall time.
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let u = (rng >> 11) as f64 / (1u64 << 53) as f64;
        let delay = whole.mul_f64(0.1 + 0.25 * u);
        let mut child = command(&b, SOAK, extra).spawn().unwrap();
        let started = Instant::now();
        while started.elapsed() < delay && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(5));
        }
        if let Some(st) = child.try_wait().unwrap() {
            assert!(st.success(), "the attempt after {kills} kills failed: {st}");
            break false;
        }
        child.kill().unwrap(); // SIGKILL on Unix
        child.wait().unwrap();
        kills += 1;
    };
    assert!(
        kills >= 3,
        "only {kills} kills landed before the run ended ({ended})"
    );
    assert_eq!(latest_frames(&b), 1400);
    assert_same_run(&a, &b);
}

#[test]
fn resume_after_an_eviction_between_checkpoints_matches() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    run_to_end(&a, EVICTING, &[]);

    // Kill B after episode 3 has evicted episode 0, before the checkpoint at 1200.
    kill_when(&b, EVICTING, |d| {
        latest_frames(d) >= 600 && d.join("replay/ep_00000003.bin").exists()
    });
    assert_eq!(
        latest_frames(&b),
        600,
        "killed after the next checkpoint: no eviction between checkpoints was tested"
    );
    run_to_end(&b, EVICTING, &["--resume"]);
    assert_same_run(&a, &b);
    // Evicted episodes' files are deleted once no checkpoint references them.
    let files = replay_files(&a);
    assert_eq!(files, replay_files(&b));
    assert!(!files.contains(&"ep_00000000.bin".to_string()), "{files:?}");
}

#[test]
fn a_killed_pretraining_run_resumes_exactly_with_its_explorer() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    run_to_end(&a, PRETRAIN, &[]);
    kill_when(&b, PRETRAIN, |d| latest_frames(d) >= 1000);
    assert!(latest_frames(&b) < 1400, "the run had already finished");
    run_to_end(&b, PRETRAIN, &["--resume"]);
    assert_same_run(&a, &b);
    for d in [&a, &b] {
        let snaps: Vec<_> = std::fs::read_dir(d.join("snapshots")).unwrap().collect();
        assert_eq!(snaps.len(), 1, "one snapshot at 800 frames");
    }
}

#[test]
fn a_damaged_latest_checkpoint_falls_back_to_the_one_before() {
    let tmp = tempfile::tempdir().unwrap();
    let base = tmp.path().join("base");
    let short: Vec<&str> = SHORT
        .iter()
        .map(|s| if *s == "1400" { "600" } else { s })
        .collect();
    let longer: Vec<&str> = SHORT
        .iter()
        .map(|s| if *s == "1400" { "800" } else { s })
        .collect();
    run_to_end(&base, &short, &[]);
    assert_eq!(latest_frames(&base), 600);
    let file = |dir: &Path, frames: u64, name: &str| {
        dir.join("ckpt").join(format!("{frames:010}")).join(name)
    };
    // Overwrites the first f32 of the tensor data (safetensors: u64 header length, header, data).
    let nan = |p: &Path| {
        let mut bytes = std::fs::read(p).unwrap();
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        bytes[8 + header..12 + header].copy_from_slice(&f32::NAN.to_le_bytes());
        std::fs::write(p, bytes).unwrap();
    };
    let truncate = |p: &Path| {
        let bytes = std::fs::read(p).unwrap();
        std::fs::write(p, &bytes[..bytes.len() / 2]).unwrap();
    };
    let garbage = |p: &Path| std::fs::write(p, b"not a checkpoint").unwrap();
    let drop_tensor = |p: &Path| {
        let l = reverie::checkpoint::load(p).unwrap();
        let mut t: Vec<_> = l
            .tensors
            .into_iter()
            .filter(|(n, _)| !n.starts_with("rssm."))
            .collect();
        t.sort_by(|a, b| a.0.cmp(&b.0));
        reverie::checkpoint::save(p, &t, l.metadata).unwrap();
    };
    type Damage<'a> = &'a dyn Fn(&Path);
    let cases: [(&str, &str, Damage, &str); 4] = [
        (
            "nan",
            "agent.safetensors",
            &nan,
            "has a non-finite value at index 0",
        ),
        (
            "truncated",
            "agent.safetensors",
            &truncate,
            "agent.safetensors",
        ),
        (
            "garbage state",
            "state.safetensors",
            &garbage,
            "state.safetensors",
        ),
        ("missing tensor", "agent.safetensors", &drop_tensor, "rssm."),
    ];
    for (what, name, damage, reason) in cases {
        let dir = tmp.path().join(what.replace(' ', "_"));
        copy_dir(&base, &dir);
        damage(&file(&dir, 600, name));
        let out = command(&dir, &longer, &["--resume"]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{what}: {err}");
        assert!(
            err.contains("warning: skipped the damaged checkpoint")
                && err.contains("0000000600")
                && err.contains(reason),
            "{what}: {err}"
        );
        assert!(err.contains("resumed"), "{what}: {err}");
        assert_eq!(
            latest_frames(&dir),
            800,
            "{what}: trained on from the checkpoint at 400"
        );
    }
    // Both kept checkpoints damaged: the run refuses, naming each.
    let dir = tmp.path().join("both");
    copy_dir(&base, &dir);
    nan(&file(&dir, 600, "agent.safetensors"));
    garbage(&file(&dir, 400, "state.safetensors"));
    let out = command(&dir, &short, &["--resume"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "resumed from damaged checkpoints");
    assert!(
        err.contains("no checkpoint of")
            && err.contains("0000000600")
            && err.contains("0000000400"),
        "{err}"
    );
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}
