//! Jaco reach (task notes §5) on the static scene `jaco/jaco_reach.xml` that
//! `scripts/export_jaco.py` writes from dm_control 1.0.50: where its read-outs live, the
//! 55-float observation, and the episode start that dm_control's composer runs in Python — the
//! finger grasp, the tool-centre-point inverse kinematics with collision rejection, and the
//! brick's placement and settling, drawing from the task's `RandomState` in the same order.

use std::f64::consts::PI;

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::fun::utility::{
    mju_mat_2_quat, mju_mul_quat, mju_neg_quat, mju_quat_2_vel,
};
use mujoco_rs::wrappers::mj_model::{MjtJoint, MjtObjBase};

use crate::error::DmcError;
use crate::libm::dot_norm;
use crate::physics::{id, sensor_adr};
use crate::rng::RandomState;
use crate::tasks::{self, Task};

type Data = MjData<Box<MjModel>>;

/// The scene file inside the DMC asset folder.
pub const SCENE: &str = "jaco/jaco_reach.xml";

// The tool-centre-point spawn box and orientation (`_DUPLO_WORKSPACE.tcp_bbox`, DOWN_QUATERNION).
const TCP_BOX: [[f64; 3]; 2] = [[-0.1, -0.1, 0.2], [0.1, 0.1, 0.4]];
// dm_control's literal, which is not 1/√2 to f64 precision; the IK targets this one.
#[allow(clippy::approx_constant)]
const TCP_QUAT: [f64; 4] = [0.0, 0.707_106_781_18, 0.707_106_781_18, 0.0];
/// `ToolCenterPointInitializer` defaults: poses sampled, and IK attempts per pose.
const REJECTION_SAMPLES: usize = 10;
const IK_ATTEMPTS: usize = 10;
/// The reference raises after one round of `REJECTION_SAMPLES` (fatal: one reset attempt); this
/// port keeps sampling for this many rounds before it reports an error.
pub const TCP_ROUNDS: usize = 10;
/// `PropPlacer` defaults.
const PLACE_ATTEMPTS: usize = 20;
const SETTLE_QVEL_TOL: f64 = 1e-3;
const SETTLE_QACC_TOL: f64 = 1e-2;
const MAX_SETTLE_TIME: f64 = 2.0;

/// Which part of the scene a geom belongs to, for the initialisers' contact tests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Owner {
    Arm,
    Hand,
    /// A body on a free joint (the brick).
    Free,
    /// Everything else: the arena, the ground included.
    Arena,
}

/// Where the Jaco read-outs live in the compiled scene.
#[derive(Clone, Debug)]
pub struct JacoLayout {
    arm_qpos: [usize; 6],
    arm_dof: [usize; 6],
    /// IK sampling bounds: a limited joint's range, [0, 2π] for the unlimited hinges.
    arm_bounds: [[f64; 2]; 6],
    arm_axis: [[f64; 3]; 6],
    /// sensordata addresses of the 3-axis torque sensors on the arm joints.
    arm_torque: [usize; 6],
    finger_qpos: [usize; 3],
    finger_dof: [usize; 3],
    finger_range: [[f64; 2]; 3],
    finger_actuator: [usize; 3],
    /// The hand's pinch site, its tool centre point.
    pinch: usize,
    /// The brick's attachment-frame body (its origin is the brick's bottom centre).
    brick_body: usize,
    brick_qpos: usize,
    brick_dof: usize,
    brick_geoms: Vec<usize>,
    /// sensordata addresses of the brick's framepos, framequat, framelinvel and frameangvel.
    brick_pos: usize,
    brick_quat: usize,
    brick_linvel: usize,
    brick_angvel: usize,
    owner: Vec<Owner>,
    /// qpos / qvel addresses of every joint but the brick's (held still while it settles).
    held_qpos: Vec<usize>,
    held_dof: Vec<usize>,
    target: [f64; 3],
    /// Lower and upper corner of the tool-centre-point targets (a field so tests can move it).
    tcp_box: [[f64; 3]; 2],
}

const ARM: &str = "jaco_arm/";
const HAND: &str = "jaco_arm/jaco_hand/";
const BRICK: &str = "duplo2x4/";

