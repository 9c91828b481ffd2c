//! The `lbs` explorer: Latent Bayesian Surprise (reference notes §7.4).
//!
//! An MLP with the reward head's shape (default 4 × 400 ELU, then Linear → 1, PyTorch's default
//! init) learns to predict the world model's per-step KL(post ‖ sg(prior)) from the posterior
//! features of the replayed batch (`train`, after the world-model step). On imagined sequences the
//! reward is that prediction, `r_t = lbs(feat_t)` for every t (t = 0 included), and it is
//! differentiable w.r.t. `feat` (`reward_vjp`), so the actor's gradient flows through it as in the
//! reference. The predictor is trained on posterior features and evaluated on prior (imagined)
//! ones, as the reference does.

use std::collections::HashMap;

use candle_core::{Device, Tensor, Var};
use reverie_explorer_common::{
    check_out, device, grad_reward, internal, parse_config, same_lead, seq_input, to_vec,
    vjp_output, TrainNet,
};
use reverie_nn::{AdamConfig, Mlp, ParamStore, Rng, Vb};
use reverie_sdk::author::{Inputs, OutTensor, TensorRef};
use reverie_sdk::{Explorer, Meta, PluginError, PluginResult, RvExplorerDims};
use serde::Deserialize;

/// The descriptor id.
pub const ID: &str = "org.reverie.explorer.lbs";
/// State blob format version.
const STATE_VERSION: u32 = 1;
/// Rows per forward chunk in `reward` / `reward_vjp` (bounds the activations' memory).
const CHUNK_ROWS: usize = 8192;
/// 0.5·ln(2π): the constant of −log N(x; μ, 1).
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// The TOML config (every key optional).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LbsConfig {
    /// Hidden layers of the predictor (the reference's reward head: 4).
    pub layers: usize,
    /// Units per hidden layer (400).
    pub units: usize,
    /// Optimiser; defaults to the world model's (lr 3e-4, eps 1e-5, clip 100, wd 1e-6).
    pub opt: AdamConfig,
}

impl Default for LbsConfig {
    fn default() -> Self {
        LbsConfig {
            layers: 4,
            units: 400,
            opt: AdamConfig::default(),
        }
    }
}

/// The LBS explorer.
pub struct Lbs {
    cfg: LbsConfig,
    feat_dim: usize,
    net: TrainNet,
    /// The predictor on tracked weights (training).
    mlp: Mlp,
    /// The same weights as detached views (rewards and their VJP: no weight gradients).
    view: Mlp,
    rng: Rng,
    trains: u64,
    dev: Device,
}

impl Lbs {
    /// A predictor for `feat_dim` features with `cfg`, initialised from `seed`.
    pub fn new(cfg: LbsConfig, feat_dim: usize, seed: u64, dev: Device) -> PluginResult<Self> {
        if cfg.units == 0 && cfg.layers > 0 {
            return Err(PluginError::config(
                "lbs config: `units` must be at least 1 when `layers` > 0",
            ));
        }
        if feat_dim == 0 {
            return Err(PluginError::invalid("lbs: dims.feat_dim is 0"));
        }
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        let mlp = Mlp::new(
            &mut Vb::trainable(&mut store, &mut rng, &dev),
            feat_dim,
            cfg.units,
            cfg.layers,
            Some(1),
        )
        .map_err(internal("lbs init"))?;
        let view = Mlp::new(
            &mut Vb::frozen(&mut store, &dev),
            feat_dim,
            cfg.units,
            cfg.layers,
            Some(1),
        )
        .map_err(internal("lbs init"))?;
        let net = TrainNet::new(store, cfg.opt.clone())?;
        Ok(Lbs {
            cfg,
            feat_dim,
            net,
            mlp,
            view,
            rng,
            trains: 0,
            dev,
        })
    }

    /// The config in use.
    pub fn config(&self) -> &LbsConfig {
        &self.cfg
    }

    /// The predictor's parameters: `l{i}.weight` `(in, out)`, `l{i}.bias`, `out.weight`, `out.bias`.
    pub fn params(&self) -> &ParamStore {
        &self.net.store
    }

