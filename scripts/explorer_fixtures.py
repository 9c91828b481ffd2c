#!/usr/bin/env python3
"""Fidelity fixtures for the Rust explorer plugins (plugins/explorers/{lbs,p2e,icm,rnd,apt,diayn,aps}).

An independent PyTorch implementation of the seven explorers, written from the spec
(docs/reference-notes.md §7.1-7.7, quirks Q4-Q6), on tiny shapes. For each explorer it writes
plugins/explorers/<name>/tests/fixtures/<name>.safetensors with

  w.<param>        initial weights in the plugin's layout (Linear weights stored (in, out))
  in.<name>        a replayed batch as the host passes it to `train` / `relabel`
  im.<name>        imagined sequences as the host passes them to `reward` / `reward_vjp`
  reward0          the reward on `im.*` (or relabel on `in.*`) with the initial weights
  grad_r, dfeat0   dL/dr and the expected dL/dfeat with the initial weights (LBS, P2E)
  loss1, loss2     the training losses of two optimiser steps on `in.*`
  w2.<param>       the weights after those two steps
  reward2          the reward (relabel) after the two steps

The optimiser is written out here as the Rust `reverie_nn::Adam` runs it (runtime/nn/src/optim.rs):
global-norm clip (scale clip / (norm + 1e-6) when below 1), then decoupled multiplicative decay
w <- (1 - wd) w on every parameter, then torch's Adam step (beta 0.9 / 0.999, bias-corrected, eps
after the sqrt): lr 3e-4, eps 1e-5, clip 100, wd 1e-6 (the world model's optimiser, reference notes §5.7).

Inputs are drawn in float32 and the computation runs in float64, so the fixture is the exact math
on exactly the inputs the Rust side reads. Run with the bench venv:

  .venv-bench/bin/python scripts/explorer_fixtures.py [lbs p2e icm rnd apt diayn aps]

EXPLORER_FIXTURES_OUT=<folder> writes the files there instead (to compare with the committed ones).
`bench <explorer> ...` times the same networks at the reference shapes instead (see `bench`).
"""

import math
import os
import sys

import torch
from safetensors.torch import save_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DT = torch.float64

ADAM = dict(lr=3e-4, eps=1e-5, clip=100.0, wd=1e-6, b1=0.9, b2=0.999)


class Draw:
    """float32 draws from a seeded generator, returned as float64."""

    def __init__(self, seed):
        self.g = torch.Generator().manual_seed(seed)

    def normal(self, *shape, scale=1.0):
        return (torch.randn(*shape, generator=self.g, dtype=torch.float32) * scale).to(DT)

    def uniform(self, lo, hi, *shape):
        u = torch.rand(*shape, generator=self.g, dtype=torch.float32)
        return (lo + (hi - lo) * u).to(torch.float32).to(DT)


def torch_default_linear(draw, fan_in, fan_out):
    """PyTorch's default Linear init, U(+-1/sqrt(fan_in)) for weight and bias, weight (in, out)."""
    b = 1.0 / math.sqrt(fan_in)
    return draw.uniform(-b, b, fan_in, fan_out), draw.uniform(-b, b, fan_out)


def orthogonal(draw, rows, cols, gain):
    """A (rows x cols) matrix with orthonormal rows or columns (the smaller side), times gain."""
    a = draw.normal(max(rows, cols), min(rows, cols))
    q, r = torch.linalg.qr(a)
    q = q * torch.sign(torch.diagonal(r))
    if rows < cols:
        q = q.T
    return (q * gain).to(torch.float32).to(DT)


class Adam:
    def __init__(self, params, **cfg):
        self.params = params  # dict name -> leaf tensor (requires_grad)
        self.cfg = dict(ADAM, **cfg)
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}
        self.t = 0

    def step(self, loss):
        for p in self.params.values():
            p.grad = None
        loss.backward()
        c = self.cfg
        grads = {k: p.grad.detach().clone() for k, p in self.params.items()}
        norm = math.sqrt(sum(float((g * g).sum()) for g in grads.values()))
        scale = min(1.0, c["clip"] / (norm + 1e-6)) if c["clip"] > 0 else 1.0
        self.t += 1
        bc1 = 1.0 - c["b1"] ** self.t
        bc2 = 1.0 - c["b2"] ** self.t
        with torch.no_grad():
            for k, p in self.params.items():
                p.mul_(1.0 - c["wd"])
                g = grads[k] * scale
                self.m[k] = c["b1"] * self.m[k] + (1 - c["b1"]) * g
                self.v[k] = c["b2"] * self.v[k] + (1 - c["b2"]) * g * g
                denom = (self.v[k] / bc2).sqrt() + c["eps"]
                p.sub_(c["lr"] / bc1 * self.m[k] / denom)
        return float(loss.detach())


