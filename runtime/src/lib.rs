//! # reverie
//!
//! The core runtime: it loads explorers, planners and environments as C-ABI plugins
//! ([`plugin`]), and (in later modules) trains a DreamerV2 world model with them and serves it
//! through a step API. The runtime never links MuJoCo or any explorer/planner code.

pub mod behavior;
pub mod checkpoint;
pub mod cli;
pub mod model;
pub mod plugin;
pub mod replay;
pub mod train;
