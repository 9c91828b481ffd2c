//! Workloads W1–W4 (defined in BENCHMARKS.md, "Workloads W1–W4"; the shapes of their PyTorch
//! twin, `torch_reference.py`) written with reverie-nn's layers, timed with the kernels on
//! (`--mode fast`) or with candle's reference ops (`--mode ref`, i.e.
//! `kernels::set_enabled(false)`), plus a GEMM peak probe.
//!
//!     cargo bench -p reverie-nn --bench kernels -- <w1|w1layers|w2|w3|w4|peak|convgemm> [--mode fast|ref]
//!         [--reps N] [--warmup N] [--batch N] [--depth 48] [--cands 512] ...
//!
//! Threads: set RAYON_NUM_THREADS (and CANDLE_NUM_THREADS) in the environment. The workload runs on
//! a worker of rayon's pool, as training does (`--in-pool 0`: on the main thread).
//! Prints one JSON line per measurement, like the torch script: fw, bench, variant, threads,
//! median_ms, min_ms, reps, all_ms, and `gmacs` (multiply-adds of one call, ×1e9).
//! `scripts/bench_kernels.py` interleaves these runs with the torch reference.

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor};
use reverie_nn::dist::{categorical_kl, onehot_sample, onehot_st};
use reverie_nn::kernels::{self, gemm::Mat};
use reverie_nn::layers::{elu, sigmoid};
use reverie_nn::{
    Adam, AdamConfig, Conv2d, ConvTranspose2d, Linear, LnGru, Mlp, ParamStore, Precision, Rng,
    ScanLinear, Vb,
};

const S: usize = 32;
const C: usize = 32;
const STOCH: usize = S * C;
const ACT: usize = 6;
const EMBED: usize = 1536;

struct Args(HashMap<String, String>);

impl Args {
    fn get(&self, k: &str, d: usize) -> usize {
        self.0.get(k).map_or(d, |v| v.parse().expect(k))
    }
    fn s(&self, k: &str, d: &str) -> String {
        self.0.get(k).cloned().unwrap_or_else(|| d.to_string())
    }
}

fn threads() -> String {
    std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into())
}

fn bench(warm: usize, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    for _ in 0..warm {
        f()?;
    }
    let mut ts = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        ts.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(ts)
}

fn report(mode: &str, b: &str, v: &str, macs: f64, ts: &[f64]) {
    let mut s = ts.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let med = if s.len() % 2 == 1 {
        s[s.len() / 2]
    } else {
        0.5 * (s[s.len() / 2 - 1] + s[s.len() / 2])
    };
    let all: Vec<String> = ts.iter().map(|t| format!("{t:.1}")).collect();
    println!(
        "{{\"fw\": \"candle-{mode}\", \"bench\": \"{b}\", \"variant\": \"{v}\", \"threads\": \"{}\", \"median_ms\": {med:.4}, \"min_ms\": {:.4}, \"reps\": {}, \"gmacs\": {:.4}, \"all_ms\": [{}]}}",
        threads(),
        s[0],
        s.len(),
        macs / 1e9,
        all.join(", ")
    );
}

fn adam(store: &ParamStore, lr: f64) -> Result<Adam> {
    Adam::new(
        store.vars().to_vec(),
        AdamConfig {
            lr,
            eps: 1e-5,
            clip: 100.0,
            wd: 1e-6,
            ..Default::default()
        },
    )
}

fn sync(t: &Tensor) -> Result<f32> {
    t.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()
}

// ---------------------------------------------------------------------------------------------
// W1: conv encoder / decoder

struct Ae {
    enc: Vec<Conv2d>,
    lin: Linear,
    dec: Vec<ConvTranspose2d>,
    d: usize,
}

