//! The `diayn` explorer: DIAYN, "Diversity is all you need" (reference notes §7.6).
//!
//! Skills are one-hot vectors of `skill_dim` (50) values; the host conditions its policy on one
//! (`context_dim` / `sample_context`, a uniformly random one-hot from this plugin's own seeded
//! RNG). A discriminator `q(z | feat)`, `Linear(F → H) → ReLU → Linear(H → H) → ReLU →
//! Linear(H → K)` with orthogonal weights (gain 1) and zero biases (the reference's
//! `utils.weight_init`; H defaults to F as in the reference), is trained after each world-model
//! step on the replayed posterior features against the skill the agent acted with
//! (cross-entropy against `argmax(context)`, Adam with the world model's hyper-parameters). On
//! imagined sequences the reward is `scale · (log_softmax(q(feat_t))[z] − log(1/K))` for every t,
//! differentiable w.r.t. `feat` (`reward_vjp`): the actor's gradient flows through the
//! discriminator as in the reference.

use std::collections::HashMap;

use candle_core::{Device, Tensor, Var, D};
use reverie_explorer_common::{
    check_context_out, check_out, device, grad_reward, insert_orthogonal_mlp, internal,
    parse_config, regress_inputs, same_lead, seq_input, to_vec, vjp_output, Seq, TrainNet,
};
use reverie_nn::layers::log_softmax;
use reverie_nn::{AdamConfig, Linear, ParamStore, Rng, Vb};
use reverie_sdk::author::{Inputs, OutTensor, TensorRef};
use reverie_sdk::{
    Explorer, Meta, PluginError, PluginResult, RvExplorerDims, RV_CAP_CONTEXT,
    RV_CAP_REGRESS_CONTEXT, RV_CAP_REWARD, RV_CAP_REWARD_VJP, RV_CAP_STATE,
};
use serde::Deserialize;

/// The descriptor id.
pub const ID: &str = "org.reverie.explorer.diayn";
/// State blob format version.
const STATE_VERSION: u32 = 1;
/// Rows per forward chunk in `reward` / `reward_vjp` (bounds the activations' memory).
const CHUNK_ROWS: usize = 8192;

/// The capability bits the descriptor gets (for tests).
pub const FLAGS: u64 =
    RV_CAP_REWARD | RV_CAP_REWARD_VJP | RV_CAP_CONTEXT | RV_CAP_STATE | RV_CAP_REGRESS_CONTEXT;

/// The TOML config (every key optional).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DiaynConfig {
    /// Number of one-hot skills K (`skill_dim`: 50).
    pub skill_dim: usize,
    /// Hidden width of the discriminator; absent: `dims.feat_dim` (the reference: 1224 = feat).
    pub hidden: Option<usize>,
    /// `diayn_scale`: the reward is multiplied by it (the reference: 1.0).
    pub scale: f64,
    /// Optimiser; defaults to the world model's (lr 3e-4, eps 1e-5, clip 100, wd 1e-6).
    pub opt: AdamConfig,
}

impl Default for DiaynConfig {
    fn default() -> Self {
        DiaynConfig {
            skill_dim: 50,
            hidden: None,
            scale: 1.0,
            opt: AdamConfig::default(),
        }
    }
}

/// The discriminator's layers (on tracked weights or on detached views of them).
struct Disc {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

impl Disc {
    fn new(vb: &mut Vb, f: usize, h: usize, k: usize) -> candle_core::Result<Self> {
        Ok(Disc {
            fc1: Linear::new(&mut vb.pp("fc1"), f, h, true)?,
            fc2: Linear::new(&mut vb.pp("fc2"), h, h, true)?,
            fc3: Linear::new(&mut vb.pp("fc3"), h, k, true)?,
        })
    }

    /// Logits `[rows, K]` for `x` `[rows, F]`.
    fn logits(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.fc1.forward(x)?.relu()?;
        let h = self.fc2.forward(&h)?.relu()?;
        self.fc3.forward(&h)
    }

