//! The `apt` explorer: APT's particle-based entropy reward (reference notes §7.5, `utils.PBE`).
//!
//! No networks. On imagined sequences all N·T deterministic states `deter` (stop-grad) are taken
//! as one set of points; for each point the k = 12 smallest Euclidean distances to all points —
//! **including itself at distance 0** (quirk Q6, kept: the reference's `topk` over the full
//! distance matrix) — are clipped, `max(d − clip, 0)` with clip 0, averaged, and
//! `r = log(1 + mean)`. The reward is not differentiable (no VJP; the actor learns it through the
//! critic only, as in the reference). At the reference scale that is 40,000 points × 200 dims; the
//! distances come from blocked GEMMs with a running top-k per row ([`knn`], in
//! reverie-explorer-common since APS shares it), never the 40k × 40k matrix.

pub use reverie_explorer_common::knn;

use reverie_explorer_common::pbe::Pbe;
use reverie_explorer_common::{check_out, parse_config, seq_input};
use reverie_sdk::author::{Inputs, OutTensor};
use reverie_sdk::{Explorer, Meta, PluginError, PluginResult, RvExplorerDims};
use serde::Deserialize;

/// The TOML config (every key optional).
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AptConfig {
    /// Neighbours per point, the point itself included (`knn_k`: 12).
    pub knn_k: usize,
    /// Distances are clipped as `max(d − knn_clip, 0)` (`knn_clip`: 0.0).
    pub knn_clip: f64,
    /// Average the k clipped distances (`knn_avg`: true); false: the k-th one alone.
    pub knn_avg: bool,
}

impl Default for AptConfig {
    fn default() -> Self {
        AptConfig {
            knn_k: 12,
            knn_clip: 0.0,
            knn_avg: true,
        }
    }
}

/// The APT explorer.
pub struct Apt {
    cfg: AptConfig,
    pbe: Pbe,
    deter_dim: usize,
}

impl Apt {
    /// An explorer for `deter_dim`-dimensional states.
    pub fn new(cfg: AptConfig, deter_dim: usize) -> PluginResult<Self> {
        let pbe = Pbe::new("apt", cfg.knn_k, cfg.knn_clip, cfg.knn_avg)?;
        if deter_dim == 0 {
            return Err(PluginError::invalid("apt: dims.deter_dim is 0"));
        }
        Ok(Apt {
            cfg,
            pbe,
            deter_dim,
        })
    }

    /// The config in use.
    pub fn config(&self) -> &AptConfig {
        &self.cfg
    }

    /// The reward of each of the `n` points of `x` (`[n, deter_dim]`).
    pub fn rewards(&self, x: &[f32], n: usize) -> PluginResult<Vec<f32>> {
        self.pbe.check_points("apt", n)?;
        // knn_rms is false for APT: no running-mean division.
        Ok(self.pbe.rewards(x, n, self.deter_dim, None))
    }
}

impl Explorer for Apt {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.apt",
        version: c"0.1.0",
        name: c"apt",
        description: c"APT: log(1 + mean distance to the 12 nearest imagined deterministic states), a particle estimate of state entropy",
        inputs: &[c"deter"],
        extra_flags: 0,
    };
    const HAS_REWARD: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        let cfg: AptConfig = parse_config(config_toml, "apt")?;
        Apt::new(cfg, dims.deter_dim as usize)
    }

    /// Nothing to learn.
    fn train(&mut self, _inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        Ok(Vec::new())
    }

    fn reward(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let deter = seq_input(
            inputs,
            "deter",
            "N, T",
            &[self.deter_dim],
            "D = dims.deter_dim",
        )?;
        check_out(out, "reward", &[deter.b, deter.t])?;
        let r = self.rewards(deter.data, deter.b * deter.t)?;
        out.data.copy_from_slice(&r);
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Apt);
