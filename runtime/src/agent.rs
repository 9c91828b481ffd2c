//! The step API: a trained agent served to a host application, one action per observation.
//!
//! ```no_run
//! use reverie::agent::{Agent, AgentOptions, Observation};
//! let opts = AgentOptions { planner: Some("dyna_mpc".into()), budget_ms: Some(20.0), ..Default::default() };
//! let mut agent = Agent::open("runs/walker_run", opts)?;
//! let frame = vec![0u8; 64 * 64 * 3]; // from the host's camera or env, H×W×C
//! agent.reset()?;
//! let action: &[f32] = agent.step(Observation::Pixels(&frame))?;
//! # Ok::<(), reverie::agent::AgentError>(())
//! ```
//!
//! A step is the acting step of training without the learning: the posterior update from the
//! observation and the previous action (encoder, RSSM), then an action from the planner (a
//! plugin through `rv_model_t`, as in fine-tuning) or from the actor. On the CPU the actor runs on
//! the host acting engine (`kernels::act`, no allocation per step) and a planner's model calls on
//! the host imagination engine; on a GPU (`AgentOptions::device`) both run on candle's ops.
//! One agent serves `batch` environments ("slots"), each with its own latent state, previous
//! action and planner instance (warm start); `step_batch` steps them in one call.
//!
//! **Budget.** With `budget_ms`, a step's planning stops refining when the next iteration would
//! end past the budget (the planner's anytime rule, `rv_model_t.budget_ns`); `step_batch` gives
//! each slot an equal share of what is left.
//!
//! **State.** [`Agent::state`] is the whole acting state as bytes (a safetensors file: each slot's
//! deter, one-hot stoch, last action, episode-start flag, random stream and planner blob), so a host
//! can fork an episode, roll it back, or move it to another process; [`Agent::set_state`] checks
//! that it fits this agent before changing anything.
//!
//! Ownership and threads: an `Agent` is `Send`, not `Sync`: one thread steps it at a time.
//! Returned action slices borrow the agent until the next call.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use reverie_nn::Rng;

use crate::checkpoint::{self, RunCheckpoints, AGENT_FILE};
use crate::model::{ObsSpace, State};
use crate::plugin::{default_search_path, Kind, Planner, PluginError, Registry};
use crate::train::dreamer::{ActState, CandleActState, Dreamer};
use crate::train::obs::hwc_to_chw_into;
use crate::train::plan::{plan_step, plan_step_host, planner_id};
use crate::train::Config;

/// The actor planner's id: the actor acts on the host engine, without a plugin call.
const ACTOR: &str = "org.reverie.planner.actor";

/// What a caller hands [`Agent::step`]: one observation per slot, back to back. (An env plugin
/// writes its observation into the SDK's `reverie_sdk::ObsBuffers` instead.)
#[derive(Clone, Copy, Debug)]
pub enum Observation<'a> {
    /// u8 frames, each H×W×C row-major (the env's layout).
    Pixels(&'a [u8]),
    /// f32 state vectors, each of the spec's size.
    State(&'a [f32]),
}

/// How to serve a checkpoint.
#[derive(Clone, Debug)]
pub struct AgentOptions {
    /// `actor`, `dyna_mpc`, `mppi` or a planner plugin id. `None`: the checkpoint's fine-tuning
    /// planner (`finetune.planner`), else the actor.
    pub planner: Option<String>,
    /// The planner plugin's config (TOML). `None`: the checkpoint's `finetune.planner_config`
    /// when the planner is the checkpoint's, else the plugin's defaults.
    pub planner_config: Option<String>,
    /// Seed of the latent samples and of each slot's planner.
    pub seed: u64,
    /// 0: steps run on the caller's thread and rayon's global pool (a planner step enters that pool
    /// once when it has several threads); n: on a pool of n threads.
    pub threads: usize,
    /// Anytime planning budget per step, in milliseconds.
    pub budget_ms: Option<f64>,
    /// Environments served (slots), at least 1.
    pub batch: usize,
    /// Sample actions as training does (the actor's noise, the planner's explore mode) instead of
    /// the deterministic evaluation action.
    pub explore: bool,
    /// Plugin folders searched before the default path (`REVERIE_PLUGIN_PATH`, the executable's
    /// folder).
    pub plugin_path: Vec<PathBuf>,
    /// Where the networks run: `cpu`, `cuda` or `cuda:N` ([`reverie_nn::device::parse`]; CUDA
    /// needs a build with the `cuda` feature). Off the CPU, acting and planning run on candle's
    /// ops instead of the host engines.
    pub device: String,
}

impl Default for AgentOptions {
    fn default() -> Self {
        AgentOptions {
            planner: None,
            planner_config: None,
            seed: 0,
            threads: 0,
            budget_ms: None,
            batch: 1,
            explore: false,
            plugin_path: Vec::new(),
            device: "cpu".into(),
        }
    }
}

/// What an agent observes and does, and what it was trained on.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentSpec {
    pub obs: ObsSpace,
    pub action_dim: usize,
    /// Per-dimension action bounds (envs take actions normalised to [−1, 1]).
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// The env plugin the checkpoint was trained on, its config TOML as trained (seed included),
    /// and its task if it has one.
    pub env: String,
    pub env_config: String,
    pub task: Option<String>,
    /// The planner in use, and the planner plugins found on the plugin path.
    pub planner: String,
    pub planners: Vec<String>,
    pub batch: usize,
    /// Env frames the checkpoint was trained for.
    pub frames: u64,
    /// The checkpoint file served.
    pub checkpoint: PathBuf,
}

