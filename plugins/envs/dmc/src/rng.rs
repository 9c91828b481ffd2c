//! NumPy's legacy `RandomState` (MT19937) for the draws dm_control makes at reset, so that a seed
//! gives the same initial states as `suite.load(..., task_kwargs={"random": seed})`.
//!
//! Written from the published MT19937 algorithm (Matsumoto & Nishimura, `init_genrand` seeding),
//! NumPy's `random_sample` (53-bit `genrand_res53`), `uniform(low, high) = low + (high-low)*u` and
//! the legacy polar Box–Muller `gauss` with its cached second value (task notes §1.5).

const N: usize = 624;
const M: usize = 397;
const MATRIX_A: u32 = 0x9908_b0df;
const UPPER: u32 = 0x8000_0000;
const LOWER: u32 = 0x7fff_ffff;

/// `numpy.random.RandomState(seed)` for an integer seed in `0..2^32`.
#[derive(Clone)]
pub struct RandomState {
    mt: [u32; N],
    pos: usize,
    gauss: Option<f64>,
}

impl std::fmt::Debug for RandomState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RandomState")
            .field("pos", &self.pos)
            .finish()
    }
}

impl RandomState {
    pub fn new(seed: u32) -> Self {
        let mut mt = [0u32; N];
        mt[0] = seed;
        for i in 1..N {
            mt[i] = 1_812_433_253u32
                .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
                .wrapping_add(i as u32);
        }
        Self {
            mt,
            pos: N,
            gauss: None,
        }
    }

    fn refill(&mut self) {
        let mag = |y: u32| if y & 1 == 1 { MATRIX_A } else { 0 };
        for k in 0..N - M {
            let y = (self.mt[k] & UPPER) | (self.mt[k + 1] & LOWER);
            self.mt[k] = self.mt[k + M] ^ (y >> 1) ^ mag(y);
        }
        for k in N - M..N - 1 {
            let y = (self.mt[k] & UPPER) | (self.mt[k + 1] & LOWER);
            self.mt[k] = self.mt[k + M - N] ^ (y >> 1) ^ mag(y);
        }
        let y = (self.mt[N - 1] & UPPER) | (self.mt[0] & LOWER);
        self.mt[N - 1] = self.mt[M - 1] ^ (y >> 1) ^ mag(y);
        self.pos = 0;
    }

    /// The next 32-bit output (`genrand_int32`).
    pub fn next_u32(&mut self) -> u32 {
        if self.pos >= N {
            self.refill();
        }
        let mut y = self.mt[self.pos];
        self.pos += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// `random_sample()`: a double in [0, 1) with 53 random bits.
    pub fn random_sample(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// `uniform(low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let range = high - low;
        low + range * self.random_sample()
    }

    /// Appends the generator state (624 words, position, cached gauss) to `out`.
    pub fn save(&self, out: &mut Vec<u8>) {
        for w in &self.mt {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out.extend_from_slice(&(self.pos as u32).to_le_bytes());
        out.push(self.gauss.is_some() as u8);
        out.extend_from_slice(&self.gauss.unwrap_or(0.0).to_le_bytes());
    }

    /// Bytes written by [`RandomState::save`].
    pub const SAVED_LEN: usize = N * 4 + 4 + 1 + 8;

    /// Restores a state written by [`RandomState::save`]; `None` when it is malformed.
    pub fn load(b: &[u8]) -> Option<Self> {
        if b.len() != Self::SAVED_LEN {
            return None;
        }
        let mut mt = [0u32; N];
        for (i, w) in mt.iter_mut().enumerate() {
            *w = u32::from_le_bytes(b[4 * i..4 * i + 4].try_into().ok()?);
        }
        let pos = u32::from_le_bytes(b[4 * N..4 * N + 4].try_into().ok()?) as usize;
        if pos > N || b[4 * N + 4] > 1 {
            return None;
        }
        let g = f64::from_le_bytes(b[4 * N + 5..].try_into().ok()?);
        Some(Self {
            mt,
            pos,
            gauss: (b[4 * N + 4] == 1).then_some(g),
        })
    }

    /// `standard_normal()` / one element of `randn`: NumPy's legacy polar method.
    pub fn gauss(&mut self) -> f64 {
        if let Some(g) = self.gauss.take() {
            return g;
        }
        loop {
            let x1 = 2.0 * self.random_sample() - 1.0;
            let x2 = 2.0 * self.random_sample() - 1.0;
            let r2 = x1 * x1 + x2 * x2;
            if r2 < 1.0 && r2 != 0.0 {
                let f = (-2.0 * r2.ln() / r2).sqrt();
                self.gauss = Some(f * x1);
                return f * x2;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference outputs of the MT19937 algorithm: `init_genrand(5489)` (the reference
    /// implementation's default seed) gives 3499211612 first, and the 10000th output is
    /// 4123659995 (the C++ standard's check value for `std::mt19937`).
    #[test]
    fn mt19937_reference_values() {
        let mut r = RandomState::new(5489);
        assert_eq!(r.next_u32(), 3_499_211_612);
        let mut r = RandomState::new(5489);
        let mut last = 0;
        for _ in 0..10_000 {
            last = r.next_u32();
        }
        assert_eq!(last, 4_123_659_995);
    }

    /// Values printed by NumPy 2.4.6: `r = np.random.RandomState(42)`, then `r.random_sample()`,
    /// `r.uniform(-3.1, 2)`, `r.randn(3)`.
    #[test]
    fn matches_numpy_legacy_random_state() {
        let mut r = RandomState::new(42);
        assert_eq!(r.random_sample(), 0.3745401188473625);
        assert_eq!(r.uniform(-3.1, 2.0), 1.7486429626905724);
        assert_eq!(r.gauss(), 0.6476885381006925);
        assert_eq!(r.gauss(), 1.5230298564080254);
        assert_eq!(r.gauss(), -0.23415337472333597);
    }

    #[test]
    fn save_load_continues_the_sequence() {
        let mut a = RandomState::new(3);
        a.random_sample();
        a.gauss(); // leaves a cached second value
        let mut blob = Vec::new();
        a.save(&mut blob);
        assert_eq!(blob.len(), RandomState::SAVED_LEN);
        let mut b = RandomState::load(&blob).unwrap();
        for _ in 0..700 {
            assert_eq!(a.gauss().to_bits(), b.gauss().to_bits());
        }
        assert!(RandomState::load(&blob[1..]).is_none());
    }

    #[test]
    fn samples_are_in_range_and_reproducible() {
        let mut a = RandomState::new(42);
        let mut b = RandomState::new(42);
        for _ in 0..1000 {
            let u = a.random_sample();
            assert!((0.0..1.0).contains(&u));
            assert_eq!(u.to_bits(), b.random_sample().to_bits());
            let g = a.gauss();
            assert!(g.is_finite());
            assert_eq!(g.to_bits(), b.gauss().to_bits());
        }
        let mut c = RandomState::new(43);
        assert_ne!(RandomState::new(42).random_sample(), c.random_sample());
    }
}
