//! The env benchmark: agent steps per second of this plugin beside dm_control 1.0.50, measured in
//! the same run on the same machine with the same settings, interleaved (Rust, Python, Rust, ...)
//! and reported as medians, with the render time split out.
//!
//! `cargo bench -p reverie-env-dmc --bench env_step [-- --reps N]`
//! needs the `.venv-dmc` of `scripts/record_dmc_fixture.py` (mujoco==3.17.0 dm-control==1.0.50).
//!
//! An agent step is `action_repeat` (2) control steps with one uniform random action, the summed
//! task reward, the state observation (state rows) or one 64×64 frame (pixel rows), and a reset at
//! the time limit. Rust renders into a host buffer; Python calls `physics.render`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use reverie_env_dmc::{DmcConfig, DmcEnv, ObsOut, RenderMode};

struct Case {
    task: &'static str,
    pixels: u32,
    fast: bool,
    /// Give dm_control an image-sized offscreen buffer too (it defaults to 640×480).
    py_small: bool,
    steps: usize,
}

fn lcg(s: &mut u64) -> f32 {
    *s = s
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
}

/// (agent steps/s, render ms per agent step).
fn out<'a>(pixels: bool, px: &'a mut [u8], st: &'a mut [f32]) -> ObsOut<'a> {
    if pixels {
        ObsOut {
            pixels: Some(px),
            state: None,
        }
    } else {
        ObsOut {
            pixels: None,
            state: Some(st),
        }
    }
}

