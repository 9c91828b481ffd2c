//! The sampling-MPC core of reference notes §10 (`DreamerAgent.plan`), shared by dyna-mpc and mppi.
//!
//! One `plan` call, with `H` the horizon, `A` the action size, `S` Gaussian samples, `P` policy
//! trajectories, `N = S + P` candidates and `K` elites; every sequence is `[H, A]` row-major and
//! the candidates are `[N, H, A]`, the layout of the host's `evaluate`:
//!
//! ```text
//! A_pi = policy_rollout(P, H, sample = 1)                  # once per call (skipped when P = 0)
//! mean = 0; if warm: mean[0..H-1] = prev_mean[1..H], mean[H-1] = 0
//! std  = init_std
//! repeat iterations:
//!     A_g = clamp(mean + std · eps, low, high)             # eps: S·H·A normals, [S, H, A]
//!     V   = evaluate(concat(A_g, A_pi))                    # [N]
//!     E   = top-K of V (descending; ties: lower index first)
//!     s   = exp(temperature · (V_E − max V_E)); s /= Σ s
//!     mu  = Σ s·A_E / (Σ s + 1e-9);  sig = sqrt(Σ s·(A_E − mu)² / (Σ s + 1e-9))
//!     mean = momentum·mean + (1 − momentum)·mu;  std = clamp(sig, min_std, max_std)
//! e* ~ Categorical(s) by one uniform u (numpy's `choice`: the first e whose cdf > u)
//! a = A_E[e*][0]; prev_mean = mean
//! explore: a += std[0] · z (A normals); then a = clamp(a, low, high)
//! ```
//!
//! Random numbers are drawn in exactly that order: the iterations' normals, the uniform, then (in
//! explore mode) the A noise normals. Every buffer is allocated at creation; `plan` allocates
//! nothing.
//!
//! **Anytime** (the host's `budget_ns`): before each iteration the core predicts its cost (the
//! slowest iteration of this call; for the first, of the last call, decayed by 0.8 for each call
//! in which none fitted) and stops when it would end past the budget. Stopped after some
//! iterations, the action is the first step of the current mean (the elites' smoothed mean)
//! instead of a drawn elite; stopped before the first, it is the host policy's action
//! (`policy_rollout(1, 1)`, its mean in evaluation). Either way the warm start keeps the current
//! mean.

use std::time::{Duration, Instant};

use reverie_sdk::{Model, PlannerSpec, PluginError, PluginResult, RV_ERR_NON_FINITE};

use crate::rng::{PlannerNoise, PlannerRng};
use crate::CemConfig;

/// The host model as the core sees it: the SDK's [`Model`] in the plugins, a Rust toy in tests.
/// Its calls mean what the model contract on [`Model`] says (documented there once).
pub trait PlanModel {
    /// Action size.
    fn action_dim(&self) -> usize;
    /// The time one `plan` call may take (`None`: no budget).
    fn budget(&self) -> Option<Duration> {
        None
    }
    /// Scores `n` sequences `actions` `[n, horizon, A]` into `returns` `[n]` (higher is better).
    fn evaluate(
        &mut self,
        actions: &[f32],
        n: usize,
        horizon: usize,
        returns: &mut [f32],
    ) -> PluginResult<()>;
    /// Host policy actions `[n, horizon, A]` (`sample`: sampled, else the mean).
    fn policy_rollout(
        &mut self,
        n: usize,
        horizon: usize,
        sample: bool,
        actions: &mut [f32],
    ) -> PluginResult<()>;
}

impl PlanModel for &Model<'_> {
    fn action_dim(&self) -> usize {
        Model::action_dim(self)
    }
    fn budget(&self) -> Option<Duration> {
        Model::budget(self)
    }
    fn evaluate(
        &mut self,
        actions: &[f32],
        n: usize,
        horizon: usize,
        returns: &mut [f32],
    ) -> PluginResult<()> {
        Model::evaluate(self, actions, n, horizon, returns)
    }
    fn policy_rollout(
        &mut self,
        n: usize,
        horizon: usize,
        sample: bool,
        actions: &mut [f32],
    ) -> PluginResult<()> {
        Model::policy_rollout(self, n, horizon, sample, actions)
    }
}

