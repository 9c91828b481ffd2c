//! A small seeded RNG (xoshiro256**), because candle's CPU RNG cannot be seeded
//! (`Device::Cpu.set_seed` returns an error in candle 0.11). Every random draw of the runtime
//! and the Rust explorers goes through this type, so a run is reproducible from its seed and the
//! state can be saved in a checkpoint for exact resume. The planner plugins draw from their own
//! stream instead (`reverie_planner_common::PlannerRng`, xoshiro256++, behind `PlannerNoise`),
//! saved in their state blob.

use candle_core::{Device, Result, Shape, Tensor};

/// xoshiro256** seeded through splitmix64.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        let s = [
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
            splitmix64(&mut x),
        ];
        Rng { s }
    }

    /// An independent stream derived from this one (for a sub-component such as the replay sampler).
    pub fn fork(&mut self) -> Rng {
        Rng::new(self.next_u64())
    }

    pub fn state(&self) -> [u64; 4] {
        self.s
    }

    pub fn from_state(s: [u64; 4]) -> Self {
        Rng { s }
    }

    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1) with 24 bits of mantissa.
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Uniform in [0, 1) as f64 with 53 bits.
    pub fn uniform_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: u64) -> u64 {
        assert!(n > 0, "Rng::below(0)");
        // Lemire's multiply-shift with rejection: unbiased.
        loop {
            let x = self.next_u64();
            let m = (x as u128) * (n as u128);
            let l = m as u64;
            if l >= n || l >= n.wrapping_neg() % n {
                return (m >> 64) as u64;
            }
        }
    }

    /// Standard normal (Box-Muller; one of the pair is discarded to keep the state simple).
    pub fn normal(&mut self) -> f32 {
        let u1 = 1.0 - self.uniform_f64(); // (0, 1]
        let u2 = self.uniform_f64();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }

    pub fn uniform_vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| lo + (hi - lo) * self.uniform()).collect()
    }

    pub fn normal_vec(&mut self, n: usize) -> Vec<f32> {
        let mut v = vec![0.0; n];
        self.normal_fill(&mut v);
        v
    }

    /// Fills `out` with the draws `normal_vec(out.len())` would return (Box-Muller pairs).
    pub fn normal_fill(&mut self, out: &mut [f32]) {
        for pair in out.chunks_mut(2) {
            let u1 = 1.0 - self.uniform_f64();
            let u2 = self.uniform_f64();
            let r = (-2.0 * u1.ln()).sqrt();
            let th = std::f64::consts::TAU * u2;
            pair[0] = (r * th.cos()) as f32;
            if let Some(second) = pair.get_mut(1) {
                *second = (r * th.sin()) as f32;
            }
        }
    }

    pub fn uniform_tensor<S: Into<Shape>>(
        &mut self,
        shape: S,
        lo: f32,
        hi: f32,
        dev: &Device,
    ) -> Result<Tensor> {
        let shape = shape.into();
        let v = self.uniform_vec(shape.elem_count(), lo, hi);
        Tensor::from_vec(v, shape, dev)
    }

    pub fn normal_tensor<S: Into<Shape>>(&mut self, shape: S, dev: &Device) -> Result<Tensor> {
        let shape = shape.into();
        let v = self.normal_vec(shape.elem_count());
        Tensor::from_vec(v, shape, dev)
    }
}

/// Where a computation gets its noise: a seeded [`Rng`] in training, or tensors given in advance
/// (fixture tests replay PyTorch's exact noise).
pub trait Noise {
    /// Uniform noise in [lo, hi).
    fn uniform(&mut self, shape: &[usize], lo: f32, hi: f32, dev: &Device) -> Result<Tensor>;
    /// Standard normal noise.
    fn normal(&mut self, shape: &[usize], dev: &Device) -> Result<Tensor>;
}

impl Noise for Rng {
    fn uniform(&mut self, shape: &[usize], lo: f32, hi: f32, dev: &Device) -> Result<Tensor> {
        self.uniform_tensor(shape, lo, hi, dev)
    }
    fn normal(&mut self, shape: &[usize], dev: &Device) -> Result<Tensor> {
        self.normal_tensor(shape, dev)
    }
}

/// Replays a fixed list of noise tensors in order (shapes are checked).
pub struct GivenNoise {
    items: std::collections::VecDeque<Tensor>,
}

impl GivenNoise {
    pub fn new(items: Vec<Tensor>) -> Self {
        GivenNoise {
            items: items.into(),
        }
    }
    pub fn remaining(&self) -> usize {
        self.items.len()
    }
    fn pop(&mut self, shape: &[usize]) -> Result<Tensor> {
        let t = self
            .items
            .pop_front()
            .ok_or_else(|| candle_core::Error::Msg("GivenNoise exhausted".into()))?;
        if t.dims() != shape {
            candle_core::bail!("GivenNoise: expected shape {:?}, got {:?}", shape, t.dims());
        }
        Ok(t)
    }
}

impl Noise for GivenNoise {
    fn uniform(&mut self, shape: &[usize], _lo: f32, _hi: f32, _dev: &Device) -> Result<Tensor> {
        self.pop(shape)
    }
    fn normal(&mut self, shape: &[usize], _dev: &Device) -> Result<Tensor> {
        self.pop(shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_streams_repeat_and_differ() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let mut c = Rng::new(8);
        let va: Vec<u64> = (0..5).map(|_| a.next_u64()).collect();
        let vb: Vec<u64> = (0..5).map(|_| b.next_u64()).collect();
        let vc: Vec<u64> = (0..5).map(|_| c.next_u64()).collect();
        assert_eq!(va, vb);
        assert_ne!(va, vc);
        let st = a.state();
        let x = a.next_u64();
        assert_eq!(Rng::from_state(st).next_u64(), x);
    }

    #[test]
    fn moments_are_right() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let u = r.uniform_vec(n, -1.0, 1.0);
        let mean: f64 = u.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "uniform mean {mean}");
        assert!(u.iter().all(|&x| (-1.0..1.0).contains(&x)));
        let z = r.normal_vec(n);
        let m: f64 = z.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let v: f64 = z.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n as f64;
        assert!(
            m.abs() < 0.01 && (v - 1.0).abs() < 0.02,
            "normal mean {m} var {v}"
        );
        let mut counts = [0usize; 5];
        for _ in 0..50_000 {
            counts[r.below(5) as usize] += 1;
        }
        assert!(
            counts.iter().all(|&c| (9_000..11_000).contains(&c)),
            "{counts:?}"
        );
    }
}
