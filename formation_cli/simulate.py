"""``formation-env simulate``: one exact event-driven run, as a table or JSON."""

from __future__ import annotations

import json

import numpy as np

from .common import add_formation_arguments, load_formation, seed_type

HELP = "simulate the event-triggered formation exactly (no time grid) and print docs/model.md's metrics"


def add_arguments(p) -> None:
    from formation_env.core import TRIGGER_NAMES

    add_formation_arguments(p)
    p.add_argument("--trigger", choices=TRIGGER_NAMES, default="distributed")
    p.add_argument("--gamma", type=float, default=None, help="gamma in (0, 1) (paper: 0.6 centralized, 0.8 others)")
    p.add_argument("--a", type=float, default=None, help="a in (0, 1) (paper: 0.6)")
    p.add_argument("--v", type=float, default=None, help="v > 0 of the modified trigger (paper: 1)")
    p.add_argument("--theta", type=float, default=None, help="theta > 0 of the modified trigger (paper: 10)")
    p.add_argument("--period", type=float, default=None, help="period (s) of the periodic trigger (default 0.01)")
    p.add_argument("--sigma", type=float, default=None, help="sigma in (0, 1) of the margin trigger (default 0.14)")
    p.add_argument(
        "--eps",
        type=float,
        default=None,
        help="offset eps >= 0 of the deadband and margin triggers (default 0: the paper's and the margin rule)",
    )
    p.add_argument("--horizon", type=float, default=3.0, help="end time (s)")
    p.add_argument(
        "--init",
        choices=["formation", "perturbed"],
        default=None,
        help="start: the formation's initial_positions (default when it has them) or a perturbed target",
    )
    p.add_argument("--noise", type=float, default=0.3, help="perturbation scale, fraction of the mean distance")
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the perturbation")
    p.add_argument("--convergence-tol", type=float, default=1e-3)
    p.add_argument("--json", action="store_true", help="print one JSON object (metrics and event_times)")


def trigger_params(args) -> dict:
    """The trigger's parameters given on the command line (None: the paper's default)."""
    from formation_env.core import PAPER_PARAMETERS

    given = {k: getattr(args, k) for k in PAPER_PARAMETERS[args.trigger]}
    flags = ("gamma", "a", "v", "theta", "period", "sigma", "eps")
    stray = [k for k in flags if k not in given and getattr(args, k) is not None]
    if stray:
        raise ValueError(f"the {args.trigger} trigger takes {sorted(given)}, not --{', --'.join(stray)}")
    return {k: v for k, v in given.items() if v is not None}


def start_positions(args, formation):
    init = args.init or ("formation" if formation.initial_positions is not None else "perturbed")
    if init == "formation":
        if formation.initial_positions is None:
            raise ValueError(f"formation {formation.name!r} has no initial_positions; use --init perturbed")
        return formation.initial_positions
    return formation.perturbed_positions(np.random.default_rng(args.seed), args.noise)


def run(args) -> int:
    from formation_env.core import simulate

    f = load_formation(args)
    result = simulate(
        f,
        args.trigger,
        args.horizon,
        start_positions(args, f),
        convergence_tol=args.convergence_tol,
        **trigger_params(args),
    )
    m = result.metrics
    if args.json:
        out = {
            "formation": f.name,
            "trigger": args.trigger,
            "params": result.trigger.params,
            "horizon": args.horizon,
            "status": result.status,
            "message": result.message,
            **m,
            "event_times": [t.tolist() for t in result.event_times],
        }
        print(json.dumps(out))
        return 0 if result.status == "ok" else 1
    print(
        f"{args.trigger} trigger on {f.name} (n={f.n}, dim={f.dim}), horizon {args.horizon} s, "
        f"params {result.trigger.params}"
    )
    if result.status != "ok":
        print(f"  stopped: {result.status}: {result.message}")
    rows = [("agent", "events", "to conv.", "min gap (s)")]
    conv = m["events_to_convergence"] or [None] * f.n
    for i, times in enumerate(result.event_times):
        gap = f"{np.diff(times).min():.4g}" if len(times) > 1 else "-"
        rows.append((str(i), str(m["events_per_agent"][i]), str(conv[i] if conv[i] is not None else "-"), gap))
    widths = [max(len(r[c]) for r in rows) for c in range(4)]
    for r in rows:
        print("  " + "  ".join(x.rjust(w) for x, w in zip(r, widths)))
    for key in ("convergence_time", "min_inter_event_time", "final_error_norm", "centroid_drift", "control_effort"):
        print(f"  {key:22s} {m[key]}")
    print(f"  {'total events':22s} {sum(m['events_per_agent'])}")
    return 0 if result.status == "ok" else 1