impl Ae {
    fn new(vb: &mut Vb, d: usize) -> Result<Self> {
        let ch = [3, d, 2 * d, 4 * d, 8 * d];
        let mut enc = Vec::new();
        for i in 0..4 {
            enc.push(Conv2d::new(
                &mut vb.pp(&format!("c{i}")),
                ch[i],
                ch[i + 1],
                4,
                2,
            )?);
        }
        let lin = Linear::new(&mut vb.pp("lin"), 32 * d, 32 * d, true)?;
        let dch = [32 * d, 4 * d, 2 * d, d, 3];
        let ks = [5, 5, 6, 6];
        let mut dec = Vec::new();
        for i in 0..4 {
            dec.push(ConvTranspose2d::new(
                &mut vb.pp(&format!("t{i}")),
                dch[i],
                dch[i + 1],
                ks[i],
                2,
            )?);
        }
        Ok(Ae { enc, lin, dec, d })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for c in &self.enc {
            h = elu(&c.forward(&h)?)?;
        }
        let n = x.dim(0)?;
        let mut h = self.lin.forward(&h.flatten_from(1)?)?;
        h = h.reshape((n, 32 * self.d, 1, 1))?;
        for (i, t) in self.dec.iter().enumerate() {
            h = t.forward(&h)?;
            if i < 3 {
                h = elu(&h)?;
            }
        }
        Ok(h)
    }

    /// (forward MACs, step MACs: forward + weight grads + input grads except the image's).
    fn macs(&self, n: usize) -> (f64, f64) {
        let d = self.d as f64;
        let mut fwd = 0.0;
        let mut first = 0.0;
        let (mut c, mut hw) = (3.0, 64.0f64);
        for i in 0..4 {
            let o = d * (1 << i) as f64;
            let ho = ((hw - 4.0) / 2.0).floor() + 1.0;
            let m = o * ho * ho * c * 16.0;
            if i == 0 {
                first = m;
            }
            fwd += m;
            c = o;
            hw = ho;
        }
        fwd += 32.0 * d * 32.0 * d;
        let dch = [32.0 * d, 4.0 * d, 2.0 * d, d, 3.0];
        let ks = [5.0, 5.0, 6.0, 6.0];
        let mut hw = 1.0f64;
        for i in 0..4 {
            fwd += dch[i] * dch[i + 1] * ks[i] * ks[i] * hw * hw;
            hw = (hw - 1.0) * 2.0 + ks[i];
        }
        let n = n as f64;
        (fwd * n, (3.0 * fwd - first) * n)
    }
}

fn w1(a: &Args, mode: &str) -> Result<()> {
    let (d, n) = (a.get("depth", 48), a.get("batch", 160));
    let (reps, warm) = (a.get("reps", 3), a.get("warmup", 1));
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    let mut store = ParamStore::new();
    let ae = Ae::new(&mut Vb::trainable(&mut store, &mut rng, &dev), d)?;
    let mut opt = adam(&store, 2e-4)?;
    let x = rng.uniform_tensor((n, 3, 64, 64), 0.0, 1.0, &dev)?;
    let tag = format!("d{d}_b{n}");
    let (fm, sm) = ae.macs(n);
    let ts = bench(warm, reps, || {
        sync(&(ae.forward(&x)? - &x)?.sqr()?.mean_all()?).map(|_| ())
    })?;
    report(mode, "w1_fwd", &tag, fm, &ts);
    let ts = bench(warm, reps, || {
        let loss = (ae.forward(&x)? - &x)?.sqr()?.mean_all()?;
        opt.step(&loss.backward()?)?;
        Ok(())
    })?;
    report(mode, "w1_step", &tag, sm, &ts);
    Ok(())
}

