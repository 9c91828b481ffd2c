//! Compute estimates of a plan from measured per-update times.
//!
//! A run's cost is its update count — (frames − seed frames) / frames per update, from the
//! preset with the run's `--set` overrides and, for a fine-tune, the protocol's numbers — times
//! the wall seconds one update costs at its preset, stage and planner. That figure includes
//! everything a run does between two updates (env steps, acting or planning, evaluation,
//! checkpoints), so it is measured from whole runs: first from the study's own finished rows
//! (their wall time over their updates), else from [`MEASURED`].

use anyhow::Result;

use super::matrix::{Plan, Run, Stage};
use super::results::Row;
use crate::train::Config;

/// One measured figure: wall seconds per update of whole runs on this project's 2-vCPU AMD EPYC
/// (Zen 3, AVX2) machine, at `threads` threads.
pub struct Measured {
    pub preset: &'static str,
    pub stage: Stage,
    /// `actor`, or `planner` for a run that plans every step (Dyna-MPC, MPPI).
    pub acting: &'static str,
    pub threads: usize,
    pub s_per_update: f64,
    /// Where it was measured.
    pub source: &'static str,
}

/// The measured figures (docs/results, BENCHMARKS.md).
pub const MEASURED: &[Measured] = &[
    Measured {
        preset: "cpu",
        stage: Stage::Finetune,
        acting: "actor",
        threads: 2,
        s_per_update: 2.63,
        source: "walker_stand from pixels, 100k frames: 25,210 s / 9,600 updates (docs/results/dreamer run 3)",
    },
    Measured {
        preset: "cpu-state",
        stage: Stage::Pretrain,
        acting: "actor",
        threads: 1,
        s_per_update: 1.45,
        source: "LBS pre-training on walker, 10k frames: 868 s / 600 updates (docs/results/finetune)",
    },
    Measured {
        preset: "cpu-state",
        stage: Stage::Finetune,
        acting: "actor",
        threads: 1,
        s_per_update: 0.81,
        source: "walker_stand from states, 100k frames: 7,817 s / 9,600 updates (docs/results/dreamer)",
    },
    Measured {
        preset: "cpu-state",
        stage: Stage::Finetune,
        acting: "planner",
        threads: 1,
        s_per_update: 2.50,
        source: "walker_stand fine-tune with Dyna-MPC 4 × 256, 10k frames: 1,501 s / 600 updates (docs/results/finetune)",
    },
    Measured {
        preset: "urlb-pixels",
        stage: Stage::Finetune,
        acting: "actor",
        threads: 1,
        s_per_update: 38.9,
        source: "reference shapes, one world-model (24.98 s) and one actor-critic (13.95 s) update at batch 50 × 50 (BENCHMARKS.md)",
    },
    Measured {
        preset: "urlb-pixels",
        stage: Stage::Finetune,
        acting: "planner",
        threads: 1,
        s_per_update: 38.9 + 5.0 * 4.812,
        source: "the updates above plus 5 Dyna-MPC steps per update at 4.812 s each (BENCHMARKS.md step latency)",
    },
];

/// The acting kind of a planner name.
fn acting(planner: &str) -> &'static str {
    if planner == "actor" || planner.is_empty() {
        "actor"
    } else {
        "planner"
    }
}

/// The updates a run makes.
pub fn updates(plan: &Plan, run: &Run) -> Result<u64> {
    let cfg = Config::preset(&plan.matrix.preset)?;
    let cfg = match run.stage {
        Stage::Pretrain => super::pretrain_config(cfg, &run.cell.explorer),
        Stage::Finetune => super::finetune_config(cfg, &super::Finetune::default()),
    };
    let sets: Vec<String> = run
        .args
        .windows(2)
        .filter(|w| w[0] == "--set")
        .map(|w| w[1].clone())
        .collect();
    let t = cfg.with_overrides(&sets)?.train;
    Ok(run.frames.saturating_sub(t.num_seed_frames) / t.train_every_frames.max(1))
}

/// Seconds per update for a run: the study's own finished runs of its stage and acting kind,
/// else the measured figure of its preset (the pre-training figure of a preset without one
/// borrows its fine-tuning actor figure), with where it came from.
pub fn seconds_per_update(plan: &Plan, run: &Run, rows: &[Row]) -> Option<(f64, String)> {
    let kind = acting(&run.cell.planner);
    let (wall, n) = rows
        .iter()
        .filter(|r| r.stage == run.stage.name() && acting(&r.cell.planner) == kind && r.updates > 0)
        .fold((0.0, 0u64), |(w, n), r| (w + r.wall_s, n + r.updates));
    if n > 0 {
        return Some((
            wall / n as f64,
            format!("this study's finished {} runs", run.stage.name()),
        ));
    }
    let preset = plan.matrix.preset.as_str();
    let find = |stage: Stage, kind: &str| {
        MEASURED
            .iter()
            .find(|m| m.preset == preset && m.stage == stage && m.acting == kind)
    };
    let (m, borrowed) = match find(run.stage, kind) {
        Some(m) => (m, false),
        None => (
            find(Stage::Finetune, kind).or_else(|| find(Stage::Finetune, "actor"))?,
            true,
        ),
    };
    let note = if borrowed {
        " (borrowed: no figure for this stage)"
    } else {
        ""
    };
    Some((
        m.s_per_update,
        format!("{} thread(s): {}{note}", m.threads, m.source),
    ))
}

