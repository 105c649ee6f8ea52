"""The exact double-integrator simulator: cross-checks against solve_ivp, laws, guards, bad input."""

import json

import matplotlib.image
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import simulate
from formation_env.core import distance_errors, local_gradients, make_formation, potential, random_rotations
from formation_env.core.dynamics import damping_gain, damping_velocity_edges, default_damping
from formation_env.core.geometry import edge_vectors
from formation_env.core.simulator.double import (
    DoubleSimulationResult,
    error_coefficients,
    segment_polynomials_double,
)

scipy_reference = pytest.importorskip("experiments.paper.scipy_reference")

#: A horizon off the periodic rule's grid (an update exactly at the horizon is in or out by roundoff).
CROSS_HORIZON = 2.005


def _hexagon_start():
    f = make_formation("hexagon")
    return f, f.perturbed_positions(np.random.default_rng(3), 0.15)


def _start(name):
    if name == "hexagon":
        return _hexagon_start()
    return make_formation(name), None


def _spread_velocities(f, seed=5, mean=0.4, spread=0.3):
    """Distinct initial velocities with a non-zero mean (velocity consensus has something to do)."""
    return mean + spread * np.random.default_rng(seed).standard_normal((f.n, f.dim))


@pytest.mark.numerics
@pytest.mark.parametrize("name", ["double_tetrahedron", "hexagon"])
@pytest.mark.parametrize("mode", ["absolute", "relative"])
@pytest.mark.parametrize("trigger", ["distributed", "modified", "periodic"])
def test_matches_independent_solve_ivp(name, mode, trigger):
    f, p0 = _start(name)
    v0 = None if mode == "absolute" else _spread_velocities(f)
    ours = simulate(f, trigger, CROSS_HORIZON, p0, dynamics="double", damping_mode=mode, v0=v0)
    ref, p_end, v_end = scipy_reference.simulate_scipy(
        f, trigger, CROSS_HORIZON, p0, dynamics="double", damping_mode=mode, v0=v0
    )
    assert isinstance(ours, DoubleSimulationResult) and ours.status == "ok"
    assert [len(t) for t in ours.event_times] == [len(t) for t in ref]
    assert sum(len(t) for t in ref) > 5 * f.n  # a run with events to compare
    for a, b in zip(ours.event_times, ref):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(ours.final_positions, p_end, atol=1e-6)
    np.testing.assert_allclose(ours.final_velocities, v_end, atol=1e-6)


def test_segment_polynomials_match_direct_evaluation():
    f = make_formation("double_tetrahedron")
    rng = np.random.default_rng(0)
    p, v, u = f.initial_positions, rng.standard_normal((f.n, f.dim)), rng.standard_normal((f.n, f.dim))
    g_ = f.graph
    e0 = distance_errors(p, g_, f.distances)
    for mode in ("absolute", "relative"):
        k_v = damping_gain(f.time_unit, 1.5)
        e_coef = error_coefficients(edge_vectors(p, g_), edge_vectors(v, g_), edge_vectors(u, g_), e0)
        dd, GG = segment_polynomials_double(edge_vectors(p, g_), edge_vectors(v, g_), e_coef, v, u, g_, mode, k_v)
        assert dd.shape == GG.shape == (f.n, 13)
        for s in (0.0, 0.13, 0.7):
            ps, vs = p + v * s + 0.5 * u * s**2, v + u * s
            G = local_gradients(ps, g_, f.distances) + k_v * damping_velocity_edges(vs, g_, mode)
            delta = -u - G
            powers = s ** np.arange(13)
            np.testing.assert_allclose(dd @ powers, np.einsum("nd,nd->n", delta, delta), rtol=1e-9)
            np.testing.assert_allclose(GG @ powers, np.einsum("nd,nd->n", G, G), rtol=1e-9)
            np.testing.assert_allclose(
                e_coef @ s ** np.arange(5), distance_errors(ps, g_, f.distances), rtol=1e-9, atol=1e-12
            )


