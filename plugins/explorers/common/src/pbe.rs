//! The particle-based entropy reward of APT and APS (the reference's `utils.PBE`): for each point
//! the k smallest Euclidean distances to all points of the set — the point itself included, at
//! distance 0 (quirk Q6, kept) — optionally divided by a running mean of those distances
//! (`knn_rms`), clipped as `max(d − clip, 0)`, averaged over the k (or the k-th alone), then
//! `log(1 + ·)`.
//!
//! The running mean (`knn_rms`) is the reference's `RMS` ([`RunningMeanStd`]: M = 0, S = 1,
//! count 1e-4 at the start, the parallel update with the batch mean and unbiased variance). It is
//! updated with this call's distances *before* they are divided by it, and it averages what is
//! divided: with `knn_avg` all n·k distances of the call (the zero self-distances included), else
//! the n k-th distances. Only its mean is used (the variance is kept as the reference keeps it).

use reverie_nn::norm::RunningMeanStd;
use reverie_sdk::{PluginError, PluginResult};

use crate::knn::knn_distances;

/// The settings of [`particle_entropy`] (the reference's `knn_k`, `knn_clip`, `knn_avg`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pbe {
    /// Neighbours per point, the point itself included.
    pub k: usize,
    /// Distances (after the running-mean division) are clipped as `max(d − clip, 0)`.
    pub clip: f64,
    /// Average the k clipped distances; false: the k-th one alone.
    pub avg: bool,
}

impl Pbe {
    /// The settings, checked: `k ≥ 1`, `clip` finite and ≥ 0 (`plugin` names the explorer whose
    /// config holds them in the error).
    pub fn new(plugin: &str, k: usize, clip: f64, avg: bool) -> PluginResult<Pbe> {
        if k == 0 {
            return Err(PluginError::config(format!(
                "{plugin} config: `knn_k` must be at least 1"
            )));
        }
        if !(clip.is_finite() && clip >= 0.0) {
            return Err(PluginError::config(format!(
                "{plugin} config: `knn_clip` = {clip} must be finite and >= 0"
            )));
        }
        Ok(Pbe { k, clip, avg })
    }

    /// Refuses a set of `n` points too small for k neighbours each.
    pub fn check_points(&self, plugin: &str, n: usize) -> PluginResult<()> {
        let k = self.k;
        if n < k {
            return Err(PluginError::invalid(format!(
                "{plugin} reward: {n} imagined states, but each needs knn_k = {k} neighbours \
                 (itself included); pass at least {k} states or lower `knn_k`"
            )));
        }
        Ok(())
    }

    /// The reward of each of the `n` points `x` (`[n, d]` row-major); `rms`: divide the distances
    /// by this running mean, updated first with this call's distances (`knn_rms`). Requires
    /// `1 ≤ k ≤ n`.
    pub fn rewards(
        &self,
        x: &[f32],
        n: usize,
        d: usize,
        rms: Option<&mut RunningMeanStd>,
    ) -> Vec<f32> {
        let dist = knn_distances(x, n, d, self.k);
        self.from_distances(&dist, rms)
    }

    /// [`rewards`](Self::rewards) from the `[n, k]` ascending k-NN distances.
    pub fn from_distances(&self, dist: &[f32], rms: Option<&mut RunningMeanStd>) -> Vec<f32> {
        let k = self.k;
        assert!(
            k >= 1 && dist.len().is_multiple_of(k),
            "pbe: distances are not [n, k]"
        );
        let m = match rms {
            Some(r) => {
                if self.avg {
                    r.update(dist);
                } else {
                    let kth: Vec<f32> = dist.chunks_exact(k).map(|c| c[k - 1]).collect();
                    r.update(&kth);
                }
                r.mean
            }
            None => 1.0,
        };
        // The running mean is 0 only when every distance it has seen is 0, so every distance
        // here is 0 too: 0 (where the reference would divide 0 by 0).
        let norm = |d: f32| if m > 0.0 { d as f64 / m } else { 0.0 };
        let clip = |d: f32| (norm(d) - self.clip).max(0.0);
        dist.chunks_exact(k)
            .map(|ds| {
                let v = if self.avg {
                    ds.iter().map(|&d| clip(d)).sum::<f64>() / k as f64
                } else {
                    clip(ds[k - 1])
                };
                v.ln_1p() as f32
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_mean_divides_after_its_update() {
        // Two points at distance 2 (k = 2: self at 0, the other at 2).
        let x = [0f32, 0.0, 2.0, 0.0];
        let p = Pbe {
            k: 2,
            clip: 0.0,
            avg: true,
        };
        let plain = p.rewards(&x, 2, 2, None);
        assert!((plain[0] as f64 - 1f64.ln_1p()).abs() < 1e-7, "{plain:?}");
        let mut rms = RunningMeanStd::default();
        let r = p.rewards(&x, 2, 2, Some(&mut rms));
        // The running mean of [0, 2, 0, 2] after one update: 1·4/(4 + 1e-4).
        let m = 4.0 / (4.0 + 1e-4);
        assert!((rms.mean - m).abs() < 1e-12, "{}", rms.mean);
        assert!((rms.count - 4.0001).abs() < 1e-12);
        let want = ((0.0 + 2.0 / m) / 2.0f64).ln_1p();
        assert!((r[0] as f64 - want).abs() < 1e-6, "{r:?} vs {want}");
        // Non-avg: the running mean sees the k-th distances only.
        let kth = Pbe { avg: false, ..p };
        let mut rms = RunningMeanStd::default();
        let r = kth.rewards(&x, 2, 2, Some(&mut rms));
        let m = 2.0 * 2.0 / (2.0 + 1e-4);
        assert!((rms.mean - m).abs() < 1e-12);
        assert!((r[1] as f64 - (2.0 / m).ln_1p()).abs() < 1e-6);
        // All points equal: every distance 0, no 0/0.
        let mut rms = RunningMeanStd::default();
        let r = p.rewards(&[1.0; 6], 3, 2, Some(&mut rms));
        assert_eq!(r, vec![0.0; 3]);
    }
}
