//! A bounds-checked f32 GEMM over slices, on top of the `gemm` crate (the one candle uses; the
//! `x86-v4` feature in this crate's Cargo.toml turns on its AVX-512 microkernels).
//!
//! Matrices are described by (row stride, column stride) in elements, so transposed operands
//! cost nothing: `Aᵀ` of a row-major (k×m) `a` is `rs = 1, cs = m`.
//!
//! Every product takes a [`Precision`]: with `Bf16` both operands are rounded to bfloat16 first
//! (into per-thread buffers that grow once; a [`PackedB`] is rounded when packed) and the sums
//! run in f32 (crate::precision).

use std::cell::RefCell;

use crate::precision::{round_bf16, round_in_place, Precision};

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

thread_local! {
    /// This thread's buffers for bf16-rounded operands (lhs, rhs).
    static ROUNDED: [RefCell<Vec<f32>>; 2] = const { [RefCell::new(Vec::new()), RefCell::new(Vec::new())] };
}

/// Runs `f` on `m` (rows × cols) rounded to bf16, row-major and contiguous, in this thread's
/// buffer `slot` (a fresh one if that buffer is in use: a rayon worker waiting inside a product
/// may run another).
fn rounded<R>(slot: usize, m: Mat<'_>, rows: usize, cols: usize, f: impl FnOnce(&[f32]) -> R) -> R {
    let fill = |buf: &mut Vec<f32>| {
        buf.resize(rows * cols, 0.0);
        for (i, row) in buf.chunks_exact_mut(cols.max(1)).take(rows).enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = round_bf16(m.data[i * m.rs + j * m.cs]);
            }
        }
    };
    ROUNDED.with(|bufs| match bufs[slot].try_borrow_mut() {
        Ok(mut buf) => {
            fill(&mut buf);
            f(&buf[..rows * cols])
        }
        Err(_) => {
            let mut buf = Vec::new();
            fill(&mut buf);
            f(&buf)
        }
    })
}

/// `dst (m×n) = [dst +] a (m×k) · b (k×n)`, single-threaded (callers parallelise over batch
/// chunks: on two vCPUs, two nested pools only fight).
/// `dst` is row-major with leading dimension `ld`.
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    prec: Precision,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ld: usize,
    accumulate: bool,
    a: Mat<'_>,
    b: Mat<'_>,
) {
    sgemm_with(prec, m, n, k, dst, ld, accumulate, a, b, 1)
}

/// Minimum multiply-adds before [`sgemm_par`] splits a GEMM over threads.
pub(super) const PAR_MACS: usize = 1 << 22;

/// As [`sgemm`], but large products run on rayon's pool (for callers that are not already
/// inside a parallel loop).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_par(
    prec: Precision,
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
    sgemm_with(prec, m, n, k, dst, ld, accumulate, a, b, t)
}

