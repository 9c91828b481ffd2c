//! MuJoCo side of the tasks: loading the DMC models (with quadruped's `make_model` edits, and
//! the exported Jaco scene), dm_control's legacy stepping, resets with actuation disabled, the
//! seeded initial states, and the observation/reward read-outs (task notes §1–§5, MuJoCo
//! notes §2). Jaco's own logic is in [`crate::jaco`].

use std::path::Path;

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::{MjtDisableBit, MjtJoint, MjtObjBase, MjtSensor};

use crate::error::DmcError;
use crate::jaco::{self, JacoLayout};
use crate::libm::dot_norm;
use crate::rng::RandomState;
use crate::tasks::{self, Domain, QuadrupedReadout, Task, WalkerReadout};

/// Where each read-out lives in the compiled model.
#[derive(Clone, Debug)]
enum Layout {
    Walker {
        torso: usize,
        /// sensordata address of `torso_subtreelinvel`.
        subtreelinvel: usize,
    },
    Quadruped {
        torso: usize,
        /// qpos address of the free joint `root`.
        root_qpos: usize,
        /// qpos / qvel addresses of the 16 hinges, in joint order.
        hinge_qpos: Vec<usize>,
        hinge_qvel: Vec<usize>,
        velocimeter: usize,
        /// sensordata addresses of the accelerometer and gyro sensors, model order (3 each).
        imu: Vec<usize>,
        /// sensordata addresses of the force and torque sensors, model order (3 each).
        force_torque: Vec<usize>,
        center_of_mass: usize,
    },
    Jaco(Box<JacoLayout>),
}

/// Options that change the compiled model for rendering (never the physics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderKnobs {
    /// The "fast knobs" of MuJoCo notes §3.5: no shadow map, no MSAA, no reflections (plus the
    /// image-sized offscreen buffer every mode gets). Frames then differ from dm_control's.
    pub fast: bool,
    /// The image size; the offscreen buffer is set to it (0 when pixels are off).
    pub width: u32,
    pub height: u32,
}

/// One task's MuJoCo model and data.
pub struct Physics {
    data: MjData<Box<MjModel>>,
    domain: Domain,
    task: Task,
    layout: Layout,
}

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Physics")
            .field("task", &self.task)
            .field("layout", &self.layout)
            .finish()
    }
}

fn model_err(what: &str, path: &Path, e: impl std::fmt::Display) -> DmcError {
    DmcError::Model(format!("{what} {}: {e}", path.display()))
}

/// Compiles `suite/<domain>.xml` from the DMC asset folder, with quadruped's `make_model` edits,
/// or, for Jaco, the composed scene `jaco/jaco_reach.xml`.
pub fn load_model(task: Task, assets: &Path) -> Result<MjModel, DmcError> {
    let file = match task.domain() {
        Domain::Jaco => assets.join(jaco::SCENE),
        d => assets.join("suite").join(format!("{}.xml", d.name())),
    };
    if !file.is_file() {
        return Err(DmcError::MissingAssets(format!(
            "{} not found (asset folder {}); run scripts/setup-mujoco.sh or set `assets_dir`",
            file.display(),
            assets.display()
        )));
    }
    match task.domain() {
        Domain::Jaco => MjModel::from_xml(&file).map_err(|e| model_err("loading", &file, e)),
        Domain::Walker => MjModel::from_xml(&file).map_err(|e| model_err("loading", &file, e)),
        Domain::Quadruped => {
            let mut spec = MjSpec::from_xml(&file).map_err(|e| model_err("parsing", &file, e))?;
            let f = task.quadruped_floor_size();
            let floor = spec
                .geom_mut("floor")
                .ok_or_else(|| model_err("no geom `floor` in", &file, "make_model"))?;
            *floor.size_mut() = [f, f, 0.5];
            // make_model(floor_size, terrain=False, rangefinders=False, walls_and_ball=False).
            // SAFETY (each delete): the element is looked up afresh, deleted once, and its
            // handle is not used afterwards.
            for wall in ["wall_px", "wall_py", "wall_nx", "wall_ny", "terrain"] {
                let g = spec
                    .geom_mut(wall)
                    .ok_or_else(|| model_err("no geom", &file, wall))?;
                unsafe { g.delete() }.map_err(|e| model_err("deleting geom in", &file, e))?;
            }
            let ball = spec
                .body_mut("ball")
                .ok_or_else(|| model_err("no body `ball` in", &file, "make_model"))?;
            unsafe { ball.delete() }.map_err(|e| model_err("deleting body in", &file, e))?;
            let target = spec
                .site_mut("target")
                .ok_or_else(|| model_err("no site `target` in", &file, "make_model"))?;
            unsafe { target.delete() }.map_err(|e| model_err("deleting site in", &file, e))?;
            for a in 0..4 {
                for b in 0..5 {
                    let name = format!("rf_{a}{b}");
                    let s = spec
                        .sensor_mut(&name)
                        .ok_or_else(|| model_err("no sensor", &file, &name))?;
                    unsafe { s.delete() }.map_err(|e| model_err("deleting sensor in", &file, e))?;
                }
            }
            spec.compile()
                .map_err(|e| model_err("compiling edited", &file, e))
        }
    }
}

