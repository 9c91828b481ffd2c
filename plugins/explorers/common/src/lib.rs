//! Plumbing shared by reverie's Rust explorer plugins (see README.md): TOML configs, input checks,
//! versioned state blobs, orthogonal initialisation, a parameter store with its optimiser, and the
//! k-NN particle-based entropy of APT and APS ([`knn`], [`pbe`]).

use std::collections::HashMap;

use candle_core::{Device, Tensor, Var};
use reverie_nn::norm::RunningMeanStd;
use reverie_nn::optim::StepInfo;
use reverie_nn::{Adam, AdamConfig, ParamStore, Rng};
use reverie_sdk::author::{Inputs, OutTensor};
use reverie_sdk::{PluginError, PluginResult, RvExplorerDims, RV_DEVICE_CPU, RV_DEVICE_CUDA};
use serde::de::DeserializeOwned;

pub mod knn;
pub mod pbe;

pub use candle_core;
pub use reverie_nn;

/// Parses a plugin's TOML config. The struct should be `#[serde(deny_unknown_fields, default)]`:
/// an empty config gives the defaults, an unknown key is refused with a message naming it.
pub fn parse_config<T: DeserializeOwned>(config_toml: &str, plugin: &str) -> PluginResult<T> {
    toml::from_str(config_toml).map_err(|e| {
        let at = e
            .span()
            .and_then(|s| config_toml.get(s))
            .map(|s| format!(" (at `{}`)", s.trim()))
            .unwrap_or_default();
        PluginError::config(format!("{plugin} config: {}{at}", e.message().trim_end()))
    })
}

/// Maps a candle error inside the plugin's own tensor code to `RV_ERR_INTERNAL`, prefixed by `what`.
pub fn internal(what: &str) -> impl Fn(candle_core::Error) -> PluginError + '_ {
    move |e| PluginError::new(reverie_sdk::RV_ERR_INTERNAL, format!("{what}: {e}"))
}

/// Where the plugin trains its networks: the host's device hint (`dims.device`) when this
/// plugin is built with its `cuda` feature, else the CPU (a CPU build serves a GPU host too; its
/// inputs and outputs are host memory either way).
pub fn device(dims: &RvExplorerDims) -> PluginResult<Device> {
    match dims.device {
        RV_DEVICE_CPU => Ok(Device::Cpu),
        RV_DEVICE_CUDA if !cfg!(feature = "cuda") => Ok(Device::Cpu),
        RV_DEVICE_CUDA => reverie_nn::device::cuda(dims.device_ordinal as usize).map_err(|e| {
            PluginError::new(reverie_sdk::RV_ERR_INTERNAL, format!("dims.device: {e}"))
        }),
        d => Err(PluginError::invalid(format!(
            "dims.device is {d}: expected RV_DEVICE_CPU ({RV_DEVICE_CPU}) or RV_DEVICE_CUDA \
             ({RV_DEVICE_CUDA})"
        ))),
    }
}

/// A checked `[B, T, ...]` (or `[N, T, ...]`) f32 input.
#[derive(Debug, Clone)]
pub struct Seq<'a> {
    /// The input's name.
    pub name: &'a str,
    /// Leading (batch) size: B or N.
    pub b: usize,
    /// Time steps.
    pub t: usize,
    /// The full shape.
    pub shape: Vec<usize>,
    /// Row-major elements.
    pub data: &'a [f32],
}

impl Seq<'_> {
    /// Elements per (b, t) step.
    pub fn row(&self) -> usize {
        self.shape[2..].iter().product()
    }

    /// The input as a candle tensor (copied).
    pub fn tensor(&self, dev: &Device) -> PluginResult<Tensor> {
        Tensor::from_slice(self.data, self.shape.as_slice(), dev).map_err(internal(self.name))
    }

    /// The input as a tensor of shape `[b·t, ...]`.
    pub fn flat_tensor(&self, dev: &Device) -> PluginResult<Tensor> {
        let mut s = vec![self.b * self.t];
        s.extend_from_slice(&self.shape[2..]);
        Tensor::from_slice(self.data, s.as_slice(), dev).map_err(internal(self.name))
    }
}

fn shape_label(lead: &str, trailing: &[usize]) -> String {
    let mut s = format!("[{lead}");
    for d in trailing {
        s.push_str(&format!(", {d}"));
    }
    s.push(']');
    s
}

