//! The `icm` explorer: the forward model of the Intrinsic Curiosity Module (reference notes §7.1).
//!
//! A forward net `f(e_t, a_{t+1}) → e_{t+1}` over the world model's encoder embeddings,
//! `Linear(E + A → H) → ReLU → Linear(H → E)` with orthogonal weights (gain 1) and zero biases (the
//! reference's `utils.weight_init`), is trained on each replayed batch before the world-model step
//! with the mean L2 norm of its error. Then `relabel` (with the updated weights) writes the
//! intrinsic reward into the batch: `r[:, t] = log(1 + scale·‖e_{t+1} − f(e_t, a_{t+1})‖₂)` at
//! t ≥ 1 and `r[:, 0] = 1.0`; the host's reward head learns it and the actor uses the head.
//!
//! The reference also builds an inverse (backward) net, `Linear(2E → E) → ReLU → Linear(E → A) →
//! Tanh`, but never trains or uses it (its loss is commented out, quirk Q12): it is not built here.

use std::collections::HashMap;

use candle_core::{Device, Tensor, D};
use reverie_explorer_common::{
    check_out, device, insert_orthogonal_mlp, internal, parse_config, same_lead, seq_input, to_vec,
    Seq, TrainNet,
};
use reverie_nn::{AdamConfig, Linear, ParamStore, Rng, Vb};
use reverie_sdk::author::{Inputs, OutTensor};
use reverie_sdk::{Explorer, Meta, PluginError, PluginResult, RvExplorerDims, RV_CAP_RELABEL};
use serde::Deserialize;

/// The descriptor id.
pub const ID: &str = "org.reverie.explorer.icm";
const STATE_VERSION: u32 = 1;

/// The TOML config (every key optional).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IcmConfig {
    /// Hidden width of the forward net; absent: `dims.embed_dim` (the reference: 1536 = embed).
    pub hidden: Option<usize>,
    /// `icm_scale`: the error is scaled before the log (the reference: 1.0).
    pub scale: f64,
    /// Optimiser; defaults to the world model's (lr 3e-4, eps 1e-5, clip 100, wd 1e-6).
    pub opt: AdamConfig,
}

impl Default for IcmConfig {
    fn default() -> Self {
        IcmConfig {
            hidden: None,
            scale: 1.0,
            opt: AdamConfig::default(),
        }
    }
}

struct Forward {
    fc1: Linear,
    fc2: Linear,
}

impl Forward {
    fn new(vb: &mut Vb, inp: usize, hidden: usize, out: usize) -> candle_core::Result<Self> {
        Ok(Forward {
            fc1: Linear::new(&mut vb.pp("fc1"), inp, hidden, true)?,
            fc2: Linear::new(&mut vb.pp("fc2"), hidden, out, true)?,
        })
    }

    /// ‖y − f(x)‖₂ per row, `eps` under the root.
    fn error(&self, x: &Tensor, y: &Tensor, eps: f64) -> candle_core::Result<Tensor> {
        let pred = self.fc2.forward(&self.fc1.forward(x)?.relu()?)?;
        ((y - pred)?.sqr()?.sum(D::Minus1)? + eps)?.sqrt()
    }
}

/// The ICM explorer.
pub struct Icm {
    cfg: IcmConfig,
    embed_dim: usize,
    action_dim: usize,
    net: TrainNet,
    train_fwd: Forward,
    view: Forward,
    rng: Rng,
    trains: u64,
    dev: Device,
}

impl Icm {
    /// A forward net for `dims` with `cfg`.
    pub fn new(cfg: IcmConfig, dims: &RvExplorerDims) -> PluginResult<Self> {
        let (e, a) = (dims.embed_dim as usize, dims.action_dim as usize);
        if e == 0 || a == 0 {
            return Err(PluginError::invalid(format!(
                "icm: dims embed_dim {e} and action_dim {a} must be at least 1"
            )));
        }
        let hidden = cfg.hidden.unwrap_or(e);
        if hidden == 0 {
            return Err(PluginError::config(
                "icm config: `hidden` must be at least 1",
            ));
        }
        if !(cfg.scale.is_finite() && cfg.scale >= 0.0) {
            return Err(PluginError::config(format!(
                "icm config: `scale` = {} must be finite and >= 0",
                cfg.scale
            )));
        }
        let dev = device(dims)?;
        let mut rng = Rng::new(dims.seed);
        let mut store = ParamStore::new();
        insert_orthogonal_mlp(&mut store, &dev, &mut rng, &[e + a, hidden, e])?;
        let err = internal("icm init");
        let train_fwd = Forward::new(
            &mut Vb::trainable(&mut store, &mut rng, &dev),
            e + a,
            hidden,
            e,
        )
        .map_err(&err)?;
        let view =
            Forward::new(&mut Vb::frozen(&mut store, &dev), e + a, hidden, e).map_err(&err)?;
        let net = TrainNet::new(store, cfg.opt.clone())?;
        Ok(Icm {
            cfg,
            embed_dim: e,
            action_dim: a,
            net,
            train_fwd,
            view,
            rng,
            trains: 0,
            dev,
        })
    }

