"""PyTorch twin of runtime/benches/agent.rs: one step of a served DreamerV2 agent on a 64x64x3
frame with 6 actions, at given model shapes, under torch.inference_mode().

  python scripts/bench_agent.py --planner actor|dyna_mpc|mppi [--depth 16 --deter 128 --hidden 128
      --stoch 16 --discrete 16 --units 256 --layers 2] [--steps 30 --warmup 2 --threads 1 --bf16 0]

A step is what reverie's step does: the posterior update (CNN encoder, LN-GRU deter step on the
previous stoch and action, posterior head, one-hot sample), then
- actor: the actor MLP's mean (tanh);
- dyna_mpc: 25 sampled actor rollouts of horizon 5 once, then 12 iterations of 512 Gaussian
  candidates + the 25 through the prior (img_step), reward head and slow critic at every state,
  the lambda-return R_1 (gamma 0.99, lambda 0.95), top-64 softmax refit (temperature 0.5,
  momentum 0.1, std in [0.1, 2]);
- mppi: 1000 candidates of horizon 15, 100 elites, the reward sum, no policy, no critic.
Prints one JSON line like the Rust bench (fw torch, bench agent_step, variant <preset>_<planner>).
The timing twin of the computation, not a numerical fixture (weights are random)."""
import argparse, json, statistics, time
import torch
import torch.nn as nn
import torch.nn.functional as F

p = argparse.ArgumentParser()
p.add_argument("--planner", default="actor")
p.add_argument("--preset", default="cpu")
for k, d in [("depth", 16), ("deter", 128), ("hidden", 128), ("stoch", 16), ("discrete", 16),
             ("units", 256), ("layers", 2), ("steps", 30), ("warmup", 2), ("threads", 1), ("bf16", 0)]:
    p.add_argument(f"--{k}", type=int, default=d)
a = p.parse_args()
torch.set_num_threads(a.threads)
torch.manual_seed(0)
A, SK = 6, a.stoch * a.discrete


def mlp(inp, out):
    layers, d = [], inp
    for _ in range(a.layers):
        layers += [nn.Linear(d, a.units), nn.ELU()]
        d = a.units
    return nn.Sequential(*layers, nn.Linear(d, out))


class Agent(nn.Module):
    def __init__(s):
        super().__init__()
        d = a.depth
        s.convs = nn.ModuleList([nn.Conv2d(3 if i == 0 else d * 2 ** (i - 1), d * 2 ** i, 4, 2) for i in range(4)])
        embed = d * 8 * 2 * 2
        s.img_in = nn.Linear(SK + A, a.hidden)
        s.gru = nn.Linear(a.hidden + a.deter, 3 * a.deter, bias=False)
        s.ln = nn.LayerNorm(3 * a.deter)
        s.img_out, s.img_dist = nn.Linear(a.deter, a.hidden), nn.Linear(a.hidden, SK)
        s.obs_out, s.obs_dist = nn.Linear(a.deter + embed, a.hidden), nn.Linear(a.hidden, SK)
        s.actor, s.reward, s.critic = mlp(SK + a.deter, 2 * A), mlp(SK + a.deter, 1), mlp(SK + a.deter, 1)

    def sample(s, logits):
        g = logits.reshape(-1, a.stoch, a.discrete) - torch.log(-torch.log(torch.rand_like(logits.reshape(-1, a.stoch, a.discrete))))
        return F.one_hot(g.argmax(-1), a.discrete).float().reshape(-1, SK)

    def deter_step(s, stoch, deter, act):
        x = F.elu(s.img_in(torch.cat([stoch, act], -1)))
        r, c, u = s.ln(s.gru(torch.cat([x, deter], -1))).chunk(3, -1)
        r, u = torch.sigmoid(r), torch.sigmoid(u - 1)
        return u * torch.tanh(r * c) + (1 - u) * deter

    def img_step(s, stoch, deter, act):
        deter = s.deter_step(stoch, deter, act)
        return s.sample(s.img_dist(F.elu(s.img_out(deter)))), deter

    def observe(s, frame, stoch, deter, act):
        x = frame
        for c in s.convs:
            x = F.elu(c(x))
        deter = s.deter_step(stoch, deter, act)
        return s.sample(s.obs_dist(F.elu(s.obs_out(torch.cat([deter, x.flatten(1)], -1))))), deter

    def policy(s, stoch, deter, sample):
        mean, std = s.actor(torch.cat([stoch, deter], -1)).chunk(2, -1)
        mean = torch.tanh(mean)
        if not sample:
            return mean
        return (mean + (2 * torch.sigmoid(std / 2) + 0.1) * torch.randn_like(mean)).clamp(-1, 1)


