//! # reverie-capi
//!
//! The C embedding API of the step API ([`reverie::Agent`]): `libreverie_c.so` and
//! `libreverie_c.a` behind `sdk/include/reverie_agent.h`, which cbindgen generates from this file
//! (so each doc comment below is the header's: what, return, ownership, thread rule).
//!
//! Agents live in one global handle table (rows of `TableRow`). A handle is
//! `(generation << 32) | index`; closing bumps the row's generation, so a stale or made-up handle is an error, never a dangling
//! pointer. Each agent sits behind its own mutex, taken with `try_lock`: an overlapping call
//! returns `RV_ERR_BUSY`. What never changes after open (spec, bounds, ids) sits beside the mutex
//! and is read without it. Every entry point runs inside `catch_unwind`; a panic poisons the agent.
//
// The safety contract of every `unsafe extern "C"` function is the header's (pointers valid for the
// lengths passed, strings NUL-terminated), stated once at its top instead of on each function.
#![allow(clippy::missing_safety_doc)]
#![deny(unsafe_op_in_unsafe_fn)]

use std::any::Any;
use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, TryLockError};

use reverie::model::ObsSpace;
use reverie::{Agent, AgentError, AgentErrorKind, AgentOptions, AgentState, Observation};
use reverie_sdk::abi::{
    RvStatus, RV_ERR_CONFIG, RV_ERR_INTERNAL, RV_ERR_INVALID_ARGUMENT, RV_ERR_IO,
    RV_ERR_NON_FINITE, RV_ERR_PANIC, RV_ERR_STATE, RV_OK,
};

/// An open agent: a generation-checked handle, `(generation << 32) | index`; 0 is never valid.
pub type RvAgentHandle = u64;

/// Another call on the same agent was in progress (calls on one agent must be serialised);
/// nothing was done. Its message is the calling thread's: `rv_agent_last_error(0)`.
pub const RV_ERR_BUSY: RvStatus = 100;
/// A caller buffer is too small; the message (and `out_len` where there is one) gives the size.
pub const RV_ERR_BUFFER_TOO_SMALL: RvStatus = 101;

/// `rv_agent_spec_t.obs_kind`: the agent observes HWC u8 frames of `height * width * channels`.
pub const RV_AGENT_OBS_PIXELS: u32 = 1;
/// `rv_agent_spec_t.obs_kind`: the agent observes a state vector of `state_dim` floats.
pub const RV_AGENT_OBS_STATE: u32 = 2;

/// How to open an agent. Fill it with `rv_agent_options_default`, then change fields.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvAgentOptions {
    /// `sizeof(rv_agent_options_t)`.
    pub struct_size: u32,
    /// Environments one agent serves (>= 1); `rv_agent_step_batch` takes this many observations.
    pub batch: u32,
    /// "actor", "dyna_mpc", "mppi" or a planner plugin id; NULL: the checkpoint's fine-tuning
    /// planner, else actor. Read during `rv_agent_open` only.
    pub planner: *const c_char,
    /// TOML config of the planner plugin; NULL: its defaults.
    pub planner_config: *const c_char,
    /// Seed of the agent's own randomness (sampled actions, planners).
    pub seed: u64,
    /// Compute threads: 0 uses the process-wide pool, n gives the agent its own pool of n.
    pub threads: u32,
    /// 1: sample actions as in training; 0: the deterministic evaluation action.
    pub explore: u32,
    /// Anytime planning budget per step, in milliseconds; 0: none.
    pub budget_ms: f64,
    /// Plugin folders, ':'-separated, searched before REVERIE_PLUGIN_PATH; NULL: none.
    pub plugin_path: *const c_char,
    /// Where the networks run: "cpu", "cuda" or "cuda:N" (a libreverie_c built with the `cuda`
    /// feature); NULL: the CPU. Appended to the first layout, whose 56-byte struct is still
    /// taken (read with `device` NULL).
    pub device: *const c_char,
}

/// One step's observations, caller-owned, read during the call only. Give the part the agent's
/// spec names (`obs_kind`); the other may be NULL and is ignored.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvAgentObs {
    /// `sizeof(rv_agent_obs_t)`.
    pub struct_size: u32,
    /// HWC u8 frames, one per environment, back to back.
    pub pixels: *const u8,
    /// Bytes at `pixels`.
    pub pixels_len: usize,
    /// State vectors, one per environment, back to back.
    pub state: *const f32,
    /// Floats at `state`.
    pub state_len: usize,
}

