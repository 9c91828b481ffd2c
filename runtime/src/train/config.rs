//! The run configuration: agent (model + behaviour), training loop, replay, env. Presets are TOML
//! files in `configs/` (compiled into the binary), parsed with `deny_unknown_fields`, and the
//! resolved config is stored in every checkpoint.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::dreamer::AgentConfig;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub seed: u64,
    /// Env frames (agent steps × action repeat) to train for.
    pub num_train_frames: u64,
    /// Frames of uniformly random actions before the first update.
    pub num_seed_frames: u64,
    /// One update every this many frames.
    pub train_every_frames: u64,
    /// Evaluate every this many frames (0: never).
    pub eval_every_frames: u64,
    pub num_eval_episodes: u32,
    pub batch_size: usize,
    pub batch_length: usize,
    /// Checkpoint at the first episode end after every this many frames (0: only at the end).
    pub checkpoint_every_frames: u64,
    /// Log update metrics every this many updates.
    pub log_every_updates: u64,
    /// Open-loop prediction strip every this many frames (0: only at the end).
    pub report_every_frames: u64,
    /// Stop the run after this many updates in a row with a skipped (non-finite) optimiser step.
    pub max_skipped_updates: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 1,
            num_train_frames: 2_000_010,
            num_seed_frames: 4000,
            train_every_frames: 10,
            eval_every_frames: 10_000,
            num_eval_episodes: 10,
            batch_size: 50,
            batch_length: 50,
            checkpoint_every_frames: 10_000,
            log_every_updates: 50,
            report_every_frames: 0,
            max_skipped_updates: 10,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Capacity in agent steps (FIFO eviction of whole episodes).
    pub capacity: usize,
    /// Episodes with fewer steps are not sampled.
    pub minlen: usize,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            capacity: 2_000_000,
            minlen: 50,
        }
    }
}

/// Which observation the world model sees.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ObsKind {
    Pixels,
    State,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Plugin id (`org.reverie.env.pointmass`) or a short name (`pointmass`, `dmc:walker_stand`).
    pub id: String,
    /// Extra config TOML handed to the plugin (the seed is added from `train.seed`).
    pub config: String,
    pub obs: ObsKind,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            id: "pointmass".into(),
            config: String::new(),
            obs: ObsKind::Pixels,
        }
    }
}

/// Pre-training with an explorer plugin. A config with this section is a pre-training run: the
/// explorer's reward trains the behaviour; the env's (the primal task's) reward reaches only the
/// reward head, on stop-gradient features, when `task_reward` is on, and nothing at all otherwise.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ExploreConfig {
    /// The explorer: plugin id, short name (`lbs`) or library path.
    pub id: String,
    /// Config TOML handed to the plugin.
    pub config: String,
    /// Frames at which a snapshot is kept in `snapshots/<frames>/` (taken at the first episode
    /// end at or after each; the reference keeps 100k, 500k, 1M and 2M).
    pub snapshots: Vec<u64>,
    /// A skill explorer's context is drawn at every episode start and every this many agent
    /// steps (the reference's `update_skill_every_step`, 50).
    pub context_every_steps: u64,
    /// Record the env's reward (the primal task's) in replay and fit the reward head to it on
    /// stop-gradient features, as the reference's pre-training does (reference notes §4.1): a
    /// reward predictor for zero-shot planning, which never shapes the representation and which
    /// neither the explorer nor the actor-critic reads (they learn from the explorer's reward).
    /// A relabelling explorer (ICM, RND) still overwrites the replayed rewards before the head
    /// sees them, as in the reference. False: reward-free, the env's reward is never read
    /// (`Env::step_reward_free`) and replay stores 0.
    pub task_reward: bool,
}

impl Default for ExploreConfig {
    fn default() -> Self {
        ExploreConfig {
            id: String::new(),
            config: String::new(),
            snapshots: vec![],
            context_every_steps: 50,
            task_reward: true,
        }
    }
}