/// What kind of thing went wrong.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AgentErrorKind {
    /// The checkpoint is missing, unreadable, of another format, or does not build a model.
    Checkpoint,
    /// An observation of the wrong kind or size.
    Observation,
    /// An observation value that is NaN or infinite.
    NonFinite,
    /// Another argument is invalid (options, a slot index).
    Argument,
    /// An [`AgentState`] that does not fit this agent.
    State,
    /// A planner plugin failed.
    Plugin,
    /// The model failed inside a step.
    Internal,
}

/// An error of the step API; the message names the thing and the fix.
#[derive(Debug)]
pub struct AgentError {
    pub kind: AgentErrorKind,
    pub message: String,
}

impl fmt::Display for AgentError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for AgentError {}

fn error(kind: AgentErrorKind, message: impl Into<String>) -> AgentError {
    AgentError {
        kind,
        message: message.into(),
    }
}

/// A failure inside a step: a planner plugin's, or the model's.
fn step_error(e: anyhow::Error) -> AgentError {
    let kind = if e.downcast_ref::<PluginError>().is_some() {
        AgentErrorKind::Plugin
    } else {
        AgentErrorKind::Internal
    };
    error(kind, format!("{e:#}"))
}

/// An agent's acting state as bytes (see the module docs); opaque to hosts. The same state
/// gives the same bytes.
#[derive(Clone, PartialEq)]
pub struct AgentState(Vec<u8>);

impl fmt::Debug for AgentState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "AgentState({} bytes)", self.0.len())
    }
}

impl AgentState {
    pub fn as_bytes(&self) -> &[u8] {
        &self.0
    }

    /// Wraps bytes from [`as_bytes`](Self::as_bytes); [`Agent::set_state`] checks them.
    pub fn from_bytes(bytes: Vec<u8>) -> Self {
        AgentState(bytes)
    }
}

/// The metadata key of an agent state; its value is the JSON of [`StateHeader`] (one key, so
/// the bytes do not depend on a map's order).
const STATE_KEY: &str = "reverie.agent_state";
const STATE_VERSION: u32 = 1;

/// What an agent state was written by; it must match the agent it is loaded into.
#[derive(serde::Serialize, serde::Deserialize, PartialEq)]
struct StateHeader {
    version: u32,
    batch: usize,
    planner: String,
    env: String,
}

/// One environment's acting state, with its own random stream (so slots are independent).
struct Slot {
    act: ActState,
    first: bool,
    planner: Option<Planner>,
    rng: Rng,
}

/// One slot of an [`AgentState`], decoded and checked by `set_state` before anything changes.
struct SavedSlot {
    deter: Vec<f32>,
    /// One-hot, and its class indices (`None`: the all-zero start state).
    stoch: Vec<f32>,
    indices: Option<Vec<u32>>,
    action: Vec<f32>,
    first: bool,
    rng: [u64; 4],
    planner: Option<Vec<u8>>,
}

