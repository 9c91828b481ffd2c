//! The training loop, one for every phase (reference notes §4.1): seed frames of uniform actions,
//! one update every `train_every_frames`, checkpoints with exact resume. The phase is data
//! ([`Phase`]): **supervised** training learns the env's reward and evaluates the actor mean
//! every `eval_every_frames`; **pre-training** (a config with `[explore]`) takes its rewards from
//! an explorer plugin (`train::explore`), reads the env's (primal task's) reward only into replay
//! for the reward head on stop-gradient features (`explore.task_reward`, the reference's), keeps
//! snapshots at the configured frames and does not evaluate (as the reference, whose
//! pre-training eval is a no-op). A run of 0 frames evaluates once at frame 0 and stops.
//!
//! Decisions against the reference, each deliberate:
//! * Q3 (seed actions U(−A, A)): not reproduced. The env ABI rejects actions outside [−1, 1], so
//!   seed actions are U(−1, 1) (what the reference's MuJoCo clamp makes of most of them anyway).
//! * Q13 (unseeded replay sampling): not reproduced; the sampler has its own seeded stream, so a
//!   run is reproducible from `train.seed`.
//! * Evaluation runs on a fresh env instance per evaluation, seeded from the run seed and the
//!   evaluation index (the reference keeps one eval env alive); this keeps resume exact without
//!   needing the eval env's state.
//! * Checkpoints are taken at episode ends only, and a run stops at the first episode end at or
//!   after `num_train_frames`, so every checkpoint is resumable exactly; a crash loses at most the
//!   in-flight episode.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use reverie_nn::Rng;
use serde::{Deserialize, Serialize};

use super::config::{Config, ObsKind};
use super::dreamer::{ActState, Dreamer, ImaginedReward, LearnerCounters, UpdateMetrics};
use super::explore::{self, ExplorerHost};
use super::metrics::Metrics;
use super::obs::{batch_tensors, obs_tensor};
use super::plan::{plan_step, planner_id};
use super::report;
use crate::checkpoint::{self, Part, RunCheckpoints};
use crate::model::ObsSpace;
use crate::plugin::{Env, EnvObs, Planner, Registry};
use crate::replay::{Episode, RawBatch, Replay, ReplaySpec};

/// What a run is for: where rewards come from, what learns and what acts.
pub enum Phase {
    /// The env's reward trains the reward head; the actor-critic learns from the head.
    Supervised,
    /// The explorer's reward (relabelled replay or imagined states) trains the behaviour; with
    /// `RV_CAP_RANDOM_ACTIONS` uniform actions and only the world model learns. The env's
    /// reward, with `explore.task_reward`, reaches only the reward head (stop-gradient).
    Pretrain(Box<ExplorerHost>),
    /// On the env's reward from a snapshot (or from scratch): the actor, copied or fresh, acts
    /// from the first frame; updates start after the seed frames (no random seed phase). A skill
    /// agent's snapshot (DIAYN, APS) brings its explorer, which gives random skills until it
    /// chooses the task's (reference notes §8).
    Finetune(Option<Box<ExplorerHost>>),
}

impl Phase {
    /// The phase's explorer plugin: pre-training's, or a skill agent's in fine-tuning.
    fn explorer(&self) -> Option<&ExplorerHost> {
        match self {
            Phase::Pretrain(x) | Phase::Finetune(Some(x)) => Some(x),
            _ => None,
        }
    }

    fn explorer_mut(&mut self) -> Option<&mut ExplorerHost> {
        match self {
            Phase::Pretrain(x) | Phase::Finetune(Some(x)) => Some(x),
            _ => None,
        }
    }
}

/// Counters and RNG states: everything besides tensors that resume needs.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrainState {
    pub step: u64,
    pub episodes: u64,
    #[serde(flatten)]
    pub learner: LearnerCounters,
    pub rng: [u64; 4],
    pub rng_replay: [u64; 4],
    pub replay_next_id: u64,
    /// The oldest episode the checkpoint's replay index holds (absent in older checkpoints).
    #[serde(default)]
    pub replay_first_id: Option<u64>,
    pub metrics_sizes: Vec<u64>,
    pub next_eval_frame: u64,
    pub next_ckpt_frame: u64,
    pub next_report_frame: u64,
    /// The next entry of `explore.snapshots` to take (absent in older checkpoints).
    #[serde(default)]
    pub next_snapshot: usize,
    pub evals: u64,
    pub elapsed_secs: f64,
    pub last_return: Option<f64>,
    pub last_eval: Option<f64>,
    /// The skill a fine-tuned skill agent chose for its task (reference notes §8); fixed once
    /// chosen.
    #[serde(default)]
    pub skill: Option<Vec<f32>>,
}

pub struct RunOptions {
    pub dir: PathBuf,
    pub progress: bool,
    /// Where the networks train and act. Not part of the run's config: a run may resume on
    /// another device, and its checkpoints open on any.
    pub device: Device,
}

pub struct Trainer {
    pub cfg: Config,
    pub dir: PathBuf,
    pub agent: Dreamer,
    pub phase: Phase,
    /// Fine-tuning's planner plugin (`finetune.planner`), if any.
    planner: Option<Planner>,
    pub replay: Replay,
    pub registry: Registry,
    env_id: String,
    env_cfg: String,
    env: Env,
    space: ObsSpace,
    action_dim: usize,
    action_repeat: u64,
    metrics: Metrics,
    pub st: TrainState,
    rng: Rng,
    rng_replay: Rng,
    dev: Device,
    progress: bool,
    /// The last update's mean imagined reward before normalisation (the progress line's).
    last_intrinsic: Option<f64>,
    /// Updates in a row with a skipped (non-finite) optimiser step.
    skipped_in_a_row: u64,
}

fn obs_space(cfg: &Config, env: &Env) -> Result<ObsSpace> {
    let s = env.spec();
    Ok(match cfg.env.obs {
        ObsKind::Pixels => {
            if s.obs_channels == 0 {
                bail!("the env has no pixel observation; use env.obs = \"state\"");
            }
            ObsSpace::Pixels {
                height: s.obs_height as usize,
                width: s.obs_width as usize,
                channels: s.obs_channels as usize,
            }
        }
        ObsKind::State => {
            if s.state_dim == 0 {
                bail!("the env has no state observation; use env.obs = \"pixels\"");
            }
            ObsSpace::State {
                dim: s.state_dim as usize,
            }
        }
    })
}

