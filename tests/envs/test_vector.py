"""The batched environment: equivalence with the parallel env, autoreset, errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


# ------------------------------------------------------------- reset_copies, seed
SMALL = dict(formation="square", init="perturbed", init_noise=0.4, local_frames=True, max_cycles=40, dt=0.05)


def _parallel_obs(kw: dict, seed: int) -> np.ndarray:
    e = parallel_env(**kw)
    obs, _ = e.reset(seed=seed)
    return np.stack([obs[a] for a in e.possible_agents])


@settings(max_examples=25, deadline=None)
@given(
    mask=st.lists(st.booleans(), min_size=4, max_size=4),
    before=st.integers(0, 6),
    seed=st.one_of(st.none(), st.integers(0, 1000)),
    mode=st.sampled_from(["same_step", "next_step"]),
)
def test_reset_copies_restarts_those_copies_and_leaves_the_others_bit_for_bit(mask, before, seed, mode):
    """For any mask, any step of the episode: the other copies go on exactly as an untouched twin's; a copy
    reset with seed s starts what ``parallel_env(...).reset(seed=s + b)`` starts."""
    B = 4
    venv, twin = FormationVecEnv(B, autoreset=mode, **SMALL), FormationVecEnv(B, autoreset=mode, **SMALL)
    venv.reset(seed=3)
    twin.reset(seed=3)
    rng = np.random.default_rng(before)
    for _ in range(before):
        a = rng.integers(0, 2, (B, venv.n_agents))
        venv.step(a)
        twin.step(a)
    m = np.array(mask)
    new = venv.reset_copies(m, seed=seed)
    assert new.shape == (m.sum(), venv.n_agents, venv.obs_size) and new.dtype == np.float32
    for k, b in enumerate(np.flatnonzero(m)):
        assert venv.layout.split(new[k])["time"].max() == 0.0
        if seed is not None:
            np.testing.assert_array_equal(new[k], _parallel_obs(SMALL, seed + int(b)))
    keep = ~m
    for _ in range(8):
        a = rng.integers(0, 2, (B, venv.n_agents))
        o, r, te, tr, info = venv.step(a)
        to, tr_, tte, ttr, tinfo = twin.step(a)
        np.testing.assert_array_equal(o[keep], to[keep])
        np.testing.assert_array_equal(r[keep], tr_[keep])
        np.testing.assert_array_equal(venv.state()[keep], twin.state()[keep])
        np.testing.assert_array_equal(info["events"][keep], tinfo["events"][keep])


def test_reset_copies_takes_indices_in_their_order_and_a_seed_per_copy():
    venv = FormationVecEnv(3, **SMALL)
    venv.reset(seed=0)
    new = venv.reset_copies([2, 0], seed=[50, 60])
    np.testing.assert_array_equal(new[0], _parallel_obs(SMALL, 50))
    np.testing.assert_array_equal(new[1], _parallel_obs(SMALL, 60))
    assert venv.reset_copies([]).shape == (0, venv.n_agents, venv.obs_size)


def test_reset_copies_without_a_seed_draws_what_an_autoreset_draws():
    """Unseeded, a copy restarts from its own generator: the start an autoreset at that point would give."""
    kw = {**SMALL, "max_cycles": 3}
    venv, ref = FormationVecEnv(2, autoreset="next_step", **kw), FormationVecEnv(2, **kw)
    venv.reset(seed=9)
    ref.reset(seed=9)
    for _ in range(3):
        a = np.ones((2, venv.n_agents), dtype=np.int64)
        venv.step(a)
        ref_obs, *_ = ref.step(a)  # (same_step: the ended copies restart here)
    new = venv.reset_copies(np.array([True, True]))
    np.testing.assert_array_equal(new, ref_obs)
    # The pending next_step reset was done by reset_copies: the next step is an ordinary one.
    _, rew, *_, info = venv.step(np.ones((2, venv.n_agents), dtype=np.int64))
    assert not info["autoreset"].any() and (rew != 0).all()


def test_seed_then_reset_is_reset_with_the_seed():
    a, b = FormationVecEnv(3, **SMALL), FormationVecEnv(3, **SMALL)
    a.seed(21)
    oa, _ = a.reset()
    ob, _ = b.reset(seed=21)
    np.testing.assert_array_equal(oa, ob)


@pytest.mark.parametrize(
    "copies,seed,error,match",
    [
        ([3], None, ValueError, "copy index 3 out of range"),
        ([-1], None, ValueError, "copy index -1 out of range"),
        ([0, 0], None, ValueError, "distinct"),
        (np.array([True, False]), None, ValueError, "mask of copies must have 3"),
        ([[0]], None, ValueError, "one-dimensional"),
        (1, None, TypeError, "boolean mask of 3 or a sequence"),
        ([0.5], None, TypeError, "integer indices"),
        ([0, 1], [1], ValueError, "2 seeds"),
        ([0], "s", TypeError, "seed must be"),
        ([0], -1, ValueError, "non-negative"),
    ],
)
def test_reset_copies_refuses_bad_copies_and_seeds(copies, seed, error, match):
    venv = FormationVecEnv(3, **SMALL)
    venv.reset(seed=0)
    with pytest.raises(error, match=match):
        venv.reset_copies(copies, seed=seed)


def test_a_refused_seed_changes_nothing():
    venv, twin = FormationVecEnv(3, **SMALL), FormationVecEnv(3, **SMALL)
    venv.reset(seed=0)
    twin.reset(seed=0)
    with pytest.raises(ValueError, match="non-negative"):
        venv.reset_copies([0, 1], seed=[5, -5])
    np.testing.assert_array_equal(venv.reset_copies([0, 1]), twin.reset_copies([0, 1]))


@pytest.mark.parametrize(
    "bad,error",
    [([1, -1, 2], ValueError), ([1, 2, "x"], TypeError), ([1, 2.5, 3], TypeError), ([1, True, 2], TypeError)],
)
@pytest.mark.parametrize("how", ["seed", "reset"])
def test_seed_and_reset_check_every_seed_before_using_any(bad, error, how):
    """A refused seed sequence reseeds no copy: the next starts are an untouched twin's."""
    venv, twin = FormationVecEnv(3, **SMALL), FormationVecEnv(3, **SMALL)
    venv.reset(seed=0)
    twin.reset(seed=0)
    with pytest.raises(error, match=r"seed must be None or a non-negative integer, got"):
        venv.seed(bad) if how == "seed" else venv.reset(seed=bad)
    np.testing.assert_array_equal(venv.reset()[0], twin.reset()[0])
