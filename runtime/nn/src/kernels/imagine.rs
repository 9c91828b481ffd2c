//! The world model as a planner plugin uses it, without autograd: the host side of
//! the planner ABI's `rv_model_t` on buffers that grow to the largest call and are reused.
//!
//! Both calls start every rollout from one posterior state (deter and the stoch's class
//! indices) and roll the RSSM prior with sampled latents, kept as indices (see [`super::plan`]):
//!
//! * [`ImagineNet::evaluate`] scores action sequences `[n, H, A]` as Dyna-MPC does (reference notes
//!   §10): the λ-return R₁ of reward-head means and slow-critic values, bootstrapped from v_H
//!   (R_H = v_H, R_t = r_t + γ((1 − λ)·v_{t+1} + λ·R_{t+1})); only r_1..r_{H−1} and v_2..v_H enter
//!   R₁, so only those are computed. Without a value (MPPI) the same λ-return with every value
//!   zero, as the reference's `use_value = false`: R₁ = Σ_{t=1}^{H−1} (γλ)^{t−1}·r_t (r_H unread).
//! * [`ImagineNet::policy_rollout`] rolls the actor for H steps (its mean or a sample).
//!
//! Random draws are those of the candle path (`train::plan::DreamerModel`) in the same order:
//! per step, the actor's n·A normals (when sampling), then n·groups·classes uniforms for the
//! prior's sample, so both paths are the same function of the stream.

use candle_core::{bail, Result};

use super::act::{ActorNet, ActorScratch};
use super::plan::{MlpNet, PriorNet, PriorScratch};
use crate::rng::Rng;

/// How [`ImagineNet::evaluate`] scores a rollout: the λ-return R₁ with discount `gamma` and
/// `lambda`, bootstrapped by the slow critic when `value`, else with every value zero.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Score {
    pub gamma: f32,
    pub lambda: f32,
    pub value: bool,
}

/// The weights a planner's model calls read, and the buffers of those calls: the whole model of
/// `evaluate` and `policy_rollout`, of which [`PriorNet`] (the prior step) is one part.
pub struct ImagineNet {
    pub prior: PriorNet,
    pub reward: MlpNet,
    /// The slow critic (the value that bootstraps `evaluate`).
    pub critic: MlpNet,
    pub actor: ActorNet,
    /// The (n, H) the buffers hold.
    rows: usize,
    horizon: usize,
    /// States 0..=H of every rollout, step-major: deter ((H+1)·n·D) and indices ((H+1)·n·G).
    deters: Vec<f32>,
    idx: Vec<u32>,
    /// One step's actions (n × A) and normals.
    acts: Vec<f32>,
    eps: Vec<f32>,
    prior_s: PriorScratch,
    actor_s: ActorScratch,
    /// Head activations over H·n rows, and the rewards and values per row.
    h1: Vec<f32>,
    h2: Vec<f32>,
    r: Vec<f32>,
    v: Vec<f32>,
}

impl ImagineNet {
    pub fn new(prior: PriorNet, reward: MlpNet, critic: MlpNet, actor: ActorNet) -> Self {
        ImagineNet {
            prior,
            reward,
            critic,
            actor,
            rows: 0,
            horizon: 0,
            deters: Vec::new(),
            idx: Vec::new(),
            acts: Vec::new(),
            eps: Vec::new(),
            prior_s: PriorScratch::default(),
            actor_s: ActorScratch::default(),
            h1: Vec::new(),
            h2: Vec::new(),
            r: Vec::new(),
            v: Vec::new(),
        }
    }

    /// Action size A.
    pub fn action_dim(&self) -> usize {
        self.prior.trans.action
    }

    /// Grows the buffers to n rollouts of horizon h (allocates only beyond every earlier size).
    fn ensure(&mut self, n: usize, h: usize) {
        if n <= self.rows && h <= self.horizon {
            return;
        }
        let (n, h) = (n.max(self.rows), h.max(self.horizon));
        let t = &self.prior.trans;
        let units = self.reward.units().max(self.critic.units());
        self.deters.resize((h + 1) * n * t.deter, 0.0);
        self.idx.resize((h + 1) * n * t.groups, 0);
        self.acts.resize(n * t.action, 0.0);
        self.eps.resize(n * t.action, 0.0);
        self.prior_s.ensure(&self.prior, n);
        self.actor_s.ensure(&self.actor, n);
        self.h1.resize(h * n * units, 0.0);
        self.h2.resize(h * n * units, 0.0);
        self.r.resize(h * n, 0.0);
        self.v.resize(h * n, 0.0);
        (self.rows, self.horizon) = (n, h);
    }

    /// State slot 0 of n rollouts: the start (deter, indices) repeated.
    fn start(&mut self, (deter, idx): (&[f32], &[u32]), n: usize) {
        let (d, g) = (self.prior.trans.deter, self.prior.trans.groups);
        for (row, ids) in self.deters[..n * d]
            .chunks_exact_mut(d)
            .zip(self.idx[..n * g].chunks_exact_mut(g))
        {
            row.copy_from_slice(deter);
            ids.copy_from_slice(idx);
        }
    }

