//! Dyna-MPC against the PyTorch twin of reference notes §10 (scripts/planner_fixtures.py): the same
//! random numbers replayed through the core's `PlannerNoise` hook, a quadratic toy return, three calls
//! (cold eval, warm explore, cold eval after reset). Every iteration's elite set, the drawn elite,
//! the action and the final mean and std must equal the twin's.

use std::path::Path;

use reverie_planner_common::{Cem, CemConfig, PlanModel, PlannerNoise};
use reverie_sdk::{PlannerSpec, PluginResult};
use serde_json::Value;

struct Replay {
    normals: Vec<f32>,
    at: usize,
    uniform: Option<f64>,
}

impl PlannerNoise for Replay {
    fn normals(&mut self, out: &mut [f32]) {
        let end = self.at + out.len();
        assert!(
            end <= self.normals.len(),
            "the planner drew more normals than the twin"
        );
        out.copy_from_slice(&self.normals[self.at..end]);
        self.at = end;
    }
    fn uniform(&mut self) -> f64 {
        self.uniform
            .take()
            .expect("the planner drew a second uniform")
    }
}

/// The twin's toy: -scale Σ |a - target|², each policy trajectory its own.
struct Quadratic {
    a: usize,
    target: Vec<f32>,
    scale: f32,
    policy: Vec<f32>,
}

impl PlanModel for Quadratic {
    fn action_dim(&self) -> usize {
        self.a
    }
    fn evaluate(
        &mut self,
        actions: &[f32],
        n: usize,
        h: usize,
        returns: &mut [f32],
    ) -> PluginResult<()> {
        assert_eq!(actions.len(), n * h * self.a);
        for (r, seq) in returns.iter_mut().zip(actions.chunks_exact(h * self.a)) {
            let d: f32 = seq
                .iter()
                .zip(&self.target)
                .map(|(x, t)| (x - t) * (x - t))
                .sum();
            *r = -self.scale * d;
        }
        Ok(())
    }
    fn policy_rollout(
        &mut self,
        n: usize,
        h: usize,
        sample: bool,
        actions: &mut [f32],
    ) -> PluginResult<()> {
        assert!(sample, "Dyna-MPC's proposals are sampled from the policy");
        assert_eq!(actions.len(), n * h * self.a);
        actions.copy_from_slice(&self.policy);
        Ok(())
    }
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn matches_the_pytorch_twin() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dyna_mpc.json");
    let fx: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    for case in fx["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let c = &case["config"];
        let u = |k: &str| c[k].as_u64().unwrap() as usize;
        let f = |k: &str| c[k].as_f64().unwrap() as f32;
        let cfg = CemConfig {
            iterations: u("iterations"),
            samples: u("samples"),
            mixture_coef: c["mixture_coef"].as_f64().unwrap(),
            elites: u("elites"),
            temperature: f("temperature"),
            momentum: f("momentum"),
            min_std: f("min_std"),
            max_std: f("max_std"),
            init_std: f("init_std"),
            horizon: u("horizon"),
        };
        let a = case["action_dim"].as_u64().unwrap() as usize;
        let spec = PlannerSpec {
            action_dim: a,
            action_low: f32s(&case["low"]),
            action_high: f32s(&case["high"]),
            seed: 0,
        };
        let mut model = Quadratic {
            a,
            target: f32s(&case["target"]),
            scale: case["scale"].as_f64().unwrap() as f32,
            policy: f32s(&case["policy"]),
        };
        let mut cem = Cem::new("dyna-mpc", cfg, &spec).unwrap();
        cem.set_trace(true);
        let mut worst = 0f32;
        for (i, call) in case["calls"].as_array().unwrap().iter().enumerate() {
            if call["reset"].as_bool().unwrap() {
                cem.reset();
            }
            let explore = call["explore"].as_bool().unwrap();
            let mut noise = Replay {
                normals: f32s(&call["normals"]),
                at: 0,
                uniform: Some(call["uniform"].as_f64().unwrap()),
            };
            let mut action = vec![0f32; a];
            cem.plan_with(&mut model, &mut noise, explore, &mut action)
                .unwrap();
            assert_eq!(
                noise.at,
                noise.normals.len(),
                "{name} call {i}: normals left over"
            );
            assert!(noise.uniform.is_none());
            let t = cem.trace().unwrap();
            assert_eq!(t.warm, !call["reset"].as_bool().unwrap(), "{name} call {i}");
            let want: Vec<Vec<usize>> = call["elites"]
                .as_array()
                .unwrap()
                .iter()
                .map(usizes)
                .collect();
            // The elite sets in topk order (no ties in this fixture).
            assert_eq!(t.elites, want, "{name} call {i}: elites");
            assert_eq!(
                t.chosen,
                call["chosen"].as_u64().unwrap() as usize,
                "{name} call {i}: drawn elite"
            );
            let d_action = max_diff(&action, &f32s(&call["action"]));
            let d_mean = max_diff(&t.mean, &f32s(&call["mean"]));
            let d_std = max_diff(&t.std, &f32s(&call["std"]));
            assert!(
                d_action < 1e-5,
                "{name} call {i}: action {action:?} vs {:?}",
                call["action"]
            );
            assert!(
                d_mean < 1e-5 && d_std < 1e-5,
                "{name} call {i}: mean {d_mean}, std {d_std}"
            );
            worst = worst.max(d_action).max(d_mean).max(d_std);
        }
        eprintln!("{name}: largest difference to the twin {worst:e}");
    }
}
