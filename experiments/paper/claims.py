"""The paper's claims, checked numerically with the exact simulator.

Each check returns a dict ``{"claim", "trigger", "value", "holds", "detail"}``
(``value`` is the number the verdict rests on) so that ``reproduce`` can write
them as JSON and Markdown.
"""

from __future__ import annotations

import numpy as np

from formation_env.core import SimulationResult, random_rotations, resolve_formation, simulate

__all__ = [
    "exponential_rate",
    "check_claims",
    "claims_markdown",
    "PAPER_TRIGGERS",
    "event_set_change_time",
    "matched_time_difference",
]

PAPER_TRIGGERS = ("centralized", "distributed", "modified")
#: Fit the exponential rate once ||e|| has fallen below this fraction of ||e(0)||
#: (past the initial transient) ...
FIT_START = 1e-1
#: ... and stop where it falls below this (before roundoff flattens it).
FIT_END = 1e-9
#: A run whose R^2 of log ||e|| against t is at least this is "exponential".
MIN_R2 = 0.98
#: Centroid drift of the centralized trigger must be at roundoff level
#: (relative to the formation's scale), and at least this for the others.
ROUNDOFF_DRIFT = 1e-12
NONZERO_DRIFT = 1e-6
#: Perturbations of p(0) by one ulp of the moved start's largest coordinate (the size of the roundoff a
#: rotation and translation introduce) whose spread is the floor of the SE(d) check: the event map
#: amplifies roundoff as e shrinks, and past some time a perturbation that small changes which agents
#: fire (measured on the paper's scenario over 10 s, six such perturbations: the modified trigger's from
#: t = 4.5-4.9 s on; the distributed, centralized and threshold triggers' not within 10 s, though rotated
#: starts changed the distributed trigger's at 9.8 s).
ULP_RUNS = 3
#: The rotated run is compared over this fraction of the time up to which none of the ULP_RUNS changed
#: the event set (or of the horizon). The spread grows exponentially in t, so over the first half of that
#: window it is at most about the square root of what changes the event set: a perturbation many orders
#: of magnitude larger than one ulp would still leave the events alone there.
TRUSTED_FRACTION = 0.5
#: The rotated run's event times may differ from the original's by at most this multiple of the largest
#: one-ulp difference over the same window. Both are roundoff amplified by the same event map, but the moved
#: run also rounds every position at the scale of |b| (about 28x the formation's) all the way, so its
#: differences run above the floor's now and then: over rotation seeds 0-19 on the paper's scenario the
#: ratio reached 4.2 / 9.5 / 5.5 under the OpenBLAS Haswell / SandyBridge / Nehalem kernels (median 0.6-1.6).
#: A broken invariance shows as a different event set or differences of milliseconds, orders above 100x.
SPREAD_FACTOR = 100.0


def exponential_rate(result: SimulationResult, points: int = 4000) -> tuple[float, float, tuple[float, float]]:
    """Least-squares rate ``kappa`` of ``||e(t)|| ~ exp(-kappa t)``: ``(kappa, R^2, (t_start, t_end))``."""
    t = np.linspace(0.0, result.end_time, points)
    norm = np.linalg.norm(result.errors_at(t), axis=-1)
    window = (norm <= FIT_START * norm[0]) & (norm >= FIT_END * norm[0])
    if window.sum() < 10:
        return float("nan"), float("nan"), (float("nan"), float("nan"))
    tw, y = t[window], np.log(norm[window])
    slope, intercept = np.polyfit(tw, y, 1)
    resid = y - (slope * tw + intercept)
    r2 = 1.0 - resid.var() / y.var()
    return float(-slope), float(r2), (float(tw[0]), float(tw[-1]))


