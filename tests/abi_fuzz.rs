//! The first-party plugins driven through their C ABI as a careless C host would drive them:
//! each library opened with `dlopen`, its entry and vtables read raw, and its
//! calls made with malformed structs — stamps too small, NULL lists and buffers behind nonzero
//! counts, unknown, missing and repeated input names, wrong ranks, dtypes and dimensions
//! (negative, zero, off by one), non-finite values, metric rooms of every capacity, output
//! tensors of the wrong shape, and broken configs. Every buffer holds what its shape says (a
//! host that lies about a buffer's length is outside any ABI's reach). Every call must return:
//! `RV_OK`, or an error status with a message from `last_error`; `RV_ERR_PANIC` (a panic the
//! shim caught) is a finding, as is a crash.
//!
//!     REVERIE_FUZZ_SECONDS=600 cargo test --release -p reverie-tests --test abi_fuzz -- --nocapture

use core::ffi::{c_char, c_void, CStr};
use std::ffi::CString;

use reverie_sdk::*;
use reverie_tests::{build_dir, fuzz, Stream};

/// A descriptor read from a library, which stays loaded for the process.
struct Raw {
    id: String,
    inputs: Vec<String>,
    vtable: *const c_void,
}

/// The descriptors of `kind` in the first-party libraries named `lib<prefix>*.so`.
fn plugins(prefix: &str, kind: u32) -> Vec<Raw> {
    let mut out = Vec::new();
    let mut names: Vec<_> = std::fs::read_dir(build_dir())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with(&format!("lib{prefix}")) && n.ends_with(".so")
        })
        .collect();
    names.sort();
    for path in names {
        // SAFETY: a first-party plugin library; loading runs its initialisers.
        let lib = unsafe { libloading::Library::new(&path) }.unwrap();
        // SAFETY: the entry symbol's type is fixed by the ABI.
        let entry: RvPluginEntryFn = unsafe { *lib.get(RV_ENTRY_SYMBOL.as_bytes()).unwrap() };
        let mut version = 0u32;
        // SAFETY: the entry takes a writable u32 and returns a static entry or NULL.
        let e = unsafe { &*entry(RV_ABI_VERSION, &mut version) };
        for i in 0..e.plugin_count as usize {
            // SAFETY: `plugins` holds `plugin_count` descriptors with NUL-terminated strings.
            let d = unsafe { &*e.plugins.add(i) };
            if d.kind != kind {
                continue;
            }
            let s = |p: *const c_char| unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned();
            let inputs = (0..d.input_count as usize)
                .map(|j| s(unsafe { *d.inputs.add(j) }))
                .collect();
            out.push(Raw {
                id: s(d.id),
                inputs,
                vtable: d.vtable,
            });
        }
        std::mem::forget(lib); // vtables stay valid for the process
    }
    assert!(
        !out.is_empty(),
        "no lib{prefix}*.so in {}",
        build_dir().display()
    );
    out
}

unsafe extern "C" fn quiet_log(_: *mut c_void, _: u32, _: *const c_char) {}

const HOST: RvHost = RvHost {
    struct_size: core::mem::size_of::<RvHost>() as u32,
    abi_version: RV_ABI_VERSION,
    host_data: core::ptr::null_mut(),
    log: Some(quiet_log),
};

/// A status checked: a panic is a finding, any other error must come with a message.
fn check(what: &str, id: &str, st: RvStatus, message: impl FnOnce() -> String) -> bool {
    if st == RV_OK {
        return true;
    }
    let m = message();
    assert!(st != RV_ERR_PANIC, "{id}: {what} panicked: {m}");
    assert!(
        !m.is_empty(),
        "{id}: {what} failed with status {st} and no message"
    );
    false
}

/// A tensor and the buffer behind it.
struct Owned {
    name: CString,
    tensor: RvTensor,
    _f32: Vec<f32>,
    _u8: Vec<u8>,
}

/// A value: mostly ordinary, sometimes NaN, infinite or huge.
fn value(r: &mut Stream) -> f32 {
    match r.below(40) {
        0 => f32::NAN,
        1 => f32::INFINITY,
        2 => -1e30,
        _ => (r.below(2001) as f32 - 1000.0) / 500.0,
    }
}

