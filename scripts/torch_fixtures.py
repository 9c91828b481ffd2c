"""PyTorch reference for reverie's DreamerV2 world model and actor-critic, on tiny shapes.

Implements the forward pass and losses of docs/reference-notes.md §5-6 independently of the Rust
code, with PyTorch's own primitives (F.layer_norm, torch.distributions KL / log-prob / entropy,
conv2d / conv_transpose2d), and writes fixtures that the Rust tests compare against:

  runtime/tests/fixtures/wm_pixels.safetensors   world-model losses and gradients (CNN enc/dec)
  runtime/tests/fixtures/wm_state.safetensors    the same with the MLP encoder/decoder
  runtime/tests/fixtures/ac.safetensors          imagination, lambda-returns, actor/critic losses
                                                 and gradients (world model, reward head and slow
                                                 critic frozen; dynamics backprop into the actor)
  runtime/tests/fixtures/parts.safetensors       lambda-return, KL balance (above and below the
                                                 free nats), truncated-normal actor, ST sampler
  runtime/tests/fixtures/*_autocast.safetensors  wm_pixels, wm_state and ac again with the same
                                                 weights, inputs and noise, computed under
                                                 torch.autocast("cpu", bfloat16) (config
                                                 precision = "bf16")

Each file holds `w.<param>` weights in reverie's layout (Linear weights stored (in, out)),
`in.*` inputs, `noise.<i>` the noise tensors in the order the Rust code draws them, `out.*`
expected values and `grad.<param>` expected gradients; the metadata holds the agent config as
JSON. The weights are first written to a safetensors file and read back, so the reference
computes from exactly the bytes the Rust side loads.

    python3 -m venv .venv-bench && .venv-bench/bin/pip install torch numpy safetensors
    .venv-bench/bin/python scripts/torch_fixtures.py
"""
import contextlib
import json
import os
import sys

import torch
import torch.nn.functional as F
from torch.distributions import Independent, Normal, OneHotCategorical, kl_divergence
from safetensors.torch import load_file, save_file

torch.set_default_dtype(torch.float32)
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "runtime", "tests", "fixtures")

CFG = {
    "model": {
        "encoder": {"cnn_depth": 4, "cnn_kernels": [4, 4, 4, 4], "mlp_layers": 2, "mlp_units": 10},
        "decoder": {"cnn_depth": 4, "cnn_kernels": [5, 5, 6, 6], "mlp_layers": 2, "mlp_units": 10},
        "rssm": {"deter": 16, "hidden": 12, "stoch": 4, "discrete": 5, "ln_eps": 1e-5},
        "reward_head": {"layers": 2, "units": 16},
        "kl": {"free": 1.0, "balance": 0.8, "free_avg": True},
        "loss_scales": {"kl": 1.0, "obs": 1.0, "reward": 1.0},
        "reward_grad": False,
    },
    "behavior": {
        "actor": {"layers": 2, "units": 16},
        "critic": {"layers": 2, "units": 16},
        "actor_min_std": 0.1,
        "actor_ent": 0.1,
        "imag_horizon": 4,
        "discount": 0.99,
        "discount_lambda": 0.95,
        "slow_target_update": 100,
        "reward_norm": {"momentum": 0.9, "scale": 1.0, "eps": 1e-8},
    },
}
A = 2
M, R, B = CFG["model"], CFG["model"]["rssm"], CFG["behavior"]
S, C = R["stoch"], R["discrete"]
STOCH = S * C
FEAT = STOCH + R["deter"]


# ---------------------------------------------------------------- weights (torch default init)
def u(shape, fan_in, g):
    b = 1.0 / fan_in ** 0.5
    return (torch.rand(shape, generator=g) * 2 - 1) * b


def linear_w(W, name, i, o, g, bias=True):
    W[name + ".weight"] = u((i, o), i, g)  # reverie layout (in, out)
    if bias:
        W[name + ".bias"] = u((o,), i, g)


