//! An inference path with no autograd for Dyna-MPC-shaped planning.
//!
//! Its building blocks ([`Dense`], [`DeterNet`], [`PriorNet::prior_step`], [`MlpNet`]) are what
//! the acting engine ([`super::act`]) and the planner plugins' model calls
//! ([`super::imagine`]) run on. [`MppiLoop`] is the W4 workload (BENCHMARKS.md,
//! "Workloads W1–W4") on them, the loop that benchmark times against its
//! PyTorch twin (`cargo bench -p reverie-nn --bench kernels -- w4`); it is not a planner in
//! the plugin sense (the SDK's `Planner` trait, the host's `plugin::Planner`): the plugins plan
//! with their own CEM core instead.
//!
//! [`MppiLoop::plan`] runs MPPI / CEM over N candidate action sequences of horizon H: each
//! iteration samples actions, rolls all N latents through the RSSM prior (LN-GRU + prior head +
//! one-hot sample), scores them with the reward MLP on all H·N features plus γ^H·critic(last),
//! and refits the action mean/std on the top-k elites with softmax weights. Everything works on
//! buffers allocated once per shape (inside the loop only the action noise is allocated, once
//! per iteration), every Linear is one GEMM
//! over all candidates, and the elementwise steps are fused (bias + ELU, LN, GRU gates).
//!
//! The stochastic state is never materialised: it is kept as the 32 class indices of its
//! groups, so a Linear over [stoch, ·] is the sum of 32 weight rows plus a GEMM over the dense
//! rest (img_in: 32 + 6 rows instead of 1030; the reward and critic's first layer: 32 rows + a
//! 200-wide GEMM instead of 1224). That cuts the planner's multiply-adds by about 40%.
//!
//! With several threads, a step over many rows (the prior step, a head) is cut into one
//! contiguous block of rows per thread and each block runs the whole step — GEMMs, the fused
//! elementwise steps and the sampling — on its own ([`par_rows`]): only the GEMMs would spread
//! over the pool otherwise, and the rest of the step would run on one thread between them.
//! Every row's arithmetic is the same however the rows are cut, so results do not depend on
//! the thread count.

use candle_core::{Result, Tensor};

use super::elu::elu1;
use super::gemm::{sgemm_par, sgemm_prepacked, Mat, PackedB, PAR_MACS};
use super::math::{argmax, dispatch, ln_pos};
use super::rnn::{gates_fwd, ln_fwd};
use super::with_f32;
use crate::layers::{Linear, LnGru, Mlp};
use crate::precision::{round_in_place, Precision};
use crate::rng::Rng;

