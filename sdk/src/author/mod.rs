//! The Rust authoring layer: implement [`Explorer`], [`Planner`] or [`Env`] on a type and list it
//! in [`export_plugins!`](crate::export_plugins); the SDK generates the `extern "C"` shims.
//!
//! Every shim runs the trait method inside `catch_unwind`: a panic becomes `RV_ERR_PANIC` with the
//! panic message, and the instance is poisoned (later calls fail with `RV_ERR_PANIC` until it is
//! destroyed). Errors leave out-parameters untouched and are readable through `last_error`.

mod shims;
mod tensor;

pub use shims::{entry_for, panic_message, write_error, Decl, Entry};
pub use tensor::{Inputs, OutTensor, TensorData, TensorRef};

use crate::abi::*;
use core::ffi::CStr;

/// An error a plugin method returns: a status code and a message for the host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PluginError {
    /// One of the `RV_ERR_*` codes.
    pub status: RvStatus,
    /// What went wrong and, where possible, how to fix it.
    pub message: String,
}

impl core::fmt::Display for PluginError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{} (status {})", self.message, self.status)
    }
}

impl std::error::Error for PluginError {}

/// Result of a plugin method.
pub type PluginResult<T> = Result<T, PluginError>;

impl PluginError {
    /// An error with an explicit status.
    pub fn new(status: RvStatus, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }
    /// `RV_ERR_INVALID_ARGUMENT`.
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(RV_ERR_INVALID_ARGUMENT, message)
    }
    /// `RV_ERR_CONFIG`.
    pub fn config(message: impl Into<String>) -> Self {
        Self::new(RV_ERR_CONFIG, message)
    }
    /// `RV_ERR_STATE`.
    pub fn state(message: impl Into<String>) -> Self {
        Self::new(RV_ERR_STATE, message)
    }
    /// `RV_ERR_IO`.
    pub fn io(message: impl Into<String>) -> Self {
        Self::new(RV_ERR_IO, message)
    }
    /// `RV_ERR_UNSUPPORTED`, naming the call.
    pub fn unsupported(call: &str) -> Self {
        Self::new(
            RV_ERR_UNSUPPORTED,
            format!("this plugin does not implement `{call}`"),
        )
    }
}

/// Index of the first NaN or infinity in `values`.
pub fn first_non_finite(values: &[f32]) -> Option<usize> {
    values.iter().position(|v| !v.is_finite())
}

/// Checks an environment action: `dim` values, all finite, all within [-1, 1].
pub fn check_action(action: &[f32], dim: usize) -> PluginResult<()> {
    if action.len() != dim {
        return Err(PluginError::invalid(format!(
            "action has {} values, this env takes {dim}",
            action.len()
        )));
    }
    if let Some(i) = first_non_finite(action) {
        return Err(PluginError::new(
            RV_ERR_NON_FINITE,
            format!("action[{i}] is {}", action[i]),
        ));
    }
    if let Some(i) = action.iter().position(|v| !(-1.0..=1.0).contains(v)) {
        return Err(PluginError::invalid(format!(
            "action[{i}] = {} is outside [-1, 1]",
            action[i]
        )));
    }
    Ok(())
}

/// Accepts only a config with no settings (blank lines and `#` comments): for plugins that take none.
pub fn expect_empty_config(config_toml: &str, plugin: &str) -> PluginResult<()> {
    let settings: Vec<&str> = config_toml
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .collect();
    if settings.is_empty() {
        Ok(())
    } else {
        Err(PluginError::config(format!(
            "{plugin} takes no configuration, got `{}`; remove it",
            settings.join("; ")
        )))
    }
}

/// Static facts about a plugin, turned into its `rv_descriptor_t`.
#[derive(Debug, Clone, Copy)]
pub struct Meta {
    /// Reverse-DNS id, e.g. `c"org.reverie.explorer.random"`.
    pub id: &'static CStr,
    /// Semantic version.
    pub version: &'static CStr,
    /// Short name.
    pub name: &'static CStr,
    /// One-line description.
    pub description: &'static CStr,
    /// Host tensors the plugin needs (explorers), see docs/plugins.md.
    pub inputs: &'static [&'static CStr],
    /// Extra `RV_CAP_*` bits not implied by the trait's `HAS_*` constants (e.g. `RV_CAP_RANDOM_ACTIONS`).
    pub extra_flags: u64,
}

