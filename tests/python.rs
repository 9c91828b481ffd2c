//! The Python module (runtime/python) as a Python host uses it: the library cargo built is
//! imported as `reverie` by the interpreter of `.venv-py` (numpy, pytest; scripts/setup.sh),
//! `examples/python/run_agent.py` gets the returns the Rust step API gets, and
//! `tests/python/test_agent.py` runs under pytest.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use reverie::{Agent, AgentOptions};
use reverie_tests::{build_dir, built_library, host_summary, rust_returns, train_tiny, workspace};

/// The test interpreter, with numpy and pytest.
fn python() -> PathBuf {
    let py = workspace().join(".venv-py/bin/python");
    assert!(
        py.exists(),
        "{} is missing: run `bash scripts/setup.sh` (it makes .venv-py with numpy and pytest)",
        py.display()
    );
    py
}

/// A folder holding the built module under the name Python imports (`reverie.so`).
fn module_dir(root: &Path) -> PathBuf {
    let dir = root.join("python");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(built_library("reverie_py"), dir.join("reverie.so")).unwrap();
    dir
}

fn run_python(module: &Path, args: &[&std::ffi::OsStr], envs: &[(&str, &Path)]) -> Output {
    let mut cmd = Command::new(python());
    cmd.args(args)
        .env("PYTHONPATH", module)
        .env("RAYON_NUM_THREADS", "1")
        .env_remove("REVERIE_PLUGIN_PATH");
    for (k, v) in envs {
        cmd.env(k, v);
    }
    cmd.output().expect("run python")
}

/// The config `Agent.make_env(seed=0, config=overrides)` builds.
fn env_config(run: &Path, overrides: &str) -> String {
    let agent = Agent::open(run, AgentOptions::default()).unwrap();
    let mut cfg: toml::Table = toml::from_str(&agent.spec().env_config).unwrap();
    cfg.extend(toml::from_str::<toml::Table>(overrides).unwrap());
    cfg.insert("seed".into(), toml::Value::Integer(0));
    toml::to_string(&cfg).unwrap()
}

#[test]
fn the_python_module_serves_checkpoints_as_the_rust_api_does() {
    let root = tempfile::tempdir().unwrap();
    let module = module_dir(root.path());
    let (state, pixels) = (root.path().join("tiny"), root.path().join("tiny-pixels"));
    train_tiny(&state, "tiny");
    train_tiny(&pixels, "tiny-pixels");
    example_returns_match_rust(&module, &[("tiny", &state), ("tiny-pixels", &pixels)]);
    pytest(&module, &state, &pixels);
}

/// `examples/python/run_agent.py` on each run: its episode returns equal the Rust step API's.
fn example_returns_match_rust(module: &Path, runs: &[(&str, &Path)]) {
    // A wider reward than the presets', so that a barely trained agent's return still depends
    // on every step it takes.
    let overrides = "reward_width = 1.0";
    for &(preset, run) in runs {
        let out = run_python(
            module,
            &[
                workspace().join("examples/python/run_agent.py").as_os_str(),
                run.as_os_str(),
                "--episodes".as_ref(),
                "2".as_ref(),
                "--env-config".as_ref(),
                overrides.as_ref(),
                "--plugin-path".as_ref(),
                build_dir().as_os_str(),
            ],
            &[],
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{preset}: {stdout}{stderr}");
        let summary = host_summary(&stdout);
        assert_eq!(summary["episodes"], 2.0, "{stdout}");
        assert!(summary["step_ms_p99"] >= summary["step_ms_p50"], "{stdout}");
        let returns: Vec<&str> = stdout
            .lines()
            .filter_map(|l| l.strip_prefix("episode "))
            .map(|l| l.split_whitespace().nth(2).unwrap())
            .collect();
        let expected = rust_returns(run, &env_config(run, overrides), 2);
        assert!(
            expected.iter().all(|r| *r > 1.0),
            "{preset}: returns {expected:?} are too small to compare"
        );
        let expected: Vec<String> = expected.iter().map(|r| format!("{r:.6}")).collect();
        assert_eq!(returns, expected, "{preset}: Python vs the Rust step API");
        eprintln!("{preset}: {}", stdout.lines().last().unwrap());
    }
}

/// tests/python/test_agent.py under pytest, on the two runs.
fn pytest(module: &Path, state: &Path, pixels: &Path) {
    let tests = workspace().join("tests/python/test_agent.py");
    let out = run_python(
        module,
        &[
            "-m".as_ref(),
            "pytest".as_ref(),
            "-q".as_ref(),
            "-p".as_ref(),
            "no:cacheprovider".as_ref(),
            tests.as_os_str(),
        ],
        &[
            ("REVERIE_TEST_STATE_RUN", state),
            ("REVERIE_TEST_PIXEL_RUN", pixels),
            ("REVERIE_TEST_PLUGIN_PATH", &build_dir()),
        ],
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "pytest failed:\n{stdout}{stderr}");
    let last = stdout.lines().last().unwrap_or_default();
    assert!(
        last.contains(" passed") && !last.contains("failed") && !last.contains("skipped"),
        "{last}"
    );
    eprintln!("pytest: {last}");
}