/// What an agent takes and gives; fixed for the life of the agent.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvAgentSpec {
    /// `sizeof(rv_agent_spec_t)`, set by the caller.
    pub struct_size: u32,
    /// `RV_AGENT_OBS_PIXELS` or `RV_AGENT_OBS_STATE`.
    pub obs_kind: u32,
    /// Frame height (0 for a state agent).
    pub height: u32,
    /// Frame width (0 for a state agent).
    pub width: u32,
    /// Frame channels (0 for a state agent).
    pub channels: u32,
    /// State vector size (0 for a pixel agent).
    pub state_dim: u32,
    /// Action size A per environment.
    pub action_dim: u32,
    /// Environments per step (`options.batch`).
    pub batch: u32,
    /// Env frames the checkpoint was trained for.
    pub frames: u64,
}

/// `sizeof(rv_agent_options_t)` in the first layout, before `device` was appended.
const OPTIONS_V1_SIZE: usize = 56;

/// Layouts frozen in version 1, with `device` appended to the options since (tests/c/
/// agent_bad_input.c checks the C compiler's against them).
mod layout {
    use super::{RvAgentObs, RvAgentOptions, RvAgentSpec, OPTIONS_V1_SIZE};
    use core::mem::{offset_of, size_of};
    const _: () = assert!(size_of::<RvAgentOptions>() == 64);
    const _: () = assert!(offset_of!(RvAgentOptions, budget_ms) == 40);
    const _: () = assert!(offset_of!(RvAgentOptions, plugin_path) == 48);
    const _: () = assert!(offset_of!(RvAgentOptions, device) == OPTIONS_V1_SIZE);
    const _: () = assert!(size_of::<RvAgentObs>() == 40);
    const _: () = assert!(offset_of!(RvAgentObs, state_len) == 32);
    const _: () = assert!(size_of::<RvAgentSpec>() == 40);
    const _: () = assert!(offset_of!(RvAgentSpec, frames) == 32);
}

/// A failed call: its status and message.
struct Failure {
    status: RvStatus,
    message: String,
}

impl Failure {
    fn new(status: RvStatus, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }

    fn invalid(message: impl Into<String>) -> Self {
        Self::new(RV_ERR_INVALID_ARGUMENT, message)
    }
}

/// The status of a step API error. A planner plugin's failure is a configuration problem when
/// the agent opens (unknown id, bad config) and an internal one in a step.
impl From<AgentError> for Failure {
    fn from(e: AgentError) -> Self {
        let status = match e.kind {
            AgentErrorKind::Checkpoint => RV_ERR_IO,
            AgentErrorKind::Observation | AgentErrorKind::Argument => RV_ERR_INVALID_ARGUMENT,
            AgentErrorKind::NonFinite => RV_ERR_NON_FINITE,
            AgentErrorKind::State => RV_ERR_STATE,
            AgentErrorKind::Plugin | AgentErrorKind::Internal => RV_ERR_INTERNAL,
        };
        Self::new(status, e.message)
    }
}

fn open_failure(e: AgentError) -> Failure {
    match e.kind {
        AgentErrorKind::Plugin => Failure::new(RV_ERR_CONFIG, e.message),
        _ => e.into(),
    }
}

/// One open agent: the mutable part behind its lock, the fixed part beside it.
struct Entry {
    cell: Mutex<Cell>,
    /// The message of the last failed call on this agent.
    error: Mutex<String>,
    spec: RvAgentSpec,
    obs: ObsSpace,
    low: Vec<f32>,
    high: Vec<f32>,
    env_id: CString,
    env_config: CString,
    planner_id: CString,
}

struct Cell {
    /// None once closed (a call that looked the handle up just before the close finds this).
    agent: Option<Agent>,
    /// The panic message, once a call panicked.
    poisoned: Option<String>,
}

/// One row of the handle table (not an environment slot of a batch agent, which the step API's
/// `slot` arguments mean): the generation its next handle carries and the agent, while open.
struct TableRow {
    generation: u32,
    entry: Option<Arc<Entry>>,
}

struct Table {
    rows: Vec<TableRow>,
    free: Vec<u32>,
}

static TABLE: Mutex<Table> = Mutex::new(Table {
    rows: Vec::new(),
    free: Vec::new(),
});

thread_local! {
    /// This thread's last failure of any call.
    static THREAD_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
    /// What `rv_agent_last_error` last returned on this thread.
    static RETURNED: RefCell<CString> = RefCell::new(CString::default());
}

