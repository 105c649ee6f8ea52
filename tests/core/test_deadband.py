"""The noise-aware rules: the deadband (the paper's distributed rule plus an offset) and the margin rule with an
offset, and the offset's rule ``eps = kappa x noise_floor`` (docs/noise.md)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import simulate
from formation_env.core import gradient_from_offsets, make_formation, make_trigger, neighbour_offsets
from formation_env.core.events import (
    DEADBAND_KAPPA,
    FALSE_FIRE_TARGET,
    deadband,
    deadband_eps,
    margin,
    noise_floor,
)

vectors = st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3).map(np.array)


def test_with_no_offset_the_deadband_is_the_papers_rule_in_the_exact_simulator():
    f = make_formation("double_tetrahedron")
    paper = simulate(f, "distributed", 3.0)
    for rule in ("deadband", deadband(0.8, 0.6, 0.0), deadband(eps=np.zeros(f.n))):
        r = simulate(f, rule, 3.0)
        np.testing.assert_array_equal(r.times, paper.times)
        np.testing.assert_array_equal(r.fired, paper.fired)
        np.testing.assert_array_equal(r.positions, paper.positions)
    assert not make_trigger("deadband").has_decay


def test_with_no_offset_the_offset_margin_is_the_margin_rule_in_the_exact_simulator():
    plain, offset = simulate("double_tetrahedron", "margin", 2.0), simulate("double_tetrahedron", margin(eps=0.0), 2.0)
    np.testing.assert_array_equal(plain.times, offset.times)
    np.testing.assert_array_equal(plain.fired, offset.fired)


@pytest.mark.numerics
@pytest.mark.parametrize("rule", [deadband(eps=0.05), margin(eps=0.05), deadband(eps=[0.0, 0.01, 0.1, 1.0, 0.02])])
def test_the_exact_simulator_finds_the_offset_rules_events(rule):
    """Between the exact simulator's events every agent's ``f < 0`` (dense times, held inputs), and at each event
    the agents that fire have ``f`` at zero (the offset is the decay term with theta = 0, a constant)."""
    from formation_env.core.geometry import edge_vectors, gradient_from_edge_errors

    f = make_formation("double_tetrahedron")
    r = simulate(f, rule, 3.0)
    assert r.status == "ok", r.message
    fired_later = r.fired[1:].sum()
    assert fired_later > 10
    ts = np.linspace(0.0, r.end_time, 3001)
    k = np.searchsorted(r.times, ts, side="right") - 1
    for t, kk in zip(ts, k):
        g = gradient_from_edge_errors(edge_vectors(r.positions_at(t), f.graph), r.errors_at(t), f.graph)
        u = r.inputs[kk]
        delta = -u - g
        dsq, gsq, usq = (np.sum(x * x, -1) for x in (delta, g, u))
        value = rule.value(dsq, gsq, t, input_sq=usq)
        scale = dsq + np.abs(rule.c) * gsq + usq + np.broadcast_to(rule.b, (f.n,))
        assert np.all(value <= 1e-7 * scale), (t, value)
    for kk in range(1, len(r.times)):  # at an event, the agents that fire are at their threshold
        t = r.times[kk]
        g = gradient_from_edge_errors(edge_vectors(r.positions[kk], f.graph), r.errors[kk], f.graph)
        u = r.inputs[kk - 1]
        delta = -u - g
        dsq, gsq, usq = (np.sum(x * x, -1) for x in (delta, g, u))
        value = rule.value(dsq, gsq, t, input_sq=usq)
        scale = dsq + np.abs(rule.c) * gsq + usq + np.broadcast_to(rule.b, (f.n,))
        fired = r.fired[kk]
        np.testing.assert_allclose(value[fired], 0.0, atol=1e-7 * scale[fired].max())


@settings(max_examples=400, deadline=None)
@given(
    delta=vectors,
    g=vectors,
    gamma=st.floats(0.05, 0.95),
    a=st.floats(0.05, 0.95),
    eps=st.floats(0.0, 100.0),
    t=st.floats(0.0, 100.0),
)
def test_the_deadband_never_fires_where_the_papers_rule_holds(delta, g, gamma, a, eps, t):
    """Its threshold ``c |g|^2 + eps`` is never below the paper's ``c |g|^2``: in the same state, a deadband event
    implies a paper's event (and with eps = 0 the two are the same decision)."""
    paper = make_trigger("distributed", gamma=gamma, a=a).fires(delta[None], g[None], t)[0]
    dead = deadband(gamma, a, eps).fires(delta[None], g[None], t)[0]
    assert not dead or paper
    assert deadband(gamma, a, 0.0).fires(delta[None], g[None], t)[0] == paper


