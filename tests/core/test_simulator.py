"""The exact event-driven simulator: cross-checks, laws, guards, bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env.core import (
    ZenoError,
    local_gradients,
    make_formation,
    potential,
    random_rotations,
    simulate,
)
from formation_env.core.simulator.single import segment_polynomials

scipy_reference = pytest.importorskip("experiments.paper.scipy_reference")


def _hexagon_start():
    f = make_formation("hexagon")
    return f, f.perturbed_positions(np.random.default_rng(3), 0.15)


CROSS = [
    ("double_tetrahedron", "centralized", None),
    ("double_tetrahedron", "distributed", None),
    ("double_tetrahedron", "modified", None),
    ("hexagon", "distributed", "perturbed"),
    ("hexagon", "centralized", "perturbed"),
]


@pytest.mark.numerics
@pytest.mark.parametrize("name,trigger,init", CROSS)
def test_matches_independent_solve_ivp(name, trigger, init):
    f, p0 = _hexagon_start() if init else (make_formation(name), None)
    ours = simulate(f, trigger, 1.5, p0)
    ref, p_end = scipy_reference.simulate_scipy(f, trigger, 1.5, p0)
    assert [len(t) for t in ours.event_times] == [len(t) for t in ref]
    for a, b in zip(ours.event_times, ref):
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)
    np.testing.assert_allclose(ours.final_positions, p_end, atol=1e-6)


@pytest.mark.numerics
def test_paper_event_counts_over_three_seconds():
    counts = {
        t: sum(simulate("double_tetrahedron", t, 3.0).metrics["events_per_agent"])
        for t in ("centralized", "distributed", "modified")
    }
    assert counts["distributed"] == 234  # as solve_ivp reports (docs/model.md, the paper's scenario)
    assert counts["centralized"] % 5 == 0  # n events per firing
    assert counts["modified"] < counts["distributed"]


@pytest.mark.numerics
def test_segment_polynomials_match_direct_evaluation():
    f = make_formation("double_tetrahedron")
    rng = np.random.default_rng(0)
    p = f.initial_positions
    held = rng.standard_normal((f.n, f.dim))
    z0 = p[f.edges[:, 0]] - p[f.edges[:, 1]]
    w = held[f.edges[:, 0]] - held[f.edges[:, 1]]
    e0 = (z0**2).sum(-1) - f.distances**2
    dd, gg, _ = segment_polynomials(z0, w, e0, held, f.graph)
    for s in (0.0, 0.013, 0.4):
        g = local_gradients(p + held * s, f.graph, f.distances)
        delta = -held - g
        np.testing.assert_allclose(dd @ s ** np.arange(7), (delta**2).sum(-1), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(gg @ s ** np.arange(7), (g**2).sum(-1), rtol=1e-10, atol=1e-10)


@pytest.mark.numerics
@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    trigger=st.sampled_from(["centralized", "distributed"]),
    name=st.sampled_from(["triangle", "square", "tetrahedron", "octahedron"]),
)
def test_v_decreases_monotonically_along_the_exact_trajectory(seed, trigger, name):
    f = make_formation(name)
    p0 = f.perturbed_positions(np.random.default_rng(seed), 0.1)
    r = simulate(f, trigger, 1.0, p0)
    t = np.linspace(0, r.end_time, 400)
    v = potential(r.positions_at(t), f.graph, f.distances)
    assert np.all(np.diff(v) <= 1e-12 * v[0])
    assert v[-1] < v[0]


@pytest.mark.numerics
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), name=st.sampled_from(["square", "tetrahedron", "double_tetrahedron"]))
def test_centralized_trigger_keeps_the_centroid(seed, name):
    f = make_formation(name)
    r = simulate(f, "centralized", 1.0, f.perturbed_positions(np.random.default_rng(seed), 0.2))
    assert r.metrics["centroid_drift"] <= 1e-12 * f.scale * max(1, len(r.times) / 100)


@pytest.mark.numerics
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), trigger=st.sampled_from(["centralized", "distributed", "modified"]))
def test_event_times_invariant_to_rotation_and_translation(seed, trigger):
    f = make_formation("double_tetrahedron")
    rng = np.random.default_rng(seed)
    rot = random_rotations(rng, (), 3)
    shift = rng.normal(scale=5.0, size=3)
    a = simulate(f, trigger, 0.8)
    b = simulate(f, trigger, 0.8, f.initial_positions @ rot.T + shift)
    # Safe on any machine: one-ulp nudges of p(0) change no event set before 4.5 s (modified; never within
    # 10 s for the others), no event lies within 2 ms of 0.8 s, and the one-ulp spread of the times up to
    # 0.8 s is at most 4e-12 s, 250x below the tolerance.
    assert [len(t) for t in a.event_times] == [len(t) for t in b.event_times]
    for ta, tb in zip(a.event_times, b.event_times):
        np.testing.assert_allclose(ta, tb, atol=1e-9, rtol=0)


@pytest.mark.numerics
def test_dense_output_and_metrics():
    r = simulate("double_tetrahedron", "distributed", 1.0)
    np.testing.assert_allclose(r.positions_at(r.times), r.positions, atol=1e-12)
    mid = 0.5 * (r.times[3] + r.times[4])
    np.testing.assert_allclose(r.positions_at(mid), r.positions[3] + r.inputs[3] * (mid - r.times[3]))
    m = r.metrics
    assert set(m) == {
        "events_per_agent",
        "events_to_convergence",
        "convergence_time",
        "min_inter_event_time",
        "final_error_norm",
        "centroid_drift",
        "control_effort",
    }
    e = r.errors_at(np.array([m["convergence_time"] - 1e-6, m["convergence_time"]]))
    worst = np.abs(e) / r.formation.distances**2
    assert worst[0].max() > 1e-3 >= worst[1].max() * (1 - 1e-9)
    assert all(k <= n for k, n in zip(m["events_to_convergence"], m["events_per_agent"]))
    seg = np.diff(np.append(r.times, r.end_time))
    assert m["control_effort"] == pytest.approx(float(((r.inputs**2).sum((1, 2)) * seg).sum()))
    with pytest.raises(ValueError, match=r"times must lie in \[0, 1.0\]"):
        r.positions_at(2.0)


def test_periodic_trigger_fires_everyone_each_period():
    r = simulate("double_tetrahedron", "periodic", 0.1, period=0.01)
    assert r.metrics["events_per_agent"] == [11] * 5  # t = 0, 0.01, ..., 0.10
    np.testing.assert_allclose(np.diff(r.times), 0.01, rtol=1e-9)


def test_long_periodic_sampling_is_flagged_as_diverged():
    r = simulate("double_tetrahedron", "periodic", 3.0, period=0.05)
    assert r.status == "diverged" and "passed divergence_bound" in r.message


def test_zeno_guard_and_event_budget():
    r = simulate("double_tetrahedron", "distributed", 1.0, min_inter_event_time=0.01)
    assert r.status == "zeno" and r.message.startswith("agent ") and "at t = " in r.message
    with pytest.raises(ZenoError, match="fired twice within"):
        simulate("double_tetrahedron", "distributed", 1.0, min_inter_event_time=0.01, on_zeno="raise")
    r = simulate("double_tetrahedron", "distributed", 3.0, max_events=50)
    assert r.status == "event_budget" and sum(r.metrics["events_per_agent"]) <= 50


def test_no_events_are_invented_near_roundoff():
    """Long after convergence the event rate settles to a constant: no burst of roundoff events."""
    r = simulate("double_tetrahedron", "distributed", 12.0)
    assert r.status == "ok"
    t = np.concatenate(r.event_times)
    late = [np.sum((t > a) & (t <= a + 2)) for a in (4.0, 6.0, 8.0, 10.0)]
    assert max(late) <= 1.5 * min(late)
    assert r.metrics["final_error_norm"] < 1e-20


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(horizon=0), ValueError, "horizon must be positive and finite, got 0"),
        (dict(horizon=-1.0), ValueError, "horizon must be positive"),
        (dict(horizon="3"), TypeError, "horizon must be a number of seconds"),
        (dict(p0=np.zeros((4, 3))), ValueError, r"p0 must have shape \(5, 3\)"),
        (dict(p0=np.full((5, 3), np.inf)), ValueError, "p0 must be finite, got inf"),
        (dict(p0=np.zeros((5, 3))), ValueError, "neighbours 0 and 1 coincide"),
        (dict(trigger="lazy"), ValueError, "unknown trigger 'lazy'"),
        (dict(gamma=1.3), ValueError, r"gamma must lie in \(0.0, 1.0\), got 1.3"),
        (dict(trigger="modified", theta=0), ValueError, "theta must be greater than 0.0, got 0"),
        (dict(trigger="periodic", period=-0.1), ValueError, "period must be greater than 0.0, got -0.1"),
        (dict(on_zeno="ignore"), ValueError, "on_zeno must be 'flag' or 'raise'"),
        (dict(horizon=np.nan), ValueError, "horizon must be positive and finite, got nan"),
        (dict(horizon=np.inf), ValueError, "horizon must be positive and finite, got inf"),
        (dict(horizon=True), TypeError, "horizon must be a number of seconds, got True"),
        (dict(horizon=10**400), ValueError, "horizon must be positive and finite, got 400-digit int 10000000"),
        (dict(gamma="0.5"), TypeError, "gamma must be a number or an array of numbers, got '0.5'"),
        (dict(gamma=True), TypeError, "gamma must be a number"),
        (dict(trigger="threshold", c=-1.0), ValueError, "c must be greater than 0.0, got -1.0"),
        (dict(max_events=0), ValueError, r"max_events must be at least n = 5 .*got 0"),
        (dict(max_events=-1), ValueError, "max_events must be at least n = 5"),
        (dict(max_events=4), ValueError, "max_events must be at least n = 5"),
        (dict(max_events=2.5), TypeError, r"max_events must be an int .*got 2.5"),
        (dict(max_events=True), TypeError, "max_events must be an int .*got True"),
        (dict(max_events="10"), TypeError, "max_events must be an int .*got '10'"),
        (dict(max_events=1e6), TypeError, "max_events must be an int"),
        (dict(convergence_tol="1e-3"), TypeError, "convergence_tol must be a number"),
        (dict(convergence_tol=np.nan), ValueError, "convergence_tol must be > 0, finite, got nan"),
        (dict(convergence_tol=0.0), ValueError, "convergence_tol must be > 0"),
        (dict(min_inter_event_time=-1e-9), ValueError, "min_inter_event_time must be >= 0"),
        (dict(min_inter_event_time=np.inf), ValueError, "min_inter_event_time must be >= 0, finite, got inf"),
        (dict(min_inter_event_time=True), TypeError, "min_inter_event_time must be a number"),
        (dict(divergence_bound=np.nan), ValueError, "divergence_bound must be > 0, finite, got nan"),
        (dict(divergence_bound="big"), TypeError, "divergence_bound must be a number"),
        (dict(on_zeno=1), ValueError, "on_zeno must be 'flag' or 'raise', got 1"),
    ],
)
def test_bad_input(kwargs, error, match):
    kwargs = {"horizon": 1.0, **kwargs}
    with pytest.raises(error, match=match):
        simulate("double_tetrahedron", **kwargs)


def test_formation_without_initial_positions_needs_p0():
    with pytest.raises(ValueError, match="has no initial_positions; pass p0"):
        simulate("hexagon", "distributed", 1.0)


@pytest.mark.parametrize("rotated", [False, True])
@pytest.mark.parametrize("trigger", ["distributed", "modified"])
def test_simultaneous_events_of_symmetric_agents(trigger, rotated):
    """A symmetric start makes every agent's event function identical: they must fire together,
    also when a rotation makes their roundoff differ."""
    f = make_formation("triangle")
    rot = random_rotations(np.random.default_rng(1), (), 2) if rotated else np.eye(2)
    r = simulate(f, trigger, 2.0, (f.target_positions * 1.3) @ rot.T + 0.7)
    counts = r.metrics["events_per_agent"]
    assert len(set(counts)) == 1 and counts[0] > 5
    for t in r.event_times[1:]:
        np.testing.assert_allclose(t, r.event_times[0], rtol=0, atol=1e-12)
    assert r.fired[1:].all()  # every instant fired every agent


def test_huge_max_events_is_only_a_budget():
    r = simulate("double_tetrahedron", "distributed", 0.5, max_events=10**30)
    assert r.status == "ok"


def test_a_ready_made_rule_refuses_extra_parameters():
    from formation_env.core import distributed

    with pytest.raises(TypeError, match=r"trigger parameters \['gamma'\] given with a ready-made rule"):
        simulate("double_tetrahedron", distributed(), 1.0, gamma=0.5)


@pytest.mark.numerics
def test_solve_ivp_agrees_on_a_long_run_while_both_are_meaningful():
    """The 100 s exact run, cut where its errors reach 1e-6 of d_k^2 (solve_ivp reads them from
    positions, so below roundoff it would see noise), has the reference's events there."""
    r = simulate("double_tetrahedron", "distributed", 100.0)
    rel = np.abs(r.errors) / r.formation.distances**2
    k = int(np.argmax(rel.max(axis=1) < 1e-6))
    # Cut halfway between two events, not at one: the reference finds each event to ~1e-9 s, and an event
    # exactly at the cut was in one run and out of the other under some BLAS kernels (36 against 35 events).
    cut = float(0.5 * (r.times[k - 1] + r.times[k]))
    ref, _ = scipy_reference.simulate_scipy("double_tetrahedron", "distributed", cut)
    ours = [t[t <= cut] for t in r.event_times]
    assert [len(t) for t in ours] == [len(t) for t in ref]
    for a, b in zip(ours, ref):
        np.testing.assert_allclose(a, b, atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(horizon=np.nan), ValueError, "horizon must be > 0, finite, got nan"),
        (dict(max_step=0.0), ValueError, "max_step must be > 0"),
        (dict(rtol="1e-12"), TypeError, "rtol must be a number"),
        (dict(atol=-1.0), ValueError, "atol must be > 0"),
        (dict(max_events=2.5), TypeError, "max_events must be an int"),
        (dict(gamma="0.8"), TypeError, "gamma must be a number"),
        (dict(p0=np.zeros((4, 3))), ValueError, r"p0 must have shape \(5, 3\)"),
    ],
)
def test_scipy_reference_bad_input(kwargs, error, match):
    with pytest.raises(error, match=match):
        scipy_reference.simulate_scipy("double_tetrahedron", **kwargs)


def test_scipy_reference_budget_is_clear():
    with pytest.raises(RuntimeError, match="event budget of max_events=20 spent"):
        scipy_reference.simulate_scipy("double_tetrahedron", "distributed", 100.0, max_events=20)
