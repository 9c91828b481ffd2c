//! Fast CPU kernels as candle custom ops.
//!
//! Stock candle 0.11 runs `conv_transpose2d` (and with it every conv input gradient) as a
//! direct loop, computes gradients for inputs that need none, and runs elementwise ops as
//! scalar closures with one allocation each (BENCHMARKS.md, "Workloads W1–W4"). The ops here
//! replace the hot ones behind the small functions of [`crate::layers`]:
//!
//! - [`conv::conv2d`], [`conv::conv_transpose2d`]: im2col / col2im + GEMM (the `gemm` crate
//!   with AVX-512 microkernels), bias fused, no input gradient for untracked inputs;
//! - [`elu::elu`] and [`elu::bias_elu`]: vectorised ELU (and bias + ELU), forward and backward
//!   in one pass each;
//! - [`linear::linear2d`]: `x @ w (+ b)` whose backward skips the gradients of frozen weights
//!   and untracked inputs (candle's matmul backward always computes both);
//! - [`rnn::layer_norm`] and [`rnn::gru_gates`]: DreamerV2's LN-GRU cell as two fused ops;
//! - [`cat::onehot_st`], [`cat::onehot_sample`], [`cat::categorical_kl`]: the 32×32 latents'
//!   straight-through Gumbel-max sample and KL, one op each;
//! - [`plan::MppiLoop`]: a no-autograd MPPI planning loop on preallocated buffers, with the
//!   one-hot latents kept as indices (sparse Linears);
//! - [`act::ActNet`]: the acting step (encoder, posterior update, actor) the same way;
//! - [`imagine::ImagineNet`]: the model calls of a planner plugin (`evaluate`,
//!   `policy_rollout`) the same way.
//!
//! Every op is tested against candle's own ops on random shapes, forward and backward.
//!
//! [`tune_allocator`] is a process-wide glibc malloc setting that removes the page-fault cost of
//! candle's per-op allocations; the runtime should call it once at start-up.
//!
//! The kernels are on by default. [`set_enabled`]`(false)` (or `REVERIE_KERNELS=0` in the
//! environment, read once) routes the layer functions back to candle's reference ops, which
//! the benchmarks and the fixture tests use to compare the two paths.

pub mod act;
pub mod cat;
pub mod conv;
pub mod elu;
pub mod gemm;
pub mod imagine;
pub mod linear;
pub mod math;
pub mod plan;
pub mod rnn;

use std::sync::atomic::{AtomicU8, Ordering};