/// Fine-tuning on a task, from a pre-training snapshot or from scratch (reference notes §4.2, §9):
/// no random seed phase (the actor collects the first `num_seed_frames`, without updates).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneConfig {
    /// Snapshot (or checkpoint) folder to start from; empty: from scratch.
    pub from: String,
    /// Copy the actor from the snapshot (the reference's default).
    pub init_actor: bool,
    /// Copy the critic and the slow critic too.
    pub init_critic: bool,
    /// Skill agents: restore the pre-trained skill explorer (DIAYN's discriminator, APS's φ) from
    /// the snapshot, so that APS regresses the task's skill on the φ its actor's skills were
    /// trained with (quirk Q19). False: a fresh explorer, as the reference builds (its
    /// `init_from` copies only the world model and the actor-critic), so APS regresses on an
    /// untrained φ.
    pub init_explorer: bool,
    /// Copy the snapshot's reward head too (the primal task's reward predictor of a pre-training
    /// with `explore.task_reward`), so the planner scores with it from frame 0: zero-shot MPC
    /// (paper §4.1, Figure 6). Refused for a snapshot whose head did not learn this run's task
    /// reward. The protocol sets it for `mppi`; the reference's fine-tuning starts the head fresh.
    pub init_reward: bool,
    /// The planner that acts from `mpc_from_frames` on (and in evaluation): a plugin id or a
    /// short name (`dyna_mpc`, `mppi`, `actor`); empty: the actor acts directly.
    pub planner: String,
    /// Config TOML handed to the planner.
    pub planner_config: String,
    /// The planner's `evaluate` bootstraps with the slow critic (the reference's `use_value`);
    /// false scores by the reward head alone, the same λ-return with every value zero (MPPI's
    /// zero-shot setting; the reference's `use_value = false`).
    pub planner_value: bool,
    /// Frames before the planner takes over from the actor (the reference: 5k, "to bootstrap
    /// the reward predictor").
    pub mpc_from_frames: u64,
    /// Skill agents (DIAYN, APS): agent steps between fresh random skills until the task's skill
    /// is chosen (the reference's `update_skill_every_step`, 50). The choice is made at the first
    /// agent step past the collection phase (`train.num_seed_frames`) that is a multiple of this
    /// over the action repeat, as the reference does (step 2025).
    pub skill_every_steps: u64,
    /// Skill agents: at least this many replayed states (whole batches) to choose the skill from
    /// (APS's `lstsq_batch_size`, 4096).
    pub skill_regress_states: usize,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        FinetuneConfig {
            from: String::new(),
            init_actor: true,
            init_critic: false,
            init_explorer: true,
            init_reward: false,
            planner: String::new(),
            planner_config: String::new(),
            planner_value: true,
            mpc_from_frames: 5000,
            skill_every_steps: 50,
            skill_regress_states: 4096,
        }
    }
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub agent: AgentConfig,
    pub train: TrainConfig,
    pub replay: ReplayConfig,
    pub env: EnvConfig,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub explore: Option<ExploreConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finetune: Option<FinetuneConfig>,
}

/// The presets shipped in `configs/`.
pub const PRESETS: &[(&str, &str)] = &[
    (
        "urlb-pixels",
        include_str!("../../../configs/urlb-pixels.toml"),
    ),
    ("cpu", include_str!("../../../configs/cpu.toml")),
    ("cpu-state", include_str!("../../../configs/cpu-state.toml")),
    ("tiny", include_str!("../../../configs/tiny.toml")),
    (
        "tiny-pixels",
        include_str!("../../../configs/tiny-pixels.toml"),
    ),
];

impl Config {
    pub fn from_toml(text: &str) -> Result<Self> {
        toml::from_str(text).context("parsing the config")
    }

