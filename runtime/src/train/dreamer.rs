//! The Dreamer learner: world model + actor-critic with their three optimisers, one update step
//! (reference notes §15) and acting (reference notes §6.6).

use candle_core::{Device, Result, Tensor};
use reverie_nn::kernels::act::{ActLatent, ActLayers, ActNet, ActorNet, EncoderLayers};
use reverie_nn::kernels::imagine::ImagineNet;
use reverie_nn::kernels::plan::{MlpNet, PriorNet};
use reverie_nn::kernels::{self, with_f32};
use reverie_nn::norm::StreamNorm;
use reverie_nn::{Adam, Mlp, Noise, ParamStore, Precision, Rng, Vb};
use serde::{Deserialize, Serialize};

use crate::behavior::{
    ac_losses, fold_context, imagine, reward_grad, AcLosses, Actor, BehaviorConfig, Imagined,
};
use crate::model::{Batch, Encoder, ModelConfig, ObsSpace, State, WmOutputs, WorldModel};

/// An imagined reward from outside the learner's graph (an explorer plugin), in place of the
/// reward head.
pub trait ImaginedReward {
    /// Rewards (H+1, N) of the imagined states, without a graph.
    fn reward(&mut self, imag: &Imagined) -> anyhow::Result<Tensor>;
    /// Given dL/dreward (H+1, N): (dL/dstoch_t, dL/ddeter_t) for t = 0..H, or `None` when the
    /// reward is not differentiable.
    fn vjp(
        &mut self,
        imag: &Imagined,
        grad: &Tensor,
    ) -> anyhow::Result<Option<Vec<(Tensor, Tensor)>>>;
    /// Contexts (N, K) for `n` imagination starts, one drawn per start (skill agents), or
    /// `None` without a context.
    fn contexts(&mut self, _n: usize) -> anyhow::Result<Option<Tensor>> {
        Ok(None)
    }
}

fn plugin_err(e: anyhow::Error) -> candle_core::Error {
    candle_core::Error::Msg(format!("{e:#}"))
}

/// Model and behaviour configuration (the parts a checkpoint must reproduce exactly).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    pub model: ModelConfig,
    pub behavior: BehaviorConfig,
    /// The matrix products' arithmetic, `fp32` or `bf16` (reverie_nn::precision): the world
    /// model, actor and critic, in training, acting and planning alike.
    pub precision: Precision,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct UpdateMetrics {
    pub model_loss: f32,
    pub kl_loss: f32,
    pub obs_loss: f32,
    pub reward_loss: f32,
    pub model_kl: f32,
    pub prior_ent: f32,
    pub post_ent: f32,
    pub model_grad_norm: f32,
    pub actor_loss: f32,
    pub critic_loss: f32,
    pub actor_ent: f32,
    pub actor_grad_norm: f32,
    pub critic_grad_norm: f32,
    /// Mean imagined reward after normalisation.
    pub imag_reward: f32,
    /// Mean imagined reward before normalisation, and the normaliser's magnitude.
    pub imag_reward_raw: f32,
    pub reward_norm_mag: f32,
    pub imag_return: f32,
    pub imag_value: f32,
    /// Optimiser steps skipped in this update because their gradients were not finite (1/0).
    pub skipped_model: f32,
    pub skipped_actor: f32,
    pub skipped_critic: f32,
    /// Parameters that got no gradient in this update (must stay empty).
    #[serde(skip)]
    pub missing_grads: Vec<String>,
}

/// The learner's counters that a checkpoint keeps besides its tensors.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct LearnerCounters {
    pub updates: u64,
    pub model_opt_t: u64,
    pub actor_opt_t: u64,
    pub critic_opt_t: u64,
    pub reward_norm_mag: f64,
}

/// The carried acting state: the last posterior and the action sent to the env.
#[derive(Clone, Debug)]
pub enum ActState {
    /// Acting through candle's graph ops (with `REVERIE_KERNELS=0`).
    Candle(CandleActState),
    /// Acting through the host engine [`ActNet`].
    Host(ActLatent),
}

/// The candle acting path's carried state.
#[derive(Clone, Debug)]
pub struct CandleActState {
    pub latent: State,
    pub action: Tensor,
    /// (1, K): the skill the actor is conditioned on (skill agents).
    pub context: Option<Tensor>,
}

/// The layers `act` reads, as the host engine takes them.
fn act_layers<'a>(wm: &'a WorldModel, actor: &'a Actor) -> ActLayers<'a> {
    let encoder = match (&wm.encoder, &wm.obs_space) {
        (
            Encoder::Cnn(convs),
            ObsSpace::Pixels {
                height,
                width,
                channels,
            },
        ) => EncoderLayers::Cnn {
            convs,
            input: [*channels, *height, *width],
        },
        (Encoder::Mlp(m), _) => EncoderLayers::Mlp(m),
        (Encoder::Cnn(_), ObsSpace::State { .. }) => unreachable!("a CNN encoder on states"),
    };
    let r = &wm.rssm;
    ActLayers {
        encoder,
        img_in: &r.img_in,
        cell: &r.cell,
        obs_out: &r.obs_out,
        obs_dist: &r.obs_dist,
        groups: r.cfg.stoch,
        classes: r.cfg.discrete,
        actor: &actor.mlp,
        actor_mean: &actor.mean,
        actor_std: &actor.std,
        min_std: actor.min_std as f32,
    }
}

