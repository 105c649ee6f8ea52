"""The paper's claims as `reproduce` checks them, on any machine (issue 15).

The SE(d) check used to need equal event counts over the whole horizon; past a few seconds a one-ulp
change of p(0) changes the modified trigger's event set, so whether it held depended on the CPU and BLAS.
It now compares over the window where one-ulp perturbations leave the event set alone, against their spread.
"""

import numpy as np
import pytest

from experiments.paper.claims import (
    TRUSTED_FRACTION,
    check_claims,
    event_set_change_time,
    matched_time_difference,
)
from formation_env.core import simulate

pytestmark = pytest.mark.numerics

#: Past where one-ulp perturbations change the modified trigger's event set (t = 4.5-4.9 s on this
#: scenario; 2.4 s by another machine's measure), the horizon the old check failed at.
PAST_THE_CHANGE = 6.0


def test_se_d_invariance_holds_past_where_roundoff_changes_the_event_set():
    r = simulate("double_tetrahedron", "modified", PAST_THE_CHANGE)
    (claim,) = [
        c
        for c in check_claims("double_tetrahedron", PAST_THE_CHANGE, results={"modified": r})
        if c["claim"] == "SE(d) invariance"
    ]
    assert claim["holds"], claim["detail"]
    # the window was cut short by a perturbation that changed the event set within the horizon
    assert "they change it from t = " in claim["detail"]
    trusted = float(claim["detail"].split("up to t = ")[1].split(" s")[0])
    assert trusted < TRUSTED_FRACTION * PAST_THE_CHANGE
    assert 0 < claim["value"] < 1e-6  # roundoff-sized, far below a broken invariance's milliseconds


def test_se_d_invariance_fails_when_the_motion_is_not_rigid(monkeypatch):
    """The check can fail: a "rotation" that stretches one axis by 1e-6 changes the shape, and the event
    times move by far more than the one-ulp spread (about 1e-12 s at this horizon)."""
    from experiments.paper import claims

    monkeypatch.setattr(claims, "random_rotations", lambda rng, shape, dim: np.diag([1.0] * (dim - 1) + [1 + 1e-6]))
    r = simulate("double_tetrahedron", "distributed", 1.5)
    (claim,) = [
        c
        for c in check_claims("double_tetrahedron", 1.5, results={"distributed": r})
        if c["claim"] == "SE(d) invariance"
    ]
    assert not claim["holds"], claim["detail"]


def test_event_set_comparisons_match_by_index_and_ignore_the_horizon():
    r = simulate("double_tetrahedron", "modified", 1.0)
    longer = simulate("double_tetrahedron", "modified", 1.2)  # the same events up to 1 s, more after
    assert event_set_change_time(r, r) == np.inf and matched_time_difference(r, r, 1.0) == 0.0
    assert event_set_change_time(longer, r) == np.inf  # events past r's end are no change
    assert matched_time_difference(longer, r, 1.0) == 0.0
    assert matched_time_difference(r, longer, 1.2) == np.inf  # r has no events where longer has
    moved = simulate("double_tetrahedron", "modified", 1.0, r.positions[0] + 1e-3)  # a translation
    assert 0 < matched_time_difference(moved, r, 1.0) < 1e-9
    # one agent's first event after t = 0 forced late (its start nudged): the event set changes early
    f = r.formation
    bent = f.initial_positions.copy()
    bent[0] += 0.05 * f.scale
    changed = simulate(f, "modified", 1.0, bent)
    assert event_set_change_time(changed, r) < 1.0 and matched_time_difference(changed, r, 1.0) == np.inf
