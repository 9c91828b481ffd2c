//! The fast kernels (reverie_nn::kernels) leave training results unchanged: the world-model loss
//! and every parameter gradient on the PyTorch fixtures (pixels and state), and the actor-critic
//! losses and gradients, computed once through the kernels and once through candle's reference
//! ops, agree with each other and with PyTorch. One test function, because the switch is
//! process-wide.

mod common;

use std::collections::HashMap;

use candle_core::{backprop::GradStore, Tensor};
use common::{rel_err, Fixture};
use reverie::model::State;
use reverie_nn::kernels;

/// Fixture tolerances (reference_fixtures.rs) and the kernels-vs-reference tolerance.
const TORCH_TOL: f32 = 1e-4;
const PATH_TOL: f32 = 1e-4;

/// (loss, gradients by parameter name) of one fixture's world model or actor-critic.
fn run(name: &str, fast: bool) -> (Vec<f32>, HashMap<String, Tensor>) {
    kernels::set_enabled(fast);
    let fx = Fixture::load(name);
    let t = &fx.t;
    let mut agent = fx.agent();
    let mut nz = fx.noise();
    let mut grads: Vec<(String, GradStore)> = Vec::new();
    let losses = if name.starts_with("wm") {
        let (loss, _, m) = agent.wm.loss(&fx.batch(), &mut nz).unwrap();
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
        let t = Fixture::load(name).t;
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
            let e = rel_err(g, &gr[p]);
            assert!(e <= PATH_TOL, "{name} grad {p}: kernels vs candle {e:.2e}");
            let e = rel_err(g, &t[&format!("grad.{p}")]);
            assert!(e <= TORCH_TOL, "{name} grad {p}: kernels vs torch {e:.2e}");
        }
    }
    kernels::set_enabled(true);
}
