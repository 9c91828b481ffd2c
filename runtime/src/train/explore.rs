//! The host side of an explorer plugin during reward-free pre-training: which tensors it is
//! given, when it trains, and where its reward enters the learner.
//!
//! Per update (docs/plugins.md, "Explorer"):
//! * an explorer that **relabels** (`RV_CAP_RELABEL` without `RV_CAP_REWARD`; ICM, RND) trains on
//!   the replayed batch and then rewrites the batch's rewards, before the world-model step, so
//!   the reward head learns its reward and the actor-critic uses the head;
//! * any other explorer trains after the world-model step on that step's outputs, and with
//!   `RV_CAP_REWARD` scores the imagined states directly (LBS, P2E, APT); with
//!   `RV_CAP_REWARD_VJP` its gradient reaches the actor through [`ImaginedReward::vjp`];
//! * `RV_CAP_RANDOM_ACTIONS` (the random baseline) acts uniformly and trains only the world model.

use anyhow::{bail, Context, Result};
use candle_core::{Device, DeviceLocation, Tensor, D};
use reverie_sdk::author::{TensorData, TensorRef};
use reverie_sdk::{
    RvExplorerDims, RV_CAP_CONTEXT, RV_CAP_RANDOM_ACTIONS, RV_CAP_REGRESS_CONTEXT, RV_CAP_RELABEL,
    RV_CAP_REWARD, RV_CAP_REWARD_VJP, RV_CAP_STATE, RV_CAP_SUCCESSOR_FEATURES, RV_DEVICE_CPU,
    RV_DEVICE_CUDA,
};

use super::dreamer::ImaginedReward;
use crate::behavior::Imagined;
use crate::model::{Batch, ObsSpace, WmOutputs, WorldModel};
use crate::plugin::{Descriptor, Explorer, Library, Registry};

/// Inputs of a replayed batch, available before the world-model step.
pub const REPLAY_INPUTS: &[&str] = &["obs", "embed", "action", "is_first", "context"];
/// Inputs computed by the world-model step (for explorers that do not relabel).
pub const MODEL_INPUTS: &[&str] = &[
    "feat",
    "deter",
    "stoch",
    "kl",
    "post_logits",
    "prior_logits",
];
/// Inputs of imagined sequences (`reward`, `reward_vjp`).
pub const IMAGINED_INPUTS: &[&str] = &["feat", "deter", "stoch", "action", "context"];

/// A host tensor handed to a plugin: shape and f32 data.
struct Input {
    name: &'static str,
    shape: Vec<i64>,
    data: Vec<f32>,
}

impl Input {
    fn of(name: &'static str, t: &Tensor) -> Result<Self> {
        Ok(Input {
            name,
            shape: t.dims().iter().map(|&d| d as i64).collect(),
            data: t.detach().flatten_all()?.to_vec1::<f32>()?,
        })
    }
}

fn views(inputs: &[Input]) -> Vec<(&str, TensorRef<'_>)> {
    inputs
        .iter()
        .map(|i| {
            (
                i.name,
                TensorRef {
                    shape: &i.shape,
                    data: TensorData::F32(&i.data),
                },
            )
        })
        .collect()
}

/// Finds an explorer by id (`org.reverie.explorer.lbs`), short name (`lbs`) or library path
/// (a file holding exactly one explorer).
pub fn resolve(registry: &Registry, name: &str) -> Result<Descriptor> {
    let path = std::path::Path::new(name);
    if name.contains('/') || name.ends_with(".so") || name.ends_with(".dylib") {
        let lib =
            Library::load(path).with_context(|| format!("loading explorer library {name}"))?;
        let mut explorers = lib
            .plugins
            .into_iter()
            .filter(|d| d.kind == crate::plugin::Kind::Explorer);
        return match (explorers.next(), explorers.next()) {
            (Some(d), None) => Ok(d),
            (None, _) => bail!("{name} holds no explorer"),
            (Some(a), Some(b)) => bail!(
                "{name} holds several explorers ({}, {}, ...); name one by its id",
                a.id,
                b.id
            ),
        };
    }
    let id = if name.contains('.') {
        name.to_string()
    } else {
        format!("org.reverie.explorer.{name}")
    };
    Ok(registry.descriptor(&id)?)
}

