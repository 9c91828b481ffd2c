//! Distributions used by DreamerV2: straight-through one-hot categoricals (the 32×32 latents),
//! the "truncated normal" actor of the reference (clamped sample, untruncated log-prob and
//! entropy), and unit-variance Gaussian log-likelihoods.

use candle_core::{DType, Result, Tensor, D};

use crate::kernels;
use crate::layers::{log_softmax, softmax};

const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

/// Samples one category per group with the Gumbel-max trick from uniform noise `u` (same shape as
/// `logits`, values in (0, 1)) and adds `probs − sg(probs)` (straight-through;
/// reference notes §5.3). `logits`: (..., classes). The forward value is exactly one-hot; the
/// gradient is that of probs.
pub fn onehot_st(logits: &Tensor, u: &Tensor) -> Result<Tensor> {
    if kernels::applies(logits) {
        return kernels::onehot_st(logits, u);
    }
    let oh = onehot_sample(logits, u)?;
    let p = softmax(logits)?;
    oh + (&p - p.detach())?
}

/// The bare one-hot sample (no gradient), for acting and planning.
pub fn onehot_sample(logits: &Tensor, u: &Tensor) -> Result<Tensor> {
    if kernels::applies(logits) {
        return kernels::onehot_sample(logits, u);
    }
    let classes = logits.dim(D::Minus1)?;
    let u = u.clamp(1e-6f32, 1.0 - 1e-6f32)?;
    let g = u.log()?.neg()?.log()?.neg()?;
    let idx = (logits.detach() + g)?.argmax_keepdim(D::Minus1)?;
    let ar = Tensor::arange(0u32, classes as u32, logits.device())?;
    let mut shape = vec![1usize; logits.rank()];
    shape[logits.rank() - 1] = classes;
    idx.broadcast_eq(&ar.reshape(shape)?)?.to_dtype(DType::F32)
}

/// KL(p ‖ q) between categoricals given by logits (..., groups, classes), summed over groups and
/// classes → (...).
pub fn categorical_kl(p_logits: &Tensor, q_logits: &Tensor) -> Result<Tensor> {
    if kernels::applies(p_logits) {
        return kernels::categorical_kl(p_logits, q_logits);
    }
    let lp = log_softmax(p_logits)?;
    let lq = log_softmax(q_logits)?;
    (lp.exp()? * (&lp - lq)?)?.sum(D::Minus1)?.sum(D::Minus1)
}

/// Entropy of categoricals (..., groups, classes), summed over groups → (...).
pub fn categorical_entropy(logits: &Tensor) -> Result<Tensor> {
    let lp = log_softmax(logits)?;
    (lp.exp()? * lp)?.sum(D::Minus1)?.sum(D::Minus1)?.neg()
}

/// log N(x; mean, 1) summed over the trailing `event_dims` dimensions.
pub fn unit_normal_log_prob(x: &Tensor, mean: &Tensor, event_dims: usize) -> Result<Tensor> {
    let d = (x - mean)?;
    let mut lp = (d.sqr()? * -0.5)?;
    let mut n = 1usize;
    for _ in 0..event_dims {
        n *= lp.dim(D::Minus1)?;
        lp = lp.sum(D::Minus1)?;
    }
    lp - HALF_LOG_2PI * n as f64
}

/// The reference's actor distribution: `Independent(TruncatedNormal(μ, σ, −1, 1), 1)` where the
/// sample is `clamp(μ + σ·ε, −1 + 1e-6, 1 − 1e-6)` with a straight-through gradient, while
/// log-prob and entropy are those of the untruncated Normal (reference notes §6.1).
/// Event dim: last.
#[derive(Clone, Debug)]
pub struct TruncNormal {
    pub mean: Tensor,
    pub std: Tensor,
}

impl TruncNormal {
    pub const EPS: f64 = 1e-6;

    pub fn new(mean: Tensor, std: Tensor) -> Self {
        TruncNormal { mean, std }
    }

    /// Reparameterised sample from standard-normal noise `eps` (same shape as the mean).
    pub fn sample(&self, eps: &Tensor) -> Result<Tensor> {
        let x = (&self.mean + (&self.std * eps)?)?;
        let lo = (-1.0 + Self::EPS) as f32;
        let hi = (1.0 - Self::EPS) as f32;
        let clamped = x.detach().clamp(lo, hi)?;
        // x − sg(x) + sg(clamp(x)): value of the clamp, gradient of x.
        (&x - x.detach())? + clamped
    }

