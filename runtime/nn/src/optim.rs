//! Adam as the reference's `Optimizer` class runs it (reference notes §5.7): global-norm clipping
//! of the gradients, then decoupled *multiplicative* weight decay on every parameter
//! (`w ← (1 − wd)·w`, not scaled by the learning rate; biases and norms included, quirk Q15),
//! then a torch-style Adam step (β 0.9/0.999, bias-corrected, eps added after the sqrt).

use candle_core::{backprop::GradStore, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub lr: f64,
    pub eps: f64,
    /// Global-norm clip; 0 disables.
    pub clip: f64,
    /// Multiplicative decay per step; 0 disables.
    pub wd: f64,
    pub beta1: f64,
    pub beta2: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 3e-4,
            eps: 1e-5,
            clip: 100.0,
            wd: 1e-6,
            beta1: 0.9,
            beta2: 0.999,
        }
    }
}

impl AdamConfig {
    pub fn with_lr(lr: f64) -> Self {
        AdamConfig {
            lr,
            ..Default::default()
        }
    }
}

/// What one step did.
#[derive(Clone, Debug, Default)]
pub struct StepInfo {
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Names of parameters that had no gradient in the store.
    pub missing: Vec<String>,
    /// The gradients were not finite: nothing was changed (no decay, no moment update, the step
    /// count kept), as PyTorch's GradScaler skips such a step.
    pub skipped: bool,
}

pub struct Adam {
    pub cfg: AdamConfig,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: u64,
}

/// Global L2 norm of the gradients of `vars` present in `grads`.
pub fn global_norm(vars: &[(String, Var)], grads: &GradStore) -> Result<f32> {
    let mut sq = Vec::new();
    for (_, v) in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq.push(g.detach().sqr()?.sum_all()?);
        }
    }
    if sq.is_empty() {
        return Ok(0.0);
    }
    Ok(Tensor::stack(&sq, 0)?.sum_all()?.to_scalar::<f32>()?.sqrt())
}

