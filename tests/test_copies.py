"""A copied environment (pickle, deepcopy) continues like the original and resets like a fresh one."""

import copy
import pickle

import numpy as np
import pytest

from formation_env import parallel_env
from formation_env.vector import FormationVecEnv

KW = dict(init="perturbed", local_frames=True)
COPIERS = {"deepcopy": copy.deepcopy, "pickle": lambda e: pickle.loads(pickle.dumps(e))}


def _steps(env, k, action=1):
    out = []
    for i in range(k):
        obs, *_ = env.step(dict.fromkeys(env.agents, (i + action) % 2))
        out.append(np.stack(list(obs.values())))
    return np.stack(out)


@pytest.mark.parametrize("how", COPIERS)
@pytest.mark.parametrize("observation", ["raw", "invariant"])
def test_parallel_env_copy_continues_and_resets_like_a_fresh_env(how, observation):
    env = parallel_env(observation=observation, **KW)
    env.reset(seed=3)
    _steps(env, 5)
    twin = COPIERS[how](env)
    np.testing.assert_array_equal(_steps(twin, 20), _steps(env, 20))
    fresh = parallel_env(observation=observation, **KW)
    twin.reset(seed=7)
    fresh.reset(seed=7)
    moved = _steps(twin, 20)
    np.testing.assert_array_equal(moved, _steps(fresh, 20))
    assert not np.allclose(moved[0], moved[-1])  # the agents really move after the reset


@pytest.mark.parametrize("how", COPIERS)
def test_vector_env_copy_resets_like_a_fresh_one(how):
    env = FormationVecEnv(4, **KW)
    env.reset(seed=0)
    twin = COPIERS[how](env)
    fresh = FormationVecEnv(4, **KW)
    a, _ = twin.reset(seed=11)
    b, _ = fresh.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(30):
        np.testing.assert_array_equal(a, b)
        act = rng.integers(0, 2, size=(4, env.n_agents))
        a, *_ = twin.step(act)
        b, *_ = fresh.step(act)
    np.testing.assert_array_equal(twin.positions, fresh.positions)
