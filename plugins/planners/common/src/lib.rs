//! The shared core of reverie's sampling MPC planners (see README.md): the reference notes §10
//! iteration ([`Cem`]), its TOML config ([`CemConfig`]), the planner's seeded RNG
//! ([`PlannerRng`]) and state blob, and a harness that drives a planner plugin through its C vtable with a quadratic
//! toy model ([`testing`]). An `rlib` only: each plugin crate carries its own descriptor.
#![deny(unsafe_op_in_unsafe_fn)]

mod cem;
mod config;
mod rng;
pub mod testing;

pub use cem::{Cem, PlanModel, Trace};
pub use config::CemConfig;
pub use rng::{PlannerNoise, PlannerRng};