pub(crate) fn id(model: &MjModel, kind: MjtObjBase, name: &str) -> Result<usize, DmcError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| DmcError::Model(format!("model has no {kind:?} named {name:?}")))
}

pub(crate) fn sensor_adr(model: &MjModel, name: &str) -> Result<usize, DmcError> {
    let s = id(model, MjtObjBase::mjOBJ_SENSOR, name)?;
    Ok(model.sensor_adr()[s] as usize)
}

fn sensors_of(model: &MjModel, kinds: &[MjtSensor]) -> Vec<usize> {
    let types = model.sensor_type();
    let adr = model.sensor_adr();
    (0..types.len())
        .filter(|&i| kinds.contains(&types[i]))
        .map(|i| adr[i] as usize)
        .collect()
}

impl Physics {
    /// Loads the task's model; `knobs` only change visual fields.
    pub fn new(task: Task, assets: &Path, knobs: RenderKnobs) -> Result<Self, DmcError> {
        let mut model = load_model(task, assets)?;
        apply_render_knobs(&mut model, knobs);
        Self::from_model(task, model)
    }

    fn from_model(task: Task, model: MjModel) -> Result<Self, DmcError> {
        let m = &model;
        let torso = || id(m, MjtObjBase::mjOBJ_BODY, "torso");
        let layout = match task.domain() {
            Domain::Jaco => Layout::Jaco(Box::new(JacoLayout::new(m, task)?)),
            Domain::Walker => Layout::Walker {
                torso: torso()?,
                subtreelinvel: sensor_adr(m, "torso_subtreelinvel")?,
            },
            Domain::Quadruped => {
                let root = id(m, MjtObjBase::mjOBJ_JOINT, "root")?;
                let jt = m.jnt_type();
                let hinges: Vec<usize> = (0..jt.len())
                    .filter(|&j| jt[j] == MjtJoint::mjJNT_HINGE)
                    .collect();
                Layout::Quadruped {
                    torso: torso()?,
                    root_qpos: m.jnt_qposadr()[root] as usize,
                    hinge_qpos: hinges
                        .iter()
                        .map(|&j| m.jnt_qposadr()[j] as usize)
                        .collect(),
                    hinge_qvel: hinges.iter().map(|&j| m.jnt_dofadr()[j] as usize).collect(),
                    velocimeter: sensor_adr(m, "velocimeter")?,
                    imu: sensors_of(
                        m,
                        &[MjtSensor::mjSENS_ACCELEROMETER, MjtSensor::mjSENS_GYRO],
                    ),
                    force_torque: sensors_of(
                        m,
                        &[MjtSensor::mjSENS_FORCE, MjtSensor::mjSENS_TORQUE],
                    ),
                    center_of_mass: sensor_adr(m, "center_of_mass")?,
                }
            }
        };
        let want_nu = task.domain().action_dim();
        if m.ffi().nu as usize != want_nu {
            return Err(DmcError::Model(format!(
                "{} model has {} actuators, expected {want_nu}",
                task.name(),
                m.ffi().nu
            )));
        }
        let phys = Physics {
            data: MjData::new(Box::new(model)),
            domain: task.domain(),
            task,
            layout,
        };
        let dim = phys.state_dim_from_layout();
        if dim != task.domain().state_dim() {
            return Err(DmcError::Model(format!(
                "{} observation would have {dim} values, expected {}",
                task.name(),
                task.domain().state_dim()
            )));
        }
        Ok(phys)
    }

    fn state_dim_from_layout(&self) -> usize {
        match &self.layout {
            Layout::Walker { .. } => {
                let nbody = self.model().ffi().nbody as usize;
                2 * (nbody - 1) + 1 + self.model().ffi().nv as usize
            }
            Layout::Quadruped {
                hinge_qpos,
                imu,
                force_torque,
                ..
            } => {
                2 * hinge_qpos.len()
                    + self.model().ffi().na as usize
                    + 3
                    + 1
                    + 3 * imu.len()
                    + 3 * force_torque.len()
            }
            Layout::Jaco(jaco) => jaco.state_dim(),
        }
    }