def test_dense_output_is_exact_and_continuous():
    f = make_formation("double_tetrahedron")
    r = simulate(f, "distributed", 2.0, dynamics="double", damping_mode="relative", v0=_spread_velocities(f))
    np.testing.assert_array_equal(r.positions_at(r.times), r.positions)
    np.testing.assert_array_equal(r.velocities_at(r.times), r.velocities)
    np.testing.assert_array_equal(r.errors_at(r.times), r.errors)
    # just before each event instant the previous segment's polynomials give the same state
    before = r.times[1:] * (1 - 1e-13)
    np.testing.assert_allclose(r.positions_at(before), r.positions[1:], atol=1e-9)
    np.testing.assert_allclose(r.velocities_at(before), r.velocities[1:], atol=1e-9)
    t = np.linspace(0, r.end_time, 57)
    np.testing.assert_allclose(r.errors_at(t), distance_errors(r.positions_at(t), f.graph, f.distances), atol=1e-9)
    # the velocity is the derivative of the position
    h = 1e-6
    np.testing.assert_allclose(
        (r.positions_at(t[1:-1] + h) - r.positions_at(t[1:-1] - h)) / (2 * h), r.velocities_at(t[1:-1]), atol=1e-5
    )
    with pytest.raises(ValueError, match="times must lie in"):
        r.velocities_at([3.0])
    m = r.metrics
    assert m["events_per_agent"][0] == len(r.event_times[0])
    assert m["final_speed"] > 0 and m["final_velocity_spread"] >= 0 and m["mean_velocity_drift"] >= 0
    assert r.dynamics == "double" and r.k_v == pytest.approx(damping_gain(f.time_unit, default_damping("relative")))


def _energy(r, t):
    f = r.formation
    v = r.velocities_at(t)
    return potential(r.positions_at(t), f.graph, f.distances) + 0.5 * np.einsum("tnd,tnd->t", v, v)


@pytest.mark.numerics
def test_energy_is_nonincreasing_in_the_continuous_update_limit():
    """Absolute damping, every agent updated every 1 ms: W = V + |v|^2 / 2 decreases (W' = -k_v |v|^2 in the
    limit); at a 10 ms period it visibly does not, so the bound below is not vacuous."""
    f = make_formation("double_tetrahedron")
    t = np.linspace(0, 3.0, 3001)
    fine = _energy(simulate(f, "periodic", 3.0, dynamics="double", period=1e-3), t)
    coarse = _energy(simulate(f, "periodic", 3.0, dynamics="double", period=1e-2), t)
    assert np.diff(fine).max() <= 1e-7 * fine[0]
    assert np.diff(coarse).max() > 1e-6 * coarse[0]
    assert fine[-1] < 1e-3 * fine[0]


@pytest.mark.numerics
@pytest.mark.parametrize("mode", ["absolute", "relative"])
def test_energy_rate_between_events(mode):
    """W' = -k_v v.nu - v.delta under held inputs (docs/double_integrator.md), against finite differences."""
    f = make_formation("double_tetrahedron")
    r = simulate(f, "distributed", 2.0, dynamics="double", damping_mode=mode, v0=_spread_velocities(f))
    rng = np.random.default_rng(1)
    seg = rng.integers(0, len(r.times) - 1, 40)
    t = r.times[seg] + rng.uniform(0.2, 0.8, 40) * (r.times[seg + 1] - r.times[seg])
    h = 1e-6
    rate = (_energy(r, t + h) - _energy(r, t - h)) / (2 * h)
    p, v = r.positions_at(t), r.velocities_at(t)
    nu = damping_velocity_edges(v, f.graph, mode)
    delta = -r.inputs[seg] - (local_gradients(p, f.graph, f.distances) + r.k_v * nu)
    formula = -r.k_v * np.einsum("tnd,tnd->t", v, nu) - np.einsum("tnd,tnd->t", v, delta)
    np.testing.assert_allclose(rate, formula, rtol=1e-5, atol=1e-5)


def test_relative_damping_keeps_the_mean_velocity_when_everyone_updates_together():
    f = make_formation("double_tetrahedron")
    v0 = _spread_velocities(f)
    r = simulate(f, "periodic", 4.0, dynamics="double", damping_mode="relative", v0=v0, period=0.02)
    np.testing.assert_allclose(r.inputs.sum(axis=1), 0.0, atol=1e-12)  # sum_i u_i = 0
    np.testing.assert_allclose(
        r.velocities.mean(axis=1), np.broadcast_to(v0.mean(0), (len(r.times), f.dim)), atol=1e-12
    )
    # under events the held inputs need not sum to zero: the mean velocity drifts
    d = simulate(f, "distributed", 4.0, dynamics="double", damping_mode="relative", v0=v0)
    assert d.metrics["mean_velocity_drift"] > 1e-3


