//! The `aps` explorer: APS, active pre-training with successor features (reference notes §7.7).
//!
//! Skills are continuous: `skill_dim` (5) values drawn from N(0, I) and L2-normalised by this
//! plugin's own seeded RNG (`sample_context`). A feature network φ, `Linear(F → H) → ReLU →
//! Linear(H → H) → ReLU → Linear(H → K)` with orthogonal weights (gain 1) and zero biases (the
//! reference's `utils.weight_init`; H defaults to F), is trained after each world-model step on
//! the replayed posterior features and the skill the agent acted with:
//! `loss = −mean(context · φ̂(feat))`, φ̂ = φ/‖φ‖ (a von Mises-Fisher likelihood). On imagined
//! sequences, over all N·T states together, the reward is (all detached, no VJP)
//!
//! `r = PBE(φ(feat)) + context · φ(feat)/‖φ(feat)‖`
//!
//! where PBE is the particle-based entropy of the unnormalised φ (k = 12 nearest neighbours, the
//! state itself included: quirk Q6, kept), with the distances divided by a running mean of the
//! k-NN distances (`knn_rms`), clipped at `knn_clip` = 1e-4, averaged and `log(1 + ·)`
//! (reverie-explorer-common's `pbe`, shared with APT). The host's critic predicts successor
//! features ψ of `skill_dim` values and the value is ψ·context (`RV_CAP_SUCCESSOR_FEATURES`).

use std::collections::HashMap;

use candle_core::{Device, Tensor, D};
use reverie_explorer_common::pbe::Pbe;
use reverie_explorer_common::{
    check_context_out, check_out, device, insert_orthogonal_mlp, internal, parse_config,
    regress_inputs, rms_meta, same_lead, seq_input, to_vec, Seq, TrainNet,
};
use reverie_nn::norm::RunningMeanStd;
use reverie_nn::{AdamConfig, Linear, ParamStore, Rng, Vb};
use reverie_sdk::author::{Inputs, OutTensor};
use reverie_sdk::{
    Explorer, Meta, PluginError, PluginResult, RvExplorerDims, RV_CAP_CONTEXT,
    RV_CAP_REGRESS_CONTEXT, RV_CAP_REWARD, RV_CAP_STATE, RV_CAP_SUCCESSOR_FEATURES,
};
use serde::Deserialize;

/// The descriptor id.
pub const ID: &str = "org.reverie.explorer.aps";
/// State blob format version.
const STATE_VERSION: u32 = 1;
/// Rows per forward chunk of φ in `reward` (bounds the activations' memory).
const CHUNK_ROWS: usize = 8192;
/// `F.normalize`'s floor on the norm.
const NORM_EPS: f64 = 1e-12;

/// The capability bits the descriptor gets (for tests).
pub const FLAGS: u64 = RV_CAP_REWARD
    | RV_CAP_CONTEXT
    | RV_CAP_STATE
    | RV_CAP_SUCCESSOR_FEATURES
    | RV_CAP_REGRESS_CONTEXT;

/// The TOML config (every key optional).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ApsConfig {
    /// Size K of a skill and of φ (`skill_dim`: 5).
    pub skill_dim: usize,
    /// Hidden width of φ; absent: `dims.feat_dim` (the reference: 1224 = feat).
    pub hidden: Option<usize>,
    /// Neighbours per point, the point itself included (`knn_k`: 12).
    pub knn_k: usize,
    /// Average the k distances (`knn_avg`: true); false: the k-th one alone.
    pub knn_avg: bool,
    /// Divide the distances by their running mean (`knn_rms`: true).
    pub knn_rms: bool,
    /// Distances are clipped as `max(d − knn_clip, 0)` after the division (`knn_clip`: 1e-4).
    pub knn_clip: f64,
    /// Optimiser; defaults to the world model's (lr 3e-4, eps 1e-5, clip 100, wd 1e-6).
    pub opt: AdamConfig,
}

impl Default for ApsConfig {
    fn default() -> Self {
        ApsConfig {
            skill_dim: 5,
            hidden: None,
            knn_k: 12,
            knn_avg: true,
            knn_rms: true,
            knn_clip: 1e-4,
            opt: AdamConfig::default(),
        }
    }
}

