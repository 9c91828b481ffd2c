//! Layers with DreamerV2's shapes and PyTorch's default initialisation.
//!
//! Every hot operation sits behind a small free function (`linear`, `conv2d`, `conv_transpose2d`,
//! `elu`, `layer_norm`, `ln_gru_step`) so that a fused kernel can later replace one function
//! without touching the model code.
//!
//! Linears and convolutions keep the [`Precision`] of the [`Vb`] that built them and run their
//! products at it (crate::precision); candle's path (kernels off, or off the CPU) takes bf16 as
//! autocast does, operands cast to bf16 and the result cast back (on the CPU the operands are
//! only rounded, as the kernels do).

use candle_core::{DType, Result, Tensor, D};

use crate::kernels;
use crate::params::{Init, Vb};
use crate::precision::Precision;

/// ELU(alpha = 1), differentiable.
pub fn elu(x: &Tensor) -> Result<Tensor> {
    if kernels::applies(x) {
        return kernels::elu(x);
    }
    x.elu(1.0)
}

/// Logistic sigmoid as 0.5·(tanh(x/2)+1): differentiable and finite for any x (the
/// 1/(1+exp(−x)) form gives NaN gradients where exp overflows).
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    (x.affine(0.5, 0.0)?.tanh()? + 1.0)?.affine(0.5, 0.0)
}

/// Differentiable log-softmax over the last dimension (candle's fused `softmax_last_dim` has
/// no backward: its gradient is silently absent).
pub fn log_softmax(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    let y = x.broadcast_sub(&m)?;
    let lse = y.exp()?.sum_keepdim(D::Minus1)?.log()?;
    y.broadcast_sub(&lse)
}

pub fn softmax(x: &Tensor) -> Result<Tensor> {
    log_softmax(x)?.exp()
}

/// `t` as candle's products at `prec` take it: itself at fp32; at bf16 cast to bf16 (on the
/// CPU, where candle lacks bf16 matmuls, cast back to f32: the kernels' numerics).
fn operand(prec: Precision, t: &Tensor) -> Result<Tensor> {
    match prec {
        Precision::Fp32 => Ok(t.clone()),
        Precision::Bf16 if t.device().is_cpu() => t.to_dtype(DType::BF16)?.to_dtype(t.dtype()),
        Precision::Bf16 => t.to_dtype(DType::BF16),
    }
}

/// `x @ w + b` with `w` stored (in, out) — no transposed view in the graph (candle's `x·wᵀ` view
/// costs a zero-filled weight-sized gradient and a strided add per call in a recurrent loop),
/// the product at `prec`. Accepts any rank >= 2; leading dimensions are flattened.
pub fn linear(prec: Precision, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    rowwise(x, |x| {
        if kernels::applies(x) {
            return kernels::linear2d(prec, x, w, b);
        }
        let y = operand(prec, x)?
            .matmul(&operand(prec, w)?)?
            .to_dtype(x.dtype())?;
        match b {
            Some(b) => y.broadcast_add(b),
            None => Ok(y),
        }
    })
}

/// `f` on x flattened to 2-D (rows, last dim), its result given x's leading dimensions back.
fn rowwise(x: &Tensor, f: impl FnOnce(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    if x.rank() == 2 {
        return f(x);
    }
    let (lead, last) = x.dims().split_at(x.rank() - 1);
    let y = f(&x.reshape((lead.iter().product::<usize>(), last[0]))?)?;
    let mut od = lead.to_vec();
    od.push(y.dim(1)?);
    y.reshape(od)
}

/// Layer norm over the last dimension from differentiable primitives (biased variance, as torch).
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    if kernels::applies(x) {
        return kernels::layer_norm(x, gamma, beta, eps);
    }
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let xn = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    xn.broadcast_mul(gamma)?.broadcast_add(beta)
}

