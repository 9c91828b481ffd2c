//! The env proper: config, action rescaling, action repeat, time limit, observations.
//! Plain Rust (no ABI types), so tests and benchmarks drive it directly.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::DmcError;
use crate::physics::{Physics, RenderKnobs};
use crate::rng::RandomState;
use crate::tasks::Task;

/// How frames are rendered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RenderMode {
    /// DMC's own visual settings: frames equal dm_control's.
    #[default]
    Default,
    /// The fast knobs of MuJoCo notes §3.5 (no shadows, no reflections, no MSAA, small offscreen buffer):
    /// about 10× faster on llvmpipe, but frames differ from dm_control's (BENCHMARKS.md).
    Fast,
}

/// The env's TOML configuration; every key is optional (`task` defaults to `walker_walk`).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DmcConfig {
    /// One of `walker_{stand,walk,run,flip}`, `quadruped_{stand,walk,run,jump}`,
    /// `jaco_reach_{top_left,top_right,bottom_left,bottom_right}`.
    pub task: String,
    /// Seed of the episode-start draws, as dm_control's `task_kwargs={"random": seed}`
    /// (NumPy's legacy RandomState, so the same seed gives dm_control's initial states).
    pub seed: u64,
    /// Side of square pixel observations; 0 turns pixels off.
    pub image_size: u32,
    /// Width/height for non-square frames (override `image_size`).
    pub image_width: Option<u32>,
    pub image_height: Option<u32>,
    /// Also emit the flat state vector (walker 24, quadruped 78, Jaco 55 floats).
    pub state: bool,
    /// Fixed camera id; default 0 for walker, 2 for quadruped, 0 (`front_close`) for Jaco (URLB).
    pub camera: Option<u32>,
    /// Control steps per agent step; rewards are summed over them.
    pub action_repeat: u32,
    /// Report zero reward (reward-free pre-training).
    pub reward_free: bool,
    /// The DMC asset folder (holding `suite/walker.xml`); default: `$REVERIE_DMC_ASSETS`, else
    /// the repository's `assets/dmc` written by `scripts/setup-mujoco.sh`.
    pub assets_dir: Option<PathBuf>,
    /// `"default"` (dm_control-equal frames) or `"fast"`.
    pub render: RenderMode,
}

impl Default for DmcConfig {
    fn default() -> Self {
        Self {
            task: "walker_walk".into(),
            seed: 0,
            image_size: 64,
            image_width: None,
            image_height: None,
            state: false,
            camera: None,
            action_repeat: 2,
            reward_free: false,
            assets_dir: None,
            render: RenderMode::Default,
        }
    }
}

const STATE_MAGIC: &[u8] = b"reverie-dmc-state-v1\0";

/// Largest frame side accepted.
pub const MAX_IMAGE_SIDE: u32 = 4096;

/// The asset folder used when the config names none.
pub fn default_assets_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("REVERIE_DMC_ASSETS") {
        return PathBuf::from(p);
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../assets/dmc")
}

impl DmcConfig {
    pub fn from_toml(text: &str) -> Result<Self, DmcError> {
        toml::from_str(text).map_err(|e| DmcError::Config(e.message().to_string()))
    }

    /// Frame width and height; (0, 0) when pixels are off.
    pub fn frame_size(&self) -> (u32, u32) {
        (
            self.image_width.unwrap_or(self.image_size),
            self.image_height.unwrap_or(self.image_size),
        )
    }

    pub fn pixels(&self) -> bool {
        let (w, h) = self.frame_size();
        w > 0 && h > 0
    }
}

/// The outcome of one agent step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// Task reward summed over the action repeat (0 in reward-free mode).
    pub reward: f64,
    /// Always 1: no URLB task has terminal states.
    pub discount: f64,
    /// The time limit (1000 control steps, Jaco 250) was reached.
    pub is_last: bool,
}

/// Where `reset`/`step` write observations; `None` skips that part.
#[derive(Debug, Default)]
pub struct ObsOut<'a> {
    pub pixels: Option<&'a mut [u8]>,
    pub state: Option<&'a mut [f32]>,
}

/// A URLB env instance.
pub struct DmcEnv {
    cfg: DmcConfig,
    task: Task,
    physics: Physics,
    rng: RandomState,
    #[cfg(feature = "render")]
    renderer: Option<crate::render::FrameRenderer>,
    /// f32 action bounds of the float32 action spec and the f64 scale dm_control derives from
    /// them: `ctrl = f32(lo + scale * (a + 1))` (URLB: ActionDType → action_scale wrappers).
    ctrl_lo: Vec<f64>,
    ctrl_scale: Vec<f64>,
    ctrl: Vec<f64>,
    state_buf: Vec<f64>,
    /// Control steps taken this episode; `None` before the first reset.
    control_steps: Option<usize>,
    /// Time spent rendering (for the benchmark's split).
    pub render_time: std::time::Duration,
}

