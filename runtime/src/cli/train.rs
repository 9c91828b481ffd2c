//! `reverie train`, `reverie pretrain` and `reverie plot`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use super::Cli;
use crate::train::config::{ExploreConfig, FinetuneConfig};
use crate::train::metrics::read_series;
use crate::train::report::{plot_panels, smooth, Series};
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
    /// Env frames to train for (overrides the preset; with --resume, extends the run).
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
    /// The domain, whose primal task provides the frames (its reward is never read): walker
    /// (walker_stand), quadruped (quadruped_walk), jaco (jaco_reach_top_left) or pointmass.
    /// --env overrides it.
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
    /// hybrid), mppi, actor, or a plugin id. Default: the actor acts directly.
    #[arg(long)]
    planner: Option<String>,
    #[command(flatten)]
    common: TrainArgs,
}

/// Whether fine-tuning copies the snapshot's actor: yes, unless `--no-init-actor`, or on Jaco
/// without `--init-actor` (the paper's best Jaco setting starts the actor fresh).
fn copies_actor(f: &FinetuneArgs, env_id: &str) -> bool {
    !f.no_init_actor && (f.init_actor || !env_id.starts_with("dmc:jaco_"))
}

/// The reference's pre-training env of each domain (its primal task).
fn domain_env(domain: &str) -> Result<&'static str> {
    Ok(match domain {
        "walker" => "dmc:walker_stand",
        "quadruped" => "dmc:quadruped_walk",
        "pointmass" => "pointmass",
        "jaco" => "dmc:jaco_reach_top_left",
        _ => bail!("--domain {domain}: expected walker, quadruped, jaco or pointmass"),
    })
}

/// The reference's behaviour settings per explorer (reward-normaliser momentum, actor entropy
/// scale; reference notes §1.5); a stranger's explorer gets the common exploration setting
/// (0.95, 0).
fn explorer_behavior(explorer: &str) -> (f64, f64) {
    let short = explorer
        .rsplit(['.', '/'])
        .next()
        .unwrap_or(explorer)
        .trim_start_matches("libreverie_explorer_");
    match short {
        "random" => (1.0, 1e-4),
        "rnd" | "aps" => (1.0, 0.0),
        "diayn" => (0.95, 0.1),
        _ => (0.95, 0.0),
    }
}

/// The reference's snapshot frames.
const SNAPSHOTS: [u64; 4] = [100_000, 500_000, 1_000_000, 2_000_000];

/// Applies the flags that change the config (`--set`, `--env`, `--obs`, `--seed`).
fn apply_flags(cfg: Config, a: &TrainArgs) -> Result<Config> {
    let mut cfg = apply_overrides(cfg, &a.set)?;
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
        cfg.env.id = domain_env(d)?.into();
    }
    let explore = cfg.explore.get_or_insert_with(|| ExploreConfig {
        snapshots: SNAPSHOTS.to_vec(),
        ..Default::default()
    });
    explore.id = p.explorer.clone();
    let (momentum, actor_ent) = explorer_behavior(&p.explorer);
    cfg.agent.behavior.reward_norm.momentum = momentum;
    cfg.agent.behavior.actor_ent = actor_ent;
    let cfg = apply_flags(cfg, a)?;
    let short = p.explorer.rsplit(['.', '/']).next().unwrap_or("explorer");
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
    cfg.explore = None;
    cfg.finetune = Some(FinetuneConfig {
        from: f
            .from
            .as_ref()
            .map_or(String::new(), |p| p.display().to_string()),
        init_actor: copies_actor(f, &cfg.env.id),
        init_critic: f.init_critic,
        // MPPI plans on the reward head alone (the zero-shot setting).
        planner_value: f.planner.as_deref() != Some("mppi"),
        planner: f.planner.clone().unwrap_or_default(),
        ..Default::default()
    });
    // The reference's fine-tuning protocol (reference notes §1.4, §4.2): 100k frames, the actor
    // collects the first 4k without updates, an update per 10 frames, 10 eval episodes every
    // 10k; reward head on the features' gradient (grad_heads [decoder, reward]), reward
    // normaliser off, entropy scale 1e-4.
    let t = &mut cfg.train;
    (t.num_train_frames, t.num_seed_frames, t.train_every_frames) = (100_000, 4000, 10);
    (t.eval_every_frames, t.num_eval_episodes) = (10_000, 10);
    // Skill agents (DIAYN, APS; reference notes §8): the reward head on stopped features (their
    // grad_heads stay [decoder], Q9), and APS's entropy scale stays 0 (Q8: the reference sets
    // `sf_actor_ent`, a key nothing reads).
    let b = &mut cfg.agent.behavior;
    cfg.agent.model.reward_grad = b.context_dim == 0;
    b.reward_norm.momentum = 1.0;
    b.actor_ent = if b.successor_features { 0.0 } else { 1e-4 };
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

