//! The twelve URLB tasks: names, domains, timing and reward formulas (task notes
//! §3–§5, docs/task-notes.md).
//! Rewards are pure functions of a few physics read-outs, so they test without MuJoCo.

use crate::tolerance::{tolerance, Sigmoid, DEFAULT_VALUE_AT_MARGIN};

/// The model a task runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Domain {
    Walker,
    Quadruped,
    /// URLB's Jaco reach: the Kinova arm and hand, a Duplo brick as the target.
    Jaco,
}

impl Domain {
    /// Physics substeps per control step (control dt / physics dt).
    pub fn n_sub_steps(self) -> usize {
        match self {
            Domain::Walker => 10,   // 0.025 / 0.0025
            Domain::Quadruped => 4, // 0.02 / 0.005
            Domain::Jaco => 20,     // 0.04 / 0.002
        }
    }
    /// URLB's pixel camera: 0 (`side`) for walker, 2 (`y`) for quadruped, 0 (`front_close`,
    /// the scene's only camera) for Jaco.
    pub fn default_camera(self) -> usize {
        match self {
            Domain::Walker | Domain::Jaco => 0,
            Domain::Quadruped => 2,
        }
    }
    /// Length of the flat state observation.
    pub fn state_dim(self) -> usize {
        match self {
            Domain::Walker => 24,
            Domain::Quadruped => 78,
            Domain::Jaco => 55,
        }
    }
    pub fn action_dim(self) -> usize {
        match self {
            Domain::Walker => 6,
            Domain::Quadruped => 12,
            Domain::Jaco => 9,
        }
    }
    /// Control steps per episode: time limit / control timestep (25 s / 0.025, 20 s / 0.02,
    /// 10 s / 0.04). Jaco's composer env ends when the time reaches 10 s, which the float sum of
    /// 0.002-s substeps does at step 250, since dm_control resets the clock after the brick settles
    /// (task notes §5.7; the 2021 code kept the settle time and ran 249).
    pub fn step_limit(self) -> usize {
        match self {
            Domain::Walker | Domain::Quadruped => 1000,
            Domain::Jaco => 250,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Domain::Walker => "walker",
            Domain::Quadruped => "quadruped",
            Domain::Jaco => "jaco",
        }
    }
}

/// A URLB task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Task {
    WalkerStand,
    WalkerWalk,
    WalkerRun,
    WalkerFlip,
    QuadrupedStand,
    QuadrupedWalk,
    QuadrupedRun,
    QuadrupedJump,
    JacoReachTopLeft,
    JacoReachTopRight,
    JacoReachBottomLeft,
    JacoReachBottomRight,
}

impl Task {
    pub const ALL: [Task; 12] = [
        Task::WalkerStand,
        Task::WalkerWalk,
        Task::WalkerRun,
        Task::WalkerFlip,
        Task::QuadrupedStand,
        Task::QuadrupedWalk,
        Task::QuadrupedRun,
        Task::QuadrupedJump,
        Task::JacoReachTopLeft,
        Task::JacoReachTopRight,
        Task::JacoReachBottomLeft,
        Task::JacoReachBottomRight,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Task::WalkerStand => "walker_stand",
            Task::WalkerWalk => "walker_walk",
            Task::WalkerRun => "walker_run",
            Task::WalkerFlip => "walker_flip",
            Task::QuadrupedStand => "quadruped_stand",
            Task::QuadrupedWalk => "quadruped_walk",
            Task::QuadrupedRun => "quadruped_run",
            Task::QuadrupedJump => "quadruped_jump",
            Task::JacoReachTopLeft => "jaco_reach_top_left",
            Task::JacoReachTopRight => "jaco_reach_top_right",
            Task::JacoReachBottomLeft => "jaco_reach_bottom_left",
            Task::JacoReachBottomRight => "jaco_reach_bottom_right",
        }
    }

    /// Looks a task up by its URLB name; `None` for anything else.
    pub fn from_name(name: &str) -> Option<Task> {
        Task::ALL.into_iter().find(|t| t.name() == name)
    }

    pub fn domain(self) -> Domain {
        match self {
            Task::WalkerStand | Task::WalkerWalk | Task::WalkerRun | Task::WalkerFlip => {
                Domain::Walker
            }
            Task::QuadrupedStand
            | Task::QuadrupedWalk
            | Task::QuadrupedRun
            | Task::QuadrupedJump => Domain::Quadruped,
            Task::JacoReachTopLeft
            | Task::JacoReachTopRight
            | Task::JacoReachBottomLeft
            | Task::JacoReachBottomRight => Domain::Jaco,
        }
    }

    /// `make_model`'s floor size for quadruped tasks (20 s × speed: 10, or 100 for run).
    pub fn quadruped_floor_size(self) -> f64 {
        match self {
            Task::QuadrupedRun => 100.0,
            _ => 10.0,
        }
    }

    /// Where a Jaco task places the brick (its frame origin, the bottom centre): URLB's target
    /// boxes are single points (x = ±0.09, y = ±0.09; "top" is +y, "left" is −x) at z 0.001,
    /// the height that keeps the brick off the ground before it settles.
    pub fn jaco_target(self) -> Option<[f64; 3]> {
        let (x, y) = match self {
            Task::JacoReachTopLeft => (-0.09, 0.09),
            Task::JacoReachTopRight => (0.09, 0.09),
            Task::JacoReachBottomLeft => (-0.09, -0.09),
            Task::JacoReachBottomRight => (0.09, -0.09),
            _ => return None,
        };
        Some([x, y, JACO_PROP_Z_OFFSET])
    }
}

