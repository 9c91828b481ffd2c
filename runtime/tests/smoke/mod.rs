//! What the training smoke tests share: a trainer on a preset with periodic evaluation and
//! checkpoints off, and the assertion that it learned.

use std::path::{Path, PathBuf};

use reverie::plugin::Registry;
use reverie::train::metrics::read_series;
use reverie::train::run::{RunOptions, Trainer};
use reverie::train::Config;

/// Training episodes averaged for the log line.
const LAST: usize = 5;

/// Where cargo put this test binary's workspace build (the plugins are there).
fn build_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap();
    if dir.ends_with("deps") {
        dir.parent().unwrap().to_path_buf()
    } else {
        dir.to_path_buf()
    }
}

fn mean(v: &[(f64, f64)]) -> f64 {
    v.iter().map(|p| p.1).sum::<f64>() / v.len().max(1) as f64
}

/// A trainer for `preset` in `dir` with periodic evaluation and checkpoints off.
pub fn trainer(preset: &str, frames: u64, dir: &Path) -> (Trainer, Config) {
    let mut cfg = Config::preset(preset).unwrap();
    cfg.train.num_train_frames = frames;
    cfg.train.eval_every_frames = 0;
    cfg.train.checkpoint_every_frames = 0;
    cfg.train.log_every_updates = 10;
    let registry = Registry::discover(vec![build_dir()]).unwrap();
    let opts = RunOptions {
        dir: dir.to_path_buf(),
        progress: false,
        device: candle_core::Device::Cpu,
    };
    (Trainer::new(cfg.clone(), registry, &opts).unwrap(), cfg)
}

/// Asserts that the observation loss fell and the eval return rose above `min` and to `rise` times
/// the untrained actor's and the seed phase's (random actions).
pub fn assert_learned(dir: &Path, cfg: &Config, eval: (f64, f64), min: f64, rise: f64) {
    let (eval0, eval1) = eval;
    let m = dir.join("metrics.jsonl");
    let ep = read_series(&m, "episode", "frame", "return").unwrap();
    let seed: Vec<_> = ep
        .iter()
        .copied()
        .filter(|p| p.0 <= cfg.train.num_seed_frames as f64)
        .collect();
    let last = &ep[ep.len() - LAST..];
    let (r0, r1) = (mean(&seed), mean(last));
    let loss = read_series(&m, "train", "frame", "obs_loss").unwrap();
    let (l0, l1) = (mean(&loss[..3]), mean(&loss[loss.len() - 3..]));
    eprintln!(
        "eval return (actor mean) {eval0:.2} -> {eval1:.2}; episodes: seed phase {r0:.2}, \
         last {LAST} {r1:.2}; obs loss {l0:.3} -> {l1:.3}"
    );
    assert!(
        l1 < l0,
        "world-model observation loss did not fall: {l0} -> {l1}"
    );
    assert!(
        eval1 > min && eval1 > rise * eval0.max(r0),
        "return did not rise: eval {eval0:.2} -> {eval1:.2} (seed-phase episodes {r0:.2})"
    );
}