/// The table stays consistent through a panic (each change is one assignment), so a poisoned
/// lock is taken as is.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Table {
    fn insert(&mut self, entry: Arc<Entry>) -> Result<RvAgentHandle, Failure> {
        let index = match self.free.pop() {
            Some(i) => i,
            None => {
                let i = u32::try_from(self.rows.len()).map_err(|_| {
                    Failure::new(RV_ERR_INTERNAL, "rv_agent_open: 2^32 agents open")
                })?;
                self.rows.push(TableRow {
                    generation: 1,
                    entry: None,
                });
                i
            }
        };
        let row = &mut self.rows[index as usize];
        row.entry = Some(entry);
        Ok(u64::from(row.generation) << 32 | u64::from(index))
    }

    /// The row index of a live handle, or the reason it is not one.
    fn index(&self, func: &str, h: RvAgentHandle) -> Result<usize, Failure> {
        let (generation, index) = ((h >> 32) as u32, (h & 0xffff_ffff) as usize);
        match self.rows.get(index) {
            Some(s) if generation != 0 && s.generation == generation && s.entry.is_some() => {
                Ok(index)
            }
            Some(s) if generation != 0 && generation <= s.generation => Err(Failure::invalid(
                format!("{func}: agent {h} was closed; open it again with rv_agent_open"),
            )),
            _ if h == 0 => Err(Failure::invalid(format!(
                "{func}: agent 0 is never a valid handle (did rv_agent_open fail?)"
            ))),
            _ => Err(Failure::invalid(format!(
                "{func}: {h} is not a handle returned by rv_agent_open"
            ))),
        }
    }

    fn get(&self, func: &str, h: RvAgentHandle) -> Result<Arc<Entry>, Failure> {
        let i = self.index(func, h)?;
        Ok(Arc::clone(
            self.rows[i]
                .entry
                .as_ref()
                .expect("index() checked the entry"),
        ))
    }

    /// Frees the row of a live handle; a row whose generation would wrap is retired instead.
    fn remove(&mut self, index: usize) {
        let row = &mut self.rows[index];
        row.entry = None;
        if row.generation < u32::MAX {
            row.generation += 1;
            self.free.push(index as u32);
        }
    }
}

fn to_cstring(s: &str) -> CString {
    CString::new(s.replace('\0', "\\0")).unwrap_or_default()
}

/// Records a failure as this thread's last error and, with an agent, as the agent's.
fn record(entry: Option<&Entry>, f: Failure) -> RvStatus {
    if let Some(e) = entry {
        lock(&e.error).clone_from(&f.message);
    }
    // At thread teardown the thread-local may be gone; the status still tells the caller.
    let _ = THREAD_ERROR.try_with(|t| *t.borrow_mut() = f.message);
    f.status
}

fn panicked(func: &str, p: &(dyn Any + Send)) -> Failure {
    Failure::new(
        RV_ERR_PANIC,
        format!(
            "{func}: reverie panicked: {}",
            reverie_sdk::author::panic_message(p)
        ),
    )
}

/// Runs `body` on the agent behind `h` under its lock: the statuses, messages and poisoning the
/// header promises.
fn call(
    func: &'static str,
    h: RvAgentHandle,
    body: impl FnOnce(&Entry, &mut Agent) -> Result<(), Failure>,
) -> RvStatus {
    let outcome = catch_unwind(AssertUnwindSafe(|| {
        let entry = lock(&TABLE).get(func, h).map_err(|f| (None, f))?;
        let mut cell = match entry.cell.try_lock() {
            Ok(c) => c,
            Err(TryLockError::WouldBlock) => {
                return Err((
                    None,
                    Failure::new(
                        RV_ERR_BUSY,
                        format!(
                            "{func}: another thread is inside a call on agent {h}; calls on one \
                             agent must be serialised"
                        ),
                    ),
                ))
            }
            Err(TryLockError::Poisoned(p)) => p.into_inner(),
        };
        let Cell { agent, poisoned } = &mut *cell;
        let result = if let Some(why) = poisoned {
            Err(Failure::new(
                RV_ERR_PANIC,
                format!(
                    "{func}: agent {h} panicked in an earlier call ({why}); close it with \
                     rv_agent_close and open it again"
                ),
            ))
        } else if let Some(agent) = agent.as_mut() {
            match catch_unwind(AssertUnwindSafe(|| body(&entry, agent))) {
                Ok(r) => r,
                Err(p) => {
                    let f = panicked(func, &*p);
                    *poisoned = Some(f.message.clone());
                    Err(Failure::new(
                        RV_ERR_PANIC,
                        format!("{}; agent {h} is poisoned: close it", f.message),
                    ))
                }
            }
        } else {
            Err(Failure::invalid(format!(
                "{func}: agent {h} was closed; open it again with rv_agent_open"
            )))
        };
        drop(cell);
        result.map_err(|f| (Some(entry), f))
    }));
    match outcome {
        Ok(Ok(())) => RV_OK,
        Ok(Err((entry, f))) => record(entry.as_deref(), f),
        Err(p) => record(None, panicked(func, &*p)),
    }
}