use candle_core::{bail, CpuStorage, DType, Device, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

pub use cat::{categorical_kl, onehot_sample, onehot_st};
pub use conv::{conv2d, conv_transpose2d};
pub use elu::{bias_elu, elu};
pub use linear::{linear2d, linear_cat2d, ScanGrads};
pub use rnn::{gru_gates, layer_norm};

// 0 = unread, 1 = off, 2 = on.
static ENABLED: AtomicU8 = AtomicU8::new(0);

/// Whether the layer functions use these kernels (default: yes, unless `REVERIE_KERNELS=0`).
pub fn enabled() -> bool {
    match ENABLED.load(Ordering::Relaxed) {
        0 => {
            let on = std::env::var("REVERIE_KERNELS").map_or(true, |v| v != "0");
            ENABLED.store(if on { 2 } else { 1 }, Ordering::Relaxed);
            on
        }
        v => v == 2,
    }
}

static SPARSE: AtomicU8 = AtomicU8::new(0);

/// Whether the Linear op takes its sparse path for mostly-zero inputs (default: yes, unless
/// `REVERIE_SPARSE=0`); for measuring what the sparse path buys.
pub fn sparse_enabled() -> bool {
    match SPARSE.load(Ordering::Relaxed) {
        0 => {
            let on = std::env::var("REVERIE_SPARSE").map_or(true, |v| v != "0");
            SPARSE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
            on
        }
        v => v == 2,
    }
}

/// Switches the Linear op's sparse path on or off.
pub fn set_sparse(on: bool) {
    SPARSE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
}

/// Switches the layer functions between these kernels and candle's reference ops.
pub fn set_enabled(on: bool) {
    ENABLED.store(if on { 2 } else { 1 }, Ordering::Relaxed);
}

/// Keeps freed memory in the process instead of returning it to the kernel after every op.
///
/// candle allocates a fresh buffer for every op result and gradient; with glibc's defaults
/// every buffer above 32 MiB (and, dynamically, many smaller ones) is a fresh `mmap`, so each
/// op pays page faults, page zeroing and `munmap` (perf on a W1 conv layer step: ~30% of the
/// samples in the kernel's fault path). This sets `M_MMAP_MAX = 0` (all allocations from the
/// heap), `M_TRIM_THRESHOLD` = 2 GiB and `M_TOP_PAD` = 256 MiB, so freed blocks are reused
/// without faults, and `M_ARENA_MAX = 1`: glibc gives each further thread an arena of its own,
/// mmap'd heaps that these settings do not keep resident, so a training loop on a rayon worker
/// (`reverie train`) would fault again (BENCHMARKS "The training loop on a worker"). The
/// process keeps its peak heap resident. Call once at start-up, before other threads exist; a
/// no-op outside Linux/glibc. Returns whether the settings were applied.
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_TOP_PAD: i32 = -2;
        const M_MMAP_MAX: i32 = -4;
        const M_ARENA_MAX: i32 = -8;
        // SAFETY: mallopt only changes glibc malloc tunables; it is thread-safe.
        unsafe {
            mallopt(M_MMAP_MAX, 0) == 1
                && mallopt(M_TRIM_THRESHOLD, i32::MAX) == 1
                && mallopt(M_TOP_PAD, 256 << 20) == 1
                && mallopt(M_ARENA_MAX, 1) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Gives candle's own thread pool no workers when the kernels are on, unless the caller set
/// `CANDLE_NUM_THREADS`. Returns whether it did.
///
/// With the kernels on, that pool (`CANDLE_NUM_THREADS` − 1 workers, default rayon's count) runs
/// only candle's elementwise binary ops above 64k elements (the gradient sums of backward,
/// mostly), and its workers spin ~25k turns after each op before sleeping, on the cores that
/// rayon's GEMM workers need (BENCHMARKS "Threads": the actor-critic update 9% faster at two
/// threads without them). candle reads the variable at its first such op, so call this at the
/// start of `main`, before any other thread exists; a library host sets the variable itself.
pub fn single_candle_pool() -> bool {
    if !enabled() || std::env::var_os("CANDLE_NUM_THREADS").is_some() {
        return false;
    }
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    true
}

/// Row-wise passes over fewer elements than this run on the calling thread.
const PAR_MIN: usize = 1 << 16;
/// About this many elements per parallel task, in whole rows.
const PAR_CHUNK: usize = 1 << 14;

/// Rows per block of a row-wise pass over `len` elements in rows of `width`, or None when the
/// pass is too small to be worth splitting. The blocks depend on the shape only, not on the
/// thread count, so a sum over them gives the same bits on any number of threads.
fn row_chunk(len: usize, width: usize) -> Option<usize> {
    (len >= PAR_MIN && width > 0).then(|| PAR_CHUNK.div_ceil(width))
}

/// Whether row blocks go to rayon's pool: not when it has one thread, where a caller outside the
/// pool (a host's thread, the step API) would hand every pass to that one worker and wait, and a
/// caller on the worker (`reverie train`) would split for nothing.
fn par_blocks() -> bool {
    rayon::current_num_threads() > 1
}

/// [`row_chunk`] for a pass whose rows are independent (its bits do not depend on the blocks):
/// None also when the blocks would not run in parallel, so the pass runs in one piece.
fn par_row_chunk(len: usize, width: usize) -> Option<usize> {
    row_chunk(len, width).filter(|_| par_blocks())
}

/// `f(out, a, b)` over the same rows of three buffers of row width `width`: in row blocks in
/// parallel (see [`par_row_chunk`]) when large, else at once.
fn zip_rows(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    width: usize,
    f: impl Fn(&mut [f32], &[f32], &[f32]) + Sync,
) {
    match par_row_chunk(out.len(), width) {
        None => f(out, a, b),
        Some(rows) => {
            let c = rows * width;
            out.par_chunks_mut(c)
                .zip(a.par_chunks(c).zip(b.par_chunks(c)))
                .for_each(|(o, (a, b))| f(o, a, b))
        }
    }
}

/// Column sums of `x` (rows of `n`): row blocks in parallel, their partial sums added in block
/// order.
fn col_sums(x: &[f32], n: usize) -> Vec<f32> {
    let sum_rows = |x: &[f32]| {
        let mut s = vec![0.0f32; n];
        for r in x.chunks_exact(n) {
            for (a, &c) in s.iter_mut().zip(r) {
                *a += c;
            }
        }
        s
    };
    match row_chunk(x.len(), n) {
        None => sum_rows(x),
        Some(rows) => {
            let parts: Vec<f32> = if par_blocks() {
                x.par_chunks(rows * n).flat_map_iter(sum_rows).collect()
            } else {
                x.chunks(rows * n).flat_map(sum_rows).collect()
            };
            sum_rows(&parts)
        }
    }
}

/// Whether a tensor can go through the kernels (f32 on the CPU).
pub fn applies(t: &Tensor) -> bool {
    enabled() && t.dtype() == DType::F32 && matches!(t.device(), Device::Cpu)
}

/// The f32 data of a contiguous CPU storage.
fn cpu_slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("reverie kernels need contiguous inputs");
    };
    Ok(&s.as_slice::<f32>()?[a..b])
}