fn host(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Copies `t`'s data into `dst` (same element count), without allocating.
pub(super) fn copy_into(t: &Tensor, dst: &mut [f32]) -> Result<()> {
    let fits = with_f32(t, |s| {
        let fits = s.len() == dst.len();
        if fits {
            dst.copy_from_slice(s);
        }
        fits
    })?;
    if !fits {
        candle_core::bail!("copy_into: {:?} into {} elements", t.dims(), dst.len());
    }
    Ok(())
}

/// A Linear's weights on the host: w (k × n) row-major, b (n), and w packed for the GEMM tiles
/// (None on CPUs without AVX2 and FMA). At the Linear's bf16 precision, `w` is held rounded.
#[derive(Clone, Debug)]
pub struct Dense {
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    pub k: usize,
    pub n: usize,
    prec: Precision,
    packed: Option<PackedB>,
}

impl Dense {
    pub fn from_linear(l: &Linear) -> Result<Self> {
        let (k, n) = l.w.dims2()?;
        let b = match &l.b {
            Some(b) => host(b)?,
            None => vec![0.0; n],
        };
        let mut w = host(&l.w)?;
        if l.prec == Precision::Bf16 {
            round_in_place(&mut w);
        }
        Ok(Dense {
            packed: PackedB::new(&w, k, n, l.prec),
            w,
            b,
            k,
            n,
            prec: l.prec,
        })
    }

    /// Copies the weights of a Linear of the same shape and precision (no allocation).
    pub fn copy_from(&mut self, l: &Linear) -> Result<()> {
        copy_into(&l.w, &mut self.w)?;
        if self.prec == Precision::Bf16 {
            round_in_place(&mut self.w);
        }
        if let Some(p) = &mut self.packed {
            p.pack(&self.w);
        }
        match &l.b {
            Some(b) => copy_into(b, &mut self.b),
            None => {
                self.b.fill(0.0);
                Ok(())
            }
        }
    }

    /// out (m × n) = b + Σ_g w[g·classes + idx[i, g]]: the Linear over the one-hot block (the
    /// first groups·classes input rows) given by its indices.
    pub(super) fn sparse_rows(&self, idx: &[u32], groups: usize, classes: usize, out: &mut [f32]) {
        let n = self.n;
        for (row, ids) in out.chunks_exact_mut(n).zip(idx.chunks_exact(groups)) {
            row.copy_from_slice(&self.b);
            for (g, &c) in ids.iter().enumerate() {
                let j = g * classes + c as usize;
                for (o, &v) in row.iter_mut().zip(&self.w[j * n..(j + 1) * n]) {
                    *o += v;
                }
            }
        }
    }

    /// out (m × n) += x (m × kk) · w[row0 .. row0 + kk]; allocates nothing on AVX2 machines.
    pub(super) fn gemm_rows(&self, x: &[f32], m: usize, row0: usize, kk: usize, out: &mut [f32]) {
        let n = self.n;
        match &self.packed {
            Some(p) => sgemm_prepacked(m, out, n, x, kk, p, row0, kk),
            None => {
                let w = &self.w[row0 * n..(row0 + kk) * n];
                sgemm_par(
                    self.prec,
                    m,
                    n,
                    kk,
                    out,
                    n,
                    true,
                    Mat::rm(x, kk),
                    Mat::rm(w, n),
                );
            }
        }
    }

    /// out (m × n) = b + x (m × k) · w.
    pub(super) fn affine(&self, x: &[f32], m: usize, out: &mut [f32]) {
        for row in out.chunks_exact_mut(self.n) {
            row.copy_from_slice(&self.b);
        }
        self.gemm_rows(x, m, 0, self.k, out);
    }
}

/// Row-indexed buffers that can be cut in two after a row (for [`par_rows`]).
pub(super) trait SplitRows: Send + Sized {
    fn split_rows(self, rows: usize) -> (Self, Self);
}

/// Fewest rows worth a block of their own.
const MIN_BLOCK_ROWS: usize = 16;

/// Rows per block for a step over m rows of `macs_per_row` multiply-adds each: one block per
/// thread of rayon's pool, or all m rows in one when the step is small or there is one thread.
pub(super) fn block_rows(m: usize, macs_per_row: usize) -> usize {
    let threads = rayon::current_num_threads();
    if threads <= 1 || m * macs_per_row < PAR_MACS || m < 2 * MIN_BLOCK_ROWS {
        m
    } else {
        m.div_ceil(threads).max(MIN_BLOCK_ROWS)
    }
}

/// Runs `f(block, rows)` on blocks of at most `per` of the m rows of `b`, the blocks in
/// parallel through `rayon::join` (which allocates nothing inside the pool).
pub(super) fn par_rows<B: SplitRows>(b: B, m: usize, per: usize, f: &(impl Fn(B, usize) + Sync)) {
    if m <= per {
        return f(b, m);
    }
    let first = m.div_ceil(per) / 2 * per;
    let (lo, hi) = b.split_rows(first);
    rayon::join(
        || par_rows(lo, first, per, f),
        || par_rows(hi, m - first, per, f),
    );
}

/// `s` (rows of `width`) cut after row `rows`.
pub(super) fn cut<T>(s: &[T], rows: usize, width: usize) -> (&[T], &[T]) {
    s.split_at(rows * width)
}

/// As [`cut`], mutable.
pub(super) fn cut_mut<T>(s: &mut [T], rows: usize, width: usize) -> (&mut [T], &mut [T]) {
    s.split_at_mut(rows * width)
}

#[inline(always)]
fn elu_inplace_body(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = elu1(*v);
    }
}
dispatch!(pub(super) fn elu_inplace(x: &mut [f32]) => elu_inplace_body);

/// One-hot Gumbel-max sampling from logits (m × groups·classes) with uniforms u, to indices.
#[inline(always)]
fn sample_body(logits: &[f32], u: &[f32], classes: usize, idx: &mut [u32]) {
    assert!(classes <= 1024, "at most 1024 classes");
    // Perturb a whole block first (a branch-free loop that vectorises), then take the argmaxes.
    const BLOCK: usize = 1024;
    let mut tmp = [0.0f32; BLOCK];
    let rows_per = (BLOCK / classes).max(1);
    for ((lb, ub), ob) in logits
        .chunks(rows_per * classes)
        .zip(u.chunks(rows_per * classes))
        .zip(idx.chunks_mut(rows_per))
    {
        let t = &mut tmp[..lb.len()];
        for ((o, &l), &uv) in t.iter_mut().zip(lb).zip(ub) {
            *o = l - ln_pos(-ln_pos(uv.clamp(1e-6, 1.0 - 1e-6)));
        }
        for (o, row) in ob.iter_mut().zip(t.chunks_exact(classes)) {
            *o = argmax(row) as u32;
        }
    }
}
dispatch!(pub(super) fn sample_idx(logits: &[f32], u: &[f32], classes: usize, idx: &mut [u32]) => sample_body);

/// The RSSM's deterministic transition on the host: h' = LN-GRU(ELU(img_in([stoch, action])), h).
#[derive(Clone, Debug)]
pub struct DeterNet {
    pub img_in: Dense,
    pub gru: Dense,
    pub ln_g: Vec<f32>,
    pub ln_b: Vec<f32>,
    pub ln_eps: f32,
    pub update_bias: f32,
    pub groups: usize,
    pub classes: usize,
    pub deter: usize,
    pub hidden: usize,
    pub action: usize,
}

