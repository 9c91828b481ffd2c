//! # reverie-sdk
//!
//! The stable C ABI (version 1) between the reverie runtime and its plugins: explorers, planners
//! and environments, loaded at run time from shared libraries.
//!
//! - [`abi`]: the `repr(C)` structs, vtables, status codes and flags. `include/reverie.h` is
//!   generated from it and is what C plugins compile against.
//! - [`author`]: the safe Rust authoring layer: implement [`Explorer`], [`Planner`] or [`Env`] and
//!   call [`export_plugins!`]; the SDK writes the `extern "C"` shims, each inside `catch_unwind`.
//! - [`build`]: for a plugin crate's `build.rs`, installs its `plugin.toml` manifest beside the
//!   built library so that hosts can list it without loading it.
//!
//! The SDK has no dependencies, so C-minded and non-candle plugins stay light.
#![deny(missing_docs)]
#![deny(unsafe_op_in_unsafe_fn)]

pub mod abi;
pub mod author;
pub mod build;

pub use abi::*;
pub use author::{
    Env, Explorer, Meta, Model, ObsBuffers, Planner, PlannerSpec, PluginError, PluginResult, Step,
};