def leaf(params):
    return {k: v.clone().requires_grad_(True) for k, v in params.items()}


def write(name, tensors):
    out = {k: v.detach().to(torch.float32).contiguous() for k, v in tensors.items()}
    base = os.environ.get("EXPLORER_FIXTURES_OUT")
    if base:
        path = os.path.join(base, f"{name}.safetensors")
    else:
        path = os.path.join(ROOT, "plugins", "explorers", name, "tests", "fixtures", f"{name}.safetensors")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    save_file(out, path)
    print(f"wrote {os.path.relpath(path, ROOT)} ({len(out)} tensors)")


def scalar(x):
    return torch.tensor([x], dtype=DT)


def prefixed(prefix, params):
    return {prefix + k: v for k, v in params.items()}


# ---- LBS (§7.4) ----------------------------------------------------------------------------------


def lbs_params(d, F, layers, units):
    p = {}
    fan = F
    for i in range(layers):
        p[f"l{i}.weight"], p[f"l{i}.bias"] = torch_default_linear(d, fan, units)
        fan = units
    p["out.weight"], p["out.bias"] = torch_default_linear(d, fan, 1)
    return p


def lbs_net(w, x):
    layers = sum(1 for k in w if k.endswith(".weight")) - 1
    h = x
    for i in range(layers):
        h = torch.nn.functional.elu(h @ w[f"l{i}.weight"] + w[f"l{i}.bias"])
    return (h @ w["out.weight"] + w["out.bias"])[..., 0]


def lbs_loss(w, feat, kl):
    mu = lbs_net(w, feat)
    return (0.5 * (kl - mu) ** 2 + 0.5 * math.log(2 * math.pi)).mean()


def lbs():
    """MLP(F -> units x layers ELU -> 1); loss -log N(kl; mlp(feat), 1); reward mlp(feat)."""
    d = Draw(101)
    S, D, layers, units = 6, 4, 2, 16
    F = S + D
    B, T, N, Ti = 3, 4, 2, 5
    p = lbs_params(d, F, layers, units)
    net = lbs_net

    feat = d.normal(B, T, F)
    kl = d.normal(B, T).abs() * 3.0
    im_feat = d.normal(N, Ti, F)
    grad_r = d.normal(N, Ti)

    w = leaf(p)
    x = im_feat.clone().requires_grad_(True)
    r0 = net(w, x)
    (r0 * grad_r).sum().backward()
    dfeat0 = x.grad.clone()

    w = leaf(p)
    opt = Adam(w)

    def loss_fn():
        return lbs_loss(w, feat, kl)

    l1 = opt.step(loss_fn())
    l2 = opt.step(loss_fn())
    with torch.no_grad():
        r2 = net(w, im_feat)
    write(
        "lbs",
        {
            **prefixed("w.", p),
            "in.feat": feat,
            "in.kl": kl,
            "im.feat": im_feat,
            "reward0": r0,
            "grad_r": grad_r,
            "dfeat0": dfeat0,
            "loss1": scalar(l1),
            "loss2": scalar(l2),
            **prefixed("w2.", w),
            "reward2": r2,
        },
    )


# ---- Plan2Explore (§7.3) -------------------------------------------------------------------------

P2E_K = 5


def p2e_params(d, F, A, E, H, K=P2E_K):
    p = {}
    for k in range(K):
        p[f"m{k}.fc1.weight"], p[f"m{k}.fc1.bias"] = torch_default_linear(d, F + A, H)
        p[f"m{k}.fc2.weight"], p[f"m{k}.fc2.bias"] = torch_default_linear(d, H, E)
    return p


def p2e_model(w, k, x):
    h = torch.relu(x @ w[f"m{k}.fc1.weight"] + w[f"m{k}.fc1.bias"])
    return h @ w[f"m{k}.fc2.weight"] + w[f"m{k}.fc2.bias"]


