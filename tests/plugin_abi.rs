//! The plugin boundary end to end: C plugins built against reverie.h, the first-party Rust
//! plugins, and every fault the host must turn into a clear error.

use reverie::plugin::{Env, Explorer, Library, Planner, PlanningModel, PluginError, Registry};
use reverie_sdk::author::{TensorData, TensorRef};
use reverie_sdk::*;
use reverie_tests::*;

const DIMS: RvExplorerDims = RvExplorerDims {
    struct_size: 0,
    feat_dim: 4,
    deter_dim: 2,
    stoch_dim: 2,
    embed_dim: 8,
    action_dim: 2,
    seed: 1,
    obs_channels: 0,
    obs_height: 0,
    obs_width: 0,
    obs_state_dim: 3,
    device: RV_DEVICE_CPU,
    device_ordinal: 0,
};

fn descriptor(lib: &Library, id: &str) -> reverie::plugin::Descriptor {
    lib.plugins
        .iter()
        .find(|d| d.id == id)
        .unwrap_or_else(|| panic!("{id} not in {}", lib.path.display()))
        .clone()
}

#[test]
fn c_compiler_lays_out_every_struct_as_rust_does() {
    let dir = tempfile::tempdir().unwrap();
    let exe = dir.path().join("layout");
    let status = std::process::Command::new(std::env::var("CC").unwrap_or_else(|_| "cc".into()))
        .args(["-std=c11", "-Wall", "-Werror", "-I"])
        .arg(workspace().join("sdk/include"))
        .arg(workspace().join("tests/c/layout.c"))
        .arg("-o")
        .arg(&exe)
        .status()
        .unwrap();
    assert!(status.success());
    let out = String::from_utf8(std::process::Command::new(&exe).output().unwrap().stdout).unwrap();
    let c: Vec<(String, usize)> = out
        .lines()
        .map(|l| {
            let (n, s) = l.split_once(' ').unwrap();
            (n.to_string(), s.parse().unwrap())
        })
        .collect();
    let rust: Vec<(String, usize)> = LAYOUT_SIZES
        .iter()
        .map(|(n, s)| (n.to_string(), *s))
        .collect();
    assert_eq!(c, rust);
}