@settings(max_examples=300, deadline=None)
@given(g=vectors, u=vectors, sigma=st.floats(0.01, 0.99), eps=st.floats(0.0, 50.0))
def test_the_offset_margin_is_its_inequality(g, u, sigma, eps):
    """``|delta|^2 - (1 - 2 sigma)|g|^2 - |u|^2 >= eps`` is ``-g . u <= sigma |g|^2 - eps / 2`` (away from the
    boundary, where the two sides are within roundoff)."""
    delta = -u - g
    lhs, rhs = -g @ u, sigma * (g @ g) - eps / 2
    if abs(lhs - rhs) <= 1e-9 * ((g @ g) + (u @ u) + eps) or not delta.any():
        return
    assert margin(sigma, eps).fires(delta[None], g[None], 0.0)[0] == (lhs <= rhs)


def test_per_agent_offsets_broadcast_like_the_other_parameters():
    rule = deadband(eps=[0.0, 1.0, 2.0])
    delta, g = np.zeros((4, 3, 2)), np.zeros((4, 3, 2))
    delta[..., 0] = 1.2  # (|delta|^2 = 1.44: above the first two offsets, below the third)
    np.testing.assert_array_equal(rule.fires(delta, g, 0.0), np.broadcast_to([True, True, False], (4, 3)))
    with pytest.raises(ValueError, match="eps has 3 entries, the formation has 5"):
        simulate("double_tetrahedron", rule, 1.0)


@pytest.mark.parametrize(
    "eps, error, match",
    [
        (-1e-3, ValueError, "eps must be a finite offset >= 0"),
        (math.nan, ValueError, "eps must be a finite offset >= 0"),
        (math.inf, ValueError, "eps must be a finite offset >= 0"),
        ([0.1, -0.2], ValueError, "got -0.2"),
        ([[0.1]], ValueError, "eps must be a scalar or a per-agent vector"),
        ("0.1", TypeError, "eps must be a number"),
        (True, TypeError, "eps must be a number"),
    ],
)
def test_a_bad_offset_is_refused_by_name(eps, error, match):
    for build in (deadband, margin):
        with pytest.raises(error, match=match):
            build(eps=eps)
    with pytest.raises(error, match=match):
        make_trigger("deadband", eps=eps)


def test_the_noise_floor_is_the_formula_and_scales_with_the_variance():
    f = make_formation("double_tetrahedron")  # (edges of length 2; agents 0-2 have 4 neighbours, 3-4 have 3)
    np.testing.assert_allclose(noise_floor(f, 0.1), 8 * 0.01 * 16 * np.array([4, 4, 4, 3, 3]), rtol=1e-14)
    np.testing.assert_array_equal(noise_floor(f, 0.0), np.zeros(f.n))
    np.testing.assert_allclose(noise_floor(f, 0.3), 9 * noise_floor(f, 0.1), rtol=1e-14)
    np.testing.assert_allclose(deadband_eps(f, 0.1, 2.0), 2 * noise_floor(f, 0.1), rtol=1e-14)
    assert DEADBAND_KAPPA == pytest.approx(10.83, abs=1e-9)
    with pytest.raises(ValueError, match="std"):
        noise_floor(f, -1.0)
    with pytest.raises(ValueError, match="kappa"):
        deadband_eps(f, 0.1, -1.0)


def _noisy_target_gradients(f, std: float, samples: int, rng: np.random.Generator) -> np.ndarray:
    """``(samples, n, d)``: every agent's gradient from independent noisy measurements of the target's offsets,
    computed by the core as the environment computes it (noise per neighbour slot, none on padding)."""
    p = f.perturbed_positions(np.random.default_rng(0), 0.0)  # (the target shape)
    offsets = neighbour_offsets(p, f.graph)  # (n, D, d)
    noise = rng.standard_normal((samples, *offsets.shape)) * std * f.graph.mask[..., None]
    desired = np.asarray(f.distances)[f.graph.neighbour_edges]
    return gradient_from_offsets(offsets + noise, desired, f.graph.mask)


