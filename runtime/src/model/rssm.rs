//! RSSM with a layer-norm GRU and discrete latents (reference notes §5.3).

use candle_core::{Result, Tensor, D};
use reverie_nn::dist::{onehot_sample, onehot_st};
use reverie_nn::layers::{elu, linear};
use reverie_nn::{Linear, LnGru, Noise, ScanLinear, Vb};

use super::RssmConfig;

/// A batch of latent states. `stoch` (N, groups·classes) one-hot (with ST gradients where
/// sampled in a tracked graph), `deter` (N, deter).
#[derive(Clone, Debug)]
pub struct State {
    pub stoch: Tensor,
    pub deter: Tensor,
}

impl State {
    pub fn detach(&self) -> State {
        State {
            stoch: self.stoch.detach(),
            deter: self.deter.detach(),
        }
    }
}

/// The result of `observe`, batch-major.
pub struct Observed {
    /// (B, T, groups, classes)
    pub post_logits: Tensor,
    pub prior_logits: Tensor,
    /// (B, T, groups·classes) posterior samples
    pub stoch: Tensor,
    /// (B, T, deter)
    pub deter: Tensor,
}

impl Observed {
    /// Features [stoch, deter] (quirk Q2: stoch first), (B, T, feat).
    pub fn feat(&self) -> Result<Tensor> {
        Tensor::cat(&[&self.stoch, &self.deter], D::Minus1)
    }

    /// Every posterior state flattened to (B·T, ...), as imagination starts (Q18: including the
    /// `is_first` states).
    pub fn flat_states(&self) -> Result<State> {
        Ok(State {
            stoch: self.stoch.flatten_to(1)?,
            deter: self.deter.flatten_to(1)?,
        })
    }

    /// The state at the last time step, (B, ...).
    pub fn last_state(&self) -> Result<State> {
        let t = self.stoch.dim(1)?;
        Ok(State {
            stoch: self.stoch.narrow(1, t - 1, 1)?.squeeze(1)?,
            deter: self.deter.narrow(1, t - 1, 1)?.squeeze(1)?,
        })
    }
}

pub struct Rssm {
    pub cfg: RssmConfig,
    pub action_dim: usize,
    pub embed_dim: usize,
    pub img_in: Linear,
    pub cell: LnGru,
    pub img_out: Linear,
    pub img_dist: Linear,
    pub obs_out: Linear,
    pub obs_dist: Linear,
}

impl Rssm {
    pub fn new(vb: &mut Vb, cfg: &RssmConfig, action_dim: usize, embed_dim: usize) -> Result<Self> {
        let stoch = cfg.stoch * cfg.discrete;
        let h = cfg.hidden;
        Ok(Rssm {
            cfg: cfg.clone(),
            action_dim,
            embed_dim,
            img_in: Linear::new(&mut vb.pp("img_in"), stoch + action_dim, h, true)?,
            cell: LnGru::new(&mut vb.pp("gru"), h, cfg.deter, cfg.ln_eps)?,
            img_out: Linear::new(&mut vb.pp("img_out"), cfg.deter, h, true)?,
            img_dist: Linear::new(&mut vb.pp("img_dist"), h, stoch, true)?,
            obs_out: Linear::new(&mut vb.pp("obs_out"), cfg.deter + embed_dim, h, true)?,
            obs_dist: Linear::new(&mut vb.pp("obs_dist"), h, stoch, true)?,
        })
    }

    pub fn stoch_dim(&self) -> usize {
        self.cfg.stoch * self.cfg.discrete
    }

    pub fn feat_dim(&self) -> usize {
        self.stoch_dim() + self.cfg.deter
    }

    pub fn initial(&self, n: usize, dev: &candle_core::Device) -> Result<State> {
        Ok(State {
            stoch: Tensor::zeros((n, self.stoch_dim()), candle_core::DType::F32, dev)?,
            deter: Tensor::zeros((n, self.cfg.deter), candle_core::DType::F32, dev)?,
        })
    }

    pub fn state_feat(&self, s: &State) -> Result<Tensor> {
        Tensor::cat(&[&s.stoch, &s.deter], D::Minus1)
    }

    fn group(&self, logits: &Tensor) -> Result<Tensor> {
        let mut shape = logits.dims()[..logits.rank() - 1].to_vec();
        shape.push(self.cfg.stoch);
        shape.push(self.cfg.discrete);
        logits.reshape(shape)
    }

    fn sample(&self, logits: &Tensor, noise: &mut dyn Noise, st: bool) -> Result<Tensor> {
        let g = self.group(logits)?;
        let u = noise.uniform(g.dims(), 0.0, 1.0, logits.device())?;
        let s = if st {
            onehot_st(&g, &u)?
        } else {
            onehot_sample(&g, &u)?
        };
        s.flatten_from(s.rank() - 2)
    }

    /// The deterministic transition: x = ELU(img_in([z, a])), h' = GRU(x, h).
    pub fn deter_step(&self, prev: &State, action: &Tensor) -> Result<Tensor> {
        self.deter_step_in(&self.img_in.scan(), &self.cell.lin.scan(), prev, action)
    }

