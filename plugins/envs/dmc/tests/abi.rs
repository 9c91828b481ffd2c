//! The plugin through its C ABI: `rv_plugin_entry` → descriptor → env vtable, as a host sees it.
//! Covers the bad-input cases (unknown task, wrong action length, NaN/inf and out-of-range
//! actions, missing asset folder); the renderer that cannot start is in `render_failure.rs`.

use std::ffi::{c_char, CStr, CString};
use std::ptr;

use reverie_sdk::*;

pub struct Plugin {
    vt: RvEnvVtable,
}

impl Plugin {
    pub fn load() -> Self {
        let mut ver = 0u32;
        let entry = unsafe { reverie_env_dmc::rv_plugin_entry(RV_ABI_VERSION, &mut ver) };
        assert!(!entry.is_null());
        assert_eq!(ver, RV_ABI_VERSION);
        let entry = unsafe { &*entry };
        assert_eq!(entry.plugin_count, 1);
        let d = unsafe { &*entry.plugins };
        assert_eq!(d.kind, RV_KIND_ENV);
        let id = unsafe { CStr::from_ptr(d.id) }.to_str().unwrap();
        assert_eq!(id, "org.reverie.env.dmc");
        let vt = unsafe { *(d.vtable as *const RvEnvVtable) };
        Plugin { vt }
    }

    /// `create`; on failure the status and the error text.
    pub fn create(&self, toml: &str) -> Result<Instance<'_>, (RvStatus, String)> {
        let c = CString::new(toml).unwrap();
        let mut inst = ptr::null_mut();
        let mut err = vec![0 as c_char; 1024];
        let st = unsafe {
            self.vt.create.unwrap()(
                ptr::null(),
                c.as_ptr(),
                &mut inst,
                err.as_mut_ptr(),
                err.len(),
            )
        };
        if st == RV_OK {
            Ok(Instance { p: self, inst })
        } else {
            assert!(inst.is_null());
            let msg = unsafe { CStr::from_ptr(err.as_ptr()) }
                .to_string_lossy()
                .into_owned();
            Err((st, msg))
        }
    }
}

pub struct Instance<'a> {
    p: &'a Plugin,
    inst: *mut RvInstance,
}

impl Instance<'_> {
    pub fn spec(&self) -> RvEnvSpec {
        let mut s = RvEnvSpec::default();
        assert_eq!(unsafe { self.p.vt.spec.unwrap()(self.inst, &mut s) }, RV_OK);
        s
    }
    fn last_error(&self) -> String {
        let e = unsafe { self.p.vt.last_error.unwrap()(self.inst) };
        unsafe { CStr::from_ptr(e) }.to_string_lossy().into_owned()
    }
    fn obs(px: &mut [u8], st: &mut [f32]) -> RvObs {
        RvObs {
            struct_size: size_of::<RvObs>() as u32,
            pixels: if px.is_empty() {
                ptr::null_mut()
            } else {
                px.as_mut_ptr()
            },
            state: if st.is_empty() {
                ptr::null_mut()
            } else {
                st.as_mut_ptr()
            },
        }
    }
    pub fn reset(&mut self, px: &mut [u8], st: &mut [f32]) -> Result<(), (RvStatus, String)> {
        let o = Self::obs(px, st);
        match unsafe { self.p.vt.reset.unwrap()(self.inst, &o) } {
            RV_OK => Ok(()),
            s => Err((s, self.last_error())),
        }
    }
    pub fn step(
        &mut self,
        a: &[f32],
        px: &mut [u8],
        st: &mut [f32],
    ) -> Result<RvStepResult, (RvStatus, String)> {
        let o = Self::obs(px, st);
        let mut r = RvStepResult::default();
        match unsafe { self.p.vt.step.unwrap()(self.inst, a.as_ptr(), a.len() as u32, &o, &mut r) }
        {
            RV_OK => Ok(r),
            s => Err((s, self.last_error())),
        }
    }
}

