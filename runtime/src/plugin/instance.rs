//! Safe wrappers that own plugin instances and turn statuses into [`PluginError`]s.
//!
//! The wrappers check what crosses the boundary on the host side too, because a C plugin has no
//! SDK shim in front of it: action lengths and ranges going in, NaN and infinity coming out.

use super::library::{Descriptor, VtablePtr};
use super::{Kind, PluginError};
use core::ffi::{c_char, c_void, CStr};
use reverie_sdk::author::{check_action, first_non_finite, TensorData, TensorRef};
use reverie_sdk::*;
use std::ffi::CString;
use std::panic::{catch_unwind, AssertUnwindSafe};

const ERROR_CAPACITY: usize = 1024;

fn cstring(s: &str, id: &str, what: &str) -> Result<CString, PluginError> {
    CString::new(s).map_err(|_| PluginError::Input {
        id: id.into(),
        message: format!("{what} contains a NUL byte"),
    })
}

/// Runs a vtable `create` with the shared error-buffer convention.
fn create_with(
    desc: &Descriptor,
    create: impl FnOnce(*mut *mut RvInstance, *mut c_char, usize) -> RvStatus,
) -> Result<*mut RvInstance, PluginError> {
    let mut inst: *mut RvInstance = core::ptr::null_mut();
    let mut err = vec![0 as c_char; ERROR_CAPACITY];
    let st = create(&mut inst, err.as_mut_ptr(), ERROR_CAPACITY);
    if st != RV_OK || inst.is_null() {
        err[ERROR_CAPACITY - 1] = 0;
        // SAFETY: NUL-terminated above.
        let message = unsafe { CStr::from_ptr(err.as_ptr()) }
            .to_string_lossy()
            .into_owned();
        let message = if st == RV_OK {
            "create returned RV_OK but no instance".to_string()
        } else {
            message
        };
        return Err(PluginError::Call {
            id: desc.id.clone(),
            call: "create",
            status: st,
            message,
        });
    }
    Ok(inst)
}

/// The host services handed to every instance (`RvHost`); plugin log lines go to stderr.
fn host() -> &'static RvHost {
    unsafe extern "C" fn log(_: *mut c_void, level: u32, message: *const c_char) {
        if message.is_null() {
            return;
        }
        // SAFETY: the plugin passes a NUL-terminated string.
        let m = unsafe { CStr::from_ptr(message) }.to_string_lossy();
        let tag = match level {
            RV_LOG_INFO => "info",
            RV_LOG_WARN => "warn",
            _ => "host-misbehaving",
        };
        eprintln!("[plugin {tag}] {m}");
    }
    struct SyncHost(RvHost);
    // SAFETY: the host struct is immutable and its data pointer is NULL.
    unsafe impl Sync for SyncHost {}
    static HOST: SyncHost = SyncHost(RvHost {
        struct_size: core::mem::size_of::<RvHost>() as u32,
        abi_version: RV_ABI_VERSION,
        host_data: core::ptr::null_mut(),
        log: Some(log),
    });
    &HOST.0
}

/// Fields and error plumbing shared by the three wrappers.
struct Handle {
    desc: Descriptor,
    inst: *mut RvInstance,
    last_error: unsafe extern "C" fn(*const RvInstance) -> *const c_char,
    destroy: unsafe extern "C" fn(*mut RvInstance),
}

impl Handle {
    fn status(&self, call: &'static str, st: RvStatus) -> Result<(), PluginError> {
        if st == RV_OK {
            return Ok(());
        }
        // SAFETY: `last_error` is valid for this instance and returns a string it owns.
        let p = unsafe { (self.last_error)(self.inst) };
        let message = if p.is_null() {
            "(no message)".to_string()
        } else {
            // SAFETY: as above.
            unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
        };
        Err(PluginError::Call {
            id: self.desc.id.clone(),
            call,
            status: st,
            message,
        })
    }

    fn finite(
        &self,
        call: &'static str,
        output: &'static str,
        values: &[f32],
    ) -> Result<(), PluginError> {
        match first_non_finite(values) {
            None => Ok(()),
            Some(index) => Err(PluginError::NonFinite {
                id: self.desc.id.clone(),
                call,
                output,
                index,
                value: values[index],
            }),
        }
    }

