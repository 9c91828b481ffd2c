//! A study matrix (TOML) and its expansion into runs with dependencies.
//!
//! ```toml
//! name = "walker-lbs"
//! preset = "cpu"                       # every run's preset (configs/)
//! domains = ["walker"]                 # tasks default to the domain's four URLB tasks
//! tasks = ["walker_stand", "walker_run"]
//! explorers = ["lbs"]                  # one pre-training per domain × explorer × seed
//! snapshots = [100000]                 # pre-training frames fine-tuned from (the run's frames: the largest)
//! seeds = [1, 2, 3]
//! finetune_frames = 100000
//! set = ["train.eval_every_frames=5000"]    # --set on every run; pretrain_set / finetune_set on one stage
//!
//! [[conditions]]                        # default: one, "snapshot-actor"
//! name = "scratch-actor"
//! from = "scratch"                      # or "snapshot" (every explorer × snapshot)
//! planner = "actor"                     # or dyna_mpc, mppi, a plugin id
//! ```
//!
//! A task that is not one of URLB's twelve is declared in a `[tasks_def.<name>]` table
//! (`env`, `domain`, `set`, and optional reference scores `dreamer` / `expert`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

use super::{domain_env, explorer_short_name, urlb_domain, URLB_TASKS};

/// A study: what to pre-train and fine-tune, over which seeds.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Matrix {
    #[serde(default)]
    pub name: String,
    /// The preset of every run (a name in configs/).
    #[serde(default = "default_preset")]
    pub preset: String,
    /// Observation kind for every run (`pixels` or `state`); absent: the preset's.
    #[serde(default)]
    pub obs: Option<String>,
    /// Domains (walker, quadruped, jaco, pointmass); absent: those of the tasks.
    #[serde(default)]
    pub domains: Vec<String>,
    /// Fine-tuning tasks; absent: every URLB task of the domains.
    #[serde(default)]
    pub tasks: Vec<String>,
    /// Pre-training explorers (short names, ids or library paths).
    #[serde(default)]
    pub explorers: Vec<String>,
    /// Pre-training frames whose snapshots are fine-tuned.
    #[serde(default)]
    pub snapshots: Vec<u64>,
    pub seeds: Vec<u64>,
    #[serde(default = "default_finetune_frames")]
    pub finetune_frames: u64,
    #[serde(default)]
    pub conditions: Vec<Condition>,
    /// `--set` overrides of every run, then of one stage.
    #[serde(default)]
    pub set: Vec<String>,
    #[serde(default)]
    pub pretrain_set: Vec<String>,
    #[serde(default)]
    pub finetune_set: Vec<String>,
    /// Threads per run (`RAYON_NUM_THREADS`); absent: the machine's cores / runs at a time.
    #[serde(default)]
    pub threads: Option<usize>,
    /// Tasks beyond URLB's twelve.
    #[serde(default)]
    pub tasks_def: BTreeMap<String, TaskDef>,
}

fn default_preset() -> String {
    "cpu".into()
}

fn default_finetune_frames() -> u64 {
    100_000
}

/// How a fine-tune starts and acts.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    pub name: String,
    /// `snapshot` (each explorer × snapshot) or `scratch`.
    #[serde(default = "default_from")]
    pub from: String,
    /// `actor` (no planner), `dyna_mpc`, `mppi` or a plugin id.
    #[serde(default = "default_planner")]
    pub planner: String,
    /// Copy the snapshot's actor (absent: the protocol's default, no on Jaco).
    #[serde(default)]
    pub init_actor: Option<bool>,
    #[serde(default)]
    pub init_critic: bool,
    /// `--set` overrides of this condition's runs.
    #[serde(default)]
    pub set: Vec<String>,
}

fn default_from() -> String {
    "snapshot".into()
}

fn default_planner() -> String {
    "actor".into()
}

/// A task that is not one of URLB's twelve.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TaskDef {
    /// The env (a short name or plugin id).
    pub env: String,
    /// Its domain (which pre-training serves it); absent: the env's name.
    #[serde(default)]
    pub domain: Option<String>,
    #[serde(default)]
    pub set: Vec<String>,
    /// Reference returns for normalised scores (Dreamer@2M, URLB's expert), if known.
    #[serde(default)]
    pub dreamer: Option<f64>,
    #[serde(default)]
    pub expert: Option<f64>,
}