def p2e_models(w):
    return sum(1 for k in w if k.endswith(".fc1.weight"))


def p2e_reward(w, feat, action):
    x = torch.cat([feat[:, :-1], action[:, 1:]], dim=-1)
    preds = torch.stack([p2e_model(w, k, x) for k in range(p2e_models(w))])  # (K, N, T-1, E)
    var = preds.var(dim=0, unbiased=True).mean(dim=-1)
    return torch.cat([torch.zeros_like(var[:, :1]), var], dim=1)


def p2e_loss(w, feat, action, embed):
    x = torch.cat([feat[:, :-1], action[:, 1:]], dim=-1)
    y = embed[:, 1:]
    return torch.stack([(y - p2e_model(w, k, x)).norm(dim=-1).mean() for k in range(p2e_models(w))]).mean()


def p2e():
    """5 x [Linear(F+A -> H) ReLU Linear(H -> E)]; train sg(feat_t), a_{t+1} -> sg(embed_{t+1}) with
    the mean L2 norm; reward r_0 = 0, r_t = mean_E Var_k(f_k(feat_{t-1}, a_t)) (unbiased)."""
    d = Draw(202)
    S, D, A, E, H = 4, 3, 2, 5, 6
    F = S + D
    B, T, N, Ti = 2, 4, 3, 4
    p = p2e_params(d, F, A, E, H)
    reward = p2e_reward

    feat = d.normal(B, T, F)
    action = d.uniform(-1, 1, B, T, A)
    embed = d.normal(B, T, E)
    im_feat = d.normal(N, Ti, F)
    im_action = d.uniform(-1, 1, N, Ti, A)
    im_action[:, 0] = 0.0
    grad_r = d.normal(N, Ti)

    w = leaf(p)
    x = im_feat.clone().requires_grad_(True)
    r0 = reward(w, x, im_action)
    (r0 * grad_r).sum().backward()
    dfeat0 = x.grad.clone()

    w = leaf(p)
    opt = Adam(w)

    def loss_fn():
        return p2e_loss(w, feat, action, embed)

    l1 = opt.step(loss_fn())
    l2 = opt.step(loss_fn())
    with torch.no_grad():
        r2 = reward(w, im_feat, im_action)
    write(
        "p2e",
        {
            **prefixed("w.", p),
            "in.feat": feat,
            "in.action": action,
            "in.embed": embed,
            "im.feat": im_feat,
            "im.action": im_action,
            "reward0": r0,
            "grad_r": grad_r,
            "dfeat0": dfeat0,
            "loss1": scalar(l1),
            "loss2": scalar(l2),
            **prefixed("w2.", w),
            "reward2": r2,
        },
    )


# ---- ICM (§7.1) ----------------------------------------------------------------------------------


def icm_params(d, E, A, H):
    return {
        "fc1.weight": orthogonal(d, E + A, H, 1.0),
        "fc1.bias": torch.zeros(H, dtype=DT),
        "fc2.weight": orthogonal(d, H, E, 1.0),
        "fc2.bias": torch.zeros(E, dtype=DT),
    }


def icm_err(w, embed, action):
    x = torch.cat([embed[:, :-1], action[:, 1:]], dim=-1)
    pred = torch.relu(x @ w["fc1.weight"] + w["fc1.bias"]) @ w["fc2.weight"] + w["fc2.bias"]
    return (embed[:, 1:] - pred).norm(dim=-1)


def icm_relabel(w, embed, action):
    r = torch.log1p(icm_err(w, embed, action))
    return torch.cat([torch.ones_like(r[:, :1]), r], dim=1)


def icm():
    """Forward net Linear(E+A -> E) ReLU Linear(E -> E), orthogonal init (gain 1), zero biases;
    loss mean ||e_{t+1} - f(e_t, a_{t+1})||; relabel r_0 = 1 (Q4), r_t = log(1 + ||.||)."""
    d = Draw(303)
    E, A = 6, 2
    B, T = 3, 5
    p = icm_params(d, E, A, E)
    err, relabel = icm_err, icm_relabel

    embed = d.normal(B, T, E)
    action = d.uniform(-1, 1, B, T, A)
    with torch.no_grad():
        r0 = relabel(p, embed, action)
    w = leaf(p)
    opt = Adam(w)
    l1 = opt.step(err(w, embed, action).mean())
    l2 = opt.step(err(w, embed, action).mean())
    with torch.no_grad():
        r2 = relabel(w, embed, action)
    write(
        "icm",
        {
            **prefixed("w.", p),
            "in.embed": embed,
            "in.action": action,
            "reward0": r0,
            "loss1": scalar(l1),
            "loss2": scalar(l2),
            **prefixed("w2.", w),
            "reward2": r2,
        },
    )


