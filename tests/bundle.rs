//! `reverie bundle`: the folder it writes is moved, a C host (`examples/c/host.c`) is compiled
//! from it with nothing but `pkg-config --cflags --libs reverie`, and plans with the bundle's
//! dyna_mpc plugin, which libreverie_c finds in `../plugins` beside itself (REVERIE_PLUGIN_PATH
//! unset, the host in a folder of its own). Plus: a dmc checkpoint's bundle brings libmujoco, and a
//! missing checkpoint is an error naming it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use reverie_tests::{build_dir, built_library, host_summary, train_tiny, workspace};

/// `reverie bundle --checkpoint <checkpoint> --out <out>`.
fn bundle(checkpoint: &Path, out: &Path) -> Output {
    built_library("reverie_c");
    Command::new(build_dir().join("reverie"))
        .arg("bundle")
        .arg("--checkpoint")
        .arg(checkpoint)
        .arg("--out")
        .arg(out)
        .env_remove("REVERIE_PLUGIN_PATH")
        .output()
        .expect("run reverie")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Runs the compiled host on the bundle at `b` with `planner`, from a folder without plugins.
fn run_host(host: &Path, b: &Path, planner: &str) -> Output {
    Command::new(host)
        .arg(b.join("checkpoint/agent.safetensors"))
        .arg(b.join("plugins/libreverie_env_pointmass.so"))
        .arg("1")
        .arg(planner)
        .current_dir(host.parent().unwrap())
        .env_remove("REVERIE_PLUGIN_PATH")
        .env_remove("LD_LIBRARY_PATH")
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("run the host")
}

#[test]
fn a_moved_bundle_compiles_a_c_host_with_pkg_config_and_plans_with_its_plugins() {
    let root = tempfile::tempdir().unwrap();
    let run = root.path().join("run");
    train_tiny(&run, "tiny");
    let written = root.path().join("b");
    let out = bundle(&run, &written);
    assert!(out.status.success(), "{}", text(&out.stderr));

    // Move it: nothing in it may depend on where it was written.
    let moved = root.path().join("elsewhere/vendor/reverie");
    std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
    std::fs::rename(&written, &moved).unwrap();
    for f in [
        "include/reverie.h",
        "include/reverie_agent.h",
        "lib/libreverie_c.so",
        "lib/pkgconfig/reverie.pc",
        "plugins/libreverie_planner_dyna_mpc.so",
        "plugins/libreverie_planner_dyna_mpc.plugin.toml",
        "plugins/libreverie_planner_mppi.so",
        "plugins/libreverie_env_pointmass.so",
        "plugins/libreverie_env_pointmass.plugin.toml",
        "checkpoint/agent.safetensors",
        "README.txt",
    ] {
        assert!(moved.join(f).is_file(), "the bundle has no {f}");
    }
    let plugins: Vec<String> = std::fs::read_dir(moved.join("plugins"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !plugins
            .iter()
            .any(|p| p.starts_with("libmujoco") || p.contains("env_dmc")),
        "a point-mass bundle needs neither the dmc plugin nor libmujoco: {plugins:?}"
    );
    assert_eq!(
        std::fs::read(moved.join("include/reverie_agent.h")).unwrap(),
        std::fs::read(workspace().join("sdk/include/reverie_agent.h")).unwrap()
    );

    // pkg-config (installed here; the test needs it) resolves ${pcfiledir} to the moved folder.
    let pc = Command::new("pkg-config")
        .args(["--cflags", "--libs", "reverie"])
        .env("PKG_CONFIG_PATH", moved.join("lib/pkgconfig"))
        .output()
        .expect("pkg-config is needed by this test (apt-get install pkg-config)");
    assert!(pc.status.success(), "{}", text(&pc.stderr));
    let flags = text(&pc.stdout);
    assert!(
        flags.contains(&moved.join("lib/pkgconfig").display().to_string()),
        "{flags}"
    );
    eprintln!("pkg-config --cflags --libs reverie: {}", flags.trim());

    let host_dir = root.path().join("host");
    std::fs::create_dir(&host_dir).unwrap();
    let host = host_dir.join("host");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let status = Command::new(&cc)
        .args(["-O1", "-std=c11", "-Wall", "-Wextra", "-Werror"])
        .arg(workspace().join("examples/c/host.c"))
        .arg("-o")
        .arg(&host)
        .args(flags.split_whitespace())
        .status()
        .unwrap_or_else(|e| panic!("cannot run `{cc}`: {e}"));
    assert!(status.success(), "{cc} failed on host.c with {flags}");

    let out = run_host(&host, &moved, "dyna_mpc");
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(
        stderr.contains("planner org.reverie.planner.dyna_mpc"),
        "{stderr}"
    );
    let summary = host_summary(&stdout);
    assert_eq!(summary["episodes"], 1.0, "{stdout}");
    let (ret, p50, p99) = (
        summary["return_mean"],
        summary["step_ms_p50"],
        summary["step_ms_p99"],
    );
    assert!(ret.is_finite() && ret >= 0.0, "{stdout}");
    assert!(p50 > 0.0 && p99 >= p50 && p99.is_finite(), "{stdout}");
    eprintln!("{}", stdout.lines().last().unwrap());

    // The bundle's plugins folder is where dyna_mpc came from: without it there, open fails.
    for f in ["so", "plugin.toml"] {
        std::fs::remove_file(moved.join(format!("plugins/libreverie_planner_dyna_mpc.{f}")))
            .unwrap();
    }
    let out = run_host(&host, &moved, "dyna_mpc");
    let stderr = text(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("org.reverie.planner.dyna_mpc")
            && stderr.contains(&moved.join("plugins").display().to_string()),
        "{stderr}"
    );
}

/// Rewrites the `config` metadata of the agent file `src` into `dst` with `env.id` set to `env`.
fn with_env(src: &Path, dst: &Path, env: &str) {
    let bytes = std::fs::read(src).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let meta = &mut header["__metadata__"]["config"];
    let mut config: serde_json::Value = serde_json::from_str(meta.as_str().unwrap()).unwrap();
    config["env"]["id"] = env.into();
    *meta = config.to_string().into();
    let header = header.to_string().into_bytes();
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header);
    out.extend(&bytes[8 + n..]);
    std::fs::write(dst, out).unwrap();
}

#[test]
fn a_dmc_checkpoint_brings_the_dmc_plugin_and_libmujoco() {
    built_library("reverie_env_dmc");
    let root = tempfile::tempdir().unwrap();
    let agent = train_tiny(&root.path().join("run"), "tiny");
    let dmc: PathBuf = root.path().join("agent.safetensors");
    with_env(&agent, &dmc, "dmc:walker_walk");
    let b = root.path().join("b");
    let out = bundle(&dmc, &b);
    assert!(out.status.success(), "{}", text(&out.stderr));
    for f in [
        "plugins/libreverie_env_dmc.so",
        "plugins/libreverie_env_dmc.plugin.toml",
        "plugins/libmujoco.so.3.17.0",
    ] {
        assert!(b.join(f).is_file(), "the bundle has no {f}");
    }
    assert!(!b.join("plugins/libreverie_env_pointmass.so").exists());
    let readme = std::fs::read_to_string(b.join("README.txt")).unwrap();
    assert!(readme.contains("org.reverie.env.dmc"), "{readme}");
    assert!(readme.contains("libmujoco.so.3.17.0"), "{readme}");
    assert!(
        !text(&out.stderr).contains("warning"),
        "{}",
        text(&out.stderr)
    );
    // Moved, the plugin still resolves libmujoco beside it, with no library path set.
    let moved = root.path().join("moved");
    std::fs::rename(&b, &moved).unwrap();
    let plugin = moved.join("plugins/libreverie_env_dmc.so");
    let ldd = Command::new("ldd")
        .arg(&plugin)
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .expect("run ldd");
    let libs = text(&ldd.stdout);
    let want = format!(
        "libmujoco.so.3.17.0 => {}",
        moved.join("plugins/libmujoco.so.3.17.0").display()
    );
    assert!(libs.contains(&want), "{libs}");
}

#[test]
fn bundling_a_missing_checkpoint_fails_naming_it() {
    let root = tempfile::tempdir().unwrap();
    let missing = root.path().join("no-such-run");
    let b = root.path().join("b");
    let out = bundle(&missing, &b);
    let stderr = text(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("no such checkpoint") && stderr.contains(&missing.display().to_string()),
        "{stderr}"
    );
    assert!(!b.exists(), "a failed bundle left {}", b.display());
}