def mlp_w(W, name, i, units, layers, out, g):
    d = i
    for k in range(layers):
        linear_w(W, f"{name}.l{k}", d, units, g)
        d = units
    if out is not None:
        linear_w(W, f"{name}.out", d, out, g)


def make_weights(obs, g):
    W = {}
    if obs == "pixels":
        d, c = M["encoder"]["cnn_depth"], 3
        hw = 64
        for i, k in enumerate(M["encoder"]["cnn_kernels"]):
            o = d << i
            W[f"encoder.conv{i}.weight"] = u((o, c, k, k), c * k * k, g)
            W[f"encoder.conv{i}.bias"] = u((o,), c * k * k, g)
            c, hw = o, (hw - k) // 2 + 1
        embed = c * hw * hw
    else:
        mlp_w(W, "encoder", STATE_DIM, M["encoder"]["mlp_units"], M["encoder"]["mlp_layers"], None, g)
        embed = M["encoder"]["mlp_units"]
    h = R["hidden"]
    linear_w(W, "rssm.img_in", STOCH + A, h, g)
    linear_w(W, "rssm.gru.lin", h + R["deter"], 3 * R["deter"], g)
    W["rssm.gru.ln.weight"] = 1 + 0.1 * torch.randn(3 * R["deter"], generator=g)
    W["rssm.gru.ln.bias"] = 0.1 * torch.randn(3 * R["deter"], generator=g)
    linear_w(W, "rssm.img_out", R["deter"], h, g)
    linear_w(W, "rssm.img_dist", h, STOCH, g)
    linear_w(W, "rssm.obs_out", R["deter"] + embed, h, g)
    linear_w(W, "rssm.obs_dist", h, STOCH, g)
    if obs == "pixels":
        d = M["decoder"]["cnn_depth"]
        ks = M["decoder"]["cnn_kernels"]
        linear_w(W, "decoder.lin", FEAT, 32 * d, g)
        c = 32 * d
        for i, k in enumerate(ks):
            o = 3 if i == len(ks) - 1 else d << (len(ks) - 2 - i)
            W[f"decoder.convt{i}.weight"] = u((c, o, k, k), o * k * k, g)
            W[f"decoder.convt{i}.bias"] = u((o,), o * k * k, g)
            c = o
    else:
        mlp_w(W, "decoder", FEAT, M["decoder"]["mlp_units"], M["decoder"]["mlp_layers"], STATE_DIM, g)
    mlp_w(W, "heads.reward", FEAT, M["reward_head"]["units"], M["reward_head"]["layers"], 1, g)
    mlp_w(W, "actor", FEAT, B["actor"]["units"], B["actor"]["layers"], None, g)
    linear_w(W, "actor.mean", B["actor"]["units"], A, g)
    linear_w(W, "actor.std", B["actor"]["units"], A, g)
    mlp_w(W, "critic", FEAT, B["critic"]["units"], B["critic"]["layers"], 1, g)
    mlp_w(W, "critic_slow", FEAT, B["critic"]["units"], B["critic"]["layers"], 1, g)
    return W


STATE_DIM = 5


# ---------------------------------------------------------------- model
def lin(P, name, x):
    y = x @ P[name + ".weight"]
    b = P.get(name + ".bias")
    return y + b if b is not None else y


def mlp(P, name, x, layers):
    for k in range(layers):
        x = F.elu(lin(P, f"{name}.l{k}", x))
    return lin(P, f"{name}.out", x) if f"{name}.out.weight" in P else x


def encoder(P, obs, x):
    if obs == "pixels":
        for i in range(len(M["encoder"]["cnn_kernels"])):
            x = F.elu(F.conv2d(x, P[f"encoder.conv{i}.weight"], P[f"encoder.conv{i}.bias"], stride=2))
        return x.flatten(1)
    return mlp(P, "encoder", x, M["encoder"]["mlp_layers"])


