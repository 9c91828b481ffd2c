use super::Kind;
use reverie_sdk::*;
use std::path::PathBuf;

/// Everything that can go wrong between the host and a plugin. Each message names the library or
/// plugin and, where there is one, the fix.
#[derive(Debug, thiserror::Error)]
pub enum PluginError {
    /// The dynamic loader refused the file.
    #[error("{path}: cannot load the library: {reason}")]
    Load {
        /// The library.
        path: PathBuf,
        /// The loader's words.
        reason: String,
    },
    /// The library has no `rv_plugin_entry`.
    #[error("{path}: no `rv_plugin_entry` symbol, so this is not a reverie plugin; export it with reverie_sdk::export_plugins! or as declared in reverie.h")]
    NoEntry {
        /// The library.
        path: PathBuf,
    },
    /// The library speaks another ABI version.
    #[error("{path}: the plugin speaks reverie ABI version {plugin}, this host speaks version {host}; rebuild the plugin against reverie.h for ABI {host}")]
    AbiVersion {
        /// The library.
        path: PathBuf,
        /// What the plugin says it speaks.
        plugin: u32,
        /// What this host speaks.
        host: u32,
    },
    /// A descriptor or vtable is malformed.
    #[error("{path}: invalid plugin descriptor{}: {reason}", id.as_ref().map(|i| format!(" `{i}`")).unwrap_or_default())]
    Descriptor {
        /// The library.
        path: PathBuf,
        /// The plugin id, when it could be read.
        id: Option<String>,
        /// What is wrong.
        reason: String,
    },
    /// A manifest cannot be read or disagrees with the library.
    #[error("{path}: {reason}")]
    Manifest {
        /// The manifest.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Two libraries provide the same plugin id.
    #[error("plugin id `{id}` is provided by both {first} and {second}; remove one of them from the search path")]
    DuplicateId {
        /// The id.
        id: String,
        /// The first library.
        first: PathBuf,
        /// The second library.
        second: PathBuf,
    },
    /// No plugin has the requested id.
    #[error("no plugin `{id}` in the search path ({searched}); `reverie plugins list` shows what is there")]
    NotFound {
        /// The id asked for.
        id: String,
        /// The folders searched.
        searched: String,
    },
    /// The plugin is of another kind than the caller asked for.
    #[error("`{id}` is {} plugin, not {}", actual.with_article(), expected.with_article())]
    WrongKind {
        /// The id.
        id: String,
        /// The kind asked for.
        expected: Kind,
        /// The kind it has.
        actual: Kind,
    },
    /// A plugin call returned an error status.
    #[error("{id}: `{call}` failed with {}: {message}", status_name(*status))]
    Call {
        /// The plugin.
        id: String,
        /// The vtable function.
        call: &'static str,
        /// Its `RV_ERR_*` status.
        status: RvStatus,
        /// The plugin's message.
        message: String,
    },
    /// A plugin wrote NaN or infinity into an output.
    #[error("{id}: `{call}` wrote a non-finite value ({value}) at {output}[{index}]; the plugin is misbehaving")]
    NonFinite {
        /// The plugin.
        id: String,
        /// The vtable function.
        call: &'static str,
        /// The output buffer.
        output: &'static str,
        /// The first bad element.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// The caller passed something the plugin cannot take (checked before calling it).
    #[error("{id}: {message}")]
    Input {
        /// The plugin.
        id: String,
        /// What is wrong.
        message: String,
    },
}

impl PluginError {
    /// The `RV_ERR_*` status behind a call error.
    pub fn status(&self) -> Option<RvStatus> {
        match self {
            PluginError::Call { status, .. } => Some(*status),
            _ => None,
        }
    }
}

/// The name of an `RV_*` status code.
pub fn status_name(status: RvStatus) -> &'static str {
    match status {
        RV_OK => "RV_OK",
        RV_ERR_INVALID_ARGUMENT => "RV_ERR_INVALID_ARGUMENT",
        RV_ERR_CONFIG => "RV_ERR_CONFIG",
        RV_ERR_UNSUPPORTED => "RV_ERR_UNSUPPORTED",
        RV_ERR_ABI => "RV_ERR_ABI",
        RV_ERR_PANIC => "RV_ERR_PANIC",
        RV_ERR_NON_FINITE => "RV_ERR_NON_FINITE",
        RV_ERR_IO => "RV_ERR_IO",
        RV_ERR_STATE => "RV_ERR_STATE",
        RV_ERR_HOST => "RV_ERR_HOST",
        RV_ERR_INTERNAL => "RV_ERR_INTERNAL",
        _ => "an unknown status",
    }
}
