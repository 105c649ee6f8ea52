"""The sampled environment against the exact simulator, for the paper's triggers."""

from __future__ import annotations

from baselines.policies import make_policy
from baselines.rollout import run_episode
from formation_env.core import resolve_formation, simulate

__all__ = ["compare_sampled", "sampled_markdown"]


def compare_sampled(
    trigger: str = "distributed",
    dts=(0.001, 0.002, 0.005, 0.01, 0.02),
    formation="double_tetrahedron",
    horizon: float = 3.0,
) -> list[dict]:
    """One row for the exact run and one per sampling period ``dt``.

    Each row: ``source``, ``dt``, total events over the horizon, total events up
    to convergence, convergence time, its relative difference to the exact one,
    and the minimum inter-event time (never below dt when sampled).
    """
    f = resolve_formation(formation)
    exact = simulate(f, trigger, horizon).metrics
    rows = [{"source": "exact", "dt": None, **_summary(exact), "convergence_time_rel_diff": 0.0}]
    for dt in dts:
        steps = int(round(horizon / dt))
        m = run_episode(make_policy(trigger), seed=0, formation=f, dt=dt, max_cycles=steps)
        row = {"source": "sampled env", "dt": dt, **_summary(m)}
        ct, ce = m["convergence_time"], exact["convergence_time"]
        row["convergence_time_rel_diff"] = None if ct is None or ce is None else (ct - ce) / ce
        rows.append(row)
    return rows


def _summary(m: dict) -> dict:
    return {
        "events": sum(m["events_per_agent"]),
        "events_to_convergence": None if m["events_to_convergence"] is None else sum(m["events_to_convergence"]),
        "convergence_time": m["convergence_time"],
        "min_inter_event_time": m["min_inter_event_time"],
    }


def sampled_markdown(rows: list[dict], trigger: str, horizon: float) -> str:
    out = [
        f"{trigger} trigger on the paper's scenario, horizon {horizon} s: exact simulator against the "
        "sampled environment (the baseline policy acting every dt from observations). No sampled "
        "inter-event time can be below dt.",
        "",
        "| source | dt (s) | events | events to convergence | convergence time (s) | vs exact | min inter-event (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rel = r["convergence_time_rel_diff"]
        out.append(
            f"| {r['source']} | {r['dt'] if r['dt'] is not None else '-'} | {r['events']} | "
            f"{r['events_to_convergence']} | {r['convergence_time']:.4f} | "
            f"{'-' if rel is None else f'{rel:+.1%}'} | {r['min_inter_event_time']:.4g} |"
        )
    return "\n".join(out) + "\n"