/// φ's layers (on tracked weights or on detached views of them).
struct Phi {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

impl Phi {
    fn new(vb: &mut Vb, f: usize, h: usize, k: usize) -> candle_core::Result<Self> {
        Ok(Phi {
            fc1: Linear::new(&mut vb.pp("fc1"), f, h, true)?,
            fc2: Linear::new(&mut vb.pp("fc2"), h, h, true)?,
            fc3: Linear::new(&mut vb.pp("fc3"), h, k, true)?,
        })
    }

    /// φ(x) `[rows, K]`, unnormalised.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.fc1.forward(x)?.relu()?;
        let h = self.fc2.forward(&h)?.relu()?;
        self.fc3.forward(&h)
    }
}

/// Means of the two reward terms and the running mean after a `reward` call (for metrics).
#[derive(Clone, Copy, Debug, PartialEq)]
struct RewardStats {
    entropy: f64,
    task: f64,
}

/// The APS explorer.
pub struct Aps {
    cfg: ApsConfig,
    feat_dim: usize,
    skill_dim: usize,
    net: TrainNet,
    pbe: Pbe,
    /// φ on tracked weights (training).
    phi: Phi,
    /// The same weights as detached views (rewards).
    view: Phi,
    /// Running mean of the k-NN distances (`knn_rms`); updated by every `reward` call.
    rms: RunningMeanStd,
    /// Initialisation, then the skills of `sample_context`.
    rng: Rng,
    trains: u64,
    rewards: u64,
    last: Option<RewardStats>,
    dev: Device,
}

impl Aps {
    /// φ for `feat_dim` features with `cfg`, initialised from `seed`.
    pub fn new(cfg: ApsConfig, feat_dim: usize, seed: u64, dev: Device) -> PluginResult<Self> {
        if cfg.skill_dim == 0 {
            return Err(PluginError::config(
                "aps config: `skill_dim` must be at least 1",
            ));
        }
        if cfg.hidden == Some(0) {
            return Err(PluginError::config(
                "aps config: `hidden` must be at least 1",
            ));
        }
        let pbe = Pbe::new("aps", cfg.knn_k, cfg.knn_clip, cfg.knn_avg)?;
        if feat_dim == 0 {
            return Err(PluginError::invalid("aps: dims.feat_dim is 0"));
        }
        let (f, k) = (feat_dim, cfg.skill_dim);
        let h = cfg.hidden.unwrap_or(f);
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        insert_orthogonal_mlp(&mut store, &dev, &mut rng, &[f, h, h, k])?;
        let err = internal("aps init");
        let phi =
            Phi::new(&mut Vb::trainable(&mut store, &mut rng, &dev), f, h, k).map_err(&err)?;
        let view = Phi::new(&mut Vb::frozen(&mut store, &dev), f, h, k).map_err(&err)?;
        let net = TrainNet::new(store, cfg.opt.clone())?;
        Ok(Aps {
            cfg,
            feat_dim: f,
            skill_dim: k,
            net,
            pbe,
            phi,
            view,
            rms: RunningMeanStd::default(),
            rng,
            trains: 0,
            rewards: 0,
            last: None,
            dev,
        })
    }

    /// The config in use.
    pub fn config(&self) -> &ApsConfig {
        &self.cfg
    }

    /// φ's parameters: `fc{1,2,3}.weight` `(in, out)` and `fc{1,2,3}.bias`.
    pub fn params(&self) -> &ParamStore {
        &self.net.store
    }

    /// The running mean, variance and count of the k-NN distances.
    pub fn knn_rms(&self) -> (f64, f64, f64) {
        (self.rms.mean, self.rms.var, self.rms.count)
    }

    /// Overwrites every parameter from `tensors[prefix + name]` (fixtures, tests).
    pub fn set_params(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> PluginResult<()> {
        self.net.set_params(tensors, prefix, "aps")
    }

    fn inputs<'a>(&self, inputs: &Inputs<'a>, lead: &str) -> PluginResult<(Seq<'a>, Seq<'a>)> {
        let feat = seq_input(inputs, "feat", lead, &[self.feat_dim], "F = dims.feat_dim")?;
        let context = seq_input(
            inputs,
            "context",
            lead,
            &[self.skill_dim],
            "K = skill_dim: the skill of each step",
        )?;
        same_lead(&feat, &context)?;
        Ok((feat, context))
    }

