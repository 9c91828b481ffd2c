#!/usr/bin/env python3
"""Write URLB's Jaco reach scene as one static MJCF (plus its meshes), for the dmc env plugin.

URLB's `custom_dmc_tasks/jaco.py` is dm_control's `manipulation/reach.py` with the target's bounding
box shrunk to a point per task (docs/task-notes.md section 5). This script composes the same scene from
dm_control 1.0.50's own entities (Standard arena, Jaco arm with the pinch-site hand attached at
ARM_OFFSET, a Duplo brick on a free joint with its invisible target site, the `front_close`
camera), resets it once (so the Duplo's stud radius holds its sampled value, 0.004647, not the XML's
0.0047) and exports it with dm_control's MJCF exporter. The XML is the same in both observation
modes; across the four tasks it differs only in the position of `target_spawn_area`, an invisible
(group 3) site without physics that marks the target box (the file holds top_left's). The tasks
differ in how an episode starts, which the plugin ports.

Run by scripts/setup-mujoco.sh with .venv-dmc (mujoco==3.17.0, dm-control==1.0.50):
    .venv-dmc/bin/python scripts/export_jaco.py assets/dmc/jaco
"""
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

from dm_control import composer, mjcf  # noqa: E402
from dm_control.manipulation import reach  # noqa: E402
from dm_control.entities import props  # noqa: E402
from dm_control.manipulation.shared import (  # noqa: E402
    arenas, constants, observations, robots, workspaces)

FILE_NAME = "jaco_reach.xml"
# URLB's four fixed targets (x, y); z is reach._PROP_Z_OFFSET.
TARGETS = {
    "top_left": (-0.09, 0.09),
    "top_right": (0.09, 0.09),
    "bottom_left": (-0.09, -0.09),
    "bottom_right": (0.09, -0.09),
}


def make_env(task, obs_type, seed):
    """URLB's `make_jaco(task, obs_type, seed)`: dm_control's `reach._reach(use_site=False)` with the
    target box shrunk to the task's point, in a composer environment of 10 s."""
    x, y = TARGETS[task]
    point = (x, y, reach._PROP_Z_OFFSET)
    workspace = reach._DUPLO_WORKSPACE._replace(
        target_bbox=workspaces.BoundingBox(lower=point, upper=point))
    settings = observations.VISION if obs_type == "pixels" else observations.PERFECT_FEATURES
    prop = props.Duplo(observable_options=observations.make_options(
        settings, observations.FREEPROP_OBSERVABLES))
    task_obj = reach.Reach(
        arena=arenas.Standard(), arm=robots.make_arm(obs_settings=settings),
        hand=robots.make_hand(obs_settings=settings), prop=prop, obs_settings=settings,
        workspace=workspace, control_timestep=constants.CONTROL_TIMESTEP)
    return composer.Environment(task_obj, time_limit=10.0, random_state=seed)


def export(env, out_dir):
    mjcf.export_with_assets(env.task.root_entity.mjcf_model, out_dir, out_file_name=FILE_NAME)
    return os.path.join(out_dir, FILE_NAME)


def main():
    out_dir = sys.argv[1] if len(sys.argv) > 1 else "assets/dmc/jaco"
    env = make_env("top_left", "states", seed=0)
    env.reset()
    path = export(env, out_dir)
    print(f"export_jaco: wrote {path} and {len(os.listdir(out_dir)) - 1} assets")


if __name__ == "__main__":
    main()
