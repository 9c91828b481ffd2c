//! Pre-training through explorer plugins, as a researcher runs it: reward-free, the env's reward
//! never reaches the agent, a C explorer pre-trains through `reverie pretrain`, and a
//! differentiable explorer reward reaches the actor through `reward_vjp` exactly as it would
//! in-process.

use std::path::Path;
use std::process::Command;

use candle_core::{Device, Tensor, D};
use reverie::behavior::Imagined;
use reverie::checkpoint::read_metadata;
use reverie::model::{ObsSpace, State};
use reverie::plugin::Registry;
use reverie::train::config::ExploreConfig;
use reverie::train::dreamer::{Dreamer, ImaginedReward};
use reverie::train::explore::{resolve, ExplorerHost};
use reverie::train::metrics::read_series;
use reverie::train::{Config, RunOptions, Trainer};
use reverie_nn::Rng;
use reverie_tests::{build_dir, built_library, compile_c, install_c_example, SMALL};

const FEATNORM: &str = "org.reverie.example.c.featnorm";

/// A plugin folder with the NaN-reward C env (`tests/c/env_nan_reward.c`) and its manifest.
fn nan_env_folder(dir: &Path) {
    compile_c(
        "tests/c/env_nan_reward.c",
        &dir.join("libnan_reward_env.so"),
        &[],
    );
    std::fs::write(
        dir.join("libnan_reward_env.plugin.toml"),
        "abi_version = 1\n\n[[plugins]]\nid = \"org.reverie.test.nan_reward_env\"\n\
         kind = \"env\"\nversion = \"0.0.1\"\n",
    )
    .unwrap();
}

/// The `tiny` preset shrunk to a run of `frames` frames (fast in a debug build).
fn small_tiny(frames: u64) -> Config {
    let mut cfg = Config::preset("tiny").unwrap();
    cfg.train.num_train_frames = frames;
    cfg.train.num_seed_frames = frames / 2;
    cfg.train.train_every_frames = 5;
    cfg.train.checkpoint_every_frames = 0;
    cfg.train.log_every_updates = 5;
    cfg.train.batch_size = 4;
    cfg.train.batch_length = 16;
    cfg.replay.minlen = 16;
    cfg.agent.behavior.imag_horizon = 5;
    cfg
}

/// [`small_tiny`] on the NaN-reward env, evaluating often (if it evaluated at all).
fn nan_env_config(frames: u64) -> Config {
    let mut cfg = small_tiny(frames);
    cfg.env.id = "org.reverie.test.nan_reward_env".into();
    cfg.env.config = String::new();
    cfg.train.eval_every_frames = 100;
    cfg
}

fn trainer(cfg: Config, plugins: &Path, run: &Path) -> anyhow::Result<Trainer> {
    let registry = Registry::discover(vec![plugins.to_path_buf(), build_dir()])?;
    let opts = RunOptions {
        dir: run.to_path_buf(),
        progress: false,
        device: Device::Cpu,
    };
    Trainer::new(cfg, registry, &opts)
}