/// Conv2d, no padding, with bias, the products at `prec`; weight (out, in, k, k).
pub fn conv2d(
    prec: Precision,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
) -> Result<Tensor> {
    if kernels::applies(x) {
        return kernels::conv2d(prec, x, w, b, stride);
    }
    let y = operand(prec, x)?
        .conv2d(&operand(prec, w)?, 0, stride, 1, 1)?
        .to_dtype(x.dtype())?;
    y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?)
}

/// ConvTranspose2d, no padding, with bias, the products at `prec`; weight (in, out, k, k) as
/// in torch.
pub fn conv_transpose2d(
    prec: Precision,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
) -> Result<Tensor> {
    if kernels::applies(x) {
        return kernels::conv_transpose2d(prec, x, w, b, stride);
    }
    let y = operand(prec, x)?
        .conv_transpose2d(&operand(prec, w)?, 0, 0, stride, 1)?
        .to_dtype(x.dtype())?;
    y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?)
}

/// torch's default bound for Linear/Conv: 1/sqrt(fan_in) (kaiming_uniform with a = sqrt 5).
fn torch_bound(fan_in: usize) -> Init {
    Init::Uniform(1.0 / (fan_in as f32).sqrt())
}

#[derive(Clone, Debug)]
pub struct Linear {
    pub w: Tensor,
    pub b: Option<Tensor>,
    pub prec: Precision,
}

impl Linear {
    pub fn new(vb: &mut Vb, inp: usize, out: usize, bias: bool) -> Result<Self> {
        let w = vb.get("weight", &[inp, out], torch_bound(inp))?;
        let b = if bias {
            Some(vb.get("bias", &[out], torch_bound(inp))?)
        } else {
            None
        };
        Ok(Linear {
            w,
            b,
            prec: vb.precision(),
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        linear(self.prec, x, &self.w, self.b.as_ref())
    }
    /// This Linear for the steps of one scan.
    pub fn scan(&self) -> ScanLinear {
        ScanLinear::new(self.prec, &self.w, self.b.as_ref())
    }
    pub fn in_dim(&self) -> usize {
        self.w.dims()[0]
    }
    pub fn out_dim(&self) -> usize {
        self.w.dims()[1]
    }
}

/// A Linear applied at every step of a recurrent scan (make one per scan). With the kernels on,
/// its weight and bias gradients are computed once over all steps when the backward pass
/// reaches the last of them ([`kernels::ScanGrads`]), so every step's output must reach the loss.
#[derive(Clone, Debug)]
pub struct ScanLinear {
    w: Tensor,
    b: Option<Tensor>,
    prec: Precision,
    grads: kernels::ScanGrads,
}

impl ScanLinear {
    /// `w` (in, out), `b` (out), the products at `prec`.
    pub fn new(prec: Precision, w: &Tensor, b: Option<&Tensor>) -> Self {
        ScanLinear {
            w: w.clone(),
            b: b.cloned(),
            prec,
            grads: kernels::ScanGrads::new(prec),
        }
    }

    /// `x @ w + b`, x (..., in).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !kernels::applies(x) {
            return linear(self.prec, x, &self.w, self.b.as_ref());
        }
        rowwise(x, |x| self.grads.step(x, &self.w, self.b.as_ref()))
    }

    /// ELU(x @ w + b); with the kernels on, the bias add and the ELU are one fused op.
    pub fn forward_elu(&self, x: &Tensor) -> Result<Tensor> {
        match &self.b {
            Some(b) if kernels::applies(x) => {
                kernels::bias_elu(&rowwise(x, |x| self.grads.step(x, &self.w, None))?, b)
            }
            _ => elu(&self.forward(x)?),
        }
    }
}

/// `layers` × (Linear + ELU), then an optional output Linear. Parameters `l{i}.*`, `out.*`.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub out: Option<Linear>,
}

