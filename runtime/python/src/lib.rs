//! The Python module `reverie`: the step API ([`reverie::Agent`]) and env plugins
//! ([`reverie::plugin::Env`]) with numpy arrays in and out.
//!
//! ```python
//! import reverie
//! agent = reverie.Agent.open("checkpoints/walker_stand", planner="dyna_mpc", budget_ms=50)
//! env = agent.make_env(seed=0)          # the env and config the checkpoint was trained on
//! obs, info = env.reset()
//! agent.reset()
//! while True:
//!     action = agent.step(obs)          # float32 [A]; `out=` writes into an array instead
//!     obs, reward, terminated, truncated, info = env.step(action)
//!     if terminated or truncated:
//!         break
//! ```
//!
//! Observations are read in place when they are C-contiguous arrays of the checkpoint's dtype
//! (uint8 H×W×C frames, float32 state vectors); anything else array-like is converted once
//! (float64 states, lists, strided views). The GIL is released while a step runs; each object
//! has a lock, so threads may share one (their calls run one at a time). Errors are
//! [`Error`] subclasses, one per [`AgentErrorKind`] (the C API's statuses), with the runtime's
//! message naming the thing and the fix.

use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use numpy::ndarray::{ArrayView, Dimension, IxDyn};
use numpy::{
    PyArray, PyArray1, PyArray2, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods, ToPyArray,
};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use reverie::model::ObsSpace;
use reverie::plugin::{default_search_path, EnvObs, PluginError as RuntimePluginError, Registry};
use reverie::{AgentError, AgentErrorKind, AgentOptions, AgentSpec, AgentState, Observation};

create_exception!(
    reverie,
    Error,
    PyException,
    "Every error of the reverie module."
);
create_exception!(
    reverie,
    CheckpointError,
    Error,
    "The checkpoint is missing, unreadable, of another format, or does not build a model."
);
create_exception!(
    reverie,
    ObservationError,
    Error,
    "An observation of the wrong shape or dtype."
);
create_exception!(
    reverie,
    NonFiniteError,
    ObservationError,
    "An observation value that is NaN or infinite."
);
create_exception!(
    reverie,
    ArgumentError,
    Error,
    "Another argument is invalid (an option, a slot index, an output array)."
);
create_exception!(
    reverie,
    StateError,
    Error,
    "An agent state that does not fit this agent."
);
create_exception!(
    reverie,
    PluginError,
    Error,
    "A plugin (planner or env) is missing or failed."
);
create_exception!(
    reverie,
    InternalError,
    Error,
    "The model failed inside a step."
);

fn agent_error(e: AgentError) -> PyErr {
    let m = e.message;
    match e.kind {
        AgentErrorKind::Checkpoint => CheckpointError::new_err(m),
        AgentErrorKind::Observation => ObservationError::new_err(m),
        AgentErrorKind::NonFinite => NonFiniteError::new_err(m),
        AgentErrorKind::Argument => ArgumentError::new_err(m),
        AgentErrorKind::State => StateError::new_err(m),
        AgentErrorKind::Plugin => PluginError::new_err(m),
        AgentErrorKind::Internal => InternalError::new_err(m),
    }
}

fn plugin_error(e: RuntimePluginError) -> PyErr {
    PluginError::new_err(e.to_string())
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The plugin folders searched: the caller's, then the default path (`REVERIE_PLUGIN_PATH`, the
/// folder of the library holding the runtime and its `plugins/`).
fn search_path(first: &[PathBuf]) -> Vec<PathBuf> {
    let mut path = first.to_vec();
    path.extend(default_search_path());
    path
}

/// Observations as the step API reads them: borrowed from the caller's array when it is
/// contiguous and of the checkpoint's dtype, else converted once.
enum Frames<'py> {
    Pixels(PyReadonlyArrayDyn<'py, u8>),
    State(PyReadonlyArrayDyn<'py, f32>),
    PixelsCopy(Vec<u8>),
    StateCopy(Vec<f32>),
}

impl Frames<'_> {
    fn view(&self) -> Observation<'_> {
        match self {
            Frames::Pixels(a) => Observation::Pixels(a.as_slice().expect("checked contiguous")),
            Frames::State(a) => Observation::State(a.as_slice().expect("checked contiguous")),
            Frames::PixelsCopy(v) => Observation::Pixels(v),
            Frames::StateCopy(v) => Observation::State(v),
        }
    }
}

