"""The wrapper layer refuses misuse clearly: step before reset, bad AEC actions, no leaked envs,
and vector infos that each describe one episode."""

import copy
import gc
import weakref

import gymnasium
import numpy as np
import pytest

import formation_env
from formation_env import FormationGymEnv, parallel_env
from formation_env.core import distance_errors
from formation_env.vector import FormationVecEnv

KW = dict(formation="triangle", init="perturbed")


def _sb3(**kw):
    from formation_env.sb3 import SB3FormationVecEnv

    return SB3FormationVecEnv(2, **KW, **kw)


def _concat(**kw):
    from formation_env.sb3 import SB3ConcatVecEnv

    return SB3ConcatVecEnv([_sb3(**kw), _sb3(**kw)])


# Each kind: (make, one valid step).
KINDS = {
    "parallel": (lambda: parallel_env(**KW), lambda e: e.step(dict.fromkeys(e.possible_agents, 1))),
    "aec": (lambda: formation_env.env(**KW), lambda e: e.step(1)),
    "raw_aec": (lambda: formation_env.raw_env(**KW), lambda e: e.step(1)),
    "gym": (lambda: FormationGymEnv(**KW), lambda e: e.step(np.ones(3, dtype=np.int64))),
    "vector": (lambda: FormationVecEnv(2, **KW), lambda e: e.step(np.ones((2, 3), dtype=np.int64))),
    "sb3": (_sb3, lambda e: e.step(np.ones(6, dtype=np.int64))),
    "sb3_concat": (_concat, lambda e: e.step(np.ones(12, dtype=np.int64))),
}


def _make(name):
    if name.startswith("sb3"):
        pytest.importorskip("stable_baselines3")
    return KINDS[name]


# ------------------------------------------------------ step before reset
@pytest.mark.parametrize("copied", [False, True], ids=["original", "deepcopy"])
@pytest.mark.parametrize("name", KINDS)
def test_step_before_the_first_reset_raises(name, copied):
    make, step = _make(name)
    env = make()
    if copied:
        env = copy.deepcopy(env)
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
        step(env)


# Reads that would describe agents sitting at the origin: (kind, call).
READS_BEFORE_RESET = [
    ("parallel", lambda e: e.state()),
    ("parallel", lambda e: e.metrics()),
    ("parallel", lambda e: e.render()),
    ("aec", lambda e: e.observe("agent_0")),
    ("aec", lambda e: e.last()),
    ("aec", lambda e: e.state()),
    ("aec", lambda e: e.render()),
    ("aec", lambda e: e.agent_iter()),
    ("raw_aec", lambda e: e.observe("agent_0")),
    ("raw_aec", lambda e: e.last()),
    ("raw_aec", lambda e: e.state()),
    ("raw_aec", lambda e: e.render()),
    ("gym", lambda e: e.render()),
    ("vector", lambda e: e.state()),
    ("vector", lambda e: e.metrics(0)),
    ("vector", lambda e: e.render()),
]


@pytest.mark.parametrize(
    "name,call", READS_BEFORE_RESET, ids=[f"{k}-{i}" for i, (k, _) in enumerate(READS_BEFORE_RESET)]
)
def test_reads_before_the_first_reset_raise(name, call):
    make = {
        "parallel": lambda: parallel_env(**KW, render_mode="rgb_array"),
        "aec": lambda: formation_env.env(**KW, render_mode="rgb_array"),
        "raw_aec": lambda: formation_env.raw_env(**KW, render_mode="rgb_array"),
        "gym": lambda: FormationGymEnv(**KW, render_mode="rgb_array"),
        "vector": lambda: FormationVecEnv(2, **KW),
    }[name]
    with pytest.raises(RuntimeError, match=r"called before reset\(\)"):
        call(make())


def test_gymnasium_make_refuses_step_before_reset():
    env = gymnasium.make("formation_env/Formation-v0", **KW)
    with pytest.raises(gymnasium.error.ResetNeeded, match="before calling env.reset"):
        env.step(np.ones(3, dtype=np.int64))


def test_vector_env_names_the_copies_never_reset():
    env = FormationVecEnv(3, **KW)
    env._engine.reset([0, 2])  # (only reachable through the engine: every public reset starts all copies)
    with pytest.raises(RuntimeError, match=r"copies never reset: \[1\]"):
        env.step(np.ones((3, 3), dtype=np.int64))


def test_parallel_env_tells_a_finished_episode_from_a_fresh_env():
    env = parallel_env(**KW, max_cycles=1)
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 1))
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step({})


# ------------------------------------------------------- AEC bad actions
BAD_ACTIONS = [
    (2, ValueError),
    (-1, ValueError),
    (0.5, TypeError),
    ("1", TypeError),
    (None, TypeError),
    (np.array([1]), TypeError),
    (np.float64(1.0), TypeError),
    ([1], TypeError),
]