#[test]
fn the_env_reward_never_reaches_the_agent() {
    let plugins = tempfile::tempdir().unwrap();
    nan_env_folder(plugins.path()); // featnorm comes from the workspace build

    // Control: supervised training on this env fails on its first reward, naming it.
    let run = tempfile::tempdir().unwrap();
    let mut t = trainer(nan_env_config(600), plugins.path(), run.path()).unwrap();
    let e = format!("{:#}", t.run().unwrap_err());
    assert!(e.contains("reward") && e.contains("nan_reward_env"), "{e}");

    // A pre-training that records the primal task's reward for its reward head (the default,
    // as the reference's; explore.task_reward) reads it, so it fails on it as well.
    let run = tempfile::tempdir().unwrap();
    let mut cfg = nan_env_config(600);
    cfg.explore = Some(ExploreConfig {
        id: FEATNORM.into(),
        ..Default::default()
    });
    let mut t = trainer(cfg.clone(), plugins.path(), run.path()).unwrap();
    let e = format!("{:#}", t.run().unwrap_err());
    assert!(e.contains("reward") && e.contains("nan_reward_env"), "{e}");

    // Reward-free pre-training (explore.task_reward = false) with a reward-giving explorer (its
    // reward trains the actor-critic) runs to the end: every logged loss is finite and no
    // episode return was recorded. (That the recorded task reward reaches nothing but the
    // reward head is tested in tests/zeroshot.rs: the two settings train the same networks.)
    let run = tempfile::tempdir().unwrap();
    cfg.explore.as_mut().unwrap().task_reward = false;
    let mut t = trainer(cfg, plugins.path(), run.path()).unwrap();
    t.run().unwrap();
    let m = run.path().join("metrics.jsonl");
    for key in [
        "reward_loss",
        "model_loss",
        "actor_loss",
        "imag_reward_raw",
        "featnorm_reward_mean",
    ] {
        let s = read_series(&m, "train", "frame", key).unwrap();
        assert!(s.len() >= 5, "{key}: {} records", s.len());
        assert!(s.iter().all(|p| p.1.is_finite()), "{key}: {s:?}");
    }
    for key in ["return", "task_return"] {
        assert!(read_series(&m, "episode", "frame", key).unwrap().is_empty());
    }
    assert!(read_series(&m, "eval", "frame", "return")
        .unwrap()
        .is_empty());
    // The explorer's reward is what the actor-critic saw: featnorm's r = mean(feat²) > 0.
    let raw = read_series(&m, "train", "frame", "imag_reward_raw").unwrap();
    assert!(raw.iter().all(|p| p.1 > 0.0), "{raw:?}");
}

/// featnorm's reward computed in-process with candle ops on the imagined states' graph.
struct InProcessFeatnorm {
    scale: f64,
}

impl ImaginedReward for InProcessFeatnorm {
    fn reward(&mut self, imag: &Imagined) -> anyhow::Result<Tensor> {
        let per_step: Vec<Tensor> = imag
            .states
            .iter()
            .map(|s| {
                let f = Tensor::cat(&[&s.stoch, &s.deter], D::Minus1)?;
                f.sqr()?.mean(D::Minus1)? * self.scale
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Tensor::stack(&per_step, 0)?)
    }

    fn vjp(&mut self, _: &Imagined, _: &Tensor) -> anyhow::Result<Option<Vec<(Tensor, Tensor)>>> {
        Ok(None)
    }
}

/// The reward's values without its gradient (the reward path cut).
struct Detached(InProcessFeatnorm);

impl ImaginedReward for Detached {
    fn reward(&mut self, imag: &Imagined) -> anyhow::Result<Tensor> {
        Ok(self.0.reward(imag)?.detach())
    }