impl DeterNet {
    pub fn new(img_in: &Linear, cell: &LnGru, groups: usize, classes: usize) -> Result<Self> {
        let img_in = Dense::from_linear(img_in)?;
        Ok(DeterNet {
            action: img_in.k - groups * classes,
            hidden: img_in.n,
            img_in,
            gru: Dense::from_linear(&cell.lin)?,
            ln_g: host(&cell.ln.gamma)?,
            ln_b: host(&cell.ln.beta)?,
            ln_eps: cell.ln.eps as f32,
            update_bias: cell.update_bias as f32,
            groups,
            classes,
            deter: cell.size,
        })
    }

    /// Copies the weights of layers of the same shapes (no allocation).
    pub fn copy_from(&mut self, img_in: &Linear, cell: &LnGru) -> Result<()> {
        self.img_in.copy_from(img_in)?;
        self.gru.copy_from(&cell.lin)?;
        copy_into(&cell.ln.gamma, &mut self.ln_g)?;
        copy_into(&cell.ln.beta, &mut self.ln_b)
    }

    /// next (m × deter) from the stoch indices `idx` (m × groups; None: an all-zero stoch),
    /// actions (m × action) and prev (m × deter). Scratch: x (m × hidden), parts and normed
    /// (m × 3·deter).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn step(
        &self,
        idx: Option<&[u32]>,
        acts: &[f32],
        prev: &[f32],
        m: usize,
        x: &mut [f32],
        parts: &mut [f32],
        normed: &mut [f32],
        next: &mut [f32],
    ) {
        let (d, stoch) = (self.deter, self.groups * self.classes);
        // x = ELU(img_in([stoch, action])): 32 weight rows + the action rows.
        match idx {
            Some(idx) => self.img_in.sparse_rows(idx, self.groups, self.classes, x),
            None => x
                .chunks_exact_mut(self.hidden)
                .for_each(|r| r.copy_from_slice(&self.img_in.b)),
        }
        self.img_in.gemm_rows(acts, m, stoch, self.action, x);
        elu_inplace(x);
        // parts = LN([x, h] @ W + b): two GEMMs instead of a concatenation.
        for row in parts.chunks_exact_mut(3 * d) {
            row.copy_from_slice(&self.gru.b);
        }
        self.gru.gemm_rows(x, m, 0, self.hidden, parts);
        self.gru.gemm_rows(prev, m, self.hidden, d, parts);
        ln_fwd(parts, &self.ln_g, &self.ln_b, self.ln_eps, normed);
        gates_fwd(normed, prev, d, self.update_bias, next);
    }
}

/// The RSSM prior step on the host: the transition ([`DeterNet`]) and the prior head that gives
/// the next one-hot sample ([`PriorNet::prior_step`]). A building block only, not
/// [`super::imagine::ImagineNet`], the planner's whole model (this prior, the reward, critic and
/// actor, and the buffers of its calls).
#[derive(Clone, Debug)]
pub struct PriorNet {
    pub trans: DeterNet,
    pub img_out: Dense,
    pub img_dist: Dense,
}

/// The scratch of one prior step over m rows ([`PriorNet::prior_step`]).
#[derive(Clone, Debug, Default)]
pub struct PriorScratch {
    rows: usize,
    x: Vec<f32>,
    parts: Vec<f32>,
    normed: Vec<f32>,
    y: Vec<f32>,
    logits: Vec<f32>,
    u: Vec<f32>,
}

impl PriorScratch {
    /// Sized for m rows of `net`.
    pub fn new(net: &PriorNet, m: usize) -> Self {
        let mut s = PriorScratch::default();
        s.ensure(net, m);
        s
    }

    /// Grows the buffers to m rows (allocates only when m exceeds every earlier size).
    pub fn ensure(&mut self, net: &PriorNet, m: usize) {
        if m <= self.rows {
            return;
        }
        let t = &net.trans;
        let stoch = t.groups * t.classes;
        self.x.resize(m * t.hidden, 0.0);
        self.parts.resize(m * 3 * t.deter, 0.0);
        self.normed.resize(m * 3 * t.deter, 0.0);
        self.y.resize(m * net.img_out.n, 0.0);
        self.logits.resize(m * stoch, 0.0);
        self.u.resize(m * stoch, 0.0);
        self.rows = m;
    }
}

impl PriorNet {
    pub fn new(
        img_in: &Linear,
        cell: &LnGru,
        img_out: &Linear,
        img_dist: &Linear,
        groups: usize,
        classes: usize,
    ) -> Result<Self> {
        Ok(PriorNet {
            trans: DeterNet::new(img_in, cell, groups, classes)?,
            img_out: Dense::from_linear(img_out)?,
            img_dist: Dense::from_linear(img_dist)?,
        })
    }

