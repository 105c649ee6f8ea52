"""``formation-env compare-sampled``: the sampled baseline beside the exact simulator."""

from __future__ import annotations

import json

HELP = "compare a paper trigger in the sampled environment (several dt) with the exact simulator"


def add_arguments(p) -> None:
    p.add_argument("--trigger", choices=["centralized", "distributed", "modified"], default="distributed")
    p.add_argument("--dt", type=float, nargs="+", default=[0.001, 0.002, 0.005, 0.01, 0.02])
    p.add_argument("--horizon", type=float, default=3.0)
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    from experiments.paper.sampled import compare_sampled, sampled_markdown
    from formation_env.config import MAX_CYCLES

    from .common import check_positive

    check_positive(dt=args.dt, horizon=args.horizon)
    for dt in args.dt:
        steps = args.horizon / dt
        if steps < 1:
            raise ValueError(f"--dt {dt} is longer than --horizon {args.horizon}: not one step to take")
        if steps > MAX_CYCLES:
            raise ValueError(
                f"--dt {dt:g} over --horizon {args.horizon:g} is {steps:.3g} steps, more than the "
                f"environment's MAX_CYCLES = {MAX_CYCLES:.0e}"
            )
    rows = compare_sampled(args.trigger, args.dt, horizon=args.horizon)
    print(json.dumps(rows) if args.json else sampled_markdown(rows, args.trigger, args.horizon))
    return 0
