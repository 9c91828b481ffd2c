//! The env through its Rust API: seeded resets, time limit, action repeat, observation modes.

use reverie_env_dmc::{DmcConfig, DmcEnv, ObsOut, RenderMode, Task};

fn state_env(task: Task, seed: u64, repeat: u32) -> DmcEnv {
    DmcEnv::new(DmcConfig {
        task: task.name().into(),
        seed,
        image_size: 0,
        state: true,
        action_repeat: repeat,
        ..DmcConfig::default()
    })
    .unwrap()
}

fn initial_states(task: Task, seed: u64, n: usize) -> Vec<Vec<f64>> {
    let mut env = state_env(task, seed, 2);
    (0..n)
        .map(|_| {
            env.reset(ObsOut::default()).unwrap();
            let d = env.physics().data();
            d.qpos().iter().chain(d.qvel()).copied().collect()
        })
        .collect()
}

#[test]
fn seeded_resets_are_reproducible_and_vary() {
    for task in [
        Task::WalkerWalk,
        Task::QuadrupedJump,
        Task::JacoReachTopRight,
    ] {
        let a = initial_states(task, 11, 4);
        assert_eq!(a, initial_states(task, 11, 4), "{task:?}: same seed");
        assert_ne!(a, initial_states(task, 12, 4), "{task:?}: other seed");
        for i in 1..a.len() {
            assert_ne!(a[0], a[i], "{task:?}: episodes of one seed differ");
        }
        // reseed restarts the sequence.
        let mut env = state_env(task, 11, 2);
        env.reset(ObsOut::default()).unwrap();
        env.reseed(11);
        env.reset(ObsOut::default()).unwrap();
        let d = env.physics().data();
        let s: Vec<f64> = d.qpos().iter().chain(d.qvel()).copied().collect();
        assert_eq!(s, a[0]);
    }
}

#[test]
fn initial_states_are_valid() {
    for seed in 0..10 {
        // walker: root slides at 0, rotation in [-pi, pi], leg joints within their ranges, at rest.
        let mut env = state_env(Task::WalkerRun, seed, 2);
        env.reset(ObsOut::default()).unwrap();
        let m = env.physics().model();
        let d = env.physics().data();
        assert_eq!(&d.qpos()[..2], &[0.0, 0.0]);
        assert!(d.qpos()[2].abs() <= std::f64::consts::PI);
        for (j, r) in m.jnt_range().iter().enumerate().skip(3) {
            let q = d.qpos()[m.jnt_qposadr()[j] as usize];
            assert!(r[0] <= q && q <= r[1], "joint {j}: {q} not in {r:?}");
        }
        assert!(d.qvel().iter().all(|v| *v == 0.0));
        // quadruped: unit quaternion, joints at 0, no contacts, and 1 cm lower would touch.
        let mut env = state_env(Task::QuadrupedWalk, seed, 2);
        env.reset(ObsOut::default()).unwrap();
        let d = env.physics().data();
        let q = &d.qpos()[3..7];
        let n: f64 = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-12);
        assert!(d.qpos()[7..].iter().all(|v| *v == 0.0));
        assert_eq!(d.ffi().ncon, 0, "seed {seed}: starts in contact");
        let z = d.qpos()[2];
        assert!((0.0..2.0).contains(&z), "seed {seed}: z {z}");
        let (qpos, qvel) = (d.qpos().to_vec(), d.qvel().to_vec());
        let mut lower = qpos.clone();
        lower[2] = z - 0.01;
        if lower[2] >= 0.0 {
            env.physics_mut().set_state(&lower, &qvel).unwrap();
            assert!(
                env.physics().data().ffi().ncon > 0,
                "seed {seed}: not the lowest free height"
            );
        }
    }
}

#[test]
fn time_limit_with_uneven_action_repeat() {
    // 1000 control steps at repeat 3: 333 full agent steps, then one of a single control step.
    let mut env = state_env(Task::WalkerStand, 0, 3);
    assert_eq!(env.max_agent_steps(), 334);
    env.reset(ObsOut::default()).unwrap();
    let mut n = 0;
    loop {
        let out = env.step(&[0.0; 6], ObsOut::default()).unwrap();
        n += 1;
        if out.is_last {
            break;
        }
        assert!(n < 400);
    }
    assert_eq!(n, 334);
    assert_eq!(env.control_steps(), Some(1000));
    assert!(env.step(&[0.0; 6], ObsOut::default()).is_err());
}

