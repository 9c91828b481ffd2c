//! The supervised Dreamer training loop (seed-code §4.1 with the task reward; also the paper's
//! oracle): seed frames of uniform actions, one update every `train_every_frames`, evaluation
//! over `num_eval_episodes` with the actor mean, checkpoints with exact resume.
//!
//! Decisions against the reference, each deliberate:
//! * Q3 (seed actions U(−A, A)): not reproduced. The env ABI rejects actions outside [−1, 1], so
//!   seed actions are U(−1, 1) (what the reference's MuJoCo clamp makes of most of them anyway).
//! * Q13 (unseeded replay sampling): not reproduced; the sampler has its own seeded stream, so a
//!   run is reproducible from `train.seed`.
//! * Evaluation runs on a fresh env instance per evaluation, seeded from the run seed and the
//!   evaluation index (the reference keeps one eval env alive); this keeps resume exact without
//!   needing the eval env's state.
//! * Checkpoints are taken at episode ends only, and a run stops at the first episode end at or
//!   after `num_train_frames`, so every checkpoint is resumable exactly; a crash loses at most the
//!   in-flight episode.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use reverie_nn::Rng;
use serde::{Deserialize, Serialize};

use super::config::{Config, ObsKind};
use super::dreamer::{ActState, Dreamer, UpdateMetrics};
use super::metrics::Metrics;
use super::report;
use crate::checkpoint;
use crate::model::{Batch, ObsSpace};
use crate::plugin::{Env, EnvObs, Registry};
use crate::replay::{atomic_write, Episode, RawBatch, Replay, ReplaySpec};

/// Counters and RNG states: everything besides tensors that resume needs.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrainState {
    pub step: u64,
    pub episodes: u64,
    pub updates: u64,
    pub model_opt_t: u64,
    pub actor_opt_t: u64,
    pub critic_opt_t: u64,
    pub reward_norm_mag: f64,
    pub rng: [u64; 4],
    pub rng_replay: [u64; 4],
    pub replay_next_id: u64,
    /// The oldest episode the checkpoint's replay index holds (absent in older checkpoints).
    #[serde(default)]
    pub replay_first_id: Option<u64>,
    pub metrics_sizes: Vec<u64>,
    pub next_eval_frame: u64,
    pub next_ckpt_frame: u64,
    pub next_report_frame: u64,
    pub evals: u64,
    pub elapsed_secs: f64,
    pub last_return: Option<f64>,
    pub last_eval: Option<f64>,
}

pub struct RunOptions {
    pub dir: PathBuf,
    pub progress: bool,
}

/// Converts an env observation to the model's input (1, ...): pixels HWC u8 → CHW in
/// [−0.5, 0.5] (seed-code §5.1), or the state vector.
pub fn obs_tensor(obs: &EnvObs, space: &ObsSpace, dev: &Device) -> Result<Tensor> {
    Ok(match space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => {
            let v = hwc_to_chw(&obs.pixels, *height, *width, *channels);
            Tensor::from_vec(v, (1, *channels, *height, *width), dev)?
        }
        ObsSpace::State { dim } => Tensor::from_vec(obs.state.clone(), (1, *dim), dev)?,
    })
}

fn hwc_to_chw(px: &[u8], h: usize, w: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0f32; px.len()];
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                out[(ch * h + y) * w + x] = px[(y * w + x) * c + ch] as f32 / 255.0 - 0.5;
            }
        }
    }
    out
}

/// A sampled host batch as model tensors.
pub fn batch_tensors(
    raw: &RawBatch,
    space: &ObsSpace,
    action_dim: usize,
    dev: &Device,
) -> Result<Batch> {
    let (b, t) = (raw.batch, raw.length);
    let obs = match space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => {
            let frame = height * width * channels;
            let mut v = Vec::with_capacity(raw.pixels.len());
            for f in raw.pixels.chunks_exact(frame) {
                v.extend(hwc_to_chw(f, *height, *width, *channels));
            }
            Tensor::from_vec(v, (b, t, *channels, *height, *width), dev)?
        }
        ObsSpace::State { dim } => Tensor::from_vec(raw.state.clone(), (b, t, *dim), dev)?,
    };
    Ok(Batch {
        obs,
        action: Tensor::from_vec(raw.action.clone(), (b, t, action_dim), dev)?,
        reward: Tensor::from_vec(raw.reward.clone(), (b, t), dev)?,
        is_first: Tensor::from_vec(raw.is_first.clone(), (b, t), dev)?,
    })
}

