//! Categorical latents: straight-through one-hot sampling and the categorical KL, one op each.
//!
//! - [`onehot_st`] / [`onehot_sample`]: Gumbel-max one-hot from logits and uniform noise u
//!   (u clamped to [1e-6, 1 − 1e-6], g = −ln(−ln u), argmax of logits + g); the straight-through
//!   backward is the softmax's, p ⊙ (g − Σ p·g). Replaces ~20 candle ops per call.
//! - [`categorical_kl`]: KL(p ‖ q) from logits (..., groups, classes), summed over groups and
//!   classes; gradients ∂/∂p_j = P_j·(lp_j − lq_j − KL_group) and ∂/∂q_j = Q_j − P_j, computed
//!   only for inputs that track a graph (the balanced KL detaches one side of each term).

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::math::{self, dispatch, exp_nonpos, ln_pos, log_softmax_row};
use super::{cpu_slice, from_vec, with_f32, zip_rows};

#[inline(always)]
fn onehot_body(l: &[f32], u: &[f32], c: usize, out: &mut [f32]) {
    // The perturbed logits go into `out` first (a branch-free loop that vectorises), then
    // each row becomes its one-hot; the first maximum wins, as candle's and torch's argmax.
    for ((o, &lv), &uv) in out.iter_mut().zip(l).zip(u) {
        *o = lv - ln_pos(-ln_pos(uv.clamp(1e-6, 1.0 - 1e-6)));
    }
    for or in out.chunks_exact_mut(c) {
        let arg = math::argmax(or);
        or.fill(0.0);
        or[arg] = 1.0;
    }
}

/// Softmax rows of `l` into `p`; returns nothing, `p` holds probabilities.
#[inline(always)]
fn softmax_rows(l: &[f32], c: usize, p: &mut [f32]) {
    for (lr, pr) in l.chunks_exact(c).zip(p.chunks_exact_mut(c)) {
        let m = math::max(lr);
        for (o, &v) in pr.iter_mut().zip(lr) {
            *o = exp_nonpos(v - m);
        }
        let inv = 1.0 / math::sum(pr);
        for o in pr.iter_mut() {
            *o *= inv;
        }
    }
}

#[inline(always)]
fn st_bwd_body(l: &[f32], g: &[f32], c: usize, gl: &mut [f32]) {
    softmax_rows(l, c, gl);
    for (pr, gr) in gl.chunks_exact_mut(c).zip(g.chunks_exact(c)) {
        let pg = math::dot(pr, gr);
        for (p, &gg) in pr.iter_mut().zip(gr) {
            *p *= gg - pg;
        }
    }
}

dispatch!(fn onehot_k(l: &[f32], u: &[f32], c: usize, out: &mut [f32]) => onehot_body);
dispatch!(fn st_bwd(l: &[f32], g: &[f32], c: usize, gl: &mut [f32]) => st_bwd_body);

/// One-hot Gumbel-max sample over the last dimension with a straight-through (softmax)
/// gradient to the logits, as a candle op (logits, u).
#[derive(Clone, Copy, Debug)]
pub struct OneHotStOp;

impl CustomOp2 for OneHotStOp {
    fn name(&self) -> &'static str {
        "reverie-onehot-st"
    }
    fn cpu_fwd(
        &self,
        sl: &CpuStorage,
        ll: &Layout,
        su: &CpuStorage,
        lu: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if ll.dims() != lu.dims() || ll.dims().is_empty() {
            bail!("reverie onehot: logits {:?}, u {:?}", ll.dims(), lu.dims());
        }
        let c = *ll.dims().last().unwrap();
        let (l, u) = (cpu_slice(sl, ll)?, cpu_slice(su, lu)?);
        let mut out = vec![0.0f32; l.len()];
        zip_rows(&mut out, l, u, c, |o, l, u| onehot_k(l, u, c, o));
        Ok((CpuStorage::F32(out), ll.shape().clone()))
    }
    fn bwd(
        &self,
        l: &Tensor,
        _u: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if !l.track_op() {
            return Ok((None, None));
        }
        let c = *l.dims().last().unwrap();
        let gl = with_f32(l, |ls| {
            with_f32(g, |gs| {
                let mut gl = vec![0.0f32; ls.len()];
                zip_rows(&mut gl, ls, gs, c, |o, l, g| st_bwd(l, g, c, o));
                gl
            })
        })??;
        Ok((Some(from_vec(gl, l.dims(), l)?), None))
    }
}

/// Straight-through one-hot sample: forward exactly one-hot, gradient that of softmax(logits).
pub fn onehot_st(logits: &Tensor, u: &Tensor) -> Result<Tensor> {
    logits.contiguous()?.apply_op2(&u.contiguous()?, OneHotStOp)
}

