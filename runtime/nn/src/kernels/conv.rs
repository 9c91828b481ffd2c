//! conv2d and conv_transpose2d (no padding, square kernel, any stride, with bias) as
//! im2col / col2im + GEMM, NCHW in and out.
//!
//! Both ops work on chunks of `nb` samples, with `nb · spatial ≈ COLS_TARGET` columns per GEMM,
//! so that late layers with tiny spatial maps (2×2, or the decoder's 1×1 input) still run
//! wide GEMMs instead of one GEMV per sample. Chunks run in parallel on rayon's pool; every
//! GEMM inside is single-threaded.
//!
//! Shapes. conv2d: x (N, C, H, W), w (O, C, k, k), b (O) → (N, O, Ho, Wo) with
//! Ho = (H − k)/s + 1. conv_transpose2d: x (N, Ci, H, W), w (Ci, Co, k, k), b (Co) →
//! (N, Co, Ho, Wo) with Ho = (H − 1)·s + k (torch's layouts).
//!
//! Backward: the weight and bias gradients always; the input gradient only when the input
//! tracks a graph (`Tensor::track_op`), so the encoder's first conv does not compute an image
//! gradient (candle's own backward computes one for every input, this one included).

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gemm::{sgemm, sgemm_unpacked, Mat};
use super::{cpu_slice, from_vec, with_f32};
use crate::precision::Precision;

/// Target number of GEMM columns per chunk (samples × output pixels).
const COLS_TARGET: usize = 256;

/// The geometry shared by im2col and col2im: a `big` image (c, h, w) and the `small` grid
/// (ho, wo) of kernel positions, k×k kernel, stride s.
#[derive(Clone, Copy, Debug)]
struct Geom {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    ho: usize,
    wo: usize,
}

impl Geom {
    fn big(&self) -> usize {
        self.c * self.h * self.w
    }
    fn small(&self) -> usize {
        self.ho * self.wo
    }
    fn rows(&self) -> usize {
        self.c * self.k * self.k
    }
}

