//! Helpers shared by the integration tests: paths, and compiling C plugins with the system
//! compiler (`$CC`, default `cc`) against `sdk/include/reverie.h` only.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use reverie::model::ObsSpace;
use reverie::plugin::{Env, Registry};
use reverie::{Agent, AgentOptions, Observation};

/// The point-mass env plugin's id.
pub const POINTMASS: &str = "org.reverie.env.pointmass";

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ is inside the workspace")
        .to_path_buf()
}

/// The folder with the workspace's built libraries (`target/<profile>/`).
pub fn build_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let dir = exe.parent().expect("test binary folder");
    if dir.ends_with("deps") {
        dir.parent().expect("target/<profile>").to_path_buf()
    } else {
        dir.to_path_buf()
    }
}

/// A built workspace library, e.g. `built_library("reverie_test_faulty")`.
pub fn built_library(crate_name: &str) -> PathBuf {
    let p = build_dir().join(format!("lib{crate_name}.so"));
    assert!(
        p.exists(),
        "{} is missing: run `cargo build --workspace` before the tests",
        p.display()
    );
    p
}

/// Compiles `src` (relative to the workspace) into the shared library `out`, with `-D` defines.
pub fn compile_c(src: &str, out: &Path, defines: &[&str]) -> PathBuf {
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let mut cmd = Command::new(&cc);
    cmd.args([
        "-shared", "-fPIC", "-O1", "-std=c11", "-Wall", "-Wextra", "-Werror", "-I",
    ])
    .arg(workspace().join("sdk/include"))
    .arg(workspace().join(src))
    .arg("-o")
    .arg(out)
    .arg("-lm");
    for d in defines {
        cmd.arg(format!("-D{d}"));
    }
    let status = cmd
        .status()
        .unwrap_or_else(|e| panic!("cannot run `{cc}`: {e}"));
    assert!(status.success(), "{cc} failed on {src}");
    out.to_path_buf()
}

/// Compiles a C example plugin into `dir` as `lib<stem>.so` with its manifest beside it.
pub fn install_c_example(stem: &str, dir: &Path) -> PathBuf {
    let lib = compile_c(
        &format!("examples/c/{stem}.c"),
        &dir.join(format!("lib{stem}.so")),
        &[],
    );
    std::fs::copy(
        workspace().join(format!("examples/c/{stem}.plugin.toml")),
        dir.join(format!("lib{stem}.plugin.toml")),
    )
    .expect("copy the manifest");
    lib
}

/// Settings that keep a tiny run fast in a debug build: updates from frame 400 on batches of
/// 4 × 16, imagination of 5 steps.
pub const SMALL: &[&str] = &[
    "--set",
    "train.num_seed_frames=400",
    "--set",
    "train.batch_size=4",
    "--set",
    "train.batch_length=16",
    "--set",
    "replay.minlen=16",
    "--set",
    "agent.behavior.imag_horizon=5",
];

/// Trains a tiny agent with the built `reverie` binary: 600 frames of `preset` (`tiny`: states,
/// `tiny-pixels`: 32×32 frames) on the point mass, updates from frame 400, into the run folder
/// `run`; returns the newest checkpoint's agent file.
pub fn train_tiny(run: &Path, preset: &str) -> PathBuf {
    reverie_ok(
        "train",
        Command::new(build_dir().join("reverie"))
            .args(["train", "--quiet", "--preset", preset, "--env", "pointmass"])
            .args(["--frames", "600", "--run"])
            .arg(run)
            .args(SMALL)
            .args(["--set", "train.eval_every_frames=0"]),
    );
    latest_agent(run)
}

