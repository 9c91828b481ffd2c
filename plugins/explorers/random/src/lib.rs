//! The `random` explorer: the paper's random-action baseline.
//!
//! It asks the host to act uniformly at random during pre-training (`RV_CAP_RANDOM_ACTIONS`) and
//! gives zero intrinsic reward, so the world model learns from undirected data only.

use reverie_sdk::author::{expect_empty_config, Inputs, OutTensor};
use reverie_sdk::{
    Explorer, Meta, PluginError, PluginResult, RvExplorerDims, RV_CAP_RANDOM_ACTIONS,
};

/// Zero-reward explorer; its only state is how many batches it has seen.
pub struct RandomExplorer {
    batches: u64,
}

impl Explorer for RandomExplorer {
    const META: Meta = Meta {
        id: c"org.reverie.explorer.random",
        version: c"0.1.0",
        name: c"random",
        description:
            c"Uniformly random actions and zero intrinsic reward (the random-action baseline)",
        inputs: &[],
        extra_flags: RV_CAP_RANDOM_ACTIONS,
    };
    const HAS_REWARD: bool = true;
    const HAS_STATE: bool = true;

    fn create(config_toml: &str, _dims: &RvExplorerDims) -> PluginResult<Self> {
        expect_empty_config(config_toml, "the random explorer")?;
        Ok(Self { batches: 0 })
    }

    fn train(&mut self, _inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        self.batches += 1;
        Ok(vec![("batches".into(), self.batches as f64)])
    }

    fn reward(&mut self, _inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        out.data.fill(0.0);
        Ok(())
    }

    fn save(&self) -> PluginResult<Vec<u8>> {
        Ok(self.batches.to_le_bytes().to_vec())
    }

    fn load(&mut self, blob: &[u8]) -> PluginResult<()> {
        let bytes: [u8; 8] = blob.try_into().map_err(|_| {
            PluginError::state(format!(
                "random explorer state is 8 bytes, got {}",
                blob.len()
            ))
        })?;
        self.batches = u64::from_le_bytes(bytes);
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: RandomExplorer);
