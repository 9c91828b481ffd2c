//! DreamerV2's layer-norm GRU cell as two fused ops (the Linear over [x, h] stays a GEMM):
//!
//! - [`layer_norm`]: y = (x − mean)/√(var + eps)·γ + β over the last dimension (biased
//!   variance, as torch), forward and backward in one pass each (candle's fused layer norm has
//!   no backward; the composite costs ~9 ops and as many allocations, each with a backward);
//! - [`gru_gates`]: from the normalised parts p = [r, c, u] (B, 3n) and h (B, n):
//!   r = σ(p_r), c = tanh(r·p_c), u = σ(p_u + update_bias), h' = u·c + (1 − u)·h
//!   (~16 candle ops with their backward, here one op each way).

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::math::{self, dispatch, sigmoid, tanh};
use super::{col_sums, cpu_slice, from_vec, par_blocks, par_row_chunk, row_chunk, with_f32};

#[inline(always)]
fn ln_fwd_body(x: &[f32], g: &[f32], b: &[f32], eps: f32, y: &mut [f32]) {
    let n = g.len();
    for (xr, yr) in x.chunks_exact(n).zip(y.chunks_exact_mut(n)) {
        let mean = math::sum(xr) / n as f32;
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = v - mean;
        }
        let var = math::dot(yr, yr) / n as f32;
        let rstd = 1.0 / (var + eps).sqrt();
        for (((o, &v), &gg), &bb) in yr.iter_mut().zip(xr).zip(g).zip(b) {
            *o = (v - mean) * rstd * gg + bb;
        }
    }
}

/// gx (rows × n) and the per-column sums Σ gy·x̂ (into gg) and Σ gy (into gb).
#[inline(always)]
fn ln_bwd_body(
    x: &[f32],
    g: &[f32],
    gy: &[f32],
    eps: f32,
    gx: &mut [f32],
    gg: &mut [f32],
    gb: &mut [f32],
) {
    let n = g.len();
    let inv_n = 1.0 / n as f32;
    for ((xr, gyr), gxr) in x
        .chunks_exact(n)
        .zip(gy.chunks_exact(n))
        .zip(gx.chunks_exact_mut(n))
    {
        let mean = math::sum(xr) * inv_n;
        for (o, &v) in gxr.iter_mut().zip(xr) {
            *o = v - mean;
        }
        let var = math::dot(gxr, gxr) * inv_n;
        let rstd = 1.0 / (var + eps).sqrt();
        // gx = rstd·(ĝ − mean(ĝ) − x̂·mean(ĝ·x̂)), ĝ = gy·γ
        let mut s1 = 0.0f32;
        let mut s2 = 0.0f32;
        for (((&v, &d), &gam), (ggc, gbc)) in xr
            .iter()
            .zip(gyr)
            .zip(g)
            .zip(gg.iter_mut().zip(gb.iter_mut()))
        {
            let xh = (v - mean) * rstd;
            let gh = d * gam;
            s1 += gh;
            s2 += gh * xh;
            *ggc += d * xh;
            *gbc += d;
        }
        let (m1, m2) = (s1 * inv_n, s2 * inv_n);
        for (((o, &v), &d), &gam) in gxr.iter_mut().zip(xr).zip(gyr).zip(g) {
            let xh = (v - mean) * rstd;
            *o = rstd * (d * gam - m1 - xh * m2);
        }
    }
}

dispatch!(pub(crate) fn ln_fwd(x: &[f32], g: &[f32], b: &[f32], eps: f32, y: &mut [f32]) => ln_fwd_body);
dispatch!(fn ln_bwd(
    x: &[f32],
    g: &[f32],
    gy: &[f32],
    eps: f32,
    gx: &mut [f32],
    gg: &mut [f32],
    gb: &mut [f32],
) => ln_bwd_body);

