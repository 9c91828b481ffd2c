//! The step API (`reverie::Agent`) on checkpoints trained by the `reverie` binary, as a host
//! application uses it: it acts as the learner does, its state moves between agents, its slots
//! are independent, the budget bounds planning time, and bad input is refused by name.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use candle_core::{Device, Tensor};
use reverie::model::ObsSpace;
use reverie::plugin::{EnvObs, Registry};
use reverie::train::dreamer::Dreamer;
use reverie::train::obs::obs_tensor;
use reverie::train::Config;
use reverie::{Agent, AgentErrorKind, AgentOptions, AgentState, Observation};
use reverie_nn::Rng;
use reverie_tests::{build_dir, skill_agent, train_tiny, workspace};

/// One tiny checkpoint per preset for the whole test binary.
fn checkpoint(preset: &'static str) -> PathBuf {
    static STATES: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    static PIXELS: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let cell = if preset == "tiny" { &STATES } else { &PIXELS };
    cell.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let file = train_tiny(&dir.path().join("run"), preset);
        (dir, file)
    })
    .1
    .clone()
}

fn options(planner: &str) -> AgentOptions {
    AgentOptions {
        planner: Some(planner.into()),
        seed: 11,
        plugin_path: vec![build_dir()],
        ..Default::default()
    }
}

/// A small Dyna-MPC that plans in a few milliseconds at the tiny preset.
fn quick_dyna() -> AgentOptions {
    AgentOptions {
        planner_config: Some("samples = 64\niterations = 3\nhorizon = 5".into()),
        ..options("dyna_mpc")
    }
}

/// The point-mass env the checkpoints were trained on, with their observation settings.
fn env_of(file: &Path) -> (reverie::plugin::Env, EnvObs) {
    let md = reverie::checkpoint::read_metadata(file).unwrap();
    let cfg: Config = serde_json::from_str(&md["config"]).unwrap();
    let (id, config) = cfg.env_plugin().unwrap();
    let env = Registry::discover(vec![build_dir()])
        .unwrap()
        .env(&id, &config)
        .unwrap();
    let obs = env.observation_buffers();
    (env, obs)
}

fn observation(obs: &EnvObs) -> Observation<'_> {
    if obs.pixels.is_empty() {
        Observation::State(&obs.state)
    } else {
        Observation::Pixels(&obs.pixels)
    }
}

/// `steps` observations of an episode driven by `act`.
fn drive(
    file: &Path,
    steps: usize,
    mut act: impl FnMut(&EnvObs, bool) -> Vec<f32>,
) -> Vec<Vec<f32>> {
    let (mut env, mut obs) = env_of(file);
    env.reset(&mut obs).unwrap();
    let mut actions = Vec::new();
    for t in 0..steps {
        let a = act(&obs, t == 0);
        if env.step(&a, &mut obs).unwrap().is_last {
            env.reset(&mut obs).unwrap();
        }
        actions.push(a);
    }
    actions
}

/// The learner's own evaluation steps on `file`'s weights and the agent's random stream (seed
/// 11), on the host engine, conditioned on `skill` if given.
fn learner_actions(file: &Path, steps: usize, skill: Option<&[f32]>) -> Vec<Vec<f32>> {
    let loaded = reverie::checkpoint::load(file).unwrap();
    let cfg: Config = serde_json::from_str(loaded.meta("config").unwrap()).unwrap();
    let space = serde_json::from_str(loaded.meta("obs_space").unwrap()).unwrap();
    let mut rng = Rng::new(11);
    let mut learner = Dreamer::new(&cfg.agent, &space, 2, &mut rng, &Device::Cpu).unwrap();
    learner.load_parameters(&loaded.tensors).unwrap();
    let mut noise = rng.fork();
    if let Some(s) = skill {
        learner.set_host_context(s).unwrap();
    }
    let mut st = learner.initial_act_state().unwrap();
    drive(file, steps, |o, first| {
        let t = obs_tensor(o, &space, &Device::Cpu).unwrap();
        learner.act(&t, first, &mut st, false, &mut noise).unwrap()
    })
}

#[test]
fn the_agent_acts_as_the_learner_does_on_states_and_pixels() {
    for preset in ["tiny", "tiny-pixels"] {
        let file = checkpoint(preset);
        let mut agent = Agent::open(&file, options("actor")).unwrap();
        let spec = agent.spec().clone();
        assert_eq!(spec.env, "org.reverie.env.pointmass");
        assert_eq!((spec.action_dim, spec.batch, spec.frames), (2, 1, 600));
        assert_eq!(spec.planner, "org.reverie.planner.actor");
        assert!(spec
            .planners
            .iter()
            .any(|p| p == "org.reverie.planner.dyna_mpc"));
        let ours = drive(&file, 40, |o, first| {
            if first {
                agent.reset().unwrap();
            }
            agent.step(observation(o)).unwrap().to_vec()
        });

        assert_eq!(ours, learner_actions(&file, 40, None), "{preset}");
        assert!(
            ours.iter().flatten().any(|&a| a.abs() > 1e-3),
            "{preset}: the actor does nothing"
        );
    }
}

