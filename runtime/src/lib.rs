//! # reverie
//!
//! The core runtime: it loads explorers, planners and environments as C-ABI plugins
//! ([`plugin`]) and trains a DreamerV2 world model ([`model`], [`behavior`], [`train`]): on an
//! env's reward, reward-free with an explorer ([`train::explore`]), or fine-tuned on a task from
//! a pre-training snapshot, acting with the actor or a planner plugin (Dyna-MPC, MPPI, actor;
//! [`train::plan`]). The runtime never links MuJoCo or any explorer/planner code. [`agent`]
//! serves a trained checkpoint to a host application, one action per observation (the step API,
//! [`Agent`]; its C and Python bindings are the `reverie-capi` and `reverie-python` crates).
#![deny(unsafe_op_in_unsafe_fn)]

pub mod agent;
pub mod behavior;
pub mod checkpoint;
pub mod cli;
pub mod files;
pub mod model;
pub mod plugin;
pub mod protocol;
pub mod replay;
pub mod train;

pub use agent::{
    Agent, AgentError, AgentErrorKind, AgentOptions, AgentSpec, AgentState, Observation,
};
