use super::{Kind, PluginError};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// A library's manifest (`lib<name>.plugin.toml` beside `lib<name>.so`): what it provides, readable
/// without running its code.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// The ABI version the library is built for.
    pub abi_version: u32,
    /// The plugins it declares.
    pub plugins: Vec<ManifestPlugin>,
}

/// One plugin as a manifest declares it.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ManifestPlugin {
    /// Reverse-DNS id.
    pub id: String,
    /// Kind.
    pub kind: Kind,
    /// Semantic version.
    pub version: String,
    /// For envs: the task names its config accepts (informational, shown by `reverie plugins list`).
    #[serde(default)]
    pub tasks: Vec<String>,
}

/// The suffix that marks a manifest file.
pub(crate) const MANIFEST_SUFFIX: &str = ".plugin.toml";

impl Manifest {
    /// Reads and parses a manifest file.
    pub fn read(path: &Path) -> Result<Self, PluginError> {
        let text = std::fs::read_to_string(path).map_err(|e| PluginError::Manifest {
            path: path.into(),
            reason: format!("cannot read: {e}"),
        })?;
        toml::from_str(&text).map_err(|e| PluginError::Manifest {
            path: path.into(),
            reason: format!("malformed manifest: {}", e.message()),
        })
    }

    /// The manifest path for a library path (`x/libfoo.so` → `x/libfoo.plugin.toml`).
    pub fn path_for_library(library: &Path) -> PathBuf {
        library.with_file_name(reverie_sdk::build::manifest_name(
            &library
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        ))
    }

    /// The manifest text for a loaded library's descriptors (what `reverie plugins add` writes).
    pub fn text_for(lib: &super::Library) -> String {
        let mut out = format!(
            "# Written by `reverie plugins add` from the library's descriptors.\nabi_version = {}\n",
            reverie_sdk::RV_ABI_VERSION
        );
        for d in &lib.plugins {
            out.push_str(&format!(
                "\n[[plugins]]\nid = {:?}\nkind = \"{}\"\nversion = {:?}\n",
                d.id, d.kind, d.version
            ));
        }
        out
    }

    /// The library path for a manifest path (`x/libfoo.plugin.toml` → `x/libfoo.so`).
    pub fn library_for(manifest: &Path) -> Option<PathBuf> {
        let name = manifest.file_name()?.to_str()?;
        let stem = name.strip_suffix(MANIFEST_SUFFIX)?;
        Some(manifest.with_file_name(format!("{stem}.{}", std::env::consts::DLL_EXTENSION)))
    }
}
