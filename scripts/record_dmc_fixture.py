#!/usr/bin/env python3
"""Record dm_control reference trajectories for the dmc env plugin's parity tests.

Runs dm_control 1.0.50 on mujoco 3.17.0 (the same libmujoco the plugin links) with URLB's wrapper
semantics for actions: agent actions in [-1, 1] (float32), rescaled by dm_control's
`action_scale.Wrapper` onto a float32 action spec (URLB's ActionDTypeWrapper), cast to float64.
Action repeat sums rewards. walker_flip, quadruped_stand and quadruped_jump are URLB tasks that are
not in dm_control; they are rebuilt here from dm_control's task classes with URLB's reward formulas
(docs/task-notes.md sections 3.4 and 4.5).

The four jaco_reach_* tasks are URLB's Jaco reach (docs/task-notes.md section 5), built by
scripts/export_jaco.py's `make_env` (a composer environment) in "states" mode (PERFECT_FEATURES,
55 floats) with URLB's wrapper stack: ActionDType(float32) -> ActionRepeat(2) -> FlattenJaco
(every non-pixel observation `.ravel()`ed and concatenated in the OrderedDict's order, float32)
-> action_scale(-1, 1). Their fixtures also carry reset diagnostics (RNG draws, the grasp and TCP
draws, IK attempts, settle substeps), a zero-action full episode and the sha256 of the exported XML.

For every task it writes plugins/envs/dmc/tests/fixtures/<task>.json with
  - the initial qpos/qvel of the first episodes for the seed (to test the Rust port of NumPy's
    legacy RandomState + dm_control's reset logic),
  - a fixed action sequence, the summed rewards and the flat state observations of every agent step,
and 64x64 frames (PNG) of the first observation and of the last step.

Set-up (once):  python3 -m venv .venv-dmc && .venv-dmc/bin/pip install mujoco==3.17.0 dm-control==1.0.50 pillow
Run:            MUJOCO_GL=egl .venv-dmc/bin/python scripts/record_dmc_fixture.py
                (with --tasks, only those tasks; tolerance.json is then written only with --tolerance)
"""
import argparse
import collections
import difflib
import hashlib
import json
import os
import sys
import tempfile

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import dm_env  # noqa: E402
from dm_env import specs  # noqa: E402
from dm_control import suite  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import common, quadruped, walker  # noqa: E402
from dm_control.suite.wrappers import action_scale  # noqa: E402
from dm_control.utils import inverse_kinematics, rewards  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import export_jaco  # noqa: E402

TASKS = ["walker_stand", "walker_walk", "walker_run", "walker_flip",
         "quadruped_stand", "quadruped_walk", "quadruped_run", "quadruped_jump",
         "jaco_reach_top_left", "jaco_reach_top_right", "jaco_reach_bottom_left", "jaco_reach_bottom_right"]
CAMERA = {"walker": 0, "quadruped": 2}
JACO_PREFIX = "jaco_reach_"
JACO_CAMERA = "front_close"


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


def fixed_actions(steps, nu):
    """The replayed actions: seeded uniform draws in [-1, 1] (float32), the first three rows the
    exact edge values 0, +1 and -1."""
    actions = np.random.RandomState(12345).uniform(-1.0, 1.0, size=(steps, nu)).astype(np.float32)
    actions[0, :] = 0.0
    actions[1, :] = 1.0
    actions[2, :] = -1.0
    return actions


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

    actions = fixed_actions(steps, nu)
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


class ActionRepeat(dm_env.Environment):
    """URLB's ActionRepeatWrapper: sum (reward or 0) * discount product, stop early on LAST.

    Also logs every control step's reward (for the episode record)."""

    def __init__(self, env, num_repeats):
        self._env = env
        self._num_repeats = num_repeats
        self.control_rewards = []

    def step(self, action):
        reward = 0.0
        discount = 1.0
        for _ in range(self._num_repeats):
            time_step = self._env.step(action)
            self.control_rewards.append(time_step.reward or 0.0)
            reward += (time_step.reward or 0.0) * discount
            discount *= time_step.discount
            if time_step.last():
                break
        return time_step._replace(reward=reward, discount=discount)

    def reset(self):
        return self._env.reset()

    def observation_spec(self):
        return self._env.observation_spec()

    def action_spec(self):
        return self._env.action_spec()


