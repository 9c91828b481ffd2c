//! Parity with dm_control 1.0.50 (+ URLB's task code and wrappers), against the fixture that
//! `scripts/record_dmc_fixture.py` recorded with the same libmujoco 3.17.0.
//!
//! Tolerances (documented in plugins/envs/dmc/README.md):
//! - seeded initial states: bitwise (the NumPy RandomState port and dm_control's reset logic);
//! - controls after action rescaling: bitwise;
//! - state observations and summed rewards over 40 agent steps: |Δ| ≤ 1e-9 · max(1, |x|).
//!   The observation entries that are raw MuJoCo state (all of walker's; quadruped's joint
//!   positions/velocities, activations, velocimeter, upright and IMU) must be bitwise equal:
//!   the trajectories are identical (the same libmujoco, the same stepping). Measured otherwise:
//!   the worst observation/reward difference is 2.2e-16 relative, from NumPy's SIMD `arcsinh`/
//!   `exp` on AVX-512 versus glibc's;
//! - frames (64×64, default look): mean |Δ| < 1 and PSNR > 35 dB; measured byte-identical.
//!
//! Jaco differs in one way: its episode start solves inverse kinematics (NumPy's LAPACK `solve`
//! and `lstsq` there, a 6×6 LU and Jacobi eigen-solve here), so its seeded initial states are
//! compared within `JACO_INIT_TOL` instead of bitwise, and its replay starts from the plugin's
//! own seeded reset (which also leaves MuJoCo's solver warm start as dm_control's does).

mod common;

use reverie_env_dmc::{DmcConfig, DmcEnv, Domain, ObsOut, Task};

const TOL: f64 = 1e-9;
/// Jaco's seeded initial states, absolute: the arm and fingers (the IK's result) and the brick,
/// whose looser bounds come from NumPy's 1-D `dot` rounding differently per CPU — FMA-accumulated
/// on the AVX-512 machine that recorded the walker and quadruped fixtures (what `libm::dot_norm`
/// follows, bitwise there), a plain sequential sum on the AVX2 machine that recorded Jaco's (0 of
/// 5,000 random 4-vectors differ from that there). The brick's yaw quaternion is normalised by that
/// norm; where the two orders differ by an ulp, the brick settles with a tilt of 1e-11..1e-9 on
/// one side and drifts up to 3e-9 m, 8e-7 m/s. Measured on the 240 starts of `jaco_inits.json`:
/// 228 within 1e-14, the other 12 (three seed/episode pairs, in all four tasks) only in the brick;
/// with a sequential norm in `z_rotation` all 240 are within 1.8e-15 (tried, not kept: the plugin
/// has one NumPy norm). Observations and rewards along the replay are relative, as `TOL`.
const JACO_ROBOT_TOL: f64 = 1e-12;
const JACO_BRICK_QPOS_TOL: f64 = 1e-8;
const JACO_BRICK_QVEL_TOL: f64 = 2e-6;
const JACO_TOL: f64 = 1e-6;
/// qpos / qvel entries of the arm and fingers (the brick's free joint follows).
const JACO_ROBOT: usize = 9;

/// (robot, brick qpos, brick qvel) absolute differences of a Jaco start from dm_control's.
fn jaco_start_err(p: &reverie_env_dmc::physics::Physics, qpos: &[f64], qvel: &[f64]) -> [f64; 3] {
    let (q, v) = (p.data().qpos(), p.data().qvel());
    let robot = common::max_abs_err(&q[..JACO_ROBOT], &qpos[..JACO_ROBOT])
        .max(common::max_abs_err(&v[..JACO_ROBOT], &qvel[..JACO_ROBOT]));
    [
        robot,
        common::max_abs_err(&q[JACO_ROBOT..], &qpos[JACO_ROBOT..]),
        common::max_abs_err(&v[JACO_ROBOT..], &qvel[JACO_ROBOT..]),
    ]
}

fn jaco_start_ok(e: [f64; 3]) -> bool {
    e[0] <= JACO_ROBOT_TOL && e[1] <= JACO_BRICK_QPOS_TOL && e[2] <= JACO_BRICK_QVEL_TOL
}