/// Copies a snapshot's encoder, RSSM and decoder (and its actor, critics and reward head as `f`
/// says) into a fine-tuning learner (reference notes §9), after checking that the snapshot fits:
/// the same domain, observation and action size, and world-model shape, and for the reward head
/// a head fitted to this run's task reward. Optimisers and replay stay fresh.
fn init_from_snapshot(
    agent: &mut Dreamer,
    cfg: &Config,
    space: &ObsSpace,
    action_dim: usize,
    f: &super::config::FinetuneConfig,
) -> Result<()> {
    let dir = Path::new(&f.from);
    let file = dir.join(checkpoint::AGENT_FILE);
    let md = checkpoint::read_metadata(&file)
        .with_context(|| format!("reading the snapshot {}", dir.display()))?;
    let snap: Config = serde_json::from_str(md.get("config").context("snapshot has no config")?)?;
    let name = dir.display();
    let (theirs, ours) = (snap.domain()?, cfg.domain()?);
    if theirs != ours {
        bail!(
            "snapshot {name} was pre-trained on the {theirs} domain and cannot be fine-tuned on a \
             {ours} task; choose a {theirs} task or a {ours} snapshot"
        );
    }
    let snap_space: ObsSpace =
        serde_json::from_str(md.get("obs_space").context("snapshot has no obs_space")?)?;
    if snap_space != *space {
        bail!(
            "snapshot {name} observes {snap_space:?}, this run {space:?}: set env.obs and the \
             frame size as the snapshot's"
        );
    }
    let snap_actions: usize = md
        .get("action_dim")
        .context("snapshot has no action_dim")?
        .parse()?;
    if snap_actions != action_dim {
        bail!("snapshot {name} acts with {snap_actions} actions, this env takes {action_dim}");
    }
    // The copied modules' shapes (the reward head is fresh; losses and optimiser may change).
    let shape = |m: &crate::model::ModelConfig| {
        let mut t = toml::Table::new();
        t.insert("encoder".into(), toml::Value::try_from(&m.encoder)?);
        t.insert("decoder".into(), toml::Value::try_from(&m.decoder)?);
        t.insert("rssm".into(), toml::Value::try_from(&m.rssm)?);
        let mut model = toml::Table::new();
        model.insert("model".into(), toml::Value::Table(t));
        let mut top = toml::Table::new();
        top.insert("agent".into(), toml::Value::Table(model));
        Ok::<_, anyhow::Error>(top)
    };
    let diff = super::config::diff(&shape(&snap.agent.model)?, &shape(&cfg.agent.model)?)?;
    if !diff.is_empty() {
        bail!(
            "snapshot {name} has another world model (snapshot - / this run +):\n  {}",
            diff.join("\n  ")
        );
    }
    let (sb, b) = (&snap.agent.behavior, &cfg.agent.behavior);
    if (sb.context_dim, sb.successor_features) != (b.context_dim, b.successor_features) {
        bail!(
            "snapshot {name} has behaviour heads for contexts of {} (successor features {}), \
             this run for {} ({}); set agent.behavior.context_dim and successor_features as the \
             snapshot's (reverie finetune does)",
            sb.context_dim,
            sb.successor_features,
            b.context_dim,
            b.successor_features
        );
    }
    let loaded = checkpoint::load(&file)?;
    let mut modules = vec!["encoder.", "rssm.", "decoder."];
    if f.init_actor {
        modules.push("actor.");
    }
    if f.init_critic {
        modules.extend(["critic.", "critic_slow."]);
    }
    if f.init_reward {
        check_reward_head(&md, &snap, cfg, &name.to_string())?;
        modules.push("heads.reward.");
    }
    agent
        .init_from(&loaded.tensors, &modules)
        .with_context(|| format!("copying {modules:?} from snapshot {name}"))?;
    Ok(())
}

/// What a checkpoint's reward head learned (its agent metadata `reward_head`): the env's task
/// reward, an explorer's relabelled reward, or nothing (a reward-free pre-training).
fn reward_head_kind(phase: &Phase, cfg: &Config) -> &'static str {
    match phase {
        Phase::Pretrain(x) if x.relabels() => "explorer",
        Phase::Pretrain(_) if !cfg.explore.as_ref().is_some_and(|e| e.task_reward) => "none",
        _ => "task",
    }
}

/// Refuses to copy a snapshot's reward head unless it learned this run's task reward: the
/// snapshot's `reward_head` is `task` and its env (the primal task of a pre-training) is this
/// run's.
fn check_reward_head(
    md: &std::collections::HashMap<String, String>,
    snap: &Config,
    cfg: &Config,
    name: &str,
) -> Result<()> {
    let fix = "or fine-tune with a fresh reward head (--set finetune.init_reward=false)";
    match md.get("reward_head").map(String::as_str) {
        Some("task") => {}
        Some("explorer") => bail!(
            "snapshot {name}'s reward head learned its explorer's relabelled reward, not the \
             task's, so it cannot plan zero-shot: pre-train with an explorer that does not \
             relabel (p2e, lbs, apt, ...) {fix}"
        ),
        _ => bail!(
            "snapshot {name}'s reward head learned no task reward (a reward-free pre-training, \
             or one written before explore.task_reward): pre-train with explore.task_reward = \
             true {fix}"
        ),
    }
    // The env plugin and its config (the task and, say, the point mass's reward width) but the
    // seed, however the id was spelled (`pointmass`, a plugin id).
    let task = |c: &Config| -> Result<(String, toml::Table)> {
        let (id, table) = c.env_plugin()?;
        let mut table: toml::Table = toml::from_str(&table)?;
        table.remove("seed");
        Ok((id, table))
    };
    if task(snap)? != task(cfg)? {
        bail!(
            "snapshot {name}'s reward head predicts the reward of its pre-training env {} \
             (config {:?}), not of this run's {} ({:?}): fine-tune on the snapshot's env and \
             task for zero-shot planning with it, {fix}",
            snap.env.id,
            snap.env.config,
            cfg.env.id,
            cfg.env.config
        );
    }
    Ok(())
}

/// A checkpoint's stored config. A pre-training stored before `explore.task_reward` existed was
/// reward-free, so its config without the key resumes with it off rather than with today's
/// default (on), which would start reading the env's reward mid-run.
fn stored_config(text: &str) -> Result<Config> {
    let mut v: serde_json::Value = serde_json::from_str(text)?;
    if let Some(e) = v.get_mut("explore").and_then(|e| e.as_object_mut()) {
        e.entry("task_reward")
            .or_insert(serde_json::Value::Bool(false));
    }
    Ok(serde_json::from_value(v)?)
}