impl Instance<'_> {
    pub fn save(&self) -> Vec<u8> {
        unsafe extern "C" fn write(
            ctx: *mut std::ffi::c_void,
            data: *const u8,
            len: usize,
        ) -> RvStatus {
            let v = unsafe { &mut *(ctx as *mut Vec<u8>) };
            v.extend_from_slice(unsafe { std::slice::from_raw_parts(data, len) });
            RV_OK
        }
        let mut buf = Vec::<u8>::new();
        let w = RvWriter {
            struct_size: size_of::<RvWriter>() as u32,
            ctx: &mut buf as *mut Vec<u8> as *mut _,
            write: Some(write),
        };
        assert_eq!(unsafe { self.p.vt.save.unwrap()(self.inst, &w) }, RV_OK);
        buf
    }
    pub fn load(&mut self, blob: &[u8]) -> Result<(), (RvStatus, String)> {
        match unsafe { self.p.vt.load.unwrap()(self.inst, blob.as_ptr(), blob.len()) } {
            RV_OK => Ok(()),
            s => Err((s, self.last_error())),
        }
    }
}

impl Drop for Instance<'_> {
    fn drop(&mut self) {
        unsafe { self.p.vt.destroy.unwrap()(self.inst) }
    }
}

#[test]
fn spec_and_an_episode_through_the_abi() {
    let p = Plugin::load();
    let mut env = p
        .create("task = \"quadruped_walk\"\nseed = 3\nimage_size = 0\nstate = true\naction_repeat = 4\n")
        .unwrap();
    let s = env.spec();
    assert_eq!(
        (
            s.action_dim,
            s.state_dim,
            s.obs_height,
            s.obs_channels,
            s.action_repeat,
            s.max_steps
        ),
        (12, 78, 0, 0, 4, 250)
    );
    let mut st = vec![0f32; 78];
    env.reset(&mut [], &mut st).unwrap();
    let mut total = 0.0;
    for t in 0..250 {
        let r = env.step(&[0.0; 12], &mut [], &mut st).unwrap();
        assert_eq!(r.discount, 1.0);
        assert_eq!(r.is_terminal, 0);
        assert_eq!(r.is_last == 1, t == 249, "is_last at agent step {t}");
        assert!(st.iter().all(|v| v.is_finite()));
        total += r.reward;
    }
    assert!(total > 0.0 && total <= 1000.0, "return {total}");
    // After the time limit, stepping is an error until the next reset.
    let (code, msg) = env.step(&[0.0; 12], &mut [], &mut st).unwrap_err();
    assert_eq!(code, RV_ERR_INVALID_ARGUMENT);
    assert!(msg.contains("call reset"), "{msg}");
    env.reset(&mut [], &mut st).unwrap();
    env.step(&[0.0; 12], &mut [], &mut st).unwrap();
}

#[test]
fn empty_config_is_walker_walk_from_pixels() {
    let p = Plugin::load();
    let env = p.create("").unwrap();
    let s = env.spec();
    assert_eq!(
        (s.action_dim, s.obs_height, s.obs_width, s.obs_channels),
        (6, 64, 64, 3)
    );
    assert_eq!((s.state_dim, s.action_repeat, s.max_steps), (0, 2, 500));
}

#[test]
fn reward_free_mode_reports_zero() {
    let p = Plugin::load();
    let mut env = p
        .create("task = \"walker_stand\"\nimage_size = 0\nstate = true\nreward_free = true\n")
        .unwrap();
    let mut st = vec![0f32; 24];
    env.reset(&mut [], &mut st).unwrap();
    for _ in 0..20 {
        assert_eq!(env.step(&[0.1; 6], &mut [], &mut st).unwrap().reward, 0.0);
    }
}