const JACO_PROP_Z_OFFSET: f64 = 0.001;
/// Within this distance of the target the Jaco reward is 1 (`_TARGET_RADIUS`).
pub const JACO_TARGET_RADIUS: f64 = 0.05;

const STAND_HEIGHT: f64 = 1.2;
const WALK_SPEED: f64 = 1.0;
const RUN_SPEED: f64 = 8.0;
const SPIN_SPEED: f64 = 5.0;
const QUAD_WALK_SPEED: f64 = 0.5;
const QUAD_RUN_SPEED: f64 = 5.0;
const JUMP_HEIGHT: f64 = 1.0;
const INF: f64 = f64::INFINITY;

// The arguments below are all valid constants, so `tolerance` cannot fail here.
fn tol(x: f64, bounds: (f64, f64), margin: f64, s: Sigmoid, v: f64) -> f64 {
    tolerance(x, bounds, margin, s, v).expect("constant tolerance arguments are valid")
}

/// What the walker rewards read from the physics.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WalkerReadout {
    /// `xpos['torso', 'z']`.
    pub torso_height: f64,
    /// `xmat['torso', 'zz']`.
    pub torso_upright: f64,
    /// `sensordata['torso_subtreelinvel'][0]`: world-x velocity of the walker's centre of mass.
    pub horizontal_velocity: f64,
    /// `subtree_angmom['torso'][1]` (flip only).
    pub angmom_y: f64,
}

/// walker stand/walk/run (dm_control `PlanarWalker`) and URLB's flip.
pub fn walker_reward(task: Task, r: &WalkerReadout) -> f64 {
    let standing = tol(
        r.torso_height,
        (STAND_HEIGHT, INF),
        STAND_HEIGHT / 2.0,
        Sigmoid::Gaussian,
        DEFAULT_VALUE_AT_MARGIN,
    );
    let upright = (1.0 + r.torso_upright) / 2.0;
    let stand_reward = (3.0 * standing + upright) / 4.0;
    let move_reward = match task {
        Task::WalkerStand => return stand_reward,
        Task::WalkerWalk | Task::WalkerRun => {
            let speed = if task == Task::WalkerWalk {
                WALK_SPEED
            } else {
                RUN_SPEED
            };
            tol(
                r.horizontal_velocity,
                (speed, INF),
                speed / 2.0,
                Sigmoid::Linear,
                0.5,
            )
        }
        Task::WalkerFlip => tol(
            r.angmom_y,
            (SPIN_SPEED, INF),
            SPIN_SPEED,
            Sigmoid::Linear,
            0.0,
        ),
        _ => panic!("walker_reward called for {task:?}"),
    };
    stand_reward * (5.0 * move_reward + 1.0) / 6.0
}

/// What the quadruped rewards read from the physics.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct QuadrupedReadout {
    /// `xmat['torso', 'zz']`.
    pub torso_upright: f64,
    /// `sensordata['velocimeter'][0]`: forward velocity in the torso frame.
    pub torso_velocity_x: f64,
    /// `sensordata['center_of_mass'][2]`.
    pub com_z: f64,
}

/// `_upright_reward(physics, deviation_angle=0)`: linear from 0 (upside down) to 1 (upright).
pub fn quadruped_upright(zz: f64) -> f64 {
    let deviation = 1.0; // cos(0)
    tol(zz, (deviation, INF), 1.0 + deviation, Sigmoid::Linear, 0.0)
}

/// quadruped walk/run (dm_control `Move`) and URLB's stand and jump.
pub fn quadruped_reward(task: Task, r: &QuadrupedReadout) -> f64 {
    let upright = quadruped_upright(r.torso_upright);
    match task {
        Task::QuadrupedStand => upright,
        Task::QuadrupedWalk | Task::QuadrupedRun => {
            let speed = if task == Task::QuadrupedWalk {
                QUAD_WALK_SPEED
            } else {
                QUAD_RUN_SPEED
            };
            let move_reward = tol(
                r.torso_velocity_x,
                (speed, INF),
                speed,
                Sigmoid::Linear,
                0.5,
            );
            upright * move_reward
        }
        Task::QuadrupedJump => {
            let jump = tol(
                r.com_z,
                (JUMP_HEIGHT, INF),
                JUMP_HEIGHT,
                Sigmoid::Linear,
                0.5,
            );
            upright * jump
        }
        _ => panic!("quadruped_reward called for {task:?}"),
    }
}