impl Adam {
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let vv = m.clone();
        Ok(Adam {
            cfg,
            vars,
            m,
            v: vv,
            t: 0,
        })
    }

    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    pub fn steps(&self) -> u64 {
        self.t
    }

    /// First and second moments, in `vars()` order.
    pub fn moments(&self) -> (&[Tensor], &[Tensor]) {
        (&self.m, &self.v)
    }

    /// Clip, decay, step. `grads` may hold gradients of other variables too; they are ignored.
    pub fn step(&mut self, grads: &GradStore) -> Result<StepInfo> {
        let norm = global_norm(&self.vars, grads)?;
        if !norm.is_finite() {
            return Ok(StepInfo {
                grad_norm: norm,
                missing: vec![],
                skipped: true,
            });
        }
        // torch.nn.utils.clip_grad_norm_: scale by max_norm / (norm + 1e-6) when below 1.
        let scale = if self.cfg.clip > 0.0 {
            let c = self.cfg.clip / (norm as f64 + 1e-6);
            if c < 1.0 {
                c
            } else {
                1.0
            }
        } else {
            1.0
        };
        self.t += 1;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(self.t as i32);
        let bc2 = 1.0 - b2.powi(self.t as i32);
        let step_size = self.cfg.lr / bc1;
        let mut missing = Vec::new();
        for (i, (name, var)) in self.vars.iter().enumerate() {
            if self.cfg.wd > 0.0 {
                var.set(&var.as_tensor().detach().affine(1.0 - self.cfg.wd, 0.0)?)?;
            }
            let Some(g) = grads.get(var.as_tensor()) else {
                missing.push(name.clone());
                continue;
            };
            // Gradients computed from variables carry a graph (candle tracks ops on them);
            // detach, or each moment would keep the previous step's graph alive forever.
            let g = g.detach();
            let g = if scale != 1.0 {
                g.affine(scale, 0.0)?
            } else {
                g
            };
            let m = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let denom = ((&v * (1.0 / bc2))?.sqrt()? + self.cfg.eps)?;
            let upd = (m.div(&denom)? * step_size)?;
            var.set(&(var.as_tensor().detach() - upd)?)?;
            self.m[i] = m.detach();
            self.v[i] = v.detach();
        }
        Ok(StepInfo {
            grad_norm: norm,
            missing,
            skipped: false,
        })
    }

    /// Optimiser state as named tensors (`<prefix><param>.m`, `.v`) plus the step count.
    pub fn state_tensors(&self, prefix: &str) -> Result<(Vec<(String, Tensor)>, u64)> {
        let mut out = Vec::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.push((format!("{prefix}{name}.m"), self.m[i].copy()?));
            out.push((format!("{prefix}{name}.v"), self.v[i].copy()?));
        }
        Ok((out, self.t))
    }

    pub fn load_state(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        prefix: &str,
        t: u64,
    ) -> Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (slot, suffix) in [(0, "m"), (1, "v")] {
                let key = format!("{prefix}{name}.{suffix}");
                let x = tensors
                    .get(&key)
                    .ok_or_else(|| candle_core::Error::Msg(format!("missing {key}")))?;
                if x.dims() != var.dims() {
                    candle_core::bail!("{key}: shape {:?} vs {:?}", x.dims(), var.dims());
                }
                let x = x.copy()?.to_device(var.device())?;
                if slot == 0 {
                    self.m[i] = x;
                } else {
                    self.v[i] = x;
                }
            }
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adam_matches_hand_computed_torch_step() -> Result<()> {
        let dev = Device::Cpu;
        let w = Var::new(&[1.0f32, -2.0], &dev)?;
        let cfg = AdamConfig {
            lr: 0.1,
            eps: 1e-5,
            clip: 0.0,
            wd: 0.01,
            beta1: 0.9,
            beta2: 0.999,
        };
        let mut opt = Adam::new(vec![("w".into(), w.clone())], cfg)?;
        // loss = sum(3 w) → g = 3 for both.
        let g = (w.as_tensor() * 3.0)?.sum_all()?.backward()?;
        opt.step(&g)?;
        // After decay w·0.99, torch's first Adam step moves by lr·m̂/(sqrt(v̂)+eps) = 0.1·3/(3+1e-5).
        let got = w.as_tensor().to_vec1::<f32>()?;
        let d = 0.1 * 3.0 / (3.0 + 1e-5);
        assert!((got[0] - (0.99 - d)).abs() < 1e-6, "{got:?}");
        assert!((got[1] - (-1.98 - d)).abs() < 1e-6, "{got:?}");
        Ok(())
    }

    #[test]
    fn clipping_scales_to_the_global_norm() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::new(&[0.0f32], &dev)?;
        let b = Var::new(&[0.0f32], &dev)?;
        let cfg = AdamConfig {
            lr: 1.0,
            clip: 1.0,
            wd: 0.0,
            ..Default::default()
        };
        let mut opt = Adam::new(vec![("a".into(), a.clone()), ("b".into(), b.clone())], cfg)?;
        let loss = ((a.as_tensor() * 3.0)? + (b.as_tensor() * 4.0)?)?.sum_all()?;
        let g = loss.backward()?;
        let info = opt.step(&g)?;
        assert!((info.grad_norm - 5.0).abs() < 1e-6);
        // Moments must not keep a graph (that leaked every step's graph before).
        let (m, v) = opt.moments();
        assert!(m.iter().chain(v).all(|t| !t.track_op()));
        assert!(info.missing.is_empty());
        assert_eq!(opt.steps(), 1);
        Ok(())
    }

    #[test]
    fn moments_from_tracked_gradients_hold_no_graph() -> Result<()> {
        let dev = Device::Cpu;
        let w = Var::new(&[[1.0f32, 2.0], [3.0, 4.0]], &dev)?;
        let x = Var::new(&[[0.5f32, -1.0]], &dev)?;
        let mut opt = Adam::new(
            vec![("w".into(), w.clone()), ("x".into(), x.clone())],
            AdamConfig::default(),
        )?;
        for _ in 0..3 {
            let y = x.as_tensor().matmul(w.as_tensor())?.sqr()?.sum_all()?;
            let g = y.backward()?;
            // x's gradient is computed from w (a Var), so candle tracks it.
            assert!(g.get(x.as_tensor()).unwrap().track_op());
            opt.step(&g)?;
        }
        let (m, v) = opt.moments();
        assert!(m.iter().chain(v).all(|t| !t.track_op()));
        Ok(())
    }
}
