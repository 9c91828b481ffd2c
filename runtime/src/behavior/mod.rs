//! Behaviour learning in imagination (reference notes §6): truncated-normal actor, critic with a
//! slow (hard-copied) target, imagination from every posterior state, λ-returns, dynamics backprop.

use candle_core::{Result, Tensor, D};
use reverie_nn::dist::{unit_normal_log_prob, TruncNormal};
use reverie_nn::layers::sigmoid;
use reverie_nn::{AdamConfig, Linear, Mlp, Noise, ScanLinear, ScanMlp, Vb};
use serde::{Deserialize, Serialize};

use crate::model::{MlpConfig, State, WorldModel};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RewardNormConfig {
    pub momentum: f64,
    pub scale: f64,
    pub eps: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BehaviorConfig {
    pub actor: MlpConfig,
    pub critic: MlpConfig,
    pub actor_min_std: f64,
    /// Entropy bonus η (Dreamer on the task reward: 1e-4).
    pub actor_ent: f64,
    pub imag_horizon: usize,
    pub discount: f64,
    pub discount_lambda: f64,
    /// Slow critic: hard copy every this many updates (fraction 1), including update 0 (Q17).
    pub slow_target_update: u64,
    /// Reward normalisation (momentum 1.0 = off; exploration agents use 0.95).
    pub reward_norm: RewardNormConfig,
    #[serde(deserialize_with = "behavior_opt")]
    pub actor_opt: AdamConfig,
    #[serde(deserialize_with = "behavior_opt")]
    pub critic_opt: AdamConfig,
    /// Size of the policy context (a skill) the actor and critic also see; set from the
    /// explorer (DIAYN 50, APS 5), 0 without one.
    pub context_dim: usize,
    /// The critic predicts successor features ψ (`context_dim` outputs), its value is ψ·context
    /// and it learns by squared error (APS); set from the explorer.
    pub successor_features: bool,
}

/// A partial `actor_opt` / `critic_opt` table keeps the behaviour's defaults (lr 8e-5) for the
/// keys it leaves out, not `AdamConfig`'s (lr 3e-4, the world model's).
fn behavior_opt<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<AdamConfig, D::Error> {
    use serde::de::Error;
    let given = toml::Table::deserialize(d)?;
    let mut table =
        toml::Table::try_from(BehaviorConfig::default().actor_opt).map_err(D::Error::custom)?;
    table.extend(given);
    toml::Value::Table(table)
        .try_into()
        .map_err(D::Error::custom)
}

impl Default for RewardNormConfig {
    fn default() -> Self {
        RewardNormConfig {
            momentum: 1.0,
            scale: 1.0,
            eps: 1e-8,
        }
    }
}

impl Default for BehaviorConfig {
    fn default() -> Self {
        BehaviorConfig {
            actor: MlpConfig::default(),
            critic: MlpConfig::default(),
            actor_min_std: 0.1,
            actor_ent: 1e-4,
            imag_horizon: 15,
            discount: 0.99,
            discount_lambda: 0.95,
            slow_target_update: 100,
            reward_norm: RewardNormConfig::default(),
            actor_opt: AdamConfig::with_lr(8e-5),
            critic_opt: AdamConfig::with_lr(8e-5),
            context_dim: 0,
            successor_features: false,
        }
    }
}

/// Actor: MLP → mean head and std head; μ = tanh(out), σ = 2·sigmoid(s/2) + min_std.
pub struct Actor {
    pub mlp: Mlp,
    pub mean: Linear,
    pub std: Linear,
    pub min_std: f64,
}

impl Actor {
    /// Parameters `l{i}.*`, `mean.*`, `std.*` under the builder's prefix.
    pub fn new(vb: &mut Vb, feat: usize, action_dim: usize, cfg: &BehaviorConfig) -> Result<Self> {
        let mlp = Mlp::new(vb, feat, cfg.actor.units, cfg.actor.layers, None)?;
        let mean = Linear::new(&mut vb.pp("mean"), cfg.actor.units, action_dim, true)?;
        let std = Linear::new(&mut vb.pp("std"), cfg.actor.units, action_dim, true)?;
        Ok(Actor {
            mlp,
            mean,
            std,
            min_std: cfg.actor_min_std,
        })
    }

    pub fn dist(&self, feat: &Tensor) -> Result<TruncNormal> {
        self.steps().dist(feat)
    }

    /// The actor for the steps of one imagined rollout (weight gradients summed once).
    pub fn steps(&self) -> ActorSteps {
        ActorSteps {
            mlp: self.mlp.scan(),
            mean: self.mean.scan(),
            std: self.std.scan(),
            min_std: self.min_std,
        }
    }
}

/// An [`Actor`] applied at every step of a rollout (see `reverie_nn::ScanLinear`).
pub struct ActorSteps {
    mlp: ScanMlp,
    mean: ScanLinear,
    std: ScanLinear,
    min_std: f64,
}

impl ActorSteps {
    pub fn dist(&self, feat: &Tensor) -> Result<TruncNormal> {
        let h = self.mlp.hidden(feat)?;
        let mean = self.mean.forward(&h)?.tanh()?;
        let s = self.std.forward(&h)?;
        let std = (sigmoid(&s.affine(0.5, 0.0)?)?.affine(2.0, 0.0)? + self.min_std)?;
        Ok(TruncNormal::new(mean, std))
    }
}

/// λ-returns (reference notes §6.4): R_{H} = v_H; R_t = r_t + d·[(1−λ)·v_{t+1} + λ·R_{t+1}] for
/// t = H−1..0. `reward`, `value`: (H+1, N). Returns (H, N) for t = 0..H−1.
pub fn lambda_return(
    reward: &Tensor,
    value: &Tensor,
    discount: f64,
    lambda: f64,
) -> Result<Tensor> {
    let h = reward.dim(0)? - 1;
    let mut next = value.get(h)?;
    let mut out = Vec::with_capacity(h);
    for t in (0..h).rev() {
        let v1 = value.get(t + 1)?;
        let mix = ((v1 * (1.0 - lambda))? + (&next * lambda)?)?;
        let r = (reward.get(t)? + (mix * discount)?)?;
        out.push(r.clone());
        next = r;
    }
    out.reverse();
    Tensor::stack(&out, 0)
}

/// An imagined rollout: the states at t = 0..H (t = 0 is the start), which carry the dynamics'
/// gradients; the actor distributions at t = 0..H−1 and the actions taken.
pub struct Imagined {
    pub states: Vec<State>,
    pub dists: Vec<TruncNormal>,
    pub actions: Vec<Tensor>,
    /// (N, K): each start's policy context, constant along the rollout (skill agents).
    pub context: Option<Tensor>,
}

impl Imagined {
    /// The features [stoch, deter] the actor saw, (H+1, N, F), detached (for inspection; the
    /// losses never stack them).
    pub fn feat(&self) -> Result<Tensor> {
        let f: Vec<Tensor> = self
            .states
            .iter()
            .map(|s| Tensor::cat(&[s.stoch.detach(), s.deter.detach()], D::Minus1))
            .collect::<Result<_>>()?;
        Tensor::stack(&f, 0)
    }

    /// `head` (an MLP on the features to one output) at every step, (H+1, N). The heads run per
    /// step on [stoch, deter] (`Mlp::forward_cat`), so each step's gradient reaches its state
    /// directly: no stacked or concatenated features, whose backward would allocate and add
    /// (H+1)·N×F gradient buffers piece by piece.
    pub fn per_step(&self, head: &Mlp) -> Result<Tensor> {
        let v: Vec<Tensor> = self
            .states
            .iter()
            .map(|s| head.forward_cat(&s.stoch, &s.deter)?.squeeze(1))
            .collect::<Result<_>>()?;
        Tensor::stack(&v, 0)
    }

    /// A critic at every step, (H+1, N): on the features and the context when there is one,
    /// and with successor features the value ψ·context.
    pub fn values(&self, critic: &Mlp) -> Result<Tensor> {
        let v: Vec<Tensor> = self
            .states
            .iter()
            .map(|s| {
                value(
                    critic,
                    &s.stoch,
                    &self.with_context(&s.deter)?,
                    &self.context,
                )
            })
            .collect::<Result<_>>()?;
        Tensor::stack(&v, 0)
    }

    /// `x` (.., N, D) with the context appended (the second part of a behaviour head's input).
    pub fn with_context(&self, x: &Tensor) -> Result<Tensor> {
        match &self.context {
            None => Ok(x.clone()),
            Some(c) => {
                let c = c.broadcast_as(
                    x.dims()[..x.rank() - 1]
                        .iter()
                        .copied()
                        .chain([c.dim(1)?])
                        .collect::<Vec<_>>(),
                )?;
                Tensor::cat(&[x, &c.contiguous()?], D::Minus1)
            }
        }
    }
}

/// `mlp` (an actor's or critic's, input features ⊕ context) for one fixed context `c` (1, K):
/// the context columns of its first layer are folded into that layer's bias, so it takes the
/// features alone, and with `successor_features` its output ψ (K) becomes the value ψ·c (one
/// output). The host engines run a served skill agent's heads this way.
pub fn fold_context(mlp: &Mlp, c: &Tensor, successor_features: bool) -> Result<Mlp> {
    let k = c.dim(1)?;
    let fold_input = |l: &Linear| -> Result<Linear> {
        let inp = l.in_dim() - k;
        let cw = c.matmul(&l.w.narrow(0, inp, k)?)?.squeeze(0)?;
        Ok(Linear {
            w: l.w.narrow(0, 0, inp)?.contiguous()?,
            b: Some(match &l.b {
                Some(b) => (b + cw)?,
                None => cw,
            }),
            prec: l.prec,
        })
    };
    let mut m = mlp.clone();
    match (m.layers.first_mut(), m.out.as_mut()) {
        (Some(l), _) => *l = fold_input(l)?,
        (None, Some(o)) => *o = fold_input(o)?,
        (None, None) => {}
    }
    if let (true, Some(o)) = (successor_features, m.out.as_mut()) {
        let ct = c.t()?;
        let b = match &o.b {
            Some(b) => Some(b.unsqueeze(0)?.matmul(&ct)?.reshape(1)?),
            None => None,
        };
        *o = Linear {
            w: o.w.matmul(&ct)?,
            b,
            prec: o.prec,
        };
    }
    Ok(m)
}

/// A critic's value on (stoch, deter ⊕ context) inputs (.., N, ·): its single output, or with
/// successor features (as many outputs as the context) ψ·context.
fn value(critic: &Mlp, stoch: &Tensor, rest: &Tensor, context: &Option<Tensor>) -> Result<Tensor> {
    let out = critic.forward_cat(stoch, rest)?;
    match context {
        Some(c) if out.dim(D::Minus1)? > 1 => out.broadcast_mul(c)?.sum(D::Minus1),
        _ => out.squeeze(D::Minus1),
    }
}

/// Rolls the prior for `horizon` steps from `start` (detached) with actions sampled from the
/// actor on stop-gradient features (reference notes §6.2). `wm` should be a frozen view: gradients
/// then flow from the states through the dynamics into the actions and the actor only.
pub fn imagine(
    wm: &WorldModel,
    actor: &Actor,
    start: &State,
    context: Option<Tensor>,
    horizon: usize,
    noise: &mut dyn Noise,
) -> Result<Imagined> {
    let mut states = vec![start.detach()];
    let mut dists = Vec::with_capacity(horizon);
    let mut actions = Vec::with_capacity(horizon);
    let actor = actor.steps();
    for _ in 0..horizon {
        let prev = states.last().unwrap();
        let mut f = wm.rssm.state_feat(&prev.detach())?;
        if let Some(c) = &context {
            f = Tensor::cat(&[&f, c], D::Minus1)?;
        }
        let d = actor.dist(&f)?;
        let eps = noise.normal(d.mean.dims(), f.device())?;
        let a = d.sample(&eps)?;
        states.push(wm.rssm.img_step(prev, &a, noise, true)?);
        dists.push(d);
        actions.push(a);
    }
    Ok(Imagined {
        states,
        dists,
        actions,
        context,
    })
}

#[derive(Clone, Debug, Default)]
pub struct AcLosses {
    pub actor_loss: f32,
    pub critic_loss: f32,
    pub actor_ent: f32,
    pub reward_mean: f32,
    pub return_mean: f32,
    pub value_mean: f32,
    /// Mean reward before normalisation (set by the learner, which normalises).
    pub reward_raw_mean: f32,
}

/// w_t = Π_{i<t} d_i = γ^t (no discount head), (H+1, 1).
fn discount_weights(h: usize, cfg: &BehaviorConfig, dev: &candle_core::Device) -> Result<Tensor> {
    let w: Vec<f32> = (0..=h)
        .map(|t| cfg.discount.powi(t as i32) as f32)
        .collect();
    Tensor::from_vec(w, (h + 1, 1), dev)
}

/// The return part of the actor's loss, −mean_t w_t R_{t+1} over t = 0..H−2; `target` (H, N).
fn actor_return_loss(target: &Tensor, w: &Tensor) -> Result<Tensor> {
    let h = target.dim(0)?;
    target
        .narrow(0, 1, h - 1)?
        .broadcast_mul(&w.narrow(0, 0, h - 1)?)?
        .mean_all()?
        .neg()
}

/// dL_actor/dreward, (H+1, N): the actor's loss is linear in the rewards through the λ-return,
/// so this depends only on the discounts. With it, a reward computed outside the graph (an
/// explorer plugin) reaches the actor as Σ sg(dL/dr · dr/dfeat) · feat (see `train::explore`).
pub fn reward_grad(reward: &Tensor, slow_value: &Tensor, cfg: &BehaviorConfig) -> Result<Tensor> {
    let r = candle_core::Var::from_tensor(&reward.detach())?;
    let h = reward.dim(0)? - 1;
    let target = lambda_return(
        r.as_tensor(),
        &slow_value.detach(),
        cfg.discount,
        cfg.discount_lambda,
    )?;
    let w = discount_weights(h, cfg, reward.device())?;
    let grads = actor_return_loss(&target, &w)?.backward()?;
    match grads.get(r.as_tensor()) {
        Some(g) => Ok(g.clone()),
        None => r.as_tensor().zeros_like(),
    }
}

/// The actor and critic losses of reference notes §6.5 from an imagined rollout.
/// `reward` (H+1, N) already normalised; `slow_value` (H+1, N) from the slow critic.
/// Returns (actor loss, critic loss on detached features, targets).
pub fn ac_losses(
    critic: &Mlp,
    imag: &Imagined,
    reward: &Tensor,
    slow_value: &Tensor,
    cfg: &BehaviorConfig,
) -> Result<(Tensor, Tensor, AcLosses)> {
    let h = imag.dists.len();
    let dev = reward.device();
    let target = lambda_return(reward, slow_value, cfg.discount, cfg.discount_lambda)?; // (H, N)
    let w = discount_weights(h, cfg, dev)?;
    // Actor (actor_grad = dynamics): objective_t = R_{t+1} + η·H(π_t), t = 0..H−2.
    let ents: Vec<Tensor> = imag.dists[..h - 1]
        .iter()
        .map(|d| d.entropy())
        .collect::<Result<_>>()?;
    let ent = Tensor::stack(&ents, 0)?; // (H−1, N)
    let ent_loss = (ent.broadcast_mul(&w.narrow(0, 0, h - 1)?)?.mean_all()? * cfg.actor_ent)?;
    let actor_loss = (actor_return_loss(&target, &w)? - ent_loss)?;
    // Critic: −mean w_t log N(sg R_t; critic(sg feat_t), 1), t = 0..H−1.
    let stack = |part: fn(&State) -> &Tensor| -> Result<Tensor> {
        let v: Vec<Tensor> = imag.states[..h].iter().map(|s| part(s).detach()).collect();
        Tensor::stack(&v, 0)
    };
    let rest = imag.with_context(&stack(|s| &s.deter)?)?;
    let v = value(critic, &stack(|s| &s.stoch)?, &rest, &imag.context)?; // (H, N)
    let critic_loss = if cfg.successor_features {
        // APS: squared error of ψ·context against the λ-return.
        let err = (v - target.detach())?.sqr()?;
        err.broadcast_mul(&w.narrow(0, 0, h)?)?.mean_all()?
    } else {
        let lp = unit_normal_log_prob(&target.detach(), &v, 0)?;
        lp.broadcast_mul(&w.narrow(0, 0, h)?)?.mean_all()?.neg()?
    };
    let info = AcLosses {
        actor_loss: actor_loss.to_scalar::<f32>()?,
        critic_loss: critic_loss.to_scalar::<f32>()?,
        actor_ent: ent.mean_all()?.to_scalar::<f32>()?,
        reward_mean: reward.mean_all()?.to_scalar::<f32>()?,
        return_mean: target.mean_all()?.to_scalar::<f32>()?,
        value_mean: slow_value.mean_all()?.to_scalar::<f32>()?,
        reward_raw_mean: 0.0,
    };
    Ok((actor_loss, critic_loss, info))
}

#[cfg(test)]
mod fold_tests {
    use super::*;
    use candle_core::Device;
    use reverie_nn::{ParamStore, Rng};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn a_folded_context_computes_what_the_concatenated_input_does() {
        let (f, k, n) = (12, 5, 7);
        let dev = Device::Cpu;
        let mut store = ParamStore::new();
        let mut rng = Rng::new(3);
        let (actor, critic, bare) = {
            let mut vb = Vb::trainable(&mut store, &mut rng, &dev);
            let actor = Mlp::new(&mut vb.pp("a"), f + k, 16, 2, None).unwrap();
            let critic = Mlp::new(&mut vb.pp("c"), f + k, 16, 2, Some(k)).unwrap();
            let bare = Mlp::new(&mut vb.pp("b"), f + k, 16, 0, Some(k)).unwrap();
            (actor, critic, bare)
        };
        let x = rng.normal_tensor((n, f), &dev).unwrap();
        let c = rng.normal_tensor((1, k), &dev).unwrap();
        let xc = Tensor::cat(&[&x, &c.broadcast_as((n, k)).unwrap()], 1).unwrap();
        // The actor's hidden features; a critic's ψ·c (successor features) and its ψ.
        let d = max_diff(
            &actor.hidden(&xc).unwrap(),
            &fold_context(&actor, &c, false).unwrap().hidden(&x).unwrap(),
        );
        assert!(d < 1e-5, "actor: {d}");
        for m in [&critic, &bare] {
            let value = m
                .forward(&xc)
                .unwrap()
                .broadcast_mul(&c)
                .unwrap()
                .sum(1)
                .unwrap();
            let folded = fold_context(m, &c, true).unwrap().forward(&x).unwrap();
            assert_eq!(folded.dims(), &[n, 1]);
            let d = max_diff(&value, &folded.squeeze(1).unwrap());
            assert!(d < 1e-4, "successor features: {d}");
            let psi = fold_context(m, &c, false).unwrap().forward(&x).unwrap();
            let d = max_diff(&m.forward(&xc).unwrap(), &psi);
            assert!(d < 1e-5, "psi: {d}");
        }
    }
}
