//! Training: the Dreamer learner, the run configuration and presets, the training loop with
//! checkpoints and exact resume, metrics sinks and PNG reports.

pub mod config;
pub mod dreamer;
pub mod explore;
pub mod metrics;
pub mod obs;
pub mod plan;
pub mod report;
pub mod run;

pub use config::Config;
pub use run::{Phase, RunOptions, Trainer};