/// The explorer a skill agent's snapshot was pre-trained with (DIAYN, APS), restored from the
/// snapshot (or fresh with `finetune.init_explorer = false`, quirk Q19): it samples skills during
/// fine-tuning until it chooses the task's (reference notes §8).
fn skill_explorer(
    registry: &Registry,
    f: &super::config::FinetuneConfig,
    agent: &Dreamer,
    seed: u64,
) -> Result<ExplorerHost> {
    let k = agent.cfg.behavior.context_dim;
    if f.from.is_empty() {
        bail!(
            "agent.behavior.context_dim = {k} makes a skill agent, whose skills come from its \
             pre-trained explorer: set finetune.from to a DIAYN or APS snapshot, or context_dim = 0"
        );
    }
    let dir = Path::new(&f.from);
    let x = ExplorerHost::from_snapshot(
        registry,
        dir,
        &agent.wm,
        seed,
        agent.device(),
        f.init_explorer,
    )?;
    if x.descriptor().flags & reverie_sdk::RV_CAP_REGRESS_CONTEXT == 0 {
        bail!(
            "explorer {} gives skills but cannot choose one for a task (no regress_context), \
             so snapshot {} cannot be fine-tuned",
            x.descriptor().id,
            dir.display()
        );
    }
    Ok(x)
}

/// A skill agent's reward once its skill is chosen: the reward head's, every imagination start
/// conditioned on that skill (reference notes §8).
struct ChosenSkill {
    head: reverie_nn::Mlp,
    skill: Tensor,
}

impl ImaginedReward for ChosenSkill {
    fn reward(&mut self, imag: &crate::behavior::Imagined) -> Result<Tensor> {
        Ok(imag.per_step(&self.head)?)
    }

    /// None: the head's reward is in the actor's graph already (as without a source).
    fn vjp(
        &mut self,
        _imag: &crate::behavior::Imagined,
        _grad: &Tensor,
    ) -> Result<Option<Vec<(Tensor, Tensor)>>> {
        Ok(None)
    }

    fn contexts(&mut self, n: usize) -> Result<Option<Tensor>> {
        let k = self.skill.dim(1)?;
        Ok(Some(self.skill.broadcast_as((n, k))?.contiguous()?))
    }
}

/// Observed steps before the open-loop prediction starts (Dreamer's report uses 5).
pub const OPEN_LOOP_CONTEXT: usize = 5;
const REPLAY: &str = "replay";
const SNAPSHOTS: &str = "snapshots";

impl Trainer {
    /// A new run in `opts.dir` (which must not hold a checkpoint; the files of a run stopped
    /// before its first are removed), or one [`resume`](Self::resume) then restores.
    pub fn new(cfg: Config, registry: Registry, opts: &RunOptions) -> Result<Self> {
        cfg.validate()?;
        let dir = opts.dir.clone();
        std::fs::create_dir_all(&dir)?;
        let (env_id, env_cfg) = cfg.env_plugin()?;
        let env = registry
            .env(&env_id, &env_cfg)
            .with_context(|| format!("creating env {env_id}"))?;
        // An episode holds max_steps + 1 observations; shorter ones are never sampled.
        let max_steps = env.spec().max_steps as usize;
        for (key, v) in [
            ("replay.minlen", cfg.replay.minlen),
            ("train.batch_length", cfg.train.batch_length),
        ] {
            if max_steps > 0 && v > max_steps + 1 {
                bail!(
                    "{key} = {v}: episodes of {env_id} hold {} steps, so no sequence could be \
                     sampled and nothing would train; set it to at most {}",
                    max_steps + 1,
                    max_steps + 1
                );
            }
        }
        let space = obs_space(&cfg, &env)?;
        let action_dim = env.spec().action_dim as usize;
        let action_repeat = env.spec().action_repeat.max(1) as u64;
        let dev = opts.device.clone();
        let mut cfg = cfg;
        let mut rng = Rng::new(cfg.train.seed);
        let rng_start = rng.state();
        let mut agent = Dreamer::new(&cfg.agent, &space, action_dim, &mut rng, &dev)?;
        let phase = match (&cfg.explore, &cfg.finetune) {
            (Some(_), Some(_)) => {
                bail!("a config has [explore] (pre-training) or [finetune], not both")
            }
            (None, Some(f)) => {
                // A resumed run's weights come from its own checkpoint instead.
                if !f.from.is_empty() && !Self::has_checkpoint(&dir) {
                    init_from_snapshot(&mut agent, &cfg, &space, action_dim, f)?;
                }
                let skills = if cfg.agent.behavior.context_dim > 0 {
                    let seed = cfg.train.seed ^ 0xE8_9105E5;
                    Some(Box::new(skill_explorer(&registry, f, &agent, seed)?))
                } else {
                    None
                };
                Phase::Finetune(skills)
            }
            (None, None) => Phase::Supervised,
            (Some(e), None) => {
                let desc = explore::resolve(&registry, &e.id)?;
                let seed = cfg.train.seed ^ 0xE8_9105E5;
                let host = ExplorerHost::new(desc, &e.config, &agent.wm, seed, &dev)
                    .with_context(|| format!("creating explorer {}", e.id))?;
                Phase::Pretrain(Box::new(host))
            }
        };
        // A skill explorer decides the behaviour heads' context (and critic); the learner is
        // built again with it, from the same random stream.
        if let Phase::Pretrain(x) = &phase {
            let b = &mut cfg.agent.behavior;
            let (k, sf) = (x.context_dim(), x.successor_features());
            if (b.context_dim, b.successor_features) != (k, sf) {
                if b.context_dim != 0 {
                    bail!(
                        "agent.behavior.context_dim = {} but explorer {} gives contexts of {k}; \
                         leave it unset (the explorer sets it)",
                        b.context_dim,
                        x.descriptor().id
                    );
                }
                (b.context_dim, b.successor_features) = (k, sf);
                rng = Rng::from_state(rng_start);
                agent = Dreamer::new(&cfg.agent, &space, action_dim, &mut rng, &dev)?;
            }
        }
        let rng_replay = rng.fork();
        let planner = match cfg.finetune.as_ref().filter(|f| !f.planner.is_empty()) {
            None => None,
            Some(f) => {
                let id = planner_id(&f.planner);
                let (low, high) = (vec![-1.0; action_dim], vec![1.0; action_dim]);
                let seed = cfg.train.seed ^ 0x91A_4E55;
                Some(
                    registry
                        .planner(&id, &f.planner_config, &low, &high, seed)
                        .with_context(|| format!("creating planner {id}"))?,
                )
            }
        };
        let pixels = match space {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => (height, width, channels),
            ObsSpace::State { .. } => (0, 0, 0),
        };
        let state_dim = match space {
            ObsSpace::State { dim } => dim,
            ObsSpace::Pixels { .. } => 0,
        };
        let rspec = ReplaySpec {
            pixels,
            state_dim,
            action_dim,
            context_dim: cfg.agent.behavior.context_dim,
        };
        // Without a checkpoint, the episodes and records in `dir` are those of a run stopped
        // before its first checkpoint (nothing can resume them): a new run starts without them.
        let fresh = !Self::has_checkpoint(&dir);
        let (cap, minlen) = (cfg.replay.capacity, cfg.replay.minlen);
        let replay = if fresh {
            Replay::open_at(&dir.join(REPLAY), rspec, cap, minlen, Some(0), 0)?
        } else {
            Replay::open(&dir.join(REPLAY), rspec, cap, minlen)?
        };
        let metrics = Metrics::new(&dir)?;
        if fresh {
            metrics.clear()?;
        }
        let st = TrainState {
            step: 0,
            episodes: 0,
            learner: LearnerCounters::default(),
            rng: [0; 4],
            rng_replay: [0; 4],
            replay_next_id: 0,
            replay_first_id: None,
            metrics_sizes: vec![],
            next_eval_frame: 0,
            next_ckpt_frame: cfg.train.checkpoint_every_frames,
            next_report_frame: cfg.train.report_every_frames,
            next_snapshot: 0,
            evals: 0,
            elapsed_secs: 0.0,
            last_return: None,
            last_eval: None,
            skill: None,
        };
        Ok(Trainer {
            cfg,
            dir,
            agent,
            phase,
            planner,
            replay,
            registry,
            env_id,
            env_cfg,
            env,
            space,
            action_dim,
            action_repeat,
            metrics,
            st,
            rng,
            rng_replay,
            dev,
            progress: opts.progress,
            last_intrinsic: None,
            skipped_in_a_row: 0,
        })
    }