pub struct Trainer {
    pub cfg: Config,
    pub dir: PathBuf,
    pub agent: Dreamer,
    pub replay: Replay,
    pub registry: Registry,
    env_id: String,
    env_cfg: String,
    env: Env,
    space: ObsSpace,
    action_dim: usize,
    action_repeat: u64,
    metrics: Metrics,
    pub st: TrainState,
    rng: Rng,
    rng_replay: Rng,
    dev: Device,
    progress: bool,
}

fn obs_space(cfg: &Config, env: &Env) -> Result<ObsSpace> {
    let s = env.spec();
    Ok(match cfg.env.obs {
        ObsKind::Pixels => {
            if s.obs_channels == 0 {
                bail!("the env has no pixel observation; use env.obs = \"state\"");
            }
            ObsSpace::Pixels {
                height: s.obs_height as usize,
                width: s.obs_width as usize,
                channels: s.obs_channels as usize,
            }
        }
        ObsKind::State => {
            if s.state_dim == 0 {
                bail!("the env has no state observation; use env.obs = \"pixels\"");
            }
            ObsSpace::State {
                dim: s.state_dim as usize,
            }
        }
    })
}

/// Observed steps before the open-loop prediction starts (Dreamer's report uses 5).
pub const OPEN_LOOP_CONTEXT: usize = 5;
const CKPT: &str = "ckpt";
const REPLAY: &str = "replay";

impl Trainer {
    /// A new run in `opts.dir` (which must not hold a run yet), or a resumed one.
    pub fn new(cfg: Config, registry: Registry, opts: &RunOptions) -> Result<Self> {
        let dir = opts.dir.clone();
        std::fs::create_dir_all(&dir)?;
        let (env_id, env_cfg) = cfg.env_plugin()?;
        let env = registry
            .env(&env_id, &env_cfg)
            .with_context(|| format!("creating env {env_id}"))?;
        let space = obs_space(&cfg, &env)?;
        let action_dim = env.spec().action_dim as usize;
        let action_repeat = env.spec().action_repeat.max(1) as u64;
        let dev = Device::Cpu;
        let mut rng = Rng::new(cfg.train.seed);
        let agent = Dreamer::new(&cfg.agent, &space, action_dim, &mut rng, &dev)?;
        let rng_replay = rng.fork();
        let pixels = match space {
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => (height, width, channels),
            ObsSpace::State { .. } => (0, 0, 0),
        };
        let state_dim = match space {
            ObsSpace::State { dim } => dim,
            ObsSpace::Pixels { .. } => 0,
        };
        let rspec = ReplaySpec {
            pixels,
            state_dim,
            action_dim,
        };
        let replay = Replay::open(
            &dir.join(REPLAY),
            rspec,
            cfg.replay.capacity,
            cfg.replay.minlen,
        )?;
        let metrics = Metrics::new(&dir)?;
        let st = TrainState {
            step: 0,
            episodes: 0,
            updates: 0,
            model_opt_t: 0,
            actor_opt_t: 0,
            critic_opt_t: 0,
            reward_norm_mag: 1.0,
            rng: [0; 4],
            rng_replay: [0; 4],
            replay_next_id: 0,
            replay_first_id: None,
            metrics_sizes: vec![],
            next_eval_frame: 0,
            next_ckpt_frame: cfg.train.checkpoint_every_frames,
            next_report_frame: cfg.train.report_every_frames,
            evals: 0,
            elapsed_secs: 0.0,
            last_return: None,
            last_eval: None,
        };
        Ok(Trainer {
            cfg,
            dir,
            agent,
            replay,
            registry,
            env_id,
            env_cfg,
            env,
            space,
            action_dim,
            action_repeat,
            metrics,
            st,
            rng,
            rng_replay,
            dev,
            progress: opts.progress,
        })
    }

