//! Step latency of the step API (`reverie::Agent`) per planner, at a preset's shapes on walker
//! frames (64×64×3, 6 actions), beside its PyTorch twin `scripts/bench_agent.py` (same shapes;
//! `scripts/bench_agent.sh` interleaves the two and prints the table).
//!
//!     cargo bench -p reverie --bench agent -- --preset cpu --planners actor,dyna_mpc --steps 30
//!
//! The checkpoint is the preset's model at initialisation, written as `reverie train` writes one
//! (latency does not depend on what the weights learned). Each step feeds a fresh random frame
//! (seeded). Lines (JSON, the keys of the other benches): `agent_step` per planner with p50/p99;
//! `agent_step_budget` for dyna-mpc under `--budget` ms (p99 / budget reported); `agent_batch`:
//! one `step_batch` of `--batch` slots vs as many single steps, actor, per environment-step.
//! Threads: set RAYON_NUM_THREADS and CANDLE_NUM_THREADS in the caller.

use std::time::Instant;

use candle_core::Device;
use reverie::model::ObsSpace;
use reverie::train::dreamer::Dreamer;
use reverie::train::Config;
use reverie::{Agent, AgentOptions, Observation};
use reverie_nn::Rng;

const FRAME: usize = 64 * 64 * 3;
const ACTIONS: usize = 6;

fn arg<'a>(args: &'a [String], k: &str, d: &'a str) -> &'a str {
    args.iter()
        .position(|a| a == k)
        .and_then(|i| args.get(i + 1))
        .map_or(d, |v| v.as_str())
}

fn pct(v: &[f64], p: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn line(bench: &str, variant: &str, ms: &[f64], extra: &str) {
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    let all: Vec<String> = ms.iter().map(|x| format!("{x:.2}")).collect();
    println!(
        "{{\"fw\":\"reverie\",\"bench\":\"{bench}\",\"variant\":\"{variant}\",\"threads\":\"{threads}\",\"median_ms\":{:.3},\"p99_ms\":{:.3},\"min_ms\":{:.3},\"reps\":{},\"all_ms\":[{}]{extra}}}",
        pct(ms, 0.5),
        pct(ms, 0.99),
        pct(ms, 0.0),
        ms.len(),
        all.join(",")
    );
}

/// The preset's model at initialisation as a walker checkpoint in `dir`.
fn checkpoint(preset: &str, dir: &std::path::Path) -> std::path::PathBuf {
    let mut cfg = Config::preset(preset).expect("preset");
    cfg.env.id = "dmc:walker_run".into();
    let space = ObsSpace::Pixels {
        height: 64,
        width: 64,
        channels: 3,
    };
    let agent =
        Dreamer::new(&cfg.agent, &space, ACTIONS, &mut Rng::new(0), &Device::Cpu).expect("model");
    let part = reverie::checkpoint::agent_part(
        agent.parameters().unwrap(),
        &cfg,
        &space,
        ACTIONS,
        "org.reverie.env.dmc",
        0,
    )
    .unwrap();
    let file = dir.join(reverie::checkpoint::AGENT_FILE);
    reverie::checkpoint::save(&file, &part.tensors, part.metadata).unwrap();
    file
}

fn frames(n: usize, seed: u64) -> Vec<u8> {
    let mut rng = Rng::new(seed);
    (0..n * FRAME)
        .map(|_| (rng.uniform() * 255.0) as u8)
        .collect()
}

/// `steps` timed steps after `warmup`, each on its own frame; per-step ms.
fn time_steps(agent: &mut Agent, steps: usize, warmup: usize) -> Vec<f64> {
    let batch = agent.spec().batch;
    let obs = frames((steps + warmup) * batch, 1);
    let mut ms = Vec::with_capacity(steps);
    for (i, f) in obs.chunks_exact(FRAME * batch).enumerate() {
        let t = Instant::now();
        let a = agent.step_batch(Observation::Pixels(f)).expect("step");
        std::hint::black_box(a);
        if i >= warmup {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    ms
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let preset = arg(&args, "--preset", "cpu").to_string();
    let steps: usize = arg(&args, "--steps", "30").parse().unwrap();
    let warmup: usize = arg(&args, "--warmup", "2").parse().unwrap();
    let batch: usize = arg(&args, "--batch", "8").parse().unwrap();
    let budget: f64 = arg(&args, "--budget", "0").parse().unwrap();
    let planners = arg(&args, "--planners", "actor,dyna_mpc,mppi").to_string();
    let dir = tempfile::tempdir().unwrap();
    let file = checkpoint(&preset, dir.path());
    let open = |planner: &str, batch: usize, budget_ms: Option<f64>| {
        Agent::open(
            &file,
            AgentOptions {
                planner: Some(planner.into()),
                batch,
                budget_ms,
                ..Default::default()
            },
        )
        .expect("open")
    };
    for p in planners.split(',').filter(|p| !p.is_empty()) {
        let n = if p == "actor" { steps * 10 } else { steps };
        let ms = time_steps(&mut open(p, 1, None), n, warmup);
        line("agent_step", &format!("{preset}_{p}"), &ms, "");
    }
    if budget > 0.0 {
        let ms = time_steps(&mut open("dyna_mpc", 1, Some(budget)), steps, warmup);
        let extra = format!(
            ",\"budget_ms\":{budget},\"p99_over_budget\":{:.3}",
            pct(&ms, 0.99) / budget
        );
        line(
            "agent_step_budget",
            &format!("{preset}_dyna_mpc"),
            &ms,
            &extra,
        );
    }
    if batch > 1 {
        let single = time_steps(&mut open("actor", 1, None), steps * batch, warmup);
        let many = time_steps(&mut open("actor", batch, None), steps, warmup);
        let per_env: Vec<f64> = many.iter().map(|t| t / batch as f64).collect();
        line(
            "agent_batch",
            &format!("{preset}_actor_single"),
            &single,
            "",
        );
        line(
            "agent_batch",
            &format!("{preset}_actor_batch{batch}_per_env"),
            &per_env,
            "",
        );
    }
}