fn w1layers(a: &Args, mode: &str) -> Result<()> {
    let (d, n, reps) = (a.get("depth", 48), a.get("batch", 160), a.get("reps", 3));
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    let mut store = ParamStore::new();
    let ae = Ae::new(&mut Vb::trainable(&mut store, &mut rng, &dev), d)?;
    let enc_in = [(3, 64), (d, 31), (2 * d, 14), (4 * d, 6)];
    let dec_in = [(32 * d, 1), (4 * d, 5), (2 * d, 13), (d, 30)];
    for i in 0..4 {
        for kind in ["conv", "convt"] {
            let (c, hw) = if kind == "conv" { enc_in[i] } else { dec_in[i] };
            if !format!("{kind}{i}").starts_with(&a.s("layer", "")) {
                continue;
            }
            let x = candle_core::Var::from_tensor(&rng.normal_tensor((n, c, hw, hw), &dev)?)?;
            let f = |x: &Tensor| {
                if kind == "conv" {
                    ae.enc[i].forward(x)
                } else {
                    ae.dec[i].forward(x)
                }
            };
            let y0 = f(&x)?;
            let r = rng.normal_tensor(y0.dims(), &dev)?;
            let tag = format!("{kind}{i}_d{d}_b{n}_out{:?}", y0.dims()).replace(' ', "");
            let ts = bench(1, reps, || sync(&f(&x)?).map(|_| ()))?;
            report(mode, "w1layer_fwd", &tag, 0.0, &ts);
            let ts = bench(1, reps, || {
                (f(&x)? * &r)?.sum_all()?.backward()?;
                Ok(())
            })?;
            report(mode, "w1layer_fwdbwd", &tag, 0.0, &ts);
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// W2–W4: RSSM, heads, actor

struct Steps {
    img_in: ScanLinear,
    gru: ScanLinear,
    img_out: ScanLinear,
    img_dist: ScanLinear,
    obs_out: ScanLinear,
    obs_dist: ScanLinear,
}

struct Rssm {
    img_in: Linear,
    cell: LnGru,
    img_out: Linear,
    img_dist: Linear,
    obs_out: Linear,
    obs_dist: Linear,
}

impl Rssm {
    fn new(vb: &mut Vb, deter: usize, hidden: usize) -> Result<Self> {
        Ok(Rssm {
            img_in: Linear::new(&mut vb.pp("img_in"), STOCH + ACT, hidden, true)?,
            cell: LnGru::new(&mut vb.pp("gru"), hidden, deter, 1e-3)?,
            img_out: Linear::new(&mut vb.pp("img_out"), deter, hidden, true)?,
            img_dist: Linear::new(&mut vb.pp("img_dist"), hidden, STOCH, true)?,
            obs_out: Linear::new(&mut vb.pp("obs_out"), deter + EMBED, hidden, true)?,
            obs_dist: Linear::new(&mut vb.pp("obs_dist"), hidden, STOCH, true)?,
        })
    }

    fn macs_img(&self, deter: usize, hidden: usize) -> f64 {
        ((STOCH + ACT) * hidden
            + (hidden + deter + 1) * 3 * deter
            + deter * hidden
            + hidden * STOCH) as f64
    }

    /// (deter, prior logits (B, S, C), sample (B, STOCH) if asked; `st`: straight-through).
    /// The Linears for the steps of one scan (weight gradients summed once over the scan).
    fn steps(&self) -> Steps {
        Steps {
            img_in: self.img_in.scan(),
            gru: self.cell.lin.scan(),
            img_out: self.img_out.scan(),
            img_dist: self.img_dist.scan(),
            obs_out: self.obs_out.scan(),
            obs_dist: self.obs_dist.scan(),
        }
    }

    fn img_step(
        &self,
        l: &Steps,
        stoch: &Tensor,
        deter: &Tensor,
        action: &Tensor,
        sample: Option<bool>,
        rng: &mut Rng,
    ) -> Result<(Tensor, Tensor, Option<Tensor>)> {
        let x = l.img_in.forward_elu(&Tensor::cat(&[stoch, action], 1)?)?;
        let deter = self
            .cell
            .gates(&l.gru.forward(&Tensor::cat(&[&x, deter], 1)?)?, deter)?;
        let y = l.img_out.forward_elu(&deter)?;
        let logits = l.img_dist.forward(&y)?;
        let b = logits.dim(0)?;
        let g = logits.reshape((b, S, C))?;
        let st = match sample {
            None => None,
            Some(st) => {
                let u = rng.uniform_tensor((b, S, C), 0.0, 1.0, logits.device())?;
                let s = if st {
                    onehot_st(&g, &u)?
                } else {
                    onehot_sample(&g, &u)?
                };
                Some(s.reshape((b, STOCH))?)
            }
        };
        Ok((deter, g, st))
    }

    fn obs_step(
        &self,
        l: &Steps,
        deter: &Tensor,
        embed: &Tensor,
        rng: &mut Rng,
    ) -> Result<(Tensor, Tensor)> {
        let y = l.obs_out.forward_elu(&Tensor::cat(&[deter, embed], 1)?)?;
        let logits = l.obs_dist.forward(&y)?;
        let b = logits.dim(0)?;
        let g = logits.reshape((b, S, C))?;
        let u = rng.uniform_tensor((b, S, C), 0.0, 1.0, logits.device())?;
        Ok((g.clone(), onehot_st(&g, &u)?.reshape((b, STOCH))?))
    }
}

fn random_onehot(rng: &mut Rng, b: usize, dev: &Device) -> Result<Tensor> {
    let l = rng.normal_tensor((b, S, C), dev)?;
    let u = rng.uniform_tensor((b, S, C), 0.0, 1.0, dev)?;
    onehot_sample(&l, &u)?.reshape((b, STOCH))
}

fn kl_mean(p: &Tensor, q: &Tensor) -> Result<Tensor> {
    categorical_kl(p, q)?.mean_all()
}

fn w2(a: &Args, mode: &str) -> Result<()> {
    let (hidden, deter, b, t) = (
        a.get("hidden", 200),
        a.get("deter", 200),
        a.get("batch", 16),
        a.get("seq", 50),
    );
    let (reps, warm) = (a.get("reps", 10), a.get("warmup", 2));
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    let mut store = ParamStore::new();
    let rssm = Rssm::new(
        &mut Vb::trainable(&mut store, &mut rng, &dev),
        deter,
        hidden,
    )?;
    let mut opt = adam(&store, 1e-4)?;
    let embed = rng.normal_tensor((t, b, EMBED), &dev)?;
    let action = rng.uniform_tensor((t, b, ACT), -1.0, 1.0, &dev)?;
    let deter0 = (rng.normal_tensor((b, deter), &dev)? * 0.1)?;
    let stoch0 = random_onehot(&mut rng, b, &dev)?;
    let tag = format!("lngru_h{hidden}_d{deter}_b{b}_t{t}");
    let macs = (rssm.macs_img(deter, hidden) + ((deter + EMBED) * hidden + hidden * STOCH) as f64)
        * (b * t) as f64;
    let forward = |rng: &mut Rng| -> Result<Tensor> {
        let (mut d, mut s) = (deter0.clone(), stoch0.clone());
        let (mut priors, mut posts) = (Vec::new(), Vec::new());
        let l = rssm.steps();
        for i in 0..t {
            let (dn, prior, _) = rssm.img_step(&l, &s, &d, &action.get(i)?, None, rng)?;
            let (post, st) = rssm.obs_step(&l, &dn, &embed.get(i)?, rng)?;
            d = dn;
            s = st;
            priors.push(prior);
            posts.push(post);
        }
        let prior = Tensor::stack(&priors, 0)?.reshape((t * b, S, C))?;
        let post = Tensor::stack(&posts, 0)?.reshape((t * b, S, C))?;
        (kl_mean(&post.detach(), &prior)? * 0.8)? + (kl_mean(&post, &prior.detach())? * 0.2)?
    };
    let mut r1 = rng.fork();
    let ts = bench(warm, reps, || sync(&forward(&mut r1)?).map(|_| ()))?;
    report(mode, "w2_fwd", &tag, macs, &ts);
    let mut r2 = rng.fork();
    let ts = bench(warm, reps, || {
        let loss = forward(&mut r2)?;
        opt.step(&loss.backward()?)?;
        Ok(())
    })?;
    report(mode, "w2_step", &tag, 3.0 * macs, &ts);
    Ok(())
}

fn mlp_macs(inp: usize, units: usize, out: usize) -> f64 {
    (inp * units + 3 * units * units + units * out) as f64
}

fn w3(a: &Args, mode: &str) -> Result<()> {
    let (hidden, deter, units, n, h) = (
        a.get("hidden", 200),
        a.get("deter", 200),
        a.get("units", 400),
        a.get("batch", 800),
        a.get("horizon", 15),
    );
    let (reps, warm) = (a.get("reps", 3), a.get("warmup", 1));
    let dev = Device::Cpu;
    let fd = STOCH + deter;
    let mut rng = Rng::new(0);
    let mut wm = ParamStore::new();
    {
        let mut vb = Vb::trainable(&mut wm, &mut rng, &dev);
        Rssm::new(&mut vb.pp("rssm"), deter, hidden)?;
        Mlp::new(&mut vb.pp("reward"), fd, units, 4, Some(1))?;
        Mlp::new(&mut vb.pp("critic"), fd, units, 4, Some(1))?;
    }
    let mut fr = Vb::frozen(&mut wm, &dev);
    let rssm = Rssm::new(&mut fr.pp("rssm"), deter, hidden)?;
    let reward = Mlp::new(&mut fr.pp("reward"), fd, units, 4, Some(1))?;
    let critic = Mlp::new(&mut fr.pp("critic"), fd, units, 4, Some(1))?;
    let mut astore = ParamStore::new();
    let actor = Mlp::new(
        &mut Vb::trainable(&mut astore, &mut rng, &dev),
        fd,
        units,
        4,
        Some(2 * ACT),
    )?;
    let mut opt = adam(&astore, 8e-5)?;
    let deter0 = rng.normal_tensor((n, deter), &dev)?;
    let stoch0 = random_onehot(&mut rng, n, &dev)?;
    let (gamma, lam) = (0.99, 0.95);
    let tag = format!("lngru_b{n}_h{h}_units{units}");
    let fwd_macs = (h * n) as f64 * (mlp_macs(fd, units, 2 * ACT) + rssm.macs_img(deter, hidden))
        + 2.0 * ((h + 1) * n) as f64 * mlp_macs(fd, units, 1);
    // Backward: input gradients through everything on the path, weight gradients for the actor.
    let step_macs = 2.0 * fwd_macs + (h * n) as f64 * mlp_macs(fd, units, 2 * ACT);
    let forward = |rng: &mut Rng| -> Result<Tensor> {
        let (mut d, mut s) = (deter0.clone(), stoch0.clone());
        let mut feats = vec![Tensor::cat(&[&s, &d], 1)?];
        let mut ents = Vec::new();
        let (l, pi) = (rssm.steps(), actor.scan());
        for _ in 0..h {
            let out = pi.forward(&feats.last().unwrap().detach())?;
            let mean = out.narrow(1, 0, ACT)?.tanh()?;
            let std = ((sigmoid(&(out.narrow(1, ACT, ACT)? * 0.5)?)? * 2.0)? + 0.1)?;
            let eps = rng.normal_tensor((n, ACT), &dev)?;
            let act = (&mean + (&std * eps)?)?.clamp(-1f32, 1f32)?;
            ents.push(std.log()?.sum(1)?);
            let (dn, _, st) = rssm.img_step(&l, &s, &d, &act, Some(true), rng)?;
            d = dn;
            s = st.unwrap();
            feats.push(Tensor::cat(&[&s, &d], 1)?);
        }
        let f = Tensor::stack(&feats, 0)?.reshape(((h + 1) * n, fd))?;
        let r = reward.forward(&f)?.reshape((h + 1, n))?;
        let v = critic.forward(&f)?.reshape((h + 1, n))?;
        let mut ret = v.get(h)?;
        let mut rets = Vec::new();
        for i in (0..h).rev() {
            let boot = ((v.get(i + 1)? * (1.0 - lam))? + (&ret * lam)?)?;
            ret = (r.get(i)? + (boot * gamma)?)?;
            rets.push(ret.clone());
        }
        let ent = Tensor::stack(&ents, 0)?.mean_all()?;
        Tensor::stack(&rets, 0)?.mean_all()?.neg()? - (ent * 1e-4)?
    };
    let mut r1 = rng.fork();
    let ts = bench(warm, reps, || sync(&forward(&mut r1)?).map(|_| ()))?;
    report(mode, "w3_fwd", &tag, fwd_macs, &ts);
    let mut r2 = rng.fork();
    let ts = bench(warm, reps, || {
        let loss = forward(&mut r2)?;
        opt.step(&loss.backward()?)?;
        Ok(())
    })?;
    report(mode, "w3_step", &tag, step_macs, &ts);
    Ok(())
}

fn w4(a: &Args, mode: &str) -> Result<()> {
    let (hidden, deter, units) = (
        a.get("hidden", 200),
        a.get("deter", 200),
        a.get("units", 400),
    );
    let (n, h, iters, elites) = (
        a.get("cands", 512),
        a.get("horizon", 5),
        a.get("iters", 12),
        a.get("elites", 64),
    );
    let (reps, warm) = (a.get("reps", 5), a.get("warmup", 1));
    let dev = Device::Cpu;
    let fd = STOCH + deter;
    let mut rng = Rng::new(0);
    let mut wm = ParamStore::new();
    {
        let mut vb = Vb::trainable(&mut wm, &mut rng, &dev);
        Rssm::new(&mut vb.pp("rssm"), deter, hidden)?;
        Mlp::new(&mut vb.pp("reward"), fd, units, 4, Some(1))?;
        Mlp::new(&mut vb.pp("critic"), fd, units, 4, Some(1))?;
    }
    let mut fr = Vb::frozen(&mut wm, &dev);
    let rssm = Rssm::new(&mut fr.pp("rssm"), deter, hidden)?;
    let reward = Mlp::new(&mut fr.pp("reward"), fd, units, 4, Some(1))?;
    let critic = Mlp::new(&mut fr.pp("critic"), fd, units, 4, Some(1))?;
    let deter0 = rng.normal_tensor((1, deter), &dev)?;
    let stoch0 = random_onehot(&mut rng, 1, &dev)?;
    let (gamma, temp) = (0.99f64, 0.5f64);
    let disc: Vec<f32> = (0..h).map(|t| gamma.powi(t as i32) as f32).collect();
    let disc = Tensor::from_vec(disc, (h, 1), &dev)?;
    let tag = format!("lngru_n{n}_h{h}_it{iters}");
    let macs = iters as f64
        * ((h * n) as f64 * (rssm.macs_img(deter, hidden) + mlp_macs(fd, units, 1))
            + n as f64 * mlp_macs(fd, units, 1));
    let plan = |rng: &mut Rng| -> Result<Vec<f32>> {
        let mut mean = Tensor::zeros((h, 1, ACT), DType::F32, &dev)?;
        let mut std = Tensor::ones((h, 1, ACT), DType::F32, &dev)?;
        let d0 = deter0.broadcast_as((n, deter))?.contiguous()?;
        let s0 = stoch0.broadcast_as((n, STOCH))?.contiguous()?;
        for _ in 0..iters {
            let eps = rng.normal_tensor((h, n, ACT), &dev)?;
            let acts = mean
                .broadcast_add(&eps.broadcast_mul(&std)?)?
                .clamp(-1f32, 1f32)?;
            let (mut d, mut s) = (d0.clone(), s0.clone());
            let mut feats = Vec::with_capacity(h);
            let l = rssm.steps();
            for t in 0..h {
                let (dn, _, st) = rssm.img_step(&l, &s, &d, &acts.get(t)?, Some(false), rng)?;
                d = dn;
                s = st.unwrap();
                feats.push(Tensor::cat(&[&s, &d], 1)?);
            }
            let f = Tensor::stack(&feats, 0)?.reshape((h * n, fd))?;
            let r = reward.forward(&f)?.reshape((h, n))?;
            let g = (r.broadcast_mul(&disc)?.sum(0)?
                + (critic.forward(&feats[h - 1])?.squeeze(1)? * gamma.powi(h as i32))?)?;
            let idx = g.arg_sort_last_dim(false)?.narrow(0, 0, elites)?;
            let ge = g.index_select(&idx, 0)?;
            let ea = acts.index_select(&idx, 1)?; // (h, elites, ACT)
            let gmax = ge.max_keepdim(0)?;
            let w = (ge.broadcast_sub(&gmax)? * temp)?.exp()?;
            let w = w
                .broadcast_div(&w.sum_keepdim(0)?)?
                .reshape((1, elites, 1))?;
            let m = ea.broadcast_mul(&w)?.sum_keepdim(1)?;
            let sd = ea
                .broadcast_sub(&m)?
                .sqr()?
                .broadcast_mul(&w)?
                .sum_keepdim(1)?
                .sqrt()?
                .clamp(0.05f32, 2f32)?;
            mean = ((mean * 0.1)? + (m * 0.9)?)?;
            std = sd;
        }
        mean.get(0)?.flatten_all()?.to_vec1::<f32>()
    };
    let mut r1 = rng.fork();
    let mut r_check = r1.clone();
    let ts = bench(warm, reps, || plan(&mut r1).map(|_| ()))?;
    report(mode, "w4_plan", &tag, macs, &ts);
    if mode == "fast" {
        // The no-autograd planner (kernels::plan) on the same weights and random stream.
        use reverie_nn::kernels::plan::{onehot_indices, MlpNet, MppiConfig, MppiLoop, PriorNet};
        let net = PriorNet::new(
            &rssm.img_in,
            &rssm.cell,
            &rssm.img_out,
            &rssm.img_dist,
            S,
            C,
        )?;
        let cfg = MppiConfig {
            candidates: n,
            horizon: h,
            iterations: iters,
            elites,
            ..Default::default()
        };
        let mut p = MppiLoop::new(net, MlpNet::new(&reward)?, MlpNet::new(&critic)?, cfg);
        let d0 = deter0.flatten_all()?.to_vec1::<f32>()?;
        let s0 = onehot_indices(&stoch0.flatten_all()?.to_vec1::<f32>()?, C);
        let mut r_host = r_check.clone();
        let want = plan(&mut r_check)?;
        let got = p.plan(&d0, &s0, &mut r_host);
        let diff = want
            .iter()
            .zip(&got)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        eprintln!("w4 host planner vs candle loop, same noise: max |Δ first action| = {diff:.2e}");
        let mut r2 = rng.fork();
        let ts = bench(warm, reps, || {
            p.plan(&d0, &s0, &mut r2);
            Ok(())
        })?;
        // Sparse one-hot Linears: img_in 38 of 1030 rows, the heads' first layer 32 + 200 of 1224.
        let sparse_macs = iters as f64
            * ((h * n) as f64 * (rssm.macs_img(deter, hidden) - ((STOCH - 32) * hidden) as f64)
                + ((h + 1) * n) as f64 * (mlp_macs(fd, units, 1) - ((STOCH - 32) * units) as f64));
        report(mode, "w4_plan_infer", &tag, sparse_macs, &ts);
    }
    Ok(())
}

/// Peak single-call GEMM rate of the kernels' `sgemm` (one thread) at fp32 and at bf16
/// (interleaved rep by rep), and of candle's matmul.
fn peak(a: &Args, mode: &str) -> Result<()> {
    let reps = a.get("reps", 10);
    let dev = Device::Cpu;
    let mut rng = Rng::new(0);
    for &(m, k, n) in &[(1024, 1024, 1024), (2560, 1224, 400), (512, 1030, 200)] {
        let x = rng.normal_vec(m * k);
        let w = rng.normal_vec(k * n);
        let mut out = vec![0.0f32; m * n];
        let macs = (m * k * n) as f64;
        let mut times = [Vec::new(), Vec::new()];
        let precisions = [Precision::Fp32, Precision::Bf16];
        for r in 0..reps + 2 {
            for (prec, ts) in precisions.iter().zip(&mut times) {
                let (a, b) = (Mat::rm(&x, k), Mat::rm(&w, n));
                let t = Instant::now();
                kernels::gemm::sgemm(*prec, m, n, k, &mut out, n, false, a, b);
                if r >= 2 {
                    ts.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        for (prec, ts) in precisions.iter().zip(&times) {
            let med = {
                let mut s = ts.clone();
                s.sort_by(|a, b| a.partial_cmp(b).unwrap());
                s[s.len() / 2]
            };
            let name = match prec {
                Precision::Fp32 => "peak_sgemm_1thread",
                Precision::Bf16 => "peak_sgemm_bf16_1thread",
            };
            let tag = format!("{m}x{k}x{n}_gflops{:.1}", 2.0 * macs / med / 1e6);
            report(mode, name, &tag, macs, ts);
        }
        let xt = Tensor::from_vec(x.clone(), (m, k), &dev)?;
        let wt = Tensor::from_vec(w.clone(), (k, n), &dev)?;
        let ts = bench(2, reps, || xt.matmul(&wt).map(|_| ()))?;
        let med = {
            let mut s = ts.clone();
            s.sort_by(|a, b| a.partial_cmp(b).unwrap());
            s[s.len() / 2]
        };
        report(
            mode,
            "peak_candle_matmul",
            &format!("{m}x{k}x{n}_gflops{:.1}", 2.0 * macs / med / 1e6),
            macs,
            &ts,
        );
    }
    Ok(())
}

/// The GEMMs of one sample's convolutions when acting (cpu preset, 64×64 frames, depth 16;
/// tiny-pixels, 32×32, depth 8) and of the reference encoder's first layer (depth 48, which
/// training's one-sample chunks also take): `sgemm_unpacked` against the `gemm` crate's
/// `sgemm` (the path it replaced), interleaved rep by rep, medians.
fn convgemm(a: &Args, mode: &str) -> Result<()> {
    let reps = a.get("reps", 200);
    let mut rng = Rng::new(0);
    let shapes = [
        (16, 961, 48),
        (32, 196, 256),
        (64, 36, 512),
        (128, 4, 1024),
        (8, 225, 48),
        (16, 36, 128),
        (32, 4, 256),
        (48, 961, 48),
    ];
    for &(m, n, k) in &shapes {
        let w = rng.normal_vec(m * k);
        let cols = rng.normal_vec(k * n);
        let mut out = vec![0.0f32; m * n];
        let mut t_unpacked = Vec::with_capacity(reps);
        let mut t_crate = Vec::with_capacity(reps);
        for r in 0..reps + 10 {
            let t = Instant::now();
            kernels::gemm::sgemm_unpacked(Precision::Fp32, m, n, k, &mut out, n, &w, k, &cols, n);
            let e1 = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            kernels::gemm::sgemm(
                Precision::Fp32,
                m,
                n,
                k,
                &mut out,
                n,
                true,
                Mat::rm(&w, k),
                Mat::rm(&cols, n),
            );
            let e2 = t.elapsed().as_secs_f64() * 1e3;
            if r >= 10 {
                t_unpacked.push(e1);
                t_crate.push(e2);
            }
        }
        let macs = (m * n * k) as f64;
        report(
            mode,
            "convgemm_unpacked",
            &format!("{m}x{n}x{k}"),
            macs,
            &t_unpacked,
        );
        report(
            mode,
            "convgemm_gemm_crate",
            &format!("{m}x{n}x{k}"),
            macs,
            &t_crate,
        );
    }
    Ok(())
}

fn main() -> Result<()> {
    let argv: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let Some(which) = argv.first().cloned() else {
        eprintln!(
            "usage: kernels <w1|w1layers|w2|w3|w4|peak|convgemm> [--mode fast|ref] [--key value]"
        );
        return Ok(());
    };
    let mut kv = HashMap::new();
    let mut i = 1;
    while i < argv.len() {
        let k = argv[i].trim_start_matches('-').to_string();
        let v = argv.get(i + 1).cloned().unwrap_or_default();
        kv.insert(k, v);
        i += 2;
    }
    let a = Args(kv);
    let mode = a.s("mode", "fast");
    kernels::set_enabled(mode == "fast");
    // As `reverie train`: candle's pool gets no workers beside the kernels' (unless set).
    kernels::single_candle_pool();
    // The allocator setting belongs to reverie's runtime defaults: on with the kernels unless
    // `--malloc 0`; off for the candle reference unless `--malloc 1`.
    let malloc = a.get("malloc", usize::from(mode == "fast")) == 1;
    if malloc && !kernels::tune_allocator() {
        eprintln!("tune_allocator: not applied on this platform");
    }
    let run = || match which.as_str() {
        "w1" => w1(&a, &mode),
        "w1layers" => w1layers(&a, &mode),
        "w2" => w2(&a, &mode),
        "w3" => w3(&a, &mode),
        "w4" => w4(&a, &mode),
        "peak" => peak(&a, &mode),
        "convgemm" => convgemm(&a, &mode),
        other => {
            eprintln!("unknown workload {other}");
            Ok(())
        }
    };
    // As `reverie train` and a planning step of the step API, the workload runs on a worker of
    // rayon's pool (`rayon::scope` from outside it); `--in-pool 0`: on the main thread.
    if a.get("in-pool", 1) == 1 {
        rayon::scope(|_| run())
    } else {
        run()
    }
}
