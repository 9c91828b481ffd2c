//! The `reverie` binary as a user runs it.

use reverie_tests::{build_dir, compile_c, train_tiny, SMALL};
use std::process::Command;

fn reverie(args: &[&str]) -> (bool, String, String) {
    let exe = build_dir().join("reverie");
    assert!(
        exe.exists(),
        "{} is missing: run `cargo build --workspace` first",
        exe.display()
    );
    let out = Command::new(exe).args(args).output().expect("run reverie");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn help_lists_the_subcommands() {
    let (ok, out, _) = reverie(&["--help"]);
    assert!(ok);
    // The names in the Commands list only (the first word of each line between `Commands:` and
    // the blank line after it), so that no word of the about line or of a description can stand
    // in for a missing subcommand.
    let listed: Vec<&str> = out
        .lines()
        .skip_while(|l| l.trim() != "Commands:")
        .skip(1)
        .take_while(|l| !l.trim().is_empty())
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    let expected = [
        "plugins", "env", "train", "pretrain", "finetune", "plot", "protocol", "agent", "bundle",
        "help",
    ];
    for sub in expected {
        assert!(
            listed.contains(&sub),
            "`{sub}` missing from the Commands list of --help:\n{out}"
        );
    }
    assert_eq!(
        listed, expected,
        "the Commands list of --help changed: update this test with it"
    );
}

#[test]
fn a_library_without_a_manifest_is_named_and_added_in_one_command() {
    let dir = tempfile::tempdir().unwrap();
    let lib = compile_c(
        "tests/c/env_nan_reward.c",
        &dir.path().join("libdropped.so"),
        &[],
    );
    let folder = dir.path().to_str().unwrap();
    let (ok, out, err) = reverie(&["plugins", "list", "--plugin-path", folder]);
    assert!(ok, "{err}");
    assert!(!out.contains("org.reverie.test.nan_reward_env"), "{out}");
    assert!(
        err.contains("libdropped.so has no manifest")
            && err.contains(&format!("reverie plugins add {}", lib.display())),
        "{err}"
    );
    let (ok, out, err) = reverie(&["plugins", "add", lib.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("libdropped.plugin.toml"), "{out}");
    let (ok, out, err) = reverie(&["plugins", "list", "--plugin-path", folder]);
    assert!(
        ok && !err.contains("libdropped.so has no manifest"),
        "{err}"
    );
    assert!(out.contains("org.reverie.test.nan_reward_env"), "{out}");
    // Into another folder: the library and its manifest are copied there.
    let other = tempfile::tempdir().unwrap();
    let to = other.path().join("plugins");
    let (ok, _, err) = reverie(&[
        "plugins",
        "add",
        lib.to_str().unwrap(),
        "--to",
        to.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(to.join("libdropped.so").exists() && to.join("libdropped.plugin.toml").exists());
    // A library that exports no `rv_plugin_entry` (libreverie_c.so) is not named, even
    // without a manifest.
    std::fs::copy(
        build_dir().join("libreverie_c.so"),
        dir.path().join("libreverie_c.so"),
    )
    .unwrap();
    let (ok, _, err) = reverie(&["plugins", "list", "--plugin-path", folder]);
    assert!(ok && !err.contains("libreverie_c.so"), "{err}");
    // A file that is not a plugin gets no manifest.
    let junk = dir.path().join("libjunk.so");
    std::fs::write(&junk, b"not a library").unwrap();
    let (ok, _, err) = reverie(&["plugins", "add", junk.to_str().unwrap()]);
    assert!(!ok && err.contains("cannot load the library"), "{err}");
    assert!(!dir.path().join("libjunk.plugin.toml").exists());
}

#[test]
fn plugins_list_shows_first_party_and_c_plugins_with_kinds() {
    let (ok, out, err) = reverie(&["plugins", "list"]);
    assert!(ok, "{err}");
    for (id, kind) in [
        ("org.reverie.explorer.random", "explorer"),
        ("org.reverie.planner.actor", "planner"),
        ("org.reverie.env.pointmass", "env"),
        ("org.reverie.example.c.featnorm", "explorer"),
        ("org.reverie.example.c.line", "env"),
    ] {
        let line = out
            .lines()
            .find(|l| l.starts_with(id))
            .unwrap_or_else(|| panic!("{id} not listed:\n{out}"));
        assert!(line.split_whitespace().nth(1) == Some(kind), "{line}");
    }
    // The dmc env declares its URLB tasks in its manifest.
    let dmc = out
        .split("org.reverie.env.dmc")
        .nth(1)
        .unwrap_or_else(|| panic!("dmc not listed:\n{out}"));
    let tasks = dmc.lines().nth(1).unwrap_or_default();
    let urlb = ["walker_stand", "walker_walk", "walker_run", "walker_flip"]
        .into_iter()
        .chain([
            "quadruped_stand",
            "quadruped_walk",
            "quadruped_run",
            "quadruped_jump",
        ])
        .chain([
            "jaco_reach_top_left",
            "jaco_reach_top_right",
            "jaco_reach_bottom_left",
            "jaco_reach_bottom_right",
        ]);
    for t in urlb {
        assert!(
            tasks.trim_start().starts_with("tasks:") && tasks.contains(t),
            "{t} not in `{tasks}`"
        );
    }
    // The build folder's libraries that export no `rv_plugin_entry` (the C API, the Python
    // extension) get no advice to add a manifest.
    for lib in ["libreverie_c.so", "libreverie_py.so"] {
        assert!(!err.contains(lib), "{err}");
    }
}

#[test]
fn plugins_check_loads_validates_and_instantiates() {
    let lib = build_dir().join("libexample_explorer_featnorm.so");
    let (ok, out, err) = reverie(&["plugins", "check", lib.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(
        out.contains("org.reverie.example.c.featnorm 0.1.0 (explorer)"),
        "{out}"
    );
    assert!(
        out.contains("capabilities: relabel, reward, reward_vjp, state"),
        "{out}"
    );
    assert!(
        out.contains("inputs: feat") && out.contains("instance: ok"),
        "{out}"
    );

    let (ok, _, err) = reverie(&["plugins", "check", "/nonexistent/libnothing.so"]);
    assert!(!ok);
    assert!(
        err.starts_with("error: ") && err.contains("cannot load the library"),
        "{err}"
    );
}

#[test]
fn env_run_reports_returns_and_config_errors() {
    let (ok, out, err) = reverie(&[
        "env",
        "run",
        "org.reverie.example.c.line",
        "--episodes",
        "2",
        "--config",
        "seed = 1",
    ]);
    assert!(ok, "{err}");
    assert_eq!(
        out.lines()
            .filter(|l| l.starts_with("episode ") && l.contains("over 50 steps"))
            .count(),
        2,
        "{out}"
    );
    let (ok, _, err) = reverie(&[
        "env",
        "run",
        "org.reverie.env.pointmass",
        "--config",
        "image_sise = 3",
    ]);
    assert!(!ok);
    assert!(
        err.contains("RV_ERR_CONFIG") && err.contains("unknown field `image_sise`"),
        "{err}"
    );
}

#[test]
fn agent_run_serves_a_checkpoint_through_the_step_api_with_each_planner() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    train_tiny(&run, "tiny");
    let run = run.to_str().unwrap();
    let (ok, out, err) = reverie(&[
        "agent",
        "run",
        run,
        "--planner",
        "actor,dyna_mpc",
        "--planner-config",
        "samples = 64",
        "--episodes",
        "2",
        "--budget-ms",
        "500",
    ]);
    assert!(ok, "{err}");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 2, "{out}");
    for (line, planner) in lines.iter().zip(["actor", "dyna_mpc"]) {
        assert!(
            line.starts_with(&format!(
                "org.reverie.planner.{planner} on org.reverie.env.pointmass: return "
            )) && line.contains("over 2 episodes")
                && line.contains("ms p99 (200 steps)"),
            "{line}"
        );
    }
    // The host's own time limit: 2 episodes of 30 of the env's 100 steps.
    let (ok, out, err) = reverie(&["agent", "run", run, "--episodes", "2", "--max-steps", "30"]);
    assert!(ok && out.contains("ms p99 (60 steps)"), "{out}{err}");
    let (ok, _, err) = reverie(&["agent", "run", run, "--planner", "nonesuch"]);
    assert!(!ok && err.contains("org.reverie.planner.nonesuch"), "{err}");
}

/// `reverie train` of `frames` point-mass frames on the tiny preset into `run`, with `extra` flags.
fn train_frames(run: &std::path::Path, frames: &str, extra: &[&str]) -> (bool, String, String) {
    let run = run.to_str().unwrap();
    let mut args = vec![
        "train",
        "--preset",
        "tiny",
        "--env",
        "pointmass",
        "--frames",
        frames,
        "--quiet",
        "--run",
        run,
    ];
    args.extend(extra);
    reverie(&args)
}

#[test]
fn out_of_range_settings_are_refused_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    for (set, says) in [
        (
            "train.batch_length=0",
            "train.batch_length = 0: must be in [2, 65536] (from --set train.batch_length=0)",
        ),
        (
            "agent.behavior.discount=1.5",
            "agent.behavior.discount = 1.5: must be in (0, 1]",
        ),
        (
            "replay.minlen=500",
            "replay.minlen = 500: episodes of org.reverie.env.pointmass hold 101 steps",
        ),
    ] {
        let run = dir.path().join(set.replace(['.', '='], "_"));
        let (ok, _, err) = train_frames(&run, "100", &["--set", set]);
        assert!(!ok && err.contains(says), "{set}: {err}");
        assert!(!run.join("ckpt").exists(), "{set}: the run started");
    }
}

/// `agent.precision = "bf16"` trains, is stored with the run, records what computed it in
/// compute.jsonl, and the step API serves its checkpoint; a precision that does not exist is
/// refused by name before anything is written.
#[test]
fn bf16_runs_train_record_what_computed_them_and_serve() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("fp16");
    let (ok, _, err) = train_frames(&bad, "100", &["--set", "agent.precision=fp16"]);
    assert!(
        !ok && err.contains("fp16") && err.contains("bf16") && err.contains("precision"),
        "{err}"
    );
    assert!(
        !bad.join("ckpt").exists(),
        "a refused precision started a run"
    );
    // 600 frames with 400 of seeding: updates run at bf16 from frame 400 on.
    let run = dir.path().join("run");
    let r = run.to_str().unwrap();
    let (ok, _, err) = train_frames(
        &run,
        "600",
        &[&["--set", "agent.precision=bf16"], SMALL].concat(),
    );
    assert!(ok, "{err}");
    let updates = std::fs::read_to_string(run.join("train.csv")).unwrap();
    assert!(
        updates.lines().count() > 1,
        "no update was logged: {updates}"
    );
    assert!(
        err.contains("compute: device cpu, precision bf16, engine bf16 products"),
        "{err}"
    );
    let cfg = std::fs::read_to_string(run.join("config.resolved.toml")).unwrap();
    assert!(cfg.contains("precision = \"bf16\""), "{cfg}");
    let compute = std::fs::read_to_string(run.join("compute.jsonl")).unwrap();
    assert_eq!(compute.lines().count(), 1, "{compute}");
    let start: serde_json::Value = serde_json::from_str(compute.trim()).unwrap();
    assert_eq!(start["precision"], "bf16", "{start}");
    assert_eq!(start["device"], "cpu", "{start}");
    assert_eq!(start["frame"], 0, "{start}");
    assert!(
        start["engine"].as_str().unwrap().contains("this CPU: AMX"),
        "{start}"
    );
    let (ok, out, err) = reverie(&["agent", "run", r, "--episodes", "1"]);
    assert!(ok && out.contains("return"), "{out}{err}");
}

/// Every file under `dir` with its bytes.
fn files(dir: &std::path::Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn devices_are_refused_before_anything_is_written_and_never_recorded() {
    let dir = tempfile::tempdir().unwrap();
    // This is the default build: CUDA names the feature, a misspelling the accepted forms.
    let refusals = [
        ("cuda:0", "--features cuda"),
        ("gpu", "expected cpu, cuda or cuda:N"),
    ];
    for (device, says) in refusals {
        let run = dir.path().join(device.replace(':', "_"));
        let (ok, _, err) = train_frames(&run, "100", &["--device", device]);
        assert!(
            !ok && err.contains("--device: device") && err.contains(says),
            "{err}"
        );
        assert!(!run.exists(), "{device}: the run folder was created");
    }
    let run = dir.path().join("run");
    let agent = train_tiny(&run, "tiny");
    let r = run.to_str().unwrap();
    let before = files(&run);
    for (device, says) in refusals {
        let (ok, _, err) = reverie(&["train", "--run", r, "--resume", "--device", device]);
        assert!(!ok && err.contains(says), "{err}");
        assert!(
            files(&run) == before,
            "a refused resume on {device} changed the run"
        );
        let (ok, _, err) = reverie(&["agent", "run", r, "--device", device]);
        assert!(
            !ok && err.contains("options.device") && err.contains(says),
            "{err}"
        );
    }
    // Neither the stored config nor the checkpoint says where it was trained, so it opens on any
    // device: the config parses without a device key, and no metadata key names one.
    let cfg = std::fs::read_to_string(run.join("config.resolved.toml")).unwrap();
    assert!(!cfg.contains("device"), "{cfg}");
    let md = reverie::checkpoint::read_metadata(&agent).unwrap();
    assert!(
        md.iter()
            .all(|(k, v)| !k.contains("device") && !v.contains("device")),
        "{md:?}"
    );
    let (ok, out, err) = reverie(&[
        "agent",
        "run",
        r,
        "--device",
        "cpu",
        "--episodes",
        "1",
        "--max-steps",
        "5",
    ]);
    assert!(ok && out.contains("(5 steps)"), "{out}{err}");
}

/// A DMC run from pixels through `reverie train`. The trainer runs on a worker of rayon's pool,
/// and a pixel env must be stepped on the thread that made its GL context, so the whole trainer
/// (env included) is built there: one made on the main thread fails at its first step. The run
/// seeds, updates from rendered frames, evaluates and checkpoints.
#[test]
fn dmc_pixel_runs_train_evaluate_and_checkpoint_through_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let mut args = vec![
        "train",
        "--preset",
        "cpu",
        "--env",
        "dmc:walker_stand",
        "--frames",
        "2000",
        "--quiet",
        "--run",
        run.to_str().unwrap(),
    ];
    // Two 1000-frame episodes at action repeat 8 (125 rendered steps each): a seed episode, then
    // 10 updates on batches of its frames while the second one is collected.
    for set in [
        r#"env.config="image_size = 64\nstate = false\naction_repeat = 8""#,
        "train.num_seed_frames=1000",
        "train.train_every_frames=100",
        "train.log_every_updates=5",
        "train.batch_size=4",
        "train.batch_length=16",
        "replay.minlen=16",
        "agent.behavior.imag_horizon=5",
        "train.num_eval_episodes=1",
    ] {
        args.extend(["--set", set]);
    }
    let (ok, _, err) = reverie(&args);
    assert!(ok, "{err}");
    let updates = std::fs::read_to_string(run.join("train.csv")).unwrap();
    assert!(
        updates.lines().count() > 1,
        "no update was logged: {updates}"
    );
    let evals = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let first = evals.lines().nth(1).expect("no evaluation was logged");
    let ret: f64 = first.rsplit(',').next().unwrap().parse().unwrap();
    assert!(ret.is_finite() && ret > 0.0, "{evals}");
    assert!(run.join("ckpt").join("LATEST").exists());
}
