//! One world-model update and one actor-critic update at the reference shapes, timed like
//! `scripts/torch_fixtures.py bench` (its PyTorch twin): median over `--reps` after `--warmup`.
//!
//!     cargo bench -p reverie --bench update -- wm --batch 50 --seq 50 --reps 3 --warmup 1
//!     cargo bench -p reverie --bench update -- ac --batch 16 --seq 50
//!     cargo bench -p reverie --features cuda --bench update -- wm --device cuda
//!     cargo bench -p reverie --bench update -- act --preset cpu-state --steps 100 --reps 7
//!
//! `act`: one acting step (`Dreamer::act`, exploring, batch 1) through candle's ops and through
//! the host engine (`kernels::act`), interleaved block by block (`--steps` steps each), on a
//! preset's model (walker: 24-dim state or 64×64×3 pixels, 6 actions); also times the engine's
//! weight copy after an update and checks that both paths took the same actions.
//!
//! `--device` (wm, ac): cpu (default), cuda or cuda:N; a GPU update is timed to the device's
//! synchronisation. `--precision` (wm, ac): fp32 (default) or bf16 (`agent.precision`).
//!
//!     cargo bench -p reverie --bench update -- wm --batch 16 --seq 50 --precision bf16
//!
//! Prints one JSON line per measurement (fw, bench, variant, threads, median_ms, min_ms, reps,
//! all_ms, peak_rss_mb; wm and ac also device). Threads: set RAYON_NUM_THREADS (and CANDLE_NUM_THREADS) in the caller;
//! wm and ac run each update on a worker of rayon's pool, as `reverie train` does (`--in-pool 0`: on
//! the main thread).

use std::time::Instant;

use candle_core::{Device, Tensor};
use reverie::model::{Batch, ObsSpace, State};
use reverie::train::config::ObsKind;
use reverie::train::dreamer::{AgentConfig, Dreamer, UpdateMetrics};
use reverie::train::Config;
use reverie_nn::Rng;

fn arg(args: &[String], k: &str, d: usize) -> usize {
    args.iter()
        .position(|a| a == k)
        .and_then(|i| args.get(i + 1))
        .map_or(d, |v| v.parse().expect("number"))
}

fn peak_rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    // As `reverie train` does: every update's buffers are reused instead of mmap'd afresh.
    reverie_nn::kernels::tune_allocator();
    reverie_nn::kernels::single_candle_pool();
    let args: Vec<String> = std::env::args().collect();
    let which = args
        .iter()
        .skip(1)
        .find(|a| *a == "wm" || *a == "ac" || *a == "act")
        .cloned()
        .unwrap_or_else(|| "wm".into());
    if which == "act" {
        return act(&args);
    }
    let (b, t) = (arg(&args, "--batch", 50), arg(&args, "--seq", 50));
    let (reps, warm) = (arg(&args, "--reps", 3), arg(&args, "--warmup", 1));
    let a = 6;
    let dev = args
        .iter()
        .position(|a| a == "--device")
        .and_then(|i| args.get(i + 1))
        .map_or(Ok(Device::Cpu), |s| reverie_nn::device::parse(s))
        .unwrap_or_else(|e| panic!("--device: {e}"));
    let precision: reverie_nn::Precision = args
        .iter()
        .position(|a| a == "--precision")
        .and_then(|i| args.get(i + 1))
        .map_or(Ok(Default::default()), |s| s.parse())
        .unwrap_or_else(|e| panic!("--precision: {e}"));
    let mut rng = Rng::new(0);
    let obs = ObsSpace::Pixels {
        height: 64,
        width: 64,
        channels: 3,
    };
    let cfg = AgentConfig {
        precision,
        ..Default::default()
    };
    let mut agent = Dreamer::new(&cfg, &obs, a, &mut rng, &dev).unwrap();
    let mut first = vec![0f32; b * t];
    for i in 0..b {
        first[i * t] = 1.0;
    }
    let batch = Batch {
        obs: rng
            .uniform_tensor((b, t, 3, 64, 64), -0.5, 0.5, &dev)
            .unwrap(),
        action: rng.uniform_tensor((b, t, a), -1.0, 1.0, &dev).unwrap(),
        reward: rng.normal_tensor((b, t), &dev).unwrap(),
        is_first: Tensor::from_vec(first, (b, t), &dev).unwrap(),
        context: None,
    };
    // Start states for the actor-critic: the posterior of one world-model pass.
    let mut m = UpdateMetrics::default();
    let start: State = agent
        .update_model(&batch, &mut rng, &mut m)
        .unwrap()
        .observed
        .flat_states()
        .unwrap();
    let mut times = Vec::new();
    let mut update = || {
        let mut m = UpdateMetrics::default();
        if which == "wm" {
            agent.update_model(&batch, &mut rng, &mut m).unwrap();
        } else {
            agent
                .update_behavior(&start, None, &mut rng, &mut m)
                .unwrap();
        }
        dev.synchronize().unwrap();
        assert!(m.missing_grads.is_empty());
    };
    // As `reverie train`, each update runs on a worker of rayon's pool (`rayon::scope` from
    // outside it); `--in-pool 0` runs it on the main thread.
    let in_pool = arg(&args, "--in-pool", 1) == 1;
    for i in 0..warm + reps {
        let t0 = Instant::now();
        if in_pool {
            rayon::scope(|_| update());
        } else {
            update();
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if i >= warm {
            times.push(ms);
        }
    }
    let min = times.iter().cloned().fold(f64::MAX, f64::min);
    let all: Vec<String> = times.iter().map(|x| format!("{x:.1}")).collect();
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    println!(
        "{{\"fw\":\"candle\",\"bench\":\"{which}_update\",\"variant\":\"b{b}_t{t}\",\"device\":\"{}\",\"precision\":\"{precision}\",\"threads\":\"{threads}\",\"median_ms\":{:.3},\"min_ms\":{min:.3},\"reps\":{},\"all_ms\":[{}],\"peak_rss_mb\":{:.0}}}",
        reverie_nn::device::label(&dev),
        median(&mut times),
        times.len(),
        all.join(","),
        peak_rss_mb()
    );
}

