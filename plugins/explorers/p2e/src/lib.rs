//! The `p2e` explorer: Plan2Explore (reference notes §7.3).
//!
//! An ensemble of K (5) one-step predictors `f_k(feat_t, a_{t+1}) → embed_{t+1}`, each
//! `Linear(F + A → H) → ReLU → Linear(H → E)` with PyTorch's default init, is trained after the
//! world-model step on the posterior features, the next actions and the next embeddings (all
//! stop-grad), with the mean L2 norm of the error. On imagined sequences the reward is the
//! ensemble's disagreement: `r_0 = 0` and, for t ≥ 1, `r_t = mean over E of the unbiased variance
//! over the K models of f_k(feat_{t−1}, a_t)`. It is differentiable w.r.t. `feat` (`reward_vjp`);
//! actions are constants (the reference stop-grads them).

use std::collections::HashMap;

use candle_core::{Device, Tensor, Var, D};
use reverie_explorer_common::{
    check_out, device, grad_reward, internal, parse_config, same_lead, seq_input, to_vec,
    vjp_output, Seq, TrainNet,
};
use reverie_nn::{AdamConfig, Linear, ParamStore, Rng, Vb};
use reverie_sdk::author::{Inputs, OutTensor, TensorRef};
use reverie_sdk::{Explorer, Meta, PluginError, PluginResult, RvExplorerDims};
use serde::Deserialize;

/// The descriptor id.
pub const ID: &str = "org.reverie.explorer.p2e";
const STATE_VERSION: u32 = 1;
/// Rows per chunk in `reward` / `reward_vjp` (bounds the K activations' memory).
const CHUNK_ROWS: usize = 4096;

/// The TOML config (every key optional).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct P2eConfig {
    /// Ensemble size (the reference: 5); at least 2 (the variance is unbiased).
    pub models: usize,
    /// Hidden width of each predictor; absent: `dims.embed_dim` (the reference: 1536 = embed).
    pub hidden: Option<usize>,
    /// Optimiser; defaults to the world model's (lr 3e-4, eps 1e-5, clip 100, wd 1e-6).
    pub opt: AdamConfig,
}

impl Default for P2eConfig {
    fn default() -> Self {
        P2eConfig {
            models: 5,
            hidden: None,
            opt: AdamConfig::default(),
        }
    }
}

struct Ensemble {
    models: Vec<(Linear, Linear)>,
}

impl Ensemble {
    fn new(
        vb: &mut Vb,
        k: usize,
        inp: usize,
        hidden: usize,
        out: usize,
    ) -> candle_core::Result<Self> {
        let mut models = Vec::with_capacity(k);
        for i in 0..k {
            let mut m = vb.pp(&format!("m{i}"));
            let fc1 = Linear::new(&mut m.pp("fc1"), inp, hidden, true)?;
            let fc2 = Linear::new(&mut m.pp("fc2"), hidden, out, true)?;
            models.push((fc1, fc2));
        }
        Ok(Ensemble { models })
    }

    /// Each model's prediction for `x` `[rows, F + A]`.
    fn predict(&self, x: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        self.models
            .iter()
            .map(|(fc1, fc2)| fc2.forward(&fc1.forward(x)?.relu()?))
            .collect()
    }

    /// Mean over the output dimension of the unbiased variance over the models: `[rows]`.
    fn disagreement(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let preds = Tensor::stack(&self.predict(x)?, 0)?;
        let k = preds.dim(0)? as f64;
        let mean = preds.mean_keepdim(0)?;
        let var = (preds.broadcast_sub(&mean)?.sqr()?.sum(0)? / (k - 1.0))?;
        var.mean(D::Minus1)
    }
}

/// The Plan2Explore explorer.
pub struct P2e {
    cfg: P2eConfig,
    feat_dim: usize,
    action_dim: usize,
    embed_dim: usize,
    net: TrainNet,
    train_ens: Ensemble,
    view: Ensemble,
    rng: Rng,
    trains: u64,
    dev: Device,
}

/// `[feat[:, :T−1], action[:, 1:]]` as `[n·(T−1), F + A]` for sequences `n0..n0+n`.
fn pair_inputs(
    feat: &Tensor,
    action: &Seq<'_>,
    n0: usize,
    n: usize,
    dev: &Device,
) -> candle_core::Result<Tensor> {
    let t = action.t;
    let a = action.row();
    let act = Tensor::from_slice(&action.data[n0 * t * a..(n0 + n) * t * a], (n, t, a), dev)?
        .narrow(1, 1, t - 1)?;
    let f = feat.narrow(1, 0, t - 1)?;
    let x = Tensor::cat(&[&f, &act], 2)?;
    let w = x.dim(2)?;
    x.reshape((n * (t - 1), w))
}

