//! The `rnd` explorer: Random Network Distillation (reference notes §7.2).
//!
//! Two networks of the same architecture, a copy of the world model's encoder (a CNN on frames or an
//! ELU MLP on state vectors, its widths read from the host's embedding size E) followed by
//! `Linear(E → E) → ReLU → Linear(E → E) → ReLU → Linear(E → 512)` (E = 1536 at the reference's
//! sizes), both initialised orthogonally (the reference's `utils.weight_init`: gain √2
//! for convolutions, 1 for Linears, zero biases): the *target* stays frozen, the *predictor* is
//! trained to match it on the replayed observations. Inputs are normalised per channel with the
//! batch's statistics (batch norm without affine parameters, eps 1e-5) and clamped to [−5, 5].
//!
//! `pred_err(o) = mean over the 512 outputs of (target(o) − pred(o))²`; the loss is its mean over
//! B·T. `relabel` (after `train`, same batch) updates a running mean / variance of `pred_err` with the
//! batch (init mean 0, var 1, count 1e-4; parallel update with the batch mean and unbiased variance)
//! and writes `r = scale · pred_err / (√var + 1e-8)` for every step, t = 0 included.

use std::collections::HashMap;

use candle_core::{Device, Tensor, D};
use reverie_explorer_common::{
    check_out, device, insert_orthogonal, insert_zeros, internal, params_to_tensors, parse_config,
    rms_meta, seq_input, to_vec, Seq, TrainNet,
};
use reverie_nn::layers::elu;
use reverie_nn::norm::RunningMeanStd;
use reverie_nn::{AdamConfig, Conv2d, Linear, ParamStore, Rng, Vb};
use reverie_sdk::author::{Inputs, OutTensor};
use reverie_sdk::{Explorer, Meta, PluginError, PluginResult, RvExplorerDims};
use serde::Deserialize;

/// The descriptor id.
pub const ID: &str = "org.reverie.explorer.rnd";
const STATE_VERSION: u32 = 1;
/// Batch-norm epsilon (torch's default for `BatchNorm2d`).
const BN_EPS: f64 = 1e-5;

/// The TOML config (every key optional).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RndConfig {
    /// Shape of one observation as the host passes it: `[C, H, W]` for frames (a CNN encoder) or
    /// `[D]` for state vectors (an MLP encoder). Default (empty): the shape in the host's dims.
    pub obs_shape: Vec<usize>,
    /// CNN channels of the first layer, doubled per layer. Default (0): the world model's, as the
    /// reference copies its encoder: the depth d whose last layer gives the host's embedding,
    /// `embed_dim = d · 2^(L−1) · h_L · w_L` (48 at the reference's sizes, 16 under `cpu`).
    pub cnn_depth: usize,
    /// CNN kernel sizes, stride 2, no padding. Default (empty): the world model's presets',
    /// `[4, 4, 4]` for frames up to 32×32, else `[4, 4, 4, 4]`.
    pub cnn_kernels: Vec<usize>,
    /// MLP encoder (state observations): ELU layers and units (the world model's: 4 × 400).
    pub mlp_layers: usize,
    /// Units per MLP encoder layer. Default (0): the world model's, the host's embedding size (its
    /// MLP encoder's output is its last layer).
    pub mlp_units: usize,
    /// Hidden widths of the head after the encoder, ReLU after each. Default: two of the host's
    /// embedding size, as the reference's `hidden_dim = wm.embed_dim` ([1536, 1536] at its sizes).
    pub head_units: Option<Vec<usize>>,
    /// Output size (`rnd_rep_dim`: 512).
    pub rep_dim: usize,
    /// `rnd_scale`: multiplies the reward (1.0).
    pub scale: f64,
    /// Quirk Q5: normalise the frames twice in `relabel`, as the reference does (true).
    pub double_norm: bool,
    /// Optimiser of the predictor; defaults to the world model's (lr 3e-4, eps 1e-5, clip 100, wd 1e-6).
    pub opt: AdamConfig,
}

impl Default for RndConfig {
    fn default() -> Self {
        RndConfig {
            obs_shape: vec![],
            cnn_depth: 0,
            cnn_kernels: vec![],
            mlp_layers: 4,
            mlp_units: 0,
            head_units: None,
            rep_dim: 512,
            scale: 1.0,
            double_norm: true,
            opt: AdamConfig::default(),
        }
    }
}

enum Encoder {
    Cnn(Vec<Conv2d>),
    Mlp(Vec<Linear>),
}

struct Net {
    enc: Encoder,
    head: Vec<Linear>,
}