pub struct Dreamer {
    pub cfg: AgentConfig,
    pub dev: Device,
    pub store: ParamStore,
    pub wm: WorldModel,
    /// Detached views sharing storage with `wm` (imagination and acting).
    pub wm_frozen: WorldModel,
    pub actor: Actor,
    pub actor_frozen: Actor,
    pub critic: Mlp,
    pub slow_critic: Mlp,
    pub model_opt: Adam,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub reward_norm: StreamNorm,
    /// Actor-critic updates done (drives the slow-critic copy).
    pub updates: u64,
    /// The host acting engine, built at the first host-path `act`.
    act_net: Option<ActNet>,
    /// Whether the weights changed since `act_net` copied them.
    act_net_stale: bool,
    /// The host kernels of a planner's model calls, and whether the weights changed since.
    imagine_net: Option<ImagineNet>,
    imagine_net_stale: bool,
    /// (1, K): a fixed context the host engines run the actor and critic with (a served skill
    /// agent's skill), folded into their weights ([`fold_context`]).
    host_context: Option<Tensor>,
}

impl Dreamer {
    pub fn new(
        cfg: &AgentConfig,
        obs: &ObsSpace,
        action_dim: usize,
        rng: &mut Rng,
        dev: &Device,
    ) -> Result<Self> {
        let mut store = ParamStore::new();
        let b = &cfg.behavior;
        // The behaviour heads see the features and the context (skill agents); a successor-
        // feature critic has one output per context dimension.
        let heads = |vb: &mut Vb, feat: usize| -> Result<(Actor, Mlp, Mlp)> {
            let input = feat + b.context_dim;
            let out = if b.successor_features {
                b.context_dim.max(1)
            } else {
                1
            };
            let actor = Actor::new(&mut vb.pp("actor"), input, action_dim, b)?;
            let critic = Mlp::new(
                &mut vb.pp("critic"),
                input,
                b.critic.units,
                b.critic.layers,
                Some(out),
            )?;
            let slow = Mlp::new(
                &mut vb.pp("critic_slow"),
                input,
                b.critic.units,
                b.critic.layers,
                Some(out),
            )?;
            Ok((actor, critic, slow))
        };
        let (wm, actor, critic) = {
            let mut vb = Vb::trainable(&mut store, rng, dev).with_precision(cfg.precision);
            let wm = WorldModel::new(&mut vb, &cfg.model, obs, action_dim)?;
            let (actor, critic, _) = heads(&mut vb, wm.feat_dim())?;
            (wm, actor, critic)
        };
        // The slow critic starts as a copy of the critic. The reference builds it as an independent
        // network and copies the critic's weights into it at update 0 (after that update's steps)
        // and then every `slow_target_update` (100) updates, fraction 1: a hard copy, as `update`
        // does. Copying here too means the first update's targets use the critic's initial
        // weights rather than an independent initialisation.
        store.copy_prefix("critic.", "critic_slow.")?;
        let (wm_frozen, actor_frozen, slow_critic) = {
            let mut vb = Vb::frozen(&mut store, dev).with_precision(cfg.precision);
            let wm_frozen = WorldModel::new(&mut vb, &cfg.model, obs, action_dim)?;
            let (actor_frozen, _, slow) = heads(&mut vb, wm_frozen.feat_dim())?;
            (wm_frozen, actor_frozen, slow)
        };
        let group = |prefixes: &[&str]| -> Vec<(String, candle_core::Var)> {
            store
                .vars()
                .iter()
                .filter(|(n, _)| prefixes.iter().any(|p| n.starts_with(p)))
                .cloned()
                .collect()
        };
        let trained: &[&str] = if cfg.model.freeze_decoder {
            &["encoder.", "rssm.", "heads."]
        } else {
            &["encoder.", "rssm.", "decoder.", "heads."]
        };
        let model_opt = Adam::new(group(trained), cfg.model.opt.clone())?;
        let actor_opt = Adam::new(group(&["actor."]), cfg.behavior.actor_opt.clone())?;
        let critic_opt = Adam::new(group(&["critic."]), cfg.behavior.critic_opt.clone())?;
        let rn = &cfg.behavior.reward_norm;
        Ok(Dreamer {
            cfg: cfg.clone(),
            dev: dev.clone(),
            store,
            wm,
            wm_frozen,
            actor,
            actor_frozen,
            critic,
            slow_critic,
            model_opt,
            actor_opt,
            critic_opt,
            reward_norm: StreamNorm::new(rn.momentum, rn.scale, rn.eps),
            updates: 0,
            act_net: None,
            act_net_stale: false,
            imagine_net: None,
            imagine_net_stale: false,
            host_context: None,
        })
    }

    /// One world-model update followed by one actor-critic update (reference notes §15, Dreamer on
    /// the task reward: reward_fn = reward head mean).
    pub fn update(&mut self, batch: &Batch, noise: &mut dyn Noise) -> Result<UpdateMetrics> {
        let mut m = UpdateMetrics::default();
        let out = self.update_model(batch, noise, &mut m)?;
        self.update_behavior(&out.observed.flat_states()?, None, noise, &mut m)?;
        Ok(m)
    }

    /// The world-model step; returns its forward pass's outputs (detached): the posterior
    /// states, where imagination starts, and what explorers train on.
    pub fn update_model(
        &mut self,
        batch: &Batch,
        noise: &mut dyn Noise,
        m: &mut UpdateMetrics,
    ) -> Result<WmOutputs> {
        let (loss, out, wm) = self.wm.loss(batch, noise)?;
        let grads = loss.backward()?;
        let info = self.model_opt.step(&grads)?;
        self.weights_changed();
        drop(grads);
        m.missing_grads.extend(info.missing);
        m.skipped_model = info.skipped as u8 as f32;
        m.model_grad_norm = info.grad_norm;
        m.model_loss = wm.loss;
        m.kl_loss = wm.kl_loss;
        m.obs_loss = wm.obs_loss;
        m.reward_loss = wm.reward_loss;
        m.model_kl = wm.model_kl;
        m.prior_ent = wm.prior_ent;
        m.post_ent = wm.post_ent;
        out.detach()
    }

