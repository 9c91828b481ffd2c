//! A bounds-checked f32 GEMM over slices, on top of the `gemm` crate (the one candle uses; the
//! `x86-v4` feature in this crate's Cargo.toml turns on its AVX-512 microkernels).
//!
//! Matrices are described by (row stride, column stride) in elements, so transposed operands
//! cost nothing: `Aᵀ` of a row-major (k×m) `a` is `rs = 1, cs = m`.

/// A strided read-only matrix view.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> Mat<'a> {
    /// Row-major (rows × cols) matrix with leading dimension `ld`.
    pub fn rm(data: &'a [f32], ld: usize) -> Self {
        Mat {
            data,
            rs: ld,
            cs: 1,
        }
    }
    /// The transpose of a row-major matrix with leading dimension `ld`.
    pub fn t(data: &'a [f32], ld: usize) -> Self {
        Mat {
            data,
            rs: 1,
            cs: ld,
        }
    }
}

fn check(len: usize, rows: usize, cols: usize, rs: usize, cs: usize, what: &str) {
    if rows == 0 || cols == 0 {
        return;
    }
    let last = (rows - 1) * rs + (cols - 1) * cs;
    assert!(
        last < len,
        "sgemm: {what} ({rows}×{cols}, strides {rs},{cs}) exceeds its buffer of {len}"
    );
}

/// `dst (m×n) = [dst +] a (m×k) · b (k×n)`, single-threaded (callers parallelise over batch
/// chunks: on two vCPUs, two nested pools only fight; reference/candle.md §6.2).
/// `dst` is row-major with leading dimension `ld`.
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ld: usize,
    accumulate: bool,
    a: Mat<'_>,
    b: Mat<'_>,
) {
    sgemm_with(m, n, k, dst, ld, accumulate, a, b, 1)
}

/// Minimum multiply-adds before [`sgemm_par`] splits a GEMM over threads.
const PAR_MACS: usize = 1 << 22;

/// As [`sgemm`], but large products run on rayon's pool (for callers that are not already
/// inside a parallel loop).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_par(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ld: usize,
    accumulate: bool,
    a: Mat<'_>,
    b: Mat<'_>,
) {
    let t = if m * n * k >= PAR_MACS {
        rayon::current_num_threads()
    } else {
        1
    };
    sgemm_with(m, n, k, dst, ld, accumulate, a, b, t)
}