def decoder(P, obs, f):
    if obs == "pixels":
        d = M["decoder"]["cnn_depth"]
        x = lin(P, "decoder.lin", f).reshape(f.shape[0], 32 * d, 1, 1)
        for i in range(len(M["decoder"]["cnn_kernels"])):
            # ELU after every layer including the last (quirk Q1, as the reference).
            x = F.elu(F.conv_transpose2d(x, P[f"decoder.convt{i}.weight"], P[f"decoder.convt{i}.bias"], stride=2))
        return x
    return mlp(P, "decoder", f, M["decoder"]["mlp_layers"])


def gru(P, x, h):
    n = R["deter"]
    parts = lin(P, "rssm.gru.lin", torch.cat([x, h], -1))
    parts = F.layer_norm(parts, (3 * n,), P["rssm.gru.ln.weight"], P["rssm.gru.ln.bias"], eps=R["ln_eps"])
    reset, cand, update = torch.split(parts, n, -1)
    reset = torch.sigmoid(reset)
    cand = torch.tanh(reset * cand)
    update = torch.sigmoid(update - 1.0)
    return update * cand + (1 - update) * h


def st_sample(logits, uni):
    """One-hot Gumbel-max sample from uniform noise plus probs - sg(probs)."""
    g = -torch.log(-torch.log(uni.clamp(1e-6, 1 - 1e-6)))
    idx = (logits.detach() + g).argmax(-1)
    oh = F.one_hot(idx, logits.shape[-1]).to(logits.dtype)
    p = torch.softmax(logits, -1)
    return oh + p - p.detach()


def img_step(P, stoch, deter, a, uni=None):
    x = F.elu(lin(P, "rssm.img_in", torch.cat([stoch, a], -1)))
    deter = gru(P, x, deter)
    logits = lin(P, "rssm.img_dist", F.elu(lin(P, "rssm.img_out", deter))).reshape(-1, S, C)
    stoch = st_sample(logits, uni).reshape(-1, STOCH) if uni is not None else None
    return deter, logits, stoch


def cat_dist(logits):
    return Independent(OneHotCategorical(logits=logits), 1)


def kl_balance(post, prior, kl):
    lhs = kl_divergence(cat_dist(post), cat_dist(prior.detach()))
    rhs = kl_divergence(cat_dist(post.detach()), cat_dist(prior))
    free = kl["free"]
    if kl["free_avg"]:
        ll, rr = torch.clamp(lhs.mean(), min=free), torch.clamp(rhs.mean(), min=free)
    else:
        ll, rr = torch.clamp(lhs, min=free).mean(), torch.clamp(rhs, min=free).mean()
    mix = 1 - kl["balance"]
    return mix * ll + (1 - mix) * rr, lhs


def wm_loss(P, obs_kind, batch, noise):
    obs, act, rew, first = batch["obs"], batch["action"], batch["reward"], batch["is_first"]
    b, t = rew.shape
    embed = encoder(P, obs_kind, obs.flatten(0, 1)).reshape(b, t, -1)
    stoch = torch.zeros(b, STOCH)
    deter = torch.zeros(b, R["deter"])
    posts, priors, stochs, deters = [], [], [], []
    for i in range(t):
        keep = (1 - first[:, i]).unsqueeze(1)
        stoch, deter, a = stoch * keep, deter * keep, act[:, i] * keep
        # The prior's sample is never read inside observe, so it is not drawn (as in the Rust port).
        deter, prior, _ = img_step(P, stoch, deter, a)
        y = F.elu(lin(P, "rssm.obs_out", torch.cat([deter, embed[:, i]], -1)))
        post = lin(P, "rssm.obs_dist", y).reshape(b, S, C)
        stoch = st_sample(post, noise[i]).reshape(b, STOCH)
        posts.append(post); priors.append(prior); stochs.append(stoch); deters.append(deter)
    post = torch.stack(posts, 1); prior = torch.stack(priors, 1)
    feat = torch.cat([torch.stack(stochs, 1), torch.stack(deters, 1)], -1)
    kl_loss, kl_lhs = kl_balance(post, prior, M["kl"])
    ff = feat.flatten(0, 1)
    mean = decoder(P, obs_kind, ff)
    ev = 3 if obs_kind == "pixels" else 1
    obs_loss = -Independent(Normal(mean, 1.0), ev).log_prob(obs.flatten(0, 1)).mean()
    rf = ff if M["reward_grad"] else ff.detach()
    reward_loss = -Normal(mlp(P, "heads.reward", rf, M["reward_head"]["layers"]), 1.0).log_prob(rew.reshape(-1, 1)).mean()
    loss = kl_loss + obs_loss + reward_loss
    return dict(loss=loss, kl_loss=kl_loss, obs_loss=obs_loss, reward_loss=reward_loss,
                model_kl=kl_lhs.mean()), feat, torch.stack(stochs, 1), torch.stack(deters, 1)


