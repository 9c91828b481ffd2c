//! The `actor` planner: no search, the action is the host policy's (sampled while exploring, the
//! mean in evaluation). It is Dreamer's own way of acting, and the baseline the MPC planners beat.

use reverie_sdk::author::expect_empty_config;
use reverie_sdk::{Meta, Model, Planner, PlannerSpec, PluginError, PluginResult};

/// Stateless pass-through to the host policy.
pub struct ActorPlanner {
    action_dim: usize,
}

impl Planner for ActorPlanner {
    const META: Meta = Meta {
        id: c"org.reverie.planner.actor",
        version: c"0.1.0",
        name: c"actor",
        description: c"Acts with the host policy: sampled while exploring, its mean in evaluation",
        inputs: &[],
        extra_flags: 0,
    };

    fn create(config_toml: &str, spec: &PlannerSpec) -> PluginResult<Self> {
        expect_empty_config(config_toml, "the actor planner")?;
        Ok(Self {
            action_dim: spec.action_dim,
        })
    }

    fn reset(&mut self) -> PluginResult<()> {
        Ok(())
    }

    fn plan(&mut self, model: &Model<'_>, explore: bool, action: &mut [f32]) -> PluginResult<()> {
        if model.action_dim() != self.action_dim {
            return Err(PluginError::invalid(format!(
                "model actions have {} dims, the planner was created for {}",
                model.action_dim(),
                self.action_dim
            )));
        }
        model.policy_rollout(1, 1, explore, action)
    }
}

reverie_sdk::export_plugins!(planner: ActorPlanner);
