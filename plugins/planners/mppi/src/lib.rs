//! The `mppi` planner: pure sampling MPC for the zero-shot planning analysis. The same iteration
//! as `dyna-mpc` (reverie-planner-common) with 1000 samples, 100 elites, horizon 15 and no policy
//! proposals (the host policy is never called); the host's `evaluate` scores a sequence with the
//! reward head alone (no value). Warm start, elite draw and exploration noise as in Dyna-MPC; see
//! README.md.

use reverie_planner_common::{Cem, CemConfig};
use reverie_sdk::{Meta, Model, Planner, PlannerSpec, PluginResult};

/// The plugin id.
pub const ID: &str = "org.reverie.planner.mppi";

/// An MPPI instance: settings, RNG, warm start and buffers.
pub struct Mppi {
    cem: Cem,
}

impl Planner for Mppi {
    const META: Meta = Meta {
        id: c"org.reverie.planner.mppi",
        version: c"0.1.0",
        name: c"mppi",
        description: c"MPPI: sampling MPC over the host model (reward head only), no policy proposals, shifted warm start",
        inputs: &[],
        extra_flags: 0,
    };
    const HAS_STATE: bool = true;

    fn create(config_toml: &str, spec: &PlannerSpec) -> PluginResult<Self> {
        let cfg = CemConfig::parse(config_toml, CemConfig::MPPI, "mppi")?;
        Ok(Self {
            cem: Cem::new("mppi", cfg, spec)?,
        })
    }

    fn reset(&mut self) -> PluginResult<()> {
        self.cem.reset();
        Ok(())
    }

    fn plan(&mut self, model: &Model<'_>, explore: bool, action: &mut [f32]) -> PluginResult<()> {
        self.cem.plan(&mut { model }, explore, action)
    }

    fn save(&self) -> PluginResult<Vec<u8>> {
        Ok(self.cem.save(ID))
    }

    fn load(&mut self, blob: &[u8]) -> PluginResult<()> {
        self.cem.load(ID, blob)
    }
}

reverie_sdk::export_plugins!(planner: Mppi);
