//! Scores as the paper and rliable report them: returns normalised by the paper's reference
//! scores (its appendix Table 2: Dreamer@2M, the paper's normaliser, and URLB's expert, DrQ-v2 at
//! 2M frames), mean ± std over seeds, the interquartile mean (IQM) with stratified-bootstrap
//! confidence intervals, Pearson's r with its two-sided p-value, and the Jensen–Shannon
//! divergence of categorical distributions.

use reverie_nn::Rng;

/// Pixel-based URLB reference returns per task: (task, URLB expert, Dreamer@2M).
pub const REFERENCE_SCORES: [(&str, f64, f64); 12] = [
    ("walker_flip", 799.0, 778.0),
    ("walker_run", 796.0, 724.0),
    ("walker_stand", 984.0, 909.0),
    ("walker_walk", 971.0, 965.0),
    ("quadruped_jump", 888.0, 753.0),
    ("quadruped_run", 888.0, 904.0),
    ("quadruped_stand", 920.0, 945.0),
    ("quadruped_walk", 866.0, 947.0),
    ("jaco_reach_bottom_left", 193.0, 222.0),
    ("jaco_reach_bottom_right", 203.0, 225.0),
    ("jaco_reach_top_left", 191.0, 213.0),
    ("jaco_reach_top_right", 223.0, 224.0),
];

/// Which reference normalises a return.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Normaliser {
    /// Dreamer@2M (the paper's).
    Dreamer,
    /// URLB's expert (the URLB paper's).
    Expert,
}

impl Normaliser {
    pub fn name(self) -> &'static str {
        match self {
            Normaliser::Dreamer => "Dreamer@2M",
            Normaliser::Expert => "URLB expert",
        }
    }
}

/// A task's reference return, if the task is one of the twelve.
pub fn reference(task: &str, by: Normaliser) -> Option<f64> {
    REFERENCE_SCORES
        .iter()
        .find(|r| r.0 == task)
        .map(|r| match by {
            Normaliser::Expert => r.1,
            Normaliser::Dreamer => r.2,
        })
}

/// Mean and sample standard deviation (n − 1; 0 for one value).
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// The interquartile mean: the mean of the values left after dropping ⌊n/4⌋ from each end of
/// the sorted sample (a 25% trimmed mean, as rliable computes it).
pub fn iqm(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let kept = &v[cut..v.len() - cut];
    kept.iter().sum::<f64>() / kept.len() as f64
}

/// A stratified-bootstrap percentile interval of `stat` over `tasks` (each task's scores over
/// runs): every replicate resamples each task's runs with replacement, keeping the task's count,
/// and `stat` sees all replicated scores at once. Returns (low, high) at `confidence` (e.g. 0.95).
pub fn stratified_bootstrap(
    tasks: &[Vec<f64>],
    stat: impl Fn(&[f64]) -> f64,
    reps: usize,
    confidence: f64,
    seed: u64,
) -> (f64, f64) {
    let mut rng = Rng::new(seed);
    let mut stats: Vec<f64> = (0..reps)
        .map(|_| {
            let sample: Vec<f64> = tasks
                .iter()
                .flat_map(|t| {
                    (0..t.len())
                        .map(|_| t[rng.below(t.len() as u64) as usize])
                        .collect::<Vec<_>>()
                })
                .collect();
            stat(&sample)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    let alpha = (1.0 - confidence) / 2.0;
    (percentile(&stats, alpha), percentile(&stats, 1.0 - alpha))
}

/// The `q`-quantile of sorted values with linear interpolation (numpy's default).
fn percentile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Pearson's r and its two-sided p-value under the null of no correlation (Student's t with
/// n − 2 degrees of freedom). `None` with fewer than three pairs or a constant series.
pub fn pearson(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    let n = x.len();
    if n != y.len() || n < 3 {
        return None;
    }
    let (mx, my) = (mean_std(x).0, mean_std(y).0);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    if sxx == 0.0 || syy == 0.0 {
        return None;
    }
    let r = (sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0);
    let df = (n - 2) as f64;
    let p = if r.abs() == 1.0 {
        0.0
    } else {
        let t2 = r * r * df / (1.0 - r * r);
        incomplete_beta(df / 2.0, 0.5, df / (df + t2))
    };
    Some((r, p))
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms; ~1e-15 relative).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x) Γ(1 − x) = π / sin(πx).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let t = x + 7.5;
    let s = G[1..]
        .iter()
        .enumerate()
        .fold(G[0], |s, (i, g)| s + g / (x + i as f64 + 1.0));
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + s.ln()
}