    /// Deterministic action (the mean μ = tanh(·)).
    pub fn mode(&self) -> Tensor {
        self.mean.clone()
    }

    pub fn log_prob(&self, x: &Tensor) -> Result<Tensor> {
        let z = ((x - &self.mean)? / &self.std)?;
        let lp = ((z.sqr()? * -0.5)? - self.std.log()?)?;
        let a = lp.dim(D::Minus1)?;
        lp.sum(D::Minus1)? - HALF_LOG_2PI * a as f64
    }

    pub fn entropy(&self) -> Result<Tensor> {
        let a = self.std.dim(D::Minus1)?;
        self.std.log()?.sum(D::Minus1)? + (0.5 + HALF_LOG_2PI) * a as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use candle_core::{Device, Var};

    #[test]
    fn onehot_st_is_onehot_with_prob_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(3);
        let logits = Var::from_tensor(&rng.normal_tensor((4, 3, 5), &dev)?)?;
        let u = rng.uniform_tensor((4, 3, 5), 0.0, 1.0, &dev)?;
        let s = onehot_st(logits.as_tensor(), &u)?;
        let v = s.to_vec3::<f32>()?;
        for row in v.iter().flatten() {
            let ones = row.iter().filter(|&&x| (x - 1.0).abs() < 1e-6).count();
            let zeros = row.iter().filter(|&&x| x.abs() < 1e-6).count();
            assert_eq!((ones, zeros), (1, 4), "{row:?}");
        }
        let w = rng.normal_tensor((4, 3, 5), &dev)?;
        let g = (s * &w)?.sum_all()?.backward()?;
        let gl = g.get(logits.as_tensor()).expect("logit grad");
        // Gradient of sum(w·softmax(l)) is p ⊙ (w − Σ p w).
        let p = softmax(logits.as_tensor())?;
        let pw = (&p * &w)?.sum_keepdim(D::Minus1)?;
        let want = (&p * w.broadcast_sub(&pw)?)?;
        let err = (gl - want)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-6, "{err}");
        Ok(())
    }

    #[test]
    fn gumbel_max_frequencies_follow_probs() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(5);
        let logits = Tensor::new(&[[0.0f32, 1.0, 2.0]], &dev)?.broadcast_as((20000, 3))?;
        let u = rng.uniform_tensor((20000, 3), 0.0, 1.0, &dev)?;
        let freq = onehot_sample(&logits.contiguous()?, &u)?
            .mean(0)?
            .to_vec1::<f32>()?;
        let p = softmax(&Tensor::new(&[0.0f32, 1.0, 2.0], &dev)?)?.to_vec1::<f32>()?;
        for (f, q) in freq.iter().zip(&p) {
            assert!((f - q).abs() < 0.015, "{freq:?} vs {p:?}");
        }
        Ok(())
    }

    #[test]
    fn kl_of_equal_is_zero_and_positive_otherwise() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(9);
        let a = rng.normal_tensor((2, 4, 6), &dev)?;
        let b = rng.normal_tensor((2, 4, 6), &dev)?;
        let kaa = categorical_kl(&a, &a)?.to_vec1::<f32>()?;
        let kab = categorical_kl(&a, &b)?.to_vec1::<f32>()?;
        assert!(kaa.iter().all(|x| x.abs() < 1e-5));
        assert!(kab.iter().all(|&x| x > 0.0));
        Ok(())
    }

    #[test]
    fn trunc_normal_clamps_with_identity_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let mean = Var::new(&[[0.9f32, -0.2]], &dev)?;
        let std = Tensor::new(&[[0.5f32, 0.5]], &dev)?;
        let d = TruncNormal::new(mean.as_tensor().clone(), std);
        let eps = Tensor::new(&[[1.0f32, 0.1]], &dev)?;
        let x = d.sample(&eps)?;
        let v = x.to_vec2::<f32>()?;
        assert!((v[0][0] - (1.0 - 1e-6)).abs() < 1e-6);
        assert!((v[0][1] - (-0.15)).abs() < 1e-6);
        let g = x.sum_all()?.backward()?;
        let gm = g.get(mean.as_tensor()).unwrap().to_vec2::<f32>()?;
        assert_eq!(gm, vec![vec![1.0, 1.0]]);
        Ok(())
    }
}