def actor_dist(P, f):
    h = mlp(P, "actor", f, B["actor"]["layers"])
    mean = torch.tanh(lin(P, "actor.mean", h))
    std = 2 * torch.sigmoid(lin(P, "actor.std", h) / 2) + B["actor_min_std"]
    return mean, std


def trunc_sample(mean, std, eps):
    x = mean + std * eps
    c = torch.clamp(x, -1 + 1e-6, 1 - 1e-6)
    return x - x.detach() + c.detach()


def lambda_return(r, v, disc, lam):
    h = r.shape[0] - 1
    nxt, out = v[h], []
    for t in reversed(range(h)):
        nxt = r[t] + disc * ((1 - lam) * v[t + 1] + lam * nxt)
        out.append(nxt)
    return torch.stack(out[::-1])


def ac_losses(P, stoch0, deter0, noise):
    """Imagination from (stoch0, deter0) and the losses; world model, reward head and slow critic
    must be frozen by the caller (requires_grad False)."""
    H = B["imag_horizon"]
    stoch, deter = stoch0, deter0
    feats = [torch.cat([stoch, deter], -1)]
    ents, k = [], 0
    for _ in range(H):
        mean, std = actor_dist(P, feats[-1].detach())
        a = trunc_sample(mean, std, noise[k]); k += 1
        ents.append(Independent(Normal(mean, std), 1).entropy())
        deter, _, stoch = img_step(P, stoch, deter, a, noise[k]); k += 1
        feats.append(torch.cat([stoch, deter], -1))
    feat = torch.stack(feats)  # (H+1, N, F)
    reward = mlp(P, "heads.reward", feat, M["reward_head"]["layers"]).squeeze(-1)
    rn = B["reward_norm"]
    mag = rn["momentum"] * 1.0 + (1 - rn["momentum"]) * reward.detach().abs().mean()
    reward = reward / (mag + rn["eps"]) * rn["scale"]
    value = mlp(P, "critic_slow", feat, B["critic"]["layers"]).squeeze(-1)
    target = lambda_return(reward, value, B["discount"], B["discount_lambda"])
    w = torch.tensor([B["discount"] ** t for t in range(H + 1)]).unsqueeze(1)
    ent = torch.stack(ents[:-1])
    actor_loss = -(w[:-2] * (target[1:] + B["actor_ent"] * ent)).mean()
    v = mlp(P, "critic", feat[:-1].detach(), B["critic"]["layers"])
    critic_loss = -(w[:-1] * Normal(v, 1.0).log_prob(target.detach().unsqueeze(-1)).squeeze(-1)).mean()
    return actor_loss, critic_loss, target, reward, feat


# ---------------------------------------------------------------- fixtures
def roundtrip(W, path):
    save_file({k: v.contiguous() for k, v in W.items()}, path)
    return load_file(path)


