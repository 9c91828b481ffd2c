//! The acting step without autograd: one observation in, one action out.
//!
//! [`ActNet::step`] is the candle acting path (`Dreamer::act`: encoder, `Rssm::obs_step`, actor)
//! on host buffers allocated at construction: the encoder (MLP, or the conv stack through the
//! same im2col + GEMM code as the candle conv op), the RSSM transition from (stoch, action,
//! deter) with the `is_first` reset, the posterior head over [deter, embed], the one-hot
//! Gumbel-max sample kept as indices (the Linears over [stoch, ·] sum 32 weight rows), the
//! actor MLP on [stoch, deter] and the truncated-normal action: its mean, or a sample.
//!
//! Random draws are those of the candle path, in the same order (groups·classes uniforms for
//! the sample, then, when exploring, `action` normals as Box-Muller pairs), so an acting
//! trajectory is the same function of the seed on both paths.

use candle_core::{bail, Result};

use super::conv::{conv2d_chunk, conv_shape, ConvShape};
use super::math::{sigmoid, tanh};
use super::plan::{
    block_rows, copy_into, cut, cut_mut, elu_inplace, par_rows, sample_idx, Dense, DeterNet,
    MlpNet, SplitRows,
};
use crate::dist::TruncNormal;
use crate::layers::{Conv2d, Linear, LnGru, Mlp};
use crate::precision::Precision;
use crate::rng::Rng;

/// The encoder's candle layers.
pub enum EncoderLayers<'a> {
    /// Conv + ELU layers on one (channels, height, width) image, flattened C, H, W at the end.
    Cnn {
        convs: &'a [Conv2d],
        input: [usize; 3],
    },
    /// An MLP without output layer on the state vector.
    Mlp(&'a Mlp),
}

/// The candle layers one acting step reads (views of the variables).
pub struct ActLayers<'a> {
    pub encoder: EncoderLayers<'a>,
    pub img_in: &'a Linear,
    pub cell: &'a LnGru,
    pub obs_out: &'a Linear,
    pub obs_dist: &'a Linear,
    pub groups: usize,
    pub classes: usize,
    /// The actor's hidden MLP and its mean and std heads.
    pub actor: &'a Mlp,
    pub actor_mean: &'a Linear,
    pub actor_std: &'a Linear,
    pub min_std: f32,
}

/// The actor on the host: an ELU MLP on [one-hot stoch, deter] and its truncated-normal head,
/// μ = tanh(mean), σ = 2·sigmoid(std/2) + min_std.
#[derive(Clone, Debug)]
pub struct ActorNet {
    pub mlp: MlpNet,
    pub mean: Dense,
    pub std: Dense,
    pub min_std: f32,
}

/// The scratch of [`ActorNet::act`] over m rows.
#[derive(Clone, Debug, Default)]
pub struct ActorScratch {
    rows: usize,
    h1: Vec<f32>,
    h2: Vec<f32>,
    mu: Vec<f32>,
    sd: Vec<f32>,
}

impl ActorScratch {
    /// Grows the buffers to m rows of `net` (allocates only when m exceeds every earlier size).
    pub fn ensure(&mut self, net: &ActorNet, m: usize) {
        if m <= self.rows {
            return;
        }
        let (u, a) = (net.mlp.units(), net.mean.n);
        self.h1.resize(m * u, 0.0);
        self.h2.resize(m * u, 0.0);
        self.mu.resize(m * a, 0.0);
        self.sd.resize(m * a, 0.0);
        self.rows = m;
    }
}

impl ActorNet {
    pub fn new(mlp: &Mlp, mean: &Linear, std: &Linear, min_std: f32) -> Result<Self> {
        Ok(ActorNet {
            mlp: MlpNet::new(mlp)?,
            mean: Dense::from_linear(mean)?,
            std: Dense::from_linear(std)?,
            min_std,
        })
    }

    /// Copies the weights of layers of the same shapes (no allocation).
    pub fn copy_from(
        &mut self,
        mlp: &Mlp,
        mean: &Linear,
        std: &Linear,
        min_std: f32,
    ) -> Result<()> {
        self.mlp.copy_from(mlp)?;
        self.mean.copy_from(mean)?;
        self.std.copy_from(std)?;
        self.min_std = min_std;
        Ok(())
    }

