//! The C ABI, version 1: every type that crosses a plugin boundary.
//!
//! `sdk/include/reverie.h` is generated from this file by cbindgen and must not be edited by hand.
//! Rules (ARCHITECTURE.md §2): only C types cross; every struct and vtable begins with `struct_size`;
//! fields are only appended; every function pointer is nullable (`Option`) so that a C plugin
//! that leaves one NULL is detected by the host instead of being undefined behaviour.
#![allow(non_camel_case_types)]

use core::ffi::{c_char, c_void};

/// The ABI version this SDK speaks. A plugin built for another major version is refused.
pub const RV_ABI_VERSION: u32 = 1;
/// The name of the one symbol a plugin library exports.
pub const RV_ENTRY_SYMBOL: &str = "rv_plugin_entry";
/// Highest tensor rank a view can carry.
pub const RV_MAX_RANK: usize = 6;
/// Bytes in a metric name, including the terminating NUL.
pub const RV_METRIC_NAME_LEN: usize = 48;

/// Status of a fallible call: `RV_OK` or one of the `RV_ERR_*` codes.
pub type RvStatus = i32;
/// Success.
pub const RV_OK: RvStatus = 0;
/// An argument is malformed: wrong length, wrong shape, NULL where data is required, out of range.
pub const RV_ERR_INVALID_ARGUMENT: RvStatus = 1;
/// The configuration TOML could not be parsed or names an unknown key or value.
pub const RV_ERR_CONFIG: RvStatus = 2;
/// The plugin does not implement the requested optional call.
pub const RV_ERR_UNSUPPORTED: RvStatus = 3;
/// ABI mismatch: versions, struct sizes or descriptors that do not agree.
pub const RV_ERR_ABI: RvStatus = 4;
/// The plugin panicked (Rust) or otherwise failed unrecoverably inside the call; the instance is poisoned.
pub const RV_ERR_PANIC: RvStatus = 5;
/// A NaN or infinity was found where finite values are required.
pub const RV_ERR_NON_FINITE: RvStatus = 6;
/// A file or device could not be read, written or opened.
pub const RV_ERR_IO: RvStatus = 7;
/// A saved state blob could not be loaded (corrupt, or from an incompatible plugin version).
pub const RV_ERR_STATE: RvStatus = 8;
/// A host callback (for example the planner's model) returned an error.
pub const RV_ERR_HOST: RvStatus = 9;
/// Any other failure inside the plugin.
pub const RV_ERR_INTERNAL: RvStatus = 10;

/// Element type of a tensor view: 32-bit float.
pub const RV_DTYPE_F32: u32 = 1;
/// Element type of a tensor view: unsigned byte (pixels).
pub const RV_DTYPE_U8: u32 = 2;
/// Device of a tensor view: host memory. Other values are reserved.
pub const RV_DEVICE_CPU: u32 = 0;
/// `rv_explorer_dims_t.device`: the host's networks run on an NVIDIA GPU through CUDA. (Tensor
/// views are host memory whatever the device.)
pub const RV_DEVICE_CUDA: u32 = 1;

/// Plugin kind: an explorer (intrinsic reward for reward-free pre-training).
pub const RV_KIND_EXPLORER: u32 = 1;
/// Plugin kind: a planner (chooses an action from host model callbacks).
pub const RV_KIND_PLANNER: u32 = 2;
/// Plugin kind: an environment.
pub const RV_KIND_ENV: u32 = 3;

/// Capability: the explorer implements `relabel` (rewards for replayed sequences; ICM, RND style).
pub const RV_CAP_RELABEL: u64 = 1 << 0;
/// Capability: the explorer implements `reward` (rewards for imagined sequences; P2E, LBS, APT, DIAYN style).
pub const RV_CAP_REWARD: u64 = 1 << 1;
/// Capability: the explorer implements `reward_vjp` (its imagined reward is differentiable).
pub const RV_CAP_REWARD_VJP: u64 = 1 << 2;
/// Capability: the explorer conditions the policy on a context (a skill) via `context_dim`/`sample_context`.
pub const RV_CAP_CONTEXT: u64 = 1 << 3;
/// Capability: the plugin has state to checkpoint through `save`/`load`.
pub const RV_CAP_STATE: u64 = 1 << 4;
/// Capability: during pre-training the host acts uniformly at random (the random-action baseline).
pub const RV_CAP_RANDOM_ACTIONS: u64 = 1 << 5;
/// Capability (with `RV_CAP_CONTEXT`): the host's critic predicts successor features ψ of
/// `context_dim` values, the value is ψ·context and the critic learns by squared error (APS).
pub const RV_CAP_SUCCESSOR_FEATURES: u64 = 1 << 6;
/// Capability (with `RV_CAP_CONTEXT`): the explorer chooses the context that best solves a task
/// from replayed data, via `regress_context` (fine-tuning skill agents).
pub const RV_CAP_REGRESS_CONTEXT: u64 = 1 << 7;