    /// The actor-critic step from `start` with the world model frozen, then the slow-critic copy.
    /// The imagined reward is the reward head's unless `reward` gives it.
    pub fn update_behavior(
        &mut self,
        start: &State,
        reward: Option<&mut dyn ImaginedReward>,
        noise: &mut dyn Noise,
        m: &mut UpdateMetrics,
    ) -> Result<()> {
        let mag = self.reward_norm.mag;
        let (actor_loss, critic_loss, ac, _) = self.behavior_losses(start, reward, noise)?;
        let ga = actor_loss.backward()?;
        let ia = self.actor_opt.step(&ga)?;
        self.weights_changed();
        drop(ga);
        let gc = critic_loss.backward()?;
        let ic = self.critic_opt.step(&gc)?;
        if ia.skipped || ic.skipped {
            // A non-finite rollout leaves the reward normaliser as it found it.
            self.reward_norm.mag = mag;
        }
        m.missing_grads.extend(ia.missing);
        m.missing_grads.extend(ic.missing);
        m.skipped_actor = ia.skipped as u8 as f32;
        m.skipped_critic = ic.skipped as u8 as f32;
        m.actor_grad_norm = ia.grad_norm;
        m.critic_grad_norm = ic.grad_norm;
        m.actor_loss = ac.actor_loss;
        m.critic_loss = ac.critic_loss;
        m.actor_ent = ac.actor_ent;
        m.imag_reward = ac.reward_mean;
        m.imag_reward_raw = ac.reward_raw_mean;
        m.reward_norm_mag = self.reward_norm.mag as f32;
        m.imag_return = ac.return_mean;
        m.imag_value = ac.value_mean;
        let b = &self.cfg.behavior;
        // Slow target: hard copy at k = 0 and every `slow_target_update` updates after (Q17).
        if self.updates.is_multiple_of(b.slow_target_update.max(1)) {
            self.store.copy_prefix("critic.", "critic_slow.")?;
        }
        self.updates += 1;
        Ok(())
    }

    /// Imagination from `start` with the frozen world model, the reward head (normalised) and
    /// the slow critic, then the actor and critic losses (reference notes §6.2-6.5). Updates the
    /// reward normaliser's magnitude.
    pub fn ac_losses(
        &mut self,
        start: &State,
        noise: &mut dyn Noise,
    ) -> Result<(Tensor, Tensor, AcLosses, Imagined)> {
        self.behavior_losses(start, None, noise)
    }

    /// [`ac_losses`](Self::ac_losses) with the reward from `source` when given. A differentiable
    /// source's gradient enters the actor's loss as the surrogate Σ_t sg(dL/dstate_t)·state_t,
    /// whose gradient is exactly the reward path's share of dL/dθ (its value means nothing).
    pub fn behavior_losses(
        &mut self,
        start: &State,
        source: Option<&mut dyn ImaginedReward>,
        noise: &mut dyn Noise,
    ) -> Result<(Tensor, Tensor, AcLosses, Imagined)> {
        let b = self.cfg.behavior.clone();
        let mut source = source;
        let context = match source.as_mut() {
            Some(s) => s
                .contexts(start.deter.dim(0)?)
                .map_err(plugin_err)?
                .map(|c| c.to_device(&self.dev))
                .transpose()?,
            None => None,
        };
        if context.as_ref().map_or(0, |c| c.dim(1).unwrap_or(0)) != b.context_dim {
            return Err(candle_core::Error::Msg(format!(
                "imagination needs contexts of size {} (agent.behavior.context_dim) from the reward source",
                b.context_dim
            )));
        }
        let imag = imagine(
            &self.wm_frozen,
            &self.actor,
            start,
            context,
            b.imag_horizon,
            noise,
        )?;
        let (raw, source) = match source {
            None => (imag.per_step(&self.wm_frozen.reward)?, None), // (H+1, N): the head's mean
            Some(s) => (s.reward(&imag).map_err(plugin_err)?, Some(s)),
        };
        let reward = self.reward_norm.apply(&raw)?;
        let slow_value = imag.values(&self.slow_critic)?;
        let (mut actor_loss, critic_loss, mut ac) =
            ac_losses(&self.critic, &imag, &reward, &slow_value, &b)?;
        ac.reward_raw_mean = raw.mean_all()?.to_scalar::<f32>()?;
        if let Some(s) = source {
            let g = (reward_grad(&reward, &slow_value, &b)? * self.reward_norm.factor())?;
            if let Some(grads) = s.vjp(&imag, &g).map_err(plugin_err)? {
                // t = 0 is the detached start: no parameter depends on it.
                for (st, (gs, gd)) in imag.states.iter().zip(grads).skip(1) {
                    let term = ((&st.stoch * gs)?.sum_all()? + (&st.deter * gd)?.sum_all()?)?;
                    actor_loss = (actor_loss + term)?;
                }
            }
        }
        Ok((actor_loss, critic_loss, ac, imag))
    }

    /// The posterior features (B·T, F) of a replayed batch, without a graph.
    pub fn posterior_feat(&self, batch: &Batch, noise: &mut dyn Noise) -> Result<Tensor> {
        let wm = &self.wm_frozen;
        let (b, t) = batch.dims();
        let embed = wm.embed(&batch.obs)?;
        let observed = wm
            .rssm
            .observe(&embed, &batch.action, &batch.is_first, noise)?;
        observed.feat()?.reshape((b * t, wm.feat_dim()))
    }

    /// log π(a_n | feat_n, e_k) (N, K): the actor's log-likelihood of each action (N, A) at
    /// its features (N, F) under each unit context e_k (a skill agent's skill choice).
    pub fn unit_context_log_lik(&self, feat: &Tensor, action: &Tensor) -> Result<Tensor> {
        let (n, k) = (feat.dim(0)?, self.cfg.behavior.context_dim);
        let mut cols = Vec::with_capacity(k);
        for i in 0..k {
            let mut e = vec![0f32; k];
            e[i] = 1.0;
            let ctx = Tensor::from_vec(e, (1, k), &self.dev)?.broadcast_as((n, k))?;
            let input = Tensor::cat(&[feat, &ctx], 1)?;
            let dist = self.actor_frozen.dist(&input)?;
            cols.push(dist.log_prob(action)?.reshape((n, 1))?);
        }
        Tensor::cat(&cols, 1)
    }

