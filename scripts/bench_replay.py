#!/usr/bin/env python3
"""Reference side of the replay-sampling benchmark (started and driven by
`cargo bench -p reverie --bench replay`, which alternates rounds with its own measurements).

Does what URLB's DreamerV2 replay (`dreamer_replay.py`, reference notes §3) does, in numpy only:
episodes saved as compressed .npz files and held in memory as numpy arrays after loading,
observation (3, 64, 64) uint8 or (24,) float32, action (6,), reward (1,), discount (1,); a
sequence is an episode uniformly over episodes, a start uniformly in [0, len - length],
`is_first` at its first step; sequences are stacked into a batch, and frames become float32 in
[-0.5, 0.5] (the agent's preprocessing). The reference's DataLoader adds torch conversions per
sample on top, so this is a lower bound on its cost.

Needs numpy: `python3 -m venv .venv-bench && .venv-bench/bin/pip install numpy` (the bench uses
.venv-bench/bin/python, or $PYTHON).

Protocol: prints one JSON line when loaded ({"ready", "load_s", "rss_mb"}), then for each stdin
line "<pixels|state> <batch> <length> <reps>" prints {"stack_ms": [...], "total_ms": [...],
"rss_mb", "hwm_mb"}; stops at EOF.
"""
import argparse
import json
import os
import sys
import time

import numpy as np


def status_mb(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def synthetic(kind, e, steps):
    n = steps + 1
    t = np.arange(n)
    if kind == "pixels":
        base = (np.arange(3 * 64 * 64) % 251).astype(np.uint8).reshape(3, 64, 64)
        obs = (base[None] + ((t + e) % 256).astype(np.uint8)[:, None, None, None]).astype(np.uint8)
    else:
        obs = ((np.arange(24)[None] + t[:, None]) * 0.01).astype(np.float32)
    action = np.sin(t[:, None] + np.arange(6)[None]).astype(np.float32)
    action[0] = 0
    reward = (0.001 * t).astype(np.float32)[:, None]
    discount = np.ones((n, 1), np.float32)
    return dict(observation=obs, action=action, reward=reward, discount=discount)


def fill_and_load(root, kind, episodes, steps):
    d = os.path.join(root, kind)
    os.makedirs(d, exist_ok=True)
    for e in range(episodes):
        np.savez_compressed(os.path.join(d, f"ep_{e:06d}.npz"), **synthetic(kind, e, steps))
    loaded = []
    for name in sorted(os.listdir(d)):
        with np.load(os.path.join(d, name)) as f:
            loaded.append({k: f[k] for k in f.keys()})
    return loaded


def sample(episodes, rng, batch, length):
    seqs = []
    for _ in range(batch):
        ep = episodes[rng.integers(len(episodes))]
        total = len(ep["action"])
        i = int(rng.integers(0, total - length + 1))
        seq = {k: v[i:i + length] for k, v in ep.items()}
        first = np.zeros(length, bool)
        first[0] = True
        seq["is_first"] = first
        seqs.append(seq)
    return {k: np.stack([s[k] for s in seqs]) for k in seqs[0]}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--dir", required=True, help="folder for the .npz episodes")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--steps", type=int, default=500)
    a = p.parse_args()
    t0 = time.perf_counter()
    replays = {k: fill_and_load(a.dir, k, a.episodes, a.steps) for k in ("pixels", "state")}
    print(json.dumps({"ready": True, "load_s": time.perf_counter() - t0,
                      "rss_mb": status_mb("VmRSS:")}), flush=True)
    rng = np.random.default_rng(0)
    for line in sys.stdin:
        kind, batch, length, reps = line.split()
        batch, length, reps = int(batch), int(length), int(reps)
        stack, total = [], []
        for _ in range(reps):
            s = time.perf_counter()
            b = sample(replays[kind], rng, batch, length)
            m = time.perf_counter()
            if b["observation"].dtype == np.uint8:
                b["observation"] = b["observation"].astype(np.float32) / 255.0 - 0.5
            e = time.perf_counter()
            stack.append(1e3 * (m - s))
            total.append(1e3 * (e - s))
        print(json.dumps({"stack_ms": stack, "total_ms": total, "rss_mb": status_mb("VmRSS:"),
                          "hwm_mb": status_mb("VmHWM:")}), flush=True)


if __name__ == "__main__":
    main()