impl JacoLayout {
    pub fn new(m: &MjModel, task: Task) -> Result<Self, DmcError> {
        let target = task
            .jaco_target()
            .ok_or_else(|| DmcError::Model(format!("{} is not a Jaco task", task.name())))?;
        let joint = |name: &str| id(m, MjtObjBase::mjOBJ_JOINT, name);
        let sensor = |name: &str| sensor_adr(m, name);
        let (mut arm_qpos, mut arm_dof, mut arm_bounds) = ([0; 6], [0; 6], [[0.0; 2]; 6]);
        let (mut arm_axis, mut arm_torque) = ([[0.0; 3]; 6], [0; 6]);
        for k in 0..6 {
            let j = joint(&format!("{ARM}joint_{}", k + 1))?;
            if m.jnt_type()[j] != MjtJoint::mjJNT_HINGE {
                return Err(DmcError::Model(format!(
                    "Jaco arm joint {} is not a hinge",
                    k + 1
                )));
            }
            arm_qpos[k] = m.jnt_qposadr()[j] as usize;
            arm_dof[k] = m.jnt_dofadr()[j] as usize;
            arm_bounds[k] = if m.jnt_limited()[j] {
                m.jnt_range()[j]
            } else {
                [0.0, 2.0 * PI]
            };
            arm_axis[k] = m.jnt_axis()[j];
            arm_torque[k] = sensor(&format!("{ARM}joint_{}_torque", k + 1))?;
        }
        let (mut finger_qpos, mut finger_dof) = ([0; 3], [0; 3]);
        let (mut finger_range, mut finger_actuator) = ([[0.0; 2]; 3], [0; 3]);
        for k in 0..3 {
            let name = format!("{HAND}finger_{}", k + 1);
            let j = joint(&name)?;
            finger_qpos[k] = m.jnt_qposadr()[j] as usize;
            finger_dof[k] = m.jnt_dofadr()[j] as usize;
            finger_range[k] = m.jnt_range()[j];
            finger_actuator[k] = id(m, MjtObjBase::mjOBJ_ACTUATOR, &name)?;
        }
        let brick_joint = joint(BRICK)?;
        let brick_body = id(m, MjtObjBase::mjOBJ_BODY, BRICK)?;
        let body_name = |b: usize| m.id_to_name(MjtObjBase::mjOBJ_BODY, b).unwrap_or("");
        // A body is free when the top-level body of its tree carries a free joint.
        let free_root = |b: usize| {
            let root = m.body_rootid()[b] as usize;
            (0..m.jnt_type().len()).any(|j| {
                m.jnt_bodyid()[j] as usize == root && m.jnt_type()[j] == MjtJoint::mjJNT_FREE
            })
        };
        let owner: Vec<Owner> = m
            .geom_bodyid()
            .iter()
            .map(|&b| {
                let b = b as usize;
                let name = body_name(b);
                if b != 0 && free_root(b) {
                    Owner::Free
                } else if name.starts_with(HAND) {
                    Owner::Hand
                } else if name.starts_with(ARM) {
                    Owner::Arm
                } else {
                    Owner::Arena
                }
            })
            .collect();
        let brick_geoms = (0..owner.len())
            .filter(|&g| body_name(m.geom_bodyid()[g] as usize).starts_with(BRICK))
            .collect();
        let (mut held_qpos, mut held_dof) = (Vec::new(), Vec::new());
        for j in (0..m.jnt_type().len()).filter(|&j| j != brick_joint) {
            if m.jnt_type()[j] != MjtJoint::mjJNT_HINGE {
                return Err(DmcError::Model(format!(
                    "the Jaco scene has an unexpected {:?} joint",
                    m.jnt_type()[j]
                )));
            }
            held_qpos.push(m.jnt_qposadr()[j] as usize);
            held_dof.push(m.jnt_dofadr()[j] as usize);
        }
        Ok(Self {
            arm_qpos,
            arm_dof,
            arm_bounds,
            arm_axis,
            arm_torque,
            finger_qpos,
            finger_dof,
            finger_range,
            finger_actuator,
            pinch: id(m, MjtObjBase::mjOBJ_SITE, &format!("{HAND}pinchsite"))?,
            brick_body,
            brick_qpos: m.jnt_qposadr()[brick_joint] as usize,
            brick_dof: m.jnt_dofadr()[brick_joint] as usize,
            brick_geoms,
            brick_pos: sensor(&format!("{BRICK}position"))?,
            brick_quat: sensor(&format!("{BRICK}orientation"))?,
            brick_linvel: sensor(&format!("{BRICK}linear_velocity"))?,
            brick_angvel: sensor(&format!("{BRICK}angular_velocity"))?,
            owner,
            held_qpos,
            held_dof,
            target,
            tcp_box: TCP_BOX,
        })
    }

