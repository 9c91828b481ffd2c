//! `x @ w (+ b)` with w stored (in, out), as one candle op whose backward computes only the
//! gradients that are needed.
//!
//! candle's `Matmul` backward always computes both products, so frozen weights (the world model
//! and critic inside the actor's imagination loss) and untracked inputs still pay for a full
//! GEMM each; a bias added with `broadcast_add` costs another op and a reduction node. Here:
//! dx = gy·wᵀ only if x tracks a graph, dw = xᵀ·gy only if w does, db = column sums of gy.
//! Mostly-zero inputs (the one-hot latents: 32 of 1024 entries are 1) take a sparse path in the
//! forward and in dw: a sum of the weight rows of the nonzeros. In a recurrent scan,
//! [`ScanGrads`] defers dw and db of all steps to one GEMM at the end of the backward pass.
//! Every product, forward and backward, runs at the op's [`Precision`] (bf16: both operands
//! rounded, the sparse path's weight rows too).

use std::sync::{Arc, Mutex};

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gemm::{sgemm_par, Mat};
use super::math::dispatch;
use super::{col_sums, cpu_slice, from_vec, par_row_chunk, with_f32};
use crate::precision::{round_bf16, Precision};

fn dims(x: &[usize], w: &[usize]) -> Result<(usize, usize, usize)> {
    match (x, w) {
        (&[m, k], &[k2, n]) if k == k2 => Ok((m, k, n)),
        _ => bail!("reverie linear: x {x:?} and w {w:?} must be (m, k) and (k, n)"),
    }
}

/// Inputs with at most 1/SPARSE_FRACTION nonzeros take the sparse path: [stoch, action] (38 of
/// 1030, 3.7%) does; the features [stoch, deter] (232 of 1224, 19%) do not: with 1/4, perf on
/// the W3 step put the scattered row sums and the scan at 28% of the time, more than the GEMM
/// they replaced (the planner splits the one-hot and dense column blocks instead).
const SPARSE_FRACTION: usize = 16;

/// Whether x (m × k) takes the sparse path. The RSSM's input [stoch, action] is 32 ones in
/// 1030 columns: a Linear over it is a sum of 32 weight rows (plus 6 for the action), not a
/// 1030-wide product.
fn is_sparse(x: &[f32], m: usize, k: usize) -> bool {
    if k < 64 || !super::sparse_enabled() {
        return false;
    }
    let budget = m * k / SPARSE_FRACTION;
    // A loop that vectorises: most inputs are dense and are turned down after a few rows.
    let mut nonzeros = 0;
    for row in x.chunks_exact(k) {
        let mut c = 0;
        count_nonzero(row, &mut c);
        nonzeros += c;
        if nonzeros > budget {
            return false;
        }
    }
    true
}

/// The nonzeros of x (rows of k) row by row, as (row start offsets, column indices).
fn nonzeros(x: &[f32], k: usize) -> (Vec<usize>, Vec<u32>) {
    let mut starts = Vec::with_capacity(x.len() / k + 1);
    // A sparse x has at most this many (`is_sparse`).
    let mut cols = Vec::with_capacity(x.len() / SPARSE_FRACTION);
    for row in x.chunks_exact(k) {
        starts.push(cols.len());
        for (j, &v) in row.iter().enumerate() {
            if v != 0.0 {
                cols.push(j as u32);
            }
        }
    }
    starts.push(cols.len());
    (starts, cols)
}

#[inline(always)]
fn count_nonzero_body(x: &[f32], n: &mut usize) {
    *n = x.iter().map(|&v| u32::from(v != 0.0)).sum::<u32>() as usize;
}
dispatch!(fn count_nonzero(x: &[f32], n: &mut usize) => count_nonzero_body);

