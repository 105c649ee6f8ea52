"""Stable-Baselines3 with one shared policy: the native adapter and the SuperSuit path."""

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

import formation_env  # noqa: E402
from formation_env.sb3 import SB3FormationVecEnv  # noqa: E402


def test_slots_terminal_observation_and_truncation_flag():
    venv = SB3FormationVecEnv(3, formation="triangle", init="perturbed", max_cycles=4)
    assert venv.num_envs == 9
    obs = venv.reset()
    assert obs.shape == (9, venv.observation_space.shape[0])
    for _ in range(4):
        obs, rew, dones, infos = venv.step(np.ones(9, dtype=np.int64))
    assert dones.all() and rew.shape == (9,) and rew.dtype == np.float32
    for slot in infos:
        assert slot["TimeLimit.truncated"] is True
        assert slot["terminal_observation"].shape == obs.shape[1:]
        assert not np.array_equal(slot["terminal_observation"], obs[0])  # obs is already the next episode's
    assert infos[4]["episode_metrics"]["time"] == pytest.approx(0.04)


def test_termination_is_not_marked_as_truncation():
    venv = SB3FormationVecEnv(
        2,
        formation="triangle",
        init="perturbed",
        init_noise=0.01,
        terminate_on_convergence=True,
        max_cycles=500,
        dt=0.05,
    )
    venv.reset()
    for _ in range(500):
        _, _, dones, infos = venv.step(np.ones(6, dtype=np.int64))
        if dones.any():
            break
    done = np.flatnonzero(dones)
    assert len(done) and all(infos[i]["TimeLimit.truncated"] is False for i in done)


def test_seed_attrs_methods_render():
    venv = SB3FormationVecEnv(2, formation="square", init="perturbed", render_mode="rgb_array")
    venv.seed(3)
    a = venv.reset()
    venv.seed(3)
    b = venv.reset()
    np.testing.assert_array_equal(a, b)
    assert venv.get_attr("trigger_cost") == [0.01] * 8
    venv.set_attr("trigger_cost", 0.5)
    assert venv.get_attr("trigger_cost", indices=[0]) == [0.5]
    with pytest.raises(ValueError, match="trigger_cost must be non-negative"):
        venv.set_attr("trigger_cost", -1.0)
    assert venv.get_attr("trigger_cost", indices=[0]) == [0.5]
    with pytest.raises(ValueError, match="cannot set 'formation'"):
        venv.set_attr("formation", "hexagon")
    with pytest.raises(ValueError, match="share one configuration"):
        venv.set_attr("trigger_cost", 0.1, indices=[0])
    assert len(venv.env_method("metrics", 0, indices=[0, 1])) == 2
    frame = venv.render()
    assert frame.shape == (480, 480, 3)


def _learn(seed):
    venv = VecMonitor(SB3FormationVecEnv(4, formation="triangle", init="perturbed", max_cycles=32))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=96, n_epochs=1, seed=seed, device="cpu")
    model.learn(total_timesteps=2 * 32 * venv.num_envs)
    return model, venv


def test_ppo_learns_through_the_adapter_deterministically():
    m1, venv = _learn(0)
    m2, _ = _learn(0)
    assert m1.num_timesteps == 2 * 32 * 12
    for p1, p2 in zip(m1.policy.parameters(), m2.policy.parameters()):
        np.testing.assert_array_equal(p1.detach().numpy(), p2.detach().numpy())
    obs = venv.reset()
    actions, _ = m1.predict(obs, deterministic=True)
    assert actions.shape == (12,) and set(np.unique(actions)) <= {0, 1}


def _supersuit_venv(max_cycles=32):
    ss = pytest.importorskip("supersuit")
    env = formation_env.parallel_env(formation="triangle", init="perturbed", max_cycles=max_cycles)
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(venv, 2, num_cpus=0, base_class="stable_baselines3")


def test_supersuit_path_trains_too():
    venv = _supersuit_venv()
    assert venv.num_envs == 6
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=96, n_epochs=1, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=2 * 32 * 6)
    assert model.num_timesteps >= 2 * 32 * 6
    # What PPO saw: agents spread in space (at the origin every relative position is 0), and rows that differ.
    obs = model.rollout_buffer.observations.reshape(-1, venv.observation_space.shape[0])
    assert np.isfinite(obs).all() and np.abs(obs).max() > 0.1
    assert len(np.unique(obs.round(6), axis=0)) > obs.shape[0] // 2
    # And it updated the policy from it.
    assert any(not np.allclose(b.numpy(), p.detach().numpy()) for b, p in zip(before, model.policy.parameters()))


def test_supersuit_known_shortcomings_documented_in_the_sb3_page():
    """If one of these starts to pass, SuperSuit fixed it: update docs/sb3.md's comparison."""
    venv = _supersuit_venv(max_cycles=3)
    with pytest.raises(AttributeError, match="no attribute 'seed'"):
        PPO("MlpPolicy", venv, seed=0, device="cpu")  # PPO(seed=...) calls venv.seed()
    venv.reset()
    for _ in range(3):
        _, _, dones, infos = venv.step(np.ones(6, dtype=np.int64))
    assert dones.all()
    assert all("TimeLimit.truncated" not in i for i in infos)  # truncation is not flagged: no bootstrap