    /// Length of [`JacoLayout::observation`].
    pub fn state_dim(&self) -> usize {
        2 * 6 + 6 + 6 + 3 + 3 + 3 + 9 + 3 + 3 + 4 + 3
    }

    /// The PERFECT_FEATURES observation, flattened in the composer's order (task, then arm, hand
    /// and brick observables, each entity's sorted by name): arm `joints_pos` (sin, cos per
    /// joint), `joints_torque` (the torque about the joint axis, `sign(x)·log1p|x|`),
    /// `joints_vel`; hand `joints_pos`, `joints_vel`, `pinch_site_pos`, `pinch_site_rmat`; brick
    /// `angular_velocity`, `linear_velocity`, `orientation`, `position`.
    pub fn observation(&self, d: &Data, out: &mut [f64]) {
        let (qpos, qvel, s) = (d.qpos(), d.qvel(), d.sensordata());
        let mut k = 0;
        let mut push = |v: f64| {
            out[k] = v;
            k += 1;
        };
        for &a in &self.arm_qpos {
            push(qpos[a].sin());
            push(qpos[a].cos());
        }
        for (&adr, axis) in self.arm_torque.iter().zip(&self.arm_axis) {
            let t = s[adr] * axis[0] + s[adr + 1] * axis[1] + s[adr + 2] * axis[2];
            push(symlog1p(t));
        }
        self.arm_dof.iter().for_each(|&a| push(qvel[a]));
        self.finger_qpos.iter().for_each(|&a| push(qpos[a]));
        self.finger_dof.iter().for_each(|&a| push(qvel[a]));
        d.site_xpos()[self.pinch].iter().for_each(|&v| push(v));
        d.site_xmat()[self.pinch].iter().for_each(|&v| push(v));
        for (adr, n) in [
            (self.brick_angvel, 3),
            (self.brick_linvel, 3),
            (self.brick_quat, 4),
            (self.brick_pos, 3),
        ] {
            s[adr..adr + n].iter().for_each(|&v| push(v));
        }
    }

    /// The reach reward: tolerance of the pinch site's distance to the brick's frame origin.
    pub fn reward(&self, d: &Data) -> f64 {
        let (p, b) = (d.site_xpos()[self.pinch], d.xpos()[self.brick_body]);
        tasks::jaco_reward(dot_norm(&[p[0] - b[0], p[1] - b[1], p[2] - b[2]]))
    }

    /// The task's `initialize_episode` inside dm_control's reset context (the caller has reset
    /// the data and forwards without actuation afterwards), with the composer's draws in order:
    /// the brick's stud radius (constant, but drawn), the grasp, the tool-centre-point targets
    /// (and random arm restarts when IK fails), the brick's position and yaw.
    pub fn initialize_episode(&self, d: &mut Data, rng: &mut RandomState) -> Result<(), DmcError> {
        rng.random_sample(); // Duplo stud radius: U(r, r) in `initialize_episode_mjcf`.
        let close = rng.uniform(0.0, 1.0);
        for (&a, [lo, hi]) in self.finger_qpos.iter().zip(self.finger_range) {
            d.qpos_mut()[a] = lo + (hi - lo) * close;
        }
        crate::physics::forward_without_actuation(d);
        for &a in &self.finger_actuator {
            d.ctrl_mut()[a] = 0.0;
        }
        self.place_tool_centre_point(d, rng)?;
        self.place_brick(d, rng)
    }