/// A checkpoint served through the step API.
pub struct Agent {
    dreamer: Dreamer,
    spec: AgentSpec,
    slots: Vec<Slot>,
    pool: Option<rayon::ThreadPool>,
    budget: Option<Duration>,
    explore: bool,
    use_value: bool,
    /// One pre-processed observation.
    input: Vec<f32>,
    /// `[batch, A]`: the last step's actions.
    actions: Vec<f32>,
}

/// The agent file a path names: the file itself, a checkpoint folder, or a run folder (its
/// newest checkpoint).
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf, AgentError> {
    let ck = |m: String| error(AgentErrorKind::Checkpoint, m);
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    if path.join(AGENT_FILE).is_file() {
        return Ok(path.join(AGENT_FILE));
    }
    let run = RunCheckpoints::new(path);
    if run.exists() {
        let dir = run.latest().map_err(|e| ck(format!("{e:#}")))?;
        return Ok(dir.join(AGENT_FILE));
    }
    Err(ck(format!(
        "{}: no checkpoint there; give an {AGENT_FILE} file, a checkpoint folder holding one, or \
         a run folder with ckpt/LATEST",
        path.display()
    )))
}

impl Agent {
    /// Opens `checkpoint` (an `agent.safetensors`, its folder, or a run folder) for serving.
    pub fn open(checkpoint: impl AsRef<Path>, options: AgentOptions) -> Result<Agent, AgentError> {
        use AgentErrorKind::{Argument, Checkpoint, Plugin};
        let file = resolve_checkpoint(checkpoint.as_ref())?;
        let name = file.display().to_string();
        let ck = |m: String| error(Checkpoint, m);
        if options.batch == 0 {
            return Err(error(
                Argument,
                "options.batch is 0: serve at least 1 environment",
            ));
        }
        let budget = match options.budget_ms {
            None => None,
            Some(ms) if ms.is_finite() && ms > 0.0 => Some(Duration::from_secs_f64(ms / 1e3)),
            Some(ms) => {
                return Err(error(
                    Argument,
                    format!(
                        "options.budget_ms is {ms}: give a positive number of milliseconds or none"
                    ),
                ))
            }
        };
        let device = reverie_nn::device::parse(&options.device)
            .map_err(|e| error(Argument, format!("options.device: {e}")))?;
        let loaded = checkpoint::load(&file).map_err(|e| ck(format!("{e:#}")))?;
        checkpoint::check_version(&loaded).map_err(|e| ck(format!("{name}: {e:#}")))?;
        let meta = |key: &str| loaded.meta(key).map_err(|e| ck(format!("{name}: {e:#}")));
        let cfg: Config = serde_json::from_str(meta("config")?)
            .map_err(|e| ck(format!("{name}: metadata `config` does not parse: {e}")))?;
        // A config edited or damaged in the file must fail by its key, not inside the model.
        cfg.validate()
            .map_err(|e| ck(format!("{name}: its stored config is invalid: {e}")))?;
        let obs: ObsSpace = serde_json::from_str(meta("obs_space")?)
            .map_err(|e| ck(format!("{name}: metadata `obs_space` does not parse: {e}")))?;
        let number = |key: &str| -> Result<u64, AgentError> {
            meta(key)?
                .parse()
                .map_err(|e| ck(format!("{name}: metadata `{key}` is not a number: {e}")))
        };
        let action_dim = number("action_dim")? as usize;
        let frames = number("frames")?;
        // A skill agent (DIAYN, APS) acts with the skill its fine-tuning chose for the task.
        let k = cfg.agent.behavior.context_dim;
        let skill = match (k, loaded.meta("skill")) {
            (0, _) => None,
            (_, Err(_)) => {
                return Err(ck(format!(
                    "{name} is a pre-trained skill agent's (context_dim {k}) without a chosen \
                     skill: fine-tune it on a task (reverie finetune --from <its folder>), which \
                     chooses one, and open that run's checkpoint"
                )))
            }
            (_, Ok(text)) => {
                let s: Vec<f32> = serde_json::from_str(text)
                    .map_err(|e| ck(format!("{name}: metadata `skill` does not parse: {e}")))?;
                if s.len() != k || s.iter().any(|v| !v.is_finite()) {
                    return Err(ck(format!(
                        "{name}: metadata `skill` must be {k} finite numbers (context_dim), got \
                         {s:?}"
                    )));
                }
                Some(s)
            }
        };
        let mut rng = Rng::new(options.seed);
        let mut dreamer = Dreamer::new(&cfg.agent, &obs, action_dim, &mut rng, &device)
            .map_err(|e| ck(format!("{name}: its config does not build a model: {e}")))?;
        dreamer
            .load_parameters(&loaded.tensors)
            .map_err(|e| ck(format!("{name}: {e}")))?;
        if let Some(s) = &skill {
            // The host engines run the actor and critic with the skill folded into their weights.
            dreamer
                .set_host_context(s)
                .map_err(|e| ck(format!("{name}: {e}")))?;
        }

        let from_checkpoint = options.planner.is_none();
        let finetune = cfg.finetune.clone().unwrap_or_default();
        let planner = match &options.planner {
            Some(p) => planner_id(p),
            None if !finetune.planner.is_empty() => planner_id(&finetune.planner),
            None => ACTOR.into(),
        };
        let planner_config = match (&options.planner_config, from_checkpoint) {
            (Some(c), _) => c.clone(),
            (None, true) => finetune.planner_config.clone(),
            (None, false) => String::new(),
        };
        let mut search = options.plugin_path.clone();
        search.extend(default_search_path());
        let registry = Registry::discover(search).map_err(|e| error(Plugin, e.to_string()))?;
        let planners: Vec<String> = registry
            .listed()
            .iter()
            .filter(|l| l.plugin.kind == Kind::Planner)
            .map(|l| l.plugin.id.clone())
            .collect();
        let (low, high) = (vec![-1.0f32; action_dim], vec![1.0f32; action_dim]);
        let mut slots = Vec::with_capacity(options.batch);
        for i in 0..options.batch {
            let instance = if planner == ACTOR {
                None
            } else {
                let seed = options.seed ^ (0x5107 + i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                let p = registry
                    .planner(&planner, &planner_config, &low, &high, seed)
                    .map_err(|e| {
                        error(
                            Plugin,
                            format!("{e} (planners on the plugin path: {})", planners.join(", ")),
                        )
                    })?;
                Some(p)
            };
            let act = if dreamer.has_host_engines() {
                dreamer.initial_act_state_host()
            } else {
                dreamer.initial_act_state_candle().and_then(|mut act| {
                    if let Some(s) = &skill {
                        dreamer.set_act_context(&mut act, s)?;
                    }
                    Ok(act)
                })
            }
            .map_err(|e| ck(format!("{name}: {e}")))?;
            slots.push(Slot {
                act,
                first: true,
                planner: instance,
                rng: rng.fork(),
            });
        }
        let pool = match options.threads {
            0 => None,
            n => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| error(Argument, format!("options.threads = {n}: {e}")))?,
            ),
        };
        let env_config = cfg
            .env_plugin()
            .map_err(|e| ck(format!("{name}: its env config: {e:#}")))?
            .1;
        let task = toml::from_str::<toml::Table>(&env_config)
            .ok()
            .and_then(|t| t.get("task").and_then(|v| v.as_str()).map(String::from));
        let input = vec![0f32; obs_len(&obs)];
        Ok(Agent {
            spec: AgentSpec {
                obs,
                action_dim,
                action_low: low,
                action_high: high,
                env: meta("env")?.to_string(),
                env_config,
                task,
                planner,
                planners,
                batch: options.batch,
                frames,
                checkpoint: file,
            },
            dreamer,
            slots,
            pool,
            budget,
            explore: options.explore,
            use_value: finetune.planner_value,
            input,
            actions: vec![0.0; options.batch * action_dim],
        })
    }

    pub fn spec(&self) -> &AgentSpec {
        &self.spec
    }

    /// Starts a new episode in every slot: the next step's observation is an episode's first.
    pub fn reset(&mut self) -> Result<(), AgentError> {
        for i in 0..self.slots.len() {
            self.reset_slot(i)?;
        }
        Ok(())
    }

    /// Starts a new episode in slot `i` only.
    pub fn reset_slot(&mut self, i: usize) -> Result<(), AgentError> {
        let n = self.slots.len();
        let slot = self.slots.get_mut(i).ok_or_else(|| {
            error(
                AgentErrorKind::Argument,
                format!("slot {i} does not exist: this agent serves {n} (0..{n})"),
            )
        })?;
        slot.first = true;
        if let Some(p) = &mut slot.planner {
            p.reset()
                .map_err(|e| error(AgentErrorKind::Plugin, e.to_string()))?;
        }
        Ok(())
    }

    /// One action `[A]` for one observation (an agent with `batch` 1).
    pub fn step(&mut self, obs: Observation<'_>) -> Result<&[f32], AgentError> {
        if self.slots.len() != 1 {
            return Err(error(
                AgentErrorKind::Argument,
                format!(
                    "step serves one environment, this agent serves {}: call step_batch",
                    self.slots.len()
                ),
            ));
        }
        self.step_batch(obs)
    }

    /// One action per slot, `[batch, A]`, for one observation per slot (back to back).
    pub fn step_batch(&mut self, obs: Observation<'_>) -> Result<&[f32], AgentError> {
        self.check(&obs)?;
        let started = Instant::now();
        match self.pool.take() {
            Some(pool) => {
                let r = pool.install(|| self.step_slots(&obs, started));
                self.pool = Some(pool);
                r?
            }
            // A planner's products split over rayon's pool: entering the global pool once per
            // step keeps the splits on the workers' own queues, where they allocate nothing (from
            // outside, each split is handed over through rayon's injection queue, which
            // allocates a block per 63 jobs: two or three per planner step).
            None if self.plans_in_parallel() => rayon::scope(|_| self.step_slots(&obs, started))?,
            None => self.step_slots(&obs, started)?,
        }
        Ok(&self.actions)
    }

    /// Whether a step plans through a plugin on a rayon pool of several threads that the caller's
    /// thread is not part of.
    fn plans_in_parallel(&self) -> bool {
        self.slots.iter().any(|s| s.planner.is_some())
            && rayon::current_num_threads() > 1
            && rayon::current_thread_index().is_none()
    }

    /// Checks an observation batch against the spec: kind, size, finite values.
    fn check(&self, obs: &Observation<'_>) -> Result<(), AgentError> {
        let n = self.slots.len();
        let bad = |m: String| error(AgentErrorKind::Observation, m);
        let env = &self.spec.env;
        match (&self.spec.obs, obs) {
            (
                ObsSpace::Pixels {
                    height,
                    width,
                    channels,
                },
                Observation::Pixels(px),
            ) => {
                let want = n * height * width * channels;
                if px.len() != want {
                    return Err(bad(format!(
                        "observation: expected {n} frame(s) of {height}x{width}x{channels} u8 \
                         pixels, H×W×C ({want} bytes), got {} bytes",
                        px.len()
                    )));
                }
            }
            (ObsSpace::State { dim }, Observation::State(x)) => {
                if x.len() != n * dim {
                    return Err(bad(format!(
                        "observation: expected {n} state vector(s) of {dim} f32 ({} values), \
                         got {}",
                        n * dim,
                        x.len()
                    )));
                }
                if let Some(i) = x.iter().position(|v| !v.is_finite()) {
                    return Err(error(
                        AgentErrorKind::NonFinite,
                        format!(
                            "observation.state[{}] of env {} is {}: observations must be finite",
                            i % dim,
                            i / dim,
                            x[i]
                        ),
                    ));
                }
            }
            (space, Observation::State(_)) => {
                return Err(bad(format!(
                    "observation: this agent ({env}) observes {space:?}, got a state vector"
                )))
            }
            (space, Observation::Pixels(_)) => {
                return Err(bad(format!(
                    "observation: this agent ({env}) observes {space:?}, got pixels"
                )))
            }
        }
        Ok(())
    }

    fn step_slots(&mut self, obs: &Observation<'_>, started: Instant) -> Result<(), AgentError> {
        let n = self.slots.len();
        for i in 0..n {
            // Each slot gets an equal share of the budget that is left.
            let share = self
                .budget
                .map(|b| b.saturating_sub(started.elapsed()) / (n - i) as u32);
            self.step_slot(i, obs, share)?;
        }
        Ok(())
    }

    fn step_slot(
        &mut self,
        i: usize,
        obs: &Observation<'_>,
        budget: Option<Duration>,
    ) -> Result<(), AgentError> {
        let Agent {
            dreamer,
            spec,
            slots,
            explore,
            use_value,
            input,
            actions,
            ..
        } = self;
        match (obs, &spec.obs) {
            (
                Observation::Pixels(px),
                ObsSpace::Pixels {
                    height,
                    width,
                    channels,
                },
            ) => {
                let f = input.len();
                hwc_to_chw_into(&px[i * f..(i + 1) * f], *height, *width, *channels, input);
            }
            (Observation::State(x), _) => {
                let d = input.len();
                input.copy_from_slice(&x[i * d..(i + 1) * d]);
            }
            _ => unreachable!("checked by Agent::check"),
        }
        let a = spec.action_dim;
        let out = &mut actions[i * a..(i + 1) * a];
        let slot = &mut slots[i];
        let (first, rng) = (slot.first, &mut slot.rng);
        match (&mut slot.act, &mut slot.planner) {
            (ActState::Host(l), None) => {
                dreamer
                    .act_host(input, first, l, *explore, rng)
                    .map_err(|e| step_error(e.into()))?;
                out.copy_from_slice(&l.action);
            }
            (ActState::Host(l), Some(p)) => {
                let step = (&input[..], first);
                plan_step_host(dreamer, p, *use_value, step, l, *explore, rng, budget, out)
                    .map_err(step_error)?
            }
            (act, planner) => {
                let t = input_tensor(input, &spec.obs, dreamer.device())
                    .map_err(|e| step_error(e.into()))?;
                match planner {
                    Some(p) => {
                        let step = (&t, first);
                        plan_step(
                            dreamer, p, *use_value, step, act, *explore, rng, budget, out,
                        )
                        .map_err(step_error)?
                    }
                    None => {
                        let v = dreamer
                            .act(&t, first, act, *explore, rng)
                            .map_err(|e| step_error(e.into()))?;
                        out.copy_from_slice(&v);
                    }
                }
            }
        }
        slot.first = false;
        Ok(())
    }

    /// The acting state of every slot and the RNG, as bytes.
    pub fn state(&self) -> Result<AgentState, AgentError> {
        let internal = |e: String| error(AgentErrorKind::Internal, e);
        let (groups, classes) = self.stoch_shape();
        let dev = Device::Cpu;
        let mut tensors: Vec<(String, Tensor)> = Vec::new();
        let f32s = |v: &[f32]| Tensor::from_slice(v, v.len(), &dev);
        let bytes = |v: &[u8]| Tensor::from_slice(v, v.len(), &dev);
        for (i, s) in self.slots.iter().enumerate() {
            let (deter, stoch, action) = match &s.act {
                ActState::Host(l) => {
                    let mut onehot = vec![0f32; groups * classes];
                    if !l.zero_stoch {
                        for (g, &c) in l.stoch.iter().enumerate() {
                            onehot[g * classes + c as usize] = 1.0;
                        }
                    }
                    (l.deter.clone(), onehot, l.action.clone())
                }
                ActState::Candle(c) => {
                    let v = |t: &Tensor| {
                        t.flatten_all()
                            .and_then(|t| t.to_vec1::<f32>())
                            .map_err(|e| internal(e.to_string()))
                    };
                    (v(&c.latent.deter)?, v(&c.latent.stoch)?, v(&c.action)?)
                }
            };
            let mut put = |k: &str, t: candle_core::Result<Tensor>| -> Result<(), AgentError> {
                tensors.push((
                    format!("slot.{i}.{k}"),
                    t.map_err(|e| internal(e.to_string()))?,
                ));
                Ok(())
            };
            put("deter", f32s(&deter))?;
            put("stoch", f32s(&stoch))?;
            put("action", f32s(&action))?;
            put("first", bytes(&[s.first as u8]))?;
            let rng: Vec<u8> = s.rng.state().iter().flat_map(|w| w.to_le_bytes()).collect();
            put("rng", bytes(&rng))?;
            if let Some(p) = &s.planner {
                let blob = p
                    .save()
                    .map_err(|e| error(AgentErrorKind::Plugin, e.to_string()))?;
                put("planner", bytes(&blob))?;
            }
        }
        let header = StateHeader {
            version: STATE_VERSION,
            batch: self.slots.len(),
            planner: self.spec.planner.clone(),
            env: self.spec.env.clone(),
        };
        let header = serde_json::to_string(&header).map_err(|e| internal(e.to_string()))?;
        let md = HashMap::from([(STATE_KEY.to_string(), header)]);
        let data: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        safetensors::tensor::serialize(data, Some(md))
            .map(AgentState)
            .map_err(|e| internal(format!("serialising the agent state: {e}")))
    }

    /// Restores a state from [`state`](Self::state) of an agent with the same checkpoint shape,
    /// batch and planner; on error nothing changes.
    pub fn set_state(&mut self, state: &AgentState) -> Result<(), AgentError> {
        let bad = |m: String| error(AgentErrorKind::State, format!("agent state: {m}"));
        let bytes = state.as_bytes();
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not an agent state ({e})")))?;
        let md = header.metadata().clone().unwrap_or_default();
        let theirs: StateHeader = md
            .get(STATE_KEY)
            .and_then(|h| serde_json::from_str(h).ok())
            .ok_or_else(|| bad(format!("not an agent state (no `{STATE_KEY}` header)")))?;
        if theirs.version != STATE_VERSION {
            return Err(bad(format!(
                "version {}, this reverie reads {STATE_VERSION}",
                theirs.version
            )));
        }
        let n = self.slots.len();
        for (key, saved, ours) in [
            ("batch", theirs.batch.to_string(), n.to_string()),
            ("planner", theirs.planner, self.spec.planner.clone()),
            ("env", theirs.env, self.spec.env.clone()),
        ] {
            if saved != ours {
                return Err(bad(format!(
                    "saved with {key} {saved:?}, this agent has {ours:?}"
                )));
            }
        }
        let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
            .map_err(|e| bad(format!("unreadable tensors ({e})")))?;
        let (groups, classes) = self.stoch_shape();
        let deter_dim = self.dreamer.cfg.model.rssm.deter;
        let a = self.spec.action_dim;
        let read = |k: &str, len: usize, dtype: DType| -> Result<&Tensor, AgentError> {
            let t = tensors
                .get(k)
                .ok_or_else(|| bad(format!("no tensor {k}")))?;
            if t.dtype() != dtype || t.elem_count() != len || (dtype == DType::F32 && t.rank() != 1)
            {
                return Err(bad(format!(
                    "{k} is {:?} {:?}, this agent needs {dtype:?} [{len}]",
                    t.dtype(),
                    t.dims()
                )));
            }
            Ok(t)
        };
        let floats = |t: &Tensor, k: &str| -> Result<Vec<f32>, AgentError> {
            let v = t.to_vec1::<f32>().map_err(|e| bad(format!("{k}: {e}")))?;
            match v.iter().position(|x| !x.is_finite()) {
                Some(j) => Err(bad(format!("{k}[{j}] is {}", v[j]))),
                None => Ok(v),
            }
        };
        let raw = |t: &Tensor, k: &str| t.to_vec1::<u8>().map_err(|e| bad(format!("{k}: {e}")));
        // Decode everything before changing anything.
        let mut decoded = Vec::with_capacity(n);
        for i in 0..n {
            let k = |s: &str| format!("slot.{i}.{s}");
            let deter = floats(read(&k("deter"), deter_dim, DType::F32)?, &k("deter"))?;
            let stoch = floats(
                read(&k("stoch"), groups * classes, DType::F32)?,
                &k("stoch"),
            )?;
            let action = floats(read(&k("action"), a, DType::F32)?, &k("action"))?;
            let first = match raw(read(&k("first"), 1, DType::U8)?, &k("first"))?[0] {
                0 => false,
                1 => true,
                f => return Err(bad(format!("{} is {f}, not 0 or 1", k("first")))),
            };
            let indices = checked_onehot_indices(&stoch, groups, classes)
                .map_err(|m| bad(format!("{}: {m}", k("stoch"))))?;
            let rng = raw(read(&k("rng"), 32, DType::U8)?, &k("rng"))?;
            let mut words = [0u64; 4];
            for (w, b) in words.iter_mut().zip(rng.chunks_exact(8)) {
                *w = u64::from_le_bytes(b.try_into().expect("8 bytes"));
            }
            if words == [0; 4] {
                return Err(bad(format!("{} is all zero", k("rng"))));
            }
            let planner = match (&self.slots[i].planner, tensors.get(&k("planner"))) {
                (Some(_), Some(t)) => Some(raw(t, &k("planner"))?),
                (Some(_), None) => return Err(bad(format!("no tensor {}", k("planner")))),
                (None, _) => None,
            };
            decoded.push(SavedSlot {
                deter,
                stoch,
                indices,
                action,
                first,
                rng: words,
                planner,
            });
        }
        // Planner blobs are checked by their plugins; load them first so a refusal changes no
        // latent (a later slot's refusal may leave earlier planners loaded: say so).
        for (i, d) in decoded.iter().enumerate() {
            if let (Some(p), Some(blob)) = (&mut self.slots[i].planner, &d.planner) {
                p.load(blob).map_err(|e| {
                    bad(format!(
                        "slot {i}'s planner refused its blob: {e}{}",
                        if i > 0 {
                            " (earlier slots' planners were restored)"
                        } else {
                            ""
                        }
                    ))
                })?;
            }
        }
        let dev = self.dreamer.device().clone();
        for (slot, saved) in self.slots.iter_mut().zip(decoded) {
            let SavedSlot {
                deter,
                stoch,
                indices,
                action,
                first,
                rng,
                planner: _,
            } = saved;
            slot.first = first;
            slot.rng = Rng::from_state(rng);
            match &mut slot.act {
                ActState::Host(l) => {
                    l.zero_stoch = indices.is_none();
                    if let Some(ix) = indices {
                        l.stoch = ix;
                    }
                    l.deter = deter;
                    l.action = action;
                }
                ActState::Candle(c) => {
                    let t = |v: Vec<f32>| {
                        let n = v.len();
                        Tensor::from_vec(v, (1, n), &dev)
                    };
                    let built = (|| -> candle_core::Result<_> {
                        Ok(CandleActState {
                            latent: State {
                                stoch: t(stoch)?,
                                deter: t(deter)?,
                            },
                            action: t(action)?,
                            context: c.context.clone(),
                        })
                    })()
                    .map_err(|e| error(AgentErrorKind::Internal, e.to_string()))?;
                    *c = built;
                }
            }
        }
        Ok(())
    }

    /// The one-hot stoch's (groups, classes).
    fn stoch_shape(&self) -> (usize, usize) {
        let r = &self.dreamer.cfg.model.rssm;
        (r.stoch, r.discrete)
    }
}