/// Layer norm over the last dimension with weight γ and bias β, as a candle op (x, γ, β).
#[derive(Clone, Copy, Debug)]
pub struct LayerNormOp {
    pub eps: f32,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "reverie-layer-norm"
    }
    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sg: &CpuStorage,
        lg: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let n = *lx.dims().last().unwrap_or(&0);
        if n == 0 || lg.dims() != [n] || lb.dims() != [n] {
            bail!(
                "reverie layer_norm: x {:?}, γ {:?}, β {:?}",
                lx.dims(),
                lg.dims(),
                lb.dims()
            );
        }
        let (x, g, b) = (cpu_slice(sx, lx)?, cpu_slice(sg, lg)?, cpu_slice(sb, lb)?);
        let mut y = vec![0.0f32; x.len()];
        match par_row_chunk(x.len(), n) {
            None => ln_fwd(x, g, b, self.eps, &mut y),
            Some(rows) => y
                .par_chunks_mut(rows * n)
                .zip(x.par_chunks(rows * n))
                .for_each(|(yc, xc)| ln_fwd(xc, g, b, self.eps, yc)),
        }
        Ok((CpuStorage::F32(y), lx.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let n = g.elem_count();
        let (gx, gg, gb) = with_f32(x, |xs| {
            with_f32(g, |gs| {
                with_f32(gy, |gys| {
                    let mut gx = vec![0.0f32; xs.len()];
                    let Some(rows) = row_chunk(xs.len(), n) else {
                        let (mut gg, mut gb) = (vec![0.0f32; n], vec![0.0f32; n]);
                        ln_bwd(xs, gs, gys, self.eps, &mut gx, &mut gg, &mut gb);
                        return (gx, gg, gb);
                    };
                    // Row blocks in parallel, each with its own [Σ gy·x̂, Σ gy] (2n), added
                    // in block order.
                    let c = rows * n;
                    let block = |(gxc, (xc, gyc)): (&mut [f32], (&[f32], &[f32]))| {
                        let mut sums = vec![0.0f32; 2 * n];
                        let (gg, gb) = sums.split_at_mut(n);
                        ln_bwd(xc, gs, gyc, self.eps, gxc, gg, gb);
                        sums
                    };
                    let parts: Vec<f32> = if par_blocks() {
                        gx.par_chunks_mut(c)
                            .zip(xs.par_chunks(c).zip(gys.par_chunks(c)))
                            .flat_map_iter(block)
                            .collect()
                    } else {
                        gx.chunks_mut(c)
                            .zip(xs.chunks(c).zip(gys.chunks(c)))
                            .flat_map(block)
                            .collect()
                    };
                    let sums = col_sums(&parts, 2 * n);
                    let (gg, gb) = sums.split_at(n);
                    (gx, gg.to_vec(), gb.to_vec())
                })
            })
        })???;
        let gx = x
            .track_op()
            .then(|| from_vec(gx, x.dims(), x))
            .transpose()?;
        let gg = g
            .track_op()
            .then(|| from_vec(gg, g.dims(), g))
            .transpose()?;
        let gb = b
            .track_op()
            .then(|| from_vec(gb, b.dims(), b))
            .transpose()?;
        Ok((gx, gg, gb))
    }
}

/// Fused layer norm over the last dimension (x any rank ≥ 1, γ and β of x's last size).
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        LayerNormOp { eps: eps as f32 },
    )
}

#[inline(always)]
fn gates_fwd_body(p: &[f32], h: &[f32], n: usize, ub: f32, out: &mut [f32]) {
    let rows = h.len() / n;
    for r in 0..rows {
        let pr = &p[r * 3 * n..(r + 1) * 3 * n];
        let hr = &h[r * n..(r + 1) * n];
        let or = &mut out[r * n..(r + 1) * n];
        let (pr_r, rest) = pr.split_at(n);
        let (pr_c, pr_u) = rest.split_at(n);
        for i in 0..n {
            let reset = sigmoid(pr_r[i]);
            let cand = tanh(reset * pr_c[i]);
            let upd = sigmoid(pr_u[i] + ub);
            or[i] = upd * cand + (1.0 - upd) * hr[i];
        }
    }
}

