use super::{Kind, Manifest, PluginError};
use core::ffi::{c_char, CStr};
use reverie_sdk::*;
use std::path::{Path, PathBuf};

/// A plugin as its library describes it, copied out of the descriptor and validated.
#[derive(Debug, Clone)]
pub struct Descriptor {
    /// Reverse-DNS id.
    pub id: String,
    /// Semantic version.
    pub version: String,
    /// Short name.
    pub name: String,
    /// One-line description.
    pub description: String,
    /// Kind.
    pub kind: Kind,
    /// `RV_CAP_*` bits.
    pub flags: u64,
    /// Declared input tensor names.
    pub inputs: Vec<String>,
    /// The library it came from.
    pub library: PathBuf,
    pub(crate) vtable: Vtable,
}

/// The kind-specific vtable of a validated descriptor, copied out of the library (the functions
/// it points to stay valid: libraries are never unloaded). Fields appended to ABI 1 that the
/// plugin's `struct_size` does not cover are NULL in the copy.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Vtable {
    Explorer(RvExplorerVtable),
    Planner(RvPlannerVtable),
    Env(RvEnvVtable),
}

/// A loaded plugin library: its path, SDK canary and validated descriptors.
#[derive(Debug, Clone)]
pub struct Library {
    /// Where it was loaded from.
    pub path: PathBuf,
    /// The SDK/header version string it reports.
    pub sdk_version: String,
    /// Its plugins.
    pub plugins: Vec<Descriptor>,
}

/// # Safety
/// `p` must be NULL or a NUL-terminated string valid for the life of the process.
unsafe fn string(p: *const c_char, what: &str) -> Result<String, String> {
    if p.is_null() {
        return Err(format!("{what} is NULL"));
    }
    // SAFETY: non-NULL and NUL-terminated (the caller).
    unsafe { CStr::from_ptr(p) }
        .to_str()
        .map(str::to_owned)
        .map_err(|_| format!("{what} is not UTF-8"))
}

fn is_semver(v: &str) -> bool {
    let core = v.split(['-', '+']).next().unwrap_or("");
    let parts: Vec<&str> = core.split('.').collect();
    parts.len() == 3
        && parts
            .iter()
            .all(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()))
}

fn is_reverse_dns(id: &str) -> bool {
    let labels: Vec<&str> = id.split('.').collect();
    labels.len() >= 3
        && labels.iter().all(|l| {
            !l.is_empty()
                && l.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        })
}

/// A copy of the vtable at `p` as a `T`, once its leading `struct_size` (read alone, through a
/// `u32`, so a short vtable is never viewed as a whole `T`) covers ABI 1's first `min` bytes;
/// the bytes past `struct_size` (fields appended since) stay zero, i.e. NULL.
///
/// # Safety
/// `p` must point to a plugin vtable (every one starts with its `u32` struct_size) of
/// `struct_size` bytes, and `T` must be a vtable struct: a `u32` and optional function pointers,
/// for which all-zero bytes are valid.
unsafe fn sized_vtable<T: Copy>(p: *const core::ffi::c_void, min: usize) -> Result<T, String> {
    // SAFETY: a vtable starts with its u32 struct_size (the caller).
    let size = unsafe { *(p as *const u32) } as usize;
    if size < min {
        return Err(format!(
            "vtable struct_size {size} is smaller than ABI {RV_ABI_VERSION}'s {min}"
        ));
    }
    let mut v = core::mem::MaybeUninit::<T>::zeroed();
    // SAFETY: the plugin's vtable holds `size` bytes (the caller); at most size_of::<T>() are
    // copied into the zeroed `v`, which is then a valid `T` (the caller's field types).
    unsafe {
        core::ptr::copy_nonoverlapping(
            p as *const u8,
            v.as_mut_ptr() as *mut u8,
            size.min(core::mem::size_of::<T>()),
        );
        Ok(v.assume_init())
    }
}