/// The input `name`, which must be `[<lead>, trailing...]`; `lead` names the two leading
/// dimensions in messages ("B, T" or "N, T"), `note` says where the trailing sizes come from.
pub fn seq_input<'a>(
    inputs: &Inputs<'a>,
    name: &'a str,
    lead: &str,
    trailing: &[usize],
    note: &str,
) -> PluginResult<Seq<'a>> {
    let want = shape_label(lead, trailing);
    let (shape, data) = inputs.f32(name).map_err(|e| {
        PluginError::invalid(format!(
            "{}; this explorer needs `{name}` {want} ({note})",
            e.message
        ))
    })?;
    let shape: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
    if shape.len() != 2 + trailing.len() || shape[2..] != *trailing {
        return Err(PluginError::invalid(format!(
            "input `{name}` must be {want} ({note}), got {shape:?}"
        )));
    }
    if shape[0] == 0 || shape[1] == 0 {
        return Err(PluginError::invalid(format!(
            "input `{name}` is empty ({shape:?}); expected {want} with {lead} at least 1"
        )));
    }
    Ok(Seq {
        name,
        b: shape[0],
        t: shape[1],
        shape,
        data,
    })
}

/// The `N` replayed steps `regress_context` chooses a task's context from: `feat` `[N, F]`,
/// `reward` `[N]` and `log_lik` `[N, K]` (row-major), checked against each other.
#[derive(Debug, Clone, Copy)]
pub struct RegressInputs<'a> {
    pub n: usize,
    pub feat: &'a [f32],
    pub reward: &'a [f32],
    pub log_lik: &'a [f32],
}

/// Reads and checks `regress_context`'s inputs for features of `f` and contexts of `k` values.
pub fn regress_inputs<'a>(
    inputs: &Inputs<'a>,
    f: usize,
    k: usize,
) -> PluginResult<RegressInputs<'a>> {
    let get = |name: &str, trailing: &[usize], note: &str| {
        let want = shape_label("N", trailing);
        let (shape, data) = inputs.f32(name).map_err(|e| {
            PluginError::invalid(format!(
                "{}; regress_context needs `{name}` {want} ({note})",
                e.message
            ))
        })?;
        let shape: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
        if shape.len() != 1 + trailing.len() || shape[1..] != *trailing || shape[0] == 0 {
            return Err(PluginError::invalid(format!(
                "regress_context input `{name}` must be {want} with N at least 1 ({note}), got \
                 {shape:?}"
            )));
        }
        Ok((shape[0], data))
    };
    let (n, feat) = get("feat", &[f], "F = dims.feat_dim")?;
    let (nr, reward) = get("reward", &[], "the task's reward of each step")?;
    let (nl, log_lik) = get("log_lik", &[k], "K = context_dim")?;
    if nr != n || nl != n {
        return Err(PluginError::invalid(format!(
            "regress_context inputs disagree on N: feat {n}, reward {nr}, log_lik {nl}"
        )));
    }
    Ok(RegressInputs {
        n,
        feat,
        reward,
        log_lik,
    })
}

/// Checks that a context output of `call` (`sample_context`, `regress_context`) holds `k` values.
pub fn check_context_out(out: &[f32], k: usize, call: &str) -> PluginResult<()> {
    if out.len() != k {
        return Err(PluginError::invalid(format!(
            "{call}: the output has {} values, context_dim is {k}",
            out.len()
        )));
    }
    Ok(())
}

/// Checks that `b` has the same two leading dimensions as `a`.
pub fn same_lead(a: &Seq<'_>, b: &Seq<'_>) -> PluginResult<()> {
    if (a.b, a.t) != (b.b, b.t) {
        return Err(PluginError::invalid(format!(
            "inputs `{}` {:?} and `{}` {:?} must share their two leading dimensions",
            a.name, a.shape, b.name, b.shape
        )));
    }
    Ok(())
}

/// Checks that a host-allocated output (reward or gradient) has `shape`.
pub fn check_out(out: &OutTensor<'_>, what: &str, shape: &[usize]) -> PluginResult<()> {
    let got: Vec<usize> = out.shape.iter().map(|&d| d as usize).collect();
    if got != shape || out.data.len() != shape.iter().product::<usize>() {
        return Err(PluginError::invalid(format!(
            "output `{what}` must be {shape:?}, the host allocated {got:?}"
        )));
    }
    Ok(())
}

/// The gradient output named `name` from `reward_vjp`'s list, checked against `shape`; every
/// other requested name is refused (this explorer differentiates w.r.t. `name` only).
pub fn vjp_output<'o, 'a>(
    outs: &'o mut [(String, OutTensor<'a>)],
    name: &str,
    shape: &[usize],
) -> PluginResult<&'o mut OutTensor<'a>> {
    if let Some((other, _)) = outs.iter().find(|(n, _)| n != name) {
        return Err(PluginError::invalid(format!(
            "reward_vjp: this explorer gives gradients w.r.t. `{name}` only, not `{other}`"
        )));
    }
    let (_, out) = outs.iter_mut().next().ok_or_else(|| {
        PluginError::invalid(format!(
            "reward_vjp: no output requested; ask for `{name}` {shape:?}"
        ))
    })?;
    check_out(out, &format!("d{name}"), shape)?;
    Ok(out)
}