def check_claims(
    formation="double_tetrahedron", horizon: float = 3.0, seed: int = 0, results: dict | None = None
) -> list[dict]:
    """Check the paper's claims on its scenario; ``results`` may pass runs already made."""
    f = resolve_formation(formation)
    results = results or {name: simulate(f, name, horizon) for name in PAPER_TRIGGERS}
    out = []
    for name, r in results.items():
        kappa, r2, (ta, tb) = exponential_rate(r)
        out.append(
            {
                "claim": "exponential convergence",
                "trigger": name,
                "value": kappa,
                "holds": bool(kappa > 0 and r2 >= MIN_R2),
                "detail": f"‖e(t)‖ ~ exp(-{kappa:.3f} t): least squares on log ‖e‖ over t in [{ta:.2f}, {tb:.2f}] s, "
                f"R^2 = {r2:.4f}; converged (tol {r.convergence_tol:g}) at t = {r.convergence_time}",
            }
        )
    for name, r in results.items():
        drift = r.metrics["centroid_drift"]
        if name == "centralized":
            holds = drift <= ROUNDOFF_DRIFT * f.scale
            detail = f"fixed centroid: drift {drift:.2e} <= {ROUNDOFF_DRIFT:g} x scale (roundoff)"
        else:
            holds = drift >= NONZERO_DRIFT * f.scale
            detail = f"centroid moves: drift {drift:.2e} >= {NONZERO_DRIFT:g} x scale"
        out.append({"claim": "centroid", "trigger": name, "value": drift, "holds": bool(holds), "detail": detail})
    for name, r in results.items():
        gaps = [float(np.diff(t).min()) if len(t) > 1 else float("inf") for t in r.event_times]
        out.append(
            {
                "claim": "positive minimum inter-event time (no Zeno)",
                "trigger": name,
                "value": min(gaps),
                "holds": bool(min(gaps) > 0 and r.status == "ok"),
                "detail": "per agent: " + ", ".join(f"{g:.4g}" for g in gaps) + f" s; {r.status}",
            }
        )
    rng = np.random.default_rng(seed)
    rot = random_rotations(rng, (), f.dim)
    shift = rng.normal(scale=10 * f.scale, size=f.dim)
    for name, r in results.items():
        p0 = r.positions[0]
        p_moved = p0 @ rot.T + shift
        moved = simulate(f, r.trigger, horizon, p_moved)
        ulp = np.spacing(np.abs(p_moved).max())
        nudged = [simulate(f, r.trigger, horizon, p0 + ulp * rng.standard_normal(p0.shape)) for _ in range(ULP_RUNS)]
        change = min(event_set_change_time(u, r) for u in nudged)
        trusted = TRUSTED_FRACTION * min(change, r.end_time)
        floor = max(matched_time_difference(u, r, trusted) for u in nudged)
        diff = matched_time_difference(moved, r, trusted)
        changed = event_set_change_time(moved, r)
        out.append(
            {
                "claim": "SE(d) invariance",
                "trigger": name,
                "value": diff,
                "holds": bool(diff <= SPREAD_FACTOR * floor),
                "detail": f"random rotation and translation (‖b‖ = {np.linalg.norm(shift):.1f}) of p(0): up to "
                f"t = {trusted:.3f} s ({TRUSTED_FRACTION:g} x the time up to which {ULP_RUNS} perturbations "
                f"of p(0) by one ulp of the moved start leave the event set alone; "
                f"{_when(change, 'they change it')}) the same events, times apart by at most {diff:.2e} s "
                f"against {floor:.2e} s from those perturbations (<= {SPREAD_FACTOR:g}x required; roundoff "
                f"amplified by the event map); {_when(changed, 'the moved run differs')}",
            }
        )
    return out


def event_set_change_time(a: SimulationResult, b: SimulationResult) -> float:
    """The first instant at which two runs' event sets differ (which agents fire at the k-th event instant,
    or one run has events the other does not, up to the shorter run's end); ``inf`` if they never do."""
    k = min(len(a.times), len(b.times))
    differ = np.flatnonzero(np.any(a.fired[:k] != b.fired[:k], axis=1))
    if len(differ):
        return float(min(a.times[differ[0]], b.times[differ[0]]))
    end = min(a.end_time, b.end_time)
    extra = [x.times[k] for x in (a, b) if len(x.times) > k and x.times[k] <= end]
    return float(min(extra)) if extra else float("inf")


def matched_time_difference(a: SimulationResult, b: SimulationResult, until: float) -> float:
    """Largest difference of the k-th event instants of ``a`` and ``b`` over ``b``'s instants up to
    ``until``, matched by index (an event just past ``until`` in one run is not a difference); ``inf``
    if the event sets differ there."""
    k = int(np.searchsorted(b.times, until, side="right"))
    if len(a.times) < k or event_set_change_time(a, b) <= until:
        return float("inf")
    return float(np.abs(a.times[:k] - b.times[:k]).max(initial=0.0))


def _when(t: float, what: str) -> str:
    return f"{what} from t = {t:.3f} s on" if t < float("inf") else f"{what} nowhere in the horizon"


def claims_markdown(claims: list[dict], header: str = "") -> str:
    lines = [header, "", "| claim | trigger | value | holds | detail |", "|---|---|---|---|---|"]
    for c in claims:
        lines.append(
            f"| {c['claim']} | {c['trigger']} | {c['value']:.4g} | {'yes' if c['holds'] else '**no**'} "
            f"| {c['detail']} |"
        )
    return "\n".join(lines) + "\n"
