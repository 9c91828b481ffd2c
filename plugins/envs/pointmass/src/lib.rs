//! `pointmass`: a pure-Rust 2-D point mass that reaches for a target, rendered to a small RGB
//! frame. It exists so that tests and smoke runs of the whole pipeline take seconds, not hours.
//!
//! Dynamics (per physics step, `dt` = 0.05): `v ← v + (gain·a − damping·v)·dt`, `p ← p + v·dt`,
//! walls at ±1 stop the mass. Reward per physics step: `exp(−|p − target|² / w)` (w =
//! `reward_width`, 0.05 by default), summed over
//! the action repeat. State observation: `[px, py, vx, vy, tx, ty]`. The target is drawn anew each
//! episode, so a policy must read it from the observation. The frame shows the target as a green
//! disc and the mass as a larger bright amber disc on top (README: why the mass is drawn large).

use reverie_sdk::{Env, Meta, ObsBuffers, PluginError, PluginResult, RvEnvSpec, Step};
use serde::Deserialize;

const DT: f32 = 0.05;
const GAIN: f32 = 4.0;
const DAMPING: f32 = 1.0;
const STATE_DIM: usize = 6;
/// Colours of the frame: the mass, the target and the two background stripes.
pub const MASS_RGB: [u8; 3] = [250, 200, 40];
pub const TARGET_RGB: [u8; 3] = [60, 200, 90];
pub const BACKGROUND_RGB: [[u8; 3]; 2] = [[40, 44, 52], [48, 52, 60]];
/// Disc radii as fractions of the frame side. The mass covers ~4.5% of the frame: a marker much
/// smaller than this carries too little reconstruction loss for a small world model to encode it.
const MASS_RADIUS: f32 = 0.12;
const TARGET_RADIUS: f32 = 0.09;

/// Configuration (TOML); every key is optional.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Seed of the episode-start draws.
    pub seed: u64,
    /// Frame side in pixels (square); 0 turns pixel observations off.
    pub image_size: u32,
    /// Whether to emit the state vector.
    pub state: bool,
    /// Physics steps per agent step.
    pub action_repeat: u32,
    /// Agent steps per episode.
    pub max_steps: u32,
    /// Report zero reward (pre-training).
    pub reward_free: bool,
    /// Width w of the reward `exp(−|p − target|² / w)`; a wider one rewards approaching sooner.
    pub reward_width: f32,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            seed: 0,
            image_size: 64,
            state: true,
            action_repeat: 2,
            max_steps: 100,
            reward_free: false,
            reward_width: 0.05,
        }
    }
}

