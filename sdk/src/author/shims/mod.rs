//! The `extern "C"` shims behind [`export_plugins!`](crate::export_plugins): one generic function
//! per vtable slot, each inside `catch_unwind`.
//!
//! This module holds what every kind shares (the instance, the panic guard, `create`, `destroy`,
//! `last_error`, state save and load); `explorer`, `planner` and `env` hold each kind's slots
//! and vtable, and `entry` the library entry that declares them.

mod entry;
mod env;
mod explorer;
mod planner;

pub use entry::{entry_for, Decl, Entry};

use super::tensor::check_stamp;
use super::{PluginError, PluginResult};
use crate::abi::*;
use core::ffi::{c_char, CStr};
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
