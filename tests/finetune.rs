//! Fine-tuning from a pre-training snapshot, as a researcher runs it: `reverie pretrain` writes a
//! snapshot, `reverie finetune --from` copies its encoder, RSSM, decoder and actor into a fresh
//! learner (a fresh reward head, optimisers and replay) and trains on the task's reward with no
//! random seed phase; snapshots that do not fit are refused before anything starts.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::Device;
use reverie::plugin::Registry;
use reverie::train::config::FinetuneConfig;
use reverie::train::metrics::read_series;
use reverie::train::{Config, RunOptions, Trainer};
use reverie_tests::{build_dir, pretrain_snapshot, SMALL};

/// The shared fast settings, quiet, with metrics every 5 updates.
fn small() -> Vec<&'static str> {
    let mut v = vec!["--quiet", "--set", "train.log_every_updates=5"];
    v.extend(SMALL);
    v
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

/// An LBS pre-training run of 800 frames on the point mass (updates from 400) with a snapshot
/// at 600.
fn snapshot(root: &Path) -> PathBuf {
    explorer_snapshot(root, "lbs", "layers = 2\\nunits = 32")
}

/// [`snapshot`] with another explorer and its config (TOML, newlines escaped).
fn explorer_snapshot(root: &Path, explorer: &str, config: &str) -> PathBuf {
    pretrain_snapshot(&root.join(format!("pre-{explorer}")), explorer, config)
}

fn finetune(snap: Option<&Path>, run: &Path, extra: &[&str]) -> (bool, String) {
    let mut args = vec![
        "finetune",
        "--frames",
        "1200",
        "--run",
        run.to_str().unwrap(),
    ];
    if !extra.contains(&"--env") && !extra.contains(&"--task") {
        args.extend(["--env", "pointmass"]);
    }
    if let Some(s) = snap {
        args.extend(["--from", s.to_str().unwrap()]);
    } else {
        args.extend(["--preset", "tiny"]);
    }
    args.extend([
        "--set",
        "train.eval_every_frames=600",
        "--set",
        "train.num_eval_episodes=2",
    ]);
    args.extend(small());
    args.extend(extra);
    reverie(&args)
}

fn tensors(p: &Path) -> std::collections::HashMap<String, candle_core::Tensor> {
    candle_core::safetensors::load(p, &Device::Cpu).unwrap()
}

fn same(a: &candle_core::Tensor, b: &candle_core::Tensor) -> bool {
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    a == b
}

