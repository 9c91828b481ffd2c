//! The `extern "C"` shims behind [`export_plugins!`](crate::export_plugins): one generic function
//! per vtable slot, each inside `catch_unwind`.

use super::tensor::{check_stamp, list_items, name_of, out_tensor, tensor_ref, Inputs};
use super::{
    check_action, first_non_finite, Env, Explorer, Meta, Model, Observation, Planner, PlannerSpec,
    PluginError, PluginResult,
};
use crate::abi::*;
use core::ffi::{c_char, c_void, CStr};
use std::any::Any;
use std::cell::{Cell, RefCell};
use std::ffi::CString;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// A plugin instance as the host sees it: the plugin value plus its error slot. The slot and
/// the poison flag are cells, so that calls the ABI gives a `const` instance (`save`, `spec`)
/// can record an error without writing through a shared pointer.
struct Instance<T> {
    plugin: T,
    last_error: RefCell<CString>,
    poisoned: Cell<bool>,
}

/// The text of a caught panic's payload.
pub fn panic_message(p: &(dyn Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "non-string panic payload".to_string()
    }
}

fn to_cstring(s: String) -> CString {
    CString::new(s.replace('\0', "\\0")).unwrap_or_default()
}

/// Runs `f` on `plugin` unless the instance is poisoned, turning errors and panics into a
/// status and the instance's `last_error` (a panic poisons it).
fn guarded<T, P>(
    last_error: &RefCell<CString>,
    poisoned: &Cell<bool>,
    plugin: P,
    f: impl FnOnce(P) -> PluginResult<()>,
) -> RvStatus {
    if poisoned.get() {
        *last_error.borrow_mut() = to_cstring(format!(
            "{} panicked in an earlier call; destroy this instance and create a new one",
            core::any::type_name::<T>()
        ));
        return RV_ERR_PANIC;
    }
    match catch_unwind(AssertUnwindSafe(|| f(plugin))) {
        Ok(Ok(())) => RV_OK,
        Ok(Err(e)) => {
            *last_error.borrow_mut() = to_cstring(e.message);
            e.status
        }
        Err(p) => {
            poisoned.set(true);
            *last_error.borrow_mut() =
                to_cstring(format!("plugin panicked: {}", panic_message(&*p)));
            RV_ERR_PANIC
        }
    }
}

/// Runs `f` on the instance behind `inst` ([`guarded`]).
///
/// # Safety
/// `inst` must be NULL or an instance created by this SDK for type `T`, not used concurrently.
unsafe fn with_instance<T>(
    inst: *mut RvInstance,
    f: impl FnOnce(&mut T) -> PluginResult<()>,
) -> RvStatus {
    // SAFETY: NULL or a live Instance<T> that nothing else borrows now (the caller).
    let Some(inst) = (unsafe { (inst as *mut Instance<T>).as_mut() }) else {
        return RV_ERR_INVALID_ARGUMENT;
    };
    let Instance {
        plugin,
        last_error,
        poisoned,
    } = inst;
    guarded::<T, _>(last_error, poisoned, plugin, f)
}

/// As [`with_instance`], for the slots the ABI gives a `const` instance: `f` reads the plugin.
///
/// # Safety
/// As [`with_instance`].
unsafe fn with_instance_ref<T>(
    inst: *const RvInstance,
    f: impl FnOnce(&T) -> PluginResult<()>,
) -> RvStatus {
    // SAFETY: NULL or a live Instance<T> (the caller).
    let Some(inst) = (unsafe { (inst as *const Instance<T>).as_ref() }) else {
        return RV_ERR_INVALID_ARGUMENT;
    };
    guarded::<T, _>(&inst.last_error, &inst.poisoned, &inst.plugin, f)
}

/// Writes `message` NUL-terminated into a host's error buffer of `capacity` bytes (the
/// `create` convention), cut at a character boundary; a NULL buffer or 0 capacity writes nothing.
///
/// # Safety
/// `error` is NULL or points to `capacity` writable bytes.
pub unsafe fn write_error(error: *mut c_char, capacity: usize, message: &str) {
    if error.is_null() || capacity == 0 {
        return;
    }
    // Cut at a character boundary, so the host always reads valid UTF-8.
    let mut n = message.len().min(capacity - 1);
    while !message.is_char_boundary(n) {
        n -= 1;
    }
    // SAFETY: the host's buffer holds `capacity` bytes and n < capacity.
    unsafe {
        core::ptr::copy_nonoverlapping(message.as_ptr(), error as *mut u8, n);
        *error.add(n) = 0;
    }
}

