//! Zero-shot MPC (paper §4.1, Figure 6), as a researcher runs it: pre-training records the primal
//! task's reward and fits the reward head to it on stop-gradient features (the reference's
//! `dreamer_pretrain.py` and `dreamer.py`), touching nothing else; the snapshot carries that
//! head; and a fine-tune of 0 frames evaluates the snapshot once with MPPI on it (no values) and
//! trains nothing.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use candle_core::{Device, Tensor};
use reverie::model::{Batch, ObsSpace};
use reverie::plugin::Registry;
use reverie::train::dreamer::Dreamer;
use reverie::train::metrics::read_series;
use reverie::train::{Config, Phase, RunOptions, Trainer};
use reverie_nn::Rng;
use reverie_tests::{build_dir, pretrain_snapshot};

/// A pre-training with `explorer` (LBS at 2 × 32 units when "lbs") of the tiny preset on the
/// point mass, `frames` long (updates from 400), in-process, with or without the task reward.
fn pretraining(explorer: &str, frames: u64, task_reward: bool, dir: &Path) -> Trainer {
    let mut cfg = reverie::protocol::pretrain_config(Config::preset("tiny").unwrap(), explorer);
    let e = cfg.explore.as_mut().unwrap();
    if explorer == "lbs" {
        e.config = "layers = 2\nunits = 32".into();
    }
    e.snapshots.clear();
    e.task_reward = task_reward;
    let t = &mut cfg.train;
    (t.num_train_frames, t.num_seed_frames, t.train_every_frames) = (frames, 400, 5);
    (t.checkpoint_every_frames, t.log_every_updates) = (0, 2);
    (t.batch_size, t.batch_length) = (4, 16);
    cfg.replay.minlen = 16;
    cfg.agent.behavior.imag_horizon = 5;
    // A wide reward (the tiny preset's env with `reward_width = 0.5`), so most batches hold some.
    cfg.env.config += "\nreward_width = 0.5";
    let opts = RunOptions {
        dir: dir.to_path_buf(),
        progress: false,
        device: Device::Cpu,
    };
    Trainer::new(cfg, Registry::discover(vec![build_dir()]).unwrap(), &opts).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn named(v: Vec<(String, Tensor)>) -> HashMap<String, Vec<f32>> {
    v.into_iter().map(|(n, t)| (n, values(&t))).collect()
}

fn mean(v: &[(f64, f64)]) -> f64 {
    v.iter().map(|p| p.1).sum::<f64>() / v.len() as f64
}

/// With `explore.task_reward` (the default) the replay holds the env's reward and the reward
/// head learns it; with it off the replay holds 0. Either way every other network — encoder,
/// RSSM, decoder, actor, critics, the explorer, their optimiser moments — ends bitwise the same
/// from the same seed: the task reward reaches the reward head and nothing else (no gradient
/// into the representation, no input to the explorer or the actor-critic, no change to what the
/// agent does).
#[test]
fn pretraining_fits_the_task_reward_head_and_nothing_else() {
    let root = tempfile::tempdir().unwrap();
    let mut on = pretraining("lbs", 2400, true, &root.path().join("on"));
    on.run().unwrap();
    let mut off = pretraining("lbs", 2400, false, &root.path().join("off"));
    off.run().unwrap();

    let rewards = |t: &Trainer| {
        let raw = t.replay.sample(&mut Rng::new(3), 16, 16).unwrap();
        raw.reward
    };
    let r = rewards(&on);
    assert!(
        r.iter().any(|&x| x > 0.05),
        "no task reward in replay: {r:?}"
    );
    assert!(rewards(&off).iter().all(|&x| x == 0.0));
    let m = root.path().join("on/metrics.jsonl");
    let task = read_series(&m, "episode", "frame", "task_return").unwrap();
    assert_eq!(task.len() as u64, on.st.episodes, "{task:?}");
    // The head's loss falls as it fits the task reward: its squared error, the loss less the
    // unit Gaussian's constant ½·ln 2π (measured: first ten 0.151, last ten 0.038).
    let loss: Vec<(f64, f64)> = read_series(&m, "train", "frame", "reward_loss")
        .unwrap()
        .into_iter()
        .map(|(f, l)| (f, l - 0.5 * (2.0 * std::f64::consts::PI).ln()))
        .collect();
    assert!(loss.len() >= 40, "{loss:?}");
    let (first, last) = (mean(&loss[..10]), mean(&loss[loss.len() - 10..]));
    eprintln!("reward loss less its constant: first ten {first:.4}, last ten {last:.4}");
    assert!(last < 0.5 * first, "reward loss {first} → {last}: {loss:?}");

    let head = |n: &str| n.starts_with("heads.reward.") || n.contains(".heads.reward.");
    let (a, b) = (
        named(on.agent.parameters().unwrap()),
        named(off.agent.parameters().unwrap()),
    );
    assert_eq!(a.len(), b.len());
    let mut differing_heads = 0;
    for (name, w) in &a {
        if head(name) {
            differing_heads += usize::from(w != &b[name]);
        } else {
            assert!(w == &b[name], "{name} differs with the task reward on");
        }
    }
    assert!(differing_heads > 0, "the reward head did not learn");
    let (a, b) = (
        named(on.agent.training_state().unwrap().0),
        named(off.agent.training_state().unwrap().0),
    );
    for (name, w) in a.iter().filter(|(n, _)| !head(n)) {
        assert!(w == &b[name], "optimiser state {name} differs");
    }
    let explorer = |t: &Trainer| match &t.phase {
        Phase::Pretrain(x) => x.save().unwrap(),
        _ => unreachable!(),
    };
    assert_eq!(
        explorer(&on),
        explorer(&off),
        "the explorer's state differs"
    );
    assert_eq!(on.st.step, off.st.step);
}

/// The world-model loss's gradient with two different reward targets: equal on every parameter
/// but the reward head's (which trains on stop-gradient features in pre-training).
#[test]
fn the_reward_loss_has_no_gradient_on_the_representation() {
    let dev = Device::Cpu;
    let cfg = Config::preset("tiny").unwrap().agent;
    assert!(
        !cfg.model.reward_grad,
        "pre-training's grad_heads = [decoder]"
    );
    let space = ObsSpace::State { dim: 4 };
    let agent = Dreamer::new(&cfg, &space, 2, &mut Rng::new(1), &dev).unwrap();
    let (b, t) = (3, 6);
    let mut rng = Rng::new(2);
    let mut first = vec![0f32; b * t];
    first[0] = 1.0;
    let batch = |reward: Tensor, rng: &mut Rng| Batch {
        obs: rng.normal_tensor((b, t, 4), &dev).unwrap(),
        action: rng.uniform_tensor((b, t, 2), -1.0, 1.0, &dev).unwrap(),
        reward,
        is_first: Tensor::from_vec(first.clone(), (b, t), &dev).unwrap(),
        context: None,
    };
    let zeros = Tensor::zeros((b, t), candle_core::DType::F32, &dev).unwrap();
    let task = rng.uniform_tensor((b, t), 0.0, 2.0, &dev).unwrap();
    let grads = |reward: Tensor| {
        let batch = batch(reward, &mut Rng::new(4));
        let (loss, _, _) = agent.wm.loss(&batch, &mut Rng::new(5)).unwrap();
        let g = loss.backward().unwrap();
        agent
            .store
            .vars()
            .iter()
            .filter_map(|(n, v)| Some((n.clone(), values(g.get(v.as_tensor())?))))
            .collect::<HashMap<_, _>>()
    };
    let (a, z) = (grads(task), grads(zeros));
    let mut representation = 0;
    for (name, g) in &a {
        if name.starts_with("heads.reward.") {
            assert!(
                g != &z[name],
                "{name}: the reward head's gradient ignores the reward"
            );
        } else {
            representation += 1;
            assert!(g == &z[name], "{name}: the reward loss has a gradient here");
        }
    }
    assert!(
        representation > 10,
        "{representation} world-model tensors compared"
    );
}

fn reverie(args: &[&str]) -> (bool, String) {
    let out = Command::new(build_dir().join("reverie"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("run reverie");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn tensors(p: &Path) -> HashMap<String, Vec<f32>> {
    candle_core::safetensors::load(p, &Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(n, t)| (n, values(&t)))
        .collect()
}

/// `reverie finetune --from <snapshot> --planner mppi --frames 0 --run <run>` (and `extra`).
fn zero_shot(snap: &Path, run: &Path, extra: &[&str]) -> (bool, String) {
    let mut args = vec![
        "finetune",
        "--quiet",
        "--from",
        snap.to_str().unwrap(),
        "--planner",
        "mppi",
        "--frames",
        "0",
        "--run",
        run.to_str().unwrap(),
        "--set",
        "finetune.planner_config=\"iterations = 2\\nsamples = 16\\nelites = 4\\nhorizon = 3\"",
        "--set",
        "train.num_eval_episodes=2",
    ];
    args.extend(extra);
    reverie(&args)
}

/// A fine-tune of 0 frames is zero-shot MPC: one evaluation at frame 0 with MPPI scoring by the
/// snapshot's reward head (no values), then a checkpoint of that untrained agent; no env step
/// of training, no update. A fresh head plans otherwise. Snapshots whose head did not learn the
/// task's reward are refused.
#[test]
fn a_zero_frame_finetune_plans_zero_shot_on_the_snapshots_reward_head() {
    let root = tempfile::tempdir().unwrap();
    let snap = pretrain_snapshot(&root.path().join("pre"), "lbs", "layers = 2\\nunits = 32");
    let snap_w = tensors(&snap.join("agent.safetensors"));
    let md = reverie::checkpoint::read_metadata(&snap.join("agent.safetensors")).unwrap();
    assert_eq!(md["reward_head"], "task");

    let run = root.path().join("zs");
    let (ok, err) = zero_shot(&snap, &run, &[]);
    assert!(ok, "{err}");
    let m = run.join("metrics.jsonl");
    let eval = read_series(&m, "eval", "frame", "return").unwrap();
    assert!(
        eval.len() == 1 && eval[0].0 == 0.0 && eval[0].1.is_finite(),
        "{eval:?}"
    );
    for (kind, key) in [("train", "model_loss"), ("episode", "length")] {
        let s = read_series(&m, kind, "frame", key).unwrap();
        assert!(s.is_empty(), "{kind}: {s:?}");
    }
    let latest = std::fs::read_to_string(run.join("ckpt/LATEST")).unwrap();
    let ckpt = run.join("ckpt").join(latest.trim());
    let w = tensors(&ckpt.join("agent.safetensors"));
    for (name, v) in &w {
        let copied = ["encoder.", "rssm.", "decoder.", "actor.", "heads.reward."]
            .iter()
            .any(|p| name.starts_with(p));
        if copied {
            assert!(v == &snap_w[name], "{name} is not the snapshot's");
        }
    }
    let st = reverie::checkpoint::read_metadata(&ckpt.join("state.safetensors")).unwrap();
    let st: serde_json::Value = serde_json::from_str(&st["state"]).unwrap();
    assert_eq!(
        (st["step"].as_u64(), st["model_opt_t"].as_u64()),
        (Some(0), Some(0))
    );
    let resolved = std::fs::read_to_string(run.join("config.resolved.toml")).unwrap();
    for line in [
        "planner_value = false",
        "init_reward = true",
        "num_train_frames = 0",
    ] {
        assert!(resolved.contains(line), "{line}: {resolved}");
    }
    let episodes = std::fs::read_dir(run.join("replay")).map_or(0, |d| d.count());
    assert_eq!(episodes, 0, "a zero-frame run stored episodes");

    // The evaluation reads the head: with a fresh one the same planner returns otherwise.
    let fresh = root.path().join("fresh");
    let (ok, err) = zero_shot(&snap, &fresh, &["--set", "finetune.init_reward=false"]);
    assert!(ok, "{err}");
    let e2 = read_series(&fresh.join("metrics.jsonl"), "eval", "frame", "return").unwrap();
    assert!(e2.len() == 1 && e2[0].1 != eval[0].1, "{eval:?} vs {e2:?}");

    // Heads that did not learn the task's reward are refused, naming the fix.
    for (explorer, task_reward, why) in [
        ("lbs", false, "learned no task reward"),
        ("icm", true, "relabelled reward"),
    ] {
        let dir = root.path().join(format!("{explorer}-{task_reward}"));
        // The frame-0 checkpoint of such a pre-training: what its head learned is in its metadata.
        let mut t = pretraining(explorer, 800, task_reward, &dir);
        t.save_checkpoint().unwrap();
        let ckpt = reverie::checkpoint::RunCheckpoints::new(&dir)
            .latest()
            .unwrap();
        let (ok, err) = zero_shot(&ckpt, &root.path().join(format!("zs-{explorer}")), &[]);
        assert!(
            !ok && err.contains(why) && err.contains("finetune.init_reward=false"),
            "{explorer}: {err}"
        );
    }
}
