//! The `dyna-mpc` planner: the reference's Dyna-MPC (reference notes §10, `DreamerAgent.plan`).
//! Each `plan` call draws 25 trajectories from the host policy, refines a Gaussian over 5-step
//! action sequences for 12 iterations with 512 samples and 64 softmax-weighted elites, scoring
//! every candidate with the host's `evaluate` (for Dyna-MPC the host returns the λ-return R₁ with
//! the slow critic), and returns the first action of one elite drawn from the weights. The mean is
//! kept, shifted one step, as the next call's warm start until `reset`. The iteration lives in
//! `reverie-planner-common` (shared with `mppi`); see README.md for the keys and the quirks.

use reverie_planner_common::{Cem, CemConfig};
use reverie_sdk::{Meta, Model, Planner, PlannerSpec, PluginResult};

/// The plugin id.
pub const ID: &str = "org.reverie.planner.dyna_mpc";

/// A Dyna-MPC instance: settings, RNG, warm start and buffers.
pub struct DynaMpc {
    cem: Cem,
}

impl Planner for DynaMpc {
    const META: Meta = Meta {
        id: c"org.reverie.planner.dyna_mpc",
        version: c"0.1.0",
        name: c"dyna-mpc",
        description:
            c"Dyna-MPC: CEM/MPPI over the host model with actor proposals and a shifted warm start",
        inputs: &[],
        extra_flags: 0,
    };
    const HAS_STATE: bool = true;

    fn create(config_toml: &str, spec: &PlannerSpec) -> PluginResult<Self> {
        let cfg = CemConfig::parse(config_toml, CemConfig::DYNA_MPC, "dyna-mpc")?;
        Ok(Self {
            cem: Cem::new("dyna-mpc", cfg, spec)?,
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

reverie_sdk::export_plugins!(planner: DynaMpc);