/// Planner mode: acting while collecting data (exploration noise allowed).
pub const RV_PLAN_EXPLORE: u32 = 0;
/// Planner mode: evaluation (deterministic where the method allows).
pub const RV_PLAN_EVAL: u32 = 1;

/// Log severity for `RvHost::log`: informational.
pub const RV_LOG_INFO: u32 = 0;
/// Log severity for `RvHost::log`: something is odd but the call goes on.
pub const RV_LOG_WARN: u32 = 1;
/// Log severity for `RvHost::log`: the plugin noticed the host misusing it.
pub const RV_LOG_HOST_MISBEHAVING: u32 = 2;

/// A borrowed, dense, row-major tensor view. Ownership: the data belongs to whoever made the view
/// (inputs: the host, valid during the call; outputs: host-allocated, the plugin fills them).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvTensor {
    /// `sizeof(rv_tensor_t)`.
    pub struct_size: u32,
    /// `RV_DTYPE_F32` or `RV_DTYPE_U8`.
    pub dtype: u32,
    /// Number of used entries in `shape` (0 to `RV_MAX_RANK`).
    pub rank: u32,
    /// `RV_DEVICE_CPU`; other values are reserved.
    pub device: u32,
    /// Dimensions, outermost first; entries past `rank` are ignored.
    pub shape: [i64; RV_MAX_RANK],
    /// `product(shape)` elements of `dtype`; may be NULL only when that product is 0.
    pub data: *mut c_void,
}

/// A tensor with a UTF-8 name (`"feat"`, `"embed"`, `"action"`, ...; see docs/plugins.md).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvNamedTensor {
    /// NUL-terminated UTF-8 name, owned by the list's creator.
    pub name: *const c_char,
    /// The view.
    pub tensor: RvTensor,
}

/// A list of named tensors, owned by its creator and valid during the call it is passed to.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvTensorList {
    /// `sizeof(rv_tensor_list_t)`.
    pub struct_size: u32,
    /// Number of items.
    pub count: u32,
    /// `count` named tensors.
    pub items: *const RvNamedTensor,
}

/// One scalar training metric.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvMetric {
    /// NUL-terminated UTF-8 name, at most `RV_METRIC_NAME_LEN - 1` bytes.
    pub name: [c_char; RV_METRIC_NAME_LEN],
    /// The value.
    pub value: f64,
}

/// Host-allocated room for metrics; the plugin writes up to `capacity` items and sets `count`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvMetrics {
    /// `sizeof(rv_metrics_t)`.
    pub struct_size: u32,
    /// Items the host allocated.
    pub capacity: u32,
    /// Items the plugin wrote (set by the plugin, at most `capacity`).
    pub count: u32,
    /// `capacity` items, host-owned.
    pub items: *mut RvMetric,
}

/// Host sink for a plugin's saved state. `write` may be called any number of times; each call
/// appends `len` bytes and returns `RV_OK` or an error that the plugin must pass on.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvWriter {
    /// `sizeof(rv_writer_t)`.
    pub struct_size: u32,
    /// Host context, passed back to `write`.
    pub ctx: *mut c_void,
    /// Appends bytes. [instance-serial]
    pub write:
        Option<unsafe extern "C" fn(ctx: *mut c_void, data: *const u8, len: usize) -> RvStatus>,
}

/// Services the host offers a plugin instance. Owned by the host; outlives every instance
/// created with it. Plugins must not call it from inside `create`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvHost {
    /// `sizeof(rv_host_t)`.
    pub struct_size: u32,
    /// The host's ABI version (`RV_ABI_VERSION`).
    pub abi_version: u32,
    /// Host context, passed back to callbacks.
    pub host_data: *mut c_void,
    /// Logs a NUL-terminated UTF-8 message at a `RV_LOG_*` severity. May be NULL. [any-thread]
    pub log:
        Option<unsafe extern "C" fn(host_data: *mut c_void, level: u32, message: *const c_char)>,
}

