//! The kernels leave *training* unchanged, not only one gradient: 30 consecutive full updates
//! (world model, actor, critic, slow-critic copy) from the same weights, batch and random
//! stream, once through the kernels and once through candle's reference ops, give the same
//! loss curves and the same final weights within float rounding. One test function, because the
//! switch is process-wide.

mod common;

use candle_core::Tensor;
use common::{rel_err, Fixture};
use reverie_nn::{kernels, Rng};

const UPDATES: usize = 30;
/// Relative tolerance on losses and weights after 30 updates (measured: 2.8e-7 and 1.3e-7).
const TOL: f64 = 1e-5;

/// Per-update (model, actor, critic) losses and the final weights.
fn train(fast: bool) -> (Vec<[f32; 3]>, Vec<(String, Tensor)>) {
    kernels::set_enabled(fast);
    let fx = Fixture::load("wm_state.safetensors");
    let mut cfg = fx.config();
    // Learning rates raised so that 30 updates move the weights far (and any divergence grows).
    cfg.model.opt.lr = 3e-3;
    cfg.behavior.actor_opt.lr = 1e-3;
    cfg.behavior.critic_opt.lr = 1e-3;
    let mut agent = fx.agent_with(&cfg, &mut Rng::new(3));
    let batch = fx.batch();
    let mut rng = Rng::new(11);
    let losses = (0..UPDATES)
        .map(|_| {
            let m = agent.update(&batch, &mut rng).unwrap();
            assert!(m.missing_grads.is_empty(), "{:?}", m.missing_grads);
            [m.model_loss, m.actor_loss, m.critic_loss]
        })
        .collect();
    (losses, agent.store.to_tensors().unwrap())
}

#[test]
fn kernels_leave_thirty_updates_unchanged() {
    let (lf, wf) = train(true);
    let (lr, wr) = train(false);
    kernels::set_enabled(true);
    let mut worst_loss = 0.0f64;
    for (i, (f, r)) in lf.iter().zip(&lr).enumerate() {
        for (k, name) in ["model", "actor", "critic"].iter().enumerate() {
            let e = ((f[k] - r[k]).abs() / r[k].abs().max(1.0)) as f64;
            worst_loss = worst_loss.max(e);
            assert!(
                e <= TOL,
                "update {i} {name} loss: {} (kernels) vs {} (candle ops)",
                f[k],
                r[k]
            );
        }
    }
    // The losses must actually move, or agreement would prove nothing.
    assert!(
        lr[UPDATES - 1][0] < 0.9 * lr[0][0],
        "model loss {} -> {}",
        lr[0][0],
        lr[UPDATES - 1][0]
    );
    let mut worst_w = (0.0f64, String::new());
    for ((name, f), (_, r)) in wf.iter().zip(&wr) {
        let e = rel_err(f, r) as f64;
        if e > worst_w.0 {
            worst_w = (e, name.clone());
        }
    }
    eprintln!("after {UPDATES} updates: worst loss rel diff {worst_loss:.2e}, worst weight rel diff {:.2e} ({})", worst_w.0, worst_w.1);
    assert!(
        worst_w.0 <= TOL,
        "weights {} differ by {:.2e}",
        worst_w.1,
        worst_w.0
    );
}
