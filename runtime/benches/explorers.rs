//! Per-update cost of each explorer plugin at the reference shapes, through the plugin ABI
//! (`reverie::plugin::Registry`, as `reverie pretrain` loads them), timed like
//! `runtime/benches/update.rs` and its PyTorch twin `scripts/explorer_fixtures.py bench`.
//!
//!     cargo bench -p reverie --bench explorers -- --only lbs,p2e --reps 3 --warmup 1
//!
//! Shapes (reference notes §5-7): replayed batch B×T = 50×50, imagination N×(H+1) = 2500×16, feat
//! 1224 (one-hot stoch 32×32 then deter 200), embed 1536, action 6, frames 3×64×64; every explorer
//! at its README's defaults (empty config). Calls per update, in the host's order
//! (runtime/src/train/explore.rs): icm, rnd `train` + `relabel` on the replayed batch; lbs, p2e,
//! diayn, aps `train` on the batch and the world-model outputs; lbs, p2e, apt, diayn, aps
//! `reward` on the imagined states; lbs, p2e, diayn `reward_vjp` w.r.t. `feat`. Contexts (diayn,
//! aps) come from the plugin's `sample_context`, as the host draws them: one per replayed
//! sequence (the reference resamples every 50 steps) and one per imagined start, constant in time.
//!
//! Prints one JSON line per (explorer, call) with the keys of update.rs (fw, bench, variant,
//! threads, median_ms, min_ms, reps, all_ms, peak_rss_mb); bench is `<explorer>_<call>`, and
//! `<explorer>_total` is the sum of the calls of each repetition (the per-update overhead).
//! Threads: set RAYON_NUM_THREADS and CANDLE_NUM_THREADS in the caller.

use std::time::Instant;

use reverie::plugin::{Explorer, Registry};
use reverie_nn::Rng;
use reverie_sdk::author::{TensorData, TensorRef};
use reverie_sdk::{RvExplorerDims, RV_DEVICE_CPU};

const ALL: &[&str] = &["lbs", "p2e", "icm", "rnd", "apt", "diayn", "aps"];
const CLASSES: usize = 32;
const GROUPS: usize = 32;
const DETER: usize = 200;
const EMBED: usize = 1536;
const ACTION: usize = 6;
const STOCH: usize = CLASSES * GROUPS;
const FEAT: usize = STOCH + DETER;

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

fn line(bench: &str, variant: &str, times: &[f64]) {
    let mut v = times.to_vec();
    v.sort_by(f64::total_cmp);
    let all: Vec<String> = times.iter().map(|x| format!("{x:.2}")).collect();
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    println!(
        "{{\"fw\":\"reverie\",\"bench\":\"{bench}\",\"variant\":\"{variant}\",\"threads\":\"{threads}\",\"median_ms\":{:.3},\"min_ms\":{:.3},\"reps\":{},\"all_ms\":[{}],\"peak_rss_mb\":{:.0}}}",
        v[v.len() / 2],
        v[0],
        v.len(),
        all.join(","),
        peak_rss_mb()
    );
}

/// A named host tensor.
struct In {
    name: &'static str,
    shape: Vec<i64>,
    data: Vec<f32>,
}

fn views(v: &[In]) -> Vec<(&str, TensorRef<'_>)> {
    v.iter()
        .map(|i| {
            (
                i.name,
                TensorRef {
                    shape: &i.shape,
                    data: TensorData::F32(&i.data),
                },
            )
        })
        .collect()
}

/// `[rows, FEAT]` features: a one-hot class per stoch group, then deter in (-1, 1).
fn feat(rng: &mut Rng, rows: usize) -> Vec<f32> {
    let mut v = vec![0f32; rows * FEAT];
    for r in v.chunks_mut(FEAT) {
        for g in 0..GROUPS {
            r[g * CLASSES + rng.below(CLASSES as u64) as usize] = 1.0;
        }
        for x in &mut r[STOCH..] {
            *x = rng.normal().tanh();
        }
    }
    v
}