/// Runs `body` on the fixed part of the agent behind `h`, without its lock ([any-thread] calls).
fn call_fixed(
    func: &'static str,
    h: RvAgentHandle,
    body: impl FnOnce(&Entry) -> Result<(), Failure>,
) -> RvStatus {
    let outcome = catch_unwind(AssertUnwindSafe(|| {
        let entry = lock(&TABLE).get(func, h).map_err(|f| (None, f))?;
        body(&entry).map_err(|f| (Some(entry), f))
    }));
    match outcome {
        Ok(Ok(())) => RV_OK,
        Ok(Err((entry, f))) => record(entry.as_deref(), f),
        Err(p) => record(None, panicked(func, &*p)),
    }
}

/// A NUL-terminated UTF-8 argument; NULL gives None.
unsafe fn c_str<'a>(p: *const c_char, func: &str, what: &str) -> Result<Option<&'a str>, Failure> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: non-NULL, and the header requires strings to be NUL-terminated.
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str()
        .map(Some)
        .map_err(|_| Failure::invalid(format!("{func}: {what} is not UTF-8")))
}

/// Reads a size-stamped input struct once its stamp says the caller's struct is this one.
unsafe fn read_stamped<T: Copy>(p: *const T, func: &str, what: &str) -> Result<T, Failure> {
    if p.is_null() {
        return Err(Failure::invalid(format!("{func}: {what} is NULL")));
    }
    // SAFETY: every stamped struct begins with its u32 `struct_size`; p is non-NULL.
    let size = unsafe { p.cast::<u32>().read_unaligned() } as usize;
    check_stamp::<T>(size, func, what)?;
    // SAFETY: the stamp says the caller's struct is this layout, of this size.
    Ok(unsafe { p.read_unaligned() })
}

fn check_stamp<T>(size: usize, func: &str, what: &str) -> Result<(), Failure> {
    let ours = core::mem::size_of::<T>();
    if size == ours {
        return Ok(());
    }
    Err(Failure::invalid(format!(
        "{func}: {what}->struct_size is {size}, this library's is {ours}: set it with sizeof \
         and build against the reverie_agent.h of this libreverie_c"
    )))
}

/// A caller float buffer of `capacity` elements, after the NULL, alignment and size checks.
unsafe fn out_floats<'a>(
    p: *mut f32,
    capacity: usize,
    func: &str,
    what: &str,
) -> Result<&'a mut [f32], Failure> {
    if p.is_null() {
        return Err(Failure::invalid(format!("{func}: {what} is NULL")));
    }
    if !p.is_aligned() || capacity > isize::MAX as usize / 4 {
        return Err(Failure::invalid(format!(
            "{func}: {what} is not a float array (misaligned, or capacity {capacity} too large)"
        )));
    }
    // SAFETY: non-NULL, aligned, and the caller owns `capacity` writable floats there.
    Ok(unsafe { std::slice::from_raw_parts_mut(p, capacity) })
}

fn dim(v: usize, what: &str) -> Result<u32, Failure> {
    u32::try_from(v).map_err(|_| {
        Failure::new(
            RV_ERR_INTERNAL,
            format!("rv_agent_open: the agent's {what} ({v}) does not fit a uint32_t"),
        )
    })
}

impl Entry {
    fn new(agent: Agent) -> Result<Self, Failure> {
        let s = agent.spec();
        let (obs_kind, height, width, channels, state_dim) = match s.obs {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => (RV_AGENT_OBS_PIXELS, height, width, channels, 0),
            ObsSpace::State { dim } => (RV_AGENT_OBS_STATE, 0, 0, 0, dim),
        };
        let spec = RvAgentSpec {
            struct_size: core::mem::size_of::<RvAgentSpec>() as u32,
            obs_kind,
            height: dim(height, "frame height")?,
            width: dim(width, "frame width")?,
            channels: dim(channels, "frame channels")?,
            state_dim: dim(state_dim, "state size")?,
            action_dim: dim(s.action_dim, "action size")?,
            batch: dim(s.batch, "batch")?,
            frames: s.frames,
        };
        Ok(Self {
            spec,
            obs: s.obs.clone(),
            low: s.action_low.clone(),
            high: s.action_high.clone(),
            env_id: to_cstring(&s.env),
            env_config: to_cstring(&s.env_config),
            planner_id: to_cstring(&s.planner),
            error: Mutex::new(String::new()),
            cell: Mutex::new(Cell {
                agent: Some(agent),
                poisoned: None,
            }),
        })
    }

