//! # reverie
//!
//! The core runtime: it loads explorers, planners and environments as C-ABI plugins
//! ([`plugin`]) and trains a DreamerV2 world model ([`model`], [`behavior`], [`train`]): on an
//! env's reward, or reward-free with an explorer ([`train::explore`]). The runtime never links
//! MuJoCo or any explorer/planner code. [`agent`] serves a trained checkpoint to a host
//! application (the step API).
#![deny(unsafe_op_in_unsafe_fn)]

pub mod agent;
pub mod behavior;
pub mod checkpoint;
pub mod cli;
pub mod model;
pub mod plugin;
pub mod replay;
pub mod train;

pub use agent::{
    Agent, AgentError, AgentErrorKind, AgentOptions, AgentSpec, AgentState, Observation,
};
