#!/usr/bin/env python3
"""dm_control side of the dmc env benchmark (run by `cargo bench -p reverie-env-dmc
--bench env_step`, which interleaves it with the Rust measurements).

Times URLB-equivalent agent steps: action_scale(-1, 1) over a float32 action spec, action repeat
(rewards summed), flat state observations from `control.Environment` (Jaco: the composer env with
URLB's flattening wrapper), and for pixel mode one
`physics.render(h, w, camera_id)` per agent step. Episodes reset at the time limit (timed too).
Prints one JSON line: {"steps_per_s": ..., "render_ms": ...}.
"""
import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from dm_control.suite.wrappers import action_scale  # noqa: E402
from record_dmc_fixture import CAMERA, JACO_PREFIX, ActionDType, make_inner, make_jaco  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", required=True)
    p.add_argument("--steps", type=int, required=True, help="agent steps to time")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--pixels", type=int, default=0, help="frame side; 0 = state only")
    p.add_argument("--fast", action="store_true", help="the four fast-render model knobs")
    p.add_argument("--small-offscreen", action="store_true",
                   help="offscreen buffer of the image size (as the Rust plugin), DMC look otherwise")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    if a.task.startswith(JACO_PREFIX):
        # URLB's composer env and wrappers (the repeat is done below, as for the others).
        inner, env, _, _ = make_jaco(a.task, a.seed, 1)
        cam = 0  # front_close, the scene's only camera
    else:
        inner = make_inner(a.task, a.seed)
        env = action_scale.Wrapper(ActionDType(inner), minimum=-1.0, maximum=1.0)
        cam = CAMERA[a.task.split("_", 1)[0]]

    def setup(physics):
        """The model knobs; again after each reset, since the composer env recompiles its model."""
        if a.fast:
            physics.model.vis.quality.shadowsize = 0
            physics.model.vis.quality.offsamples = 0
            physics.model.mat_reflectance[:] = 0
        if a.fast or a.small_offscreen:
            physics.model.vis.global_.offwidth = a.pixels
            physics.model.vis.global_.offheight = a.pixels
        return physics

    nu = env.action_spec().shape[0]
    actions = np.random.RandomState(1).uniform(-1, 1, size=(a.steps, nu)).astype(np.float32)
    env.reset()
    physics = setup(inner.physics)
    if a.pixels:
        physics.render(a.pixels, a.pixels, camera_id=cam)  # context creation, not timed
    render_s = 0.0
    t0 = time.perf_counter()
    for act in actions:
        total = 0.0
        for _ in range(a.repeat):
            ts = env.step(act)
            total += ts.reward or 0.0
            if ts.last():
                break
        if a.pixels:
            r0 = time.perf_counter()
            physics.render(a.pixels, a.pixels, camera_id=cam)
            render_s += time.perf_counter() - r0
        if ts.last():
            env.reset()
            physics = setup(inner.physics)
            if a.pixels:
                physics.render(a.pixels, a.pixels, camera_id=cam)
    dt = time.perf_counter() - t0
    print(json.dumps(dict(steps_per_s=a.steps / dt, render_ms=1e3 * render_s / a.steps)))


if __name__ == "__main__":
    main()