/// The shape of one observation of `space` (H, W, C or D; the first `len` of the array), and
/// what it is called. An array, so that checking a step's observation allocates nothing.
fn obs_shape(space: &ObsSpace) -> ([usize; 3], usize, &'static str) {
    match *space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => ([height, width, channels], 3, "uint8 H×W×C frames"),
        ObsSpace::State { dim } => ([dim, 0, 0], 1, "float32 state vectors"),
    }
}

/// Reads `obs` for `space`; `batch`: a leading axis of that many slots.
fn read_obs<'py>(
    py: Python<'py>,
    obs: &Bound<'py, PyAny>,
    space: &ObsSpace,
    batch: Option<usize>,
) -> PyResult<Frames<'py>> {
    let array = if obs.cast::<PyUntypedArray>().is_ok() {
        obs.clone()
    } else {
        py.import("numpy")?.call_method1("asarray", (obs,))?
    };
    let untyped = array.cast::<PyUntypedArray>()?;
    let (one, len, what) = obs_shape(space);
    let mut want = [0usize; 4];
    let lead = usize::from(batch.is_some());
    want[0] = batch.unwrap_or(0);
    want[lead..lead + len].copy_from_slice(&one[..len]);
    let want = &want[..lead + len];
    if untyped.shape() != want {
        return Err(ObservationError::new_err(format!(
            "observation: shape {:?}, the checkpoint takes {what} of shape {want:?}{}",
            untyped.shape(),
            if batch.is_some() {
                " (one per slot)"
            } else {
                ""
            }
        )));
    }
    // Only an error message needs the dtype's name (a Python str() call).
    let dtype = || untyped.dtype().to_string();
    match space {
        ObsSpace::Pixels { .. } => {
            let a = array.extract::<PyReadonlyArrayDyn<u8>>().map_err(|_| {
                ObservationError::new_err(format!(
                    "observation: dtype {}, the checkpoint takes {what} (convert with .astype(numpy.uint8))",
                    dtype()
                ))
            })?;
            Ok(if a.as_slice().is_ok() {
                Frames::Pixels(a)
            } else {
                Frames::PixelsCopy(a.as_array().iter().copied().collect())
            })
        }
        ObsSpace::State { .. } => {
            if let Ok(a) = array.extract::<PyReadonlyArrayDyn<f32>>() {
                return Ok(if a.as_slice().is_ok() {
                    Frames::State(a)
                } else {
                    Frames::StateCopy(a.as_array().iter().copied().collect())
                });
            }
            let a = array.extract::<PyReadonlyArrayDyn<f64>>().map_err(|_| {
                ObservationError::new_err(format!(
                    "observation: dtype {}, the checkpoint takes {what} (float64 is converted)",
                    dtype()
                ))
            })?;
            Ok(Frames::StateCopy(
                a.as_array().iter().map(|&v| v as f32).collect(),
            ))
        }
    }
}

/// A trained checkpoint served through the step API.
#[pyclass(module = "reverie", name = "Agent")]
struct PyAgent {
    agent: Mutex<reverie::Agent>,
    spec: AgentSpec,
    plugin_path: Vec<PathBuf>,
}

