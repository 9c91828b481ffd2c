//! Replay sampling at the reference shapes beside URLB/DreamerV2's in-memory numpy replay
//! (`scripts/bench_replay.py`, started here and driven over a pipe so the two sides alternate
//! rounds in the same run).
//!
//!     cargo bench -p reverie --bench replay -- --rounds 15 --reps 5 --episodes 200
//!
//! Each side fills its own replay with `--episodes` synthetic 500-step episodes per variant
//! (pixels 64×64×3 u8 or a 24-float state; 6 actions, reward, discount) under
//! /tmp/replaybench-<pid>-<ns> (removed at the end). Ours: `Replay::sample` (uniform episode,
//! uniform start, `pread` of each window) plus `batch_tensors`, the trainer's conversion to model
//! tensors (frames HWC u8 → CHW f32 in [−0.5, 0.5]). Theirs: episodes loaded from .npz files into
//! numpy arrays, the same picks, `np.stack`, frames to f32. Times are medians over rounds × reps.
//! Also prints each side's resident memory (ours keeps an index; theirs every frame).
//!
//! Needs numpy in .venv-bench (`python3 -m venv .venv-bench && .venv-bench/bin/pip install numpy`)
//! or `PYTHON=<python with numpy>`; without it only our side is timed. Neither side runs parallel
//! code here; the caller's RAYON_NUM_THREADS is passed on as OMP/OPENBLAS_NUM_THREADS.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Instant;

use candle_core::Device;
use reverie::model::ObsSpace;
use reverie::replay::{Episode, Replay, ReplaySpec};
use reverie::train::obs::batch_tensors;
use reverie_nn::Rng;
use serde_json::Value;

const STEPS: usize = 500;
const ACTIONS: usize = 6;
const LENGTH: usize = 50;

fn arg(args: &[String], k: &str, d: usize) -> usize {
    args.iter()
        .position(|a| a == k)
        .and_then(|i| args.get(i + 1))
        .map_or(d, |v| v.parse().expect("number"))
}

fn status_mb(key: &str) -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with(key))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

/// Synthetic episode `e` (the same pattern as the Python side's, laid out HWC).
fn episode(spec: &ReplaySpec, e: usize) -> Episode {
    let base: Vec<u8> = (0..spec.pixel_len()).map(|i| (i % 251) as u8).collect();
    let mut ep = Episode::default();
    let mut frame = vec![0u8; spec.pixel_len()];
    for t in 0..=STEPS {
        for (f, b) in frame.iter_mut().zip(&base) {
            *f = b.wrapping_add((t + e) as u8);
        }
        let state: Vec<f32> = (0..spec.state_dim).map(|i| (i + t) as f32 * 0.01).collect();
        let action: Vec<f32> = (0..ACTIONS)
            .map(|i| if t == 0 { 0.0 } else { ((t + i) as f32).sin() })
            .collect();
        ep.push(&frame, &state, &action, 0.001 * t as f32, 1.0, &[]);
    }
    ep
}

struct Variant {
    name: &'static str,
    space: ObsSpace,
    replay: Replay,
}

fn fill(dir: &Path, name: &'static str, space: ObsSpace, episodes: usize) -> Variant {
    let spec = match space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => ReplaySpec {
            pixels: (height, width, channels),
            state_dim: 0,
            action_dim: ACTIONS,
            context_dim: 0,
        },
        ObsSpace::State { dim } => ReplaySpec {
            pixels: (0, 0, 0),
            state_dim: dim,
            action_dim: ACTIONS,
            context_dim: 0,
        },
    };
    let mut replay = Replay::open(&dir.join(name), spec, usize::MAX, LENGTH).unwrap();
    for e in 0..episodes {
        replay.add_episode(&episode(&spec, e)).unwrap();
    }
    Variant {
        name,
        space,
        replay,
    }
}

/// The numpy side: a child process answering one line per request.
struct Numpy {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Numpy {
    fn start(root: &Path, dir: &Path, episodes: usize, threads: &str) -> Option<(Numpy, Value)> {
        let py = std::env::var_os("PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".venv-bench/bin/python"));
        let mut child = Command::new(&py)
            .arg(root.join("scripts/bench_replay.py"))
            .arg("--dir")
            .arg(dir)
            .args(["--episodes", &episodes.to_string()])
            .args(["--steps", &STEPS.to_string()])
            .env("OMP_NUM_THREADS", threads)
            .env("OPENBLAS_NUM_THREADS", threads)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| eprintln!("{}: {e}; numpy columns stay empty", py.display()))
            .ok()?;
        let stdin = child.stdin.take()?;
        let stdout = BufReader::new(child.stdout.take()?);
        let mut np = Numpy {
            child,
            stdin,
            stdout,
        };
        let ready = np.read()?;
        Some((np, ready))
    }

    fn read(&mut self) -> Option<Value> {
        let mut line = String::new();
        self.stdout.read_line(&mut line).ok()?;
        serde_json::from_str(&line).ok()
    }