/// The regularised incomplete beta function I_x(a, b), by its continued fraction (modified
/// Lentz), using the symmetry I_x(a, b) = 1 − I_{1−x}(b, a) where the fraction converges slowly.
pub fn incomplete_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front =
        (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - incomplete_beta(b, a, 1.0 - x);
    }
    const TINY: f64 = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut f = d;
    for m in 1..300 {
        let m = m as f64;
        for num in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 + num * d;
            if d.abs() < TINY {
                d = TINY;
            }
            c = 1.0 + num / c;
            if c.abs() < TINY {
                c = TINY;
            }
            d = 1.0 / d;
            f *= d * c;
        }
        if (d * c - 1.0).abs() < 1e-15 {
            break;
        }
    }
    front * f / a
}

/// The Jensen–Shannon divergence (natural log) of two categorical distributions: the mean KL of
/// each to their average. Symmetric, in [0, ln 2].
pub fn js_divergence(p: &[f64], q: &[f64]) -> f64 {
    let kl_to_mid = |a: &[f64], b: &[f64]| -> f64 {
        a.iter()
            .zip(b)
            .filter(|(&x, _)| x > 0.0)
            .map(|(&x, &y)| x * (x / (0.5 * (x + y))).ln())
            .sum()
    };
    0.5 * kl_to_mid(p, q) + 0.5 * kl_to_mid(q, p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn the_normalisers_are_the_papers_table() {
        assert_eq!(reference("walker_stand", Normaliser::Dreamer), Some(909.0));
        assert_eq!(reference("walker_stand", Normaliser::Expert), Some(984.0));
        assert_eq!(reference("quadruped_run", Normaliser::Dreamer), Some(904.0));
        assert_eq!(
            reference("jaco_reach_top_right", Normaliser::Expert),
            Some(223.0)
        );
        assert_eq!(reference("pointmass", Normaliser::Dreamer), None);
        // Every URLB task has both.
        for (_, tasks) in crate::protocol::URLB_TASKS {
            for t in tasks {
                assert!(reference(t, Normaliser::Dreamer).is_some(), "{t}");
            }
        }
    }

    #[test]
    fn mean_std_and_iqm_by_hand() {
        assert_eq!(mean_std(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).0, 5.0);
        assert!(close(
            mean_std(&[1.0, 2.0, 3.0, 4.0]).1,
            (5.0f64 / 3.0).sqrt(),
            1e-12
        ));
        // Eight values: the two lowest and the two highest dropped.
        assert_eq!(iqm(&[100.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -50.0]), 3.5);
        // Fewer than four: nothing is dropped.
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
    }

    #[test]
    fn the_bootstrap_interval_of_a_mean_has_the_known_width() {
        // Tasks constant over runs: every replicate is the same sample, five 3s and three 7s,
        // whose IQM keeps [3, 3, 3, 7].
        assert_eq!(
            stratified_bootstrap(&[vec![3.0; 5], vec![7.0; 3]], iqm, 500, 0.95, 1),
            (4.0, 4.0)
        );
        // One task of n values: the bootstrap mean's sd is σ̂·√((n−1)/n)/√n with σ̂ the sample sd,
        // and its 95% interval ≈ mean ± 1.96 sd.
        let x: Vec<f64> = (0..40).map(|i| ((i * 37) % 41) as f64).collect();
        let (m, s) = mean_std(&x);
        let n = x.len() as f64;
        let sd = s * ((n - 1.0) / n).sqrt() / n.sqrt();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let (lo, hi) = stratified_bootstrap(std::slice::from_ref(&x), mean, 20_000, 0.95, 7);
        assert!(
            close(lo, m - 1.96 * sd, 0.06 * 1.96 * sd),
            "{lo} vs {}",
            m - 1.96 * sd
        );
        assert!(
            close(hi, m + 1.96 * sd, 0.06 * 1.96 * sd),
            "{hi} vs {}",
            m + 1.96 * sd
        );
        // Strata keep their counts: two tasks far apart never mix into one task's range.
        let (lo, hi) =
            stratified_bootstrap(&[vec![0.0, 1.0], vec![100.0, 101.0]], mean, 2000, 0.9, 3);
        assert!(lo >= 50.0 && hi <= 51.0, "({lo}, {hi})");
    }

    #[test]
    fn pearson_r_and_p_match_the_t_distribution() {
        // sxy 6, sxx 10, syy 6: r = 6/√60; t = r√3/√(1−r²) = 3/√2 with 3 df.
        let (r, p) = pearson(&[1.0, 2.0, 3.0, 4.0, 5.0], &[2.0, 4.0, 5.0, 4.0, 5.0]).unwrap();
        assert!(close(r, 6.0 / 60f64.sqrt(), 1e-12), "{r}");
        let t: f64 = r * 3f64.sqrt() / (1.0 - r * r).sqrt();
        assert!(close(t, 3.0 / 2f64.sqrt(), 1e-12), "{t}");
        // With 1 df the t distribution is Cauchy: p = 1 − (2/π)·atan|t|.
        let (r1, p1) = pearson(&[0.0, 1.0, 2.0], &[0.0, 2.0, 1.0]).unwrap();
        let t1 = r1 / (1.0 - r1 * r1).sqrt();
        assert!(
            close(
                p1,
                1.0 - 2.0 / std::f64::consts::PI * t1.abs().atan(),
                1e-12
            ),
            "{p1}"
        );
        // With 2 df: p = 1 − |t|/√(t² + 2).
        let (r2, p2) = pearson(&[0.0, 1.0, 2.0, 3.0], &[1.0, 0.0, 3.0, 2.0]).unwrap();
        let t2 = r2 * (2.0 / (1.0 - r2 * r2)).sqrt();
        assert!(
            close(p2, 1.0 - t2.abs() / (t2 * t2 + 2.0).sqrt(), 1e-12),
            "{p2}"
        );
        // With 3 df: p = 1 − (2/π)(atan(u) + u/(1+u²)), u = |t|/√3.
        let u = t / 3f64.sqrt();
        let want = 1.0 - 2.0 / std::f64::consts::PI * (u.atan() + u / (1.0 + u * u));
        assert!(close(p, want, 1e-12), "{p} vs {want}");
        assert_eq!(
            pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]),
            Some((1.0, 0.0))
        );
        assert_eq!(pearson(&[1.0, 1.0, 1.0], &[2.0, 4.0, 6.0]), None);
        assert_eq!(pearson(&[1.0, 2.0], &[2.0, 4.0]), None);
    }

    #[test]
    fn incomplete_beta_closed_forms() {
        // I_x(a, 1) = x^a; I_x(1, b) = 1 − (1 − x)^b; I_x(1/2, 1/2) = (2/π) asin √x.
        for x in [0.01, 0.3, 0.5, 0.77, 0.99] {
            assert!(close(incomplete_beta(2.5, 1.0, x), x.powf(2.5), 1e-13));
            assert!(close(
                incomplete_beta(1.0, 3.0, x),
                1.0 - (1.0 - x).powi(3),
                1e-13
            ));
            let arcsine = 2.0 / std::f64::consts::PI * x.sqrt().asin();
            assert!(close(incomplete_beta(0.5, 0.5, x), arcsine, 1e-12), "{x}");
        }
    }

    #[test]
    fn js_divergence_closed_forms() {
        // Disjoint supports: ln 2; equal: 0; symmetric.
        assert!(close(
            js_divergence(&[1.0, 0.0], &[0.0, 1.0]),
            2f64.ln(),
            1e-15
        ));
        assert_eq!(js_divergence(&[0.3, 0.7], &[0.3, 0.7]), 0.0);
        let (p, q) = ([0.5, 0.5, 0.0], [0.0, 0.5, 0.5]);
        // M = (1/4, 1/2, 1/4): KL(P‖M) = ½ln2 + ½·0 = ½ln 2, the same for Q.
        assert!(close(js_divergence(&p, &q), 0.5 * 2f64.ln(), 1e-15));
        assert_eq!(js_divergence(&p, &q), js_divergence(&q, &p));
    }
}
