//! ELU(α = 1) and fused bias + ELU, forward and backward in one pass each.
//!
//! candle's ELU is a branchy scalar closure calling libm `exp` (4–8× slower than torch), and its
//! backward builds the derivative from masks in ~8 full passes. Here
//! the forward is one branch-free loop with a polynomial `exp` that the compiler vectorises
//! (AVX-512 or AVX2 picked at run time), and the backward reads only the output:
//! ELU'(x) = 1 where y > 0, y + 1 elsewhere.

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::math::exp_nonpos;
use super::{col_sums, cpu_slice, from_vec, par_row_chunk, with_f32, zip_rows};

#[inline(always)]
pub(crate) fn elu1(v: f32) -> f32 {
    let e = exp_nonpos(v.min(0.0)) - 1.0;
    if v > 0.0 {
        v
    } else {
        e
    }
}

#[inline(always)]
fn delu_from_y(y: f32) -> f32 {
    if y > 0.0 {
        1.0
    } else {
        y + 1.0
    }
}

#[inline(always)]
fn fwd_body(x: &[f32], b: &[f32], y: &mut [f32]) {
    if b.is_empty() {
        for (o, &v) in y.iter_mut().zip(x) {
            *o = elu1(v);
        }
    } else {
        let n = b.len();
        for (yr, xr) in y.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
            for ((o, &v), &bb) in yr.iter_mut().zip(xr).zip(b) {
                *o = elu1(v + bb);
            }
        }
    }
}

#[inline(always)]
fn bwd_body(g: &[f32], y: &[f32], gx: &mut [f32]) {
    for ((o, &gg), &yy) in gx.iter_mut().zip(g).zip(y) {
        *o = gg * delu_from_y(yy);
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    #[target_feature(enable = "avx512f")]
    pub unsafe fn fwd_avx512(x: &[f32], b: &[f32], y: &mut [f32]) {
        super::fwd_body(x, b, y)
    }
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fwd_avx2(x: &[f32], b: &[f32], y: &mut [f32]) {
        super::fwd_body(x, b, y)
    }
    #[target_feature(enable = "avx512f")]
    pub unsafe fn bwd_avx512(g: &[f32], y: &[f32], gx: &mut [f32]) {
        super::bwd_body(g, y, gx)
    }
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn bwd_avx2(g: &[f32], y: &[f32], gx: &mut [f32]) {
        super::bwd_body(g, y, gx)
    }
}

fn fwd_dispatch(x: &[f32], b: &[f32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: each variant runs only where the CPU reports its features.
        if is_x86_feature_detected!("avx512f") {
            return unsafe { simd::fwd_avx512(x, b, y) };
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return unsafe { simd::fwd_avx2(x, b, y) };
        }
    }
    fwd_body(x, b, y)
}

fn bwd_dispatch(g: &[f32], y: &[f32], gx: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: as above.
        if is_x86_feature_detected!("avx512f") {
            return unsafe { simd::bwd_avx512(g, y, gx) };
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return unsafe { simd::bwd_avx2(g, y, gx) };
        }
    }
    bwd_body(g, y, gx)
}

/// y = ELU(x + b) with `b` broadcast over rows of length b.len() (empty `b`: no bias).
pub fn elu_forward(x: &[f32], b: &[f32], y: &mut [f32]) {
    assert_eq!(x.len(), y.len());
    // Chunks hold whole rows so the bias lines up.
    let row = b.len().max(1);
    let Some(rows) = par_row_chunk(x.len(), row) else {
        return fwd_dispatch(x, b, y);
    };
    let chunk = rows * row;
    y.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(yc, xc)| fwd_dispatch(xc, b, yc));
}

/// gx = g · ELU'(from y).
pub fn elu_backward(g: &[f32], y: &[f32], gx: &mut [f32]) {
    assert_eq!(g.len(), y.len());
    assert_eq!(g.len(), gx.len());
    zip_rows(gx, g, y, 1, |o, g, y| bwd_dispatch(g, y, o));
}