impl Mlp {
    pub fn new(
        vb: &mut Vb,
        inp: usize,
        units: usize,
        layers: usize,
        out: Option<usize>,
    ) -> Result<Self> {
        let mut ls = Vec::with_capacity(layers);
        let mut d = inp;
        for i in 0..layers {
            ls.push(Linear::new(&mut vb.pp(&format!("l{i}")), d, units, true)?);
            d = units;
        }
        let out = match out {
            Some(o) => Some(Linear::new(&mut vb.pp("out"), d, o, true)?),
            None => None,
        };
        Ok(Mlp { layers: ls, out })
    }

    /// Hidden features after the last ELU layer.
    pub fn hidden(&self, x: &Tensor) -> Result<Tensor> {
        self.scan().hidden(x)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.scan().forward(x)
    }

    /// `forward` on [a, b] (concatenated on the last dimension) without forming the
    /// concatenation or its gradient when the kernels are on: the first layer is
    /// a·W[:a] + b·W[a:] + bias, each part through its own path (a one-hot `a`, the sparse one).
    pub fn forward_cat(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let first = match self.layers.first() {
            Some(l) if kernels::applies(a) => l,
            _ => return self.forward(&Tensor::cat(&[a, b], D::Minus1)?),
        };
        let (lead, ka) = a.dims().split_at(a.rank() - 1);
        let rows = lead.iter().product::<usize>();
        let y = kernels::linear_cat2d(
            first.prec,
            &a.reshape((rows, ka[0]))?,
            &b.reshape((rows, b.dim(D::Minus1)?))?,
            &first.w,
        )?;
        let h = match &first.b {
            Some(bias) => kernels::bias_elu(&y, bias)?,
            None => kernels::elu(&y)?,
        };
        let scan = self.scan();
        let y = scan.output(&scan.hidden_from(h, 1)?)?;
        let mut od = lead.to_vec();
        od.push(y.dim(1)?);
        y.reshape(od)
    }

    /// This MLP for the steps of one scan (see [`ScanLinear`]).
    pub fn scan(&self) -> ScanMlp {
        ScanMlp {
            layers: self.layers.iter().map(Linear::scan).collect(),
            out: self.out.as_ref().map(Linear::scan),
        }
    }
}

/// An [`Mlp`] applied at every step of a scan, its gradients summed once over the steps.
#[derive(Clone, Debug)]
pub struct ScanMlp {
    layers: Vec<ScanLinear>,
    out: Option<ScanLinear>,
}

impl ScanMlp {
    /// Hidden features after the last ELU layer.
    pub fn hidden(&self, x: &Tensor) -> Result<Tensor> {
        self.hidden_from(x.clone(), 0)
    }

    /// The ELU layers from layer `from` on, applied to `h`.
    fn hidden_from(&self, mut h: Tensor, from: usize) -> Result<Tensor> {
        for l in &self.layers[from..] {
            h = l.forward_elu(&h)?;
        }
        Ok(h)
    }

    fn output(&self, h: &Tensor) -> Result<Tensor> {
        match &self.out {
            Some(o) => o.forward(h),
            None => Ok(h.clone()),
        }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.output(&self.hidden(x)?)
    }
}

#[derive(Clone, Debug)]
pub struct Conv2d {
    pub w: Tensor,
    pub b: Tensor,
    pub stride: usize,
    pub prec: Precision,
}

impl Conv2d {
    pub fn new(vb: &mut Vb, cin: usize, cout: usize, k: usize, stride: usize) -> Result<Self> {
        let fan_in = cin * k * k;
        let w = vb.get("weight", &[cout, cin, k, k], torch_bound(fan_in))?;
        let b = vb.get("bias", &[cout], torch_bound(fan_in))?;
        let prec = vb.precision();
        Ok(Conv2d { w, b, stride, prec })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        conv2d(self.prec, x, &self.w, &self.b, self.stride)
    }
}