def params(W):
    return {k: v.clone().requires_grad_(True) for k, v in W.items()}


def batch_for(obs_kind, g, b=2, t=3):
    if obs_kind == "pixels":
        obs = torch.rand(b, t, 3, 64, 64, generator=g) - 0.5
    else:
        obs = torch.randn(b, t, STATE_DIM, generator=g)
    first = torch.zeros(b, t)
    first[:, 0] = 1
    first[1, 2] = 1  # an episode boundary inside a window
    return dict(obs=obs, action=torch.rand(b, t, A, generator=g) * 2 - 1,
                reward=torch.randn(b, t, generator=g), is_first=first)


def write(name, tensors, meta):
    path = os.path.join(OUT, name)
    save_file({k: v.detach().contiguous().float() for k, v in tensors.items()}, path,
              metadata={k: json.dumps(v) for k, v in meta.items()})
    print(f"wrote {path} ({os.path.getsize(path)} bytes, {len(tensors)} tensors)")


def precision(autocast):
    """The forward pass's context and the config the fixture records for it."""
    if autocast:
        return torch.autocast("cpu", dtype=torch.bfloat16), {**CFG, "precision": "bf16"}
    return contextlib.nullcontext(), CFG


def fixture_name(base, autocast):
    return f"{base}_autocast.safetensors" if autocast else f"{base}.safetensors"


def wm_fixture(obs_kind, seed, autocast=False):
    g = torch.Generator().manual_seed(seed)
    W = roundtrip(make_weights(obs_kind, g), os.path.join(OUT, f".tmp_{obs_kind}.safetensors"))
    os.remove(os.path.join(OUT, f".tmp_{obs_kind}.safetensors"))
    batch = batch_for(obs_kind, g)
    b, t = batch["reward"].shape
    noise = [torch.rand(b, S, C, generator=g) for _ in range(t)]
    P = params(W)
    ctx, cfg = precision(autocast)
    with ctx:
        out, feat, _, _ = wm_loss(P, obs_kind, batch, noise)
    out["loss"].float().backward()
    T = {f"w.{k}": v for k, v in W.items()}
    T.update({f"in.{k}": v for k, v in batch.items()})
    T.update({f"noise.{i}": n for i, n in enumerate(noise)})
    T.update({f"out.{k}": v.reshape(1) for k, v in out.items()})
    T["out.feat"] = feat
    wm_prefixes = ("encoder.", "rssm.", "decoder.", "heads.")
    for k, p in P.items():
        if k.startswith(wm_prefixes):
            T[f"grad.{k}"] = p.grad if p.grad is not None else torch.zeros_like(p)
    obs_space = {"Pixels": {"height": 64, "width": 64, "channels": 3}} if obs_kind == "pixels" else {"State": {"dim": STATE_DIM}}
    write(fixture_name(f"wm_{obs_kind}", autocast), T,
          {"config": cfg, "obs_space": obs_space, "action_dim": A})


