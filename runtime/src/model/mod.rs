//! The DreamerV2 world model (reference notes §5): CNN (or MLP) encoder, RSSM with a layer-norm GRU
//! and 32×32 straight-through discrete latents, transposed-conv (or MLP) decoder, reward head,
//! and the KL-balanced loss with free nats on the batch mean.

mod config;
mod rssm;

pub use config::{
    DecoderConfig, EncoderConfig, KlConfig, LossScales, MlpConfig, ModelConfig, RssmConfig,
};
pub use rssm::{Observed, Rssm, State};

use candle_core::{Result, Tensor};
use reverie_nn::dist::{categorical_entropy, categorical_kl, unit_normal_log_prob};
use reverie_nn::layers::elu;
use reverie_nn::{Conv2d, ConvTranspose2d, Linear, Mlp, Noise, Vb};

/// What the world model observes.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ObsSpace {
    /// u8 frames, stored H×W×C, fed to the model as C×H×W in [−0.5, 0.5].
    Pixels {
        height: usize,
        width: usize,
        channels: usize,
    },
    /// f32 state vector.
    State { dim: usize },
}

/// A training batch, batch-major (B, T, ...), already pre-processed.
#[derive(Clone, Debug)]
pub struct Batch {
    /// Pixels (B, T, C, H, W) in [−0.5, 0.5] or states (B, T, D).
    pub obs: Tensor,
    /// (B, T, A): the action that led to obs_t (zeros at episode start).
    pub action: Tensor,
    /// (B, T): the reward received on entering obs_t.
    pub reward: Tensor,
    /// (B, T) as f32 0/1.
    pub is_first: Tensor,
    /// (B, T, K): the policy context the agent acted with (skill agents only).
    pub context: Option<Tensor>,
}

impl Batch {
    pub fn dims(&self) -> (usize, usize) {
        let d = self.reward.dims();
        (d[0], d[1])
    }
}

pub enum Encoder {
    Cnn(Vec<Conv2d>),
    Mlp(Mlp),
}

impl Encoder {
    fn new(vb: &mut Vb, cfg: &ModelConfig, obs: &ObsSpace) -> Result<(Self, usize)> {
        match obs {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => {
                let kernels = &cfg.encoder.cnn_kernels;
                if kernels.is_empty() || cfg.encoder.cnn_depth == 0 {
                    return Err(candle_core::Error::Msg(format!(
                        "agent.model.encoder: cnn_kernels {kernels:?} and cnn_depth {} must be \
                         non-empty and at least 1",
                        cfg.encoder.cnn_depth
                    )));
                }
                let mut convs = Vec::new();
                let (mut c, mut h, mut w) = (*channels, *height, *width);
                for (i, &k) in kernels.iter().enumerate() {
                    if k == 0 || h < k || w < k {
                        return Err(candle_core::Error::Msg(format!(
                            "agent.model.encoder.cnn_kernels = {kernels:?} does not fit \
                             {height}x{width} frames: layer {i} (kernel {k}, stride 2) gets \
                             {h}x{w} inputs; use [4, 4, 4] for 32x32 and [4, 4, 4, 4] for 64x64"
                        )));
                    }
                    let out = cfg.encoder.cnn_depth << i;
                    convs.push(Conv2d::new(&mut vb.pp(&format!("conv{i}")), c, out, k, 2)?);
                    c = out;
                    h = (h - k) / 2 + 1;
                    w = (w - k) / 2 + 1;
                }
                Ok((Encoder::Cnn(convs), c * h * w))
            }
            ObsSpace::State { dim } => {
                let m = Mlp::new(
                    vb,
                    *dim,
                    cfg.encoder.mlp_units,
                    cfg.encoder.mlp_layers,
                    None,
                )?;
                Ok((Encoder::Mlp(m), cfg.encoder.mlp_units))
            }
        }
    }

    /// (N, C, H, W) or (N, D) → (N, embed). Embeddings are flattened in C, H, W order (Q2).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Encoder::Cnn(convs) => {
                let mut h = x.clone();
                for c in convs {
                    h = elu(&c.forward(&h)?)?;
                }
                h.flatten_from(1)
            }
            Encoder::Mlp(m) => m.forward(x),
        }
    }
}

pub enum Decoder {
    Cnn {
        lin: Linear,
        convs: Vec<ConvTranspose2d>,
    },
    Mlp(Mlp),
}

