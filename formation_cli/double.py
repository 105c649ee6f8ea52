"""``formation-env double``: the double integrator's sweep (gamma x damping), its table, heatmap and figures."""

from __future__ import annotations

import json

HELP = (
    "sweep the paper's distributed rule transferred to the double integrator over gamma x damping (exact "
    "simulator), write a table, a heatmap and reproduce-style figures of one run per damping mode"
)


def add_arguments(p) -> None:
    from experiments.double_integrator import SweepArgs

    from .common import add_dataclass_arguments

    p.add_argument("--out", default="docs/double", help="output directory")
    p.add_argument("--figure-horizon", type=float, default=30.0, help="simulated time of the figures' runs (s)")
    add_dataclass_arguments(p, SweepArgs)


def run(args) -> int:
    import numpy as np

    from experiments.double_integrator import SweepArgs, figure_runs, run_sweep, sweep_markdown
    from experiments.paper import figures as plots

    from .common import check_output_dir, check_positive, dataclass_from_args, need_matplotlib

    need_matplotlib("double")

    check_positive(figure_horizon=args.figure_horizon)
    sweep_args = dataclass_from_args(SweepArgs, args)
    out = check_output_dir(args.out, "--out")
    written = []
    runs = figure_runs(args.figure_horizon, sweep_args.seed, sweep_args.modes)
    for mode, r in runs.items():
        if r.status != "ok":
            raise ValueError(
                f"the figures' {mode}-damping run stopped at t = {r.end_time:.6g} ({r.status}: "
                f"{r.message}); choose another --figure-horizon"
            )
        what = f"double integrator, {mode} damping {r.damping:g} (k_v = {r.k_v:g}/s), transferred distributed rule"
        written += [
            plots.plot_trajectories(
                r,
                out / f"{mode}_trajectories.png",
                f"{what}: trajectories (centroid drift {r.metrics['centroid_drift']:.3g})",
            ),
            plots.plot_errors(r, out / f"{mode}_errors.png", f"{what}: distance errors"),
            plots.plot_velocities(r, out / f"{mode}_velocities.png", f"{what}: velocities"),
            plots.plot_events_and_errors(r, out / f"{mode}_events.png", what),
        ]
    rows = run_sweep(sweep_args)
    gammas, dampings = sweep_args.gammas, sweep_args.dampings
    cols = ("periodic", *gammas)
    panels = []
    for mode in sweep_args.modes:
        cell = {(r.damping, r.gamma): r for r in rows if r.mode == mode}
        grid = [[cell[(dmp, g if g != "periodic" else None)] for g in cols] for dmp in dampings]
        time_ = np.array([[np.nan if c.convergence_time is None else c.convergence_time for c in row] for row in grid])
        events = np.array(
            [[np.nan if c.events_to_convergence is None else c.events_to_convergence for c in row] for row in grid]
        )
        bad = lambda c: "".join(f"\n{k[0]}{v}" for k, v in sorted(c.statuses.items()) if k != "ok")  # noqa: E731
        panels += [
            {
                "values": time_,
                "title": f"{mode} damping: mean convergence time (s); converged/runs",
                "labels": [[f"{c.converged}/{c.runs}{bad(c)}" for c in row] for row in grid],
                "cbar": "s",
            },
            {
                "values": events,
                "title": f"{mode} damping: mean events to convergence",
                "labels": [
                    ["–" if c.events_to_convergence is None else f"{c.events_to_convergence:.0f}" for c in row]
                    for row in grid
                ],
                "log": True,
                "cbar": "events",
            },
        ]
    written.append(
        plots.plot_grid_heatmaps(
            panels,
            dampings,
            cols,
            out / "sweep_heatmap.png",
            "damping (k_v / sqrt(time_unit))",
            "rule (gamma; a = 0.6)",
            f"double integrator, transferred distributed rule, {1 + sweep_args.perturbed} starts per cell "
            "(grey: no run "
            f"converged within {sweep_args.horizon:g} s; d = diverged, z = zeno)",
        )
    )
    md = sweep_markdown(rows, sweep_args)
    md += (
        "\n## The figures' runs\n\n| damping mode | events | events to convergence | convergence time (s) | "
        "min inter-event (s) | mean-velocity drift | final velocity spread |\n|---|---|---|---|---|---|---|\n"
    )
    for mode, r in runs.items():
        m = r.metrics
        conv = m["convergence_time"]
        md += (
            f"| {mode} | {sum(m['events_per_agent'])} | "
            f"{'–' if conv is None else sum(m['events_to_convergence'])} | "
            f"{'–' if conv is None else f'{conv:.3f}'} | {m['min_inter_event_time']:.3g} | "
            f"{m['mean_velocity_drift']:.3g} | {m['final_velocity_spread']:.3g} |\n"
        )
    (out / "sweep.md").write_text(md)
    (out / "sweep.json").write_text(
        json.dumps(
            {
                "args": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(sweep_args).items()},
                "rows": [{**vars(r), "converged_fraction": r.converged_fraction} for r in rows],
                "figure_runs": {mode: r.metrics for mode, r in runs.items()},
            },
            indent=2,
        )
        + "\n"
    )
    print("wrote", ", ".join(str(p) for p in written + [out / "sweep.md", out / "sweep.json"]))
    return 0
