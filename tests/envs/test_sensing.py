"""What an agent sees under actuation delay: the applied input and what is in flight, on every env face."""

import pickle

import numpy as np
import pytest

import formation_env
from formation_env import FormationGymEnv, parallel_env
from formation_env.observation import ObservationLayout
from formation_env.vector import FormationVecEnv


def _run(k, steps=40, seed=3, p=0.3, **kw):
    """Rows ``(steps + 1, n, obs_dim)``, positions ``(steps + 1, n, d)`` and actions ``(steps, n)`` of one copy
    under random triggers."""
    env = FormationVecEnv(1, formation="hexagon", init="perturbed", max_cycles=10 * steps, actuation_delay=k, **kw)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rows, pos, acts = [obs[0].copy()], [env._engine.positions[0].copy()], []
    for _ in range(steps):
        a = (rng.random((1, env.n_agents)) < p).astype(np.int64)
        obs, *_ = env.step(a)
        rows.append(obs[0].copy())
        pos.append(env._engine.positions[0].copy())
        acts.append(a[0])
    return env, np.array(rows), np.array(pos), np.array(acts)


@pytest.mark.parametrize("k", [1, 2, 5])
def test_applied_input_is_the_command_k_steps_earlier_exactly(k):
    """Row j's applied_input is the input in force k steps before the coming step: the held_input of row
    j - k + 1, bit for bit (in the agent's own frame), zero before the first command arrives."""
    env, rows, _, _ = _run(k, local_frames=True)
    parts = env.layout.split(rows)
    applied, held = parts["applied_input"], parts["held_input"]
    assert np.all(applied[:k] == 0.0)
    np.testing.assert_array_equal(applied[k:], held[1 : len(rows) - k + 1])
    assert np.any(held != np.roll(held, 1, axis=0))  # (the test means something: the commands changed)


