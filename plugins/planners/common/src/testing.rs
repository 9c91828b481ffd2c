//! Test support: drive a planner plugin through its C vtable, as the host does
//! (runtime/src/plugin/instance/planner.rs), with a toy model whose return is a known quadratic.

use core::ffi::{c_char, c_void, CStr};
use std::time::Duration;

use reverie_sdk::{
    RvInstance, RvModel, RvPlannerSpec, RvPlannerVtable, RvPluginEntryFn, RvStatus, RvWriter,
    RV_ABI_VERSION, RV_ERR_INTERNAL, RV_ERR_INVALID_ARGUMENT, RV_KIND_PLANNER, RV_OK,
};

/// A failed call: its status and the plugin's message.
pub type CallError = (RvStatus, String);

/// A toy world model: `evaluate` returns `−scale · Σ_t ‖a_t − target_t‖²`; `policy_rollout`
/// writes the first steps of `policy` (`[H, A]`) for every trajectory. It records every call.
#[derive(Debug, Clone)]
pub struct Toy {
    /// Action size.
    pub a: usize,
    /// The horizon it accepts.
    pub horizon: usize,
    /// The optimum `[H, A]`.
    pub target: Vec<f32>,
    /// Scale of the quadratic.
    pub scale: f32,
    /// What the policy proposes `[H, A]`.
    pub policy: Vec<f32>,
    /// `(n, horizon)` of each `evaluate`.
    pub evaluate_calls: Vec<(usize, usize)>,
    /// `(n, horizon, sample)` of each `policy_rollout`.
    pub rollout_calls: Vec<(usize, usize, bool)>,
    /// The candidates of the first `evaluate` since the last [`clear`](Self::clear).
    pub first_candidates: Option<Vec<f32>>,
    /// Make `evaluate` fail.
    pub fail: bool,
    /// The time budget the toy hands the planner (`rv_model_t.budget_ns`).
    pub budget: Option<Duration>,
    /// How long each `evaluate` sleeps (a model with a known cost).
    pub evaluate_delay: Duration,
}

impl Toy {
    /// A toy with optimum `target` (`[horizon, a]`) and a zero policy.
    pub fn new(a: usize, horizon: usize, target: Vec<f32>, scale: f32) -> Self {
        assert_eq!(target.len(), a * horizon);
        Self {
            a,
            horizon,
            target,
            scale,
            policy: vec![0.0; a * horizon],
            evaluate_calls: Vec::new(),
            rollout_calls: Vec::new(),
            first_candidates: None,
            fail: false,
            budget: None,
            evaluate_delay: Duration::ZERO,
        }
    }

    /// The return of one sequence `[H, A]`.
    pub fn value(&self, seq: &[f32]) -> f32 {
        -self.scale
            * seq
                .iter()
                .zip(&self.target)
                .map(|(x, t)| (x - t) * (x - t))
                .sum::<f32>()
    }

    /// Forgets the recorded calls.
    pub fn clear(&mut self) {
        self.evaluate_calls.clear();
        self.rollout_calls.clear();
        self.first_candidates = None;
    }

    /// The toy as the host's `rv_model_t` (valid while `self` is neither moved nor dropped).
    pub fn raw(&mut self) -> RvModel {
        RvModel {
            struct_size: core::mem::size_of::<RvModel>() as u32,
            action_dim: self.a as u32,
            model_data: self as *mut Toy as *mut c_void,
            evaluate: Some(toy_evaluate),
            policy_rollout: Some(toy_rollout),
            budget_ns: self.budget.map_or(0, |b| b.as_nanos() as u64),
        }
    }
}