/// y += a·x, both factors rounded to bf16 first at `Bf16`.
#[inline(always)]
fn axpy(prec: Precision, y: &mut [f32], a: f32, x: &[f32]) {
    match prec {
        Precision::Fp32 => {
            for (o, &v) in y.iter_mut().zip(x) {
                *o += a * v;
            }
        }
        Precision::Bf16 => {
            let a = round_bf16(a);
            for (o, &v) in y.iter_mut().zip(x) {
                *o += a * round_bf16(v);
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn forward(
    prec: Precision,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    m: usize,
    k: usize,
    n: usize,
) -> Vec<f32> {
    let mut y = vec![0.0f32; m * n];
    if let Some(b) = b {
        for row in y.chunks_exact_mut(n) {
            row.copy_from_slice(b);
        }
    }
    add_matmul(prec, &mut y, b.is_some(), x, w, m, k, n);
    y
}

/// y (m, n) += x @ w; `acc` false means y holds zeros (the GEMM then need not read it).
#[allow(clippy::too_many_arguments)]
fn add_matmul(
    prec: Precision,
    y: &mut [f32],
    acc: bool,
    x: &[f32],
    w: &[f32],
    m: usize,
    k: usize,
    n: usize,
) {
    if is_sparse(x, m, k) {
        // Each row of y gains the weight rows of its row of x's nonzeros; row blocks in parallel.
        let sum_rows = |y: &mut [f32], x: &[f32]| {
            for (yr, xr) in y.chunks_exact_mut(n).zip(x.chunks_exact(k)) {
                for (j, &v) in xr.iter().enumerate() {
                    if v != 0.0 {
                        axpy(prec, yr, v, &w[j * n..(j + 1) * n]);
                    }
                }
            }
        };
        match par_row_chunk(m * n, n) {
            None => sum_rows(y, x),
            Some(rows) => y
                .par_chunks_mut(rows * n)
                .zip(x.par_chunks(rows * k))
                .for_each(|(yc, xc)| sum_rows(yc, xc)),
        }
        return;
    }
    sgemm_par(prec, m, n, k, y, n, acc, Mat::rm(x, k), Mat::rm(w, n));
}

type Grads = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

/// dx = gy·wᵀ (gy contiguous).
fn grad_x(prec: Precision, x: &Tensor, w: &Tensor, gy: &Tensor) -> Result<Tensor> {
    let (m, k, n) = dims(x.dims(), w.dims())?;
    let v = with_f32(w, |ws| {
        with_f32(gy, |gs| {
            let mut dx = vec![0.0f32; m * k];
            sgemm_par(
                prec,
                m,
                k,
                n,
                &mut dx,
                k,
                false,
                Mat::rm(gs, n),
                Mat::t(ws, n),
            );
            dx
        })
    })??;
    from_vec(v, x.dims(), x)
}

/// dw = xᵀ·gy (gy contiguous), over the nonzeros only when x is sparse.
fn grad_w(prec: Precision, x: &Tensor, w: &Tensor, gy: &Tensor) -> Result<Tensor> {
    let (m, k, n) = dims(x.dims(), w.dims())?;
    let v = with_f32(x, |xs| {
        with_f32(gy, |gs| {
            let mut dw = vec![0.0f32; k * n];
            if is_sparse(xs, m, k) {
                let (starts, cols) = nonzeros(xs, k);
                // dw[j] += x[i, j]·gy[i] over the nonzeros only.
                for (i, gr) in gs.chunks_exact(n).enumerate() {
                    for &j in &cols[starts[i]..starts[i + 1]] {
                        let j = j as usize;
                        axpy(prec, &mut dw[j * n..(j + 1) * n], xs[i * k + j], gr);
                    }
                }
            } else {
                sgemm_par(
                    prec,
                    k,
                    n,
                    m,
                    &mut dw,
                    n,
                    false,
                    Mat::t(xs, k),
                    Mat::rm(gs, n),
                );
            }
            dw
        })
    })??;
    from_vec(v, w.dims(), w)
}

/// db = column sums of gy (gy contiguous, (m, n)).
fn grad_b(b: &Tensor, gy: &Tensor) -> Result<Tensor> {
    let v = with_f32(gy, |gs| col_sums(gs, b.elem_count()))?;
    from_vec(v, b.dims(), b)
}

fn backward(
    prec: Precision,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    gy: &Tensor,
) -> Result<Grads> {
    let gy = gy.contiguous()?;
    let dx = x.track_op().then(|| grad_x(prec, x, w, &gy)).transpose()?;
    let dw = w.track_op().then(|| grad_w(prec, x, w, &gy)).transpose()?;
    let db = match b {
        Some(b) if b.track_op() => Some(grad_b(b, &gy)?),
        _ => None,
    };
    Ok((dx, dw, db))
}

/// Deferred weight gradients for a Linear applied at every step of a recurrent scan. Each
/// step's backward computes only its dx and keeps (x, gy); the step that completes the set
/// computes dw = Xᵀ·GY and db over all T·B rows at once: one GEMM instead of T skinny ones
/// (inner dimension B), and one gradient buffer instead of candle's zeros + out-of-place add
/// per step. Every step's output must reach the loss, or the set never completes.
#[derive(Clone, Debug)]
pub struct ScanGrads {
    stash: Arc<Mutex<ScanStash>>,
    prec: Precision,
}

#[derive(Debug, Default)]
struct ScanStash {
    /// Steps taken in the forward pass.
    uses: usize,
    xs: Vec<Tensor>,
    gys: Vec<Tensor>,
}

impl ScanGrads {
    /// For the products of one scan at precision `prec`.
    pub fn new(prec: Precision) -> Self {
        ScanGrads {
            stash: Arc::default(),
            prec,
        }
    }

    fn stash(&self) -> std::sync::MutexGuard<'_, ScanStash> {
        self.stash.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// One step, `x @ w (+ b)` for a 2-D x.
    pub fn step(&self, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
        self.stash().uses += 1;
        apply(self.prec, x, w, b, Some(self.clone()))
    }

    fn backward(&self, x: &Tensor, w: &Tensor, b: Option<&Tensor>, gy: &Tensor) -> Result<Grads> {
        let prec = self.prec;
        let gy = gy.contiguous()?;
        let dx = x.track_op().then(|| grad_x(prec, x, w, &gy)).transpose()?;
        let want_b = b.is_some_and(|b| b.track_op());
        if !w.track_op() && !want_b {
            return Ok((dx, None, None));
        }
        let (xs, gys) = {
            let mut st = self.stash();
            st.xs.push(x.detach());
            st.gys.push(gy);
            if st.xs.len() < st.uses {
                return Ok((dx, None, None));
            }
            let all = (Tensor::cat(&st.xs, 0)?, Tensor::cat(&st.gys, 0)?);
            st.xs.clear();
            st.gys.clear();
            all
        };
        let dw = w
            .track_op()
            .then(|| grad_w(prec, &xs, w, &gys))
            .transpose()?;
        let db = match b {
            Some(b) if b.track_op() => Some(grad_b(b, &gys)?),
            _ => None,
        };
        Ok((dx, dw, db))
    }
}

/// `x @ w` (x (m, k), w (k, n)); a step of `scan` when set.
#[derive(Clone, Debug)]
struct MatmulOp {
    prec: Precision,
    scan: Option<ScanGrads>,
}

impl CustomOp2 for MatmulOp {
    fn name(&self) -> &'static str {
        "reverie-linear"
    }
    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, k, n) = dims(lx.dims(), lw.dims())?;
        let y = forward(
            self.prec,
            cpu_slice(sx, lx)?,
            cpu_slice(sw, lw)?,
            None,
            m,
            k,
            n,
        );
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = match &self.scan {
            Some(s) => s.backward(x, w, None, gy)?,
            None => backward(self.prec, x, w, None, gy)?,
        };
        Ok((dx, dw))
    }
}

/// `x @ w + b` (b (n)); a step of `scan` when set.
#[derive(Clone, Debug)]
struct LinearOp {
    prec: Precision,
    scan: Option<ScanGrads>,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "reverie-linear-bias"
    }
    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, k, n) = dims(lx.dims(), lw.dims())?;
        if lb.dims() != [n] {
            bail!("reverie linear: bias {:?} for {n} outputs", lb.dims());
        }
        let b = cpu_slice(sb, lb)?;
        let (x, w) = (cpu_slice(sx, lx)?, cpu_slice(sw, lw)?);
        let y = forward(self.prec, x, w, Some(b), m, k, n);
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }
    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _y: &Tensor, gy: &Tensor) -> Result<Grads> {
        match &self.scan {
            Some(s) => s.backward(x, w, Some(b), gy),
            None => backward(self.prec, x, w, Some(b), gy),
        }
    }
}

