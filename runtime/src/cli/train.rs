//! `reverie train`, `reverie pretrain` and `reverie finetune`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use super::Cli;
use crate::protocol;
use crate::train::{Config, RunOptions, Trainer};

#[derive(Args, Debug)]
pub(super) struct TrainArgs {
    /// A preset from configs/ (urlb-pixels, cpu, cpu-state, tiny, tiny-pixels); train's default
    /// is tiny, pretrain's cpu.
    #[arg(long)]
    preset: Option<String>,
    /// A config TOML file instead of a preset.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// The env: a plugin id or a short name (pointmass, dmc:walker_stand).
    #[arg(long)]
    env: Option<String>,
    /// Observation the model sees: pixels or state.
    #[arg(long)]
    obs: Option<String>,
    /// Run folder (replay, checkpoints, metrics). Default: runs/<preset>-<env>-s<seed>
    /// (pretrain: runs/pretrain-<explorer>-<env>-s<seed>).
    #[arg(long, value_name = "DIR")]
    run: Option<PathBuf>,
    /// Seed of everything random in the run.
    #[arg(long)]
    seed: Option<u64>,
    /// Env frames to train for (overrides the preset; with --resume, extends the run). 0 on a
    /// run that evaluates (train, finetune): evaluate once at frame 0, train nothing, and keep
    /// that agent as the run's checkpoint — with `finetune --planner mppi`, zero-shot MPC.
    #[arg(long)]
    frames: Option<u64>,
    /// Continue the run in --run from its latest checkpoint with its stored config (flags that
    /// would change it are refused; --frames may extend it).
    #[arg(long)]
    resume: bool,
    /// Override a config key, e.g. `--set train.batch_size=8` (TOML value syntax; repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// No progress line on stderr.
    #[arg(long)]
    quiet: bool,
    /// Where the networks train and act: cpu, cuda or cuda:N (a build with `--features cuda`).
    /// Not stored in the run: it may resume on another device.
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Args, Debug)]
pub(super) struct PretrainArgs {
    /// The explorer: an id (org.reverie.explorer.lbs), a short name (lbs, icm, rnd, p2e, apt,
    /// random) or the path of a plugin library.
    #[arg(long)]
    explorer: String,
    /// The domain, whose primal task provides the frames (its reward reaches only the reward
    /// head, on stop-gradient features, for zero-shot planning; never with
    /// `--set explore.task_reward=false`): walker (walker_stand), quadruped (quadruped_walk),
    /// jaco (jaco_reach_top_left) or pointmass. --env overrides it.
    #[arg(long)]
    domain: Option<String>,
    #[command(flatten)]
    common: TrainArgs,
}

#[derive(Args, Debug)]
pub(super) struct FinetuneArgs {
    /// A pre-training snapshot folder (<run>/snapshots/<frames>, or a checkpoint folder
    /// <run>/ckpt/<frames>); its config gives the model. Absent: from scratch (the preset's).
    #[arg(long, value_name = "DIR")]
    from: Option<PathBuf>,
    /// The task: a URLB task (walker_run, quadruped_jump, ...); --env names any other env.
    #[arg(long)]
    task: Option<String>,
    /// Start the actor fresh instead of copying the snapshot's (the default on Jaco).
    #[arg(long)]
    no_init_actor: bool,
    /// Copy the snapshot's actor on Jaco too. The paper found the pre-trained actor harmful on
    /// Jaco's sparse reach tasks (its exploration goal can lie far from the target), so there
    /// the actor starts fresh unless this is given.
    #[arg(long, conflicts_with = "no_init_actor")]
    init_actor: bool,
    /// Copy the snapshot's critic and slow critic too.
    #[arg(long)]
    init_critic: bool,
    /// Act with a planner plugin from 5k frames on and in evaluation: dyna_mpc (the paper's
    /// hybrid), mppi (no values, the snapshot's reward head from frame 0: its frame-0
    /// evaluation is zero-shot MPC), actor, or a plugin id. Default: the actor acts directly.
    #[arg(long)]
    planner: Option<String>,
    #[command(flatten)]
    common: TrainArgs,
}

