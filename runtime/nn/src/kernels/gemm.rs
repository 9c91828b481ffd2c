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