def ac_fixture(seed, autocast=False):
    g = torch.Generator().manual_seed(seed)
    W = make_weights("state", g)
    n = 6
    idx = torch.randint(0, C, (n, S), generator=g)
    stoch0 = F.one_hot(idx, C).float().reshape(n, STOCH)
    deter0 = torch.randn(n, R["deter"], generator=g)
    noise = []
    for _ in range(B["imag_horizon"]):
        noise.append(torch.randn(n, A, generator=g) * 1.5)  # large enough that some samples clamp
        noise.append(torch.rand(n, S, C, generator=g))
    P = {k: (v.clone().requires_grad_(k.startswith(("actor.", "critic.")))) for k, v in W.items()}
    ctx, cfg = precision(autocast)
    with ctx:
        actor_loss, critic_loss, target, reward, feat = ac_losses(P, stoch0, deter0, noise)
    actor_loss, critic_loss = actor_loss.float(), critic_loss.float()
    actor_loss.backward(retain_graph=True)
    ga = {k: P[k].grad.clone() for k in P if k.startswith("actor.")}
    for k in P:
        if P[k].grad is not None:
            P[k].grad = None
    critic_loss.backward()
    gc = {k: P[k].grad.clone() for k in P if k.startswith("critic.")}
    T = {f"w.{k}": v for k, v in W.items()}
    T["in.stoch"], T["in.deter"] = stoch0, deter0
    T.update({f"noise.{i}": x for i, x in enumerate(noise)})
    T["out.actor_loss"] = actor_loss.reshape(1)
    T["out.critic_loss"] = critic_loss.reshape(1)
    T["out.target"] = target
    T["out.reward"] = reward
    T["out.feat"] = feat
    T.update({f"grad.{k}": v for k, v in {**ga, **gc}.items()})
    write(fixture_name("ac", autocast), T,
          {"config": cfg, "obs_space": {"State": {"dim": STATE_DIM}}, "action_dim": A})


def parts_fixture(seed):
    g = torch.Generator().manual_seed(seed)
    T = {}
    # lambda-return
    r = torch.randn(6, 4, generator=g); v = torch.randn(6, 4, generator=g)
    T["lam.reward"], T["lam.value"] = r, v
    T["lam.out"] = lambda_return(r, v, 0.99, 0.95)
    # KL balance: a case above the free nats (large logits) and one below (small logits).
    for case, scale in [("above", 3.0), ("below", 0.1)]:
        post = (torch.randn(3, 2, S, C, generator=g) * scale).requires_grad_(True)
        prior = (torch.randn(3, 2, S, C, generator=g) * scale).requires_grad_(True)
        loss, lhs = kl_balance(post, prior, M["kl"])
        loss.backward()
        T[f"kl_{case}.post"], T[f"kl_{case}.prior"] = post, prior
        T[f"kl_{case}.loss"] = loss.reshape(1)
        T[f"kl_{case}.lhs"] = lhs
        T[f"kl_{case}.grad_post"], T[f"kl_{case}.grad_prior"] = post.grad, prior.grad
    # truncated-normal actor: sample, log-prob and entropy of the untruncated Normal, gradients.
    W = make_weights("state", g)
    P = {k: v.clone().requires_grad_(True) for k, v in W.items() if k.startswith("actor.")}
    f = torch.randn(5, FEAT, generator=g)
    eps = torch.randn(5, A, generator=g) * 2
    wts = torch.randn(5, A, generator=g)
    mean, std = actor_dist(P, f)
    x = trunc_sample(mean, std, eps)
    d = Independent(Normal(mean, std), 1)
    lp, ent = d.log_prob(x.detach()), d.entropy()
    obj = (x * wts).sum() + lp.sum() + ent.sum()
    obj.backward()
    T.update({f"actor.w.{k}": v for k, v in W.items() if k.startswith("actor.")})
    T["actor.feat"], T["actor.eps"], T["actor.wts"] = f, eps, wts
    T["actor.sample"], T["actor.mean"], T["actor.std"] = x, mean, std
    T["actor.log_prob"], T["actor.entropy"] = lp, ent
    T.update({f"actor.grad.{k}": p.grad for k, p in P.items()})
    # straight-through sampler
    logits = torch.randn(4, S, C, generator=g).requires_grad_(True)
    uni = torch.rand(4, S, C, generator=g)
    w2 = torch.randn(4, S, C, generator=g)
    s = st_sample(logits, uni)
    (s * w2).sum().backward()
    T["st.logits"], T["st.u"], T["st.w"], T["st.sample"], T["st.grad"] = logits, uni, w2, s, logits.grad
    write("parts.safetensors", T, {"config": CFG, "action_dim": A})