/// The bare one-hot sample (no graph).
pub fn onehot_sample(logits: &Tensor, u: &Tensor) -> Result<Tensor> {
    logits
        .contiguous()?
        .apply_op2_no_bwd(&u.contiguous()?, &OneHotStOp)
}

/// One group: log-softmax of p and q into lp, lq; returns KL(p ‖ q) of the group.
#[inline(always)]
fn kl_group(pr: &[f32], qr: &[f32], lp: &mut [f32], lq: &mut [f32]) -> f32 {
    lp.copy_from_slice(pr);
    lq.copy_from_slice(qr);
    log_softmax_row(lp);
    log_softmax_row(lq);
    let mut acc = [0.0f32; 16];
    let (mut ca, mut cb) = (lp.chunks_exact(16), lq.chunks_exact(16));
    for (a, b) in (&mut ca).zip(&mut cb) {
        for ((s, &u), &v) in acc.iter_mut().zip(a).zip(b) {
            *s += exp_nonpos(u) * (u - v);
        }
    }
    let r: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&u, &v)| exp_nonpos(u) * (u - v))
        .sum();
    r + acc.iter().sum::<f32>()
}

#[inline(always)]
fn kl_fwd_body(p: &[f32], q: &[f32], gc: usize, c: usize, out: &mut [f32]) {
    let mut lp = vec![0.0f32; c];
    let mut lq = vec![0.0f32; c];
    for (o, (ps, qs)) in out
        .iter_mut()
        .zip(p.chunks_exact(gc).zip(q.chunks_exact(gc)))
    {
        let mut s = 0.0f32;
        for (pr, qr) in ps.chunks_exact(c).zip(qs.chunks_exact(c)) {
            s += kl_group(pr, qr, &mut lp, &mut lq);
        }
        *o = s;
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn kl_bwd_body(
    p: &[f32],
    q: &[f32],
    g: &[f32],
    gc: usize,
    c: usize,
    want_p: bool,
    gp: &mut [f32],
    gq: &mut [f32],
) {
    let mut lp = vec![0.0f32; c];
    let mut lq = vec![0.0f32; c];
    for (s, &gs) in g.iter().enumerate() {
        for k in 0..gc / c {
            let off = s * gc + k * c;
            let kl = kl_group(&p[off..off + c], &q[off..off + c], &mut lp, &mut lq);
            for i in 0..c {
                let pp = exp_nonpos(lp[i]);
                if want_p {
                    gp[off + i] = gs * pp * (lp[i] - lq[i] - kl);
                }
                if !gq.is_empty() {
                    gq[off + i] = gs * (exp_nonpos(lq[i]) - pp);
                }
            }
        }
    }
}

dispatch!(fn kl_fwd(p: &[f32], q: &[f32], gc: usize, c: usize, out: &mut [f32]) => kl_fwd_body);
dispatch!(fn kl_bwd(
    p: &[f32],
    q: &[f32],
    g: &[f32],
    gc: usize,
    c: usize,
    want_p: bool,
    gp: &mut [f32],
    gq: &mut [f32],
) => kl_bwd_body);

/// KL(p ‖ q) over the last two dimensions (groups, classes) of two logit tensors.
#[derive(Clone, Copy, Debug)]
pub struct CategoricalKlOp;

fn kl_dims(p: &[usize], q: &[usize]) -> Result<(usize, usize)> {
    if p != q || p.len() < 2 {
        bail!("reverie categorical_kl: p {p:?}, q {q:?} must match, rank >= 2");
    }
    let (g, c) = (p[p.len() - 2], p[p.len() - 1]);
    if c == 0 {
        bail!("reverie categorical_kl: no classes");
    }
    Ok((g * c, c))
}

impl CustomOp2 for CategoricalKlOp {
    fn name(&self) -> &'static str {
        "reverie-categorical-kl"
    }
    fn cpu_fwd(
        &self,
        sp: &CpuStorage,
        lp: &Layout,
        sq: &CpuStorage,
        lq: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (gc, c) = kl_dims(lp.dims(), lq.dims())?;
        let p = cpu_slice(sp, lp)?;
        let lead = &lp.dims()[..lp.dims().len() - 2];
        let mut out = vec![0.0f32; p.len() / gc.max(1)];
        if gc > 0 {
            kl_fwd(p, cpu_slice(sq, lq)?, gc, c, &mut out);
        }
        Ok((CpuStorage::F32(out), Shape::from(lead.to_vec())))
    }
    fn bwd(
        &self,
        p: &Tensor,
        q: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gc, c) = kl_dims(p.dims(), q.dims())?;
        let (want_p, want_q) = (p.track_op(), q.track_op());
        if !(want_p || want_q) || gc == 0 {
            return Ok((None, None));
        }
        let (gp, gq) = with_f32(p, |ps| {
            with_f32(q, |qs| {
                with_f32(g, |gs| {
                    let mut gp = vec![0.0f32; if want_p { ps.len() } else { 0 }];
                    let mut gq = vec![0.0f32; if want_q { qs.len() } else { 0 }];
                    kl_bwd(ps, qs, gs, gc, c, want_p, &mut gp, &mut gq);
                    (gp, gq)
                })
            })
        })???;
        let gp = want_p.then(|| from_vec(gp, p.dims(), p)).transpose()?;
        let gq = want_q.then(|| from_vec(gq, q.dims(), q)).transpose()?;
        Ok((gp, gq))
    }
}

