"""The exact simulator runs for any horizon (issue 8, section 2).

After convergence the paper's triggers fire at a constant rate at any size of
the errors (docs/model.md); the errors are carried exactly, and past 2^-400 of
d_k^2 in power-of-two units so nothing underflows (in plain float64, |g|^2 underflows near
t = 60 s and the run would stop with a false "zeno"). A start that the positions cannot tell from the target is at rest.
"""

import functools
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env.core import make_formation, random_rotations, simulate
from formation_env.core.geometry import distance_errors
from formation_env.core.simulator.loop import RESCALE_EXPONENT, roundoff_floor

PAPER = ("centralized", "distributed", "modified", "threshold")
#: Past the first rescale (max |e_k| / d_k^2 < 2^-400 from about t = 45 s on)
#: and past where |g|^2 would underflow in plain float64 (t = 60-67 s).
LONG = 100.0


@functools.cache
def _paper_run(trigger):
    return simulate("double_tetrahedron", trigger, LONG)


def _rate(result, a, b):
    t = np.concatenate(result.event_times)
    return np.sum((t > a) & (t <= b)) / (b - a)


@pytest.mark.parametrize("trigger", PAPER)
def test_paper_scenario_runs_100_s_at_a_constant_late_rate(trigger):
    r = _paper_run(trigger)
    assert r.status == "ok", r.message
    assert r.end_time == LONG
    # past the rescale: the true errors are below 2^-400 d_k^2 (they underflow to 0 in the end)
    assert np.all(np.abs(r.final_errors) <= 2.0**-RESCALE_EXPONENT * r.formation.distances**2)
    before, after = _rate(r, 20, 40), _rate(r, 70, 100)
    assert after == pytest.approx(before, rel=0.1)  # the same regime, no burst, no silence
    assert r.metrics["min_inter_event_time"] > 1e-4


@pytest.mark.parametrize("trigger", PAPER)
def test_rescaling_changes_nothing_before_it(trigger):
    """A 30 s run never rescales (the first rescale is after ~45 s); the 100 s run's events up to
    30 s are the same bits (the event search does not depend on the horizon).

    This in-run comparison replaces digests of these events recorded on one machine: past a few seconds
    the event set depends on roundoff (a one-ulp nudge of p(0) changes the modified trigger's from
    t = 2.4-4.9 s on, depending on the machine and the nudge), so a 30 s result recorded on one CPU or
    BLAS kernel does not hold on another (1317 modified events on one machine, 1297 on another)."""
    short, long = simulate("double_tetrahedron", trigger, 30.0), _paper_run(trigger)
    # (the premise: the short run's errors are still above the rescale threshold at its end)
    assert (np.abs(short.final_errors) / short.formation.distances**2).max() > 2.0**-RESCALE_EXPONENT
    k = len(short.times)
    np.testing.assert_array_equal(long.times[:k], short.times)
    np.testing.assert_array_equal(long.fired[:k], short.fired)
    assert long.times[k] > 30.0


@pytest.mark.parametrize("trigger", ["centralized", "distributed"])
def test_a_2d_formation_runs_long_past_several_rescales(trigger):
    f = make_formation("square")
    r = simulate(f, trigger, 300.0, f.perturbed_positions(np.random.default_rng(0), 0.2))
    assert r.status == "ok" and r.end_time == 300.0, r.message
    # past the first rescale, and past where |g|^2 ~ e^2 d^2 would underflow in plain float64 (e ~ 1e-154)
    assert np.abs(r.final_errors).max() < min(2.0**-RESCALE_EXPONENT, 1e-160)
    assert _rate(r, 250, 300) == pytest.approx(_rate(r, 20, 70), rel=0.1)