/// A stamp: mostly right, sometimes 0, too small, or larger (a newer host's struct).
fn stamp<T>(r: &mut Stream) -> u32 {
    let size = core::mem::size_of::<T>() as u32;
    match r.below(24) {
        0 => 0,
        1 => size / 2,
        2 => 3,
        _ => size,
    }
}

/// A tensor of `dims` (mostly), with one dimension or the rank or dtype sometimes wrong.
fn tensor(name: &str, dims: &[i64], r: &mut Stream) -> Owned {
    let mut shape = dims.to_vec();
    match r.below(8) {
        0 => {
            let i = r.below(shape.len());
            shape[i] = [0, -1, -7, 1, shape[i] + 1, i64::MIN][r.below(6)];
        }
        1 => {
            let rank = r.below(RV_MAX_RANK + 3);
            shape.resize(rank, 2);
        }
        _ => {}
    }
    let rank = shape.len() as u32;
    let mut fixed = [0i64; RV_MAX_RANK];
    for (f, &d) in fixed.iter_mut().zip(&shape) {
        *f = d;
    }
    // The buffer holds product(shape) elements; with a negative dimension (which must be
    // refused before anything is read) it is empty. (A huge dimension over a short buffer is a
    // host lying about its memory, which no plugin can detect: not tried.)
    let n = shape
        .iter()
        .take(RV_MAX_RANK)
        .try_fold(1i64, |a, &d| a.checked_mul(d))
        .unwrap_or(-1);
    let len = n.max(0) as usize;
    let dtype = match r.below(16) {
        0 => RV_DTYPE_U8,
        1 => 9,
        _ => RV_DTYPE_F32,
    };
    let mut f = vec![0f32; if dtype == RV_DTYPE_U8 { 0 } else { len }];
    for v in f.iter_mut() {
        *v = value(r);
    }
    let mut u = vec![0u8; if dtype == RV_DTYPE_U8 { len } else { 0 }];
    for v in u.iter_mut() {
        *v = r.word() as u8;
    }
    let data = if r.below(30) == 0 {
        core::ptr::null_mut()
    } else if dtype == RV_DTYPE_U8 {
        u.as_mut_ptr() as *mut c_void
    } else {
        f.as_mut_ptr() as *mut c_void
    };
    Owned {
        name: CString::new(name).unwrap(),
        tensor: RvTensor {
            struct_size: stamp::<RvTensor>(r),
            dtype,
            rank,
            device: if r.below(40) == 0 { 3 } else { RV_DEVICE_CPU },
            shape: fixed,
            data,
        },
        _f32: f,
        _u8: u,
    }
}

/// The explorer inputs' shapes (docs/plugins.md) for a batch of `b` × `t`.
fn input_dims(name: &str, d: &RvExplorerDims, k: i64, b: i64, t: i64) -> Vec<i64> {
    let last = match name {
        "feat" => d.feat_dim,
        "deter" => d.deter_dim,
        "stoch" | "post_logits" | "prior_logits" => d.stoch_dim,
        "embed" => d.embed_dim,
        "action" => d.action_dim,
        "obs" => d.obs_state_dim,
        "context" => k as u32,
        _ => return vec![b, t], // is_first, kl
    };
    vec![b, t, last as i64]
}

/// `names`, with one dropped, repeated or an unknown one added at times.
fn mangle(names: &[String], r: &mut Stream) -> Vec<String> {
    let mut names = names.to_vec();
    match r.below(6) {
        0 if !names.is_empty() => {
            names.remove(r.below(names.len()));
        }
        1 if !names.is_empty() => names.push(names[r.below(names.len())].clone()),
        2 => names.push("no_such_input".into()),
        _ => {}
    }
    names
}

/// A named tensor list for `inputs`: names dropped, repeated or unknown at times.
fn list(inputs: &[String], d: &RvExplorerDims, k: i64, r: &mut Stream) -> Vec<Owned> {
    let (b, t) = (1 + r.below(3) as i64, 1 + r.below(4) as i64);
    mangle(inputs, r)
        .iter()
        .map(|n| tensor(n, &input_dims(n, d, k, b, t), r))
        .collect()
}

