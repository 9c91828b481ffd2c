//! A renderer that cannot start must be a clear error from `create`, not a crash. libglvnd is
//! pointed at a vendor file that does not exist, so EGL has no implementation to load. This is its
//! own test binary because the variable must be set before any EGL use in the process.
#![cfg(feature = "render")]

use std::ffi::{c_char, CStr, CString};
use std::ptr;

use reverie_sdk::*;

#[test]
fn renderer_that_cannot_start_is_an_io_error() {
    // SAFETY: the only test in this binary; no other thread reads the environment.
    unsafe {
        std::env::set_var(
            "__EGL_VENDOR_LIBRARY_FILENAMES",
            "/nonexistent/egl_vendor.json",
        )
    };
    let mut ver = 0;
    let entry = unsafe { &*reverie_env_dmc::rv_plugin_entry(RV_ABI_VERSION, &mut ver) };
    let vt = unsafe { *((*entry.plugins).vtable as *const RvEnvVtable) };
    let cfg = CString::new("task = \"walker_walk\"\n").unwrap();
    let mut inst = ptr::null_mut();
    let mut err = vec![0 as c_char; 1024];
    let st = unsafe {
        vt.create.unwrap()(
            ptr::null(),
            cfg.as_ptr(),
            &mut inst,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    let msg = unsafe { CStr::from_ptr(err.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    assert_eq!(st, RV_ERR_IO, "{msg}");
    assert!(inst.is_null());
    assert!(msg.contains("renderer") && msg.contains("libegl1"), "{msg}");
    eprintln!("create error: {msg}");
    // State-only envs need no renderer and still work.
    let cfg = CString::new("task = \"walker_walk\"\nimage_size = 0\nstate = true\n").unwrap();
    let st = unsafe {
        vt.create.unwrap()(
            ptr::null(),
            cfg.as_ptr(),
            &mut inst,
            err.as_mut_ptr(),
            err.len(),
        )
    };
    assert_eq!(st, RV_OK);
    unsafe { vt.destroy.unwrap()(inst) };
}