    /// `ToolCenterPointInitializer`: sample a pinch-site target in the spawn box, reach it by IK,
    /// reject poses with arm–arm, arm–hand or robot–arena contacts.
    fn place_tool_centre_point(&self, d: &mut Data, rng: &mut RandomState) -> Result<(), DmcError> {
        let initial = self.arm_qpos.map(|a| d.qpos()[a]);
        for _ in 0..TCP_ROUNDS * REJECTION_SAMPLES {
            let [lo, hi] = self.tcp_box;
            let target: [f64; 3] = std::array::from_fn(|i| rng.uniform(lo[i], hi[i]));
            if self.set_site_to_xpos(d, rng, target) {
                d.forward();
                if !self.has_relevant_collisions(d) {
                    return Ok(());
                }
            }
            for (&a, q) in self.arm_qpos.iter().zip(initial) {
                d.qpos_mut()[a] = q;
            }
        }
        Err(DmcError::Physics(format!(
            "jaco: no collision-free arm pose reached a tool-centre-point target in {} samples of \
             {IK_ATTEMPTS} IK attempts each (dm_control gives up after {REJECTION_SAMPLES}); \
             reset again to draw new targets, or try another seed",
            TCP_ROUNDS * REJECTION_SAMPLES
        )))
    }

    /// `RobotArm.set_site_to_xpos`: IK from the current pose, then from random ones; a solution
    /// counts when every joint angle can be wrapped by ±2π into its sampling bounds.
    fn set_site_to_xpos(&self, d: &mut Data, rng: &mut RandomState, target: [f64; 3]) -> bool {
        for _ in 0..IK_ATTEMPTS {
            if self.solve_ik(d, target) && self.wrap_arm_angles(d) {
                return true;
            }
            for (&a, [lo, hi]) in self.arm_qpos.iter().zip(self.arm_bounds) {
                d.qpos_mut()[a] = rng.uniform(lo, hi);
            }
        }
        false
    }

    fn wrap_arm_angles(&self, d: &mut Data) -> bool {
        let mut ok = true;
        for (&a, [lo, hi]) in self.arm_qpos.iter().zip(self.arm_bounds) {
            let q = &mut d.qpos_mut()[a];
            while *q >= hi {
                *q -= 2.0 * PI;
            }
            while *q < lo {
                *q += 2.0 * PI;
                if *q > hi {
                    ok = false;
                    break;
                }
            }
        }
        ok
    }

    /// `inverse_kinematics.qpos_from_site_pose` on the arm's dofs, in place: damped least squares
    /// on position + 2 × rotation error, to a tolerance of 1e-14; gives up on slow progress.
    fn solve_ik(&self, d: &mut Data, target: [f64; 3]) -> bool {
        const TOL: f64 = 1e-14;
        const ROT_WEIGHT: f64 = 2.0;
        const REG_THRESHOLD: f64 = 0.1;
        const REG_STRENGTH: f64 = 3e-2;
        const MAX_UPDATE_NORM: f64 = 2.0;
        const PROGRESS_THRESH: f64 = 20.0;
        const MAX_STEPS: usize = 100;
        let nv = d.model().ffi().nv as usize;
        let mut update_nv = vec![0.0; nv];
        let mut qpos = vec![0.0; d.qpos().len()];
        d.fwd_position();
        for _ in 0..MAX_STEPS {
            let (xpos, xmat) = (d.site_xpos()[self.pinch], d.site_xmat()[self.pinch]);
            let mut err = [0.0; 6];
            for i in 0..3 {
                err[i] = target[i] - xpos[i];
            }
            let mut err_norm = dot_norm(&err[..3]);
            let (mut q, mut neg, mut diff, mut rot) = ([0.0; 4], [0.0; 4], [0.0; 4], [0.0; 3]);
            mju_mat_2_quat(&mut q, &xmat);
            mju_neg_quat(&mut neg, &q);
            mju_mul_quat(&mut diff, &TCP_QUAT, &neg);
            mju_quat_2_vel(&mut rot, &diff, 1.0);
            err[3..].copy_from_slice(&rot);
            err_norm += dot_norm(&rot) * ROT_WEIGHT;
            if err_norm < TOL {
                return true;
            }
            let (jacp, jacr) = d.jac_site(true, true, self.pinch);
            let jac: [[f64; 6]; 6] = std::array::from_fn(|r| {
                let row = if r < 3 {
                    &jacp[r * nv..]
                } else {
                    &jacr[(r - 3) * nv..]
                };
                self.arm_dof.map(|c| row[c])
            });
            let reg = if err_norm > REG_THRESHOLD {
                REG_STRENGTH
            } else {
                0.0
            };
            let mut delta = nullspace_step(&jac, &err, reg);
            let update_norm = dot_norm(&delta);
            if err_norm / update_norm > PROGRESS_THRESH {
                return false;
            }
            if update_norm > MAX_UPDATE_NORM {
                delta
                    .iter_mut()
                    .for_each(|v| *v *= MAX_UPDATE_NORM / update_norm);
            }
            for (&c, v) in self.arm_dof.iter().zip(delta) {
                update_nv[c] = v;
            }
            qpos.copy_from_slice(d.qpos());
            d.model().integrate_pos(&mut qpos, &update_nv, 1.0);
            d.qpos_mut().copy_from_slice(&qpos);
            d.fwd_position();
        }
        false
    }