/// Checks `grad_reward` against `[n, t]` and returns its values.
pub fn grad_reward<'a>(
    g: &reverie_sdk::author::TensorRef<'a>,
    n: usize,
    t: usize,
) -> PluginResult<&'a [f32]> {
    let data = g.f32("grad_reward")?;
    let shape: Vec<usize> = g.shape.iter().map(|&d| d as usize).collect();
    if shape != [n, t] {
        return Err(PluginError::invalid(format!(
            "grad_reward must be [{n}, {t}] like the reward, got {shape:?}"
        )));
    }
    Ok(data)
}

// ---- state blobs ----

const MAGIC: &[u8; 8] = b"RVEXPST\0";
const META_KEY: &str = "reverie_explorer_state";

/// Encodes `tensors` and `meta` as a versioned blob:
/// magic (8 bytes), format version (u32 LE), payload length (u64 LE), safetensors payload whose
/// metadata holds `plugin` (the id) and `meta`.
pub fn encode_state(
    plugin_id: &str,
    version: u32,
    tensors: &[(String, Tensor)],
    mut meta: HashMap<String, String>,
) -> PluginResult<Vec<u8>> {
    meta.insert("plugin".into(), plugin_id.into());
    // One metadata entry with the pairs sorted, so that the same state gives the same bytes
    // (safetensors writes a map's entries in hash order).
    let sorted: std::collections::BTreeMap<_, _> = meta.into_iter().collect();
    let mut text = String::new();
    for (k, v) in sorted {
        if k.contains(['=', '\n']) || v.contains('\n') {
            return Err(PluginError::state(format!(
                "{plugin_id}: state metadata `{k}` cannot be stored"
            )));
        }
        text.push_str(&format!("{k}={v}\n"));
    }
    let data: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let md = HashMap::from([(META_KEY.to_string(), text)]);
    let payload = safetensors::tensor::serialize(data, Some(md))
        .map_err(|e| PluginError::state(format!("{plugin_id}: serialising the state: {e}")))?;
    let mut out = Vec::with_capacity(20 + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&payload);
    Ok(out)
}

/// A decoded state blob.
pub struct StateBlob {
    /// Tensors by name.
    pub tensors: HashMap<String, Tensor>,
    /// Metadata by key.
    pub meta: HashMap<String, String>,
    plugin_id: String,
}

/// Decodes a blob written by [`encode_state`] with the same plugin id and `version`.
pub fn decode_state(blob: &[u8], plugin_id: &str, version: u32) -> PluginResult<StateBlob> {
    let bad = |m: String| PluginError::state(format!("{plugin_id} state: {m}"));
    if blob.len() < 20 || &blob[..8] != MAGIC {
        return Err(bad(format!(
            "not an explorer state blob ({} bytes, no `RVEXPST` header)",
            blob.len()
        )));
    }
    let v = u32::from_le_bytes(blob[8..12].try_into().unwrap());
    if v != version {
        return Err(bad(format!(
            "format version {v} is not the version this plugin reads ({version})"
        )));
    }
    let len = u64::from_le_bytes(blob[12..20].try_into().unwrap());
    if len != (blob.len() - 20) as u64 {
        return Err(bad(format!(
            "the header says {len} payload bytes, the blob has {}",
            blob.len() - 20
        )));
    }
    let payload = &blob[20..];
    let (_, md) = safetensors::SafeTensors::read_metadata(payload)
        .map_err(|e| bad(format!("payload is not safetensors: {e}")))?;
    let text = md
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| bad(format!("payload has no `{META_KEY}` metadata")))?;
    let meta: HashMap<String, String> = text
        .lines()
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    match meta.get("plugin") {
        Some(p) if p == plugin_id => {}
        other => {
            return Err(bad(format!(
                "the blob was written by {:?}, not by this plugin",
                other.map(String::as_str).unwrap_or("an unknown plugin")
            )))
        }
    }
    let tensors = candle_core::safetensors::load_buffer(payload, &Device::Cpu)
        .map_err(|e| bad(format!("reading tensors: {e}")))?;
    Ok(StateBlob {
        tensors,
        meta,
        plugin_id: plugin_id.into(),
    })
}

impl StateBlob {
    fn err(&self, m: String) -> PluginError {
        PluginError::state(format!("{} state: {m}", self.plugin_id))
    }

