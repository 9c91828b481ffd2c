//! Running normalisers.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// DreamerV2's `StreamNorm` (reference notes §6.3): `mag ← m·mag + (1−m)·mean(|x|)` (mag starts at
/// 1 and is updated with the current batch first), then `x / (mag + eps) · scale`. Momentum 1.0
/// disables it, but it still divides by (1 + eps), as the reference does (quirk Q14).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StreamNorm {
    pub momentum: f64,
    pub scale: f64,
    pub eps: f64,
    pub mag: f64,
}

impl StreamNorm {
    pub fn new(momentum: f64, scale: f64, eps: f64) -> Self {
        StreamNorm {
            momentum,
            scale,
            eps,
            mag: 1.0,
        }
    }

    /// Updates the magnitude from `x` and returns the normalised `x` (gradients pass through;
    /// the magnitude is a constant).
    pub fn apply(&mut self, x: &Tensor) -> Result<Tensor> {
        let batch = x.detach().abs()?.mean_all()?.to_scalar::<f32>()? as f64;
        self.mag = self.momentum * self.mag + (1.0 - self.momentum) * batch;
        x.affine(self.factor(), 0.0)
    }

    /// What [`apply`](Self::apply) multiplies by, with the current magnitude.
    pub fn factor(&self) -> f64 {
        self.scale / (self.mag + self.eps)
    }
}

/// Running mean / variance with the parallel (Chan et al.) update, as the reference's `RMS`
/// (M = 0, S = 1, count 1e-4 at start; batch variance unbiased).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunningMeanStd {
    pub mean: f64,
    pub var: f64,
    pub count: f64,
}

impl Default for RunningMeanStd {
    fn default() -> Self {
        RunningMeanStd {
            mean: 0.0,
            var: 1.0,
            count: 1e-4,
        }
    }
}

impl RunningMeanStd {
    pub fn update(&mut self, xs: &[f32]) {
        let n = xs.len() as f64;
        if n == 0.0 {
            return;
        }
        let bm = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let bv = if n > 1.0 {
            xs.iter().map(|&x| (x as f64 - bm).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        let delta = bm - self.mean;
        let tot = self.count + n;
        let new_mean = self.mean + delta * n / tot;
        let m2 = self.var * self.count + bv * n + delta * delta * self.count * n / tot;
        self.mean = new_mean;
        self.var = m2 / tot;
        self.count = tot;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn stream_norm_tracks_magnitude() -> Result<()> {
        let x = Tensor::new(&[2.0f32, -2.0, 2.0, -2.0], &Device::Cpu)?;
        let mut off = StreamNorm::new(1.0, 1.0, 1e-8);
        let y = off.apply(&x)?.to_vec1::<f32>()?;
        assert!((y[0] - 2.0 / (1.0 + 1e-8) as f32).abs() < 1e-6);
        let mut on = StreamNorm::new(0.5, 1.0, 1e-8);
        let y = on.apply(&x)?.to_vec1::<f32>()?;
        // mag = 0.5·1 + 0.5·2 = 1.5
        assert!((on.mag - 1.5).abs() < 1e-12);
        assert!((y[0] - 2.0 / 1.5).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn running_mean_std_converges() {
        let mut r = RunningMeanStd::default();
        for _ in 0..100 {
            r.update(&[1.0, 3.0, 5.0]);
        }
        assert!((r.mean - 3.0).abs() < 1e-3);
        // Batch variance is the unbiased one (4 for [1, 3, 5]), as torch.var in the reference.
        assert!((r.var - 4.0).abs() < 0.05, "{}", r.var);
    }
}
