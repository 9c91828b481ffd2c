//! Checks the candle world model and actor-critic against the PyTorch reference in
//! `scripts/torch_fixtures.py` (committed fixtures under `tests/fixtures/`).
//!
//! Tolerances (both sides compute in f32): scalar losses to a relative error of 1e-5, tensors
//! and gradients to a relative L2 error ‖candle − torch‖ / ‖torch‖ of 1e-4 per tensor.
//! `REVERIE_TEST_DEVICE=cuda` (a `--features reverie/cuda` build) runs the same checks on a GPU.

mod common;

use candle_core::{Tensor, Var};
use common::{rel_err, Fixture};
use reverie::behavior::{lambda_return, Actor};
use reverie::model::{kl_balance, State};
use reverie::train::dreamer::AgentConfig;
use reverie_nn::dist::onehot_st;
use reverie_nn::{ParamStore, Rng, Vb};

const LOSS_TOL: f32 = 1e-5;
const TENSOR_TOL: f32 = 1e-4;

fn assert_close(what: &str, got: &Tensor, want: &Tensor) {
    let e = rel_err(got, want);
    assert!(
        e <= TENSOR_TOL,
        "{what}: relative error {e:.3e} > {TENSOR_TOL:e}"
    );
}

fn assert_scalar(what: &str, got: f32, want: f32) {
    let e = (got - want).abs() / want.abs().max(1e-6);
    assert!(
        e <= LOSS_TOL,
        "{what}: {got} vs torch {want} (relative {e:.3e})"
    );
}

fn world_model(name: &str) {
    let fx = Fixture::load(name);
    let agent = fx.agent();
    let batch = fx.batch();
    let mut noise = fx.noise();
    let (loss, out, m) = agent.wm.loss(&batch, &mut noise).unwrap();
    assert_eq!(
        noise.remaining(),
        0,
        "noise draws differ from the reference"
    );
    assert_scalar("loss", m.loss, fx.scalar("out.loss"));
    assert_scalar("kl_loss", m.kl_loss, fx.scalar("out.kl_loss"));
    assert_scalar("obs_loss", m.obs_loss, fx.scalar("out.obs_loss"));
    assert_scalar("reward_loss", m.reward_loss, fx.scalar("out.reward_loss"));
    assert_scalar("model_kl", m.model_kl, fx.scalar("out.model_kl"));
    assert_close("feat", &out.feat, fx.get("out.feat"));
    let grads = loss.backward().unwrap();
    let mut checked = 0;
    for (k, want) in &fx.t {
        let Some(p) = k.strip_prefix("grad.") else {
            continue;
        };
        let var = agent.store.get(p).unwrap_or_else(|| panic!("no param {p}"));
        let got = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{p}: no gradient"));
        assert_close(&format!("grad {p}"), got, want);
        checked += 1;
    }
    assert_eq!(checked, agent.model_opt.vars().len());
}

/// Our bf16 path (`*_autocast` fixtures: config precision "bf16") against PyTorch's
/// autocast-bf16 on the same weights, inputs and noise. The two round at different places
/// (autocast keeps its products' outputs and the elementwise ops between them in bf16, reverie
/// keeps them in f32), so each quantity may differ from autocast by about as much as autocast
/// differs from f32: at most twice that (the f32 fixture's value) plus 1e-3.
fn bf16_tracks_autocast(what: &str, got: &Tensor, autocast: &Tensor, fp32: &Tensor) {
    let (e, scale) = (rel_err(got, autocast), rel_err(autocast, fp32));
    assert!(
        e <= 2.0 * scale + 1e-3,
        "{what}: relative error {e:.3e} from torch autocast, which is {scale:.3e} from f32"
    );
}

fn world_model_bf16(name: &str) {
    let (fx, f32fx) = (
        Fixture::load(&format!("{name}_autocast.safetensors")),
        Fixture::load(&format!("{name}.safetensors")),
    );
    let agent = fx.agent();
    assert_eq!(agent.cfg.precision, reverie_nn::Precision::Bf16);
    let (loss, out, m) = agent.wm.loss(&fx.batch(), &mut fx.noise()).unwrap();
    for (k, got) in [
        ("loss", m.loss),
        ("kl_loss", m.kl_loss),
        ("obs_loss", m.obs_loss),
        ("reward_loss", m.reward_loss),
        ("model_kl", m.model_kl),
    ] {
        let (a, f) = (fx.get(&format!("out.{k}")), f32fx.get(&format!("out.{k}")));
        bf16_tracks_autocast(k, &Tensor::new(&[got], a.device()).unwrap(), a, f);
    }
    bf16_tracks_autocast("feat", &out.feat, fx.get("out.feat"), f32fx.get("out.feat"));
    let grads = loss.backward().unwrap();
    let mut checked = 0;
    for (k, want) in &fx.t {
        let Some(p) = k.strip_prefix("grad.") else {
            continue;
        };
        let got = grads.get(agent.store.get(p).unwrap().as_tensor()).unwrap();
        bf16_tracks_autocast(&format!("grad {p}"), got, want, f32fx.get(k));
        checked += 1;
    }
    assert_eq!(checked, agent.model_opt.vars().len());
}