    /// The metadata value `key`.
    pub fn meta(&self, key: &str) -> PluginResult<&str> {
        self.meta
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| self.err(format!("metadata `{key}` is missing")))
    }

    /// A parsed metadata value.
    pub fn parse<T: std::str::FromStr>(&self, key: &str) -> PluginResult<T> {
        let s = self.meta(key)?;
        s.parse()
            .map_err(|_| self.err(format!("metadata `{key}` = {s:?} does not parse")))
    }

    /// An RNG written with [`rng_meta`].
    pub fn rng(&self, key: &str) -> PluginResult<Rng> {
        let s = self.meta(key)?;
        let parts: Vec<u64> = s.split(',').filter_map(|p| p.parse().ok()).collect();
        let st: [u64; 4] = parts
            .try_into()
            .map_err(|_| self.err(format!("metadata `{key}` = {s:?} is not 4 integers")))?;
        Ok(Rng::from_state(st))
    }

    /// A running mean/std written with [`rms_meta`].
    pub fn rms(&self, key: &str) -> PluginResult<RunningMeanStd> {
        Ok(RunningMeanStd {
            mean: self.parse(&format!("{key}_mean"))?,
            var: self.parse(&format!("{key}_var"))?,
            count: self.parse(&format!("{key}_count"))?,
        })
    }

    /// Checks that the blob holds exactly `expected` tensors (names), so state from another
    /// configuration is refused before anything is overwritten.
    pub fn expect_names<'n>(
        &self,
        expected: impl IntoIterator<Item = &'n str>,
    ) -> PluginResult<()> {
        let expected: std::collections::BTreeSet<&str> = expected.into_iter().collect();
        let got: std::collections::BTreeSet<&str> =
            self.tensors.keys().map(String::as_str).collect();
        if let Some(m) = expected.difference(&got).next() {
            return Err(self.err(format!(
                "tensor `{m}` is missing (state of another configuration?)"
            )));
        }
        if let Some(x) = got.difference(&expected).next() {
            return Err(self.err(format!(
                "unexpected tensor `{x}` (state of another configuration?)"
            )));
        }
        Ok(())
    }

    /// Checks every tensor named in `store` (under `prefix`) against the variable's shape.
    pub fn check_shapes(&self, store: &ParamStore, prefix: &str) -> PluginResult<()> {
        for (name, var) in store.vars() {
            let key = format!("{prefix}{name}");
            let t = self
                .tensors
                .get(&key)
                .ok_or_else(|| self.err(format!("tensor `{key}` is missing")))?;
            if t.dims() != var.dims() || t.dtype() != candle_core::DType::F32 {
                return Err(self.err(format!(
                    "tensor `{key}` is {:?} {:?}, this configuration has {:?} f32",
                    t.dims(),
                    t.dtype(),
                    var.dims()
                )));
            }
        }
        Ok(())
    }

    /// Overwrites every variable of `store` from the tensors under `prefix`.
    pub fn load_params(&self, store: &ParamStore, prefix: &str) -> PluginResult<()> {
        self.check_shapes(store, prefix)?;
        store
            .load_from(&self.tensors, prefix)
            .map_err(|e| self.err(e.to_string()))
    }
}

/// An RNG state as metadata text.
pub fn rng_meta(rng: &Rng) -> String {
    let s = rng.state();
    format!("{},{},{},{}", s[0], s[1], s[2], s[3])
}

/// A running mean/std as the metadata `{key}_mean`, `{key}_var` and `{key}_count` (exact: Rust's
/// shortest round-trip form of each f64).
pub fn rms_meta(meta: &mut HashMap<String, String>, key: &str, rms: &RunningMeanStd) {
    meta.insert(format!("{key}_mean"), format!("{:?}", rms.mean));
    meta.insert(format!("{key}_var"), format!("{:?}", rms.var));
    meta.insert(format!("{key}_count"), format!("{:?}", rms.count));
}

/// Every variable of `store` as `(prefix + name, copy)`.
pub fn params_to_tensors(store: &ParamStore, prefix: &str) -> PluginResult<Vec<(String, Tensor)>> {
    store
        .vars()
        .iter()
        .map(|(n, v)| {
            Ok((
                format!("{prefix}{n}"),
                v.as_tensor().copy().map_err(internal("saving"))?,
            ))
        })
        .collect()
}

// ---- initialisation ----

/// torch's `nn.init.orthogonal_` rule for a `rows × cols` matrix (row-major): the rows are
/// orthonormal when rows ≤ cols, else the columns are; times `gain`. A Gaussian matrix is
/// orthonormalised by modified Gram-Schmidt (twice, for stability), which is Haar-distributed
/// like torch's QR with the sign fix.
pub fn orthogonal(rng: &mut Rng, rows: usize, cols: usize, gain: f32) -> Vec<f32> {
    let (small, big) = (rows.min(cols), rows.max(cols));
    let mut v: Vec<f64> = rng
        .normal_vec(small * big)
        .into_iter()
        .map(f64::from)
        .collect();
    for i in 0..small {
        for _pass in 0..2 {
            for j in 0..i {
                let (done, rest) = v.split_at_mut(i * big);
                let q = &done[j * big..(j + 1) * big];
                let x = &mut rest[..big];
                let d: f64 = q.iter().zip(x.iter()).map(|(a, b)| a * b).sum();
                for (xe, qe) in x.iter_mut().zip(q) {
                    *xe -= d * qe;
                }
            }
        }
        let x = &mut v[i * big..(i + 1) * big];
        let n = x.iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-30);
        x.iter_mut().for_each(|a| *a /= n);
    }
    let mut out = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            // vector index along the small side, element along the big side
            let (vi, e) = if rows <= cols { (r, c) } else { (c, r) };
            out[r * cols + c] = (v[vi * big + e] * gain as f64) as f32;
        }
    }
    out
}