/// Checks that required functions are present and that every capability flag matches a present
/// optional function.
fn check_vtable(
    required: &[(&str, bool)],
    caps: &[(u64, &str, bool)],
    flags: u64,
) -> Result<(), String> {
    if let Some((name, _)) = required.iter().find(|(_, present)| !present) {
        return Err(format!("required function `{name}` is NULL"));
    }
    for &(bit, name, present) in caps {
        if (flags & bit != 0) != present {
            return Err(if present {
                format!("`{name}` is implemented but its capability flag is not set")
            } else {
                format!("the capability flag for `{name}` is set but the function is NULL")
            });
        }
    }
    Ok(())
}

/// # Safety
/// `d` must come from a loaded library's entry: its strings NUL-terminated, `inputs` holding
/// `input_count` of them, and `vtable` the vtable of its kind, all valid for the process.
unsafe fn descriptor(d: &RvDescriptor, path: &Path) -> Result<Descriptor, PluginError> {
    let bad = |id: Option<&str>, reason: String| PluginError::Descriptor {
        path: path.into(),
        id: id.map(str::to_owned),
        reason,
    };
    if (d.struct_size as usize) < core::mem::size_of::<RvDescriptor>() {
        return Err(bad(
            None,
            format!(
                "struct_size {} is smaller than ABI 1's {}",
                d.struct_size,
                core::mem::size_of::<RvDescriptor>()
            ),
        ));
    }
    // SAFETY (the four strings): NULL or NUL-terminated, valid for the process (the caller).
    let id = unsafe { string(d.id, "id") }.map_err(|r| bad(None, r))?;
    let idr = Some(id.as_str());
    if !is_reverse_dns(&id) {
        return Err(bad(
            idr,
            "the id must be reverse-DNS, like `org.example.explorer.name`".into(),
        ));
    }
    let version = unsafe { string(d.version, "version") }.map_err(|r| bad(idr, r))?;
    if !is_semver(&version) {
        return Err(bad(
            idr,
            format!("version `{version}` is not semantic (MAJOR.MINOR.PATCH)"),
        ));
    }
    let name = unsafe { string(d.name, "name") }.map_err(|r| bad(idr, r))?;
    let description = unsafe { string(d.description, "description") }.map_err(|r| bad(idr, r))?;
    let kind = Kind::from_code(d.kind).ok_or_else(|| {
        bad(
            idr,
            format!(
                "unknown kind {} (explorer = 1, planner = 2, env = 3)",
                d.kind
            ),
        )
    })?;
    if d.input_count > 0 && d.inputs.is_null() {
        return Err(bad(idr, "inputs is NULL but input_count > 0".into()));
    }
    let mut inputs = Vec::with_capacity(d.input_count as usize);
    for i in 0..d.input_count as usize {
        // SAFETY: `inputs` holds `input_count` strings (the caller).
        let name = unsafe { string(*d.inputs.add(i), "an input name") };
        inputs.push(name.map_err(|r| bad(idr, r))?);
    }
    if d.vtable.is_null() {
        return Err(bad(idr, "vtable is NULL".into()));
    }
    let f = d.flags;
    let vtable = match kind {
        Kind::Explorer => {
            // SAFETY: the vtable of its kind, valid for the process (the caller).
            // `regress_context` was appended to ABI 1.
            let min = core::mem::offset_of!(RvExplorerVtable, regress_context);
            let v = unsafe { sized_vtable::<RvExplorerVtable>(d.vtable, min) }
                .map_err(|r| bad(idr, r))?;
            check_vtable(
                &[
                    ("create", v.create.is_some()),
                    ("destroy", v.destroy.is_some()),
                    ("last_error", v.last_error.is_some()),
                    ("train", v.train.is_some()),
                ],
                &[
                    (RV_CAP_RELABEL, "relabel", v.relabel.is_some()),
                    (RV_CAP_REWARD, "reward", v.reward.is_some()),
                    (RV_CAP_REWARD_VJP, "reward_vjp", v.reward_vjp.is_some()),
                    (RV_CAP_CONTEXT, "context_dim", v.context_dim.is_some()),
                    (RV_CAP_CONTEXT, "sample_context", v.sample_context.is_some()),
                    (RV_CAP_STATE, "save", v.save.is_some()),
                    (RV_CAP_STATE, "load", v.load.is_some()),
                    (
                        RV_CAP_REGRESS_CONTEXT,
                        "regress_context",
                        v.regress_context.is_some(),
                    ),
                ],
                f,
            )
            .map_err(|r| bad(idr, r))?;
            if f & RV_CAP_REGRESS_CONTEXT != 0 && f & RV_CAP_CONTEXT == 0 {
                return Err(bad(
                    idr,
                    "RV_CAP_REGRESS_CONTEXT needs RV_CAP_CONTEXT (it chooses a context)".into(),
                ));
            }
            if f & RV_CAP_REWARD_VJP != 0 && f & RV_CAP_REWARD == 0 {
                return Err(bad(idr, "reward_vjp needs reward".into()));
            }
            if f & RV_CAP_SUCCESSOR_FEATURES != 0 && f & RV_CAP_CONTEXT == 0 {
                return Err(bad(
                    idr,
                    "RV_CAP_SUCCESSOR_FEATURES needs RV_CAP_CONTEXT (the features are per context dimension)"
                        .into(),
                ));
            }
            Vtable::Explorer(v)
        }
        Kind::Planner => {
            // SAFETY: the vtable of its kind, valid for the process (the caller).
            let min = core::mem::size_of::<RvPlannerVtable>();
            let v = unsafe { sized_vtable::<RvPlannerVtable>(d.vtable, min) }
                .map_err(|r| bad(idr, r))?;
            check_vtable(
                &[
                    ("create", v.create.is_some()),
                    ("destroy", v.destroy.is_some()),
                    ("last_error", v.last_error.is_some()),
                    ("reset", v.reset.is_some()),
                    ("plan", v.plan.is_some()),
                ],
                &[
                    (RV_CAP_STATE, "save", v.save.is_some()),
                    (RV_CAP_STATE, "load", v.load.is_some()),
                ],
                f,
            )
            .map_err(|r| bad(idr, r))?;
            Vtable::Planner(v)
        }
        Kind::Env => {
            // SAFETY: the vtable of its kind, valid for the process (the caller).
            let min = core::mem::size_of::<RvEnvVtable>();
            let v =
                unsafe { sized_vtable::<RvEnvVtable>(d.vtable, min) }.map_err(|r| bad(idr, r))?;
            check_vtable(
                &[
                    ("create", v.create.is_some()),
                    ("destroy", v.destroy.is_some()),
                    ("last_error", v.last_error.is_some()),
                    ("spec", v.spec.is_some()),
                    ("reset", v.reset.is_some()),
                    ("step", v.step.is_some()),
                ],
                &[
                    (RV_CAP_STATE, "save", v.save.is_some()),
                    (RV_CAP_STATE, "load", v.load.is_some()),
                ],
                f,
            )
            .map_err(|r| bad(idr, r))?;
            Vtable::Env(v)
        }
    };
    Ok(Descriptor {
        id,
        version,
        name,
        description,
        kind,
        flags: f,
        inputs,
        library: path.into(),
        vtable,
    })
}