    /// Whether `dir` holds a checkpoint to resume from.
    pub fn has_checkpoint(dir: &Path) -> bool {
        RunCheckpoints::new(dir).exists()
    }

    /// The config stored in a run's latest checkpoint (a header-only read).
    pub fn checkpoint_config(dir: &Path) -> Result<Config> {
        let md = RunCheckpoints::new(dir).latest_metadata()?;
        let cfg = md
            .get("config")
            .context("checkpoint metadata has no `config`")?;
        stored_config(cfg)
    }

    fn frames(&self) -> u64 {
        self.st.step * self.action_repeat
    }

    /// What this process trains with: device, precision and what computes it, threads.
    pub fn compute(&self) -> Vec<(&'static str, String)> {
        let prec = self.cfg.agent.precision;
        vec![
            ("device", reverie_nn::device::label(self.agent.device())),
            ("precision", prec.to_string()),
            ("engine", reverie_nn::precision::engine(prec)),
            ("threads", rayon::current_num_threads().to_string()),
        ]
    }

    /// Writes the checkpoint for the current (episode-boundary) state, and the snapshot when
    /// this is the first episode end at or after the next `explore.snapshots` entry.
    pub fn save_checkpoint(&mut self) -> Result<()> {
        let mut agent = checkpoint::agent_part(
            self.agent.parameters()?,
            &self.cfg,
            &self.space,
            self.action_dim,
            &self.env_id,
            self.frames(),
        )?;
        let md = &mut agent.metadata;
        md.insert(
            "reward_head".into(),
            reward_head_kind(&self.phase, &self.cfg).into(),
        );
        let (mut tensors, counters) = self.agent.training_state()?;
        if let Ok(blob) = self.env.save() {
            let n = blob.len();
            tensors.push(("env_state".into(), Tensor::from_vec(blob, n, &Device::Cpu)?));
        }
        if let Some(blob) = self.planner.as_ref().and_then(|p| p.save().ok()) {
            let n = blob.len();
            tensors.push((
                "planner_state".into(),
                Tensor::from_vec(blob, n, &Device::Cpu)?,
            ));
        }
        if let Some(skill) = &self.st.skill {
            // What the step API acts with.
            md.insert("skill".into(), serde_json::to_string(skill)?);
        }
        if let Some(x) = self.phase.explorer() {
            let d = x.descriptor();
            md.insert("explorer".into(), d.id.clone());
            md.insert("explorer_version".into(), d.version.clone());
            if let Some(blob) = x.save()? {
                let n = blob.len();
                tensors.push((
                    "explorer_state".into(),
                    Tensor::from_vec(blob, n, &Device::Cpu)?,
                ));
            }
        }
        self.st.learner = counters;
        self.st.rng = self.rng.state();
        self.st.rng_replay = self.rng_replay.state();
        self.st.replay_next_id = self.replay.next_id();
        self.st.replay_first_id = Some(self.replay.first_id());
        self.st.metrics_sizes = self.metrics.sizes()?;
        let snapshots = self
            .cfg
            .explore
            .as_ref()
            .map_or(&[][..], |e| &e.snapshots[..]);
        let snapshot = snapshots
            .get(self.st.next_snapshot)
            .is_some_and(|&f| self.frames() >= f);
        if snapshot {
            self.st.next_snapshot += 1;
        }
        let mut state = Part::new(tensors);
        state
            .metadata
            .insert("state".into(), serde_json::to_string(&self.st)?);
        let ckpt = RunCheckpoints::new(&self.dir).commit(self.frames(), &agent, &state)?;
        if snapshot {
            let to = self
                .dir
                .join(SNAPSHOTS)
                .join(format!("{:010}", self.frames()));
            checkpoint::copy_checkpoint(&ckpt, &to)?;
        }
        // LATEST is durable: evicted episodes only the previous checkpoint indexed can go.
        self.replay.checkpointed()
    }

    /// Restores weights, optimisers, counters, RNGs, replay position, logs, the env's and the
    /// explorer's state from the newest checkpoint that restores; the damaged ones skipped on
    /// the way are returned, each with its error (the caller warns).
    pub fn resume(&mut self) -> Result<Vec<(PathBuf, anyhow::Error)>> {
        let mut skipped = Vec::new();
        for d in RunCheckpoints::new(&self.dir).newest_first()? {
            // A failed restore may have loaded part of a checkpoint; the next one overwrites all.
            match self.restore(&d) {
                Ok(()) => return Ok(skipped),
                Err(e) => skipped.push((d, e)),
            }
        }
        let why: Vec<String> = skipped
            .iter()
            .map(|(d, e)| format!("{}: {e:#}", d.display()))
            .collect();
        bail!(
            "no checkpoint of {} restores:\n  {}",
            self.dir.display(),
            why.join("\n  ")
        )
    }