    /// The parameters under their module names (a copy).
    pub fn parameters(&self) -> Result<Vec<(String, Tensor)>> {
        self.store.to_tensors()
    }

    /// Loads parameters written by [`parameters`](Self::parameters), checking every name and shape.
    pub fn load_parameters(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
    ) -> Result<()> {
        self.store.load_from(tensors, "")?;
        self.weights_changed();
        Ok(())
    }

    /// Initialises `modules` (parameter-name prefixes) from another agent's parameters, as
    /// fine-tuning starts from a snapshot; optimisers and counters stay fresh.
    pub fn init_from(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        modules: &[&str],
    ) -> Result<usize> {
        let n = self.store.load_modules(tensors, modules)?;
        self.weights_changed();
        Ok(n)
    }

    /// The optimisers' moments (`opt.<group>.*`) and the counters: what resume needs besides
    /// the parameters.
    pub fn training_state(&self) -> Result<(Vec<(String, Tensor)>, LearnerCounters)> {
        let (m, model_opt_t) = self.model_opt.state_tensors("opt.model.")?;
        let (a, actor_opt_t) = self.actor_opt.state_tensors("opt.actor.")?;
        let (c, critic_opt_t) = self.critic_opt.state_tensors("opt.critic.")?;
        let counters = LearnerCounters {
            updates: self.updates,
            model_opt_t,
            actor_opt_t,
            critic_opt_t,
            reward_norm_mag: self.reward_norm.mag,
        };
        Ok((m.into_iter().chain(a).chain(c).collect(), counters))
    }

    /// Restores what [`training_state`](Self::training_state) wrote.
    pub fn load_training_state(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        c: &LearnerCounters,
    ) -> Result<()> {
        self.model_opt
            .load_state(tensors, "opt.model.", c.model_opt_t)?;
        self.actor_opt
            .load_state(tensors, "opt.actor.", c.actor_opt_t)?;
        self.critic_opt
            .load_state(tensors, "opt.critic.", c.critic_opt_t)?;
        self.updates = c.updates;
        self.reward_norm.mag = c.reward_norm_mag;
        Ok(())
    }

    /// Tells the host acting engine to copy the weights again before its next step (called
    /// after every optimiser step; call it after changing the variables any other way).
    pub fn weights_changed(&mut self) {
        self.act_net_stale = true;
        self.imagine_net_stale = true;
    }

    /// Runs the host engines' actor and critic with the fixed `context` from now on (a served
    /// skill agent's skill; training conditions on contexts through the candle path instead).
    pub fn set_host_context(&mut self, context: &[f32]) -> Result<()> {
        let k = self.cfg.behavior.context_dim;
        if context.len() != k {
            return Err(candle_core::Error::Msg(format!(
                "a context of {} values for heads taking {k}",
                context.len()
            )));
        }
        self.host_context = Some(Tensor::from_slice(context, (1, k), &self.dev)?);
        self.weights_changed();
        Ok(())
    }

    /// The actor the host engines run: the frozen one, with the host context folded in.
    fn host_actor(&self) -> Result<Actor> {
        let a = &self.actor_frozen;
        let mlp = match &self.host_context {
            Some(c) => fold_context(&a.mlp, c, false)?,
            None => a.mlp.clone(),
        };
        Ok(Actor {
            mlp,
            mean: a.mean.clone(),
            std: a.std.clone(),
            min_std: a.min_std,
        })
    }

    /// The device the networks run on.
    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// Whether acting and planning can run on the host engines ([`ActNet`], [`ImagineNet`]):
    /// on the CPU unless `REVERIE_KERNELS=0`. On a GPU they run on candle's ops.
    pub fn has_host_engines(&self) -> bool {
        kernels::enabled() && self.dev.is_cpu()
    }

    /// The state before the first `act`: the host engine's where [`Self::has_host_engines`]
    /// (and the heads take no context or a fixed one), else the candle path's.
    pub fn initial_act_state(&mut self) -> Result<ActState> {
        let fixed = self.cfg.behavior.context_dim == 0 || self.host_context.is_some();
        if self.has_host_engines() && fixed {
            self.initial_act_state_host()
        } else {
            self.initial_act_state_candle()
        }
    }

    /// The initial state of the candle acting path.
    pub fn initial_act_state_candle(&self) -> Result<ActState> {
        Ok(ActState::Candle(CandleActState {
            latent: self.wm.rssm.initial(1, &self.dev)?,
            action: Tensor::zeros((1, self.wm.action_dim), candle_core::DType::F32, &self.dev)?,
            context: None,
        }))
    }

    /// Conditions the actor on `context` from the next step on (skill agents; their acting
    /// runs on the candle path, which takes a context).
    pub fn set_act_context(&self, state: &mut ActState, context: &[f32]) -> Result<()> {
        match state {
            ActState::Candle(s) => {
                s.context = Some(Tensor::from_vec(
                    context.to_vec(),
                    (1, context.len()),
                    &self.dev,
                )?);
                Ok(())
            }
            ActState::Host(_) => Err(candle_core::Error::Msg(
                "the host acting engine takes no context; start from initial_act_state".into(),
            )),
        }
    }

    /// The initial state of the host acting path.
    pub fn initial_act_state_host(&mut self) -> Result<ActState> {
        Ok(ActState::Host(self.act_net()?.initial()))
    }

    /// The host engine with the current weights.
    fn act_net(&mut self) -> Result<&mut ActNet> {
        // The weights are copied (and the host context folded) only when they changed.
        if self.act_net.is_none() || self.act_net_stale {
            let actor = self.host_actor()?;
            let layers = act_layers(&self.wm_frozen, &actor);
            match &mut self.act_net {
                Some(net) => net.copy_weights(&layers)?,
                None => self.act_net = Some(ActNet::new(&layers)?),
            }
            self.act_net_stale = false;
        }
        Ok(self.act_net.as_mut().expect("built above"))
    }