/// The checkpoint shipped in checkpoints/ (walker_stand from pixels at the cpu preset; its
/// README) opens with today's code and acts in the env it names.
#[test]
fn the_shipped_checkpoint_opens_and_acts_in_its_env() {
    let dir = workspace().join("checkpoints/walker_stand-lbs-cpu");
    let mut agent = Agent::open(&dir, options("actor")).unwrap();
    let spec = agent.spec().clone();
    assert_eq!(spec.env, "org.reverie.env.dmc");
    assert_eq!(spec.task.as_deref(), Some("walker_stand"));
    let frame = ObsSpace::Pixels {
        height: 64,
        width: 64,
        channels: 3,
    };
    assert_eq!((spec.obs, spec.action_dim, spec.frames), (frame, 6, 12_000));
    let actions = drive(&spec.checkpoint, 20, |obs, first| {
        if first {
            agent.reset().unwrap();
        }
        agent.step(observation(obs)).unwrap().to_vec()
    });
    assert!(actions.iter().flatten().all(|a| a.abs() <= 1.0));
    assert!(actions.windows(2).any(|w| w[0] != w[1]), "{actions:?}");
}

#[test]
fn state_rolls_back_and_moves_to_another_agent() {
    let file = checkpoint("tiny");
    for opts in [options("actor"), quick_dyna()] {
        let (mut env, mut obs) = env_of(&file);
        env.reset(&mut obs).unwrap();
        let mut agent = Agent::open(&file, opts.clone()).unwrap();
        let mut frames = Vec::new();
        for _ in 0..12 {
            frames.push(obs.state.clone());
            let a = agent.step(Observation::State(&obs.state)).unwrap().to_vec();
            env.step(&a, &mut obs).unwrap();
        }
        let saved = agent.state().unwrap();
        let run = |agent: &mut Agent| -> Vec<Vec<f32>> {
            frames
                .iter()
                .map(|o| agent.step(Observation::State(o)).unwrap().to_vec())
                .collect()
        };
        let ahead = run(&mut agent);
        agent.set_state(&saved).unwrap();
        assert_eq!(run(&mut agent), ahead, "{:?}: rolled back", opts.planner);
        let mut other = Agent::open(
            &file,
            AgentOptions {
                seed: 99,
                ..opts.clone()
            },
        )
        .unwrap();
        other
            .set_state(&AgentState::from_bytes(saved.as_bytes().to_vec()))
            .unwrap();
        assert_eq!(run(&mut other), ahead, "{:?}: moved", opts.planner);
        // Without the state the fresh agent does something else.
        let mut fresh = Agent::open(&file, AgentOptions { seed: 99, ..opts }).unwrap();
        assert_ne!(run(&mut fresh), ahead);
    }
}

