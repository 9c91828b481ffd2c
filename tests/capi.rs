//! The C embedding API (runtime/capi, `sdk/include/reverie_agent.h`) as a C host uses it:
//! `examples/c/host.c` runs tiny point-mass checkpoints and gets the returns the Rust step API
//! gets, `tests/c/agent_bad_input.c` makes every bad call a C host can make, and the handle table
//! is exercised from Rust through `libreverie_c.so`.

use std::collections::HashMap;
use std::ffi::{c_char, c_void, CStr, CString};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use reverie_tests::{
    build_dir, built_library, host_summary, rust_returns, train_tiny, workspace, POINTMASS,
};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

/// The env configs of the `tiny` and `tiny-pixels` presets (configs/); the state one with a
/// wider reward, so that a barely trained agent's return still depends on every step it takes.
const STATE_ENV: &str =
    "image_size = 0\nstate = true\naction_repeat = 2\nmax_steps = 100\nreward_width = 1.0";
const PIXEL_ENV: &str =
    "image_size = 32\nstate = false\naction_repeat = 2\nmax_steps = 100\nreward_width = 0.25";

/// A 600-frame point-mass run of `preset` in `root/<preset>`.
fn train(root: &Path, preset: &str) -> PathBuf {
    let run = root.join(preset);
    train_tiny(&run, preset);
    run
}