#[inline(always)]
fn gates_bwd_body(
    p: &[f32],
    h: &[f32],
    n: usize,
    ub: f32,
    gy: &[f32],
    gp: &mut [f32],
    gh: &mut [f32],
) {
    let rows = gy.len() / n;
    for r in 0..rows {
        let pr = &p[r * 3 * n..(r + 1) * 3 * n];
        let hr = &h[r * n..(r + 1) * n];
        let gyr = &gy[r * n..(r + 1) * n];
        let ghr = &mut gh[r * n..(r + 1) * n];
        let gpr = &mut gp[r * 3 * n..(r + 1) * 3 * n];
        let (pr_r, rest) = pr.split_at(n);
        let (pr_c, pr_u) = rest.split_at(n);
        let (gp_r, rest) = gpr.split_at_mut(n);
        let (gp_c, gp_u) = rest.split_at_mut(n);
        for i in 0..n {
            let reset = sigmoid(pr_r[i]);
            let cand = tanh(reset * pr_c[i]);
            let upd = sigmoid(pr_u[i] + ub);
            let g = gyr[i];
            ghr[i] = g * (1.0 - upd);
            gp_u[i] = g * (cand - hr[i]) * upd * (1.0 - upd);
            let dpre = g * upd * (1.0 - cand * cand);
            gp_c[i] = dpre * reset;
            gp_r[i] = dpre * pr_c[i] * reset * (1.0 - reset);
        }
    }
}

dispatch!(pub(crate) fn gates_fwd(p: &[f32], h: &[f32], n: usize, ub: f32, out: &mut [f32]) => gates_fwd_body);
dispatch!(fn gates_bwd(
    p: &[f32],
    h: &[f32],
    n: usize,
    ub: f32,
    gy: &[f32],
    gp: &mut [f32],
    gh: &mut [f32],
) => gates_bwd_body);

/// The GRU gate arithmetic of DreamerV2's cell as a candle op (parts (B, 3n), h (B, n)).
#[derive(Clone, Copy, Debug)]
pub struct GruGatesOp {
    pub update_bias: f32,
}

fn gates_dims(p: &[usize], h: &[usize]) -> Result<(usize, usize)> {
    match (p, h) {
        (&[b, n3], &[b2, n]) if b == b2 && n3 == 3 * n && n > 0 => Ok((b, n)),
        _ => bail!("reverie gru_gates: parts {p:?} and h {h:?} must be (B, 3n) and (B, n)"),
    }
}

impl CustomOp2 for GruGatesOp {
    fn name(&self) -> &'static str {
        "reverie-gru-gates"
    }
    fn cpu_fwd(
        &self,
        sp: &CpuStorage,
        lp: &Layout,
        sh: &CpuStorage,
        lh: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, n) = gates_dims(lp.dims(), lh.dims())?;
        let (p, h) = (cpu_slice(sp, lp)?, cpu_slice(sh, lh)?);
        let ub = self.update_bias;
        let mut out = vec![0.0f32; h.len()];
        match par_row_chunk(p.len(), 3 * n) {
            None => gates_fwd(p, h, n, ub, &mut out),
            Some(rows) => out
                .par_chunks_mut(rows * n)
                .zip(p.par_chunks(rows * 3 * n).zip(h.par_chunks(rows * n)))
                .for_each(|(oc, (pc, hc))| gates_fwd(pc, hc, n, ub, oc)),
        }
        Ok((CpuStorage::F32(out), lh.shape().clone()))
    }
    fn bwd(
        &self,
        p: &Tensor,
        h: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (_, n) = gates_dims(p.dims(), h.dims())?;
        let (gp, gh) = with_f32(p, |ps| {
            with_f32(h, |hs| {
                with_f32(gy, |gys| {
                    let ub = self.update_bias;
                    let mut gp = vec![0.0f32; ps.len()];
                    let mut gh = vec![0.0f32; hs.len()];
                    match par_row_chunk(ps.len(), 3 * n) {
                        None => gates_bwd(ps, hs, n, ub, gys, &mut gp, &mut gh),
                        Some(rows) => {
                            let (c, c3) = (rows * n, rows * 3 * n);
                            gp.par_chunks_mut(c3)
                                .zip(gh.par_chunks_mut(c))
                                .zip(ps.par_chunks(c3).zip(hs.par_chunks(c)))
                                .zip(gys.par_chunks(c))
                                .for_each(|(((gpc, ghc), (pc, hc)), gyc)| {
                                    gates_bwd(pc, hc, n, ub, gyc, gpc, ghc)
                                })
                        }
                    }
                    (gp, gh)
                })
            })
        })???;
        let gp = p
            .track_op()
            .then(|| from_vec(gp, p.dims(), p))
            .transpose()?;
        let gh = h
            .track_op()
            .then(|| from_vec(gh, h.dims(), h))
            .transpose()?;
        Ok((gp, gh))
    }
}