/// `rows` sequences of `t` steps, each sequence with one context from the plugin.
fn contexts(ex: &mut Explorer, rows: usize, t: usize) -> Vec<f32> {
    let mut v = Vec::new();
    for _ in 0..rows {
        let c = ex.sample_context().unwrap();
        for _ in 0..t {
            v.extend_from_slice(&c);
        }
    }
    v
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let only: Vec<String> = args
        .iter()
        .position(|a| a == "--only")
        .and_then(|i| args.get(i + 1))
        .map_or(ALL.iter().map(|s| s.to_string()).collect(), |s| {
            s.split(',').map(str::to_string).collect()
        });
    let (b, t) = (arg(&args, "--batch", 50), arg(&args, "--seq", 50));
    let (n, h) = (arg(&args, "--starts", 2500), arg(&args, "--steps", 16));
    let (reps, warm) = (arg(&args, "--reps", 3), arg(&args, "--warmup", 1));
    let registry = Registry::discover_default().expect("plugin registry");
    let dims = RvExplorerDims {
        struct_size: 0,
        obs_channels: 3,
        obs_height: 64,
        obs_width: 64,
        obs_state_dim: 0,
        feat_dim: FEAT as u32,
        deter_dim: DETER as u32,
        stoch_dim: STOCH as u32,
        embed_dim: EMBED as u32,
        action_dim: ACTION as u32,
        seed: 0,
        device: RV_DEVICE_CPU,
        device_ordinal: 0,
    };
    let sh = |r: usize, s: usize, rest: &[usize]| -> Vec<i64> {
        let mut v = vec![r as i64, s as i64];
        v.extend(rest.iter().map(|&x| x as i64));
        v
    };
    for name in &only {
        let mut rng = Rng::new(1);
        let t0 = Instant::now();
        let mut ex = registry
            .explorer(&format!("org.reverie.explorer.{name}"), "", dims)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let create_s = t0.elapsed().as_secs_f64();
        let k = ex.context_dim();
        // The replayed batch and the world-model outputs, then the imagined states.
        let mut train: Vec<In> = Vec::new();
        let mut imag: Vec<In> = Vec::new();
        let desc = ex.descriptor().clone();
        for input in &desc.inputs {
            let (name, shape, data): (&'static str, _, _) = match input.as_str() {
                "feat" => ("feat", sh(b, t, &[FEAT]), feat(&mut rng, b * t)),
                "kl" => (
                    "kl",
                    sh(b, t, &[]),
                    rng.normal_vec(b * t)
                        .iter()
                        .map(|x| 3.0 * x.abs())
                        .collect(),
                ),
                "embed" => ("embed", sh(b, t, &[EMBED]), rng.normal_vec(b * t * EMBED)),
                "action" => (
                    "action",
                    sh(b, t, &[ACTION]),
                    rng.uniform_vec(b * t * ACTION, -1.0, 1.0),
                ),
                "obs" => (
                    "obs",
                    sh(b, t, &[3, 64, 64]),
                    rng.uniform_vec(b * t * 3 * 64 * 64, -0.5, 0.5),
                ),
                "context" => ("context", sh(b, t, &[k]), contexts(&mut ex, b, t)),
                "deter" => ("deter", sh(b, t, &[DETER]), {
                    rng.normal_vec(b * t * DETER)
                        .iter()
                        .map(|x| x.tanh())
                        .collect()
                }),
                other => panic!("{name}: no bench input for `{other}`"),
            };
            train.push(In { name, shape, data });
            let im = match input.as_str() {
                "feat" => Some(("feat", sh(n, h, &[FEAT]), feat(&mut rng, n * h))),
                "deter" => Some(("deter", sh(n, h, &[DETER]), {
                    rng.normal_vec(n * h * DETER)
                        .iter()
                        .map(|x| x.tanh())
                        .collect()
                })),
                "action" => Some(("action", sh(n, h, &[ACTION]), {
                    let mut a = rng.uniform_vec(n * h * ACTION, -1.0, 1.0);
                    for s in 0..n {
                        a[s * h * ACTION..(s * h + 1) * ACTION].fill(0.0);
                    }
                    a
                })),
                "context" => Some(("context", sh(n, h, &[k]), contexts(&mut ex, n, h))),
                _ => None,
            };
            if let Some((name, shape, data)) = im {
                imag.push(In { name, shape, data });
            }
        }
        let f = desc.flags;
        let relabels = f & reverie_sdk::RV_CAP_RELABEL != 0 && f & reverie_sdk::RV_CAP_REWARD == 0;
        let rewards = f & reverie_sdk::RV_CAP_REWARD != 0;
        let vjp = f & reverie_sdk::RV_CAP_REWARD_VJP != 0;
        let grad: Vec<f32> = rng.normal_vec(n * h);
        let mut calls: Vec<(&str, Vec<f64>)> = vec![("train", vec![])];
        if relabels {
            calls.push(("relabel", vec![]));
        }
        if rewards {
            calls.push(("reward", vec![]));
        }
        if vjp {
            calls.push(("reward_vjp", vec![]));
        }
        let mut total = Vec::new();
        for i in 0..warm + reps {
            let mut sum = 0.0;
            for (call, times) in calls.iter_mut() {
                let t0 = Instant::now();
                match *call {
                    "train" => {
                        std::hint::black_box(ex.train(&views(&train)).unwrap());
                    }
                    "relabel" => {
                        std::hint::black_box(ex.relabel(&views(&train), b, t).unwrap());
                    }
                    "reward" => {
                        std::hint::black_box(ex.reward(&views(&imag), n, h).unwrap());
                    }
                    _ => {
                        std::hint::black_box(
                            ex.reward_vjp(&views(&imag), &grad, n, h, &["feat"])
                                .unwrap(),
                        );
                    }
                }
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                sum += ms;
                if i >= warm {
                    times.push(ms);
                }
            }
            if i >= warm {
                total.push(sum);
            }
        }
        for (call, times) in &calls {
            let variant = if matches!(*call, "train" | "relabel") {
                format!("b{b}_t{t}")
            } else {
                format!("n{n}_t{h}")
            };
            line(&format!("{name}_{call}"), &variant, times);
        }
        line(
            &format!("{name}_total"),
            &format!("b{b}_t{t}_n{n}_t{h}"),
            &total,
        );
        eprintln!("{name}: created in {create_s:.2} s");
    }
}