impl PyAgent {
    /// Steps every slot (`obs` read for `batch`) and writes the actions into `out` (checked
    /// against `shape`), or into a new array from `make`.
    fn step_out<'py, D: Dimension>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        batch: Option<usize>,
        out: Option<Bound<'py, PyArray<f32, D>>>,
        make: impl FnOnce() -> Bound<'py, PyArray<f32, D>>,
        shape: &[usize],
    ) -> PyResult<Bound<'py, PyArray<f32, D>>> {
        let out = match out {
            None => make(),
            Some(o) if o.shape() == shape && o.is_c_contiguous() => o,
            Some(o) => {
                return Err(ArgumentError::new_err(format!(
                "out: a C-contiguous float32 array of shape {shape:?} is needed, got shape {:?}",
                o.shape()
            )))
            }
        };
        let frames = read_obs(py, obs, &self.spec.obs, batch)?;
        let view = frames.view();
        let mut rw = out
            .try_readwrite()
            .map_err(|e| ArgumentError::new_err(format!("out: {e}")))?;
        let dst = rw.as_slice_mut().expect("checked contiguous");
        py.detach(|| {
            let mut agent = lock(&self.agent);
            let actions = match batch {
                None => agent.step(view)?,
                Some(_) => agent.step_batch(view)?,
            };
            dst.copy_from_slice(actions);
            Ok(())
        })
        .map_err(agent_error)?;
        drop(rw);
        Ok(out)
    }
}

