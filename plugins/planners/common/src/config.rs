//! The planners' TOML config: every key optional, unknown keys refused, values checked with
//! messages that name the key.

use reverie_sdk::{PluginError, PluginResult};
use serde::Deserialize;

/// The sampling planner's settings (reference notes §10 names in parentheses).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CemConfig {
    /// Refinement iterations per `plan` call (`iterations`).
    pub iterations: usize,
    /// Gaussian samples per iteration (`num_samples`).
    pub samples: usize,
    /// Policy proposals as a fraction of `samples` (`mixture_coef`): `floor(mixture_coef · samples)`
    /// trajectories are drawn from the host policy once per `plan` call.
    pub mixture_coef: f64,
    /// Elites per iteration (`num_elites`).
    pub elites: usize,
    /// Softmax temperature on the elite returns: weights `exp(temperature · (V − max V))`.
    pub temperature: f32,
    /// Weight of the previous mean in the mean update (`momentum`).
    pub momentum: f32,
    /// Lower clamp of the refitted std (`min_std`).
    pub min_std: f32,
    /// Upper clamp of the refitted std (`max_std`).
    pub max_std: f32,
    /// The std every `plan` call starts from (the reference starts at `max_std`).
    pub init_std: f32,
    /// Planning horizon in steps (`horizon`).
    pub horizon: usize,
}

impl CemConfig {
    /// Dyna-MPC's reference settings (reference notes §10).
    pub const DYNA_MPC: CemConfig = CemConfig {
        iterations: 12,
        samples: 512,
        mixture_coef: 0.05,
        elites: 64,
        temperature: 0.5,
        momentum: 0.1,
        min_std: 0.1,
        max_std: 2.0,
        init_std: 2.0,
        horizon: 5,
    };

    /// MPPI for the zero-shot planning analysis: 1000 samples, 100 elites, horizon 15, no
    /// policy proposals; the rest as Dyna-MPC.
    pub const MPPI: CemConfig = CemConfig {
        samples: 1000,
        mixture_coef: 0.0,
        elites: 100,
        horizon: 15,
        ..CemConfig::DYNA_MPC
    };

    /// Policy trajectories per `plan` call: `int(mixture_coef · samples)` as the reference computes it.
    pub fn policy_samples(&self) -> usize {
        (self.mixture_coef * self.samples as f64).floor() as usize
    }

    /// Candidates scored per iteration: the Gaussian samples then the policy trajectories.
    pub fn candidates(&self) -> usize {
        self.samples + self.policy_samples()
    }

    /// Parses `config_toml` over `defaults`; `plugin` names the plugin in error messages.
    pub fn parse(config_toml: &str, defaults: CemConfig, plugin: &str) -> PluginResult<Self> {
        let raw: RawConfig = toml::from_str(config_toml).map_err(|e| {
            // The whole line of the offending span, so that a bad value names its key.
            let at = e
                .span()
                .and_then(|s| {
                    let start = config_toml[..s.start].rfind('\n').map_or(0, |i| i + 1);
                    let end = config_toml[s.end..]
                        .find('\n')
                        .map_or(config_toml.len(), |i| s.end + i);
                    config_toml.get(start..end)
                })
                .map(|s| format!(" (at `{}`)", s.trim()))
                .unwrap_or_default();
            PluginError::config(format!("{plugin} config: {}{at}", e.message().trim_end()))
        })?;
        let d = defaults;
        let cfg = CemConfig {
            iterations: raw.iterations.unwrap_or(d.iterations),
            samples: raw.samples.unwrap_or(d.samples),
            mixture_coef: raw.mixture_coef.unwrap_or(d.mixture_coef),
            elites: raw.elites.unwrap_or(d.elites),
            temperature: raw.temperature.unwrap_or(d.temperature),
            momentum: raw.momentum.unwrap_or(d.momentum),
            min_std: raw.min_std.unwrap_or(d.min_std),
            max_std: raw.max_std.unwrap_or(d.max_std),
            init_std: raw.init_std.unwrap_or(d.init_std),
            horizon: raw.horizon.unwrap_or(d.horizon),
        };
        cfg.validate(plugin)?;
        Ok(cfg)
    }

    /// Checks every value; the error names the key and what it must be.
    pub fn validate(&self, plugin: &str) -> PluginResult<()> {
        let bad = |key: &str, msg: String| {
            Err(PluginError::config(format!(
                "{plugin} config: `{key}` {msg}"
            )))
        };
        if self.iterations == 0 {
            return bad("iterations", "must be at least 1".into());
        }
        if self.samples == 0 {
            return bad("samples", "must be at least 1".into());
        }
        if self.horizon == 0 {
            return bad("horizon", "must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&self.mixture_coef) {
            return bad(
                "mixture_coef",
                format!("= {} must be in [0, 1]", self.mixture_coef),
            );
        }
        let n = self.candidates();
        if self.elites == 0 || self.elites > n {
            return bad(
                "elites",
                format!(
                    "= {} must be in [1, {n}] (samples {} + policy trajectories {})",
                    self.elites,
                    self.samples,
                    self.policy_samples()
                ),
            );
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return bad(
                "temperature",
                format!("= {} must be finite and > 0", self.temperature),
            );
        }
        if !(0.0..1.0).contains(&self.momentum) {
            return bad("momentum", format!("= {} must be in [0, 1)", self.momentum));
        }
        if !(self.min_std.is_finite() && self.min_std > 0.0) {
            return bad(
                "min_std",
                format!("= {} must be finite and > 0", self.min_std),
            );
        }
        if !(self.max_std.is_finite() && self.max_std >= self.min_std) {
            return bad(
                "max_std",
                format!(
                    "= {} must be finite and >= min_std ({})",
                    self.max_std, self.min_std
                ),
            );
        }
        if !(self.init_std.is_finite() && self.init_std > 0.0) {
            return bad(
                "init_std",
                format!("= {} must be finite and > 0", self.init_std),
            );
        }
        Ok(())
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    iterations: Option<usize>,
    samples: Option<usize>,
    mixture_coef: Option<f64>,
    elites: Option<usize>,
    temperature: Option<f32>,
    momentum: Option<f32>,
    min_std: Option<f32>,
    max_std: Option<f32>,
    init_std: Option<f32>,
    horizon: Option<usize>,
}
