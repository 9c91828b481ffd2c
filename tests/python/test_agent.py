"""The Python module `reverie` on tiny point-mass checkpoints (tests/python.rs trains them and
runs this file with pytest): specs, actions, zero-copy output, state round trips, batches,
the env wrapper, and every bad input as a typed exception whose message names the thing."""

import ast
import inspect
import os
import pathlib
import threading

import numpy as np
import pytest

import reverie

STATE_RUN = os.environ["REVERIE_TEST_STATE_RUN"]
PIXEL_RUN = os.environ["REVERIE_TEST_PIXEL_RUN"]
PLUGINS = [os.environ["REVERIE_TEST_PLUGIN_PATH"]]
# Dyna-MPC small enough for a debug build.
DYNA_FAST = "samples = 64\niterations = 3\nhorizon = 5"


def open_agent(run=STATE_RUN, **kw):
    return reverie.Agent.open(run, plugin_path=PLUGINS, **kw)


def observations(spec, n, seed=0):
    rng = np.random.default_rng(seed)
    shape = spec["obs_shape"]
    if spec["obs"] == "pixels":
        return [rng.integers(0, 256, size=shape, dtype=np.uint8) for _ in range(n)]
    return [rng.normal(size=shape).astype(np.float32) for _ in range(n)]


def actions(agent, obs):
    agent.reset()
    return np.stack([agent.step(o) for o in obs])


def fresh_actions(obs, run=STATE_RUN):
    """The actions of a just-opened agent (seed 0): the latent samples' random stream runs on
    across episodes, so only a fresh agent (or a restored state) repeats a sequence."""
    return actions(open_agent(run), obs)


def test_spec_describes_the_checkpoint():
    for run, kind, shape in [(STATE_RUN, "state", [6]), (PIXEL_RUN, "pixels", [32, 32, 3])]:
        spec = open_agent(run).spec
        assert spec["obs"] == kind and spec["obs_shape"] == shape
        assert spec["action_dim"] == 2
        assert spec["action_low"] == [-1.0, -1.0] and spec["action_high"] == [1.0, 1.0]
        assert spec["env"] == "org.reverie.env.pointmass"
        assert spec["planner"] == "org.reverie.planner.actor"
        assert "org.reverie.planner.dyna_mpc" in spec["planners"]
        assert spec["frames"] == 600 and spec["batch"] == 1
        assert spec["checkpoint"].name == "agent.safetensors"  # a pathlib.Path


def test_actions_are_deterministic_bounded_and_depend_on_the_observation():
    for run in [STATE_RUN, PIXEL_RUN]:
        a, b = open_agent(run), open_agent(run)
        obs = observations(a.spec, 10)
        first, second = actions(a, obs), actions(b, obs)
        assert first.dtype == np.float32 and first.shape == (10, 2)
        assert np.array_equal(first, second)
        assert np.all(np.abs(first) <= 1.0)
        assert not np.array_equal(actions(a, obs), first)  # a new episode, new latent samples
    # Other states, other actions (a barely trained pixel model's discrete latents often sample
    # the same classes for different noise frames, so only the state run shows it reliably).
    obs = observations(open_agent().spec, 10)
    assert not np.array_equal(fresh_actions(obs), fresh_actions(observations(open_agent().spec, 10, 1)))


def test_out_is_written_in_place_and_returned():
    agent = open_agent()
    obs = observations(agent.spec, 3)
    expected = fresh_actions(obs)
    out = np.full(2, np.nan, dtype=np.float32)
    agent.reset()
    for o, want in zip(obs, expected):
        got = agent.step(o, out=out)
        assert got is out
        assert np.array_equal(out, want)


