use super::Cli;
use crate::plugin::{Descriptor, Env, Explorer, Kind, Library, Manifest, Planner};
use clap::Subcommand;
use reverie_sdk::*;
use std::path::{Path, PathBuf};

#[derive(Subcommand, Debug)]
pub(super) enum PluginsCommand {
    /// List the plugins in the search path (reads manifests; runs no plugin code).
    List,
    /// Load a library, validate it, create and destroy one instance of each plugin.
    Check {
        /// The plugin library (.so).
        path: PathBuf,
        /// Config TOML for the test instances (default: empty, the plugin's defaults).
        #[arg(long, default_value = "")]
        config: String,
    },
    /// Validate a library as `check` does, then write its manifest beside it (or copy both into
    /// a plugin folder), so the search path lists it.
    Add {
        /// The plugin library (.so).
        path: PathBuf,
        /// Install into this folder (e.g. one on REVERIE_PLUGIN_PATH) instead of beside the library.
        #[arg(long, value_name = "DIR")]
        to: Option<PathBuf>,
        /// Config TOML for the test instances.
        #[arg(long, default_value = "")]
        config: String,
    },
}

pub(super) fn run(cli: &Cli, cmd: &PluginsCommand) -> anyhow::Result<()> {
    match cmd {
        PluginsCommand::List => {
            let registry = cli.registry()?;
            println!("{:<36} {:<9} {:<9} library", "id", "kind", "version");
            for l in registry.listed() {
                println!(
                    "{:<36} {:<9} {:<9} {}",
                    l.plugin.id,
                    l.plugin.kind.to_string(),
                    l.plugin.version,
                    l.library.display()
                );
                if !l.plugin.tasks.is_empty() {
                    println!("    tasks: {}", l.plugin.tasks.join(", "));
                }
            }
            for problem in registry.skipped() {
                eprintln!("warning: skipped {problem}");
            }
            for lib in registry.unlisted() {
                eprintln!(
                    "warning: {} has no manifest, so it is not listed; if it is a reverie plugin, \
                     run `reverie plugins add {}`",
                    lib.display(),
                    lib.display()
                );
            }
            if registry.listed().is_empty() {
                let dirs: Vec<String> = registry
                    .search_path()
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect();
                println!(
                    "(no plugins in {}; build them with `cargo build --workspace`)",
                    dirs.join(":")
                );
            }
            Ok(())
        }
        PluginsCommand::Check { path, config } => check(path, config),
        PluginsCommand::Add { path, to, config } => add(path, to.as_deref(), config),
    }
}

fn add(path: &Path, to: Option<&Path>, config: &str) -> anyhow::Result<()> {
    check(path, config)?;
    let lib = Library::load(path)?;
    let library = match to {
        None => path.to_path_buf(),
        Some(dir) => {
            std::fs::create_dir_all(dir)?;
            let name = path
                .file_name()
                .ok_or_else(|| anyhow::anyhow!("{} is not a file", path.display()))?;
            let dest = dir.join(name);
            std::fs::copy(path, &dest)?;
            dest
        }
    };
    let manifest = Manifest::path_for_library(&library);
    crate::files::atomic_write(&manifest, Manifest::text_for(&lib).as_bytes())?;
    println!("wrote {}", manifest.display());
    Ok(())
}

fn flag_names(flags: u64) -> String {
    let names = [
        (RV_CAP_RELABEL, "relabel"),
        (RV_CAP_REWARD, "reward"),
        (RV_CAP_REWARD_VJP, "reward_vjp"),
        (RV_CAP_CONTEXT, "context"),
        (RV_CAP_STATE, "state"),
        (RV_CAP_RANDOM_ACTIONS, "random_actions"),
        (RV_CAP_SUCCESSOR_FEATURES, "successor_features"),
    ];
    let on: Vec<&str> = names
        .iter()
        .filter(|(b, _)| flags & b != 0)
        .map(|(_, n)| *n)
        .collect();
    if on.is_empty() {
        "-".into()
    } else {
        on.join(", ")
    }
}

/// Dims of the reference world model (DreamerV2 on URLB pixels), for test instances.
pub(crate) const CHECK_DIMS: RvExplorerDims = RvExplorerDims {
    struct_size: 0,
    feat_dim: 1224,
    deter_dim: 200,
    stoch_dim: 1024,
    embed_dim: 1536,
    action_dim: 6,
    seed: 0,
    obs_channels: 3,
    obs_height: 64,
    obs_width: 64,
    obs_state_dim: 0,
    device: RV_DEVICE_CPU,
    device_ordinal: 0,
};

fn check_instance(d: &Descriptor, config: &str) -> anyhow::Result<String> {
    Ok(match d.kind {
        Kind::Explorer => {
            let e = Explorer::create(d.clone(), config, CHECK_DIMS)?;
            format!("context_dim {}", e.context_dim())
        }
        Kind::Planner => {
            Planner::create(d.clone(), config, &[-1.0; 6], &[1.0; 6], 0)?;
            "created for 6 action dims".into()
        }
        Kind::Env => {
            let e = Env::create(d.clone(), config)?;
            let s = e.spec();
            format!(
                "action_dim {}, pixels {}x{}x{}, state_dim {}, action_repeat {}, max_steps {}",
                s.action_dim,
                s.obs_height,
                s.obs_width,
                s.obs_channels,
                s.state_dim,
                s.action_repeat,
                s.max_steps
            )
        }
    })
}

fn check(path: &Path, config: &str) -> anyhow::Result<()> {
    let lib = Library::load(path)?;
    println!(
        "{}: ABI {RV_ABI_VERSION}, SDK {}, {} plugin(s)",
        lib.path.display(),
        lib.sdk_version,
        lib.plugins.len()
    );
    for d in &lib.plugins {
        println!("  {} {} ({}): {}", d.id, d.version, d.kind, d.description);
        println!("    capabilities: {}", flag_names(d.flags));
        if !d.inputs.is_empty() {
            println!("    inputs: {}", d.inputs.join(", "));
        }
        println!("    instance: ok, {}", check_instance(d, config)?);
    }
    Ok(())
}
