//! The learner's world model as a planner plugin sees it (`PlanningModel`, behind the ABI's
//! `rv_model_t`; the contract is documented once, on `reverie_sdk::Model`): both calls start from the current posterior state and roll the prior with
//! sampled latents, without gradients.
//!
//! * `evaluate` scores action sequences [n, H, A] as Dyna-MPC does (reference notes §10):
//!   reward-head means r_0..r_H and slow-critic values v_0..v_H along the rollout, the λ-return (γ, λ of the
//!   behaviour) bootstrapped from v_H, and R_1 returned (r_0, the start's, is dropped: every
//!   action influences R_1). Without a value (`use_value` false, MPPI) the same λ-return with
//!   every value zero, as the reference's `use_value = false`: Σ_{t=1}^{H−1} (γλ)^{t−1}·r_t.
//! * `policy_rollout` rolls the actor for H steps (sampled or its mean) and returns its actions.
//!
//! Two implementations: [`KernelModel`] on the host kernels (`reverie_nn::kernels::imagine`,
//! preallocated, the latents as indices), which acting on the host engine uses, and
//! [`DreamerModel`] on candle ops, for the candle acting path (`REVERIE_KERNELS=0`, skill agents).
//! On the same posterior and random stream both give the same numbers.

use std::time::{Duration, Instant};

use anyhow::Result;
use candle_core::{Tensor, D};
use reverie_nn::kernels::act::ActLatent;
use reverie_nn::kernels::imagine::{ImagineNet, Score};
use reverie_nn::kernels::with_f32;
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
/// into `action` `[A]`, and the action recorded for the next update. Runs on the path `act`
/// belongs to.
#[allow(clippy::too_many_arguments)]
pub fn plan_step(
    agent: &mut Dreamer,
    planner: &mut Planner,
    use_value: bool,
    (obs, first): (&Tensor, bool),
    act: &mut ActState,
    explore: bool,
    rng: &mut Rng,
    budget: Option<Duration>,
    action: &mut [f32],
) -> Result<()> {
    match act {
        ActState::Host(s) => with_f32(obs, |o| {
            let step = (o, first);
            plan_step_host(
                agent, planner, use_value, step, s, explore, rng, budget, action,
            )
        })?,
        ActState::Candle(c) => {
            let started = Instant::now();
            agent.observe(obs, first, c, rng)?;
            let CandleActState {
                latent, context, ..
            } = &*c;
            let mut model =
                DreamerModel::new(agent, latent.clone(), context.clone(), rng, use_value);
            let left = budget.map(|b| b.saturating_sub(started.elapsed()));
            planner.plan(&mut model, explore, left, action)?;
            Ok(agent.took(c, action)?)
        }
    }
}

/// [`plan_step`] on the host engine from a pre-processed observation (C·H·W pixels or the state
/// vector): allocates nothing once the buffers have the planner's sizes.
#[allow(clippy::too_many_arguments)]
pub fn plan_step_host(
    agent: &mut Dreamer,
    planner: &mut Planner,
    use_value: bool,
    (obs, first): (&[f32], bool),
    s: &mut ActLatent,
    explore: bool,
    rng: &mut Rng,
    budget: Option<Duration>,
    action: &mut [f32],
) -> Result<()> {
    let started = Instant::now();
    agent.observe_host(obs, first, s, rng)?;
    let b = &agent.cfg.behavior;
    let score = Score {
        gamma: b.discount as f32,
        lambda: b.discount_lambda as f32,
        value: use_value,
    };
    let mut model = KernelModel {
        net: agent.imagine_net()?,
        start: s,
        noise: rng,
        score,
    };
    let left = budget.map(|b| b.saturating_sub(started.elapsed()));
    planner.plan(&mut model, explore, left, action)?;
    s.action.copy_from_slice(action);
    Ok(())
}

/// The model calls on the host kernels, from a host acting state's posterior.
pub struct KernelModel<'a> {
    pub net: &'a mut ImagineNet,
    pub start: &'a ActLatent,
    pub noise: &'a mut Rng,
    /// How `evaluate` scores: the λ-return's (γ, λ), and whether the slow critic bootstraps it.
    pub score: Score,
}

impl PlanningModel for KernelModel<'_> {
    fn action_dim(&self) -> usize {
        self.net.action_dim()
    }

    fn evaluate(
        &mut self,
        actions: &[f32],
        n: usize,
        horizon: usize,
        returns: &mut [f32],
    ) -> Result<(), String> {
        let start = (&self.start.deter[..], &self.start.stoch[..]);
        self.net
            .evaluate(start, actions, n, horizon, self.score, self.noise, returns)
            .map_err(|e| format!("the world model's evaluate failed: {e}"))
    }

    fn policy_rollout(
        &mut self,
        n: usize,
        horizon: usize,
        sample: bool,
        actions: &mut [f32],
    ) -> Result<(), String> {
        let start = (&self.start.deter[..], &self.start.stoch[..]);
        self.net
            .policy_rollout(start, n, horizon, sample, self.noise, actions)
            .map_err(|e| format!("the world model's policy rollout failed: {e}"))
    }
}