# ---------------------------------------------------------------- benchmark (reference shapes)
def act_bench(P, steps, reps, threads):
    """One acting step (batch 1, exploring, no autograd): encoder, obs_step with the is_first
    reset, posterior sample, actor sample; the twin of `cargo bench -p reverie --bench update --
    act --preset urlb-pixels` (per-step ms of blocks of `steps` steps, median over blocks)."""
    import statistics
    import time
    obs = [torch.rand(1, 3, 64, 64) - 0.5 for _ in range(steps)]

    def block():
        stoch, deter, a = torch.zeros(1, STOCH), torch.zeros(1, R["deter"]), torch.zeros(1, A)
        t0 = time.perf_counter()
        with torch.no_grad():
            for i, o in enumerate(obs):
                keep = 0.0 if i == 0 else 1.0
                stoch, deter, a = stoch * keep, deter * keep, a * keep
                embed = encoder(P, "pixels", o)
                deter = gru(P, F.elu(lin(P, "rssm.img_in", torch.cat([stoch, a], -1))), deter)
                y = F.elu(lin(P, "rssm.obs_out", torch.cat([deter, embed], -1)))
                stoch = st_sample(lin(P, "rssm.obs_dist", y).reshape(1, S, C), torch.rand(1, S, C)).reshape(1, STOCH)
                mean, std = actor_dist(P, torch.cat([stoch, deter], -1))
                a = trunc_sample(mean, std, torch.randn(1, A))
                a.numpy()  # the action leaves the model, as the Rust path's Vec
        return (time.perf_counter() - t0) * 1e3 / steps

    block()
    ts = [block() for _ in range(reps)]
    print(json.dumps(dict(fw="torch", bench="act_step", variant="urlb-pixels", threads=str(threads),
                          median_ms=round(statistics.median(ts), 4), min_ms=round(min(ts), 4), reps=len(ts),
                          all_ms=[round(x, 4) for x in ts])), flush=True)