    fn input(&self, message: String) -> PluginError {
        PluginError::Input {
            id: self.desc.id.clone(),
            message,
        }
    }

    fn save(
        &self,
        save: Option<unsafe extern "C" fn(*const RvInstance, *const RvWriter) -> RvStatus>,
    ) -> Result<Vec<u8>, PluginError> {
        unsafe extern "C" fn append(ctx: *mut c_void, data: *const u8, len: usize) -> RvStatus {
            if len > 0 && data.is_null() {
                return RV_ERR_INVALID_ARGUMENT;
            }
            // SAFETY: ctx is the Vec below; data has len bytes.
            let buf = unsafe { &mut *(ctx as *mut Vec<u8>) };
            if len > 0 {
                buf.extend_from_slice(unsafe { core::slice::from_raw_parts(data, len) });
            }
            RV_OK
        }
        let f = save.ok_or_else(|| {
            self.input("this plugin has no state to save (no RV_CAP_STATE)".into())
        })?;
        let mut buf: Vec<u8> = Vec::new();
        let w = RvWriter {
            struct_size: core::mem::size_of::<RvWriter>() as u32,
            ctx: &mut buf as *mut Vec<u8> as *mut c_void,
            write: Some(append),
        };
        // SAFETY: the writer outlives the call.
        self.status("save", unsafe { f(self.inst, &w) })?;
        Ok(buf)
    }

    fn load(
        &self,
        load: Option<unsafe extern "C" fn(*mut RvInstance, *const u8, usize) -> RvStatus>,
        blob: &[u8],
    ) -> Result<(), PluginError> {
        let f = load.ok_or_else(|| {
            self.input("this plugin has no state to load (no RV_CAP_STATE)".into())
        })?;
        // SAFETY: blob is valid during the call.
        self.status("load", unsafe { f(self.inst, blob.as_ptr(), blob.len()) })
    }
}

impl Drop for Handle {
    fn drop(&mut self) {
        // SAFETY: the instance was created by this vtable and is destroyed once.
        unsafe { (self.destroy)(self.inst) }
    }
}

fn view(shape: &[i64], data: TensorData<'_>) -> RvTensor {
    let mut t = RvTensor {
        struct_size: core::mem::size_of::<RvTensor>() as u32,
        dtype: RV_DTYPE_F32,
        rank: shape.len() as u32,
        device: RV_DEVICE_CPU,
        shape: [0; RV_MAX_RANK],
        data: core::ptr::null_mut(),
    };
    t.shape[..shape.len()].copy_from_slice(shape);
    match data {
        TensorData::F32(d) => t.data = d.as_ptr() as *mut c_void,
        TensorData::U8(d) => {
            t.dtype = RV_DTYPE_U8;
            t.data = d.as_ptr() as *mut c_void;
        }
    }
    t
}

fn out_view(shape: &[i64], data: &mut [f32]) -> RvTensor {
    let mut t = view(shape, TensorData::F32(data));
    t.data = data.as_mut_ptr() as *mut c_void;
    t
}

/// Named tensors as the ABI wants them; the names live as long as the list.
struct RawList {
    _names: Vec<CString>,
    items: Vec<RvNamedTensor>,
}