#[test]
fn unknown_task_and_bad_config_are_config_errors() {
    let p = Plugin::load();
    let (code, msg) = p.create("task = \"walker_dance\"\n").err().unwrap();
    assert_eq!(code, RV_ERR_CONFIG);
    assert!(
        msg.contains("unknown task") && msg.contains("walker_flip"),
        "{msg}"
    );
    let (code, msg) = p
        .create("task = \"walker_walk\"\nimage_sise = 64\n")
        .err()
        .unwrap();
    assert_eq!(code, RV_ERR_CONFIG);
    assert!(msg.contains("image_sise"), "{msg}");
    let (code, _) = p.create("task = \"\"\n").err().unwrap();
    assert_eq!(code, RV_ERR_CONFIG);
    let (code, msg) = p
        .create("task = \"walker_walk\"\nimage_size = 0\nstate = false\n")
        .err()
        .unwrap();
    assert_eq!(code, RV_ERR_CONFIG);
    assert!(msg.contains("no observation"), "{msg}");
    let (code, msg) = p
        .create("task = \"quadruped_run\"\ncamera = 9\n")
        .err()
        .unwrap();
    assert_eq!(code, RV_ERR_CONFIG);
    assert!(msg.contains("camera 9"), "{msg}");
    let (code, _) = p
        .create("task = \"walker_run\"\nseed = 5000000000\nimage_size = 0\nstate = true\n")
        .err()
        .unwrap();
    assert_eq!(code, RV_ERR_CONFIG);
}

#[cfg(feature = "render")]
#[test]
fn a_jaco_episode_through_the_abi() {
    let p = Plugin::load();
    let mut env = p
        .create("task = \"jaco_reach_bottom_left\"\nseed = 2\nstate = true\n")
        .unwrap();
    let s = env.spec();
    assert_eq!(
        (
            s.action_dim,
            s.state_dim,
            s.obs_height,
            s.obs_width,
            s.obs_channels
        ),
        (9, 55, 64, 64, 3)
    );
    assert_eq!((s.action_repeat, s.max_steps), (2, 125));
    let (mut px, mut st) = (vec![0u8; 64 * 64 * 3], vec![0f32; 55]);
    env.reset(&mut px, &mut st).unwrap();
    assert!(distinct_colours(&px) > 50, "jaco frame looks flat");
    // A walker-sized action is refused, naming the sizes; the episode goes on.
    let (code, msg) = env.step(&[0.0; 6], &mut px, &mut st).unwrap_err();
    assert_eq!(code, RV_ERR_INVALID_ARGUMENT);
    assert!(msg.contains("6 values") && msg.contains("takes 9"), "{msg}");
    let mut total = 0.0;
    for t in 0..125 {
        let a: Vec<f32> = (0..9).map(|i| (0.1 * (t * 9 + i) as f32).sin()).collect();
        let r = env.step(&a, &mut px, &mut st).unwrap();
        assert_eq!(r.is_last == 1, t == 124, "is_last at agent step {t}");
        assert!(st.iter().all(|v| v.is_finite()));
        total += r.reward;
    }
    assert!((0.0..=250.0).contains(&total), "return {total}");
}