/// Creates an instance with `make`, the shared half of every `create` slot.
unsafe fn create_instance<T>(
    config_toml: *const c_char,
    out_instance: *mut *mut RvInstance,
    error: *mut c_char,
    error_capacity: usize,
    make: impl FnOnce(&str) -> PluginResult<T>,
) -> RvStatus {
    let result = catch_unwind(AssertUnwindSafe(|| -> PluginResult<T> {
        if out_instance.is_null() {
            return Err(PluginError::invalid("out_instance is NULL"));
        }
        let config = if config_toml.is_null() {
            ""
        } else {
            // SAFETY: non-NULL and NUL-terminated (the ABI).
            unsafe { CStr::from_ptr(config_toml) }
                .to_str()
                .map_err(|_| PluginError::config("config TOML is not UTF-8"))?
        };
        make(config)
    }));
    let outcome = match result {
        Ok(r) => r,
        Err(p) => Err(PluginError::new(
            RV_ERR_PANIC,
            format!("plugin panicked in create: {}", panic_message(&*p)),
        )),
    };
    match outcome {
        Ok(plugin) => {
            let boxed = Box::new(Instance {
                plugin,
                last_error: RefCell::default(),
                poisoned: Cell::new(false),
            });
            // SAFETY: checked non-NULL above; the host owns a writable pointer there.
            unsafe { *out_instance = Box::into_raw(boxed) as *mut RvInstance };
            RV_OK
        }
        Err(e) => {
            // SAFETY: NULL or `error_capacity` writable bytes (the ABI).
            unsafe { write_error(error, error_capacity, &e.message) };
            e.status
        }
    }
}

unsafe extern "C" fn destroy<T>(inst: *mut RvInstance) {
    if !inst.is_null() {
        // A panicking Drop must not unwind into C; the instance is gone either way.
        // SAFETY: an instance this SDK boxed in `create`, destroyed once (the ABI).
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(inst as *mut Instance<T>) })
        }));
    }
}

unsafe extern "C" fn last_error<T>(inst: *const RvInstance) -> *const c_char {
    if inst.is_null() {
        return c"instance is NULL".as_ptr();
    }
    // SAFETY: a live Instance<T>, not inside another call (the ABI); the string stays valid
    // until the instance's next call.
    unsafe { (*(inst as *const Instance<T>)).last_error.borrow().as_ptr() }
}

unsafe fn save_with<T>(
    inst: *const RvInstance,
    writer: *const RvWriter,
    save: impl FnOnce(&T) -> PluginResult<Vec<u8>>,
) -> RvStatus {
    // SAFETY: the host's instance and writer, valid for the call (the ABI).
    unsafe {
        with_instance_ref::<T>(inst, |p| {
            let w = writer
                .as_ref()
                .ok_or_else(|| PluginError::invalid("writer is NULL"))?;
            check_stamp::<RvWriter>(w.struct_size, "writer")?;
            let write = w
                .write
                .ok_or_else(|| PluginError::invalid("writer has no write function"))?;
            let blob = save(p)?;
            match write(w.ctx, blob.as_ptr(), blob.len()) {
                RV_OK => Ok(()),
                st => Err(PluginError::new(
                    st,
                    format!("host writer failed with status {st}"),
                )),
            }
        })
    }
}

unsafe fn load_with<T>(
    inst: *mut RvInstance,
    data: *const u8,
    len: usize,
    load: impl FnOnce(&mut T, &[u8]) -> PluginResult<()>,
) -> RvStatus {
    let blob: &[u8] = if len == 0 {
        &[]
    } else if data.is_null() {
        // SAFETY: the host's instance (the ABI).
        return unsafe {
            with_instance::<T>(inst, |_| Err(PluginError::invalid("state data is NULL")))
        };
    } else {
        // SAFETY: non-NULL, `len` readable bytes for the call (the ABI).
        unsafe { core::slice::from_raw_parts(data, len) }
    };
    // SAFETY: the host's instance (the ABI).
    unsafe { with_instance::<T>(inst, |p| load(p, blob)) }
}