impl Net {
    /// `x` `[rows, C, H, W]` or `[rows, D]` → `[rows, rep]`.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        match &self.enc {
            Encoder::Cnn(convs) => {
                for c in convs {
                    h = elu(&c.forward(&h)?)?;
                }
                h = h.flatten_from(1)?;
            }
            Encoder::Mlp(ls) => {
                for l in ls {
                    h = elu(&l.forward(&h)?)?;
                }
            }
        }
        let last = self.head.len() - 1;
        for (i, l) in self.head.iter().enumerate() {
            h = l.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// Parameter names and shapes of one network for `cfg`, with the gain of each weight (None for a
/// bias), and the encoder's output size. Fails with a config message when the kernels do not fit.
type Layout = Vec<(String, Vec<usize>, Option<f32>)>;

fn layout(cfg: &RndConfig) -> PluginResult<Layout> {
    let mut out: Layout = Vec::new();
    let enc_out = match *cfg.obs_shape.as_slice() {
        [c, h, w] => {
            if cfg.cnn_kernels.is_empty() || cfg.cnn_depth == 0 || c == 0 {
                return Err(PluginError::config(format!(
                    "rnd config: frames {:?} need a non-empty `cnn_kernels` (got {:?}) and \
                     `cnn_depth` >= 1 (got {})",
                    cfg.obs_shape, cfg.cnn_kernels, cfg.cnn_depth
                )));
            }
            let (mut ch, mut hh, mut ww) = (c, h, w);
            for (i, &k) in cfg.cnn_kernels.iter().enumerate() {
                if k == 0 || hh < k || ww < k {
                    return Err(PluginError::config(format!(
                        "rnd config: `cnn_kernels` = {:?} does not fit {h}x{w} frames: layer {i} \
                         (kernel {k}, stride 2) gets {hh}x{ww} inputs; use [4, 4, 4] for 32x32 and \
                         [4, 4, 4, 4] for 64x64",
                        cfg.cnn_kernels
                    )));
                }
                let o = cfg.cnn_depth << i;
                let sqrt2 = std::f32::consts::SQRT_2;
                out.push((format!("conv{i}.weight"), vec![o, ch, k, k], Some(sqrt2)));
                out.push((format!("conv{i}.bias"), vec![o], None));
                ch = o;
                hh = (hh - k) / 2 + 1;
                ww = (ww - k) / 2 + 1;
            }
            ch * hh * ww
        }
        [d] => {
            if d == 0 || cfg.mlp_layers == 0 || cfg.mlp_units == 0 {
                return Err(PluginError::config(format!(
                    "rnd config: state observations [{d}] need `mlp_layers` and `mlp_units` >= 1 \
                     (got {} and {})",
                    cfg.mlp_layers, cfg.mlp_units
                )));
            }
            let mut inp = d;
            for i in 0..cfg.mlp_layers {
                out.push((
                    format!("enc{i}.weight"),
                    vec![inp, cfg.mlp_units],
                    Some(1.0),
                ));
                out.push((format!("enc{i}.bias"), vec![cfg.mlp_units], None));
                inp = cfg.mlp_units;
            }
            inp
        }
        _ => {
            return Err(PluginError::config(format!(
                "rnd config: `obs_shape` = {:?} must be [C, H, W] (frames) or [D] (states)",
                cfg.obs_shape
            )))
        }
    };
    let head = cfg.head_units.as_deref().unwrap_or(&[]);
    if cfg.rep_dim == 0 || head.contains(&0) {
        return Err(PluginError::config(format!(
            "rnd config: `head_units` {head:?} and `rep_dim` {} must be >= 1",
            cfg.rep_dim
        )));
    }
    let mut inp = enc_out;
    for (i, &u) in head.iter().chain([&cfg.rep_dim]).enumerate() {
        out.push((format!("fc{i}.weight"), vec![inp, u], Some(1.0)));
        out.push((format!("fc{i}.bias"), vec![u], None));
        inp = u;
    }
    Ok(out)
}

/// Fills the sizes `cfg` leaves to the world model (`cnn_kernels` empty, `cnn_depth` or
/// `mlp_units` 0, no `head_units`) from the host's dims, as the reference copies the world
/// model's encoder and sizes the head by its embedding. `obs_shape` must be set.
pub fn resolve(cfg: &mut RndConfig, dims: &RvExplorerDims) -> PluginResult<()> {
    let embed = dims.embed_dim as usize;
    let from_host = |key: &str| {
        if embed == 0 {
            Err(PluginError::config(format!(
                "rnd config: the host gave no embedding size to take `{key}` from; set it"
            )))
        } else {
            Ok(embed)
        }
    };
    if let [_, h, w] = *cfg.obs_shape.as_slice() {
        if cfg.cnn_kernels.is_empty() {
            cfg.cnn_kernels = if h <= 32 { vec![4; 3] } else { vec![4; 4] };
        }
        if cfg.cnn_depth == 0 {
            // The last layer's size per unit of depth: 2^(L−1) · h_L · w_L.
            let (mut hh, mut ww) = (h, w);
            for &k in &cfg.cnn_kernels {
                if k == 0 || hh < k || ww < k {
                    (hh, ww) = (0, 0); // layout() refuses these kernels with its own message
                    break;
                }
                (hh, ww) = ((hh - k) / 2 + 1, (ww - k) / 2 + 1);
            }
            let per_depth = (1usize << (cfg.cnn_kernels.len() - 1)) * hh * ww;
            cfg.cnn_depth = if per_depth == 0 {
                1
            } else {
                let embed = from_host("cnn_depth")?;
                if embed % per_depth != 0 {
                    return Err(PluginError::config(format!(
                        "rnd config: the world model's embedding ({embed}) is no depth of \
                         `cnn_kernels` {:?} on {h}x{w} frames ({per_depth} per channel of \
                         depth); set `cnn_kernels` to the world model's, or `cnn_depth`",
                        cfg.cnn_kernels
                    )));
                }
                embed / per_depth
            };
        }
    } else if cfg.mlp_units == 0 && cfg.obs_shape.len() == 1 {
        cfg.mlp_units = from_host("mlp_units")?;
    }
    if cfg.head_units.is_none() {
        let e = from_host("head_units")?;
        cfg.head_units = Some(vec![e, e]);
    }
    Ok(())
}

/// Parameter names and shapes of one network (predictor or target) for `cfg`; the config errors
/// of `create` (kernels that do not fit the frames, zero sizes) come from here.
pub fn param_shapes(cfg: &RndConfig) -> PluginResult<Vec<(String, Vec<usize>)>> {
    Ok(layout(cfg)?.into_iter().map(|(n, s, _)| (n, s)).collect())
}

/// Builds a network over the variables of `vb` (which must exist).
fn build(vb: &mut Vb, cfg: &RndConfig) -> candle_core::Result<Net> {
    let lay = layout(cfg).map_err(|e| candle_core::Error::Msg(e.message))?;
    let dims_of = |name: &str| -> Vec<usize> {
        lay.iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, s, _)| s.clone())
            .expect("layout has it")
    };
    let enc = if cfg.obs_shape.len() == 3 {
        let mut convs = Vec::new();
        for i in 0..cfg.cnn_kernels.len() {
            let s = dims_of(&format!("conv{i}.weight"));
            convs.push(Conv2d::new(
                &mut vb.pp(&format!("conv{i}")),
                s[1],
                s[0],
                s[2],
                2,
            )?);
        }
        Encoder::Cnn(convs)
    } else {
        let mut ls = Vec::new();
        for i in 0..cfg.mlp_layers {
            let s = dims_of(&format!("enc{i}.weight"));
            ls.push(Linear::new(
                &mut vb.pp(&format!("enc{i}")),
                s[0],
                s[1],
                true,
            )?);
        }
        Encoder::Mlp(ls)
    };
    let mut head = Vec::new();
    for i in 0..=cfg.head_units.as_ref().map_or(0, Vec::len) {
        let s = dims_of(&format!("fc{i}.weight"));
        head.push(Linear::new(
            &mut vb.pp(&format!("fc{i}")),
            s[0],
            s[1],
            true,
        )?);
    }
    Ok(Net { enc, head })
}