    /// The caller's observation as the agent takes it, after the NULL, alignment and size checks.
    unsafe fn observation<'a>(
        &self,
        obs: &RvAgentObs,
        func: &str,
    ) -> Result<Observation<'a>, Failure> {
        match self.obs {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => {
                if obs.pixels.is_null() {
                    return Err(Failure::invalid(format!(
                        "{func}: obs->pixels is NULL; this agent observes {height}x{width}x{channels} \
                         u8 frames (rv_agent_spec)"
                    )));
                }
                if obs.pixels_len > isize::MAX as usize {
                    return Err(Failure::invalid(format!(
                        "{func}: obs->pixels_len {} is too large",
                        obs.pixels_len
                    )));
                }
                // SAFETY: non-NULL; the caller owns pixels_len readable bytes there (header).
                let px = unsafe { std::slice::from_raw_parts(obs.pixels, obs.pixels_len) };
                Ok(Observation::Pixels(px))
            }
            ObsSpace::State { dim } => {
                if obs.state.is_null() {
                    return Err(Failure::invalid(format!(
                        "{func}: obs->state is NULL; this agent observes a state of {dim} floats \
                         (rv_agent_spec)"
                    )));
                }
                if !obs.state.is_aligned() || obs.state_len > isize::MAX as usize / 4 {
                    return Err(Failure::invalid(format!(
                        "{func}: obs->state is not a float array (misaligned, or state_len {} too \
                         large)",
                        obs.state_len
                    )));
                }
                // SAFETY: non-NULL, aligned; the caller owns state_len readable floats (header).
                let s = unsafe { std::slice::from_raw_parts(obs.state, obs.state_len) };
                Ok(Observation::State(s))
            }
        }
    }
}

/// Reads the caller's options, or the defaults for NULL.
unsafe fn options_from_c(o: *const RvAgentOptions) -> Result<AgentOptions, Failure> {
    const F: &str = "rv_agent_open";
    if o.is_null() {
        return Ok(AgentOptions::default());
    }
    // SAFETY: non-NULL; a stamped struct begins with its u32 struct_size.
    let o = if unsafe { o.cast::<u32>().read_unaligned() } as usize == OPTIONS_V1_SIZE {
        let mut whole = RvAgentOptions {
            struct_size: OPTIONS_V1_SIZE as u32,
            batch: 0,
            planner: core::ptr::null(),
            planner_config: core::ptr::null(),
            seed: 0,
            threads: 0,
            explore: 0,
            budget_ms: 0.0,
            plugin_path: core::ptr::null(),
            device: core::ptr::null(),
        };
        // SAFETY: the stamp says the caller's struct is the first layout, the first 56 bytes of
        // this one (mod layout); `device` stays NULL.
        unsafe {
            core::ptr::copy_nonoverlapping(
                o.cast::<u8>(),
                (&mut whole as *mut RvAgentOptions).cast::<u8>(),
                OPTIONS_V1_SIZE,
            )
        };
        whole
    } else {
        // SAFETY: non-NULL; read_stamped checks the stamp before reading the whole struct.
        unsafe { read_stamped(o, F, "options") }?
    };
    // SAFETY: NULL or NUL-terminated, as the header requires of every string.
    let planner = unsafe { c_str(o.planner, F, "options->planner") }?;
    // SAFETY: as planner.
    let planner_config = unsafe { c_str(o.planner_config, F, "options->planner_config") }?;
    // SAFETY: as planner.
    let plugin_path = unsafe { c_str(o.plugin_path, F, "options->plugin_path") }?;
    // SAFETY: as planner.
    let device = unsafe { c_str(o.device, F, "options->device") }?;
    Ok(AgentOptions {
        planner: planner.map(str::to_owned),
        planner_config: planner_config.map(str::to_owned),
        seed: o.seed,
        threads: o.threads as usize,
        budget_ms: (o.budget_ms != 0.0).then_some(o.budget_ms),
        batch: o.batch as usize,
        explore: o.explore != 0,
        plugin_path: plugin_path
            .map(|p| {
                p.split(':')
                    .filter(|d| !d.is_empty())
                    .map(PathBuf::from)
                    .collect()
            })
            .unwrap_or_default(),
        device: device.unwrap_or("cpu").to_owned(),
    })
}

/// Fills `out` with the default options (struct_size set, strings NULL). Returns RV_OK or
/// RV_ERR_INVALID_ARGUMENT for NULL. [any-thread]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_options_default(out: *mut RvAgentOptions) -> RvStatus {
    let outcome = catch_unwind(|| {
        if out.is_null() {
            return Err(Failure::invalid("rv_agent_options_default: out is NULL"));
        }
        let d = AgentOptions::default();
        let o = RvAgentOptions {
            struct_size: core::mem::size_of::<RvAgentOptions>() as u32,
            batch: d.batch as u32,
            planner: core::ptr::null(),
            planner_config: core::ptr::null(),
            seed: d.seed,
            threads: d.threads as u32,
            explore: u32::from(d.explore),
            budget_ms: d.budget_ms.unwrap_or(0.0),
            plugin_path: core::ptr::null(),
            device: core::ptr::null(),
        };
        // SAFETY: non-NULL; the caller owns an rv_agent_options_t there (header).
        unsafe { out.write_unaligned(o) };
        Ok(())
    });
    match outcome {
        Ok(Ok(())) => RV_OK,
        Ok(Err(f)) => record(None, f),
        Err(p) => record(None, panicked("rv_agent_options_default", &*p)),
    }
}