/// The class of each group of a stored one-hot vector, checked: every group must hold exactly
/// one 1 and zeros elsewhere (an error names the first that does not); `None` for the all-zero
/// start state. Not `reverie_nn::kernels::plan::onehot_indices`, which takes each group's
/// argmax of any vector and checks nothing.
fn checked_onehot_indices(
    v: &[f32],
    groups: usize,
    classes: usize,
) -> Result<Option<Vec<u32>>, String> {
    if v.iter().all(|&x| x == 0.0) {
        return Ok(None);
    }
    let mut out = Vec::with_capacity(groups);
    for (g, row) in v.chunks_exact(classes).enumerate() {
        let ones: Vec<usize> = (0..classes).filter(|&c| row[c] == 1.0).collect();
        if ones.len() != 1 || row.iter().any(|&x| x != 0.0 && x != 1.0) {
            return Err(format!("group {g} is not one-hot"));
        }
        out.push(ones[0] as u32);
    }
    Ok(Some(out))
}

/// The model input (1, ...) of one pre-processed observation.
fn input_tensor(input: &[f32], space: &ObsSpace, dev: &Device) -> candle_core::Result<Tensor> {
    match space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => Tensor::from_slice(input, (1, *channels, *height, *width), dev),
        ObsSpace::State { dim } => Tensor::from_slice(input, (1, *dim), dev),
    }
}

/// Values in one pre-processed observation.
fn obs_len(space: &ObsSpace) -> usize {
    match space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => height * width * channels,
        ObsSpace::State { dim } => *dim,
    }
}