fn apply(
    prec: Precision,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    scan: Option<ScanGrads>,
) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, LinearOp { prec, scan }),
        None => x.apply_op2(&w, MatmulOp { prec, scan }),
    }
}

/// `x @ w (+ b)` for a 2-D x and a (k, n) w, its products at precision `prec`.
pub fn linear2d(prec: Precision, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    apply(prec, x, w, b, None)
}

/// `[x1, x2] @ w` (columns concatenated) without materialising the concatenation.
#[derive(Clone, Debug)]
struct LinearCatOp {
    prec: Precision,
}

impl CustomOp3 for LinearCatOp {
    fn name(&self) -> &'static str {
        "reverie-linear-cat"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (&[m, k1], &[m2, k2], &[kw, n]) = (l1.dims(), l2.dims(), lw.dims()) else {
            bail!("reverie linear_cat: x1, x2 and w must be 2-D");
        };
        if m2 != m || k1 + k2 != kw {
            bail!("reverie linear_cat: x1 {m}x{k1}, x2 {m2}x{k2} and w {kw}x{n}");
        }
        let w = cpu_slice(sw, lw)?;
        let (w1, w2) = w.split_at(k1 * n);
        let mut y = vec![0.0f32; m * n];
        add_matmul(self.prec, &mut y, false, cpu_slice(s1, l1)?, w1, m, k1, n);
        add_matmul(self.prec, &mut y, true, cpu_slice(s2, l2)?, w2, m, k2, n);
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }
    fn bwd(&self, x1: &Tensor, x2: &Tensor, w: &Tensor, _y: &Tensor, gy: &Tensor) -> Result<Grads> {
        let prec = self.prec;
        let gy = gy.contiguous()?;
        let k1 = x1.dim(1)?;
        let w1 = w.narrow(0, 0, k1)?;
        let w2 = w.narrow(0, k1, x2.dim(1)?)?;
        let dx1 = x1
            .track_op()
            .then(|| grad_x(prec, x1, &w1, &gy))
            .transpose()?;
        let dx2 = x2
            .track_op()
            .then(|| grad_x(prec, x2, &w2, &gy))
            .transpose()?;
        let dw = w
            .track_op()
            .then(|| {
                let (g1, g2) = (grad_w(prec, x1, &w1, &gy)?, grad_w(prec, x2, &w2, &gy)?);
                Tensor::cat(&[g1, g2], 0)
            })
            .transpose()?;
        Ok((dx1, dx2, dw))
    }
}