#[pymethods]
impl PyAgent {
    /// Opens a checkpoint: an `agent.safetensors`, a checkpoint folder or a run folder (its
    /// newest checkpoint). `planner`: "actor", "dyna_mpc", "mppi" or a plugin id (default: the
    /// checkpoint's fine-tuning planner, else the actor); `planner_config`: TOML; `threads`: 0
    /// runs on the caller's thread; `budget_ms`: the anytime planning budget per step; `batch`:
    /// environments served (`step_batch`); `explore`: sample as training does; `device`: "cpu",
    /// "cuda" or "cuda:N" (a build with the `cuda` feature).
    #[staticmethod]
    #[pyo3(signature = (checkpoint, *, planner=None, planner_config=None, seed=0, threads=0,
                        budget_ms=None, batch=1, explore=false, plugin_path=Vec::new(),
                        device="cpu".to_string()))]
    #[allow(clippy::too_many_arguments)]
    fn open(
        py: Python<'_>,
        checkpoint: PathBuf,
        planner: Option<String>,
        planner_config: Option<String>,
        seed: u64,
        threads: usize,
        budget_ms: Option<f64>,
        batch: usize,
        explore: bool,
        plugin_path: Vec<PathBuf>,
        device: String,
    ) -> PyResult<Self> {
        let options = AgentOptions {
            planner,
            planner_config,
            seed,
            threads,
            budget_ms,
            batch,
            explore,
            plugin_path: plugin_path.clone(),
            device,
        };
        let agent = py
            .detach(|| reverie::Agent::open(&checkpoint, options))
            .map_err(agent_error)?;
        Ok(PyAgent {
            spec: agent.spec().clone(),
            agent: Mutex::new(agent),
            plugin_path,
        })
    }

    /// What the agent observes and does, and what it was trained on (a dict).
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = &self.spec;
        let d = PyDict::new(py);
        let (shape, len, _) = obs_shape(&s.obs);
        let kind = match s.obs {
            ObsSpace::Pixels { .. } => "pixels",
            ObsSpace::State { .. } => "state",
        };
        d.set_item("obs", kind)?;
        d.set_item("obs_shape", shape[..len].to_vec())?;
        d.set_item("action_dim", s.action_dim)?;
        d.set_item("action_low", s.action_low.clone())?;
        d.set_item("action_high", s.action_high.clone())?;
        d.set_item("env", &s.env)?;
        d.set_item("env_config", &s.env_config)?;
        d.set_item("task", s.task.clone())?;
        d.set_item("planner", &s.planner)?;
        d.set_item("planners", s.planners.clone())?;
        d.set_item("batch", s.batch)?;
        d.set_item("frames", s.frames)?;
        d.set_item("checkpoint", s.checkpoint.clone())?;
        Ok(d)
    }

    /// Starts a new episode in every slot, or in `slot` alone.
    #[pyo3(signature = (slot=None))]
    fn reset(&self, slot: Option<usize>) -> PyResult<()> {
        let mut agent = lock(&self.agent);
        match slot {
            None => agent.reset(),
            Some(i) => agent.reset_slot(i),
        }
        .map_err(agent_error)
    }

    /// One action (float32, [A]) for one observation (an agent with batch 1).
    #[pyo3(signature = (obs, out=None))]
    fn step<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        out: Option<Bound<'py, PyArray1<f32>>>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let a = self.spec.action_dim;
        self.step_out(py, obs, None, out, || PyArray1::zeros(py, a, false), &[a])
    }

    /// One action per slot (float32, [batch, A]) for one observation per slot ([batch, ...]).
    #[pyo3(signature = (obs, out=None))]
    fn step_batch<'py>(
        &self,
        py: Python<'py>,
        obs: &Bound<'py, PyAny>,
        out: Option<Bound<'py, PyArray2<f32>>>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let (n, a) = (self.spec.batch, self.spec.action_dim);
        let make = || PyArray2::zeros(py, [n, a], false);
        self.step_out(py, obs, Some(n), out, make, &[n, a])
    }

    /// Seconds per `Agent::step` over `n` steps on `obs`, timed inside Rust with no Python in
    /// between: the reference against which scripts/bench_python.py measures `step`'s overhead.
    fn _rust_step_seconds(
        &self,
        py: Python<'_>,
        obs: &Bound<'_, PyAny>,
        n: usize,
    ) -> PyResult<f64> {
        let frames = read_obs(py, obs, &self.spec.obs, None)?;
        let view = frames.view();
        py.detach(|| {
            let mut agent = lock(&self.agent);
            let t = Instant::now();
            for _ in 0..n {
                agent.step(view)?;
            }
            Ok(t.elapsed().as_secs_f64() / n.max(1) as f64)
        })
        .map_err(agent_error)
    }

    /// The whole acting state as bytes (latent state, last actions, random streams, planner
    /// warm starts): fork, roll back, or move an episode to another process.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let state = lock(&self.agent).state().map_err(agent_error)?;
        Ok(PyBytes::new(py, state.as_bytes()))
    }

    /// Restores bytes from `state()`; checked against this agent before anything changes.
    fn set_state(&self, state: &Bound<'_, PyBytes>) -> PyResult<()> {
        let state = AgentState::from_bytes(state.as_bytes().to_vec());
        lock(&self.agent).set_state(&state).map_err(agent_error)
    }

    /// The env the checkpoint was trained on, with its config as trained and this seed;
    /// `config` (TOML) replaces the keys it names (e.g. "max_steps = 200").
    #[pyo3(signature = (seed=0, config=None))]
    fn make_env(&self, seed: u64, config: Option<&str>) -> PyResult<PyEnv> {
        let table = |toml_text: &str, what: &str| {
            toml::from_str::<toml::Table>(toml_text)
                .map_err(|e| ArgumentError::new_err(format!("{what} is not TOML: {e}")))
        };
        let mut merged = table(&self.spec.env_config, "the checkpoint's env config")?;
        if let Some(c) = config {
            merged.extend(table(c, "config")?);
        }
        merged.insert("seed".into(), toml::Value::Integer(seed as i64));
        let merged = toml::to_string(&merged).expect("a TOML table serialises");
        PyEnv::open(&self.spec.env, &merged, &self.plugin_path)
    }

    fn __repr__(&self) -> String {
        format!(
            "reverie.Agent({} on {}, planner {}, batch {})",
            self.spec.checkpoint.display(),
            self.spec.env,
            self.spec.planner,
            self.spec.batch
        )
    }
}

struct EnvCell {
    env: reverie::plugin::Env,
    obs: EnvObs,
}

/// An env plugin with a gymnasium-style API. The observation is the frame (uint8 H×W×C) when
/// the env renders, else the state vector (float32) — the one an agent trained on it takes.
#[pyclass(module = "reverie", name = "Env")]
struct PyEnv {
    cell: Mutex<EnvCell>,
    id: String,
    action_dim: usize,
    shape: Vec<usize>,
}