#[test]
fn c_explorer_trains_rewards_differentiates_and_keeps_state() {
    let dir = tempfile::tempdir().unwrap();
    install_c_example("explorer_featnorm", dir.path());
    let registry = Registry::discover(vec![dir.path().into()]).unwrap();
    let mut ex = registry
        .explorer("org.reverie.example.c.featnorm", "scale = 2.0", DIMS)
        .unwrap();
    assert_eq!(ex.descriptor().inputs, vec!["feat".to_string()]);
    assert_eq!(ex.descriptor().flags & RV_CAP_REWARD_VJP, RV_CAP_REWARD_VJP);

    // feat [N=2, T=3, D=4]
    let feat: Vec<f32> = (0..24).map(|i| (i as f32 - 11.5) / 7.0).collect();
    let shape = [2i64, 3, 4];
    let inputs = [(
        "feat",
        TensorRef {
            shape: &shape,
            data: TensorData::F32(&feat),
        },
    )];
    let reward = ex.reward(&inputs, 2, 3).unwrap();
    for (row, r) in reward.iter().enumerate() {
        let want: f32 = 2.0
            * feat[row * 4..row * 4 + 4]
                .iter()
                .map(|x| x * x)
                .sum::<f32>()
            / 4.0;
        assert!((r - want).abs() < 1e-5, "row {row}: {r} vs {want}");
    }
    assert_eq!(ex.relabel(&inputs, 2, 3).unwrap(), reward);

    // The VJP agrees with central finite differences of the reward.
    let g: Vec<f32> = (0..6).map(|i| 0.5 + i as f32 * 0.1).collect();
    let grads = ex.reward_vjp(&inputs, &g, 2, 3, &["feat"]).unwrap();
    let loss = |ex: &mut Explorer, f: &[f32]| -> f32 {
        let r = ex
            .reward(
                &[(
                    "feat",
                    TensorRef {
                        shape: &shape,
                        data: TensorData::F32(f),
                    },
                )],
                2,
                3,
            )
            .unwrap();
        r.iter().zip(&g).map(|(r, g)| r * g).sum()
    };
    for k in [0usize, 5, 17, 23] {
        let (mut up, mut down) = (feat.clone(), feat.clone());
        up[k] += 1e-2;
        down[k] -= 1e-2;
        let fd = (loss(&mut ex, &up) - loss(&mut ex, &down)) / 2e-2;
        assert!(
            (grads[0][k] - fd).abs() < 1e-3,
            "dL/dfeat[{k}]: vjp {} vs fd {fd}",
            grads[0][k]
        );
    }

    let m = ex.train(&inputs).unwrap();
    assert_eq!(m[0].0, "featnorm_reward_mean");
    let mean = reward.iter().sum::<f32>() as f64 / 6.0;
    assert!((m[0].1 - mean).abs() < 1e-5);
    let blob = ex.save().unwrap();
    assert_eq!(blob.len(), 16);
    let mut fresh = registry
        .explorer("org.reverie.example.c.featnorm", "", DIMS)
        .unwrap();
    fresh.load(&blob).unwrap();
    assert_eq!(fresh.save().unwrap(), blob);
    let e = fresh.load(&blob[..5]).unwrap_err();
    assert_eq!(e.status(), Some(RV_ERR_STATE));
    assert!(e.to_string().contains("16 bytes"), "{e}");

    let e = registry
        .explorer("org.reverie.example.c.featnorm", "scale = lots", DIMS)
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("RV_ERR_CONFIG") && e.to_string().contains("scale = lots"),
        "{e}"
    );
    let e = ex.reward(&[], 2, 3).unwrap_err();
    assert!(e.to_string().contains("missing input tensor `feat`"), "{e}");
}

#[test]
fn c_env_runs_and_the_host_checks_its_actions() {
    let dir = tempfile::tempdir().unwrap();
    install_c_example("env_line", dir.path());
    let registry = Registry::discover(vec![dir.path().into()]).unwrap();
    let mut env = registry
        .env("org.reverie.example.c.line", "seed = 3")
        .unwrap();
    assert_eq!(
        (
            env.spec().action_dim,
            env.spec().state_dim,
            env.spec().obs_height
        ),
        (1, 2, 64)
    );
    let mut obs = env.observation_buffers();
    env.reset(&mut obs).unwrap();
    let (x0, goal) = (obs.state[0], obs.state[1]);
    assert!(
        obs.pixels.chunks(3).any(|p| p == [220, 50, 50]),
        "bead drawn"
    );
    let toward = if goal > x0 { 1.0 } else { -1.0 };
    let s = env.step(&[toward], &mut obs).unwrap();
    assert!((obs.state[0] - (x0 + 0.1 * toward).clamp(-1.0, 1.0)).abs() < 1e-6);
    assert!((s.reward - (1.0 - (obs.state[0] - goal).abs() / 2.0)).abs() < 1e-6);
    let mut steps = 1;
    while !env.step(&[0.0], &mut obs).unwrap().is_last {
        steps += 1;
    }
    assert_eq!(steps + 1, env.spec().max_steps);

    let e = env.step(&[f32::NAN], &mut obs).unwrap_err();
    assert!(e.to_string().contains("action[0] is NaN"), "{e}");
    let e = env.step(&[1.5], &mut obs).unwrap_err();
    assert!(e.to_string().contains("outside [-1, 1]"), "{e}");
    let e = env.step(&[0.1, 0.2], &mut obs).unwrap_err();
    assert!(e.to_string().contains("2 values, this env takes 1"), "{e}");
    obs.state.pop();
    let e = env.step(&[0.1], &mut obs).unwrap_err();
    assert!(e.to_string().contains("the spec needs"), "{e}");
    let mut obs = env.observation_buffers();
    let e = env.step(&[0.1], &mut obs).unwrap_err();
    assert_eq!(e.status(), Some(RV_ERR_INVALID_ARGUMENT));
    assert!(e.to_string().contains("episode is over"), "{e}");
}