#[allow(clippy::too_many_arguments)]
fn sgemm_with(
    prec: Precision,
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
    if prec == Precision::Bf16 {
        return rounded(0, a, m, k, |a| {
            rounded(1, b, k, n, |b| {
                let (a, b) = (Mat::rm(a, k), Mat::rm(b, n));
                sgemm_with(Precision::Fp32, m, n, k, dst, ld, accumulate, a, b, threads)
            })
        });
    }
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

/// `dst (m×n) += a (m×k) · b (k×n)` for row-major `a` and `b` (leading dimensions `lda`, `ldb`),
/// without packing and so without allocating (the `gemm` crate allocates its packing buffers on
/// every call). For products small enough that packing buys little, such as one sample's
/// convolution when acting; larger ones belong to [`sgemm`]. AVX2+FMA register tiles (on
/// AVX-512 machines too: one code path, tested everywhere), each element of `a` broadcast
/// against 8-wide rows of `b`; on CPUs without them it falls back to [`sgemm`].
#[allow(clippy::too_many_arguments)]
pub fn sgemm_unpacked(
    prec: Precision,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ld: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    if prec == Precision::Bf16 {
        check(a.len(), m, k, lda, 1, "lhs");
        check(b.len(), k, n, ldb, 1, "rhs");
        return rounded(0, Mat::rm(a, lda), m, k, |a| {
            rounded(1, Mat::rm(b, ldb), k, n, |b| {
                sgemm_unpacked(Precision::Fp32, m, n, k, dst, ld, a, k, b, n)
            })
        });
    }
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        check(dst.len(), m, n, ld, 1, "dst");
        check(a.len(), m, k, lda, 1, "lhs");
        check(b.len(), k, n, ldb, 1, "rhs");
        // SAFETY: the CPU has AVX2 and FMA; every index the tiles read or write, (i·ld + j)
        // with i < rows and j < cols of its matrix, was checked above (lanes past `n` are
        // masked, and masked lanes are not accessed); `dst` is borrowed mutably and so aliases
        // neither operand.
        unsafe {
            avx2::sgemm(
                m,
                n,
                k,
                dst.as_mut_ptr(),
                ld,
                a.as_ptr(),
                lda,
                b.as_ptr(),
                ldb,
            )
        };
        return;
    }
    sgemm(
        prec,
        m,
        n,
        k,
        dst,
        ld,
        true,
        Mat::rm(a, lda),
        Mat::rm(b, ldb),
    );
}

/// Columns per panel of the AVX2 tiles (two 8-lane vectors).
const PANEL: usize = 16;

/// Rows of `a` per block of [`sgemm_prepacked`]: 192 rows of a 256-deep slice of `a` are
/// 192 KiB, which stay in L2 while every panel of `b` passes over them.
const PACKED_MB: usize = 192;

/// A matrix `b` (k × n, row-major) laid out once for [`sgemm_prepacked`]: column panels of 16
/// (zero-padded), each k rows deep and contiguous, so that any run of `b`'s rows is one slice
/// of every panel and no product copies `b` again. Weights that many products share (a
/// planner's model calls) are packed when they change, not per product as the `gemm` crate
/// (which allocates its packing buffers on every call) or [`sgemm_unpacked`] (which copies
/// its panels into the stack on every call) do.
#[derive(Clone, Debug)]
pub struct PackedB {
    data: Vec<f32>,
    k: usize,
    n: usize,
    /// The products' precision: with bf16, `b` is rounded here and `a` per product.
    prec: Precision,
}

impl PackedB {
    /// `b` packed for products of precision `prec`, or None on CPUs without AVX2 and FMA (whose
    /// products use [`sgemm`]).
    pub fn new(b: &[f32], k: usize, n: usize, prec: Precision) -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            let mut p = PackedB {
                data: vec![0.0; n.div_ceil(PANEL) * PANEL * k],
                k,
                n,
                prec,
            };
            p.pack(b);
            return Some(p);
        }
        let _ = (b, k, n, prec);
        None
    }

    /// Packs a `b` of the same shape again (no allocation).
    pub fn pack(&mut self, b: &[f32]) {
        let (k, n) = (self.k, self.n);
        assert_eq!(
            b.len(),
            k * n,
            "PackedB::pack: {} values for {k} × {n}",
            b.len()
        );
        for (jp, panel) in self.data.chunks_exact_mut(PANEL * k.max(1)).enumerate() {
            let (c0, w) = (jp * PANEL, (n - jp * PANEL).min(PANEL));
            for (row, src) in panel.chunks_exact_mut(PANEL).zip(b.chunks_exact(n)) {
                row[..w].copy_from_slice(&src[c0..c0 + w]);
                row[w..].fill(0.0);
                if self.prec == Precision::Bf16 {
                    round_in_place(&mut row[..w]);
                }
            }
        }
    }
}