fn batch_context(batch: &Batch) -> Result<&Tensor> {
    batch
        .context
        .as_ref()
        .context("the replayed batch carries no context (the run has no skill explorer)")
}

/// A live explorer and how the host drives it.
pub struct ExplorerHost {
    plugin: Explorer,
    desc: Descriptor,
}

impl ExplorerHost {
    /// Creates the explorer for a world model on `dev` (the plugin's device hint), checking that
    /// the host can give every input it declares in the calls its capabilities imply.
    pub fn new(
        desc: Descriptor,
        config_toml: &str,
        wm: &WorldModel,
        seed: u64,
        dev: &Device,
    ) -> Result<Self> {
        let f = desc.flags;
        if f & (RV_CAP_RELABEL | RV_CAP_REWARD | RV_CAP_RANDOM_ACTIONS) == 0 {
            bail!(
                "explorer {} gives no reward: it needs RV_CAP_REWARD (imagined states), \
                 RV_CAP_RELABEL (replayed batches) or RV_CAP_RANDOM_ACTIONS",
                desc.id
            );
        }
        if f & RV_CAP_REWARD_VJP != 0 && !desc.inputs.iter().any(|n| n == "feat") {
            bail!(
                "explorer {} has RV_CAP_REWARD_VJP but does not declare `feat`: the host asks for \
                 dL/dfeat",
                desc.id
            );
        }
        if desc.inputs.iter().any(|n| n == "context") && f & RV_CAP_CONTEXT == 0 {
            bail!(
                "explorer {} declares input `context` without RV_CAP_CONTEXT: a context exists only \
                 for explorers that give one",
                desc.id
            );
        }
        let relabels = f & RV_CAP_RELABEL != 0 && f & RV_CAP_REWARD == 0;
        let allowed: Vec<&str> = if relabels {
            REPLAY_INPUTS.to_vec()
        } else {
            REPLAY_INPUTS.iter().chain(MODEL_INPUTS).copied().collect()
        };
        for name in &desc.inputs {
            if !allowed.contains(&name.as_str()) {
                let when = if relabels {
                    "before the world-model step (it relabels replayed rewards)"
                } else {
                    "to an explorer"
                };
                bail!(
                    "explorer {} declares input `{name}`, which the host does not provide {when}; \
                     it provides: {}",
                    desc.id,
                    allowed.join(", ")
                );
            }
        }
        let r = &wm.rssm;
        let (obs_channels, obs_height, obs_width, obs_state_dim) = match wm.obs_space {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => (channels as u32, height as u32, width as u32, 0),
            ObsSpace::State { dim } => (0, 0, 0, dim as u32),
        };
        let (device, device_ordinal) = match dev.location() {
            DeviceLocation::Cuda { gpu_id } => (RV_DEVICE_CUDA, gpu_id as u32),
            _ => (RV_DEVICE_CPU, 0),
        };
        let dims = RvExplorerDims {
            struct_size: 0,
            device,
            device_ordinal,
            obs_channels,
            obs_height,
            obs_width,
            obs_state_dim,
            feat_dim: wm.feat_dim() as u32,
            deter_dim: r.cfg.deter as u32,
            stoch_dim: r.stoch_dim() as u32,
            embed_dim: wm.embed_dim as u32,
            action_dim: wm.action_dim as u32,
            seed,
        };
        let plugin = Explorer::create(desc.clone(), config_toml, dims)?;
        Ok(ExplorerHost { plugin, desc })
    }

    pub fn descriptor(&self) -> &Descriptor {
        &self.desc
    }

    /// The host acts uniformly at random and trains only the world model.
    pub fn random_actions(&self) -> bool {
        self.desc.flags & RV_CAP_RANDOM_ACTIONS != 0
    }

