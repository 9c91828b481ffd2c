//! The plugin host: discovery, loading, the ABI handshake, and safe wrappers over the vtables.
//!
//! ```no_run
//! use reverie::plugin::Registry;
//! let registry = Registry::discover_default()?;
//! let mut env = registry.env("org.reverie.env.pointmass", "seed = 1")?;
//! let mut obs = env.observation_buffers();
//! env.reset(&mut obs)?;
//! let step = env.step(&[0.1, -0.2], &mut obs)?;
//! println!("reward {}", step.reward);
//! # Ok::<(), reverie::plugin::PluginError>(())
//! ```
//!
//! Libraries are found through manifests (`lib<name>.plugin.toml` beside `lib<name>.so`) in the
//! search path: the folders of `REVERIE_PLUGIN_PATH`, then the folder of the running executable
//! (the workspace's build output). Listing reads manifests only; a library is loaded (and never
//! unloaded) when one of its plugins is first used or checked.

mod elf;
mod error;
mod instance;
mod library;
mod manifest;
mod registry;

pub use error::{status_name, PluginError};
pub use instance::{Env, EnvObs, EnvStep, Explorer, Planner, PlanningModel};
pub use library::{Descriptor, Library};
pub use manifest::{Manifest, ManifestPlugin};
pub use registry::{default_search_path, Listed, Registry, PLUGIN_PATH_VAR};

use std::fmt;

/// The three kinds of plugin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Intrinsic reward for pre-training.
    Explorer,
    /// Action selection from model callbacks.
    Planner,
    /// Environment.
    Env,
}

impl Kind {
    /// From an `RV_KIND_*` code.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            reverie_sdk::RV_KIND_EXPLORER => Some(Kind::Explorer),
            reverie_sdk::RV_KIND_PLANNER => Some(Kind::Planner),
            reverie_sdk::RV_KIND_ENV => Some(Kind::Env),
            _ => None,
        }
    }
}

impl Kind {
    /// The kind with its indefinite article ("an explorer", "a planner", "an env").
    pub fn with_article(self) -> &'static str {
        match self {
            Kind::Explorer => "an explorer",
            Kind::Planner => "a planner",
            Kind::Env => "an env",
        }
    }
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Kind::Explorer => "explorer",
            Kind::Planner => "planner",
            Kind::Env => "env",
        })
    }
}