// ---- explorer ----

unsafe extern "C" fn explorer_create<T: Explorer>(
    _host: *const RvHost,
    config_toml: *const c_char,
    dims: *const RvExplorerDims,
    out_instance: *mut *mut RvInstance,
    error: *mut c_char,
    error_capacity: usize,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call as the ABI describes them (`dims` NULL or `struct_size` readable bytes, of which at most the struct's own are copied).
    unsafe {
        create_instance(config_toml, out_instance, error, error_capacity, |cfg| {
            if dims.is_null() {
                return Err(PluginError::invalid("dims is NULL"));
            }
            // Read only the part the host filled (`struct_size`); fields it predates stay 0.
            let mut d = RvExplorerDims::default();
            let given = (*dims).struct_size as usize;
            let n = given.min(core::mem::size_of::<RvExplorerDims>());
            core::ptr::copy_nonoverlapping(dims as *const u8, &mut d as *mut _ as *mut u8, n);
            T::create(cfg, &d)
        })
    }
}

unsafe extern "C" fn explorer_train<T: Explorer>(
    inst: *mut RvInstance,
    inputs: *const RvTensorList,
    metrics: *mut RvMetrics,
) -> RvStatus {
    // SAFETY: the host's instance, inputs and metrics (NULL or `capacity` writable items, checked non-NULL), valid for the call (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let inputs = Inputs::from_raw(inputs)?;
            let values = p.train(&inputs)?;
            if let Some(m) = metrics.as_mut() {
                check_stamp::<RvMetrics>(m.struct_size, "metrics")?;
                if m.capacity > 0 && m.items.is_null() {
                    return Err(PluginError::invalid(format!(
                        "metrics.items is NULL but capacity is {}",
                        m.capacity
                    )));
                }
                let n = values.len().min(m.capacity as usize);
                for (i, (name, value)) in values.iter().take(n).enumerate() {
                    let slot = &mut *m.items.add(i);
                    slot.name = [0; RV_METRIC_NAME_LEN];
                    for (dst, src) in slot
                        .name
                        .iter_mut()
                        .zip(name.bytes().take(RV_METRIC_NAME_LEN - 1))
                    {
                        *dst = src as c_char;
                    }
                    slot.value = *value;
                }
                m.count = n as u32;
            }
            Ok(())
        })
    }
}

/// The shared body of `relabel` and `reward`: both write a host-allocated reward tensor.
unsafe fn reward_into<T: Explorer>(
    inst: *mut RvInstance,
    inputs: *const RvTensorList,
    out_reward: *const RvTensor,
    call: impl FnOnce(&mut T, &Inputs<'_>, &mut super::OutTensor<'_>) -> PluginResult<()>,
) -> RvStatus {
    // SAFETY: the host's instance, inputs and output tensor, valid for the call (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let inputs = Inputs::from_raw(inputs)?;
            let out = out_reward
                .as_ref()
                .ok_or_else(|| PluginError::invalid("out_reward is NULL"))?;
            call(p, &inputs, &mut out_tensor(out, "reward")?)
        })
    }
}

unsafe extern "C" fn explorer_relabel<T: Explorer>(
    inst: *mut RvInstance,
    inputs: *const RvTensorList,
    out_reward: *const RvTensor,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { reward_into::<T>(inst, inputs, out_reward, |p, i, o| p.relabel(i, o)) }
}

unsafe extern "C" fn explorer_reward<T: Explorer>(
    inst: *mut RvInstance,
    inputs: *const RvTensorList,
    out_reward: *const RvTensor,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { reward_into::<T>(inst, inputs, out_reward, |p, i, o| p.reward(i, o)) }
}

unsafe extern "C" fn explorer_reward_vjp<T: Explorer>(
    inst: *mut RvInstance,
    inputs: *const RvTensorList,
    grad_reward: *const RvTensor,
    out_grads: *const RvTensorList,
) -> RvStatus {
    // SAFETY: the host's instance, inputs, gradient and output tensors, valid for the call (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let inputs = Inputs::from_raw(inputs)?;
            let g = grad_reward
                .as_ref()
                .ok_or_else(|| PluginError::invalid("grad_reward is NULL"))?;
            let g = tensor_ref(g, "grad_reward")?;
            let list = out_grads
                .as_ref()
                .ok_or_else(|| PluginError::invalid("out_grads is NULL"))?;
            let raw = list_items(list, "out_grads")?;
            let mut outs = Vec::with_capacity(raw.len());
            for (i, nt) in raw.iter().enumerate() {
                let name = name_of(nt, i)?;
                outs.push((name.to_string(), out_tensor(&nt.tensor, name)?));
            }
            p.reward_vjp(&inputs, &g, &mut outs)
        })
    }
}

