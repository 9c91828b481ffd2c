#!/usr/bin/env python3
"""Record dm_control reference trajectories for the dmc env plugin's parity tests.

Runs dm_control 1.0.50 on mujoco 3.17.0 (the same libmujoco the plugin links) with URLB's wrapper
semantics for actions: agent actions in [-1, 1] (float32), rescaled by dm_control's
`action_scale.Wrapper` onto a float32 action spec (URLB's ActionDTypeWrapper), cast to float64.
Action repeat sums rewards. walker_flip, quadruped_stand and quadruped_jump are URLB tasks that are
not in dm_control; they are rebuilt here from dm_control's task classes with URLB's reward formulas
(see shared reference urlb-tasks.md sections 3.4 and 4.5).

For every task it writes plugins/envs/dmc/tests/fixtures/<task>.json with
  - the initial qpos/qvel of the first episodes for the seed (to test the Rust port of NumPy's
    legacy RandomState + dm_control's reset logic),
  - a fixed action sequence, the summed rewards and the flat state observations of every agent step,
and 64x64 frames (PNG) of the first observation and of the last step.

Set-up (once):  python3 -m venv .venv-dmc && .venv-dmc/bin/pip install mujoco==3.17.0 dm-control==1.0.50 pillow
Run:            MUJOCO_GL=egl .venv-dmc/bin/python scripts/record_dmc_fixture.py
"""
import argparse
import json
import os
import sys

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import dm_env  # noqa: E402
from dm_env import specs  # noqa: E402
from dm_control import suite  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import common, quadruped, walker  # noqa: E402
from dm_control.suite.wrappers import action_scale  # noqa: E402
from dm_control.utils import rewards  # noqa: E402

TASKS = ["walker_stand", "walker_walk", "walker_run", "walker_flip",
         "quadruped_stand", "quadruped_walk", "quadruped_run", "quadruped_jump"]
CAMERA = {"walker": 0, "quadruped": 2}


class WalkerFlip(walker.PlanarWalker):
    """URLB's walker flip: stand_reward * (5 * spin + 1) / 6, spin on the torso subtree angmom."""

    def get_reward(self, physics):
        standing = rewards.tolerance(physics.torso_height(), bounds=(walker._STAND_HEIGHT, float("inf")),
                                     margin=walker._STAND_HEIGHT / 2)
        upright = (1 + physics.torso_upright()) / 2
        stand_reward = (3 * standing + upright) / 4
        angmom = physics.named.data.subtree_angmom["torso"][1]
        move_reward = rewards.tolerance(1.0 * angmom, bounds=(5.0, float("inf")), margin=5.0,
                                        value_at_margin=0, sigmoid="linear")
        return stand_reward * (5 * move_reward + 1) / 6


class QuadrupedStand(quadruped.Move):
    def get_reward(self, physics):
        return quadruped._upright_reward(physics)


class QuadrupedJump(quadruped.Move):
    def get_reward(self, physics):
        com_z = physics.named.data.sensordata["center_of_mass"][2]
        jump = rewards.tolerance(com_z, bounds=(1.0, float("inf")), margin=1.0,
                                 value_at_margin=0.5, sigmoid="linear")
        return quadruped._upright_reward(physics) * jump


def make_inner(task, seed):
    domain, name = task.split("_", 1)
    env_kwargs = dict(flat_observation=True)
    if (domain, name) in suite.ALL_TASKS:
        return suite.load(domain, name, task_kwargs=dict(random=seed), environment_kwargs=env_kwargs)
    if task == "walker_flip":
        physics = walker.Physics.from_xml_string(*walker.get_model_and_assets())
        t = WalkerFlip(move_speed=walker._RUN_SPEED, random=seed)
        return control.Environment(physics, t, time_limit=walker._DEFAULT_TIME_LIMIT,
                                   control_timestep=walker._CONTROL_TIMESTEP, **env_kwargs)
    cls = {"quadruped_stand": QuadrupedStand, "quadruped_jump": QuadrupedJump}[task]
    xml = quadruped.make_model(floor_size=quadruped._DEFAULT_TIME_LIMIT * quadruped._WALK_SPEED)
    physics = quadruped.Physics.from_xml_string(xml, common.ASSETS)
    t = cls(desired_speed=quadruped._WALK_SPEED, random=seed)
    return control.Environment(physics, t, time_limit=quadruped._DEFAULT_TIME_LIMIT,
                               control_timestep=quadruped._CONTROL_TIMESTEP, **env_kwargs)


class ActionDType(dm_env.Environment):
    """URLB's ActionDTypeWrapper: advertise a float32 spec, cast actions to the inner dtype."""

    def __init__(self, env):
        self._env = env
        inner = env.action_spec()
        self._spec = specs.BoundedArray(inner.shape, np.float32, inner.minimum, inner.maximum, "action")

    def step(self, action):
        return self._env.step(action.astype(self._env.action_spec().dtype))

    def reset(self):
        return self._env.reset()

    def observation_spec(self):
        return self._env.observation_spec()

    def action_spec(self):
        return self._spec