    /// Whether `dir` holds a checkpoint to resume from.
    pub fn has_checkpoint(dir: &Path) -> bool {
        dir.join(CKPT).join("LATEST").exists()
    }

    /// The config stored in a run's latest checkpoint.
    pub fn checkpoint_config(dir: &Path) -> Result<Config> {
        let latest = Self::latest_dir(dir)?;
        let l = checkpoint::load(&latest.join("agent.safetensors"))?;
        checkpoint::check_version(&l)?;
        Ok(serde_json::from_str(l.meta("config")?)?)
    }

    fn latest_dir(dir: &Path) -> Result<PathBuf> {
        let name = std::fs::read_to_string(dir.join(CKPT).join("LATEST"))
            .with_context(|| format!("{} has no checkpoint", dir.display()))?;
        Ok(dir.join(CKPT).join(name.trim()))
    }

    fn frames(&self) -> u64 {
        self.st.step * self.action_repeat
    }

    /// Writes the checkpoint for the current (episode-boundary) state.
    pub fn save_checkpoint(&mut self) -> Result<()> {
        let name = format!("{:010}", self.frames());
        let ck = self.dir.join(CKPT);
        let d = ck.join(&name);
        std::fs::create_dir_all(&d)?;
        let mut md = std::collections::HashMap::new();
        md.insert(
            "format_version".into(),
            checkpoint::FORMAT_VERSION.to_string(),
        );
        md.insert("config".into(), serde_json::to_string(&self.cfg)?);
        md.insert("obs_space".into(), serde_json::to_string(&self.space)?);
        md.insert("action_dim".into(), self.action_dim.to_string());
        md.insert("env".into(), self.env_id.clone());
        md.insert("frames".into(), self.frames().to_string());
        checkpoint::save(
            &d.join("agent.safetensors"),
            &self.agent.store.to_tensors()?,
            md,
        )?;
        let mut tensors = Vec::new();
        let a = &self.agent;
        let (m, mt) = a.model_opt.state_tensors("opt.model.")?;
        let (ac, at) = a.actor_opt.state_tensors("opt.actor.")?;
        let (cr, ct) = a.critic_opt.state_tensors("opt.critic.")?;
        tensors.extend(m);
        tensors.extend(ac);
        tensors.extend(cr);
        self.st.model_opt_t = mt;
        self.st.actor_opt_t = at;
        self.st.critic_opt_t = ct;
        self.st.updates = a.updates;
        self.st.reward_norm_mag = a.reward_norm.mag;
        self.st.rng = self.rng.state();
        self.st.rng_replay = self.rng_replay.state();
        self.st.replay_next_id = self.replay.next_id();
        self.st.replay_first_id = Some(self.replay.first_id());
        self.st.metrics_sizes = self.metrics.sizes()?;
        if let Ok(blob) = self.env.save() {
            let n = blob.len();
            tensors.push(("env_state".into(), Tensor::from_vec(blob, n, &self.dev)?));
        }
        let mut md = std::collections::HashMap::new();
        md.insert(
            "format_version".into(),
            checkpoint::FORMAT_VERSION.to_string(),
        );
        md.insert("state".into(), serde_json::to_string(&self.st)?);
        checkpoint::save(&d.join("state.safetensors"), &tensors, md)?;
        atomic_write(&ck.join("LATEST"), name.as_bytes())?;
        // Keep the two newest checkpoints.
        let mut dirs: Vec<_> = std::fs::read_dir(&ck)?
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .collect();
        dirs.sort();
        for old in dirs.iter().rev().skip(2) {
            let _ = std::fs::remove_dir_all(ck.join(old));
        }
        // LATEST is durable: evicted episodes only the previous checkpoint indexed can go.
        self.replay.checkpointed()
    }