impl std::fmt::Debug for DmcEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DmcEnv")
            .field("task", &self.task)
            .field("cfg", &self.cfg)
            .finish()
    }
}

impl DmcEnv {
    pub fn from_toml(text: &str) -> Result<Self, DmcError> {
        Self::new(DmcConfig::from_toml(text)?)
    }

    pub fn new(cfg: DmcConfig) -> Result<Self, DmcError> {
        let task = Task::from_name(&cfg.task).ok_or_else(|| {
            let names: Vec<&str> = Task::ALL.iter().map(|t| t.name()).collect();
            DmcError::Config(format!(
                "unknown task {:?}; this plugin serves {}",
                cfg.task,
                names.join(", ")
            ))
        })?;
        let seed = u32::try_from(cfg.seed)
            .map_err(|_| DmcError::Config(format!("seed {} is above 2^32 - 1", cfg.seed)))?;
        if cfg.action_repeat == 0 {
            return Err(DmcError::Config("action_repeat must be at least 1".into()));
        }
        let (w, h) = cfg.frame_size();
        if (w == 0) != (h == 0) {
            return Err(DmcError::Config(format!(
                "image width {w} and height {h}: both must be 0 (no pixels) or both positive"
            )));
        }
        if w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
            return Err(DmcError::Config(format!(
                "image {w}x{h} is larger than {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE}"
            )));
        }
        if !cfg.pixels() && !cfg.state {
            return Err(DmcError::Config(
                "no observation: set image_size > 0 or state = true".into(),
            ));
        }
        #[cfg(not(feature = "render"))]
        if cfg.pixels() {
            return Err(DmcError::Renderer(
                "this build has no renderer (feature `render`); set image_size = 0".into(),
            ));
        }
        let assets = cfg.assets_dir.clone().unwrap_or_else(default_assets_dir);
        let knobs = RenderKnobs {
            fast: cfg.render == RenderMode::Fast && cfg.pixels(),
            width: w,
            height: h,
        };
        let physics = Physics::new(task, &assets, knobs)?;
        let ncam = physics.model().ffi().ncam as u32;
        let camera = cfg.camera.unwrap_or(task.domain().default_camera() as u32);
        if cfg.pixels() && camera >= ncam {
            return Err(DmcError::Config(format!(
                "camera {camera} does not exist: the {} model has cameras 0..{}",
                task.domain().name(),
                ncam.saturating_sub(1)
            )));
        }
        #[cfg(feature = "render")]
        let renderer = if cfg.pixels() {
            Some(crate::render::FrameRenderer::new(
                physics.model(),
                w,
                h,
                camera as usize,
            )?)
        } else {
            None
        };
        let (mut ctrl_lo, mut ctrl_scale) = (Vec::new(), Vec::new());
        for [lo, hi] in physics.ctrl_range() {
            let (lo32, hi32) = (lo as f32, hi as f32);
            ctrl_lo.push(lo32 as f64);
            // (orig_max - orig_min) is float32 arithmetic; the division by (1 - -1) is float64.
            ctrl_scale.push((hi32 - lo32) as f64 / 2.0);
        }
        let nu = ctrl_lo.len();
        Ok(Self {
            rng: RandomState::new(seed),
            task,
            physics,
            #[cfg(feature = "render")]
            renderer,
            ctrl_lo,
            ctrl_scale,
            ctrl: vec![0.0; nu],
            state_buf: vec![0.0; task.domain().state_dim()],
            control_steps: None,
            render_time: std::time::Duration::ZERO,
            cfg,
        })
    }

    pub fn task(&self) -> Task {
        self.task
    }
    pub fn config(&self) -> &DmcConfig {
        &self.cfg
    }
    pub fn action_dim(&self) -> usize {
        self.ctrl.len()
    }
    pub fn state_dim(&self) -> usize {
        self.state_buf.len()
    }
    /// Agent steps per episode: ceil(control steps / action_repeat).
    pub fn max_agent_steps(&self) -> usize {
        let r = self.cfg.action_repeat as usize;
        self.task.domain().step_limit().div_ceil(r)
    }
    pub fn physics(&self) -> &Physics {
        &self.physics
    }
    pub fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }
    /// Control steps taken in the current episode (`None` before the first reset).
    pub fn control_steps(&self) -> Option<usize> {
        self.control_steps
    }

    /// Restarts the seed's sequence of initial states.
    pub fn reseed(&mut self, seed: u32) {
        self.rng = RandomState::new(seed);
    }

    /// Starts an episode from the next seeded initial state and writes its first observation.
    pub fn reset(&mut self, obs: ObsOut<'_>) -> Result<(), DmcError> {
        self.check_obs(&obs)?;
        self.physics.initialize_episode(&mut self.rng)?;
        self.control_steps = Some(0);
        self.observe(obs)
    }

    /// Starts an episode from a given qpos/qvel (as a reset leaves them; used to replay
    /// dm_control's recorded initial states) without drawing from the RNG.
    pub fn reset_to_state(
        &mut self,
        qpos: &[f64],
        qvel: &[f64],
        obs: ObsOut<'_>,
    ) -> Result<(), DmcError> {
        self.check_obs(&obs)?;
        self.physics.set_state(qpos, qvel)?;
        self.control_steps = Some(0);
        self.observe(obs)
    }

    /// Validates an agent action and maps it onto the actuator ranges (into `self.ctrl`).
    pub fn set_action(&mut self, action: &[f32]) -> Result<(), DmcError> {
        if action.len() != self.ctrl.len() {
            return Err(DmcError::InvalidInput(format!(
                "action has {} values, {} takes {}",
                action.len(),
                self.task.name(),
                self.ctrl.len()
            )));
        }
        for (i, &a) in action.iter().enumerate() {
            if !a.is_finite() {
                return Err(DmcError::NonFinite(format!("action[{i}] is {a}")));
            }
            if !(-1.0..=1.0).contains(&a) {
                return Err(DmcError::InvalidInput(format!(
                    "action[{i}] = {a} is outside [-1, 1]"
                )));
            }
            let c = self.ctrl_lo[i] + self.ctrl_scale[i] * (a as f64 + 1.0);
            self.ctrl[i] = c as f32 as f64;
        }
        Ok(())
    }

    /// The actuator controls the last action mapped to.
    pub fn ctrl(&self) -> &[f64] {
        &self.ctrl
    }

    /// One agent step: `action_repeat` control steps with the same action, rewards summed.
    pub fn step(&mut self, action: &[f32], obs: ObsOut<'_>) -> Result<StepOutcome, DmcError> {
        self.check_obs(&obs)?;
        let done = match self.control_steps {
            None => {
                return Err(DmcError::InvalidInput(
                    "step before the first reset; call reset".into(),
                ))
            }
            Some(n) => n,
        };
        let limit = self.task.domain().step_limit();
        if done >= limit {
            return Err(DmcError::InvalidInput(
                "the episode is over (time limit reached); call reset".into(),
            ));
        }
        self.set_action(action)?;
        let mut reward = 0.0;
        let mut steps = done;
        for _ in 0..self.cfg.action_repeat {
            self.physics.set_ctrl(&self.ctrl);
            self.physics.control_step();
            let r = self.physics.reward();
            steps += 1;
            reward += r;
            if steps >= limit {
                break;
            }
        }
        self.control_steps = Some(steps);
        self.observe(obs)?;
        Ok(StepOutcome {
            reward: if self.cfg.reward_free { 0.0 } else { reward },
            discount: 1.0,
            is_last: steps >= limit,
        })
    }

    /// The flat state observation in f64 (the f32 one is this, rounded).
    pub fn state_f64(&mut self) -> &[f64] {
        self.physics.observation(&mut self.state_buf);
        &self.state_buf
    }

    /// Serialises what a continuation needs: the RNG, the step count and MuJoCo's state
    /// (time, qpos, qvel, act, ctrl, warm start). Loading it into an env of the same config and
    /// stepping on gives bitwise the same trajectory.
    pub fn save_state(&self) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(STATE_MAGIC);
        let name = self.task.name().as_bytes();
        b.push(name.len() as u8);
        b.extend_from_slice(name);
        let steps = self.control_steps.map_or(u64::MAX, |n| n as u64);
        b.extend_from_slice(&steps.to_le_bytes());
        self.rng.save(&mut b);
        let d = self.physics.data();
        let mut put = |v: &[f64]| v.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
        put(&[d.time()]);
        put(d.qpos());
        put(d.qvel());
        put(d.act());
        put(d.ctrl());
        put(d.qacc_warmstart());
        b
    }

    /// Restores a blob written by [`DmcEnv::save_state`] for the same task.
    pub fn load_state(&mut self, blob: &[u8]) -> Result<(), DmcError> {
        let bad = |why: &str| DmcError::State(format!("cannot load dmc state: {why}"));
        let mut rest = blob
            .strip_prefix(STATE_MAGIC)
            .ok_or_else(|| bad("not a dmc state blob (or another version)"))?;
        let mut take = |n: usize| -> Result<&[u8], DmcError> {
            if rest.len() < n {
                return Err(bad("truncated"));
            }
            let (a, b) = rest.split_at(n);
            rest = b;
            Ok(a)
        };
        let n = take(1)?[0] as usize;
        let name = take(n)?;
        if name != self.task.name().as_bytes() {
            return Err(bad(&format!(
                "saved for {:?}, this env runs {}",
                String::from_utf8_lossy(name),
                self.task.name()
            )));
        }
        let steps = u64::from_le_bytes(take(8)?.try_into().unwrap());
        let rng = RandomState::load(take(RandomState::SAVED_LEN)?).ok_or_else(|| bad("RNG"))?;
        let m = self.physics.model().ffi();
        let sizes = [1, m.nq, m.nv, m.na, m.nu, m.nv].map(|x| x as usize);
        let mut vals = Vec::with_capacity(sizes.len());
        for n in sizes {
            let raw = take(8 * n)?;
            vals.push(
                raw.chunks(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect::<Vec<f64>>(),
            );
        }
        if !rest.is_empty() {
            return Err(bad("trailing bytes"));
        }
        if vals.iter().flatten().any(|v| !v.is_finite()) {
            return Err(bad("non-finite values"));
        }
        let limit = self.task.domain().step_limit() as u64;
        if steps != u64::MAX && steps > limit {
            return Err(bad("step count beyond the time limit"));
        }
        self.rng = rng;
        self.control_steps = (steps != u64::MAX).then_some(steps as usize);
        self.physics
            .restore(vals[0][0], &vals[1], &vals[2], &vals[3], &vals[4], &vals[5]);
        Ok(())
    }

    fn check_obs(&self, obs: &ObsOut<'_>) -> Result<(), DmcError> {
        if let Some(s) = &obs.state {
            if !self.cfg.state {
                return Err(DmcError::InvalidInput(
                    "state buffer given but state observations are off (state = false)".into(),
                ));
            }
            if s.len() != self.state_buf.len() {
                return Err(DmcError::InvalidInput(format!(
                    "state buffer has {} floats, {} has {}",
                    s.len(),
                    self.task.name(),
                    self.state_buf.len()
                )));
            }
        }
        if let Some(p) = &obs.pixels {
            let (w, h) = self.cfg.frame_size();
            let want = (w * h * 3) as usize;
            if !self.cfg.pixels() {
                return Err(DmcError::InvalidInput(
                    "pixel buffer given but pixels are off (image_size = 0)".into(),
                ));
            }
            if p.len() != want {
                return Err(DmcError::InvalidInput(format!(
                    "pixel buffer has {} bytes, a {w}x{h}x3 frame has {want}",
                    p.len()
                )));
            }
            #[cfg(feature = "render")]
            if let Some(r) = &self.renderer {
                r.check_thread()?;
            }
        }
        Ok(())
    }

    fn observe(&mut self, obs: ObsOut<'_>) -> Result<(), DmcError> {
        if let Some(s) = obs.state {
            self.physics.observation(&mut self.state_buf);
            for (o, v) in s.iter_mut().zip(&self.state_buf) {
                *o = *v as f32;
            }
        }
        if let Some(p) = obs.pixels {
            self.render_into(p)?;
        }
        Ok(())
    }

    /// Renders the current state into `out` (H × W × 3 bytes).
    #[cfg(feature = "render")]
    pub fn render_into(&mut self, out: &mut [u8]) -> Result<(), DmcError> {
        let t = std::time::Instant::now();
        let r = self
            .renderer
            .as_mut()
            .ok_or_else(|| DmcError::InvalidInput("pixels are off (image_size = 0)".into()))?;
        r.render(self.physics.data_mut(), out)?;
        self.render_time += t.elapsed();
        Ok(())
    }

    #[cfg(not(feature = "render"))]
    pub fn render_into(&mut self, _out: &mut [u8]) -> Result<(), DmcError> {
        Err(DmcError::Renderer(
            "this build has no renderer (feature `render`)".into(),
        ))
    }
}