    /// Copies the weights of layers of the same shapes (no allocation).
    pub fn copy_from(
        &mut self,
        img_in: &Linear,
        cell: &LnGru,
        img_out: &Linear,
        img_dist: &Linear,
    ) -> Result<()> {
        self.trans.copy_from(img_in, cell)?;
        self.img_out.copy_from(img_out)?;
        self.img_dist.copy_from(img_dist)
    }

    /// One prior step of m rows: from the stoch indices `idx` (m × groups), actions `acts`
    /// (m × action) and `prev` (m × deter) to `next` (m × deter) and its one-hot sample
    /// `next_idx` (m × groups), drawing m·groups·classes uniforms from `rng` row by row (the
    /// candle `img_step`'s draws). `s` is sized for at least m rows. Large steps run in row
    /// blocks over rayon's pool.
    #[allow(clippy::too_many_arguments)]
    pub fn prior_step(
        &self,
        idx: &[u32],
        acts: &[f32],
        prev: &[f32],
        m: usize,
        s: &mut PriorScratch,
        rng: &mut Rng,
        next: &mut [f32],
        next_idx: &mut [u32],
    ) {
        let t = &self.trans;
        let (g, stoch, d) = (t.groups, t.groups * t.classes, t.deter);
        let u = &mut s.u[..m * stoch];
        for v in u.iter_mut() {
            *v = rng.uniform();
        }
        let rows = PriorRows {
            net: self,
            idx: &idx[..m * g],
            acts: &acts[..m * t.action],
            prev: &prev[..m * d],
            u: &s.u[..m * stoch],
            x: &mut s.x[..m * t.hidden],
            parts: &mut s.parts[..m * 3 * d],
            normed: &mut s.normed[..m * 3 * d],
            y: &mut s.y[..m * self.img_out.n],
            logits: &mut s.logits[..m * stoch],
            next: &mut next[..m * d],
            next_idx: &mut next_idx[..m * g],
        };
        let macs =
            t.gru.k * t.gru.n + self.img_out.k * self.img_out.n + self.img_dist.k * self.img_dist.n;
        par_rows(rows, m, block_rows(m, macs), &|b: PriorRows, m| {
            t.step(
                Some(b.idx),
                b.acts,
                b.prev,
                m,
                b.x,
                b.parts,
                b.normed,
                b.next,
            );
            self.img_out.affine(b.next, m, b.y);
            elu_inplace(b.y);
            self.img_dist.affine(b.y, m, b.logits);
            sample_idx(b.logits, b.u, t.classes, b.next_idx);
        });
    }
}

/// The buffers of a prior step's rows ([`PriorNet::prior_step`]).
struct PriorRows<'a> {
    net: &'a PriorNet,
    idx: &'a [u32],
    acts: &'a [f32],
    prev: &'a [f32],
    u: &'a [f32],
    x: &'a mut [f32],
    parts: &'a mut [f32],
    normed: &'a mut [f32],
    y: &'a mut [f32],
    logits: &'a mut [f32],
    next: &'a mut [f32],
    next_idx: &'a mut [u32],
}

impl SplitRows for PriorRows<'_> {
    fn split_rows(self, r: usize) -> (Self, Self) {
        let t = &self.net.trans;
        let (g, d, stoch) = (t.groups, t.deter, t.groups * t.classes);
        let (idx, idx2) = cut(self.idx, r, g);
        let (acts, acts2) = cut(self.acts, r, t.action);
        let (prev, prev2) = cut(self.prev, r, d);
        let (u, u2) = cut(self.u, r, stoch);
        let (x, x2) = cut_mut(self.x, r, t.hidden);
        let (parts, parts2) = cut_mut(self.parts, r, 3 * d);
        let (normed, normed2) = cut_mut(self.normed, r, 3 * d);
        let (y, y2) = cut_mut(self.y, r, self.net.img_out.n);
        let (logits, logits2) = cut_mut(self.logits, r, stoch);
        let (next, next2) = cut_mut(self.next, r, d);
        let (next_idx, next_idx2) = cut_mut(self.next_idx, r, g);
        let net = self.net;
        (
            PriorRows {
                net,
                idx,
                acts,
                prev,
                u,
                x,
                parts,
                normed,
                y,
                logits,
                next,
                next_idx,
            },
            PriorRows {
                net,
                idx: idx2,
                acts: acts2,
                prev: prev2,
                u: u2,
                x: x2,
                parts: parts2,
                normed: normed2,
                y: y2,
                logits: logits2,
                next: next2,
                next_idx: next_idx2,
            },
        )
    }
}

/// An MLP (ELU hidden layers, optional linear output) on the host.
#[derive(Clone, Debug)]
pub struct MlpNet {
    pub layers: Vec<Dense>,
    pub out: Option<Dense>,
}

impl MlpNet {
    pub fn new(m: &Mlp) -> Result<Self> {
        let layers = m
            .layers
            .iter()
            .map(Dense::from_linear)
            .collect::<Result<Vec<_>>>()?;
        let out = m.out.as_ref().map(Dense::from_linear).transpose()?;
        Ok(MlpNet { layers, out })
    }