@pytest.mark.numerics
@settings(max_examples=4, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    mode=st.sampled_from(["absolute", "relative"]),
    trigger=st.sampled_from(["distributed", "modified"]),
)
def test_event_times_invariant_to_rotation_and_translation(seed, mode, trigger):
    """Rotating p0 and v0 together and translating p0 (and, for relative damping, adding a common velocity
    to v0: only relative velocities enter its law) leaves every event time as it was."""
    f = make_formation("double_tetrahedron")
    rng = np.random.default_rng(seed)
    v0 = _spread_velocities(f, seed=int(rng.integers(1 << 31)))
    rot = random_rotations(rng, (), 3)
    shift = rng.normal(size=3) * 3
    boost = rng.normal(size=3) if mode == "relative" else np.zeros(3)
    a = simulate(f, trigger, 1.5, dynamics="double", damping_mode=mode, v0=v0)
    b = simulate(
        f,
        trigger,
        1.5,
        f.initial_positions @ rot.T + shift,
        dynamics="double",
        damping_mode=mode,
        v0=v0 @ rot.T + boost,
    )
    # Exact counts are safe on any machine here: one-ulp nudges of p0 left the event set alone over 6 s for
    # every mode and trigger (6 velocity seeds each), four times this horizon.
    assert [len(t) for t in a.event_times] == [len(t) for t in b.event_times]
    for x, y in zip(a.event_times, b.event_times):
        np.testing.assert_allclose(x, y, rtol=1e-7, atol=1e-12)


@pytest.mark.numerics
def test_at_rest_start_carries_over():
    f = make_formation("double_tetrahedron")
    r = simulate(f, "distributed", 5.0, f.target_positions, dynamics="double")
    assert r.status == "ok" and r.at_rest_from == 0.0 and len(r.times) == 1 and "no event" in r.message
    # relative damping with one common velocity: a rigid translation, no event, errors exactly zero
    v0 = np.tile([0.3, -0.2, 0.1], (f.n, 1))
    r = simulate(f, "modified", 5.0, f.target_positions, dynamics="double", damping_mode="relative", v0=v0)
    assert r.at_rest_from == 0.0 and len(r.times) == 1
    np.testing.assert_allclose(r.final_positions, f.target_positions + 5.0 * v0, atol=1e-12)
    assert not r.errors_at([2.5]).any()
    # absolute damping from the target with a velocity is not at rest: it moves and fires
    r = simulate(f, "distributed", 1.0, f.target_positions, dynamics="double", v0=v0)
    assert r.at_rest_from is None and len(r.times) > 1


def test_guards_zeno_budget_underflow():
    f = make_formation("double_tetrahedron")
    r = simulate(f, "distributed", 3.0, dynamics="double", min_inter_event_time=0.05)
    assert r.status == "zeno" and "fired twice within" in r.message
    r = simulate(f, "distributed", 3.0, dynamics="double", max_events=20)
    assert r.status == "event_budget" and "max_events=20" in r.message
    r = simulate(f, "periodic", 400.0, dynamics="double", period=0.1)
    assert r.status == "underflow" and "2^-400" in r.message and r.end_time < 400.0
    assert r.convergence_time is not None and r.convergence_time < 30.0
    r = simulate(f, "periodic", 20.0, dynamics="double", period=0.5)  # far too slow a sampling
    assert r.status == "diverged"


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(dynamics="triple"), ValueError, "dynamics must be one of"),
        (dict(dynamics=2), ValueError, "dynamics must be one of"),
        (dict(damping=1.0), ValueError, "damping applies only to dynamics='double'"),
        (dict(v0=np.zeros((5, 3))), ValueError, "v0 applies only to dynamics='double'"),
        (dict(damping_mode="relative"), ValueError, "damping_mode applies only"),
        (dict(dynamics="double", damping=-1.0), ValueError, "damping must be > 0"),
        (dict(dynamics="double", damping="2"), TypeError, "damping must be a number"),
        (dict(dynamics="double", damping_mode="viscous"), ValueError, "damping_mode must be one of"),
        (dict(dynamics="double", v0=np.zeros((4, 3))), ValueError, r"v0 must have shape \(5, 3\)"),
        (dict(dynamics="double", v0=np.full((5, 3), np.nan)), ValueError, "v0 must be finite"),
        (dict(dynamics="double", horizon=-1.0), ValueError, "horizon must be positive"),
    ],
)
def test_bad_input(kwargs, error, match):
    kwargs = {"horizon": 1.0, **kwargs}
    with pytest.raises(error, match=match):
        simulate("double_tetrahedron", "distributed", **kwargs)