/// `dst (m×n) += a (m×kk) · b[row0 .. row0 + kk, ..]` for row-major `a` (leading dimension
/// `lda`) and the packed `b`, allocating nothing: `a` in blocks of 192 rows (`PACKED_MB`), the
/// blocks spread over rayon's pool when the product is large (inside the pool the split
/// allocates nothing; handing work to the pool from outside makes rayon allocate a queue block
/// per 63 jobs).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_prepacked(
    m: usize,
    dst: &mut [f32],
    ld: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    row0: usize,
    kk: usize,
) {
    let n = b.n;
    assert!(
        row0 + kk <= b.k,
        "sgemm_prepacked: rows {row0}..{} of {}",
        row0 + kk,
        b.k
    );
    if m == 0 || n == 0 || kk == 0 {
        return;
    }
    check(dst.len(), m, n, ld, 1, "dst");
    check(a.len(), m, kk, lda, 1, "lhs");
    if b.prec == Precision::Bf16 {
        return rounded(0, Mat::rm(a, lda), m, kk, |a| {
            prepacked_blocks(m, dst, ld, a, kk, b, row0, kk)
        });
    }
    prepacked_blocks(m, dst, ld, a, lda, b, row0, kk)
}

/// [`sgemm_prepacked`] after its checks, `a` already rounded where `b` is bf16.
#[allow(clippy::too_many_arguments)]
fn prepacked_blocks(
    m: usize,
    dst: &mut [f32],
    ld: usize,
    a: &[f32],
    lda: usize,
    b: &PackedB,
    row0: usize,
    kk: usize,
) {
    use rayon::prelude::*;
    let n = b.n;
    let (dst, a) = (&mut dst[..(m - 1) * ld + n], &a[..(m - 1) * lda + kk]);
    let block = |(d, a): (&mut [f32], &[f32])| {
        let rows = d.len().div_ceil(ld);
        // SAFETY: PackedB exists only where AVX2 and FMA do; `d` and `a` hold `rows` rows of
        // n and kk values (checked above, cut at row boundaries), and the packed panels hold
        // b.k ≥ row0 + kk rows each.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx2::sgemm_packed(
                rows,
                n,
                kk,
                d.as_mut_ptr(),
                ld,
                a.as_ptr(),
                lda,
                &b.data,
                b.k,
                row0,
            )
        };
    };
    let threads = rayon::current_num_threads();
    let par = threads > 1 && m * n * kk >= PAR_MACS;
    let rows = if par {
        PACKED_MB.min(m.div_ceil(threads))
    } else {
        PACKED_MB
    };
    if par && rows < m {
        let blocks = dst.par_chunks_mut(rows * ld).zip(a.par_chunks(rows * lda));
        blocks.for_each(block);
    } else {
        dst.chunks_mut(rows * ld)
            .zip(a.chunks(rows * lda))
            .for_each(block);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// Columns of `b` per panel (two vectors) and rows per panel (16 KiB).
    const NC: usize = super::PANEL;
    const KC: usize = 256;

    /// One tile: `dst[..MR, ..8·NV] += a[..MR, ..k] · panel[..k, ..8·NV]`, the panel's rows
    /// `NC` apart; with `MASKED`, only the lanes set in `last` of each row's last vector are
    /// stored.
    ///
    /// # Safety
    /// AVX2 and FMA; `dst` and `a` cover the tile's rows (and `dst` its unmasked lanes);
    /// `panel` holds k rows of NC values.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const MR: usize, const NV: usize, const MASKED: bool>(
        k: usize,
        dst: *mut f32,
        ld: usize,
        a: *const f32,
        lda: usize,
        panel: *const f32,
        last: __m256i,
    ) {
        let mut acc = [[_mm256_setzero_ps(); NV]; MR];
        for p in 0..k {
            let mut bv = [_mm256_setzero_ps(); NV];
            for (v, x) in bv.iter_mut().enumerate() {
                // SAFETY: row p < k of the panel, 8·v + 8 ≤ NC.
                *x = unsafe { _mm256_loadu_ps(panel.add(p * NC + 8 * v)) };
            }
            for (r, accs) in acc.iter_mut().enumerate() {
                // SAFETY: within the tile's rows of `a`, as the caller promised.
                let av = _mm256_set1_ps(unsafe { *a.add(r * lda + p) });
                for (x, &bx) in accs.iter_mut().zip(&bv) {
                    *x = _mm256_fmadd_ps(av, bx, *x);
                }
            }
        }
        for (r, accs) in acc.iter().enumerate() {
            for (v, &x) in accs.iter().enumerate() {
                // SAFETY: within the tile, as the caller promised.
                unsafe {
                    let ptr = dst.add(r * ld + 8 * v);
                    if MASKED && v + 1 == NV {
                        let old = _mm256_maskload_ps(ptr, last);
                        _mm256_maskstore_ps(ptr, last, _mm256_add_ps(old, x));
                    } else {
                        _mm256_storeu_ps(ptr, _mm256_add_ps(_mm256_loadu_ps(ptr), x));
                    }
                }
            }
        }
    }

    /// `dst[..m, ..w] += a[..m, ..kc] · panel[..kc, ..w]` for one panel (kc rows of NC values,
    /// zero past w ≤ NC), in tiles of 6 rows × 16 columns or 8 × 8: at most 12 accumulators, the
    /// panel's vectors and one broadcast in the 16 registers with one to spare (4 × 24 spills an
    /// accumulator every iteration), and at least 8 accumulators in flight where the rows allow
    /// (an FMA's latency is 4–5 cycles, with 2 issued per cycle).
    ///
    /// # Safety
    /// AVX2 and FMA; `dst` and `a` cover (m×w, ld) and (m×kc, lda); `panel` holds kc × NC values.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel_tiles(
        m: usize,
        w: usize,
        kc: usize,
        dst: *mut f32,
        ld: usize,
        a: *const f32,
        lda: usize,
        panel: *const f32,
    ) {
        let nv = w.div_ceil(8);
        let tail = (w - 8 * (nv - 1)) as i32;
        let last = _mm256_cmpgt_epi32(
            _mm256_set1_epi32(tail),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        );
        let rows = [8, 6][nv - 1];
        let mut i = 0;
        while i < m {
            let mr = (m - i).min(rows);
            // SAFETY: the tile's rows i..i + mr lie within the matrices.
            let (d, aa) = unsafe { (dst.add(i * ld), a.add(i * lda)) };
            macro_rules! arms {
                ($(($r:literal, $v:literal)),*) => {
                    match (mr, nv, tail < 8) {
                        $(($r, $v, false) => unsafe { tile::<$r, $v, false>(kc, d, ld, aa, lda, panel, last) },
                          ($r, $v, true) => unsafe { tile::<$r, $v, true>(kc, d, ld, aa, lda, panel, last) },)*
                        _ => unreachable!("tile {mr}×{nv}"),
                    }
                };
            }
            arms!(
                (1, 1),
                (2, 1),
                (3, 1),
                (4, 1),
                (5, 1),
                (6, 1),
                (7, 1),
                (8, 1),
                (1, 2),
                (2, 2),
                (3, 2),
                (4, 2),
                (5, 2),
                (6, 2)
            );
            i += mr;
        }
    }

    /// `b` is copied panel by panel (`KC` rows × `NC` columns, zero-padded) into a stack
    /// buffer, so that the tiles stream it from L1 whatever `ldb` is.
    ///
    /// # Safety
    /// AVX2 and FMA; `dst`, `a` and `b` cover (m×n, ld), (m×k, lda) and (k×n, ldb).
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn sgemm(
        m: usize,
        n: usize,
        k: usize,
        dst: *mut f32,
        ld: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
    ) {
        let mut panel = [0.0f32; NC * KC];
        for j in (0..n).step_by(NC) {
            let w = (n - j).min(NC);
            for p0 in (0..k).step_by(KC) {
                let kc = (k - p0).min(KC);
                for (p, prow) in panel.chunks_exact_mut(NC).take(kc).enumerate() {
                    // SAFETY: row p0 + p < k of `b`, columns j..j + w ≤ n.
                    let src = unsafe { std::slice::from_raw_parts(b.add((p0 + p) * ldb + j), w) };
                    prow[..w].copy_from_slice(src);
                    prow[w..].fill(0.0);
                }
                // SAFETY: columns j..j + w and depth p0..p0 + kc lie within the matrices.
                unsafe {
                    let (d, aa) = (dst.add(j), a.add(p0));
                    panel_tiles(m, w, kc, d, ld, aa, lda, panel.as_ptr())
                };
            }
        }
    }

    /// As [`sgemm`] with `b` read from its packed panels (`packed`: panels of `k_total` rows of
    /// NC values), rows row0..row0 + k of it; nothing is copied.
    ///
    /// # Safety
    /// AVX2 and FMA; `dst` and `a` cover (m×n, ld) and (m×k, lda); `packed` holds
    /// ceil(n / NC) panels of `k_total` ≥ row0 + k rows.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn sgemm_packed(
        m: usize,
        n: usize,
        k: usize,
        dst: *mut f32,
        ld: usize,
        a: *const f32,
        lda: usize,
        packed: &[f32],
        k_total: usize,
        row0: usize,
    ) {
        for (jp, j) in (0..n).step_by(NC).enumerate() {
            let w = (n - j).min(NC);
            for p0 in (0..k).step_by(KC) {
                let kc = (k - p0).min(KC);
                let panel = &packed[(jp * k_total + row0 + p0) * NC..][..kc * NC];
                // SAFETY: columns j..j + w and depth p0..p0 + kc lie within the matrices.
                unsafe {
                    let (d, aa) = (dst.add(j), a.add(p0));
                    panel_tiles(m, w, kc, d, ld, aa, lda, panel.as_ptr())
                };
            }
        }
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
    fn kernels_sgemm_unpacked_matches_naive_on_every_tile_shape() {
        let mut rng = Rng::new(12);
        // Rows and columns cover every tile (1–8 rows, 1–4 vectors, masked tails) and the
        // convolution shapes of the presets (16×961×48 ... 128×4×1024).
        for &(m, n, k) in &[
            (1, 1, 1),
            (3, 5, 7),
            (9, 17, 3),
            (13, 63, 10),
            (5, 64, 2),
            (16, 961, 48),
            (32, 196, 256),
            (64, 36, 512),
            (128, 4, 1024),
            (11, 130, 33),
        ] {
            let (lda, ldb, ld) = (k + 3, n + 5, n + 2);
            let a = rng.normal_vec(m * lda);
            let b = rng.normal_vec(k * ldb);
            let want = naive(m, n, k, Mat::rm(&a, lda), Mat::rm(&b, ldb));
            let mut got = vec![0.5f32; m * ld];
            sgemm_unpacked(Precision::Fp32, m, n, k, &mut got, ld, &a, lda, &b, ldb);
            for i in 0..m {
                for j in 0..ld {
                    let g = got[i * ld + j];
                    if j < n {
                        let w = want[i * n + j];
                        let tol = 1e-5 * (k as f32).sqrt() * (1.0 + w.abs());
                        assert!(
                            (g - 0.5 - w).abs() < tol,
                            "{m}×{n}×{k} at ({i},{j}): {g} vs {w}"
                        );
                    } else {
                        assert_eq!(g, 0.5, "{m}×{n}×{k}: column {j} past n was written");
                    }
                }
            }
        }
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
                sgemm(Precision::Fp32, m, n, k, &mut got, n, true, am, bm);
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - 1.0 - w).abs() < 1e-4 * (1.0 + w.abs()), "{g} vs {w}");
                }
                sgemm(Precision::Fp32, m, n, k, &mut got, n, false, am, bm);
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() < 1e-4 * (1.0 + w.abs()), "{g} vs {w}");
                }
            }
        }
    }

    #[test]
    fn kernels_sgemm_prepacked_matches_naive_across_blocks_rows_and_threads() {
        let mut rng = Rng::new(13);
        // Row counts below, at and past a block (192), a product past PAR_MACS (split over the
        // pool), a run of b's rows from an offset, padded leading dimensions and the last row's
        // slice cut short; then b packed again in place.
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for &(m, n, k, row0, kk) in &[
                (5, 9, 4, 0, 4),
                (192, 17, 33, 5, 20),
                (400, 100, 130, 0, 130),
                (537, 40, 300, 44, 256),
            ] {
                let Some(mut packed) = PackedB::new(&vec![0.0; k * n], k, n, Precision::Fp32)
                else {
                    return; // no AVX2/FMA: products use sgemm
                };
                let b = rng.normal_vec(k * n);
                packed.pack(&b);
                let (lda, ld) = (kk + 1, n + 3);
                let a = rng.normal_vec((m - 1) * lda + kk);
                let rows = &b[row0 * n..(row0 + kk) * n];
                let want = naive(m, n, kk, Mat::rm(&a, lda), Mat::rm(rows, n));
                let mut got = vec![0.5f32; (m - 1) * ld + n];
                pool.install(|| sgemm_prepacked(m, &mut got, ld, &a, lda, &packed, row0, kk));
                for i in 0..m {
                    for j in 0..n {
                        let (g, w) = (got[i * ld + j], want[i * n + j]);
                        let tol = 1e-5 * (kk as f32).sqrt() * (1.0 + w.abs());
                        assert!(
                            (g - 0.5 - w).abs() < tol,
                            "{m}×{n}×{kk} [{i},{j}]: {g} vs {w}"
                        );
                    }
                    for j in n..ld.min(got.len() - i * ld) {
                        assert_eq!(got[i * ld + j], 0.5, "padding written");
                    }
                }
            }
        }
    }

    /// Each bf16 entry point computes the product of the rounded operands (what AMX's
    /// `tdpbf16ps` computes): against a float64 product of those operands within f32
    /// accumulation error, and off the f32 product by bf16's rounding (relative ~2^-9 per
    /// operand, summed over k in quadrature).
    #[test]
    fn kernels_bf16_products_are_products_of_rounded_operands() {
        let mut rng = Rng::new(14);
        let (m, n, k) = (37, 45, 300);
        let a = rng.normal_vec(m * k);
        let b = rng.normal_vec(k * n);
        let ra: Vec<f32> = a.iter().map(|&v| round_bf16(v)).collect();
        let rb: Vec<f32> = b.iter().map(|&v| round_bf16(v)).collect();
        let want = naive(m, n, k, Mat::rm(&ra, k), Mat::rm(&rb, n));
        let exact = naive(m, n, k, Mat::rm(&a, k), Mat::rm(&b, n));
        let mut outs = Vec::new();
        let (bf, am, bm) = (Precision::Bf16, Mat::rm(&a, k), Mat::rm(&b, n));
        let mut got = vec![0.0f32; m * n];
        sgemm(bf, m, n, k, &mut got, n, false, am, bm);
        outs.push(("sgemm", got));
        // Transposed views round the same elements.
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let mut got = vec![0.0f32; m * n];
        sgemm_par(bf, m, n, k, &mut got, n, false, Mat::t(&at, m), bm);
        outs.push(("sgemm_par, transposed lhs", got));
        let mut got = vec![0.0f32; m * n];
        sgemm_unpacked(Precision::Bf16, m, n, k, &mut got, n, &a, k, &b, n);
        outs.push(("sgemm_unpacked", got));
        if let Some(p) = PackedB::new(&b, k, n, Precision::Bf16) {
            let mut got = vec![0.0f32; m * n];
            sgemm_prepacked(m, &mut got, n, &a, k, &p, 0, k);
            outs.push(("sgemm_prepacked", got));
        }
        let scale = (k as f32).sqrt();
        for (what, got) in outs {
            let (mut d_rounded, mut d_exact) = (0.0f32, 0.0f32);
            for ((g, w), e) in got.iter().zip(&want).zip(&exact) {
                d_rounded = d_rounded.max((g - w).abs());
                d_exact = d_exact.max((g - e).abs());
            }
            assert!(
                d_rounded < 1e-5 * scale,
                "{what}: {d_rounded} from the rounded product"
            );
            assert!(
                d_exact > 1e-3 && d_exact < 0.05 * scale,
                "{what}: {d_exact} from the f32 product (bf16 rounding expected)"
            );
        }
    }
}