/// Jaco reach: 1 within 5 cm of the brick, then a Gaussian tail that is 0.1 at 10 cm.
pub fn jaco_reward(distance: f64) -> f64 {
    tol(
        distance,
        (0.0, JACO_TARGET_RADIUS),
        JACO_TARGET_RADIUS,
        Sigmoid::Gaussian,
        DEFAULT_VALUE_AT_MARGIN,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for t in Task::ALL {
            assert_eq!(Task::from_name(t.name()), Some(t));
            assert!(t.name().starts_with(t.domain().name()));
        }
        assert_eq!(Task::from_name("walker_dance"), None);
        assert_eq!(Task::from_name("cheetah_run"), None);
        assert_eq!(Task::from_name("jaco_reach_middle"), None);
        for t in Task::ALL {
            assert_eq!(
                t.jaco_target().is_some(),
                t.domain() == Domain::Jaco,
                "{t:?}"
            );
        }
    }

    #[test]
    fn jaco_reward_values() {
        assert_eq!(jaco_reward(0.0), 1.0);
        assert_eq!(jaco_reward(0.05), 1.0);
        // task notes §9: 0.1 at distance 0.10.
        assert!((jaco_reward(0.10) - 0.1).abs() < 1e-15);
        assert!(jaco_reward(0.2) < 1e-8);
        assert_eq!(
            Task::JacoReachBottomRight.jaco_target(),
            Some([0.09, -0.09, 0.001])
        );
    }

    #[test]
    fn walker_rewards() {
        let upright_standing = WalkerReadout {
            torso_height: 1.3,
            torso_upright: 1.0,
            horizontal_velocity: 10.0,
            angmom_y: 6.0,
        };
        for t in [
            Task::WalkerStand,
            Task::WalkerWalk,
            Task::WalkerRun,
            Task::WalkerFlip,
        ] {
            assert_eq!(walker_reward(t, &upright_standing), 1.0, "{t:?}");
        }
        // h = 0.9: standing = 0.5623413251903492 (task notes §9); upright 0 -> 0.5.
        let r = WalkerReadout {
            torso_height: 0.9,
            torso_upright: 0.0,
            horizontal_velocity: 0.25,
            angmom_y: 2.5,
        };
        let stand = (3.0 * 0.5623413251903492 + 0.5) / 4.0;
        assert_eq!(walker_reward(Task::WalkerStand, &r), stand);
        // walk: move = 0.25 at vx = 0.25; flip: spin = 0.5 at L_y = 2.5.
        assert_eq!(
            walker_reward(Task::WalkerWalk, &r),
            stand * (5.0 * 0.25 + 1.0) / 6.0
        );
        assert_eq!(
            walker_reward(Task::WalkerFlip, &r),
            stand * (5.0 * 0.5 + 1.0) / 6.0
        );
        // Spinning backwards earns no spin term.
        let back = WalkerReadout {
            angmom_y: -3.0,
            ..r
        };
        assert_eq!(walker_reward(Task::WalkerFlip, &back), stand / 6.0);
    }

    #[test]
    fn quadruped_rewards() {
        assert_eq!(quadruped_upright(0.0), 0.5);
        assert_eq!(quadruped_upright(1.0), 1.0);
        assert_eq!(quadruped_upright(-1.0), 0.0);
        let r = QuadrupedReadout {
            torso_upright: 0.0,
            torso_velocity_x: 0.0,
            com_z: 0.3,
        };
        assert_eq!(quadruped_reward(Task::QuadrupedStand, &r), 0.5);
        // Standing still scores move = 0.5.
        assert_eq!(quadruped_reward(Task::QuadrupedWalk, &r), 0.25);
        assert_eq!(quadruped_reward(Task::QuadrupedRun, &r), 0.25);
        // jump term at com_z = 0.3 is 0.65 (task notes §9).
        let j = quadruped_reward(Task::QuadrupedJump, &r);
        assert!((j - 0.5 * 0.65).abs() < 1e-15, "{j}");
        let fast = QuadrupedReadout {
            torso_upright: 1.0,
            torso_velocity_x: 5.0,
            com_z: 1.2,
        };
        for t in [
            Task::QuadrupedStand,
            Task::QuadrupedWalk,
            Task::QuadrupedRun,
            Task::QuadrupedJump,
        ] {
            assert_eq!(quadruped_reward(t, &fast), 1.0, "{t:?}");
        }
    }
}