fn run_rust(c: &Case) -> (f64, f64) {
    let mut env = DmcEnv::new(DmcConfig {
        task: c.task.into(),
        image_size: c.pixels,
        state: c.pixels == 0,
        render: if c.fast {
            RenderMode::Fast
        } else {
            RenderMode::Default
        },
        ..DmcConfig::default()
    })
    .expect("env");
    let nu = env.action_dim();
    let mut seed = 1u64;
    let actions: Vec<f32> = (0..c.steps * nu).map(|_| lcg(&mut seed)).collect();
    let mut state = vec![0f32; env.state_dim()];
    let mut px = vec![0u8; (c.pixels * c.pixels * 3) as usize];
    let pixels = c.pixels > 0;
    env.reset(out(pixels, &mut px, &mut state)).expect("reset");
    env.render_time = std::time::Duration::ZERO;
    let t0 = Instant::now();
    let mut render_at_reset = std::time::Duration::ZERO;
    for a in actions.chunks(nu) {
        let r = env.step(a, out(pixels, &mut px, &mut state)).expect("step");
        if r.is_last {
            let before = env.render_time;
            env.reset(out(pixels, &mut px, &mut state)).expect("reset");
            render_at_reset += env.render_time - before;
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    let render = (env.render_time - render_at_reset).as_secs_f64();
    (c.steps as f64 / dt, 1e3 * render / c.steps as f64)
}

fn run_python(root: &Path, c: &Case) -> Option<(f64, f64)> {
    let py = root.join(".venv-dmc/bin/python");
    let mut cmd = Command::new(&py);
    cmd.arg(root.join("scripts/bench_dmc.py"))
        .args(["--task", c.task, "--steps", &c.steps.to_string()])
        .args(["--pixels", &c.pixels.to_string()]);
    if c.fast {
        cmd.arg("--fast");
    }
    if c.py_small {
        cmd.arg("--small-offscreen");
    }
    let out = cmd.output().ok()?;
    if !out.status.success() {
        eprintln!("python failed: {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last()?;
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    Some((v["steps_per_s"].as_f64()?, v["render_ms"].as_f64()?))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn main() {
    let mut reps = 3usize;
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--reps") {
        reps = args[i + 1].parse().expect("--reps N");
    }
    let filter = args
        .iter()
        .position(|a| a == "--filter")
        .map(|i| args[i + 1].clone());
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../..");
    let have_py = root.join(".venv-dmc/bin/python").exists();
    if !have_py {
        eprintln!(
            "no .venv-dmc: dm_control columns will be empty (see scripts/record_dmc_fixture.py)"
        );
    }
    let case = |task, pixels, fast, py_small, steps| Case {
        task,
        pixels,
        fast,
        py_small,
        steps,
    };
    let cases = [
        case("walker_walk", 0, false, false, 2000),
        case("quadruped_walk", 0, false, false, 2000),
        case("walker_walk", 64, false, false, 150),
        case("quadruped_walk", 64, false, false, 150),
        case("walker_walk", 64, false, true, 150),
        case("quadruped_walk", 64, false, true, 150),
        case("walker_walk", 64, true, false, 1000),
        case("quadruped_walk", 64, true, false, 1000),
        // Jaco: 125-step episodes, each reset solving IK and settling the brick (both sides).
        case("jaco_reach_top_left", 0, false, false, 500),
        case("jaco_reach_top_left", 64, false, false, 150),
        case("jaco_reach_top_left", 64, false, true, 150),
        case("jaco_reach_top_left", 64, true, false, 500),
    ];
    println!("load average before: {}", loadavg());
    println!(
        "| task | obs | Rust agent steps/s | dm_control agent steps/s | ratio | Rust render ms | dm_control render ms |"
    );
    println!("|---|---|---|---|---|---|---|");
    for c in &cases {
        let label = format!(
            "{} {}",
            c.task,
            match (c.pixels, c.fast) {
                (0, _) => "state",
                (_, false) => "default",
                (_, true) => "fast",
            }
        );
        if filter.as_ref().is_some_and(|f| !label.contains(f.as_str())) {
            continue;
        }
        let (mut rs, mut rr, mut ps, mut pr) = (vec![], vec![], vec![], vec![]);
        for _ in 0..reps {
            let (s, r) = run_rust(c);
            rs.push(s);
            rr.push(r);
            if have_py {
                if let Some((s, r)) = run_python(&root, c) {
                    ps.push(s);
                    pr.push(r);
                }
            }
        }
        let obs = match (c.pixels, c.fast) {
            (0, _) => "state".to_string(),
            (n, false) if c.py_small => {
                format!(
                    "pixels {n}x{n}, default look; dm_control also with a {n}x{n} offscreen buffer"
                )
            }
            (n, false) => format!("pixels {n}x{n}, default look"),
            (n, true) => format!("pixels {n}x{n}, fast render"),
        };
        let (rs, rr) = (median(&mut rs), median(&mut rr));
        let (py_s, py_r, ratio) = if ps.is_empty() {
            ("-".into(), "-".into(), "-".into())
        } else {
            let (s, r) = (median(&mut ps), median(&mut pr));
            (
                format!("{s:.0}"),
                format!("{r:.2}"),
                format!("{:.2}x", rs / s),
            )
        };
        let rr = if c.pixels > 0 {
            format!("{rr:.2}")
        } else {
            "-".into()
        };
        let py_r = if c.pixels > 0 { py_r } else { "-".into() };
        println!(
            "| {} | {obs} | {rs:.0} | {py_s} | {ratio} | {rr} | {py_r} |",
            c.task
        );
    }
    println!(
        "load average after: {} ({reps} interleaved repetitions, medians)",
        loadavg()
    );
    frame_difference();
}

/// How far fast-render frames are from default ones, over the first 100 agent steps.
fn frame_difference() {
    for task in ["walker_walk", "quadruped_walk", "jaco_reach_top_left"] {
        let make = |mode| {
            DmcEnv::new(DmcConfig {
                task: task.into(),
                seed: 3,
                render: mode,
                ..DmcConfig::default()
            })
            .expect("env")
        };
        let (mut a, mut b) = (make(RenderMode::Default), make(RenderMode::Fast));
        let (mut pa, mut pb) = (vec![0u8; 64 * 64 * 3], vec![0u8; 64 * 64 * 3]);
        let (mut mad, mut mse, mut n) = (0.0f64, 0.0f64, 0usize);
        let mut seed = 9u64;
        a.reset(ObsOut {
            pixels: Some(&mut pa),
            state: None,
        })
        .expect("reset");
        b.reset(ObsOut {
            pixels: Some(&mut pb),
            state: None,
        })
        .expect("reset");
        for _ in 0..100 {
            let act: Vec<f32> = (0..a.action_dim()).map(|_| lcg(&mut seed)).collect();
            a.step(
                &act,
                ObsOut {
                    pixels: Some(&mut pa),
                    state: None,
                },
            )
            .expect("step");
            b.step(
                &act,
                ObsOut {
                    pixels: Some(&mut pb),
                    state: None,
                },
            )
            .expect("step");
            for (x, y) in pa.iter().zip(&pb) {
                let d = *x as f64 - *y as f64;
                mad += d.abs();
                mse += d * d;
                n += 1;
            }
        }
        let psnr = 10.0 * (255.0f64 * 255.0 / (mse / n as f64)).log10();
        println!(
            "fast vs default frames, {task}: mean |d| {:.2} of 255, PSNR {psnr:.1} dB",
            mad / n as f64
        );
    }
}
