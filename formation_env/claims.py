"""The paper's claims, checked numerically with the exact simulator.

Each check returns a dict ``{"claim", "trigger", "value", "holds", "detail"}``
(``value`` is the number the verdict rests on) so that ``reproduce`` can write
them as JSON and Markdown.
"""

from __future__ import annotations

import numpy as np

from .core import SimulationResult, random_rotations, resolve_formation, simulate

__all__ = ["exponential_rate", "check_claims", "claims_markdown", "PAPER_TRIGGERS"]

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
#: Event times of a rotated and translated run must match to this (s).
INVARIANCE_TOL = 1e-9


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


def check_claims(formation="double_tetrahedron", horizon: float = 3.0, seed: int = 0,
                 results: dict | None = None) -> list[dict]:
    """Check the paper's claims on its scenario; ``results`` may pass runs already made."""
    f = resolve_formation(formation)
    results = results or {name: simulate(f, name, horizon) for name in PAPER_TRIGGERS}
    out = []
    for name, r in results.items():
        kappa, r2, (ta, tb) = exponential_rate(r)
        out.append({
            "claim": "exponential convergence", "trigger": name, "value": kappa,
            "holds": bool(kappa > 0 and r2 >= MIN_R2),
            "detail": f"‖e(t)‖ ~ exp(-{kappa:.3f} t): least squares on log ‖e‖ over t in [{ta:.2f}, {tb:.2f}] s, "
                      f"R^2 = {r2:.4f}; converged (tol {r.convergence_tol:g}) at t = {r.convergence_time}",
        })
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
        out.append({
            "claim": "positive minimum inter-event time (no Zeno)", "trigger": name, "value": min(gaps),
            "holds": bool(min(gaps) > 0 and r.status == "ok"),
            "detail": "per agent: " + ", ".join(f"{g:.4g}" for g in gaps) + f" s; {r.status}",
        })
    rng = np.random.default_rng(seed)
    rot = random_rotations(rng, (), f.dim)
    shift = rng.normal(scale=10 * f.scale, size=f.dim)
    for name, r in results.items():
        p0 = r.positions[0]
        moved = simulate(f, name, horizon, p0 @ rot.T + shift)
        # The event map amplifies roundoff as e shrinks, so late event times
        # differ even under a one-ulp change of p(0): that is the floor.
        ulp = simulate(f, name, horizon, p0 + np.spacing(np.abs(p0).max()) * rng.standard_normal(p0.shape))
        same_counts = [len(t) for t in moved.event_times] == [len(t) for t in r.event_times]
        conv = r.convergence_time if r.convergence_time is not None else horizon
        early = _max_time_difference(moved, r, conv)
        whole = _max_time_difference(moved, r, horizon)
        floor = _max_time_difference(ulp, r, horizon)
        out.append({
            "claim": "SE(d) invariance", "trigger": name, "value": early,
            "holds": bool(same_counts and early <= INVARIANCE_TOL),
            "detail": f"random rotation and translation (‖b‖ = {np.linalg.norm(shift):.1f}) of p(0): same event "
                      f"counts: {same_counts}; event times up to convergence (t <= {conv:.3f} s) differ by at "
                      f"most {early:.2e} s; over the whole horizon by {whole:.2e} s, against {floor:.2e} s from "
                      f"a one-ulp perturbation of p(0) (roundoff amplified by the event map)",
        })
    return out


def _max_time_difference(a: SimulationResult, b: SimulationResult, until: float) -> float:
    """Largest difference of matching event times up to ``until`` (inf if the counts differ there)."""
    worst = 0.0
    for ta, tb in zip(a.event_times, b.event_times):
        ta, tb = ta[ta <= until], tb[tb <= until]
        if len(ta) != len(tb):
            return float("inf")
        if len(ta):
            worst = max(worst, float(np.abs(ta - tb).max()))
    return worst


def claims_markdown(claims: list[dict], header: str = "") -> str:
    lines = [header, "", "| claim | trigger | value | holds | detail |", "|---|---|---|---|---|"]
    for c in claims:
        lines.append(f"| {c['claim']} | {c['trigger']} | {c['value']:.4g} | {'yes' if c['holds'] else '**no**'} "
                     f"| {c['detail']} |")
    return "\n".join(lines) + "\n"