    pub fn preset(name: &str) -> Result<Self> {
        match PRESETS.iter().find(|(n, _)| *n == name) {
            Some((_, text)) => Self::from_toml(text).with_context(|| format!("preset {name}")),
            None => bail!(
                "no preset `{name}` (have: {})",
                PRESETS
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }

    /// The plugin id and config TOML for the env, with the seed filled in.
    pub fn env_plugin(&self) -> Result<(String, String)> {
        let (id, extra) = resolve_env_name(&self.env.id);
        let mut table: toml::Table = toml::from_str(&self.env.config)
            .with_context(|| format!("env.config is not TOML: {:?}", self.env.config))?;
        for (k, v) in extra {
            table.entry(k).or_insert(v);
        }
        table
            .entry("seed")
            .or_insert(toml::Value::Integer(self.train.seed as i64));
        Ok((id, toml::to_string(&table)?))
    }
}

impl Config {
    /// Applies `a.b.c=value` overrides (`--set`, TOML value syntax; a bare word is a string)
    /// through the config's TOML form; an unknown key is refused.
    pub fn with_overrides(self, sets: &[String]) -> Result<Config> {
        if sets.is_empty() {
            return Ok(self);
        }
        let mut v = toml::Value::try_from(&self)?;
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
}

/// The lines in which two values' TOML forms differ, as `- key = old` / `+ key = new`, keys
/// dotted from the top (`train.seed`).
pub fn diff<T: Serialize>(old: &T, new: &T) -> Result<Vec<String>> {
    let flat = |c: &T| -> Result<Vec<String>> {
        let mut out = Vec::new();
        let mut section = String::new();
        for line in toml::to_string(c)?.lines() {
            if line.starts_with('[') {
                section = line.trim_matches(['[', ']']).to_string() + ".";
            } else if !line.trim().is_empty() {
                out.push(format!("{section}{line}"));
            }
        }
        Ok(out)
    };
    let (a, b) = (flat(old)?, flat(new)?);
    let mut d: Vec<String> = a
        .iter()
        .filter(|l| !b.contains(l))
        .map(|l| format!("- {l}"))
        .collect();
    d.extend(
        b.iter()
            .filter(|l| !a.contains(l))
            .map(|l| format!("+ {l}")),
    );
    Ok(d)
}

impl Config {
    /// The domain whose frames the agent sees: a DMC task's prefix (`walker` for
    /// `walker_stand`), else the env's id. Snapshots move between tasks of one domain only.
    pub fn domain(&self) -> Result<String> {
        let (id, cfg) = self.env_plugin()?;
        let table: toml::Table = toml::from_str(&cfg)?;
        Ok(match table.get("task").and_then(|t| t.as_str()) {
            Some(task) if id == "org.reverie.env.dmc" => {
                task.split('_').next().unwrap_or(task).to_string()
            }
            _ => id,
        })
    }
}

/// Short env names: `pointmass`, `dmc:<task>`; anything with a dot is a plugin id.
fn resolve_env_name(name: &str) -> (String, Vec<(String, toml::Value)>) {
    if let Some(task) = name.strip_prefix("dmc:") {
        return (
            "org.reverie.env.dmc".into(),
            vec![("task".into(), toml::Value::String(task.into()))],
        );
    }
    if name.contains('.') {
        return (name.into(), vec![]);
    }
    (format!("org.reverie.env.{name}"), vec![])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_set_nested_keys_and_reject_unknown_ones() {
        let cfg = Config::preset("tiny").unwrap();
        let c = cfg
            .clone()
            .with_overrides(&[
                "train.batch_size=3".into(),
                "agent.model.rssm.deter=7".into(),
                "env.obs=pixels".into(),
            ])
            .unwrap();
        assert_eq!(c.train.batch_size, 3);
        assert_eq!(c.agent.model.rssm.deter, 7);
        assert_eq!(c.env.obs, ObsKind::Pixels);
        assert!(cfg
            .clone()
            .with_overrides(&["train.batchsize=3".into()])
            .is_err());
        assert!(cfg.with_overrides(&["train.batch_size".into()]).is_err());
    }

    /// `--set` fuzzed: keys drawn from the preset's own (and broken ones),
    /// values from the extremes (sizes 0, −1, 2⁶³−1, NaN, strings, arrays, tables, broken TOML);
    /// `with_overrides`, `validate` and `domain` must return, never panic.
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
                    if let Ok(c) = cfg.clone().with_overrides(&sets) {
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
    fn presets_parse_and_reference_defaults_hold() {
        for (name, _) in PRESETS {
            Config::preset(name).unwrap();
        }
        let r = Config::preset("urlb-pixels").unwrap();
        assert_eq!(r.agent, AgentConfig::default());
        assert_eq!(r.train.batch_size, 50);
        assert_eq!(r.agent.model.rssm.deter, 200);
        assert_eq!(r.agent.behavior.actor_opt.lr, 8e-5);
        assert_eq!(r.agent.model.opt.lr, 3e-4);
    }

    #[test]
    fn partial_behavior_optimiser_tables_keep_the_behavior_defaults() {
        let c = Config::from_toml("[agent.behavior.actor_opt]\nclip = 50.0\n").unwrap();
        let (a, k) = (&c.agent.behavior.actor_opt, &c.agent.behavior.critic_opt);
        assert_eq!((a.lr, a.clip, a.eps), (8e-5, 50.0, 1e-5));
        assert_eq!((k.lr, k.clip), (8e-5, 100.0));
        let e =
            Config::from_toml("[agent.behavior.critic_opt]\nlearning_rate = 1.0\n").unwrap_err();
        assert!(format!("{e:#}").contains("learning_rate"), "{e:#}");
    }

    #[test]
    fn unknown_keys_are_rejected() {
        let e = Config::from_toml("[train]\nbatchsize = 3\n").unwrap_err();
        assert!(format!("{e:#}").contains("batchsize"), "{e:#}");
    }

    #[test]
    fn precision_is_read_and_a_wrong_one_is_named() {
        let c = Config::from_toml("[agent]\nprecision = \"bf16\"\n").unwrap();
        assert_eq!(c.agent.precision, reverie_nn::Precision::Bf16);
        assert_eq!(
            Config::default().agent.precision,
            reverie_nn::Precision::Fp32
        );
        let e = Config::from_toml("[agent]\nprecision = \"fp16\"\n").unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("precision") && e.contains("fp16") && e.contains("bf16"),
            "{e}"
        );
    }

    #[test]
    fn env_names_resolve() {
        let mut c = Config::default();
        c.env.id = "dmc:walker_stand".into();
        c.env.config = "image_size = 64".into();
        let (id, cfg) = c.env_plugin().unwrap();
        assert_eq!(id, "org.reverie.env.dmc");
        assert!(
            cfg.contains("task = \"walker_stand\"") && cfg.contains("seed = 1"),
            "{cfg}"
        );
    }
}

/// A config value out of its range: the dotted key, its value and what is allowed.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    pub key: String,
    pub value: String,
    pub allowed: String,
}

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} = {}: {}", self.key, self.value, self.allowed)
    }
}