    /// Actions `out` (m × A) on the features [one-hot(idx), deter] of m rows: the mean, or with
    /// `eps` (m × A standard normals) the sample μ + σ·ε clamped inside (−1, 1) as
    /// [`TruncNormal`] samples. `s` is sized for at least m rows. Large calls run in row blocks
    /// over rayon's pool.
    #[allow(clippy::too_many_arguments)]
    pub fn act(
        &self,
        idx: &[u32],
        deter: &[f32],
        m: usize,
        (groups, classes): (usize, usize),
        eps: Option<&[f32]>,
        s: &mut ActorScratch,
        out: &mut [f32],
    ) {
        let (a, u) = (self.mean.n, self.mlp.units());
        let d = self.mlp.layers[0].k - groups * classes;
        let rows = ActorRows {
            widths: (groups, d, u, a),
            idx: &idx[..m * groups],
            deter: &deter[..m * d],
            eps: eps.map(|e| &e[..m * a]),
            h1: &mut s.h1[..m * u],
            h2: &mut s.h2[..m * u],
            mu: &mut s.mu[..m * a],
            sd: &mut s.sd[..m * a],
            out: &mut out[..m * a],
        };
        let macs = self.mlp.layers.iter().map(|l| l.k * l.n).sum::<usize>() + 2 * u * a;
        par_rows(rows, m, block_rows(m, macs), &|b: ActorRows, m| {
            let h = self
                .mlp
                .hidden_onehot(b.idx, b.deter, m, groups, classes, b.h1, b.h2);
            self.mean.affine(h, m, b.mu);
            match b.eps {
                None => {
                    for (o, &v) in b.out.iter_mut().zip(&*b.mu) {
                        *o = tanh(v);
                    }
                }
                Some(eps) => {
                    self.std.affine(h, m, b.sd);
                    let (lo, hi) = (
                        (-1.0 + TruncNormal::EPS) as f32,
                        (1.0 - TruncNormal::EPS) as f32,
                    );
                    let rows = b.out.iter_mut().zip(&*b.mu).zip(&*b.sd).zip(eps);
                    for (((o, &m), &sv), &e) in rows {
                        let sv = 2.0 * sigmoid(0.5 * sv) + self.min_std;
                        *o = (tanh(m) + sv * e).clamp(lo, hi);
                    }
                }
            }
        });
    }
}

/// The buffers of the actor's rows ([`ActorNet::act`]); widths (groups, deter, units, action).
struct ActorRows<'a> {
    widths: (usize, usize, usize, usize),
    idx: &'a [u32],
    deter: &'a [f32],
    eps: Option<&'a [f32]>,
    h1: &'a mut [f32],
    h2: &'a mut [f32],
    mu: &'a mut [f32],
    sd: &'a mut [f32],
    out: &'a mut [f32],
}

impl SplitRows for ActorRows<'_> {
    fn split_rows(self, r: usize) -> (Self, Self) {
        let (g, d, u, a) = self.widths;
        let (idx, idx2) = cut(self.idx, r, g);
        let (deter, deter2) = cut(self.deter, r, d);
        let (eps, eps2) = match self.eps {
            Some(e) => {
                let (x, y) = cut(e, r, a);
                (Some(x), Some(y))
            }
            None => (None, None),
        };
        let (h1, h12) = cut_mut(self.h1, r, u);
        let (h2, h22) = cut_mut(self.h2, r, u);
        let (mu, mu2) = cut_mut(self.mu, r, a);
        let (sd, sd2) = cut_mut(self.sd, r, a);
        let (out, out2) = cut_mut(self.out, r, a);
        let widths = self.widths;
        (
            ActorRows {
                widths,
                idx,
                deter,
                eps,
                h1,
                h2,
                mu,
                sd,
                out,
            },
            ActorRows {
                widths,
                idx: idx2,
                deter: deter2,
                eps: eps2,
                h1: h12,
                h2: h22,
                mu: mu2,
                sd: sd2,
                out: out2,
            },
        )
    }
}

/// A conv2d layer of one sample on the host.
struct ConvNet {
    w: Vec<f32>,
    b: Vec<f32>,
    shape: ConvShape,
    prec: Precision,
}

enum EncoderNet {
    Cnn(Vec<ConvNet>),
    Mlp(MlpNet),
}

/// The acting state carried between steps: the last posterior and the action sent.
#[derive(Clone, Debug)]
pub struct ActLatent {
    pub deter: Vec<f32>,
    /// The class index of each group of the one-hot stoch (meaningless while `zero_stoch`).
    pub stoch: Vec<u32>,
    /// The initial state's stoch is all zeros, which no index list can say.
    pub zero_stoch: bool,
    pub action: Vec<f32>,
}

/// The acting network's host weights and every buffer of a step.
pub struct ActNet {
    encoder: EncoderNet,
    trans: DeterNet,
    obs_out: Dense,
    obs_dist: Dense,
    actor: ActorNet,
    embed: usize,
    /// Encoder activations (ping-pong) and the im2col scratch.
    enc: [Vec<f32>; 2],
    cols: Vec<f32>,
    x: Vec<f32>,
    parts: Vec<f32>,
    normed: Vec<f32>,
    next: Vec<f32>,
    y: Vec<f32>,
    logits: Vec<f32>,
    u: Vec<f32>,
    scratch: ActorScratch,
    eps: Vec<f32>,
}

