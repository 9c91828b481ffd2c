"""Serves a reverie checkpoint in the env it was trained on, gymnasium style.

    python examples/python/run_agent.py CHECKPOINT [--planner dyna_mpc] [--episodes 2]

CHECKPOINT: a run folder (its newest checkpoint), a checkpoint folder or an agent.safetensors.
Prints each episode's return, then one summary line:
    episodes N return_mean R step_ms_p50 X step_ms_p99 Y
Needs the module `reverie` on the path (`maturin develop` in runtime/python, or the built
libreverie_py.so copied as reverie.so) and numpy.
"""

import argparse
import time

import numpy as np

import reverie


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--planner", default=None, help="actor, dyna_mpc, mppi or a plugin id")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0, help="seed of the env and the agent")
    p.add_argument("--budget-ms", type=float, default=None, help="anytime planning budget")
    p.add_argument("--plugin-path", action="append", default=[], help="extra plugin folder")
    p.add_argument("--env-config", default=None, help="TOML keys replacing the env's as trained")
    args = p.parse_args()

    agent = reverie.Agent.open(
        args.checkpoint,
        planner=args.planner,
        seed=args.seed,
        budget_ms=args.budget_ms,
        plugin_path=args.plugin_path,
    )
    env = agent.make_env(seed=args.seed, config=args.env_config)
    spec = agent.spec
    print(f"{spec['env']} ({spec['task']}), planner {spec['planner']}, {spec['frames']} frames")

    action = np.zeros(spec["action_dim"], dtype=np.float32)  # step() writes into it
    returns, step_ms = [], []
    for episode in range(args.episodes):
        obs, info = env.reset()
        agent.reset()
        ret = 0.0
        while True:
            t = time.perf_counter()
            agent.step(obs, out=action)
            step_ms.append((time.perf_counter() - t) * 1e3)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += reward
            if terminated or truncated:
                break
        returns.append(ret)
        print(f"episode {episode} return {ret:.6f}")
    p50, p99 = np.percentile(step_ms, [50, 99])
    print(
        f"episodes {len(returns)} return_mean {np.mean(returns):.6f} "
        f"step_ms_p50 {p50:.4f} step_ms_p99 {p99:.4f}"
    )


if __name__ == "__main__":
    main()