#[test]
fn finetuning_copies_the_snapshot_and_trains_on_the_task() {
    let root = tempfile::tempdir().unwrap();
    let snap = snapshot(root.path());
    let snap_w = tensors(&snap.join("agent.safetensors"));

    // What the learner starts from: the snapshot's encoder, RSSM, decoder and actor; a fresh
    // reward head and critic.
    let md = reverie::checkpoint::read_metadata(&snap.join("agent.safetensors")).unwrap();
    let mut cfg: Config = serde_json::from_str(&md["config"]).unwrap();
    cfg.explore = None;
    cfg.finetune = Some(FinetuneConfig {
        from: snap.display().to_string(),
        ..Default::default()
    });
    let opts = RunOptions {
        dir: root.path().join("inproc"),
        progress: false,
        device: Device::Cpu,
    };
    let t = Trainer::new(cfg, Registry::discover(vec![build_dir()]).unwrap(), &opts).unwrap();
    let start: std::collections::HashMap<_, _> =
        t.agent.parameters().unwrap().into_iter().collect();
    for (name, w) in &start {
        let copied = ["encoder.", "rssm.", "decoder.", "actor."]
            .iter()
            .any(|m| name.starts_with(m));
        assert_eq!(same(w, &snap_w[name]), copied, "{name}: copied = {copied}");
    }

    // Through the command: it runs to the end with evaluations and no update in the first
    // 400 frames, which the copied actor collected.
    let run = root.path().join("ft");
    let (ok, err) = finetune(Some(&snap), &run, &[]);
    assert!(ok, "{err}");
    let m = run.join("metrics.jsonl");
    let eval = read_series(&m, "eval", "frame", "return").unwrap();
    assert!(
        eval.len() >= 2 && eval.iter().all(|p| p.1.is_finite()),
        "{eval:?}"
    );
    assert!(
        eval.last().unwrap().0 >= 1200.0,
        "a final evaluation at the end: {eval:?}"
    );
    let updates = read_series(&m, "train", "frame", "model_loss").unwrap();
    assert!(updates.len() >= 4 && updates[0].0 >= 400.0, "{updates:?}");
    // No random seed phase: the first episode's actions are not the supervised run's
    // uniform draws from the same seed.
    let sup = root.path().join("sup");
    let (ok, err) = reverie(&[
        "train",
        "--preset",
        "tiny",
        "--env",
        "pointmass",
        "--frames",
        "200",
        "--run",
        sup.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(ok, "{err}");
    let first_episode = |d: &Path| std::fs::read(d.join("replay/ep_00000000.bin")).unwrap();
    assert_ne!(first_episode(&run), first_episode(&sup));

    // From scratch (the paper's Dreamer@100k protocol) runs too.
    let (ok, err) = finetune(None, &root.path().join("scratch"), &[]);
    assert!(ok, "{err}");
}

/// The `TrainState` of a run's latest checkpoint (JSON).
fn train_state(run: &Path) -> serde_json::Value {
    let latest = std::fs::read_to_string(run.join("ckpt/LATEST")).unwrap();
    let state = run
        .join("ckpt")
        .join(latest.trim())
        .join("state.safetensors");
    let md = reverie::checkpoint::read_metadata(&state).unwrap();
    serde_json::from_str(&md["state"]).unwrap()
}

#[test]
fn skill_agents_choose_their_task_skill_then_learn_and_plan_with_it() {
    let root = tempfile::tempdir().unwrap();
    let env = Registry::discover(vec![build_dir()])
        .unwrap()
        .env("org.reverie.env.pointmass", "")
        .unwrap();
    let (state_dim, action_dim) = (
        env.spec().state_dim as usize,
        env.spec().action_dim as usize,
    );
    for (explorer, config, k) in [
        ("diayn", "skill_dim = 4\\nhidden = 32", 4),
        ("aps", "hidden = 32", 5),
    ] {
        let snap = explorer_snapshot(root.path(), explorer, config);
        let run = root.path().join(format!("ft-{explorer}"));
        let extra = [
            "--planner",
            "dyna_mpc",
            "--set",
            "finetune.planner_config=\"iterations = 2\\nsamples = 16\\nelites = 4\"",
            "--set",
            "finetune.mpc_from_frames=600",
            "--set",
            "finetune.skill_regress_states=64",
        ];
        let (ok, err) = finetune(Some(&snap), &run, &extra);
        assert!(ok, "{explorer}: {err}");
        // The chosen skill: DIAYN's one-hot, APS's unit direction.
        let st = train_state(&run);
        let skill: Vec<f32> = serde_json::from_value(st["skill"].clone()).unwrap();
        assert_eq!(skill.len(), k, "{explorer}: {skill:?}");
        if explorer == "diayn" {
            assert_eq!(skill.iter().filter(|&&v| v == 1.0).count(), 1, "{skill:?}");
            assert_eq!(
                skill.iter().filter(|&&v| v == 0.0).count(),
                k - 1,
                "{skill:?}"
            );
        } else {
            let norm = skill.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "{skill:?}");
        }
        // Chosen at agent step 225 (frame 450: past the 400 collection frames, at a multiple of
        // 50 / action repeat 2); the actor-critic trains only from then on.
        let grads = read_series(
            &run.join("metrics.jsonl"),
            "train",
            "frame",
            "actor_grad_norm",
        )
        .unwrap();
        assert!(grads.iter().any(|p| p.0 < 450.0), "{grads:?}");
        for (frame, g) in &grads {
            assert_eq!(
                *frame < 450.0,
                *g == 0.0,
                "{explorer}: frame {frame}: {grads:?}"
            );
        }
        // The replayed contexts: random skills, changing every 50 steps, until step 225; the
        // chosen skill from then on.
        let spec = reverie::replay::ReplaySpec {
            pixels: (0, 0, 0),
            state_dim,
            action_dim,
            context_dim: k,
        };
        let replay = reverie::replay::Replay::open(&run.join("replay"), spec, 10_000, 1).unwrap();
        let mut step = 0;
        let mut before = std::collections::BTreeSet::new();
        for i in 0..replay.num_episodes() {
            let ep = replay.read_episode(i).unwrap();
            // Observation 0 of an episode holds the context it starts with; j > 0 the one its
            // action was chosen with.
            for (j, c) in ep.context.chunks_exact(k).enumerate().skip(1) {
                let s = step + j - 1;
                if s >= 225 {
                    assert_eq!(c, &skill[..], "{explorer}: step {s}");
                } else {
                    before.insert(format!("{c:?}"));
                }
            }
            step += ep.len() - 1;
        }
        assert!(before.len() > 1, "{explorer}: {before:?}");
        // Resumed, the run keeps its skill and explorer (restored from its own checkpoint).
        let (ok, err) = reverie(&[
            "finetune",
            "--from",
            snap.to_str().unwrap(),
            "--run",
            run.to_str().unwrap(),
            "--resume",
            "--frames",
            "1400",
            "--quiet",
        ]);
        assert!(ok, "{explorer}: {err}");
        let again: Vec<f32> = serde_json::from_value(train_state(&run)["skill"].clone()).unwrap();
        assert_eq!(again, skill, "{explorer}");
    }
}

#[test]
fn snapshots_that_do_not_fit_are_refused_before_anything_starts() {
    let root = tempfile::tempdir().unwrap();
    let snap = snapshot(root.path());
    let cases: &[(&[&str], &str)] = &[
        (
            &["--set", "agent.model.rssm.deter=32"],
            "agent.model.rssm.deter = 32",
        ),
        (
            &[
                "--obs",
                "pixels",
                "--set",
                "env.config=\"image_size = 64\\nstate = false\\naction_repeat = 2\\nmax_steps = 100\"",
            ],
            "observes",
        ),
        (&["--env", "dmc:walker_run"], "pre-trained on the"),
        (
            &["--task", "walker_run"],
            "--task walker_run names a DMC task, but the snapshot was pre-trained on the env plugin \
             org.reverie.env.pointmass; fine-tune on that env with --env org.reverie.env.pointmass",
        ),
    ];
    for (i, (extra, want)) in cases.iter().enumerate() {
        let run = root.path().join(format!("bad{i}"));
        let (ok, err) = finetune(Some(&snap), &run, extra);
        assert!(!ok && err.contains(want), "{extra:?}: {err}");
        assert!(
            !run.join("ckpt").exists() && !run.join("replay/ep_00000000.bin").exists(),
            "{extra:?}: the refused run wrote data"
        );
    }
    let (ok, err) = finetune(
        Some(&root.path().join("nothing")),
        &root.path().join("x"),
        &[],
    );
    assert!(!ok && err.contains("reading the snapshot"), "{err}");
}

#[test]
fn each_planner_acts_from_mpc_frames_and_in_evaluation() {
    let root = tempfile::tempdir().unwrap();
    let snap = snapshot(root.path());
    for (planner, config) in [
        ("dyna_mpc", "iterations = 2\\nsamples = 16\\nelites = 4"),
        (
            "mppi",
            "iterations = 2\\nsamples = 16\\nelites = 4\\nhorizon = 3",
        ),
        ("actor", ""),
    ] {
        let run = root.path().join(planner);
        let config = format!("finetune.planner_config=\"{config}\"");
        let (ok, err) = finetune(
            Some(&snap),
            &run,
            &[
                "--planner",
                planner,
                "--set",
                &config,
                "--set",
                "finetune.mpc_from_frames=600",
            ],
        );
        assert!(ok, "{planner}: {err}");
        let eval = read_series(&run.join("metrics.jsonl"), "eval", "frame", "return").unwrap();
        assert!(
            eval.len() >= 2 && eval.iter().all(|p| p.1.is_finite()),
            "{planner}: {eval:?}"
        );
        let resolved = std::fs::read_to_string(run.join("config.resolved.toml")).unwrap();
        let value = planner != "mppi";
        assert!(
            resolved.contains(&format!("planner_value = {value}")),
            "{planner}: {resolved}"
        );
    }
    // The planner really acts: one that plans NaN stops the run, named.
    let plugins = root.path().join("plugins");
    std::fs::create_dir_all(&plugins).unwrap();
    std::fs::copy(
        reverie_tests::built_library("reverie_test_faulty"),
        plugins.join("libfaulty.so"),
    )
    .unwrap();
    std::fs::write(
        plugins.join("libfaulty.plugin.toml"),
        "abi_version = 1\n[[plugins]]\nid = \"org.reverie.test.panicky\"\nkind = \"explorer\"\n\
         version = \"0.0.1\"\n[[plugins]]\nid = \"org.reverie.test.nan\"\nkind = \"explorer\"\n\
         version = \"0.0.1\"\n[[plugins]]\nid = \"org.reverie.test.nan_planner\"\n\
         kind = \"planner\"\nversion = \"0.0.1\"\n",
    )
    .unwrap();
    let (ok, err) = finetune(
        Some(&snap),
        &root.path().join("nan"),
        &[
            "--planner",
            "org.reverie.test.nan_planner",
            "--plugin-path",
            plugins.to_str().unwrap(),
        ],
    );
    assert!(!ok && err.contains("org.reverie.test.nan_planner"), "{err}");
    // An unknown planner is named before anything runs.
    let (ok, err) = finetune(
        Some(&snap),
        &root.path().join("none"),
        &["--planner", "nope"],
    );
    assert!(!ok && err.contains("org.reverie.planner.nope"), "{err}");
}