    /// φ (detached, unnormalised) of the `rows` rows of `x` `[rows, F]`, in chunks.
    fn features(&self, x: &[f32], rows: usize) -> PluginResult<Vec<f32>> {
        let (f, k) = (self.feat_dim, self.skill_dim);
        let err = internal("aps reward");
        let mut out = Vec::with_capacity(rows * k);
        let mut start = 0;
        while start < rows {
            let nc = CHUNK_ROWS.min(rows - start);
            let t = Tensor::from_slice(&x[start * f..(start + nc) * f], (nc, f), &self.dev)
                .map_err(&err)?;
            out.extend(to_vec(&self.view.forward(&t).map_err(&err)?)?);
            start += nc;
        }
        Ok(out)
    }

    /// The task's skill from `n` replayed posterior features `[n, F]` and their rewards
    /// (reference notes §8): the least-squares w of `reward (n×1) · w ≈ φ̂(feat) (n×K)`, which is
    /// Σ r_i φ̂_i / Σ r_i², normalised, so Σ r_i φ̂_i / ‖Σ r_i φ̂_i‖ (φ̂ = φ/‖φ‖). `None` when that
    /// sum is zero (all rewards 0), where the reference's normalisation gives NaN.
    pub fn task_skill(
        &self,
        feat: &[f32],
        reward: &[f32],
        n: usize,
    ) -> PluginResult<Option<Vec<f32>>> {
        let kd = self.skill_dim;
        let rep = self.features(feat, n)?;
        let mut w = vec![0f64; kd];
        for (p, &r) in rep.chunks_exact(kd).zip(reward) {
            let norm = phi_norm(p);
            for (wi, &pi) in w.iter_mut().zip(p) {
                *wi += r as f64 * pi as f64 / norm;
            }
        }
        let norm = w.iter().map(|v| v * v).sum::<f64>().sqrt();
        Ok((norm > 0.0 && norm.is_finite()).then(|| w.iter().map(|v| (v / norm) as f32).collect()))
    }

    /// The two reward terms of each of the `n` states: the particle entropy of φ (updating the
    /// running mean when `knn_rms`) and `context · φ/‖φ‖`.
    pub fn reward_terms(
        &mut self,
        feat: &[f32],
        context: &[f32],
        n: usize,
    ) -> PluginResult<(Vec<f32>, Vec<f32>)> {
        self.pbe.check_points("aps", n)?;
        let kd = self.skill_dim;
        let rep = self.features(feat, n)?;
        let rms = if self.cfg.knn_rms {
            Some(&mut self.rms)
        } else {
            None
        };
        let entropy = self.pbe.rewards(&rep, n, kd, rms);
        let task = rep
            .chunks_exact(kd)
            .zip(context.chunks_exact(kd))
            .map(|(p, z)| {
                let norm = phi_norm(p);
                let dot: f64 = p.iter().zip(z).map(|(&a, &b)| a as f64 * b as f64).sum();
                (dot / norm) as f32
            })
            .collect();
        Ok((entropy, task))
    }
}

/// `max(‖p‖, 1e-12)` of one φ row: what torch's `F.normalize` divides by.
fn phi_norm(p: &[f32]) -> f64 {
    p.iter()
        .map(|&v| v as f64 * v as f64)
        .sum::<f64>()
        .sqrt()
        .max(NORM_EPS)
}

/// `x / max(‖x‖, 1e-12)` along the last dimension (torch's `F.normalize`), differentiable.
fn normalize(x: &Tensor) -> candle_core::Result<Tensor> {
    let norm = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.maximum(NORM_EPS)?;
    x.broadcast_div(&norm)
}

fn mean(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64
}