#[test]
fn a_missing_jaco_scene_names_the_set_up_script() {
    let p = Plugin::load();
    let empty = std::env::temp_dir().join(format!("reverie-no-jaco-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let cfg = format!(
        "task = \"jaco_reach_top_left\"\nimage_size = 0\nstate = true\nassets_dir = \"{}\"\n",
        empty.display()
    );
    let (code, msg) = p.create(&cfg).err().unwrap();
    assert_eq!(code, RV_ERR_IO);
    assert!(
        msg.contains("jaco/jaco_reach.xml") && msg.contains("setup-mujoco.sh"),
        "{msg}"
    );
    std::fs::remove_dir_all(&empty).unwrap();
}

#[test]
fn missing_asset_folder_is_an_io_error() {
    let p = Plugin::load();
    let (code, msg) = p
        .create("task = \"walker_walk\"\nimage_size = 0\nstate = true\nassets_dir = \"/nonexistent/dmc\"\n")
        .err()
        .unwrap();
    assert_eq!(code, RV_ERR_IO);
    assert!(
        msg.contains("/nonexistent/dmc") && msg.contains("setup-mujoco.sh"),
        "{msg}"
    );
}

#[test]
fn bad_actions_are_errors_and_leave_the_env_usable() {
    let p = Plugin::load();
    let mut env = p
        .create("task = \"walker_walk\"\nimage_size = 0\nstate = true\n")
        .unwrap();
    let mut st = vec![0f32; 24];
    env.reset(&mut [], &mut st).unwrap();
    let before = st.clone();
    let cases: [(&[f32], RvStatus, &str); 6] = [
        (&[0.0; 5], RV_ERR_INVALID_ARGUMENT, "5 values"),
        (&[0.0; 7], RV_ERR_INVALID_ARGUMENT, "7 values"),
        (
            &[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0],
            RV_ERR_NON_FINITE,
            "action[2]",
        ),
        (
            &[f32::INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0],
            RV_ERR_NON_FINITE,
            "action[0]",
        ),
        (
            &[0.0, 0.0, 0.0, 0.0, 0.0, -1.5],
            RV_ERR_INVALID_ARGUMENT,
            "outside [-1, 1]",
        ),
        (
            &[0.0, 1.0001, 0.0, 0.0, 0.0, 0.0],
            RV_ERR_INVALID_ARGUMENT,
            "action[1]",
        ),
    ];
    for (a, want, text) in cases {
        let (code, msg) = env.step(a, &mut [], &mut st).unwrap_err();
        assert_eq!(code, want, "{a:?}: {msg}");
        assert!(msg.contains(text), "{a:?}: {msg}");
        assert_eq!(
            st, before,
            "a rejected action must not touch the observation"
        );
    }
    // The bounds themselves are valid, and the env still steps.
    env.step(&[1.0, -1.0, 1.0, -1.0, 1.0, -1.0], &mut [], &mut st)
        .unwrap();
    assert_ne!(st, before);
}

#[test]
fn step_before_reset_is_an_error() {
    let p = Plugin::load();
    let mut env = p
        .create("task = \"quadruped_stand\"\nimage_size = 0\nstate = true\n")
        .unwrap();
    let (code, msg) = env
        .step(&[0.0; 12], &mut [], &mut vec![0f32; 78])
        .unwrap_err();
    assert_eq!(code, RV_ERR_INVALID_ARGUMENT);
    assert!(msg.contains("reset"), "{msg}");
}

#[cfg(feature = "render")]
#[test]
fn several_pixel_envs_in_one_process() {
    let p = Plugin::load();
    let mut a = p.create("task = \"walker_run\"\nseed = 1\n").unwrap();
    let mut b = p
        .create("task = \"quadruped_jump\"\nseed = 1\nimage_size = 48\nstate = true\n")
        .unwrap();
    let mut c = p.create("task = \"walker_run\"\nseed = 1\n").unwrap();
    assert_eq!(a.spec().obs_height, 64);
    assert_eq!((b.spec().obs_width, b.spec().state_dim), (48, 78));
    let (mut pa, mut pb, mut pc) = (
        vec![0u8; 64 * 64 * 3],
        vec![0u8; 48 * 48 * 3],
        vec![0u8; 64 * 64 * 3],
    );
    let mut sb = vec![0f32; 78];
    a.reset(&mut pa, &mut []).unwrap();
    b.reset(&mut pb, &mut sb).unwrap();
    c.reset(&mut pc, &mut []).unwrap();
    for t in 0..5 {
        let x = 0.3 * (t as f32).sin();
        a.step(&[x; 6], &mut pa, &mut []).unwrap();
        b.step(&[-x; 12], &mut pb, &mut sb).unwrap();
        c.step(&[x; 6], &mut pc, &mut []).unwrap();
        // Same config and seed: same frames, whatever the other renderers did in between.
        assert_eq!(pa, pc, "step {t}");
    }
    assert!(distinct_colours(&pa) > 50, "walker frame looks flat");
    assert!(distinct_colours(&pb) > 50, "quadruped frame looks flat");
}

#[test]
fn save_and_load_through_the_abi() {
    let p = Plugin::load();
    let cfg = "task = \"walker_walk\"\nimage_size = 0\nstate = true\n";
    let mut a = p.create(cfg).unwrap();
    let mut b = p.create(cfg).unwrap();
    let (mut sa, mut sb) = (vec![0f32; 24], vec![0f32; 24]);
    a.reset(&mut [], &mut sa).unwrap();
    a.step(&[0.5; 6], &mut [], &mut sa).unwrap();
    let blob = a.save();
    b.load(&blob).unwrap();
    let ra = a.step(&[-0.2; 6], &mut [], &mut sa).unwrap();
    let rb = b.step(&[-0.2; 6], &mut [], &mut sb).unwrap();
    assert_eq!((ra.reward, &sa), (rb.reward, &sb));
    let (code, msg) = b.load(b"not a state").unwrap_err();
    assert_eq!(code, RV_ERR_STATE);
    assert!(msg.contains("dmc state"), "{msg}");
}

#[cfg(feature = "render")]
#[test]
fn pixel_envs_on_several_threads() {
    // Each thread creates, uses and destroys its own instance (an instance stays on its thread:
    // MjRenderer's GL context is bound to it). Same config and seed: same frames on every thread.
    let frames: Vec<Vec<u8>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..3)
            .map(|_| {
                s.spawn(|| {
                    let p = Plugin::load();
                    let mut env = p
                        .create("task = \"quadruped_stand\"\nseed = 2\nimage_size = 32\n")
                        .unwrap();
                    let mut px = vec![0u8; 32 * 32 * 3];
                    env.reset(&mut px, &mut []).unwrap();
                    for t in 0..4 {
                        env.step(&[0.2 * t as f32; 12], &mut px, &mut []).unwrap();
                    }
                    px
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(frames.iter().all(|f| f == &frames[0]));
    // Equal frames prove nothing if they are all blank.
    assert!(
        distinct_colours(&frames[0]) > 20,
        "quadruped frame looks flat"
    );
}

/// Colours in an RGB frame (a rendered scene has many; a failed render one or two).
fn distinct_colours(px: &[u8]) -> usize {
    px.chunks(3)
        .map(|p| [p[0], p[1], p[2]])
        .collect::<std::collections::HashSet<_>>()
        .len()
}

#[cfg(feature = "render")]
#[test]
fn pixel_env_used_from_another_thread_is_a_clear_error() {
    struct Moved(Instance<'static>);
    // SAFETY (test): the instance is used by one thread at a time, as the ABI requires; this
    // checks what the plugin says when that thread is not the one that created it.
    unsafe impl Send for Moved {}
    let p: &'static Plugin = Box::leak(Box::new(Plugin::load()));
    let mut env = Moved(p.create("task = \"walker_run\"\n").unwrap());
    let mut px = vec![0u8; 64 * 64 * 3];
    env.0.reset(&mut px, &mut []).unwrap();
    let (code, msg) = std::thread::spawn(move || {
        let mut env = env;
        let mut px = vec![0u8; 64 * 64 * 3];
        env.0.step(&[0.0; 6], &mut px, &mut []).unwrap_err()
    })
    .join()
    .unwrap();
    assert_eq!(code, RV_ERR_IO);
    assert!(msg.contains("thread that created it"), "{msg}");
}

#[test]
fn an_unstamped_observation_struct_is_refused_before_stepping() {
    let p = Plugin::load();
    let mut env = p
        .create("task = \"walker_walk\"\nimage_size = 0\nstate = true\n")
        .unwrap();
    let mut st = vec![0f32; 24];
    env.reset(&mut [], &mut st).unwrap();
    let before = st.clone();
    let a = [0.5f32; 6];
    for size in [0u32, 3, 8] {
        let o = RvObs {
            struct_size: size,
            ..Instance::obs(&mut [], &mut st)
        };
        let mut r = RvStepResult::default();
        let code = unsafe { env.p.vt.step.unwrap()(env.inst, a.as_ptr(), 6, &o, &mut r) };
        assert_eq!(code, RV_ERR_ABI, "struct_size {size}");
        let msg = env.last_error();
        assert!(
            msg.starts_with(&format!(
                "obs: struct_size {size} is smaller than the 24 bytes"
            )),
            "{msg}"
        );
        assert_eq!(r, RvStepResult::default(), "no result written");
        let o = RvObs {
            struct_size: size,
            ..Instance::obs(&mut [], &mut st)
        };
        assert_eq!(unsafe { env.p.vt.reset.unwrap()(env.inst, &o) }, RV_ERR_ABI);
    }
    assert_eq!(st, before, "a refused call must not touch the observation");
    env.step(&a, &mut [], &mut st).unwrap();
    assert_ne!(st, before, "the env still steps");
}