    fn has_relevant_collisions(&self, d: &Data) -> bool {
        use Owner::*;
        d.contact().iter().filter(|c| c.dist <= 0.0).any(|c| {
            let (a, b) = (
                self.owner[c.geom[0] as usize],
                self.owner[c.geom[1] as usize],
            );
            matches!(
                (a, b),
                (Arm, Arm) | (Arm, Hand) | (Hand, Arm) | (Arm | Hand, Arena) | (Arena, Arm | Hand)
            )
        })
    }

    fn brick_collides(&self, d: &Data) -> bool {
        d.contact().iter().filter(|c| c.dist <= 0.0).any(|c| {
            self.brick_geoms.contains(&(c.geom[0] as usize))
                || self.brick_geoms.contains(&(c.geom[1] as usize))
        })
    }

    fn set_brick_contacts(&self, d: &mut Data, params: &[(i32, i32)]) {
        // SAFETY: only the contact bitmasks of existing geoms change; no size or pointer does.
        let m = unsafe { d.model_mut() };
        for (&g, &(t, a)) in self.brick_geoms.iter().zip(params) {
            m.geom_contype_mut()[g] = t;
            m.geom_conaffinity_mut()[g] = a;
        }
    }

    /// `PropPlacer(settle_physics=True)`: with the brick's contacts off, forward; then place it
    /// at the target with a uniform yaw until it touches nothing, and let it settle with every
    /// other joint held still (dm_control puts the clock back afterwards).
    fn place_brick(&self, d: &mut Data, rng: &mut RandomState) -> Result<(), DmcError> {
        let saved: Vec<(i32, i32)> = self
            .brick_geoms
            .iter()
            .map(|&g| (d.model().geom_contype()[g], d.model().geom_conaffinity()[g]))
            .collect();
        self.set_brick_contacts(d, &vec![(0, 0); saved.len()]);
        d.forward();
        self.set_brick_contacts(d, &saved);
        let mut placed = false;
        for _ in 0..PLACE_ATTEMPTS {
            let pos: [f64; 3] =
                std::array::from_fn(|i| rng.uniform(self.target[i], self.target[i]));
            let yaw = rng.uniform(-PI, PI);
            let quat = z_rotation(yaw);
            let a = self.brick_qpos;
            d.qpos_mut()[a..a + 3].copy_from_slice(&pos);
            d.qpos_mut()[a + 3..a + 7].copy_from_slice(&quat);
            d.forward();
            if !self.brick_collides(d) {
                placed = true;
                break;
            }
        }
        if !placed {
            return Err(DmcError::Physics(format!(
                "jaco: the brick touched something at every one of {PLACE_ATTEMPTS} placements"
            )));
        }
        self.settle(d);
        Ok(())
    }

    fn settle(&self, d: &mut Data) {
        let start = d.time();
        let held_q: Vec<f64> = self.held_qpos.iter().map(|&a| d.qpos()[a]).collect();
        let held_v: Vec<f64> = self.held_dof.iter().map(|&a| d.qvel()[a]).collect();
        let dofs = self.brick_dof..self.brick_dof + 6;
        while d.time() - start < MAX_SETTLE_TIME {
            // One legacy substep (mj_step2, mj_step1), then the held joints go back.
            d.step2();
            d.step1();
            for (&a, &q) in self.held_qpos.iter().zip(&held_q) {
                d.qpos_mut()[a] = q;
            }
            for (&a, &v) in self.held_dof.iter().zip(&held_v) {
                d.qvel_mut()[a] = v;
            }
            // dm_control reads the brick's qacc through an MJCF binding, and a binding read
            // after the held joints were written runs `mj_forward` first (the "dirty" physics):
            // the test sees the accelerations of the restored state, and the solver's warm start
            // moves on with them.
            d.forward();
            let max_abs = |x: &[f64]| x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if max_abs(&d.qvel()[dofs.clone()]) < SETTLE_QVEL_TOL
                && max_abs(&d.qacc()[dofs.clone()]) < SETTLE_QACC_TOL
                && d.time() - start > 0.0
            {
                break;
            }
        }
        d.set_time(start);
    }
}

