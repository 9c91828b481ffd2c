//! The explorer slots and vtable.

use super::{
    create_instance, destroy, last_error, load_with, save_with, with_instance, with_instance_ref,
};
use crate::abi::*;
use crate::author::tensor::{check_stamp, list_items, name_of, out_tensor, tensor_ref, Inputs};
use crate::author::{Explorer, OutTensor, PluginError, PluginResult};
use core::ffi::c_char;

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
    call: impl FnOnce(&mut T, &Inputs<'_>, &mut OutTensor<'_>) -> PluginResult<()>,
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

unsafe extern "C" fn explorer_regress_context<T: Explorer>(
    inst: *mut RvInstance,
    inputs: *const RvTensorList,
    out: *const RvTensor,
) -> RvStatus {
    // SAFETY: the host's instance, inputs and output tensor, valid for the call (the ABI).
    unsafe {
        with_instance::<T>(inst, |p| {
            let inputs = Inputs::from_raw(inputs)?;
            let out = out
                .as_ref()
                .ok_or_else(|| PluginError::invalid("out_context is NULL"))?;
            let out = out_tensor(out, "context")?;
            p.regress_context(&inputs, out.data)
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

pub(super) fn explorer_vtable<T: Explorer>() -> RvExplorerVtable {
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
        regress_context: if T::HAS_REGRESS_CONTEXT {
            Some(explorer_regress_context::<T>)
        } else {
            None
        },
    }
}

pub(super) fn explorer_flags<T: Explorer>() -> u64 {
    let bit = |on: bool, b: u64| if on { b } else { 0 };
    bit(T::HAS_RELABEL, RV_CAP_RELABEL)
        | bit(T::HAS_REWARD, RV_CAP_REWARD)
        | bit(T::HAS_REWARD_VJP, RV_CAP_REWARD_VJP)
        | bit(T::HAS_CONTEXT, RV_CAP_CONTEXT)
        | bit(T::HAS_STATE, RV_CAP_STATE)
        | bit(T::HAS_REGRESS_CONTEXT, RV_CAP_REGRESS_CONTEXT)
}
