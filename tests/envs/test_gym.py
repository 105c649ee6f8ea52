"""The single-agent Gymnasium view and the library checkers."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import formation_env  # noqa: F401  (registers formation_env/Formation-v0)
from formation_env import FormationGymEnv


@pytest.mark.parametrize("kwargs", [dict(), dict(formation="hexagon", local_frames=True, reward_mode="local")])
def test_gymnasium_check_env(kwargs):
    gym_check_env(FormationGymEnv(**kwargs), skip_render_check=True)


def test_sb3_check_env():
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3.check_env(FormationGymEnv(formation="square"), warn=True)


def test_gymnasium_make_and_spaces():
    env = gym.make("formation_env/Formation-v0", formation="octahedron", max_cycles=5)
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == (6, obs.shape[1]) and env.action_space.n == 6
    assert info["events"].tolist() == [1] * 6
    steps = 0
    while True:
        obs, reward, term, trunc, info = env.step(np.ones(6, dtype=np.int8))
        steps += 1
        if term or trunc:
            break
    assert steps == 5 and trunc and "episode_metrics" in info


def test_gym_view_matches_parallel_env():
    g = FormationGymEnv(formation="pentagon", init="perturbed", local_frames=True)
    p = formation_env.parallel_env(formation="pentagon", init="perturbed", local_frames=True)
    go, _ = g.reset(seed=5)
    po, _ = p.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(50):
        np.testing.assert_array_equal(go, np.stack(list(po.values())))
        a = rng.integers(0, 2, size=5)
        go, gr, *_ = g.step(a)
        po, pr, *_ = p.step({f"agent_{i}": int(a[i]) for i in range(5)})
        assert gr == pytest.approx(np.mean(list(pr.values())))


@pytest.mark.parametrize(
    "action,error",
    [(np.array([1, 0]), TypeError), (np.array([2, 0, 0, 0, 0]), ValueError), (np.full(5, 0.5), TypeError)],
)
def test_gym_bad_actions(action, error):
    env = FormationGymEnv()
    env.reset(seed=0)
    with pytest.raises(error, match="action"):
        env.step(action)
