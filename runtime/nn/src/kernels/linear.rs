//! `x @ w (+ b)` with w stored (in, out), as one candle op whose backward computes only the
//! gradients that are needed.
//!
//! candle's `Matmul` backward always computes both products, so frozen weights (the world model
//! and critic inside the actor's imagination loss) and untracked inputs still pay for a full
//! GEMM each; a bias added with `broadcast_add` costs another op and a reduction node. Here:
//! dx = gy·wᵀ only if x tracks a graph, dw = xᵀ·gy only if w does, db = column sums of gy.
//! Mostly-zero inputs (the one-hot latents: 32 of 1024 entries are 1) take a sparse path in the
//! forward and in dw: a sum of the weight rows of the nonzeros.

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::gemm::{sgemm_par, Mat};
use super::{cpu_slice, from_vec, with_f32};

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

/// The nonzeros of x row by row as (row start offsets, column indices), or None when x is
/// dense. The RSSM's input [stoch, action] is 32 ones in 1030 columns: a Linear over it is a
/// sum of 32 weight rows (plus 6 for the action), not a 1030-wide product.
fn sparsity(x: &[f32], m: usize, k: usize) -> Option<(Vec<usize>, Vec<u32>)> {
    if k < 64 || !super::sparse_enabled() {
        return None;
    }
    let budget = m * k / SPARSE_FRACTION;
    let mut starts = Vec::with_capacity(m + 1);
    let mut cols = Vec::with_capacity(budget);
    for row in x.chunks_exact(k) {
        starts.push(cols.len());
        for (j, &v) in row.iter().enumerate() {
            if v != 0.0 {
                cols.push(j as u32);
            }
        }
        if cols.len() > budget {
            return None;
        }
    }
    starts.push(cols.len());
    Some((starts, cols))
}

#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (o, &v) in y.iter_mut().zip(x) {
        *o += a * v;
    }
}

fn forward(x: &[f32], w: &[f32], b: Option<&[f32]>, m: usize, k: usize, n: usize) -> Vec<f32> {
    let mut y = vec![0.0f32; m * n];
    if let Some(b) = b {
        for row in y.chunks_exact_mut(n) {
            row.copy_from_slice(b);
        }
    }
    if let Some((starts, cols)) = sparsity(x, m, k) {
        for (i, yr) in y.chunks_exact_mut(n).enumerate() {
            for &j in &cols[starts[i]..starts[i + 1]] {
                let j = j as usize;
                axpy(yr, x[i * k + j], &w[j * n..(j + 1) * n]);
            }
        }
        return y;
    }
    let acc = b.is_some();
    sgemm_par(m, n, k, &mut y, n, acc, Mat::rm(x, k), Mat::rm(w, n));
    y
}

type Grads = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

fn backward(x: &Tensor, w: &Tensor, b: Option<&Tensor>, gy: &Tensor) -> Result<Grads> {
    let (m, k, n) = dims(x.dims(), w.dims())?;
    let gy = gy.contiguous()?;
    let dx = if x.track_op() {
        let v = with_f32(w, |ws| {
            with_f32(&gy, |gs| {
                let mut dx = vec![0.0f32; m * k];
                sgemm_par(m, k, n, &mut dx, k, false, Mat::rm(gs, n), Mat::t(ws, n));
                dx
            })
        })??;
        Some(from_vec(v, x.dims(), x)?)
    } else {
        None
    };
    let dw = if w.track_op() {
        let v = with_f32(x, |xs| {
            with_f32(&gy, |gs| {
                let mut dw = vec![0.0f32; k * n];
                if let Some((starts, cols)) = sparsity(xs, m, k) {
                    // dw[j] += x[i, j]·gy[i] over the nonzeros only.
                    for (i, gr) in gs.chunks_exact(n).enumerate() {
                        for &j in &cols[starts[i]..starts[i + 1]] {
                            let j = j as usize;
                            axpy(&mut dw[j * n..(j + 1) * n], xs[i * k + j], gr);
                        }
                    }
                } else {
                    sgemm_par(k, n, m, &mut dw, n, false, Mat::t(xs, k), Mat::rm(gs, n));
                }
                dw
            })
        })??;
        Some(from_vec(v, w.dims(), w)?)
    } else {
        None
    };
    let db = match b {
        Some(b) if b.track_op() => {
            let v = with_f32(&gy, |gs| {
                let mut s = vec![0.0f32; n];
                for r in gs.chunks_exact(n) {
                    for (a, &c) in s.iter_mut().zip(r) {
                        *a += c;
                    }
                }
                s
            })?;
            Some(from_vec(v, b.dims(), b)?)
        }
        _ => None,
    };
    Ok((dx, dw, db))
}

/// `x @ w` (x (m, k), w (k, n)).
#[derive(Clone, Copy, Debug)]
pub struct MatmulOp;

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
        let y = forward(cpu_slice(sx, lx)?, cpu_slice(sw, lw)?, None, m, k, n);
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = backward(x, w, None, gy)?;
        Ok((dx, dw))
    }
}

/// `x @ w + b` (b (n)).
#[derive(Clone, Copy, Debug)]
pub struct LinearOp;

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
        let y = forward(cpu_slice(sx, lx)?, cpu_slice(sw, lw)?, Some(b), m, k, n);
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }
    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _y: &Tensor, gy: &Tensor) -> Result<Grads> {
        backward(x, w, Some(b), gy)
    }
}

/// `x @ w (+ b)` for a 2-D x and a (k, n) w.
pub fn linear2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, LinearOp),
        None => x.apply_op2(&w, MatmulOp),
    }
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
            (40, 1224, 400, true), // 3% nonzero (the mask below), so sparse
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
                let fast = linear2d(&x, &w, bias.then_some(b.as_tensor()))?;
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
            let gf = grads_of(&(linear2d(&x, &w, Some(&b))? * &r)?, &[&b])?;
            let gr = grads_of(&(x.matmul(&w)?.broadcast_add(&b)? * &r)?, &[&b])?;
            assert_close(&format!("{what} db"), &gf[0], &gr[0], 1e-5)?;
        }
        Ok(())
    }

    #[test]
    fn kernels_linear_detects_sparse_inputs() {
        let mut x = vec![0.0f32; 3 * 100];
        x[5] = 1.0;
        x[100 + 99] = 2.0;
        let (starts, cols) = sparsity(&x, 3, 100).expect("sparse");
        assert_eq!(starts, vec![0, 1, 2, 2]);
        assert_eq!(cols, vec![5, 99]);
        assert!(sparsity(&[1.0f32; 300], 3, 100).is_none());
    }

    #[test]
    fn kernels_linear_skips_gradients_nobody_needs() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(61);
        let x = Var::from_tensor(&rng.normal_tensor((4, 3), &dev)?)?;
        let w = rng.normal_tensor((3, 2), &dev)?; // frozen
        let g = linear2d(&x, &w, None)?.sum_all()?.backward()?;
        assert!(g.get(&w).is_none() && g.get(&x).is_some());
        let xd = rng.normal_tensor((4, 3), &dev)?;
        let wv = Var::from_tensor(&w)?;
        let g = linear2d(&xd, &wv, None)?.sum_all()?.backward()?;
        assert!(g.get(&xd).is_none() && g.get(&wv).is_some());
        Ok(())
    }
}