    fn restore(&mut self, d: &Path) -> Result<()> {
        let a = checkpoint::load(&d.join(checkpoint::AGENT_FILE))?;
        checkpoint::check_version(&a)?;
        self.agent.load_parameters(&a.tensors)?;
        let s = checkpoint::load(&d.join(checkpoint::STATE_FILE))?;
        let st: TrainState = serde_json::from_str(s.meta("state")?)?;
        self.agent.load_training_state(&s.tensors, &st.learner)?;
        self.rng = Rng::from_state(st.rng);
        self.rng_replay = Rng::from_state(st.rng_replay);
        // The checkpoint's replay index; episodes stored after it belong to the lost part of the run.
        self.replay = Replay::open_at(
            &self.dir.join(REPLAY),
            *self.replay.spec(),
            self.cfg.replay.capacity,
            self.cfg.replay.minlen,
            st.replay_first_id,
            st.replay_next_id,
        )?;
        self.metrics.truncate(&st.metrics_sizes)?;
        if let Some(blob) = s.tensors.get("env_state") {
            self.env.load(&blob.to_vec1::<u8>()?)?;
        }
        if let (Some(p), Some(blob)) = (&mut self.planner, s.tensors.get("planner_state")) {
            p.load(&blob.to_vec1::<u8>()?)?;
        }
        if let Some(x) = self.phase.explorer_mut() {
            let d = x.descriptor();
            let (id, version) = (a.meta("explorer")?, a.meta("explorer_version")?);
            if id != d.id || version != d.version {
                bail!(
                    "the checkpoint was written with explorer {id} {version}, but {} {} is \
                     loaded; resume with the plugin version that wrote it",
                    d.id,
                    d.version
                );
            }
            if let Some(blob) = s.tensors.get("explorer_state") {
                x.load(&blob.to_vec1::<u8>()?)?;
            }
        }
        self.st = st;
        Ok(())
    }

    /// Mean return of `num_eval_episodes` episodes with the actor mean on a fresh env instance.
    pub fn evaluate(&mut self) -> Result<f64> {
        let n = self.cfg.train.num_eval_episodes.max(1);
        let mut table: toml::Table = toml::from_str(&self.env_cfg)?;
        let seed = self.cfg.train.seed.wrapping_add(7919 * (self.st.evals + 1));
        table.insert("seed".into(), toml::Value::Integer(seed as i64));
        let mut env = self.registry.env(&self.env_id, &toml::to_string(&table)?)?;
        let mut rng = Rng::new(seed ^ 0x5EED_E7A1);
        let mut obs = env.observation_buffers();
        let mut total = 0.0;
        // A skill agent acts with its chosen skill, or before the choice with one random skill
        // for the whole evaluation (the reference's `init_meta`), and plans only once chosen.
        let skill = match (&self.st.skill, &mut self.phase) {
            (Some(s), _) => Some(s.clone()),
            (None, Phase::Finetune(Some(x))) => Some(x.sample_context()?),
            _ => None,
        };
        let plans = self.skill_chosen();
        for _ in 0..n {
            env.reset(&mut obs)?;
            let mut st = self.initial_act_state()?;
            if let Some(s) = &skill {
                self.agent.set_act_context(&mut st, s)?;
            }
            let mut first = true;
            let mut ret = 0.0f64;
            loop {
                let o = obs_tensor(&obs, &self.space, &self.dev)?;
                // Evaluation plans whenever the run has a planner (the reference's eval with mpc).
                let a = match &mut self.planner {
                    Some(p) if plans => {
                        let value = self.cfg.finetune.as_ref().is_none_or(|f| f.planner_value);
                        let mut a = vec![0.0; self.action_dim];
                        let step = (&o, first);
                        plan_step(
                            &mut self.agent,
                            p,
                            value,
                            step,
                            &mut st,
                            false,
                            &mut rng,
                            None,
                            &mut a,
                        )?;
                        a
                    }
                    _ => self.agent.act(&o, first, &mut st, false, &mut rng)?,
                };
                first = false;
                let s = env.step(&a, &mut obs)?;
                ret += s.reward as f64;
                if s.is_last {
                    break;
                }
            }
            total += ret;
        }
        // Training must not plan on from the last eval episode's warm start: the reference resets
        // its planner at every episode's first step, and its evaluations fall on episode starts.
        if let Some(p) = &mut self.planner {
            p.reset()?;
        }
        self.st.evals += 1;
        Ok(total / n as f64)
    }

    fn write_update_metrics(&self, m: &UpdateMetrics, extra: Vec<(String, f64)>) -> Result<()> {
        let v = serde_json::to_value(m)?;
        let mut f = BTreeMap::new();
        f.insert("frame".to_string(), self.frames() as f64);
        f.insert("update".to_string(), self.agent.model_opt.steps() as f64);
        if let Some(o) = v.as_object() {
            for (k, x) in o {
                if let Some(x) = x.as_f64() {
                    f.insert(k.clone(), x);
                }
            }
        }
        f.extend(extra);
        self.metrics.write("train", &f)
    }

    /// One update on a replayed batch, as the phase says: supervised, the reward head learns the
    /// env's reward; a relabelling explorer rewrites the batch's rewards first; any other
    /// explorer trains on the world-model step's outputs and scores the imagined states; the
    /// random explorer's runs train the world model only. Returns the explorer's metrics.
    fn update(&mut self, m: &mut UpdateMetrics) -> Result<Vec<(String, f64)>> {
        let tc = &self.cfg.train;
        let raw = self
            .replay
            .sample(&mut self.rng_replay, tc.batch_size, tc.batch_length)?;
        let mut batch = batch_tensors(&raw, &self.space, self.action_dim, &self.dev)?;
        let mut extra = Vec::new();
        // A skill agent in fine-tuning: its chosen skill, if chosen yet.
        let skill = match &self.phase {
            Phase::Finetune(Some(_)) => Some(self.st.skill.clone()),
            _ => None,
        };
        let mut explorer = match &mut self.phase {
            Phase::Supervised | Phase::Finetune(_) => None,
            Phase::Pretrain(x) => Some(x.as_mut()),
        };
        let relabels = explorer.as_ref().is_some_and(|x| x.relabels());
        if let (Some(x), true) = (explorer.as_mut(), relabels) {
            extra = x.relabel(&mut batch, &self.agent.wm_frozen)?;
        }
        let out = self.agent.update_model(&batch, &mut self.rng, m)?;
        if let (Some(x), false) = (explorer.as_mut(), relabels) {
            extra = x.train(&batch, &out)?;
        }
        let start = out.observed.flat_states()?;
        drop(out);
        match (explorer, skill) {
            // Until its skill is chosen, a skill agent trains only the world model (§8).
            (_, Some(None)) => {}
            (_, Some(Some(s))) => {
                let k = s.len();
                let mut source = ChosenSkill {
                    head: self.agent.wm_frozen.reward.clone(),
                    skill: Tensor::from_vec(s, (1, k), &self.dev)?,
                };
                self.agent
                    .update_behavior(&start, Some(&mut source), &mut self.rng, m)?;
            }
            (Some(x), None) if x.random_actions() => {}
            (Some(x), None) if x.rewards_imagination() => {
                let source: &mut dyn ImaginedReward = x;
                self.agent
                    .update_behavior(&start, Some(source), &mut self.rng, m)?;
            }
            _ => self.agent.update_behavior(&start, None, &mut self.rng, m)?,
        }
        if !m.missing_grads.is_empty() {
            bail!("parameters without gradient: {:?}", m.missing_grads);
        }
        // A non-finite step is skipped (the optimiser changed nothing); many in a row is a
        // diverged run, stopped before it can write anything.
        let skipped: Vec<&str> = [
            (m.skipped_model, "world model"),
            (m.skipped_actor, "actor"),
            (m.skipped_critic, "critic"),
        ]
        .iter()
        .filter(|(s, _)| *s > 0.0)
        .map(|(_, n)| *n)
        .collect();
        self.skipped_in_a_row = if skipped.is_empty() {
            0
        } else {
            self.skipped_in_a_row + 1
        };
        if self.skipped_in_a_row > tc.max_skipped_updates {
            bail!(
                "{} updates in a row had non-finite gradients ({}): the run diverged; it stops \
                 here and its latest checkpoint is the last good one (train.max_skipped_updates)",
                self.skipped_in_a_row,
                skipped.join(", ")
            );
        }
        Ok(extra)
    }