impl std::error::Error for ConfigError {}

/// Collects range checks; the first failure is the error.
struct Checks(Option<ConfigError>);

impl Checks {
    fn that(&mut self, ok: bool, key: &str, value: impl std::fmt::Display, allowed: &str) {
        if !ok && self.0.is_none() {
            self.0 = Some(ConfigError {
                key: key.into(),
                value: value.to_string(),
                allowed: allowed.into(),
            });
        }
    }
    fn at_least(&mut self, key: &str, v: u64, min: u64) {
        self.that(v >= min, key, v, &format!("must be at least {min}"));
    }
    /// A size that allocates: within [min, max], so that products of sizes cannot overflow.
    fn size(&mut self, key: &str, v: usize, min: usize, max: usize) {
        let ok = (min..=max).contains(&v);
        self.that(ok, key, v, &format!("must be in [{min}, {max}]"));
    }
    /// `v` finite within [lo, hi] (`open_lo`: lo excluded).
    fn within(&mut self, key: &str, v: f64, lo: f64, hi: f64, open_lo: bool) {
        let ok = v.is_finite() && (if open_lo { v > lo } else { v >= lo }) && v <= hi;
        let range = match (open_lo, hi.is_infinite()) {
            (true, true) => format!("must be a finite number above {lo}"),
            (false, true) => format!("must be a finite number of at least {lo}"),
            (true, false) => format!("must be in ({lo}, {hi}]"),
            (false, false) => format!("must be in [{lo}, {hi}]"),
        };
        self.that(ok, key, v, &range);
    }
    fn adam(&mut self, key: &str, o: &reverie_nn::AdamConfig) {
        let inf = f64::INFINITY;
        self.within(&format!("{key}.lr"), o.lr, 0.0, inf, true);
        self.within(&format!("{key}.eps"), o.eps, 0.0, inf, true);
        self.within(&format!("{key}.clip"), o.clip, 0.0, inf, false);
        self.within(&format!("{key}.wd"), o.wd, 0.0, 1.0, false);
        for (k, v) in [("beta1", o.beta1), ("beta2", o.beta2)] {
            let ok = v.is_finite() && (0.0..1.0).contains(&v);
            self.that(ok, &format!("{key}.{k}"), v, "must be in [0, 1)");
        }
    }
    fn mlp(&mut self, key: &str, m: &crate::model::MlpConfig) {
        self.size(&format!("{key}.layers"), m.layers, 1, MAX_LAYERS);
        self.size(&format!("{key}.units"), m.units, 1, MAX_WIDTH);
    }
}

/// Upper bounds of the sizes `validate` accepts: far above any model of the paper (units 400,
/// deter 200, 32×32 latents, depth 48) and any batch a machine holds, and low enough that the
/// products the model forms of them fit a `usize`.
const MAX_WIDTH: usize = 1 << 16;
const MAX_LAYERS: usize = 64;
const MAX_LATENT: usize = 4096;
const MAX_BATCH: usize = 1 << 16;