/// The plan's estimate: per run (updates, seconds or `None` without a figure).
pub fn estimate(plan: &Plan, rows: &[Row]) -> Result<Vec<(u64, Option<f64>)>> {
    plan.runs
        .iter()
        .map(|r| {
            let u = updates(plan, r)?;
            Ok((
                u,
                seconds_per_update(plan, r, rows).map(|(s, _)| s * u as f64),
            ))
        })
        .collect()
}

/// Wall time of the plan with `jobs` runs at a time, as `run_local` schedules it (the first ready
/// run in plan order whenever a worker is free; a fine-tune ready once its pre-training ended), from
/// each run's seconds (`None` counts as 0).
pub fn makespan(plan: &Plan, seconds: &[Option<f64>], jobs: usize) -> f64 {
    let mut ends: std::collections::HashMap<&str, f64> = Default::default();
    let mut free = vec![0.0f64; jobs.max(1)];
    let mut todo: Vec<usize> = (0..plan.runs.len()).collect();
    while !todo.is_empty() {
        // The worker free first takes the first run whose pre-training ended by then, or waits
        // for the earliest pre-training to end.
        let (w, &at) = free
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .expect("a worker");
        let ready_at = |i: usize| match &plan.runs[i].needs {
            None => Some(0.0),
            Some((p, _)) => ends.get(p.as_str()).copied(),
        };
        let pick = todo
            .iter()
            .position(|&i| ready_at(i).is_some_and(|t| t <= at))
            .or_else(|| {
                (0..todo.len())
                    .filter(|&k| ready_at(todo[k]).is_some())
                    .min_by(|&a, &b| {
                        ready_at(todo[a])
                            .unwrap()
                            .total_cmp(&ready_at(todo[b]).unwrap())
                    })
            });
        // A plan lists every pre-training before the fine-tunes that need it.
        let k = pick.expect("a run of the plan is ready or waits for a scheduled one");
        let i = todo.remove(k);
        let start = at.max(ready_at(i).unwrap_or(at));
        let end = start + seconds[i].unwrap_or(0.0);
        ends.insert(&plan.runs[i].id, end);
        free[w] = end;
    }
    ends.values().copied().fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::matrix::Matrix;

    #[test]
    fn updates_follow_the_preset_the_protocol_and_the_overrides() {
        let m = Matrix::parse(
            r#"
            preset = "cpu-state"
            tasks = ["walker_stand"]
            explorers = ["lbs"]
            snapshots = [50000]
            seeds = [1]
            finetune_frames = 40000
            finetune_set = ["train.train_every_frames=20"]
            [[conditions]]
            name = "snap"
            [[conditions]]
            name = "mpc"
            planner = "dyna_mpc"
            "#,
        )
        .unwrap();
        let plan = m.expand().unwrap();
        let u: Vec<u64> = plan
            .runs
            .iter()
            .map(|r| updates(&plan, r).unwrap())
            .collect();
        // Pre-training: (50,000 − 4,000) / 10; fine-tunes: (40,000 − 4,000) / 20.
        assert_eq!(u, vec![4600, 1800, 1800]);
        let est = estimate(&plan, &[]).unwrap();
        assert_eq!(est[0].1, Some(4600.0 * 1.45));
        assert_eq!(est[1].1, Some(1800.0 * 0.81));
        assert_eq!(est[2].1, Some(1800.0 * 2.50));
        // A finished fine-tune of the study replaces the measured figure for its kind only.
        let row = Row {
            id: plan.runs[1].id.clone(),
            stage: "finetune".into(),
            cell: plan.runs[1].cell.clone(),
            spec: String::new(),
            config_hash: String::new(),
            frames: 40_000,
            updates: 1800,
            evals: vec![],
            wall_s: 3600.0,
        };
        let est = estimate(&plan, &[row]).unwrap();
        assert_eq!(est[1].1, Some(3600.0));
        assert_eq!(est[2].1, Some(1800.0 * 2.50));
        // Two at a time: the pre-training first (4600 × 1.45 = 6670 s) beside nothing else that
        // is ready, then both fine-tunes side by side.
        let est = estimate(&plan, &[]).unwrap();
        let secs: Vec<Option<f64>> = est.iter().map(|e| e.1).collect();
        let one = makespan(&plan, &secs, 1);
        assert!((one - (6670.0 + 1458.0 + 4500.0)).abs() < 1e-6, "{one}");
        let two = makespan(&plan, &secs, 2);
        assert!((two - (6670.0 + 4500.0)).abs() < 1e-6, "{two}");
        // No figure for the tiny preset.
        let mut tiny = plan.clone();
        tiny.matrix.preset = "tiny".into();
        assert!(seconds_per_update(&tiny, &tiny.runs[0], &[]).is_none());
    }
}
