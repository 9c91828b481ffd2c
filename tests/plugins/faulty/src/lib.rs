//! Plugins that misbehave on purpose. No manifest: the tests load the library by path.
//!
//! - `org.reverie.test.panicky`: its `train` panics; with config `panic_in_create = true` its
//!   `create` panics.
//! - `org.reverie.test.nan`: its `reward` writes NaN at index 1 (the SDK does not check explorer
//!   outputs, so the host wrapper must).
//! - `org.reverie.test.nan_planner`: its action is NaN (the SDK shim catches it).

use reverie_sdk::author::{Inputs, OutTensor};
use reverie_sdk::{Explorer, Meta, Model, Planner, PlannerSpec, PluginResult, RvExplorerDims};

/// Panics in `train` (or in `create`).
pub struct Panicky;

impl Explorer for Panicky {
    const META: Meta = Meta {
        id: c"org.reverie.test.panicky",
        version: c"0.0.1",
        name: c"panicky",
        description: c"panics on purpose",
        inputs: &[],
        extra_flags: 0,
    };

    fn create(config_toml: &str, _dims: &RvExplorerDims) -> PluginResult<Self> {
        if config_toml.contains("panic_in_create = true") {
            panic!("create was told to panic");
        }
        Ok(Self)
    }

    fn train(&mut self, _inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let v: Vec<u32> = Vec::new();
        let _ = v[3]; // index out of bounds, on purpose
        Ok(vec![])
    }
}

/// Writes NaN into its reward.
pub struct NanReward;

impl Explorer for NanReward {
    const META: Meta = Meta {
        id: c"org.reverie.test.nan",
        version: c"0.0.1",
        name: c"nan",
        description: c"writes NaN rewards on purpose",
        inputs: &[],
        extra_flags: 0,
    };
    const HAS_REWARD: bool = true;

    fn create(_config_toml: &str, _dims: &RvExplorerDims) -> PluginResult<Self> {
        Ok(Self)
    }

    fn train(&mut self, _inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        Ok(vec![])
    }

    fn reward(&mut self, _inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        out.data.fill(0.5);
        out.data[1] = f32::NAN;
        Ok(())
    }
}

/// Plans a NaN action.
pub struct NanPlanner;

impl Planner for NanPlanner {
    const META: Meta = Meta {
        id: c"org.reverie.test.nan_planner",
        version: c"0.0.1",
        name: c"nan planner",
        description: c"plans NaN on purpose",
        inputs: &[],
        extra_flags: 0,
    };

    fn create(_config_toml: &str, _spec: &PlannerSpec) -> PluginResult<Self> {
        Ok(Self)
    }

    fn reset(&mut self) -> PluginResult<()> {
        Ok(())
    }

    fn plan(&mut self, _model: &Model<'_>, _explore: bool, action: &mut [f32]) -> PluginResult<()> {
        action.fill(f32::NAN);
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Panicky, explorer: NanReward, planner: NanPlanner);