/// h' from the normalised parts and h (see the module docs).
pub fn gru_gates(parts: &Tensor, h: &Tensor, update_bias: f64) -> Result<Tensor> {
    parts.contiguous()?.apply_op2(
        &h.contiguous()?,
        GruGatesOp {
            update_bias: update_bias as f32,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{assert_close, grads_of};
    use crate::rng::Rng;
    use candle_core::{Device, Var, D};

    fn ref_ln(x: &Tensor, g: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + eps)?.sqrt()?)?
            .broadcast_mul(g)?
            .broadcast_add(b)
    }

    fn ref_sigmoid(x: &Tensor) -> Result<Tensor> {
        (x.affine(0.5, 0.0)?.tanh()? + 1.0)?.affine(0.5, 0.0)
    }

    #[test]
    fn kernels_layer_norm_matches_candle_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(40);
        // 150×601 is above the size that runs in parallel row blocks (the last one short).
        for (rows, n) in [(1, 1), (2, 3), (7, 13), (16, 600), (3, 1001), (150, 601)] {
            let x = Var::from_tensor(&(rng.normal_tensor((rows, n), &dev)? * 3.0)?)?;
            let g = Var::from_tensor(&rng.normal_tensor(n, &dev)?)?;
            let b = Var::from_tensor(&rng.normal_tensor(n, &dev)?)?;
            let fast = layer_norm(&x, &g, &b, 1e-3)?;
            let refr = ref_ln(&x, &g, &b, 1e-3)?;
            let what = format!("{rows}x{n}");
            assert_close(&format!("{what} fwd"), &fast, &refr, 2e-6)?;
            let r = rng.normal_tensor((rows, n), &dev)?;
            let gf = grads_of(&(fast * &r)?, &[&x, &g, &b])?;
            let gr = grads_of(&(refr * &r)?, &[&x, &g, &b])?;
            for (i, name) in ["dx", "dγ", "dβ"].iter().enumerate() {
                // n = 1 has an identically zero dx (compared absolutely); n = 2 has one that
                // is zero up to eps, so it is left out.
                assert_close(&format!("{what} {name}"), &gf[i], &gr[i], 1e-5)?;
            }
        }
        Ok(())
    }

    #[test]
    fn kernels_gru_gates_match_candle_forward_and_backward() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(41);
        for (b, n) in [(1, 1), (3, 5), (16, 200), (9, 33), (130, 201)] {
            let p = Var::from_tensor(&(rng.normal_tensor((b, 3 * n), &dev)? * 2.0)?)?;
            let h = Var::from_tensor(&rng.normal_tensor((b, n), &dev)?)?;
            let fast = gru_gates(&p, &h, -1.0)?;
            let reset = ref_sigmoid(&p.narrow(1, 0, n)?)?;
            let cand = (reset * p.narrow(1, n, n)?)?.tanh()?;
            let upd = ref_sigmoid(&(p.narrow(1, 2 * n, n)? - 1.0)?)?;
            let refr = ((&upd * cand)? + (upd.affine(-1.0, 1.0)? * h.as_tensor())?)?;
            let what = format!("{b}x{n}");
            assert_close(&format!("{what} fwd"), &fast, &refr, 1e-6)?;
            let r = rng.normal_tensor((b, n), &dev)?;
            let gf = grads_of(&(fast * &r)?, &[&p, &h])?;
            let gr = grads_of(&(refr * &r)?, &[&p, &h])?;
            assert_close(&format!("{what} dp"), &gf[0], &gr[0], 2e-6)?;
            assert_close(&format!("{what} dh"), &gf[1], &gr[1], 2e-6)?;
        }
        Ok(())
    }
}
