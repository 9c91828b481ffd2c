#!/usr/bin/env python3
"""Fidelity fixture for the dyna-mpc planner (plugins/planners/dyna-mpc, core in plugins/planners/common).

An independent PyTorch twin of reference notes §10 (`DreamerAgent.plan`), written from the spec in the
reference's own layout ((H, N, A) tensors, torch.topk, numpy-style categorical draw), on tiny shapes
with a quadratic toy return V(seq) = -scale * sum_t |a_t - target_t|^2 in place of the world model's
lambda-return. The random numbers are drawn here (torch generator, fixed seed) and written into the
fixture; the Rust test replays exactly that stream through the core's `PlannerNoise` hook, in the order the
core draws it:

  per iteration: S*H*A standard normals, laid out [S, H, A] (the twin transposes them to (H, S, A));
  then one uniform in [0, 1) for the elite draw;
  then, in explore mode, A standard normals for the training noise.

Each case runs three plan calls on one instance: a cold call (eval), a warm-started call (explore)
and, after reset(), another cold call (eval). Per call it records every iteration's elite indices
(topk order, candidates numbered as in concat(A_g, A_pi)), the drawn elite, the returned action
(clamped to the bounds as the plugin returns it; the unclipped one too, quirk Q11), the final mean
and std. Everything runs in float32 as the plugin does.

  .venv-bench/bin/python scripts/planner_fixtures.py
writes plugins/planners/dyna-mpc/tests/fixtures/dyna_mpc.json
"""

import json
import os

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "plugins/planners/dyna-mpc/tests/fixtures/dyna_mpc.json")


def f32list(t):
    return [float("%.9g" % x) for x in t.reshape(-1).tolist()]


class Twin:
    """The reference planner's state: cfg, bounds, the kept mean (warm start)."""

    def __init__(self, cfg, low, high):
        self.cfg = cfg
        self.low = torch.tensor(low, dtype=torch.float32)
        self.high = torch.tensor(high, dtype=torch.float32)
        self.prev_mean = None

    def plan(self, value_fn, policy, normals, uniform, t0, eval_mode):
        c = self.cfg
        H, A, S, K = c["horizon"], len(self.low), c["samples"], c["elites"]
        P = int(c["mixture_coef"] * S)
        it_normals = normals[: c["iterations"] * S * H * A]
        noise = normals[c["iterations"] * S * H * A :]
        # policy proposals [P, H, A] -> (H, P, A)
        A_pi = policy.reshape(P, H, A).permute(1, 0, 2)
        mean = torch.zeros(H, A)
        std = c["init_std"] * torch.ones(H, A)
        if not t0 and self.prev_mean is not None:
            mean[:-1] = self.prev_mean[1:]
        elites_log = []
        for i in range(c["iterations"]):
            eps = it_normals[i * S * H * A : (i + 1) * S * H * A].reshape(S, H, A).permute(1, 0, 2)
            A_g = torch.max(torch.min(mean.unsqueeze(1) + std.unsqueeze(1) * eps, self.high), self.low)
            acts = torch.cat([A_g, A_pi], dim=1)  # (H, N, A)
            V = value_fn(acts)  # (N,)
            elite_value, elite_idx = torch.topk(V, K, dim=0)
            elites_log.append(elite_idx.tolist())
            elite_actions = acts[:, elite_idx]  # (H, K, A)
            max_value = elite_value.max(0)[0]
            score = torch.exp(c["temperature"] * (elite_value - max_value))
            score /= score.sum(0)
            _mean = torch.sum(score[None, :, None] * elite_actions, dim=1) / (score.sum(0) + 1e-9)
            _std = torch.sqrt(
                torch.sum(score[None, :, None] * (elite_actions - _mean.unsqueeze(1)) ** 2, dim=1)
                / (score.sum(0) + 1e-9)
            )
            _std = _std.clamp(c["min_std"], c["max_std"])
            mean, std = c["momentum"] * mean + (1 - c["momentum"]) * _mean, _std
        # numpy.random.choice(p=score): cdf normalised by its last value, searchsorted right
        p = score.double().numpy()
        cdf = np.cumsum(p)
        cdf /= cdf[-1]
        chosen = int(np.searchsorted(cdf, uniform, side="right"))
        a = elite_actions[0, chosen].clone()
        self.prev_mean = mean
        if not eval_mode:
            a = a + std[0] * noise[:A]
        unclipped = a.clone()
        a = torch.max(torch.min(a, self.high), self.low)
        return dict(
            elites=elites_log,
            chosen=chosen,
            action=f32list(a),
            action_unclipped=f32list(unclipped),
            mean=f32list(mean),
            std=f32list(std),
        )


def case(name, cfg, A, low, high, scale, seed):
    g = torch.Generator().manual_seed(seed)
    H, S = cfg["horizon"], cfg["samples"]
    P = int(cfg["mixture_coef"] * S)
    lo, hi = torch.tensor(low), torch.tensor(high)
    target = lo + (hi - lo) * (0.15 + 0.7 * torch.rand(H, A, generator=g))
    policy = lo + (hi - lo) * torch.rand(P, H, A, generator=g)

    def value_fn(acts):  # (H, N, A) -> (N,)
        return -scale * ((acts - target.unsqueeze(1)) ** 2).sum(dim=(0, 2))

    twin = Twin(cfg, low, high)
    calls = []
    for explore, reset in [(False, True), (True, False), (False, True)]:
        n = cfg["iterations"] * S * H * A + (A if explore else 0)
        normals = torch.randn(n, generator=g)
        uniform = float(torch.rand(1, generator=g, dtype=torch.float64))
        out = twin.plan(value_fn, policy, normals, uniform, t0=reset, eval_mode=not explore)
        out.update(explore=explore, reset=reset, normals=f32list(normals), uniform=uniform)
        calls.append(out)
    return dict(
        name=name,
        config=cfg,
        action_dim=A,
        low=low,
        high=high,
        scale=scale,
        target=f32list(target),
        policy=f32list(policy),
        calls=calls,
    )


def main():
    base = dict(temperature=0.5, momentum=0.1, min_std=0.1, max_std=2.0, init_std=2.0)
    tiny = dict(base, iterations=4, samples=16, mixture_coef=0.25, elites=5, horizon=3)
    # The reference's structure (12 iterations, H = 5, mixture 0.05 -> int(0.05 * 64) = 3) on fewer samples.
    mid = dict(base, iterations=12, samples=64, mixture_coef=0.05, elites=8, horizon=5)
    cases = [
        case("tiny", tiny, 2, [-1.0, -0.5], [1.0, 0.8], 3.0, 0),
        case("reference_structure", mid, 2, [-1.0, -1.0], [1.0, 1.0], 1.0, 1),
    ]
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as f:
        json.dump(dict(torch=torch.__version__, cases=cases), f, separators=(",", ":"))
    print(f"wrote {OUT} ({os.path.getsize(OUT)} bytes)")
    for c in cases:
        for i, call in enumerate(c["calls"]):
            print(c["name"], i, "action", call["action"], "chosen", call["chosen"])


if __name__ == "__main__":
    main()
