//! `reverie agent`: a trained checkpoint served through the step API ([`crate::agent`]), as a
//! host application would run it.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Subcommand;

use super::Cli;
use crate::agent::{Agent, AgentOptions, Observation};

#[derive(Subcommand, Debug)]
pub(super) enum AgentCommand {
    /// Drive the checkpoint's own env with the step API and print returns and step latency.
    Run {
        /// A run folder (its newest checkpoint), a checkpoint folder or an agent.safetensors.
        checkpoint: PathBuf,
        /// Planners to run in turn: actor, dyna_mpc, mppi or a plugin id.
        #[arg(long, value_delimiter = ',', default_value = "actor")]
        planner: Vec<String>,
        /// Planner config TOML (for every planner given).
        #[arg(long)]
        planner_config: Option<String>,
        /// Episodes per planner.
        #[arg(long, default_value_t = 2)]
        episodes: u32,
        /// Anytime planning budget per step, in milliseconds.
        #[arg(long)]
        budget_ms: Option<f64>,
        /// Seed of the env and the agent.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// End each episode after this many agent steps (the host's own time limit; default:
        /// the env's).
        #[arg(long)]
        max_steps: Option<u64>,
        /// Where the networks run: cpu, cuda or cuda:N (a build with `--features cuda`).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
}

pub(super) fn run(cli: &Cli, cmd: &AgentCommand) -> Result<()> {
    let AgentCommand::Run {
        checkpoint,
        planner,
        planner_config,
        episodes,
        budget_ms,
        seed,
        max_steps,
        device,
    } = cmd;
    for p in planner {
        let opts = AgentOptions {
            planner: Some(p.clone()),
            planner_config: planner_config.clone(),
            seed: *seed,
            budget_ms: *budget_ms,
            plugin_path: cli.plugin_path.clone(),
            device: device.clone(),
            ..Default::default()
        };
        let mut agent = Agent::open(checkpoint, opts)?;
        let spec = agent.spec().clone();
        // The env as trained, with this run's seed.
        let mut env_cfg: toml::Table = toml::from_str(&spec.env_config)?;
        env_cfg.insert("seed".into(), toml::Value::Integer(*seed as i64));
        let mut env = cli
            .registry()?
            .env(&spec.env, &toml::to_string(&env_cfg)?)?;
        let mut obs = env.observation_buffers();
        let (mut returns, mut ms) = (Vec::new(), Vec::new());
        for _ in 0..*episodes {
            env.reset(&mut obs)?;
            agent.reset()?;
            let mut ret = 0f64;
            for step in 1.. {
                let o = if obs.pixels.is_empty() {
                    Observation::State(&obs.state)
                } else {
                    Observation::Pixels(&obs.pixels)
                };
                let t = Instant::now();
                let a = agent.step(o)?;
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                let s = env.step(a, &mut obs)?;
                ret += s.reward as f64;
                if s.is_last || max_steps.is_some_and(|m| step >= m) {
                    break;
                }
            }
            returns.push(ret);
        }
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
        let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
        let each: Vec<String> = returns.iter().map(|r| format!("{r:.1}")).collect();
        println!(
            "{} on {}{}: return {mean:.1} over {episodes} episodes ({}), step {:.2} ms p50, {:.2} ms p99 ({} steps)",
            spec.planner,
            spec.env,
            spec.task.as_deref().map(|t| format!(" {t}")).unwrap_or_default(),
            each.join(", "),
            at(0.5),
            at(0.99),
            ms.len()
        );
    }
    Ok(())
}