@pytest.mark.numerics
@pytest.mark.parametrize("trigger", PAPER)
@pytest.mark.parametrize("name", ["square", "hexagon", "double_tetrahedron", "octahedron"])
@pytest.mark.parametrize("moved", [False, True])
def test_a_start_at_the_target_is_at_rest_for_any_horizon(name, trigger, moved):
    f = make_formation(name)
    p0 = f.target_positions
    if moved:  # a rotated and translated copy: its errors are roundoff, not zero
        rng = np.random.default_rng(7)
        p0 = p0 @ random_rotations(rng, (), f.dim).T + rng.normal(scale=50.0, size=f.dim)
        # The premise, checked so that another machine's rounding cannot fail this test for a hidden reason:
        # the start's errors are within the simulator's roundoff bound with room to spare (the largest
        # |e_k| / bound_k was 0.074 over 2000 rotation seeds of these formations under the OpenBLAS
        # Haswell and SandyBridge kernels; 0.016-0.036 for seed 7). Past the bound the start is not at rest.
        ratio = np.abs(distance_errors(p0, f.graph, f.distances)) / roundoff_floor(p0, f.graph, f.distances)
        assert ratio.max() < 0.5, f"the rotated start's roundoff is {ratio.max():.2f} of the at-rest bound"
    r = simulate(f, trigger, 1000.0, p0)
    assert r.status == "ok" and r.end_time == 1000.0 and r.at_rest_from == 0.0
    assert len(r.times) == 1 and r.metrics["events_per_agent"] == [1] * f.n
    np.testing.assert_array_equal(r.final_positions, p0)
    assert "at rest" in r.message


@pytest.mark.numerics
def test_a_start_just_off_the_target_is_not_at_rest():
    """The at-rest test is relative to roundoff: 1e-9 of the size is a real error and fires."""
    f = make_formation("double_tetrahedron")
    p0 = f.target_positions + 1e-9 * np.random.default_rng(0).standard_normal(f.target_positions.shape)
    r = simulate(f, "distributed", 1.0, p0)
    assert r.at_rest_from is None and r.status == "ok" and len(r.times) > 10


@pytest.mark.numerics
def test_scaled_formation_scales_time_exactly():
    """Lengths x2 make the gradient x8 and time /4: the same events (a start at any scale is the same run)."""
    f = make_formation("double_tetrahedron")
    big = simulate(_scaled(f, 2.0), "distributed", 3.0 / 4)
    small = simulate(f, "distributed", 3.0)
    assert big.metrics["events_per_agent"] == small.metrics["events_per_agent"]
    np.testing.assert_allclose(big.times * 4, small.times, rtol=1e-9, atol=1e-12)


def _scaled(f, s):
    from formation_env.core import Formation

    return Formation(
        dim=f.dim,
        name=f.name + "_x2",
        edges=f.edges,
        distances=f.distances * s,
        target_positions=f.target_positions * s,
        initial_positions=f.initial_positions * s,
    )


def test_a_huge_horizon_stops_at_the_event_budget_clearly():
    r = simulate("double_tetrahedron", "centralized", 1e6, max_events=2_000)
    assert r.status == "event_budget" and r.end_time < 1e6
    assert "max_events=2000" in r.message and "raise max_events" in r.message
    assert sum(r.metrics["events_per_agent"]) <= 2_000


@pytest.mark.parametrize(
    "trigger,status", [("distributed", "zeno"), ("threshold", "zeno"), ("modified", "ok"), ("centralized", "ok")]
)
def test_an_agent_at_its_own_equilibrium_beside_moving_neighbours_is_true_zeno(trigger, status):
    """Only agent 4 off the target: agent 3's edges are exact, g_3 = 0 and u_3 = 0 at t = 0, and then
    |delta_3| = |g_3| >= c |g_3| for every s > 0: the paper's distributed rule accumulates events at
    t = 0+ (a geometric sequence). Correctly "zeno", with the reason; the decay term prevents it."""
    f = make_formation("double_tetrahedron")
    p0 = f.target_positions.copy()
    p0[4] += [0.1, -0.05, 0.02]
    r = simulate(f, trigger, 2.0, p0)
    assert r.status == status
    if status == "zeno":
        assert r.message.startswith("agent 3 fired twice") and "gradient was exactly zero" in r.message