/// `regress_context`'s inputs (docs/plugins.md) for a few steps, mangled as [`list`]'s.
fn regress_list(d: &RvExplorerDims, k: i64, r: &mut Stream) -> Vec<Owned> {
    let n = 1 + r.below(6) as i64;
    let names = ["feat", "reward", "log_lik"].map(String::from);
    mangle(&names, r)
        .iter()
        .map(|name| {
            let dims = match name.as_str() {
                "feat" => vec![n, d.feat_dim as i64],
                "log_lik" => vec![n, k],
                _ => vec![n],
            };
            tensor(name, &dims, r)
        })
        .collect()
}

/// Calls `f` with a list struct over `items` (its stamp, count and pointer sometimes wrong).
fn with_list<R>(items: &[Owned], r: &mut Stream, f: impl FnOnce(*const RvTensorList) -> R) -> R {
    let named: Vec<RvNamedTensor> = items
        .iter()
        .map(|o| RvNamedTensor {
            name: o.name.as_ptr(),
            tensor: o.tensor,
        })
        .collect();
    let (count, ptr) = match r.below(20) {
        0 => (named.len() as u32 + 1, core::ptr::null()), // NULL behind a count
        1 => (named.len().saturating_sub(1) as u32, named.as_ptr()), // one short
        _ => (named.len() as u32, named.as_ptr()),
    };
    let l = RvTensorList {
        struct_size: stamp::<RvTensorList>(r),
        count,
        items: ptr,
    };
    if r.below(50) == 0 {
        f(core::ptr::null())
    } else {
        f(&l)
    }
}

/// Each first-party explorer's config small enough for a debug build (tests/pretrain.rs).
const SMALL: &[(&str, &str)] = &[
    ("lbs", "layers = 2\nunits = 32"),
    ("icm", "hidden = 32"),
    ("p2e", "hidden = 32"),
    (
        "rnd",
        "mlp_layers = 2\nmlp_units = 32\nhead_units = [32]\nrep_dim = 8",
    ),
    ("diayn", "hidden = 32"),
    ("aps", "hidden = 32"),
];

/// The small config of `id`, mostly as it is, else with a value replaced by a bad one (0, −1,
/// NaN, a float or a string where an integer goes), an unknown key, or broken TOML. (Huge
/// sizes are not tried: a plugin's networks are as large as its config asks.)
fn explorer_config(id: &str, r: &mut Stream) -> String {
    let base = SMALL
        .iter()
        .find(|(n, _)| id.ends_with(&format!(".{n}")))
        .map_or("", |(_, c)| c);
    match r.below(10) {
        0 => format!("{base}\nno_such_key = 1"),
        1 => "units = [".into(),
        2 => "\u{1}\u{2}".into(),
        3 | 4 if !base.is_empty() => {
            let bad = ["0", "-1", "nan", "1e300", "3.5", "\"x\""][r.below(6)];
            let lines: Vec<&str> = base.lines().collect();
            let k = r.below(lines.len());
            lines
                .iter()
                .enumerate()
                .map(|(i, l)| {
                    if i == k {
                        format!("{} = {bad}", l.split('=').next().unwrap().trim())
                    } else {
                        l.to_string()
                    }
                })
                .collect::<Vec<_>>()
                .join("\n")
        }
        _ => base.to_string(),
    }
}