impl Config {
    /// Checks every numeric setting against its range before anything is built, so a bad value
    /// is named by its key rather than failing (or panicking) deep inside a run. Sizes that
    /// depend on the env (frame size, episode length) are checked when the env is known.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        let mut c = Checks(None);
        let inf = f64::INFINITY;
        let t = &self.train;
        // 0 frames: evaluate once at frame 0 and stop (a zero-shot evaluation), which needs an
        // evaluation; pre-training never evaluates.
        if self.explore.is_some() || t.eval_every_frames == 0 {
            let why = if self.explore.is_some() {
                "must be at least 1 (a pre-training never evaluates, so 0 frames would do nothing)"
            } else {
                "must be at least 1, or 0 with train.eval_every_frames > 0 (evaluate only)"
            };
            c.that(t.num_train_frames >= 1, "train.num_train_frames", 0, why);
        }
        c.at_least("train.train_every_frames", t.train_every_frames, 1);
        c.size("train.batch_size", t.batch_size, 1, MAX_BATCH);
        c.size("train.batch_length", t.batch_length, 2, MAX_BATCH);
        c.at_least("train.log_every_updates", t.log_every_updates, 1);
        c.at_least("train.max_skipped_updates", t.max_skipped_updates, 1);
        c.at_least("replay.minlen", self.replay.minlen as u64, 1);
        c.that(
            self.replay.capacity >= t.batch_length,
            "replay.capacity",
            self.replay.capacity,
            &format!(
                "must hold at least one sequence (train.batch_length = {})",
                t.batch_length
            ),
        );
        let m = &self.agent.model;
        for (k, v, max) in [
            ("deter", m.rssm.deter, MAX_WIDTH),
            ("hidden", m.rssm.hidden, MAX_WIDTH),
            ("stoch", m.rssm.stoch, MAX_LATENT),
            ("discrete", m.rssm.discrete, MAX_LATENT),
        ] {
            c.size(&format!("agent.model.rssm.{k}"), v, 1, max);
        }
        c.within("agent.model.rssm.ln_eps", m.rssm.ln_eps, 0.0, inf, true);
        for (part, depth, layers, units) in [
            (
                "encoder",
                m.encoder.cnn_depth,
                m.encoder.mlp_layers,
                m.encoder.mlp_units,
            ),
            (
                "decoder",
                m.decoder.cnn_depth,
                m.decoder.mlp_layers,
                m.decoder.mlp_units,
            ),
        ] {
            c.size(
                &format!("agent.model.{part}.cnn_depth"),
                depth,
                1,
                MAX_WIDTH,
            );
            c.size(
                &format!("agent.model.{part}.mlp_layers"),
                layers,
                1,
                MAX_LAYERS,
            );
            c.size(
                &format!("agent.model.{part}.mlp_units"),
                units,
                1,
                MAX_WIDTH,
            );
        }
        c.mlp("agent.model.reward_head", &m.reward_head);
        c.within("agent.model.kl.free", m.kl.free, 0.0, inf, false);
        c.within("agent.model.kl.balance", m.kl.balance, 0.0, 1.0, false);
        for (k, v) in [
            ("kl", m.loss_scales.kl),
            ("obs", m.loss_scales.obs),
            ("reward", m.loss_scales.reward),
        ] {
            c.within(&format!("agent.model.loss_scales.{k}"), v, 0.0, inf, false);
        }
        c.adam("agent.model.opt", &m.opt);
        let b = &self.agent.behavior;
        c.mlp("agent.behavior.actor", &b.actor);
        c.mlp("agent.behavior.critic", &b.critic);
        c.within(
            "agent.behavior.actor_min_std",
            b.actor_min_std,
            0.0,
            inf,
            false,
        );
        c.within("agent.behavior.actor_ent", b.actor_ent, 0.0, inf, false);
        c.size("agent.behavior.imag_horizon", b.imag_horizon, 2, MAX_BATCH);
        c.within("agent.behavior.discount", b.discount, 0.0, 1.0, true);
        c.within(
            "agent.behavior.discount_lambda",
            b.discount_lambda,
            0.0,
            1.0,
            false,
        );
        c.at_least("agent.behavior.slow_target_update", b.slow_target_update, 1);
        let rn = &b.reward_norm;
        c.within(
            "agent.behavior.reward_norm.momentum",
            rn.momentum,
            0.0,
            1.0,
            false,
        );
        c.within("agent.behavior.reward_norm.scale", rn.scale, 0.0, inf, true);
        c.within("agent.behavior.reward_norm.eps", rn.eps, 0.0, inf, true);
        c.adam("agent.behavior.actor_opt", &b.actor_opt);
        c.adam("agent.behavior.critic_opt", &b.critic_opt);
        if let Some(e) = &self.explore {
            c.at_least("explore.context_every_steps", e.context_every_steps, 1);
            // The task's reward must not shape the representation (stop-gradient features).
            c.that(
                !(e.task_reward && m.reward_grad),
                "agent.model.reward_grad",
                true,
                "must be false in a pre-training with explore.task_reward (the task's reward \
                 trains the reward head on stop-gradient features only)",
            );
        }
        if let Some(f) = &self.finetune {
            c.at_least("finetune.skill_every_steps", f.skill_every_steps, 1);
            let n = f.skill_regress_states;
            c.size("finetune.skill_regress_states", n, 1, 1 << 20);
        }
        c.0.map_or(Ok(()), Err)
    }
}