    /// The host kernels of a planner's model calls with the current weights: the frozen prior,
    /// reward head and actor, and the slow critic.
    pub fn imagine_net(&mut self) -> Result<&mut ImagineNet> {
        if self.imagine_net.is_none() || self.imagine_net_stale {
            let actor = &self.host_actor()?;
            let critic = &match &self.host_context {
                Some(c) => {
                    fold_context(&self.slow_critic, c, self.cfg.behavior.successor_features)?
                }
                None => self.slow_critic.clone(),
            };
            let r = &self.wm_frozen.rssm;
            let min_std = actor.min_std as f32;
            match &mut self.imagine_net {
                Some(net) => {
                    net.prior
                        .copy_from(&r.img_in, &r.cell, &r.img_out, &r.img_dist)?;
                    net.reward.copy_from(&self.wm_frozen.reward)?;
                    net.critic.copy_from(critic)?;
                    net.actor
                        .copy_from(&actor.mlp, &actor.mean, &actor.std, min_std)?;
                }
                None => {
                    let (groups, classes) = (r.cfg.stoch, r.cfg.discrete);
                    let prior = PriorNet::new(
                        &r.img_in,
                        &r.cell,
                        &r.img_out,
                        &r.img_dist,
                        groups,
                        classes,
                    )?;
                    let actor = ActorNet::new(&actor.mlp, &actor.mean, &actor.std, min_std)?;
                    let reward = MlpNet::new(&self.wm_frozen.reward)?;
                    let critic = MlpNet::new(critic)?;
                    self.imagine_net = Some(ImagineNet::new(prior, reward, critic, actor));
                }
            }
            self.imagine_net_stale = false;
        }
        Ok(self.imagine_net.as_mut().expect("built above"))
    }

    /// The posterior update of a host engine step (from `obs` and `s.action`, the last action
    /// taken), without choosing an action: a planner chooses it from `s` and writes `s.action`.
    pub fn observe_host(
        &mut self,
        obs: &[f32],
        is_first: bool,
        s: &mut ActLatent,
        rng: &mut Rng,
    ) -> Result<()> {
        self.act_net()?.observe(obs, is_first, rng, s);
        Ok(())
    }

    /// One acting step: posterior update from `obs` (a single pre-processed observation with a
    /// leading batch dim of 1), then the actor's sample (training) or mean (eval), on the path
    /// `state` belongs to. Both paths draw the same random numbers in the same order.
    pub fn act(
        &mut self,
        obs: &Tensor,
        is_first: bool,
        state: &mut ActState,
        explore: bool,
        rng: &mut Rng,
    ) -> Result<Vec<f32>> {
        match state {
            ActState::Host(s) => {
                with_f32(obs, |o| self.act_host(o, is_first, s, explore, rng))??;
                Ok(s.action.clone())
            }
            ActState::Candle(s) => self.act_candle(obs, is_first, s, explore, rng),
        }
    }

    /// One step of the host acting engine from a pre-processed observation (C·H·W pixels in
    /// [−0.5, 0.5] or the state vector), the action left in `s.action`. Allocates nothing once
    /// the engine has its weights.
    pub fn act_host(
        &mut self,
        obs: &[f32],
        is_first: bool,
        s: &mut ActLatent,
        explore: bool,
        rng: &mut Rng,
    ) -> Result<()> {
        self.act_net()?.step(obs, is_first, explore, rng, s);
        Ok(())
    }

    fn act_candle(
        &self,
        obs: &Tensor,
        is_first: bool,
        s: &mut CandleActState,
        explore: bool,
        rng: &mut Rng,
    ) -> Result<Vec<f32>> {
        self.observe(obs, is_first, s, rng)?;
        let mut feat = self.wm_frozen.rssm.state_feat(&s.latent)?;
        if let Some(c) = &s.context {
            feat = Tensor::cat(&[&feat, c], candle_core::D::Minus1)?;
        }
        let dist = self.actor_frozen.dist(&feat)?;
        let action = if explore {
            let eps = rng.normal_tensor(dist.mean.dims(), &self.dev)?;
            dist.sample(&eps)?
        } else {
            dist.mode()
        };
        let out = action.flatten_all()?.to_vec1::<f32>()?;
        s.action = action;
        Ok(out)
    }

    /// The posterior update of a candle acting step (from `obs` and the last action taken),
    /// without choosing an action: a planner chooses it from `s.latent`, then [`took`](Self::took).
    pub fn observe(
        &self,
        obs: &Tensor,
        is_first: bool,
        s: &mut CandleActState,
        rng: &mut Rng,
    ) -> Result<()> {
        let wm = &self.wm_frozen;
        let embed = wm.encoder.forward(obs)?;
        let first = Tensor::new(&[if is_first { 1.0f32 } else { 0.0 }], &self.dev)?;
        s.latent = wm
            .rssm
            .obs_step(&s.latent, &s.action, &embed, &first, rng)?;
        Ok(())
    }