def test_converted_observations_give_the_same_actions():
    obs = observations(open_agent().spec, 5)
    expected = fresh_actions(obs)
    assert np.array_equal(fresh_actions([o.astype(np.float64) for o in obs]), expected)
    assert np.array_equal(fresh_actions([o.tolist() for o in obs]), expected)
    strided = [np.repeat(o, 2)[::2] for o in obs]  # a non-contiguous view of the same values
    assert not strided[0].flags["C_CONTIGUOUS"]
    assert np.array_equal(fresh_actions(strided), expected)
    frames = observations(open_agent(PIXEL_RUN).spec, 4)
    want = fresh_actions(frames, PIXEL_RUN)
    fortran = [np.asfortranarray(f) for f in frames]
    assert not fortran[0].flags["C_CONTIGUOUS"]
    assert np.array_equal(fresh_actions(fortran, PIXEL_RUN), want)


def test_state_rolls_an_episode_back_and_moves_it_to_another_agent():
    agent = open_agent(planner="dyna_mpc", planner_config=DYNA_FAST)
    obs = observations(agent.spec, 12)
    agent.reset()
    for o in obs[:6]:
        agent.step(o)
    saved = agent.state()
    assert isinstance(saved, bytes) and len(saved) > 0
    tail = np.stack([agent.step(o) for o in obs[6:]])
    agent.set_state(saved)
    assert np.array_equal(np.stack([agent.step(o) for o in obs[6:]]), tail)
    other = open_agent(planner="dyna_mpc", planner_config=DYNA_FAST, seed=9)
    other.set_state(saved)
    assert np.array_equal(np.stack([other.step(o) for o in obs[6:]]), tail)


def test_step_batch_slots_are_independent():
    obs = observations(open_agent().spec, 8)
    streams = [obs, obs[::-1], [o * 0.5 for o in obs]]
    changed = [streams[0], [o + 1.0 for o in streams[1]], streams[2]]

    def run(streams):
        batch = open_agent(batch=3)
        batch.reset()
        return np.stack([batch.step_batch(np.stack([s[t] for s in streams])) for t in range(8)], 1)

    got, other = run(streams), run(changed)
    assert got.shape == (3, 8, 2)
    # Slot 0 draws the first random stream, as a single agent's only slot does.
    assert np.array_equal(got[0], fresh_actions(obs))
    # Another slot's observations change nothing in slots 0 and 2.
    assert np.array_equal(other[0], got[0]) and np.array_equal(other[2], got[2])
    assert not np.array_equal(other[1], got[1])
    batch = open_agent(batch=3)
    batch.reset(slot=1)
    with pytest.raises(reverie.ArgumentError, match="slot 3"):
        batch.reset(slot=3)
    with pytest.raises(reverie.ArgumentError, match="step_batch"):
        batch.step(obs[0])
    with pytest.raises(reverie.ObservationError, match="one per slot"):
        batch.step_batch(np.stack(obs[:2]))


def test_the_env_wrapper_runs_a_gymnasium_style_episode():
    agent = open_agent()
    env = agent.make_env(seed=0, config="max_steps = 20")
    assert env.id == "org.reverie.env.pointmass" and env.action_dim == 2
    assert env.observation_shape == [6]
    obs, info = env.reset()
    assert obs.dtype == np.float32 and obs.shape == (6,) and info == {}
    agent.reset()
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(agent.step(obs))
        steps += 1
        assert isinstance(reward, float) and 0.0 <= reward
        assert info["discount"] in (0.0, 1.0)
        if terminated or truncated:
            break
    assert steps == 20 and truncated and not terminated  # max_steps counts agent steps
    frame, _ = open_agent(PIXEL_RUN).make_env().reset()
    assert frame.dtype == np.uint8 and frame.shape == (32, 32, 3) and frame.max() > frame.min()


def test_agents_step_in_threads_as_they_do_alone():
    agents = [open_agent() for _ in range(2)]
    obs = observations(agents[0].spec, 20)
    expected = fresh_actions(obs)
    results = [None, None]

    def run(i):
        results[i] = actions(agents[i], obs)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        assert np.array_equal(r, expected)


