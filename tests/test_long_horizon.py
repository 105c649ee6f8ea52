"""The exact simulator runs for any horizon (issue 8, section 2).

After convergence the paper's triggers fire at a constant rate at any size of
the errors (DESIGN.md); the errors are carried exactly, and past 2^-400 of
d_k^2 in power-of-two units so nothing underflows (once a false "zeno" near
t = 60 s). A start that the positions cannot tell from the target is at rest.
"""

import functools
import hashlib

import numpy as np
import pytest

from formation_env.core import make_formation, random_rotations, simulate
from formation_env.core.simulator import RESCALE_EXPONENT

PAPER = ("centralized", "distributed", "modified", "threshold")
#: Past the first rescale (max |e_k| / d_k^2 < 2^-400 from about t = 45 s on)
#: and past where |g|^2 used to underflow (t = 60-67 s).
LONG = 100.0
#: sha256 (first 16 hex digits) of times and fired up to t = 30 s of the 100 s
#: paper runs, from the simulator before rescaling existed (commit 9c662f4,
#: this machine's numpy/LAPACK): the fix must leave them bit for bit alone.
BEFORE = {
    "centralized": (589, "e96e90df1dafbc25"),
    "distributed": (2013, "5c975571a3e2a2fc"),
    "modified": (1287, "5cbe6d8dbb37207d"),
    "threshold": (2178, "8dd3a9fbfcd11567"),
}


@functools.lru_cache(maxsize=None)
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
def test_results_before_the_underflow_are_unchanged_bit_for_bit(trigger):
    r = _paper_run(trigger)
    k = int(np.searchsorted(r.times, 30.0, side="right"))
    digest = hashlib.sha256(r.times[:k].tobytes() + r.fired[:k].tobytes()).hexdigest()[:16]
    assert (k, digest) == BEFORE[trigger]


@pytest.mark.parametrize("trigger", ["centralized", "distributed"])
def test_a_2d_formation_runs_long_past_several_rescales(trigger):
    f = make_formation("square")
    r = simulate(f, trigger, 300.0, f.perturbed_positions(np.random.default_rng(0), 0.2))
    assert r.status == "ok" and r.end_time == 300.0, r.message
    # past the first rescale, and past where |g|^2 ~ e^2 d^2 used to underflow (e ~ 1e-154)
    assert np.abs(r.final_errors).max() < min(2.0**-RESCALE_EXPONENT, 1e-160)
    assert _rate(r, 250, 300) == pytest.approx(_rate(r, 20, 70), rel=0.1)


@pytest.mark.parametrize("trigger", PAPER)
@pytest.mark.parametrize("name", ["square", "hexagon", "double_tetrahedron", "octahedron"])
@pytest.mark.parametrize("moved", [False, True])
def test_a_start_at_the_target_is_at_rest_for_any_horizon(name, trigger, moved):
    f = make_formation(name)
    p0 = f.target_positions
    if moved:  # a rotated and translated copy: its errors are roundoff, not zero
        rng = np.random.default_rng(7)
        p0 = p0 @ random_rotations(rng, (), f.dim).T + rng.normal(scale=50.0, size=f.dim)
    r = simulate(f, trigger, 1000.0, p0)
    assert r.status == "ok" and r.end_time == 1000.0 and r.at_rest_from == 0.0
    assert len(r.times) == 1 and r.metrics["events_per_agent"] == [1] * f.n
    np.testing.assert_array_equal(r.final_positions, p0)
    assert "at rest" in r.message


def test_a_start_just_off_the_target_is_not_at_rest():
    """The at-rest test is relative to roundoff: 1e-9 of the size is a real error and fires."""
    f = make_formation("double_tetrahedron")
    p0 = f.target_positions + 1e-9 * np.random.default_rng(0).standard_normal(f.target_positions.shape)
    r = simulate(f, "distributed", 1.0, p0)
    assert r.at_rest_from is None and r.status == "ok" and len(r.times) > 10


def test_scaled_formation_scales_time_exactly():
    """Lengths x2 make the gradient x8 and time /4: the same events (a start at any scale is the same run)."""
    f = make_formation("double_tetrahedron")
    big = simulate(_scaled(f, 2.0), "distributed", 3.0 / 4)
    small = simulate(f, "distributed", 3.0)
    assert big.metrics["events_per_agent"] == small.metrics["events_per_agent"]
    np.testing.assert_allclose(big.times * 4, small.times, rtol=1e-9, atol=1e-12)


def _scaled(f, s):
    from formation_env.core import Formation

    return Formation(dim=f.dim, name=f.name + "_x2", edges=f.edges, distances=f.distances * s,
                     target_positions=f.target_positions * s, initial_positions=f.initial_positions * s)


def test_a_huge_horizon_stops_at_the_event_budget_clearly():
    r = simulate("double_tetrahedron", "centralized", 1e6, max_events=2_000)
    assert r.status == "event_budget" and r.end_time < 1e6
    assert "max_events=2000" in r.message and "raise max_events" in r.message
    assert sum(r.metrics["events_per_agent"]) <= 2_000


@pytest.mark.parametrize("trigger,status", [("distributed", "zeno"), ("threshold", "zeno"),
                                            ("modified", "ok"), ("centralized", "ok")])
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