# ---- RND (§7.2) ----------------------------------------------------------------------------------


class RMS:
    """Running mean / variance, parallel update with the batch mean and unbiased variance."""

    def __init__(self):
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x):
        n = x.numel()
        bm, bv = float(x.mean()), float(x.var(unbiased=True))
        delta = bm - self.mean
        tot = self.count + n
        self.mean = self.mean + delta * n / tot
        self.var = (self.var * self.count + bv * n + delta * delta * self.count * n / tot) / tot
        self.count = tot


def rnd_params(d, C, HW, depth, kernels, units, rep):
    w = {}
    c, side = C, HW
    for i, k in enumerate(kernels):
        out = depth * 2**i
        w[f"conv{i}.weight"] = orthogonal(d, out, c * k * k, math.sqrt(2)).reshape(out, c, k, k)
        w[f"conv{i}.bias"] = torch.zeros(out, dtype=DT)
        c, side = out, (side - k) // 2 + 1
    fan = c * side * side
    for i, u in enumerate(units + [rep]):
        w[f"fc{i}.weight"] = orthogonal(d, fan, u, 1.0)
        w[f"fc{i}.bias"] = torch.zeros(u, dtype=DT)
        fan = u
    return w


def rnd_net(w, x):
    convs = sum(1 for k in w if k.startswith("conv") and k.endswith(".weight"))
    h = x
    for i in range(convs):
        h = torch.nn.functional.elu(torch.nn.functional.conv2d(h, w[f"conv{i}.weight"], w[f"conv{i}.bias"], stride=2))
    h = h.flatten(1)
    n = sum(1 for k in w if k.startswith("fc") and k.endswith(".weight"))
    for i in range(n):
        h = h @ w[f"fc{i}.weight"] + w[f"fc{i}.bias"]
        if i < n - 1:
            h = torch.relu(h)
    return h


def rnd_norm(x):
    mean = x.mean(dim=(0, 2, 3), keepdim=True)
    var = ((x - mean) ** 2).mean(dim=(0, 2, 3), keepdim=True)
    return ((x - mean) / torch.sqrt(var + 1e-5)).clamp(-5.0, 5.0)


def rnd_pred_err(wp, wt, x):
    return ((rnd_net(wt, x) - rnd_net(wp, x)) ** 2).mean(dim=-1)


def rnd_relabel(wp, wt, flat, rms, double_norm=True):
    """pred_err of the frames normalised twice (Q5), RMS update, r = err / (sqrt(var) + 1e-8)."""
    with torch.no_grad():
        x = rnd_norm(flat)
        e = rnd_pred_err(wp, wt, rnd_norm(x) if double_norm else x)
    rms.update(e)
    return e / (math.sqrt(rms.var) + 1e-8)


def rnd():
    """Predictor / target: CNN (depth*2^i channels, kernel k, stride 2, ELU after each, like the WM
    encoder) -> Linear ReLU Linear ReLU Linear(rep); orthogonal init (conv gain sqrt 2, linear 1),
    zero biases. Input: batch norm per channel with batch statistics (affine off, eps 1e-5), clamp
    to [-5, 5]. pred_err = mean_rep (target - pred)^2; loss = mean. Relabel (after train): BN twice
    (quirk Q5, as the reference), RMS update with the batch, r = pred_err / (sqrt(var) + 1e-8)."""
    d = Draw(404)
    C, HW, depth, kernels = 3, 16, 4, [4, 4]
    units, rep = [12, 12], 6
    B, T = 2, 3
    norm, pred_err = rnd_norm, rnd_pred_err
    pred, target = rnd_params(d, C, HW, depth, kernels, units, rep), rnd_params(d, C, HW, depth, kernels, units, rep)
    obs = d.uniform(-0.5, 0.5, B, T, C, HW, HW)
    flat = obs.reshape(B * T, C, HW, HW)

    rms = RMS()

    def relabel(wp):
        return rnd_relabel(wp, target, flat, rms).reshape(B, T)

    w = leaf(pred)
    opt = Adam(w)
    l1 = opt.step(pred_err(w, target, norm(flat)).mean())
    l2 = opt.step(pred_err(w, target, norm(flat)).mean())
    r2 = relabel(w)
    r3 = relabel(w)  # a second relabel: the running variance has moved
    write(
        "rnd",
        {
            **prefixed("w.pred.", pred),
            **prefixed("w.target.", target),
            "in.obs": obs,
            "loss1": scalar(l1),
            "loss2": scalar(l2),
            **prefixed("w2.pred.", w),
            "reward2": r2,
            "reward3": r3,
            "rms_after": torch.tensor([rms.mean, rms.var, rms.count], dtype=DT),
        },
    )