/// The model calls on candle ops, from a candle acting state's posterior.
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
        if h < 2 {
            candle_core::bail!(
                "evaluate needs a horizon of at least 2 (R₁ reads r_1..r_(H−1)), got {h}"
            );
        }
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
        let value = if self.use_value {
            imag.values(&self.agent.slow_critic)?
        } else {
            reward.zeros_like()?
        };
        let b = &self.agent.cfg.behavior;
        lambda_return(&reward, &value, b.discount, b.discount_lambda)?
            .get(1)?
            .to_vec1::<f32>()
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ObsSpace;
    use crate::train::dreamer::tests::{random_batch, tiny_cfg};
    use candle_core::Device;

    fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}");
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                "{what}: {a:?} vs {b:?}"
            );
        }
    }

    /// A tiny state agent trained once (so that the reward head and the critics are not at their
    /// initial zeros), with a host and a candle acting state at the same posterior after two
    /// observations; the two acting streams, equal, and the stream that made the rest.
    fn observed_agent() -> (Dreamer, ActState, ActState, Rng, Rng, Rng) {
        let dev = Device::Cpu;
        let mut rng = Rng::new(4);
        let obs = ObsSpace::State { dim: 5 };
        let mut agent = Dreamer::new(&tiny_cfg(), &obs, 2, &mut rng, &dev).unwrap();
        let batch = random_batch(&mut rng, &obs, 2, 4, 2);
        agent.update(&batch, &mut rng).unwrap();
        let mut host = agent.initial_act_state_host().unwrap();
        let mut cand = agent.initial_act_state_candle().unwrap();
        let (ActState::Host(h), ActState::Candle(c)) = (&mut host, &mut cand) else {
            unreachable!()
        };
        let (mut rng_k, mut rng_c) = (Rng::new(8), Rng::new(8));
        for first in [true, false] {
            let o = rng.normal_tensor((1, 5), &dev).unwrap();
            let x: Vec<f32> = o.flatten_all().unwrap().to_vec1().unwrap();
            agent.observe_host(&x, first, h, &mut rng_k).unwrap();
            agent.observe(&o, first, c, &mut rng_c).unwrap();
            let a = [0.3f32, -0.7];
            h.action.copy_from_slice(&a);
            agent.took(c, &a).unwrap();
        }
        (agent, host, cand, rng_k, rng_c, rng)
    }

    /// The kernel model gives the candle model's returns and actions, and draws the same random
    /// numbers, from the same posterior: evaluate with and without the value, policy rollouts
    /// sampled and not, twice in a row (the second call reuses the buffers).
    #[test]
    fn kernel_model_calls_match_the_candle_model() {
        let (mut agent, mut host, mut cand, mut rng_k, mut rng_c, mut rng) = observed_agent();
        let (ActState::Host(h), ActState::Candle(c)) = (&mut host, &mut cand) else {
            unreachable!()
        };
        let (gamma, lambda) = (
            agent.cfg.behavior.discount as f32,
            agent.cfg.behavior.discount_lambda as f32,
        );
        let (n, hz) = (7, 4);
        for round in 0..2 {
            let actions = rng.uniform_vec(n * hz * 2, -1.0, 1.0);
            for use_value in [true, false] {
                let (mut rk, mut rc) = (vec![0.0; n], vec![0.0; n]);
                let mut km = KernelModel {
                    net: agent.imagine_net().unwrap(),
                    start: h,
                    noise: &mut rng_k,
                    score: Score {
                        gamma,
                        lambda,
                        value: use_value,
                    },
                };
                km.evaluate(&actions, n, hz, &mut rk).unwrap();
                let (latent, context) = (c.latent.clone(), c.context.clone());
                let mut cm = DreamerModel::new(&agent, latent, context, &mut rng_c, use_value);
                cm.evaluate(&actions, n, hz, &mut rc).unwrap();
                close(
                    &rk,
                    &rc,
                    &format!("round {round}, value {use_value}: returns"),
                );
                assert!(
                    rk.iter().any(|&v| (v - rk[0]).abs() > 1e-6),
                    "returns differ between sequences: {rk:?}"
                );
                assert_eq!(rng_k.state(), rng_c.state(), "evaluate's draws");
            }
            for sample in [true, false] {
                let (mut ak, mut ac) = (vec![0.0; n * hz * 2], vec![0.0; n * hz * 2]);
                let mut km = KernelModel {
                    net: agent.imagine_net().unwrap(),
                    start: h,
                    noise: &mut rng_k,
                    score: Score {
                        gamma,
                        lambda,
                        value: false,
                    },
                };
                km.policy_rollout(n, hz, sample, &mut ak).unwrap();
                let (latent, context) = (c.latent.clone(), c.context.clone());
                let mut cm = DreamerModel::new(&agent, latent, context, &mut rng_c, false);
                cm.policy_rollout(n, hz, sample, &mut ac).unwrap();
                close(
                    &ak,
                    &ac,
                    &format!("round {round}, sample {sample}: actions"),
                );
                assert_eq!(rng_k.state(), rng_c.state(), "policy_rollout's draws");
            }
        }
        // R₁ needs two steps, with and without the value, on both paths.
        for value in [true, false] {
            let mut km = KernelModel {
                net: agent.imagine_net().unwrap(),
                start: h,
                noise: &mut rng_k,
                score: Score {
                    gamma,
                    lambda,
                    value,
                },
            };
            let e = km.evaluate(&[0.0; 2], 1, 1, &mut [0.0]).unwrap_err();
            assert!(e.contains("horizon of at least 2"), "{e}");
            let (latent, context) = (c.latent.clone(), c.context.clone());
            let mut cm = DreamerModel::new(&agent, latent, context, &mut rng_c, value);
            let e = cm.evaluate(&[0.0; 2], 1, 1, &mut [0.0]).unwrap_err();
            assert!(e.contains("horizon of at least 2"), "{e}");
        }
    }

    /// Without the value both paths score a sequence as the reference does with `use_value =
    /// false`: its λ-return with every value zero, R₁ = Σ_{t=1}^{H−1} (γλ)^{t−1}·r_t, the reward of
    /// the last state unread. The rewards come from rolling the same actions through the prior
    /// on a copy of the stream; the sum is written out here.
    #[test]
    fn reward_only_score_is_the_lambda_return_with_zero_values() {
        let (mut agent, mut host, mut cand, mut rng_k, mut rng_c, mut rng) = observed_agent();
        let (ActState::Host(h), ActState::Candle(c)) = (&mut host, &mut cand) else {
            unreachable!()
        };
        let b = &agent.cfg.behavior;
        let (gamma, lambda) = (b.discount as f32, b.discount_lambda as f32);
        let (n, hz) = (6, 4);
        let actions = rng.uniform_vec(n * hz * 2, -1.0, 1.0);

        let wm = &agent.wm_frozen;
        let mut noise = rng_c.clone();
        let acts = Tensor::from_slice(&actions, (n, hz, 2), &Device::Cpu).unwrap();
        let rep = |t: &Tensor| t.broadcast_as((n, t.dim(1).unwrap())).unwrap().contiguous();
        let mut s = State {
            stoch: rep(&c.latent.stoch).unwrap(),
            deter: rep(&c.latent.deter).unwrap(),
        };
        // rewards[t − 1][i] = r_t of sequence i, t = 1..H.
        let mut rewards: Vec<Vec<f32>> = Vec::new();
        for t in 0..hz {
            let a = acts.narrow(1, t, 1).unwrap().squeeze(1).unwrap();
            s = wm.rssm.img_step(&s, &a, &mut noise, false).unwrap();
            let r = wm.reward.forward_cat(&s.stoch, &s.deter).unwrap();
            rewards.push(r.squeeze(1).unwrap().to_vec1().unwrap());
        }
        let gl = gamma * lambda;
        let want: Vec<f32> = (0..n)
            .map(|i| rewards[0][i] + gl * rewards[1][i] + gl * gl * rewards[2][i])
            .collect();
        let summed: Vec<f32> = (0..n)
            .map(|i| (0..hz).map(|t| rewards[t][i]).sum())
            .collect();
        assert!(
            want.iter().zip(&summed).any(|(w, s)| (w - s).abs() > 1e-2),
            "the λ-return must differ from the plain sum here: {want:?} vs {summed:?}"
        );

        let mut got_k = vec![0.0; n];
        let mut km = KernelModel {
            net: agent.imagine_net().unwrap(),
            start: h,
            noise: &mut rng_k,
            score: Score {
                gamma,
                lambda,
                value: false,
            },
        };
        km.evaluate(&actions, n, hz, &mut got_k).unwrap();
        let mut got_c = vec![0.0; n];
        let (latent, context) = (c.latent.clone(), c.context.clone());
        let mut cm = DreamerModel::new(&agent, latent, context, &mut rng_c, false);
        cm.evaluate(&actions, n, hz, &mut got_c).unwrap();
        close(&got_k, &want, "the kernel model's reward-only score");
        close(&got_c, &want, "the candle model's reward-only score");
    }
}