/// An opaque plugin instance, created and destroyed by the plugin's vtable. (Not `repr(C)`, so
/// the header declares it as an incomplete type.)
pub struct RvInstance {
    _private: [u8; 0],
}

/// Describes one plugin of a library. Owned by the library; valid for the life of the process.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvDescriptor {
    /// `sizeof(rv_descriptor_t)`.
    pub struct_size: u32,
    /// `RV_KIND_EXPLORER`, `RV_KIND_PLANNER` or `RV_KIND_ENV`.
    pub kind: u32,
    /// `RV_CAP_*` bits; each capability bit must match a non-NULL vtable function.
    pub flags: u64,
    /// Reverse-DNS id, e.g. `org.reverie.explorer.lbs`; unique across all loaded libraries.
    pub id: *const c_char,
    /// Semantic version of the plugin, e.g. `1.2.0`.
    pub version: *const c_char,
    /// Short human-readable name.
    pub name: *const c_char,
    /// One-line description.
    pub description: *const c_char,
    /// Number of entries in `inputs`.
    pub input_count: u32,
    /// Names of the host tensors the plugin needs (explorers: from the world model; see docs/plugins.md).
    pub inputs: *const *const c_char,
    /// Points at the `rv_explorer_vtable_t`, `rv_planner_vtable_t` or `rv_env_vtable_t` for `kind`.
    pub vtable: *const c_void,
}

/// What `rv_plugin_entry` returns. Owned by the library; valid for the life of the process.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvPluginEntry {
    /// `sizeof(rv_plugin_entry_t)`.
    pub struct_size: u32,
    /// The ABI version this entry serves (equal to the host's request).
    pub abi_version: u32,
    /// Version string of the SDK or header the library was built with (a canary for diagnostics).
    pub sdk_version: *const c_char,
    /// Number of descriptors.
    pub plugin_count: u32,
    /// `plugin_count` descriptors.
    pub plugins: *const RvDescriptor,
}

/// The exported entry point, `rv_plugin_entry`. The host passes the ABI version it speaks; the
/// plugin writes the highest version it speaks to `plugin_abi_version` (never NULL) and returns
/// its entry, or NULL when it cannot serve `host_abi_version`. [any-thread] Must be cheap.
pub type RvPluginEntryFn = unsafe extern "C" fn(
    host_abi_version: u32,
    plugin_abi_version: *mut u32,
) -> *const RvPluginEntry;

/// Shapes an explorer is created with.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct RvExplorerDims {
    /// `sizeof(rv_explorer_dims_t)`.
    pub struct_size: u32,
    /// Model feature size: `deter_dim + stoch_dim`.
    pub feat_dim: u32,
    /// Deterministic (GRU) state size.
    pub deter_dim: u32,
    /// Flattened stochastic state size (classes × categories for discrete latents).
    pub stoch_dim: u32,
    /// Encoder embedding size.
    pub embed_dim: u32,
    /// Action size.
    pub action_dim: u32,
    /// Seed for the plugin's own randomness.
    pub seed: u64,
    /// The observation the world model sees, one step of the `obs` input: pixels
    /// `[obs_channels, obs_height, obs_width]`, or a state vector of `obs_state_dim` (the other
    /// fields 0). Appended to ABI v1: a host whose `struct_size` ends before it gave no shape
    /// (the SDK shim then passes zeros).
    pub obs_channels: u32,
    /// See `obs_channels`.
    pub obs_height: u32,
    /// See `obs_channels`.
    pub obs_width: u32,
    /// See `obs_channels`.
    pub obs_state_dim: u32,
    /// Where the host's networks run, `RV_DEVICE_CPU` or `RV_DEVICE_CUDA`: a hint for where the
    /// plugin trains its own (its inputs and outputs stay host memory whichever it picks).
    /// Appended to ABI v1: a host whose `struct_size` ends before it means the CPU.
    pub device: u32,
    /// The GPU's ordinal for `RV_DEVICE_CUDA` (0 otherwise).
    pub device_ordinal: u32,
}