/// The observation and reward tolerance of a task.
fn tol(task: Task) -> f64 {
    if is_jaco(task) {
        JACO_TOL
    } else {
        TOL
    }
}

fn is_jaco(task: Task) -> bool {
    task.domain() == Domain::Jaco
}

/// Starts the fixture's replay: from dm_control's recorded first state, or for Jaco from the
/// seed (the recorded state is the seed's first episode either way).
fn start(env: &mut DmcEnv, task: Task, fx: &common::Fixture, obs: ObsOut<'_>) {
    if is_jaco(task) {
        env.reset(obs).unwrap();
    } else {
        env.reset_to_state(&fx.init.qpos, &fx.init.qvel, obs)
            .unwrap();
    }
}

fn state_env(task: &str, seed: u64) -> DmcEnv {
    DmcEnv::new(DmcConfig {
        task: task.into(),
        seed,
        image_size: 0,
        state: true,
        ..DmcConfig::default()
    })
    .unwrap()
}

#[test]
fn seeded_resets_equal_dm_control() {
    for task in Task::ALL {
        let fx = common::load(task.name());
        let mut env = state_env(task.name(), fx.seed);
        for (ep, want) in fx.seeded_inits.iter().enumerate() {
            env.reset(ObsOut::default()).unwrap();
            let d = env.physics().data();
            if is_jaco(task) {
                let e = jaco_start_err(env.physics(), &want.qpos, &want.qvel);
                eprintln!(
                    "{} episode {ep}: robot off by {:e}, brick qpos {:e}, qvel {:e}",
                    task.name(),
                    e[0],
                    e[1],
                    e[2]
                );
                assert!(
                    jaco_start_ok(e),
                    "{} episode {ep}: qpos {:?} vs dm_control {:?}",
                    task.name(),
                    d.qpos(),
                    want.qpos
                );
                assert_eq!(
                    d.time(),
                    0.0,
                    "{}: the settle time is put back",
                    task.name()
                );
            } else {
                assert_eq!(
                    d.qpos(),
                    &want.qpos[..],
                    "{} episode {ep}: qpos",
                    task.name()
                );
                assert_eq!(
                    d.qvel(),
                    &want.qvel[..],
                    "{} episode {ep}: qvel",
                    task.name()
                );
            }
            if ep == 0 {
                // The fixture's replay started from this same first episode of the seed.
                let e = common::max_rel_err(env.state_f64(), &fx.obs0);
                assert!(
                    e <= tol(task),
                    "{}: first observation off by {e:e}",
                    task.name()
                );
            }
        }
    }
}