impl PyEnv {
    fn open(id: &str, config: &str, plugin_path: &[PathBuf]) -> PyResult<Self> {
        let registry = Registry::discover(search_path(plugin_path)).map_err(plugin_error)?;
        let env = registry.env(id, config).map_err(plugin_error)?;
        let spec = env.spec();
        let shape = if spec.obs_height * spec.obs_width * spec.obs_channels > 0 {
            vec![
                spec.obs_height as usize,
                spec.obs_width as usize,
                spec.obs_channels as usize,
            ]
        } else {
            vec![spec.state_dim as usize]
        };
        Ok(PyEnv {
            id: env.descriptor().id.clone(),
            action_dim: spec.action_dim as usize,
            shape,
            cell: Mutex::new(EnvCell {
                obs: env.observation_buffers(),
                env,
            }),
        })
    }

    fn observation<'py>(&self, py: Python<'py>, obs: &EnvObs) -> Bound<'py, PyAny> {
        let shape = IxDyn(&self.shape);
        if obs.pixels.is_empty() {
            ArrayView::from_shape(shape, &obs.state[..])
                .expect("sized by the spec")
                .to_pyarray(py)
                .into_any()
        } else {
            ArrayView::from_shape(shape, &obs.pixels[..])
                .expect("sized by the spec")
                .to_pyarray(py)
                .into_any()
        }
    }
}

#[pymethods]
impl PyEnv {
    /// Creates an instance of the env plugin `id` (an id or a short name such as "pointmass" or
    /// "dmc:walker_stand") with a TOML config.
    #[new]
    #[pyo3(signature = (id, config="", *, plugin_path=Vec::new()))]
    fn new(id: &str, config: &str, plugin_path: Vec<PathBuf>) -> PyResult<Self> {
        PyEnv::open(id, config, &plugin_path)
    }

    /// The env plugin's id.
    #[getter]
    fn id(&self) -> &str {
        &self.id
    }

    /// The size of an action (each in [-1, 1]).
    #[getter]
    fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The shape of an observation.
    #[getter]
    fn observation_shape(&self) -> Vec<usize> {
        self.shape.clone()
    }

    /// Starts an episode: `(obs, info)`.
    fn reset<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyDict>)> {
        let mut cell = lock(&self.cell);
        let EnvCell { env, obs } = &mut *cell;
        env.reset(obs).map_err(plugin_error)?;
        Ok((self.observation(py, obs), PyDict::new(py)))
    }

    /// One step: `(obs, reward, terminated, truncated, info)`; `info["discount"]` is the env's
    /// discount (0 at a terminal state).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, f32, bool, bool, Bound<'py, PyDict>)> {
        let action: Vec<f32> = match action.extract::<PyReadonlyArrayDyn<f32>>() {
            Ok(a) => a.as_array().iter().copied().collect(),
            Err(_) => action.extract().map_err(|_| {
                ArgumentError::new_err(format!(
                    "action: {} floats in [-1, 1] are needed, got {}",
                    self.action_dim,
                    action.repr().map(|r| r.to_string()).unwrap_or_default()
                ))
            })?,
        };
        let mut cell = lock(&self.cell);
        let EnvCell { env, obs } = &mut *cell;
        let s = env.step(&action, obs).map_err(plugin_error)?;
        let info = PyDict::new(py);
        info.set_item("discount", s.discount)?;
        Ok((
            self.observation(py, obs),
            s.reward,
            s.is_terminal,
            s.is_last && !s.is_terminal,
            info,
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "reverie.Env({}, observation {:?}, action {})",
            self.id, self.shape, self.action_dim
        )
    }
}

/// Model-based unsupervised RL agents (DreamerV2 world models with planners) served from
/// reverie checkpoints.
#[pymodule(name = "reverie")]
mod module {
    #[pymodule_export]
    use super::{
        ArgumentError, CheckpointError, Error, InternalError, NonFiniteError, ObservationError,
        PluginError, PyAgent, PyEnv, StateError,
    };
}