/// KL(p ‖ q) between categoricals given by logits (..., groups, classes) → (...).
pub fn categorical_kl(p_logits: &Tensor, q_logits: &Tensor) -> Result<Tensor> {
    p_logits
        .contiguous()?
        .apply_op2(&q_logits.contiguous()?, CategoricalKlOp)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{assert_close, grads_of};
    use crate::rng::Rng;
    use candle_core::{DType, Device, Var, D};

    fn ref_log_softmax(x: &Tensor) -> Result<Tensor> {
        let m = x.max_keepdim(D::Minus1)?.detach();
        let y = x.broadcast_sub(&m)?;
        let lse = y.exp()?.sum_keepdim(D::Minus1)?.log()?;
        y.broadcast_sub(&lse)
    }

    fn ref_onehot(l: &Tensor, u: &Tensor) -> Result<Tensor> {
        let c = l.dim(D::Minus1)?;
        let u = u.clamp(1e-6f32, 1.0 - 1e-6f32)?;
        let g = u.log()?.neg()?.log()?.neg()?;
        let idx = (l.detach() + g)?.argmax_keepdim(D::Minus1)?;
        let ar = Tensor::arange(0u32, c as u32, l.device())?;
        let mut shape = vec![1usize; l.rank()];
        shape[l.rank() - 1] = c;
        let oh = idx
            .broadcast_eq(&ar.reshape(shape)?)?
            .to_dtype(DType::F32)?;
        let p = ref_log_softmax(l)?.exp()?;
        oh + (&p - p.detach())?
    }

    #[test]
    fn kernels_onehot_st_matches_candle_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(50);
        let big = vec![90, 32, 32]; // in parallel row blocks
        for shape in [
            vec![1, 1],
            vec![3, 5],
            vec![4, 32, 32],
            vec![2, 7, 3, 9],
            big,
        ] {
            let l = Var::from_tensor(&(rng.normal_tensor(shape.as_slice(), &dev)? * 2.0)?)?;
            let u = rng.uniform_tensor(shape.as_slice(), 0.0, 1.0, &dev)?;
            let fast = onehot_st(&l, &u)?;
            let refr = ref_onehot(&l, &u)?;
            assert_close(&format!("{shape:?} fwd"), &fast, &refr, 1e-6)?;
            let plain = onehot_sample(&l, &u)?;
            assert_close(&format!("{shape:?} sample"), &plain, &refr, 1e-6)?;
            let r = rng.normal_tensor(shape.as_slice(), &dev)?;
            let gf = grads_of(&(fast * &r)?, &[&l])?;
            let gr = grads_of(&(refr * &r)?, &[&l])?;
            assert_close(&format!("{shape:?} bwd"), &gf[0], &gr[0], 2e-6)?;
        }
        Ok(())
    }

    #[test]
    fn kernels_categorical_kl_matches_candle_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(51);
        for shape in [
            vec![1, 1],
            vec![2, 3, 5],
            vec![16, 32, 32],
            vec![3, 2, 4, 7],
        ] {
            let p = Var::from_tensor(&(rng.normal_tensor(shape.as_slice(), &dev)? * 2.0)?)?;
            let q = Var::from_tensor(&(rng.normal_tensor(shape.as_slice(), &dev)? * 2.0)?)?;
            let fast = categorical_kl(&p, &q)?;
            let (lp, lq) = (ref_log_softmax(&p)?, ref_log_softmax(&q)?);
            let refr = (lp.exp()? * (&lp - lq)?)?.sum(D::Minus1)?.sum(D::Minus1)?;
            assert_close(&format!("{shape:?} fwd"), &fast, &refr, 2e-6)?;
            let r = rng.normal_tensor(fast.dims(), &dev)?;
            let gf = grads_of(&(&fast * &r)?, &[&p, &q])?;
            let gr = grads_of(&(&refr * &r)?, &[&p, &q])?;
            assert_close(&format!("{shape:?} dp"), &gf[0], &gr[0], 1e-5)?;
            assert_close(&format!("{shape:?} dq"), &gf[1], &gr[1], 1e-5)?;
            // A detached side gets no gradient.
            let g = categorical_kl(&p.detach(), &q)?.sum_all()?.backward()?;
            assert!(g.get(&p).is_none() && g.get(&q).is_some());
        }
        Ok(())
    }
}
