//! The local protocol runner end to end on the point mass (tiny preset, seconds per run): a plan
//! with its dependencies, a run that finishes every cell, a second run that redoes nothing, a
//! runner killed mid-run that resumes to the same results, a failed pre-training that blocks
//! only its fine-tunes, and a changed matrix refused on the same root.
//!
//! Runs the `reverie` binary (it finds the plugins next to itself in target/<profile>/, so
//! `cargo build --workspace` must have run, as scripts/test.sh does).

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use reverie::protocol::results::{checkpoint_frames, Row, Table};

fn reverie() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_reverie"));
    c.env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1");
    c
}

fn ok(out: Output, what: &str) -> String {
    let (so, se) = (
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    );
    assert!(out.status.success(), "{what} failed:\n{so}\n{se}");
    so + &se
}

/// The tiny study's settings: one task, one explorer, one seed, from scratch and from the
/// snapshot (three runs).
fn matrix(dir: &Path, explorer: &str, finetune_frames: u64) -> PathBuf {
    let text = format!(
        r#"
name = "t"
preset = "tiny"
tasks = ["reach"]
explorers = ["{explorer}"]
snapshots = [1000]
seeds = [1]
finetune_frames = {finetune_frames}
set = ["train.batch_size=4", "train.batch_length=16", "replay.minlen=16",
       "agent.behavior.imag_horizon=5", "train.checkpoint_every_frames=200"]
pretrain_set = ["train.num_seed_frames=600"]
finetune_set = ["train.num_seed_frames=600", "train.eval_every_frames=600", "train.num_eval_episodes=1"]

[[conditions]]
name = "scratch-actor"
from = "scratch"

[[conditions]]
name = "snapshot-actor"

[tasks_def.reach]
env = "pointmass"
domain = "pointmass"
"#
    );
    let p = dir.join(format!("matrix-{finetune_frames}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

const PRE: &str = "pretrain/pointmass-random-s1";
const SNAP: &str = "finetune/reach-random@1000-snapshot-actor-s1";
const SCRATCH: &str = "finetune/reach-scratch-actor-s1";

/// `reverie protocol status <root>`'s output.
fn study_status(root: &Path) -> String {
    ok(
        reverie()
            .args(["protocol", "status"])
            .arg(root)
            .output()
            .unwrap(),
        "status",
    )
}

fn rows(root: &Path) -> Vec<Row> {
    Table::new(&root.join("results.csv")).rows().unwrap()
}

/// A row without its wall time (which differs between two runs of the same spec).
fn result(r: &Row) -> (String, String, String, u64, u64, Vec<(u64, f64)>) {
    (
        r.id.clone(),
        r.spec.clone(),
        r.config_hash.clone(),
        r.frames,
        r.updates,
        r.evals.clone(),
    )
}

#[test]
fn the_local_runner_skips_done_runs_and_resumes_killed_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let m = matrix(tmp.path(), "random", 1400);

    let plan = ok(
        reverie()
            .args(["protocol", "plan"])
            .arg(&m)
            .output()
            .unwrap(),
        "plan",
    );
    assert!(
        plan.contains("1 pre-training and 2 fine-tuning runs"),
        "{plan}"
    );
    let needs = plan.lines().find(|l| l.starts_with(SNAP)).unwrap();
    assert!(needs.ends_with(&format!("{PRE} @ 1000")), "{needs}");
    let scratch = plan.lines().find(|l| l.starts_with(SCRATCH)).unwrap();
    assert!(!scratch.contains("pretrain/"), "{scratch}");

    // Every run to its end, two at a time.
    let a = tmp.path().join("a");
    let out = ok(
        reverie()
            .args(["protocol", "run"])
            .arg(&m)
            .arg("--root")
            .arg(&a)
            .args(["--jobs", "2"])
            .output()
            .unwrap(),
        "run",
    );
    assert!(
        out.contains("0 done before, 3 finished now, 0 failed"),
        "{out}"
    );
    let done = rows(&a);
    assert_eq!(done.len(), 3);
    for r in &done {
        assert!(r.updates > 0, "{r:?}");
        if r.stage == "finetune" {
            assert_eq!(r.frames, 1400);
            // Evaluations every 600 frames and at the end.
            assert_eq!(
                r.evals.iter().map(|e| e.0).collect::<Vec<_>>(),
                [0, 600, 1200, 1400]
            );
        }
    }
    let status = study_status(&a);
    assert!(status.contains("3 runs: 3 done"), "{status}");

    // Again: nothing is redone and the table is untouched.
    let table = std::fs::read(a.join("results.csv")).unwrap();
    let out = ok(
        reverie()
            .args(["protocol", "run", "--root"])
            .arg(&a)
            .output()
            .unwrap(),
        "second run",
    );
    assert!(out.contains("3 done before, 0 finished now"), "{out}");
    assert_eq!(std::fs::read(a.join("results.csv")).unwrap(), table);

    // The same study in another root, the runner and its children killed while the snapshot's
    // fine-tune is between checkpoints; the next run resumes it to A's results.
    let b = tmp.path().join("b");
    let mut child = reverie()
        .args(["protocol", "run"])
        .arg(&m)
        .arg("--root")
        .arg(&b)
        .args(["--jobs", "2"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let run_dir = b.join("runs").join(SNAP);
    let start = Instant::now();
    let killed_at = loop {
        if let Ok(Some(f)) = checkpoint_frames(&run_dir) {
            if (200..1400).contains(&f) {
                break f;
            }
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the runner ended before {SNAP} could be killed mid-run"
        );
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "no checkpoint of {SNAP}"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    // SIGKILL to the whole group: the runner and the training processes it started.
    let pgid = child.id() as i32;
    assert!(Command::new("kill")
        .args(["-KILL", "--", &format!("-{pgid}")])
        .status()
        .unwrap()
        .success());
    child.wait().unwrap();
    assert!(
        rows(&b).iter().all(|r| r.id != SNAP),
        "{SNAP} has a row though it was killed at {killed_at} frames"
    );
    let status = study_status(&b);
    let line = status.lines().find(|l| l.contains(SNAP)).unwrap();
    assert!(line.starts_with("partial"), "{line}");
    let out = ok(
        reverie()
            .args(["protocol", "run", "--root"])
            .arg(&b)
            .output()
            .unwrap(),
        "the run after the kill",
    );
    assert!(out.contains("0 failed"), "{out}");
    let log = std::fs::read_to_string(b.join("logs").join(format!("{SNAP}.log"))).unwrap();
    assert!(
        log.contains("resumed"),
        "{SNAP} started again instead of resuming:\n{log}"
    );
    let mut want: Vec<_> = done.iter().map(result).collect();
    let mut got: Vec<_> = rows(&b).iter().map(result).collect();
    want.sort_by(|x, y| x.0.cmp(&y.0));
    got.sort_by(|x, y| x.0.cmp(&y.0));
    assert_eq!(got, want, "killed at {killed_at} frames and resumed");
}

#[test]
fn a_failed_pretraining_blocks_only_its_finetunes() {
    let tmp = tempfile::tempdir().unwrap();
    let m = matrix(tmp.path(), "/nonexistent/libreverie_explorer_nope.so", 600);
    let root = tmp.path().join("root");
    let out = reverie()
        .args(["protocol", "run"])
        .arg(&m)
        .arg("--root")
        .arg(&root)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    let pre = "pretrain/pointmass-nope-s1";
    assert!(err.contains(&format!("1 run(s) failed: {pre}")), "{err}");
    assert!(
        err.contains("1 finished now, 1 failed, 1 not started"),
        "{err}"
    );
    assert!(
        err.contains("libreverie_explorer_nope.so"),
        "the error names the explorer: {err}"
    );
    // The scratch fine-tune needs no pre-training and finished.
    let done = rows(&root);
    assert_eq!(done.len(), 1);
    assert_eq!(done[0].id, SCRATCH);
    let status = study_status(&root);
    assert!(status.contains("1 done"), "{status}");
    assert!(
        status
            .lines()
            .any(|l| l.starts_with("waiting") && l.contains(pre)),
        "{status}"
    );

    // The same root with a changed matrix is refused, naming the run and the fix.
    let changed = matrix(tmp.path(), "/nonexistent/libreverie_explorer_nope.so", 800);
    let out = reverie()
        .args(["protocol", "plan"])
        .arg(&changed)
        .arg("--root")
        .arg(&root)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains(&format!("already plans {SCRATCH} with other arguments"))
            && err.contains("use another root"),
        "{err}"
    );
}

/// Tiny-preset run flags shared by the analysis test's runs.
const TINY: &[&str] = &[
    "--preset",
    "tiny",
    "--env",
    "pointmass",
    "--quiet",
    "--set",
    "train.num_seed_frames=600",
    "--set",
    "train.batch_size=4",
    "--set",
    "train.batch_length=16",
    "--set",
    "replay.minlen=16",
    "--set",
    "agent.behavior.imag_horizon=5",
];

#[test]
fn oracle_analyses_discrepancy_and_intrinsic_rewards() {
    use reverie::protocol::analysis::{dynamics_discrepancy, oracle_episodes, Learner};
    let tmp = tempfile::tempdir().unwrap();
    let dir = |n: &str| tmp.path().join(n);
    let run = |args: &[&str], extra: &[&str], what: &str| {
        ok(
            reverie()
                .args(args)
                .args(TINY)
                .args(extra)
                .output()
                .unwrap(),
            what,
        )
    };
    let (oracle, pre, ft, drifting) = (dir("oracle"), dir("pre"), dir("ft"), dir("drifting"));
    run(
        &[
            "train",
            "--frames",
            "1000",
            "--run",
            oracle.to_str().unwrap(),
        ],
        &[],
        "the oracle",
    );
    run(
        &[
            "pretrain",
            "--explorer",
            "random",
            "--frames",
            "1000",
            "--run",
            pre.to_str().unwrap(),
        ],
        &["--set", "explore.snapshots=[1000]"],
        "pre-training",
    );
    let snap = pre.join("snapshots/0000001000");
    let finetune = |to: &Path, freeze: bool| {
        run(
            &[
                "finetune",
                "--from",
                snap.to_str().unwrap(),
                "--frames",
                "1200",
                "--run",
                to.to_str().unwrap(),
            ],
            &[
                "--set",
                "train.eval_every_frames=0",
                "--set",
                &format!("agent.model.freeze_decoder={freeze}"),
            ],
            "fine-tuning",
        )
    };
    finetune(&ft, true);
    finetune(&drifting, false);

    // The frozen decoder is the snapshot's, bit for bit; the encoder trained.
    let (p, f) = (Learner::open(&snap).unwrap(), Learner::open(&ft).unwrap());
    let (pp, fp) = (
        p.dreamer.parameters().unwrap(),
        f.dreamer.parameters().unwrap(),
    );
    let get = |ps: &[(String, candle_core::Tensor)], n: &str| {
        ps.iter()
            .find(|(k, _)| k == n)
            .unwrap()
            .1
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let names: Vec<&String> = pp.iter().map(|(n, _)| n).collect();
    let dec = names.iter().find(|n| n.starts_with("decoder.")).unwrap();
    let enc = names.iter().find(|n| n.starts_with("encoder.")).unwrap();
    assert_eq!(
        get(&pp, dec),
        get(&fp, dec),
        "{dec} changed with the decoder frozen"
    );
    assert_ne!(get(&pp, enc), get(&fp, enc), "{enc} did not train");

    // Eq. 1 of a model with itself is 0; of the fine-tune against its snapshot, above 0.
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_reverie"));
    let registry =
        reverie::plugin::Registry::discover(vec![bin.parent().unwrap().to_path_buf()]).unwrap();
    let (env, cfg) = f.cfg.env_plugin().unwrap();
    let eps = oracle_episodes(&registry, &oracle, Some((&env, &cfg)), 2, 5).unwrap();
    assert_eq!(eps.len(), 2);
    assert_eq!(
        eps[0].raw.length, 101,
        "100 steps of the point mass and the first observation"
    );
    let same = dynamics_discrepancy(&f, &f, &eps, 1).unwrap();
    assert!(same.iter().all(|&d| d == 0.0), "{same:?}");
    let d = dynamics_discrepancy(&p, &f, &eps, 1).unwrap();
    assert!(
        d.iter().all(|&d| d > 0.0 && d <= std::f64::consts::LN_2),
        "{d:?}"
    );

    // The command; a fine-tune whose decoder trained is refused with the fix.
    let out = ok(
        reverie()
            .args(["protocol", "discrepancy", "--pretrained"])
            .arg(&snap)
            .arg("--finetuned")
            .arg(&ft)
            .arg("--oracle")
            .arg(&oracle)
            .args(["--episodes", "2"])
            .output()
            .unwrap(),
        "discrepancy",
    );
    assert!(
        out.contains("latent dynamics discrepancy") && out.contains("2 oracle episodes"),
        "{out}"
    );
    let out = reverie()
        .args(["protocol", "discrepancy", "--pretrained"])
        .arg(&snap)
        .arg("--finetuned")
        .arg(&drifting)
        .arg("--oracle")
        .arg(&oracle)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("agent.model.freeze_decoder=true"),
        "{err}"
    );

    // Intrinsic rewards of oracle episodes (Table 1): a relabelling explorer (ICM) and a scoring
    // one (Plan2Explore), each restored from its snapshot; the same seed gives the same numbers.
    for explorer in ["icm", "p2e"] {
        let pre = dir(&format!("pre-{explorer}"));
        run(
            &[
                "pretrain",
                "--explorer",
                explorer,
                "--frames",
                "1000",
                "--run",
                pre.to_str().unwrap(),
            ],
            &["--set", "explore.snapshots=[1000]"],
            "pre-training",
        );
        let snap = pre.join("snapshots/0000001000");
        let intrinsic = || {
            ok(
                reverie()
                    .args(["protocol", "intrinsic", "--snapshot"])
                    .arg(&snap)
                    .arg("--oracle")
                    .arg(&oracle)
                    .args(["--episodes", "2", "--seed", "3"])
                    .output()
                    .unwrap(),
                "intrinsic",
            )
        };
        let a = intrinsic();
        assert!(
            a.contains(&format!(
                "intrinsic reward of org.reverie.explorer.{explorer}"
            )) && a.contains("2 oracle episodes"),
            "{a}"
        );
        let value: f64 = a
            .rsplit("): ")
            .next()
            .and_then(|v| v.split(' ').next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no mean in {a}"));
        assert!(value.is_finite() && value != 0.0, "{a}");
        assert_eq!(intrinsic(), a, "the same seed gave other rewards");
    }
    // The random explorer's reward is zero everywhere.
    let out = ok(
        reverie()
            .args(["protocol", "intrinsic", "--snapshot"])
            .arg(&snap)
            .arg("--oracle")
            .arg(&oracle)
            .args(["--episodes", "1"])
            .output()
            .unwrap(),
        "intrinsic of the random explorer",
    );
    assert!(out.contains("): 0.000000e0 ± 0.000000e0 per step"), "{out}");
}

#[test]
fn correlate_reads_two_columns() {
    let tmp = tempfile::tempdir().unwrap();
    let csv = tmp.path().join("points.csv");
    // y = 2x + 1 exactly: r = 1, p = 0.
    std::fs::write(&csv, "task,x,y\na,1,3\nb,2,5\nc,3,7\nd,4,9\n").unwrap();
    let out = ok(
        reverie()
            .args(["protocol", "correlate"])
            .arg(&csv)
            .args(["--x", "x", "--y", "y"])
            .output()
            .unwrap(),
        "correlate",
    );
    assert!(
        out.contains("Pearson r = 1.000, two-sided p = 0.000 (n = 4)"),
        "{out}"
    );
    let out = reverie()
        .args(["protocol", "correlate"])
        .arg(&csv)
        .args(["--x", "x", "--y", "ratio"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no column `ratio`"),
        "{err}"
    );
}
