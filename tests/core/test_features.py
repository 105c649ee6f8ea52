"""The invariant observation: frame-invariant, scale-free, finite, the same size everywhere."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import parallel_env
from formation_env.core import FEATURE_RANGES, INVARIANT_FEATURES, invariant_features, random_rotations
from formation_env.vector import FormationVecEnv


def _random_row(rng, D=4, d=3):
    offsets = rng.normal(size=(D, d))
    mask = (np.arange(D) < rng.integers(1, D + 1)).astype(float)
    desired = rng.uniform(0.5, 2.0, size=D)
    errors = ((offsets**2).sum(-1) - desired**2) * mask
    held = rng.normal(size=d)
    since = rng.uniform(0, 1)
    return offsets * mask[:, None], errors, mask, desired, held, since


@pytest.mark.numerics
@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), log_scale=st.floats(-2, 2), reflect=st.booleans(), dim=st.sampled_from([2, 3]))
def test_features_invariant_to_frame_and_scale(seed, log_scale, reflect, dim):
    """Rotating or reflecting the frame, and scaling lengths by s with time by 1/s^2, changes no feature."""
    rng = np.random.default_rng(seed)
    offsets, errors, mask, desired, held, since = _random_row(rng, d=dim)
    base = invariant_features(offsets, errors, mask, desired, held, since)
    R = random_rotations(rng, (), dim)
    if reflect:
        R = R @ np.diag([-1.0] + [1.0] * (dim - 1))
    s = 10.0**log_scale
    # (a translation of the world never reaches the features: they see offsets only)
    moved = invariant_features(offsets @ R.T * s, errors * s**2, mask, desired * s, held @ R.T * s**3, since / s**2)
    np.testing.assert_allclose(moved, base, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), zero=st.sampled_from(["none", "held", "gradient", "both", "time"]))
def test_features_finite_and_within_their_ranges(seed, zero):
    rng = np.random.default_rng(seed)
    offsets, errors, mask, desired, held, since = _random_row(rng)
    if zero in ("held", "both"):
        held = np.zeros_like(held)
    if zero in ("gradient", "both"):
        errors = np.zeros_like(errors)  # at the target shape: g = 0
    if zero == "time":
        since = 1e9
    f = invariant_features(offsets, errors, mask, desired, held, since)
    lo = np.array([r[0] for r in FEATURE_RANGES.values()])
    hi = np.array([r[1] for r in FEATURE_RANGES.values()])
    assert f.shape == (len(INVARIANT_FEATURES),) and np.all(np.isfinite(f))
    assert np.all(f >= lo) and np.all(f <= hi)


def test_features_mean_what_they_say():
    """A fresh input (u = -g) is a perfect descent direction with no staleness."""
    rng = np.random.default_rng(0)
    offsets, errors, mask, desired, _, _ = _random_row(rng)
    g = -(errors * mask) @ offsets
    fresh = dict(zip(INVARIANT_FEATURES, invariant_features(offsets, errors, mask, desired, -g, 0.0)))
    assert fresh["descent_cosine"] == pytest.approx(1.0)
    assert fresh["log_staleness_ratio"] == FEATURE_RANGES["log_staleness_ratio"][0]
    assert fresh["log_input_ratio"] == pytest.approx(0.0, abs=1e-12)
    assert fresh["staleness_cosine"] == 0.0 and fresh["scaled_time_since_event"] == 0.0
    reverse = dict(zip(INVARIANT_FEATURES, invariant_features(offsets, errors, mask, desired, g, 0.5)))
    assert reverse["descent_cosine"] == pytest.approx(-1.0)
    assert reverse["log_staleness_ratio"] == pytest.approx(np.log10(2.0))  # delta = -2 g
    scale_sq = (desired[mask > 0] ** 2).mean()
    assert reverse["scaled_time_since_event"] == pytest.approx(0.5 * scale_sq)


@pytest.mark.parametrize("formation", ["triangle", "hexagon", "double_tetrahedron", "icosahedron"])
def test_env_features_do_not_depend_on_the_agents_frames(formation):
    """From the env's own float32 rows: random local frames and world frames give the same features."""
    kw = dict(formation=formation, init="perturbed", observation="invariant")
    world, local = FormationVecEnv(4, **kw), FormationVecEnv(4, local_frames=True, **kw)
    a, _ = world.reset(seed=9)
    b, _ = local.reset(seed=9)
    assert not np.allclose(local._engine.frames, np.eye(local.formation.dim))  # the frames really are rotated
    for _ in range(60):
        np.testing.assert_allclose(a, b, atol=2e-3)  # float32 roundoff in rotated offsets only
        act = (a[..., 0] < 0.7).astype(np.int64)  # fire when the input stops descending well
        a, *_ = world.step(act)
        b, *_ = local.step(act)


def test_features_of_non_finite_measurements_are_finite_and_never_look_converged():
    rng = np.random.default_rng(1)
    offsets, errors, mask, desired, held, since = _random_row(rng)
    for bad in (np.nan, np.inf, 3e38):
        f = dict(zip(INVARIANT_FEATURES, invariant_features(offsets, errors + bad, mask, desired, held * bad, since)))
        assert all(np.isfinite(v) for v in f.values())
        assert f["log_local_error"] == FEATURE_RANGES["log_local_error"][1]  # worst, not "converged"


@pytest.mark.parametrize("formation", ["triangle", "hexagon", "double_tetrahedron", "random_3d:12:1"])
def test_invariant_observation_is_the_features_of_the_raw_one(formation):
    """observation="invariant" is layout.invariant of the raw row, one size for every formation."""
    kw = dict(formation=formation, init="perturbed", local_frames=True)
    raw, inv = FormationVecEnv(3, **kw), FormationVecEnv(3, observation="invariant", **kw)
    assert inv.observation_space.shape == (len(INVARIANT_FEATURES),)
    o_raw, _ = raw.reset(seed=5)
    o_inv, _ = inv.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(40):
        np.testing.assert_array_equal(o_inv, raw.layout.invariant(o_raw).astype(np.float32))
        assert inv.observation_space.contains(o_inv[0, 0])
        a = rng.integers(0, 2, size=(3, raw.n_agents))
        o_raw, r1, *_ = raw.step(a)
        o_inv, r2, *_ = inv.step(a)
        np.testing.assert_array_equal(r1, r2)  # the observation form changes nothing else


def test_invariant_parallel_env_passes_pettingzoo_api_test():
    from pettingzoo.test import parallel_api_test

    env = parallel_env(observation="invariant", init="perturbed")
    parallel_api_test(env, num_cycles=50)
    with pytest.raises(ValueError, match="unknown observation 'features'"):
        parallel_env(observation="features")