fn init_store(rng: &mut Rng, lay: &Layout, dev: &Device) -> PluginResult<ParamStore> {
    let mut store = ParamStore::new();
    for (name, shape, gain) in lay {
        match gain {
            Some(g) => insert_orthogonal(&mut store, dev, rng, name, shape, *g)?,
            None => insert_zeros(&mut store, dev, name, shape)?,
        }
    }
    Ok(store)
}

/// Batch norm with the batch's statistics and no affine parameters, then a clamp to [−5, 5]:
/// `x` is `[rows, C, S]` (S = H·W, or 1 for state vectors), normalised per channel over rows and S.
pub fn batch_norm_clamp(x: &[f32], rows: usize, c: usize, s: usize) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    let count = (rows * s) as f64;
    for ch in 0..c {
        let plane = |r: usize| &x[(r * c + ch) * s..(r * c + ch + 1) * s];
        let mean = (0..rows)
            .map(|r| plane(r).iter().map(|&v| v as f64).sum::<f64>())
            .sum::<f64>()
            / count;
        let var = (0..rows)
            .map(|r| {
                plane(r)
                    .iter()
                    .map(|&v| (v as f64 - mean).powi(2))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / count;
        let inv = 1.0 / (var + BN_EPS).sqrt();
        for r in 0..rows {
            let o = &mut out[(r * c + ch) * s..(r * c + ch + 1) * s];
            for (dst, &v) in o.iter_mut().zip(plane(r)) {
                *dst = ((v as f64 - mean) * inv).clamp(-5.0, 5.0) as f32;
            }
        }
    }
    out
}

/// The RND explorer.
pub struct Rnd {
    cfg: RndConfig,
    net: TrainNet,
    pred: Net,
    pred_view: Net,
    target_store: ParamStore,
    target: Net,
    rms: RunningMeanStd,
    last_reward_mean: f64,
    rng: Rng,
    trains: u64,
    dev: Device,
}

impl Rnd {
    /// Predictor and target for `cfg`, initialised from `seed`.
    pub fn new(cfg: RndConfig, seed: u64, dev: Device) -> PluginResult<Self> {
        if !(cfg.scale.is_finite() && cfg.scale >= 0.0) {
            return Err(PluginError::config(format!(
                "rnd config: `scale` = {} must be finite and >= 0",
                cfg.scale
            )));
        }
        let lay = layout(&cfg)?;
        let mut rng = Rng::new(seed);
        let mut store = init_store(&mut rng, &lay, &dev)?;
        let mut target_store = init_store(&mut rng, &lay, &dev)?;
        let err = internal("rnd init");
        let pred = build(&mut Vb::trainable(&mut store, &mut rng, &dev), &cfg).map_err(&err)?;
        let pred_view = build(&mut Vb::frozen(&mut store, &dev), &cfg).map_err(&err)?;
        let target = build(&mut Vb::frozen(&mut target_store, &dev), &cfg).map_err(&err)?;
        let net = TrainNet::new(store, cfg.opt.clone())?;
        Ok(Rnd {
            cfg,
            net,
            pred,
            pred_view,
            target_store,
            target,
            rms: RunningMeanStd::default(),
            last_reward_mean: 0.0,
            rng,
            trains: 0,
            dev,
        })
    }

    /// The config in use.
    pub fn config(&self) -> &RndConfig {
        &self.cfg
    }

    /// The predictor's parameters (`conv{i}.*` or `enc{i}.*`, then `fc{i}.*`; Linear weights `(in, out)`).
    pub fn params(&self) -> &ParamStore {
        &self.net.store
    }

    /// The frozen target's parameters (same names).
    pub fn target_params(&self) -> &ParamStore {
        &self.target_store
    }

    /// The running statistics of the prediction error (mean, var, count).
    pub fn running_stats(&self) -> (f64, f64, f64) {
        (self.rms.mean, self.rms.var, self.rms.count)
    }

    /// Overwrites the predictor from `tensors[prefix + "pred." + name]` and the target from
    /// `tensors[prefix + "target." + name]` (fixtures, tests).
    pub fn set_params(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> PluginResult<()> {
        let e = |e: candle_core::Error| PluginError::invalid(format!("rnd set_params: {e}"));
        self.net
            .store
            .load_from(tensors, &format!("{prefix}pred."))
            .map_err(e)?;
        self.target_store
            .load_from(tensors, &format!("{prefix}target."))
            .map_err(e)
    }

    fn obs<'a>(&self, inputs: &Inputs<'a>) -> PluginResult<Seq<'a>> {
        let note = if self.cfg.obs_shape.len() == 3 {
            "the config's obs_shape [C, H, W]"
        } else {
            "the config's obs_shape [D]"
        };
        seq_input(inputs, "obs", "B, T", &self.cfg.obs_shape, note)
    }

    /// The normalised observations as `[B·T, ...obs_shape]`, normalised `times` times.
    fn normalised(&self, obs: &Seq<'_>, times: usize) -> PluginResult<Tensor> {
        let rows = obs.b * obs.t;
        let (c, s) = match *self.cfg.obs_shape.as_slice() {
            [c, h, w] => (c, h * w),
            [d] => (d, 1),
            _ => unreachable!("validated at create"),
        };
        let mut x = batch_norm_clamp(obs.data, rows, c, s);
        for _ in 1..times {
            x = batch_norm_clamp(&x, rows, c, s);
        }
        let mut shape = vec![rows];
        shape.extend_from_slice(&self.cfg.obs_shape);
        Tensor::from_vec(x, shape, &self.dev).map_err(internal("rnd"))
    }

    /// `pred_err` per row, `[rows]`.
    fn pred_err(&self, pred: &Net, x: &Tensor) -> candle_core::Result<Tensor> {
        let t = self.target.forward(x)?;
        let p = pred.forward(x)?;
        (t - p)?.sqr()?.mean(D::Minus1)
    }
}