#[test]
fn jaco_episodes_start_settled_and_last_250_control_steps() {
    for (k, task) in [
        Task::JacoReachTopLeft,
        Task::JacoReachTopRight,
        Task::JacoReachBottomLeft,
        Task::JacoReachBottomRight,
    ]
    .into_iter()
    .enumerate()
    {
        let mut env = state_env(task, 30 + k as u64, 2);
        assert_eq!((env.action_dim(), env.state_dim()), (9, 55));
        assert_eq!(env.max_agent_steps(), 125);
        let mut s = vec![0f32; 55];
        for _episode in 0..2 {
            env.reset(ObsOut {
                pixels: None,
                state: Some(&mut s),
            })
            .unwrap();
            let d = env.physics().data();
            assert_eq!(d.time(), 0.0, "{task:?}: the settle time is put back");
            // Layout: arm sin/cos 0..12, torques 12..18, velocities 18..24; fingers 24..27 and
            // 27..30; pinch site 30..33 and 33..42; brick velocities 42..48, quat 48..52, pos 52..55.
            // The pinch site starts in the spawn box, pointing down (its z axis along -z world).
            let (p, r) = (&s[30..33], &s[33..42]);
            assert!(p[0].abs() <= 0.1 && p[1].abs() <= 0.1 && (0.2..=0.4).contains(&p[2]));
            assert!(
                (r[8] + 1.0).abs() < 1e-6,
                "{task:?}: pinch z axis {:?}",
                &r[6..9]
            );
            // The three fingers share one grasp within their range [0.15, 1.35].
            assert!(s[24] == s[25] && s[25] == s[26] && (0.15..=1.35).contains(&s[24]));
            // The brick rests at the task's target, settled, upright with some yaw.
            let target = task.jaco_target().unwrap();
            let (v, q, pos) = (&s[42..48], &s[48..52], &s[52..55]);
            assert!(
                v.iter().all(|x| x.abs() < 1e-2),
                "{task:?}: brick moving {v:?}"
            );
            assert!(
                (q[1].abs() + q[2].abs()) < 1e-6,
                "{task:?}: brick tilted {q:?}"
            );
            assert!((pos[0] as f64 - target[0]).abs() < 1e-6);
            assert!((pos[1] as f64 - target[1]).abs() < 1e-6);
            assert!(
                pos[2] > 0.0 && pos[2] < 0.02,
                "{task:?}: brick centre at z {}",
                pos[2]
            );
            let mut n = 0;
            loop {
                let out = env.step(&[0.0; 9], ObsOut::default()).unwrap();
                n += 1;
                assert!(
                    (0.0..=2.0).contains(&out.reward),
                    "two control steps of at most 1"
                );
                if out.is_last {
                    break;
                }
            }
            assert_eq!((n, env.control_steps()), (125, Some(250)), "{task:?}");
            assert!(env.step(&[0.0; 9], ObsOut::default()).is_err());
        }
    }
}

#[test]
fn action_repeat_sums_control_step_rewards() {
    let fx_actions: Vec<[f32; 12]> = (0..10)
        .map(|t| std::array::from_fn(|i| ((t * 12 + i) as f32 * 0.37).sin()))
        .collect();
    let mut one = state_env(Task::QuadrupedWalk, 4, 1);
    let mut two = state_env(Task::QuadrupedWalk, 4, 2);
    one.reset(ObsOut::default()).unwrap();
    two.reset(ObsOut::default()).unwrap();
    for a in &fx_actions {
        let r1 = one.step(a, ObsOut::default()).unwrap().reward;
        let r2 = one.step(a, ObsOut::default()).unwrap().reward;
        let r = two.step(a, ObsOut::default()).unwrap().reward;
        assert_eq!(r, r1 + r2);
        assert_eq!(one.state_f64(), two.state_f64());
    }
}

#[test]
fn action_rescaling_maps_onto_actuator_ranges() {
    let mut env = state_env(Task::QuadrupedStand, 0, 2);
    let ranges = env.physics().ctrl_range();
    env.set_action(&[-1.0; 12]).unwrap();
    for (c, r) in env.ctrl().iter().zip(&ranges) {
        assert_eq!(*c, r[0] as f32 as f64);
    }
    env.set_action(&[1.0; 12]).unwrap();
    for (c, r) in env.ctrl().iter().zip(&ranges) {
        assert!((c - r[1]).abs() < 1e-6, "{c} vs {}", r[1]);
    }
    // Agent 0 maps to the middle of the range: lift [-1, 1.1] gives 0.05 up to float32 rounding,
    // exactly the 0.04999995231628418 that dm_control's action_scale on URLB's float32 spec gives.
    env.set_action(&[0.0; 12]).unwrap();
    assert_eq!(env.ctrl()[1], 0.04999995231628418);
    assert_eq!(env.ctrl()[0], 0.0);
}