/// Opens a run folder (its newest checkpoint), a checkpoint folder or an agent.safetensors file
/// into *out; options NULL: defaults. RV_ERR_IO: the checkpoint (missing, corrupt, non-finite,
/// newer format); RV_ERR_CONFIG: the planner; RV_ERR_INVALID_ARGUMENT. The message also goes to
/// error (at most error_capacity bytes, NUL-terminated) when it is not NULL. [any-thread]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_open(
    checkpoint: *const c_char,
    options: *const RvAgentOptions,
    out: *mut RvAgentHandle,
    error: *mut c_char,
    error_capacity: usize,
) -> RvStatus {
    const F: &str = "rv_agent_open";
    let outcome = catch_unwind(AssertUnwindSafe(|| {
        if out.is_null() {
            return Err(Failure::invalid(format!("{F}: out is NULL")));
        }
        // SAFETY: NULL or NUL-terminated (header).
        let path = unsafe { c_str(checkpoint, F, "checkpoint") }?
            .ok_or_else(|| Failure::invalid(format!("{F}: checkpoint is NULL")))?;
        // SAFETY: NULL or a stamped rv_agent_options_t (header).
        let options = unsafe { options_from_c(options) }?;
        let entry = Entry::new(Agent::open(path, options).map_err(open_failure)?)?;
        let h = lock(&TABLE).insert(Arc::new(entry))?;
        // SAFETY: non-NULL; the caller owns an rv_agent_t there.
        unsafe { out.write_unaligned(h) };
        Ok(())
    }));
    let f = match outcome {
        Ok(Ok(())) => return RV_OK,
        Ok(Err(f)) => f,
        Err(p) => panicked(F, &*p),
    };
    // SAFETY: NULL or a caller buffer of error_capacity bytes (header).
    unsafe { reverie_sdk::author::write_error(error, error_capacity, &f.message) };
    record(None, f)
}

/// Starts an episode in every environment slot (call it at each episode start). [agent-serial]
#[no_mangle]
pub extern "C" fn rv_agent_reset(h: RvAgentHandle) -> RvStatus {
    call("rv_agent_reset", h, |_, agent| Ok(agent.reset()?))
}

/// Starts an episode in environment slot i (0 <= i < batch) only. [agent-serial]
#[no_mangle]
pub extern "C" fn rv_agent_reset_slot(h: RvAgentHandle, i: u32) -> RvStatus {
    call("rv_agent_reset_slot", h, |_, agent| {
        Ok(agent.reset_slot(i as usize)?)
    })
}

unsafe fn step(
    func: &'static str,
    h: RvAgentHandle,
    obs: *const RvAgentObs,
    n: Option<u32>,
    out: *mut f32,
    capacity: usize,
) -> RvStatus {
    call(func, h, |entry, agent| {
        // SAFETY: NULL or a stamped rv_agent_obs_t (header).
        let obs = unsafe { read_stamped(obs, func, "obs") }?;
        let what = if n.is_some() {
            "out_actions"
        } else {
            "out_action"
        };
        // SAFETY: NULL or a caller buffer of `capacity` floats (header).
        let out = unsafe { out_floats(out, capacity, func, what) }?;
        let envs = match n {
            Some(n) if n != entry.spec.batch => {
                return Err(Failure::invalid(format!(
                    "{func}: n is {n} but the agent serves {} environments (options.batch)",
                    entry.spec.batch
                )))
            }
            Some(n) => n as usize,
            None => 1,
        };
        let need = envs * entry.spec.action_dim as usize;
        if capacity < need {
            return Err(Failure::new(
                RV_ERR_BUFFER_TOO_SMALL,
                format!(
                    "{func}: {what} holds {capacity} floats; {envs} x {} actions need {need}",
                    entry.spec.action_dim
                ),
            ));
        }
        // SAFETY: the caller's buffers, valid during this call (header).
        let view = unsafe { entry.observation(&obs, func) }?;
        let actions = match n {
            Some(_) => agent.step_batch(view)?,
            None => agent.step(view)?,
        };
        let dst = out.get_mut(..actions.len()).ok_or_else(|| {
            Failure::new(
                RV_ERR_INTERNAL,
                format!(
                    "{func}: the agent returned {} actions, {need} expected",
                    actions.len()
                ),
            )
        })?;
        dst.copy_from_slice(actions);
        Ok(())
    })
}

