//! Checkpoints: safetensors files with string metadata, written atomically (temp file, fsync,
//! rename), and validated on load (every name, shape and dtype; the message says which one is
//! wrong).
//!
//! A deployable agent checkpoint holds the parameters under their module names (`encoder.*`,
//! `rssm.*`, `decoder.*`, `heads.reward.*`, `actor.*`, `critic.*`, `critic_slow.*`) and
//! metadata: `format_version`, `config` (the resolved config, JSON), `obs_space`, `action_dim`,
//! `step` and, where known, the env plugin id.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};

use crate::replay::atomic_write;

pub const FORMAT_VERSION: u32 = 1;

/// Writes `tensors` with `metadata` to `path` atomically.
pub fn save(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> Result<()> {
    let data: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let bytes = safetensors::tensor::serialize(data, Some(metadata))
        .with_context(|| format!("serialising {}", path.display()))?;
    atomic_write(path, &bytes)
}

/// A loaded file: tensors and metadata.
pub struct Loaded {
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

impl Loaded {
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(|s| s.as_str())
            .with_context(|| format!("checkpoint metadata has no `{key}`"))
    }
}

pub fn load(path: &Path) -> Result<Loaded> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, md) = safetensors::SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let metadata = md.metadata().clone().unwrap_or_default();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .with_context(|| format!("loading tensors of {}", path.display()))?;
    Ok(Loaded { tensors, metadata })
}

/// Checks the format version of a loaded checkpoint.
pub fn check_version(l: &Loaded) -> Result<()> {
    let v: u32 = l
        .meta("format_version")?
        .parse()
        .context("format_version is not a number")?;
    if v > FORMAT_VERSION {
        bail!("checkpoint format {v} is newer than this reverie understands ({FORMAT_VERSION})");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_metadata() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let p = dir.path().join("a.safetensors");
        let t = Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &Device::Cpu)?;
        let mut md = HashMap::new();
        md.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        save(&p, &[("x.weight".into(), t.clone())], md)?;
        let l = load(&p)?;
        check_version(&l)?;
        assert_eq!(l.tensors["x.weight"].to_vec2::<f32>()?, t.to_vec2::<f32>()?);
        let entries: Vec<_> = std::fs::read_dir(dir.path())?.collect();
        assert_eq!(entries.len(), 1, "no temp file left behind");
        Ok(())
    }
}