/// What one `plan` call did, recorded when [`Cem::set_trace`] is on (tests and fixtures).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trace {
    /// Each iteration's elite candidate indices, best first.
    pub elites: Vec<Vec<usize>>,
    /// Position of the drawn elite in the last iteration's list.
    pub chosen: usize,
    /// The mean after the last iteration (`[H, A]`).
    pub mean: Vec<f32>,
    /// The std after the last iteration (`[H, A]`).
    pub std: Vec<f32>,
    /// Whether the call started from the shifted previous mean.
    pub warm: bool,
    /// Iterations run (fewer than configured when the budget stopped the call).
    pub iterations: usize,
}

/// A planner instance's whole state: settings, bounds, RNG, warm start and work buffers.
pub struct Cem {
    name: &'static str,
    cfg: CemConfig,
    a: usize,
    low: Vec<f32>,
    high: Vec<f32>,
    rng: PlannerRng,
    has_prev: bool,
    prev_mean: Vec<f32>,
    mean: Vec<f32>,
    std: Vec<f32>,
    mu: Vec<f32>,
    cand: Vec<f32>,
    returns: Vec<f32>,
    order: Vec<usize>,
    weights: Vec<f32>,
    cdf: Vec<f64>,
    eps: Vec<f32>,
    /// `[A]`: the host policy's action when no iteration fits the budget.
    policy: Vec<f32>,
    /// The slowest iteration of the last call (the first iteration's cost prediction).
    iteration_time: Option<Duration>,
    trace: Option<Trace>,
}

impl Cem {
    /// An instance for `spec`; `name` prefixes error messages (e.g. `"dyna-mpc"`).
    pub fn new(name: &'static str, cfg: CemConfig, spec: &PlannerSpec) -> PluginResult<Self> {
        cfg.validate(name)?;
        let a = spec.action_dim;
        if a == 0 {
            return Err(PluginError::invalid(format!(
                "{name}: action_dim is 0; a planner needs at least one action dimension"
            )));
        }
        if spec.action_low.len() != a || spec.action_high.len() != a {
            return Err(PluginError::invalid(format!(
                "{name}: action bounds have {} and {} values, action_dim is {a}",
                spec.action_low.len(),
                spec.action_high.len()
            )));
        }
        for (i, (&l, &h)) in spec.action_low.iter().zip(&spec.action_high).enumerate() {
            if !(l.is_finite() && h.is_finite() && l < h) {
                return Err(PluginError::invalid(format!(
                    "{name}: action bounds [{l}, {h}] of dimension {i} must be finite with low < high"
                )));
            }
        }
        let ha = cfg.horizon * a;
        let n = cfg.candidates();
        Ok(Self {
            name,
            cfg,
            a,
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
            rng: PlannerRng::new(spec.seed),
            has_prev: false,
            prev_mean: vec![0.0; ha],
            mean: vec![0.0; ha],
            std: vec![0.0; ha],
            mu: vec![0.0; ha],
            cand: vec![0.0; n * ha],
            returns: vec![0.0; n],
            order: (0..n).collect(),
            weights: vec![0.0; cfg.elites],
            cdf: vec![0.0; cfg.elites],
            eps: vec![0.0; cfg.samples * ha],
            policy: vec![0.0; a],
            iteration_time: None,
            trace: None,
        })
    }

    /// The settings.
    pub fn config(&self) -> &CemConfig {
        &self.cfg
    }

    /// Records a [`Trace`] of each later `plan` call (off by default; allocates when on).
    pub fn set_trace(&mut self, on: bool) {
        self.trace = on.then(Trace::default);
    }

    /// The last call's trace, when tracing is on.
    pub fn trace(&self) -> Option<&Trace> {
        self.trace.as_ref()
    }

    /// The warm start kept for the next call (`[H, A]`), if any.
    pub fn prev_mean(&self) -> Option<&[f32]> {
        self.has_prev.then_some(&self.prev_mean[..])
    }

    /// Episode start: the next call starts from a zero mean.
    pub fn reset(&mut self) {
        self.has_prev = false;
        self.prev_mean.fill(0.0);
    }