    /// Rewards come from relabelled replay through the reward head.
    pub fn relabels(&self) -> bool {
        self.desc.flags & RV_CAP_RELABEL != 0 && self.desc.flags & RV_CAP_REWARD == 0
    }

    /// The actor-critic scores imagined states with the explorer's own reward.
    pub fn rewards_imagination(&self) -> bool {
        self.desc.flags & RV_CAP_REWARD != 0
    }

    /// Size of the policy context (0 without `RV_CAP_CONTEXT`).
    pub fn context_dim(&self) -> usize {
        self.plugin.context_dim()
    }

    /// Whether the critic predicts successor features (`RV_CAP_SUCCESSOR_FEATURES`).
    pub fn successor_features(&self) -> bool {
        self.desc.flags & RV_CAP_SUCCESSOR_FEATURES != 0
    }

    /// A fresh context (an episode's skill).
    pub fn sample_context(&mut self) -> Result<Vec<f32>> {
        Ok(self.plugin.sample_context()?)
    }

    /// Whether the explorer can choose a task's context (`RV_CAP_REGRESS_CONTEXT`).
    pub fn regresses_context(&self) -> bool {
        self.desc.flags & RV_CAP_REGRESS_CONTEXT != 0
    }

    /// The context that best solves a task, from `N` replayed steps: posterior features
    /// `feat` (N, F), the task's `reward` (N) and `log_lik` (N, K), the actor's log-likelihood
    /// of each replayed action under each unit context.
    pub fn regress_context(
        &mut self,
        feat: &Tensor,
        reward: &Tensor,
        log_lik: &Tensor,
    ) -> Result<Vec<f32>> {
        let inputs = [
            Input::of("feat", feat)?,
            Input::of("reward", reward)?,
            Input::of("log_lik", log_lik)?,
        ];
        Ok(self.plugin.regress_context(&views(&inputs))?)
    }

    /// The plugin's state blob, if it keeps one (`RV_CAP_STATE`).
    pub fn save(&self) -> Result<Option<Vec<u8>>> {
        if self.desc.flags & RV_CAP_STATE == 0 {
            return Ok(None);
        }
        Ok(Some(self.plugin.save()?))
    }

    /// Restores a blob from [`save`](Self::save).
    pub fn load(&mut self, blob: &[u8]) -> Result<()> {
        Ok(self.plugin.load(blob)?)
    }

    fn declared(&self, name: &str) -> bool {
        self.desc.inputs.iter().any(|n| n == name)
    }

    fn replay_inputs(&self, batch: &Batch, wm: &WorldModel) -> Result<Vec<Input>> {
        let mut v = Vec::new();
        for &name in REPLAY_INPUTS {
            if !self.declared(name) {
                continue;
            }
            v.push(match name {
                "obs" => Input::of(name, &batch.obs)?,
                "embed" => Input::of(name, &wm.embed(&batch.obs)?)?,
                "action" => Input::of(name, &batch.action)?,
                "is_first" => Input::of(name, &batch.is_first)?,
                _ => Input::of(name, batch_context(batch)?)?,
            });
        }
        Ok(v)
    }

    /// The explorer a snapshot was pre-trained with (its metadata's `explorer`, the loaded plugin
    /// of the same version), restored from the snapshot's `explorer_state` when `restore`.
    pub fn from_snapshot(
        registry: &Registry,
        dir: &std::path::Path,
        wm: &WorldModel,
        seed: u64,
        dev: &Device,
        restore: bool,
    ) -> Result<Self> {
        use crate::checkpoint;
        let name = dir.display();
        let md = checkpoint::read_metadata(&dir.join(checkpoint::AGENT_FILE))
            .with_context(|| format!("reading the snapshot {name}"))?;
        let (id, version) = match (md.get("explorer"), md.get("explorer_version")) {
            (Some(i), Some(v)) => (i, v),
            _ => bail!("{name} names no explorer: it is not a pre-training snapshot"),
        };
        let snap: super::Config =
            serde_json::from_str(md.get("config").context("the snapshot has no config")?)?;
        let desc = resolve(registry, id)?;
        if desc.version != *version {
            bail!(
                "snapshot {name} was pre-trained with explorer {id} {version}, but {} is loaded; \
                 use the plugin version that wrote it",
                desc.version
            );
        }
        let config = snap.explore.map(|e| e.config).unwrap_or_default();
        let mut x = ExplorerHost::new(desc, &config, wm, seed, dev)
            .with_context(|| format!("creating explorer {id}"))?;
        if restore {
            let state = checkpoint::load(&dir.join(checkpoint::STATE_FILE))?;
            if let Some(blob) = state.tensors.get("explorer_state") {
                x.load(&blob.to_vec1::<u8>()?)
                    .with_context(|| format!("restoring explorer {id} from snapshot {name}"))?;
            }
        }
        Ok(x)
    }