#[test]
fn plugin_for_another_abi_version_is_refused_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let lib = compile_c("tests/c/abi_v2.c", &dir.path().join("libv2.so"), &[]);
    let e = Library::load(&lib).unwrap_err();
    assert!(matches!(
        e,
        PluginError::AbiVersion {
            plugin: 2,
            host: 1,
            ..
        }
    ));
    let msg = e.to_string();
    assert!(
        msg.contains("ABI version 2") && msg.contains("host speaks version 1"),
        "{msg}"
    );
}

#[test]
fn library_without_entry_symbol_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let lib = compile_c("tests/c/no_entry.c", &dir.path().join("libplain.so"), &[]);
    let msg = Library::load(&lib).unwrap_err().to_string();
    assert!(
        msg.contains("no `rv_plugin_entry` symbol") && msg.contains("libplain.so"),
        "{msg}"
    );
    let msg = Library::load(&dir.path().join("libmissing.so"))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("cannot load the library"), "{msg}");
}

#[test]
fn malformed_descriptors_and_wrong_kinds_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let lib = compile_c(
        "tests/c/bad_descriptor.c",
        &dir.path().join("libkind.so"),
        &["DEFECT=1"],
    );
    let msg = Library::load(&lib).unwrap_err().to_string();
    assert!(
        msg.contains("`org.reverie.test.bad`") && msg.contains("unknown kind 7"),
        "{msg}"
    );
    let lib = compile_c(
        "tests/c/bad_descriptor.c",
        &dir.path().join("libflag.so"),
        &["DEFECT=2"],
    );
    let msg = Library::load(&lib).unwrap_err().to_string();
    assert!(
        msg.contains("capability flag for `reward` is set but the function is NULL"),
        "{msg}"
    );
    let lib = compile_c(
        "tests/c/bad_descriptor.c",
        &dir.path().join("libshort.so"),
        &["DEFECT=3"],
    );
    let msg = Library::load(&lib).unwrap_err().to_string();
    assert!(
        msg.contains("vtable struct_size 8 is smaller than ABI 1's"),
        "{msg}"
    );
    // A vtable of ABI 1 before `regress_context` was appended loads without it: the host reads
    // no field past `struct_size` (the C file sets the field anyway), and a flag claiming it is
    // refused.
    let lib = compile_c(
        "tests/c/bad_descriptor.c",
        &dir.path().join("libold.so"),
        &["DEFECT=4"],
    );
    let loaded = Library::load(&lib).unwrap();
    assert_eq!(loaded.plugins[0].flags, 0);
    let lib = compile_c(
        "tests/c/bad_descriptor.c",
        &dir.path().join("liboldflag.so"),
        &["DEFECT=5"],
    );
    let msg = Library::load(&lib).unwrap_err().to_string();
    assert!(
        msg.contains("capability flag for `regress_context` is set but the function is NULL"),
        "{msg}"
    );

    // A well-formed plugin asked for as the wrong kind.
    let registry = Registry::discover_default().unwrap();
    let e = registry
        .env("org.reverie.explorer.random", "")
        .err()
        .unwrap();
    assert_eq!(
        e.to_string(),
        "`org.reverie.explorer.random` is an explorer plugin, not an env"
    );
    let desc = registry.descriptor("org.reverie.planner.actor").unwrap();
    let e = Explorer::create(desc, "", DIMS).err().unwrap();
    assert!(
        e.to_string()
            .contains("is a planner plugin, not an explorer"),
        "{e}"
    );
}