    /// Plans with the instance's own RNG.
    pub fn plan(
        &mut self,
        model: &mut impl PlanModel,
        explore: bool,
        action: &mut [f32],
    ) -> PluginResult<()> {
        let mut rng = std::mem::replace(&mut self.rng, PlannerRng::new(0));
        let r = self.plan_with(model, &mut rng, explore, action);
        self.rng = rng;
        r
    }

    /// Plans drawing the random numbers from `noise` (in the order the module docs give).
    pub fn plan_with(
        &mut self,
        model: &mut impl PlanModel,
        noise: &mut impl PlannerNoise,
        explore: bool,
        action: &mut [f32],
    ) -> PluginResult<()> {
        let name = self.name;
        let a = self.a;
        if model.action_dim() != a || action.len() != a {
            return Err(PluginError::invalid(format!(
                "{name}: the model has {} action dims and the action buffer {}, the planner was created for {a}",
                model.action_dim(),
                action.len()
            )));
        }
        let c = self.cfg;
        let (h, s, p, k) = (c.horizon, c.samples, c.policy_samples(), c.elites);
        let (ha, n) = (h * a, s + p);
        let (start, budget) = (Instant::now(), model.budget());

        // Warm start: the previous call's mean shifted one step, the last step 0.
        let warm = self.has_prev;
        if warm {
            self.mean[..ha - a].copy_from_slice(&self.prev_mean[a..]);
            self.mean[ha - a..].fill(0.0);
        } else {
            self.mean.fill(0.0);
        }
        self.std.fill(c.init_std);

        // Policy proposals, drawn once per call; they follow the Gaussian samples.
        if p > 0 {
            model.policy_rollout(p, h, true, &mut self.cand[s * ha..])?;
            if let Some(i) = self.cand[s * ha..].iter().position(|v| !v.is_finite()) {
                return Err(PluginError::new(
                    RV_ERR_NON_FINITE,
                    format!(
                        "{name}: policy_rollout wrote {} at trajectory {}, step {}, dim {}",
                        self.cand[s * ha + i],
                        i / ha,
                        i % ha / a,
                        i % a
                    ),
                ));
            }
        }
        if let Some(t) = &mut self.trace {
            t.elites.clear();
            t.warm = warm;
        }

        let mut done = 0;
        let mut slowest = Duration::ZERO;
        while done < c.iterations {
            let predicted = if done == 0 {
                self.iteration_time
            } else {
                Some(slowest)
            };
            if let (Some(b), Some(t)) = (budget, predicted) {
                if start.elapsed() + t > b {
                    break;
                }
            }
            let began = Instant::now();
            noise.normals(&mut self.eps);
            for (cand, eps) in self.cand[..s * ha]
                .chunks_exact_mut(ha)
                .zip(self.eps.chunks_exact(ha))
            {
                for j in 0..ha {
                    let x = self.mean[j] + self.std[j] * eps[j];
                    cand[j] = x.clamp(self.low[j % a], self.high[j % a]);
                }
            }
            model.evaluate(&self.cand, n, h, &mut self.returns)?;
            if let Some(i) = self.returns.iter().position(|v| !v.is_finite()) {
                return Err(PluginError::new(
                    RV_ERR_NON_FINITE,
                    format!(
                        "{name}: evaluate returned {} for candidate {i}",
                        self.returns[i]
                    ),
                ));
            }

            // Top-K, best first.
            let ret = &self.returns;
            let cmp = |x: &usize, y: &usize| ret[*y].total_cmp(&ret[*x]).then(x.cmp(y));
            for (i, o) in self.order.iter_mut().enumerate() {
                *o = i;
            }
            if k < n {
                self.order.select_nth_unstable_by(k - 1, cmp);
            }
            self.order[..k].sort_unstable_by(cmp);
            let elites = &self.order[..k];

            // Softmax weights: the temperature multiplies (V - max V), as in the reference.
            let vmax = ret[elites[0]];
            let mut total = 0f32;
            for (w, &e) in self.weights.iter_mut().zip(elites) {
                *w = (c.temperature * (ret[e] - vmax)).exp();
                total += *w;
            }
            let mut sum = 0f32;
            for w in &mut self.weights {
                *w /= total;
                sum += *w;
            }
            let denom = sum + 1e-9;
            self.mu.fill(0.0);
            for (&w, &e) in self.weights.iter().zip(elites) {
                for (m, &x) in self.mu.iter_mut().zip(&self.cand[e * ha..(e + 1) * ha]) {
                    *m += w * x;
                }
            }
            for m in &mut self.mu {
                *m /= denom;
            }
            // The new std goes straight into `std` (the mean still needs the old mean).
            self.std.fill(0.0);
            for (&w, &e) in self.weights.iter().zip(elites) {
                let seq = &self.cand[e * ha..(e + 1) * ha];
                for ((v, &x), &mu) in self.std.iter_mut().zip(seq).zip(&self.mu) {
                    let d = x - mu;
                    *v += w * d * d;
                }
            }
            for v in &mut self.std {
                *v = (*v / denom).sqrt().clamp(c.min_std, c.max_std);
            }
            for (m, &mu) in self.mean.iter_mut().zip(&self.mu) {
                *m = c.momentum * *m + (1.0 - c.momentum) * mu;
            }
            if let Some(t) = &mut self.trace {
                t.elites.push(elites.to_vec());
            }
            slowest = slowest.max(began.elapsed());
            done += 1;
        }
        // Not one iteration fitted: the estimate decays, so one slow iteration (a busy machine)
        // does not rule out refining in every later call.
        self.iteration_time = match done {
            0 => self.iteration_time.map(|t| t.mul_f32(0.8)),
            _ => Some(slowest),
        };
        if let Some(t) = &mut self.trace {
            t.iterations = done;
        }
        if done < c.iterations {
            return self.finish_early(model, noise, done, explore, action);
        }

        // One elite drawn from the last weights (numpy `choice`: cdf normalised by its last value,
        // the first index whose cdf exceeds u).
        let mut acc = 0f64;
        for (cdf, &w) in self.cdf.iter_mut().zip(&self.weights) {
            acc += w as f64;
            *cdf = acc;
        }
        for cdf in &mut self.cdf {
            *cdf /= acc;
        }
        let u = noise.uniform();
        let chosen = self.cdf.iter().take_while(|&&x| x <= u).count().min(k - 1);
        let e = self.order[chosen];
        action.copy_from_slice(&self.cand[e * ha..e * ha + a]);
        self.prev_mean.copy_from_slice(&self.mean);
        self.has_prev = true;

        self.finish(noise, explore, action);
        if let Some(t) = &mut self.trace {
            t.chosen = chosen;
        }
        Ok(())
    }