/// One explorer case: create (maybe with a broken config or dims), then 1–4 calls with
/// malformed inputs and outputs, then destroy.
fn explorer_case(p: &Raw, seed: u64) -> bool {
    let r = &mut Stream(seed);
    // SAFETY: an explorer descriptor's vtable.
    let vt = unsafe { &*(p.vtable as *const RvExplorerVtable) };
    let mut dims = RvExplorerDims {
        struct_size: stamp::<RvExplorerDims>(r),
        feat_dim: 12,
        deter_dim: 8,
        stoch_dim: 4,
        embed_dim: 16,
        action_dim: 2,
        seed,
        obs_channels: 0,
        obs_height: 0,
        obs_width: 0,
        obs_state_dim: 3,
        device: RV_DEVICE_CPU,
        device_ordinal: 0,
    };
    if r.below(8) == 0 {
        match r.below(3) {
            0 => dims.feat_dim = 0,
            1 => dims.action_dim = 0,
            _ => dims.feat_dim = dims.deter_dim, // disagrees with deter + stoch
        }
    }
    let config = CString::new(explorer_config(&p.id, r)).unwrap();
    let mut inst: *mut RvInstance = core::ptr::null_mut();
    let mut err = [0 as c_char; 256];
    let cap = [0, 1, 256][r.below(3).min(2)];
    // SAFETY: valid pointers; `err` has `cap` ≤ 256 bytes.
    let st = unsafe {
        (vt.create.unwrap())(
            &HOST,
            config.as_ptr(),
            &dims,
            &mut inst,
            err.as_mut_ptr(),
            cap,
        )
    };
    let created = check("create", &p.id, st, || {
        if cap <= 1 {
            "(no room for a message)".into()
        } else {
            // SAFETY: NUL-terminated within cap on error.
            unsafe { CStr::from_ptr(err.as_ptr()) }
                .to_string_lossy()
                .into_owned()
        }
    });
    if !created {
        assert!(
            inst.is_null(),
            "{}: a failed create wrote an instance",
            p.id
        );
        return false;
    }
    let last = |inst: *mut RvInstance| -> String {
        // SAFETY: a live instance; last_error is never NULL.
        unsafe { CStr::from_ptr((vt.last_error.unwrap())(inst)) }
            .to_string_lossy()
            .into_owned()
    };
    let k = match vt.context_dim {
        // SAFETY: a live instance.
        Some(f) => (unsafe { f(inst) }) as i64,
        None => 0,
    };
    let mut ok = true;
    for _ in 0..1 + r.below(4) {
        let call = r.below(6);
        let items = if call == 5 {
            regress_list(&dims, k, r)
        } else {
            list(&p.inputs, &dims, k, r)
        };
        let (b, t) = items
            .first()
            .map_or((1, 1), |o| (o.tensor.shape[0], o.tensor.shape[1]));
        // Every random choice of the call is made before the list borrows the stream.
        let cap = r.below(9) as u32;
        let mut room = vec![
            RvMetric {
                name: [0; RV_METRIC_NAME_LEN],
                value: 0.0
            };
            cap as usize
        ];
        let mut m = RvMetrics {
            struct_size: stamp::<RvMetrics>(r),
            capacity: cap,
            count: 0,
            items: if cap > 0 && r.below(15) == 0 {
                core::ptr::null_mut()
            } else {
                room.as_mut_ptr()
            },
        };
        let out = if call == 5 {
            tensor("context", &[k], r)
        } else {
            tensor("reward", &[b.clamp(0, 4), t.clamp(0, 5)], r)
        };
        let score = if call < 4 {
            vt.reward.or(vt.relabel)
        } else {
            vt.relabel.or(vt.reward)
        };
        let st = with_list(&items, r, |l| match (call, score) {
            // SAFETY: every pointer is valid for what its struct says, or NULL.
            (0 | 1, _) => unsafe { (vt.train.unwrap())(inst, l, &mut m) },
            // SAFETY: as above.
            (5, _) => vt
                .regress_context
                .map_or(RV_OK, |f| unsafe { f(inst, l, &out.tensor) }),
            // SAFETY: as above.
            (_, Some(f)) => unsafe { f(inst, l, &out.tensor) },
            (_, None) => RV_OK,
        });
        assert!(
            m.count <= cap,
            "{}: wrote {} metrics into {cap}",
            p.id,
            m.count
        );
        ok &= check("a call", &p.id, st, || last(inst));
    }
    // SAFETY: a live instance, destroyed once.
    unsafe { (vt.destroy.unwrap())(inst) };
    ok
}