#[test]
fn duplicate_ids_and_bad_manifests_are_reported() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    install_c_example("explorer_featnorm", a.path());
    install_c_example("explorer_featnorm", b.path());
    let msg = Registry::discover(vec![a.path().into(), b.path().into()])
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("`org.reverie.example.c.featnorm` is provided by both"),
        "{msg}"
    );
    assert!(
        msg.contains(&a.path().display().to_string())
            && msg.contains(&b.path().display().to_string())
    );

    // A manifest that disagrees with its library fails at load, naming both sides.
    let manifest = a.path().join("libexplorer_featnorm.plugin.toml");
    let text = std::fs::read_to_string(&manifest)
        .unwrap()
        .replace("0.1.0", "9.9.9");
    std::fs::write(&manifest, text).unwrap();
    let registry = Registry::discover(vec![a.path().into()]).unwrap();
    let msg = registry
        .descriptor("org.reverie.example.c.featnorm")
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("as explorer 9.9.9 but the library says explorer 0.1.0"),
        "{msg}"
    );

    // A malformed manifest is set aside with its reason; the other plugins stay usable.
    std::fs::write(&manifest, "abi_version = \"one\"").unwrap();
    install_c_example("env_line", a.path());
    let registry = Registry::discover(vec![a.path().into()]).unwrap();
    assert_eq!(registry.listed().len(), 1);
    assert!(
        registry.skipped()[0]
            .to_string()
            .contains("malformed manifest"),
        "{:?}",
        registry.skipped()
    );
    let msg = registry
        .env("org.reverie.example.c.featnorm", "")
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("no plugin `org.reverie.example.c.featnorm`"),
        "{msg}"
    );
}

#[test]
fn a_panicking_plugin_returns_rv_err_panic_and_the_host_goes_on() {
    let lib = Library::load(&built_library("reverie_test_faulty")).unwrap();
    let desc = descriptor(&lib, "org.reverie.test.panicky");
    let mut ex = Explorer::create(desc.clone(), "", DIMS).unwrap();
    let e = ex.train(&[]).unwrap_err();
    assert_eq!(e.status(), Some(RV_ERR_PANIC));
    assert!(
        e.to_string()
            .contains("plugin panicked: index out of bounds"),
        "{e}"
    );
    let e = ex.train(&[]).unwrap_err();
    assert!(
        e.to_string()
            .contains("panicked in an earlier call; destroy this instance"),
        "{e}"
    );
    let e = Explorer::create(desc.clone(), "panic_in_create = true", DIMS)
        .err()
        .unwrap();
    assert_eq!(e.status(), Some(RV_ERR_PANIC));
    assert!(e.to_string().contains("create was told to panic"), "{e}");
    // The host, and new instances, are unaffected.
    assert!(Explorer::create(desc, "", DIMS).is_ok());
}

#[test]
fn non_finite_outputs_are_detected_and_reported() {
    let lib = Library::load(&built_library("reverie_test_faulty")).unwrap();
    let mut ex = Explorer::create(descriptor(&lib, "org.reverie.test.nan"), "", DIMS).unwrap();
    let e = ex.reward(&[], 2, 2).unwrap_err();
    assert!(matches!(e, PluginError::NonFinite { index: 1, .. }), "{e}");
    assert!(
        e.to_string()
            .contains("non-finite value (NaN) at reward[1]"),
        "{e}"
    );

    let mut planner = Planner::create(
        descriptor(&lib, "org.reverie.test.nan_planner"),
        "",
        &[-1.0],
        &[1.0],
        0,
    )
    .unwrap();
    let e = plan(&mut planner, &mut Fixed(vec![0.0]), false).unwrap_err();
    assert_eq!(e.status(), Some(RV_ERR_NON_FINITE));
    assert!(e.to_string().contains("planned action[0] is NaN"), "{e}");
}

/// A toy host model whose policy always proposes `self.0`.
struct Fixed(Vec<f32>);

/// One action planned on `model` without a budget.
fn plan(p: &mut Planner, model: &mut Fixed, explore: bool) -> Result<Vec<f32>, PluginError> {
    let mut a = vec![0.0; p.action_dim()];
    p.plan(model, explore, None, &mut a)?;
    Ok(a)
}