/// Inserts an orthogonally initialised variable `name` of `shape` into `store`; the matrix is
/// `shape[0] × rest` (torch's flattening of a conv weight `(out, in, k, k)`).
pub fn insert_orthogonal(
    store: &mut ParamStore,
    dev: &Device,
    rng: &mut Rng,
    name: &str,
    shape: &[usize],
    gain: f32,
) -> PluginResult<()> {
    let rows = shape[0];
    let cols: usize = shape[1..].iter().product();
    let data = orthogonal(rng, rows, cols, gain);
    let t = Tensor::from_vec(data, shape, dev).map_err(internal("init"))?;
    store
        .insert(name, Var::from_tensor(&t).map_err(internal("init"))?)
        .map_err(internal("init"))
}

/// Inserts a zero-filled variable (the reference's `weight_init` biases).
pub fn insert_zeros(
    store: &mut ParamStore,
    dev: &Device,
    name: &str,
    shape: &[usize],
) -> PluginResult<()> {
    let t = Tensor::zeros(shape, candle_core::DType::F32, dev).map_err(internal("init"))?;
    store
        .insert(name, Var::from_tensor(&t).map_err(internal("init"))?)
        .map_err(internal("init"))
}

/// An MLP's parameters as the reference initialises them: `fc<i>.weight` [widths[i-1], widths[i]]
/// orthogonal (gain 1, drawn in layer order) and `fc<i>.bias` zero, for i = 1 .. widths.len() - 1.
pub fn insert_orthogonal_mlp(
    store: &mut ParamStore,
    dev: &Device,
    rng: &mut Rng,
    widths: &[usize],
) -> PluginResult<()> {
    for (i, w) in widths.windows(2).enumerate() {
        let n = i + 1;
        insert_orthogonal(
            store,
            dev,
            rng,
            &format!("fc{n}.weight"),
            &[w[0], w[1]],
            1.0,
        )?;
        insert_zeros(store, dev, &format!("fc{n}.bias"), &[w[1]])?;
    }
    Ok(())
}

// ---- a trained module ----

/// The variables of a trained module and their Adam.
pub struct TrainNet {
    /// The parameters.
    pub store: ParamStore,
    /// Its optimiser over every parameter of `store`.
    pub opt: Adam,
}

impl TrainNet {
    /// An Adam over every variable in `store`.
    pub fn new(store: ParamStore, cfg: AdamConfig) -> PluginResult<Self> {
        let opt = Adam::new(store.vars().to_vec(), cfg).map_err(internal("optimiser"))?;
        Ok(TrainNet { store, opt })
    }

    /// Backpropagates `loss` and takes one optimiser step; every parameter must get a gradient.
    pub fn step(&mut self, loss: &Tensor) -> PluginResult<StepInfo> {
        let grads = loss.backward().map_err(internal("backward"))?;
        let info = self.opt.step(&grads).map_err(internal("optimiser step"))?;
        if !info.missing.is_empty() {
            return Err(PluginError::new(
                reverie_sdk::RV_ERR_INTERNAL,
                format!("parameters without a gradient: {:?}", info.missing),
            ));
        }
        Ok(info)
    }

    /// Parameters (`param.*`) and moments (`adam.*`) into `tensors`, the step count into `meta`.
    pub fn save_into(
        &self,
        tensors: &mut Vec<(String, Tensor)>,
        meta: &mut HashMap<String, String>,
    ) -> PluginResult<()> {
        tensors.extend(params_to_tensors(&self.store, "param.")?);
        let (m, t) = self
            .opt
            .state_tensors("adam.")
            .map_err(internal("saving"))?;
        tensors.extend(m);
        meta.insert("adam_steps".into(), t.to_string());
        Ok(())
    }

    /// The names [`save_into`](Self::save_into) writes.
    pub fn state_names(&self) -> Vec<String> {
        let mut v = Vec::new();
        for (n, _) in self.store.vars() {
            v.push(format!("param.{n}"));
            v.push(format!("adam.{n}.m"));
            v.push(format!("adam.{n}.v"));
        }
        v
    }

    /// Overwrites every parameter from `tensors[prefix + name]` (fixtures, tests); `plugin`
    /// names the explorer in the error.
    pub fn set_params(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
        plugin: &str,
    ) -> PluginResult<()> {
        self.store
            .load_from(tensors, prefix)
            .map_err(|e| PluginError::invalid(format!("{plugin} set_params: {e}")))
    }