/// `--init-actor` / `--no-init-actor`, or neither (the protocol's default for the env).
fn init_actor_flag(f: &FinetuneArgs) -> Option<bool> {
    match (f.init_actor, f.no_init_actor) {
        (true, _) => Some(true),
        (_, true) => Some(false),
        _ => None,
    }
}

/// Applies the flags that change the config (`--set`, `--env`, `--obs`, `--seed`).
fn apply_flags(cfg: Config, a: &TrainArgs) -> Result<Config> {
    let mut cfg = cfg.with_overrides(&a.set)?;
    if let Some(e) = &a.env {
        cfg.env.id = e.clone();
    }
    if let Some(o) = &a.obs {
        cfg.env.obs = match o.as_str() {
            "pixels" => crate::train::config::ObsKind::Pixels,
            "state" => crate::train::config::ObsKind::State,
            _ => bail!("--obs must be pixels or state"),
        };
    }
    if let Some(s) = a.seed {
        cfg.train.seed = s;
    }
    Ok(cfg)
}

/// The lines in which two configs' TOML forms differ, as `- old` / `+ new` pairs.
fn config_diff(old: &Config, new: &Config) -> Result<Vec<String>> {
    crate::train::config::diff(old, new)
}

fn base_config(a: &TrainArgs, default_preset: &str) -> Result<Config> {
    match &a.config {
        Some(p) => Config::from_toml(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        ),
        None => Config::preset(a.preset.as_deref().unwrap_or(default_preset)),
    }
}

fn default_dir(prefix: &str, cfg: &Config) -> PathBuf {
    PathBuf::from("runs").join(format!(
        "{prefix}-{}-s{}",
        cfg.env.id.replace([':', '/', '.'], "_"),
        cfg.train.seed
    ))
}

pub(super) fn run(cli: &Cli, a: &TrainArgs) -> Result<()> {
    let cfg = apply_flags(base_config(a, "tiny")?, a)?;
    if cfg.explore.is_some() {
        bail!("the config has an [explore] section: run it with `reverie pretrain`");
    }
    if cfg.finetune.is_some() {
        bail!("the config has a [finetune] section: run it with `reverie finetune`");
    }
    let dir = a
        .run
        .clone()
        .unwrap_or_else(|| default_dir(a.preset.as_deref().unwrap_or("tiny"), &cfg));
    execute(cli, a, cfg, dir, "training")
}

pub(super) fn pretrain(cli: &Cli, p: &PretrainArgs) -> Result<()> {
    let a = &p.common;
    if a.resume {
        if let Some(dir) = &a.run {
            let stored = Trainer::checkpoint_config(dir)?;
            let id = stored.explore.as_ref().map_or("", |e| e.id.as_str());
            if id != p.explorer {
                bail!(
                    "{} was pre-trained with explorer `{id}`; resume it with --explorer {id}",
                    dir.display()
                );
            }
        }
    }
    let mut cfg = base_config(a, "cpu")?;
    if let Some(d) = &p.domain {
        cfg.env.id = protocol::domain_env(d)
            .map_err(|e| anyhow::anyhow!("--domain: {e}"))?
            .into();
    }
    let cfg = protocol::pretrain_config(cfg, &p.explorer);
    let cfg = apply_flags(cfg, a)?;
    let short = protocol::explorer_short_name(&p.explorer);
    let dir = a
        .run
        .clone()
        .unwrap_or_else(|| default_dir(&format!("pretrain-{short}"), &cfg));
    execute(cli, a, cfg, dir, "pre-training")
}