m = Agent()


def plan(stoch0, deter0, samples, policy_n, horizon, elites, value):
    n = samples + policy_n
    pol = []
    if policy_n:
        s, d = stoch0.expand(policy_n, SK), deter0.expand(policy_n, a.deter)
        for _ in range(horizon):
            act = m.policy(s, d, True)
            pol.append(act)
            s, d = m.img_step(s, d, act)
        pol = torch.stack(pol, 1)
    mean, std = torch.zeros(horizon, A), torch.full((horizon, A), 2.0)
    for _ in range(12):
        acts = (mean + std * torch.randn(samples, horizon, A)).clamp(-1, 1)
        if policy_n:
            acts = torch.cat([acts, pol], 0)
        s, d = stoch0.expand(n, SK), deter0.expand(n, a.deter)
        feats = [torch.cat([s, d], -1)]
        for t in range(horizon):
            s, d = m.img_step(s, d, acts[:, t])
            feats.append(torch.cat([s, d], -1))
        f = torch.stack(feats)  # (H+1, n, F)
        r = m.reward(f).squeeze(-1)
        if value:
            v = m.critic(f).squeeze(-1)
            g = v[-1]  # R_H = v_H; R_t = r_t + gamma((1 - lambda) v_{t+1} + lambda R_{t+1}); R_1 scored
            for t in reversed(range(1, horizon)):
                g = r[t] + 0.99 * ((1 - 0.95) * v[t + 1] + 0.95 * g)
        else:
            g = r[1:].sum(0)
        ge, idx = torch.topk(g, elites)
        e = acts[idx]
        w = torch.softmax(0.5 * (ge - ge.max()), 0).reshape(-1, 1, 1)
        mu = (w * e).sum(0)
        std = ((w * (e - mu) ** 2).sum(0)).sqrt().clamp(0.1, 2.0)
        mean = 0.1 * mean + 0.9 * mu
    return mean[0]


state = dict(stoch=torch.zeros(1, SK), deter=torch.zeros(1, a.deter), act=torch.zeros(1, A))


def step(frame):
    st, de = m.observe(frame, state["stoch"], state["deter"], state["act"])
    if a.planner == "actor":
        act = m.policy(st, de, False)
    elif a.planner == "dyna_mpc":
        act = plan(st, de, 512, 25, 5, 64, True).unsqueeze(0)
    else:
        act = plan(st, de, 1000, 0, 15, 100, False).unsqueeze(0)
    state.update(stoch=st, deter=de, act=act)
    return act.tolist()


frames = torch.rand(a.steps + a.warmup, 1, 3, 64, 64) - 0.5
ms = []
with torch.inference_mode():
    for i, f in enumerate(frames):
        t = time.perf_counter()
        if a.bf16:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                step(f)
        else:
            step(f)
        if i >= a.warmup:
            ms.append((time.perf_counter() - t) * 1e3)
ms.sort()
print(json.dumps(dict(fw="torch", bench="agent_step", variant=f"{a.preset}_{a.planner}" + ("_bf16" if a.bf16 else ""),
                      threads=str(a.threads), median_ms=round(statistics.median(ms), 3),
                      p99_ms=round(ms[round((len(ms) - 1) * 0.99)], 3), min_ms=round(ms[0], 3), reps=len(ms))), flush=True)