    /// The config in use.
    pub fn config(&self) -> &IcmConfig {
        &self.cfg
    }

    /// The forward net's parameters: `fc1.weight` `(E + A, H)`, `fc1.bias`, `fc2.weight` `(H, E)`,
    /// `fc2.bias`.
    pub fn params(&self) -> &ParamStore {
        &self.net.store
    }

    /// Overwrites every parameter from `tensors[prefix + name]` (fixtures, tests).
    pub fn set_params(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> PluginResult<()> {
        self.net.set_params(tensors, prefix, "icm")
    }

    fn batch<'a>(&self, inputs: &Inputs<'a>) -> PluginResult<(Seq<'a>, Seq<'a>)> {
        let embed = seq_input(
            inputs,
            "embed",
            "B, T",
            &[self.embed_dim],
            "E = dims.embed_dim",
        )?;
        let action = seq_input(
            inputs,
            "action",
            "B, T",
            &[self.action_dim],
            "A = dims.action_dim",
        )?;
        same_lead(&embed, &action)?;
        Ok((embed, action))
    }

    /// `x = [e[:, :−1], a[:, 1:]]` `[B·(T−1), E + A]` and `y = e[:, 1:]` `[B·(T−1), E]`.
    fn pairs(&self, embed: &Seq<'_>, action: &Seq<'_>) -> PluginResult<(Tensor, Tensor)> {
        let (b, t) = (embed.b, embed.t);
        let err = internal("icm");
        let e = embed.tensor(&self.dev)?;
        let a = action.tensor(&self.dev)?;
        let x = Tensor::cat(
            &[
                &e.narrow(1, 0, t - 1).map_err(&err)?,
                &a.narrow(1, 1, t - 1).map_err(&err)?,
            ],
            2,
        )
        .and_then(|x| x.reshape((b * (t - 1), self.embed_dim + self.action_dim)))
        .map_err(&err)?;
        let y = e
            .narrow(1, 1, t - 1)
            .and_then(|y| y.reshape((b * (t - 1), self.embed_dim)))
            .map_err(&err)?;
        Ok((x, y))
    }
}

impl Explorer for Icm {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.icm",
        version: c"0.1.0",
        name: c"icm",
        description: c"ICM: log(1 + forward-model error) of the next encoder embedding, relabelled into replayed rewards",
        inputs: &[c"embed", c"action"],
        extra_flags: 0,
    };
    const HAS_RELABEL: bool = true;
    const HAS_STATE: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        let cfg: IcmConfig = parse_config(config_toml, "icm")?;
        Icm::new(cfg, dims)
    }

    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let (embed, action) = self.batch(inputs)?;
        if embed.t < 2 {
            return Err(PluginError::invalid(format!(
                "icm train: sequences of T = {} step have no (t, t+1) pair; T must be at least 2",
                embed.t
            )));
        }
        let (x, y) = self.pairs(&embed, &action)?;
        let err = internal("icm train");
        // Mean L2 norm (not squared); 1e-12 under the root only keeps the gradient finite at an
        // exact zero error.
        let loss = self
            .train_fwd
            .error(&x, &y, 1e-12)
            .and_then(|d| d.mean_all())
            .map_err(&err)?;
        let loss_value = loss.to_scalar::<f32>().map_err(&err)? as f64;
        let info = self.net.step(&loss)?;
        self.trains += 1;
        Ok(vec![
            ("icm_loss".into(), loss_value),
            ("icm_grad_norm".into(), info.grad_norm as f64),
        ])
    }

    fn relabel(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let (embed, action) = self.batch(inputs)?;
        let (b, t) = (embed.b, embed.t);
        check_out(out, "reward", &[b, t])?;
        let errs = if t >= 2 {
            let (x, y) = self.pairs(&embed, &action)?;
            to_vec(
                &self
                    .view
                    .error(&x, &y, 0.0)
                    .map_err(internal("icm relabel"))?,
            )?
        } else {
            Vec::new()
        };
        for i in 0..b {
            // Quirk Q4, kept as in the reference: the first step of every replayed window gets
            // reward 1.0 (it has no predecessor in the window), which the reward head then learns.
            out.data[i * t] = 1.0;
            for s in 1..t {
                out.data[i * t + s] =
                    (self.cfg.scale * errs[i * (t - 1) + s - 1] as f64).ln_1p() as f32;
            }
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

/// The capability bits the descriptor gets (for tests).
pub const FLAGS: u64 = RV_CAP_RELABEL | reverie_sdk::RV_CAP_STATE;

reverie_sdk::export_plugins!(explorer: Icm);