/// The explorer vtable. Required: `create`, `destroy`, `last_error`, `train`. The rest are optional
/// (NULL) and announced by `RV_CAP_*` flags.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvExplorerVtable {
    /// `sizeof(rv_explorer_vtable_t)`.
    pub struct_size: u32,
    /// Creates an instance from a TOML config (may be empty). On error writes a NUL-terminated
    /// message of at most `error_capacity` bytes to `error` and leaves `out_instance` untouched.
    /// [any-thread]
    pub create: Option<
        unsafe extern "C" fn(
            host: *const RvHost,
            config_toml: *const c_char,
            dims: *const RvExplorerDims,
            out_instance: *mut *mut RvInstance,
            error: *mut c_char,
            error_capacity: usize,
        ) -> RvStatus,
    >,
    /// Destroys an instance; accepts NULL. [control-thread]
    pub destroy: Option<unsafe extern "C" fn(instance: *mut RvInstance)>,
    /// The message of the last failed call, NUL-terminated UTF-8, owned by the instance and valid
    /// until its next call; never NULL. [instance-serial]
    pub last_error: Option<unsafe extern "C" fn(instance: *const RvInstance) -> *const c_char>,
    /// Trains the explorer's own networks on a replayed batch (`inputs` named as declared, each
    /// `[B, T, ...]`) and writes scalar metrics. [instance-serial]
    pub train: Option<
        unsafe extern "C" fn(
            instance: *mut RvInstance,
            inputs: *const RvTensorList,
            metrics: *mut RvMetrics,
        ) -> RvStatus,
    >,
    /// Intrinsic reward for a replayed batch, written to the host-allocated `out_reward` `[B, T]`.
    /// [instance-serial]
    pub relabel: Option<
        unsafe extern "C" fn(
            instance: *mut RvInstance,
            inputs: *const RvTensorList,
            out_reward: *const RvTensor,
        ) -> RvStatus,
    >,
    /// Intrinsic reward for imagined sequences (`inputs` `[N, T, ...]`), written to `out_reward`
    /// `[N, T]`. [instance-serial]
    pub reward: Option<
        unsafe extern "C" fn(
            instance: *mut RvInstance,
            inputs: *const RvTensorList,
            out_reward: *const RvTensor,
        ) -> RvStatus,
    >,
    /// Vector-Jacobian product of `reward`: given `grad_reward` = dL/dreward `[N, T]`, writes dL/dx
    /// for each tensor named in `out_grads` (host-allocated, same names and shapes as the
    /// corresponding inputs). [instance-serial]
    pub reward_vjp: Option<
        unsafe extern "C" fn(
            instance: *mut RvInstance,
            inputs: *const RvTensorList,
            grad_reward: *const RvTensor,
            out_grads: *const RvTensorList,
        ) -> RvStatus,
    >,
    /// Size of the policy context (a skill); 0 when there is none. [instance-serial]
    pub context_dim: Option<unsafe extern "C" fn(instance: *const RvInstance) -> u32>,
    /// Samples a fresh context into `out_context` `[context_dim]` (episode start). [instance-serial]
    pub sample_context: Option<
        unsafe extern "C" fn(instance: *mut RvInstance, out_context: *const RvTensor) -> RvStatus,
    >,
    /// Writes the instance's state through `writer`. [instance-serial]
    pub save: Option<
        unsafe extern "C" fn(instance: *const RvInstance, writer: *const RvWriter) -> RvStatus,
    >,
    /// Restores state written by `save` from `len` host-owned bytes. [instance-serial]
    pub load: Option<
        unsafe extern "C" fn(instance: *mut RvInstance, data: *const u8, len: usize) -> RvStatus,
    >,
    /// Chooses the context that best solves the task whose rewards `inputs` hold, writing it to
    /// `out_context` `[context_dim]` (fine-tuning a skill agent). `inputs` are `N` replayed steps:
    /// `feat` `[N, F]` (posterior features), `reward` `[N]` (the task's reward) and `log_lik`
    /// `[N, K]` (the log-likelihood of each step's replayed action under the policy conditioned
    /// on the unit context e_k, K = `context_dim`). Appended to ABI v1: the host reads it only
    /// when `struct_size` covers it. [instance-serial]
    pub regress_context: Option<
        unsafe extern "C" fn(
            instance: *mut RvInstance,
            inputs: *const RvTensorList,
            out_context: *const RvTensor,
        ) -> RvStatus,
    >,
}