/// `sign(x) · log1p(|x|)`, with sign(0) = 0 as NumPy's.
fn symlog1p(x: f64) -> f64 {
    if x == 0.0 {
        0.0
    } else {
        x.signum() * x.abs().ln_1p()
    }
}

/// `axisangle_to_quat((0, 0, angle))`, normalised as `Entity.set_pose` does.
fn z_rotation(angle: f64) -> [f64; 4] {
    let norm = (angle * angle).sqrt();
    let (axis, norm) = if norm <= 0.0 {
        ([1.0, 0.0, 0.0], 0.0)
    } else {
        ([0.0 / norm, 0.0 / norm, angle / norm], norm)
    };
    let (s, c) = ((norm / 2.0).sin(), (norm / 2.0).cos());
    let q = [c, axis[0] * s, axis[1] * s, axis[2] * s];
    let n = dot_norm(&q);
    q.map(|v| v / n)
}

/// `nullspace_method`: solves (JᵀJ + λI) Δ = Jᵀe; for λ = 0 the minimum-norm least-squares
/// solution (NumPy's `lstsq` with machine-precision cut-off), from JᵀJ's eigen-decomposition.
fn nullspace_step(jac: &[[f64; 6]; 6], err: &[f64; 6], reg: f64) -> [f64; 6] {
    let mut h = [[0.0; 6]; 6];
    let mut g = [0.0; 6];
    for a in 0..6 {
        for b in 0..6 {
            h[a][b] = (0..6).map(|k| jac[k][a] * jac[k][b]).sum();
        }
        g[a] = (0..6).map(|k| jac[k][a] * err[k]).sum();
    }
    if reg > 0.0 {
        for (a, row) in h.iter_mut().enumerate() {
            row[a] += reg;
        }
        solve_lu(h, g)
    } else {
        lstsq_symmetric(h, g)
    }
}