impl Decoder {
    fn new(vb: &mut Vb, cfg: &ModelConfig, obs: &ObsSpace, feat: usize) -> Result<Self> {
        match obs {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => {
                let d = cfg.decoder.cnn_depth;
                let kernels = &cfg.decoder.cnn_kernels;
                let n = kernels.len();
                // Stride-2 transposed convolutions from a 1x1 map: side ← 2·(side − 1) + k.
                let side = kernels.iter().fold(1, |s, &k| 2 * (s - 1) + k);
                if n == 0 || d == 0 || kernels.contains(&0) || side != *height || side != *width {
                    return Err(candle_core::Error::Msg(format!(
                        "agent.model.decoder.cnn_kernels = {kernels:?} (cnn_depth {d}) makes \
                         {side}x{side} frames, but the env's are {height}x{width}; use \
                         [5, 6, 6] for 32x32 and [5, 5, 6, 6] for 64x64"
                    )));
                }
                let lin = Linear::new(&mut vb.pp("lin"), feat, 32 * d, true)?;
                let mut convs = Vec::new();
                let mut c = 32 * d;
                for (i, &k) in kernels.iter().enumerate() {
                    let out = if i + 1 == n {
                        *channels
                    } else {
                        d << (n - 2 - i)
                    };
                    convs.push(ConvTranspose2d::new(
                        &mut vb.pp(&format!("convt{i}")),
                        c,
                        out,
                        k,
                        2,
                    )?);
                    c = out;
                }
                Ok(Decoder::Cnn { lin, convs })
            }
            ObsSpace::State { dim } => Ok(Decoder::Mlp(Mlp::new(
                vb,
                feat,
                cfg.decoder.mlp_units,
                cfg.decoder.mlp_layers,
                Some(*dim),
            )?)),
        }
    }

    /// (N, feat) → the mean of the observation distribution.
    pub fn forward(&self, feat: &Tensor) -> Result<Tensor> {
        match self {
            Decoder::Cnn { lin, convs } => {
                let n = feat.dim(0)?;
                let mut h = lin.forward(feat)?;
                let c = h.dim(1)?;
                h = h.reshape((n, c, 1, 1))?;
                for conv in convs {
                    // Quirk Q1 (kept): the reference applies ELU after the last transposed conv
                    // too, so the predicted mean lies in (−1, ∞).
                    h = elu(&conv.forward(&h)?)?;
                }
                Ok(h)
            }
            Decoder::Mlp(m) => m.forward(feat),
        }
    }
}

/// Everything the loss computed that later stages (imagination, explorers) need.
pub struct WmOutputs {
    pub observed: Observed,
    /// (B, T, feat) posterior features [stoch, deter].
    pub feat: Tensor,
    /// (B, T) KL(post ‖ sg(prior)) per step (summed over groups).
    pub kl: Tensor,
    pub embed: Tensor,
}

impl WmOutputs {
    /// The same outputs without their graphs.
    pub fn detach(&self) -> Result<WmOutputs> {
        let o = &self.observed;
        Ok(WmOutputs {
            observed: Observed {
                post_logits: o.post_logits.detach(),
                prior_logits: o.prior_logits.detach(),
                stoch: o.stoch.detach(),
                deter: o.deter.detach(),
            },
            feat: self.feat.detach(),
            kl: self.kl.detach(),
            embed: self.embed.detach(),
        })
    }
}

#[derive(Clone, Debug, Default)]
pub struct WmMetrics {
    pub loss: f32,
    pub kl_loss: f32,
    pub obs_loss: f32,
    pub reward_loss: f32,
    pub model_kl: f32,
    pub prior_ent: f32,
    pub post_ent: f32,
}

/// KL balancing (balance 0.8, forward = False; reference notes §5.6) with free nats:
/// `lhs = KL(post ‖ sg(prior))`, `rhs = KL(sg(post) ‖ prior)`, loss = (1−balance)·max(mean lhs,
/// free) + balance·max(mean rhs, free) (on the batch means when `free_avg`, the reference's
/// setting). Logits (..., groups, classes). Returns (loss, per-step lhs KL).
pub fn kl_balance(post: &Tensor, prior: &Tensor, kl: &KlConfig) -> Result<(Tensor, Tensor)> {
    let kl_lhs = categorical_kl(post, &prior.detach())?;
    let kl_rhs = categorical_kl(&post.detach(), prior)?;
    let (lhs, rhs) = if kl.free_avg {
        let free = Tensor::new(kl.free as f32, post.device())?;
        (
            kl_lhs.mean_all()?.maximum(&free)?,
            kl_rhs.mean_all()?.maximum(&free)?,
        )
    } else {
        (
            kl_lhs.maximum(kl.free)?.mean_all()?,
            kl_rhs.maximum(kl.free)?.mean_all()?,
        )
    };
    let mix = 1.0 - kl.balance;
    let loss = ((lhs * mix)? + (rhs * (1.0 - mix))?)?;
    Ok((loss, kl_lhs))
}

pub struct WorldModel {
    pub cfg: ModelConfig,
    pub obs_space: ObsSpace,
    pub action_dim: usize,
    pub encoder: Encoder,
    pub rssm: Rssm,
    pub decoder: Decoder,
    pub reward: Mlp,
    pub embed_dim: usize,
}