/// What a planner is created with.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvPlannerSpec {
    /// `sizeof(rv_planner_spec_t)`.
    pub struct_size: u32,
    /// Action size A.
    pub action_dim: u32,
    /// Seed for the planner's own randomness.
    pub seed: u64,
    /// `A` lower bounds, host-owned, valid during `create`.
    pub action_low: *const f32,
    /// `A` upper bounds, host-owned, valid during `create`.
    pub action_high: *const f32,
}

/// The host's world model as a planner sees it, valid during one `plan` call. Both callbacks start
/// from the host's current belief state and are [instance-serial] with the planner's call. The
/// model contract in full (each call's meaning, errors, the budget) is written once, in the Rust
/// SDK's docs of `reverie_sdk::Model`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvModel {
    /// `sizeof(rv_model_t)`.
    pub struct_size: u32,
    /// Action size A.
    pub action_dim: u32,
    /// Host context, passed back to the callbacks.
    pub model_data: *mut c_void,
    /// Scores `n` action sequences `actions` `[n, horizon, A]`: imagined reward sum plus the
    /// bootstrapped value, into `out_returns` `[n]`.
    pub evaluate: Option<
        unsafe extern "C" fn(
            model_data: *mut c_void,
            actions: *const f32,
            n: u32,
            horizon: u32,
            out_returns: *mut f32,
        ) -> RvStatus,
    >,
    /// Rolls the host policy out for `n` trajectories of `horizon` steps (`sample` 0: policy mean,
    /// 1: sampled) and writes the actions `[n, horizon, A]` to `out_actions`.
    pub policy_rollout: Option<
        unsafe extern "C" fn(
            model_data: *mut c_void,
            n: u32,
            horizon: u32,
            sample: u32,
            out_actions: *mut f32,
        ) -> RvStatus,
    >,
    /// Wall-clock time the `plan` call may take, in nanoseconds from its start (0: no budget).
    /// An anytime planner stops refining when the next iteration would not fit and returns its
    /// best plan so far. Appended: read it only when `struct_size` covers it.
    pub budget_ns: u64,
}

/// The planner vtable. Required: every function except `save` and `load`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvPlannerVtable {
    /// `sizeof(rv_planner_vtable_t)`.
    pub struct_size: u32,
    /// Creates an instance; error convention as `rv_explorer_vtable_t.create`. [any-thread]
    pub create: Option<
        unsafe extern "C" fn(
            host: *const RvHost,
            config_toml: *const c_char,
            spec: *const RvPlannerSpec,
            out_instance: *mut *mut RvInstance,
            error: *mut c_char,
            error_capacity: usize,
        ) -> RvStatus,
    >,
    /// Destroys an instance; accepts NULL. [control-thread]
    pub destroy: Option<unsafe extern "C" fn(instance: *mut RvInstance)>,
    /// As `rv_explorer_vtable_t.last_error`. [instance-serial]
    pub last_error: Option<unsafe extern "C" fn(instance: *const RvInstance) -> *const c_char>,
    /// Episode start: forgets the warm start. [instance-serial]
    pub reset: Option<unsafe extern "C" fn(instance: *mut RvInstance) -> RvStatus>,
    /// Chooses an action with `model` in `mode` (`RV_PLAN_*`) and writes it to the host-allocated
    /// `out_action` `[A]`. [instance-serial]
    pub plan: Option<
        unsafe extern "C" fn(
            instance: *mut RvInstance,
            model: *const RvModel,
            mode: u32,
            out_action: *mut f32,
        ) -> RvStatus,
    >,
    /// As `rv_explorer_vtable_t.save`. [instance-serial]
    pub save: Option<
        unsafe extern "C" fn(instance: *const RvInstance, writer: *const RvWriter) -> RvStatus,
    >,
    /// As `rv_explorer_vtable_t.load`. [instance-serial]
    pub load: Option<
        unsafe extern "C" fn(instance: *mut RvInstance, data: *const u8, len: usize) -> RvStatus,
    >,
}

/// What an environment instance offers; fixed for the life of the instance.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RvEnvSpec {
    /// `sizeof(rv_env_spec_t)`.
    pub struct_size: u32,
    /// Action size; actions are normalised to [-1, 1].
    pub action_dim: u32,
    /// Pixel observation height (0: no pixels).
    pub obs_height: u32,
    /// Pixel observation width.
    pub obs_width: u32,
    /// Pixel channels (3 for RGB; 0: no pixels).
    pub obs_channels: u32,
    /// Flat state observation size (0: no state observation).
    pub state_dim: u32,
    /// Physics steps per agent step.
    pub action_repeat: u32,
    /// Agent steps per episode (the time limit).
    pub max_steps: u32,
    /// Reserved for `RV_ENV_*` flags; 0 in ABI 1.
    pub flags: u64,
}