    /// The explorer's rewards (B, T) of a replayed batch without training it (for analysis): a
    /// relabelling explorer's relabelled rewards, or a scoring explorer's reward of the
    /// posterior states along the batch (state t entered by the batch's action t).
    pub fn replayed_rewards(
        &mut self,
        batch: &Batch,
        wm: &WorldModel,
        noise: &mut dyn reverie_nn::Noise,
    ) -> Result<Tensor> {
        let (b, t) = batch.dims();
        if self.relabels() {
            let inputs = self.replay_inputs(batch, wm)?;
            let r = self.plugin.relabel(&views(&inputs), b, t)?;
            return Ok(Tensor::from_vec(r, (b, t), batch.reward.device())?);
        }
        if !self.rewards_imagination() {
            bail!(
                "explorer {} gives no reward of states (random actions)",
                self.desc.id
            );
        }
        if t < 2 {
            bail!("a batch of {t} step(s): a scored trajectory needs at least 2");
        }
        let post = wm.rssm.observe(
            &wm.embed(&batch.obs)?,
            &batch.action,
            &batch.is_first,
            noise,
        )?;
        let at = |x: &Tensor, i: usize| -> Result<Tensor> { Ok(x.narrow(1, i, 1)?.squeeze(1)?) };
        let imag = Imagined {
            states: (0..t)
                .map(|i| {
                    Ok(crate::model::State {
                        stoch: at(&post.stoch, i)?,
                        deter: at(&post.deter, i)?,
                    })
                })
                .collect::<Result<_>>()?,
            dists: vec![],
            actions: (1..t)
                .map(|i| at(&batch.action, i))
                .collect::<Result<_>>()?,
            context: None,
        };
        Ok(self.reward(&imag)?.t()?.contiguous()?)
    }

    /// Before the world-model step (relabelling explorers): trains on the batch, then replaces
    /// its rewards with the explorer's. `wm` is the frozen view (embeddings without a graph).
    pub fn relabel(&mut self, batch: &mut Batch, wm: &WorldModel) -> Result<Vec<(String, f64)>> {
        let inputs = self.replay_inputs(batch, wm)?;
        let metrics = self.plugin.train(&views(&inputs))?;
        let (b, t) = batch.dims();
        let r = self.plugin.relabel(&views(&inputs), b, t)?;
        batch.reward = Tensor::from_vec(r, (b, t), batch.reward.device())?;
        Ok(metrics)
    }

    /// After the world-model step (other explorers): trains on the batch and the step's outputs.
    pub fn train(&mut self, batch: &Batch, out: &WmOutputs) -> Result<Vec<(String, f64)>> {
        let mut inputs = Vec::new();
        for &name in REPLAY_INPUTS.iter().chain(MODEL_INPUTS) {
            if !self.declared(name) {
                continue;
            }
            let o = &out.observed;
            inputs.push(match name {
                "obs" => Input::of(name, &batch.obs)?,
                "embed" => Input::of(name, &out.embed)?,
                "action" => Input::of(name, &batch.action)?,
                "is_first" => Input::of(name, &batch.is_first)?,
                "context" => Input::of(name, batch_context(batch)?)?,
                "feat" => Input::of(name, &out.feat)?,
                "deter" => Input::of(name, &o.deter)?,
                "stoch" => Input::of(name, &o.stoch)?,
                "kl" => Input::of(name, &out.kl)?,
                "post_logits" => Input::of(name, &o.post_logits.flatten_from(2)?)?,
                _ => Input::of(name, &o.prior_logits.flatten_from(2)?)?,
            });
        }
        Ok(self.plugin.train(&views(&inputs))?)
    }