/// `[x1, x2] @ w` for 2-D x1 (m, k1), x2 (m, k2) and w (k1 + k2, n): each part takes its own
/// path (a one-hot x1 the sparse one), and no gradient of the concatenation is formed.
pub fn linear_cat2d(prec: Precision, x1: &Tensor, x2: &Tensor, w: &Tensor) -> Result<Tensor> {
    x1.contiguous()?
        .apply_op3(&x2.contiguous()?, &w.contiguous()?, LinearCatOp { prec })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{assert_close, grads_of};
    use crate::rng::Rng;
    use candle_core::{Device, Var};

    #[test]
    fn kernels_linear_matches_candle_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(60);
        for (m, k, n, sparse) in [
            (1, 1, 1, false),
            (16, 1030, 200, false),
            (7, 13, 5, false),
            (300, 65, 129, false),
            (16, 1030, 200, true),
            (5, 70, 9, true),
            (40, 1224, 400, true),  // 3% nonzero (the mask below), so sparse
            (170, 1030, 401, true), // in parallel row blocks
        ] {
            let mut x = rng.normal_tensor((m, k), &dev)?;
            if sparse {
                // Keep ~3% of the entries, as the one-hot latents.
                let keep = rng.uniform_tensor((m, k), 0.0, 1.0, &dev)?.lt(0.03f32)?;
                x = keep.where_cond(&x, &x.zeros_like()?)?;
            }
            let x = Var::from_tensor(&x)?;
            let w = Var::from_tensor(&rng.normal_tensor((k, n), &dev)?)?;
            let b = Var::from_tensor(&rng.normal_tensor(n, &dev)?)?;
            let what = format!("{m}x{k}x{n} sparse={sparse}");
            let r = rng.normal_tensor((m, n), &dev)?;
            for bias in [false, true] {
                let fast = linear2d(Precision::Fp32, &x, &w, bias.then_some(b.as_tensor()))?;
                let mut refr = x.matmul(&w)?;
                if bias {
                    refr = refr.broadcast_add(&b)?;
                }
                assert_close(&format!("{what} fwd"), &fast, &refr, 1e-5)?;
                let gf = grads_of(&(fast * &r)?, &[&x, &w])?;
                let gr = grads_of(&(refr * &r)?, &[&x, &w])?;
                assert_close(&format!("{what} dx"), &gf[0], &gr[0], 1e-5)?;
                assert_close(&format!("{what} dw"), &gf[1], &gr[1], 1e-5)?;
            }
            let gf = grads_of(&(linear2d(Precision::Fp32, &x, &w, Some(&b))? * &r)?, &[&b])?;
            let gr = grads_of(&(x.matmul(&w)?.broadcast_add(&b)? * &r)?, &[&b])?;
            assert_close(&format!("{what} db"), &gf[0], &gr[0], 1e-5)?;
        }
        Ok(())
    }

    /// A recurrent chain h_{t+1} = tanh(h_t·w + b + e_t) through ScanGrads steps gives the
    /// gradients of the per-step op, also for a weight that is a view (rows of a larger
    /// variable) and with a sparse input at every other step.
    #[test]
    fn kernels_scan_grads_match_per_step_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(62);
        for (m, k, steps) in [(1, 3, 1), (16, 70, 50), (5, 128, 7)] {
            let h0 = Var::from_tensor(&rng.normal_tensor((m, k), &dev)?)?;
            let big = Var::from_tensor(&(rng.normal_tensor((k + 3, k), &dev)? * 0.3)?)?;
            let b = Var::from_tensor(&rng.normal_tensor(k, &dev)?)?;
            let es: Vec<Tensor> = (0..steps)
                .map(|_| rng.normal_tensor((m, k), &dev))
                .collect::<Result<_>>()?;
            let mask = rng.uniform_tensor((m, k), 0.0, 1.0, &dev)?.lt(0.03f32)?;
            let run = |scan: Option<&ScanGrads>| -> Result<Tensor> {
                let w = big.narrow(0, 0, k)?;
                let mut h = h0.as_tensor().clone();
                let mut loss = Tensor::zeros((), candle_core::DType::F32, &dev)?;
                for (t, e) in es.iter().enumerate() {
                    let x = if t % 2 == 1 {
                        mask.where_cond(&h, &h.zeros_like()?)?
                    } else {
                        h.clone()
                    };
                    let y = match scan {
                        Some(s) => s.step(&x, &w, Some(&b))?,
                        None => linear2d(Precision::Fp32, &x, &w, Some(&b))?,
                    };
                    h = (y + e)?.tanh()?;
                    loss = (loss + h.sum_all()?)?;
                }
                Ok(loss)
            };
            let what = format!("{m}x{k}, {steps} steps");
            let fast = run(Some(&ScanGrads::new(Precision::Fp32)))?;
            let refr = run(None)?;
            assert_close(&format!("{what} loss"), &fast, &refr, 1e-6)?;
            let gf = grads_of(&fast, &[&h0, &big, &b])?;
            let gr = grads_of(&refr, &[&h0, &big, &b])?;
            for (name, f, r) in [
                ("dh0", &gf[0], &gr[0]),
                ("dw", &gf[1], &gr[1]),
                ("db", &gf[2], &gr[2]),
            ] {
                assert_close(&format!("{what} {name}"), f, r, 1e-5)?;
            }
        }
        Ok(())
    }

    #[test]
    fn kernels_linear_cat_matches_the_concatenated_product() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(63);
        for (m, k1, k2, n) in [(1, 1, 1, 1), (12, 1024, 200, 40), (7, 65, 3, 9)] {
            // x1 about 3% ones as the one-hot latents (the sparse path where k1 >= 64), x2 dense.
            let ones = rng.uniform_tensor((m, k1), 0.0, 1.0, &dev)?.lt(0.03f32)?;
            let x1 = Var::from_tensor(&ones.to_dtype(candle_core::DType::F32)?)?;
            let x2 = Var::from_tensor(&rng.normal_tensor((m, k2), &dev)?)?;
            let w = Var::from_tensor(&rng.normal_tensor((k1 + k2, n), &dev)?)?;
            let r = rng.normal_tensor((m, n), &dev)?;
            let fast = linear_cat2d(Precision::Fp32, &x1, &x2, &w)?;
            let refr = Tensor::cat(&[x1.as_tensor(), x2.as_tensor()], 1)?.matmul(&w)?;
            let what = format!("{m}x({k1}+{k2})x{n}");
            assert_close(&format!("{what} fwd"), &fast, &refr, 1e-5)?;
            let gf = grads_of(&(fast * &r)?, &[&x1, &x2, &w])?;
            let gr = grads_of(&(refr * &r)?, &[&x1, &x2, &w])?;
            for (name, f, r) in [
                ("dx1", &gf[0], &gr[0]),
                ("dx2", &gf[1], &gr[1]),
                ("dw", &gf[2], &gr[2]),
            ] {
                assert_close(&format!("{what} {name}"), f, r, 1e-5)?;
            }
        }
        Ok(())
    }

    /// At bf16, forward, dx and dw (dense and sparse paths, plain and scan) are the f32
    /// products of the bf16-rounded operands: x and w forward, gy and w for dx, x and gy for dw.
    #[test]
    fn kernels_linear_bf16_products_round_their_operands() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(64);
        let r16 = |t: &Tensor| -> Result<Tensor> {
            let v: Vec<f32> = t.flatten_all()?.to_vec1::<f32>()?;
            let v: Vec<f32> = v.into_iter().map(round_bf16).collect();
            Tensor::from_vec(v, t.dims(), t.device())
        };
        for (m, k, n, sparse) in [(16, 300, 40, false), (40, 1224, 64, true)] {
            let mut x = rng.normal_tensor((m, k), &dev)?;
            if sparse {
                let keep = rng.uniform_tensor((m, k), 0.0, 1.0, &dev)?.lt(0.03f32)?;
                x = keep.where_cond(&x, &x.zeros_like()?)?;
            }
            let x = Var::from_tensor(&x)?;
            let w = Var::from_tensor(&rng.normal_tensor((k, n), &dev)?)?;
            let b = rng.normal_tensor(n, &dev)?;
            let gy = rng.normal_tensor((m, n), &dev)?;
            let (xr, wr, gyr) = (r16(&x)?, r16(&w)?, r16(&gy)?);
            let what = format!("{m}x{k}x{n} sparse={sparse}");
            for scan in [false, true] {
                let y = if scan {
                    ScanGrads::new(Precision::Bf16).step(&x, &w, Some(&b))?
                } else {
                    linear2d(Precision::Bf16, &x, &w, Some(&b))?
                };
                let want = xr.matmul(&wr)?.broadcast_add(&b)?;
                assert_close(&format!("{what} scan={scan} fwd"), &y, &want, 1e-6)?;
                let g = grads_of(&(y * &gy)?, &[&x, &w])?;
                assert_close(&format!("{what} dx"), &g[0], &gyr.matmul(&wr.t()?)?, 1e-6)?;
                assert_close(&format!("{what} dw"), &g[1], &xr.t()?.matmul(&gyr)?, 1e-6)?;
                // And it is not the f32 product.
                let f32_fwd = x.matmul(&w)?.broadcast_add(&b)?;
                let d = (linear2d(Precision::Bf16, &x, &w, Some(&b))? - f32_fwd)?
                    .abs()?
                    .max_all()?
                    .to_scalar::<f32>()?;
                assert!(d > 1e-4, "{what}: bf16 forward equals the f32 one ({d})");
            }
        }
        Ok(())
    }

    #[test]
    fn kernels_linear_detects_sparse_inputs() {
        let mut x = vec![0.0f32; 3 * 100];
        x[5] = 1.0;
        x[100 + 99] = 2.0;
        assert!(is_sparse(&x, 3, 100));
        let (starts, cols) = nonzeros(&x, 100);
        assert_eq!(starts, vec![0, 1, 2, 2]);
        assert_eq!(cols, vec![5, 99]);
        assert!(!is_sparse(&[1.0f32; 300], 3, 100));
    }

    #[test]
    fn kernels_linear_skips_gradients_nobody_needs() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(61);
        let x = Var::from_tensor(&rng.normal_tensor((4, 3), &dev)?)?;
        let w = rng.normal_tensor((3, 2), &dev)?; // frozen
        let g = linear2d(Precision::Fp32, &x, &w, None)?
            .sum_all()?
            .backward()?;
        assert!(g.get(&w).is_none() && g.get(&x).is_some());
        let xd = rng.normal_tensor((4, 3), &dev)?;
        let wv = Var::from_tensor(&w)?;
        let g = linear2d(Precision::Fp32, &xd, &wv, None)?
            .sum_all()?
            .backward()?;
        assert!(g.get(&xd).is_none() && g.get(&wv).is_some());
        Ok(())
    }
}