/// Compiles a C program (relative to the workspace) against sdk/include, linked with
/// libreverie_c from the build folder.
fn compile_program(src: &str, out: &Path) -> PathBuf {
    built_library("reverie_c");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let build = build_dir();
    let status = Command::new(&cc)
        .args(["-O1", "-std=c11", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(workspace().join("sdk/include"))
        .arg(workspace().join(src))
        .arg("-o")
        .arg(out)
        .arg("-L")
        .arg(&build)
        .arg("-lreverie_c")
        .arg(format!("-Wl,-rpath,{}", build.display()))
        .args(["-ldl", "-lm"])
        .status()
        .unwrap_or_else(|e| panic!("cannot run `{cc}`: {e}"));
    assert!(status.success(), "{cc} failed on {src}");
    out.to_path_buf()
}

#[test]
fn the_c_host_runs_checkpoints_as_the_rust_api_does() {
    let root = tempfile::tempdir().unwrap();
    let host = compile_program("examples/c/host.c", &root.path().join("host"));
    let plugin = built_library("reverie_env_pointmass");
    for (preset, env_config) in [("tiny", STATE_ENV), ("tiny-pixels", PIXEL_ENV)] {
        let run = train(root.path(), preset);
        let out = Command::new(&host)
            .arg(&run)
            .arg(&plugin)
            .arg("2")
            .arg("")
            .arg(env_config)
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{preset}: {stdout}{stderr}");
        let summary = host_summary(&stdout);
        assert_eq!(summary["episodes"], 2.0, "{stdout}");
        let (ret, p50, p99) = (
            summary["return_mean"],
            summary["step_ms_p50"],
            summary["step_ms_p99"],
        );
        assert!(ret.is_finite() && ret >= 0.0, "{stdout}");
        assert!(
            p50.is_finite() && p50 > 0.0 && p99 >= p50 && p99.is_finite(),
            "{stdout}"
        );
        // The same trajectories: host.c prints each return with %.6f, as Rust's {:.6} does.
        let returns: Vec<&str> = stdout
            .lines()
            .filter_map(|l| l.strip_prefix("episode "))
            .map(|l| l.split_whitespace().nth(2).unwrap())
            .collect();
        let expected = rust_returns(&run, env_config, 2);
        assert!(
            expected.iter().all(|r| *r > 1.0),
            "{preset}: returns {expected:?} are too small to compare"
        );
        let expected: Vec<String> = expected.iter().map(|r| format!("{r:.6}")).collect();
        assert_eq!(returns, expected, "{preset}: C host vs the Rust step API");
        eprintln!("{preset}: {}", stdout.lines().last().unwrap());
        // Given no env config, the host runs the env the checkpoint names with the config it
        // records (rv_agent_env_config): the returns of the Rust API on that config.
        let out = Command::new(&host)
            .arg(&run)
            .arg(&plugin)
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .unwrap();
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        assert!(out.status.success(), "{preset}: {stdout}{stderr}");
        assert!(stderr.contains(POINTMASS), "{stderr}");
        let recorded = reverie::Agent::open(&run, reverie::AgentOptions::default())
            .unwrap()
            .spec()
            .env_config
            .clone();
        let expected = format!("{:.6}", rust_returns(&run, &recorded, 1)[0]);
        let got = stdout
            .lines()
            .find_map(|l| l.strip_prefix("episode 0 return "));
        assert_eq!(got, Some(expected.as_str()), "{preset}: {stdout}");
    }
}

/// Rewrites a safetensors file with `edit` applied to its metadata and, with `nan_in`, a NaN
/// planted at index 7 of the first f32 tensor whose name starts with it; returns that tensor's name.
fn rewrite(
    src: &Path,
    dst: &Path,
    edit: impl FnOnce(&mut HashMap<String, String>),
    nan_in: Option<&str>,
) -> Option<String> {
    let bytes = std::fs::read(src).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut metadata = header.metadata().clone().unwrap_or_default();
    edit(&mut metadata);
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = SafeTensors::deserialize(&bytes)
        .unwrap()
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let planted = nan_in.map(|prefix| {
        let t = tensors
            .iter_mut()
            .find(|t| t.0.starts_with(prefix) && t.1 == Dtype::F32 && t.3.len() >= 32)
            .expect("a tensor to plant the NaN in");
        t.3[28..32].copy_from_slice(&f32::NAN.to_le_bytes());
        t.0.clone()
    });
    let views = tensors
        .iter()
        .map(|(n, d, s, b)| (n.as_str(), TensorView::new(*d, s.clone(), b).unwrap()));
    std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
    std::fs::write(dst, safetensors::serialize(views, Some(metadata)).unwrap()).unwrap();
    planted
}

#[test]
fn bad_calls_from_c_fail_with_a_status_and_a_message() {
    let root = tempfile::tempdir().unwrap();
    let r = root.path();
    let program = compile_program("tests/c/agent_bad_input.c", &r.join("agent_bad_input"));
    let (state_run, pixel_run) = (r.join("tiny"), r.join("tiny-pixels"));
    let good = train_tiny(&state_run, "tiny");
    train_tiny(&pixel_run, "tiny-pixels");
    let bytes = std::fs::read(&good).unwrap();

    let missing = r.join("missing/agent.safetensors");
    let not_safetensors = r.join("text/agent.safetensors");
    std::fs::create_dir_all(not_safetensors.parent().unwrap()).unwrap();
    std::fs::write(&not_safetensors, "this is not a checkpoint\n").unwrap();
    let truncated = r.join("truncated/agent.safetensors");
    std::fs::create_dir_all(truncated.parent().unwrap()).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let nan = r.join("nan/agent.safetensors");
    let tensor = rewrite(&good, &nan, |_| {}, Some("actor.")).unwrap();
    let v99 = r.join("v99/agent.safetensors");
    rewrite(
        &good,
        &v99,
        |m| {
            m.insert("format_version".into(), "99".into());
        },
        None,
    );

    let out = Command::new(&program)
        .arg(&state_run)
        .arg(&pixel_run)
        .args([&missing, &not_safetensors, &truncated, &nan])
        .arg(&tensor)
        .arg(&v99)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.ends_with("0 failed\n"), "{stdout}");
    eprintln!("{stdout}");
    for case in [
        "open_null_checkpoint",
        "open_null_out",
        "open_missing_file",
        "open_not_safetensors",
        "open_truncated",
        "open_nan_weight",
        "open_format_99",
        "step_null_obs",
        "step_short_state",
        "step_nan_state",
        "step_small_action_capacity",
        "pixels_short",
        "get_state_query",
        "restore_repeats_the_step",
        "set_state_garbage",
        "step_after_close",
        "close_twice",
        "old_handle_after_reuse",
        "never_opened",
    ] {
        assert!(
            stdout
                .lines()
                .any(|l| l == format!("ok {case}") || l.starts_with(&format!("ok {case}: "))),
            "{case} did not run: {stdout}"
        );
    }
}

/// `rv_agent_obs_t` (its layout is checked against the C compiler's in agent_bad_input.c).
#[repr(C)]
struct Obs {
    struct_size: u32,
    pixels: *const u8,
    pixels_len: usize,
    state: *const f32,
    state_len: usize,
}

/// The handful of libreverie_c functions the handle-table test calls.
#[derive(Clone, Copy)]
struct Api {
    open: unsafe extern "C" fn(*const c_char, *const c_void, *mut u64, *mut c_char, usize) -> i32,
    step: unsafe extern "C" fn(u64, *const Obs, *mut f32, usize) -> i32,
    close: extern "C" fn(u64) -> i32,
    last_error: extern "C" fn(u64) -> *const c_char,
}

const RV_OK: i32 = reverie_sdk::RV_OK;
const RV_ERR_INVALID_ARGUMENT: i32 = reverie_sdk::RV_ERR_INVALID_ARGUMENT;
const RV_ERR_BUSY: i32 = 100;

impl Api {
    fn load(lib: &libloading::Library) -> Self {
        // SAFETY: the symbols have these signatures in reverie_agent.h.
        unsafe {
            Api {
                open: *lib.get(b"rv_agent_open\0").unwrap(),
                step: *lib.get(b"rv_agent_step\0").unwrap(),
                close: *lib.get(b"rv_agent_close\0").unwrap(),
                last_error: *lib.get(b"rv_agent_last_error\0").unwrap(),
            }
        }
    }

    fn open(&self, run: &Path) -> u64 {
        let path = CString::new(run.to_str().unwrap()).unwrap();
        let (mut h, mut err) = (0u64, [0 as c_char; 512]);
        // SAFETY: a NUL-terminated path, NULL options, valid out and error buffers.
        let st = unsafe {
            (self.open)(
                path.as_ptr(),
                std::ptr::null(),
                &mut h,
                err.as_mut_ptr(),
                512,
            )
        };
        // SAFETY: the library NUL-terminates the message within the buffer.
        let msg = unsafe { CStr::from_ptr(err.as_ptr()) };
        assert_eq!(st, RV_OK, "{msg:?}");
        h
    }

    /// One step on state `s`: the status and the action.
    fn step(&self, h: u64, s: &[f32; 6]) -> (i32, [f32; 2]) {
        let obs = Obs {
            struct_size: std::mem::size_of::<Obs>() as u32,
            pixels: std::ptr::null(),
            pixels_len: 0,
            state: s.as_ptr(),
            state_len: 6,
        };
        let mut a = [0f32; 2];
        // SAFETY: a stamped observation and a 2-float action buffer, valid during the call.
        (unsafe { (self.step)(h, &obs, a.as_mut_ptr(), 2) }, a)
    }

    fn message(&self, h: u64) -> String {
        // SAFETY: never NULL, NUL-terminated, valid until this thread's next call.
        unsafe { CStr::from_ptr((self.last_error)(h)) }
            .to_string_lossy()
            .into_owned()
    }
}

/// Observation t of a fixed sequence.
fn obs_at(t: usize) -> [f32; 6] {
    let x = t as f32 * 0.01;
    [0.5 - x, -0.3 + x, 0.1, -0.1, 0.2, 0.4 - x]
}

#[test]
fn the_handle_table_keeps_agents_apart_across_threads() {
    let root = tempfile::tempdir().unwrap();
    let run = train(root.path(), "tiny");
    // SAFETY: libreverie_c runs no code at load beyond Rust's runtime set-up.
    let lib = unsafe { libloading::Library::new(built_library("reverie_c")) }.unwrap();
    let api = Api::load(&lib);

    // Closing one agent leaves the other working; the closed handle is refused.
    let (a, b) = (api.open(&run), api.open(&run));
    assert_ne!(a, b);
    assert_eq!(api.step(a, &obs_at(0)).0, RV_OK, "{}", api.message(a));
    assert_eq!((api.close)(a), RV_OK);
    assert_eq!(api.step(b, &obs_at(0)).0, RV_OK, "{}", api.message(b));
    assert_eq!(api.step(a, &obs_at(0)).0, RV_ERR_INVALID_ARGUMENT);
    assert!(api.message(a).contains("was closed"), "{}", api.message(a));
    assert_eq!((api.close)(b), RV_OK);

    // Two agents stepped on two threads at once act exactly as one agent stepped alone.
    const STEPS: usize = 150;
    let alone: Vec<[f32; 2]> = {
        let h = api.open(&run);
        let acts = (0..STEPS).map(|t| api.step(h, &obs_at(t)).1).collect();
        assert_eq!((api.close)(h), RV_OK);
        acts
    };
    let (b, c) = (api.open(&run), api.open(&run));
    std::thread::scope(|s| {
        for h in [b, c] {
            let alone = &alone;
            s.spawn(move || {
                for (t, want) in alone.iter().enumerate() {
                    let (st, got) = api.step(h, &obs_at(t));
                    assert_eq!(st, RV_OK, "{}", api.message(h));
                    assert_eq!(&got, want, "agent {h} at step {t}");
                }
            });
        }
    });

    // Two threads on one agent: each overlapping call is refused with RV_ERR_BUSY, every other
    // call succeeds; nothing else ever comes back.
    let busy = AtomicUsize::new(0);
    let deadline = Instant::now() + Duration::from_secs(20);
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                while busy.load(Ordering::Relaxed) < 3 && Instant::now() < deadline {
                    match api.step(c, &obs_at(0)).0 {
                        RV_OK => {}
                        RV_ERR_BUSY => {
                            let m = api.message(0);
                            assert!(m.contains("another thread is inside a call"), "{m}");
                            busy.fetch_add(1, Ordering::Relaxed);
                        }
                        st => panic!("status {st}: {}", api.message(c)),
                    }
                }
            });
        }
    });
    assert!(
        busy.load(Ordering::Relaxed) >= 3,
        "no overlapping call was refused in 20 s"
    );
    assert_eq!((api.close)(b), RV_OK);
    assert_eq!((api.close)(c), RV_OK);
    assert_eq!((api.close)(c), RV_ERR_INVALID_ARGUMENT);
}