/// The two kinds of run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Pretrain,
    Finetune,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Stage::Pretrain => "pretrain",
            Stage::Finetune => "finetune",
        }
    }
}

/// Where a run sits in the matrix: the results table's key columns.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub domain: String,
    /// The fine-tuning task ("" for a pre-training).
    pub task: String,
    /// The explorer ("" from scratch).
    pub explorer: String,
    /// Pre-training frames of the snapshot fine-tuned from (0 from scratch; a pre-training's
    /// own frames).
    pub snapshot: u64,
    /// The condition's name ("" for a pre-training).
    pub condition: String,
    /// `actor` or the planner.
    pub planner: String,
    pub seed: u64,
}

/// One run of the plan: a `reverie pretrain|finetune` invocation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Run {
    /// Unique in the plan; also its folder under `<root>/runs/`.
    pub id: String,
    pub stage: Stage,
    pub cell: Cell,
    /// The subcommand's arguments, without `--run` and the snapshot's path.
    pub args: Vec<String>,
    /// The pre-training run and the snapshot frames a fine-tune starts from.
    pub needs: Option<(String, u64)>,
    /// Env frames the run trains for.
    pub frames: u64,
}

impl Run {
    /// A hash of what the run is (stage, arguments and the snapshot it starts from): a folder
    /// made by another spec is never taken for this run's.
    pub fn spec_hash(&self) -> String {
        let mut text = self.stage.name().to_string();
        if let Some((pre, frames)) = &self.needs {
            text.push_str(&format!("\0{pre}@{frames}"));
        }
        for a in &self.args {
            text.push('\0');
            text.push_str(a);
        }
        format!("{:016x}", fnv1a(text.as_bytes()))
    }
}

/// FNV-1a, 64 bits: a stable hash (std's `DefaultHasher` may change between releases).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The expanded matrix: pre-training runs first, then fine-tuning runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub matrix: Matrix,
    pub runs: Vec<Run>,
}

impl Plan {
    pub fn stage(&self, stage: Stage) -> impl Iterator<Item = &Run> {
        self.runs.iter().filter(move |r| r.stage == stage)
    }

    pub fn get(&self, id: &str) -> Option<&Run> {
        self.runs.iter().find(|r| r.id == id)
    }
}

