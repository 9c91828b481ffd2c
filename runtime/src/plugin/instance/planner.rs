//! The planner wrapper and the bridge that serves the host's model to a planner's callbacks.

use super::{create_with, cstring, host, Handle};
use crate::plugin::library::{Descriptor, Vtable};
use crate::plugin::{Kind, PluginError};
use core::ffi::c_void;
use reverie_sdk::*;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// The host's world model as a planner uses it: the host's side of the model contract, which
/// the SDK documents once on `reverie_sdk::Model` (what each call means, shapes, errors, budget).
/// [`Planner::plan`] bridges it into the ABI's `rv_model_t` and passes the budget itself.
pub trait PlanningModel {
    /// Action size A.
    fn action_dim(&self) -> usize;
    /// Scores `actions` `[n, horizon, A]` into `returns` `[n]` (higher is better).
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

/// A live instance of a planner plugin: the host's side of what the plugin implements as the
/// SDK's `reverie_sdk::Planner` trait (one meaning, a planner plugin, seen from the two sides of
/// the ABI, as [`super::Explorer`] and [`super::Env`] are).
pub struct Planner {
    h: Handle,
    vt: RvPlannerVtable,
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
        let Vtable::Planner(vt) = desc.vtable else {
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
