//! The fast kernels (reverie_nn::kernels) leave training results unchanged: the world-model loss
//! and every parameter gradient on the PyTorch fixtures (pixels and state), and the actor-critic
//! losses and gradients, computed once through the kernels and once through candle's reference
//! ops, agree with each other and with PyTorch. One test function, because the switch is
//! process-wide.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{backprop::GradStore, Device, Tensor};
use reverie::model::{Batch, ObsSpace, State};
use reverie::train::dreamer::{AgentConfig, Dreamer};
use reverie_nn::{kernels, GivenNoise, Rng};

/// Fixture tolerances (reference_fixtures.rs) and the kernels-vs-reference tolerance.
const TORCH_TOL: f32 = 1e-4;
const PATH_TOL: f32 = 1e-4;

fn load(name: &str) -> (HashMap<String, Tensor>, HashMap<String, String>) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    let bytes = std::fs::read(&path).unwrap();
    let (_, md) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = md.metadata().clone().unwrap_or_default();
    let t = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    (t, meta)
}

fn agent(t: &HashMap<String, Tensor>, meta: &HashMap<String, String>) -> Dreamer {
    let cfg: AgentConfig = serde_json::from_str(&meta["config"]).unwrap();
    let obs: ObsSpace = serde_json::from_str(&meta["obs_space"]).unwrap();
    let a: usize = meta["action_dim"].parse().unwrap();
    let agent = Dreamer::new(&cfg, &obs, a, &mut Rng::new(0), &Device::Cpu).unwrap();
    agent.store.load_from(t, "w.").unwrap();
    agent
}

fn noise(t: &HashMap<String, Tensor>) -> GivenNoise {
    let mut v = Vec::new();
    while let Some(x) = t.get(&format!("noise.{}", v.len())) {
        v.push(x.clone());
    }
    GivenNoise::new(v)
}

fn rel(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).unwrap().sqr().unwrap().sum_all().unwrap();
    let n = b
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let d = d.to_scalar::<f32>().unwrap().sqrt();
    if n == 0.0 {
        d
    } else {
        d / n.sqrt()
    }
}

/// (loss, gradients by parameter name) of one fixture's world model or actor-critic.
fn run(name: &str, fast: bool) -> (Vec<f32>, HashMap<String, Tensor>) {
    kernels::set_enabled(fast);
    let (t, meta) = load(name);
    let mut agent = agent(&t, &meta);
    let mut nz = noise(&t);
    let mut grads: Vec<(String, GradStore)> = Vec::new();
    let losses = if name.starts_with("wm") {
        let batch = Batch {
            obs: t["in.obs"].clone(),
            action: t["in.action"].clone(),
            reward: t["in.reward"].clone(),
            is_first: t["in.is_first"].clone(),
        };
        let (loss, _, m) = agent.wm.loss(&batch, &mut nz).unwrap();
        grads.push(("".into(), loss.backward().unwrap()));
        vec![m.loss, m.kl_loss, m.obs_loss, m.reward_loss]
    } else {
        let start = State {
            stoch: t["in.stoch"].clone(),
            deter: t["in.deter"].clone(),
        };
        let (al, cl, info, _) = agent.ac_losses(&start, &mut nz).unwrap();
        grads.push(("actor.".into(), al.backward().unwrap()));
        grads.push(("critic.".into(), cl.backward().unwrap()));
        vec![info.actor_loss, info.critic_loss]
    };
    let mut out = HashMap::new();
    for (k, _) in t.iter().filter(|(k, _)| k.starts_with("grad.")) {
        let p = &k["grad.".len()..];
        let var = agent.store.get(p).unwrap();
        let g = grads
            .iter()
            .rev()
            .find(|(pre, _)| p.starts_with(pre.as_str()))
            .and_then(|(_, g)| g.get(var.as_tensor()))
            .unwrap_or_else(|| panic!("{name}: {p} has no gradient (fast = {fast})"));
        out.insert(p.to_string(), g.clone());
    }
    (losses, out)
}

#[test]
fn kernels_leave_losses_and_gradients_unchanged() {
    for name in [
        "wm_pixels.safetensors",
        "wm_state.safetensors",
        "ac.safetensors",
    ] {
        let (t, _) = load(name);
        let (lf, gf) = run(name, true);
        let (lr, gr) = run(name, false);
        for (a, b) in lf.iter().zip(&lr) {
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                "{name}: loss {a} (kernels) vs {b} (candle ops)"
            );
        }
        assert!(!gf.is_empty());
        for (p, g) in &gf {
            let e = rel(g, &gr[p]);
            assert!(e <= PATH_TOL, "{name} grad {p}: kernels vs candle {e:.2e}");
            let e = rel(g, &t[&format!("grad.{p}")]);
            assert!(e <= TORCH_TOL, "{name} grad {p}: kernels vs torch {e:.2e}");
        }
    }
    kernels::set_enabled(true);
}