#[derive(Clone, Debug)]
pub struct ConvTranspose2d {
    pub w: Tensor,
    pub b: Tensor,
    pub stride: usize,
    pub prec: Precision,
}

impl ConvTranspose2d {
    pub fn new(vb: &mut Vb, cin: usize, cout: usize, k: usize, stride: usize) -> Result<Self> {
        // torch computes ConvTranspose2d's fan_in from weight.size(1) = out_channels
        // (reference notes §5.8).
        let fan_in = cout * k * k;
        let w = vb.get("weight", &[cin, cout, k, k], torch_bound(fan_in))?;
        let b = vb.get("bias", &[cout], torch_bound(fan_in))?;
        let prec = vb.precision();
        Ok(ConvTranspose2d { w, b, stride, prec })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        conv_transpose2d(self.prec, x, &self.w, &self.b, self.stride)
    }
}

#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub gamma: Tensor,
    pub beta: Tensor,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(vb: &mut Vb, dim: usize, eps: f64) -> Result<Self> {
        Ok(LayerNorm {
            gamma: vb.get("weight", &[dim], Init::Const(1.0))?,
            beta: vb.get("bias", &[dim], Init::Const(0.0))?,
            eps,
        })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm(x, &self.gamma, &self.beta, self.eps)
    }
}

/// DreamerV2's layer-norm GRU cell (reference notes §5.3): parts = LN(Linear(cat(x, h))) split into
/// reset, candidate, update; reset = σ(r); cand = tanh(reset·c); update = σ(u + update_bias);
/// h' = update·cand + (1 − update)·h. The Linear has a bias, as in the reference
/// (`bias = norm is not None`).
#[derive(Clone, Debug)]
pub struct LnGru {
    pub lin: Linear,
    pub ln: LayerNorm,
    pub size: usize,
    pub update_bias: f64,
}

impl LnGru {
    pub fn new(vb: &mut Vb, inp: usize, size: usize, ln_eps: f64) -> Result<Self> {
        let lin = Linear::new(&mut vb.pp("lin"), inp + size, 3 * size, true)?;
        let ln = LayerNorm::new(&mut vb.pp("ln"), 3 * size, ln_eps)?;
        Ok(LnGru {
            lin,
            ln,
            size,
            update_bias: -1.0,
        })
    }
    pub fn forward(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        ln_gru_step(self, x, h)
    }
    /// The cell after its Linear: `lin_out` = lin([x, h]) (N, 3·size) → the new h.
    pub fn gates(&self, lin_out: &Tensor, h: &Tensor) -> Result<Tensor> {
        ln_gru_gates(self, lin_out, h)
    }
}

pub fn ln_gru_step(cell: &LnGru, x: &Tensor, h: &Tensor) -> Result<Tensor> {
    ln_gru_gates(cell, &cell.lin.forward(&Tensor::cat(&[x, h], 1)?)?, h)
}

