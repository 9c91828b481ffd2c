//! # reverie-env-dmc
//!
//! The twelve URLB tasks (`walker_{stand,walk,run,flip}`, `quadruped_{stand,walk,run,jump}`,
//! `jaco_reach_{top_left,top_right,bottom_left,bottom_right}`) on MuJoCo 3.17.0 through
//! mujoco-rs, as a reverie env plugin.
//! Semantics follow dm_control 1.0.50 + URLB (docs/task-notes.md): legacy stepping,
//! resets with actuation disabled, quadruped `make_model` edits and height search, URLB's action
//! rescaling, `rewards.tolerance`, action repeat summing rewards, 1000 control steps per episode
//! (Jaco 250) with no terminal states, pixels from MuJoCo's own renderer (headless EGL); Jaco's
//! composer initialisation (grasp, IK, brick placement and settling) is ported in [`jaco`].
//!
//! Layout: [`tolerance`], [`rng`], [`tasks`], [`physics`] and [`jaco`] hold the logic; [`env::DmcEnv`] is
//! the env as plain Rust; `abi` is the thin layer over `reverie_sdk::Env`.

mod abi;
pub mod env;
pub mod error;
pub mod jaco;
mod libm;
pub mod physics;
#[cfg(feature = "render")]
pub mod render;
pub mod rng;
pub mod tasks;
pub mod tolerance;

pub use abi::{rv_plugin_entry, DmcPlugin};
pub use env::{DmcConfig, DmcEnv, ObsOut, RenderMode, StepOutcome};
pub use error::DmcError;
pub use tasks::{Domain, Task};