/// 0 (no context) for a NULL or poisoned instance or a panic, which poisons it.
unsafe extern "C" fn explorer_context_dim<T: Explorer>(inst: *const RvInstance) -> u32 {
    let mut dim = 0;
    // SAFETY: NULL or the host's live instance (the ABI).
    unsafe {
        with_instance_ref::<T>(inst, |p| {
            dim = p.context_dim();
            Ok(())
        })
    };
    dim
}

unsafe extern "C" fn explorer_sample_context<T: Explorer>(
    inst: *mut RvInstance,
    out: *const RvTensor,
) -> RvStatus {
    // SAFETY: the host's instance and output tensor, valid for the call (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let out = out
                .as_ref()
                .ok_or_else(|| PluginError::invalid("out_context is NULL"))?;
            let out = out_tensor(out, "context")?;
            p.sample_context(out.data)
        })
    }
}

unsafe extern "C" fn explorer_save<T: Explorer>(
    inst: *const RvInstance,
    w: *const RvWriter,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { save_with::<T>(inst, w, |p| p.save()) }
}

unsafe extern "C" fn explorer_load<T: Explorer>(
    inst: *mut RvInstance,
    d: *const u8,
    n: usize,
) -> RvStatus {
    // SAFETY: the host's pointers, valid for the call (the ABI).
    unsafe { load_with::<T>(inst, d, n, |p, b| p.load(b)) }
}

fn explorer_vtable<T: Explorer>() -> RvExplorerVtable {
    RvExplorerVtable {
        struct_size: core::mem::size_of::<RvExplorerVtable>() as u32,
        create: Some(explorer_create::<T>),
        destroy: Some(destroy::<T>),
        last_error: Some(last_error::<T>),
        train: Some(explorer_train::<T>),
        relabel: if T::HAS_RELABEL {
            Some(explorer_relabel::<T>)
        } else {
            None
        },
        reward: if T::HAS_REWARD {
            Some(explorer_reward::<T>)
        } else {
            None
        },
        reward_vjp: if T::HAS_REWARD_VJP {
            Some(explorer_reward_vjp::<T>)
        } else {
            None
        },
        context_dim: if T::HAS_CONTEXT {
            Some(explorer_context_dim::<T>)
        } else {
            None
        },
        sample_context: if T::HAS_CONTEXT {
            Some(explorer_sample_context::<T>)
        } else {
            None
        },
        save: if T::HAS_STATE {
            Some(explorer_save::<T>)
        } else {
            None
        },
        load: if T::HAS_STATE {
            Some(explorer_load::<T>)
        } else {
            None
        },
    }
}

fn explorer_flags<T: Explorer>() -> u64 {
    let bit = |on: bool, b: u64| if on { b } else { 0 };
    bit(T::HAS_RELABEL, RV_CAP_RELABEL)
        | bit(T::HAS_REWARD, RV_CAP_REWARD)
        | bit(T::HAS_REWARD_VJP, RV_CAP_REWARD_VJP)
        | bit(T::HAS_CONTEXT, RV_CAP_CONTEXT)
        | bit(T::HAS_STATE, RV_CAP_STATE)
}

// ---- planner ----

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