/// Applies `a.b.c=value` overrides to a config through its TOML form.
fn apply_overrides(cfg: Config, sets: &[String]) -> Result<Config> {
    if sets.is_empty() {
        return Ok(cfg);
    }
    let mut v = toml::Value::try_from(&cfg)?;
    for s in sets {
        let (key, val) = s
            .split_once('=')
            .with_context(|| format!("--set {s}: expected KEY=VALUE"))?;
        let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("x = {val}"))
            .map(|mut t| t.remove("x").unwrap())
            .unwrap_or_else(|_| toml::Value::String(val.to_string()));
        let mut cur = &mut v;
        let parts: Vec<&str> = key.trim().split('.').collect();
        for (i, p) in parts.iter().enumerate() {
            let table = cur
                .as_table_mut()
                .with_context(|| format!("--set {key}: {p} is not a table"))?;
            if i + 1 == parts.len() {
                if !table.contains_key(*p) {
                    bail!("--set {key}: no such config key");
                }
                table.insert(p.to_string(), parsed.clone());
                break;
            }
            cur = table
                .get_mut(*p)
                .with_context(|| format!("--set {key}: no such config key"))?;
        }
    }
    Ok(v.try_into()?)
}

#[derive(Args, Debug)]
pub(super) struct PlotArgs {
    /// Run folder with metrics.jsonl; several: one panel per run of --key (e.g. the intrinsic
    /// reward of each explorer's pre-training).
    #[arg(required = true, num_args = 1..)]
    runs: Vec<PathBuf>,
    /// Output PNG (default <run>/curves.png; required for several runs).
    #[arg(short, long)]
    out: Option<PathBuf>,
    /// The update metric compared across several runs.
    #[arg(long, default_value = "imag_reward_raw")]
    key: String,
    /// Compare the runs' evaluation returns in one panel instead: runs named alike but for a
    /// `-s<seed>` suffix are one curve, their mean with the min–max band over seeds shaded.
    #[arg(long)]
    eval: bool,
}