/// One env case: create (maybe with a broken config), then resets and steps with malformed
/// observation structs, actions and results.
fn env_case(p: &Raw, seed: u64) -> bool {
    let r = &mut Stream(seed);
    // SAFETY: an env descriptor's vtable.
    let vt = unsafe { &*(p.vtable as *const RvEnvVtable) };
    let task = if p.id.contains("dmc") {
        ["task = \"walker_stand\"", "task = \"quadruped_walk\""][r.below(2)]
    } else {
        ""
    };
    let extra = [
        "",
        "",
        "seed = 3",
        "obs = \"pixels\"",
        "image_size = 0",
        "image_size = 100000",
        "action_repeat = 0",
        "task = \"no_such_task\"",
        "seed = -1",
        "obs = \"both\"",
    ][r.below(10)];
    let config = CString::new(format!("{task}\n{extra}")).unwrap();
    let mut inst: *mut RvInstance = core::ptr::null_mut();
    let mut err = [0 as c_char; 256];
    // SAFETY: valid pointers.
    let st =
        unsafe { (vt.create.unwrap())(&HOST, config.as_ptr(), &mut inst, err.as_mut_ptr(), 256) };
    let created = check("create", &p.id, st, || {
        // SAFETY: NUL-terminated on error.
        unsafe { CStr::from_ptr(err.as_ptr()) }
            .to_string_lossy()
            .into_owned()
    });
    if !created {
        return false;
    }
    let last = |inst: *mut RvInstance| -> String {
        // SAFETY: a live instance.
        unsafe { CStr::from_ptr((vt.last_error.unwrap())(inst)) }
            .to_string_lossy()
            .into_owned()
    };
    let mut spec = RvEnvSpec {
        struct_size: core::mem::size_of::<RvEnvSpec>() as u32,
        action_dim: 0,
        obs_height: 0,
        obs_width: 0,
        obs_channels: 0,
        state_dim: 0,
        action_repeat: 0,
        max_steps: 0,
        flags: 0,
    };
    // SAFETY: a live instance and a writable spec.
    let st = unsafe { (vt.spec.unwrap())(inst, &mut spec) };
    assert!(
        check("spec", &p.id, st, || last(inst)),
        "{}: spec failed",
        p.id
    );
    let mut pixels = vec![0u8; (spec.obs_height * spec.obs_width * spec.obs_channels) as usize];
    let mut state = vec![0f32; spec.state_dim as usize];
    let mut ok = true;
    for i in 0..2 + r.below(6) {
        let obs = RvObs {
            struct_size: stamp::<RvObs>(r),
            pixels: if pixels.is_empty() || r.below(10) == 0 {
                core::ptr::null_mut()
            } else {
                pixels.as_mut_ptr()
            },
            state: if state.is_empty() || r.below(10) == 0 {
                core::ptr::null_mut()
            } else {
                state.as_mut_ptr()
            },
        };
        let st = if i == 0 || r.below(8) == 0 {
            // SAFETY: the buffers hold what the spec says, or are NULL.
            unsafe { (vt.reset.unwrap())(inst, &obs) }
        } else {
            let n = spec.action_dim as usize;
            let len = match r.below(10) {
                0 => n + 1,
                1 => n.saturating_sub(1),
                _ => n,
            };
            let action: Vec<f32> = (0..len.max(n + 1))
                .map(|_| value(r).clamp(-3.0, 3.0))
                .collect();
            let mut res = RvStepResult {
                struct_size: stamp::<RvStepResult>(r),
                ..Default::default()
            };
            let ap = if r.below(30) == 0 {
                core::ptr::null()
            } else {
                action.as_ptr()
            };
            // SAFETY: `action` holds at least `len` floats; the rest as for reset.
            unsafe { (vt.step.unwrap())(inst, ap, len as u32, &obs, &mut res) }
        };
        ok &= check("reset/step", &p.id, st, || last(inst));
    }
    // SAFETY: a live instance, destroyed once.
    unsafe { (vt.destroy.unwrap())(inst) };
    ok
}

#[test]
fn explorer_and_env_abis_refuse_malformed_structs_without_panicking() {
    let explorers = plugins("reverie_explorer_", RV_KIND_EXPLORER);
    let mut i = 0usize;
    fuzz("explorer ABI", |seed| {
        i += 1;
        explorer_case(&explorers[i % explorers.len()], seed)
    });
    let mut envs = plugins("reverie_env_pointmass", RV_KIND_ENV);
    envs.extend(plugins("reverie_env_dmc", RV_KIND_ENV));
    let mut j = 0usize;
    fuzz("env ABI", |seed| {
        j += 1;
        env_case(&envs[j % envs.len()], seed)
    });
}
