//! The `reverie` command line: one file per subcommand group.

mod agent;
mod bundle;
mod env;
mod plot;
mod plugins;
mod protocol;
mod train;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// reverie: model-based unsupervised RL from pixels, with plugin explorers, planners and envs.
#[derive(Parser, Debug)]
#[command(name = "reverie", version, about, long_about = None)]
pub struct Cli {
    /// Extra plugin folders, searched before REVERIE_PLUGIN_PATH and the executable's folder.
    #[arg(long = "plugin-path", global = true, value_name = "DIR")]
    pub plugin_path: Vec<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List and check plugins.
    #[command(subcommand)]
    Plugins(plugins::PluginsCommand),
    /// Run environments.
    #[command(subcommand)]
    Env(env::EnvCommand),
    /// Train Dreamer on an env's task reward (supervised baseline / oracle).
    Train(train::TrainArgs),
    /// Pre-train a world model and actor without rewards, with an explorer plugin.
    Pretrain(train::PretrainArgs),
    /// Fine-tune on a task from a pre-training snapshot (or from scratch).
    Finetune(train::FinetuneArgs),
    /// Draw a run's learning curves to PNG.
    Plot(plot::PlotArgs),
    /// Plan, run (here or on Slurm), follow and report a study matrix: the URLB protocol.
    #[command(subcommand)]
    Protocol(protocol::ProtocolCommand),
    /// Serve a trained checkpoint through the step API.
    #[command(subcommand)]
    Agent(agent::AgentCommand),
    /// Write a relocatable folder for a host project: C headers, libreverie_c, plugins, checkpoint.
    Bundle(bundle::BundleArgs),
}

impl Cli {
    /// The plugin registry for this invocation.
    fn registry(&self) -> anyhow::Result<crate::plugin::Registry> {
        let mut path = self.plugin_path.clone();
        path.extend(crate::plugin::default_search_path());
        Ok(crate::plugin::Registry::discover(path)?)
    }
}

/// Parses the arguments and runs the command; errors print as `error: ...` with exit code 1.
pub fn main() -> ExitCode {
    reverie_nn::kernels::single_candle_pool();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Plugins(c) => plugins::run(&cli, c),
        Command::Env(c) => env::run(&cli, c),
        Command::Train(a) => train::run(&cli, a),
        Command::Pretrain(a) => train::pretrain(&cli, a),
        Command::Finetune(a) => train::finetune(&cli, a),
        Command::Plot(a) => plot::run(a),
        Command::Protocol(c) => protocol::run(&cli, c),
        Command::Agent(c) => agent::run(&cli, c),
        Command::Bundle(a) => bundle::run(&cli, a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