    /// Restores weights, optimisers, counters, RNGs, replay position, logs and the env state.
    pub fn resume(&mut self) -> Result<()> {
        let d = Self::latest_dir(&self.dir)?;
        let a = checkpoint::load(&d.join("agent.safetensors"))?;
        checkpoint::check_version(&a)?;
        self.agent.store.load_from(&a.tensors, "")?;
        self.agent.weights_changed();
        let s = checkpoint::load(&d.join("state.safetensors"))?;
        let st: TrainState = serde_json::from_str(s.meta("state")?)?;
        let ag = &mut self.agent;
        ag.model_opt
            .load_state(&s.tensors, "opt.model.", st.model_opt_t)?;
        ag.actor_opt
            .load_state(&s.tensors, "opt.actor.", st.actor_opt_t)?;
        ag.critic_opt
            .load_state(&s.tensors, "opt.critic.", st.critic_opt_t)?;
        ag.updates = st.updates;
        ag.reward_norm.mag = st.reward_norm_mag;
        self.rng = Rng::from_state(st.rng);
        self.rng_replay = Rng::from_state(st.rng_replay);
        // The checkpoint's replay index; episodes stored after it belong to the lost part of the run.
        self.replay = Replay::open_at(
            &self.dir.join(REPLAY),
            *self.replay.spec(),
            self.cfg.replay.capacity,
            self.cfg.replay.minlen,
            st.replay_first_id,
            st.replay_next_id,
        )?;
        self.metrics.truncate(&st.metrics_sizes)?;
        if let Some(blob) = s.tensors.get("env_state") {
            self.env.load(&blob.to_vec1::<u8>()?)?;
        }
        self.st = st;
        Ok(())
    }

    /// Mean return of `num_eval_episodes` episodes with the actor mean on a fresh env instance.
    pub fn evaluate(&mut self) -> Result<f64> {
        let n = self.cfg.train.num_eval_episodes.max(1);
        let mut table: toml::Table = toml::from_str(&self.env_cfg)?;
        let seed = self.cfg.train.seed.wrapping_add(7919 * (self.st.evals + 1));
        table.insert("seed".into(), toml::Value::Integer(seed as i64));
        let mut env = self.registry.env(&self.env_id, &toml::to_string(&table)?)?;
        let mut rng = Rng::new(seed ^ 0x5EED_E7A1);
        let mut obs = env.observation_buffers();
        let mut total = 0.0;
        for _ in 0..n {
            env.reset(&mut obs)?;
            let mut st = self.agent.initial_act_state()?;
            let mut first = true;
            let mut ret = 0.0f64;
            loop {
                let o = obs_tensor(&obs, &self.space, &self.dev)?;
                let a = self.agent.act(&o, first, &mut st, false, &mut rng)?;
                first = false;
                let s = env.step(&a, &mut obs)?;
                ret += s.reward as f64;
                if s.is_last {
                    break;
                }
            }
            total += ret;
        }
        self.st.evals += 1;
        Ok(total / n as f64)
    }

    fn write_update_metrics(&self, m: &UpdateMetrics) -> Result<()> {
        let v = serde_json::to_value(m)?;
        let mut f = BTreeMap::new();
        f.insert("frame".to_string(), self.frames() as f64);
        f.insert("update".to_string(), self.agent.updates as f64);
        if let Some(o) = v.as_object() {
            for (k, x) in o {
                if let Some(x) = x.as_f64() {
                    f.insert(k.clone(), x);
                }
            }
        }
        self.metrics.write("train", &f)
    }