# ---- APT (§7.5) ----------------------------------------------------------------------------------


def knn_dists(pts, k, exact=False, chunk=None):
    """The k smallest Euclidean distances of each row of pts to all rows, itself included (Q6).
    exact: cdist without the |x|^2 + |y|^2 - 2xy matrix product (the fixtures); chunk: rows of the
    distance matrix at a time (memory only)."""
    mode = "donot_use_mm_for_euclid_dist" if exact else "use_mm_for_euclid_dist_if_necessary"
    chunk = chunk or pts.shape[0]
    out = [
        torch.cdist(pts[i : i + chunk], pts, compute_mode=mode).topk(k, dim=1, largest=False).values
        for i in range(0, pts.shape[0], chunk)
    ]
    return out[0] if len(out) == 1 else torch.cat(out)


def apt_reward(deter, k, exact=False, chunk=None):
    N, T, D = deter.shape
    knn = knn_dists(deter.reshape(N * T, D), k, exact, chunk)
    return knn, torch.log1p(torch.clamp(knn - 0.0, min=0.0).mean(dim=1)).reshape(N, T)


def apt():
    """All N*T imagined deter states as points; the 12 smallest Euclidean distances of each point to
    all points, itself included (Q6); r = log(1 + mean_12 max(d - 0, 0))."""
    d = Draw(505)
    N, T, D, k = 4, 6, 5, 12
    deter = d.normal(N, T, D)
    knn, r = apt_reward(deter, k, exact=True)
    write("apt", {"im.deter": deter, "knn": knn, "reward0": r})


# ---- DIAYN (§7.6) --------------------------------------------------------------------------------


def skill_mlp(draw, F, H, K):
    """Linear(F -> H) ReLU Linear(H -> H) ReLU Linear(H -> K), orthogonal (gain 1), zero biases
    (utils.weight_init): the DIAYN discriminator and the APS feature net."""
    return {
        "fc1.weight": orthogonal(draw, F, H, 1.0),
        "fc1.bias": torch.zeros(H, dtype=DT),
        "fc2.weight": orthogonal(draw, H, H, 1.0),
        "fc2.bias": torch.zeros(H, dtype=DT),
        "fc3.weight": orthogonal(draw, H, K, 1.0),
        "fc3.bias": torch.zeros(K, dtype=DT),
    }


def skill_net(w, x):
    h = torch.relu(x @ w["fc1.weight"] + w["fc1.bias"])
    h = torch.relu(h @ w["fc2.weight"] + w["fc2.bias"])
    return h @ w["fc3.weight"] + w["fc3.bias"]


def one_hot_skills(draw, shape, K):
    idx = torch.randint(0, K, shape, generator=draw.g)
    return torch.nn.functional.one_hot(idx, K).to(DT)


def diayn_reward(w, x, z):
    K = z.shape[-1]
    lq = torch.log_softmax(skill_net(w, x), dim=-1)
    return lq.gather(-1, z.argmax(-1, keepdim=True))[..., 0] - math.log(1.0 / K)


def diayn_loss(w, feat, context):
    K = context.shape[-1]
    logits = skill_net(w, feat).reshape(-1, K)
    return torch.nn.functional.cross_entropy(logits, context.reshape(-1, K).argmax(-1))