impl ActNet {
    pub fn new(l: &ActLayers) -> Result<Self> {
        let (encoder, embed, enc_len, cols_len) = match &l.encoder {
            EncoderLayers::Cnn { convs, input } => {
                let mut nets = Vec::with_capacity(convs.len());
                let (mut dims, mut widest, mut cols) = (*input, 0, 0);
                for c in convs.iter() {
                    let [ch, h, w] = dims;
                    let shape = conv_shape(&[1, ch, h, w], c.w.dims(), c.stride)?;
                    let (o, ho, wo) = shape.out_dims();
                    dims = [o, ho, wo];
                    widest = widest.max(shape.out_len());
                    cols = cols.max(shape.cols_len());
                    nets.push(ConvNet {
                        w: vec![0.0; c.w.elem_count()],
                        b: vec![0.0; c.b.elem_count()],
                        shape,
                        prec: c.prec,
                    });
                }
                let embed = dims.iter().product();
                (EncoderNet::Cnn(nets), embed, widest, cols)
            }
            EncoderLayers::Mlp(m) => {
                let net = MlpNet::new(m)?;
                let u = net.units();
                (EncoderNet::Mlp(net), u, u, 0)
            }
        };
        let trans = DeterNet::new(l.img_in, l.cell, l.groups, l.classes)?;
        let actor = ActorNet::new(l.actor, l.actor_mean, l.actor_std, l.min_std)?;
        let (d, stoch, a) = (trans.deter, l.groups * l.classes, trans.action);
        if l.obs_out.in_dim() != d + embed {
            bail!(
                "acting: obs_out takes {} inputs, deter + embed is {}",
                l.obs_out.in_dim(),
                d + embed
            );
        }
        let mut scratch = ActorScratch::default();
        scratch.ensure(&actor, 1);
        let mut net = ActNet {
            enc: [vec![0.0; enc_len], vec![0.0; enc_len]],
            cols: vec![0.0; cols_len],
            x: vec![0.0; trans.hidden],
            parts: vec![0.0; 3 * d],
            normed: vec![0.0; 3 * d],
            next: vec![0.0; d],
            y: vec![0.0; l.obs_out.out_dim()],
            logits: vec![0.0; stoch],
            u: vec![0.0; stoch],
            scratch,
            eps: vec![0.0; a],
            encoder,
            trans,
            obs_out: Dense::from_linear(l.obs_out)?,
            obs_dist: Dense::from_linear(l.obs_dist)?,
            actor,
            embed,
        };
        net.copy_weights(l)?;
        Ok(net)
    }

    /// Copies the current weights of the same layers into the host buffers (no allocation).
    /// Measured (`cargo bench -p reverie --bench update -- act`, 1 thread, load ≈ 5 on 2 vCPUs):
    /// 0.10 ms (cpu-state), 0.24 ms (cpu), 1.5–2.0 ms (urlb-pixels, ≈ 3 M parameters); once per
    /// update, which takes seconds.
    pub fn copy_weights(&mut self, l: &ActLayers) -> Result<()> {
        match (&mut self.encoder, &l.encoder) {
            (EncoderNet::Cnn(nets), EncoderLayers::Cnn { convs, .. }) => {
                for (n, c) in nets.iter_mut().zip(convs.iter()) {
                    copy_into(&c.w, &mut n.w)?;
                    copy_into(&c.b, &mut n.b)?;
                }
            }
            (EncoderNet::Mlp(n), EncoderLayers::Mlp(m)) => n.copy_from(m)?,
            _ => bail!("acting: the encoder kind changed"),
        }
        self.trans.copy_from(l.img_in, l.cell)?;
        self.obs_out.copy_from(l.obs_out)?;
        self.obs_dist.copy_from(l.obs_dist)?;
        self.actor
            .copy_from(l.actor, l.actor_mean, l.actor_std, l.min_std)
    }

    /// The state before the first observation (zeros, as `Rssm::initial`).
    pub fn initial(&self) -> ActLatent {
        ActLatent {
            deter: vec![0.0; self.trans.deter],
            stoch: vec![0; self.trans.groups],
            zero_stoch: true,
            action: vec![0.0; self.trans.action],
        }
    }