impl WorldModel {
    /// Parameters: `encoder.*`, `rssm.*`, `decoder.*`, `heads.reward.*`.
    pub fn new(vb: &mut Vb, cfg: &ModelConfig, obs: &ObsSpace, action_dim: usize) -> Result<Self> {
        let (encoder, embed_dim) = Encoder::new(&mut vb.pp("encoder"), cfg, obs)?;
        let rssm = Rssm::new(&mut vb.pp("rssm"), &cfg.rssm, action_dim, embed_dim)?;
        let feat = rssm.feat_dim();
        let decoder = Decoder::new(&mut vb.pp("decoder"), cfg, obs, feat)?;
        let reward = Mlp::new(
            &mut vb.pp("heads").pp("reward"),
            feat,
            cfg.reward_head.units,
            cfg.reward_head.layers,
            Some(1),
        )?;
        Ok(WorldModel {
            cfg: cfg.clone(),
            obs_space: obs.clone(),
            action_dim,
            encoder,
            rssm,
            decoder,
            reward,
            embed_dim,
        })
    }

    pub fn feat_dim(&self) -> usize {
        self.rssm.feat_dim()
    }

    /// Encodes (B, T, ...) observations to (B, T, embed).
    pub fn embed(&self, obs: &Tensor) -> Result<Tensor> {
        let d = obs.dims();
        let (b, t) = (d[0], d[1]);
        let flat = obs.flatten_to(1)?;
        self.encoder.forward(&flat)?.reshape((b, t, self.embed_dim))
    }

    /// The world-model loss of reference notes §5.6 and the outputs later stages use.
    pub fn loss(
        &self,
        batch: &Batch,
        noise: &mut dyn Noise,
    ) -> Result<(Tensor, WmOutputs, WmMetrics)> {
        let (b, t) = batch.dims();
        let embed = self.embed(&batch.obs)?;
        let observed = self
            .rssm
            .observe(&embed, &batch.action, &batch.is_first, noise)?;
        let feat = observed.feat()?; // (B, T, F)
        let flat_feat = feat.reshape((b * t, self.feat_dim()))?;

        let post = &observed.post_logits;
        let prior = &observed.prior_logits;
        let (kl_loss, kl_lhs) = kl_balance(post, prior, &self.cfg.kl)?;

        // Observation: −log N(obs; dec(feat), 1) summed over the event, mean over B·T.
        let obs_mean = self.decoder.forward(&flat_feat)?;
        let obs_flat = batch.obs.flatten_to(1)?;
        let event_dims = obs_flat.rank() - 1;
        let obs_loss = unit_normal_log_prob(&obs_flat, &obs_mean, event_dims)?
            .mean_all()?
            .neg()?;

        // Reward head: stop-gradient features unless configured otherwise (pre-training uses
        // grad_heads = [decoder], reference notes §5.5).
        let rfeat = if self.cfg.reward_grad {
            flat_feat.clone()
        } else {
            flat_feat.detach()
        };
        let r_mean = self.reward.forward(&rfeat)?;
        let r_target = batch.reward.reshape((b * t, 1))?;
        let reward_loss = unit_normal_log_prob(&r_target, &r_mean, 1)?
            .mean_all()?
            .neg()?;

        let s = &self.cfg.loss_scales;
        let loss = (((&kl_loss * s.kl)? + (&obs_loss * s.obs)?)? + (&reward_loss * s.reward)?)?;

        let metrics = WmMetrics {
            loss: loss.to_scalar::<f32>()?,
            kl_loss: kl_loss.to_scalar::<f32>()?,
            obs_loss: obs_loss.to_scalar::<f32>()?,
            reward_loss: reward_loss.to_scalar::<f32>()?,
            model_kl: kl_lhs.mean_all()?.to_scalar::<f32>()?,
            prior_ent: categorical_entropy(&prior.detach())?
                .mean_all()?
                .to_scalar::<f32>()?,
            post_ent: categorical_entropy(&post.detach())?
                .mean_all()?
                .to_scalar::<f32>()?,
        };
        let outputs = WmOutputs {
            kl: kl_lhs.detach(),
            observed,
            feat,
            embed,
        };
        Ok((loss, outputs, metrics))
    }

    /// Open-loop video prediction as in Dreamer's report: observe the first `context` steps,
    /// then roll the prior with the replayed actions. Returns (B, T, ...) decoded means.
    pub fn open_loop(
        &self,
        batch: &Batch,
        context: usize,
        noise: &mut dyn Noise,
    ) -> Result<Tensor> {
        let (b, t) = batch.dims();
        let embed = self.embed(&batch.obs.narrow(1, 0, context)?)?;
        let obs = self.rssm.observe(
            &embed,
            &batch.action.narrow(1, 0, context)?,
            &batch.is_first.narrow(1, 0, context)?,
            noise,
        )?;
        let mut state = obs.last_state()?;
        let mut feats = vec![obs.feat()?];
        for i in context..t {
            let a = batch.action.narrow(1, i, 1)?.squeeze(1)?;
            state = self.rssm.img_step(&state, &a, noise, false)?;
            feats.push(self.rssm.state_feat(&state)?.unsqueeze(1)?);
        }
        let feat = Tensor::cat(&feats, 1)?;
        let fd = self.feat_dim();
        let dec = self.decoder.forward(&feat.reshape((b * t, fd))?)?;
        let mut shape = vec![b, t];
        shape.extend_from_slice(&dec.dims()[1..]);
        dec.reshape(shape)
    }
}