def diayn():
    """Discriminator q (skill_mlp); loss cross-entropy of q(feat) vs argmax(context), mean over
    B*T; reward log_softmax(q(feat))[argmax z] - log(1/K) for every t, differentiable in feat."""
    d = Draw(606)
    S, D, H, K = 6, 4, 12, 5
    F = S + D
    B, T, N, Ti = 3, 4, 4, 5
    p = skill_mlp(d, F, H, K)
    feat = d.normal(B, T, F)
    context = one_hot_skills(d, (B, T), K)
    im_feat = d.normal(N, Ti, F)
    # one skill per imagined start, constant along the trajectory
    im_context = one_hot_skills(d, (N, 1), K).expand(N, Ti, K).contiguous()
    grad_r = d.normal(N, Ti)

    def reward(w, x, z):
        return diayn_reward(w, x, z)

    w = leaf(p)
    x = im_feat.clone().requires_grad_(True)
    r0 = reward(w, x, im_context)
    (r0 * grad_r).sum().backward()
    dfeat0 = x.grad.clone()

    w = leaf(p)
    opt = Adam(w)

    def loss_fn():
        return diayn_loss(w, feat, context)

    with torch.no_grad():
        acc1 = (skill_net(w, feat).argmax(-1) == context.argmax(-1)).to(DT).mean()
    l1 = opt.step(loss_fn())
    l2 = opt.step(loss_fn())
    with torch.no_grad():
        r2 = reward(w, im_feat, im_context)
    write(
        "diayn",
        {
            **prefixed("w.", p),
            "in.feat": feat,
            "in.context": context,
            "im.feat": im_feat,
            "im.context": im_context,
            "reward0": r0,
            "grad_r": grad_r,
            "dfeat0": dfeat0,
            "accuracy1": acc1.reshape(1),
            "loss1": scalar(l1),
            "loss2": scalar(l2),
            **prefixed("w2.", w),
            "reward2": r2,
        },
    )


# ---- APS (§7.7) ----------------------------------------------------------------------------------


def unit_skills(draw, shape, K):
    z = draw.normal(*shape, K)
    return z / z.norm(dim=-1, keepdim=True)


def aps_reward(w, x, z, rms, k, clip, exact=False, chunk=None):
    """(entropy term, task term, knn) over all N*T states of a call, detached; updates rms."""
    N, Ti, K = z.shape
    with torch.no_grad():
        rep = skill_net(w, x).reshape(N * Ti, K)
        knn = knn_dists(rep, k, exact, chunk)  # (N*Ti, k), self first
        rms.update(knn.reshape(-1))
        ent = torch.log1p(torch.clamp(knn / rms.mean - clip, min=0.0).mean(dim=1))
        task = (z.reshape(N * Ti, K) * torch.nn.functional.normalize(rep, dim=-1)).sum(-1)
    return ent.reshape(N, Ti), task.reshape(N, Ti), knn


def aps_loss(w, feat, context):
    rep = torch.nn.functional.normalize(skill_net(w, feat), dim=-1)
    return -(context * rep).sum(-1).mean()


def aps():
    """phi (skill_mlp); loss -mean(context . normalize(phi(feat))); reward over all N*T imagined
    states (detached): PBE(phi unnormalised: k 12 incl. self (Q6), distances / RMS mean (RMS
    updated first with all N*T*k distances), max(. - 1e-4, 0), mean over k, log(1 + .)) +
    context . phi/|phi|. Three reward calls (im, im2, then im after two steps): the running mean
    carries over."""
    d = Draw(707)
    S, D, H, K, k, clip = 6, 4, 12, 5, 12, 1e-4
    F = S + D
    B, T, N, Ti = 3, 4, 4, 6
    p = skill_mlp(d, F, H, K)
    feat = d.normal(B, T, F)
    context = unit_skills(d, (B, T), K)
    im_feat = d.normal(N, Ti, F)
    im_context = unit_skills(d, (N, 1), K).expand(N, Ti, K).contiguous()
    im2_feat = d.normal(N, Ti, F, scale=2.0)
    im2_context = unit_skills(d, (N, 1), K).expand(N, Ti, K).contiguous()
    rms = RMS()

    def reward(w, x, z):
        return aps_reward(w, x, z, rms, k, clip, exact=True)

    ent0, task0, knn0 = reward(p, im_feat, im_context)
    rms0 = torch.tensor([rms.mean, rms.var, rms.count], dtype=DT)
    ent1, task1, _ = reward(p, im2_feat, im2_context)

    w = leaf(p)
    opt = Adam(w)

    def loss_fn():
        return aps_loss(w, feat, context)

    l1 = opt.step(loss_fn())
    l2 = opt.step(loss_fn())
    ent2, task2, _ = reward(w, im_feat, im_context)
    write(
        "aps",
        {
            **prefixed("w.", p),
            "in.feat": feat,
            "in.context": context,
            "im.feat": im_feat,
            "im.context": im_context,
            "im2.feat": im2_feat,
            "im2.context": im2_context,
            "knn0": knn0,
            "entropy0": ent0,
            "task0": task0,
            "reward0": ent0 + task0,
            "rms0": rms0,
            "reward1": ent1 + task1,
            "loss1": scalar(l1),
            "loss2": scalar(l2),
            **prefixed("w2.", w),
            "reward2": ent2 + task2,
            "rms_after": torch.tensor([rms.mean, rms.var, rms.count], dtype=DT),
        },
    )