    /// The state blob ([`encode_state`]) of an explorer that trains this network: the network
    /// (parameters and Adam moments), the explorer's update count `trains` and its RNG, beside
    /// the plugin's own `tensors` and `meta`.
    pub fn save_state(
        &self,
        plugin_id: &str,
        version: u32,
        trains: u64,
        rng: &Rng,
        mut tensors: Vec<(String, Tensor)>,
        mut meta: HashMap<String, String>,
    ) -> PluginResult<Vec<u8>> {
        self.save_into(&mut tensors, &mut meta)?;
        meta.insert("trains".into(), trains.to_string());
        meta.insert("rng".into(), rng_meta(rng));
        encode_state(plugin_id, version, &tensors, meta)
    }

    /// Decodes a blob of [`save_state`](Self::save_state): it must hold exactly this network's
    /// tensors and the plugin's `extra` ones, and its update count and RNG must parse. Nothing is
    /// restored here: the plugin reads its own entries first, then restores the network
    /// ([`load_from`](Self::load_from)) and the rest, so that a refused blob leaves the explorer
    /// as it was.
    pub fn open_state(
        &self,
        blob: &[u8],
        plugin_id: &str,
        version: u32,
        extra: &[String],
    ) -> PluginResult<TrainedState> {
        let blob = decode_state(blob, plugin_id, version)?;
        let names = self.state_names();
        blob.expect_names(names.iter().chain(extra).map(String::as_str))?;
        Ok(TrainedState {
            trains: blob.parse("trains")?,
            rng: blob.rng("rng")?,
            blob,
        })
    }

    /// Restores what [`save_into`](Self::save_into) wrote (shapes checked first).
    pub fn load_from(&mut self, blob: &StateBlob) -> PluginResult<()> {
        blob.check_shapes(&self.store, "param.")?;
        let steps: u64 = blob.parse("adam_steps")?;
        blob.load_params(&self.store, "param.")?;
        self.opt
            .load_state(&blob.tensors, "adam.", steps)
            .map_err(|e| blob.err(e.to_string()))
    }
}

/// A blob of [`TrainNet::save_state`], read but not yet restored.
pub struct TrainedState {
    /// The blob, for the plugin's own entries and for [`TrainNet::load_from`].
    pub blob: StateBlob,
    /// The update count.
    pub trains: u64,
    /// The RNG.
    pub rng: Rng,
}