/// `jaco_inits.json`: 20 seeds × 3 resets of every reach task (240 starts, 388 IK restarts from
/// random arm poses among them; no target was ever rejected for a collision).
#[test]
fn jaco_starts_equal_dm_control_across_seeds() {
    #[derive(serde::Deserialize)]
    struct Start {
        seed: u64,
        qpos: Vec<f64>,
        qvel: Vec<f64>,
    }
    #[derive(serde::Deserialize)]
    struct Inits {
        episodes: usize,
        tasks: std::collections::BTreeMap<String, Vec<Start>>,
    }
    let path = common::fixture_dir().join("jaco_inits.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let inits: Inits = serde_json::from_str(&text).unwrap();
    assert_eq!(inits.tasks.len(), 4);
    let (mut worst, mut exact) = ([0.0f64; 3], 0);
    for (name, starts) in &inits.tasks {
        for seed_starts in starts.chunks(inits.episodes) {
            let mut env = state_env(name, seed_starts[0].seed);
            for (ep, want) in seed_starts.iter().enumerate() {
                env.reset(ObsOut::default()).unwrap();
                let e = jaco_start_err(env.physics(), &want.qpos, &want.qvel);
                assert!(
                    jaco_start_ok(e),
                    "{name} seed {} episode {ep}: robot off by {:e}, brick qpos {:e}, qvel {:e}",
                    want.seed,
                    e[0],
                    e[1],
                    e[2]
                );
                for (w, x) in worst.iter_mut().zip(e) {
                    *w = w.max(x);
                }
                exact += usize::from(e.iter().all(|&x| x <= 1e-14));
            }
        }
    }
    let n: usize = inits.tasks.values().map(Vec::len).sum();
    eprintln!(
        "{n} Jaco starts: {exact} within 1e-14; worst robot {:e}, brick qpos {:e}, qvel {:e}",
        worst[0], worst[1], worst[2]
    );
}

#[test]
fn replayed_actions_match_dm_control() {
    for task in Task::ALL {
        let fx = common::load(task.name());
        assert_eq!(fx.action_repeat, 2);
        let mut env = state_env(task.name(), fx.seed);
        start(&mut env, task, &fx, ObsOut::default());
        let e0 = common::max_rel_err(env.state_f64(), &fx.obs0);
        assert!(
            e0 <= tol(task),
            "{}: first observation off by {e0:e}",
            task.name()
        );
        let mut worst: f64 = 0.0;
        for (t, a) in fx.actions.iter().enumerate() {
            let out = env.step(a, ObsOut::default()).unwrap();
            assert_eq!(
                env.ctrl(),
                &fx.ctrl[t][..],
                "{} step {t}: ctrl",
                task.name()
            );
            let re = (out.reward - fx.rewards[t]).abs() / fx.rewards[t].abs().max(1.0);
            assert!(
                re <= tol(task),
                "{} step {t}: reward {} vs dm_control {}",
                task.name(),
                out.reward,
                fx.rewards[t]
            );
            let obs = env.state_f64();
            // Raw copies of MuJoCo state (walker: all 24; quadruped: all but the 24 arcsinh'd
            // force/torque values) must be bitwise equal: the trajectories are identical. Jaco's
            // start is equal only to the IK's rounding, so none of its entries are.
            let raw = match task.domain() {
                Domain::Walker => 24,
                Domain::Quadruped => 54,
                Domain::Jaco => 0,
            };
            assert_eq!(
                &obs[..raw],
                &fx.obs[t][..raw],
                "{} step {t}: raw state",
                task.name()
            );
            let oe = common::max_rel_err(obs, &fx.obs[t]);
            assert!(
                oe <= tol(task),
                "{} step {t}: observation off by {oe:e}",
                task.name()
            );
            assert!(!out.is_last);
            assert_eq!(out.discount, 1.0);
            worst = worst.max(re).max(oe);
        }
        eprintln!("{}: worst relative error {worst:e}", task.name());
    }
}

#[cfg(feature = "render")]
#[test]
fn frames_match_dm_control() {
    for task in Task::ALL {
        let fx = common::load(task.name());
        let mut env = DmcEnv::new(DmcConfig {
            task: task.name().into(),
            seed: fx.seed,
            image_size: fx.size,
            state: false,
            ..DmcConfig::default()
        })
        .unwrap();
        let n = (fx.size * fx.size * 3) as usize;
        let mut px = vec![0u8; n];
        start(
            &mut env,
            task,
            &fx,
            ObsOut {
                pixels: Some(&mut px),
                state: None,
            },
        );
        let (w, h, want) = common::read_png(&fx.frames.first);
        assert_eq!((w, h), (fx.size, fx.size));
        let (mad, psnr, frac) = common::frame_diff(&px, &want);
        eprintln!(
            "{} first frame: mean |d| {mad:.4}, PSNR {psnr:.1} dB, {:.2}% values differ",
            task.name(),
            frac * 100.0
        );
        assert!(
            mad < 1.0 && psnr > 35.0,
            "{}: first frame differs",
            task.name()
        );
        // Render only the last frame (dm_control's was taken after the last step).
        for a in &fx.actions {
            env.step(a, ObsOut::default()).unwrap();
        }
        env.render_into(&mut px).unwrap();
        let (_, _, want) = common::read_png(&fx.frames.last);
        let (mad, psnr, frac) = common::frame_diff(&px, &want);
        eprintln!(
            "{} last frame: mean |d| {mad:.4}, PSNR {psnr:.1} dB, {:.2}% values differ",
            task.name(),
            frac * 100.0
        );
        assert!(
            mad < 1.0 && psnr > 35.0,
            "{}: last frame differs",
            task.name()
        );
    }
}