@pytest.mark.parametrize("make", [formation_env.env, formation_env.raw_env], ids=["env", "raw_env"])
@pytest.mark.parametrize("value,error", BAD_ACTIONS, ids=[repr(v) for v, _ in BAD_ACTIONS])
@pytest.mark.parametrize("position", [0, 2], ids=["first_agent", "last_agent"])
def test_aec_bad_action_names_the_agent_and_the_value(make, value, error, position):
    env = make(**KW)
    env.reset(seed=0)
    for _ in range(position):
        env.step(1)
    agent = env.agent_selection
    with pytest.raises(error, match=rf"'{agent}'.*{'None' if value is None else ''}") as info:
        env.step(value)
    assert not isinstance(info.value, AssertionError)
    assert agent == f"agent_{position}"
    if value is not None:
        assert str(value if not isinstance(value, str) else repr(value)) in str(info.value)


@pytest.mark.parametrize("make", [formation_env.env, formation_env.raw_env], ids=["env", "raw_env"])
def test_aec_accepts_what_the_parallel_env_accepts(make):
    env = make(**KW)
    env.reset(seed=0)
    for value in (np.int32(1), True, 0):
        env.step(value)
    assert env.agent_selection == "agent_0"  # one whole cycle went through


@pytest.mark.parametrize("make", [formation_env.env, formation_env.raw_env], ids=["env", "raw_env"])
def test_aec_done_agent_must_get_none(make):
    env = make(**KW, max_cycles=1)
    env.reset(seed=0)
    for _ in range(3):
        env.step(1)
    assert env.truncations[env.agent_selection]
    with pytest.raises(ValueError, match=r"'agent_0' is done.*must be None, got 1"):
        env.step(1)
    for _ in range(3):
        env.step(None)
    assert not env.agents


# --------------------------------------------------------- no leaked envs
@pytest.mark.parametrize("name", KINDS)
def test_a_deleted_env_is_garbage_collected(name):
    make, step = _make(name)
    env = make()
    env.reset()
    step(env)
    if name in ("parallel", "aec", "raw_aec"):
        for agent in env.possible_agents:
            env.observation_space(agent), env.action_space(agent)
    refs = [weakref.ref(env), weakref.ref(getattr(env, "unwrapped", env))]
    del env
    gc.collect()
    assert [r() for r in refs] == [None, None]


def test_parallel_spaces_are_per_env_and_stable():
    a, b = parallel_env(**KW), parallel_env(**KW)
    assert a.observation_space("agent_0") is a.observation_space("agent_0")
    assert a.action_space("agent_1") is a.action_space("agent_1")
    assert a.action_space("agent_0") is not a.action_space("agent_1")  # each agent's own (own sampling RNG)
    assert a.observation_space("agent_0") is not b.observation_space("agent_0")
    with pytest.raises(ValueError, match="unknown agent 'agent_9'"):
        a.observation_space("agent_9")


# ------------------------------------------------- one episode per info key
def _norm_at(positions, formation):
    return float(np.linalg.norm(distance_errors(positions, formation.graph, formation.distances)))


def test_vector_infos_of_a_copy_just_reset_describe_the_new_episode():
    """A copy converges and ends (terminate_on_convergence) while the other runs on: for the ended copy
    the current keys describe the new episode at t = 0, the ended one is only in final_*/episode_metrics."""
    env = FormationVecEnv(
        2, formation="triangle", init="perturbed", terminate_on_convergence=True, dt=0.05, max_cycles=500
    )
    f = env.formation
    env.reset(seed=[1, 2])
    ones = np.ones((2, 3), dtype=np.int64)
    for _ in range(500):
        obs, _, terms, _, infos = env.step(ones)
        if infos["done"].any():
            break
    assert infos["done"].tolist() in ([True, False], [False, True]), "the test needs the copies to end apart"
    ended = int(np.flatnonzero(infos["done"])[0])
    running = 1 - ended
    m = infos["episode_metrics"][ended]
    n, d = f.n, f.dim
    final_positions = infos["final_state"][ended, : n * d].reshape(n, d)
    # The ended episode: only in final_* and episode_metrics.
    assert m["converged_at_end"] and m["events_per_agent"] != [1, 1, 1]
    assert m["final_error_norm"] == pytest.approx(_norm_at(final_positions, f), rel=1e-9)
    # The current keys: the new episode (t = 0) for the copy just reset...
    assert infos["events"][ended].tolist() == [1, 1, 1]
    assert infos["error_norm"][ended] == pytest.approx(_norm_at(env.positions[ended], f), rel=1e-9)
    assert infos["error_norm"][ended] != pytest.approx(m["final_error_norm"])
    assert not infos["converged"][ended]  # a perturbed start is not converged
    assert env.metrics(ended)["time"] == 0.0
    # ... and the running episode for the other.
    assert infos["error_norm"][running] == pytest.approx(_norm_at(env.positions[running], f), rel=1e-9)
    assert infos["events"][running].tolist() == env.metrics(running)["events_per_agent"]
    assert infos["episode_metrics"][running] is None
    assert not np.any(infos["final_observation"][running])


