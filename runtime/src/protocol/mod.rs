//! The paper's protocol (URLB, reference notes §1.4–§1.5, §4.2), for the CLI and library callers
//! alike: the pre-training env of each domain, the explorers' behaviour settings, the snapshot
//! frames, what a fine-tune copies and how it trains; and the runner that executes a matrix of
//! such runs (domains × tasks × explorers × snapshots × seeds) on this machine or on Slurm,
//! with the paper's normalised scores and analyses over its results table.
//!
//! ```text
//! matrix.toml ──expand──▶ Plan (pre-training runs, fine-tuning runs, their dependencies)
//!      plan ──run/slurm──▶ <root>/runs/<id>/ (each a `reverie pretrain|finetune` run folder)
//!                          <root>/results.csv (a row per finished run, appended under a lock)
//!   results ──report───▶ normalised scores (mean ± std, IQM with bootstrap CIs), PNG figures
//! ```

pub mod analysis;
pub mod estimate;
pub mod matrix;
pub mod report;
pub mod results;
pub mod runner;
pub mod scores;
pub mod slurm;

use anyhow::{bail, Result};

use crate::train::config::{ExploreConfig, FinetuneConfig};
use crate::train::Config;

/// The reference's snapshot frames.
pub const SNAPSHOTS: [u64; 4] = [100_000, 500_000, 1_000_000, 2_000_000];

/// The URLB domains and their tasks (the dmc env's task names).
pub const URLB_TASKS: [(&str, [&str; 4]); 3] = [
    (
        "walker",
        ["walker_stand", "walker_walk", "walker_run", "walker_flip"],
    ),
    (
        "quadruped",
        [
            "quadruped_stand",
            "quadruped_walk",
            "quadruped_run",
            "quadruped_jump",
        ],
    ),
    (
        "jaco",
        [
            "jaco_reach_top_left",
            "jaco_reach_top_right",
            "jaco_reach_bottom_left",
            "jaco_reach_bottom_right",
        ],
    ),
];

/// The reference's pre-training env of each domain (its primal task).
pub fn domain_env(domain: &str) -> Result<&'static str> {
    Ok(match domain {
        "walker" => "dmc:walker_stand",
        "quadruped" => "dmc:quadruped_walk",
        "pointmass" => "pointmass",
        "jaco" => "dmc:jaco_reach_top_left",
        _ => bail!("domain `{domain}`: expected walker, quadruped, jaco or pointmass"),
    })
}

/// The URLB domain of a task (`walker_run` → `walker`), if it is one of the twelve.
pub fn urlb_domain(task: &str) -> Option<&'static str> {
    URLB_TASKS
        .iter()
        .find(|(_, tasks)| tasks.contains(&task))
        .map(|(d, _)| *d)
}

/// The reference's behaviour settings per explorer (reward-normaliser momentum, actor entropy
/// scale; reference notes §1.5); a stranger's explorer gets the common exploration setting
/// (0.95, 0).
pub fn explorer_behavior(explorer: &str) -> (f64, f64) {
    match explorer_short_name(explorer) {
        "random" => (1.0, 1e-4),
        "rnd" | "aps" => (1.0, 0.0),
        "diayn" => (0.95, 0.1),
        _ => (0.95, 0.0),
    }
}

/// `org.reverie.explorer.lbs`, `lbs` and `path/libreverie_explorer_lbs.so` → `lbs`.
pub fn explorer_short_name(explorer: &str) -> &str {
    let last = explorer.rsplit('/').next().unwrap_or(explorer);
    let stem = last.strip_suffix(".so").unwrap_or(last);
    let stem = stem.rsplit('.').next().unwrap_or(stem);
    stem.trim_start_matches("libreverie_explorer_")
}

/// Whether fine-tuning copies the snapshot's actor: yes, unless told not to, or on Jaco unless
/// told to (the paper found the pre-trained actor harmful on Jaco's sparse reach tasks: its
/// exploration goal can lie far from the target; reference notes, protocol).
pub fn copies_actor(env_id: &str, init_actor: Option<bool>) -> bool {
    init_actor.unwrap_or(!env_id.starts_with("dmc:jaco_"))
}

/// Makes `cfg` a pre-training run with `explorer`: snapshots at [`SNAPSHOTS`] unless the config
/// has its own `[explore]`, and the explorer's behaviour settings.
pub fn pretrain_config(mut cfg: Config, explorer: &str) -> Config {
    let explore = cfg.explore.get_or_insert_with(|| ExploreConfig {
        snapshots: SNAPSHOTS.to_vec(),
        ..Default::default()
    });
    explore.id = explorer.to_string();
    let (momentum, actor_ent) = explorer_behavior(explorer);
    cfg.agent.behavior.reward_norm.momentum = momentum;
    cfg.agent.behavior.actor_ent = actor_ent;
    cfg
}