    /// Records the action sent to the env, which the next posterior update conditions on.
    pub fn took(&self, s: &mut CandleActState, action: &[f32]) -> Result<()> {
        s.action = Tensor::from_vec(action.to_vec(), (1, action.len()), &self.dev)?;
        Ok(())
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::model::{DecoderConfig, EncoderConfig, MlpConfig, RssmConfig};

    /// A small pixel configuration for 64×64 frames (the reference's kernels, narrow channels).
    pub fn tiny_cfg() -> AgentConfig {
        let mut cfg = AgentConfig::default();
        cfg.model.encoder = EncoderConfig {
            cnn_depth: 4,
            ..Default::default()
        };
        cfg.model.decoder = DecoderConfig {
            cnn_depth: 4,
            ..Default::default()
        };
        cfg.model.rssm = RssmConfig {
            deter: 16,
            hidden: 16,
            stoch: 4,
            discrete: 4,
            ..Default::default()
        };
        cfg.model.reward_head = MlpConfig {
            layers: 2,
            units: 16,
        };
        cfg.behavior.actor = MlpConfig {
            layers: 2,
            units: 16,
        };
        cfg.behavior.critic = MlpConfig {
            layers: 2,
            units: 16,
        };
        cfg.behavior.imag_horizon = 4;
        cfg
    }

    pub fn random_batch(rng: &mut Rng, obs: &ObsSpace, b: usize, t: usize, a: usize) -> Batch {
        let dev = Device::Cpu;
        let obs = match obs {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => rng
                .uniform_tensor((b, t, *channels, *height, *width), -0.5, 0.5, &dev)
                .unwrap(),
            ObsSpace::State { dim } => rng.normal_tensor((b, t, *dim), &dev).unwrap(),
        };
        let mut first = vec![0f32; b * t];
        for i in 0..b {
            first[i * t] = 1.0;
        }
        Batch {
            obs,
            action: rng.uniform_tensor((b, t, a), -1.0, 1.0, &dev).unwrap(),
            reward: rng.normal_tensor((b, t), &dev).unwrap(),
            is_first: Tensor::from_vec(first, (b, t), &dev).unwrap(),
            context: None,
        }
    }

    fn every_trainable_variable_gets_a_gradient(mut cfg: AgentConfig, obs: ObsSpace) {
        let dev = Device::Cpu;
        let mut rng = Rng::new(0);
        // Let the reward loss reach the representation too, so all paths are exercised.
        cfg.model.reward_grad = true;
        let mut agent = Dreamer::new(&cfg, &obs, 2, &mut rng, &dev).unwrap();
        let before: Vec<(String, Vec<f32>)> = agent
            .store
            .vars()
            .iter()
            .map(|(n, v)| {
                (
                    n.clone(),
                    v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                )
            })
            .collect();
        let batch = random_batch(&mut rng, &obs, 3, 5, 2);
        let m = agent.update(&batch, &mut rng).unwrap();
        assert!(
            m.missing_grads.is_empty(),
            "no gradient: {:?}",
            m.missing_grads
        );
        assert!(m.model_loss.is_finite() && m.actor_loss.is_finite() && m.critic_loss.is_finite());
        // Every variable moved (the slow critic by the copy at update 0).
        for ((name, old), (_, var)) in before.iter().zip(agent.store.vars()) {
            let new: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let moved = old.iter().zip(&new).any(|(a, b)| a != b);
            assert!(moved, "{name} did not change after one update");
        }
        let n_opt = agent.model_opt.vars().len()
            + agent.actor_opt.vars().len()
            + agent.critic_opt.vars().len();
        let n_slow = agent.store.vars_with_prefix("critic_slow.").len();
        assert_eq!(n_opt + n_slow, agent.store.len());
    }

    #[test]
    fn every_trainable_variable_gets_a_gradient_pixels() {
        every_trainable_variable_gets_a_gradient(
            tiny_cfg(),
            ObsSpace::Pixels {
                height: 64,
                width: 64,
                channels: 3,
            },
        );
    }

    #[test]
    fn every_trainable_variable_gets_a_gradient_pixels_32() {
        let mut cfg = tiny_cfg();
        cfg.model.encoder.cnn_kernels = vec![4, 4, 4];
        cfg.model.decoder.cnn_kernels = vec![5, 6, 6];
        every_trainable_variable_gets_a_gradient(
            cfg,
            ObsSpace::Pixels {
                height: 32,
                width: 32,
                channels: 3,
            },
        );
    }

    #[test]
    fn kernel_lists_that_do_not_fit_the_frame_are_named() {
        let obs = |side| ObsSpace::Pixels {
            height: side,
            width: side,
            channels: 3,
        };
        let err = |cfg: &AgentConfig, side| {
            Dreamer::new(cfg, &obs(side), 2, &mut Rng::new(0), &Device::Cpu)
                .err()
                .expect("built a model that does not fit")
                .to_string()
        };
        // The reference's four layers on 32x32 frames: the encoder's last layer gets 2x2 inputs.
        let e = err(&tiny_cfg(), 32);
        assert!(
            e.contains("agent.model.encoder.cnn_kernels") && e.contains("[4, 4, 4]"),
            "{e}"
        );
        // A decoder that makes 32x32 frames for a 64x64 env.
        let mut cfg = tiny_cfg();
        cfg.model.decoder.cnn_kernels = vec![5, 6, 6];
        let e = err(&cfg, 64);
        assert!(
            e.contains("agent.model.decoder.cnn_kernels") && e.contains("makes 32x32"),
            "{e}"
        );
        cfg.model.decoder.cnn_kernels.clear();
        assert!(err(&cfg, 64).contains("agent.model.decoder.cnn_kernels"));
    }

    /// A NaN in a batch skips the world model's step (nothing changes: weights, moments, step
    /// count, reward normaliser), and the next clean batch trains as usual.
    #[test]
    fn a_nan_in_a_batch_skips_the_step_and_changes_nothing() {
        let dev = Device::Cpu;
        let mut rng = Rng::new(0);
        let obs = ObsSpace::State { dim: 5 };
        let mut cfg = tiny_cfg();
        cfg.behavior.reward_norm.momentum = 0.9;
        let mut agent = Dreamer::new(&cfg, &obs, 2, &mut rng, &dev).unwrap();
        agent
            .update(&random_batch(&mut rng, &obs, 3, 5, 2), &mut rng)
            .unwrap();
        let snapshot = |a: &Dreamer| -> Vec<Vec<f32>> {
            a.parameters()
                .unwrap()
                .iter()
                .chain(&a.training_state().unwrap().0)
                .map(|(_, t)| t.flatten_all().unwrap().to_vec1().unwrap())
                .collect()
        };
        let (before, steps, mag) = (
            snapshot(&agent),
            agent.model_opt.steps(),
            agent.reward_norm.mag,
        );
        let mut bad = random_batch(&mut rng, &obs, 3, 5, 2);
        let mut v: Vec<f32> = bad.obs.flatten_all().unwrap().to_vec1().unwrap();
        v[7] = f32::NAN;
        bad.obs = Tensor::from_vec(v, bad.obs.dims(), &dev).unwrap();
        let mut m = UpdateMetrics::default();
        let out = agent.update_model(&bad, &mut rng, &mut m).unwrap();
        assert_eq!(m.skipped_model, 1.0);
        assert_eq!(agent.model_opt.steps(), steps);
        assert!(
            snapshot(&agent) == before,
            "a skipped step changed the learner"
        );
        // A behaviour step from a NaN start is skipped too, and leaves the normaliser alone.
        let mut start = out.observed.flat_states().unwrap();
        let mut d: Vec<f32> = start.deter.flatten_all().unwrap().to_vec1().unwrap();
        d[3] = f32::NAN;
        start.deter = Tensor::from_vec(d, start.deter.dims(), &dev).unwrap();
        agent
            .update_behavior(&start, None, &mut rng, &mut m)
            .unwrap();
        assert_eq!((m.skipped_actor, m.skipped_critic), (1.0, 1.0));
        assert_eq!(agent.reward_norm.mag, mag);
        let m = agent
            .update(&random_batch(&mut rng, &obs, 3, 5, 2), &mut rng)
            .unwrap();
        assert_eq!(m.skipped_model + m.skipped_actor + m.skipped_critic, 0.0);
        assert!(m.model_loss.is_finite());
    }

    #[test]
    fn every_trainable_variable_gets_a_gradient_state() {
        every_trainable_variable_gets_a_gradient(tiny_cfg(), ObsSpace::State { dim: 5 });
    }

    #[test]
    fn reference_parameter_counts() {
        let dev = Device::Cpu;
        let mut rng = Rng::new(0);
        let obs = ObsSpace::Pixels {
            height: 64,
            width: 64,
            channels: 3,
        };
        let agent = Dreamer::new(&AgentConfig::default(), &obs, 6, &mut rng, &dev).unwrap();
        let count = |p: &str| -> usize {
            agent
                .store
                .vars_with_prefix(p)
                .iter()
                .map(|v| v.elem_count())
                .sum()
        };
        // reference notes §5.9 (walker, A = 6).
        assert_eq!(count("encoder."), 1_551_312);
        assert_eq!(count("rssm."), 1_247_248);
        assert_eq!(count("decoder."), 9_886_611);
        assert_eq!(count("heads.reward."), 971_601);
        assert_eq!(count("actor."), 976_012);
        assert_eq!(count("critic."), 971_601);
        assert_eq!(count("critic_slow."), 971_601);
        assert_eq!(agent.wm.embed_dim, 1536);
        assert_eq!(agent.wm.feat_dim(), 1224);
    }

    /// The host acting path follows the candle path step by step: same actions, latents and
    /// random draws over 20 steps with an `is_first` reset and an update (the weight copy) in
    /// between, exploring and not.
    fn host_acting_matches_candle_acting(obs: ObsSpace, precision: Precision) {
        let dev = Device::Cpu;
        let mut rng = Rng::new(2);
        let cfg = AgentConfig {
            precision,
            ..tiny_cfg()
        };
        let mut agent = Dreamer::new(&cfg, &obs, 2, &mut rng, &dev).unwrap();
        let mut host = agent.initial_act_state_host().unwrap();
        let mut cand = agent.initial_act_state_candle().unwrap();
        let (mut rng_h, mut rng_c) = (Rng::new(9), Rng::new(9));
        let close = |a: &[f32], b: &[f32], what: &str, i: usize| {
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-5, "step {i} {what}: {a:?} vs {b:?}");
            }
        };
        for i in 0..20 {
            if i == 10 {
                let batch = random_batch(&mut rng, &obs, 2, 4, 2);
                agent.update(&batch, &mut rng).unwrap();
            }
            let o = match &obs {
                ObsSpace::Pixels {
                    height,
                    width,
                    channels,
                } => rng.uniform_tensor((1, *channels, *height, *width), -0.5, 0.5, &dev),
                ObsSpace::State { dim } => rng.normal_tensor((1, *dim), &dev),
            }
            .unwrap();
            let (first, explore) = (i == 0 || i == 13, i % 3 != 0);
            let ah = agent
                .act(&o, first, &mut host, explore, &mut rng_h)
                .unwrap();
            let ac = agent
                .act(&o, first, &mut cand, explore, &mut rng_c)
                .unwrap();
            close(&ah, &ac, "action", i);
            assert_eq!(
                rng_h.state(),
                rng_c.state(),
                "step {i}: random draws differ"
            );
            let (ActState::Host(h), ActState::Candle(CandleActState { latent, .. })) =
                (&host, &cand)
            else {
                unreachable!()
            };
            let deter: Vec<f32> = latent.deter.flatten_all().unwrap().to_vec1().unwrap();
            close(&h.deter, &deter, "deter", i);
            let onehot: Vec<f32> = latent.stoch.flatten_all().unwrap().to_vec1().unwrap();
            let classes = agent.cfg.model.rssm.discrete;
            let idx = reverie_nn::kernels::plan::onehot_indices(&onehot, classes);
            assert_eq!(h.stoch, idx, "step {i}: stoch");
        }
    }

    const PIXELS: ObsSpace = ObsSpace::Pixels {
        height: 64,
        width: 64,
        channels: 3,
    };

    #[test]
    fn host_acting_matches_candle_acting_state() {
        host_acting_matches_candle_acting(ObsSpace::State { dim: 5 }, Precision::Fp32);
    }

    #[test]
    fn host_acting_matches_candle_acting_pixels() {
        host_acting_matches_candle_acting(PIXELS, Precision::Fp32);
    }

    #[test]
    fn host_acting_matches_candle_acting_bf16() {
        host_acting_matches_candle_acting(ObsSpace::State { dim: 5 }, Precision::Bf16);
        host_acting_matches_candle_acting(PIXELS, Precision::Bf16);
    }

    /// A bf16 agent and its fp32 twin (the same weights: initialisation does not depend on the
    /// precision) compute world-model and actor-critic losses within bf16's rounding of each
    /// other, but not equal ones, and act alike over a fixed episode.
    #[test]
    fn bf16_agent_tracks_its_fp32_twin() {
        let dev = Device::Cpu;
        let mut twins: Vec<Dreamer> = [Precision::Fp32, Precision::Bf16]
            .into_iter()
            .map(|precision| {
                let cfg = AgentConfig {
                    precision,
                    ..tiny_cfg()
                };
                Dreamer::new(&cfg, &PIXELS, 2, &mut Rng::new(4), &dev).unwrap()
            })
            .collect();
        let (f, b) = (&twins[0], &twins[1]);
        for ((n, vf), (_, vb)) in f.store.vars().iter().zip(b.store.vars()) {
            let d = (vf.as_tensor() - vb.as_tensor()).unwrap().abs().unwrap();
            assert_eq!(d.max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0, "{n}");
        }
        let batch = random_batch(&mut Rng::new(5), &PIXELS, 3, 6, 2);
        let losses = |a: &mut Dreamer| -> Vec<f32> {
            let (_, out, m) = a.wm.loss(&batch, &mut Rng::new(6)).unwrap();
            let start = out.detach().unwrap().observed.flat_states().unwrap();
            let (_, _, ac, _) = a.ac_losses(&start, &mut Rng::new(7)).unwrap();
            vec![
                m.obs_loss,
                m.reward_loss,
                m.kl_loss,
                ac.actor_loss,
                ac.critic_loss,
            ]
        };
        let (lf, lb) = (losses(&mut twins[0]), losses(&mut twins[1]));
        // Measured: obs 11850.41 vs 11850.40, reward 1.58622 vs 1.58634, actor 0.02319 vs
        // 0.02273, critic 0.913655 vs 0.913705; actions within 6.3e-4.
        for (i, (x, y)) in lf.iter().zip(&lb).enumerate() {
            assert!(
                (x - y).abs() <= 1e-2 * x.abs() + 2e-3,
                "loss {i}: fp32 {x} vs bf16 {y}"
            );
        }
        assert_ne!(
            lf, lb,
            "bf16 losses equal the fp32 ones: nothing was rounded"
        );
        // Evaluation acting over 30 steps of one episode from the same frames.
        let mut frames = Rng::new(8);
        let mut states: Vec<ActState> = twins
            .iter_mut()
            .map(|a| a.initial_act_state().unwrap())
            .collect();
        let mut worst = 0.0f32;
        for i in 0..30 {
            let o = frames
                .uniform_tensor((1, 3, 64, 64), -0.5, 0.5, &dev)
                .unwrap();
            let acts: Vec<Vec<f32>> = twins
                .iter_mut()
                .zip(&mut states)
                .map(|(a, s)| a.act(&o, i == 0, s, false, &mut Rng::new(9)).unwrap())
                .collect();
            for (x, y) in acts[0].iter().zip(&acts[1]) {
                worst = worst.max((x - y).abs());
            }
        }
        assert!(worst < 1e-2, "actions of the twins differ by up to {worst}");
    }

    /// Acting, on both paths: evaluation is deterministic for a seed, follows the observation,
    /// and exploring samples around it (|a| <= 1 needs no test: tanh and the clamp give it).
    #[test]
    fn acting_is_seeded_follows_the_observation_and_explores() {
        let dev = Device::Cpu;
        let mut rng = Rng::new(1);
        let obs = ObsSpace::State { dim: 3 };
        let mut agent = Dreamer::new(&tiny_cfg(), &obs, 2, &mut rng, &dev).unwrap();
        // An untrained posterior is near uniform, so the same draws often pick the same latents
        // for different observations: far-apart inputs over 20 steps (8 of the 20 actions differ).
        let inputs: Vec<Tensor> = (0..20)
            .map(|_| {
                rng.normal_tensor((1, 3), &dev)
                    .unwrap()
                    .affine(5.0, 0.0)
                    .unwrap()
            })
            .collect();
        let flipped: Vec<Tensor> = inputs
            .iter()
            .map(|o| o.affine(-1.0, 0.0).unwrap())
            .collect();
        for host in [true, false] {
            // 20 steps from a fresh state and draws seeded 7.
            let run = |agent: &mut Dreamer, inputs: &[Tensor], explore: bool| {
                let mut st = if host {
                    agent.initial_act_state_host().unwrap()
                } else {
                    agent.initial_act_state_candle().unwrap()
                };
                let mut draws = Rng::new(7);
                let actions: Vec<Vec<f32>> = inputs
                    .iter()
                    .enumerate()
                    .map(|(i, o)| agent.act(o, i == 0, &mut st, explore, &mut draws).unwrap())
                    .collect();
                assert!(actions.iter().all(|a| a.len() == 2));
                actions
            };
            let eval = run(&mut agent, &inputs, false);
            assert_eq!(
                eval,
                run(&mut agent, &inputs, false),
                "host {host}: eval not seeded"
            );
            assert_ne!(
                eval,
                run(&mut agent, &flipped, false),
                "host {host}: actions ignore the observation"
            );
            let explore = run(&mut agent, &inputs, true);
            assert!(
                eval.iter().zip(&explore).all(|(e, x)| e != x),
                "host {host}: an exploring action equals the eval one: {eval:?} vs {explore:?}"
            );
        }
    }
}