impl Library {
    /// Loads the library at `path`, performs the ABI handshake and validates every descriptor, and
    /// the manifest beside it when there is one. The library stays loaded for the life of the
    /// process (unloading is unsound with Rust thread-locals and never done).
    pub fn load(path: &Path) -> Result<Self, PluginError> {
        // SAFETY: loading runs the library's initialisers; that is the contract of a plugin.
        let lib = unsafe { libloading::Library::new(path) }.map_err(|e| PluginError::Load {
            path: path.into(),
            reason: e.to_string(),
        })?;
        let lib: &'static libloading::Library = Box::leak(Box::new(lib));
        // SAFETY: the symbol's type is fixed by the ABI.
        let entry_fn = unsafe { lib.get::<RvPluginEntryFn>(RV_ENTRY_SYMBOL.as_bytes()) }
            .map_err(|_| PluginError::NoEntry { path: path.into() })?;
        let mut plugin_abi = 0u32;
        // SAFETY: the entry function is [any-thread] and takes a writable u32.
        let entry = unsafe { entry_fn(RV_ABI_VERSION, &mut plugin_abi) };
        // SAFETY: a non-NULL entry is valid for the life of the process.
        let entry = match unsafe { entry.as_ref() } {
            Some(e) if e.abi_version == RV_ABI_VERSION => e,
            Some(e) => {
                return Err(PluginError::AbiVersion {
                    path: path.into(),
                    plugin: e.abi_version,
                    host: RV_ABI_VERSION,
                })
            }
            None => {
                return Err(PluginError::AbiVersion {
                    path: path.into(),
                    plugin: plugin_abi,
                    host: RV_ABI_VERSION,
                })
            }
        };
        let bad = |reason: String| PluginError::Descriptor {
            path: path.into(),
            id: None,
            reason,
        };
        if (entry.struct_size as usize) < core::mem::size_of::<RvPluginEntry>() {
            return Err(bad(format!(
                "entry struct_size {} is too small",
                entry.struct_size
            )));
        }
        if entry.plugin_count > 0 && entry.plugins.is_null() {
            return Err(bad("entry lists plugins but `plugins` is NULL".into()));
        }
        // SAFETY: as above; the string is optional.
        let sdk_version = unsafe { string(entry.sdk_version, "sdk_version") }
            .unwrap_or_else(|_| "unknown".into());
        let mut plugins: Vec<Descriptor> = Vec::with_capacity(entry.plugin_count as usize);
        for i in 0..entry.plugin_count as usize {
            // SAFETY: `plugins` has `plugin_count` entries.
            let d = unsafe { descriptor(&*entry.plugins.add(i), path)? };
            if plugins.iter().any(|p| p.id == d.id) {
                return Err(PluginError::DuplicateId {
                    id: d.id,
                    first: path.into(),
                    second: path.into(),
                });
            }
            plugins.push(d);
        }
        let library = Self {
            path: path.into(),
            sdk_version,
            plugins,
        };
        let manifest_path = Manifest::path_for_library(path);
        if manifest_path.exists() {
            library.check_manifest(&Manifest::read(&manifest_path)?, &manifest_path)?;
        }
        Ok(library)
    }