    /// Copies the weights of an MLP of the same shapes (no allocation).
    pub fn copy_from(&mut self, m: &Mlp) -> Result<()> {
        for (d, l) in self.layers.iter_mut().zip(&m.layers) {
            d.copy_from(l)?;
        }
        match (&mut self.out, &m.out) {
            (Some(d), Some(l)) => d.copy_from(l),
            _ => Ok(()),
        }
    }

    /// Width of the hidden layers.
    pub fn units(&self) -> usize {
        self.layers[0].n
    }

    /// The hidden layers on features [one-hot(idx), deter] (m rows, idx m × groups); the result
    /// is in the returned one of h1, h2 (scratch of at least m × units each).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn hidden_onehot<'a>(
        &self,
        idx: &[u32],
        deter: &[f32],
        m: usize,
        groups: usize,
        classes: usize,
        h1: &'a mut [f32],
        h2: &'a mut [f32],
    ) -> &'a [f32] {
        let first = &self.layers[0];
        let (u, stoch) = (first.n, groups * classes);
        let (h1, h2) = (&mut h1[..m * u], &mut h2[..m * u]);
        first.sparse_rows(idx, groups, classes, h1);
        first.gemm_rows(deter, m, stoch, first.k - stoch, h1);
        elu_inplace(h1);
        self.deeper(m, h1, h2)
    }

    /// The hidden layers on dense inputs x (m × k); as [`Self::hidden_onehot`].
    pub(super) fn hidden_dense<'a>(
        &self,
        x: &[f32],
        m: usize,
        h1: &'a mut [f32],
        h2: &'a mut [f32],
    ) -> &'a [f32] {
        let u = self.units();
        let (h1, h2) = (&mut h1[..m * u], &mut h2[..m * u]);
        self.layers[0].affine(x, m, h1);
        elu_inplace(h1);
        self.deeper(m, h1, h2)
    }

    /// Layers 1.. from layer 0's output in `a`.
    fn deeper<'a>(&self, m: usize, mut a: &'a mut [f32], mut b: &'a mut [f32]) -> &'a [f32] {
        for l in &self.layers[1..] {
            l.affine(a, m, b);
            elu_inplace(b);
            std::mem::swap(&mut a, &mut b);
        }
        a
    }

    /// out (m) for features [one-hot(idx), deter] through an output layer of width 1; h1, h2
    /// scratch (m × units). Large calls run in row blocks over rayon's pool.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run(
        &self,
        idx: &[u32],
        deter: &[f32],
        m: usize,
        net: &DeterNet,
        h1: &mut [f32],
        h2: &mut [f32],
        out: &mut [f32],
    ) {
        let (g, d, u) = (net.groups, net.deter, self.units());
        let rows = HeadRows {
            widths: (g, d, u),
            idx: &idx[..m * g],
            deter: &deter[..m * d],
            h1: &mut h1[..m * u],
            h2: &mut h2[..m * u],
            out: &mut out[..m],
        };
        let macs: usize = self.layers.iter().map(|l| l.k * l.n).sum();
        par_rows(rows, m, block_rows(m, macs), &|b: HeadRows, m| {
            let a = self.hidden_onehot(b.idx, b.deter, m, g, net.classes, b.h1, b.h2);
            // Output width 1: a dot product per row.
            let o = self.out.as_ref().expect("a head with an output layer");
            for (r, row) in b.out.iter_mut().zip(a.chunks_exact(o.k)) {
                *r = o.b[0] + super::math::dot(row, &o.w[..o.k]);
            }
        });
    }
}

/// The buffers of a head's rows ([`MlpNet::run`]); widths (groups, deter, units).
struct HeadRows<'a> {
    widths: (usize, usize, usize),
    idx: &'a [u32],
    deter: &'a [f32],
    h1: &'a mut [f32],
    h2: &'a mut [f32],
    out: &'a mut [f32],
}

impl SplitRows for HeadRows<'_> {
    fn split_rows(self, r: usize) -> (Self, Self) {
        let (g, d, u) = self.widths;
        let (idx, idx2) = cut(self.idx, r, g);
        let (deter, deter2) = cut(self.deter, r, d);
        let (h1, h12) = cut_mut(self.h1, r, u);
        let (h2, h22) = cut_mut(self.h2, r, u);
        let (out, out2) = cut_mut(self.out, r, 1);
        let widths = self.widths;
        (
            HeadRows {
                widths,
                idx,
                deter,
                h1,
                h2,
                out,
            },
            HeadRows {
                widths,
                idx: idx2,
                deter: deter2,
                h1: h12,
                h2: h22,
                out: out2,
            },
        )
    }
}

/// MPPI settings (workload W4 of BENCHMARKS.md; the Dyna-MPC planner's defaults).
#[derive(Clone, Debug)]
pub struct MppiConfig {
    pub candidates: usize,
    pub horizon: usize,
    pub iterations: usize,
    pub elites: usize,
    pub temperature: f32,
    pub momentum: f32,
    pub min_std: f32,
    pub max_std: f32,
    pub gamma: f32,
}