def test_scipy_reference_double_bad_input():
    with pytest.raises(ValueError, match="damping_mode must be one of"):
        scipy_reference.simulate_scipy("double_tetrahedron", dynamics="double", damping_mode="x")
    with pytest.raises(ValueError, match="dynamics must be 'single' or 'double'"):
        scipy_reference.simulate_scipy("double_tetrahedron", dynamics="triple")


# ------------------------------------------------------------ the sweep and its command
def test_double_command_writes_table_heatmap_and_figures(tmp_path, capsys):
    from formation_cli import main

    out = tmp_path / "double"
    assert (
        main(
            [
                "double",
                "--out",
                str(out),
                "--gammas",
                "0.8",
                "--dampings",
                "0.1",
                "2",
                "--perturbed",
                "0",
                "--horizon",
                "12",
                "--figure-horizon",
                "4",
            ]
        )
        == 0
    )
    md = (out / "sweep.md").read_text()
    assert "## absolute damping" in md and "## relative damping" in md and "gamma 0.8" in md
    data = json.loads((out / "sweep.json").read_text())
    cell = {(r["mode"], r["damping"], r["gamma"]): r for r in data["rows"]}
    # the paper's gamma at the default damping converges from the paper's start; at damping 0.1 it diverges
    assert cell[("absolute", 2.0, 0.8)]["converged"] == 1
    assert cell[("absolute", 0.1, 0.8)]["statuses"] == {"diverged": 1}
    for name in (
        "sweep_heatmap",
        "absolute_trajectories",
        "absolute_errors",
        "absolute_velocities",
        "absolute_events",
        "relative_trajectories",
        "relative_velocities",
        "relative_events",
    ):
        assert matplotlib.image.imread(out / f"{name}.png").ndim == 3
    assert "[8/8]" in capsys.readouterr().err  # progress per cell


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--gammas", "1.5"], "gammas must lie in"),
        (["--dampings", "-1"], "dampings must be positive"),
        (["--modes", "viscous"], "modes must be among"),
        (["--figure-horizon", "0"], "figure-horizon must be positive"),
    ],
)
def test_double_command_bad_input(argv, match, tmp_path, capsys):
    from formation_cli import main

    assert main(["double", "--out", str(tmp_path / "x"), *argv]) == 2
    assert match in capsys.readouterr().err


@pytest.mark.numerics
def test_relative_damping_is_galilean_invariant_even_at_a_large_common_velocity():
    """Relative damping sees velocity differences only: adding a common velocity c to v0 changes no event and
    only translates the motion by c t. The simulator carries the state in the frame moving at the mean
    velocity, so a large c (here 1000.5, exactly representable with the spread) cannot swallow the held inputs
    once the spread nears roundoff of |c| (before, from about 47 s on, v + u s stopped moving)."""
    f = make_formation("double_tetrahedron")
    w0 = np.array([[3, -2, 1], [-1, 4, 0], [2, 1, -3], [-3, -2, 1], [-1, -1, 1]], dtype=float) / 64  # sum 0
    c = np.array([1000.5, -250.25, 0.0])
    a = simulate(f, "distributed", 80.0, dynamics="double", damping_mode="relative", v0=w0)
    b = simulate(f, "distributed", 80.0, dynamics="double", damping_mode="relative", v0=w0 + c)
    assert a.status == b.status == "ok" and len(a.times) > 500
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_array_equal(a.fired, b.fired)
    np.testing.assert_array_equal(a.final_errors, b.final_errors)
    np.testing.assert_allclose(b.final_positions - a.final_positions, np.broadcast_to(c * 80.0, (5, 3)), rtol=1e-12)
    # Below where the old carry stalled (5e-15 ~ 23 eps of d_k^2, roundoff of |c|): the errors end at the
    # roundoff of the relative positions, a plateau from about 60 s on at 7e-19 to 4e-17 of d_k^2 depending on
    # the BLAS kernel (measured under OpenBLAS Haswell and SandyBridge), so one eps of d_k^2 is the bound.
    assert np.abs(a.final_errors / f.distances**2).max() < np.finfo(float).eps