# ------------------------------------------- any horizon, any size (review of issue 8, section 2)
ALL = PAPER + ("periodic",)


@pytest.mark.parametrize("horizon", [1e30, 1e100, 1e300])
@pytest.mark.parametrize("trigger", ALL)
def test_a_huge_horizon_is_an_event_budget_never_a_false_divergence(trigger, horizon):
    """The search grid was (horizon - t) * a geometric grid, raised to powers up to 6: past ~1e50 it
    overflowed, no event was found, and the segment was integrated to the horizon ("diverged" at
    t = 0 with an infinite error for 1e100; after 280 events for 1e30)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow on the way
        r = simulate("double_tetrahedron", trigger, horizon, max_events=2_000)
    assert r.status == "event_budget", r.message
    assert sum(r.metrics["events_per_agent"]) > 2_000 - r.formation.n
    assert np.isfinite(r.metrics["final_error_norm"]) and r.metrics["final_error_norm"] < 1e-3
    assert f"of horizon {horizon:g}" in r.message


@functools.cache
def _run(trigger, horizon):
    return simulate("double_tetrahedron", trigger, horizon)


@settings(max_examples=6, deadline=None)
@given(trigger=st.sampled_from(ALL), horizon=st.floats(0.2, 1.5))
def test_events_up_to_t_do_not_depend_on_the_horizon(trigger, horizon):
    """Bit for bit: the search windows are the formation's time scale, not the time left (modified,
    horizon 10 vs 100: 465 vs 448 events in [0, 10], first apart by 1e-9 s at t = 2.32)."""
    short, long = _run(trigger, horizon), _run(trigger, 10 * horizon)
    k = len(short.times)
    np.testing.assert_array_equal(long.times[:k], short.times)
    np.testing.assert_array_equal(long.fired[:k], short.fired)
    assert k == len(long.times) or long.times[k] > horizon
    np.testing.assert_array_equal(long.positions_at(short.end_time), short.final_positions)


@pytest.mark.parametrize("trigger", ["modified", "distributed"])
def test_the_reviewers_example_horizon_10_against_100(trigger):
    short, long = _run(trigger, 10.0), _run(trigger, 100.0)
    assert len(short.times) == int(np.sum(long.times <= 10.0))
    np.testing.assert_array_equal(long.times[: len(short.times)], short.times)


def _resized(f, s):
    from formation_env.core import Formation

    return Formation(
        dim=f.dim,
        name=f"{f.name}_x{s:g}",
        edges=f.edges,
        distances=f.distances * s,
        target_positions=f.target_positions * s,
        initial_positions=f.initial_positions * s,
    )


#: How the paper's triggers' parameters scale with lengths x s (time runs 1 / s^2 faster):
#: |g|^2 ~ length^6, so the decay term's v ~ s^6 and theta ~ s^2; a period ~ 1 / s^2.
def _scaled_params(trigger, s):
    return {"modified": {"v": s**6, "theta": 10.0 * s**2}, "periodic": {"period": 0.01 / s**2}}.get(trigger, {})


#: A horizon (s) half a period off the periodic trigger's grid of 0.01 s.
HORIZON_OFF_GRID = 1.005


@pytest.mark.numerics
@settings(max_examples=12, deadline=None)
@given(trigger=st.sampled_from(ALL), exponent=st.floats(-6, 6))
def test_a_formation_of_any_size_runs_the_same_events_faster(trigger, exponent):
    """Lengths x s: the same events at times / s^2 (the Zeno floor was 1e-9 s absolute, so the
    paper's formation x 1e4 stopped with a false "zeno" at t = 3e-11 s)."""
    s = 10.0**exponent
    # The horizon is not a multiple of the periodic trigger's period: an event at exactly the horizon
    # would be in or out by roundoff (100 or 101 events at s = 10**2.75).
    base = simulate("double_tetrahedron", trigger, HORIZON_OFF_GRID, **_scaled_params(trigger, 1.0))
    big = simulate(_resized(base.formation, s), trigger, HORIZON_OFF_GRID / s**2, **_scaled_params(trigger, s))
    assert big.status == base.status == "ok", big.message
    assert big.metrics["events_per_agent"] == base.metrics["events_per_agent"]
    np.testing.assert_allclose(big.times * s**2, base.times, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("scale", [1e4, 1e6, 1e-6])
def test_the_zeno_floor_is_relative_to_the_formations_time_scale(scale):
    r = simulate(_resized(make_formation("double_tetrahedron"), scale), "distributed", 3.0 / scale**2)
    assert r.status == "ok", r.message
    r = simulate(
        _resized(make_formation("double_tetrahedron"), scale),
        "distributed",
        3.0 / scale**2,
        min_inter_event_time=1.0 / scale**2,
    )  # an explicit floor stays in seconds
    assert r.status == "zeno" and f"floor {1.0 / scale**2:g} s" in r.message


@pytest.mark.numerics
@pytest.mark.parametrize("trigger", ["distributed", "modified"])
def test_a_stretch_without_events_longer_than_the_longest_window_is_split_not_lost(trigger, monkeypatch):
    """Past MAX_WINDOW_UNITS without an event the segment is carried on from there (no event
    recorded, one event of the budget): the same events as without the cap, up to roundoff of
    re-expanding the polynomials at the split."""
    from formation_env.core.simulator import single as simulator

    plain = simulate("double_tetrahedron", trigger, 1.0)
    # 0.02 time units (5 ms on the paper's scenario): most gaps between events are longer
    monkeypatch.setattr(simulator, "MAX_WINDOW_UNITS", 0.02)
    split = simulate("double_tetrahedron", trigger, 1.0)
    assert split.status == "ok", split.message
    assert split.metrics["events_per_agent"] == plain.metrics["events_per_agent"]
    np.testing.assert_allclose(split.times, plain.times, rtol=1e-9)
    # the splits spend the budget that the plain run's events just fit in
    tight = simulate("double_tetrahedron", trigger, 1.0, max_events=sum(plain.metrics["events_per_agent"]))
    assert tight.status == "event_budget" and "max_events=" in tight.message


def test_a_start_at_the_target_reaches_any_horizon_at_rest():
    f = make_formation("double_tetrahedron")
    r = simulate(f, "modified", 1e300, f.target_positions)
    assert r.status == "ok" and r.end_time == 1e300 and len(r.times) == 1
    np.testing.assert_array_equal(r.final_positions, f.target_positions)


@pytest.mark.parametrize("horizon", ["1e300", "1001"])
def test_reproduce_refuses_a_horizon_its_runs_cannot_reach(horizon, tmp_path, capsys):
    """It printed ~20 overflow warnings and then "error: Singular matrix" for --horizon 1e300."""
    from formation_cli import main
    from formation_cli.reproduce import MAX_HORIZON

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["reproduce", "--out", str(tmp_path / "o"), "--horizon", horizon]) == 2
    err = capsys.readouterr().err
    assert f"--horizon must be at most {MAX_HORIZON:g} s" in err and f"got {float(horizon):g}" in err
    assert not (tmp_path / "o").exists()  # refused before any work


def test_the_default_event_budget_reaches_reproduces_longest_horizon():
    """The centralized run spends 97,310 of the 100,000 events by t = 1000 s (a 2.7% margin). That count is
    a late rate times the horizon, not a chaotic event set: it was the same under the OpenBLAS Haswell,
    SandyBridge and Nehalem kernels here, and another machine's run stopped at t = 1028 s (about 97,280
    events by 1000 s), 0.03% apart, so roundoff cannot use up the margin."""
    from formation_cli.reproduce import MAX_HORIZON

    r = simulate("double_tetrahedron", "centralized", MAX_HORIZON)  # the first to run out of budget
    assert r.status == "ok", r.message