/// An explorer: trains on replayed batches and supplies intrinsic rewards.
///
/// Optional calls are switched on by their `HAS_*` constant; the default bodies are never called
/// when the constant is false, because the vtable entry is then NULL.
pub trait Explorer: Sized + 'static {
    /// Descriptor facts.
    const META: Meta;
    /// The plugin implements [`relabel`](Self::relabel).
    const HAS_RELABEL: bool = false;
    /// The plugin implements [`reward`](Self::reward).
    const HAS_REWARD: bool = false;
    /// The plugin implements [`reward_vjp`](Self::reward_vjp).
    const HAS_REWARD_VJP: bool = false;
    /// The plugin implements [`context_dim`](Self::context_dim) and [`sample_context`](Self::sample_context).
    const HAS_CONTEXT: bool = false;
    /// The plugin has state worth checkpointing ([`save`](Self::save) / [`load`](Self::load)).
    const HAS_STATE: bool = false;
    /// The plugin implements [`regress_context`](Self::regress_context) (needs `HAS_CONTEXT`).
    const HAS_REGRESS_CONTEXT: bool = false;

    /// Creates an instance from a TOML config (possibly empty) and the model's dims.
    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self>;
    /// Trains on a replayed batch; returns scalar metrics.
    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>>;
    /// Intrinsic reward `[B, T]` for a replayed batch.
    fn relabel(&mut self, _inputs: &Inputs<'_>, _out: &mut OutTensor<'_>) -> PluginResult<()> {
        Err(PluginError::unsupported("relabel"))
    }
    /// Intrinsic reward `[N, T]` for imagined sequences.
    fn reward(&mut self, _inputs: &Inputs<'_>, _out: &mut OutTensor<'_>) -> PluginResult<()> {
        Err(PluginError::unsupported("reward"))
    }
    /// dL/dinput for each tensor in `out_grads`, given dL/dreward.
    fn reward_vjp(
        &mut self,
        _inputs: &Inputs<'_>,
        _grad_reward: &TensorRef<'_>,
        _out_grads: &mut [(String, OutTensor<'_>)],
    ) -> PluginResult<()> {
        Err(PluginError::unsupported("reward_vjp"))
    }
    /// Size of the policy context.
    fn context_dim(&self) -> u32 {
        0
    }
    /// Samples a context for a new episode.
    fn sample_context(&mut self, _out: &mut [f32]) -> PluginResult<()> {
        Err(PluginError::unsupported("sample_context"))
    }
    /// The context that best solves a task, from `N` replayed steps: `feat` `[N, F]`, `reward`
    /// `[N]` and `log_lik` `[N, K]` (see `rv_explorer_vtable_t::regress_context`).
    fn regress_context(&mut self, _inputs: &Inputs<'_>, _out: &mut [f32]) -> PluginResult<()> {
        Err(PluginError::unsupported("regress_context"))
    }
    /// Serialises the state.
    fn save(&self) -> PluginResult<Vec<u8>> {
        Err(PluginError::unsupported("save"))
    }
    /// Restores state written by `save`.
    fn load(&mut self, _blob: &[u8]) -> PluginResult<()> {
        Err(PluginError::unsupported("load"))
    }
}

/// What a planner is created with, as Rust values.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannerSpec {
    /// Action size.
    pub action_dim: usize,
    /// Per-dimension lower bounds.
    pub action_low: Vec<f32>,
    /// Per-dimension upper bounds.
    pub action_high: Vec<f32>,
    /// Seed.
    pub seed: u64,
}