/// Gaussian elimination with partial pivoting (LAPACK `gesv`'s algorithm).
fn solve_lu(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> [f64; 6] {
    for c in 0..6 {
        let p = (c..6)
            .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
            .unwrap_or(c);
        a.swap(c, p);
        b.swap(c, p);
        for r in c + 1..6 {
            let f = a[r][c] / a[c][c];
            let pivot = a[c];
            for (x, p) in a[r][c..].iter_mut().zip(&pivot[c..]) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; 6];
    for r in (0..6).rev() {
        let s: f64 = (r + 1..6).map(|k| a[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    x
}

/// Minimum-norm least squares for a symmetric positive semi-definite `h` (cyclic Jacobi):
/// x = V diag(1/λ) Vᵀ b over the eigenvalues above `ε · max λ`.
fn lstsq_symmetric(mut h: [[f64; 6]; 6], b: [f64; 6]) -> [f64; 6] {
    let mut v = [[0.0; 6]; 6];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..50 {
        let off: f64 = (0..6)
            .flat_map(|p| (p + 1..6).map(move |q| (p, q)))
            .map(|(p, q)| h[p][q] * h[p][q])
            .sum();
        if off < 1e-300 {
            break;
        }
        for p in 0..6 {
            for q in p + 1..6 {
                if h[p][q] == 0.0 {
                    continue;
                }
                let theta = (h[q][q] - h[p][p]) / (2.0 * h[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in h.iter_mut() {
                    let (hkp, hkq) = (row[p], row[q]);
                    row[p] = c * hkp - s * hkq;
                    row[q] = s * hkp + c * hkq;
                }
                let (rp, rq) = (h[p], h[q]);
                h[p] = std::array::from_fn(|k| c * rp[k] - s * rq[k]);
                h[q] = std::array::from_fn(|k| s * rp[k] + c * rq[k]);
                for row in v.iter_mut() {
                    let (vp, vq) = (row[p], row[q]);
                    row[p] = c * vp - s * vq;
                    row[q] = s * vp + c * vq;
                }
            }
        }
    }
    let lambda: [f64; 6] = std::array::from_fn(|i| h[i][i]);
    let cut = f64::EPSILON * lambda.iter().fold(0.0f64, |m, l| m.max(l.abs()));
    let mut x = [0.0; 6];
    for i in 0..6 {
        if lambda[i].abs() > cut {
            let proj: f64 = (0..6).map(|k| v[k][i] * b[k]).sum::<f64>() / lambda[i];
            for k in 0..6 {
                x[k] += v[k][i] * proj;
            }
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::{Physics, RenderKnobs};

    #[test]
    fn unreachable_targets_end_in_a_clear_error_after_bounded_tries() {
        let task = Task::JacoReachTopLeft;
        let assets = crate::env::default_assets_dir();
        let mut phys = Physics::new(task, &assets, RenderKnobs::default()).unwrap();
        let mut jaco = JacoLayout::new(phys.model(), task).unwrap();
        // Three metres above the arena: no arm pose reaches it.
        jaco.tcp_box = [[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]];
        let mut rng = RandomState::new(5);
        phys.reset_data();
        let err = jaco
            .initialize_episode(phys.data_mut(), &mut rng)
            .unwrap_err()
            .to_string();
        let samples = TCP_ROUNDS * REJECTION_SAMPLES;
        assert!(
            err.contains("no collision-free arm pose")
                && err.contains(&format!("{samples} samples")),
            "{err}"
        );
        // Every sample drew its target (3) and restarted the arm after each failed IK attempt
        // (6 per attempt), after the stud radius and the grasp: the tries are bounded.
        let mut want = RandomState::new(5);
        for _ in 0..2 + samples * (3 + IK_ATTEMPTS * 6) {
            want.random_sample();
        }
        assert_eq!(rng.random_sample(), want.random_sample());
        // The env is not left broken: with the real box the next episode starts.
        jaco.tcp_box = TCP_BOX;
        phys.reset_data();
        jaco.initialize_episode(phys.data_mut(), &mut rng).unwrap();
        let pinch = phys.data().site_xpos()[jaco.pinch];
        assert!((0.2..=0.4).contains(&pinch[2]), "pinch site at {pinch:?}");
    }

    fn mat(seed: u64) -> [[f64; 6]; 6] {
        let mut s = seed;
        std::array::from_fn(|_| {
            std::array::from_fn(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            })
        })
    }

    #[test]
    fn solvers_agree_on_a_full_rank_system() {
        let j = mat(3);
        let e = [0.1, -0.2, 0.3, 0.05, -0.4, 0.25];
        let x = nullspace_step(&j, &e, 0.0);
        // JᵀJ x = Jᵀe: with J square and invertible, J x = e.
        for r in 0..6 {
            let jx: f64 = (0..6).map(|c| j[r][c] * x[c]).sum();
            assert!((jx - e[r]).abs() < 1e-9, "row {r}: {jx} vs {}", e[r]);
        }
        let damped = nullspace_step(&j, &e, 1e-12);
        for (a, b) in x.iter().zip(damped) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn lstsq_is_minimum_norm_on_a_rank_deficient_system() {
        // h = diag(2, 0, ...) : the solution of h x = b in the least-squares, minimum-norm sense.
        let mut h = [[0.0; 6]; 6];
        h[0][0] = 2.0;
        let x = lstsq_symmetric(h, [4.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(x, [2.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn z_rotation_is_a_unit_yaw() {
        let q = z_rotation(PI / 2.0);
        assert!((q[0] - (PI / 4.0).cos()).abs() < 1e-15 && (q[3] - (PI / 4.0).sin()).abs() < 1e-15);
        assert_eq!((q[1], q[2]), (0.0, 0.0));
        assert_eq!(z_rotation(0.0), [1.0, 0.0, 0.0, 0.0]);
        assert!(z_rotation(-1.0)[3] < 0.0);
        assert_eq!(symlog1p(0.0), 0.0);
        assert!((symlog1p(-1.0) + 2f64.ln()).abs() < 1e-15);
    }
}
