//! Branch-free f32 `exp`, `ln`, sigmoid and tanh that loops can vectorise (the kernels'
//! loops are compiled for AVX-512 / AVX2 through [`crate::kernels::math::dispatch`]-style
//! wrappers). Accuracy: relative ≤ 4e-7 for `exp_nonpos` and `ln_pos`, absolute ≤ 2e-7 for
//! sigmoid and tanh (tested below against f64).

/// e^x for x ≤ 0 (inputs below −87 give ≈ 0): 2^n · p(r) with n = round(x / ln 2),
/// r = x − n·ln 2 ∈ [−ln2/2, ln2/2] and p the degree-6 Taylor polynomial (truncation error
/// r⁷/7! < 1.2e-7 relative). Branch-free so that loops over it vectorise.
#[inline(always)]
pub fn exp_nonpos(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer
    let x = x.max(-87.0);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // t's low mantissa bits hold n (t = 1.5·2^23 + n exactly), so 2^n is built with integer
    // ops that vectorise (a float→int `as` cast is saturating and stays scalar).
    // n ∈ [−126, 0], so n + 127 is a valid biased exponent.
    p * f32::from_bits(t.to_bits().wrapping_sub(0x4b40_0000 - 127) << 23)
}

/// ln(x) for finite x > 0 (normal range): x = m·2^e with m ∈ [√½, √2), ln m = 2·atanh(s) with
/// s = (m − 1)/(m + 1), |s| ≤ 0.172, series to s⁹ (truncation < 4e-10).
#[inline(always)]
pub fn ln_pos(x: f32) -> f32 {
    const LN2: f32 = std::f32::consts::LN_2;
    let bits = x.to_bits();
    // Shift the mantissa range to [√½, √2) by biasing with the bits of √½.
    let t = bits.wrapping_sub(0x3f35_04f3);
    let e = (t as i32) >> 23;
    let m = f32::from_bits(bits.wrapping_sub((e as u32) << 23));
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let p = s * (2.0 + s2 * (2.0 / 3.0 + s2 * (2.0 / 5.0 + s2 * (2.0 / 7.0 + s2 * (2.0 / 9.0)))));
    e as f32 * LN2 + p
}

/// 1 / (1 + e^−x), finite for every x.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    let e = exp_nonpos(-x.abs());
    let r = 1.0 / (1.0 + e);
    if x >= 0.0 {
        r
    } else {
        e * r
    }
}

/// tanh(x) = sign(x)·(1 − e^−2|x|)/(1 + e^−2|x|).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let e = exp_nonpos(-2.0 * x.abs());
    let t = (1.0 - e) / (1.0 + e);
    if x >= 0.0 {
        t
    } else {
        -t
    }
}

/// Lanes for the reductions below: float sums only vectorise with explicit partial sums.
const LANES: usize = 16;

/// Σ x, summed in 16 lanes.
#[inline(always)]
pub fn sum(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut ch = x.chunks_exact(LANES);
    for c in &mut ch {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    ch.remainder().iter().sum::<f32>() + acc.iter().sum::<f32>()
}

/// max x (−∞ for an empty slice; NaNs are not propagated).
#[inline(always)]
pub fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut ch = x.chunks_exact(LANES);
    for c in &mut ch {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    let m = ch
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |a, &v| if v > a { v } else { a });
    acc.iter().fold(m, |a, &v| if v > a { v } else { a })
}

/// Σ x·y, summed in 16 lanes.
#[inline(always)]
pub fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut cx = x.chunks_exact(LANES);
    let mut cy = y.chunks_exact(LANES);
    for (a, b) in (&mut cx).zip(&mut cy) {
        for ((s, &u), &v) in acc.iter_mut().zip(a).zip(b) {
            *s += u * v;
        }
    }
    let r: f32 = cx
        .remainder()
        .iter()
        .zip(cy.remainder())
        .map(|(u, v)| u * v)
        .sum();
    r + acc.iter().sum::<f32>()
}

/// x ← x − max x, then x ← x − ln Σ e^x: an in-place log-softmax of one row.
#[inline(always)]
pub fn log_softmax_row(x: &mut [f32]) {
    let m = max(x);
    let mut acc = [0.0f32; LANES];
    let mut ch = x.chunks_exact_mut(LANES);
    for c in &mut ch {
        for (a, v) in acc.iter_mut().zip(c.iter_mut()) {
            *v -= m;
            *a += exp_nonpos(*v);
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for v in ch.into_remainder() {
        *v -= m;
        s += exp_nonpos(*v);
    }
    let ls = ln_pos(s);
    for v in x.iter_mut() {
        *v -= ls;
    }
}

/// Index of the first maximum (0 for an empty slice).
#[inline(always)]
pub fn argmax(x: &[f32]) -> usize {
    let mut best = f32::NEG_INFINITY;
    let mut arg = 0;
    for (i, &v) in x.iter().enumerate() {
        if v > best {
            best = v;
            arg = i;
        }
    }
    arg
}

/// Defines `$name(args)` that runs `$body(args)` compiled for AVX-512 or AVX2+FMA where the CPU
/// has them (checked at run time), and the baseline build elsewhere.
macro_rules! dispatch {
    ($vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) => $body:path) => {
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($a: $t),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx512f")]
                unsafe fn v4($($a: $t),*) {
                    $body($($a),*)
                }
                #[allow(clippy::too_many_arguments)]
                #[target_feature(enable = "avx2,fma")]
                unsafe fn v3($($a: $t),*) {
                    $body($($a),*)
                }
                // SAFETY: each variant runs only where the CPU reports its features.
                if is_x86_feature_detected!("avx512f") {
                    return unsafe { v4($($a),*) };
                }
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    return unsafe { v3($($a),*) };
                }
            }
            $body($($a),*)
        }
    };
}
pub(crate) use dispatch;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_exp_is_accurate_on_the_nonpositive_range() {
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let x = -(i as f32) * 87.0 / 200_000.0;
            let want = (x as f64).exp();
            let got = exp_nonpos(x) as f64;
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 4e-7, "worst relative error {worst:e}");
        assert_eq!(exp_nonpos(-1e9), exp_nonpos(-87.0));
        assert_eq!(exp_nonpos(0.0), 1.0);
    }

    #[test]
    fn kernels_ln_sigmoid_tanh_are_accurate() {
        let mut worst_ln = 0.0f64;
        let mut x = 1e-30f32;
        while x < 1e30 {
            let want = (x as f64).ln();
            let got = ln_pos(x) as f64;
            worst_ln = worst_ln.max((got - want).abs() / want.abs().max(1.0));
            x *= 1.000_37;
        }
        assert!(worst_ln < 4e-7, "ln: {worst_ln:e}");
        let (mut ws, mut wt) = (0.0f64, 0.0f64);
        for i in -100_000..=100_000 {
            let x = i as f32 * 4e-4;
            let xd = x as f64;
            ws = ws.max((sigmoid(x) as f64 - 1.0 / (1.0 + (-xd).exp())).abs());
            wt = wt.max((tanh(x) as f64 - xd.tanh()).abs());
        }
        assert!(ws < 2e-7 && wt < 2e-7, "sigmoid {ws:e}, tanh {wt:e}");
        assert!(sigmoid(-200.0) < 1e-37);
        assert_eq!(sigmoid(200.0), 1.0);
        assert_eq!(tanh(-50.0), -1.0);
    }
}