fn ln_gru_gates(cell: &LnGru, lin_out: &Tensor, h: &Tensor) -> Result<Tensor> {
    let n = cell.size;
    let parts = cell.ln.forward(lin_out)?;
    if kernels::applies(&parts) {
        return kernels::gru_gates(&parts, h, cell.update_bias);
    }
    let reset = sigmoid(&parts.narrow(1, 0, n)?)?;
    let cand = (reset * parts.narrow(1, n, n)?)?.tanh()?;
    let update = sigmoid(&(parts.narrow(1, 2 * n, n)? + cell.update_bias)?)?;
    let keep = update.affine(-1.0, 1.0)?;
    (update * cand)? + (keep * h)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamStore;
    use crate::rng::Rng;
    use candle_core::{Device, Var};

    #[test]
    fn layer_norm_normalises_and_has_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(0);
        let mut store = ParamStore::new();
        let ln = LayerNorm::new(&mut Vb::trainable(&mut store, &mut rng, &dev), 6, 1e-5)?;
        let x = Var::from_tensor(&rng.normal_tensor((3, 6), &dev)?)?;
        let y = ln.forward(x.as_tensor())?;
        let m = y.mean(1)?.abs()?.max_all()?.to_scalar::<f32>()?;
        let v = y.sqr()?.mean(1)?.to_vec1::<f32>()?;
        assert!(m < 1e-5);
        assert!(v.iter().all(|&v| (v - 1.0).abs() < 1e-3), "{v:?}");
        let w = rng.normal_tensor((3, 6), &dev)?;
        let g = (y * w)?.sum_all()?.backward()?;
        assert!(g.get(x.as_tensor()).is_some());
        for (name, var) in store.vars() {
            assert!(g.get(var.as_tensor()).is_some(), "{name} has no gradient");
        }
        Ok(())
    }

    #[test]
    fn ln_gru_gradients_reach_every_parameter_and_match_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(1);
        let mut store = ParamStore::new();
        let cell = LnGru::new(&mut Vb::trainable(&mut store, &mut rng, &dev), 4, 3, 1e-3)?;
        let x = Var::from_tensor(&rng.normal_tensor((2, 4), &dev)?)?;
        let h = rng.normal_tensor((2, 3), &dev)?;
        let w = rng.normal_tensor((2, 3), &dev)?;
        let f = |x: &Tensor| -> Result<f32> {
            (cell.forward(x, &h)? * &w)?.sum_all()?.to_scalar::<f32>()
        };
        let g = (cell.forward(x.as_tensor(), &h)? * &w)?
            .sum_all()?
            .backward()?;
        for (name, var) in store.vars() {
            assert!(g.get(var.as_tensor()).is_some(), "{name} has no gradient");
        }
        let gx = g.get(x.as_tensor()).unwrap().to_vec2::<f32>()?;
        let x0 = x.as_tensor().to_vec2::<f32>()?;
        let e = 1e-2f32;
        for i in 0..2 {
            for j in 0..4 {
                let mut xp = x0.clone();
                xp[i][j] += e;
                let mut xm = x0.clone();
                xm[i][j] -= e;
                let fd = (f(&Tensor::new(xp, &dev)?)? - f(&Tensor::new(xm, &dev)?)?) / (2.0 * e);
                assert!(
                    (fd - gx[i][j]).abs() < 2e-3,
                    "{i},{j}: fd {fd} vs {}",
                    gx[i][j]
                );
            }
        }
        Ok(())
    }

    #[test]
    fn sigmoid_is_finite_for_large_inputs() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::new(&[-200.0f32, 0.0, 200.0], &dev)?;
        let y = sigmoid(x.as_tensor())?;
        assert_eq!(y.to_vec1::<f32>()?, vec![0.0, 0.5, 1.0]);
        let g = y.sum_all()?.backward()?;
        let gx = g.get(x.as_tensor()).unwrap().to_vec1::<f32>()?;
        assert!(gx.iter().all(|v| v.is_finite()));
        assert!((gx[1] - 0.25).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn conv_shapes_follow_the_dreamer_encoder_and_decoder() -> Result<()> {
        let dev = Device::Cpu;
        let mut rng = Rng::new(2);
        let mut store = ParamStore::new();
        let mut vb = Vb::trainable(&mut store, &mut rng, &dev);
        let c = Conv2d::new(&mut vb.pp("c"), 3, 4, 4, 2)?;
        let t = ConvTranspose2d::new(&mut vb.pp("t"), 4, 3, 6, 2)?;
        let x = Tensor::zeros((2, 3, 64, 64), candle_core::DType::F32, &dev)?;
        assert_eq!(c.forward(&x)?.dims(), &[2, 4, 31, 31]);
        let z = Tensor::zeros((2, 4, 30, 30), candle_core::DType::F32, &dev)?;
        assert_eq!(t.forward(&z)?.dims(), &[2, 3, 64, 64]);
        Ok(())
    }
}