#[test]
fn batch_slots_are_independent_and_reset_alone() {
    let file = checkpoint("tiny");
    let (mut env, mut obs) = env_of(&file);
    env.reset(&mut obs).unwrap();
    let mut seen = Vec::new();
    for _ in 0..10 {
        seen.push(obs.state.clone());
        env.step(&[0.5, -0.5], &mut obs).unwrap();
    }
    let other = vec![0.3f32; seen[0].len()];
    let opts = AgentOptions {
        batch: 2,
        ..options("actor")
    };
    let (mut a, mut b) = (
        Agent::open(&file, opts.clone()).unwrap(),
        Agent::open(&file, opts).unwrap(),
    );
    let mut differs = false;
    for (t, o) in seen.iter().enumerate() {
        if t == 5 {
            b.reset_slot(1).unwrap();
        }
        let same: Vec<f32> = [o.as_slice(), o].concat();
        let mixed: Vec<f32> = [o.as_slice(), &other].concat();
        let x = a.step_batch(Observation::State(&same)).unwrap().to_vec();
        let y = b.step_batch(Observation::State(&mixed)).unwrap().to_vec();
        assert_eq!(x.len(), 4);
        assert_eq!(x[..2], y[..2], "step {t}: slot 0 depends on slot 1");
        differs |= x[2..] != y[2..];
    }
    assert!(differs, "slot 1 ignores its observation");
    let e = a.step(Observation::State(&seen[0])).unwrap_err();
    assert!(e.message.contains("call step_batch"), "{e}");
    assert!(a
        .reset_slot(2)
        .unwrap_err()
        .message
        .contains("slot 2 does not exist"));
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn the_budget_bounds_planning_time() {
    let file = checkpoint("tiny");
    let time = |budget_ms: Option<f64>, n: usize| -> Vec<f64> {
        let mut agent = Agent::open(
            &file,
            AgentOptions {
                budget_ms,
                ..options("dyna_mpc")
            },
        )
        .unwrap();
        let mut ms = Vec::new();
        drive(&file, n, |o, _| {
            let t = Instant::now();
            let a = agent.step(observation(o)).unwrap().to_vec();
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            a
        });
        ms.remove(0); // the first call has no iteration-cost estimate yet
        ms
    };
    let full = percentile(&mut time(None, 6), 0.5);
    let budget = (full / 3.0).max(5.0);
    let mut timed = time(Some(budget), 30);
    let (p50, p95) = (percentile(&mut timed, 0.5), percentile(&mut timed, 0.95));
    eprintln!(
        "dyna-mpc defaults: {full:.1} ms a step; budget {budget:.1} ms: p50 {p50:.1}, p95 {p95:.1}"
    );
    assert!(
        p50 < full / 2.0,
        "the budget did not shorten planning: {p50} vs {full}"
    );
    assert!(
        p95 < budget * 1.3,
        "p95 {p95:.1} ms over the {budget:.1} ms budget"
    );
}

type Tensors = Vec<(String, Tensor)>;
type Metadata = std::collections::HashMap<String, String>;

#[test]
fn a_fine_tuned_skill_agent_acts_with_the_skill_it_chose() {
    let root = tempfile::tempdir().unwrap();
    let (snap, file) = skill_agent(root.path());
    // The pre-trained snapshot has no skill for a task yet.
    let (k, m) = open_err(&snap, options("actor"));
    assert!(
        k == AgentErrorKind::Checkpoint && m.contains("without a chosen skill"),
        "{m}"
    );

    let md = reverie::checkpoint::read_metadata(&file).unwrap();
    let skill: Vec<f32> = serde_json::from_str(&md["skill"]).unwrap();
    let mut agent = Agent::open(&file, options("actor")).unwrap();
    let ours = drive(&file, 40, |o, first| {
        if first {
            agent.reset().unwrap();
        }
        agent.step(observation(o)).unwrap().to_vec()
    });
    assert_eq!(ours, learner_actions(&file, 40, Some(&skill)));
    // Another skill acts otherwise: the agent's actions are its own skill's.
    let z = skill.iter().position(|&v| v == 1.0).unwrap();
    let mut other = vec![0f32; skill.len()];
    other[(z + 1) % skill.len()] = 1.0;
    assert_ne!(ours, learner_actions(&file, 40, Some(&other)));
    // Its state moves to another agent with the skill, and Dyna-MPC plans with it.
    let state = agent.state().unwrap();
    let mut moved = Agent::open(
        &file,
        AgentOptions {
            seed: 3,
            ..options("actor")
        },
    )
    .unwrap();
    moved.set_state(&state).unwrap();
    let (mut env, mut obs) = env_of(&file);
    env.reset(&mut obs).unwrap();
    let a = agent.step(observation(&obs)).unwrap().to_vec();
    assert_eq!(moved.step(observation(&obs)).unwrap(), &a[..]);
    let mut planner = Agent::open(&file, quick_dyna()).unwrap();
    let planned = drive(&file, 10, |o, _| {
        planner.step(observation(o)).unwrap().to_vec()
    });
    assert!(
        planned
            .iter()
            .flatten()
            .all(|a| a.is_finite() && a.abs() <= 1.0),
        "{planned:?}"
    );
}

fn open_err(path: &Path, opts: AgentOptions) -> (AgentErrorKind, String) {
    match Agent::open(path, opts) {
        Ok(_) => panic!("{} opened", path.display()),
        Err(e) => (e.kind, e.message),
    }
}

#[test]
fn bad_checkpoints_options_observations_and_states_are_refused_by_name() {
    use AgentErrorKind::{Argument, Checkpoint, Plugin, State};
    let file = checkpoint("tiny");
    let dir = tempfile::tempdir().unwrap();

    let (k, m) = open_err(&dir.path().join("nothing"), options("actor"));
    assert!(k == Checkpoint && m.contains("no checkpoint there"), "{m}");
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"definitely not a checkpoint").unwrap();
    let (k, m) = open_err(&junk, options("actor"));
    assert!(k == Checkpoint && m.contains("junk.safetensors"), "{m}");
    let bytes = std::fs::read(&file).unwrap();
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let (k, m) = open_err(&cut, options("actor"));
    assert!(k == Checkpoint && m.contains("cut.safetensors"), "{m}");

    // A NaN weight, and a newer format, written as the trainer writes checkpoints.
    let loaded = reverie::checkpoint::load(&file).unwrap();
    let rewrite = |name: &str, edit: &dyn Fn(&mut Tensors, &mut Metadata)| {
        let mut tensors: Vec<(String, Tensor)> = loaded.tensors.clone().into_iter().collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        let mut md = loaded.metadata.clone();
        edit(&mut tensors, &mut md);
        let p = dir.path().join(name);
        reverie::checkpoint::save(&p, &tensors, md).unwrap();
        p
    };
    let nan = rewrite("nan.safetensors", &|t, _| {
        let (name, w) = t.iter_mut().find(|(n, _)| n.starts_with("actor.")).unwrap();
        let mut v: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        v[3] = f32::NAN;
        *w = Tensor::from_vec(v, w.dims(), &Device::Cpu).unwrap();
        eprintln!("NaN planted in {name}");
    });
    let (k, m) = open_err(&nan, options("actor"));
    assert!(
        k == Checkpoint
            && m.contains("nan.safetensors")
            && m.contains("tensor actor.")
            && m.contains("index 3"),
        "{m}"
    );
    let newer = rewrite("newer.safetensors", &|_, md| {
        md.insert("format_version".into(), "99".into());
    });
    let (k, m) = open_err(&newer, options("actor"));
    assert!(k == Checkpoint && m.contains("format 99"), "{m}");
    let huge = rewrite("huge.safetensors", &|_, md| {
        let mut cfg: serde_json::Value = serde_json::from_str(&md["config"]).unwrap();
        cfg["agent"]["model"]["rssm"]["deter"] = (1u64 << 40).into();
        md.insert("config".into(), cfg.to_string());
    });
    let (k, m) = open_err(&huge, options("actor"));
    assert!(
        k == Checkpoint
            && m.contains("huge.safetensors: its stored config is invalid")
            && m.contains("agent.model.rssm.deter = 1099511627776: must be in [1, 65536]"),
        "{m}"
    );
    let missing = rewrite("missing.safetensors", &|t, _| {
        t.retain(|(n, _)| !n.starts_with("rssm."))
    });
    let (k, m) = open_err(&missing, options("actor"));
    assert!(k == Checkpoint && m.contains("rssm."), "{m}");

    let (k, m) = open_err(
        &file,
        AgentOptions {
            batch: 0,
            ..options("actor")
        },
    );
    assert!(k == Argument && m.contains("options.batch"), "{m}");
    let (k, m) = open_err(
        &file,
        AgentOptions {
            budget_ms: Some(-1.0),
            ..options("actor")
        },
    );
    assert!(k == Argument && m.contains("options.budget_ms"), "{m}");
    let (k, m) = open_err(&file, options("warp_drive"));
    assert!(
        k == Plugin
            && m.contains("org.reverie.planner.warp_drive")
            && m.contains("org.reverie.planner.mppi"),
        "{m}"
    );
    let (k, m) = open_err(
        &file,
        AgentOptions {
            planner_config: Some("horizon = 0".into()),
            ..options("dyna_mpc")
        },
    );
    assert!(k == Plugin && m.contains("horizon"), "{m}");

    let mut agent = Agent::open(&file, options("actor")).unwrap();
    let dim = match agent.spec().obs {
        reverie::model::ObsSpace::State { dim } => dim,
        ref o => panic!("{o:?}"),
    };
    let e = agent
        .step(Observation::State(&vec![0.0; dim + 1]))
        .unwrap_err();
    assert!(
        e.kind == AgentErrorKind::Observation && e.message.contains(&format!("{dim} f32")),
        "{e}"
    );
    let mut x = vec![0.0; dim];
    x[2] = f32::NAN;
    let e = agent.step(Observation::State(&x)).unwrap_err();
    assert!(
        e.kind == AgentErrorKind::NonFinite
            && e.message.contains("observation.state[2] of env 0 is NaN"),
        "{e}"
    );
    let e = agent.step(Observation::Pixels(&[0u8; 12])).unwrap_err();
    assert!(
        e.kind == AgentErrorKind::Observation && e.message.contains("got pixels"),
        "{e}"
    );
    // A refused step changes nothing.
    let before = agent.state().unwrap();
    assert_eq!(agent.state().unwrap(), before);

    let e = agent
        .set_state(&AgentState::from_bytes(b"garbage".to_vec()))
        .unwrap_err();
    assert!(
        e.kind == State && e.message.contains("not an agent state"),
        "{e}"
    );
    let two = Agent::open(
        &file,
        AgentOptions {
            batch: 2,
            ..options("actor")
        },
    )
    .unwrap();
    let e = agent.set_state(&two.state().unwrap()).unwrap_err();
    assert!(e.kind == State && e.message.contains("batch"), "{e}");
    let dyna = Agent::open(&file, quick_dyna()).unwrap();
    let e = agent.set_state(&dyna.state().unwrap()).unwrap_err();
    assert!(e.kind == State && e.message.contains("planner"), "{e}");
    assert_eq!(
        agent.state().unwrap(),
        before,
        "a refused state changed the agent"
    );
}