def test_vector_reset_infos_have_the_same_keys_as_a_step_without_ends():
    env = FormationVecEnv(2, **KW)
    _, reset_infos = env.reset(seed=0)
    _, *_, step_infos = env.step(np.zeros((2, 3), dtype=np.int64))
    assert set(reset_infos) == set(step_infos) == {"events", "error_norm", "converged", "done", "episode_metrics"}


def test_sb3_done_slots_describe_the_ended_episode_and_obs_the_new_one():
    """SB3's convention: a done slot's info holds the ended episode (``terminal_observation``); the returned
    observation is the new episode's first. Checked against never-vectorized twins with the same seeds."""
    pytest.importorskip("stable_baselines3")
    cycles = 4
    venv = _sb3(max_cycles=cycles)
    venv.seed(10)
    venv.reset()
    twins = [parallel_env(**KW, max_cycles=cycles) for _ in range(2)]
    for k, t in enumerate(twins):
        t.reset(seed=10 + k)
    for _ in range(cycles):
        obs, _, dones, infos = venv.step(np.ones(6, dtype=np.int64))
        last = [t.step(dict.fromkeys(t.agents, 1)) for t in twins]
    assert dones.all()
    for k, t in enumerate(twins):
        last_obs = last[k][0]
        new_obs, _ = t.reset()
        for i, agent in enumerate(t.possible_agents):
            slot = infos[k * 3 + i]
            assert set(slot) == {
                "terminal_observation",
                "TimeLimit.truncated",
                "episode_metrics",
                "formation",
                "time_unit",
            }
            assert (slot["formation"], slot["time_unit"]) == (t.formation.name, t.formation.time_unit)
            np.testing.assert_array_equal(slot["terminal_observation"], last_obs[agent])
            assert slot["episode_metrics"] == t.last_episode_metrics
            np.testing.assert_array_equal(obs[k * 3 + i], new_obs[agent])


@pytest.mark.parametrize("shape", [(5,), (2, 3), (7, 1)])
@pytest.mark.parametrize("name", ["sb3", "sb3_concat"])
def test_sb3_wrong_number_of_actions(name, shape):
    make, _ = _make(name)
    venv = make()
    venv.reset()
    slots = venv.num_envs
    shape = (shape[0] * slots // 6, *shape[1:])  # the same mistakes, scaled to the adapter's slots
    with pytest.raises(ValueError, match=rf"{slots} actions \(one per slot\)"):
        venv.step(np.ones(shape, dtype=np.int64))


# ----------------------------------------------------------------- seeds
BAD_SEEDS = [
    (True, TypeError),
    (1.5, TypeError),
    ("3", TypeError),
    (-1, ValueError),
    (np.float64(2.0), TypeError),
    ([1, 2], TypeError),
]


@pytest.mark.parametrize("seed,error", BAD_SEEDS, ids=[repr(s) for s, _ in BAD_SEEDS])
@pytest.mark.parametrize("name", ["parallel", "aec", "gym", "vector"])
def test_bad_seeds_are_refused_with_their_name(name, seed, error):
    make, _ = _make(name)
    env = make()
    if name == "vector" and isinstance(seed, list):
        seed = [1, 2, 3]  # a sequence of the wrong length
        error = ValueError
    with pytest.raises((error, gymnasium.error.Error), match="[Ss]eed"):
        env.reset(seed=seed)


@pytest.mark.parametrize("seed", [[0, 1.5], [0, "1"], [0, -3], [True, 1]])
def test_vector_per_copy_seeds_are_checked(seed):
    with pytest.raises((TypeError, ValueError), match="seed must be None or a non-negative integer"):
        FormationVecEnv(2, **KW).reset(seed=seed)


def test_good_seeds_are_accepted():
    for seed in (0, np.int64(3), 2**40):
        parallel_env(**KW).reset(seed=seed)
    FormationVecEnv(2, **KW).reset(seed=[np.int32(1), None])


@pytest.mark.parametrize(
    "make",
    [
        lambda: FormationGymEnv(**KW, max_cycles=3),
        lambda: gymnasium.make("formation_env/Formation-v0", **KW, max_cycles=3),
    ],
    ids=["FormationGymEnv", "gymnasium.make"],
)
def test_gym_step_after_the_episode_ended_raises(make):
    """Like the parallel env: a finished episode is not integrated on (it went on with truncated=True)."""
    env = make()
    env.reset(seed=0)
    for _ in range(3):
        *_, terminated, truncated, _ = env.step(np.ones(env.action_space.shape, dtype=np.int8))
    assert terminated or truncated
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(np.ones(env.action_space.shape, dtype=np.int8))
    env.reset(seed=0)
    env.step(np.ones(env.action_space.shape, dtype=np.int8))  # a reset makes it usable again
