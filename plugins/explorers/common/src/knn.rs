//! Exact k smallest Euclidean distances of every point to all points (itself included), by blocked
//! GEMM: `‖x − y‖² = ‖x‖² + ‖y‖² − 2 x·y` on tiles of rows × columns, a running top-k per row, and
//! an exact recomputation of the k chosen distances at the end.
//!
//! - The points are centred first (distances do not change), which keeps `‖x‖²` small and the
//!   GEMM identity's cancellation error with it.
//! - The tile pass only *selects* neighbours (on squared distances, clamped at 0); the distances
//!   returned are recomputed directly as `sqrt(Σ (x − y)²)` in f64 for the k chosen indices, so a
//!   point's distance to itself is exactly 0 and every returned distance is exact. Where the
//!   tile pass's rounding swaps near-ties at the k-th place, the returned list differs from the
//!   brute-force one only by distances equal to within that rounding.
//! - Row blocks run in parallel on rayon's pool (`RAYON_NUM_THREADS`); each block's GEMMs are
//!   single-threaded (`reverie_nn::kernels::gemm::sgemm`), so the pools do not nest.

use rayon::prelude::*;
use reverie_nn::kernels::gemm::{sgemm, Mat};
use reverie_nn::Precision;

/// Rows per parallel block.
pub const ROW_BLOCK: usize = 256;
/// Columns per GEMM tile.
pub const COL_BLOCK: usize = 2048;

/// The `k` smallest distances of each of the `n` points (`x` row-major `[n, d]`) to all points,
/// ascending, as `[n, k]`. Requires `1 ≤ k ≤ n`.
pub fn knn_distances(x: &[f32], n: usize, d: usize, k: usize) -> Vec<f32> {
    knn_distances_blocked(x, n, d, k, ROW_BLOCK, COL_BLOCK)
}

/// [`knn_distances`] with explicit block sizes (tests exercise ragged edges with small ones).
pub fn knn_distances_blocked(
    x: &[f32],
    n: usize,
    d: usize,
    k: usize,
    row_block: usize,
    col_block: usize,
) -> Vec<f32> {
    assert!(k >= 1 && k <= n, "knn: k = {k} must be in 1..={n}");
    assert_eq!(x.len(), n * d, "knn: x is not [n, d]");
    let (rb, cb) = (row_block.max(1), col_block.max(1));
    // Centre the points.
    let mut mean = vec![0f64; d];
    for row in x.chunks_exact(d) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += v as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let xc: Vec<f32> = x
        .chunks_exact(d)
        .flat_map(|row| row.iter().zip(&mean).map(|(&v, &m)| (v as f64 - m) as f32))
        .collect();
    let sq: Vec<f32> = xc
        .chunks_exact(d)
        .map(|r| r.iter().map(|&v| v as f64 * v as f64).sum::<f64>() as f32)
        .collect();

    let mut out = vec![0f32; n * k];
    out.par_chunks_mut(rb * k)
        .enumerate()
        .for_each(|(bi, out_block)| {
            let r0 = bi * rb;
            let rows = out_block.len() / k;
            let xr = &xc[r0 * d..(r0 + rows) * d];
            // Per row: k (squared distance, index) pairs, ascending.
            let mut best = vec![(f32::INFINITY, usize::MAX); rows * k];
            let mut tile = vec![0f32; rows * cb];
            let mut c0 = 0;
            while c0 < n {
                let cols = cb.min(n - c0);
                let xcol = &xc[c0 * d..(c0 + cols) * d];
                // tile[i, j] = x_i · x_j for the rows and this column block.
                sgemm(
                    Precision::Fp32,
                    rows,
                    cols,
                    d,
                    &mut tile,
                    cols,
                    false,
                    Mat::rm(xr, d),
                    Mat::t(xcol, d),
                );
                for i in 0..rows {
                    let b = &mut best[i * k..(i + 1) * k];
                    let sqi = sq[r0 + i];
                    let mut thr = b[k - 1].0;
                    let g = &tile[i * cols..(i + 1) * cols];
                    for (j, (&gij, &sqj)) in g.iter().zip(&sq[c0..c0 + cols]).enumerate() {
                        let d2 = (sqi + sqj - 2.0 * gij).max(0.0);
                        if d2 < thr {
                            insert(b, d2, c0 + j);
                            thr = b[k - 1].0;
                        }
                    }
                }
                c0 += cols;
            }
            // Exact distances of the chosen neighbours, ascending.
            for i in 0..rows {
                let xi = &x[(r0 + i) * d..(r0 + i + 1) * d];
                let mut exact: Vec<f64> = best[i * k..(i + 1) * k]
                    .iter()
                    .map(|&(_, j)| {
                        if j == r0 + i {
                            return 0.0;
                        }
                        let xj = &x[j * d..(j + 1) * d];
                        xi.iter()
                            .zip(xj)
                            .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .collect();
                exact.sort_by(|a, b| a.total_cmp(b));
                for (o, e) in out_block[i * k..(i + 1) * k].iter_mut().zip(exact) {
                    *o = e as f32;
                }
            }
        });
    out
}

/// Inserts (d2, j) into the ascending list `b`, dropping its last entry.
#[inline]
fn insert(b: &mut [(f32, usize)], d2: f32, j: usize) {
    let mut p = b.len() - 1;
    while p > 0 && b[p - 1].0 > d2 {
        b[p] = b[p - 1];
        p -= 1;
    }
    b[p] = (d2, j);
}

/// The k smallest distances of each point by direct computation of all n² distances in f64
/// (the reference for tests and the benchmark), for the query rows `rows`.
pub fn knn_brute_force(
    x: &[f32],
    n: usize,
    d: usize,
    k: usize,
    rows: std::ops::Range<usize>,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows.len() * k);
    let mut all = vec![0f64; n];
    for i in rows {
        let xi = &x[i * d..(i + 1) * d];
        for (j, a) in all.iter_mut().enumerate() {
            let xj = &x[j * d..(j + 1) * d];
            *a = xi
                .iter()
                .zip(xj)
                .map(|(&p, &q)| (p as f64 - q as f64).powi(2))
                .sum::<f64>()
                .sqrt();
        }
        all.select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
        let mut top = all[..k].to_vec();
        top.sort_by(|a, b| a.total_cmp(b));
        out.extend(top.iter().map(|&v| v as f32));
    }
    out
}