    /// The prior step from slot t to t + 1 of n rollouts with the actions in `self.acts`.
    fn step(&mut self, t: usize, n: usize, rng: &mut Rng) {
        let (d, g) = (self.prior.trans.deter, self.prior.trans.groups);
        let (prev, next) = self.deters.split_at_mut((t + 1) * n * d);
        let (idx, next_idx) = self.idx.split_at_mut((t + 1) * n * g);
        self.prior.prior_step(
            &idx[t * n * g..],
            &self.acts[..n * self.prior.trans.action],
            &prev[t * n * d..],
            n,
            &mut self.prior_s,
            rng,
            &mut next[..n * d],
            &mut next_idx[..n * g],
        );
    }

    /// A width-1 head on states `from..from + count` of n rollouts into `out` (count·n).
    fn head(&mut self, critic: bool, from: usize, count: usize, n: usize, out: &mut [f32]) {
        let t = &self.prior.trans;
        let (d, g) = (t.deter, t.groups);
        let net = if critic { &self.critic } else { &self.reward };
        let (a, b) = (from * n, (from + count) * n);
        net.run(
            &self.idx[a * g..b * g],
            &self.deters[a * d..b * d],
            count * n,
            t,
            &mut self.h1,
            &mut self.h2,
            out,
        );
    }

    /// Scores n action sequences `actions` `[n, h, A]` from `start` into `returns` `[n]`: the
    /// λ-return R₁ as `score` says (h ≥ 2).
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate(
        &mut self,
        start: (&[f32], &[u32]),
        actions: &[f32],
        n: usize,
        h: usize,
        score: Score,
        rng: &mut Rng,
        returns: &mut [f32],
    ) -> Result<()> {
        let a = self.action_dim();
        if actions.len() != n * h * a || returns.len() != n {
            bail!(
                "evaluate: {} actions and {} returns for n = {n}, horizon = {h}, A = {a}",
                actions.len(),
                returns.len()
            );
        }
        if h < 2 {
            bail!("evaluate needs a horizon of at least 2 (R₁ reads r_1..r_(H−1)), got {h}");
        }
        self.ensure(n, h);
        self.start(start, n);
        for t in 0..h {
            for (dst, seq) in self.acts[..n * a]
                .chunks_exact_mut(a)
                .zip(actions.chunks_exact(h * a))
            {
                dst.copy_from_slice(&seq[t * a..(t + 1) * a]);
            }
            self.step(t, n, rng);
        }
        let (mut r, mut v) = (std::mem::take(&mut self.r), std::mem::take(&mut self.v));
        // r[(t − 1)·n + i] = r_t for t in 1..h; v[(t − 2)·n + i] = v_t for t in 2..=h.
        self.head(false, 1, h - 1, n, &mut r[..(h - 1) * n]);
        if score.value {
            self.head(true, 2, h - 1, n, &mut v[..(h - 1) * n]);
        }
        let Score {
            gamma,
            lambda,
            value,
        } = score;
        for (i, out) in returns.iter_mut().enumerate() {
            let vt = |t: usize| if value { v[(t - 2) * n + i] } else { 0.0 };
            let mut ret = vt(h);
            for t in (1..h).rev() {
                let mix = (1.0 - lambda) * vt(t + 1) + lambda * ret;
                ret = r[(t - 1) * n + i] + gamma * mix;
            }
            *out = ret;
        }
        (self.r, self.v) = (r, v);
        Ok(())
    }

    /// The actor's actions `[n, h, A]` into `actions` along its own rollouts from `start`: its
    /// mean, or samples (`sample`).
    pub fn policy_rollout(
        &mut self,
        start: (&[f32], &[u32]),
        n: usize,
        h: usize,
        sample: bool,
        rng: &mut Rng,
        actions: &mut [f32],
    ) -> Result<()> {
        let a = self.action_dim();
        if actions.len() != n * h * a {
            bail!(
                "policy_rollout: {} actions for n = {n}, horizon = {h}, A = {a}",
                actions.len()
            );
        }
        self.ensure(n, h);
        self.start(start, n);
        let t_ = &self.prior.trans;
        let (d, g, shape) = (t_.deter, t_.groups, (t_.groups, t_.classes));
        for t in 0..h {
            let eps = if sample {
                rng.normal_fill(&mut self.eps[..n * a]);
                Some(&self.eps[..n * a])
            } else {
                None
            };
            self.actor.act(
                &self.idx[t * n * g..(t + 1) * n * g],
                &self.deters[t * n * d..(t + 1) * n * d],
                n,
                shape,
                eps,
                &mut self.actor_s,
                &mut self.acts[..n * a],
            );
            for (seq, src) in actions
                .chunks_exact_mut(h * a)
                .zip(self.acts[..n * a].chunks_exact(a))
            {
                seq[t * a..(t + 1) * a].copy_from_slice(src);
            }
            // The last step's prior sample is drawn too, as the candle rollout draws it.
            self.step(t, n, rng);
        }
        Ok(())
    }
}