class FlattenJaco(dm_env.Environment):
    """URLB's FlattenJacoObservationWrapper: `pixels` (squeezed front_close, if present) and
    `observations`: every other observation `.ravel()`ed, concatenated in order, as float32."""

    def __init__(self, env):
        self._env = env
        spec = env.observation_spec()
        self.obs_keys = [[k, int(np.prod(v.shape))] for k, v in spec.items() if k != JACO_CAMERA]
        self._obs_spec = collections.OrderedDict()
        if JACO_CAMERA in spec:
            self._obs_spec["pixels"] = specs.Array(spec[JACO_CAMERA].shape[1:], np.uint8, "pixels")
        dim = sum(n for _, n in self.obs_keys)
        self._obs_spec["observations"] = specs.Array((dim,), np.float32, "observations")

    def _transform(self, time_step):
        src = time_step.observation
        obs = collections.OrderedDict()
        if JACO_CAMERA in src:
            obs["pixels"] = np.squeeze(src[JACO_CAMERA])
        # Kept in float64 for the fixture (the plugin computes in f64 and rounds on output too).
        self.last_f64 = np.concatenate([v.ravel() for k, v in src.items() if k != JACO_CAMERA], axis=0)
        obs["observations"] = self.last_f64.astype(np.float32)
        return time_step._replace(observation=obs)

    def step(self, action):
        return self._transform(self._env.step(action))

    def reset(self):
        return self._transform(self._env.reset())

    def observation_spec(self):
        return self._obs_spec

    def action_spec(self):
        return self._env.action_spec()


def make_jaco(task, seed, repeat, obs_type="states"):
    """(composer env, URLB-wrapped env, the ActionRepeat layer, the FlattenJaco layer)."""
    inner = export_jaco.make_env(task[len(JACO_PREFIX):], obs_type, seed)
    rep = ActionRepeat(ActionDType(inner), repeat)
    flat = FlattenJaco(rep)
    env = action_scale.Wrapper(flat, minimum=-1.0, maximum=1.0)
    return inner, env, rep, flat


def _same_mt_state(a, b):
    return a[0] == b[0] and np.array_equal(a[1], b[1]) and a[2:] == b[2:]


def mt_words(before, after, limit=1 << 20):
    """Exact number of 32-bit MT19937 words consumed between two RandomState states."""
    rs = np.random.RandomState()
    rs.set_state(before)
    n = 0
    while not _same_mt_state(rs.get_state(), after):
        if n >= limit:
            raise RuntimeError("RandomState did not reach the later state")
        rs.randint(0, 2 ** 32, dtype=np.uint32)  # exactly one word
        n += 1
    return n


def probed_reset(env):
    """env.reset() with the reset logic instrumented; returns (time_step, diagnostics)."""
    task = env.task
    arm, hand, prop = task.arm, task.hand, task._prop
    placer = task._prop_placer
    rs = env.random_state
    d = dict(samples=[], ik=[], randomizations=0, prop_attempts=0, settle_substeps=0)
    orig_ik = inverse_kinematics.qpos_from_site_pose

    def set_grasp(physics, close_factors):
        d["close_factor"] = float(close_factors)
        return type(hand).set_grasp(hand, physics, close_factors)

    def set_site_to_xpos(physics, random_state, site, target_pos, target_quat=None, max_ik_attempts=10):
        d["ik"].append([])
        ok = type(arm).set_site_to_xpos(arm, physics, random_state, site, target_pos, target_quat,
                                        max_ik_attempts)
        d["samples"].append((f64list(target_pos), bool(ok)))
        return ok

    def qpos_from_site_pose(*args, **kwargs):
        result = orig_ik(*args, **kwargs)
        d["ik"][-1].append(int(result.steps))
        return result

    def randomize_arm_joints(physics, random_state):
        d["randomizations"] += 1
        return type(arm).randomize_arm_joints(arm, physics, random_state)

    def set_pose(physics, position=None, quaternion=None):
        d["prop_attempts"] += 1
        d["prop_pose"] = f64list(position) + f64list(quaternion)
        return type(prop).set_pose(prop, physics, position, quaternion)

    def prop_placer(physics, random_state, *args, **kwargs):
        step = physics.step

        def counted(*a, **k):
            d["settle_substeps"] += 1
            return step(*a, **k)

        physics.step = counted
        try:
            return placer(physics, random_state, *args, **kwargs)
        finally:
            del physics.step

    hand.set_grasp, arm.set_site_to_xpos = set_grasp, set_site_to_xpos
    arm.randomize_arm_joints, prop.set_pose = randomize_arm_joints, set_pose
    inverse_kinematics.qpos_from_site_pose = qpos_from_site_pose
    task._prop_placer = prop_placer
    before = rs.get_state()
    try:
        ts = env.reset()
    finally:
        after = rs.get_state()
        for obj, name in [(hand, "set_grasp"), (arm, "set_site_to_xpos"), (arm, "randomize_arm_joints"),
                          (prop, "set_pose")]:
            delattr(obj, name)
        inverse_kinematics.qpos_from_site_pose = orig_ik
        task._prop_placer = placer
    words = mt_words(before, after)
    assert words % 2 == 0, words
    draws = words // 2
    # 1 stud radius + 1 grasp + 3 per TCP sample + 6 per arm randomisation + 4 per prop attempt.
    expected = 2 + 3 * len(d["samples"]) + 6 * d["randomizations"] + 4 * d["prop_attempts"]
    assert draws == expected, (draws, expected, d)
    assert d["samples"] and d["samples"][-1][1], d
    diag = dict(draws=draws, close_factor=d["close_factor"], tcp_target=d["samples"][-1][0],
                rejections=len(d["samples"]) - 1,
                rejected_ik_failed=sum(1 for _, ok in d["samples"][:-1] if not ok),
                ik_attempts=[len(x) for x in d["ik"]], ik_steps=d["ik"],
                arm_randomizations=d["randomizations"], prop_attempts=d["prop_attempts"],
                prop_pose=d["prop_pose"], settle_substeps=d["settle_substeps"])
    return ts, diag