    /// One step from the pre-processed observation `obs` (C·H·W pixels or the state vector):
    /// posterior update of `s`, then the actor's sample (`explore`) or mean into `s.action`.
    pub fn step(
        &mut self,
        obs: &[f32],
        is_first: bool,
        explore: bool,
        rng: &mut Rng,
        s: &mut ActLatent,
    ) {
        self.observe(obs, is_first, rng, s);
        let eps = explore.then(|| {
            rng.normal_fill(&mut self.eps);
            &self.eps[..]
        });
        let shape = (self.trans.groups, self.trans.classes);
        let (idx, deter) = (&s.stoch[..], &s.deter[..]);
        self.actor
            .act(idx, deter, 1, shape, eps, &mut self.scratch, &mut s.action);
    }

    /// The posterior update of a step, without choosing an action: `s.deter` and `s.stoch` from
    /// `obs` and the last action `s.action` (zeroed with the state when `is_first`). A planner
    /// then chooses the action from the new posterior and writes it into `s.action`.
    pub fn observe(&mut self, obs: &[f32], is_first: bool, rng: &mut Rng, s: &mut ActLatent) {
        let ActNet {
            encoder,
            trans,
            obs_out,
            obs_dist,
            embed,
            enc,
            cols,
            x,
            parts,
            normed,
            next,
            y,
            logits,
            u,
            ..
        } = self;
        if is_first {
            s.deter.fill(0.0);
            s.action.fill(0.0);
            s.zero_stoch = true;
        }
        let [e0, e1] = enc;
        let emb: &[f32] = match encoder {
            EncoderNet::Cnn(nets) => {
                let (mut src, mut dst) = (e0, e1);
                for (i, c) in nets.iter().enumerate() {
                    let input: &[f32] = if i == 0 { obs } else { &src[..] };
                    let out = &mut dst[..c.shape.out_len()];
                    conv2d_chunk(c.prec, &c.shape, input, &c.w, &c.b, out, cols, &mut []);
                    elu_inplace(out);
                    std::mem::swap(&mut src, &mut dst);
                }
                &src[..*embed]
            }
            EncoderNet::Mlp(m) => m.hidden_dense(obs, 1, e0, e1),
        };
        let stoch = (!s.zero_stoch).then_some(&s.stoch[..]);
        trans.step(stoch, &s.action, &s.deter, 1, x, parts, normed, next);
        // Posterior logits from [deter, embed], and the sample.
        let d = trans.deter;
        y.copy_from_slice(&obs_out.b);
        obs_out.gemm_rows(next, 1, 0, d, y);
        obs_out.gemm_rows(emb, 1, d, *embed, y);
        elu_inplace(y);
        obs_dist.affine(y, 1, logits);
        for v in u.iter_mut() {
            *v = rng.uniform();
        }
        sample_idx(logits, u, trans.classes, &mut s.stoch);
        s.zero_stoch = false;
        s.deter.copy_from_slice(next);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{ParamStore, Vb};
    use candle_core::Device;

    #[test]
    fn kernels_actor_gives_the_same_actions_on_any_number_of_threads() -> Result<()> {
        // 300 rows of a 3×64 actor: above PAR_MACS, so 3 threads cut them into uneven blocks;
        // the sampled actions must be bitwise those of one thread.
        let dev = Device::Cpu;
        let mut rng = Rng::new(73);
        let mut store = ParamStore::new();
        let (g, cl, d, units, a, m) = (8, 16, 64, 64, 3, 300);
        let mut vb = Vb::trainable(&mut store, &mut rng, &dev);
        let mlp = Mlp::new(&mut vb.pp("h"), g * cl + d, units, 3, None)?;
        let mean = Linear::new(&mut vb.pp("m"), units, a, true)?;
        let std = Linear::new(&mut vb.pp("s"), units, a, true)?;
        let net = ActorNet::new(&mlp, &mean, &std, 0.1)?;
        let idx: Vec<u32> = (0..m * g).map(|_| rng.below(cl as u64) as u32).collect();
        let deter = rng.normal_vec(m * d);
        let eps = rng.normal_vec(m * a);
        let act_on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a thread pool");
            let mut s = ActorScratch::default();
            s.ensure(&net, m);
            let mut out = vec![0.0f32; m * a];
            pool.install(|| net.act(&idx, &deter, m, (g, cl), Some(&eps), &mut s, &mut out));
            let macs = net.mlp.layers.iter().map(|l| l.k * l.n).sum::<usize>() + 2 * units * a;
            (out, pool.install(|| block_rows(m, macs)))
        };
        let ((one, rows1), (three, rows3)) = (act_on(1), act_on(3));
        assert_eq!(
            (rows1, rows3),
            (300, 100),
            "one block on 1 thread, three on 3"
        );
        assert!(one.iter().all(|v| v.is_finite() && v.abs() < 1.0));
        assert_eq!(one, three);
        Ok(())
    }
}
