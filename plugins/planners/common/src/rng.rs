//! The planner's own randomness: xoshiro256++ seeded through splitmix64, standard normals by
//! Box-Muller pairs. Small and dependency-free so that the planner crates do not pull in the
//! tensor stack; its 32-byte state is saved with the planner.

/// Where the planner's random numbers come from. [`PlannerRng`] in the plugins; tests replay a
/// recorded stream through it (the fixture twin reads the same numbers).
pub trait PlannerNoise {
    /// Fills `out` with standard normals.
    fn normals(&mut self, out: &mut [f32]);
    /// One uniform in [0, 1).
    fn uniform(&mut self) -> f64;
}

/// xoshiro256++. Not the runtime's `reverie_nn::Rng` (xoshiro256**, candle tensors): the planner
/// plugins keep their own stream, with its own algorithm, in their state blob.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlannerRng {
    s: [u64; 4],
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl PlannerRng {
    /// A stream from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        PlannerRng {
            s: [
                splitmix64(&mut x),
                splitmix64(&mut x),
                splitmix64(&mut x),
                splitmix64(&mut x),
            ],
        }
    }

    /// The state, for saving.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }

    /// A stream restored from [`state`](Self::state); `None` for the all-zero state, which
    /// xoshiro cannot leave.
    pub fn from_state(s: [u64; 4]) -> Option<Self> {
        (s != [0; 4]).then_some(PlannerRng { s })
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[0]
            .wrapping_add(self.s[3])
            .rotate_left(23)
            .wrapping_add(self.s[0]);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

impl PlannerNoise for PlannerRng {
    fn normals(&mut self, out: &mut [f32]) {
        for pair in out.chunks_mut(2) {
            let u1 = 1.0 - self.unit(); // (0, 1]
            let u2 = self.unit();
            let r = (-2.0 * u1.ln()).sqrt();
            let th = std::f64::consts::TAU * u2;
            pair[0] = (r * th.cos()) as f32;
            if let Some(second) = pair.get_mut(1) {
                *second = (r * th.sin()) as f32;
            }
        }
    }

    fn uniform(&mut self) -> f64 {
        self.unit()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_have_unit_moments_and_streams_repeat() {
        let mut r = PlannerRng::new(3);
        let mut v = vec![0f32; 100_001];
        r.normals(&mut v);
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
        let mut a = PlannerRng::new(9);
        let mut b = PlannerRng::from_state(PlannerRng::new(9).state()).unwrap();
        assert_eq!(a.next_u64(), b.next_u64());
        assert_ne!(PlannerRng::new(1).next_u64(), PlannerRng::new(2).next_u64());
        assert!(PlannerRng::from_state([0; 4]).is_none());
        let u = a.uniform();
        assert!((0.0..1.0).contains(&u));
    }
}