    /// The action of a call the budget stopped after `done` iterations (module docs).
    fn finish_early(
        &mut self,
        model: &mut impl PlanModel,
        noise: &mut impl PlannerNoise,
        done: usize,
        explore: bool,
        action: &mut [f32],
    ) -> PluginResult<()> {
        let a = self.a;
        if done == 0 {
            model.policy_rollout(1, 1, explore, &mut self.policy)?;
            if let Some(i) = self.policy.iter().position(|v| !v.is_finite()) {
                return Err(PluginError::new(
                    RV_ERR_NON_FINITE,
                    format!(
                        "{}: policy_rollout wrote {} at dim {i}",
                        self.name, self.policy[i]
                    ),
                ));
            }
            action.copy_from_slice(&self.policy);
        } else {
            action.copy_from_slice(&self.mean[..a]);
        }
        self.prev_mean.copy_from_slice(&self.mean);
        self.has_prev |= done > 0;
        // The policy's sample already carries its own noise.
        self.finish(noise, explore && done > 0, action);
        Ok(())
    }

    /// Adds the exploration noise (`explore`), clamps, and records the trace.
    fn finish(&mut self, noise: &mut impl PlannerNoise, explore: bool, action: &mut [f32]) {
        let a = self.a;
        if explore {
            let z = &mut self.eps[..a];
            noise.normals(z);
            for ((x, &z), &sd) in action.iter_mut().zip(z.iter()).zip(&self.std) {
                *x += sd * z;
            }
        }
        // The ABI demands actions within the bounds. The reference adds the training noise after
        // selection and does not clip (quirk Q11: the unclipped action goes to the replay and
        // the RSSM, MuJoCo clamps); here the returned action is clamped, so the host stores the
        // clamped one. Without noise the chosen elite is already in bounds (Gaussian samples are
        // clamped; policy actions are the host's, clamped too in case its policy strays).
        for ((x, &l), &hi) in action.iter_mut().zip(&self.low).zip(&self.high) {
            *x = x.clamp(l, hi);
        }
        if let Some(t) = &mut self.trace {
            t.mean.clone_from(&self.mean);
            t.std.clone_from(&self.std);
        }
    }

