//! The explorer of docs/plugins.md, "A new explorer, from an empty folder to a pre-training run":
//! this file is that guide's code, kept compiling and pre-trained with by `tests/pretrain.rs`.

use reverie_sdk::author::{expect_empty_config, Inputs, OutTensor};
use reverie_sdk::{Explorer, Meta, PluginError, PluginResult, RvExplorerDims};

pub struct Novelty {
    mean: Vec<f32>,
}

impl Explorer for Novelty {
    const META: Meta = Meta {
        id: c"org.example.explorer.novelty",
        version: c"0.1.0",
        name: c"novelty",
        description: c"squared distance of a state's features to the running mean",
        inputs: &[c"feat"],
        extra_flags: 0,
    };
    const HAS_REWARD: bool = true;

    fn create(config_toml: &str, dims: &RvExplorerDims) -> PluginResult<Self> {
        expect_empty_config(config_toml, "novelty")?;
        Ok(Self {
            mean: vec![0.0; dims.feat_dim as usize],
        })
    }

    fn train(&mut self, inputs: &Inputs<'_>) -> PluginResult<Vec<(String, f64)>> {
        let (_, feat) = inputs.f32("feat")?; // [B, T, F], after the world-model step
        let f = self.mean.len();
        let rows = feat.len() / f;
        for (d, m) in self.mean.iter_mut().enumerate() {
            let batch = (0..rows).map(|r| feat[r * f + d]).sum::<f32>() / rows as f32;
            *m = 0.99 * *m + 0.01 * batch;
        }
        Ok(vec![])
    }

    fn reward(&mut self, inputs: &Inputs<'_>, out: &mut OutTensor<'_>) -> PluginResult<()> {
        let (_, feat) = inputs.f32("feat")?; // [N, H + 1, F], imagined
        let f = self.mean.len();
        if feat.len() != out.data.len() * f {
            return Err(PluginError::invalid("feat must be [N, T, feat_dim]"));
        }
        for (r, row) in out.data.iter_mut().zip(feat.chunks_exact(f)) {
            *r = row
                .iter()
                .zip(&self.mean)
                .map(|(x, m)| (x - m) * (x - m))
                .sum::<f32>()
                / f as f32;
        }
        Ok(())
    }
}

reverie_sdk::export_plugins!(explorer: Novelty);
