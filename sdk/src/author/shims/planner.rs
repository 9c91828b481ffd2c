//! The planner slots and vtable.

use super::{create_instance, destroy, last_error, load_with, save_with, with_instance};
use crate::abi::*;
use crate::author::tensor::check_stamp;
use crate::author::{first_non_finite, Model, Planner, PlannerSpec, PluginError};
use core::ffi::c_char;

unsafe extern "C" fn planner_create<T: Planner>(
    _host: *const RvHost,
    config_toml: *const c_char,
    spec: *const RvPlannerSpec,
    out_instance: *mut *mut RvInstance,
    error: *mut c_char,
    error_capacity: usize,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI): the spec's bounds hold `action_dim` floats each.
    unsafe {
        create_instance(config_toml, out_instance, error, error_capacity, |cfg| {
            let s = spec
                .as_ref()
                .ok_or_else(|| PluginError::invalid("spec is NULL"))?;
            check_stamp::<RvPlannerSpec>(s.struct_size, "spec")?;
            let a = s.action_dim as usize;
            if a > 0 && (s.action_low.is_null() || s.action_high.is_null()) {
                return Err(PluginError::invalid("spec.action_low/action_high is NULL"));
            }
            let bounds = |p: *const f32| {
                if a == 0 {
                    Vec::new()
                } else {
                    core::slice::from_raw_parts(p, a).to_vec()
                }
            };
            let spec = PlannerSpec {
                action_dim: a,
                action_low: bounds(s.action_low),
                action_high: bounds(s.action_high),
                seed: s.seed,
            };
            T::create(cfg, &spec)
        })
    }
}

unsafe extern "C" fn planner_reset<T: Planner>(inst: *mut RvInstance) -> RvStatus {
    // SAFETY: the host's instance (the ABI).
    unsafe { with_instance::<T>(inst, |p| p.reset()) }
}

unsafe extern "C" fn planner_plan<T: Planner>(
    inst: *mut RvInstance,
    model: *const RvModel,
    mode: u32,
    out_action: *mut f32,
) -> RvStatus {
    // SAFETY: the host's instance, model (its callbacks valid for the call) and `out_action` of `action_dim` writable floats (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let raw = model
                .as_ref()
                .ok_or_else(|| PluginError::invalid("model is NULL"))?;
            // The fields of ABI version 1, before the appended `budget_ns` (read only when covered).
            let v1 = core::mem::offset_of!(RvModel, budget_ns);
            if (raw.struct_size as usize) < v1 {
                return Err(PluginError::new(
                    RV_ERR_ABI,
                    format!(
                        "model: struct_size {} is smaller than the {v1} bytes of rv_model_t's first fields",
                        raw.struct_size
                    ),
                ));
            }
            if out_action.is_null() {
                return Err(PluginError::invalid("out_action is NULL"));
            }
            let explore = match mode {
                RV_PLAN_EXPLORE => true,
                RV_PLAN_EVAL => false,
                m => return Err(PluginError::invalid(format!("unknown plan mode {m}"))),
            };
            let model = Model { raw };
            let mut action = vec![0f32; model.action_dim()];
            p.plan(&model, explore, &mut action)?;
            if let Some(i) = first_non_finite(&action) {
                return Err(PluginError::new(
                    RV_ERR_NON_FINITE,
                    format!("planned action[{i}] is {}", action[i]),
                ));
            }
            core::ptr::copy_nonoverlapping(action.as_ptr(), out_action, action.len());
            Ok(())
        })
    }
}

unsafe extern "C" fn planner_save<T: Planner>(
    inst: *const RvInstance,
    w: *const RvWriter,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { save_with::<T>(inst, w, |p| p.save()) }
}

unsafe extern "C" fn planner_load<T: Planner>(
    inst: *mut RvInstance,
    d: *const u8,
    n: usize,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { load_with::<T>(inst, d, n, |p, b| p.load(b)) }
}

pub(super) fn planner_vtable<T: Planner>() -> RvPlannerVtable {
    RvPlannerVtable {
        struct_size: core::mem::size_of::<RvPlannerVtable>() as u32,
        create: Some(planner_create::<T>),
        destroy: Some(destroy::<T>),
        last_error: Some(last_error::<T>),
        reset: Some(planner_reset::<T>),
        plan: Some(planner_plan::<T>),
        save: if T::HAS_STATE {
            Some(planner_save::<T>)
        } else {
            None
        },
        load: if T::HAS_STATE {
            Some(planner_load::<T>)
        } else {
            None
        },
    }
}