    /// The state blob: magic `RVPLNST\0`, format version (u32 LE), the plugin id (u32 length +
    /// bytes), horizon and action size (u32 each), the RNG (4 × u64), a warm-start flag (u8) and
    /// the kept mean (`H·A` f32), all little-endian.
    pub fn save(&self, plugin_id: &str) -> Vec<u8> {
        let mut out = Vec::with_capacity(45 + plugin_id.len() + 4 * self.prev_mean.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT.to_le_bytes());
        out.extend_from_slice(&(plugin_id.len() as u32).to_le_bytes());
        out.extend_from_slice(plugin_id.as_bytes());
        out.extend_from_slice(&(self.cfg.horizon as u32).to_le_bytes());
        out.extend_from_slice(&(self.a as u32).to_le_bytes());
        for w in self.rng.state() {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out.push(self.has_prev as u8);
        for v in &self.prev_mean {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    /// Restores a blob from [`save`](Self::save) written by the same plugin with the same horizon
    /// and action size; on error the instance is unchanged.
    pub fn load(&mut self, plugin_id: &str, blob: &[u8]) -> PluginResult<()> {
        let bad = |m: String| PluginError::state(format!("{plugin_id} state: {m}"));
        let mut r = Reader { b: blob, at: 0 };
        if r.take(8).ok_or_else(|| bad("blob too short".into()))? != MAGIC {
            return Err(bad("not a planner state blob (no `RVPLNST` header)".into()));
        }
        let trunc = || bad(format!("truncated blob ({} bytes)", blob.len()));
        let v = r.u32().ok_or_else(trunc)?;
        if v != FORMAT {
            return Err(bad(format!(
                "format version {v} is not the version this plugin reads ({FORMAT})"
            )));
        }
        let len = r.u32().ok_or_else(trunc)? as usize;
        let id = r.take(len).ok_or_else(trunc)?;
        if id != plugin_id.as_bytes() {
            return Err(bad(format!(
                "the blob was written by {:?}, not by this plugin",
                String::from_utf8_lossy(id)
            )));
        }
        let (h, a) = (
            r.u32().ok_or_else(trunc)? as usize,
            r.u32().ok_or_else(trunc)? as usize,
        );
        if h != self.cfg.horizon || a != self.a {
            return Err(bad(format!(
                "saved with horizon {h} and {a} action dims, this instance has horizon {} and {}",
                self.cfg.horizon, self.a
            )));
        }
        let mut s = [0u64; 4];
        for w in &mut s {
            *w = u64::from_le_bytes(r.take(8).ok_or_else(trunc)?.try_into().unwrap());
        }
        let rng =
            PlannerRng::from_state(s).ok_or_else(|| bad("the RNG state is all zero".into()))?;
        let has_prev = match r.take(1).ok_or_else(trunc)?[0] {
            0 => false,
            1 => true,
            f => return Err(bad(format!("warm-start flag is {f}, not 0 or 1"))),
        };
        let mut prev = vec![0f32; h * a];
        for v in &mut prev {
            *v = f32::from_le_bytes(r.take(4).ok_or_else(trunc)?.try_into().unwrap());
        }
        if r.at != blob.len() {
            return Err(bad(format!(
                "{} bytes after the end of the state",
                blob.len() - r.at
            )));
        }
        if let Some(i) = prev.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!("the kept mean has {} at {i}", prev[i])));
        }
        self.rng = rng;
        self.has_prev = has_prev;
        self.prev_mean = prev;
        Ok(())
    }
}

const MAGIC: &[u8; 8] = b"RVPLNST\0";
const FORMAT: u32 = 1;

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.at..self.at.checked_add(n)?)?;
        self.at += n;
        Some(s)
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
}