#[test]
fn world_model_pixels_bf16_matches_torch_autocast() {
    world_model_bf16("wm_pixels");
}

#[test]
fn world_model_state_bf16_matches_torch_autocast() {
    world_model_bf16("wm_state");
}

#[test]
fn actor_critic_bf16_matches_torch_autocast() {
    let (fx, f32fx) = (
        Fixture::load("ac_autocast.safetensors"),
        Fixture::load("ac.safetensors"),
    );
    let mut agent = fx.agent();
    assert_eq!(agent.cfg.precision, reverie_nn::Precision::Bf16);
    let start = State {
        stoch: fx.get("in.stoch").clone(),
        deter: fx.get("in.deter").clone(),
    };
    let (actor_loss, critic_loss, _, imag) = agent.ac_losses(&start, &mut fx.noise()).unwrap();
    let t = |k: &str| (fx.get(k), f32fx.get(k));
    let (a, f) = t("out.feat");
    bf16_tracks_autocast("imagined feat", &imag.feat().unwrap(), a, f);
    for (k, got) in [("actor_loss", &actor_loss), ("critic_loss", &critic_loss)] {
        let (a, f) = t(&format!("out.{k}"));
        bf16_tracks_autocast(k, &got.reshape(1).unwrap(), a, f);
    }
    let (ga, gc) = (
        actor_loss.backward().unwrap(),
        critic_loss.backward().unwrap(),
    );
    for (k, want) in &fx.t {
        let Some(p) = k.strip_prefix("grad.") else {
            continue;
        };
        let g = if p.starts_with("actor.") { &ga } else { &gc };
        let got = g.get(agent.store.get(p).unwrap().as_tensor()).unwrap();
        bf16_tracks_autocast(&format!("grad {p}"), got, want, f32fx.get(k));
    }
}

#[test]
fn world_model_pixels_matches_torch() {
    world_model("wm_pixels.safetensors");
}

#[test]
fn world_model_state_matches_torch() {
    world_model("wm_state.safetensors");
}

#[test]
fn actor_critic_matches_torch() {
    let fx = Fixture::load("ac.safetensors");
    let mut agent = fx.agent();
    let start = State {
        stoch: fx.get("in.stoch").clone(),
        deter: fx.get("in.deter").clone(),
    };
    let mut noise = fx.noise();
    let (actor_loss, critic_loss, info, imag) = agent.ac_losses(&start, &mut noise).unwrap();
    assert_eq!(noise.remaining(), 0);
    assert_close("imagined feat", &imag.feat().unwrap(), fx.get("out.feat"));
    assert_scalar("actor_loss", info.actor_loss, fx.scalar("out.actor_loss"));
    assert_scalar(
        "critic_loss",
        info.critic_loss,
        fx.scalar("out.critic_loss"),
    );
    let want_ret = fx
        .get("out.target")
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_scalar("mean lambda-return", info.return_mean, want_ret);
    let ga = actor_loss.backward().unwrap();
    let gc = critic_loss.backward().unwrap();
    let mut checked = 0;
    for (k, want) in &fx.t {
        let Some(p) = k.strip_prefix("grad.") else {
            continue;
        };
        let var = agent.store.get(p).unwrap();
        let g = if p.starts_with("actor.") { &ga } else { &gc };
        let got = g
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{p}: no grad"));
        assert_close(&format!("grad {p}"), got, want);
        checked += 1;
    }
    assert_eq!(
        checked,
        agent.actor_opt.vars().len() + agent.critic_opt.vars().len()
    );
    // The frozen world model, reward head and slow critic get no gradient from the actor loss.
    for (name, var) in agent.store.vars() {
        if !name.starts_with("actor.") {
            assert!(
                ga.get(var.as_tensor()).is_none(),
                "{name} got an actor gradient"
            );
        }
    }
}

#[test]
fn lambda_return_matches_torch() {
    let fx = Fixture::load("parts.safetensors");
    let got = lambda_return(fx.get("lam.reward"), fx.get("lam.value"), 0.99, 0.95).unwrap();
    assert_close("lambda return", &got, fx.get("lam.out"));
}