impl Default for MppiConfig {
    fn default() -> Self {
        MppiConfig {
            candidates: 512,
            horizon: 5,
            iterations: 12,
            elites: 64,
            temperature: 0.5,
            momentum: 0.1,
            min_std: 0.05,
            max_std: 2.0,
            gamma: 0.99,
        }
    }
}

/// The W4 benchmark's MPPI loop with its buffers (sized for one config).
pub struct MppiLoop {
    pub net: PriorNet,
    pub reward: MlpNet,
    pub critic: MlpNet,
    pub cfg: MppiConfig,
    acts: Vec<f32>,
    idx: Vec<u32>,
    deters: Vec<f32>,
    prior: PriorScratch,
    h1: Vec<f32>,
    h2: Vec<f32>,
    r: Vec<f32>,
    v: Vec<f32>,
    ret: Vec<f32>,
    order: Vec<usize>,
}

impl MppiLoop {
    pub fn new(net: PriorNet, reward: MlpNet, critic: MlpNet, cfg: MppiConfig) -> Self {
        let (n, h) = (cfg.candidates, cfg.horizon);
        let units = reward.units().max(critic.units());
        let t = &net.trans;
        MppiLoop {
            acts: vec![0.0; h * n * t.action],
            idx: vec![0; (h + 1) * n * t.groups],
            deters: vec![0.0; (h + 1) * n * t.deter],
            prior: PriorScratch::new(&net, n),
            h1: vec![0.0; h * n * units],
            h2: vec![0.0; h * n * units],
            r: vec![0.0; h * n],
            v: vec![0.0; n],
            ret: vec![0.0; n],
            order: (0..n).collect(),
            net,
            reward,
            critic,
            cfg,
        }
    }

    /// One planning call from the state (deter (D), stoch indices (groups)); returns the
    /// first action of the final mean (A).
    pub fn plan(&mut self, deter0: &[f32], stoch0: &[u32], rng: &mut Rng) -> Vec<f32> {
        let c = self.cfg.clone();
        let (n, h, a) = (c.candidates, c.horizon, self.net.trans.action);
        let (d, g) = (self.net.trans.deter, self.net.trans.groups);
        let mut mean = vec![0.0f32; h * a];
        let mut std = vec![1.0f32; h * a];
        for i in 0..n {
            self.deters[i * d..(i + 1) * d].copy_from_slice(deter0);
            self.idx[i * g..(i + 1) * g].copy_from_slice(stoch0);
        }
        let disc: Vec<f32> = (0..h).map(|t| c.gamma.powi(t as i32)).collect();
        for _ in 0..c.iterations {
            // Drawn as `normal_vec` draws (Box-Muller pairs) so that the candle planning loop
            // on the same stream gives the same plan; the only allocation per iteration.
            let eps = rng.normal_vec(h * n * a);
            for t in 0..h {
                for i in 0..n {
                    for j in 0..a {
                        let q = (t * n + i) * a + j;
                        let v = mean[t * a + j] + std[t * a + j] * eps[q];
                        self.acts[q] = v.clamp(-1.0, 1.0);
                    }
                }
            }
            for t in 0..h {
                self.step(t, rng);
            }
            // Rewards of the H·N states after each step, critic of the last.
            self.reward.run(
                &self.idx[n * g..(h + 1) * n * g],
                &self.deters[n * d..(h + 1) * n * d],
                h * n,
                &self.net.trans,
                &mut self.h1,
                &mut self.h2,
                &mut self.r,
            );
            self.critic.run(
                &self.idx[h * n * g..(h + 1) * n * g],
                &self.deters[h * n * d..(h + 1) * n * d],
                n,
                &self.net.trans,
                &mut self.h1,
                &mut self.h2,
                &mut self.v,
            );
            let gh = c.gamma.powi(h as i32);
            for i in 0..n {
                let mut s = gh * self.v[i];
                for (t, &dt) in disc.iter().enumerate() {
                    s += dt * self.r[t * n + i];
                }
                self.ret[i] = s;
            }
            // Top-k elites and their softmax weights.
            let ret = &self.ret;
            let k = c.elites.min(n);
            self.order.iter_mut().enumerate().for_each(|(i, o)| *o = i);
            self.order
                .select_nth_unstable_by(k - 1, |&x, &y| ret[y].total_cmp(&ret[x]));
            let el = &self.order[..k];
            let gmax = el.iter().map(|&i| ret[i]).fold(f32::NEG_INFINITY, f32::max);
            let mut w: Vec<f32> = el
                .iter()
                .map(|&i| (c.temperature * (ret[i] - gmax)).exp())
                .collect();
            let ws: f32 = w.iter().sum();
            w.iter_mut().for_each(|x| *x /= ws);
            for t in 0..h {
                for j in 0..a {
                    let at = |e: usize| self.acts[(t * n + e) * a + j];
                    let m: f32 = el.iter().zip(&w).map(|(&e, &we)| we * at(e)).sum();
                    let var: f32 = el
                        .iter()
                        .zip(&w)
                        .map(|(&e, &we)| we * (at(e) - m) * (at(e) - m))
                        .sum();
                    let q = t * a + j;
                    mean[q] = c.momentum * mean[q] + (1.0 - c.momentum) * m;
                    std[q] = var.sqrt().clamp(c.min_std, c.max_std);
                }
            }
        }
        mean[..a].to_vec()
    }