def bench(argv):
    """bench wm|ac|act [--batch 50] [--seq 50] [--threads 2] [--reps 3] [--warmup 1] [--steps 100]
    [--device cpu|cuda] [--autocast 0|1]:
    one world-model update (forward, backward, clip 100, decay, Adam), one actor-critic update
    (imagination H=15 from all B*T posterior states, actor and critic steps) or one acting step
    (`act_bench`) at the reference sizes, in fp32 eager mode, or (wm, ac) with `--autocast 1`
    under torch.autocast bfloat16 (on CUDA float16, as the reference's `precision: 16`); a GPU
    update is timed to torch.cuda.synchronize."""
    import resource
    import statistics
    import time
    global CFG, M, R, B, S, C, STOCH, FEAT, A
    which = argv[0]
    opt = {argv[i].lstrip("-"): argv[i + 1] for i in range(1, len(argv) - 1, 2)}
    b, t = int(opt.get("batch", 50)), int(opt.get("seq", 50))
    threads, reps, warm = int(opt.get("threads", 2)), int(opt.get("reps", 3)), int(opt.get("warmup", 1))
    device, autocast = opt.get("device", "cpu"), opt.get("autocast", "0") == "1"
    torch.set_num_threads(threads)
    CFG = json.loads(json.dumps(CFG))
    CFG["model"].update({
        "encoder": {"cnn_depth": 48, "cnn_kernels": [4, 4, 4, 4], "mlp_layers": 4, "mlp_units": 400},
        "decoder": {"cnn_depth": 48, "cnn_kernels": [5, 5, 6, 6], "mlp_layers": 4, "mlp_units": 400},
        "rssm": {"deter": 200, "hidden": 200, "stoch": 32, "discrete": 32, "ln_eps": 1e-5},
        "reward_head": {"layers": 4, "units": 400}})
    CFG["behavior"].update({"actor": {"layers": 4, "units": 400}, "critic": {"layers": 4, "units": 400},
                            "actor_ent": 1e-4, "imag_horizon": 15, "reward_norm": {"momentum": 1.0, "scale": 1.0, "eps": 1e-8}})
    M, R, B = CFG["model"], CFG["model"]["rssm"], CFG["behavior"]
    S, C = R["stoch"], R["discrete"]
    STOCH, FEAT, A = S * C, S * C + R["deter"], 6
    g = torch.Generator().manual_seed(0)
    W = make_weights("pixels", g)
    P = {k: v.clone().requires_grad_(True) for k, v in W.items()}
    if which == "act":
        return act_bench(P, int(opt.get("steps", 100)), reps, threads)
    group = lambda pre: [P[k] for k in P if k.startswith(pre)]

    class RefOpt:  # the reference's Optimizer: clip, multiplicative decay, Adam(eps 1e-5)
        def __init__(s, ps, lr):
            s.ps, s.o = ps, torch.optim.Adam(ps, lr=lr, eps=1e-5)
        def step(s, loss):
            s.o.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(s.ps, 100.0)
            with torch.no_grad():
                for p in s.ps:
                    p.mul_(1 - 1e-6)
            s.o.step()

    batch = batch_for("pixels", g, b, t)
    if device != "cpu":
        # Weights and batch drawn on the CPU (the same values), then moved; later draws on device.
        P = {k: v.detach().to(device).requires_grad_(True) for k, v in P.items()}
        batch = {k: v.to(device) for k, v in batch.items()}
        torch.set_default_device(device)
        group = lambda pre: [P[k] for k in P if k.startswith(pre)]
    wm_opt = RefOpt(group(("encoder.", "rssm.", "decoder.", "heads.")), 3e-4)
    actor_opt, critic_opt = RefOpt(group("actor."), 8e-5), RefOpt(group("critic."), 8e-5)
    with torch.no_grad():
        _, _, st, de = wm_loss(P, "pixels", batch, [torch.rand(b, S, C) for _ in range(t)])
    stoch0, deter0 = st.reshape(b * t, STOCH), de.reshape(b * t, R["deter"])

    def wm_step():
        out, _, _, _ = wm_loss(P, "pixels", batch, [torch.rand(b, S, C) for _ in range(t)])
        wm_opt.step(out["loss"])

    def ac_step():
        for k, p in P.items():
            p.requires_grad_(k.startswith(("actor.", "critic.")))
        n = b * t
        noise = []
        for _ in range(B["imag_horizon"]):
            noise += [torch.randn(n, A), torch.rand(n, S, C)]
        al, cl, _, _, _ = ac_losses(P, stoch0, deter0, noise)
        actor_opt.step(al)
        critic_opt.step(cl)
        for p in P.values():
            p.requires_grad_(True)

    step = wm_step if which == "wm" else ac_step
    dtype = torch.float16 if device.startswith("cuda") else torch.bfloat16

    def f():
        if autocast:
            with torch.autocast(device.split(":")[0], dtype=dtype):
                step()
        else:
            step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    ts = []
    for i in range(warm + reps):
        t0 = time.perf_counter(); f(); dt = (time.perf_counter() - t0) * 1e3
        if i >= warm:
            ts.append(dt)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    fw = "torch-autocast" if autocast else "torch"
    print(json.dumps(dict(fw=fw, bench=f"{which}_update", variant=f"b{b}_t{t}", device=device, threads=str(threads),
                          median_ms=round(statistics.median(ts), 3), min_ms=round(min(ts), 3), reps=len(ts),
                          all_ms=[round(x, 1) for x in ts], peak_rss_mb=round(peak))), flush=True)


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "bench":
    bench(sys.argv[2:])
elif __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(0)
    wm_fixture("pixels", 1)
    wm_fixture("state", 2)
    ac_fixture(3)
    parts_fixture(4)
    wm_fixture("pixels", 1, autocast=True)
    wm_fixture("state", 2, autocast=True)
    ac_fixture(3, autocast=True)
    print("torch", torch.__version__, file=sys.stderr)