#[test]
fn state_observation_has_the_documented_layout() {
    let mut env = state_env(Task::WalkerWalk, 2, 2);
    let mut s = vec![0f32; 24];
    env.reset(ObsOut {
        pixels: None,
        state: Some(&mut s),
    })
    .unwrap();
    let d = env.physics().data();
    assert_eq!(s[14], d.xpos()[1][2] as f32, "height after 14 orientations");
    assert_eq!(
        &s[15..],
        &d.qvel().iter().map(|v| *v as f32).collect::<Vec<_>>()[..]
    );
    // Wrong buffer sizes are errors.
    let mut short = vec![0f32; 23];
    assert!(env
        .reset(ObsOut {
            pixels: None,
            state: Some(&mut short)
        })
        .is_err());
    let mut px = vec![0u8; 64 * 64 * 3];
    assert!(env
        .reset(ObsOut {
            pixels: Some(&mut px),
            state: None
        })
        .is_err());
}

#[cfg(feature = "render")]
#[test]
fn fast_render_is_a_different_but_similar_picture() {
    let make = |mode| {
        DmcEnv::new(DmcConfig {
            task: "walker_walk".into(),
            seed: 5,
            render: mode,
            ..DmcConfig::default()
        })
        .unwrap()
    };
    let (mut a, mut b) = (make(RenderMode::Default), make(RenderMode::Fast));
    let (mut pa, mut pb) = (vec![0u8; 64 * 64 * 3], vec![0u8; 64 * 64 * 3]);
    a.reset(ObsOut {
        pixels: Some(&mut pa),
        state: None,
    })
    .unwrap();
    b.reset(ObsOut {
        pixels: Some(&mut pb),
        state: None,
    })
    .unwrap();
    assert_ne!(pa, pb);
    let mad: f64 = pa
        .iter()
        .zip(&pb)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum::<f64>()
        / pa.len() as f64;
    assert!(mad < 20.0, "fast frames differ too much: mean |d| {mad}");
    // Non-square frames and a different camera work.
    let mut env = DmcEnv::new(DmcConfig {
        task: "quadruped_run".into(),
        image_width: Some(80),
        image_height: Some(48),
        camera: Some(0),
        ..DmcConfig::default()
    })
    .unwrap();
    let mut px = vec![0u8; 80 * 48 * 3];
    env.reset(ObsOut {
        pixels: Some(&mut px),
        state: None,
    })
    .unwrap();
    assert!(px.iter().any(|v| *v > 100));
}

#[test]
fn save_and_load_continue_bitwise() {
    for task in [
        Task::WalkerFlip,
        Task::QuadrupedRun,
        Task::JacoReachBottomLeft,
    ] {
        let actions: Vec<Vec<f32>> = (0..30)
            .map(|t| {
                (0..task.domain().action_dim())
                    .map(|i| ((t * 7 + i) as f32 * 0.61).cos())
                    .collect()
            })
            .collect();
        let mut a = state_env(task, 8, 2);
        a.reset(ObsOut::default()).unwrap();
        for act in &actions[..10] {
            a.step(act, ObsOut::default()).unwrap();
        }
        let blob = a.save_state();
        let mut b = state_env(task, 99, 2);
        b.load_state(&blob).unwrap();
        assert_eq!(b.control_steps(), Some(20));
        for act in &actions[10..] {
            let ra = a.step(act, ObsOut::default()).unwrap();
            let rb = b.step(act, ObsOut::default()).unwrap();
            assert_eq!(ra, rb);
            assert_eq!(a.state_f64(), b.state_f64());
        }
        // The RNG came along: the next episodes start alike.
        a.reset(ObsOut::default()).unwrap();
        b.reset(ObsOut::default()).unwrap();
        assert_eq!(a.state_f64(), b.state_f64());
        // Malformed or foreign blobs are refused and leave the env as it was.
        let before = b.save_state();
        assert!(b.load_state(&blob[..blob.len() - 1]).is_err());
        assert!(b.load_state(b"junk").is_err());
        let mut other = state_env(Task::WalkerStand, 0, 2);
        other.reset(ObsOut::default()).unwrap();
        let err = b.load_state(&other.save_state()).unwrap_err().to_string();
        assert!(err.contains("walker_stand"), "{err}");
        assert_eq!(b.save_state(), before);
    }
}