    /// Checks that a manifest declares exactly what the library describes.
    pub fn check_manifest(&self, m: &Manifest, manifest_path: &Path) -> Result<(), PluginError> {
        let bad = |reason: String| PluginError::Manifest {
            path: manifest_path.into(),
            reason,
        };
        if m.abi_version != RV_ABI_VERSION {
            return Err(bad(format!(
                "declares ABI {} but the library serves ABI {RV_ABI_VERSION}",
                m.abi_version
            )));
        }
        for p in &self.plugins {
            match m.plugins.iter().find(|mp| mp.id == p.id) {
                None => {
                    return Err(bad(format!(
                        "does not declare `{}`, which the library provides",
                        p.id
                    )))
                }
                Some(mp) if mp.kind != p.kind || mp.version != p.version => {
                    return Err(bad(format!(
                        "declares `{}` as {} {} but the library says {} {}",
                        p.id, mp.kind, mp.version, p.kind, p.version
                    )))
                }
                Some(_) => {}
            }
        }
        if let Some(extra) = m
            .plugins
            .iter()
            .find(|mp| !self.plugins.iter().any(|p| p.id == mp.id))
        {
            return Err(bad(format!(
                "declares `{}`, which the library does not provide",
                extra.id
            )));
        }
        Ok(())
    }
}