    /// [`Self::deter_step`] as one step of a scan over `img_in` and the GRU's Linear.
    fn deter_step_in(
        &self,
        img_in: &ScanLinear,
        gru: &ScanLinear,
        prev: &State,
        action: &Tensor,
    ) -> Result<Tensor> {
        let x = img_in.forward_elu(&Tensor::cat(&[&prev.stoch, action], 1)?)?;
        let h = &prev.deter;
        self.cell
            .gates(&gru.forward(&Tensor::cat(&[&x, h], 1)?)?, h)
    }

    /// Prior logits from deter, (..., deter) → (..., groups, classes).
    pub fn prior_logits(&self, deter: &Tensor) -> Result<Tensor> {
        let y = elu(&self.img_out.forward(deter)?)?;
        self.group(&self.img_dist.forward(&y)?)
    }

    /// One prior step with a sampled stochastic state (ST gradients when `st`).
    pub fn img_step(
        &self,
        prev: &State,
        action: &Tensor,
        noise: &mut dyn Noise,
        st: bool,
    ) -> Result<State> {
        let deter = self.deter_step(prev, action)?;
        let y = elu(&self.img_out.forward(&deter)?)?;
        let logits = self.img_dist.forward(&y)?;
        let stoch = self.sample(&logits, noise, st)?;
        Ok(State { stoch, deter })
    }

    /// One posterior step for acting: resets where `is_first` (N,) is 1, then prior + posterior.
    pub fn obs_step(
        &self,
        prev: &State,
        action: &Tensor,
        embed: &Tensor,
        is_first: &Tensor,
        noise: &mut dyn Noise,
    ) -> Result<State> {
        let keep = is_first.affine(-1.0, 1.0)?.unsqueeze(1)?;
        let prev = State {
            stoch: prev.stoch.broadcast_mul(&keep)?,
            deter: prev.deter.broadcast_mul(&keep)?,
        };
        let action = action.broadcast_mul(&keep)?;
        let deter = self.deter_step(&prev, &action)?;
        let y = elu(&self.obs_out.forward(&Tensor::cat(&[&deter, embed], 1)?)?)?;
        let logits = self.obs_dist.forward(&y)?;
        let stoch = self.sample(&logits, noise, false)?;
        Ok(State { stoch, deter })
    }

    /// Scans the posterior over T (reference notes §5.3 `observe`), from zeros. `embed` (B, T, E),
    /// `action` (B, T, A) with a_t the action that led to o_t, `is_first` (B, T).
    ///
    /// Two exact rewrites of the reference for speed, with identical values: the prior head
    /// (img_out, img_dist) runs once on all stacked deters after the scan, and the embed part of
    /// obs_out's matmul is computed for all steps at once. The prior's stochastic sample is not
    /// drawn: in `observe` nothing reads it (the posterior sample feeds the next step).
    pub fn observe(
        &self,
        embed: &Tensor,
        action: &Tensor,
        is_first: &Tensor,
        noise: &mut dyn Noise,
    ) -> Result<Observed> {
        let (b, t, _) = embed.dims3()?;
        let dev = embed.device();
        let d = self.cfg.deter;
        // obs_out weight rows: [deter (d), embed (E)].
        let w_h = self.obs_out.w.narrow(0, 0, d)?;
        let w_e = self.obs_out.w.narrow(0, d, self.embed_dim)?;
        let e_proj = linear(self.obs_out.prec, embed, &w_e, self.obs_out.b.as_ref())?; // (B, T, H)
        let e_proj = e_proj.transpose(0, 1)?.contiguous()?; // (T, B, H)
        let action_t = action.transpose(0, 1)?.contiguous()?;
        let keep_t = is_first.affine(-1.0, 1.0)?.transpose(0, 1)?.contiguous()?;
        // The step weights' gradients are summed over the scan once, not per step.
        let (img_in, gru, obs_h, obs_dist) = (
            self.img_in.scan(),
            self.cell.lin.scan(),
            ScanLinear::new(self.obs_out.prec, &w_h, None),
            self.obs_dist.scan(),
        );
        let mut state = self.initial(b, dev)?;
        let mut stochs = Vec::with_capacity(t);
        let mut deters = Vec::with_capacity(t);
        let mut posts = Vec::with_capacity(t);
        for i in 0..t {
            let keep = keep_t.get(i)?.unsqueeze(1)?;
            let prev = State {
                stoch: state.stoch.broadcast_mul(&keep)?,
                deter: state.deter.broadcast_mul(&keep)?,
            };
            let a = action_t.get(i)?.broadcast_mul(&keep)?;
            let deter = self.deter_step_in(&img_in, &gru, &prev, &a)?;
            let y = elu(&(obs_h.forward(&deter)? + e_proj.get(i)?)?)?;
            let logits = obs_dist.forward(&y)?;
            let stoch = self.sample(&logits, noise, true)?;
            posts.push(logits);
            stochs.push(stoch.clone());
            deters.push(deter.clone());
            state = State { stoch, deter };
        }
        let deter = Tensor::stack(&deters, 1)?; // (B, T, d)
        let stoch = Tensor::stack(&stochs, 1)?;
        let post = self.group(&Tensor::stack(&posts, 1)?)?;
        let prior = self.prior_logits(&deter)?;
        Ok(Observed {
            post_logits: post,
            prior_logits: prior,
            stoch,
            deter,
        })
    }
}
