"""The batched environment: equivalence with the parallel env, autoreset, errors."""

import numpy as np
import pytest

from formation_env import make_formation, parallel_env
from formation_env.vector import FormationVecEnv

KW = dict(
    formation="hexagon",
    init="perturbed",
    init_noise=0.4,
    local_frames=True,
    max_cycles=150,
    terminate_on_convergence=True,
    dt=0.03,
)


BIG = dict(
    formation=make_formation("random_3d", n=30, seed=0),
    init="perturbed",
    init_noise=0.1,
    reward_mode="local",
    local_frames=True,
    max_cycles=60,
    dt=0.002,
)


@pytest.mark.numerics
@pytest.mark.parametrize(
    "kw,steps",
    [(KW, 1000), (BIG, 200), ({**BIG, "reward_mode": "team"}, 200)],
    ids=["hexagon", "random_3d_n30_local", "random_3d_n30_team"],
)
def test_vector_env_equals_parallel_envs_for_1000_steps_across_resets(kw, steps):
    B = 3
    venv = FormationVecEnv(B, **kw)
    envs = [parallel_env(**kw) for _ in range(B)]
    n = venv.n_agents
    vobs, _ = venv.reset(seed=11)
    pobs = [e.reset(seed=11 + b)[0] for b, e in enumerate(envs)]
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(steps):
        for b, e in enumerate(envs):
            np.testing.assert_array_equal(vobs[b], np.stack([pobs[b][a] for a in e.possible_agents]))
        actions = (rng.random((B, n)) < 0.3).astype(np.int64)
        vobs, vrew, vterm, vtrunc, info = venv.step(actions)
        for b, e in enumerate(envs):
            o, r, te, tr, _ = e.step({a: int(actions[b, i]) for i, a in enumerate(e.possible_agents)})
            np.testing.assert_array_equal(vrew[b], [r[a] for a in e.possible_agents])
            np.testing.assert_array_equal(vterm[b], [te[a] for a in e.possible_agents])
            np.testing.assert_array_equal(vtrunc[b], [tr[a] for a in e.possible_agents])
            if info["done"][b]:
                resets += 1
                np.testing.assert_array_equal(info["final_observation"][b], np.stack([o[a] for a in e.possible_agents]))
                assert info["episode_metrics"][b] == e.metrics()
                o, _ = e.reset()
            pobs[b] = o
    assert resets >= 3 * B  # the comparison crossed several resets in every copy


def test_autoreset_and_infos():
    venv = FormationVecEnv(4, formation="triangle", init="perturbed", max_cycles=5)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (4, 3, venv.layout.size) and obs.dtype == np.float32
    for _ in range(5):
        obs, rew, term, trunc, info = venv.step(np.ones((4, 3), dtype=np.int64))
    assert trunc.all() and not term.any() and info["done"].all()
    assert all(m["time"] == pytest.approx(0.05) for m in info["episode_metrics"])
    assert info["events"].tolist() == [[1] * 3] * 4  # reset already, the new episode's t = 0 event
    assert venv.layout.split(obs)["time"].max() == 0.0


@pytest.mark.parametrize(
    "actions,error,match",
    [
        (np.ones((2, 3)), TypeError, "must be integers"),
        (np.ones((3, 3), dtype=int), ValueError, r"must have shape \(2, 3\)"),
        (np.full((2, 3), 2), ValueError, "0 \\(hold\\) or 1 \\(trigger\\), got 2"),
    ],
)
def test_bad_actions(actions, error, match):
    venv = FormationVecEnv(2, formation="triangle", init="perturbed")
    venv.reset(seed=0)
    with pytest.raises(error, match=match):
        venv.step(actions)


def test_bad_construction():
    with pytest.raises(ValueError, match="num_envs must be positive"):
        FormationVecEnv(0)
    with pytest.raises(TypeError, match="unknown argument"):
        FormationVecEnv(2, dtt=0.1)
    with pytest.raises(ValueError, match="seed must be an int or 2 seeds"):
        FormationVecEnv(2).reset(seed=[1, 2, 3])


def test_render_copy_zero():
    venv = FormationVecEnv(2, formation="square", init="perturbed")
    venv.reset(seed=0)
    venv.step(np.ones((2, 4), dtype=int))
    frame = venv.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8


@pytest.mark.numerics
@pytest.mark.parametrize("B", [2, 64, 1024])
@pytest.mark.parametrize("formation", ["double_tetrahedron", "random_3d_30"])
def test_batched_arithmetic_does_not_depend_on_batch_size(B, formation):
    """The physics of copy b is bitwise the same in a batch of B as alone (numpy may pick other
    summation orders for other shapes; the engine must not let it)."""
    from formation_env.config import EnvConfig
    from formation_env.engine import FormationEngine

    kw = (
        dict(dt=0.002)
        if formation == "double_tetrahedron"
        else dict(formation=make_formation("random_3d", n=30, seed=0), init="perturbed", init_noise=0.1, dt=0.002)
    )
    one, many = FormationEngine(EnvConfig.from_kwargs(**kw), 1), FormationEngine(EnvConfig.from_kwargs(**kw), B)
    one.seed(0, 5)
    many.seed(B - 1, 5)
    one.reset([0])
    many.reset(np.arange(B))
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.integers(0, 2, (B, one.n))
        r1, *_ = one.step(a[-1:])
        rB, *_ = many.step(a)
        np.testing.assert_array_equal(one.held[0], many.held[B - 1])
        np.testing.assert_array_equal(one.positions[0], many.positions[B - 1])
        np.testing.assert_array_equal(r1[0], rB[B - 1])
        np.testing.assert_array_equal(one.observe()[0], many.observe()[B - 1])