impl Explorer for Aps {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.aps",
        version: c"0.1.0",
        name: c"aps",
        description: c"APS: continuous skills; reward k-NN entropy of successor features phi(imagined feat) + skill . phi/|phi|",
        inputs: &[c"feat", c"context"],
        extra_flags: RV_CAP_SUCCESSOR_FEATURES,
    };
    const HAS_REWARD: bool = true;
    const HAS_CONTEXT: bool = true;
    const HAS_STATE: bool = true;
    const HAS_REGRESS_CONTEXT: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        let cfg: ApsConfig = parse_config(config_toml, "aps")?;
        Aps::new(cfg, dims.feat_dim as usize, dims.seed, device(dims)?)
    }

    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let (feat, context) = self.inputs(inputs, "B, T")?;
        let err = internal("aps train");
        let x = feat.flat_tensor(&self.dev)?;
        let z = context.flat_tensor(&self.dev)?;
        // −mean(context · φ̂(feat)) over B·T.
        let loss = self
            .phi
            .forward(&x)
            .and_then(|p| normalize(&p))
            .and_then(|p| p * &z)
            .and_then(|p| p.sum(D::Minus1))
            .and_then(|p| p.mean_all())
            .and_then(|p| p.neg())
            .map_err(&err)?;
        let loss_value = loss.to_scalar::<f32>().map_err(&err)? as f64;
        let info = self.net.step(&loss)?;
        self.trains += 1;
        let mut m = vec![
            ("aps_loss".into(), loss_value),
            ("aps_grad_norm".into(), info.grad_norm as f64),
        ];
        if let Some(s) = self.last {
            // Of the latest `reward` call (the previous update's imagination).
            m.push(("aps_entropy_reward".into(), s.entropy));
            m.push(("aps_task_reward".into(), s.task));
            m.push(("aps_knn_mean".into(), self.rms.mean));
        }
        Ok(m)
    }

    fn reward(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let (feat, context) = self.inputs(inputs, "N, T")?;
        let (n, t) = (feat.b, feat.t);
        check_out(out, "reward", &[n, t])?;
        let (entropy, task) = self.reward_terms(feat.data, context.data, n * t)?;
        for ((o, e), s) in out.data.iter_mut().zip(&entropy).zip(&task) {
            *o = e + s;
        }
        self.rewards += 1;
        self.last = Some(RewardStats {
            entropy: mean(&entropy),
            task: mean(&task),
        });
        Ok(())
    }

    fn context_dim(&self) -> u32 {
        self.skill_dim as u32
    }

    /// z ~ N(0, I), L2-normalised.
    fn sample_context(&mut self, out: &mut [f32]) -> PluginResult<()> {
        check_context_out(out, self.skill_dim, "sample_context")?;
        loop {
            self.rng.normal_fill(out);
            let norm = out.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt();
            if norm > 0.0 {
                out.iter_mut().for_each(|v| *v = (*v as f64 / norm) as f32);
                return Ok(());
            }
        }
    }

    /// [`Aps::task_skill`]; when every replayed reward is 0 there is no direction to regress,
    /// and a fresh skill is drawn instead.
    fn regress_context(&mut self, inputs: &Inputs<'_>, out: &mut [f32]) -> PluginResult<()> {
        let r = regress_inputs(inputs, self.feat_dim, self.skill_dim)?;
        check_context_out(out, self.skill_dim, "regress_context")?;
        match self.task_skill(r.feat, r.reward, r.n)? {
            Some(w) => out.copy_from_slice(&w),
            None => self.sample_context(out)?,
        }
        Ok(())
    }

    fn save(&self) -> PluginResult<Vec<u8>> {
        let mut meta = HashMap::from([("rewards".to_string(), self.rewards.to_string())]);
        rms_meta(&mut meta, "rms", &self.rms);
        self.net
            .save_state(ID, STATE_VERSION, self.trains, &self.rng, vec![], meta)
    }

    fn load(&mut self, blob: &[u8]) -> PluginResult<()> {
        let s = self.net.open_state(blob, ID, STATE_VERSION, &[])?;
        let rewards = s.blob.parse("rewards")?;
        let rms = s.blob.rms("rms")?;
        self.net.load_from(&s.blob)?;
        self.trains = s.trains;
        self.rewards = rewards;
        self.rng = s.rng;
        self.rms = rms;
        // Metrics of a reward call before the checkpoint are not carried over.
        self.last = None;
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Aps);
