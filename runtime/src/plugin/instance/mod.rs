//! Safe wrappers that own plugin instances and turn statuses into [`PluginError`]s.
//!
//! The wrappers check what crosses the boundary on the host side too, because a C plugin has no
//! SDK shim in front of it: action lengths and ranges going in, NaN and infinity coming out.

mod env;
mod explorer;
mod planner;

pub use env::{Env, EnvObs, EnvStep};
pub use explorer::Explorer;
pub use planner::{Planner, PlanningModel};

use super::library::Descriptor;
use super::PluginError;
use core::ffi::{c_char, c_void, CStr};
use reverie_sdk::author::{first_non_finite, TensorData, TensorRef};
use reverie_sdk::*;
use std::ffi::CString;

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