/// Runs a `reverie` command on one thread and fails the test with its stderr if it fails.
fn reverie_ok(what: &str, cmd: &mut Command) {
    let out = cmd
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("run reverie");
    assert!(
        out.status.success(),
        "reverie {what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The agent file of a run's newest checkpoint (`ckpt/LATEST`).
fn latest_agent(run: &Path) -> PathBuf {
    let latest = std::fs::read_to_string(run.join("ckpt/LATEST")).expect("ckpt/LATEST");
    run.join("ckpt")
        .join(latest.trim())
        .join("agent.safetensors")
}

/// Pre-trains with `explorer` (its config TOML, newlines escaped for `--set`) through the built
/// `reverie` binary: 800 frames of the tiny preset on the point mass, updates from frame 400, a
/// snapshot at 600, into the run folder `run`; returns the snapshot's folder.
pub fn pretrain_snapshot(run: &Path, explorer: &str, config: &str) -> PathBuf {
    reverie_ok(
        "pretrain",
        Command::new(build_dir().join("reverie"))
            .args(["pretrain", "--quiet", "--explorer", explorer])
            .args([
                "--preset",
                "tiny",
                "--env",
                "pointmass",
                "--frames",
                "800",
                "--run",
            ])
            .arg(run)
            .args(["--set", "explore.snapshots=[600]", "--set"])
            .arg(format!("explore.config=\"{config}\""))
            .args(SMALL),
    );
    let snaps: Vec<_> = std::fs::read_dir(run.join("snapshots"))
        .expect("the run's snapshots/")
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(snaps.len(), 1, "{snaps:?}");
    snaps[0].clone()
}

/// A DIAYN agent (4 skills) pre-trained on the point mass into `root/pre` ([`pretrain_snapshot`])
/// and fine-tuned from its snapshot for 1200 frames into `root/ft`, which chooses its skill at
/// frame 450. Returns (the snapshot's folder, the fine-tuned agent file).
pub fn skill_agent(root: &Path) -> (PathBuf, PathBuf) {
    let snap = pretrain_snapshot(&root.join("pre"), "diayn", "skill_dim = 4\\nhidden = 32");
    let ft = root.join("ft");
    reverie_ok(
        "finetune",
        Command::new(build_dir().join("reverie"))
            .args(["finetune", "--quiet", "--from"])
            .arg(&snap)
            .args(["--frames", "1200", "--run"])
            .arg(&ft)
            .args(["--set", "finetune.skill_regress_states=64"])
            .args(SMALL),
    );
    (snap, latest_agent(&ft))
}

/// The last line of `examples/c/host.c`'s output (`episodes N return_mean R step_ms_p50 X
/// step_ms_p99 Y`) as key → value.
pub fn host_summary(stdout: &str) -> std::collections::HashMap<String, f64> {
    let last = stdout.lines().last().expect("host.c printed nothing");
    last.split_whitespace()
        .collect::<Vec<_>>()
        .chunks(2)
        .map(|kv| (kv[0].to_string(), kv[1].parse().expect("a number")))
        .collect()
}

/// Episode returns of the Rust step API on the point mass (`env_config`), as the C and Python
/// hosts run it: the checkpoint's default planner, seed 0.
pub fn rust_returns(run: &Path, env_config: &str, episodes: usize) -> Vec<f64> {
    let registry = Registry::discover(vec![build_dir()]).unwrap();
    let mut env = Env::create(registry.descriptor(POINTMASS).unwrap(), env_config).unwrap();
    let mut agent = Agent::open(run, AgentOptions::default()).unwrap();
    let pixels = matches!(agent.spec().obs, ObsSpace::Pixels { .. });
    let mut obs = env.observation_buffers();
    (0..episodes)
        .map(|_| {
            env.reset(&mut obs).unwrap();
            agent.reset().unwrap();
            let mut ret = 0.0f64;
            loop {
                let view = if pixels {
                    Observation::Pixels(&obs.pixels)
                } else {
                    Observation::State(&obs.state)
                };
                let action = agent.step(view).unwrap().to_vec();
                let s = env.step(&action, &mut obs).unwrap();
                ret += f64::from(s.reward);
                if s.is_last {
                    return ret;
                }
            }
        })
        .collect()
}

// The fuzz targets' shared machinery (tests/fuzz.rs, tests/abi_fuzz.rs).

/// xorshift64*: the fuzzer's own stream, so a case is reproduced from its seed.
pub struct Stream(pub u64);

impl Stream {
    pub fn word(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.word() % n.max(1) as u64) as usize
    }
}

fn budget() -> Duration {
    let s = std::env::var("REVERIE_FUZZ_SECONDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(8.0);
    Duration::from_secs_f64(s)
}

/// Runs `case(seed)` on fresh seeds for the fuzz budget (`REVERIE_FUZZ_SECONDS`, default 8 s);
/// `case` returns whether its input was accepted. A panic stops the target and fails it,
/// naming the seed.
pub fn fuzz(target: &str, mut case: impl FnMut(u64) -> bool) {
    let (start, limit) = (Instant::now(), budget());
    let (mut runs, mut accepted) = (0u64, 0u64);
    // Panics are caught and reported below; the default hook would print each.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let mut found = None;
    while start.elapsed() < limit {
        let seed = 0x9e37_79b9_7f4a_7c15 ^ (runs + 1).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        match catch_unwind(AssertUnwindSafe(|| case(seed))) {
            Ok(ok) => accepted += ok as u64,
            Err(p) => {
                found = Some((seed, reverie_sdk::author::panic_message(&*p)));
                break;
            }
        }
        runs += 1;
    }
    std::panic::set_hook(hook);
    if let Some((seed, why)) = found {
        panic!("{target}: case seed {seed:#x} (run {runs}) panicked: {why}");
    }
    println!(
        "fuzz {target}: {runs} inputs in {:.1} s, {accepted} accepted, 0 panics",
        start.elapsed().as_secs_f64()
    );
    assert!(runs > 0, "{target}: no input ran");
}