#[cfg(test)]
mod validate_tests {
    use super::*;

    #[test]
    fn every_preset_is_valid() {
        for (name, _) in PRESETS {
            Config::preset(name).unwrap().validate().unwrap();
        }
        // 0 frames evaluate only; a reward-free pre-training may train the head on the features.
        let c = "[train]\nnum_train_frames = 0\n[finetune]\nplanner = \"mppi\"";
        Config::from_toml(c).unwrap().validate().unwrap();
        let c = "[agent.model]\nreward_grad = true\n[explore]\nid = \"lbs\"\ntask_reward = false";
        Config::from_toml(c).unwrap().validate().unwrap();
        assert!(ExploreConfig::default().task_reward, "on by default");
        assert!(!FinetuneConfig::default().init_reward);
    }

    #[test]
    fn out_of_range_values_are_named_with_their_range() {
        let cases: &[(&str, &str, &str)] = &[
            (
                "[train]\nbatch_length = 0",
                "train.batch_length = 0",
                "[2, 65536]",
            ),
            (
                "[train]\nbatch_size = 0",
                "train.batch_size = 0",
                "[1, 65536]",
            ),
            (
                "[agent.model.rssm]\nstoch = 0",
                "agent.model.rssm.stoch = 0",
                "[1, 4096]",
            ),
            (
                "[agent.model.encoder]\nmlp_layers = 0",
                "agent.model.encoder.mlp_layers = 0",
                "[1, 64]",
            ),
            (
                "[agent.behavior]\nimag_horizon = 1",
                "agent.behavior.imag_horizon = 1",
                "[2, 65536]",
            ),
            (
                "[agent.model.opt]\nlr = -1.0",
                "agent.model.opt.lr = -1",
                "above 0",
            ),
            (
                "[agent.model.opt]\nlr = nan",
                "agent.model.opt.lr = NaN",
                "finite",
            ),
            (
                "[agent.model.kl]\nbalance = 2.0",
                "agent.model.kl.balance = 2",
                "[0, 1]",
            ),
            (
                "[agent.behavior]\ndiscount = 1.5",
                "agent.behavior.discount = 1.5",
                "(0, 1]",
            ),
            (
                "[agent.behavior.actor_opt]\nbeta2 = 1.0",
                "agent.behavior.actor_opt.beta2 = 1",
                "[0, 1)",
            ),
            (
                "[agent.model.rssm]\ndeter = 1099511627776",
                "agent.model.rssm.deter = 1099511627776",
                "[1, 65536]",
            ),
            (
                "[agent.behavior.actor]\nunits = 70000",
                "agent.behavior.actor.units = 70000",
                "[1, 65536]",
            ),
            (
                "[replay]\ncapacity = 10",
                "replay.capacity = 10",
                "one sequence",
            ),
            (
                "[train]\nnum_train_frames = 0\neval_every_frames = 0",
                "train.num_train_frames = 0",
                "eval_every_frames > 0 (evaluate only)",
            ),
            (
                "[train]\nnum_train_frames = 0\n[explore]\nid = \"lbs\"",
                "train.num_train_frames = 0",
                "never evaluates",
            ),
            (
                "[agent.model]\nreward_grad = true\n[explore]\nid = \"lbs\"",
                "agent.model.reward_grad = true",
                "stop-gradient features only",
            ),
        ];
        for (toml, named, range) in cases {
            let e = Config::from_toml(toml)
                .unwrap()
                .validate()
                .unwrap_err()
                .to_string();
            assert!(e.starts_with(named) && e.contains(range), "{toml}: {e}");
        }
    }
}