/// Host-allocated observation buffers. A NULL buffer means the host does not want that part.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvObs {
    /// `sizeof(rv_obs_t)`.
    pub struct_size: u32,
    /// `obs_height * obs_width * obs_channels` bytes, row-major HWC.
    pub pixels: *mut u8,
    /// `state_dim` floats.
    pub state: *mut f32,
}

/// The scalar outcome of one agent step.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RvStepResult {
    /// `sizeof(rv_step_result_t)`.
    pub struct_size: u32,
    /// Task reward summed over the action repeat (0 in reward-free mode).
    pub reward: f32,
    /// 0 at a terminal state, else 1.
    pub discount: f32,
    /// 1 on the first observation of an episode (set by `reset`), else 0.
    pub is_first: u8,
    /// 1 on the last step of an episode (time limit or terminal).
    pub is_last: u8,
    /// 1 when the episode ended in a terminal state (not a time limit).
    pub is_terminal: u8,
}

/// The environment vtable. Required: every function except `save` and `load`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct RvEnvVtable {
    /// `sizeof(rv_env_vtable_t)`.
    pub struct_size: u32,
    /// Creates an instance from a TOML config (task, seed, sizes, ...); error convention as
    /// `rv_explorer_vtable_t.create`. [any-thread]
    pub create: Option<
        unsafe extern "C" fn(
            host: *const RvHost,
            config_toml: *const c_char,
            out_instance: *mut *mut RvInstance,
            error: *mut c_char,
            error_capacity: usize,
        ) -> RvStatus,
    >,
    /// Destroys an instance; accepts NULL. [control-thread]
    pub destroy: Option<unsafe extern "C" fn(instance: *mut RvInstance)>,
    /// As `rv_explorer_vtable_t.last_error`. [instance-serial]
    pub last_error: Option<unsafe extern "C" fn(instance: *const RvInstance) -> *const c_char>,
    /// Writes the instance's spec. [instance-serial]
    pub spec: Option<
        unsafe extern "C" fn(instance: *const RvInstance, out_spec: *mut RvEnvSpec) -> RvStatus,
    >,
    /// Starts an episode and writes its first observation. [instance-serial]
    pub reset:
        Option<unsafe extern "C" fn(instance: *mut RvInstance, obs: *const RvObs) -> RvStatus>,
    /// Applies `action` (`action_len` finite floats in [-1, 1]), writes the next observation and
    /// the result. [instance-serial]
    pub step: Option<
        unsafe extern "C" fn(
            instance: *mut RvInstance,
            action: *const f32,
            action_len: u32,
            obs: *const RvObs,
            out_result: *mut RvStepResult,
        ) -> RvStatus,
    >,
    /// As `rv_explorer_vtable_t.save` (physics and RNG state). [instance-serial]
    pub save: Option<
        unsafe extern "C" fn(instance: *const RvInstance, writer: *const RvWriter) -> RvStatus,
    >,
    /// As `rv_explorer_vtable_t.load`. [instance-serial]
    pub load: Option<
        unsafe extern "C" fn(instance: *mut RvInstance, data: *const u8, len: usize) -> RvStatus,
    >,
}

/// Asserts at compile time that a type has the size and field offsets ABI 1 froze.
macro_rules! assert_layout {
    ($ty:ty, $size:expr, $($field:ident @ $off:expr),* $(,)?) => {
        const _: () = assert!(core::mem::size_of::<$ty>() == $size);
        $(const _: () = assert!(core::mem::offset_of!($ty, $field) == $off);)*
    };
}