    /// A fresh acting state, with the planner's warm start dropped.
    fn initial_act_state(&mut self) -> Result<ActState> {
        if let Some(p) = &mut self.planner {
            p.reset()?;
        }
        Ok(self.agent.initial_act_state()?)
    }

    /// A skill explorer's fresh context, or a fine-tuned skill agent's chosen skill, which the
    /// actor is conditioned on from now (empty without one).
    fn next_context(&mut self, act: &mut ActState) -> Result<Vec<f32>> {
        let c = match (&self.st.skill, self.phase.explorer_mut()) {
            (Some(s), _) => s.clone(),
            (None, Some(x)) if x.context_dim() > 0 => x.sample_context()?,
            _ => return Ok(vec![]),
        };
        self.agent.set_act_context(act, &c)?;
        Ok(c)
    }

    /// Whether the policy may plan: always, but for a skill agent before its skill is chosen
    /// (the reference's `plan` falls back to `act` then).
    fn skill_chosen(&self) -> bool {
        !matches!(self.phase, Phase::Finetune(Some(_))) || self.st.skill.is_some()
    }

    /// Whether a fine-tuned skill agent chooses its skill at this step: the first agent step
    /// past the collection phase at a multiple of `skill_every_steps` over the action repeat
    /// (the reference's `global_step > num_init_frames // repeat` and
    /// `global_step % (update_skill_every_step // repeat) == 0`, step 2025).
    fn skill_due(&self) -> bool {
        let (Phase::Finetune(Some(_)), Some(f), None) =
            (&self.phase, &self.cfg.finetune, &self.st.skill)
        else {
            return false;
        };
        let ar = self.action_repeat;
        let every = (f.skill_every_steps / ar).max(1);
        self.st.step > self.cfg.train.num_seed_frames / ar
            && self.st.step.is_multiple_of(every)
            && self.replay.can_sample(self.cfg.train.batch_length)
    }

    /// Chooses a fine-tuned skill agent's skill (reference notes §8): replayed batches of at least
    /// `finetune.skill_regress_states` states, their posterior features, rewards and the actor's
    /// log-likelihood of their actions under each unit skill, handed to the explorer.
    fn choose_skill(&mut self) -> Result<()> {
        let (tc, want) = match &self.cfg.finetune {
            Some(f) => (&self.cfg.train, f.skill_regress_states),
            None => return Ok(()),
        };
        let (mut feats, mut rewards, mut actions) = (vec![], vec![], vec![]);
        let mut n = 0;
        while n < want {
            let raw = self
                .replay
                .sample(&mut self.rng_replay, tc.batch_size, tc.batch_length)?;
            let batch = batch_tensors(&raw, &self.space, self.action_dim, &self.dev)?;
            let feat = self.agent.posterior_feat(&batch, &mut self.rng)?;
            n += feat.dim(0)?;
            feats.push(feat);
            rewards.push(batch.reward.flatten_all()?);
            actions.push(batch.action.flatten_to(1)?);
        }
        let feat = Tensor::cat(&feats, 0)?;
        let action = Tensor::cat(&actions, 0)?;
        let log_lik = self.agent.unit_context_log_lik(&feat, &action)?;
        let reward = Tensor::cat(&rewards, 0)?;
        let Some(x) = self.phase.explorer_mut() else {
            return Ok(());
        };
        let skill = x
            .regress_context(&feat, &reward, &log_lik)
            .context("choosing the task's skill")?;
        self.st.skill = Some(skill);
        Ok(())
    }

    /// Whether this is a pre-training run (no evaluation, no task return on the progress line).
    fn pretraining(&self) -> bool {
        matches!(self.phase, Phase::Pretrain(_))
    }

    /// Whether the env's reward may not be read at all: a pre-training without
    /// `explore.task_reward`. With it, the reward reaches replay and so only the reward head
    /// (stop-gradient features): the explorer is never handed it, and the actor-critic learns
    /// from the explorer's reward (`update`).
    fn reward_free(&self) -> bool {
        self.pretraining() && !self.cfg.explore.as_ref().is_some_and(|e| e.task_reward)
    }

    /// Uniform actions after the seed frames too (the random explorer).
    fn acts_randomly(&self) -> bool {
        matches!(&self.phase, Phase::Pretrain(x) if x.random_actions())
    }

    fn write_eval(&mut self) -> Result<()> {
        let r = self.evaluate()?;
        self.st.last_eval = Some(r);
        let mut f = BTreeMap::new();
        f.insert("frame".into(), self.frames() as f64);
        f.insert("return".into(), r);
        f.insert("episodes".into(), self.cfg.train.num_eval_episodes as f64);
        self.metrics.write("eval", &f)
    }