/// The f32 values of a tensor (flattened).
pub fn to_vec(t: &Tensor) -> PluginResult<Vec<f32>> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .map_err(internal("reading a tensor"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_device_hint_is_the_cpu_or_cuda_and_a_cpu_build_trains_on_the_cpu() {
        let mut dims = RvExplorerDims::default();
        assert!(device(&dims).unwrap().is_cpu());
        dims.device = RV_DEVICE_CUDA;
        #[cfg(not(feature = "cuda"))]
        assert!(device(&dims).unwrap().is_cpu());
        dims.device = 7;
        let e = device(&dims).unwrap_err();
        assert!(e.message.contains("dims.device is 7"), "{}", e.message);
    }

    #[test]
    fn orthogonal_is_orthonormal_along_the_small_side() {
        let mut rng = Rng::new(3);
        for (r, c) in [(5, 8), (8, 5), (6, 6)] {
            let m = orthogonal(&mut rng, r, c, 2.0);
            let (small, big) = (r.min(c), r.max(c));
            let at = |i: usize, e: usize| if r <= c { m[i * c + e] } else { m[e * c + i] };
            for i in 0..small {
                for j in 0..small {
                    let d: f32 = (0..big).map(|e| at(i, e) * at(j, e)).sum();
                    let want = if i == j { 4.0 } else { 0.0 };
                    assert!((d - want).abs() < 1e-4, "{r}x{c}: <{i},{j}> = {d}");
                }
            }
        }
    }

    #[test]
    fn blobs_round_trip_and_refuse_what_they_cannot_read() {
        let t = Tensor::new(&[1f32, 2.0, 3.0], &Device::Cpu).unwrap();
        let mut meta = HashMap::new();
        meta.insert("steps".to_string(), "7".to_string());
        let blob = encode_state("org.x", 3, &[("a".into(), t)], meta).unwrap();
        let s = decode_state(&blob, "org.x", 3).unwrap();
        assert_eq!(s.parse::<u64>("steps").unwrap(), 7);
        assert_eq!(to_vec(&s.tensors["a"]).unwrap(), vec![1.0, 2.0, 3.0]);
        let e = decode_state(&blob, "org.x", 4).err().unwrap();
        assert!(e.message.contains("format version 3"), "{}", e.message);
        let e = decode_state(&blob, "org.y", 3).err().unwrap();
        assert!(e.message.contains("org.x"), "{}", e.message);
        let e = decode_state(&blob[..blob.len() - 1], "org.x", 3)
            .err()
            .unwrap();
        assert!(e.message.contains("payload bytes"), "{}", e.message);
        assert!(decode_state(b"nope", "org.x", 3).is_err());
    }

    fn net(shape: &[usize], seed: u64) -> TrainNet {
        let (mut store, mut rng) = (ParamStore::new(), Rng::new(seed));
        insert_orthogonal(&mut store, &Device::Cpu, &mut rng, "w", shape, 1.0).unwrap();
        TrainNet::new(store, AdamConfig::default()).unwrap()
    }

    fn params(net: &TrainNet) -> Vec<f32> {
        to_vec(net.store.vars()[0].1.as_tensor()).unwrap()
    }

    #[test]
    fn a_trained_explorers_state_round_trips_and_a_refused_one_changes_nothing() {
        let mut trained = net(&[3, 2], 1);
        let loss = trained.store.vars()[0]
            .1
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        trained.step(&loss).unwrap();
        let rng = Rng::new(9);
        let rms = RunningMeanStd {
            mean: 0.1,
            var: 2.0 / 3.0,
            count: 12.0001,
        };
        let mut meta = HashMap::new();
        rms_meta(&mut meta, "rms", &rms);
        let extra = vec![(
            "target.w".to_string(),
            Tensor::new(&[5f32], &Device::Cpu).unwrap(),
        )];
        let blob = trained
            .save_state("org.x", 2, 17, &rng, extra, meta)
            .unwrap();

        let mut fresh = net(&[3, 2], 2);
        let s = fresh
            .open_state(&blob, "org.x", 2, &["target.w".to_string()])
            .unwrap();
        assert_eq!((s.trains, s.rng.state()), (17, rng.state()));
        assert_eq!(s.blob.rms("rms").unwrap(), rms);
        fresh.load_from(&s.blob).unwrap();
        assert_eq!(params(&fresh), params(&trained));
        assert_eq!(fresh.opt.state_tensors("a").unwrap().1, 1);

        // Without the plugin's own tensor named, or from a net of another shape: refused,
        // and the refused net keeps its parameters.
        let e = fresh.open_state(&blob, "org.x", 2, &[]).err().unwrap();
        assert!(
            e.message.contains("unexpected tensor `target.w`"),
            "{}",
            e.message
        );
        let mut other = net(&[2, 3], 3);
        let other_before = params(&other);
        let s = other
            .open_state(&blob, "org.x", 2, &["target.w".to_string()])
            .unwrap();
        let e = other.load_from(&s.blob).unwrap_err();
        assert!(
            e.message.contains("tensor `param.w` is [3, 2]"),
            "{}",
            e.message
        );
        assert_eq!(params(&other), other_before);
    }

    #[derive(serde::Deserialize, Default, Debug)]
    #[serde(deny_unknown_fields, default)]
    struct Cfg {
        units: usize,
    }

    #[test]
    fn configs_name_the_unknown_key() {
        let c: Cfg = parse_config("", "lbs").unwrap();
        assert_eq!(c.units, 0);
        let c: Cfg = parse_config("units = 3", "lbs").unwrap();
        assert_eq!(c.units, 3);
        let e = parse_config::<Cfg>("unit = 3", "lbs").unwrap_err();
        assert_eq!(e.status, reverie_sdk::RV_ERR_CONFIG);
        assert!(
            e.message.contains("unit") && e.message.contains("lbs"),
            "{}",
            e.message
        );
    }
}

/// Helpers for the plugins' tests: owned inputs, outputs, error measures, fixture files.
pub mod testing {
    use super::*;
    use reverie_sdk::author::{TensorData, TensorRef};

    /// Named f32 tensors owned by a test, lent as [`Inputs`].
    #[derive(Default, Clone)]
    pub struct Owned {
        items: Vec<(String, Vec<i64>, Vec<f32>)>,
    }

    impl Owned {
        /// No tensors.
        pub fn new() -> Self {
            Self::default()
        }
        /// Adds (or replaces) `name` with `shape` and `data`.
        pub fn with(mut self, name: &str, shape: &[usize], data: Vec<f32>) -> Self {
            assert_eq!(
                shape.iter().product::<usize>(),
                data.len(),
                "{name}: shape vs data"
            );
            self.items.retain(|(n, _, _)| n != name);
            self.items
                .push((name.into(), shape.iter().map(|&d| d as i64).collect(), data));
            self
        }
        /// Adds `name` from a tensor.
        pub fn with_tensor(self, name: &str, t: &Tensor) -> Self {
            let shape = t.dims().to_vec();
            self.with(name, &shape, to_vec(t).unwrap())
        }
        /// Drops `name`.
        pub fn without(mut self, name: &str) -> Self {
            self.items.retain(|(n, _, _)| n != name);
            self
        }
        /// The tensors as call inputs.
        pub fn inputs(&self) -> Inputs<'_> {
            Inputs::from_parts(
                self.items
                    .iter()
                    .map(|(n, s, d)| {
                        (
                            n.as_str(),
                            TensorRef {
                                shape: s.as_slice(),
                                data: TensorData::F32(d.as_slice()),
                            },
                        )
                    })
                    .collect(),
            )
        }
        /// The data of `name`.
        pub fn data(&self, name: &str) -> &[f32] {
            &self.items.iter().find(|(n, _, _)| n == name).unwrap().2
        }
    }

    /// Runs `f` with a zeroed output of `shape` and returns the values.
    pub fn with_out(
        shape: &[usize],
        f: impl FnOnce(&mut OutTensor<'_>) -> PluginResult<()>,
    ) -> PluginResult<Vec<f32>> {
        let s: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        let mut data = vec![0f32; shape.iter().product()];
        let mut out = OutTensor {
            shape: &s,
            data: &mut data,
        };
        f(&mut out)?;
        Ok(data)
    }

    /// Calls `reward_vjp`-shaped `f` for the gradient named `name` of `shape`, given dL/dr
    /// `g` `[n, t]`.
    pub fn with_grad(
        name: &str,
        shape: &[usize],
        g: &[f32],
        n: usize,
        t: usize,
        f: impl FnOnce(&TensorRef<'_>, &mut [(String, OutTensor<'_>)]) -> PluginResult<()>,
    ) -> PluginResult<Vec<f32>> {
        let gs = [n as i64, t as i64];
        let gref = TensorRef {
            shape: &gs,
            data: TensorData::F32(g),
        };
        let s: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        let mut data = vec![0f32; shape.iter().product()];
        {
            let mut outs = vec![(
                name.to_string(),
                OutTensor {
                    shape: &s,
                    data: &mut data,
                },
            )];
            f(&gref, &mut outs)?;
        }
        Ok(data)
    }

    /// ‖a − b‖ / ‖b‖ (‖a − b‖ when b = 0).
    pub fn rel_err(a: &[f32], b: &[f32]) -> f64 {
        assert_eq!(a.len(), b.len(), "lengths differ");
        let d: f64 = a
            .iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        let n: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
        if n > 0.0 {
            d / n
        } else {
            d
        }
    }

    /// max_i |a_i − b_i| / (|b_i| + floor).
    pub fn max_rel_err(a: &[f32], b: &[f32], floor: f64) -> f64 {
        assert_eq!(a.len(), b.len(), "lengths differ");
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x as f64 - *y as f64).abs() / ((*y as f64).abs() + floor))
            .fold(0.0, f64::max)
    }

    /// A safetensors fixture file's tensors.
    pub fn load_fixture(path: &std::path::Path) -> HashMap<String, Tensor> {
        candle_core::safetensors::load(path, &Device::Cpu)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    /// The (id, flags, input names) of the single descriptor a library's `rv_plugin_entry` lists.
    pub fn descriptor(entry: reverie_sdk::RvPluginEntryFn) -> (String, u64, Vec<String>) {
        let s = |p: *const core::ffi::c_char| {
            // SAFETY: descriptor strings are NUL-terminated statics of the library.
            unsafe { core::ffi::CStr::from_ptr(p) }
                .to_str()
                .unwrap()
                .to_string()
        };
        let mut version = 0u32;
        // SAFETY: the entry point only writes `version` and returns a static entry.
        let e = unsafe { &*entry(reverie_sdk::RV_ABI_VERSION, &mut version) };
        assert_eq!(version, reverie_sdk::RV_ABI_VERSION);
        assert_eq!(e.plugin_count, 1);
        // SAFETY: `plugins` holds `plugin_count` descriptors; `inputs` holds `input_count` names.
        let d = unsafe { &*e.plugins };
        let inputs = (0..d.input_count as usize)
            .map(|i| s(unsafe { *d.inputs.add(i) }))
            .collect();
        assert_eq!(d.kind, reverie_sdk::RV_KIND_EXPLORER);
        (s(d.id), d.flags, inputs)
    }

    /// Dims for tests.
    pub fn dims(
        stoch: u32,
        deter: u32,
        embed: u32,
        action: u32,
        seed: u64,
    ) -> reverie_sdk::RvExplorerDims {
        reverie_sdk::RvExplorerDims {
            struct_size: core::mem::size_of::<reverie_sdk::RvExplorerDims>() as u32,
            feat_dim: stoch + deter,
            deter_dim: deter,
            stoch_dim: stoch,
            embed_dim: embed,
            action_dim: action,
            seed,
            ..Default::default()
        }
    }
}