    pub fn task(&self) -> Task {
        self.task
    }
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }
    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut MjData<Box<MjModel>> {
        &mut self.data
    }

    /// Actuator control ranges, in actuator order.
    pub fn ctrl_range(&self) -> Vec<[f64; 2]> {
        self.model().actuator_ctrlrange().to_vec()
    }

    /// `mj_forward` with `mjDSBL_ACTUATION` set, restoring the flags afterwards
    /// (dm_control's `after_reset`).
    pub fn forward_without_actuation(&mut self) {
        forward_without_actuation(&mut self.data);
    }

    /// dm_control's `Physics.reset()`: `mj_resetData`, then a forward with actuation disabled.
    pub fn reset_data(&mut self) {
        self.data.reset();
        self.forward_without_actuation();
    }

    /// One control step, dm_control's legacy order: mj_step2, mj_step × (n − 1), mj_step1.
    pub fn control_step(&mut self) {
        self.data.step2();
        for _ in 1..self.domain.n_sub_steps() {
            self.data.step();
        }
        self.data.step1();
    }

    /// Sets `data.ctrl` (actuator units; MuJoCo clamps to ctrlrange inside the engine).
    pub fn set_ctrl(&mut self, ctrl: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
    }

    /// `control.Environment.reset` (or composer's) for this task: inside a reset context, the task's
    /// `initialize_episode` draws from `rng`; leaving it runs a forward without actuation.
    pub fn initialize_episode(&mut self, rng: &mut RandomState) -> Result<(), DmcError> {
        self.reset_data();
        match self.layout {
            Layout::Walker { .. } => self.randomize_limited_and_rotational_joints(rng)?,
            Layout::Quadruped { root_qpos, .. } => {
                let mut q = [rng.gauss(), rng.gauss(), rng.gauss(), rng.gauss()];
                let norm = dot_norm(&q);
                for v in &mut q {
                    *v /= norm;
                }
                self.find_non_contacting_height(root_qpos, q)?;
            }
            Layout::Jaco(ref jaco) => jaco.initialize_episode(&mut self.data, rng)?,
        }
        self.forward_without_actuation();
        Ok(())
    }

    /// dm_control's `randomize_limited_and_rotational_joints` (walker has hinges and slides).
    fn randomize_limited_and_rotational_joints(
        &mut self,
        rng: &mut RandomState,
    ) -> Result<(), DmcError> {
        let (types, limited, ranges, adr) = {
            let m = self.model();
            (
                m.jnt_type().to_vec(),
                m.jnt_limited().to_vec(),
                m.jnt_range().to_vec(),
                m.jnt_qposadr().to_vec(),
            )
        };
        for j in 0..types.len() {
            let a = adr[j] as usize;
            let t = types[j];
            let value = if limited[j] {
                match t {
                    MjtJoint::mjJNT_HINGE | MjtJoint::mjJNT_SLIDE => {
                        Some(rng.uniform(ranges[j][0], ranges[j][1]))
                    }
                    _ => {
                        return Err(DmcError::Model(format!(
                            "limited {t:?} joints are not supported by this port"
                        )))
                    }
                }
            } else {
                match t {
                    MjtJoint::mjJNT_HINGE => {
                        Some(rng.uniform(-std::f64::consts::PI, std::f64::consts::PI))
                    }
                    MjtJoint::mjJNT_SLIDE => None,
                    _ => {
                        return Err(DmcError::Model(format!(
                            "unlimited {t:?} joints are not supported by this port"
                        )))
                    }
                }
            };
            if let Some(v) = value {
                self.data.qpos_mut()[a] = v;
            }
        }
        Ok(())
    }

    /// quadruped's `_find_non_contacting_height`: raise the body in 1 cm steps until no contacts.
    fn find_non_contacting_height(&mut self, root: usize, quat: [f64; 4]) -> Result<(), DmcError> {
        let mut z = 0.0f64;
        let mut attempts = 0;
        loop {
            self.reset_data();
            {
                let qpos = self.data.qpos_mut();
                qpos[root..root + 3].copy_from_slice(&[0.0, 0.0, z]);
                qpos[root + 3..root + 7].copy_from_slice(&quat);
            }
            self.forward_without_actuation();
            let ncon = self.data.ffi().ncon;
            z += 0.01;
            attempts += 1;
            if ncon == 0 {
                return Ok(());
            }
            if attempts > 10_000 {
                return Err(DmcError::Physics(
                    "failed to find a non-contacting configuration".into(),
                ));
            }
        }
    }

    /// Sets qpos/qvel (and zero act/ctrl) then forwards without actuation, as a reset would.
    /// Used to replay a recorded initial state.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), DmcError> {
        let (nq, nv) = (
            self.model().ffi().nq as usize,
            self.model().ffi().nv as usize,
        );
        if qpos.len() != nq || qvel.len() != nv {
            return Err(DmcError::InvalidInput(format!(
                "state sizes {}/{} do not match nq {nq} / nv {nv}",
                qpos.len(),
                qvel.len()
            )));
        }
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.forward_without_actuation();
        Ok(())
    }

    /// Restores a saved state; then `mj_step1` recomputes what a control step leaves behind
    /// (positions and velocities up to date), so stepping on continues the same trajectory.
    pub fn restore(
        &mut self,
        time: f64,
        qpos: &[f64],
        qvel: &[f64],
        act: &[f64],
        ctrl: &[f64],
        warmstart: &[f64],
    ) {
        let d = &mut self.data;
        d.reset();
        d.set_time(time);
        d.qpos_mut().copy_from_slice(qpos);
        d.qvel_mut().copy_from_slice(qvel);
        d.act_mut().copy_from_slice(act);
        d.ctrl_mut().copy_from_slice(ctrl);
        d.qacc_warmstart_mut().copy_from_slice(warmstart);
        d.step1();
    }

    /// The flat state observation (dm_control's `flat_observation` order), in f64.
    pub fn observation(&self, out: &mut [f64]) {
        let d = &self.data;
        match &self.layout {
            Layout::Walker { torso, .. } => {
                let xmat = d.xmat();
                let mut k = 0;
                for m in &xmat[1..] {
                    out[k] = m[0];
                    out[k + 1] = m[2];
                    k += 2;
                }
                out[k] = d.xpos()[*torso][2];
                k += 1;
                out[k..k + d.qvel().len()].copy_from_slice(d.qvel());
            }
            Layout::Quadruped {
                torso,
                hinge_qpos,
                hinge_qvel,
                velocimeter,
                imu,
                force_torque,
                ..
            } => {
                let (qpos, qvel, s) = (d.qpos(), d.qvel(), d.sensordata());
                let mut k = 0;
                let mut push = |v: f64| {
                    out[k] = v;
                    k += 1;
                };
                hinge_qpos.iter().for_each(|&a| push(qpos[a]));
                hinge_qvel.iter().for_each(|&a| push(qvel[a]));
                d.act().iter().for_each(|&a| push(a));
                (0..3).for_each(|i| push(s[velocimeter + i]));
                push(d.xmat()[*torso][8]);
                imu.iter()
                    .for_each(|&a| (0..3).for_each(|i| push(s[a + i])));
                force_torque
                    .iter()
                    .for_each(|&a| (0..3).for_each(|i| push(crate::libm::asinh(s[a + i]))));
            }
            Layout::Jaco(jaco) => jaco.observation(d, out),
        }
    }

    /// The task reward for the current state.
    pub fn reward(&mut self) -> f64 {
        match self.layout {
            Layout::Walker {
                torso,
                subtreelinvel,
            } => {
                if self.task == Task::WalkerFlip {
                    // subtree_angmom is filled by mj_subtreeVel; recompute it to be sure.
                    self.data.subtree_vel();
                }
                let d = &self.data;
                let r = WalkerReadout {
                    torso_height: d.xpos()[torso][2],
                    torso_upright: d.xmat()[torso][8],
                    horizontal_velocity: d.sensordata()[subtreelinvel],
                    angmom_y: d.subtree_angmom()[torso][1],
                };
                tasks::walker_reward(self.task, &r)
            }
            Layout::Quadruped {
                torso,
                velocimeter,
                center_of_mass,
                ..
            } => {
                let d = &self.data;
                let r = QuadrupedReadout {
                    torso_upright: d.xmat()[torso][8],
                    torso_velocity_x: d.sensordata()[velocimeter],
                    com_z: d.sensordata()[center_of_mass + 2],
                };
                tasks::quadruped_reward(self.task, &r)
            }
            Layout::Jaco(ref jaco) => jaco.reward(&self.data),
        }
    }
}

/// `mj_forward` with `mjDSBL_ACTUATION` set, restoring the flags afterwards.
pub(crate) fn forward_without_actuation(data: &mut MjData<Box<MjModel>>) {
    let opt = data.model_opt_mut();
    let old = opt.disableflags;
    opt.disableflags = old | MjtDisableBit::mjDSBL_ACTUATION as i32;
    data.forward();
    data.model_opt_mut().disableflags = old;
}

/// Visual-only model edits. The offscreen buffer is always made the image size: DMC's 640×480
/// default only costs a larger clear and MSAA resolve per frame, and frames stay byte-identical
/// to dm_control's (tests/parity.rs). `fast` adds the other fast knobs (MuJoCo notes §3.5), which
/// change the pixels: no shadow map, no MSAA, no reflections.
pub fn apply_render_knobs(model: &mut MjModel, knobs: RenderKnobs) {
    let vis = model.vis_mut();
    vis.global.offwidth = knobs.width.max(1) as i32;
    vis.global.offheight = knobs.height.max(1) as i32;
    if knobs.fast {
        vis.quality.shadowsize = 0;
        vis.quality.offsamples = 0;
        model
            .mat_reflectance_mut()
            .iter_mut()
            .for_each(|r| *r = 0.0);
    }
}