/// How a fine-tune starts and acts.
#[derive(Debug, Clone, Default)]
pub struct Finetune {
    /// The snapshot folder ("" from scratch).
    pub from: String,
    /// Copy the snapshot's actor (`None`: [`copies_actor`]'s default).
    pub init_actor: Option<bool>,
    /// Copy the snapshot's critic and slow critic too.
    pub init_critic: bool,
    /// A planner plugin (`dyna_mpc`, `mppi`, an id), or "" for the actor.
    pub planner: String,
}

/// Makes `cfg` (the snapshot's config, or a preset's from scratch) a fine-tuning run of the
/// reference's protocol: 100k frames, the actor collects the first 4k without updates, an update
/// per 10 frames, 10 eval episodes every 10k; the reward head on the features' gradient
/// (grad_heads [decoder, reward]), reward normaliser off, entropy scale 1e-4; `mppi` plans
/// without values from the snapshot's reward head (zero-shot MPC at frame 0). Skill agents
/// (DIAYN, APS; reference notes §8) keep the reward head on stopped features (Q9) and APS its
/// entropy scale 0 (Q8).
pub fn finetune_config(mut cfg: Config, f: &Finetune) -> Config {
    cfg.explore = None;
    cfg.finetune = Some(FinetuneConfig {
        from: f.from.clone(),
        init_actor: copies_actor(&cfg.env.id, f.init_actor),
        init_critic: f.init_critic,
        // MPPI plans on the reward head alone, the snapshot's from frame 0 (the zero-shot
        // setting, paper §4.1: its frame-0 evaluation is zero-shot MPC).
        planner_value: f.planner != "mppi",
        init_reward: f.planner == "mppi" && !f.from.is_empty(),
        planner: f.planner.clone(),
        ..Default::default()
    });
    let t = &mut cfg.train;
    (t.num_train_frames, t.num_seed_frames, t.train_every_frames) = (100_000, 4000, 10);
    (t.eval_every_frames, t.num_eval_episodes) = (10_000, 10);
    let b = &mut cfg.agent.behavior;
    cfg.agent.model.reward_grad = b.context_dim == 0;
    b.reward_norm.momentum = 1.0;
    b.actor_ent = if b.successor_features { 0.0 } else { 1e-4 };
    cfg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn protocol_numbers() {
        assert_eq!(domain_env("jaco").unwrap(), "dmc:jaco_reach_top_left");
        assert!(domain_env("cheetah").is_err());
        assert_eq!(urlb_domain("quadruped_jump"), Some("quadruped"));
        assert_eq!(urlb_domain("pointmass"), None);
        for e in [
            "lbs",
            "org.reverie.explorer.lbs",
            "target/release/libreverie_explorer_lbs.so",
        ] {
            assert_eq!(explorer_short_name(e), "lbs", "{e}");
        }
        assert_eq!(explorer_behavior("org.reverie.explorer.diayn"), (0.95, 0.1));
        assert_eq!(explorer_behavior("./libmine.so"), (0.95, 0.0));
        assert!(copies_actor("dmc:walker_run", None));
        assert!(!copies_actor("dmc:jaco_reach_top_left", None));
        assert!(copies_actor("dmc:jaco_reach_top_left", Some(true)));
        assert!(!copies_actor("dmc:walker_run", Some(false)));
    }

    #[test]
    fn a_finetune_follows_the_reference_protocol() {
        let pre = pretrain_config(Config::preset("tiny").unwrap(), "rnd");
        assert_eq!(pre.explore.as_ref().unwrap().snapshots, SNAPSHOTS);
        assert_eq!(pre.agent.behavior.reward_norm.momentum, 1.0);
        let f = finetune_config(
            pre,
            &Finetune {
                planner: "mppi".into(),
                ..Default::default()
            },
        );
        assert!(f.explore.is_none());
        let ft = f.finetune.as_ref().unwrap();
        assert!(!ft.planner_value && ft.init_actor && !ft.init_critic);
        // From scratch there is no reward head to copy.
        assert!(!ft.init_reward);
        assert_eq!(
            (f.train.num_train_frames, f.train.num_seed_frames),
            (100_000, 4000)
        );
        assert_eq!(f.agent.behavior.actor_ent, 1e-4);
        assert!(f.agent.model.reward_grad);
    }
}