unsafe extern "C" fn toy_evaluate(
    data: *mut c_void,
    actions: *const f32,
    n: u32,
    h: u32,
    out: *mut f32,
) -> RvStatus {
    // SAFETY: `data` is the harness's own Toy, exclusively borrowed for the call (`model_data`).
    let toy = unsafe { &mut *(data as *mut Toy) };
    let (n, h) = (n as usize, h as usize);
    toy.evaluate_calls.push((n, h));
    if toy.fail {
        return RV_ERR_INTERNAL;
    }
    std::thread::sleep(toy.evaluate_delay);
    if h != toy.horizon {
        return RV_ERR_INVALID_ARGUMENT;
    }
    let ha = h * toy.a;
    // SAFETY: the planner passes n sequences of h actions and room for n returns (rv_model_t).
    let (actions, out) = unsafe {
        (
            core::slice::from_raw_parts(actions, n * ha),
            core::slice::from_raw_parts_mut(out, n),
        )
    };
    if toy.first_candidates.is_none() {
        toy.first_candidates = Some(actions.to_vec());
    }
    for (o, seq) in out.iter_mut().zip(actions.chunks_exact(ha)) {
        *o = toy.value(seq);
    }
    RV_OK
}

unsafe extern "C" fn toy_rollout(
    data: *mut c_void,
    n: u32,
    h: u32,
    sample: u32,
    out: *mut f32,
) -> RvStatus {
    // SAFETY: as in toy_evaluate.
    let toy = unsafe { &mut *(data as *mut Toy) };
    let (n, h) = (n as usize, h as usize);
    toy.rollout_calls.push((n, h, sample != 0));
    if h == 0 || h > toy.horizon {
        return RV_ERR_INVALID_ARGUMENT;
    }
    let ha = h * toy.a;
    // SAFETY: the planner passes room for n sequences of h actions (rv_model_t).
    let out = unsafe { core::slice::from_raw_parts_mut(out, n * ha) };
    for seq in out.chunks_exact_mut(ha) {
        seq.copy_from_slice(&toy.policy[..ha]);
    }
    RV_OK
}

/// The id and flags of each planner a plugin library exports.
pub fn planners(entry: RvPluginEntryFn) -> Vec<(String, u64)> {
    let mut v = 0u32;
    // SAFETY: the entry point is called as the host calls it.
    let e = unsafe { &*entry(RV_ABI_VERSION, &mut v) };
    // SAFETY: the library owns `plugin_count` descriptors for the life of the process.
    let descs = unsafe { core::slice::from_raw_parts(e.plugins, e.plugin_count as usize) };
    descs
        .iter()
        .filter(|d| d.kind == RV_KIND_PLANNER)
        .map(|d| {
            // SAFETY: descriptor strings are NUL-terminated and static.
            let id = unsafe { CStr::from_ptr(d.id) }
                .to_str()
                .unwrap()
                .to_string();
            (id, d.flags)
        })
        .collect()
}

/// A planner instance driven through its vtable.
pub struct VtPlanner {
    vt: &'static RvPlannerVtable,
    inst: *mut RvInstance,
    a: usize,
}

impl VtPlanner {
    /// Creates the planner `id` of the library behind `entry`.
    pub fn create(
        entry: RvPluginEntryFn,
        id: &str,
        config: &str,
        low: &[f32],
        high: &[f32],
        seed: u64,
    ) -> Result<Self, CallError> {
        let mut v = 0u32;
        // SAFETY: as in `planners`.
        let e = unsafe { &*entry(RV_ABI_VERSION, &mut v) };
        let descs = unsafe { core::slice::from_raw_parts(e.plugins, e.plugin_count as usize) };
        let d = descs
            .iter()
            .find(|d| unsafe { CStr::from_ptr(d.id) }.to_str() == Ok(id))
            .unwrap_or_else(|| panic!("the library exports no plugin {id}"));
        assert_eq!(d.kind, RV_KIND_PLANNER);
        // SAFETY: a planner descriptor's vtable is an `RvPlannerVtable` valid for the process.
        let vt: &'static RvPlannerVtable = unsafe { &*(d.vtable as *const RvPlannerVtable) };
        let cfg = std::ffi::CString::new(config).unwrap();
        let spec = RvPlannerSpec {
            struct_size: core::mem::size_of::<RvPlannerSpec>() as u32,
            action_dim: low.len() as u32,
            seed,
            action_low: low.as_ptr(),
            action_high: high.as_ptr(),
        };
        let mut inst: *mut RvInstance = core::ptr::null_mut();
        let mut err = [0 as c_char; 1024];
        // SAFETY: every pointer is valid for the call.
        let st = unsafe {
            (vt.create.unwrap())(
                core::ptr::null(),
                cfg.as_ptr(),
                &spec,
                &mut inst,
                err.as_mut_ptr(),
                err.len(),
            )
        };
        if st != RV_OK {
            // SAFETY: the plugin writes a NUL-terminated message into `err`.
            let msg = unsafe { CStr::from_ptr(err.as_ptr()) };
            return Err((st, msg.to_string_lossy().into_owned()));
        }
        Ok(Self {
            vt,
            inst,
            a: low.len(),
        })
    }

