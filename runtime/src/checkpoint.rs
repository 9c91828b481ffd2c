//! Checkpoints: safetensors files with string metadata, written atomically (temp file, fsync,
//! rename), and validated on load: a format version no newer than this build's, no NaN or
//! infinity, and every parameter the store expects present with its shape and dtype (the error
//! names the one that is wrong). The agent file is loaded with no name prefix, so tensors the
//! store does not expect are ignored, not refused (`ParamStore::load_from` refuses unexpected
//! names only under a prefix).
//!
//! A run folder keeps `ckpt/<frames>/` (the two newest) and `ckpt/LATEST`, naming the newest.
//! Each checkpoint is two files:
//! * `agent.safetensors`: the parameters under their module names (`encoder.*`, `rssm.*`,
//!   `decoder.*`, `heads.reward.*`, `actor.*`, `critic.*`, `critic_slow.*`) and metadata
//!   `format_version`, `config` (the resolved config, JSON), `obs_space`, `action_dim`, `env`,
//!   `frames` and, for a pre-training run, `explorer` and `explorer_version`: the deployable part;
//! * `state.safetensors`: optimiser moments, the env's and the explorer's state blobs
//!   (`env_state`, `explorer_state`, u8) and the counters, RNG streams and replay position
//!   (metadata `state`, JSON): what exact resume needs besides the parameters.
//!
//! A pre-training snapshot (`snapshots/<frames>/`) is a copy of one checkpoint folder.
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};

use crate::files::atomic_write;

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

/// Loads a checkpoint file, refusing one with a NaN or infinity in any f32 tensor (a diverged
/// run must not resume or be fine-tuned from silently).
pub fn load(path: &Path) -> Result<Loaded> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, md) = safetensors::SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let metadata = md.metadata().clone().unwrap_or_default();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .with_context(|| format!("loading tensors of {}", path.display()))?;
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        if let Some(i) = first_non_finite(&tensors[name])? {
            bail!(
                "{}: tensor {name} has a non-finite value at index {i}; the run that wrote it \
                 diverged: resume from an earlier checkpoint or start again",
                path.display()
            );
        }
    }
    Ok(Loaded { tensors, metadata })
}