fn planner_vtable<T: Planner>() -> RvPlannerVtable {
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

// ---- env ----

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
unsafe fn observation<'a>(obs: *const RvObs, spec: &RvEnvSpec) -> PluginResult<Observation<'a>> {
    // SAFETY: NULL or a readable rv_obs_t (the caller).
    let Some(o) = (unsafe { obs.as_ref() }) else {
        return Ok(Observation {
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
    Ok(Observation { pixels, state })
}

fn check_state_finite(obs: &Observation<'_>) -> PluginResult<()> {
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

fn env_vtable<T: Env>() -> RvEnvVtable {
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

// ---- entry ----

/// One plugin of a library: its descriptor facts and its vtable (leaked: libraries never unload).
pub struct Decl {
    meta: Meta,
    kind: u32,
    flags: u64,
    vtable: *const c_void,
}

impl Decl {
    /// An explorer declaration.
    pub fn explorer<T: Explorer>() -> Self {
        let vt: &'static RvExplorerVtable = Box::leak(Box::new(explorer_vtable::<T>()));
        Self {
            meta: T::META,
            kind: RV_KIND_EXPLORER,
            flags: explorer_flags::<T>(),
            vtable: vt as *const _ as *const c_void,
        }
    }
    /// A planner declaration.
    pub fn planner<T: Planner>() -> Self {
        let vt: &'static RvPlannerVtable = Box::leak(Box::new(planner_vtable::<T>()));
        let flags = if T::HAS_STATE { RV_CAP_STATE } else { 0 };
        Self {
            meta: T::META,
            kind: RV_KIND_PLANNER,
            flags,
            vtable: vt as *const _ as *const c_void,
        }
    }
    /// An environment declaration.
    pub fn env<T: Env>() -> Self {
        let vt: &'static RvEnvVtable = Box::leak(Box::new(env_vtable::<T>()));
        let flags = if T::HAS_STATE { RV_CAP_STATE } else { 0 };
        Self {
            meta: T::META,
            kind: RV_KIND_ENV,
            flags,
            vtable: vt as *const _ as *const c_void,
        }
    }
}

/// A library's entry struct with the storage its pointers refer to.
pub struct Entry {
    entry: RvPluginEntry,
    _descriptors: Box<[RvDescriptor]>,
    _inputs: Vec<Box<[*const c_char]>>,
}

// SAFETY: every pointer in an Entry refers to immutable 'static or owned, never-mutated data.
unsafe impl Send for Entry {}
unsafe impl Sync for Entry {}

/// The SDK's own version, reported to hosts as a diagnostic canary.
const SDK_VERSION: &CStr =
    match CStr::from_bytes_with_nul(concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes()) {
        Ok(s) => s,
        Err(_) => panic!("SDK version is not a C string"),
    };

impl Entry {
    /// Builds the entry for `decls`.
    pub fn new(decls: Vec<Decl>) -> Self {
        let mut inputs = Vec::with_capacity(decls.len());
        let descriptors: Box<[RvDescriptor]> = decls
            .into_iter()
            .map(|d| {
                let names: Box<[*const c_char]> =
                    d.meta.inputs.iter().map(|s| s.as_ptr()).collect();
                let desc = RvDescriptor {
                    struct_size: core::mem::size_of::<RvDescriptor>() as u32,
                    kind: d.kind,
                    flags: d.flags | d.meta.extra_flags,
                    id: d.meta.id.as_ptr(),
                    version: d.meta.version.as_ptr(),
                    name: d.meta.name.as_ptr(),
                    description: d.meta.description.as_ptr(),
                    input_count: names.len() as u32,
                    inputs: names.as_ptr(),
                    vtable: d.vtable,
                };
                inputs.push(names);
                desc
            })
            .collect();
        let entry = RvPluginEntry {
            struct_size: core::mem::size_of::<RvPluginEntry>() as u32,
            abi_version: RV_ABI_VERSION,
            sdk_version: SDK_VERSION.as_ptr(),
            plugin_count: descriptors.len() as u32,
            plugins: descriptors.as_ptr(),
        };
        Self {
            entry,
            _descriptors: descriptors,
            _inputs: inputs,
        }
    }
}

/// The handshake: reports this SDK's ABI version and serves the entry only to a host of the same
/// version.
///
/// # Safety
/// `plugin_abi_version` must be NULL or writable.
pub unsafe fn entry_for(
    entry: &'static Entry,
    host_abi_version: u32,
    plugin_abi_version: *mut u32,
) -> *const RvPluginEntry {
    if !plugin_abi_version.is_null() {
        // SAFETY: non-NULL and writable (the caller).
        unsafe { *plugin_abi_version = RV_ABI_VERSION };
    }
    if host_abi_version == RV_ABI_VERSION {
        &entry.entry
    } else {
        core::ptr::null()
    }
}
