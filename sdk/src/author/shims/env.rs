//! The environment slots and vtable.

use super::{
    create_instance, destroy, last_error, load_with, save_with, with_instance, with_instance_ref,
};
use crate::abi::*;
use crate::author::tensor::check_stamp;
use crate::author::{check_action, first_non_finite, Env, ObsBuffers, PluginError, PluginResult};
use core::ffi::c_char;

unsafe extern "C" fn env_create<T: Env>(
    _host: *const RvHost,
    config_toml: *const c_char,
    out_instance: *mut *mut RvInstance,
    error: *mut c_char,
    error_capacity: usize,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { create_instance(config_toml, out_instance, error, error_capacity, T::create) }
}

unsafe extern "C" fn env_spec<T: Env>(inst: *const RvInstance, out: *mut RvEnvSpec) -> RvStatus {
    // SAFETY: the host's instance and `out` (NULL or writable), valid for the call (the ABI).
    unsafe {
        with_instance_ref::<T>(inst, |p| {
            let out = out
                .as_mut()
                .ok_or_else(|| PluginError::invalid("out_spec is NULL"))?;
            *out = RvEnvSpec {
                struct_size: core::mem::size_of::<RvEnvSpec>() as u32,
                ..p.spec()
            };
            Ok(())
        })
    }
}

/// The host's observation buffers (NULL `obs`: none), its stamp checked.
///
/// # Safety
/// `obs` must be NULL or a stamped `rv_obs_t` whose non-NULL buffers are sized by `spec`.
unsafe fn observation<'a>(obs: *const RvObs, spec: &RvEnvSpec) -> PluginResult<ObsBuffers<'a>> {
    // SAFETY: NULL or a readable rv_obs_t (the caller).
    let Some(o) = (unsafe { obs.as_ref() }) else {
        return Ok(ObsBuffers {
            pixels: None,
            state: None,
        });
    };
    check_stamp::<RvObs>(o.struct_size, "obs")?;
    let npix = (spec.obs_height * spec.obs_width * spec.obs_channels) as usize;
    // SAFETY (both): non-NULL buffers of the spec's sizes, writable for the call (the caller).
    let pixels = (!o.pixels.is_null() && npix > 0)
        .then(|| unsafe { core::slice::from_raw_parts_mut(o.pixels, npix) });
    let nstate = spec.state_dim as usize;
    let state = (!o.state.is_null() && nstate > 0)
        .then(|| unsafe { core::slice::from_raw_parts_mut(o.state, nstate) });
    Ok(ObsBuffers { pixels, state })
}

fn check_state_finite(obs: &ObsBuffers<'_>) -> PluginResult<()> {
    if let Some(s) = obs.state.as_deref() {
        if let Some(i) = first_non_finite(s) {
            return Err(PluginError::new(
                RV_ERR_NON_FINITE,
                format!("state observation[{i}] is {}", s[i]),
            ));
        }
    }
    Ok(())
}

unsafe extern "C" fn env_reset<T: Env>(inst: *mut RvInstance, obs: *const RvObs) -> RvStatus {
    // SAFETY: the host's instance and observation buffers, valid for the call (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let spec = p.spec();
            let mut o = observation(obs, &spec)?;
            p.reset(&mut o)?;
            check_state_finite(&o)
        })
    }
}

unsafe extern "C" fn env_step<T: Env>(
    inst: *mut RvInstance,
    action: *const f32,
    action_len: u32,
    obs: *const RvObs,
    out_result: *mut RvStepResult,
) -> RvStatus {
    // SAFETY: the host's instance, `action` of `action_len` floats, observation buffers and `out_result`, valid for the call (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let spec = p.spec();
            if action.is_null() && action_len > 0 {
                return Err(PluginError::invalid("action is NULL"));
            }
            let out = out_result
                .as_mut()
                .ok_or_else(|| PluginError::invalid("out_result is NULL"))?;
            let a = if action_len == 0 {
                &[][..]
            } else {
                core::slice::from_raw_parts(action, action_len as usize)
            };
            check_action(a, spec.action_dim as usize)?;
            let mut o = observation(obs, &spec)?;
            let step = p.step(a, &mut o)?;
            check_state_finite(&o)?;
            if !step.reward.is_finite() {
                return Err(PluginError::new(
                    RV_ERR_NON_FINITE,
                    format!("reward is {}", step.reward),
                ));
            }
            *out = RvStepResult {
                struct_size: core::mem::size_of::<RvStepResult>() as u32,
                reward: step.reward,
                discount: step.discount,
                is_first: 0,
                is_last: step.is_last as u8,
                is_terminal: step.is_terminal as u8,
            };
            Ok(())
        })
    }
}

unsafe extern "C" fn env_save<T: Env>(inst: *const RvInstance, w: *const RvWriter) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { save_with::<T>(inst, w, |p| p.save()) }
}

unsafe extern "C" fn env_load<T: Env>(inst: *mut RvInstance, d: *const u8, n: usize) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { load_with::<T>(inst, d, n, |p, b| p.load(b)) }
}

pub(super) fn env_vtable<T: Env>() -> RvEnvVtable {
    RvEnvVtable {
        struct_size: core::mem::size_of::<RvEnvVtable>() as u32,
        create: Some(env_create::<T>),
        destroy: Some(destroy::<T>),
        last_error: Some(last_error::<T>),
        spec: Some(env_spec::<T>),
        reset: Some(env_reset::<T>),
        step: Some(env_step::<T>),
        save: if T::HAS_STATE {
            Some(env_save::<T>)
        } else {
            None
        },
        load: if T::HAS_STATE {
            Some(env_load::<T>)
        } else {
            None
        },
    }
}