/// The host's model callbacks during one `plan` call: the **model contract**, documented here once.
///
/// Three names meet this contract, one per side: this type is a Rust planner's view of the C
/// struct `rv_model_t` ([`RvModel`]); the host implements it as `reverie::plugin::PlanningModel`
/// (its planner wrapper bridges that trait into `rv_model_t`, and the learner's world model in
/// `runtime/src/train/plan.rs` is the implementation); `reverie_planner_common::PlanModel` is the
/// shipped CEM core's trait over this type, so that the core also runs on a Rust toy in tests.
///
/// - **What it is.** The host's world model, from its current belief state (the posterior after the
///   last observation), for the duration of one `plan` call only. A planner never links the model,
///   keeps no pointer into it past the call, and sees only actions and returns.
/// - **`action_dim`** A: the size of every action; the host checks it equals the planner's.
/// - **`evaluate(actions [n, H, A]) -> returns [n]`**: imagines each of the `n` action sequences
///   from the current state and scores it, higher is better (imagined reward plus a bootstrapped
///   value; reverie's learner returns the λ-return R₁ with the slow critic, or the reward sum
///   without a value, `finetune.planner_value = false`). Calls do not move the belief state:
///   each starts from the same state.
/// - **`policy_rollout(n, H, sample) -> actions [n, H, A]`**: the host policy's actions along `n`
///   imagined trajectories of H steps (`sample`: sampled, else the policy mean), e.g. proposals or
///   a fallback when no search fits the budget.
/// - **`budget`**: the wall time the `plan` call may take from its start (`rv_model_t.budget_ns`,
///   0 or a host older than the field: none); an anytime planner stops refining before an
///   iteration that would end past it and returns its best plan so far.
/// - **Errors and threads.** A failing callback returns a status (here [`PluginError`] with
///   `RV_ERR_HOST`); the planner should return it, and the host appends its own message to the
///   planner's error. Callbacks run on the thread of the `plan` call (the ABI's instance-serial
///   rule); this type checks the buffer sizes before a call crosses.
pub struct Model<'a> {
    raw: &'a RvModel,
}

impl<'a> Model<'a> {
    /// Action size.
    pub fn action_dim(&self) -> usize {
        self.raw.action_dim as usize
    }

    /// The time this `plan` call may take (`None`: no budget, or a host older than the field).
    pub fn budget(&self) -> Option<core::time::Duration> {
        let covered = self.raw.struct_size as usize >= core::mem::size_of::<RvModel>();
        (covered && self.raw.budget_ns > 0)
            .then(|| core::time::Duration::from_nanos(self.raw.budget_ns))
    }

    /// Scores `n` sequences `actions` `[n, horizon, A]` into `returns` `[n]`.
    pub fn evaluate(
        &self,
        actions: &[f32],
        n: usize,
        horizon: usize,
        returns: &mut [f32],
    ) -> PluginResult<()> {
        let a = self.action_dim();
        if actions.len() != n * horizon * a || returns.len() != n {
            return Err(PluginError::invalid(format!(
                "evaluate: actions must be [{n}, {horizon}, {a}] and returns [{n}], got {} and {} values",
                actions.len(),
                returns.len()
            )));
        }
        let f = self
            .raw
            .evaluate
            .ok_or_else(|| PluginError::new(RV_ERR_HOST, "host model has no evaluate"))?;
        // SAFETY: the buffers have the sizes the host expects, checked above.
        let st = unsafe {
            f(
                self.raw.model_data,
                actions.as_ptr(),
                n as u32,
                horizon as u32,
                returns.as_mut_ptr(),
            )
        };
        host_status("evaluate", st)
    }

    /// Rolls out the host policy (`sample`: sampled, else mean) into `actions` `[n, horizon, A]`.
    pub fn policy_rollout(
        &self,
        n: usize,
        horizon: usize,
        sample: bool,
        actions: &mut [f32],
    ) -> PluginResult<()> {
        let a = self.action_dim();
        if actions.len() != n * horizon * a {
            return Err(PluginError::invalid(format!(
                "policy_rollout: actions must be [{n}, {horizon}, {a}], got {} values",
                actions.len()
            )));
        }
        let f = self
            .raw
            .policy_rollout
            .ok_or_else(|| PluginError::new(RV_ERR_HOST, "host model has no policy_rollout"))?;
        // SAFETY: `actions` has the size the host expects, checked above.
        let st = unsafe {
            f(
                self.raw.model_data,
                n as u32,
                horizon as u32,
                sample as u32,
                actions.as_mut_ptr(),
            )
        };
        host_status("policy_rollout", st)
    }
}

fn host_status(call: &str, st: RvStatus) -> PluginResult<()> {
    if st == RV_OK {
        Ok(())
    } else {
        Err(PluginError::new(
            RV_ERR_HOST,
            format!("host model `{call}` failed with status {st}"),
        ))
    }
}