def test_bad_checkpoints_raise_checkpoint_errors_naming_the_file(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(reverie.CheckpointError, match="nowhere"):
        open_agent(str(missing))
    garbage = tmp_path / "agent.safetensors"
    garbage.write_bytes(b"not a safetensors file")
    with pytest.raises(reverie.CheckpointError, match="agent.safetensors"):
        open_agent(str(garbage))
    good = open(open_agent().spec["checkpoint"], "rb").read()
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(reverie.CheckpointError, match="truncated.safetensors"):
        open_agent(str(truncated))
    assert issubclass(reverie.CheckpointError, reverie.Error)


def test_bad_options_raise_argument_and_plugin_errors():
    with pytest.raises(reverie.ArgumentError, match="batch"):
        open_agent(batch=0)
    with pytest.raises(reverie.ArgumentError, match="budget_ms"):
        open_agent(budget_ms=-1.0)
    with pytest.raises(reverie.PluginError, match="dyna_mpc"):
        open_agent(planner="no_such_planner")
    with pytest.raises(reverie.ArgumentError, match="not TOML"):
        open_agent().make_env(config="max_steps = = 3")


def test_bad_observations_raise_observation_errors_naming_the_field():
    agent = open_agent()
    agent.reset()
    with pytest.raises(reverie.ObservationError, match=r"shape \[5\].*\[6\]"):
        agent.step(np.zeros(5, np.float32))
    with pytest.raises(reverie.ObservationError, match="float32"):
        agent.step(np.zeros(6, np.int64))
    bad = np.zeros(6, np.float32)
    bad[3] = np.nan
    with pytest.raises(reverie.NonFiniteError, match=r"state\[3\]"):
        agent.step(bad)
    bad[3] = np.inf
    with pytest.raises(reverie.ObservationError):  # NonFiniteError is an ObservationError
        agent.step(bad)
    pixels = open_agent(PIXEL_RUN)
    with pytest.raises(reverie.ObservationError, match="uint8"):
        pixels.step(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(reverie.ObservationError, match=r"\[32, 32, 3\]"):
        pixels.step(np.zeros((3, 32, 32), np.uint8))
    with pytest.raises(reverie.ArgumentError, match="out"):
        agent.step(np.zeros(6, np.float32), out=np.zeros(3, np.float32))
    # After every refusal the agent still steps as a fresh one does.
    obs = observations(agent.spec, 4)
    assert np.array_equal(actions(agent, obs), fresh_actions(obs))


def test_bad_states_raise_state_errors_and_change_nothing():
    agent = open_agent()
    obs = observations(agent.spec, 6)
    agent.reset()
    agent.step(obs[0])
    before = agent.state()
    with pytest.raises(reverie.StateError):
        agent.set_state(b"garbage")
    with pytest.raises(reverie.StateError):
        open_agent(batch=2).set_state(before)
    assert agent.state() == before


def test_bad_actions_raise_plugin_errors_naming_the_action():
    env = open_agent().make_env()
    env.reset()
    with pytest.raises(reverie.PluginError, match="action"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(reverie.PluginError, match="action"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(reverie.ArgumentError, match="action"):
        env.step("left")


def test_the_type_stubs_name_what_the_module_has():
    stub = pathlib.Path(__file__).parents[2] / "runtime/python/reverie.pyi"
    tree = ast.parse(stub.read_text())
    classes = [n for n in tree.body if isinstance(n, ast.ClassDef)]
    assert {c.name for c in classes} == set(reverie.__all__) == {
        n for n in dir(reverie) if not n.startswith("_")
    }
    for c in classes:
        cls = getattr(reverie, c.name)
        for base in c.bases:
            assert issubclass(cls, getattr(reverie, base.id, Exception)), (c.name, base.id)
        for f in [n for n in c.body if isinstance(n, ast.FunctionDef)]:
            if any(getattr(d, "id", None) == "property" for d in f.decorator_list):
                assert hasattr(cls, f.name), (c.name, f.name)  # a pyo3 getter
                continue
            want = [a.arg for a in f.args.args + f.args.kwonlyargs if a.arg != "self"]
            target = cls if f.name == "__init__" else getattr(cls, f.name)  # pyo3: on the class
            got = [p for p in inspect.signature(target).parameters if p != "self"]
            assert got == want, (c.name, f.name, got, want)