impl Matrix {
    /// Reads a matrix file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("in the matrix {}", path.display()))
    }

    pub fn parse(text: &str) -> Result<Self> {
        Ok(toml::from_str(text)?)
    }

    /// The conditions, or the default one (snapshot, actor).
    fn conditions(&self) -> Vec<Condition> {
        if !self.conditions.is_empty() {
            return self.conditions.clone();
        }
        vec![Condition {
            name: "snapshot-actor".into(),
            from: default_from(),
            planner: default_planner(),
            init_actor: None,
            init_critic: false,
            set: vec![],
        }]
    }

    /// A task's domain, env and its own overrides.
    fn task(&self, name: &str) -> Result<(String, String, Vec<String>)> {
        if let Some(d) = self.tasks_def.get(name) {
            let domain = d.domain.clone().unwrap_or_else(|| d.env.clone());
            return Ok((domain, d.env.clone(), d.set.clone()));
        }
        match urlb_domain(name) {
            Some(d) => Ok((d.into(), format!("dmc:{name}"), vec![])),
            None => bail!(
                "task `{name}` is not a URLB task (walker_stand, quadruped_jump, \
                 jaco_reach_top_left, ...); declare it in a [tasks_def.{name}] table with its env"
            ),
        }
    }

    /// Expands the matrix into runs: one pre-training per domain × explorer × seed (to the
    /// largest snapshot, snapshots at each), one fine-tune per task × condition × seed (× explorer
    /// × snapshot for snapshot conditions), each fine-tune needing its pre-training.
    pub fn expand(&self) -> Result<Plan> {
        ensure!(
            !self.seeds.is_empty(),
            "`seeds` is empty: list at least one"
        );
        ensure!(self.finetune_frames > 0, "`finetune_frames` must be > 0");
        let conditions = self.conditions();
        let mut names = std::collections::HashSet::new();
        for c in &conditions {
            ensure!(
                c.from == "snapshot" || c.from == "scratch",
                "condition `{}`: from = \"{}\"; expected \"snapshot\" or \"scratch\"",
                c.name,
                c.from
            );
            ensure!(
                !c.name.is_empty()
                    && c.name
                        .chars()
                        .all(|ch| ch.is_ascii_alphanumeric() || "-_".contains(ch)),
                "condition name `{}`: use letters, digits, - and _ (it names run folders)",
                c.name
            );
            ensure!(
                names.insert(&c.name),
                "two conditions are named `{}`",
                c.name
            );
        }
        let tasks: Vec<String> = if self.tasks.is_empty() {
            ensure!(
                !self.domains.is_empty(),
                "neither `tasks` nor `domains` is given: name what to fine-tune on"
            );
            let mut t = Vec::new();
            for d in &self.domains {
                let (_, list) =
                    URLB_TASKS
                        .iter()
                        .find(|(name, _)| name == d)
                        .with_context(|| {
                            format!("domain `{d}` has no URLB tasks; list its tasks in `tasks`")
                        })?;
                t.extend(list.iter().map(|s| s.to_string()));
            }
            t
        } else {
            self.tasks.clone()
        };
        let mut domains: Vec<String> = Vec::new();
        for t in &tasks {
            let (d, _, _) = self.task(t)?;
            if !self.domains.is_empty() && !self.domains.contains(&d) {
                bail!("task `{t}` is of the {d} domain, which `domains` does not list");
            }
            if !domains.contains(&d) {
                domains.push(d);
            }
        }
        let snapshot_conditions = conditions.iter().any(|c| c.from == "snapshot");
        if snapshot_conditions {
            ensure!(
                !self.explorers.is_empty() && !self.snapshots.is_empty(),
                "a snapshot condition needs `explorers` and `snapshots`"
            );
        }
        let mut snapshots = self.snapshots.clone();
        snapshots.sort_unstable();
        snapshots.dedup();
        let pre_frames = snapshots.last().copied().unwrap_or(0);
        let common = |extra: &[String], out: &mut Vec<String>| {
            if let Some(o) = &self.obs {
                out.extend(["--obs".into(), o.clone()]);
            }
            for s in self.set.iter().chain(extra) {
                out.extend(["--set".into(), s.clone()]);
            }
        };
        let mut runs = Vec::new();
        if snapshot_conditions {
            for d in &domains {
                // A domain of URLB pre-trains on its primal task; another on the first task listed.
                let env = match domain_env(d) {
                    Ok(e) => e.to_string(),
                    Err(_) => {
                        let t = tasks.iter().find(|t| self.task(t).is_ok_and(|x| &x.0 == d));
                        self.task(t.expect("a domain comes from a task"))?.1
                    }
                };
                for x in &self.explorers {
                    let short = explorer_short_name(x);
                    for &seed in &self.seeds {
                        let mut args = vec![
                            "--explorer".into(),
                            x.clone(),
                            "--preset".into(),
                            self.preset.clone(),
                            "--env".into(),
                            env.clone(),
                            "--frames".into(),
                            pre_frames.to_string(),
                            "--seed".into(),
                            seed.to_string(),
                            "--set".into(),
                            format!("explore.snapshots={snapshots:?}"),
                        ];
                        common(&self.pretrain_set, &mut args);
                        runs.push(Run {
                            id: format!("pretrain/{d}-{short}-s{seed}"),
                            stage: Stage::Pretrain,
                            cell: Cell {
                                domain: d.clone(),
                                explorer: x.clone(),
                                snapshot: pre_frames,
                                planner: "actor".into(),
                                seed,
                                ..Default::default()
                            },
                            args,
                            needs: None,
                            frames: pre_frames,
                        });
                    }
                }
            }
        }
        for t in &tasks {
            let (d, env, task_set) = self.task(t)?;
            for c in &conditions {
                let sources: Vec<(Option<&String>, u64)> = if c.from == "scratch" {
                    vec![(None, 0)]
                } else {
                    self.explorers
                        .iter()
                        .flat_map(|x| snapshots.iter().map(move |&s| (Some(x), s)))
                        .collect()
                };
                for (x, snap) in sources {
                    for &seed in &self.seeds {
                        let mut args = vec!["--env".into(), env.clone()];
                        if x.is_none() {
                            args.extend(["--preset".into(), self.preset.clone()]);
                        }
                        args.extend([
                            "--frames".into(),
                            self.finetune_frames.to_string(),
                            "--seed".into(),
                            seed.to_string(),
                        ]);
                        if c.planner != "actor" {
                            args.extend(["--planner".into(), c.planner.clone()]);
                        }
                        match c.init_actor {
                            Some(true) => args.push("--init-actor".into()),
                            Some(false) => args.push("--no-init-actor".into()),
                            None => {}
                        }
                        if c.init_critic {
                            args.push("--init-critic".into());
                        }
                        let mut extra = self.finetune_set.clone();
                        extra.extend(task_set.iter().cloned());
                        extra.extend(c.set.iter().cloned());
                        common(&extra, &mut args);
                        let (id, needs, explorer) = match x {
                            Some(x) => {
                                let short = explorer_short_name(x);
                                (
                                    format!("finetune/{t}-{short}@{snap}-{}-s{seed}", c.name),
                                    Some((format!("pretrain/{d}-{short}-s{seed}"), snap)),
                                    x.clone(),
                                )
                            }
                            None => (
                                format!("finetune/{t}-{}-s{seed}", c.name),
                                None,
                                String::new(),
                            ),
                        };
                        runs.push(Run {
                            id,
                            stage: Stage::Finetune,
                            cell: Cell {
                                domain: d.clone(),
                                task: t.clone(),
                                explorer,
                                snapshot: snap,
                                condition: c.name.clone(),
                                planner: c.planner.clone(),
                                seed,
                            },
                            args,
                            needs,
                            frames: self.finetune_frames,
                        });
                    }
                }
            }
        }
        let mut ids = std::collections::HashSet::new();
        for r in &runs {
            ensure!(
                ids.insert(&r.id),
                "two runs of the matrix would share the folder {} (a condition listed twice?)",
                r.id
            );
        }
        Ok(Plan {
            matrix: self.clone(),
            runs,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STUDY: &str = r#"
        preset = "cpu"
        tasks = ["walker_stand", "walker_run"]
        explorers = ["lbs"]
        snapshots = [20000, 10000]
        seeds = [1, 2, 3]
        finetune_frames = 20000
        set = ["train.eval_every_frames=5000"]
        [[conditions]]
        name = "scratch-actor"
        from = "scratch"
        [[conditions]]
        name = "snapshot-actor"
        [[conditions]]
        name = "snapshot-dyna"
        planner = "dyna_mpc"
    "#;

    #[test]
    fn a_study_expands_into_pretrainings_that_serve_every_task_of_their_domain() {
        let plan = Matrix::parse(STUDY).unwrap().expand().unwrap();
        let pre: Vec<&Run> = plan.stage(Stage::Pretrain).collect();
        let ft: Vec<&Run> = plan.stage(Stage::Finetune).collect();
        // One pre-training per seed (one domain, one explorer) to the largest snapshot.
        assert_eq!(pre.len(), 3);
        assert!(pre.iter().all(|r| r.frames == 20_000 && r.needs.is_none()));
        assert_eq!(pre[0].id, "pretrain/walker-lbs-s1");
        assert!(pre[0]
            .args
            .windows(2)
            .any(|w| w == ["--set", "explore.snapshots=[10000, 20000]"]));
        assert!(pre[0]
            .args
            .windows(2)
            .any(|w| w == ["--env", "dmc:walker_stand"]));
        // 2 tasks × (scratch + 2 snapshots × 2 snapshot conditions) × 3 seeds.
        assert_eq!(ft.len(), 2 * (1 + 2 * 2) * 3);
        let r = plan
            .get("finetune/walker_run-lbs@10000-snapshot-dyna-s2")
            .unwrap();
        assert_eq!(r.needs, Some(("pretrain/walker-lbs-s2".into(), 10_000)));
        assert!(r.args.windows(2).any(|w| w == ["--planner", "dyna_mpc"]));
        assert!(r.args.windows(2).any(|w| w == ["--env", "dmc:walker_run"]));
        assert!(
            !r.args.contains(&"--preset".to_string()),
            "a snapshot brings its config"
        );
        let s = plan.get("finetune/walker_stand-scratch-actor-s3").unwrap();
        assert_eq!(s.needs, None);
        assert!(s.args.windows(2).any(|w| w == ["--preset", "cpu"]));
        assert!(!s.args.contains(&"--planner".to_string()));
        // Every fine-tune's pre-training is in the plan; specs differ run to run.
        for r in &ft {
            if let Some((p, _)) = &r.needs {
                assert!(plan.get(p).is_some_and(|p| p.stage == Stage::Pretrain));
            }
        }
        let hashes: std::collections::HashSet<_> = plan.runs.iter().map(Run::spec_hash).collect();
        assert_eq!(hashes.len(), plan.runs.len());
    }

    #[test]
    fn the_paper_matrix_is_one_file() {
        let m = Matrix::parse(
            r#"
            preset = "urlb-pixels"
            domains = ["walker", "quadruped", "jaco"]
            explorers = ["random", "icm", "rnd", "p2e", "lbs", "apt", "diayn", "aps"]
            snapshots = [100000, 500000, 1000000, 2000000]
            seeds = [1, 2, 3]
            [[conditions]]
            name = "actor"
            [[conditions]]
            name = "plan"
            planner = "dyna_mpc"
        "#,
        )
        .unwrap();
        let plan = m.expand().unwrap();
        assert_eq!(plan.stage(Stage::Pretrain).count(), 3 * 8 * 3);
        assert_eq!(plan.stage(Stage::Finetune).count(), 12 * 2 * 8 * 4 * 3);
    }

    #[test]
    fn bad_matrices_are_refused_by_name() {
        let err = |text: &str| {
            format!(
                "{:#}",
                Matrix::parse(text).and_then(|m| m.expand()).unwrap_err()
            )
        };
        assert!(err("seeds = [1]\ntasks = [\"cheetah_run\"]").contains("[tasks_def.cheetah_run]"));
        assert!(err("seeds = []\ntasks = [\"walker_run\"]").contains("`seeds` is empty"));
        assert!(err("seeds = [1]\ntasks = [\"walker_run\"]").contains("needs `explorers`"));
        assert!(err("seeds = [1]\nsnapshot = [1]").contains("unknown field `snapshot`"));
        assert!(err(
            "seeds = [1]\ndomains = [\"walker\"]\ntasks = [\"jaco_reach_top_left\"]\n\
                     [[conditions]]\nname = \"a\"\nfrom = \"scratch\""
        )
        .contains("jaco domain"));
        assert!(err("seeds = [1]\ntasks = [\"walker_run\"]\n[[conditions]]\nname = \"a\"\nfrom = \"nowhere\"")
            .contains("expected \"snapshot\" or \"scratch\""));
        assert!(err("seeds = [1]\ntasks = [\"walker_run\"]\n[[conditions]]\nname = \"a\"\nfrom = \"scratch\"\n\
                     [[conditions]]\nname = \"a\"\nfrom = \"scratch\"")
            .contains("two conditions are named `a`"));
    }

    #[test]
    fn declared_tasks_pretrain_on_their_env() {
        let plan = Matrix::parse(
            r#"
            preset = "tiny"
            tasks = ["near", "wide"]
            explorers = ["lbs"]
            snapshots = [600]
            seeds = [1]
            [tasks_def.near]
            env = "pointmass"
            [tasks_def.wide]
            env = "pointmass"
            set = ['env.config="reward_width = 0.2"']
        "#,
        )
        .unwrap()
        .expand()
        .unwrap();
        let pre: Vec<&Run> = plan.stage(Stage::Pretrain).collect();
        assert_eq!(pre.len(), 1, "both tasks are of the pointmass domain");
        assert!(pre[0].args.windows(2).any(|w| w == ["--env", "pointmass"]));
        let wide = plan.get("finetune/wide-lbs@600-snapshot-actor-s1").unwrap();
        assert!(wide.args.iter().any(|a| a.contains("reward_width")));
    }
}