    fn run(&mut self, variant: &str, batch: usize, reps: usize) -> Value {
        writeln!(self.stdin, "{variant} {batch} {LENGTH} {reps}").unwrap();
        self.read().expect("bench_replay.py answered nothing")
    }
}

impl Drop for Numpy {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Removes the scratch folder however the bench ends.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[derive(Default)]
struct Times {
    ours_sample: Vec<f64>,
    ours_total: Vec<f64>,
    np_stack: Vec<f64>,
    np_total: Vec<f64>,
}

fn ms_list(v: &Value, key: &str) -> Vec<f64> {
    v[key]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default()
}

fn main() {
    // As `reverie train` does (REVERIE_TUNE_MALLOC=0 opts out there and here).
    if std::env::var_os("REVERIE_TUNE_MALLOC").is_none_or(|v| v != "0") {
        reverie_nn::kernels::tune_allocator();
    }
    let args: Vec<String> = std::env::args().collect();
    let episodes = arg(&args, "--episodes", 200);
    let (rounds, reps) = (arg(&args, "--rounds", 15), arg(&args, "--reps", 5));
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let scratch = Scratch(PathBuf::from(format!(
        "/tmp/replaybench-{}-{nanos}",
        std::process::id()
    )));
    println!("load average before: {}", loadavg());
    let t0 = Instant::now();
    let pixels = ObsSpace::Pixels {
        height: 64,
        width: 64,
        channels: 3,
    };
    let variants = [
        fill(&scratch.0, "pixels", pixels, episodes),
        fill(&scratch.0, "state", ObsSpace::State { dim: 24 }, episodes),
    ];
    println!(
        "ours: {} episodes, {} steps per variant, written in {:.1} s; RSS {:.0} MB",
        variants[0].replay.num_episodes(),
        variants[0].replay.num_steps(),
        t0.elapsed().as_secs_f64(),
        status_mb("VmRSS:")
    );
    let mut numpy = Numpy::start(&root, &scratch.0.join("npz"), episodes, &threads);
    if let Some((_, ready)) = &numpy {
        println!(
            "numpy: saved and loaded in {:.1} s; RSS {:.0} MB",
            ready["load_s"].as_f64().unwrap_or(f64::NAN),
            ready["rss_mb"].as_f64().unwrap_or(f64::NAN)
        );
    }
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    let cases: Vec<(usize, usize)> = (0..2).flat_map(|v| [(v, 16), (v, 50)]).collect();
    let mut times: Vec<Times> = cases.iter().map(|_| Times::default()).collect();
    let mut np_mem = (f64::NAN, f64::NAN);
    // Round 0 warms up both sides (page cache, allocator) and is not recorded.
    for round in 0..=rounds {
        for (c, &(v, batch)) in cases.iter().enumerate() {
            let var = &variants[v];
            let ours = |times: &mut Times, rng: &mut Rng| {
                for _ in 0..reps {
                    let s = Instant::now();
                    let raw = var.replay.sample(rng, batch, LENGTH).unwrap();
                    let m = Instant::now();
                    let b = batch_tensors(&raw, &var.space, ACTIONS, &dev).unwrap();
                    let e = Instant::now();
                    std::hint::black_box(b);
                    if round > 0 {
                        times.ours_sample.push((m - s).as_secs_f64() * 1e3);
                        times.ours_total.push((e - s).as_secs_f64() * 1e3);
                    }
                }
            };
            // Alternate which side goes first.
            if round % 2 == 0 {
                ours(&mut times[c], &mut rng);
            }
            if let Some((np, _)) = numpy.as_mut() {
                let r = np.run(var.name, batch, reps);
                if round > 0 {
                    times[c].np_stack.extend(ms_list(&r, "stack_ms"));
                    times[c].np_total.extend(ms_list(&r, "total_ms"));
                }
                np_mem = (
                    r["rss_mb"].as_f64().unwrap_or(f64::NAN),
                    r["hwm_mb"].as_f64().unwrap_or(f64::NAN),
                );
            }
            if round % 2 == 1 {
                ours(&mut times[c], &mut rng);
            }
        }
    }
    println!("load average after: {}", loadavg());
    println!(
        "threads {threads}; {rounds} rounds × {reps} reps; medians in ms; ratio = numpy total / ours total"
    );
    println!("| observation | batch × length | ours sample | ours + batch_tensors | numpy stack | numpy + to f32 | ratio |");
    println!("|---|---|---|---|---|---|---|");
    let f = |v: &[f64]| {
        if v.is_empty() {
            "-".to_string()
        } else {
            format!("{:.2}", median(v))
        }
    };
    for (c, &(v, batch)) in cases.iter().enumerate() {
        let t = &times[c];
        let ratio = if t.np_total.is_empty() {
            "-".to_string()
        } else {
            format!("{:.2}×", median(&t.np_total) / median(&t.ours_total))
        };
        println!(
            "| {} | {batch} × {LENGTH} | {} | {} | {} | {} | {ratio} |",
            variants[v].name,
            f(&t.ours_sample),
            f(&t.ours_total),
            f(&t.np_stack),
            f(&t.np_total)
        );
    }
    println!(
        "resident memory: ours RSS {:.0} MB (peak {:.0} MB); numpy RSS {:.0} MB (peak {:.0} MB)",
        status_mb("VmRSS:"),
        status_mb("VmHWM:"),
        np_mem.0,
        np_mem.1
    );
}
