//! The environment wrapper.

use super::{create_with, cstring, host, Handle};
use crate::plugin::library::{Descriptor, Vtable};
use crate::plugin::{Kind, PluginError};
use reverie_sdk::author::check_action;
use reverie_sdk::*;

/// Observation buffers sized by an env's spec.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvObs {
    /// `H * W * C` bytes, row-major HWC (empty without pixels).
    pub pixels: Vec<u8>,
    /// `state_dim` floats (empty without a state observation).
    pub state: Vec<f32>,
}

/// The outcome of one env step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvStep {
    /// Task reward over the action repeat.
    pub reward: f32,
    /// 0 at a terminal state.
    pub discount: f32,
    /// Last step of the episode.
    pub is_last: bool,
    /// Terminal (not a time limit).
    pub is_terminal: bool,
}

/// A live environment instance.
pub struct Env {
    h: Handle,
    vt: RvEnvVtable,
    spec: RvEnvSpec,
}

// SAFETY: see Explorer.
unsafe impl Send for Env {}

impl Env {
    /// Creates an instance of the plugin `desc` describes (normally through [`super::Registry`]).
    pub fn create(desc: Descriptor, config_toml: &str) -> Result<Self, PluginError> {
        let Vtable::Env(vt) = desc.vtable else {
            return Err(PluginError::WrongKind {
                id: desc.id,
                expected: Kind::Env,
                actual: desc.kind,
            });
        };
        let cfg = cstring(config_toml, &desc.id, "the config")?;
        let create = vt.create.expect("validated");
        // SAFETY: every pointer is valid during the call.
        let inst = create_with(&desc, |out, err, cap| unsafe {
            create(host(), cfg.as_ptr(), out, err, cap)
        })?;
        let h = Handle {
            desc,
            inst,
            last_error: vt.last_error.expect("validated"),
            destroy: vt.destroy.expect("validated"),
        };
        let mut spec = RvEnvSpec::default();
        // SAFETY: valid instance and out pointer.
        h.status("spec", unsafe {
            (vt.spec.expect("validated"))(h.inst, &mut spec)
        })?;
        if spec.obs_channels * spec.obs_height * spec.obs_width == 0 && spec.state_dim == 0 {
            return Err(
                h.input("the spec declares no observation (no pixels and state_dim 0)".into())
            );
        }
        Ok(Self { h, vt, spec })
    }

    /// The plugin's descriptor.
    pub fn descriptor(&self) -> &Descriptor {
        &self.h.desc
    }

    /// The instance's spec.
    pub fn spec(&self) -> &RvEnvSpec {
        &self.spec
    }

    /// Buffers of the right sizes for [`reset`](Self::reset) and [`step`](Self::step).
    pub fn observation_buffers(&self) -> EnvObs {
        let s = &self.spec;
        EnvObs {
            pixels: vec![0; (s.obs_height * s.obs_width * s.obs_channels) as usize],
            state: vec![0.0; s.state_dim as usize],
        }
    }

    fn raw_obs(&self, obs: &mut EnvObs) -> Result<RvObs, PluginError> {
        let want = self.observation_buffers();
        if obs.pixels.len() != want.pixels.len() || obs.state.len() != want.state.len() {
            return Err(self.h.input(format!(
                "observation buffers hold {} pixels and {} state values, the spec needs {} and {}",
                obs.pixels.len(),
                obs.state.len(),
                want.pixels.len(),
                want.state.len()
            )));
        }
        let nullable = |empty: bool, p: *mut u8| if empty { core::ptr::null_mut() } else { p };
        Ok(RvObs {
            struct_size: core::mem::size_of::<RvObs>() as u32,
            pixels: nullable(obs.pixels.is_empty(), obs.pixels.as_mut_ptr()),
            state: nullable(obs.state.is_empty(), obs.state.as_mut_ptr() as *mut u8) as *mut f32,
        })
    }

    /// Starts an episode.
    pub fn reset(&mut self, obs: &mut EnvObs) -> Result<(), PluginError> {
        let raw = self.raw_obs(obs)?;
        // SAFETY: buffers sized by the spec.
        self.h.status("reset", unsafe {
            (self.vt.reset.expect("validated"))(self.h.inst, &raw)
        })?;
        self.h.finite("reset", "state", &obs.state)
    }

    /// One agent step with an action in [-1, 1].
    pub fn step(&mut self, action: &[f32], obs: &mut EnvObs) -> Result<EnvStep, PluginError> {
        self.step_with(action, obs, true)
    }

    /// One step of reward-free training: the env's reward is neither checked nor returned
    /// (`reward` is 0), so not even a NaN reward can reach the agent.
    pub fn step_reward_free(
        &mut self,
        action: &[f32],
        obs: &mut EnvObs,
    ) -> Result<EnvStep, PluginError> {
        self.step_with(action, obs, false)
    }

    fn step_with(
        &mut self,
        action: &[f32],
        obs: &mut EnvObs,
        with_reward: bool,
    ) -> Result<EnvStep, PluginError> {
        check_action(action, self.spec.action_dim as usize).map_err(|e| self.h.input(e.message))?;
        let raw = self.raw_obs(obs)?;
        let mut r = RvStepResult::default();
        // SAFETY: buffers sized by the spec.
        let st = unsafe {
            (self.vt.step.expect("validated"))(
                self.h.inst,
                action.as_ptr(),
                action.len() as u32,
                &raw,
                &mut r,
            )
        };
        self.h.status("step", st)?;
        self.h.finite("step", "state", &obs.state)?;
        self.h.finite("step", "discount", &[r.discount])?;
        if with_reward {
            self.h.finite("step", "reward", &[r.reward])?;
        }
        Ok(EnvStep {
            reward: if with_reward { r.reward } else { 0.0 },
            discount: r.discount,
            is_last: r.is_last != 0,
            is_terminal: r.is_terminal != 0,
        })
    }

    /// The env's state blob (`RV_CAP_STATE`).
    pub fn save(&self) -> Result<Vec<u8>, PluginError> {
        self.h.save(self.vt.save)
    }

    /// Restores a blob from [`save`](Self::save).
    pub fn load(&mut self, blob: &[u8]) -> Result<(), PluginError> {
        self.h.load(self.vt.load, blob)
    }
}