/// One step of a batch-1 agent: writes action_dim floats to out_action (action_capacity floats).
/// A wrong-sized or NULL observation is RV_ERR_INVALID_ARGUMENT, a NaN or infinite value
/// RV_ERR_NON_FINITE, each naming the field.
/// [agent-serial]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_step(
    h: RvAgentHandle,
    obs: *const RvAgentObs,
    out_action: *mut f32,
    action_capacity: usize,
) -> RvStatus {
    // SAFETY: the caller's pointers, as the header describes them.
    unsafe { step("rv_agent_step", h, obs, None, out_action, action_capacity) }
}

/// One step of all n == batch environments (their observations back to back in obs): writes
/// n * action_dim floats to out_actions (capacity floats). As rv_agent_step otherwise.
/// [agent-serial]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_step_batch(
    h: RvAgentHandle,
    obs: *const RvAgentObs,
    n: u32,
    out_actions: *mut f32,
    capacity: usize,
) -> RvStatus {
    // SAFETY: the caller's pointers, as the header describes them.
    unsafe {
        step(
            "rv_agent_step_batch",
            h,
            obs,
            Some(n),
            out_actions,
            capacity,
        )
    }
}

/// Serialises the agent's state (latents, last actions, planner warm starts, RNG) into buf of
/// capacity bytes and its length into *out_len. buf NULL or too small: writes the length needed
/// to *out_len and returns RV_ERR_BUFFER_TOO_SMALL (the two-call pattern). [agent-serial]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_get_state(
    h: RvAgentHandle,
    buf: *mut u8,
    capacity: usize,
    out_len: *mut usize,
) -> RvStatus {
    const F: &str = "rv_agent_get_state";
    call(F, h, |_, agent| {
        if out_len.is_null() {
            return Err(Failure::invalid(format!("{F}: out_len is NULL")));
        }
        let state = agent.state()?;
        let bytes = state.as_bytes();
        // SAFETY: non-NULL; the caller owns a size_t there.
        unsafe { out_len.write_unaligned(bytes.len()) };
        if buf.is_null() || capacity < bytes.len() {
            let held = if buf.is_null() {
                "buf is NULL".to_string()
            } else {
                format!("buf holds {capacity}")
            };
            return Err(Failure::new(
                RV_ERR_BUFFER_TOO_SMALL,
                format!(
                    "{F}: the state is {} bytes and {held}; call again with a buffer of *out_len \
                     bytes",
                    bytes.len()
                ),
            ));
        }
        // SAFETY: the caller owns `capacity` >= bytes.len() writable bytes at buf.
        unsafe { core::ptr::copy_nonoverlapping(bytes.as_ptr(), buf, bytes.len()) };
        Ok(())
    })
}

/// Restores a state written by rv_agent_get_state (len bytes at data, read during the call).
/// Returns RV_OK, RV_ERR_STATE (not this agent's state) or RV_ERR_INVALID_ARGUMENT. [agent-serial]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_set_state(
    h: RvAgentHandle,
    data: *const u8,
    len: usize,
) -> RvStatus {
    const F: &str = "rv_agent_set_state";
    call(F, h, |_, agent| {
        if data.is_null() {
            return Err(Failure::invalid(format!("{F}: data is NULL")));
        }
        if len > isize::MAX as usize {
            return Err(Failure::invalid(format!("{F}: len {len} is too large")));
        }
        // SAFETY: non-NULL; the caller owns len readable bytes there (header).
        let bytes = unsafe { std::slice::from_raw_parts(data, len) }.to_vec();
        Ok(agent.set_state(&AgentState::from_bytes(bytes))?)
    })
}

/// Writes the agent's spec to *out, whose struct_size the caller sets. [any-thread]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_spec(h: RvAgentHandle, out: *mut RvAgentSpec) -> RvStatus {
    const F: &str = "rv_agent_spec";
    call_fixed(F, h, |entry| {
        if out.is_null() {
            return Err(Failure::invalid(format!("{F}: out is NULL")));
        }
        // SAFETY: non-NULL; a stamped struct begins with its u32 struct_size.
        let size = unsafe { out.cast::<u32>().read_unaligned() } as usize;
        check_stamp::<RvAgentSpec>(size, F, "out")?;
        // SAFETY: the stamp says the caller owns an rv_agent_spec_t there.
        unsafe { out.write_unaligned(entry.spec) };
        Ok(())
    })
}

