//! The thin ABI layer: [`DmcEnv`] behind `reverie_sdk::Env`, exported as `rv_plugin_entry`.

use reverie_sdk::{
    Env, Meta, ObsBuffers, PluginError, PluginResult, RvEnvSpec, Step, RV_ERR_CONFIG,
    RV_ERR_INTERNAL, RV_ERR_INVALID_ARGUMENT, RV_ERR_IO, RV_ERR_NON_FINITE, RV_ERR_STATE,
};

use crate::env::{DmcEnv, ObsOut};
use crate::error::DmcError;

impl From<DmcError> for PluginError {
    fn from(e: DmcError) -> Self {
        let status = match &e {
            DmcError::Config(_) => RV_ERR_CONFIG,
            DmcError::MissingAssets(_) | DmcError::Renderer(_) => RV_ERR_IO,
            DmcError::InvalidInput(_) => RV_ERR_INVALID_ARGUMENT,
            DmcError::NonFinite(_) => RV_ERR_NON_FINITE,
            DmcError::State(_) => RV_ERR_STATE,
            DmcError::Model(_) | DmcError::Physics(_) => RV_ERR_INTERNAL,
        };
        PluginError::new(status, e.to_string())
    }
}

/// The plugin type the SDK's shims drive.
pub struct DmcPlugin(pub DmcEnv);

fn obs_out<'a>(obs: &'a mut ObsBuffers<'_>) -> ObsOut<'a> {
    ObsOut {
        pixels: obs.pixels.as_deref_mut(),
        state: obs.state.as_deref_mut(),
    }
}

impl Env for DmcPlugin {
    const META: Meta = Meta {
        id: c"org.reverie.env.dmc",
        version: c"0.1.0",
        name: c"dmc",
        description: c"URLB walker_{stand,walk,run,flip}, quadruped_{stand,walk,run,jump} and jaco_reach_{top_left,top_right,bottom_left,bottom_right} on MuJoCo 3.17 (dm_control 1.0.50 semantics), headless pixels",
        inputs: &[],
        extra_flags: 0,
    };
    const HAS_STATE: bool = true;

    fn create(config_toml: &str) -> PluginResult<Self> {
        Ok(DmcPlugin(DmcEnv::from_toml(config_toml)?))
    }

    fn spec(&self) -> RvEnvSpec {
        let env = &self.0;
        let cfg = env.config();
        let (w, h) = if cfg.pixels() {
            cfg.frame_size()
        } else {
            (0, 0)
        };
        RvEnvSpec {
            action_dim: env.action_dim() as u32,
            obs_height: h,
            obs_width: w,
            obs_channels: if cfg.pixels() { 3 } else { 0 },
            state_dim: if cfg.state { env.state_dim() as u32 } else { 0 },
            action_repeat: cfg.action_repeat,
            max_steps: env.max_agent_steps() as u32,
            ..Default::default()
        }
    }

    fn reset(&mut self, obs: &mut ObsBuffers<'_>) -> PluginResult<()> {
        Ok(self.0.reset(obs_out(obs))?)
    }

    fn step(&mut self, action: &[f32], obs: &mut ObsBuffers<'_>) -> PluginResult<Step> {
        let out = self.0.step(action, obs_out(obs))?;
        Ok(Step {
            reward: out.reward as f32,
            discount: out.discount as f32,
            is_last: out.is_last,
            is_terminal: false,
        })
    }

    fn save(&self) -> PluginResult<Vec<u8>> {
        Ok(self.0.save_state())
    }

    fn load(&mut self, blob: &[u8]) -> PluginResult<()> {
        Ok(self.0.load_state(blob)?)
    }
}

reverie_sdk::export_plugins!(env: DmcPlugin);