impl PlanningModel for Fixed {
    fn action_dim(&self) -> usize {
        self.0.len()
    }
    fn evaluate(
        &mut self,
        _a: &[f32],
        _n: usize,
        _h: usize,
        returns: &mut [f32],
    ) -> Result<(), String> {
        returns.fill(0.0);
        Ok(())
    }
    fn policy_rollout(
        &mut self,
        _n: usize,
        _h: usize,
        _s: bool,
        out: &mut [f32],
    ) -> Result<(), String> {
        if self.0.iter().any(|v| *v > 1.0) {
            return Err("policy diverged".into());
        }
        for chunk in out.chunks_mut(self.0.len()) {
            chunk.copy_from_slice(&self.0);
        }
        Ok(())
    }
}

#[test]
fn first_party_plugins_are_listed_and_work_through_the_abi() {
    let registry = Registry::discover_default().unwrap();
    let ids: Vec<&str> = registry
        .listed()
        .iter()
        .map(|l| l.plugin.id.as_str())
        .collect();
    for id in [
        "org.reverie.explorer.random",
        "org.reverie.planner.actor",
        "org.reverie.env.pointmass",
    ] {
        assert!(ids.contains(&id), "{id} missing from {ids:?}");
    }

    let mut actor = registry
        .planner("org.reverie.planner.actor", "", &[-1.0; 2], &[1.0; 2], 0)
        .unwrap();
    actor.reset().unwrap();
    assert_eq!(
        plan(&mut actor, &mut Fixed(vec![0.25, -0.5]), true).unwrap(),
        vec![0.25, -0.5]
    );
    let e = plan(&mut actor, &mut Fixed(vec![2.0, 0.0]), false).unwrap_err();
    assert!(
        e.to_string().contains("RV_ERR_HOST") && e.to_string().contains("policy diverged"),
        "{e}"
    );
    let e = plan(&mut actor, &mut Fixed(vec![0.0]), false).unwrap_err();
    assert!(
        e.to_string().contains("1 action dims, the planner 2"),
        "{e}"
    );

    let mut random = registry
        .explorer("org.reverie.explorer.random", "", DIMS)
        .unwrap();
    assert_ne!(random.descriptor().flags & RV_CAP_RANDOM_ACTIONS, 0);
    assert_eq!(random.reward(&[], 3, 5).unwrap(), vec![0.0; 15]);
    random.train(&[]).unwrap();
    let mut other = registry
        .explorer("org.reverie.explorer.random", "", DIMS)
        .unwrap();
    other.load(&random.save().unwrap()).unwrap();
    assert_eq!(
        other.train(&[]).unwrap(),
        vec![("batches".to_string(), 2.0)]
    );
    let e = registry
        .explorer("org.reverie.explorer.random", "temperature = 3", DIMS)
        .err()
        .unwrap();
    assert!(e.to_string().contains("takes no configuration"), "{e}");

    // Two env instances in one process are independent; state blobs restore an episode exactly.
    let mut a: Env = registry
        .env("org.reverie.env.pointmass", "seed = 5")
        .unwrap();
    let mut b: Env = registry
        .env("org.reverie.env.pointmass", "seed = 5")
        .unwrap();
    let (mut oa, mut ob) = (a.observation_buffers(), b.observation_buffers());
    a.reset(&mut oa).unwrap();
    b.reset(&mut ob).unwrap();
    assert_eq!(oa, ob);
    let blob = a.save().unwrap();
    let sa = a.step(&[0.7, 0.1], &mut oa).unwrap();
    b.step(&[-0.7, 0.0], &mut ob).unwrap();
    assert_ne!(oa, ob);
    b.load(&blob).unwrap();
    let sb = b.step(&[0.7, 0.1], &mut ob).unwrap();
    assert_eq!((oa, sa), (ob, sb));
}