    /// Prior step t for all candidates: state slot t → slot t + 1.
    fn step(&mut self, t: usize, rng: &mut Rng) {
        let trans = &self.net.trans;
        let (n, a) = (self.cfg.candidates, trans.action);
        let (d, g) = (trans.deter, trans.groups);
        let (prev, next) = self.deters.split_at_mut((t + 1) * n * d);
        let (idx, next_idx) = self.idx.split_at_mut((t + 1) * n * g);
        self.net.prior_step(
            &idx[t * n * g..],
            &self.acts[t * n * a..(t + 1) * n * a],
            &prev[t * n * d..],
            n,
            &mut self.prior,
            rng,
            &mut next[..n * d],
            &mut next_idx[..n * g],
        );
    }
}

/// The class index of each group of a one-hot vector (groups × classes): each group's argmax
/// (the first on ties), with no check that the vector is one-hot.
pub fn onehot_indices(onehot: &[f32], classes: usize) -> Vec<u32> {
    onehot
        .chunks_exact(classes)
        .map(|r| {
            r.iter()
                .enumerate()
                .fold((0usize, f32::NEG_INFINITY), |b, (i, &v)| {
                    if v > b.1 {
                        (i, v)
                    } else {
                        b
                    }
                })
                .0 as u32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dist::onehot_sample;
    use crate::params::{ParamStore, Vb};
    use candle_core::{Device, D};

    /// A prior step and a reward head (`layers` hidden layers of `units`) with random weights,
    /// for sizes (groups, classes, deter, hidden, action).
    fn random_nets(
        seed: u64,
        (g, cl, d, hid, a): (usize, usize, usize, usize, usize),
        units: usize,
        layers: usize,
    ) -> Result<(PriorNet, Mlp)> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(seed);
        let mut store = ParamStore::new();
        let mut vb = Vb::trainable(&mut store, &mut rng, &dev);
        let img_in = Linear::new(&mut vb.pp("i"), g * cl + a, hid, true)?;
        let cell = LnGru::new(&mut vb.pp("c"), hid, d, 1e-3)?;
        let img_out = Linear::new(&mut vb.pp("o"), d, hid, true)?;
        let img_dist = Linear::new(&mut vb.pp("d"), hid, g * cl, true)?;
        let reward = Mlp::new(&mut vb.pp("r"), g * cl + d, units, layers, Some(1))?;
        let net = PriorNet::new(&img_in, &cell, &img_out, &img_dist, g, cl)?;
        Ok((net, reward))
    }

    /// The host rollout equals the candle layers' img_step and heads on the same noise.
    #[test]
    fn kernels_mppi_loop_step_and_heads_match_the_candle_layers() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(70);
        let mut store = ParamStore::new();
        let (g, cl, d, hid, a, units, n) = (4, 5, 7, 6, 3, 9, 11);
        let mut vb = Vb::trainable(&mut store, &mut rng, &dev);
        let img_in = Linear::new(&mut vb.pp("i"), g * cl + a, hid, true)?;
        let cell = LnGru::new(&mut vb.pp("c"), hid, d, 1e-3)?;
        let img_out = Linear::new(&mut vb.pp("o"), d, hid, true)?;
        let img_dist = Linear::new(&mut vb.pp("d"), hid, g * cl, true)?;
        let reward = Mlp::new(&mut vb.pp("r"), g * cl + d, units, 3, Some(1))?;
        let net = PriorNet::new(&img_in, &cell, &img_out, &img_dist, g, cl)?;
        let cfg = MppiConfig {
            candidates: n,
            horizon: 1,
            iterations: 1,
            elites: 3,
            ..Default::default()
        };
        let mut p = MppiLoop::new(
            net.clone(),
            MlpNet::new(&reward)?,
            MlpNet::new(&reward)?,
            cfg,
        );
        // Random start states per candidate and random actions.
        let stoch_l = rng.normal_tensor((n, g, cl), &dev)?;
        let stoch_u = rng.uniform_tensor((n, g, cl), 0.0, 1.0, &dev)?;
        let stoch = onehot_sample(&stoch_l, &stoch_u)?.reshape((n, g * cl))?;
        let deter = rng.normal_tensor((n, d), &dev)?;
        let act = rng.uniform_tensor((n, a), -1.0, 1.0, &dev)?;
        p.idx[..n * g].copy_from_slice(&onehot_indices(&host(&stoch)?, cl));
        p.deters[..n * d].copy_from_slice(&host(&deter)?);
        p.acts[..n * a].copy_from_slice(&host(&act)?);
        let mut r1 = Rng::new(5);
        p.step(0, &mut r1);
        // candle: the same step with the layers.
        let x = crate::layers::elu(&img_in.forward(&Tensor::cat(&[&stoch, &act], 1)?)?)?;
        let h = cell.forward(&x, &deter)?;
        let y = crate::layers::elu(&img_out.forward(&h)?)?;
        let logits = img_dist.forward(&y)?.reshape((n, g, cl))?;
        let mut r2 = Rng::new(5);
        let u = r2.uniform_tensor((n, g, cl), 0.0, 1.0, &dev)?;
        let s = onehot_sample(&logits, &u)?;
        let want_h = host(&h)?;
        let got_h = &p.deters[n * d..2 * n * d];
        for (x, y) in got_h.iter().zip(&want_h) {
            assert!((x - y).abs() < 1e-5, "deter {x} vs {y}");
        }
        let want_idx: Vec<u32> = host(&s.argmax(D::Minus1)?.to_dtype(candle_core::DType::F32)?)?
            .iter()
            .map(|&v| v as u32)
            .collect();
        assert_eq!(&p.idx[n * g..2 * n * g], want_idx.as_slice());
        // Reward head on [one-hot, deter] of the new state.
        let feat = Tensor::cat(&[&s.reshape((n, g * cl))?, &h], 1)?;
        let want_r = host(&reward.forward(&feat)?)?;
        let mut out = vec![0.0f32; n];
        let (mut h1, mut h2) = (vec![0.0; n * units], vec![0.0; n * units]);
        p.reward.run(
            &p.idx[n * g..2 * n * g],
            &p.deters[n * d..2 * n * d],
            n,
            &p.net.trans,
            &mut h1,
            &mut h2,
            &mut out,
        );
        for (x, y) in out.iter().zip(&want_r) {
            assert!((x - y).abs() < 1e-5, "reward {x} vs {y}");
        }
        Ok(())
    }

    #[test]
    fn kernels_mppi_loop_gives_the_same_plan_on_any_number_of_threads() -> Result<()> {
        // Large enough that the prior steps and heads are cut into row blocks (above PAR_MACS),
        // on 3 threads so that the blocks are uneven; the plan must be bitwise the 1-thread one.
        let (g, cl, d) = (8, 16, 64);
        let (net, reward) = random_nets(72, (g, cl, d, 64, 3), 64, 3)?;
        let mut rng = Rng::new(73);
        let cfg = MppiConfig {
            candidates: 200,
            horizon: 3,
            iterations: 3,
            elites: 16,
            ..Default::default()
        };
        let macs = net.trans.gru.k * net.trans.gru.n;
        let deter0: Vec<f32> = rng.normal_vec(d);
        let stoch0: Vec<u32> = (0..g as u32).map(|i| i % cl as u32).collect();
        let plan_on = |threads: usize| -> Result<(Vec<f32>, MppiLoop, usize)> {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a thread pool");
            let mut p = MppiLoop::new(
                net.clone(),
                MlpNet::new(&reward)?,
                MlpNet::new(&reward)?,
                cfg.clone(),
            );
            let act = pool.install(|| p.plan(&deter0, &stoch0, &mut Rng::new(9)));
            let rows = pool.install(|| block_rows(cfg.candidates, macs));
            Ok((act, p, rows))
        };
        let (a1, p1, rows1) = plan_on(1)?;
        let (a3, p3, rows3) = plan_on(3)?;
        assert_eq!(
            (rows1, rows3),
            (200, 67),
            "one block on 1 thread, three on 3"
        );
        assert_eq!(a1, a3, "first action");
        assert_eq!(
            p1.deters, p3.deters,
            "deterministic states of the last iteration"
        );
        assert_eq!(p1.idx, p3.idx, "stochastic indices of the last iteration");
        Ok(())
    }

    #[test]
    fn kernels_mppi_loop_is_deterministic_and_bounded() -> Result<()> {
        // The planner returns a finite action in [-1, 1] of the right size, the same for the
        // same seed. (Equality with the candle planning loop is checked by the w4 bench.)
        let (d, a) = (5, 2);
        let (net, reward) = random_nets(71, (2, 3, d, 4, a), 8, 2)?;
        let cfg = MppiConfig {
            candidates: 40,
            horizon: 3,
            iterations: 4,
            elites: 8,
            ..Default::default()
        };
        let mk = || -> Result<MppiLoop> {
            Ok(MppiLoop::new(
                net.clone(),
                MlpNet::new(&reward)?,
                MlpNet::new(&reward)?,
                cfg.clone(),
            ))
        };
        let deter0 = vec![0.1f32; d];
        let stoch0 = vec![1u32, 2];
        let a1 = mk()?.plan(&deter0, &stoch0, &mut Rng::new(3));
        let a2 = mk()?.plan(&deter0, &stoch0, &mut Rng::new(3));
        assert_eq!(a1.len(), a);
        assert_eq!(a1, a2);
        assert!(a1.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
        Ok(())
    }
}