def f64list(a):
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def record(task, seed, steps, repeat, out_dir, size, episodes):
    from PIL import Image

    domain = task.split("_", 1)[0]
    inner = make_inner(task, seed)
    env = action_scale.Wrapper(ActionDType(inner), minimum=-1.0, maximum=1.0)
    physics = inner.physics
    nu = env.action_spec().shape[0]

    # Initial states of the first `episodes` episodes of this seed (reset draws only).
    inits = []
    for _ in range(episodes):
        env.reset()
        inits.append(dict(qpos=f64list(physics.data.qpos), qvel=f64list(physics.data.qvel)))

    # A fresh env of the same seed for the replayed trajectory: its first episode's initial state.
    inner = make_inner(task, seed)
    env = action_scale.Wrapper(ActionDType(inner), minimum=-1.0, maximum=1.0)
    physics = inner.physics
    ts = env.reset()
    init = dict(qpos=f64list(physics.data.qpos), qvel=f64list(physics.data.qvel),
                act=f64list(physics.data.act))
    obs0 = f64list(ts.observation["observations"])
    frames = {}
    cam = CAMERA[domain]
    frames["first"] = physics.render(size, size, camera_id=cam)

    rng = np.random.RandomState(12345)
    actions = rng.uniform(-1.0, 1.0, size=(steps, nu)).astype(np.float32)
    # Add a few exact edge values: the bounds themselves and zero.
    actions[0, :] = 0.0
    actions[1, :] = 1.0
    actions[2, :] = -1.0
    rews, obs, ctrls = [], [], []
    for a in actions:
        total = 0.0
        for _ in range(repeat):
            ts = env.step(a)
            total += (ts.reward or 0.0)
            if ts.last():
                break
        rews.append(float(total))
        obs.append(f64list(ts.observation["observations"]))
        ctrls.append(f64list(physics.data.ctrl))
    frames["last"] = physics.render(size, size, camera_id=cam)

    names = {}
    for k, img in frames.items():
        fn = f"{task}_{k}.png"
        Image.fromarray(img).save(os.path.join(out_dir, fn), optimize=True)
        names[k] = fn

    rec = dict(task=task, seed=seed, action_repeat=repeat, camera=cam, size=size,
               seeded_inits=inits, init=init, obs0=obs0,
               actions=[[float(x) for x in a] for a in actions],
               ctrl=ctrls, rewards=rews, obs=obs, frames=names,
               versions=dict(dm_control="1.0.50", mujoco=__import__("mujoco").__version__,
                             numpy=np.__version__))
    with open(os.path.join(out_dir, f"{task}.json"), "w") as f:
        json.dump(rec, f, separators=(",", ":"))
        f.write("\n")
    print(f"{task}: {steps} agent steps, return {sum(rews):.6f}, obs dim {len(obs0)}")


def record_tolerance(out_dir):
    """dm_control's rewards.tolerance at full precision: every sigmoid, several margins/values."""
    sigmoids = ["gaussian", "hyperbolic", "long_tail", "reciprocal", "cosine", "linear", "quadratic",
                "tanh_squared"]
    xs = [-3.0, -1.0, -0.3, 0.0, 0.2, 0.5, 0.999, 1.0, 1.25, 1.7, 2.0, 2.5, 4.0, 9.0]
    cases = []
    for sig in sigmoids:
        values = [0.1, 0.5, 0.9] + ([0.0] if sig in ("cosine", "linear", "quadratic") else [])
        for v in values:
            for bounds, margin in [((0.0, 0.0), 1.0), ((0.5, 1.0), 0.7), ((1.0, float("inf")), 2.0)]:
                for x in xs:
                    y = rewards.tolerance(x, bounds=bounds, margin=margin, sigmoid=sig, value_at_margin=v)
                    cases.append([sig, v, bounds[0], "inf" if bounds[1] == float("inf") else bounds[1],
                                  margin, x, float(y)])
    with open(os.path.join(out_dir, "tolerance.json"), "w") as f:
        json.dump(cases, f, separators=(",", ":"))
        f.write("\n")
    print(f"tolerance: {len(cases)} cases")


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default_out = os.path.join(here, "..", "plugins", "envs", "dmc", "tests", "fixtures")
    p = argparse.ArgumentParser()
    p.add_argument("--out", default=default_out)
    p.add_argument("--seed", type=int, default=7, help="base seed; task i of TASKS uses seed + i")
    p.add_argument("--steps", type=int, default=40, help="agent steps per task")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--episodes", type=int, default=3, help="seeded initial states to record")
    p.add_argument("--tasks", nargs="*", default=TASKS)
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    record_tolerance(args.out)
    for t in args.tasks:
        record(t, args.seed + TASKS.index(t) if t in TASKS else args.seed, args.steps, args.repeat, args.out, args.size, args.episodes)


if __name__ == "__main__":
    sys.exit(main())