fn elu_grad(y: &Tensor, g: &Tensor) -> Result<Tensor> {
    let gx = with_f32(y, |ys| {
        with_f32(g, |gs| {
            let mut gx = vec![0.0f32; ys.len()];
            elu_backward(gs, ys, &mut gx);
            gx
        })
    })??;
    from_vec(gx, y.dims(), y)
}

/// ELU(α = 1) as a candle op.
#[derive(Clone, Copy, Debug)]
pub struct EluOp;

impl CustomOp1 for EluOp {
    fn name(&self) -> &'static str {
        "reverie-elu"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_slice(s, l)?;
        let mut y = vec![0.0f32; x.len()];
        elu_forward(x, &[], &mut y);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(elu_grad(y, g)?))
    }
}

/// ELU(x + b), `b` broadcast along the last dimension, as a candle op.
#[derive(Clone, Copy, Debug)]
pub struct BiasEluOp;

impl CustomOp2 for BiasEluOp {
    fn name(&self) -> &'static str {
        "reverie-bias-elu"
    }
    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let n = *lx.dims().last().unwrap_or(&0);
        if lb.dims() != [n] || n == 0 {
            bail!("reverie bias_elu: x {:?}, bias {:?}", lx.dims(), lb.dims());
        }
        let x = cpu_slice(sx, lx)?;
        let mut y = vec![0.0f32; x.len()];
        elu_forward(x, cpu_slice(sb, lb)?, &mut y);
        Ok((CpuStorage::F32(y), lx.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        b: &Tensor,
        y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gx = elu_grad(y, g)?;
        let gb = if b.track_op() {
            let gb = with_f32(&gx, |v| col_sums(v, b.elem_count()))?;
            Some(from_vec(gb, b.dims(), b)?)
        } else {
            None
        };
        Ok((x.track_op().then_some(gx), gb))
    }
}

/// ELU(α = 1) through the vectorised kernel.
pub fn elu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(EluOp)
}

/// ELU(x + b) with `b` (x's last dimension) through the fused kernel.
pub fn bias_elu(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, BiasEluOp)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{assert_close, grads_of};
    use crate::rng::Rng;
    use candle_core::{Device, Var};

    #[test]
    fn kernels_elu_matches_candle_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(30);
        // Odd sizes, and one above the parallel threshold.
        for shape in [vec![1], vec![7, 13], vec![3, 5, 17], vec![70_001]] {
            let x0 = (rng.normal_tensor(shape.as_slice(), &dev)? * 3.0)?;
            let x = Var::from_tensor(&x0)?;
            let fast = elu(&x)?;
            let refr = x.elu(1.0)?;
            assert_close(&format!("{shape:?} fwd"), &fast, &refr, 1e-6)?;
            let r = rng.normal_tensor(shape.as_slice(), &dev)?;
            let gf = grads_of(&(fast * &r)?, &[&x])?;
            let gr = grads_of(&(refr * &r)?, &[&x])?;
            assert_close(&format!("{shape:?} bwd"), &gf[0], &gr[0], 1e-6)?;
        }
        Ok(())
    }

    #[test]
    fn kernels_bias_elu_matches_candle_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(31);
        for (rows, n) in [(1, 1), (5, 3), (16, 200), (333, 401)] {
            let x = Var::from_tensor(&rng.normal_tensor((rows, n), &dev)?)?;
            let b = Var::from_tensor(&rng.normal_tensor(n, &dev)?)?;
            let fast = bias_elu(&x, &b)?;
            let refr = x.broadcast_add(&b)?.elu(1.0)?;
            assert_close(&format!("{rows}x{n} fwd"), &fast, &refr, 1e-6)?;
            let r = rng.normal_tensor((rows, n), &dev)?;
            let gf = grads_of(&(fast * &r)?, &[&x, &b])?;
            let gr = grads_of(&(refr * &r)?, &[&x, &b])?;
            assert_close(&format!("{rows}x{n} dx"), &gf[0], &gr[0], 1e-6)?;
            assert_close(&format!("{rows}x{n} db"), &gf[1], &gr[1], 1e-6)?;
        }
        Ok(())
    }
}