#[test]
fn kl_balance_matches_torch_above_and_below_free_nats() {
    let fx = Fixture::load("parts.safetensors");
    let cfg: AgentConfig = serde_json::from_str(&fx.meta["config"]).unwrap();
    for case in ["above", "below"] {
        let post = Var::from_tensor(fx.get(&format!("kl_{case}.post"))).unwrap();
        let prior = Var::from_tensor(fx.get(&format!("kl_{case}.prior"))).unwrap();
        let (loss, lhs) = kl_balance(post.as_tensor(), prior.as_tensor(), &cfg.model.kl).unwrap();
        assert_scalar(
            &format!("kl {case}"),
            loss.to_scalar::<f32>().unwrap(),
            fx.scalar(&format!("kl_{case}.loss")),
        );
        assert_close(
            &format!("kl {case} lhs"),
            &lhs,
            fx.get(&format!("kl_{case}.lhs")),
        );
        let g = loss.backward().unwrap();
        for (v, n) in [(&post, "post"), (&prior, "prior")] {
            let want = fx.get(&format!("kl_{case}.grad_{n}"));
            match g.get(v.as_tensor()) {
                Some(got) => assert_close(&format!("kl {case} grad {n}"), got, want),
                // Below the free nats the loss is constant: torch's gradient is exactly zero.
                None => assert_eq!(
                    want.abs()
                        .unwrap()
                        .max_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap(),
                    0.0
                ),
            }
        }
    }
    // The "below" case really is below (zero gradient), the "above" one is not.
    let below = fx
        .get("kl_below.grad_post")
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    let above = fx
        .get("kl_above.grad_post")
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert_eq!(below.to_scalar::<f32>().unwrap(), 0.0);
    assert!(above.to_scalar::<f32>().unwrap() > 0.0);
}

#[test]
fn truncated_normal_actor_matches_torch() {
    let fx = Fixture::load("parts.safetensors");
    let cfg: AgentConfig = serde_json::from_str(&fx.meta["config"]).unwrap();
    let dev = common::device();
    let mut store = ParamStore::new();
    let feat = fx.get("actor.feat").clone();
    let a: usize = fx.meta["action_dim"].parse().unwrap();
    let mut rng = Rng::new(0);
    let actor = Actor::new(
        &mut Vb::trainable(&mut store, &mut rng, &dev).pp("actor"),
        feat.dim(1).unwrap(),
        a,
        &cfg.behavior,
    )
    .unwrap();
    store.load_from(&fx.t, "actor.w.").unwrap();
    let d = actor.dist(&feat).unwrap();
    let x = d.sample(fx.get("actor.eps")).unwrap();
    let lp = d.log_prob(&x.detach()).unwrap();
    let ent = d.entropy().unwrap();
    assert_close("mean", &d.mean, fx.get("actor.mean"));
    assert_close("std", &d.std, fx.get("actor.std"));
    assert_close("sample", &x, fx.get("actor.sample"));
    assert_close("log_prob", &lp, fx.get("actor.log_prob"));
    assert_close("entropy", &ent, fx.get("actor.entropy"));
    let clamped = x.abs().unwrap().ge(0.9999f32).unwrap();
    let n_clamped = clamped
        .to_dtype(candle_core::DType::F32)
        .unwrap()
        .sum_all()
        .unwrap();
    assert!(
        n_clamped.to_scalar::<f32>().unwrap() > 0.0,
        "fixture should exercise the clamp"
    );
    let obj = (((&x * fx.get("actor.wts")).unwrap().sum_all().unwrap() + lp.sum_all().unwrap())
        .unwrap()
        + ent.sum_all().unwrap())
    .unwrap();
    let g = obj.backward().unwrap();
    for (name, var) in store.vars() {
        let want = fx.get(&format!("actor.grad.{name}"));
        assert_close(
            &format!("grad {name}"),
            g.get(var.as_tensor()).unwrap(),
            want,
        );
    }
}

#[test]
fn straight_through_sampler_matches_torch() {
    let fx = Fixture::load("parts.safetensors");
    let logits = Var::from_tensor(fx.get("st.logits")).unwrap();
    let s = onehot_st(logits.as_tensor(), fx.get("st.u")).unwrap();
    assert_close("st sample", &s, fx.get("st.sample"));
    let g = (s * fx.get("st.w"))
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert_close(
        "st grad",
        g.get(logits.as_tensor()).unwrap(),
        fx.get("st.grad"),
    );
}