    /// `log q(z | x)` `[rows]` for one-hot skills `z` `[rows, K]`.
    fn log_q(&self, x: &Tensor, z: &Tensor) -> candle_core::Result<Tensor> {
        (log_softmax(&self.logits(x)?)? * z)?.sum(D::Minus1)
    }
}

/// The DIAYN explorer.
pub struct Diayn {
    cfg: DiaynConfig,
    feat_dim: usize,
    skill_dim: usize,
    net: TrainNet,
    /// The discriminator on tracked weights (training).
    disc: Disc,
    /// The same weights as detached views (rewards and their VJP: no weight gradients).
    view: Disc,
    /// Initialisation, then the skills of `sample_context`.
    rng: Rng,
    trains: u64,
    dev: Device,
}

impl Diayn {
    /// A discriminator for `feat_dim` features with `cfg`, initialised from `seed`.
    pub fn new(cfg: DiaynConfig, feat_dim: usize, seed: u64, dev: Device) -> PluginResult<Self> {
        if cfg.skill_dim < 2 {
            return Err(PluginError::config(format!(
                "diayn config: `skill_dim` = {} must be at least 2 (one skill has nothing to \
                 discriminate)",
                cfg.skill_dim
            )));
        }
        if cfg.hidden == Some(0) {
            return Err(PluginError::config(
                "diayn config: `hidden` must be at least 1",
            ));
        }
        if !cfg.scale.is_finite() {
            return Err(PluginError::config(format!(
                "diayn config: `scale` = {} must be finite",
                cfg.scale
            )));
        }
        if feat_dim == 0 {
            return Err(PluginError::invalid("diayn: dims.feat_dim is 0"));
        }
        let (f, k) = (feat_dim, cfg.skill_dim);
        let h = cfg.hidden.unwrap_or(f);
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        insert_orthogonal_mlp(&mut store, &dev, &mut rng, &[f, h, h, k])?;
        let err = internal("diayn init");
        let disc =
            Disc::new(&mut Vb::trainable(&mut store, &mut rng, &dev), f, h, k).map_err(&err)?;
        let view = Disc::new(&mut Vb::frozen(&mut store, &dev), f, h, k).map_err(&err)?;
        let net = TrainNet::new(store, cfg.opt.clone())?;
        Ok(Diayn {
            cfg,
            feat_dim: f,
            skill_dim: k,
            net,
            disc,
            view,
            rng,
            trains: 0,
            dev,
        })
    }

    /// The config in use.
    pub fn config(&self) -> &DiaynConfig {
        &self.cfg
    }

    /// The discriminator's parameters: `fc{1,2,3}.weight` `(in, out)` and `fc{1,2,3}.bias`.
    pub fn params(&self) -> &ParamStore {
        &self.net.store
    }