    /// Overwrites every parameter from `tensors[prefix + name]` (fixtures, tests).
    pub fn set_params(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> PluginResult<()> {
        self.net.set_params(tensors, prefix, "lbs")
    }

    /// Predictions `[rows]` for `x` `[rows, F]` on the detached weights.
    fn predict(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.view.forward(x)?.squeeze(1)
    }
}

impl Explorer for Lbs {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.lbs",
        version: c"0.1.0",
        name: c"lbs",
        description: c"Latent Bayesian surprise: an MLP's prediction of the world model's KL(post || prior) on imagined features",
        inputs: &[c"feat", c"kl"],
        extra_flags: 0,
    };
    const HAS_REWARD: bool = true;
    const HAS_REWARD_VJP: bool = true;
    const HAS_STATE: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        let cfg: LbsConfig = parse_config(config_toml, "lbs")?;
        Lbs::new(cfg, dims.feat_dim as usize, dims.seed, device(dims)?)
    }

    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let f = self.feat_dim;
        let feat = seq_input(inputs, "feat", "B, T", &[f], "F = dims.feat_dim")?;
        let kl = seq_input(inputs, "kl", "B, T", &[], "the world model's per-step KL")?;
        same_lead(&feat, &kl)?;
        let err = internal("lbs train");
        let x = feat.flat_tensor(&self.dev)?;
        let y = kl.flat_tensor(&self.dev)?;
        // −log N(kl; μ, 1) = ½(kl − μ)² + ½ln 2π, mean over B·T.
        let pred = self
            .mlp
            .forward(&x)
            .and_then(|p| p.squeeze(1))
            .map_err(&err)?;
        let loss = (pred - y)
            .and_then(|d| d.sqr())
            .and_then(|d| d.mean_all())
            .and_then(|d| d.affine(0.5, HALF_LN_2PI))
            .map_err(&err)?;
        let loss_value = loss.to_scalar::<f32>().map_err(&err)? as f64;
        let info = self.net.step(&loss)?;
        self.trains += 1;
        Ok(vec![
            ("lbs_loss".into(), loss_value),
            ("lbs_grad_norm".into(), info.grad_norm as f64),
        ])
    }

    fn reward(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let feat = seq_input(
            inputs,
            "feat",
            "N, T",
            &[self.feat_dim],
            "F = dims.feat_dim",
        )?;
        let (n, t) = (feat.b, feat.t);
        check_out(out, "reward", &[n, t])?;
        let err = internal("lbs reward");
        let rows_per = (CHUNK_ROWS / t).max(1);
        let row = t * self.feat_dim;
        let mut start = 0;
        while start < n {
            let nc = rows_per.min(n - start);
            let x = Tensor::from_slice(
                &feat.data[start * row..(start + nc) * row],
                (nc * t, self.feat_dim),
                &self.dev,
            )
            .map_err(&err)?;
            let r = to_vec(&self.predict(&x).map_err(&err)?)?;
            out.data[start * t..(start + nc) * t].copy_from_slice(&r);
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
        let f = self.feat_dim;
        let feat = seq_input(inputs, "feat", "N, T", &[f], "F = dims.feat_dim")?;
        let (n, t) = (feat.b, feat.t);
        let g = grad_reward(grad, n, t)?;
        let out = vjp_output(out_grads, "feat", &[n, t, f])?;
        let err = internal("lbs reward_vjp");
        let rows_per = (CHUNK_ROWS / t).max(1);
        let row = t * f;
        let mut start = 0;
        while start < n {
            let nc = rows_per.min(n - start);
            let x = Tensor::from_slice(
                &feat.data[start * row..(start + nc) * row],
                (nc * t, f),
                &self.dev,
            )
            .and_then(|x| Var::from_tensor(&x))
            .map_err(&err)?;
            let gr = Tensor::from_slice(&g[start * t..(start + nc) * t], nc * t, &self.dev)
                .map_err(&err)?;
            let grads = self
                .predict(x.as_tensor())
                .and_then(|r| r.mul(&gr))
                .and_then(|r| r.sum_all())
                .and_then(|s| s.backward())
                .map_err(&err)?;
            let gx = grads.get(x.as_tensor()).ok_or_else(|| {
                PluginError::new(reverie_sdk::RV_ERR_INTERNAL, "lbs: no input gradient")
            })?;
            out.data[start * row..(start + nc) * row].copy_from_slice(&to_vec(gx)?);
            start += nc;
        }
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

reverie_sdk::export_plugins!(explorer: Lbs);