    fn vjp(&mut self, _: &Imagined, _: &Tensor) -> anyhow::Result<Option<Vec<(Tensor, Tensor)>>> {
        Ok(None)
    }
}

/// The actor's gradients after one behaviour loss with `source`, from identical learners.
fn actor_grads(source: &mut dyn ImaginedReward) -> Vec<(String, Vec<f32>)> {
    let dev = Device::Cpu;
    let mut cfg = Config::preset("tiny").unwrap().agent;
    cfg.behavior.reward_norm.momentum = 0.9;
    cfg.behavior.imag_horizon = 6;
    let space = ObsSpace::State { dim: 4 };
    let mut agent = Dreamer::new(&cfg, &space, 2, &mut Rng::new(11), &dev).unwrap();
    let n = 12;
    let mut rng = Rng::new(5);
    let deter = rng.normal_tensor(&[n, cfg.model.rssm.deter], &dev).unwrap();
    let groups = cfg.model.rssm.stoch;
    let classes = cfg.model.rssm.discrete;
    let onehot: Vec<f32> = (0..n * groups * classes)
        .map(|i| {
            if (i / classes + i / (groups * classes)) % classes == i % classes {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    let start = State {
        stoch: Tensor::from_vec(onehot, (n, groups * classes), &dev).unwrap(),
        deter,
    };
    let (loss, _, _, _) = agent
        .behavior_losses(&start, Some(source), &mut Rng::new(9))
        .unwrap();
    let grads = loss.backward().unwrap();
    agent
        .actor_opt
        .vars()
        .iter()
        .map(|(name, v)| {
            let g = grads
                .get(v.as_tensor())
                .cloned()
                .unwrap_or_else(|| v.as_tensor().zeros_like().unwrap());
            (name.clone(), g.flatten_all().unwrap().to_vec1().unwrap())
        })
        .collect()
}

fn max_rel_diff(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) -> f64 {
    let scale = b
        .iter()
        .flat_map(|(_, g)| g.iter())
        .fold(0f64, |m, &x| m.max(x.abs() as f64));
    a.iter()
        .zip(b)
        .flat_map(|((_, x), (_, y))| x.iter().zip(y))
        .fold(0f64, |m, (&x, &y)| m.max((x - y).abs() as f64))
        / scale
}

#[test]
fn an_explorer_reward_reaches_the_actor_through_its_vjp_as_in_process() {
    let plugins = tempfile::tempdir().unwrap();
    install_c_example("explorer_featnorm", plugins.path());
    let registry = Registry::discover(vec![plugins.path().to_path_buf()]).unwrap();
    let desc = resolve(&registry, FEATNORM).unwrap();
    let cfg = Config::preset("tiny").unwrap().agent;
    let wm_agent = Dreamer::new(
        &cfg,
        &ObsSpace::State { dim: 4 },
        2,
        &mut Rng::new(1),
        &Device::Cpu,
    )
    .unwrap();
    let mut plugin = ExplorerHost::new(desc, "scale = 3.0", &wm_agent.wm, 7, &Device::Cpu).unwrap();

    let through_plugin = actor_grads(&mut plugin);
    let in_process = actor_grads(&mut InProcessFeatnorm { scale: 3.0 });
    let value_path_only = actor_grads(&mut Detached(InProcessFeatnorm { scale: 3.0 }));
    let err = max_rel_diff(&through_plugin, &in_process);
    let reward_path = max_rel_diff(&value_path_only, &in_process);
    eprintln!("plugin vs in-process: {err:.2e}; without the reward path: {reward_path:.2e}");
    assert!(
        err <= 1e-5,
        "actor gradients differ by {err:.2e} (relative)"
    );
    // The comparison can fail: cutting the reward path changes the gradient by far more.
    assert!(reward_path > 1e-3, "{reward_path:.2e}");
}

fn reverie(args: &[&str]) -> std::process::Output {
    Command::new(build_dir().join("reverie"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("run reverie")
}

#[test]
fn a_c_explorer_pretrains_through_the_command_with_snapshots() {
    let plugins = tempfile::tempdir().unwrap();
    let lib = install_c_example("explorer_featnorm", plugins.path());
    let run = tempfile::tempdir().unwrap();
    let dir = run.path().join("p");
    let mut common = vec![
        "--preset",
        "tiny",
        "--env",
        "pointmass",
        "--quiet",
        "--frames",
        "1000",
        "--set",
        "explore.snapshots=[600]",
    ];
    common.extend(SMALL);
    // By library path: the folder needs no registration.
    let mut args = vec!["pretrain", "--explorer", lib.to_str().unwrap(), "--run"];
    args.push(dir.to_str().unwrap());
    args.extend(common);
    let out = reverie(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let snaps: Vec<_> = std::fs::read_dir(dir.join("snapshots"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert_eq!(snaps.len(), 1, "{snaps:?}");
    let frames: u64 = snaps[0].parse().unwrap();
    assert!((600..800).contains(&frames), "snapshot at {frames}");
    let snap = dir.join("snapshots").join(&snaps[0]);
    let md = read_metadata(&snap.join("agent.safetensors")).unwrap();
    assert_eq!(md["explorer"], FEATNORM);
    assert_eq!(md["explorer_version"], "0.1.0");
    let state =
        candle_core::safetensors::load(snap.join("state.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(
        state["explorer_state"].dims(),
        &[16],
        "featnorm saves 16 bytes"
    );

    // A resumed run refuses another explorer and a config change; a library without an
    // explorer is named.
    let resume = |explorer: &str, extra: &[&str]| {
        let mut args = vec!["pretrain", "--explorer", explorer, "--run"];
        args.push(dir.to_str().unwrap());
        args.push("--resume");
        args.extend(extra);
        let out = reverie(&args);
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let err = resume("lbs", &[]);
    assert!(err.contains("was pre-trained with explorer"), "{err}");
    let err = resume(lib.to_str().unwrap(), &["--seed", "3"]);
    assert!(err.contains("train.seed"), "{err}");
    let out = reverie(&[
        "pretrain",
        "--explorer",
        built_library("reverie_planner_actor").to_str().unwrap(),
        "--preset",
        "tiny",
        "--run",
        run.path().join("q").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("holds no explorer"),
        "{err}"
    );
}

/// Each shipped explorer with a config small enough for a debug build.
const SHIPPED: &[(&str, &str)] = &[
    ("random", ""),
    ("lbs", "layers = 2\nunits = 32"),
    ("icm", "hidden = 32"),
    ("p2e", "hidden = 32"),
    (
        "rnd",
        "mlp_layers = 2\nmlp_units = 32\nhead_units = [32]\nrep_dim = 8",
    ),
    ("apt", ""),
    ("diayn", "hidden = 32"),
    ("aps", "hidden = 32"),
    // docs/plugins.md's guide explorer (examples/novelty), as a stranger would write it.
    ("org.example.explorer.novelty", ""),
];

#[test]
fn every_shipped_explorer_pretrains_end_to_end_at_the_tiny_preset() {
    for (name, config) in SHIPPED {
        let run = tempfile::tempdir().unwrap();
        let mut cfg = small_tiny(800);
        cfg.explore = Some(ExploreConfig {
            id: name.to_string(),
            config: config.to_string(),
            ..Default::default()
        });
        let mut t = trainer(cfg, &build_dir(), run.path()).unwrap();
        let actor0 = t.agent.actor_opt.vars()[0].1.as_tensor().copy().unwrap();
        t.run().unwrap_or_else(|e| panic!("{name}: {e:#}"));
        let m = run.path().join("metrics.jsonl");
        let loss = read_series(&m, "train", "frame", "model_loss").unwrap();
        assert!(loss.len() >= 4, "{name}: {} update records", loss.len());
        assert!(loss.iter().all(|p| p.1.is_finite()), "{name}: {loss:?}");
        let actor1 = t.agent.actor_opt.vars()[0].1.as_tensor().copy().unwrap();
        let moved = (actor1 - actor0).unwrap().abs().unwrap().sum_all().unwrap();
        let moved = moved.to_scalar::<f32>().unwrap();
        // Skill explorers set the behaviour heads' context: the actor sees [features, skill].
        let k = t.cfg.agent.behavior.context_dim;
        let want = match *name {
            "diayn" => 50,
            "aps" => 5,
            _ => 0,
        };
        assert_eq!(k, want, "{name}");
        // APS's critic predicts successor features: one output per skill dimension.
        let outputs = t.agent.critic_opt.vars().last().unwrap().1.dims()[0];
        assert_eq!(
            outputs,
            if *name == "aps" { 5 } else { 1 },
            "{name}: critic outputs"
        );
        let feat = t.agent.wm.feat_dim();
        let first = &t.agent.actor_opt.vars()[0];
        assert_eq!(first.1.dims()[0], feat + k, "{name}: {} input", first.0);
        if *name == "random" {
            // World model only: the actor never trains and acts uniformly.
            assert_eq!(t.agent.updates, 0, "random: actor-critic updates ran");
            assert_eq!(moved, 0.0, "random: the actor changed");
        } else {
            assert!(
                t.agent.updates >= 4,
                "{name}: {} AC updates",
                t.agent.updates
            );
            assert!(moved > 0.0, "{name}: the actor did not train");
            let r = read_series(&m, "train", "frame", "imag_reward_raw").unwrap();
            assert!(
                r.iter().all(|p| p.1.is_finite()) && r.iter().any(|p| p.1 != 0.0),
                "{name}: imagined reward {r:?}"
            );
        }
    }
}