    /// Overwrites every parameter from `tensors[prefix + name]` (fixtures, tests).
    pub fn set_params(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> PluginResult<()> {
        self.net.set_params(tensors, prefix, "diayn")
    }

    /// `feat`, `context` and the skill of each row, checked: every context row must be one-hot.
    fn inputs<'a>(
        &self,
        inputs: &Inputs<'a>,
        lead: &str,
    ) -> PluginResult<(Seq<'a>, Seq<'a>, Vec<usize>)> {
        let feat = seq_input(inputs, "feat", lead, &[self.feat_dim], "F = dims.feat_dim")?;
        let context = seq_input(
            inputs,
            "context",
            lead,
            &[self.skill_dim],
            "K = skill_dim: the one-hot skill of each step",
        )?;
        same_lead(&feat, &context)?;
        let z = skills(&context)?;
        Ok((feat, context, z))
    }
}

/// The skill index of every row of `context`, which must be one-hot (one 1, the rest 0): the
/// reference takes `argmax`, which would silently read anything else (a zero context, a
/// continuous skill) as skill 0.
pub fn skills(context: &Seq<'_>) -> PluginResult<Vec<usize>> {
    let k = context.row();
    context
        .data
        .chunks_exact(k)
        .enumerate()
        .map(|(r, z)| {
            let ones = z.iter().filter(|&&v| v == 1.0).count();
            let zeros = z.iter().filter(|&&v| v == 0.0).count();
            if ones != 1 || zeros != k - 1 {
                let shown: Vec<f32> = z.iter().take(8).copied().collect();
                return Err(PluginError::invalid(format!(
                    "input `context` at [{}, {}] is not a one-hot skill (values {shown:?}{}); \
                     DIAYN's context is the one-hot that sample_context wrote for the step",
                    r / context.t,
                    r % context.t,
                    if k > 8 { ", ..." } else { "" }
                )));
            }
            Ok(z.iter().position(|&v| v == 1.0).unwrap())
        })
        .collect()
}

/// The task's skill from `N` replayed steps (reference notes §8): their rewards `[N]` and the
/// log-likelihoods `[N, K]` of their actions under each skill. The reference scores skill z by
/// `(Σ_t r (B×1) × Σ_t log π(a_t | feat_t, z) (B,)).mean()`, a product that broadcasts to B×B
/// (quirk Q7), so score(z) = mean return · mean log-likelihood; over flattened steps that is
/// T² · mean(r) · mean(log_lik[:, z]), the same argmax. Kept as the reference computes it: with a
/// positive mean reward the chosen skill is the one under which the replayed actions are most
/// likely, with a negative one the least likely. The first of equal scores wins (torch's argmax).
pub fn choose_skill(reward: &[f32], log_lik: &[f32], k: usize) -> usize {
    let n = reward.len().max(1) as f64;
    let mean_r = reward.iter().map(|&r| r as f64).sum::<f64>() / n;
    let mut mean_ll = vec![0f64; k];
    for row in log_lik.chunks_exact(k) {
        for (m, &l) in mean_ll.iter_mut().zip(row) {
            *m += l as f64 / n;
        }
    }
    let score: Vec<f64> = mean_ll.iter().map(|&l| mean_r * l).collect();
    score
        .iter()
        .enumerate()
        .fold(0, |b, (i, &v)| if v > score[b] { i } else { b })
}

impl Explorer for Diayn {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.diayn",
        version: c"0.1.0",
        name: c"diayn",
        description: c"DIAYN: one-hot skills; reward log q(skill | imagined feat) - log(1/K) from a discriminator trained on replayed posterior features",
        inputs: &[c"feat", c"context"],
        extra_flags: 0,
    };
    const HAS_REWARD: bool = true;
    const HAS_REWARD_VJP: bool = true;
    const HAS_CONTEXT: bool = true;
    const HAS_STATE: bool = true;
    const HAS_REGRESS_CONTEXT: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        let cfg: DiaynConfig = parse_config(config_toml, "diayn")?;
        Diayn::new(cfg, dims.feat_dim as usize, dims.seed, device(dims)?)
    }

    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let (feat, context, labels) = self.inputs(inputs, "B, T")?;
        let err = internal("diayn train");
        let x = feat.flat_tensor(&self.dev)?;
        let z = context.flat_tensor(&self.dev)?;
        let logits = self.disc.logits(&x).map_err(&err)?;
        // Cross-entropy against argmax(context), mean over B·T.
        let loss = log_softmax(&logits)
            .and_then(|l| l * &z)
            .and_then(|l| l.sum(D::Minus1))
            .and_then(|l| l.mean_all())
            .and_then(|l| l.neg())
            .map_err(&err)?;
        let loss_value = loss.to_scalar::<f32>().map_err(&err)? as f64;
        let pred = to_vec(&logits.detach())?;
        let k = self.skill_dim;
        let hits = pred
            .chunks_exact(k)
            .zip(&labels)
            .filter(|(row, &z)| {
                // torch's argmax: the first of equal maxima.
                let best = row
                    .iter()
                    .enumerate()
                    .fold(0, |b, (i, &v)| if v > row[b] { i } else { b });
                best == z
            })
            .count();
        let info = self.net.step(&loss)?;
        self.trains += 1;
        Ok(vec![
            ("diayn_loss".into(), loss_value),
            ("diayn_accuracy".into(), hits as f64 / labels.len() as f64),
            ("diayn_grad_norm".into(), info.grad_norm as f64),
        ])
    }

    fn reward(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let (feat, context, _) = self.inputs(inputs, "N, T")?;
        let (n, t) = (feat.b, feat.t);
        check_out(out, "reward", &[n, t])?;
        let (f, k) = (self.feat_dim, self.skill_dim);
        let err = internal("diayn reward");
        let ln_k = (k as f64).ln();
        let rows_per = (CHUNK_ROWS / t).max(1);
        let mut start = 0;
        while start < n {
            let nc = rows_per.min(n - start);
            let rows = start * t..(start + nc) * t;
            let x = Tensor::from_slice(
                &feat.data[rows.start * f..rows.end * f],
                (nc * t, f),
                &self.dev,
            )
            .map_err(&err)?;
            let z = Tensor::from_slice(
                &context.data[rows.start * k..rows.end * k],
                (nc * t, k),
                &self.dev,
            )
            .map_err(&err)?;
            let lq = to_vec(&self.view.log_q(&x, &z).map_err(&err)?)?;
            for (o, l) in out.data[rows].iter_mut().zip(lq) {
                // log q(z | s) − log(1/K)
                *o = (self.cfg.scale * (l as f64 + ln_k)) as f32;
            }
            start += nc;
        }
        Ok(())
    }

    fn reward_vjp(
        &mut self,
        inputs: &Inputs<'_>,
        grad: &TensorRef<'_>,
        out_grads: &mut [(String, OutTensor<'_>)],
    ) -> PluginResult<()> {
        let (feat, context, _) = self.inputs(inputs, "N, T")?;
        let (n, t) = (feat.b, feat.t);
        let (f, k) = (self.feat_dim, self.skill_dim);
        let g = grad_reward(grad, n, t)?;
        let out = vjp_output(out_grads, "feat", &[n, t, f])?;
        let err = internal("diayn reward_vjp");
        let rows_per = (CHUNK_ROWS / t).max(1);
        let mut start = 0;
        while start < n {
            let nc = rows_per.min(n - start);
            let rows = start * t..(start + nc) * t;
            let x = Tensor::from_slice(
                &feat.data[rows.start * f..rows.end * f],
                (nc * t, f),
                &self.dev,
            )
            .and_then(|x| Var::from_tensor(&x))
            .map_err(&err)?;
            let z = Tensor::from_slice(
                &context.data[rows.start * k..rows.end * k],
                (nc * t, k),
                &self.dev,
            )
            .map_err(&err)?;
            // d(scale · log q)/dfeat weighted by dL/dr (the constant log K has no gradient).
            let gr = Tensor::from_slice(&g[rows.clone()], nc * t, &self.dev)
                .and_then(|g| g.affine(self.cfg.scale, 0.0))
                .map_err(&err)?;
            let grads = self
                .view
                .log_q(x.as_tensor(), &z)
                .and_then(|r| r.mul(&gr))
                .and_then(|r| r.sum_all())
                .and_then(|s| s.backward())
                .map_err(&err)?;
            let gx = grads.get(x.as_tensor()).ok_or_else(|| {
                PluginError::new(reverie_sdk::RV_ERR_INTERNAL, "diayn: no input gradient")
            })?;
            out.data[rows.start * f..rows.end * f].copy_from_slice(&to_vec(gx)?);
            start += nc;
        }
        Ok(())
    }

    fn context_dim(&self) -> u32 {
        self.skill_dim as u32
    }

    /// A uniformly random one-hot skill.
    fn sample_context(&mut self, out: &mut [f32]) -> PluginResult<()> {
        check_context_out(out, self.skill_dim, "sample_context")?;
        let z = self.rng.below(self.skill_dim as u64) as usize;
        out.fill(0.0);
        out[z] = 1.0;
        Ok(())
    }

    /// The one-hot skill of [`choose_skill`] for the replayed steps.
    fn regress_context(&mut self, inputs: &Inputs<'_>, out: &mut [f32]) -> PluginResult<()> {
        let r = regress_inputs(inputs, self.feat_dim, self.skill_dim)?;
        check_context_out(out, self.skill_dim, "regress_context")?;
        let z = choose_skill(r.reward, r.log_lik, self.skill_dim);
        out.fill(0.0);
        out[z] = 1.0;
        Ok(())
    }

    fn save(&self) -> PluginResult<Vec<u8>> {
        let meta = HashMap::new();
        self.net
            .save_state(ID, STATE_VERSION, self.trains, &self.rng, vec![], meta)
    }

    fn load(&mut self, blob: &[u8]) -> PluginResult<()> {
        let s = self.net.open_state(blob, ID, STATE_VERSION, &[])?;
        self.net.load_from(&s.blob)?;
        self.trains = s.trains;
        self.rng = s.rng;
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Diayn);