# ---- bench: the same explorers at the reference shapes, fp32, timed -------------------------------


def bench(argv):
    """bench <explorer> [--batch 50] [--seq 50] [--starts 2500] [--steps 16] [--threads 1] [--reps 3]
    [--warmup 1]: the PyTorch twin of runtime/benches/explorers.rs. The same calls per update on the
    same shapes (train with the optimiser; relabel; reward; for lbs, p2e, diayn the gradient of the
    reward w.r.t. feat, as a second call that recomputes the forward pass, like the plugin's
    reward_vjp), with the networks above at the plugins' reference defaults, fp32 eager. The
    optimiser is the reference's (torch.optim.Adam eps 1e-5, clip_grad_norm_ 100, multiplicative
    decay 1e-6). Prints JSON lines like runtime/benches/update.rs."""
    import json
    import resource
    import statistics
    import time

    name = argv[0]
    opt = {argv[i].lstrip("-"): argv[i + 1] for i in range(1, len(argv) - 1, 2)}
    B, T = int(opt.get("batch", 50)), int(opt.get("seq", 50))
    N, H = int(opt.get("starts", 2500)), int(opt.get("steps", 16))
    threads, reps, warm = int(opt.get("threads", 1)), int(opt.get("reps", 3)), int(opt.get("warmup", 1))
    torch.set_num_threads(threads)
    CL, GR, DE, E, A, K12, CHUNK = 32, 32, 200, 1536, 6, 12, 2048
    F = CL * GR + DE
    g = torch.Generator().manual_seed(1)
    f32 = torch.float32
    d = Draw(0)

    def feat(*lead):
        idx = torch.randint(0, CL, (*lead, GR), generator=g)
        stoch = torch.nn.functional.one_hot(idx, CL).to(f32).reshape(*lead, GR * CL)
        return torch.cat([stoch, torch.randn(*lead, DE, generator=g).tanh()], dim=-1)

    def leaf32(p):
        return {k: v.to(f32).clone().requires_grad_(True) for k, v in p.items()}

    class RefOpt:  # the reference's Optimizer: clip, multiplicative decay, Adam(eps 1e-5)
        def __init__(s, w):
            s.ps = list(w.values())
            s.o = torch.optim.Adam(s.ps, lr=ADAM["lr"], eps=ADAM["eps"])

        def step(s, loss):
            s.o.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(s.ps, ADAM["clip"])
            with torch.no_grad():
                for p in s.ps:
                    p.mul_(1 - ADAM["wd"])
            s.o.step()

    def vjp(fn, x, grad):
        x = x.detach().requires_grad_(True)
        return torch.autograd.grad(fn(x), x, grad)[0]

    grad = torch.randn(N, H, generator=g)
    im_action = torch.rand(N, H, A, generator=g) * 2 - 1
    im_action[:, 0] = 0.0
    calls = {}
    if name == "lbs":
        w = leaf32(lbs_params(d, F, 4, 400))
        o, x, kl, imf = RefOpt(w), feat(B, T), torch.randn(B, T, generator=g).abs() * 3, feat(N, H)
        calls["train"] = lambda: o.step(lbs_loss(w, x, kl))
        calls["reward"] = lambda: lbs_net(w, imf)
        calls["reward_vjp"] = lambda: vjp(lambda y: lbs_net(w, y), imf, grad)
    elif name == "p2e":
        w = leaf32(p2e_params(d, F, A, E, E))
        o, x, imf = RefOpt(w), feat(B, T), feat(N, H)
        act, emb = torch.rand(B, T, A, generator=g) * 2 - 1, torch.randn(B, T, E, generator=g)
        calls["train"] = lambda: o.step(p2e_loss(w, x, act, emb))
        calls["reward"] = lambda: p2e_reward(w, imf, im_action)
        calls["reward_vjp"] = lambda: vjp(lambda y: p2e_reward(w, y, im_action), imf, grad)
    elif name == "icm":
        w = leaf32(icm_params(d, E, A, E))
        o, emb = RefOpt(w), torch.randn(B, T, E, generator=g)
        act = torch.rand(B, T, A, generator=g) * 2 - 1
        calls["train"] = lambda: o.step(icm_err(w, emb, act).mean())
        calls["relabel"] = lambda: icm_relabel(w, emb, act)
    elif name == "rnd":
        mk = lambda: rnd_params(d, 3, 64, 48, [4, 4, 4, 4], [1536, 1536], 512)
        w, wt = leaf32(mk()), {k: v.to(f32) for k, v in mk().items()}
        o, rms = RefOpt(w), RMS()
        flat = torch.rand(B * T, 3, 64, 64, generator=g) - 0.5
        calls["train"] = lambda: o.step(rnd_pred_err(w, wt, rnd_norm(flat)).mean())
        calls["relabel"] = lambda: rnd_relabel(w, wt, flat, rms)
    elif name == "apt":
        deter = torch.randn(N, H, DE, generator=g).tanh()
        calls["train"] = lambda: None
        calls["reward"] = lambda: apt_reward(deter, K12, chunk=CHUNK)
    elif name in ("diayn", "aps"):
        Kz = 50 if name == "diayn" else 5
        w = leaf32(skill_mlp(d, F, F, Kz))
        o, x, imf = RefOpt(w), feat(B, T), feat(N, H)
        if name == "diayn":  # one skill per sequence / start, constant in time
            z = torch.nn.functional.one_hot(torch.randint(0, Kz, (B, 1), generator=g), Kz).to(f32).expand(B, T, Kz)
            imz = torch.nn.functional.one_hot(torch.randint(0, Kz, (N, 1), generator=g), Kz).to(f32).expand(N, H, Kz)
            calls["train"] = lambda: o.step(diayn_loss(w, x, z))
            calls["reward"] = lambda: diayn_reward(w, imf, imz)
            calls["reward_vjp"] = lambda: vjp(lambda y: diayn_reward(w, y, imz), imf, grad)
        else:
            unit = lambda *s: torch.nn.functional.normalize(torch.randn(*s, Kz, generator=g), dim=-1)
            z, imz, rms = unit(B, 1).expand(B, T, Kz), unit(N, 1).expand(N, H, Kz), RMS()
            calls["train"] = lambda: o.step(aps_loss(w, x, z))
            calls["reward"] = lambda: aps_reward(w, imf, imz, rms, K12, 1e-4, chunk=CHUNK)
    else:
        raise SystemExit(f"bench: unknown explorer {name!r}")

    times = {c: [] for c in calls}
    total = []
    for i in range(warm + reps):
        s = 0.0
        for c, fn in calls.items():
            t0 = time.perf_counter()
            if c in ("reward", "relabel"):
                with torch.no_grad():
                    fn()
            else:
                fn()
            ms = (time.perf_counter() - t0) * 1e3
            s += ms
            if i >= warm:
                times[c].append(ms)
        if i >= warm:
            total.append(s)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def line(bench, variant, ts):
        print(json.dumps(dict(fw="torch", bench=bench, variant=variant, threads=str(threads),
                              median_ms=round(statistics.median(ts), 3), min_ms=round(min(ts), 3), reps=len(ts),
                              all_ms=[round(x, 2) for x in ts], peak_rss_mb=round(peak))), flush=True)

    for c, ts in times.items():
        line(f"{name}_{c}", f"b{B}_t{T}" if c in ("train", "relabel") else f"n{N}_t{H}", ts)
    line(f"{name}_total", f"b{B}_t{T}_n{N}_t{H}", total)


ALL = {"lbs": lbs, "p2e": p2e, "icm": icm, "rnd": rnd, "apt": apt, "diayn": diayn, "aps": aps}

if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "bench":
    bench(sys.argv[2:])
elif __name__ == "__main__":
    torch.manual_seed(0)
    names = sys.argv[1:] or list(ALL)
    for n in names:
        ALL[n]()