/// cols[(c·k + ky)·k + kx][off + oy·wo + ox] = img[c][oy·s + ky][ox·s + kx]; `ld` = columns.
fn im2col(g: &Geom, img: &[f32], cols: &mut [f32], ld: usize, off: usize) {
    let (k, s, wo) = (g.k, g.s, g.wo);
    for c in 0..g.c {
        let plane = &img[c * g.h * g.w..(c + 1) * g.h * g.w];
        for ky in 0..k {
            for kx in 0..k {
                let row = (c * k + ky) * k + kx;
                let dst = &mut cols[row * ld + off..row * ld + off + g.small()];
                for oy in 0..g.ho {
                    let src = &plane[(oy * s + ky) * g.w + kx..];
                    let d = &mut dst[oy * wo..(oy + 1) * wo];
                    if s == 1 {
                        d.copy_from_slice(&src[..wo]);
                    } else {
                        for (ox, v) in d.iter_mut().enumerate() {
                            *v = src[ox * s];
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of `im2col`: img[c][oy·s + ky][ox·s + kx] += cols[row][off + oy·wo + ox].
fn col2im_add(g: &Geom, cols: &[f32], ld: usize, off: usize, img: &mut [f32]) {
    let (k, s, wo) = (g.k, g.s, g.wo);
    for c in 0..g.c {
        let plane = &mut img[c * g.h * g.w..(c + 1) * g.h * g.w];
        for ky in 0..k {
            for kx in 0..k {
                let row = (c * k + ky) * k + kx;
                let src = &cols[row * ld + off..row * ld + off + g.small()];
                for oy in 0..g.ho {
                    let base = (oy * s + ky) * g.w + kx;
                    let sr = &src[oy * wo..(oy + 1) * wo];
                    if s == 1 {
                        for (d, v) in plane[base..base + wo].iter_mut().zip(sr) {
                            *d += v;
                        }
                    } else {
                        for (ox, v) in sr.iter().enumerate() {
                            plane[base + ox * s] += v;
                        }
                    }
                }
            }
        }
    }
}

fn chunk_len(n: usize, cols_per_sample: usize) -> usize {
    COLS_TARGET
        .div_ceil(cols_per_sample.max(1))
        .clamp(1, n.max(1))
}

/// Gathers `nbj` samples of (ch, p) maps from a batch-major buffer into (ch, nbj·p).
fn gather(src: &[f32], ch: usize, p: usize, nbj: usize, dst: &mut [f32]) {
    let q = nbj * p;
    for j in 0..nbj {
        for c in 0..ch {
            dst[c * q + j * p..c * q + (j + 1) * p]
                .copy_from_slice(&src[(j * ch + c) * p..(j * ch + c + 1) * p]);
        }
    }
}

/// The inverse of `gather`: (ch, nbj·p) → batch-major (nbj, ch, p).
fn scatter(src: &[f32], ch: usize, p: usize, nbj: usize, dst: &mut [f32]) {
    let q = nbj * p;
    for j in 0..nbj {
        for c in 0..ch {
            dst[(j * ch + c) * p..(j * ch + c + 1) * p]
                .copy_from_slice(&src[c * q + j * p..c * q + (j + 1) * p]);
        }
    }
}

/// A raw pointer that rayon tasks may share; each task writes a disjoint range.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: only used to hand disjoint sub-slices of one buffer to parallel tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// SAFETY: the caller guarantees `[off, off + len)` is in bounds and that no other live
    /// slice overlaps it.
    unsafe fn slice<'a>(self, off: usize, len: usize) -> &'a mut [f32] {
        std::slice::from_raw_parts_mut(self.0.add(off), len)
    }
}

/// Per-task gradient accumulators plus scratch.
struct Acc {
    gw: Vec<f32>,
    gb: Vec<f32>,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

fn merge(mut x: Acc, y: Acc) -> Acc {
    for (a, b) in x.gw.iter_mut().zip(&y.gw) {
        *a += b;
    }
    for (a, b) in x.gb.iter_mut().zip(&y.gb) {
        *a += b;
    }
    x
}

fn add_channel_sums(gb: &mut [f32], g: &[f32], ch: usize, p: usize, nbj: usize) {
    for j in 0..nbj {
        for (c, s) in gb.iter_mut().enumerate().take(ch) {
            *s += g[(j * ch + c) * p..(j * ch + c + 1) * p]
                .iter()
                .sum::<f32>();
        }
    }
}

// ---------------------------------------------------------------------------------------------
// conv2d

#[derive(Clone, Copy, Debug)]
pub(super) struct ConvShape {
    n: usize,
    o: usize,
    g: Geom,
}

pub(super) fn conv_shape(x: &[usize], w: &[usize], stride: usize) -> Result<ConvShape> {
    let (&[n, c, h, wd], &[o, c2, k, k2]) = (x, w) else {
        bail!("reverie conv2d: x {x:?} and w {w:?} must be rank 4")
    };
    if c != c2 || k != k2 || k > h || k > wd || stride == 0 {
        bail!("reverie conv2d: x {x:?}, w {w:?}, stride {stride} do not fit");
    }
    let g = Geom {
        c,
        h,
        w: wd,
        k,
        s: stride,
        ho: (h - k) / stride + 1,
        wo: (wd - k) / stride + 1,
    };
    Ok(ConvShape { n, o, g })
}

impl ConvShape {
    /// Output elements per sample (o · ho · wo).
    pub(super) fn out_len(&self) -> usize {
        self.o * self.g.small()
    }
    /// The output of one sample, (o, ho, wo).
    pub(super) fn out_dims(&self) -> (usize, usize, usize) {
        (self.o, self.g.ho, self.g.wo)
    }
    /// im2col scratch for one sample (c·k·k · ho·wo).
    pub(super) fn cols_len(&self) -> usize {
        self.g.rows() * self.g.small()
    }
}

/// conv2d + bias of the `ych.len() / out_len` samples in `xs` into `ych` (batch-major), with
/// scratch `cols` (rows × samples·p) and, for more than one sample, `tmp` (o × samples·p).
#[allow(clippy::too_many_arguments)]
pub(super) fn conv2d_chunk(
    prec: Precision,
    sh: &ConvShape,
    xs: &[f32],
    w: &[f32],
    b: &[f32],
    ych: &mut [f32],
    cols: &mut [f32],
    tmp: &mut [f32],
) {
    let (o, g) = (sh.o, sh.g);
    let (p, rows, xsz) = (g.small(), g.rows(), g.big());
    let nbj = ych.len() / (o * p);
    let q = nbj * p;
    for j in 0..nbj {
        im2col(&g, &xs[j * xsz..(j + 1) * xsz], cols, q, j * p);
    }
    let out: &mut [f32] = if nbj == 1 { ych } else { &mut tmp[..o * q] };
    for (oc, row) in out.chunks_mut(q).enumerate() {
        row.fill(b[oc]);
    }
    if nbj == 1 {
        // One sample (acting, or a large map): small enough to skip packing, and so allocation.
        sgemm_unpacked(prec, o, q, rows, out, q, w, rows, cols, q);
    } else {
        sgemm(
            prec,
            o,
            q,
            rows,
            out,
            q,
            true,
            Mat::rm(w, rows),
            Mat::rm(cols, q),
        );
    }
    if nbj > 1 {
        scatter(&tmp[..o * q], o, p, nbj, ych);
    }
}

fn conv2d_fwd(prec: Precision, sh: &ConvShape, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
    let (n, o, g) = (sh.n, sh.o, sh.g);
    let (p, rows, xsz) = (g.small(), g.rows(), g.big());
    let nb = chunk_len(n, p);
    let mut y = vec![0.0f32; n * o * p];
    y.par_chunks_mut(nb * o * p).enumerate().for_each_init(
        || (vec![0.0f32; rows * nb * p], vec![0.0f32; o * nb * p]),
        |(cols, tmp), (ci, ych)| conv2d_chunk(prec, sh, &x[ci * nb * xsz..], w, b, ych, cols, tmp),
    );
    y
}

/// (dx if wanted, dw, db).
fn conv2d_bwd(
    prec: Precision,
    sh: &ConvShape,
    x: &[f32],
    w: &[f32],
    gy: &[f32],
    need_dx: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let (n, o, g) = (sh.n, sh.o, sh.g);
    let (p, rows, xsz) = (g.small(), g.rows(), g.big());
    let nb = chunk_len(n, p);
    let nchunks = n.div_ceil(nb);
    let mut dx = if need_dx {
        vec![0.0f32; n * xsz]
    } else {
        Vec::new()
    };
    let dxp = SendPtr(dx.as_mut_ptr());
    let acc = (0..nchunks)
        .into_par_iter()
        .fold(
            || Acc {
                gw: vec![0.0; o * rows],
                gb: vec![0.0; o],
                a: vec![0.0; rows * nb * p],
                b: vec![0.0; o * nb * p],
                c: if need_dx {
                    vec![0.0; rows * nb * p]
                } else {
                    Vec::new()
                },
            },
            |mut acc, ci| {
                let j0 = ci * nb;
                let nbj = nb.min(n - j0);
                let q = nbj * p;
                let xs = &x[j0 * xsz..(j0 + nbj) * xsz];
                let gys = &gy[j0 * o * p..(j0 + nbj) * o * p];
                for j in 0..nbj {
                    im2col(&g, &xs[j * xsz..(j + 1) * xsz], &mut acc.a, q, j * p);
                }
                let gyt: &[f32] = if nbj == 1 {
                    gys
                } else {
                    gather(gys, o, p, nbj, &mut acc.b);
                    &acc.b[..o * q]
                };
                add_channel_sums(&mut acc.gb, gys, o, p, nbj);
                // dW (o × rows) += gy (o × q) · colsᵀ (q × rows)
                sgemm(
                    prec,
                    o,
                    rows,
                    q,
                    &mut acc.gw,
                    rows,
                    true,
                    Mat::rm(gyt, q),
                    Mat::t(&acc.a, q),
                );
                if need_dx {
                    // dcols (rows × q) = Wᵀ (rows × o) · gy (o × q), then col2im.
                    sgemm(
                        prec,
                        rows,
                        q,
                        o,
                        &mut acc.c,
                        q,
                        false,
                        Mat::t(w, rows),
                        Mat::rm(gyt, q),
                    );
                    // SAFETY: chunk ci owns samples [j0, j0 + nbj) of dx, disjoint from
                    // every other chunk; dx outlives the parallel loop.
                    let dxs = unsafe { dxp.slice(j0 * xsz, nbj * xsz) };
                    for j in 0..nbj {
                        col2im_add(&g, &acc.c, q, j * p, &mut dxs[j * xsz..(j + 1) * xsz]);
                    }
                }
                acc
            },
        )
        .reduce_with(merge)
        .expect("at least one chunk");
    (need_dx.then_some(dx), acc.gw, acc.gb)
}

/// conv2d + bias as one candle op (x, w, b).
#[derive(Clone, Copy, Debug)]
pub struct Conv2dOp {
    pub stride: usize,
    pub prec: Precision,
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        "reverie-conv2d"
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
        let sh = conv_shape(lx.dims(), lw.dims(), self.stride)?;
        if lb.dims() != [sh.o] {
            bail!("reverie conv2d: bias {:?} for {} outputs", lb.dims(), sh.o);
        }
        let y = conv2d_fwd(
            self.prec,
            &sh,
            cpu_slice(sx, lx)?,
            cpu_slice(sw, lw)?,
            cpu_slice(sb, lb)?,
        );
        let shape = Shape::from((sh.n, sh.o, sh.g.ho, sh.g.wo));
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let sh = conv_shape(x.dims(), w.dims(), self.stride)?;
        let need_dx = x.track_op();
        let (dx, dw, db) = with_f32(x, |xs| {
            with_f32(w, |ws| {
                with_f32(gy, |gs| conv2d_bwd(self.prec, &sh, xs, ws, gs, need_dx))
            })
        })???;
        let dx = match dx {
            Some(v) => Some(from_vec(v, x.dims(), x)?),
            None => None,
        };
        let dw = w
            .track_op()
            .then(|| from_vec(dw, w.dims(), w))
            .transpose()?;
        let db = b
            .track_op()
            .then(|| from_vec(db, b.dims(), b))
            .transpose()?;
        Ok((dx, dw, db))
    }
}

// ---------------------------------------------------------------------------------------------
// conv_transpose2d

#[derive(Clone, Copy, Debug)]
struct ConvTShape {
    n: usize,
    /// input channels
    ci: usize,
    /// input spatial size
    h: usize,
    w: usize,
    /// big = the output image (co, ho, wo); small = the input grid (h, w)
    g: Geom,
}

fn convt_shape(x: &[usize], w: &[usize], stride: usize) -> Result<ConvTShape> {
    let (&[n, ci, h, wd], &[ci2, co, k, k2]) = (x, w) else {
        bail!("reverie conv_transpose2d: x {x:?} and w {w:?} must be rank 4")
    };
    if ci != ci2 || k != k2 || stride == 0 || h == 0 || wd == 0 {
        bail!("reverie conv_transpose2d: x {x:?}, w {w:?}, stride {stride} do not fit");
    }
    let g = Geom {
        c: co,
        h: (h - 1) * stride + k,
        w: (wd - 1) * stride + k,
        k,
        s: stride,
        ho: h,
        wo: wd,
    };
    Ok(ConvTShape { n, ci, h, w: wd, g })
}

fn convt_fwd(prec: Precision, sh: &ConvTShape, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
    let (n, ci, g) = (sh.n, sh.ci, sh.g);
    let pin = sh.h * sh.w;
    let (rows, ysz, plane) = (g.rows(), g.big(), g.h * g.w);
    let nb = chunk_len(n, pin);
    let mut y = vec![0.0f32; n * ysz];
    y.par_chunks_mut(nb * ysz).enumerate().for_each_init(
        || (vec![0.0f32; ci * nb * pin], vec![0.0f32; rows * nb * pin]),
        |(xg, cols), (chi, ych)| {
            let nbj = ych.len() / ysz;
            let q = nbj * pin;
            let xs = &x[chi * nb * ci * pin..(chi * nb + nbj) * ci * pin];
            let xm: &[f32] = if nbj == 1 {
                xs
            } else {
                gather(xs, ci, pin, nbj, xg);
                &xg[..ci * q]
            };
            // cols (rows × q) = Wᵀ (rows × ci) · x (ci × q)
            sgemm(
                prec,
                rows,
                q,
                ci,
                cols,
                q,
                false,
                Mat::t(w, rows),
                Mat::rm(xm, q),
            );
            for j in 0..nbj {
                let yj = &mut ych[j * ysz..(j + 1) * ysz];
                for (c, pl) in yj.chunks_mut(plane).enumerate() {
                    pl.fill(b[c]);
                }
                col2im_add(&g, cols, q, j * pin, yj);
            }
        },
    );
    y
}

fn convt_bwd(
    prec: Precision,
    sh: &ConvTShape,
    x: &[f32],
    w: &[f32],
    gy: &[f32],
    need_dx: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let (n, ci, g) = (sh.n, sh.ci, sh.g);
    let pin = sh.h * sh.w;
    let (rows, ysz, plane, xsz) = (g.rows(), g.big(), g.h * g.w, ci * pin);
    let nb = chunk_len(n, pin);
    let nchunks = n.div_ceil(nb);
    let mut dx = if need_dx {
        vec![0.0f32; n * xsz]
    } else {
        Vec::new()
    };
    let dxp = SendPtr(dx.as_mut_ptr());
    let acc = (0..nchunks)
        .into_par_iter()
        .fold(
            || Acc {
                gw: vec![0.0; ci * rows],
                gb: vec![0.0; g.c],
                a: vec![0.0; rows * nb * pin],
                b: vec![0.0; ci * nb * pin],
                c: if need_dx {
                    vec![0.0; ci * nb * pin]
                } else {
                    Vec::new()
                },
            },
            |mut acc, chi| {
                let j0 = chi * nb;
                let nbj = nb.min(n - j0);
                let q = nbj * pin;
                let gys = &gy[j0 * ysz..(j0 + nbj) * ysz];
                for j in 0..nbj {
                    im2col(&g, &gys[j * ysz..(j + 1) * ysz], &mut acc.a, q, j * pin);
                }
                add_channel_sums(&mut acc.gb, gys, g.c, plane, nbj);
                let xs = &x[j0 * xsz..(j0 + nbj) * xsz];
                let xm: &[f32] = if nbj == 1 {
                    xs
                } else {
                    gather(xs, ci, pin, nbj, &mut acc.b);
                    &acc.b[..ci * q]
                };
                // dW (ci × rows) += x (ci × q) · gcolsᵀ (q × rows)
                sgemm(
                    prec,
                    ci,
                    rows,
                    q,
                    &mut acc.gw,
                    rows,
                    true,
                    Mat::rm(xm, q),
                    Mat::t(&acc.a, q),
                );
                if need_dx {
                    // SAFETY: chunk chi owns samples [j0, j0 + nbj) of dx (disjoint).
                    let dxs = unsafe { dxp.slice(j0 * xsz, nbj * xsz) };
                    // dx (ci × q) = W (ci × rows) · gcols (rows × q)
                    let out: &mut [f32] = if nbj == 1 { dxs } else { &mut acc.c[..ci * q] };
                    sgemm(
                        prec,
                        ci,
                        q,
                        rows,
                        out,
                        q,
                        false,
                        Mat::rm(w, rows),
                        Mat::rm(&acc.a, q),
                    );
                    if nbj > 1 {
                        scatter(&acc.c[..ci * q], ci, pin, nbj, dxs);
                    }
                }
                acc
            },
        )
        .reduce_with(merge)
        .expect("at least one chunk");
    (need_dx.then_some(dx), acc.gw, acc.gb)
}

/// conv_transpose2d + bias as one candle op (x, w, b).
#[derive(Clone, Copy, Debug)]
pub struct ConvTranspose2dOp {
    pub stride: usize,
    pub prec: Precision,
}

impl CustomOp3 for ConvTranspose2dOp {
    fn name(&self) -> &'static str {
        "reverie-conv-transpose2d"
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
        let sh = convt_shape(lx.dims(), lw.dims(), self.stride)?;
        if lb.dims() != [sh.g.c] {
            bail!(
                "reverie conv_transpose2d: bias {:?} for {} outputs",
                lb.dims(),
                sh.g.c
            );
        }
        let y = convt_fwd(
            self.prec,
            &sh,
            cpu_slice(sx, lx)?,
            cpu_slice(sw, lw)?,
            cpu_slice(sb, lb)?,
        );
        let shape = Shape::from((sh.n, sh.g.c, sh.g.h, sh.g.w));
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let sh = convt_shape(x.dims(), w.dims(), self.stride)?;
        let need_dx = x.track_op();
        let (dx, dw, db) = with_f32(x, |xs| {
            with_f32(w, |ws| {
                with_f32(gy, |gs| convt_bwd(self.prec, &sh, xs, ws, gs, need_dx))
            })
        })???;
        let dx = match dx {
            Some(v) => Some(from_vec(v, x.dims(), x)?),
            None => None,
        };
        let dw = w
            .track_op()
            .then(|| from_vec(dw, w.dims(), w))
            .transpose()?;
        let db = b
            .track_op()
            .then(|| from_vec(db, b.dims(), b))
            .transpose()?;
        Ok((dx, dw, db))
    }
}

/// conv2d (no padding) + bias through the im2col/GEMM kernel, its products at precision
/// `prec`; f32 CPU tensors only (others go through candle).
pub fn conv2d(
    prec: Precision,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let b = b.contiguous()?;
    x.apply_op3(&w, &b, Conv2dOp { stride, prec })
}

/// conv_transpose2d (no padding, no output padding) + bias through the col2im/GEMM kernel.
pub fn conv_transpose2d(
    prec: Precision,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let b = b.contiguous()?;
    x.apply_op3(&w, &b, ConvTranspose2dOp { stride, prec })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{assert_close, grads_of};
    use crate::rng::Rng;
    use candle_core::{Device, Var};

    fn reference_conv(x: &Tensor, w: &Tensor, b: &Tensor, s: usize) -> Result<Tensor> {
        x.conv2d(w, 0, s, 1, 1)?
            .broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?)
    }

    fn reference_convt(x: &Tensor, w: &Tensor, b: &Tensor, s: usize) -> Result<Tensor> {
        x.conv_transpose2d(w, 0, 0, s, 1)?
            .broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?)
    }

    type Case = (usize, usize, usize, usize, usize, usize, usize);

    fn round16(t: &Tensor) -> Result<Tensor> {
        let v: Vec<f32> = t.flatten_all()?.to_vec1::<f32>()?;
        let v: Vec<f32> = v.into_iter().map(crate::precision::round_bf16).collect();
        Tensor::from_vec(v, t.dims(), t.device())
    }

    /// The kernel at `prec` against candle's f32 conv; at bf16, against candle's conv of the
    /// rounded x and w, with the rounded output gradient for dx and dw (db sums it unrounded).
    fn check(transpose: bool, prec: Precision, cases: &[Case]) -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(if transpose { 21 } else { 20 });
        let bf16 = prec == Precision::Bf16;
        let r16 = |t: &Tensor| if bf16 { round16(t) } else { Ok(t.clone()) };
        // (n, cin, h, w, cout, k, stride)
        for &(n, ci, h, wd, co, k, s) in cases {
            let x = Var::from_tensor(&rng.normal_tensor((n, ci, h, wd), &dev)?)?;
            let wshape = if transpose {
                (ci, co, k, k)
            } else {
                (co, ci, k, k)
            };
            let w = Var::from_tensor(&rng.normal_tensor(wshape, &dev)?)?;
            let b = Var::from_tensor(&rng.normal_tensor(co, &dev)?)?;
            let (xr, wr) = (Var::from_tensor(&r16(&x)?)?, Var::from_tensor(&r16(&w)?)?);
            let (fast, refr) = if transpose {
                (
                    conv_transpose2d(prec, &x, &w, &b, s)?,
                    reference_convt(&xr, &wr, &b, s)?,
                )
            } else {
                (
                    conv2d(prec, &x, &w, &b, s)?,
                    reference_conv(&xr, &wr, &b, s)?,
                )
            };
            let what = format!(
                "{prec} transpose={transpose} case {:?}",
                (n, ci, h, wd, co, k, s)
            );
            assert_close(&format!("{what} forward"), &fast, &refr, 1e-5)?;
            let r = rng.normal_tensor(fast.dims(), &dev)?;
            let gf = grads_of(&(fast * &r)?, &[&x, &w, &b])?;
            let gr = grads_of(&(refr * r16(&r)?)?, &[&xr, &wr])?;
            assert_close(&format!("{what} dx"), &gf[0], &gr[0], 1e-5)?;
            assert_close(&format!("{what} dw"), &gf[1], &gr[1], 1e-5)?;
            let db = r.sum((0, 2, 3))?;
            assert_close(&format!("{what} db"), &gf[2], &db, 1e-5)?;
        }
        Ok(())
    }

    #[test]
    fn kernels_conv2d_matches_candle_forward_and_backward() -> Result<()> {
        check(
            false,
            Precision::Fp32,
            &[
                (1, 1, 4, 4, 1, 4, 2),
                (3, 3, 17, 13, 5, 4, 2),
                (2, 4, 9, 9, 3, 3, 1),
                (5, 2, 11, 8, 7, 2, 3),
                (40, 6, 6, 6, 9, 4, 2), // 2×2 outputs: several samples per chunk
                (2, 3, 64, 64, 4, 4, 2),
            ],
        )
    }

    #[test]
    fn kernels_conv_transpose2d_matches_candle_forward_and_backward() -> Result<()> {
        check(
            true,
            Precision::Fp32,
            &[
                (1, 1, 1, 1, 1, 1, 1),
                (3, 7, 1, 1, 4, 5, 2), // the decoder's 1×1 input
                (2, 3, 5, 4, 5, 5, 2),
                (3, 4, 6, 7, 2, 3, 1),
                (2, 2, 4, 3, 3, 2, 3),
                (70, 5, 2, 2, 3, 6, 2),
            ],
        )
    }

    #[test]
    fn kernels_conv_bf16_products_round_their_operands() -> Result<()> {
        // One sample per chunk (the unpacked product), several, and the decoder's 1×1 input.
        check(
            false,
            Precision::Bf16,
            &[(1, 3, 17, 13, 5, 4, 2), (40, 6, 6, 6, 9, 4, 2)],
        )?;
        check(
            true,
            Precision::Bf16,
            &[(3, 7, 1, 1, 4, 5, 2), (70, 5, 2, 2, 3, 6, 2)],
        )
    }

    #[test]
    fn kernels_conv_skips_the_gradient_of_an_untracked_input() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(22);
        let x = rng.normal_tensor((2, 3, 10, 10), &dev)?; // plain tensor: no graph
        let w = Var::from_tensor(&rng.normal_tensor((4, 3, 4, 4), &dev)?)?;
        let b = Var::from_tensor(&rng.normal_tensor(4, &dev)?)?;
        let g = conv2d(Precision::Fp32, &x, &w, &b, 2)?
            .sum_all()?
            .backward()?;
        assert!(g.get(&x).is_none());
        assert!(g.get(&w).is_some() && g.get(&b).is_some());
        let wt = Var::from_tensor(&rng.normal_tensor((3, 4, 4, 4), &dev)?)?;
        let g = conv_transpose2d(Precision::Fp32, &x, &wt, &b, 2)?
            .sum_all()?
            .backward()?;
        assert!(g.get(&x).is_none());
        assert!(g.get(&wt).is_some());
        Ok(())
    }
}