def jaco_xml_hashes(seed_of):
    """sha256 of export_jaco.export's XML (after one reset) for every reach task and obs mode;
    prints whether they are byte-identical (and how they differ if not)."""
    xmls = {}
    for t in [x for x in TASKS if x.startswith(JACO_PREFIX)]:
        for mode in ("states", "pixels"):
            env = export_jaco.make_env(t[len(JACO_PREFIX):], mode, seed_of(t))
            env.reset()
            with tempfile.TemporaryDirectory() as tmp:
                path = export_jaco.export(env, tmp)
                with open(path, "rb") as f:
                    xml = f.read()
                assets = {}
                for fn in sorted(os.listdir(tmp)):
                    if fn != os.path.basename(path):
                        with open(os.path.join(tmp, fn), "rb") as f:
                            assets[fn] = hashlib.sha256(f.read()).hexdigest()
            xmls[(t, mode)] = (xml, assets)
            env.close()
    groups = {}
    for key, (xml, assets) in xmls.items():
        groups.setdefault((xml, tuple(sorted(assets.items()))), []).append(key)
    (ref_xml, ref_assets), ref_keys = next(iter(groups.items()))
    print(f"jaco xml: {len(xmls)} exports (4 tasks x states/pixels), {len(ref_assets)} assets: "
          f"{'byte-identical' if len(groups) == 1 else f'NOT identical, {len(groups)} distinct'}")
    for (xml, assets), keys in groups.items():
        print(f"jaco xml: sha256 {hashlib.sha256(xml).hexdigest()} for {keys}")
        if (xml, assets) != (ref_xml, ref_assets):
            diff = difflib.unified_diff(ref_xml.decode().splitlines(), xml.decode().splitlines(),
                                        str(ref_keys[0]), str(keys[0]), lineterm="", n=0)
            print("\n".join(list(diff)[:40]))
            if assets != ref_assets:
                print(f"jaco xml: assets differ: {sorted(set(assets) ^ set(ref_assets))}")
    return {key: hashlib.sha256(xml).hexdigest() for key, (xml, _) in xmls.items()}