pub(super) fn plot(a: &PlotArgs) -> Result<()> {
    if a.eval {
        return plot_eval(a);
    }
    if a.runs.len() > 1 {
        return plot_compare(a);
    }
    let run = &a.runs[0];
    let m = run.join("metrics.jsonl");
    let ep = read_series(&m, "episode", "frame", "return")?;
    let ev = read_series(&m, "eval", "frame", "return")?;
    // A pre-training run reads no env reward: its first panel is the explorer's reward.
    let mut panels = if ep.is_empty() && ev.is_empty() {
        vec![(
            "intrinsic reward (imagined)".to_string(),
            vec![
                Series::line("raw", read_series(&m, "train", "frame", "imag_reward_raw")?),
                Series::line(
                    "normalised",
                    read_series(&m, "train", "frame", "imag_reward")?,
                ),
            ],
        )]
    } else {
        vec![(
            "return".to_string(),
            vec![
                Series::line("eval (noise-free actor or planner)", ev),
                Series::line("train episodes (moving avg 10)", smooth(&ep, 10)),
            ],
        )]
    };
    let train = |keys: &[&str]| -> Result<Vec<Series>> {
        keys.iter()
            .map(|k| {
                Ok(Series::line(
                    k.to_string(),
                    read_series(&m, "train", "frame", k)?,
                ))
            })
            .collect()
    };
    // The observation loss has its own panel: from pixels it is ~10^4 (it includes the Gaussian's
    // constant, 0.92 per pixel value) and would flatten the reward and KL curves.
    panels.push(("observation loss".into(), train(&["obs_loss"])?));
    panels.push((
        "reward and KL losses".into(),
        train(&["reward_loss", "kl_loss"])?,
    ));
    panels.push((
        "actor-critic".into(),
        train(&["imag_return", "critic_loss"])?,
    ));
    // An explorer's own metrics (names the learner does not write) get a panel of their own.
    let own: Vec<String> = explorer_metric_names(&m)?;
    if !own.is_empty() {
        let keys: Vec<&str> = own.iter().map(String::as_str).collect();
        panels.push(("explorer".into(), train(&keys)?));
    }
    let out = a.out.clone().unwrap_or_else(|| run.join("curves.png"));
    let title = run
        .file_name()
        .map_or("run".into(), |s| s.to_string_lossy().to_string());
    plot_panels(&out, &title, &panels)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// The name of a run without its seed: `lbs-actor-s3` → `lbs-actor`.
fn without_seed(name: &str) -> &str {
    match name.rsplit_once("-s") {
        Some((stem, seed)) if !seed.is_empty() && seed.bytes().all(|b| b.is_ascii_digit()) => stem,
        _ => name,
    }
}

/// A run's (frame, value) points.
type Curve = Vec<(f64, f64)>;

/// Mean and (x, min, max) over seeds at each frame where any seed evaluated.
fn over_seeds(seeds: &[Curve]) -> (Curve, Vec<(f64, f64, f64)>) {
    let mut at: std::collections::BTreeMap<u64, Vec<f64>> = Default::default();
    for s in seeds {
        for &(x, y) in s {
            at.entry(x as u64).or_default().push(y);
        }
    }
    let mean = at
        .iter()
        .map(|(&x, ys)| (x as f64, ys.iter().sum::<f64>() / ys.len() as f64))
        .collect();
    let band = at
        .iter()
        .map(|(&x, ys)| {
            let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            (x as f64, lo, hi)
        })
        .collect();
    (mean, band)
}

/// One panel: each group of runs (named alike but for the seed) as its mean eval return, with
/// the spread over seeds shaded; the table of means printed.
fn plot_eval(a: &PlotArgs) -> Result<()> {
    let out = a.out.clone().context("--eval needs --out for the PNG")?;
    let mut groups: Vec<(String, Vec<Curve>)> = Vec::new();
    for run in &a.runs {
        let name = run
            .file_name()
            .map_or("run".into(), |s| s.to_string_lossy().to_string());
        let points = read_series(&run.join("metrics.jsonl"), "eval", "frame", "return")?;
        if points.is_empty() {
            bail!(
                "{} has no evaluation records (eval every 0 frames?)",
                run.display()
            );
        }
        let stem = without_seed(&name).to_string();
        match groups.iter_mut().find(|(g, _)| *g == stem) {
            Some((_, seeds)) => seeds.push(points),
            None => groups.push((stem, vec![points])),
        }
    }
    let mut series = Vec::new();
    for (name, seeds) in &groups {
        let (mean, band) = over_seeds(seeds);
        let row: Vec<String> = mean.iter().map(|(x, y)| format!("{x}: {y:.1}")).collect();
        println!("{name} ({} seed(s)): {}", seeds.len(), row.join(", "));
        let label = format!(
            "{name} ({} seed{})",
            seeds.len(),
            if seeds.len() == 1 { "" } else { "s" }
        );
        series.push(Series {
            label,
            points: mean,
            band: if seeds.len() > 1 { band } else { Vec::new() },
        });
    }
    plot_panels(&out, "evaluation return", &[("eval return".into(), series)])?;
    println!("wrote {}", out.display());
    Ok(())
}

/// One panel per run: `--key` of its update records against frames.
fn plot_compare(a: &PlotArgs) -> Result<()> {
    let out = a
        .out
        .clone()
        .context("several runs need --out for the comparison PNG")?;
    let mut panels = Vec::new();
    for run in &a.runs {
        let name = run
            .file_name()
            .map_or("run".into(), |s| s.to_string_lossy().to_string());
        let points = read_series(&run.join("metrics.jsonl"), "train", "frame", &a.key)?;
        if points.is_empty() {
            bail!("{} has no `{}` in its update records", run.display(), a.key);
        }
        panels.push((
            name.clone(),
            vec![Series::line(format!("{name}: {}", a.key), points)],
        ));
    }
    plot_panels(&out, &a.key, &panels)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// The keys of a run's update records that the learner does not write: the explorer's metrics.
fn explorer_metric_names(metrics: &std::path::Path) -> Result<Vec<String>> {
    let learner = serde_json::to_value(crate::train::dreamer::UpdateMetrics::default())?;
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("reading {}", metrics.display()))?;
    let first = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("kind").and_then(|k| k.as_str()) == Some("train"));
    let Some(serde_json::Value::Object(rec)) = first else {
        return Ok(vec![]);
    };
    Ok(rec
        .keys()
        .filter(|k| !["kind", "frame", "update"].contains(&k.as_str()) && learner.get(k).is_none())
        .cloned()
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eval_curves_group_runs_by_name_without_the_seed() {
        assert_eq!(without_seed("lbs-actor-s12"), "lbs-actor");
        assert_eq!(without_seed("scratch-dyna_mpc-s1"), "scratch-dyna_mpc");
        assert_eq!(without_seed("runs-s"), "runs-s");
        assert_eq!(without_seed("walker-stand"), "walker-stand");
        assert_eq!(without_seed("a-s1x"), "a-s1x");
        // A frame the second seed has not reached yet counts the first alone.
        let (mean, band) = over_seeds(&[
            vec![(0.0, 10.0), (5000.0, 30.0), (10000.0, 50.0)],
            vec![(0.0, 20.0), (5000.0, 10.0)],
        ]);
        assert_eq!(mean, vec![(0.0, 15.0), (5000.0, 20.0), (10000.0, 50.0)]);
        assert_eq!(
            band,
            vec![
                (0.0, 10.0, 20.0),
                (5000.0, 10.0, 30.0),
                (10000.0, 50.0, 50.0)
            ]
        );
    }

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
            assert_eq!(copies_actor(&f, "dmc:walker_run"), walker, "{flags:?}");
            assert_eq!(
                copies_actor(&f, "dmc:jaco_reach_top_left"),
                jaco,
                "{flags:?}"
            );
        }
        assert!(crate::cli::Cli::try_parse_from([
            "reverie",
            "finetune",
            "--init-actor",
            "--no-init-actor"
        ])
        .is_err());
        assert_eq!(domain_env("jaco").unwrap(), "dmc:jaco_reach_top_left");
    }

    #[test]
    fn overrides_set_nested_keys_and_reject_unknown_ones() {
        let cfg = Config::preset("tiny").unwrap();
        let c = apply_overrides(
            cfg.clone(),
            &[
                "train.batch_size=3".into(),
                "agent.model.rssm.deter=7".into(),
                "env.obs=pixels".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.train.batch_size, 3);
        assert_eq!(c.agent.model.rssm.deter, 7);
        assert_eq!(c.env.obs, crate::train::config::ObsKind::Pixels);
        assert!(apply_overrides(cfg.clone(), &["train.batchsize=3".into()]).is_err());
        assert!(apply_overrides(cfg, &["train.batch_size".into()]).is_err());
    }

    /// `--set` fuzzed: keys drawn from the preset's own (and broken ones),
    /// values from the extremes (sizes 0, −1, 2⁶³−1, NaN, strings, arrays, tables, broken TOML);
    /// `apply_overrides`, `validate` and `domain` must return, never panic.
    #[test]
    fn set_overrides_with_extreme_values_never_panic() {
        fn leaves(v: &toml::Value, path: String, out: &mut Vec<String>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, x) in t {
                        let p = if path.is_empty() {
                            k.clone()
                        } else {
                            format!("{path}.{k}")
                        };
                        leaves(x, p, out);
                    }
                }
                _ => out.push(path),
            }
        }
        let values = [
            "0",
            "-1",
            "9223372036854775807",
            "1e300",
            "nan",
            "inf",
            "-0.0",
            "\"\"",
            "\"x\"",
            "[]",
            "[1, 2]",
            "{ a = 1 }",
            "true",
            "[",
            "\"\\u0000\"",
            "65537",
            "4.5",
        ];
        let mut rng = reverie_nn::Rng::new(14);
        for preset in ["tiny", "tiny-pixels", "cpu"] {
            let cfg = Config::preset(preset).unwrap();
            let mut keys = Vec::new();
            leaves(
                &toml::Value::try_from(&cfg).unwrap(),
                String::new(),
                &mut keys,
            );
            keys.extend([
                "agent".into(),
                "agent.model.rssm".into(),
                "x.y.z".into(),
                "".into(),
            ]);
            let pick =
                |rng: &mut reverie_nn::Rng, n: usize| (rng.uniform() * n as f32) as usize % n;
            for _ in 0..1500 {
                let sets: Vec<String> = (0..1 + pick(&mut rng, 3))
                    .map(|_| {
                        let k = &keys[pick(&mut rng, keys.len())];
                        format!("{k}={}", values[pick(&mut rng, values.len())])
                    })
                    .collect();
                let r = std::panic::catch_unwind(|| {
                    if let Ok(c) = apply_overrides(cfg.clone(), &sets) {
                        if c.validate().is_ok() {
                            let _ = c.domain();
                        }
                    }
                });
                assert!(r.is_ok(), "{preset}: --set {sets:?} panicked");
            }
        }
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