#[allow(clippy::too_many_arguments)]
fn sgemm_with(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ld: usize,
    accumulate: bool,
    a: Mat<'_>,
    b: Mat<'_>,
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    check(dst.len(), m, n, ld, 1, "dst");
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[i * ld..i * ld + n].fill(0.0);
            }
        }
        return;
    }
    check(a.data.len(), m, k, a.rs, a.cs, "lhs");
    check(b.data.len(), k, n, b.rs, b.cs, "rhs");
    // SAFETY: every index the kernel touches, (i·rs + j·cs) for i < rows and j < cols, was
    // checked above to lie inside the corresponding slice; `dst` is borrowed mutably and so
    // cannot alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            ld as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn naive(m: usize, n: usize, k: usize, a: Mat, b: Mat) -> Vec<f32> {
        let mut out = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f64;
                for p in 0..k {
                    s += a.data[i * a.rs + p * a.cs] as f64 * b.data[p * b.rs + j * b.cs] as f64;
                }
                out[i * n + j] = s as f32;
            }
        }
        out
    }

    #[test]
    fn kernels_sgemm_matches_naive_with_transposes_and_accumulation() {
        let mut rng = Rng::new(11);
        for &(m, n, k) in &[(1, 1, 1), (7, 13, 5), (33, 17, 65), (16, 1, 300)] {
            let a = rng.normal_vec(m * k);
            let b = rng.normal_vec(k * n);
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let am = if ta { Mat::t(&a, m) } else { Mat::rm(&a, k) };
                let bm = if tb { Mat::t(&b, k) } else { Mat::rm(&b, n) };
                let want = naive(m, n, k, am, bm);
                let mut got = vec![1.0f32; m * n];
                sgemm(m, n, k, &mut got, n, true, am, bm);
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - 1.0 - w).abs() < 1e-4 * (1.0 + w.abs()), "{g} vs {w}");
                }
                sgemm(m, n, k, &mut got, n, false, am, bm);
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() < 1e-4 * (1.0 + w.abs()), "{g} vs {w}");
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Skinny products (m ≤ SKINNY_M rows, e.g. the RSSM's batch of 16): the packing and dispatch of
// a general GEMM cost more than the arithmetic here (reference/candle.md §6.6: the gemm crate
// spends ~20% of the W2 forward in `imp_fastcall`). These kernels read the weight in place,
// four rows at a time with a 4×64 accumulator tile that stays in registers.

/// Products with at most this many rows take the skinny kernels.
pub const SKINNY_M: usize = 32;
const TILE: usize = 64;

#[inline(always)]
fn skinny_nn_body(m: usize, k: usize, n: usize, x: &[f32], w: &[f32], y: &mut [f32]) {
    assert!(x.len() >= m * k && w.len() >= k * n && y.len() >= m * n);
    let mut i0 = 0;
    while i0 < m {
        let rb = (m - i0).min(4);
        let mut j0 = 0;
        while j0 < n {
            let cw = (n - j0).min(TILE);
            if rb == 4 && cw == TILE {
                let mut acc = [[0.0f32; TILE]; 4];
                for p in 0..k {
                    let wr: &[f32; TILE] = w[p * n + j0..p * n + j0 + TILE].try_into().unwrap();
                    for (r, a) in acc.iter_mut().enumerate() {
                        let xv = x[(i0 + r) * k + p];
                        for (s, &v) in a.iter_mut().zip(wr) {
                            *s += xv * v;
                        }
                    }
                }
                for (r, a) in acc.iter().enumerate() {
                    let yr = &mut y[(i0 + r) * n + j0..(i0 + r) * n + j0 + TILE];
                    for (o, &v) in yr.iter_mut().zip(a) {
                        *o += v;
                    }
                }
            } else {
                for r in 0..rb {
                    let yr = &mut y[(i0 + r) * n + j0..(i0 + r) * n + j0 + cw];
                    for p in 0..k {
                        let xv = x[(i0 + r) * k + p];
                        for (o, &v) in yr.iter_mut().zip(&w[p * n + j0..p * n + j0 + cw]) {
                            *o += xv * v;
                        }
                    }
                }
            }
            j0 += TILE;
        }
        i0 += 4;
    }
}

/// dx (m × k) = g (m × n) · wᵀ with w (k × n).
#[inline(always)]
fn skinny_nt_body(m: usize, k: usize, n: usize, g: &[f32], w: &[f32], dx: &mut [f32]) {
    assert!(g.len() >= m * n && w.len() >= k * n && dx.len() >= m * k);
    const L: usize = 16;
    let full = n / L * L;
    let mut i0 = 0;
    while i0 < m {
        let rb = (m - i0).min(4);
        for p in 0..k {
            let wr = &w[p * n..(p + 1) * n];
            let mut acc = [[0.0f32; L]; 4];
            for c in (0..full).step_by(L) {
                let wc: &[f32; L] = wr[c..c + L].try_into().unwrap();
                for (r, a) in acc.iter_mut().enumerate().take(rb) {
                    let gc = &g[(i0 + r) * n + c..(i0 + r) * n + c + L];
                    for ((s, &u), &v) in a.iter_mut().zip(gc).zip(wc) {
                        *s += u * v;
                    }
                }
            }
            for (r, a) in acc.iter().enumerate().take(rb) {
                let gr = &g[(i0 + r) * n..(i0 + r + 1) * n];
                let tail: f32 = gr[full..].iter().zip(&wr[full..]).map(|(u, v)| u * v).sum();
                dx[(i0 + r) * k + p] = a.iter().sum::<f32>() + tail;
            }
        }
        i0 += 4;
    }
}

/// dw (k × n) = xᵀ (k × m) · g (m × n).
#[inline(always)]
fn skinny_tn_body(m: usize, k: usize, n: usize, x: &[f32], g: &[f32], dw: &mut [f32]) {
    assert!(x.len() >= m * k && g.len() >= m * n && dw.len() >= k * n);
    for p in 0..k {
        let mut j0 = 0;
        while j0 < n {
            let cw = (n - j0).min(TILE);
            let out = &mut dw[p * n + j0..p * n + j0 + cw];
            if cw == TILE {
                let mut acc = [0.0f32; TILE];
                for i in 0..m {
                    let xv = x[i * k + p];
                    let gr: &[f32; TILE] = g[i * n + j0..i * n + j0 + TILE].try_into().unwrap();
                    for (s, &v) in acc.iter_mut().zip(gr) {
                        *s += xv * v;
                    }
                }
                out.copy_from_slice(&acc);
            } else {
                out.fill(0.0);
                for i in 0..m {
                    let xv = x[i * k + p];
                    for (o, &v) in out.iter_mut().zip(&g[i * n + j0..i * n + j0 + cw]) {
                        *o += xv * v;
                    }
                }
            }
            j0 += TILE;
        }
    }
}

crate::kernels::math::dispatch!(
    pub fn skinny_nn(m: usize, k: usize, n: usize, x: &[f32], w: &[f32], y: &mut [f32]) => skinny_nn_body
);
crate::kernels::math::dispatch!(
    pub fn skinny_nt(m: usize, k: usize, n: usize, g: &[f32], w: &[f32], dx: &mut [f32]) => skinny_nt_body
);
crate::kernels::math::dispatch!(
    pub fn skinny_tn(m: usize, k: usize, n: usize, x: &[f32], g: &[f32], dw: &mut [f32]) => skinny_tn_body
);

#[cfg(test)]
mod skinny_tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn kernels_skinny_products_match_sgemm() {
        let mut rng = Rng::new(12);
        for &(m, k, n) in &[
            (1, 1, 1),
            (3, 7, 65),
            (4, 64, 64),
            (5, 33, 130),
            (16, 1030, 200),
        ] {
            let x = rng.normal_vec(m * k);
            let w = rng.normal_vec(k * n);
            let g = rng.normal_vec(m * n);
            let close = |a: &[f32], b: &[f32], what: &str| {
                for (u, v) in a.iter().zip(b) {
                    assert!(
                        (u - v).abs() < 1e-3 * (1.0 + v.abs()),
                        "{what} {m}x{k}x{n}: {u} vs {v}"
                    );
                }
            };
            let mut y = vec![0.5f32; m * n];
            let mut want = vec![0.5f32; m * n];
            skinny_nn(m, k, n, &x, &w, &mut y);
            sgemm(m, n, k, &mut want, n, true, Mat::rm(&x, k), Mat::rm(&w, n));
            close(&y, &want, "nn");
            let mut dx = vec![9.0f32; m * k];
            let mut want = vec![0.0f32; m * k];
            skinny_nt(m, k, n, &g, &w, &mut dx);
            sgemm(m, k, n, &mut want, k, false, Mat::rm(&g, n), Mat::t(&w, n));
            close(&dx, &want, "nt");
            let mut dw = vec![9.0f32; k * n];
            let mut want = vec![0.0f32; k * n];
            skinny_tn(m, k, n, &x, &g, &mut dw);
            sgemm(k, n, m, &mut want, n, false, Mat::t(&x, k), Mat::rm(&g, n));
            close(&dw, &want, "tn");
        }
    }
}