/// splitmix64: small, seedable, and its whole state is one word (easy to save).
fn next_u64(s: &mut u64) -> u64 {
    *s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *s;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn uniform(s: &mut u64, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * ((next_u64(s) >> 40) as f32 / (1u64 << 24) as f32)
}

/// The environment.
pub struct PointMass {
    cfg: Config,
    rng: u64,
    pos: [f32; 2],
    vel: [f32; 2],
    target: [f32; 2],
    t: u32,
}

impl PointMass {
    /// Builds from a parsed config.
    pub fn new(cfg: Config) -> PluginResult<Self> {
        if cfg.action_repeat == 0 || cfg.max_steps == 0 {
            return Err(PluginError::config(
                "action_repeat and max_steps must be at least 1",
            ));
        }
        if !(cfg.reward_width > 0.0 && cfg.reward_width.is_finite()) {
            return Err(PluginError::config(format!(
                "reward_width must be a positive number, got {}",
                cfg.reward_width
            )));
        }
        if cfg.image_size == 0 && !cfg.state {
            return Err(PluginError::config(
                "no observation: set image_size > 0 or state = true",
            ));
        }
        if cfg.image_size > 1024 {
            return Err(PluginError::config(format!(
                "image_size {} is larger than 1024",
                cfg.image_size
            )));
        }
        let rng = cfg.seed;
        Ok(Self {
            cfg,
            rng,
            pos: [0.0; 2],
            vel: [0.0; 2],
            target: [0.0; 2],
            t: 0,
        })
    }

    fn distance2(&self) -> f32 {
        (self.pos[0] - self.target[0]).powi(2) + (self.pos[1] - self.target[1]).powi(2)
    }

    fn observe(&self, obs: &mut ObsBuffers<'_>) {
        if let Some(s) = obs.state.as_deref_mut() {
            s.copy_from_slice(&[
                self.pos[0],
                self.pos[1],
                self.vel[0],
                self.vel[1],
                self.target[0],
                self.target[1],
            ]);
        }
        if let Some(px) = obs.pixels.as_deref_mut() {
            self.render(px);
        }
    }

    /// Draws the arena (dark stripes), the target (green) and the mass (amber, on top) into an
    /// HWC RGB frame.
    fn render(&self, px: &mut [u8]) {
        let n = self.cfg.image_size as usize;
        let to_px = |v: f32| (v + 1.0) * 0.5 * n as f32;
        let (mx, my) = (to_px(self.pos[0]), to_px(-self.pos[1]));
        let (tx, ty) = (to_px(self.target[0]), to_px(-self.target[1]));
        let (rm, rt) = (MASS_RADIUS * n as f32, TARGET_RADIUS * n as f32);
        for y in 0..n {
            for x in 0..n {
                let (cx, cy) = (x as f32 + 0.5, y as f32 + 0.5);
                let rgb = if (cx - mx).powi(2) + (cy - my).powi(2) <= rm * rm {
                    MASS_RGB
                } else if (cx - tx).powi(2) + (cy - ty).powi(2) <= rt * rt {
                    TARGET_RGB
                } else {
                    BACKGROUND_RGB[usize::from((x + y) % 16 >= 8)]
                };
                px[(y * n + x) * 3..][..3].copy_from_slice(&rgb);
            }
        }
    }
}

impl Env for PointMass {
    const META: Meta = Meta {
        id: c"org.reverie.env.pointmass",
        version: c"0.1.0",
        name: c"pointmass",
        description: c"Pure-Rust 2-D point mass reaching a random target, with a rendered frame (for fast tests)",
        inputs: &[],
        extra_flags: 0,
    };
    const HAS_STATE: bool = true;

    fn create(config_toml: &str) -> PluginResult<Self> {
        let cfg: Config = toml::from_str(config_toml)
            .map_err(|e| PluginError::config(format!("pointmass config: {}", e.message())))?;
        Self::new(cfg)
    }

    fn spec(&self) -> RvEnvSpec {
        let n = self.cfg.image_size;
        RvEnvSpec {
            action_dim: 2,
            obs_height: n,
            obs_width: n,
            obs_channels: if n > 0 { 3 } else { 0 },
            state_dim: if self.cfg.state { STATE_DIM as u32 } else { 0 },
            action_repeat: self.cfg.action_repeat,
            max_steps: self.cfg.max_steps,
            ..Default::default()
        }
    }

    fn reset(&mut self, obs: &mut ObsBuffers<'_>) -> PluginResult<()> {
        let r = &mut self.rng;
        self.pos = [uniform(r, -0.8, 0.8), uniform(r, -0.8, 0.8)];
        self.target = [uniform(r, -0.6, 0.6), uniform(r, -0.6, 0.6)];
        self.vel = [0.0; 2];
        self.t = 0;
        self.observe(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut ObsBuffers<'_>) -> PluginResult<Step> {
        if self.t >= self.cfg.max_steps {
            return Err(PluginError::invalid("the episode is over; call reset"));
        }
        let mut reward = 0.0;
        for _ in 0..self.cfg.action_repeat {
            for (i, a) in action.iter().enumerate() {
                self.vel[i] += (GAIN * a - DAMPING * self.vel[i]) * DT;
                self.pos[i] += self.vel[i] * DT;
                if self.pos[i].abs() > 1.0 {
                    self.pos[i] = self.pos[i].clamp(-1.0, 1.0);
                    self.vel[i] = 0.0;
                }
            }
            reward += (-self.distance2() / self.cfg.reward_width).exp();
        }
        self.t += 1;
        self.observe(obs);
        let reward = if self.cfg.reward_free { 0.0 } else { reward };
        Ok(Step {
            reward,
            discount: 1.0,
            is_last: self.t >= self.cfg.max_steps,
            is_terminal: false,
        })
    }

    fn save(&self) -> PluginResult<Vec<u8>> {
        let mut b = Vec::with_capacity(8 + 4 + 6 * 4);
        b.extend_from_slice(&self.rng.to_le_bytes());
        b.extend_from_slice(&self.t.to_le_bytes());
        for v in self.pos.iter().chain(&self.vel).chain(&self.target) {
            b.extend_from_slice(&v.to_le_bytes());
        }
        Ok(b)
    }

    fn load(&mut self, blob: &[u8]) -> PluginResult<()> {
        if blob.len() != 36 {
            return Err(PluginError::state(format!(
                "pointmass state is 36 bytes, got {}",
                blob.len()
            )));
        }
        let f = |i: usize| f32::from_le_bytes(blob[12 + 4 * i..16 + 4 * i].try_into().unwrap());
        self.rng = u64::from_le_bytes(blob[..8].try_into().unwrap());
        self.t = u32::from_le_bytes(blob[8..12].try_into().unwrap());
        self.pos = [f(0), f(1)];
        self.vel = [f(2), f(3)];
        self.target = [f(4), f(5)];
        Ok(())
    }
}

reverie_sdk::export_plugins!(env: PointMass);

#[cfg(test)]
mod tests {
    use super::*;

    fn run_episode(env: &mut PointMass, policy: impl Fn(&[f32]) -> [f32; 2]) -> f32 {
        let mut state = [0f32; STATE_DIM];
        env.reset(&mut ObsBuffers {
            pixels: None,
            state: Some(&mut state),
        })
        .unwrap();
        let mut total = 0.0;
        loop {
            let a = policy(&state);
            let s = env
                .step(
                    &a,
                    &mut ObsBuffers {
                        pixels: None,
                        state: Some(&mut state),
                    },
                )
                .unwrap();
            total += s.reward;
            if s.is_last {
                return total;
            }
        }
    }

    #[test]
    fn steering_to_the_target_beats_standing_still() {
        let mut env = PointMass::new(Config::default()).unwrap();
        let idle: f32 = (0..5).map(|_| run_episode(&mut env, |_| [0.0, 0.0])).sum();
        let mut env = PointMass::new(Config::default()).unwrap();
        let seek: f32 = (0..5)
            .map(|_| {
                run_episode(&mut env, |s| {
                    let d = |i: usize| (2.0 * (s[4 + i] - s[i]) - 0.5 * s[2 + i]).clamp(-1.0, 1.0);
                    [d(0), d(1)]
                })
            })
            .sum();
        assert!(seek > 3.0 * idle + 10.0, "seek {seek} vs idle {idle}");
    }

    #[test]
    fn same_seed_same_episode_and_save_load_round_trips() {
        let mut a = PointMass::new(Config {
            seed: 7,
            ..Config::default()
        })
        .unwrap();
        let mut b = PointMass::new(Config {
            seed: 7,
            ..Config::default()
        })
        .unwrap();
        let (mut sa, mut sb) = ([0f32; STATE_DIM], [0f32; STATE_DIM]);
        a.reset(&mut ObsBuffers {
            pixels: None,
            state: Some(&mut sa),
        })
        .unwrap();
        b.reset(&mut ObsBuffers {
            pixels: None,
            state: Some(&mut sb),
        })
        .unwrap();
        assert_eq!(sa, sb);
        let blob = a.save().unwrap();
        a.step(
            &[0.5, -0.5],
            &mut ObsBuffers {
                pixels: None,
                state: Some(&mut sa),
            },
        )
        .unwrap();
        b.load(&blob).unwrap();
        b.step(
            &[0.5, -0.5],
            &mut ObsBuffers {
                pixels: None,
                state: Some(&mut sb),
            },
        )
        .unwrap();
        assert_eq!(sa, sb);
        assert!(b
            .load(&blob[..10])
            .unwrap_err()
            .message
            .contains("36 bytes"));
    }

    #[test]
    fn frame_shows_mass_and_target() {
        let mut env = PointMass::new(Config::default()).unwrap();
        let mut px = vec![0u8; 64 * 64 * 3];
        env.reset(&mut ObsBuffers {
            pixels: Some(&mut px),
            state: None,
        })
        .unwrap();
        let count = |rgb: [u8; 3]| px.chunks(3).filter(|p| *p == rgb).count();
        // Discs of radius 0.12·64 and 0.09·64 pixels: ~185 and ~104 pixels (less any overlap).
        let (mass, target) = (count(MASS_RGB), count(TARGET_RGB));
        assert!((150..=220).contains(&mass), "mass covers {mass} pixels");
        assert!(target > 20, "target covers {target} pixels");
    }

    #[test]
    fn bad_config_is_named() {
        let e = PointMass::create("image_sise = 3").err().unwrap();
        assert!(e.message.contains("image_sise"), "{}", e.message);
        assert!(PointMass::create("image_size = 0\nstate = false")
            .err()
            .unwrap()
            .message
            .contains("no observation"));
        let e = PointMass::create("reward_width = 0.0").err().unwrap();
        assert!(e.message.contains("reward_width"), "{}", e.message);
    }
}