/// A planner: chooses actions through host model callbacks; never links the model. The host
/// holds an instance of it as `reverie::plugin::Planner` (the same plugin, from the host's side).
pub trait Planner: Sized + 'static {
    /// Descriptor facts.
    const META: Meta;
    /// The plugin has state worth checkpointing.
    const HAS_STATE: bool = false;
    /// Creates an instance.
    fn create(config_toml: &str, spec: &PlannerSpec) -> PluginResult<Self>;
    /// Episode start: forget the warm start.
    fn reset(&mut self) -> PluginResult<()>;
    /// Writes the chosen action (length A) to `action`. `explore` is false in evaluation.
    fn plan(&mut self, model: &Model<'_>, explore: bool, action: &mut [f32]) -> PluginResult<()>;
    /// Serialises the state.
    fn save(&self) -> PluginResult<Vec<u8>> {
        Err(PluginError::unsupported("save"))
    }
    /// Restores state written by `save`.
    fn load(&mut self, _blob: &[u8]) -> PluginResult<()> {
        Err(PluginError::unsupported("load"))
    }
}

/// Host buffers an env writes one observation into (`rv_obs_t`); `None` where the host does not
/// want that part. (The step API's `reverie::Observation` is the other direction: what a caller
/// hands an agent.)
pub struct ObsBuffers<'a> {
    /// `H * W * C` bytes, row-major HWC.
    pub pixels: Option<&'a mut [u8]>,
    /// `state_dim` floats.
    pub state: Option<&'a mut [f32]>,
}

/// The outcome of one agent step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Task reward over the action repeat.
    pub reward: f32,
    /// 0 at a terminal state, else 1.
    pub discount: f32,
    /// Last step of the episode.
    pub is_last: bool,
    /// Ended in a terminal state (not a time limit).
    pub is_terminal: bool,
}

/// An environment. The SDK checks every action (length, finite, within [-1, 1]) before `step`
/// sees it, and checks that the observation the plugin wrote is finite.
pub trait Env: Sized + 'static {
    /// Descriptor facts.
    const META: Meta;
    /// The plugin can save and load its physics and RNG state.
    const HAS_STATE: bool = false;
    /// Creates an instance from a TOML config.
    fn create(config_toml: &str) -> PluginResult<Self>;
    /// The spec; fixed for the instance's life (`struct_size` is filled by the SDK).
    fn spec(&self) -> RvEnvSpec;
    /// Starts an episode and writes the first observation.
    fn reset(&mut self, obs: &mut ObsBuffers<'_>) -> PluginResult<()>;
    /// Applies a validated action and writes the next observation.
    fn step(&mut self, action: &[f32], obs: &mut ObsBuffers<'_>) -> PluginResult<Step>;
    /// Serialises the state.
    fn save(&self) -> PluginResult<Vec<u8>> {
        Err(PluginError::unsupported("save"))
    }
    /// Restores state written by `save`.
    fn load(&mut self, _blob: &[u8]) -> PluginResult<()> {
        Err(PluginError::unsupported("load"))
    }
}

/// Generates the library's `rv_plugin_entry` for the listed plugins.
///
/// ```ignore
/// reverie_sdk::export_plugins!(explorer: RandomExplorer, planner: ActorPlanner);
/// ```
#[macro_export]
macro_rules! export_plugins {
    ($($kind:ident : $ty:ty),+ $(,)?) => {
        /// The plugin library's entry point (reverie ABI).
        ///
        /// # Safety
        /// `plugin_abi_version` must be NULL or point to writable memory.
        #[no_mangle]
        pub unsafe extern "C" fn rv_plugin_entry(
            host_abi_version: u32,
            plugin_abi_version: *mut u32,
        ) -> *const $crate::RvPluginEntry {
            static ENTRY: ::std::sync::OnceLock<$crate::author::Entry> = ::std::sync::OnceLock::new();
            let entry = ENTRY.get_or_init(|| $crate::author::Entry::new(vec![$($crate::author::Decl::$kind::<$ty>()),+]));
            // SAFETY: the host passes NULL or a writable u32 (the ABI).
            unsafe { $crate::author::entry_for(entry, host_abi_version, plugin_abi_version) }
        }
    };
}
