"""The Python module's overhead per step: `Agent.step(obs, out=a)` timed from Python
against the same `Agent::step` calls timed inside Rust (`Agent._rust_step_seconds`), interleaved,
medians over rounds.

    .venv-py/bin/python scripts/bench_python.py RUN [RUN ...] [--rounds 15] [--steps 2000]

Needs `reverie` importable (PYTHONPATH with the built library copied as reverie.so) and the
planner plugins on REVERIE_PLUGIN_PATH or --plugin-path. Prints one JSON line per run.
"""

import argparse
import json
import statistics
import time

import numpy as np

import reverie


def main():
    p = argparse.ArgumentParser()
    p.add_argument("runs", nargs="+")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--plugin-path", action="append", default=[])
    args = p.parse_args()
    for run in args.runs:
        agent = reverie.Agent.open(run, plugin_path=args.plugin_path)
        obs, _ = agent.make_env(seed=0).reset()
        action = np.zeros(agent.spec["action_dim"], np.float32)
        agent.reset()
        for _ in range(50):  # warm-up: first-call allocations, caches
            agent.step(obs, out=action)
        py_s, rust_s = [], []
        for _ in range(args.rounds):
            t = time.perf_counter()
            for _ in range(args.steps):
                agent.step(obs, out=action)
            py_s.append((time.perf_counter() - t) / args.steps)
            rust_s.append(agent._rust_step_seconds(obs, args.steps))
        py_us, rust_us = statistics.median(py_s) * 1e6, statistics.median(rust_s) * 1e6
        print(json.dumps({
            "run": run,
            "obs": agent.spec["obs"],
            "planner": agent.spec["planner"],
            "python_step_us": round(py_us, 3),
            "rust_step_us": round(rust_us, 3),
            "overhead_us": round(py_us - rust_us, 3),
            "overhead_pct": round(100 * (py_us - rust_us) / rust_us, 2),
            "rounds": args.rounds,
            "steps": args.steps,
        }))


if __name__ == "__main__":
    main()