    /// The declared imagined inputs, each [N, T, ...] with T = H + 1.
    fn imagined_inputs(&self, imag: &Imagined) -> Result<Vec<Input>> {
        let mut v = Vec::new();
        let steps = |f: &dyn Fn(usize) -> Result<Tensor>| -> Result<Tensor> {
            let parts: Vec<Tensor> = (0..imag.states.len()).map(f).collect::<Result<_>>()?;
            Ok(Tensor::stack(&parts, 1)?)
        };
        for &name in IMAGINED_INPUTS {
            if !self.declared(name) {
                continue;
            }
            let t = match name {
                "feat" => steps(&|t| {
                    let s = &imag.states[t];
                    Ok(Tensor::cat(
                        &[s.stoch.detach(), s.deter.detach()],
                        D::Minus1,
                    )?)
                })?,
                "deter" => steps(&|t| Ok(imag.states[t].deter.detach()))?,
                "stoch" => steps(&|t| Ok(imag.states[t].stoch.detach()))?,
                "context" => {
                    let c = imag
                        .context
                        .as_ref()
                        .context("imagination carries no context")?;
                    steps(&|_| Ok(c.clone()))?
                }
                // The action that led into state t; none into the start state.
                _ => steps(&|t| {
                    Ok(match t {
                        0 => imag.actions[0].zeros_like()?,
                        _ => imag.actions[t - 1].detach(),
                    })
                })?,
            };
            v.push(Input::of(name, &t)?);
        }
        Ok(v)
    }
}

impl ImaginedReward for ExplorerHost {
    fn reward(&mut self, imag: &Imagined) -> Result<Tensor> {
        let inputs = self.imagined_inputs(imag)?;
        let (t, n) = (imag.states.len(), imag.states[0].deter.dim(0)?);
        let r = self.plugin.reward(&views(&inputs), n, t)?;
        let dev = imag.states[0].deter.device();
        Ok(Tensor::from_vec(r, (n, t), dev)?.t()?.contiguous()?)
    }

    fn vjp(&mut self, imag: &Imagined, grad: &Tensor) -> Result<Option<Vec<(Tensor, Tensor)>>> {
        if self.desc.flags & RV_CAP_REWARD_VJP == 0 {
            return Ok(None);
        }
        let inputs = self.imagined_inputs(imag)?;
        let (t, n) = (imag.states.len(), imag.states[0].deter.dim(0)?);
        let g: Vec<f32> = grad.t()?.contiguous()?.flatten_all()?.to_vec1()?;
        let mut out = self
            .plugin
            .reward_vjp(&views(&inputs), &g, n, t, &["feat"])?;
        let s = imag.states[0].stoch.dim(1)?;
        let d = imag.states[0].deter.dim(1)?;
        let dev = imag.states[0].deter.device();
        let gf = Tensor::from_vec(out.remove(0), (n, t, s + d), dev)?;
        (0..t)
            .map(|i| {
                let step = gf.narrow(1, i, 1)?.squeeze(1)?;
                Ok((step.narrow(1, 0, s)?, step.narrow(1, s, d)?))
            })
            .collect::<Result<Vec<_>>>()
            .map(Some)
    }

    fn contexts(&mut self, n: usize) -> Result<Option<Tensor>> {
        let k = self.context_dim();
        if k == 0 {
            return Ok(None);
        }
        let mut v = Vec::with_capacity(n * k);
        for _ in 0..n {
            v.extend(self.sample_context()?);
        }
        Ok(Some(Tensor::from_vec(
            v,
            (n, k),
            &candle_core::Device::Cpu,
        )?))
    }
}
