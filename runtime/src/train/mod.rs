//! Training: the Dreamer learner, the run configuration and presets, the training loop with
//! checkpoints and exact resume, metrics sinks and PNG reports.

pub mod config;
pub mod dreamer;
pub mod metrics;
pub mod report;
pub mod run;

pub use config::Config;
pub use run::{RunOptions, Trainer};