/// Writes the action bounds (action_dim floats each) to low and high, which hold capacity
/// floats each. [any-thread]
#[no_mangle]
pub unsafe extern "C" fn rv_agent_action_bounds(
    h: RvAgentHandle,
    low: *mut f32,
    high: *mut f32,
    capacity: usize,
) -> RvStatus {
    const F: &str = "rv_agent_action_bounds";
    call_fixed(F, h, |entry| {
        // SAFETY: NULL or a caller buffer of `capacity` floats (header).
        let lo = unsafe { out_floats(low, capacity, F, "low") }?;
        // SAFETY: as low.
        let hi = unsafe { out_floats(high, capacity, F, "high") }?;
        let a = entry.low.len();
        if capacity < a {
            return Err(Failure::new(
                RV_ERR_BUFFER_TOO_SMALL,
                format!("{F}: low and high hold {capacity} floats; the action has {a}"),
            ));
        }
        lo[..a].copy_from_slice(&entry.low);
        hi[..a].copy_from_slice(&entry.high);
        Ok(())
    })
}

fn fixed_str(func: &'static str, h: RvAgentHandle, pick: fn(&Entry) -> &CString) -> *const c_char {
    let mut p = core::ptr::null();
    call_fixed(func, h, |entry| {
        p = pick(entry).as_ptr();
        Ok(())
    });
    p
}

/// The id of the env plugin the checkpoint was trained on, e.g. "org.reverie.env.dmc"; owned by
/// the agent, valid until rv_agent_close. NULL for an invalid handle. [any-thread]
#[no_mangle]
pub extern "C" fn rv_agent_env_id(h: RvAgentHandle) -> *const c_char {
    fixed_str("rv_agent_env_id", h, |e| &e.env_id)
}

/// The config TOML of the env the checkpoint was trained on, as it was trained (task, action
/// repeat, image size, seed): what to create that env with (rv_agent_env_id's plugin) to run the
/// agent on its own task. Owned by the agent, valid until rv_agent_close. NULL for an invalid
/// handle. [any-thread]
#[no_mangle]
pub extern "C" fn rv_agent_env_config(h: RvAgentHandle) -> *const c_char {
    fixed_str("rv_agent_env_config", h, |e| &e.env_config)
}

/// The id of the planner in use ("actor", a plugin id); owned by the agent, valid until
/// rv_agent_close. NULL for an invalid handle. [any-thread]
#[no_mangle]
pub extern "C" fn rv_agent_planner_id(h: RvAgentHandle) -> *const c_char {
    fixed_str("rv_agent_planner_id", h, |e| &e.planner_id)
}

/// Closes the agent and frees it; the handle is invalid afterwards (closing again is an error).
/// Returns RV_OK, RV_ERR_INVALID_ARGUMENT or RV_ERR_BUSY (a call is in progress on it).
/// [agent-serial]
#[no_mangle]
pub extern "C" fn rv_agent_close(h: RvAgentHandle) -> RvStatus {
    const F: &str = "rv_agent_close";
    let outcome = catch_unwind(|| {
        let agent = {
            let mut table = lock(&TABLE);
            let index = table.index(F, h)?;
            let entry = Arc::clone(table.rows[index].entry.as_ref().expect("a live row"));
            let agent = match entry.cell.try_lock() {
                Ok(mut cell) => cell.agent.take(),
                Err(TryLockError::WouldBlock) => {
                    return Err(Failure::new(
                        RV_ERR_BUSY,
                        format!(
                            "{F}: another thread is inside a call on agent {h}; close it when \
                             that call has returned"
                        ),
                    ))
                }
                Err(TryLockError::Poisoned(p)) => p.into_inner().agent.take(),
            };
            table.remove(index);
            agent
        };
        // Dropped outside the locks; a panic in its Drop is caught below, the row already free.
        drop(agent);
        Ok(())
    });
    match outcome {
        Ok(Ok(())) => RV_OK,
        Ok(Err(f)) => record(None, f),
        Err(p) => record(None, panicked(F, &*p)),
    }
}

/// The message of the last failed call on agent h, or for h 0 (or an invalid h) this thread's
/// last failure of any call; "" when none. Never NULL; owned by the library, valid until this
/// thread calls rv_agent_last_error again. [any-thread]
#[no_mangle]
pub extern "C" fn rv_agent_last_error(h: RvAgentHandle) -> *const c_char {
    let outcome = catch_unwind(|| {
        let entry = lock(&TABLE).get("rv_agent_last_error", h).ok();
        let message = match entry {
            Some(e) => lock(&e.error).clone(),
            None => THREAD_ERROR.with(|t| t.borrow().clone()),
        };
        RETURNED.with(|r| {
            let mut r = r.borrow_mut();
            *r = to_cstring(&message);
            r.as_ptr()
        })
    });
    outcome.unwrap_or(c"rv_agent_last_error: reverie panicked while reading the message".as_ptr())
}
