//! The `reverie` binary as a user runs it.

use reverie_tests::build_dir;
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
    for sub in ["plugins", "env"] {
        assert!(out.contains(sub), "`{sub}` missing from --help:\n{out}");
    }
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
        ]);
    for t in urlb {
        assert!(
            tasks.trim_start().starts_with("tasks:") && tasks.contains(t),
            "{t} not in `{tasks}`"
        );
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
