//! The learner's world model as a planner plugin sees it (`PlanningModel`, behind the ABI's
//! `rv_model_t`): both calls start from the current posterior state and roll the prior with
//! sampled latents, without gradients.
//!
//! * `evaluate` scores action sequences [n, H, A] as Dyna-MPC does (seed-code §10): reward-head
//!   means r_0..r_H and slow-critic values v_0..v_H along the rollout, the λ-return (γ, λ of the
//!   behaviour) bootstrapped from v_H, and R_1 returned (r_0, the start's, is dropped: every
//!   action influences R_1). Without a value (`use_value` false, MPPI): Σ r_1..r_H.
//! * `policy_rollout` rolls the actor for H steps (sampled or its mean) and returns its actions.

use std::time::Duration;

use anyhow::{bail, Result};
use candle_core::{Tensor, D};
use reverie_nn::Rng;

use super::dreamer::{ActState, CandleActState, Dreamer};
use crate::behavior::{lambda_return, Imagined};
use crate::model::State;
use crate::plugin::{Planner, PlanningModel};

/// The plugin id a planner name stands for: an id (with a dot) as it is, a short name
/// (`dyna_mpc`) as `org.reverie.planner.<name>`.
pub fn planner_id(name: &str) -> String {
    if name.contains('.') {
        name.to_string()
    } else {
        format!("org.reverie.planner.{name}")
    }
}

/// One acting step through a planner plugin: the posterior update from `obs`, a plan on the
/// world model from it (`use_value`: the slow critic bootstraps `evaluate`) within `budget`
/// into `action` `[A]`, and the action recorded for the next update.
#[allow(clippy::too_many_arguments)]
pub fn plan_step(
    agent: &Dreamer,
    planner: &mut Planner,
    use_value: bool,
    (obs, first): (&Tensor, bool),
    act: &mut ActState,
    explore: bool,
    rng: &mut Rng,
    budget: Option<Duration>,
    action: &mut [f32],
) -> Result<()> {
    let ActState::Candle(c) = act else {
        bail!("planning needs the candle acting state (Dreamer::initial_act_state_candle)");
    };
    let started = std::time::Instant::now();
    agent.observe(obs, first, c, rng)?;
    let CandleActState {
        latent, context, ..
    } = &*c;
    let mut model = DreamerModel::new(agent, latent.clone(), context.clone(), rng, use_value);
    let left = budget.map(|b| b.saturating_sub(started.elapsed()));
    planner.plan(&mut model, explore, left, action)?;
    agent.took(c, action)?;
    Ok(())
}

pub struct DreamerModel<'a> {
    agent: &'a Dreamer,
    /// (1, ...) the current posterior.
    start: State,
    /// (1, K) the skill the actor and critic are conditioned on.
    context: Option<Tensor>,
    noise: &'a mut Rng,
    use_value: bool,
}

impl<'a> DreamerModel<'a> {
    pub fn new(
        agent: &'a Dreamer,
        start: State,
        context: Option<Tensor>,
        noise: &'a mut Rng,
        use_value: bool,
    ) -> Self {
        DreamerModel {
            agent,
            start,
            context,
            noise,
            use_value,
        }
    }

    /// The start state (and context) repeated for `n` rollouts.
    fn starts(&self, n: usize) -> candle_core::Result<(State, Option<Tensor>)> {
        let rep = |t: &Tensor| -> candle_core::Result<Tensor> {
            t.broadcast_as((n, t.dim(1)?))?.contiguous()
        };
        let s = State {
            stoch: rep(&self.start.stoch)?,
            deter: rep(&self.start.deter)?,
        };
        Ok((s, self.context.as_ref().map(rep).transpose()?))
    }

    fn scores(&mut self, actions: &[f32], n: usize, h: usize) -> candle_core::Result<Vec<f32>> {
        let wm = &self.agent.wm_frozen;
        let a_dim = wm.action_dim;
        let dev = self.start.deter.device().clone();
        let actions = Tensor::from_slice(actions, (n, h, a_dim), &dev)?;
        let (mut s, context) = self.starts(n)?;
        let mut states = vec![s.clone()];
        for t in 0..h {
            let a = actions.narrow(1, t, 1)?.squeeze(1)?;
            s = wm.rssm.img_step(&s, &a, self.noise, false)?;
            states.push(s.clone());
        }
        let imag = Imagined {
            states,
            dists: vec![],
            actions: vec![],
            context,
        };
        let reward = imag.per_step(&wm.reward)?; // (H+1, n)
        let score = if self.use_value {
            if h < 2 {
                candle_core::bail!("evaluate with a value needs a horizon of at least 2, got {h}");
            }
            let b = &self.agent.cfg.behavior;
            let value = imag.values(&self.agent.slow_critic)?;
            lambda_return(&reward, &value, b.discount, b.discount_lambda)?.get(1)?
        } else {
            reward.narrow(0, 1, h)?.sum(0)?
        };
        score.to_vec1::<f32>()
    }

    fn rollout(&mut self, n: usize, h: usize, sample: bool) -> candle_core::Result<Vec<f32>> {
        let wm = &self.agent.wm_frozen;
        let (mut s, context) = self.starts(n)?;
        let mut taken = Vec::with_capacity(h);
        for _ in 0..h {
            let mut f = wm.rssm.state_feat(&s)?;
            if let Some(c) = &context {
                f = Tensor::cat(&[&f, c], D::Minus1)?;
            }
            let d = self.agent.actor_frozen.dist(&f)?;
            let a = if sample {
                let eps = self.noise.normal_tensor(d.mean.dims(), f.device())?;
                d.sample(&eps)?
            } else {
                d.mode()
            };
            s = wm.rssm.img_step(&s, &a, self.noise, false)?;
            taken.push(a);
        }
        Tensor::stack(&taken, 1)?.flatten_all()?.to_vec1::<f32>()
    }
}

impl PlanningModel for DreamerModel<'_> {
    fn action_dim(&self) -> usize {
        self.agent.wm.action_dim
    }

    fn evaluate(
        &mut self,
        actions: &[f32],
        n: usize,
        horizon: usize,
        returns: &mut [f32],
    ) -> Result<(), String> {
        let v = self
            .scores(actions, n, horizon)
            .map_err(|e| format!("the world model's evaluate failed: {e}"))?;
        returns.copy_from_slice(&v);
        Ok(())
    }

    fn policy_rollout(
        &mut self,
        n: usize,
        horizon: usize,
        sample: bool,
        actions: &mut [f32],
    ) -> Result<(), String> {
        let v = self
            .rollout(n, horizon, sample)
            .map_err(|e| format!("the world model's policy rollout failed: {e}"))?;
        actions.copy_from_slice(&v);
        Ok(())
    }
}
