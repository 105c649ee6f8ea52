"""``formation-env reproduce``: the paper's Figs. 2-7 and its claims, checked."""

from __future__ import annotations

import json

from .common import seed_type

HELP = "write PNG counterparts of the paper's Figs. 2-7 and claims.md / claims.json on its scenario"
#: The longest --horizon (s) whose exact runs all reach it within simulate()'s default event budget
#: (measured: the centralized run, the first to run out, stops at t = 1028 s; the others at
#: 1414-2340 s). Past it the figures and claims would describe runs that stopped short.
MAX_HORIZON = 1000.0


def add_arguments(p) -> None:
    p.add_argument("--out", default="paper_figures", help="output directory")
    p.add_argument("--horizon", type=float, default=3.0, help="simulated time (s)")
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the invariance check's rotation")


def run(args) -> int:
    from experiments.paper import figures as plots
    from experiments.paper.claims import PAPER_TRIGGERS, check_claims, claims_markdown
    from experiments.paper.sampled import compare_sampled, sampled_markdown
    from formation_env.core import simulate

    from .common import check_output_dir, check_positive, need_matplotlib

    need_matplotlib("reproduce")

    check_positive(horizon=args.horizon)
    if args.horizon > MAX_HORIZON:
        raise ValueError(
            f"--horizon must be at most {MAX_HORIZON:g} s (the paper's runs fire for ever after "
            f"convergence and stop at the event budget past it), got {args.horizon:g}"
        )
    out = check_output_dir(args.out, "--out")  # (before the runs, not after)
    results = {}
    for name in PAPER_TRIGGERS:
        results[name] = r = simulate("double_tetrahedron", name, args.horizon)
        if r.status != "ok":  # figures and claims of a run that stopped short would mislead
            raise ValueError(
                f"--horizon {args.horizon:g}: the exact {name} run stopped at t = {r.end_time:.6g} "
                f"({r.status}: {r.message}); choose a shorter --horizon"
            )
    written = [
        plots.plot_trajectories(results["centralized"], out / "fig2_trajectories_centralized.png"),
        plots.plot_errors(results["centralized"], out / "fig3_errors_centralized.png"),
        plots.plot_centralized_staleness(results["centralized"], out / "fig4_staleness_centralized.png"),
        plots.plot_trajectories(results["distributed"], out / "fig5_trajectories_distributed.png"),
        plots.plot_events_and_errors(results["distributed"], out / "fig6_distributed.png"),
        plots.plot_events_and_errors(results["modified"], out / "fig7_modified.png"),
    ]
    claims = check_claims("double_tetrahedron", args.horizon, args.seed, results=results)
    sampled = compare_sampled("distributed", horizon=args.horizon)
    summary = {name: {"params": r.trigger.params, **r.metrics} for name, r in results.items()}
    (out / "claims.json").write_text(
        json.dumps({"horizon": args.horizon, "claims": claims, "runs": summary, "sampled_vs_exact": sampled}, indent=2)
        + "\n"
    )
    md = [
        claims_markdown(
            claims,
            f"# The paper's claims on its scenario (double tetrahedron, horizon {args.horizon} s, exact simulator)",
        ),
        "## Runs",
        "",
        "| trigger | events | events to convergence | convergence time (s) | min inter-event (s) |",
        "|---|---|---|---|---|",
    ]
    for name, m in summary.items():
        md.append(
            f"| {name} | {sum(m['events_per_agent'])} {m['events_per_agent']} | "
            f"{sum(m['events_to_convergence'])} | {m['convergence_time']:.4f} | "
            f"{m['min_inter_event_time']:.4g} |"
        )
    md += [
        "",
        "The centralized trigger costs n events per firing (every agent updates).",
        "",
        "## Sampled environment against the exact simulator",
        "",
        sampled_markdown(sampled, "distributed", args.horizon),
    ]
    (out / "claims.md").write_text("\n".join(md))
    for c in claims:
        print(f"{'ok  ' if c['holds'] else 'FAIL'} {c['claim']} [{c['trigger']}]: {c['detail']}")
    print("wrote", ", ".join(str(p) for p in written + [out / "claims.json", out / "claims.md"]))
    return 0 if all(c["holds"] for c in claims) else 1
