"""The margin rule in continuous time: its minimum inter-event time across formations and starts (Zeno).

The margin rule ``-g_i . u_i <= sigma |g_i|^2`` (:func:`formation_env.core.events.margin`) keeps
``dV/dt <= -sigma sum_i |g_i|^2`` while no agent fires; whether its events can accumulate (Zeno) is not
proved (docs/margin.md). This measures it with the exact simulator, which has no time grid: for every
library shape and ``starts`` perturbed starts of each, the smallest gap between two events of one agent
over the run, in the formation's time unit (``gap * mean_k d_k^2``, so shapes of any size compare), beside
the paper's distributed trigger on the same starts::

    python -m experiments.margin                       # every library shape, 100 starts, prints markdown
    python -m experiments.margin --out docs/margin_zeno.md
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from formation_env.core import FORMATION_NAMES, make_formation, simulate

#: Shapes surveyed: the library's fixed shapes and one random formation of each dimension.
SHAPES = tuple(n for n in FORMATION_NAMES if not n.startswith("random")) + ("random_2d", "random_3d")


@dataclass
class ZenoArgs:
    """Arguments of the survey."""

    sigma: float = 0.14
    """the margin (the paper's guarantee at its gamma = 0.8, a = 0.6)"""
    starts: int = 100
    """perturbed starts per shape (seeds 0, 1, ...)"""
    init_noise: float = 0.3
    """perturbation, fraction of the mean desired distance"""
    horizon_units: float = 24.0
    """simulated time per run in time units (``t * mean_k d_k^2``: 6 s on the paper's scenario)"""
    shapes: tuple[str, ...] = field(default=SHAPES)
    """formations surveyed"""


def survey(args: ZenoArgs, progress=None) -> list[dict]:
    """Per shape and trigger (``margin``, ``distributed``): runs, statuses, converged runs, and the minimum
    inter-event time over all runs in seconds and in time units."""
    rows = []
    for name in args.shapes:
        f = make_formation(name)
        horizon = args.horizon_units / f.time_unit
        for trigger, params in (("margin", {"sigma": args.sigma}), ("distributed", {})):
            gaps, statuses, converged = [], {}, 0
            for seed in range(args.starts):
                p0 = f.perturbed_positions(np.random.default_rng(seed), args.init_noise)
                r = simulate(f, trigger, horizon, p0=p0, **params)
                statuses[r.status] = statuses.get(r.status, 0) + 1
                converged += r.metrics["convergence_time"] is not None
                if r.metrics["min_inter_event_time"] is not None:
                    gaps.append(r.metrics["min_inter_event_time"])
            gap = float(min(gaps)) if gaps else None
            rows.append(
                dict(
                    shape=name,
                    n=f.n,
                    dim=f.dim,
                    trigger=trigger,
                    runs=args.starts,
                    statuses=statuses,
                    converged=converged,
                    min_gap_s=gap,
                    min_gap_units=None if gap is None else gap * f.time_unit,
                )
            )
            if progress:
                progress(f"{name} {trigger}: min gap {gap} s, {converged}/{args.starts} converged, {statuses}")
    return rows


def markdown(rows: list[dict], args: ZenoArgs, seconds: float) -> str:
    out = [
        f"# The margin rule's minimum inter-event time (exact simulator, sigma = {args.sigma:g})",
        "",
        f"`python -m experiments.margin` ({seconds:.0f} s): every shape with {args.starts} perturbed starts "
        f"(init_noise {args.init_noise}, seeds 0-{args.starts - 1}), {args.horizon_units:g} time units each "
        "(`t * mean_k d_k^2`), continuous time (no grid, so no dt floor). `min gap` is the smallest time between "
        "two events of one agent over every run, in time units; the paper's distributed trigger on the same "
        "starts beside it.",
        "",
        "| shape | n | d | margin: min gap | margin: converged | paper: min gap | paper: converged |",
        "|---|---|---|---|---|---|---|",
    ]
    by = {(r["shape"], r["trigger"]): r for r in rows}
    for name in args.shapes:
        m, p = by[(name, "margin")], by[(name, "distributed")]

        def gap(r):
            return "–" if r["min_gap_units"] is None else f"{r['min_gap_units']:.3g}"

        out.append(
            f"| {name} | {m['n']} | {m['dim']} | {gap(m)} | {m['converged']}/{m['runs']} | {gap(p)} | "
            f"{p['converged']}/{p['runs']} |"
        )
    bad = [r for r in rows if set(r["statuses"]) - {"ok"}]
    out += [
        "",
        "Every run ended `ok`."
        if not bad
        else "Runs not ending `ok`: " + "; ".join(f"{r['shape']} {r['trigger']} {r['statuses']}" for r in bad),
    ]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sigma", type=float, default=ZenoArgs.sigma)
    parser.add_argument("--starts", type=int, default=ZenoArgs.starts)
    parser.add_argument("--out", help="write the markdown here (default: stdout)")
    cli = parser.parse_args(argv)
    if not 0.0 < cli.sigma < 1.0:
        parser.error(f"--sigma must be a margin in (0, 1), got {cli.sigma}")
    if cli.starts < 1:
        parser.error(f"--starts must be a positive integer, got {cli.starts}")
    args = ZenoArgs(sigma=cli.sigma, starts=cli.starts)
    begun = time.perf_counter()
    rows = survey(args, progress=lambda text: print(text, file=sys.stderr, flush=True))
    text = markdown(rows, args, time.perf_counter() - begun)
    if cli.out:
        with open(cli.out, "w") as fh:
            fh.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