#[cfg(target_pointer_width = "64")]
mod layout {
    use super::*;
    assert_layout!(RvTensor, 72, struct_size @ 0, dtype @ 4, rank @ 8, device @ 12, shape @ 16, data @ 64);
    assert_layout!(RvNamedTensor, 80, name @ 0, tensor @ 8);
    assert_layout!(RvTensorList, 16, struct_size @ 0, count @ 4, items @ 8);
    assert_layout!(RvMetric, 56, name @ 0, value @ 48);
    assert_layout!(RvMetrics, 24, struct_size @ 0, capacity @ 4, count @ 8, items @ 16);
    assert_layout!(RvWriter, 24, struct_size @ 0, ctx @ 8, write @ 16);
    assert_layout!(RvHost, 24, struct_size @ 0, abi_version @ 4, host_data @ 8, log @ 16);
    assert_layout!(RvDescriptor, 72, struct_size @ 0, kind @ 4, flags @ 8, id @ 16, version @ 24,
        name @ 32, description @ 40, input_count @ 48, inputs @ 56, vtable @ 64);
    assert_layout!(RvPluginEntry, 32, struct_size @ 0, abi_version @ 4, sdk_version @ 8,
        plugin_count @ 16, plugins @ 24);
    assert_layout!(RvExplorerDims, 56, struct_size @ 0, feat_dim @ 4, deter_dim @ 8, stoch_dim @ 12,
        embed_dim @ 16, action_dim @ 20, seed @ 24, obs_channels @ 32, obs_height @ 36,
        obs_width @ 40, obs_state_dim @ 44, device @ 48, device_ordinal @ 52);
    assert_layout!(RvExplorerVtable, 104, struct_size @ 0, create @ 8, destroy @ 16, last_error @ 24,
        train @ 32, relabel @ 40, reward @ 48, reward_vjp @ 56, context_dim @ 64, sample_context @ 72,
        save @ 80, load @ 88, regress_context @ 96);
    assert_layout!(RvPlannerSpec, 32, struct_size @ 0, action_dim @ 4, seed @ 8, action_low @ 16,
        action_high @ 24);
    assert_layout!(RvModel, 40, struct_size @ 0, action_dim @ 4, model_data @ 8, evaluate @ 16,
        policy_rollout @ 24, budget_ns @ 32);
    assert_layout!(RvPlannerVtable, 64, struct_size @ 0, create @ 8, destroy @ 16, last_error @ 24,
        reset @ 32, plan @ 40, save @ 48, load @ 56);
    assert_layout!(RvEnvSpec, 40, struct_size @ 0, action_dim @ 4, obs_height @ 8, obs_width @ 12,
        obs_channels @ 16, state_dim @ 20, action_repeat @ 24, max_steps @ 28, flags @ 32);
    assert_layout!(RvObs, 24, struct_size @ 0, pixels @ 8, state @ 16);
    assert_layout!(RvStepResult, 16, struct_size @ 0, reward @ 4, discount @ 8, is_first @ 12,
        is_last @ 13, is_terminal @ 14);
    assert_layout!(RvEnvVtable, 72, struct_size @ 0, create @ 8, destroy @ 16, last_error @ 24,
        spec @ 32, reset @ 40, step @ 48, save @ 56, load @ 64);
}

/// Sizes of every ABI struct, for layout comparisons against a C compiler (tests/c/layout.c).
pub const LAYOUT_SIZES: &[(&str, usize)] = &[
    ("rv_tensor_t", core::mem::size_of::<RvTensor>()),
    ("rv_named_tensor_t", core::mem::size_of::<RvNamedTensor>()),
    ("rv_tensor_list_t", core::mem::size_of::<RvTensorList>()),
    ("rv_metric_t", core::mem::size_of::<RvMetric>()),
    ("rv_metrics_t", core::mem::size_of::<RvMetrics>()),
    ("rv_writer_t", core::mem::size_of::<RvWriter>()),
    ("rv_host_t", core::mem::size_of::<RvHost>()),
    ("rv_descriptor_t", core::mem::size_of::<RvDescriptor>()),
    ("rv_plugin_entry_t", core::mem::size_of::<RvPluginEntry>()),
    ("rv_explorer_dims_t", core::mem::size_of::<RvExplorerDims>()),
    (
        "rv_explorer_vtable_t",
        core::mem::size_of::<RvExplorerVtable>(),
    ),
    ("rv_planner_spec_t", core::mem::size_of::<RvPlannerSpec>()),
    ("rv_model_t", core::mem::size_of::<RvModel>()),
    (
        "rv_planner_vtable_t",
        core::mem::size_of::<RvPlannerVtable>(),
    ),
    ("rv_env_spec_t", core::mem::size_of::<RvEnvSpec>()),
    ("rv_obs_t", core::mem::size_of::<RvObs>()),
    ("rv_step_result_t", core::mem::size_of::<RvStepResult>()),
    ("rv_env_vtable_t", core::mem::size_of::<RvEnvVtable>()),
];