impl P2e {
    /// An ensemble for `dims` with `cfg`.
    pub fn new(cfg: P2eConfig, dims: &RvExplorerDims) -> PluginResult<Self> {
        let (f, a, e) = (
            dims.feat_dim as usize,
            dims.action_dim as usize,
            dims.embed_dim as usize,
        );
        if cfg.models < 2 {
            return Err(PluginError::config(format!(
                "p2e config: `models` = {} but the disagreement is an unbiased variance over the \
                 ensemble; use at least 2 (the reference: 5)",
                cfg.models
            )));
        }
        if f == 0 || e == 0 || a == 0 {
            return Err(PluginError::invalid(format!(
                "p2e: dims feat_dim {f}, action_dim {a} and embed_dim {e} must all be at least 1"
            )));
        }
        let hidden = cfg.hidden.unwrap_or(e);
        if hidden == 0 {
            return Err(PluginError::config(
                "p2e config: `hidden` must be at least 1",
            ));
        }
        let dev = device(dims)?;
        let mut rng = Rng::new(dims.seed);
        let mut store = ParamStore::new();
        let err = internal("p2e init");
        let train_ens = Ensemble::new(
            &mut Vb::trainable(&mut store, &mut rng, &dev),
            cfg.models,
            f + a,
            hidden,
            e,
        )
        .map_err(&err)?;
        let view = Ensemble::new(
            &mut Vb::frozen(&mut store, &dev),
            cfg.models,
            f + a,
            hidden,
            e,
        )
        .map_err(&err)?;
        let net = TrainNet::new(store, cfg.opt.clone())?;
        Ok(P2e {
            cfg,
            feat_dim: f,
            action_dim: a,
            embed_dim: e,
            net,
            train_ens,
            view,
            rng,
            trains: 0,
            dev,
        })
    }

    /// The config in use.
    pub fn config(&self) -> &P2eConfig {
        &self.cfg
    }

    /// The ensemble's parameters: `m{k}.fc1.weight` `(F + A, H)`, `m{k}.fc1.bias`,
    /// `m{k}.fc2.weight` `(H, E)`, `m{k}.fc2.bias`.
    pub fn params(&self) -> &ParamStore {
        &self.net.store
    }

    /// Overwrites every parameter from `tensors[prefix + name]` (fixtures, tests).
    pub fn set_params(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> PluginResult<()> {
        self.net.set_params(tensors, prefix, "p2e")
    }

    fn imagined<'a>(&self, inputs: &Inputs<'a>) -> PluginResult<(Seq<'a>, Seq<'a>)> {
        let feat = seq_input(
            inputs,
            "feat",
            "N, T",
            &[self.feat_dim],
            "F = dims.feat_dim",
        )?;
        let action = seq_input(
            inputs,
            "action",
            "N, T",
            &[self.action_dim],
            "A = dims.action_dim",
        )?;
        same_lead(&feat, &action)?;
        Ok((feat, action))
    }
}