impl RawList {
    fn new(h: &Handle, inputs: &[(&str, TensorRef<'_>)]) -> Result<Self, PluginError> {
        let mut names = Vec::with_capacity(inputs.len());
        let mut items = Vec::with_capacity(inputs.len());
        for (name, t) in inputs {
            if t.shape.len() > RV_MAX_RANK {
                return Err(h.input(format!(
                    "input `{name}` has rank {} > {RV_MAX_RANK}",
                    t.shape.len()
                )));
            }
            let numel: i64 = t.shape.iter().product();
            let len = match t.data {
                TensorData::F32(d) => d.len(),
                TensorData::U8(d) => d.len(),
            };
            if numel as usize != len {
                return Err(h.input(format!(
                    "input `{name}` has shape {:?} but {len} elements",
                    t.shape
                )));
            }
            let c = cstring(name, &h.desc.id, "an input name")?;
            items.push(RvNamedTensor {
                name: c.as_ptr(),
                tensor: view(t.shape, t.data),
            });
            names.push(c);
        }
        Ok(Self {
            _names: names,
            items,
        })
    }

    fn as_raw(&self) -> RvTensorList {
        RvTensorList {
            struct_size: core::mem::size_of::<RvTensorList>() as u32,
            count: self.items.len() as u32,
            items: self.items.as_ptr(),
        }
    }
}

/// A live explorer instance.
pub struct Explorer {
    h: Handle,
    vt: &'static RvExplorerVtable,
}

// SAFETY: ABI rule: an instance may move between threads as long as calls are serial (`&mut self`).
unsafe impl Send for Explorer {}

impl Explorer {
    /// Creates an instance of the plugin `desc` describes (normally through [`super::Registry`]).
    pub fn create(
        desc: Descriptor,
        config_toml: &str,
        dims: RvExplorerDims,
    ) -> Result<Self, PluginError> {
        let VtablePtr::Explorer(vt) = desc.vtable else {
            return Err(PluginError::WrongKind {
                id: desc.id,
                expected: Kind::Explorer,
                actual: desc.kind,
            });
        };
        let cfg = cstring(config_toml, &desc.id, "the config")?;
        let dims = RvExplorerDims {
            struct_size: core::mem::size_of::<RvExplorerDims>() as u32,
            ..dims
        };
        let create = vt.create.expect("validated");
        // SAFETY: every pointer is valid during the call.
        let inst = create_with(&desc, |out, err, cap| unsafe {
            create(host(), cfg.as_ptr(), &dims, out, err, cap)
        })?;
        let h = Handle {
            desc,
            inst,
            last_error: vt.last_error.expect("validated"),
            destroy: vt.destroy.expect("validated"),
        };
        Ok(Self { h, vt })
    }

    /// The plugin's descriptor.
    pub fn descriptor(&self) -> &Descriptor {
        &self.h.desc
    }

    /// Trains on a replayed batch; returns the plugin's metrics.
    pub fn train(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
    ) -> Result<Vec<(String, f64)>, PluginError> {
        let list = RawList::new(&self.h, inputs)?;
        let raw = list.as_raw();
        let mut items = vec![
            RvMetric {
                name: [0; RV_METRIC_NAME_LEN],
                value: 0.0
            };
            64
        ];
        let mut m = RvMetrics {
            struct_size: core::mem::size_of::<RvMetrics>() as u32,
            capacity: items.len() as u32,
            count: 0,
            items: items.as_mut_ptr(),
        };
        // SAFETY: buffers valid during the call.
        self.h.status("train", unsafe {
            (self.vt.train.expect("validated"))(self.h.inst, &raw, &mut m)
        })?;
        let n = (m.count as usize).min(items.len());
        Ok(items[..n]
            .iter()
            .map(|it| {
                let end = it
                    .name
                    .iter()
                    .position(|&c| c == 0)
                    .unwrap_or(RV_METRIC_NAME_LEN);
                let bytes: Vec<u8> = it.name[..end].iter().map(|&c| c as u8).collect();
                (String::from_utf8_lossy(&bytes).into_owned(), it.value)
            })
            .collect())
    }

    fn reward_call(
        &mut self,
        call: &'static str,
        f: Option<
            unsafe extern "C" fn(*mut RvInstance, *const RvTensorList, *const RvTensor) -> RvStatus,
        >,
        inputs: &[(&str, TensorRef<'_>)],
        shape: [usize; 2],
    ) -> Result<Vec<f32>, PluginError> {
        let f = f.ok_or_else(|| {
            self.h
                .input(format!("this explorer does not implement `{call}`"))
        })?;
        let list = RawList::new(&self.h, inputs)?;
        let raw = list.as_raw();
        let mut out = vec![0f32; shape[0] * shape[1]];
        let t = out_view(&[shape[0] as i64, shape[1] as i64], &mut out);
        // SAFETY: buffers valid during the call.
        self.h.status(call, unsafe { f(self.h.inst, &raw, &t) })?;
        self.h.finite(call, "reward", &out)?;
        Ok(out)
    }

    /// Intrinsic reward `[B, T]` for a replayed batch (`RV_CAP_RELABEL`).
    pub fn relabel(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
        b: usize,
        t: usize,
    ) -> Result<Vec<f32>, PluginError> {
        self.reward_call("relabel", self.vt.relabel, inputs, [b, t])
    }

    /// Intrinsic reward `[N, T]` for imagined sequences (`RV_CAP_REWARD`).
    pub fn reward(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
        n: usize,
        t: usize,
    ) -> Result<Vec<f32>, PluginError> {
        self.reward_call("reward", self.vt.reward, inputs, [n, t])
    }

    /// dL/dx for each input named in `wrt` (same shape as that input), given dL/dreward `[N, T]`.
    pub fn reward_vjp(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
        grad_reward: &[f32],
        n: usize,
        t: usize,
        wrt: &[&str],
    ) -> Result<Vec<Vec<f32>>, PluginError> {
        let f = self.vt.reward_vjp.ok_or_else(|| {
            self.h
                .input("this explorer does not implement `reward_vjp`".into())
        })?;
        if grad_reward.len() != n * t {
            return Err(self.h.input(format!(
                "grad_reward has {} values, expected [{n}, {t}]",
                grad_reward.len()
            )));
        }
        let list = RawList::new(&self.h, inputs)?;
        let raw = list.as_raw();
        let g = view(&[n as i64, t as i64], TensorData::F32(grad_reward));
        let mut grads = Vec::with_capacity(wrt.len());
        for name in wrt {
            let (_, tr) = inputs.iter().find(|(n, _)| n == name).ok_or_else(|| {
                self.h
                    .input(format!("reward_vjp: `{name}` is not among the inputs"))
            })?;
            grads.push((
                cstring(name, &self.h.desc.id, "a gradient name")?,
                tr.shape.to_vec(),
                vec![0f32; tr.shape.iter().product::<i64>() as usize],
            ));
        }
        let items: Vec<RvNamedTensor> = grads
            .iter_mut()
            .map(|(c, s, d)| RvNamedTensor {
                name: c.as_ptr(),
                tensor: out_view(s, d),
            })
            .collect();
        let outs = RvTensorList {
            struct_size: core::mem::size_of::<RvTensorList>() as u32,
            count: items.len() as u32,
            items: items.as_ptr(),
        };
        // SAFETY: buffers valid during the call.
        self.h
            .status("reward_vjp", unsafe { f(self.h.inst, &raw, &g, &outs) })?;
        grads
            .into_iter()
            .map(|(_, _, d)| {
                self.h.finite("reward_vjp", "gradient", &d)?;
                Ok(d)
            })
            .collect()
    }

    /// Size of the policy context (0 without `RV_CAP_CONTEXT`).
    pub fn context_dim(&self) -> usize {
        // SAFETY: valid instance.
        self.vt
            .context_dim
            .map_or(0, |f| unsafe { f(self.h.inst) } as usize)
    }

    /// A fresh context for a new episode.
    pub fn sample_context(&mut self) -> Result<Vec<f32>, PluginError> {
        let f = self
            .vt
            .sample_context
            .ok_or_else(|| self.h.input("this explorer has no context".into()))?;
        let mut out = vec![0f32; self.context_dim()];
        let t = out_view(&[out.len() as i64], &mut out);
        // SAFETY: buffer valid during the call.
        self.h
            .status("sample_context", unsafe { f(self.h.inst, &t) })?;
        self.h.finite("sample_context", "context", &out)?;
        Ok(out)
    }

    /// The plugin's state blob (`RV_CAP_STATE`).
    pub fn save(&self) -> Result<Vec<u8>, PluginError> {
        self.h.save(self.vt.save)
    }

    /// Restores a blob from [`save`](Self::save).
    pub fn load(&mut self, blob: &[u8]) -> Result<(), PluginError> {
        self.h.load(self.vt.load, blob)
    }
}

/// The host's world model as a planner uses it.
pub trait PlanningModel {
    /// Action size A.
    fn action_dim(&self) -> usize;
    /// Scores `actions` `[n, horizon, A]` into `returns` `[n]`.
    fn evaluate(
        &mut self,
        actions: &[f32],
        n: usize,
        horizon: usize,
        returns: &mut [f32],
    ) -> Result<(), String>;
    /// Policy actions `[n, horizon, A]`, sampled or the mean.
    fn policy_rollout(
        &mut self,
        n: usize,
        horizon: usize,
        sample: bool,
        actions: &mut [f32],
    ) -> Result<(), String>;
}

struct Bridge<'a> {
    model: &'a mut dyn PlanningModel,
    error: Option<String>,
}

impl Bridge<'_> {
    fn run(&mut self, f: impl FnOnce(&mut dyn PlanningModel) -> Result<(), String>) -> RvStatus {
        let model = &mut *self.model;
        let result = catch_unwind(AssertUnwindSafe(|| f(model)))
            .unwrap_or_else(|_| Err("the host model panicked".into()));
        match result {
            Ok(()) => RV_OK,
            Err(e) => {
                self.error = Some(e);
                RV_ERR_HOST
            }
        }
    }
}

unsafe extern "C" fn bridge_evaluate(
    data: *mut c_void,
    actions: *const f32,
    n: u32,
    h: u32,
    out: *mut f32,
) -> RvStatus {
    // SAFETY: data is the Bridge of the current plan call; sizes follow the ABI contract.
    let b = unsafe { &mut *(data as *mut Bridge<'_>) };
    let (n, h) = (n as usize, h as usize);
    let a = b.model.action_dim();
    if (n * h * a > 0 && actions.is_null()) || (n > 0 && out.is_null()) {
        return RV_ERR_INVALID_ARGUMENT;
    }
    let actions = if n * h * a == 0 {
        &[][..]
    } else {
        unsafe { core::slice::from_raw_parts(actions, n * h * a) }
    };
    let out = if n == 0 {
        &mut [][..]
    } else {
        unsafe { core::slice::from_raw_parts_mut(out, n) }
    };
    b.run(|m| m.evaluate(actions, n, h, out))
}

unsafe extern "C" fn bridge_rollout(
    data: *mut c_void,
    n: u32,
    h: u32,
    sample: u32,
    out: *mut f32,
) -> RvStatus {
    // SAFETY: as in bridge_evaluate.
    let b = unsafe { &mut *(data as *mut Bridge<'_>) };
    let len = n as usize * h as usize * b.model.action_dim();
    if len > 0 && out.is_null() {
        return RV_ERR_INVALID_ARGUMENT;
    }
    let out = if len == 0 {
        &mut [][..]
    } else {
        unsafe { core::slice::from_raw_parts_mut(out, len) }
    };
    b.run(|m| m.policy_rollout(n as usize, h as usize, sample != 0, out))
}

/// A live planner instance.
pub struct Planner {
    h: Handle,
    vt: &'static RvPlannerVtable,
    action_dim: usize,
}

// SAFETY: see Explorer.
unsafe impl Send for Planner {}

impl Planner {
    /// Creates an instance of the plugin `desc` describes (normally through [`super::Registry`]).
    pub fn create(
        desc: Descriptor,
        config_toml: &str,
        low: &[f32],
        high: &[f32],
        seed: u64,
    ) -> Result<Self, PluginError> {
        let VtablePtr::Planner(vt) = desc.vtable else {
            return Err(PluginError::WrongKind {
                id: desc.id,
                expected: Kind::Planner,
                actual: desc.kind,
            });
        };
        if low.len() != high.len()
            || low
                .iter()
                .zip(high)
                .any(|(l, h)| l.partial_cmp(h) != Some(std::cmp::Ordering::Less))
        {
            return Err(PluginError::Input {
                id: desc.id,
                message: "action bounds must have equal lengths and low < high".into(),
            });
        }
        let cfg = cstring(config_toml, &desc.id, "the config")?;
        let spec = RvPlannerSpec {
            struct_size: core::mem::size_of::<RvPlannerSpec>() as u32,
            action_dim: low.len() as u32,
            seed,
            action_low: low.as_ptr(),
            action_high: high.as_ptr(),
        };
        let create = vt.create.expect("validated");
        // SAFETY: every pointer is valid during the call.
        let inst = create_with(&desc, |out, err, cap| unsafe {
            create(host(), cfg.as_ptr(), &spec, out, err, cap)
        })?;
        let h = Handle {
            desc,
            inst,
            last_error: vt.last_error.expect("validated"),
            destroy: vt.destroy.expect("validated"),
        };
        Ok(Self {
            h,
            vt,
            action_dim: low.len(),
        })
    }

    /// The plugin's descriptor.
    pub fn descriptor(&self) -> &Descriptor {
        &self.h.desc
    }

    /// Action size A.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Episode start.
    pub fn reset(&mut self) -> Result<(), PluginError> {
        // SAFETY: valid instance.
        self.h.status("reset", unsafe {
            (self.vt.reset.expect("validated"))(self.h.inst)
        })
    }

    /// Plans one action with `model` into `action` `[A]`; `explore` is false in evaluation.
    /// `budget` is the time the call may take (an anytime planner honours it; see `rv_model_t`).
    pub fn plan(
        &mut self,
        model: &mut dyn PlanningModel,
        explore: bool,
        budget: Option<std::time::Duration>,
        action: &mut [f32],
    ) -> Result<(), PluginError> {
        if action.len() != self.action_dim {
            return Err(self.h.input(format!(
                "the action buffer has {} values, the planner {}",
                action.len(),
                self.action_dim
            )));
        }
        if model.action_dim() != self.action_dim {
            return Err(self.h.input(format!(
                "the model has {} action dims, the planner {}",
                model.action_dim(),
                self.action_dim
            )));
        }
        let mut bridge = Bridge { model, error: None };
        let raw = RvModel {
            struct_size: core::mem::size_of::<RvModel>() as u32,
            action_dim: self.action_dim as u32,
            model_data: &mut bridge as *mut Bridge<'_> as *mut c_void,
            evaluate: Some(bridge_evaluate),
            policy_rollout: Some(bridge_rollout),
            // At least 1 ns: 0 means no budget.
            budget_ns: budget.map_or(0, |b| (b.as_nanos() as u64).max(1)),
        };
        let mode = if explore {
            RV_PLAN_EXPLORE
        } else {
            RV_PLAN_EVAL
        };
        // SAFETY: the bridge and buffers outlive the call.
        let st = unsafe {
            (self.vt.plan.expect("validated"))(self.h.inst, &raw, mode, action.as_mut_ptr())
        };
        if let (
            Err(PluginError::Call {
                id,
                call,
                status,
                message,
            }),
            Some(host),
        ) = (self.h.status("plan", st), bridge.error.take())
        {
            return Err(PluginError::Call {
                id,
                call,
                status,
                message: format!("{message} (host model: {host})"),
            });
        }
        self.h.status("plan", st)?;
        self.h.finite("plan", "action", action)
    }

    /// The plugin's state blob.
    pub fn save(&self) -> Result<Vec<u8>, PluginError> {
        self.h.save(self.vt.save)
    }

    /// Restores a blob from [`save`](Self::save).
    pub fn load(&mut self, blob: &[u8]) -> Result<(), PluginError> {
        self.h.load(self.vt.load, blob)
    }
}

/// Observation buffers sized by an env's spec.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvObs {
    /// `H * W * C` bytes, row-major HWC (empty without pixels).
    pub pixels: Vec<u8>,
    /// `state_dim` floats (empty without a state observation).
    pub state: Vec<f32>,
}

/// The outcome of one env step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvStep {
    /// Task reward over the action repeat.
    pub reward: f32,
    /// 0 at a terminal state.
    pub discount: f32,
    /// Last step of the episode.
    pub is_last: bool,
    /// Terminal (not a time limit).
    pub is_terminal: bool,
}

/// A live environment instance.
pub struct Env {
    h: Handle,
    vt: &'static RvEnvVtable,
    spec: RvEnvSpec,
}

// SAFETY: see Explorer.
unsafe impl Send for Env {}

impl Env {
    /// Creates an instance of the plugin `desc` describes (normally through [`super::Registry`]).
    pub fn create(desc: Descriptor, config_toml: &str) -> Result<Self, PluginError> {
        let VtablePtr::Env(vt) = desc.vtable else {
            return Err(PluginError::WrongKind {
                id: desc.id,
                expected: Kind::Env,
                actual: desc.kind,
            });
        };
        let cfg = cstring(config_toml, &desc.id, "the config")?;
        let create = vt.create.expect("validated");
        // SAFETY: every pointer is valid during the call.
        let inst = create_with(&desc, |out, err, cap| unsafe {
            create(host(), cfg.as_ptr(), out, err, cap)
        })?;
        let h = Handle {
            desc,
            inst,
            last_error: vt.last_error.expect("validated"),
            destroy: vt.destroy.expect("validated"),
        };
        let mut spec = RvEnvSpec::default();
        // SAFETY: valid instance and out pointer.
        h.status("spec", unsafe {
            (vt.spec.expect("validated"))(h.inst, &mut spec)
        })?;
        if spec.obs_channels * spec.obs_height * spec.obs_width == 0 && spec.state_dim == 0 {
            return Err(
                h.input("the spec declares no observation (no pixels and state_dim 0)".into())
            );
        }
        Ok(Self { h, vt, spec })
    }

    /// The plugin's descriptor.
    pub fn descriptor(&self) -> &Descriptor {
        &self.h.desc
    }

    /// The instance's spec.
    pub fn spec(&self) -> &RvEnvSpec {
        &self.spec
    }

    /// Buffers of the right sizes for [`reset`](Self::reset) and [`step`](Self::step).
    pub fn observation_buffers(&self) -> EnvObs {
        let s = &self.spec;
        EnvObs {
            pixels: vec![0; (s.obs_height * s.obs_width * s.obs_channels) as usize],
            state: vec![0.0; s.state_dim as usize],
        }
    }

    fn raw_obs(&self, obs: &mut EnvObs) -> Result<RvObs, PluginError> {
        let want = self.observation_buffers();
        if obs.pixels.len() != want.pixels.len() || obs.state.len() != want.state.len() {
            return Err(self.h.input(format!(
                "observation buffers hold {} pixels and {} state values, the spec needs {} and {}",
                obs.pixels.len(),
                obs.state.len(),
                want.pixels.len(),
                want.state.len()
            )));
        }
        let nullable = |empty: bool, p: *mut u8| if empty { core::ptr::null_mut() } else { p };
        Ok(RvObs {
            struct_size: core::mem::size_of::<RvObs>() as u32,
            pixels: nullable(obs.pixels.is_empty(), obs.pixels.as_mut_ptr()),
            state: nullable(obs.state.is_empty(), obs.state.as_mut_ptr() as *mut u8) as *mut f32,
        })
    }

    /// Starts an episode.
    pub fn reset(&mut self, obs: &mut EnvObs) -> Result<(), PluginError> {
        let raw = self.raw_obs(obs)?;
        // SAFETY: buffers sized by the spec.
        self.h.status("reset", unsafe {
            (self.vt.reset.expect("validated"))(self.h.inst, &raw)
        })?;
        self.h.finite("reset", "state", &obs.state)
    }

    /// One agent step with an action in [-1, 1].
    pub fn step(&mut self, action: &[f32], obs: &mut EnvObs) -> Result<EnvStep, PluginError> {
        self.step_with(action, obs, true)
    }

    /// One step of reward-free training: the env's reward is neither checked nor returned
    /// (`reward` is 0), so not even a NaN reward can reach the agent.
    pub fn step_reward_free(
        &mut self,
        action: &[f32],
        obs: &mut EnvObs,
    ) -> Result<EnvStep, PluginError> {
        self.step_with(action, obs, false)
    }

    fn step_with(
        &mut self,
        action: &[f32],
        obs: &mut EnvObs,
        with_reward: bool,
    ) -> Result<EnvStep, PluginError> {
        check_action(action, self.spec.action_dim as usize).map_err(|e| self.h.input(e.message))?;
        let raw = self.raw_obs(obs)?;
        let mut r = RvStepResult::default();
        // SAFETY: buffers sized by the spec.
        let st = unsafe {
            (self.vt.step.expect("validated"))(
                self.h.inst,
                action.as_ptr(),
                action.len() as u32,
                &raw,
                &mut r,
            )
        };
        self.h.status("step", st)?;
        self.h.finite("step", "state", &obs.state)?;
        self.h.finite("step", "discount", &[r.discount])?;
        if with_reward {
            self.h.finite("step", "reward", &[r.reward])?;
        }
        Ok(EnvStep {
            reward: if with_reward { r.reward } else { 0.0 },
            discount: r.discount,
            is_last: r.is_last != 0,
            is_terminal: r.is_terminal != 0,
        })
    }

    /// The env's state blob (`RV_CAP_STATE`).
    pub fn save(&self) -> Result<Vec<u8>, PluginError> {
        self.h.save(self.vt.save)
    }

    /// Restores a blob from [`save`](Self::save).
    pub fn load(&mut self, blob: &[u8]) -> Result<(), PluginError> {
        self.h.load(self.vt.load, blob)
    }
}