impl Explorer for Rnd {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.rnd",
        version: c"0.1.0",
        name: c"rnd",
        description: c"RND: error of a predictor of a frozen random network on the observations, over its running deviation; relabelled into replayed rewards",
        inputs: &[c"obs"],
        extra_flags: 0,
    };
    const HAS_RELABEL: bool = true;
    const HAS_STATE: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        let mut cfg: RndConfig = parse_config(config_toml, "rnd")?;
        if cfg.obs_shape.is_empty() {
            cfg.obs_shape = match (dims.obs_channels, dims.obs_height, dims.obs_width) {
                (0, _, _) if dims.obs_state_dim > 0 => vec![dims.obs_state_dim as usize],
                (c, h, w) if c > 0 => vec![c as usize, h as usize, w as usize],
                _ => {
                    return Err(PluginError::config(
                        "rnd config: the host gave no observation shape; set `obs_shape` \
                         ([C, H, W] or [D])",
                    ))
                }
            };
        }
        resolve(&mut cfg, dims)?;
        Rnd::new(cfg, dims.seed, device(dims)?)
    }

    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let obs = self.obs(inputs)?;
        let x = self.normalised(&obs, 1)?;
        let err = internal("rnd train");
        let loss = self
            .pred_err(&self.pred, &x)
            .and_then(|e| e.mean_all())
            .map_err(&err)?;
        let loss_value = loss.to_scalar::<f32>().map_err(&err)? as f64;
        let info = self.net.step(&loss)?;
        self.trains += 1;
        Ok(vec![
            ("rnd_loss".into(), loss_value),
            ("rnd_grad_norm".into(), info.grad_norm as f64),
            // The rewards are computed in `relabel`, after this call: the previous batch's mean.
            ("rnd_reward_mean".into(), self.last_reward_mean),
            ("rnd_err_std".into(), self.rms.var.sqrt()),
        ])
    }

    fn relabel(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let obs = self.obs(inputs)?;
        check_out(out, "reward", &[obs.b, obs.t])?;
        // Quirk Q5: the reference's training pass writes the normalised frames back into the batch,
        // so its reward pass normalises them again. Kept by default (`double_norm`): it costs one
        // more pass over the frames, and the second normalisation is close to the identity anyway.
        let times = if self.cfg.double_norm { 2 } else { 1 };
        let x = self.normalised(&obs, times)?;
        let e = to_vec(
            &self
                .pred_err(&self.pred_view, &x)
                .map_err(internal("rnd relabel"))?,
        )?;
        self.rms.update(&e);
        let k = self.cfg.scale / (self.rms.var.sqrt() + 1e-8);
        let mut sum = 0.0;
        for (o, v) in out.data.iter_mut().zip(&e) {
            let r = *v as f64 * k;
            *o = r as f32;
            sum += r;
        }
        self.last_reward_mean = sum / e.len() as f64;
        Ok(())
    }

    fn save(&self) -> PluginResult<Vec<u8>> {
        let target = params_to_tensors(&self.target_store, "target.")?;
        let mut meta = HashMap::from([(
            "last_reward_mean".to_string(),
            format!("{:?}", self.last_reward_mean),
        )]);
        rms_meta(&mut meta, "rms", &self.rms);
        self.net
            .save_state(ID, STATE_VERSION, self.trains, &self.rng, target, meta)
    }

    fn load(&mut self, blob: &[u8]) -> PluginResult<()> {
        let target: Vec<String> = (self.target_store.vars().iter())
            .map(|(n, _)| format!("target.{n}"))
            .collect();
        let s = self.net.open_state(blob, ID, STATE_VERSION, &target)?;
        s.blob.check_shapes(&self.target_store, "target.")?;
        let rms = s.blob.rms("rms")?;
        let last: f64 = s.blob.parse("last_reward_mean")?;
        self.net.load_from(&s.blob)?;
        s.blob.load_params(&self.target_store, "target.")?;
        self.rms = rms;
        self.last_reward_mean = last;
        self.trains = s.trains;
        self.rng = s.rng;
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Rnd);