    fn progress_line(&self, fps: f64, last: &mut Instant, force: bool) {
        if !self.progress {
            return;
        }
        let tty = std::io::stderr().is_terminal();
        let every = if tty { 1.0 } else { 30.0 };
        if !force && last.elapsed().as_secs_f64() < every {
            return;
        }
        *last = Instant::now();
        let total = self.cfg.train.num_train_frames;
        let f = self.frames();
        let eta = if fps > 0.0 {
            (total.saturating_sub(f)) as f64 / fps
        } else {
            0.0
        };
        let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.1}"));
        let line = format!(
            "frames {f}/{total} ({:.0}%) | {fps:.0} fps | return {} | eval {} | updates {} | eta {:02}:{:02}:{:02}",
            100.0 * f as f64 / total.max(1) as f64,
            fmt(self.st.last_return),
            fmt(self.st.last_eval),
            self.agent.updates,
            (eta as u64) / 3600,
            (eta as u64 / 60) % 60,
            eta as u64 % 60
        );
        let mut e = std::io::stderr();
        if tty {
            let _ = write!(e, "\r{line}\x1b[K");
        } else {
            let _ = writeln!(e, "{line}");
        }
        let _ = e.flush();
    }

    /// Open-loop prediction on replayed sequences (Dreamer's report): `raw`'s first
    /// [`OPEN_LOOP_CONTEXT`] steps observed, the rest predicted from the prior with the replayed
    /// actions. Returns (real, predicted), both (B, T, ...) model inputs.
    pub fn open_loop(&self, raw: &RawBatch, rng: &mut Rng) -> Result<(Tensor, Tensor)> {
        let batch = batch_tensors(raw, &self.space, self.action_dim, &self.dev)?;
        let context = OPEN_LOOP_CONTEXT.min(raw.length);
        let pred = self.agent.wm_frozen.open_loop(&batch, context, rng)?;
        Ok((batch.obs, pred))
    }

    /// Writes the open-loop strip of 4 replayed sequences (pixel runs only).
    fn report(&mut self) -> Result<()> {
        if !matches!(self.space, ObsSpace::Pixels { .. }) {
            return Ok(());
        }
        let len = self.cfg.train.batch_length.min(50);
        if !self.replay.can_sample(len) {
            return Ok(());
        }
        let mut rng = Rng::new(self.cfg.train.seed ^ self.frames());
        let raw = self.replay.sample(&mut rng, 4, len)?;
        let (real, pred) = self.open_loop(&raw, &mut rng)?;
        let path = self.dir.join(format!("openloop_{:010}.png", self.frames()));
        report::openloop_strip(&real, &pred, OPEN_LOOP_CONTEXT.min(len), &path)
    }

    /// Runs until `num_train_frames` (at an episode end).
    pub fn run(&mut self) -> Result<()> {
        let tc = self.cfg.train.clone();
        let ar = self.action_repeat;
        let train_every = (tc.train_every_frames / ar).max(1);
        let started = Instant::now();
        let elapsed0 = self.st.elapsed_secs;
        let mut last_line = Instant::now();
        let mut fps_mark = (Instant::now(), self.frames());
        let mut fps = 0.0;
        let mut obs = self.env.observation_buffers();
        let zeros = vec![0f32; self.action_dim];
        let (use_px, use_state) = match self.space {
            ObsSpace::Pixels { .. } => (true, false),
            ObsSpace::State { .. } => (false, true),
        };
        let push = |ep: &mut Episode, obs: &EnvObs, a: &[f32], r: f32, d: f32| {
            let px: &[u8] = if use_px { &obs.pixels } else { &[] };
            let s: &[f32] = if use_state { &obs.state } else { &[] };
            ep.push(px, s, a, r, d);
        };
        loop {
            // Episode start.
            self.env.reset(&mut obs)?;
            let mut ep = Episode::default();
            push(&mut ep, &obs, &zeros, 0.0, 1.0);
            let mut act: ActState = self.agent.initial_act_state()?;
            let mut first = true;
            let mut ret = 0.0f64;
            loop {
                let frames = self.frames();
                if tc.eval_every_frames > 0 && frames >= self.st.next_eval_frame {
                    let r = self.evaluate()?;
                    self.st.last_eval = Some(r);
                    let mut f = BTreeMap::new();
                    f.insert("frame".into(), frames as f64);
                    f.insert("return".into(), r);
                    f.insert("episodes".into(), tc.num_eval_episodes as f64);
                    self.metrics.write("eval", &f)?;
                    self.st.next_eval_frame += tc.eval_every_frames;
                }
                let action = if frames < tc.num_seed_frames {
                    self.rng.uniform_vec(self.action_dim, -1.0, 1.0)
                } else {
                    let o = obs_tensor(&obs, &self.space, &self.dev)?;
                    self.agent.act(&o, first, &mut act, true, &mut self.rng)?
                };
                first = false;
                if frames >= tc.num_seed_frames
                    && self.st.step.is_multiple_of(train_every)
                    && self.replay.can_sample(tc.batch_length)
                {
                    let raw =
                        self.replay
                            .sample(&mut self.rng_replay, tc.batch_size, tc.batch_length)?;
                    let batch = batch_tensors(&raw, &self.space, self.action_dim, &self.dev)?;
                    let m = self.agent.update(&batch, &mut self.rng)?;
                    if !m.missing_grads.is_empty() {
                        bail!("parameters without gradient: {:?}", m.missing_grads);
                    }
                    if self
                        .agent
                        .updates
                        .is_multiple_of(tc.log_every_updates.max(1))
                    {
                        self.write_update_metrics(&m)?;
                    }
                }
                let s = self.env.step(&action, &mut obs)?;
                ret += s.reward as f64;
                push(&mut ep, &obs, &action, s.reward, s.discount);
                self.st.step += 1;
                let dt = fps_mark.0.elapsed().as_secs_f64();
                if dt >= 5.0 {
                    fps = (self.frames() - fps_mark.1) as f64 / dt;
                    fps_mark = (Instant::now(), self.frames());
                }
                self.progress_line(fps, &mut last_line, false);
                if s.is_last {
                    break;
                }
            }
            self.replay.add_episode(&ep)?;
            self.st.episodes += 1;
            self.st.last_return = Some(ret);
            self.st.elapsed_secs = elapsed0 + started.elapsed().as_secs_f64();
            let mut f = BTreeMap::new();
            f.insert("frame".into(), self.frames() as f64);
            f.insert("episode".into(), self.st.episodes as f64);
            f.insert("return".into(), ret);
            f.insert("length".into(), (ep.len() - 1) as f64);
            f.insert("wall_s".into(), self.st.elapsed_secs);
            self.metrics.write("episode", &f)?;
            let frames = self.frames();
            let done = frames >= tc.num_train_frames;
            if tc.report_every_frames > 0 && frames >= self.st.next_report_frame {
                self.report()?;
                self.st.next_report_frame += tc.report_every_frames;
            }
            if done || (tc.checkpoint_every_frames > 0 && frames >= self.st.next_ckpt_frame) {
                while self.st.next_ckpt_frame <= frames && tc.checkpoint_every_frames > 0 {
                    self.st.next_ckpt_frame += tc.checkpoint_every_frames;
                }
                self.save_checkpoint()?;
            }
            if done {
                break;
            }
        }
        if tc.report_every_frames == 0 {
            self.report()?;
        }
        self.progress_line(fps, &mut last_line, true);
        if self.progress && std::io::stderr().is_terminal() {
            eprintln!();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The acting path (`obs_tensor`) and the training path (`batch_tensors`) turn the same HWC
    /// frame into the same CHW input in [−0.5, 0.5] (a divergence between the two once slipped
    /// past the pixel smoke test: the actor tolerated its offset).
    #[test]
    fn acting_and_training_see_a_frame_alike() {
        let (h, w, c) = (2, 3, 3);
        let pixels: Vec<u8> = (0..h * w * c).map(|i| (i * 15) as u8).collect();
        let space = ObsSpace::Pixels {
            height: h,
            width: w,
            channels: c,
        };
        let dev = Device::Cpu;
        let obs = EnvObs {
            pixels: pixels.clone(),
            state: vec![],
        };
        let acting = obs_tensor(&obs, &space, &dev).unwrap();
        let raw = RawBatch {
            batch: 1,
            length: 1,
            pixels: pixels.clone(),
            state: vec![],
            action: vec![0.0; 2],
            reward: vec![0.0],
            discount: vec![1.0],
            is_first: vec![1.0],
        };
        let training = batch_tensors(&raw, &space, 2, &dev).unwrap().obs;
        assert_eq!(training.dims(), &[1, 1, c, h, w]);
        let a: Vec<f32> = acting.flatten_all().unwrap().to_vec1().unwrap();
        let t: Vec<f32> = training.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, t);
        // Channel ch of pixel (y, x) is byte (y·W + x)·C + ch, scaled to v/255 − 0.5.
        for (y, x, ch) in [(0, 0, 0), (1, 2, 1), (0, 1, 2)] {
            let byte = pixels[(y * w + x) * c + ch];
            assert_eq!(a[(ch * h + y) * w + x], byte as f32 / 255.0 - 0.5);
        }
    }
}