def record_jaco(task, seed, steps, repeat, out_dir, size, episodes, xml_sha256):
    from PIL import Image

    # Initial states of the first `episodes` episodes of this seed, with the reset diagnostics.
    inner, env, _, _ = make_jaco(task, seed, repeat)
    draws_before = mt_words(np.random.RandomState(seed).get_state(), inner.random_state.get_state()) // 2
    inits = []
    for _ in range(episodes):
        _, diag = probed_reset(inner)
        physics = inner.physics  # composer recompiles the physics on every reset
        inits.append(dict(qpos=f64list(physics.data.qpos), qvel=f64list(physics.data.qvel),
                          time=float(physics.data.time), ctrl=f64list(physics.data.ctrl), **diag))
    inner.close()

    # A fresh env of the same seed for the replayed trajectory: its first episode's initial state.
    inner, env, _, flat = make_jaco(task, seed, repeat)
    ts = env.reset()
    physics = inner.physics
    cam = physics.model.name2id(JACO_CAMERA, "camera")
    init = dict(qpos=f64list(physics.data.qpos), qvel=f64list(physics.data.qvel),
                act=f64list(physics.data.act), obs0=f64list(flat.last_f64))
    obs0 = init["obs0"]
    frames = {"first": physics.render(size, size, camera_id=cam)}

    nu = env.action_spec().shape[0]
    actions = fixed_actions(steps, nu)
    rews, obs, ctrls = [], [], []
    for a in actions:
        ts = env.step(a)
        rews.append(float(ts.reward))
        obs.append(f64list(flat.last_f64))
        ctrls.append(f64list(physics.data.ctrl))
    frames["last"] = physics.render(size, size, camera_id=cam)
    inner.close()

    names = {}
    for k, img in frames.items():
        fn = f"{task}_{k}.png"
        Image.fromarray(img).save(os.path.join(out_dir, fn), optimize=True)
        names[k] = fn

    # One full episode of zero actions from a fresh env of the seed.
    inner, env, rep, _ = make_jaco(task, seed, repeat)
    env.reset()
    zero = np.zeros(nu, np.float32)
    agent_steps = 0
    while True:
        ts = env.step(zero)
        agent_steps += 1
        if ts.last():
            break
    episode = dict(control_steps=len(rep.control_rewards), agent_steps=agent_steps,
                   **{"return": float(sum(rep.control_rewards))}, last_discount=float(ts.discount),
                   last_time=float(inner.physics.data.time))
    inner.close()

    rec = dict(task=task, seed=seed, action_repeat=repeat, camera=int(cam), camera_name=JACO_CAMERA,
               size=size, draws_before_first_reset=draws_before, seeded_inits=inits, init=init,
               obs0=obs0, obs_keys=flat.obs_keys,
               actions=[[float(x) for x in a] for a in actions],
               ctrl=ctrls, rewards=rews, obs=obs, frames=names, episode=episode,
               xml_sha256=xml_sha256,
               versions=dict(dm_control="1.0.50", mujoco=__import__("mujoco").__version__,
                             numpy=np.__version__))
    with open(os.path.join(out_dir, f"{task}.json"), "w") as f:
        json.dump(rec, f, separators=(",", ":"))
        f.write("\n")
    print(f"{task}: {steps} agent steps, return {sum(rews):.6f}, obs dim {len(obs0)}, "
          f"draws/reset {[i['draws'] for i in inits]}, settle {[i['settle_substeps'] for i in inits]}, "
          f"episode {episode['control_steps']} control / {episode['agent_steps']} agent steps")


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


def record_jaco_inits(out_dir, seeds, episodes):
    """jaco_inits.json: for every reach task, the initial qpos/qvel of `episodes` resets of each of
    `seeds`, with how each reset got there (targets rejected, IK restarts), so the plugin's port of
    the composer's initialisation is checked across its branches, not only on four seeds."""
    rec, totals = {}, collections.Counter()
    for t in [x for x in TASKS if x.startswith(JACO_PREFIX)]:
        rows = []
        for seed in seeds:
            env = export_jaco.make_env(t[len(JACO_PREFIX):], "states", seed)
            for _ in range(episodes):
                _, diag = probed_reset(env)
                p = env.physics
                rows.append(dict(seed=seed, qpos=f64list(p.data.qpos), qvel=f64list(p.data.qvel),
                                 rejections=diag["rejections"],
                                 rejected_ik_failed=diag["rejected_ik_failed"],
                                 arm_randomizations=diag["arm_randomizations"]))
                totals["resets"] += 1
                totals["rejections"] += diag["rejections"]
                totals["rejected_ik_failed"] += diag["rejected_ik_failed"]
                totals["arm_randomizations"] += diag["arm_randomizations"]
            env.close()
        rec[t] = rows
    with open(os.path.join(out_dir, "jaco_inits.json"), "w") as f:
        json.dump(dict(episodes=episodes, seeds=list(seeds), tasks=rec, totals=dict(totals)), f,
                  separators=(",", ":"))
        f.write("\n")
    print(f"jaco_inits: {dict(totals)}")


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
    p.add_argument("--tasks", nargs="*", default=None, help="default: all of TASKS (and tolerance.json)")
    p.add_argument("--tolerance", action="store_true", help="also write tolerance.json when --tasks is given")
    p.add_argument("--jaco-inits", action="store_true",
                   help="also write jaco_inits.json when --tasks is given (seeds 100-119, 3 resets each)")
    args = p.parse_args()
    tasks = TASKS if args.tasks is None else args.tasks
    os.makedirs(args.out, exist_ok=True)
    if args.tasks is None or args.tolerance:
        record_tolerance(args.out)

    def seed_of(t):
        return args.seed + TASKS.index(t) if t in TASKS else args.seed

    if args.tasks is None or args.jaco_inits:
        record_jaco_inits(args.out, range(100, 120), 3)
    xml_sha256 = jaco_xml_hashes(seed_of) if any(t.startswith(JACO_PREFIX) for t in tasks) else {}
    for t in tasks:
        if t.startswith(JACO_PREFIX):
            record_jaco(t, seed_of(t), args.steps, args.repeat, args.out, args.size, args.episodes,
                        xml_sha256[(t, "states")])
        else:
            record(t, seed_of(t), args.steps, args.repeat, args.out, args.size, args.episodes)


if __name__ == "__main__":
    sys.exit(main())