fn line(fw: &str, bench: &str, variant: &str, times: &mut [f64]) -> f64 {
    let min = times.iter().cloned().fold(f64::MAX, f64::min);
    let all: Vec<String> = times.iter().map(|x| format!("{x:.4}")).collect();
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    let med = median(times);
    println!(
        "{{\"fw\":\"{fw}\",\"bench\":\"{bench}\",\"variant\":\"{variant}\",\"threads\":\"{threads}\",\"median_ms\":{med:.4},\"min_ms\":{min:.4},\"reps\":{},\"all_ms\":[{}],\"peak_rss_mb\":{:.0}}}",
        times.len(),
        all.join(","),
        peak_rss_mb()
    );
    med
}

fn act(args: &[String]) {
    let preset = args
        .iter()
        .position(|a| a == "--preset")
        .and_then(|i| args.get(i + 1))
        .map_or("cpu-state", |s| s.as_str());
    let (steps, reps) = (arg(args, "--steps", 100), arg(args, "--reps", 7));
    let cfg = Config::preset(preset).expect("preset");
    let obs = match cfg.env.obs {
        ObsKind::State => ObsSpace::State { dim: 24 },
        ObsKind::Pixels => ObsSpace::Pixels {
            height: 64,
            width: 64,
            channels: 3,
        },
    };
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    let mut agent = Dreamer::new(&cfg.agent, &obs, 6, &mut rng, &dev).unwrap();
    let inputs: Vec<Tensor> = (0..steps)
        .map(|_| match &obs {
            ObsSpace::State { dim } => rng.normal_tensor((1, *dim), &dev).unwrap(),
            ObsSpace::Pixels { .. } => rng.uniform_tensor((1, 3, 64, 64), -0.5, 0.5, &dev).unwrap(),
        })
        .collect();
    // One block: `steps` exploring steps from a fresh state; per-step ms and the actions.
    let block = |agent: &mut Dreamer, host: bool| {
        let mut st = if host {
            agent.initial_act_state_host().unwrap()
        } else {
            agent.initial_act_state_candle().unwrap()
        };
        let mut r = Rng::new(1);
        let mut acts = Vec::with_capacity(steps);
        let t0 = Instant::now();
        for (i, o) in inputs.iter().enumerate() {
            acts.push(agent.act(o, i == 0, &mut st, true, &mut r).unwrap());
        }
        (t0.elapsed().as_secs_f64() * 1e3 / steps as f64, acts)
    };
    let (mut tc, mut th, mut tcopy) = (Vec::new(), Vec::new(), Vec::new());
    let mut diff = 0.0f32;
    for i in 0..reps + 1 {
        let (c, ac) = block(&mut agent, false);
        let (h, ah) = block(&mut agent, true);
        for (x, y) in ac.iter().flatten().zip(ah.iter().flatten()) {
            diff = diff.max((x - y).abs());
        }
        // The engine's weight copy, as after an update.
        agent.weights_changed();
        let t0 = Instant::now();
        agent.initial_act_state_host().unwrap();
        let copy = t0.elapsed().as_secs_f64() * 1e3;
        if i > 0 {
            tc.push(c);
            th.push(h);
            tcopy.push(copy);
        }
    }
    let mc = line("candle", "act_step", preset, &mut tc);
    let mh = line("reverie", "act_step", preset, &mut th);
    line("reverie", "act_weight_copy", preset, &mut tcopy);
    println!(
        "{{\"bench\":\"act_step\",\"variant\":\"{preset}\",\"candle_over_reverie\":{:.2},\"max_action_diff\":{diff:.2e}}}",
        mc / mh
    );
}