@pytest.mark.parametrize("k", [2, 5])
def test_applied_input_is_what_moves_the_agent(k):
    """In the world frame, each agent moves by its row's applied input times dt in the coming step."""
    env, rows, pos, _ = _run(k)
    applied = env.layout.split(rows)["applied_input"].astype(np.float64)
    dt = env.config.dt
    np.testing.assert_allclose(pos[1:] - pos[:-1], applied[:-1] * dt, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("k", [1, 3, 5])
@pytest.mark.parametrize("dropout", [0.0, 0.5])
def test_in_flight_counts_down_from_each_command_that_went_through(k, dropout):
    """in_flight is k after reset, k - 1 in the row after an event that went through, then counts down to 0:
    ``max(0, t_c + k - t)``; a dropped trigger changes nothing."""
    env, rows, _, acts = _run(k, steps=60, event_dropout=dropout)
    parts = env.layout.split(rows)
    flight = parts["in_flight"]
    assert np.all(flight[0] == k)
    last = np.zeros(env.n_agents, dtype=np.int64)
    expected = [np.full(env.n_agents, k)]
    for j, a in enumerate(acts):
        went = (a == 1) & (j > 0)  # (at step 0 the reset's event already holds: no new one)
        if dropout:
            went &= parts["trigger_ok"][j + 1] == 1
        last = np.where(went, j, last)
        expected.append(np.maximum(last + k - (j + 1), 0))
    np.testing.assert_array_equal(flight, np.array(expected))
    assert set(np.unique(flight)) == set(range(k + 1))  # every count shows up
    if dropout:
        assert np.any(parts["trigger_ok"] == 0)


def test_the_row_is_the_papers_without_delay():
    """actuation_delay=0 adds no part: the same columns, and bit for bit the default env's rows."""
    paper = ObservationLayout(2, 2)
    assert ObservationLayout(2, 2, delay=0, noise_std=0.1).columns() == paper.columns()
    assert "applied_input.x" not in FormationVecEnv(1, formation="hexagon").layout.columns()
    delayed = ObservationLayout(2, 2, delay=3).columns()
    assert delayed[: len(paper.columns())] == paper.columns()
    assert delayed[len(paper.columns()) :] == ("applied_input.x", "applied_input.y", "in_flight")
    _, a, _, _ = _run(0)
    b = FormationVecEnv(1, formation="hexagon", init="perturbed", max_cycles=400)
    obs, _ = b.reset(seed=3)
    np.testing.assert_array_equal(a[0], obs[0])


def test_the_flags_follow_the_delay_parts():
    layout = ObservationLayout(3, 4, dynamics="double", dropout=True, shield=True, delay=2)
    names = layout.columns()
    assert names[-6:] == ("applied_input.x", "applied_input.y", "applied_input.z", "in_flight", "trigger_ok", "forced")
    assert names[-7].startswith("velocity_offsets")
    assert len(names) == layout.size
    row = np.arange(layout.size, dtype=np.float32)
    parts = layout.split(row)
    assert parts["in_flight"] == names.index("in_flight") and parts["forced"] == layout.size - 1
    assert list(parts["applied_input"]) == [names.index(f"applied_input.{a}") for a in "xyz"]


FACES = {
    "parallel": lambda kw: parallel_env(**kw),
    "aec": lambda kw: formation_env.env(**kw),
    "gym": lambda kw: FormationGymEnv(**kw),
    "vector": lambda kw: FormationVecEnv(2, **kw),
}


@pytest.mark.parametrize("face", list(FACES))
def test_every_env_face_shows_the_delay_parts(face):
    kw = dict(formation="triangle", actuation_delay=4, local_frames=True)
    env = FACES[face](kw)
    layout = env.unwrapped.layout if face == "aec" else env.layout
    assert layout.delay == 4 and "in_flight" in layout.columns()
    if face == "aec":
        env.reset(seed=0)
        obs = env.observe(env.agents[0])
    else:
        obs = env.reset(seed=0)[0]
        obs = np.stack(list(obs.values())) if isinstance(obs, dict) else obs
    obs = np.asarray(obs)
    assert obs.shape[-1] == layout.size
    assert np.all(layout.split(obs)["in_flight"] == 4)


def test_sb3_and_slot_envs_show_the_delay_parts():
    pytest.importorskip("stable_baselines3")
    from formation_env.sb3 import SB3FormationVecEnv

    size = FormationVecEnv(1, formation="triangle", actuation_delay=3).layout.size
    venv = SB3FormationVecEnv(2, formation="triangle", actuation_delay=3)
    obs = venv.reset()
    assert obs.shape == (6, size) and np.all(obs[:, -1] == 3)  # (in_flight is the last column: no flags)
    from formation_env.rllib import make_slot_vector_env

    slots = make_slot_vector_env({"formation": "triangle", "actuation_delay": 3, "copies": 2})
    rows, _ = slots.reset(seed=0)
    assert rows.shape == (6, obs.shape[1]) and np.all(rows[:, -1] == 3)


@pytest.mark.parametrize("copier", ["pickle", "copy_state"])
def test_a_copy_mid_episode_keeps_what_is_in_flight(copier):
    """The delay line and the command steps travel with a copy: the twin's rows equal the original's."""
    kw = dict(formation="hexagon", init="perturbed", actuation_delay=5, event_dropout=0.3, max_cycles=50)
    env = FormationVecEnv(2, **kw)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(13):
        env.step((rng.random((2, 6)) < 0.4).astype(np.int64))
    if copier == "pickle":
        twin = pickle.loads(pickle.dumps(env))
    else:
        twin = FormationVecEnv(2, **kw)
        twin.reset(seed=9)
        twin._engine.copy_state(0, [0, 1], source=env._engine)
        env._engine.copy_state(0, [1])
    pending = 0
    for _ in range(60):  # (across the autoreset at step 50)
        a = (rng.random((2, 6)) < 0.4).astype(np.int64)
        o1, *_ = env.step(a)
        o2, *_ = twin.step(a)
        np.testing.assert_array_equal(o1, o2)
        pending += int((env.layout.split(o1)["in_flight"] > 0).sum())
    assert pending > 0