/// The index of the first NaN or infinity in an f32 tensor (other dtypes have none).
pub fn first_non_finite(t: &Tensor) -> Result<Option<usize>> {
    if t.dtype() != candle_core::DType::F32 {
        return Ok(None);
    }
    let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
    Ok(v.iter().position(|x| !x.is_finite()))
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

/// Metadata of a safetensors file, reading only its header (not the tensors).
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>> {
    let mut f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .with_context(|| format!("{}: not a safetensors file (too short)", path.display()))?;
    let n = u64::from_le_bytes(len);
    if n > 100 << 20 {
        bail!(
            "{}: not a safetensors file (header of {n} bytes)",
            path.display()
        );
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .with_context(|| format!("{}: truncated safetensors header", path.display()))?;
    let json: serde_json::Value = serde_json::from_slice(&header).with_context(|| {
        format!(
            "{}: not a safetensors file (header is not JSON)",
            path.display()
        )
    })?;
    let md = json.get("__metadata__").cloned().unwrap_or_default();
    Ok(serde_json::from_value(md).unwrap_or_default())
}

/// What one checkpoint file holds.
pub struct Part {
    pub tensors: Vec<(String, Tensor)>,
    pub metadata: HashMap<String, String>,
}

impl Part {
    /// A part stamped with this format's version.
    pub fn new(tensors: Vec<(String, Tensor)>) -> Self {
        let mut metadata = HashMap::new();
        metadata.insert("format_version".into(), FORMAT_VERSION.to_string());
        Part { tensors, metadata }
    }
}

/// The deployable part of a checkpoint: `parameters` with the metadata that rebuilds their model
/// (the resolved config, observation space, action size, env id and frames trained).
pub fn agent_part(
    parameters: Vec<(String, Tensor)>,
    cfg: &crate::train::Config,
    space: &crate::model::ObsSpace,
    action_dim: usize,
    env: &str,
    frames: u64,
) -> Result<Part> {
    let mut part = Part::new(parameters);
    let md = &mut part.metadata;
    md.insert("config".into(), serde_json::to_string(cfg)?);
    md.insert("obs_space".into(), serde_json::to_string(space)?);
    md.insert("action_dim".into(), action_dim.to_string());
    md.insert("env".into(), env.to_string());
    md.insert("frames".into(), frames.to_string());
    Ok(part)
}

pub const AGENT_FILE: &str = "agent.safetensors";
pub const STATE_FILE: &str = "state.safetensors";

/// The checkpoints of a run folder (`ckpt/`).
pub struct RunCheckpoints {
    root: PathBuf,
}

impl RunCheckpoints {
    pub fn new(run_dir: &Path) -> Self {
        RunCheckpoints {
            root: run_dir.join("ckpt"),
        }
    }

    /// Whether the run has a checkpoint to resume from.
    pub fn exists(&self) -> bool {
        self.root.join("LATEST").exists()
    }

    /// The newest checkpoint's folder.
    pub fn latest(&self) -> Result<PathBuf> {
        let name = std::fs::read_to_string(self.root.join("LATEST")).with_context(|| {
            format!(
                "{} has no checkpoint",
                self.root.parent().unwrap_or(&self.root).display()
            )
        })?;
        Ok(self.root.join(name.trim()))
    }

    /// Every checkpoint folder, the one `LATEST` names first, then the others newest first (a
    /// damaged latest checkpoint falls back to the one before it).
    pub fn newest_first(&self) -> Result<Vec<PathBuf>> {
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(&self.root)
            .map(|r| {
                r.filter_map(|e| e.ok())
                    .map(|e| e.path())
                    .filter(|p| p.is_dir())
                    .collect()
            })
            .unwrap_or_default();
        dirs.sort();
        dirs.reverse();
        if let Some(i) = self
            .latest()
            .ok()
            .and_then(|l| dirs.iter().position(|d| *d == l))
        {
            let l = dirs.remove(i);
            dirs.insert(0, l);
        }
        if dirs.is_empty() {
            bail!(
                "{} has no checkpoint",
                self.root.parent().unwrap_or(&self.root).display()
            );
        }
        Ok(dirs)
    }

    /// The metadata of the newest checkpoint whose agent file has a readable header.
    pub fn latest_metadata(&self) -> Result<HashMap<String, String>> {
        let dirs = self.newest_first()?;
        let md = dirs
            .iter()
            .find_map(|d| read_metadata(&d.join(AGENT_FILE)).ok())
            .map_or_else(|| read_metadata(&dirs[0].join(AGENT_FILE)), Ok)?;
        let v: u32 = md
            .get("format_version")
            .context("checkpoint metadata has no `format_version`")?
            .parse()
            .context("format_version is not a number")?;
        if v > FORMAT_VERSION {
            bail!(
                "checkpoint format {v} is newer than this reverie understands ({FORMAT_VERSION})"
            );
        }
        Ok(md)
    }

    /// Writes the checkpoint for `frames`, then points `LATEST` at it (the commit point) and
    /// keeps the two newest. Returns its folder.
    pub fn commit(&self, frames: u64, agent: &Part, state: &Part) -> Result<PathBuf> {
        // A diverged learner never becomes LATEST: the previous checkpoint stays the one to resume.
        for (name, t) in agent.tensors.iter().chain(&state.tensors) {
            if let Some(i) = first_non_finite(t)? {
                bail!(
                    "not writing the checkpoint at {frames} frames: {name} has a non-finite value \
                     at index {i} (the run diverged); the latest checkpoint is still the previous one"
                );
            }
        }
        let name = format!("{frames:010}");
        let d = self.root.join(&name);
        std::fs::create_dir_all(&d)?;
        save(&d.join(AGENT_FILE), &agent.tensors, agent.metadata.clone())?;
        save(&d.join(STATE_FILE), &state.tensors, state.metadata.clone())?;
        atomic_write(&self.root.join("LATEST"), name.as_bytes())?;
        let mut dirs: Vec<_> = std::fs::read_dir(&self.root)?
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .collect();
        dirs.sort();
        for old in dirs.iter().rev().skip(2) {
            let _ = std::fs::remove_dir_all(self.root.join(old));
        }
        Ok(d)
    }
}

/// Copies checkpoint folder `from` to `to` (a snapshot), atomically per file.
pub fn copy_checkpoint(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for f in [AGENT_FILE, STATE_FILE] {
        let bytes = std::fs::read(from.join(f))
            .with_context(|| format!("reading {}", from.join(f).display()))?;
        atomic_write(&to.join(f), &bytes)?;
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
        let md = read_metadata(&p)?;
        assert_eq!(md["format_version"], FORMAT_VERSION.to_string());
        Ok(())
    }

    #[test]
    fn a_header_only_read_refuses_what_is_not_safetensors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.safetensors");
        std::fs::write(&p, b"hello").unwrap();
        let e = read_metadata(&p).unwrap_err();
        assert!(format!("{e:#}").contains("too short"), "{e:#}");
        std::fs::write(&p, [255u8; 16]).unwrap();
        let e = read_metadata(&p).unwrap_err();
        assert!(format!("{e:#}").contains("not a safetensors file"), "{e:#}");
    }

    #[test]
    fn non_finite_tensors_are_never_written_nor_loaded() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let ck = RunCheckpoints::new(dir.path());
        let good = Tensor::new(&[1f32, 2.0], &Device::Cpu)?;
        ck.commit(10, &Part::new(vec![("w".into(), good)]), &Part::new(vec![]))?;
        let bad = Tensor::new(&[1f32, f32::NAN], &Device::Cpu)?;
        let e = ck
            .commit(
                20,
                &Part::new(vec![("rssm.w".into(), bad.clone())]),
                &Part::new(vec![]),
            )
            .unwrap_err();
        assert!(
            format!("{e:#}").contains("rssm.w has a non-finite value at index 1"),
            "{e:#}"
        );
        assert!(
            ck.latest()?.ends_with("0000000010"),
            "LATEST moved onto a NaN checkpoint"
        );
        // A file edited by hand is refused on load, naming the tensor.
        let p = dir.path().join("x.safetensors");
        save(&p, &[("actor.l0.weight".into(), bad)], HashMap::new())?;
        let e = load(&p).err().unwrap();
        assert!(
            format!("{e:#}").contains("actor.l0.weight has a non-finite value"),
            "{e:#}"
        );
        Ok(())
    }

    #[test]
    fn commit_points_latest_at_the_newest_and_keeps_two() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let ck = RunCheckpoints::new(dir.path());
        assert!(!ck.exists());
        let t = Tensor::new(&[1f32], &Device::Cpu)?;
        for frames in [10, 20, 30] {
            let mut a = Part::new(vec![("w".into(), t.clone())]);
            a.metadata.insert("frames".into(), frames.to_string());
            ck.commit(frames, &a, &Part::new(vec![]))?;
        }
        assert!(ck.latest()?.ends_with("0000000030"));
        assert_eq!(ck.latest_metadata()?["frames"], "30");
        let mut kept: Vec<_> = std::fs::read_dir(dir.path().join("ckpt"))?
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .collect();
        kept.sort();
        assert_eq!(kept, ["0000000020", "0000000030"]);
        Ok(())
    }
}