pub(super) fn finetune(cli: &Cli, f: &FinetuneArgs) -> Result<()> {
    let a = &f.common;
    let snapshot: Option<Config> = match &f.from {
        Some(dir) => {
            let md = crate::checkpoint::read_metadata(&dir.join(crate::checkpoint::AGENT_FILE))
                .with_context(|| format!("reading the snapshot {}", dir.display()))?;
            Some(serde_json::from_str(
                md.get("config").context("the snapshot has no config")?,
            )?)
        }
        None => None,
    };
    // The snapshot's config builds the same model; the protocol below replaces its run.
    let mut cfg = match &snapshot {
        Some(c) => c.clone(),
        None => base_config(a, "cpu")?,
    };
    if let Some(task) = &f.task {
        cfg.env.id = format!("dmc:{task}");
    }
    let cfg = protocol::finetune_config(
        cfg,
        &protocol::Finetune {
            from: f
                .from
                .as_ref()
                .map_or(String::new(), |p| p.display().to_string()),
            init_actor: init_actor_flag(f),
            init_critic: f.init_critic,
            planner: f.planner.clone().unwrap_or_default(),
        },
    );
    let cfg = apply_flags(cfg, a)?;
    if let Some(snap) = &snapshot {
        // Before the env is built from a config of another domain.
        let (theirs, ours) = (snap.domain()?, cfg.domain()?);
        if let (Some(task), true) = (&f.task, theirs.contains('.')) {
            // A plugin id: the snapshot's env is not a DMC domain, which --task always names.
            bail!(
                "--task {task} names a DMC task, but the snapshot was pre-trained on the env \
                 plugin {theirs}; fine-tune on that env with --env {theirs} instead"
            );
        }
        if theirs != ours {
            bail!(
                "the snapshot was pre-trained on the {theirs} domain and cannot be fine-tuned on a \
                 {ours} task; choose a {theirs} task or a {ours} snapshot"
            );
        }
    }
    let dir = a
        .run
        .clone()
        .unwrap_or_else(|| default_dir("finetune", &cfg));
    execute(cli, a, cfg, dir, "fine-tuning")
}