impl Explorer for P2e {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.p2e",
        version: c"0.1.0",
        name: c"p2e",
        description: c"Plan2Explore: disagreement (variance) of an ensemble predicting the next embedding from imagined features and actions",
        inputs: &[c"feat", c"action", c"embed"],
        extra_flags: 0,
    };
    const HAS_REWARD: bool = true;
    const HAS_REWARD_VJP: bool = true;
    const HAS_STATE: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        let cfg: P2eConfig = parse_config(config_toml, "p2e")?;
        P2e::new(cfg, dims)
    }

    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let feat = seq_input(
            inputs,
            "feat",
            "B, T",
            &[self.feat_dim],
            "F = dims.feat_dim",
        )?;
        let action = seq_input(
            inputs,
            "action",
            "B, T",
            &[self.action_dim],
            "A = dims.action_dim",
        )?;
        let embed = seq_input(
            inputs,
            "embed",
            "B, T",
            &[self.embed_dim],
            "E = dims.embed_dim",
        )?;
        same_lead(&feat, &action)?;
        same_lead(&feat, &embed)?;
        let (b, t) = (feat.b, feat.t);
        if t < 2 {
            return Err(PluginError::invalid(format!(
                "p2e train: sequences of T = {t} step have no (t, t+1) pair; T must be at least 2"
            )));
        }
        let err = internal("p2e train");
        let x = feat
            .tensor(&self.dev)
            .and_then(|f| pair_inputs(&f, &action, 0, b, &self.dev).map_err(&err))?;
        let y = embed
            .tensor(&self.dev)?
            .narrow(1, 1, t - 1)
            .and_then(|y| y.reshape((b * (t - 1), self.embed_dim)))
            .map_err(&err)?;
        // Mean over models and samples of ‖y − f_k(x)‖₂ (1e-12 under the root only keeps the
        // gradient finite at an exact zero error).
        let mut total: Option<Tensor> = None;
        for p in self.train_ens.predict(&x).map_err(&err)? {
            let l = (y.clone() - p)
                .and_then(|d| d.sqr())
                .and_then(|d| d.sum(D::Minus1))
                .and_then(|d| d + 1e-12)
                .and_then(|d| d.sqrt())
                .and_then(|d| d.mean_all())
                .map_err(&err)?;
            total = Some(match total {
                None => l,
                Some(s) => (s + l).map_err(&err)?,
            });
        }
        let loss = (total.expect("at least 2 models") / self.cfg.models as f64).map_err(&err)?;
        let loss_value = loss.to_scalar::<f32>().map_err(&err)? as f64;
        let info = self.net.step(&loss)?;
        self.trains += 1;
        Ok(vec![
            ("p2e_loss".into(), loss_value),
            ("p2e_grad_norm".into(), info.grad_norm as f64),
        ])
    }

    fn reward(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let (feat, action) = self.imagined(inputs)?;
        let (n, t) = (feat.b, feat.t);
        check_out(out, "reward", &[n, t])?;
        out.data.fill(0.0);
        if t < 2 {
            return Ok(());
        }
        let err = internal("p2e reward");
        let per = (CHUNK_ROWS / (t - 1)).max(1);
        let row = t * self.feat_dim;
        let mut n0 = 0;
        while n0 < n {
            let nc = per.min(n - n0);
            let f = Tensor::from_slice(
                &feat.data[n0 * row..(n0 + nc) * row],
                (nc, t, self.feat_dim),
                &self.dev,
            )
            .map_err(&err)?;
            let x = pair_inputs(&f, &action, n0, nc, &self.dev).map_err(&err)?;
            let v = to_vec(&self.view.disagreement(&x).map_err(&err)?)?;
            for i in 0..nc {
                out.data[(n0 + i) * t + 1..(n0 + i + 1) * t]
                    .copy_from_slice(&v[i * (t - 1)..(i + 1) * (t - 1)]);
            }
            n0 += nc;
        }
        Ok(())
    }

    fn reward_vjp(
        &mut self,
        inputs: &Inputs<'_>,
        grad: &TensorRef<'_>,
        out_grads: &mut [(String, OutTensor<'_>)],
    ) -> PluginResult<()> {
        let (feat, action) = self.imagined(inputs)?;
        let (n, t, fd) = (feat.b, feat.t, self.feat_dim);
        let g = grad_reward(grad, n, t)?;
        let out = vjp_output(out_grads, "feat", &[n, t, fd])?;
        out.data.fill(0.0);
        if t < 2 {
            return Ok(());
        }
        let err = internal("p2e reward_vjp");
        let per = (CHUNK_ROWS / (t - 1)).max(1);
        let row = t * fd;
        let mut n0 = 0;
        while n0 < n {
            let nc = per.min(n - n0);
            let f = Tensor::from_slice(
                &feat.data[n0 * row..(n0 + nc) * row],
                (nc, t, fd),
                &self.dev,
            )
            .and_then(|f| Var::from_tensor(&f))
            .map_err(&err)?;
            // dL/dr for t ≥ 1 (r_0 is a constant 0).
            let gr: Vec<f32> = (0..nc)
                .flat_map(|i| g[(n0 + i) * t + 1..(n0 + i + 1) * t].iter().copied())
                .collect();
            let gr = Tensor::from_vec(gr, nc * (t - 1), &self.dev).map_err(&err)?;
            let grads = pair_inputs(f.as_tensor(), &action, n0, nc, &self.dev)
                .and_then(|x| self.view.disagreement(&x))
                .and_then(|v| v.mul(&gr))
                .and_then(|v| v.sum_all())
                .and_then(|s| s.backward())
                .map_err(&err)?;
            let gf = grads.get(f.as_tensor()).ok_or_else(|| {
                PluginError::new(reverie_sdk::RV_ERR_INTERNAL, "p2e: no input gradient")
            })?;
            out.data[n0 * row..(n0 + nc) * row].copy_from_slice(&to_vec(gf)?);
            n0 += nc;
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

reverie_sdk::export_plugins!(explorer: P2e);