    fn check(&self, st: RvStatus) -> Result<(), CallError> {
        if st == RV_OK {
            return Ok(());
        }
        // SAFETY: live instance; the message is NUL-terminated.
        let p = unsafe { (self.vt.last_error.unwrap())(self.inst) };
        let msg = if p.is_null() {
            String::new()
        } else {
            unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
        };
        Err((st, msg))
    }

    /// Episode start.
    pub fn reset(&mut self) -> Result<(), CallError> {
        // SAFETY: live instance.
        let st = unsafe { (self.vt.reset.unwrap())(self.inst) };
        self.check(st)
    }

    /// One action with `toy` as the host model.
    pub fn plan(&mut self, toy: &mut Toy, explore: bool) -> Result<Vec<f32>, CallError> {
        let raw = toy.raw();
        let mut action = vec![f32::NAN; self.a];
        let mode = if explore {
            reverie_sdk::RV_PLAN_EXPLORE
        } else {
            reverie_sdk::RV_PLAN_EVAL
        };
        // SAFETY: the model and buffer outlive the call.
        let st = unsafe { (self.vt.plan.unwrap())(self.inst, &raw, mode, action.as_mut_ptr()) };
        self.check(st)?;
        Ok(action)
    }

    /// The state blob.
    pub fn save(&self) -> Result<Vec<u8>, CallError> {
        unsafe extern "C" fn write(ctx: *mut c_void, data: *const u8, len: usize) -> RvStatus {
            // SAFETY: `ctx` is `out` below, and the plugin passes `len` readable bytes.
            unsafe {
                (*(ctx as *mut Vec<u8>)).extend_from_slice(core::slice::from_raw_parts(data, len))
            };
            RV_OK
        }
        let mut out = Vec::new();
        let w = RvWriter {
            struct_size: core::mem::size_of::<RvWriter>() as u32,
            ctx: &mut out as *mut Vec<u8> as *mut c_void,
            write: Some(write),
        };
        let save = self.vt.save.expect("the planner declares no save");
        // SAFETY: live instance and writer.
        let st = unsafe { save(self.inst, &w) };
        self.check(st)?;
        Ok(out)
    }

    /// Restores a blob.
    pub fn load(&mut self, blob: &[u8]) -> Result<(), CallError> {
        let load = self.vt.load.expect("the planner declares no load");
        // SAFETY: live instance; the blob outlives the call.
        let st = unsafe { load(self.inst, blob.as_ptr(), blob.len()) };
        self.check(st)
    }
}

impl Drop for VtPlanner {
    fn drop(&mut self) {
        // SAFETY: created by this vtable, destroyed once.
        unsafe { (self.vt.destroy.unwrap())(self.inst) }
    }
}

/// The kept mean (`[H, A]`) stored in a state blob, `None` when it holds no warm start; decodes
/// the format [`crate::Cem::save`] writes.
pub fn blob_prev_mean(blob: &[u8]) -> Option<Vec<f32>> {
    let id_len = u32::from_le_bytes(blob[12..16].try_into().unwrap()) as usize;
    let at = 16 + id_len + 8 + 32;
    if blob[at] == 0 {
        return None;
    }
    Some(
        blob[at + 1..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect(),
    )
}

/// Largest absolute difference.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}