/// Runs `f` on the f32 data of `t` (made contiguous first; no copy when it already is).
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        Storage::Cpu(cs) => Ok(f(cpu_slice(cs, l)?)),
        _ => bail!("reverie kernels run on the CPU only"),
    }
}

/// A new untracked tensor from host data, on `like`'s device.
fn from_vec(v: Vec<f32>, dims: &[usize], like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, dims, like.device())
}

#[cfg(test)]
pub(crate) mod test_util {
    use candle_core::{Result, Tensor, Var};

    /// ‖a − b‖ / ‖b‖ ≤ tol (absolute when b = 0), with a readable message.
    pub fn assert_close(what: &str, a: &Tensor, b: &Tensor, tol: f32) -> Result<()> {
        assert_eq!(a.dims(), b.dims(), "{what}: shape");
        let d = (a - b)?.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt();
        let n = b.sqr()?.sum_all()?.to_scalar::<f32>()?.sqrt();
        let e = if n > 0.0 { d / n } else { d };
        assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:e}");
        Ok(())
    }

    /// Gradients of `loss.sum_all()` for each var (panics if one is missing).
    pub fn grads_of(loss: &Tensor, vars: &[&Var]) -> Result<Vec<Tensor>> {
        let g = loss.sum_all()?.backward()?;
        Ok(vars
            .iter()
            .map(|v| g.get(v.as_tensor()).expect("missing gradient").clone())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Result, Var};

    use super::test_util::grads_of;
    use crate::precision::Precision;
    use crate::rng::Rng;

    /// The row-wise ops split large inputs into blocks that depend on the shape only: forward
    /// and backward give the same bits on one thread and on three.
    #[test]
    fn kernels_row_blocks_give_the_same_bits_on_any_number_of_threads() -> Result<()> {
        let dev = Device::Cpu;
        let (m, k, n) = (400, 1030, 192);
        let mut rng = Rng::new(70);
        let keep = rng.uniform_tensor((m, k), 0.0, 1.0, &dev)?.lt(0.03f32)?;
        let x = rng.normal_tensor((m, k), &dev)?;
        let x = Var::from_tensor(&keep.where_cond(&x, &x.zeros_like()?)?)?;
        let w = Var::from_tensor(&(rng.normal_tensor((k, 3 * n), &dev)? * 0.1)?)?;
        let b = Var::from_tensor(&rng.normal_tensor(3 * n, &dev)?)?;
        let (g, beta) = (
            Var::from_tensor(&rng.normal_tensor(3 * n, &dev)?)?,
            Var::from_tensor(&rng.normal_tensor(3 * n, &dev)?)?,
        );
        let h = Var::from_tensor(&rng.normal_tensor((m, n), &dev)?)?;
        let u = rng.uniform_tensor((m, n), 0.0, 1.0, &dev)?;
        let r = rng.normal_tensor((m, n), &dev)?;
        let run = || -> Result<Vec<Vec<f32>>> {
            let parts = super::linear2d(Precision::Fp32, &x, &w, Some(&b))?;
            let normed = super::layer_norm(&super::bias_elu(&parts, &b)?, &g, &beta, 1e-3)?;
            let next = super::gru_gates(&normed, &h, -1.0)?;
            let logits = next.reshape((m, n / 32, 32))?;
            let sample = super::onehot_st(&logits, &u.reshape((m, n / 32, 32))?)?;
            let y = (next + sample.reshape((m, n))?)?;
            let mut out = vec![y.flatten_all()?.to_vec1::<f32>()?];
            for t in grads_of(&(y * &r)?, &[&x, &w, &b, &g, &beta, &h])? {
                out.push(t.flatten_all()?.to_vec1::<f32>()?);
            }
            Ok(out)
        };
        let on = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(run)
        };
        let (one, three) = (on(1)?, on(3)?);
        for (i, (a, c)) in one.iter().zip(&three).enumerate() {
            let same = a.iter().zip(c).all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "output {i} differs between 1 and 3 threads");
        }
        Ok(())
    }
}