@pytest.mark.parametrize("shape", ["double_tetrahedron", "triangle", "octahedron"])
def test_the_staleness_at_the_target_has_the_floor_as_its_mean(shape):
    """``delta_i = g_i(t_h) - g_i(t)`` from two independent noisy measurements at the target: its mean square is
    ``noise_floor`` (the linearisation drops terms of relative size std^2 / d^2)."""
    f = make_formation(shape)
    std = 1e-3 * f.scale
    g = _noisy_target_gradients(f, std, 40_000, np.random.default_rng(7))
    delta = g[0::2] - g[1::2]
    got = np.mean(np.sum(delta**2, -1), axis=0)  # (n,)
    np.testing.assert_allclose(got, noise_floor(f, std), rtol=0.05)  # (20,000 pairs: ~1-2% standard error)


def test_the_false_fire_rate_at_the_target_is_below_what_the_offset_aims_at():
    """At the default kappa a false fire at the target is at most :data:`FALSE_FIRE_TARGET` (1e-3) per agent and
    step, whatever the formation's directions (P(chi^2_1 >= kappa)); at smaller kappa the bound P(chi^2_1 >= kappa)
    still holds, with the deadband's own c |g|^2 lowering the rate further. Seeded, 200,000 agent-samples."""
    from scipy.stats import chi2

    f = make_formation("double_tetrahedron")
    std = 1e-3 * f.scale
    g = _noisy_target_gradients(f, std, 80_000, np.random.default_rng(11))
    held, now = g[0::2], g[1::2]  # (u = -held: delta = -u - g = held - now)
    assert chi2.sf(DEADBAND_KAPPA, 1) == pytest.approx(FALSE_FIRE_TARGET, rel=0.01)
    for kappa in (3.0, DEADBAND_KAPPA):
        rule = deadband(eps=deadband_eps(f, std, kappa))
        rate = rule.fires(held - now, now, 0.0).mean()
        bound = chi2.sf(kappa, 1)
        assert rate <= bound  # (1e-3 at the default: 200 expected samples at the bound, measured ~20)
        # The margin rule's f is at most |delta|^2, so the same offset bounds it too.
        assert margin(eps=deadband_eps(f, std, kappa)).fires(held - now, now, 0.0).mean() <= bound
    # Without the offset the paper's rule fires on most of these samples (its threshold vanishes at the target).
    assert make_trigger("distributed").fires(held - now, now, 0.0).mean() > 0.8


def test_the_environment_at_the_target_fires_at_the_rate_of_the_core_model():
    """The sampled environment started on the target under sensing noise, one step after everyone's t = 0 event:
    the fraction of agents the deadband fires is the core model's (two independent noisy measurements of the
    target) within a generous statistical margin, at a kappa where that rate is large enough to measure, and
    under the stated bound at the default kappa."""
    from baselines.policies import DeadbandTrigger
    from formation_env.vector import FormationVecEnv

    f = make_formation("double_tetrahedron")
    std = 1e-3 * f.scale
    copies = 2000
    env = FormationVecEnv(
        copies, formation=f, init="perturbed", init_noise=0.0, sensing_noise=std, local_frames=True, max_cycles=10
    )
    g = _noisy_target_gradients(f, std, 40_000, np.random.default_rng(3))
    for kappa, expected_max in ((1.0, None), (DEADBAND_KAPPA, FALSE_FIRE_TARGET)):
        policy = DeadbandTrigger(kappa=kappa).bind(env)
        obs, _ = env.reset(seed=list(range(100, 100 + copies)))
        assert not policy.act(obs).any()  # (the held input is this very measurement's: no staleness)
        obs, *_ = env.step(np.zeros((copies, f.n), dtype=np.int64))
        rate = policy.act(obs).mean()
        model = policy.rule.fires(g[0::2] - g[1::2], g[1::2], 0.0).mean()
        if expected_max is None:
            se = math.sqrt(model * (1 - model) / (copies * f.n))
            assert abs(rate - model) < 6 * se + 0.02, (rate, model)  # (the first step's drift moves it a little)
        else:
            assert rate <= expected_max
    env.close()
