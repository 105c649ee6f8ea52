"""The optional invariant features: invariant, neutral where their condition is off, meaning what they say."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env.core import random_rotations
from formation_env.core.events import noise_floor
from formation_env.core.features import (
    FEATURE_NAMES,
    INVARIANT_FEATURES,
    OPTIONAL_FEATURES,
    check_features,
    feature_bounds,
    features_of,
    invariant_features,
)
from formation_env.core.library import make_formation
from formation_env.vector import FormationVecEnv


def _row(rng, D=4, d=3):
    offsets = rng.normal(size=(D, d))
    mask = (np.arange(D) < rng.integers(1, D + 1)).astype(float)
    desired = rng.uniform(0.5, 2.0, size=D)
    errors = ((offsets**2).sum(-1) - desired**2) * mask
    return offsets * mask[:, None], errors, mask, desired, rng.normal(size=d), rng.uniform(0, 1)


@pytest.mark.numerics
@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), log_scale=st.floats(-2, 2), reflect=st.booleans(), dim=st.sampled_from([2, 3]))
def test_optional_features_are_invariant_to_frame_and_scale(seed, log_scale, reflect, dim):
    """Rotating or reflecting the frame, and lengths times s with time times 1/s^2 and the noise std times s
    (inputs, like g, times s^3), changes no feature."""
    rng = np.random.default_rng(seed)
    offsets, errors, mask, desired, held, since = _row(rng, d=dim)
    applied, flight, ok = rng.normal(size=dim), rng.integers(0, 6), rng.integers(0, 2)
    std = 10.0 ** rng.uniform(-4, -1)
    R = random_rotations(rng, (), dim)
    if reflect:
        R = R @ np.diag([-1.0] + [1.0] * (dim - 1))
    s = 10.0**log_scale

    def feats(o, e, de, h, a, t, sigma):
        return features_of(
            OPTIONAL_FEATURES,
            o,
            e,
            mask,
            de,
            h,
            t,
            noise_std=sigma,
            applied=a,
            in_flight=flight,
            delay=5,
            trigger_ok=ok,
        )

    base = feats(offsets, errors, desired, held, applied, since, std)
    moved = feats(
        offsets @ R.T * s, errors * s**2, desired * s, held @ R.T * s**3, applied @ R.T * s**3, since / s**2, std * s
    )
    np.testing.assert_allclose(moved, base, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), zero=st.sampled_from(["none", "held", "gradient", "applied"]))
def test_every_feature_is_finite_and_within_its_range(seed, zero):
    rng = np.random.default_rng(seed)
    offsets, errors, mask, desired, held, since = _row(rng)
    applied = rng.normal(size=3)
    if zero == "held":
        held = np.zeros_like(held)
    if zero == "gradient":
        errors = np.zeros_like(errors)
    if zero == "applied":
        applied = np.zeros_like(applied)
    f = features_of(
        FEATURE_NAMES,
        offsets,
        errors,
        mask,
        desired,
        held,
        since,
        noise_std=1e-3,
        applied=applied,
        in_flight=2,
        delay=4,
        trigger_ok=0,
    )
    low, high = feature_bounds(FEATURE_NAMES)
    assert f.shape == (len(FEATURE_NAMES),) and np.all(np.isfinite(f)) and np.all((f >= low) & (f <= high))


def test_the_six_are_invariant_features_in_any_order():
    rng = np.random.default_rng(0)
    args = _row(rng)
    six = invariant_features(*args)
    order = tuple(reversed(INVARIANT_FEATURES))
    np.testing.assert_array_equal(features_of(order, *args), six[..., ::-1])


def test_neutral_values_where_the_condition_is_off():
    """Without noise the floor ratios sit at their high clip; without delay the applied input is the held one
    and nothing is in flight; without dropout every trigger went through."""
    rng = np.random.default_rng(1)
    offsets, errors, mask, desired, held, since = _row(rng)
    f = dict(zip(FEATURE_NAMES, features_of(FEATURE_NAMES, offsets, errors, mask, desired, held, since)))
    assert f["log_staleness_over_floor"] == 3.0 and f["log_error_over_floor"] == 4.0
    assert f["applied_descent_cosine"] == f["descent_cosine"] and f["in_flight_fraction"] == 0.0
    assert f["last_trigger_ok"] == 1.0
    with pytest.raises(ValueError, match="a delay of 3 steps needs the applied input"):
        features_of(["in_flight_fraction"], offsets, errors, mask, desired, held, since, delay=3)


@pytest.mark.parametrize("formation", ["hexagon", "double_tetrahedron"])
def test_the_floors_are_what_noise_alone_gives_at_the_target(formation):
    """At the target under sensing noise, ``|delta_i|^2`` has mean the core's noise_floor, and the measured local
    error's mean square is ``r0_i^2``: both features average to about 0 in their squares' scale."""
    std = 1e-4
    env = FormationVecEnv(
        1024,
        formation=formation,
        init="perturbed",
        dt=1e-5,  # (one step's motion, driven by the noisy inputs, then moves g far less than the noise)
        sensing_noise=std,
        max_cycles=5,
        observation="invariant",
        features=("log_staleness_over_floor", "log_error_over_floor"),
    )
    f = make_formation(formation)
    targets = np.asarray(f.target_positions)
    env.reset(seed=0)
    env._engine.positions[:] = targets
    env._engine._refresh()
    env._engine._measure()
    env._engine._u[...] = -env._engine._law_gradients()  # (every agent just fired at the target)
    obs, *_ = env.step(np.zeros((1024, f.n), np.int64))
    ratio_sq = 10.0 ** obs[..., 0].astype(np.float64)  # |delta|^2 / floor
    error_sq = 10.0 ** (2 * obs[..., 1].astype(np.float64))  # (r / r0)^2
    np.testing.assert_allclose(ratio_sq.mean(axis=0), 1.0, rtol=0.12)
    np.testing.assert_allclose(error_sq.mean(axis=0), 1.0, rtol=0.12)
    # the per-row floor is the core's
    layout = env.layout
    row = env._engine._obs[0]
    parts = layout.split(row.astype(np.float64))
    floor = 8 * std**2 * (parts["mask"] * parts["desired"] ** 4).sum(axis=-1)
    np.testing.assert_allclose(floor, noise_floor(f, std), rtol=1e-6)


def test_env_features_are_the_layouts_on_the_raw_row_and_neutral_without_effects():
    kw = dict(formation="hexagon", init="perturbed", sensing_noise=1e-3, actuation_delay=3, event_dropout=0.4)
    names = ("in_flight_fraction", "descent_cosine", *OPTIONAL_FEATURES[:3], "last_trigger_ok")
    inv = FormationVecEnv(2, observation="invariant", features=names, **kw)
    raw = FormationVecEnv(2, **kw)
    assert inv.observation_space.shape == (len(names),)
    low, high = feature_bounds(names)
    np.testing.assert_array_equal(inv.observation_space.low, low.astype(np.float32))
    rng = np.random.default_rng(0)
    a, b = inv.reset(seed=2)[0], raw.reset(seed=2)[0]
    seen = set()
    for _ in range(40):
        np.testing.assert_array_equal(a, raw.layout.invariant(b, features=names).astype(np.float32))
        seen |= set(np.unique(a[..., 0]).round(4).tolist())
        act = (rng.random((2, 6)) < 0.3).astype(np.int64)
        a, b = inv.step(act)[0], raw.step(act)[0]
    assert {0.0, 1.0} <= seen and len(seen) == 4  # fractions 0, 1/3, 2/3, 1
    plain = FormationVecEnv(1, formation="hexagon", init="perturbed", observation="invariant", features=FEATURE_NAMES)
    o = dict(zip(FEATURE_NAMES, plain.reset(seed=0)[0][0, 0]))
    assert (o["log_staleness_over_floor"], o["log_error_over_floor"], o["in_flight_fraction"]) == (3.0, 4.0, 0.0)
    assert o["last_trigger_ok"] == 1.0 and o["applied_descent_cosine"] == o["descent_cosine"]


@settings(max_examples=6, deadline=None)
@given(log_scale=st.floats(-1, 1), shift=st.floats(-100, 100), seed=st.integers(0, 1000))
def test_env_features_are_scale_and_translation_free_under_every_effect(tmp_path_factory, log_scale, shift, seed):
    """The whole env, lengths and noise std times s, dt times 1/s^2, the world translated: the same features
    step for step (the noise draws are the same normals times the std)."""
    s = 10.0**log_scale
    f = make_formation("hexagon")
    p0 = np.asarray(f.target_positions) + np.random.default_rng(seed).normal(scale=0.2, size=(f.n, f.dim))
    path = tmp_path_factory.mktemp("scaled") / "hexagon.json"
    path.write_text(
        json.dumps(
            {
                "dim": 2,
                "edges": f.edges.tolist(),
                "distances": (f.distances * s).tolist(),
                "target_positions": (np.asarray(f.target_positions) * s).tolist(),
            }
        )
    )
    runs = []
    for formation, scale, move in (("hexagon", 1.0, 0.0), (str(path), s, shift)):
        env = FormationVecEnv(
            1,
            formation=formation,
            init=p0 * scale + move,
            dt=0.01 / scale**2,
            observation="invariant",
            features=FEATURE_NAMES,
            sensing_noise=1e-3 * scale,
            actuation_delay=3,
            event_dropout=0.3,
            local_frames=True,
        )
        rows = [env.reset(seed=seed)[0].copy()]
        rows += [env.step(np.full((1, f.n), int(k % 5 == 2)))[0].copy() for k in range(25)]
        runs.append(np.array(rows))
    np.testing.assert_allclose(runs[0], runs[1], atol=2e-3)


@pytest.mark.parametrize(
    "bad, error, match",
    [
        ("nope", ValueError, r"unknown \['nope'\]"),
        (("descent_cosine", "descent_cosine"), ValueError, r"repeated \['descent_cosine'\]"),
        ((), ValueError, "none given"),
        ((1, 2), TypeError, "must be names"),
        (3, TypeError, "a feature name or a sequence"),
    ],
)
def test_bad_feature_names_are_refused(bad, error, match):
    with pytest.raises(error, match=match):
        check_features(bad)
    with pytest.raises(error, match=match):
        FormationVecEnv(1, formation="triangle", observation="invariant", features=bad)


def test_features_need_invariant_observations():
    with pytest.raises(ValueError, match="needs observation='invariant'"):
        FormationVecEnv(1, formation="triangle", features=("descent_cosine",))
