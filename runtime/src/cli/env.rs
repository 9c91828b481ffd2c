use super::Cli;
use clap::Subcommand;

#[derive(Subcommand, Debug)]
pub(super) enum EnvCommand {
    /// Run episodes of an env plugin with uniformly random actions and print their returns.
    Run {
        /// The env plugin id, e.g. org.reverie.env.pointmass.
        id: String,
        /// Config TOML for the env (e.g. 'seed = 3').
        #[arg(long, default_value = "")]
        config: String,
        /// Episodes to run.
        #[arg(long, default_value_t = 2)]
        episodes: u32,
        /// Seed of the random actions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

pub(super) fn run(cli: &Cli, cmd: &EnvCommand) -> anyhow::Result<()> {
    let EnvCommand::Run {
        id,
        config,
        episodes,
        seed,
    } = cmd;
    let registry = cli.registry()?;
    let mut env = registry.env(id, config)?;
    let spec = *env.spec();
    println!(
        "{id}: action_dim {}, pixels {}x{}x{}, state_dim {}, {} steps per episode",
        spec.action_dim,
        spec.obs_height,
        spec.obs_width,
        spec.obs_channels,
        spec.state_dim,
        spec.max_steps
    );
    let mut obs = env.observation_buffers();
    let mut rng = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1; // xorshift needs a non-zero state
    let mut action = vec![0f32; spec.action_dim as usize];
    for ep in 0..*episodes {
        let start = std::time::Instant::now();
        env.reset(&mut obs)?;
        let (mut ret, mut steps) = (0f64, 0u32);
        loop {
            for a in action.iter_mut() {
                // xorshift64*: uniform in [-1, 1]
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                *a = ((rng >> 40) as f32 / (1u64 << 23) as f32) - 1.0;
            }
            let s = env.step(&action, &mut obs)?;
            ret += s.reward as f64;
            steps += 1;
            if s.is_last {
                break;
            }
        }
        let secs = start.elapsed().as_secs_f64();
        println!(
            "episode {ep}: return {ret:.3} over {steps} steps ({:.0} steps/s)",
            steps as f64 / secs
        );
    }
    Ok(())
}
