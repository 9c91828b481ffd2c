//! The library entry: the declared plugins' descriptors and vtables, and the handshake.

use super::env::env_vtable;
use super::explorer::{explorer_flags, explorer_vtable};
use super::planner::planner_vtable;
use crate::abi::*;
use crate::author::{Env, Explorer, Meta, Planner};
use core::ffi::{c_char, c_void, CStr};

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