    fn progress_line(&self, fps: f64, last: &mut Instant, force: bool) {
        if !self.progress {
            return;
        }
        let tty = std::io::stderr().is_terminal();
        let every = if tty { 1.0 } else { 30.0 };
        if !force && last.elapsed().as_secs_f64() < every {
            return;
        }
        *last = Instant::now();
        let total = self.cfg.train.num_train_frames;
        let f = self.frames();
        let eta = if fps > 0.0 {
            (total.saturating_sub(f)) as f64 / fps
        } else {
            0.0
        };
        let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.1}"));
        let rewards = if self.pretraining() {
            let r = self
                .last_intrinsic
                .map_or("-".to_string(), |v| format!("{v:.3}"));
            format!("intrinsic reward {r}")
        } else {
            format!(
                "return {} | eval {}",
                fmt(self.st.last_return),
                fmt(self.st.last_eval)
            )
        };
        let line = format!(
            "frames {f}/{total} ({:.0}%) | {fps:.0} fps | {rewards} | updates {} | eta {:02}:{:02}:{:02}",
            100.0 * f as f64 / total.max(1) as f64,
            self.agent.model_opt.steps(),
            (eta as u64) / 3600,
            (eta as u64 / 60) % 60,
            eta as u64 % 60
        );
        let mut e = std::io::stderr();
        if tty {
            let _ = write!(e, "\r{line}\x1b[K");
        } else {
            let _ = writeln!(e, "{line}");
        }
        let _ = e.flush();
    }

    /// Open-loop prediction on replayed sequences (Dreamer's report): `raw`'s first
    /// [`OPEN_LOOP_CONTEXT`] steps observed, the rest predicted from the prior with the replayed
    /// actions. Returns (real, predicted), both (B, T, ...) model inputs.
    pub fn open_loop(&self, raw: &RawBatch, rng: &mut Rng) -> Result<(Tensor, Tensor)> {
        let batch = batch_tensors(raw, &self.space, self.action_dim, &self.dev)?;
        let context = OPEN_LOOP_CONTEXT.min(raw.length);
        let pred = self.agent.wm_frozen.open_loop(&batch, context, rng)?;
        Ok((batch.obs, pred))
    }

    /// Writes the open-loop strip of 4 replayed sequences (pixel runs only).
    fn report(&mut self) -> Result<()> {
        if !matches!(self.space, ObsSpace::Pixels { .. }) {
            return Ok(());
        }
        let len = self.cfg.train.batch_length.min(50);
        if !self.replay.can_sample(len) {
            return Ok(());
        }
        let mut rng = Rng::new(self.cfg.train.seed ^ self.frames());
        let raw = self.replay.sample(&mut rng, 4, len)?;
        let (real, pred) = self.open_loop(&raw, &mut rng)?;
        let path = self.dir.join(format!("openloop_{:010}.png", self.frames()));
        report::openloop_strip(&real, &pred, OPEN_LOOP_CONTEXT.min(len), &path)
    }

    /// Runs until `num_train_frames` (at an episode end).
    pub fn run(&mut self) -> Result<()> {
        let tc = self.cfg.train.clone();
        let ar = self.action_repeat;
        let train_every = (tc.train_every_frames / ar).max(1);
        let started = Instant::now();
        let elapsed0 = self.st.elapsed_secs;
        let mut last_line = Instant::now();
        let mut fps_mark = (Instant::now(), self.frames());
        let mut fps = 0.0;
        let mut obs = self.env.observation_buffers();
        let zeros = vec![0f32; self.action_dim];
        let (use_px, use_state) = match self.space {
            ObsSpace::Pixels { .. } => (true, false),
            ObsSpace::State { .. } => (false, true),
        };
        let push = |ep: &mut Episode, obs: &EnvObs, a: &[f32], r: f32, d: f32, c: &[f32]| {
            let px: &[u8] = if use_px { &obs.pixels } else { &[] };
            let s: &[f32] = if use_state { &obs.state } else { &[] };
            ep.push(px, s, a, r, d, c);
        };
        let context_every = match (&self.cfg.explore, &self.cfg.finetune) {
            (Some(e), _) => e.context_every_steps.max(1),
            (None, Some(f)) => f.skill_every_steps.max(1),
            (None, None) => 1,
        };
        let evaluates = tc.eval_every_frames > 0 && !self.pretraining();
        self.metrics.write_compute(self.frames(), &self.compute())?;
        if tc.num_train_frames == 0 {
            // Evaluate only (a zero-shot evaluation of a snapshot): the frame-0 evaluation, then
            // a checkpoint of the untrained agent; no env step, no update.
            if evaluates && self.frames() >= self.st.next_eval_frame {
                self.write_eval()?;
                self.st.next_eval_frame += tc.eval_every_frames;
            }
            if !Self::has_checkpoint(&self.dir) {
                self.save_checkpoint()?;
            }
            return Ok(());
        }
        loop {
            // Episode start.
            self.env.reset(&mut obs)?;
            let mut ep = Episode::default();
            let mut act: ActState = self.initial_act_state()?;
            let mut context = self.next_context(&mut act)?;
            push(&mut ep, &obs, &zeros, 0.0, 1.0, &context);
            let mut first = true;
            let mut ret = 0.0f64;
            loop {
                let frames = self.frames();
                if evaluates && frames >= self.st.next_eval_frame {
                    self.write_eval()?;
                    self.st.next_eval_frame += tc.eval_every_frames;
                }
                if self.skill_due() {
                    self.choose_skill()?;
                    context = self.next_context(&mut act)?;
                } else if !first && self.st.step.is_multiple_of(context_every) {
                    context = self.next_context(&mut act)?;
                }
                let seeding =
                    frames < tc.num_seed_frames && !matches!(self.phase, Phase::Finetune(_));
                let planning = self
                    .cfg
                    .finetune
                    .as_ref()
                    .filter(|f| frames >= f.mpc_from_frames && self.skill_chosen());
                let action = if seeding || self.acts_randomly() {
                    self.rng.uniform_vec(self.action_dim, -1.0, 1.0)
                } else {
                    let o = obs_tensor(&obs, &self.space, &self.dev)?;
                    match (&mut self.planner, planning) {
                        (Some(p), Some(f)) => {
                            let mut a = vec![0.0; self.action_dim];
                            plan_step(
                                &mut self.agent,
                                p,
                                f.planner_value,
                                (&o, first),
                                &mut act,
                                true,
                                &mut self.rng,
                                None,
                                &mut a,
                            )?;
                            a
                        }
                        _ => self.agent.act(&o, first, &mut act, true, &mut self.rng)?,
                    }
                };
                first = false;
                if frames >= tc.num_seed_frames
                    && self.st.step.is_multiple_of(train_every)
                    && self.replay.can_sample(tc.batch_length)
                {
                    let mut m = UpdateMetrics::default();
                    let extra = self.update(&mut m)?;
                    if !self.acts_randomly() {
                        self.last_intrinsic = Some(m.imag_reward_raw as f64);
                    }
                    // Counted by world-model steps: random-explorer runs train nothing else.
                    if self
                        .agent
                        .model_opt
                        .steps()
                        .is_multiple_of(tc.log_every_updates.max(1))
                    {
                        self.write_update_metrics(&m, extra)?;
                    }
                }
                let s = if self.reward_free() {
                    self.env.step_reward_free(&action, &mut obs)?
                } else {
                    self.env.step(&action, &mut obs)?
                };
                ret += s.reward as f64;
                push(&mut ep, &obs, &action, s.reward, s.discount, &context);
                self.st.step += 1;
                let dt = fps_mark.0.elapsed().as_secs_f64();
                if dt >= 5.0 {
                    fps = (self.frames() - fps_mark.1) as f64 / dt;
                    fps_mark = (Instant::now(), self.frames());
                }
                self.progress_line(fps, &mut last_line, false);
                if s.is_last {
                    break;
                }
            }
            self.replay.add_episode(&ep)?;
            self.st.episodes += 1;
            self.st.elapsed_secs = elapsed0 + started.elapsed().as_secs_f64();
            let mut f = BTreeMap::new();
            f.insert("frame".into(), self.frames() as f64);
            f.insert("episode".into(), self.st.episodes as f64);
            if !self.pretraining() {
                self.st.last_return = Some(ret);
                f.insert("return".into(), ret);
            } else if !self.reward_free() {
                // The primal task's return of the exploring agent (what the reward head fits).
                f.insert("task_return".into(), ret);
            }
            f.insert("length".into(), (ep.len() - 1) as f64);
            f.insert("wall_s".into(), self.st.elapsed_secs);
            self.metrics.write("episode", &f)?;
            let frames = self.frames();
            let done = frames >= tc.num_train_frames;
            if tc.report_every_frames > 0 && frames >= self.st.next_report_frame {
                self.report()?;
                self.st.next_report_frame += tc.report_every_frames;
            }
            let snapshot_due = self.cfg.explore.as_ref().is_some_and(|e| {
                e.snapshots
                    .get(self.st.next_snapshot)
                    .is_some_and(|&s| frames >= s)
            });
            let ckpt_due = tc.checkpoint_every_frames > 0 && frames >= self.st.next_ckpt_frame;
            if done || ckpt_due || snapshot_due {
                while self.st.next_ckpt_frame <= frames && tc.checkpoint_every_frames > 0 {
                    self.st.next_ckpt_frame += tc.checkpoint_every_frames;
                }
                self.save_checkpoint()?;
            }
            if done {
                break;
            }
        }
        // The eval curve ends at the run's last frame, not one interval before it.
        if evaluates && self.st.next_eval_frame - tc.eval_every_frames < self.frames() {
            self.write_eval()?;
        }
        if tc.report_every_frames == 0 {
            self.report()?;
        }
        self.progress_line(fps, &mut last_line, true);
        if self.progress && std::io::stderr().is_terminal() {
            eprintln!();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::config::FinetuneConfig;

    #[test]
    fn a_pretraining_stored_before_task_reward_existed_resumes_reward_free() {
        let pre = crate::protocol::pretrain_config(Config::preset("tiny").unwrap(), "p2e");
        assert!(pre.explore.as_ref().unwrap().task_reward, "today's default");
        let mut v = serde_json::to_value(&pre).unwrap();
        let text = serde_json::to_string(&v).unwrap();
        assert!(stored_config(&text).unwrap().explore.unwrap().task_reward);
        v["explore"].as_object_mut().unwrap().remove("task_reward");
        let old = serde_json::to_string(&v).unwrap();
        assert!(!stored_config(&old).unwrap().explore.unwrap().task_reward);
        let plain = serde_json::to_string(&Config::preset("tiny").unwrap()).unwrap();
        assert!(stored_config(&plain).unwrap().explore.is_none());
    }

    /// An evaluation leaves the planner reset, so the training step after it does not plan on
    /// from the last eval episode's kept mean: its state equals its own state after `reset()`.
    /// Loads the point-mass env and the dyna-mpc planner from the workspace build.
    #[test]
    fn evaluation_leaves_the_planner_reset() {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = Config::preset("tiny").unwrap();
        cfg.train.num_eval_episodes = 1;
        cfg.finetune = Some(FinetuneConfig {
            planner: "dyna_mpc".into(),
            planner_config: "iterations = 2\nsamples = 16\nelites = 4".into(),
            ..FinetuneConfig::default()
        });
        let opts = RunOptions {
            dir: tmp.path().to_path_buf(),
            progress: false,
            device: Device::Cpu,
        };
        let mut t = Trainer::new(cfg, Registry::discover_default().unwrap(), &opts).unwrap();
        t.evaluate().unwrap();
        let p = t.planner.as_mut().expect("the run's planner");
        let after_eval = p.save().unwrap();
        p.reset().unwrap();
        assert!(
            after_eval == p.save().unwrap(),
            "the planner kept a warm start from the evaluation"
        );
    }

    /// A fine-tuned APS agent regresses its skill on the snapshot's φ (the explorer restored,
    /// quirk Q19); with `finetune.init_explorer = false` on a fresh φ, as the reference's
    /// `init_from` leaves it. The snapshot is a pre-training checkpoint at frame 0 of another
    /// seed, so its explorer differs from the fine-tuning run's fresh one. Loads the point-mass
    /// env and the APS explorer from the workspace build.
    #[test]
    fn a_skill_agent_fine_tunes_on_the_pre_trained_explorer_unless_asked() {
        let tmp = tempfile::tempdir().unwrap();
        let registry = || Registry::discover_default().unwrap();
        let mut cfg = Config::preset("tiny").unwrap();
        cfg.train.seed = 1;
        cfg.explore = Some(crate::train::config::ExploreConfig {
            id: "aps".into(),
            config: "hidden = 32".into(),
            ..Default::default()
        });
        let opts = RunOptions {
            dir: tmp.path().join("pre"),
            progress: false,
            device: Device::Cpu,
        };
        let mut pre = Trainer::new(cfg.clone(), registry(), &opts).unwrap();
        pre.save_checkpoint().unwrap();
        let snap = RunCheckpoints::new(&opts.dir).latest().unwrap();
        let state = checkpoint::load(&snap.join(checkpoint::STATE_FILE)).unwrap();
        let pretrained = state.tensors["explorer_state"].to_vec1::<u8>().unwrap();

        let seed = 2 ^ 0xE8_9105E5;
        let desc = explore::resolve(&registry(), "aps").unwrap();
        let fresh = ExplorerHost::new(desc, "hidden = 32", &pre.agent.wm, seed, &Device::Cpu)
            .unwrap()
            .save()
            .unwrap()
            .unwrap();
        assert!(fresh != pretrained, "the two seeds gave the same explorer");
        for (init_explorer, want) in [(true, &pretrained), (false, &fresh)] {
            let f = FinetuneConfig {
                from: snap.display().to_string(),
                init_explorer,
                ..FinetuneConfig::default()
            };
            let x = skill_explorer(&registry(), &f, &pre.agent, seed).unwrap();
            assert!(
                x.save().unwrap().as_ref() == Some(want),
                "init_explorer = {init_explorer}: not the expected explorer state"
            );
        }
    }
}