/// Starts or resumes the run in `dir` and trains it to its frames.
fn execute(cli: &Cli, a: &TrainArgs, mut cfg: Config, dir: PathBuf, what: &str) -> Result<()> {
    // Before anything in the run folder is written.
    let device =
        reverie_nn::device::parse(&a.device).map_err(|e| anyhow::anyhow!("--device: {e}"))?;
    if a.resume {
        // The stored config rules a resumed run; a flag that would change it is refused, not dropped.
        let stored = Trainer::checkpoint_config(&dir)?;
        let diff = config_diff(&stored, &apply_flags(stored.clone(), a)?)?;
        if !diff.is_empty() {
            bail!(
                "--resume continues {} with the config stored in its checkpoint; these flags would \
                 change it:\n  {}\nstart a new run (another --run) to train with them; only --frames \
                 may change on resume",
                dir.display(),
                diff.join("\n  ")
            );
        }
        cfg = stored;
    } else if Trainer::has_checkpoint(&dir) {
        bail!(
            "{} already holds a run; pass --resume to continue it or choose another --run",
            dir.display()
        );
    } else if dir.join("replay").is_dir() {
        eprintln!(
            "warning: {} holds the files of a run stopped before its first checkpoint; starting \
             it again from nothing",
            dir.display()
        );
    }
    if let Some(f) = a.frames {
        cfg.train.num_train_frames = f;
    }
    if let Err(e) = cfg.validate() {
        let given = a
            .set
            .iter()
            .find(|s| s.split('=').next().map(str::trim) == Some(&e.key));
        match given {
            Some(s) => bail!("{e} (from --set {s})"),
            None => bail!(
                "{e} (from the preset or the stored config; override it with --set {}=...)",
                e.key
            ),
        }
    }
    std::fs::create_dir_all(&dir)?;
    std::fs::write(dir.join("config.resolved.toml"), toml::to_string(&cfg)?)?;
    // A process-wide malloc setting: right for this training process, not for a library host.
    if std::env::var_os("REVERIE_TUNE_MALLOC").is_none_or(|v| v != "0") {
        reverie_nn::kernels::tune_allocator();
    }
    // The trainer lives on a worker of rayon's pool, so the kernels' splits fork there (one half
    // on this thread) instead of being injected from outside and waited for: at two threads the
    // actor-critic update 8% and the W3 imagination step 6% faster (BENCHMARKS "The training
    // loop on a worker"). All of it, from its creation: a pixel env must be stepped on the thread
    // that made its GL context. Workers get 64 MiB stacks (reserved, touched as used; the main
    // thread has 8) for candle's recursive graph walks; building the pool fails only if it exists
    // already, and then it keeps its own.
    let _ = rayon::ThreadPoolBuilder::new()
        .stack_size(64 << 20)
        .build_global();
    rayon::scope(|_| -> Result<()> {
        let registry = cli.registry()?;
        let opts = RunOptions {
            dir: dir.clone(),
            progress: !a.quiet,
            device,
        };
        let mut t = Trainer::new(cfg, registry, &opts)?;
        let compute: Vec<String> = t
            .compute()
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        eprintln!("compute: {}", compute.join(", "));
        if a.resume {
            for (d, e) in t.resume()? {
                eprintln!(
                    "warning: skipped the damaged checkpoint {}: {e:#}",
                    d.display()
                );
            }
            eprintln!(
                "resumed {} at {} agent steps, {} episodes, {} updates",
                dir.display(),
                t.st.step,
                t.st.episodes,
                t.agent.updates
            );
        } else {
            eprintln!(
                "{what} {} parameters into {}",
                t.agent.store.num_params(),
                dir.display()
            );
        }
        t.run()?;
        eprintln!(
            "done: {} episodes, {} updates, last return {}, last eval {}",
            t.st.episodes,
            t.agent.model_opt.steps(),
            t.st.last_return.map_or("-".into(), |v| format!("{v:.1}")),
            t.st.last_eval.map_or("-".into(), |v| format!("{v:.1}"))
        );
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jaco_fine_tunes_a_fresh_actor_unless_asked() {
        use clap::Parser;
        let args = |extra: &[&str]| {
            let cli = crate::cli::Cli::try_parse_from(
                ["reverie", "finetune", "--task", "x"].iter().chain(extra),
            )
            .unwrap();
            match cli.command {
                crate::cli::Command::Finetune(f) => f,
                _ => unreachable!(),
            }
        };
        for (flags, walker, jaco) in [
            (&[][..], true, false),
            (&["--init-actor"][..], true, true),
            (&["--no-init-actor"][..], false, false),
        ] {
            let f = args(flags);
            let copies = |env| protocol::copies_actor(env, init_actor_flag(&f));
            assert_eq!(copies("dmc:walker_run"), walker, "{flags:?}");
            assert_eq!(copies("dmc:jaco_reach_top_left"), jaco, "{flags:?}");
        }
        assert!(crate::cli::Cli::try_parse_from([
            "reverie",
            "finetune",
            "--init-actor",
            "--no-init-actor"
        ])
        .is_err());
    }

    #[test]
    fn config_diff_names_the_changed_keys() {
        let a = Config::preset("tiny").unwrap();
        let mut b = a.clone();
        assert!(config_diff(&a, &b).unwrap().is_empty());
        b.train.seed = 9;
        b.agent.model.rssm.deter = 7;
        let d = config_diff(&a, &b).unwrap();
        for l in [
            "- train.seed = 1",
            "+ train.seed = 9",
            "- agent.model.rssm.deter = 64",
            "+ agent.model.rssm.deter = 7",
        ] {
            assert!(d.contains(&l.to_string()), "{l} not in {d:?}");
        }
        assert_eq!(d.len(), 4, "{d:?}");
    }
}
