"""``formation-env bench``: throughput, memory and the simulator against their peers, in one run."""

from __future__ import annotations

import json
import sys

HELP = "benchmark the environments and the simulator against mpe2, VMAS and solve_ivp (ratios in one run)"


def add_arguments(p) -> None:
    p.add_argument("--seconds", type=float, default=1.0, help="minimum time per measurement (each repeated 3x)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    from formation_env.bench import format_report, run_benchmarks

    if not args.seconds > 0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    res = run_benchmarks(args.seconds, progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(json.dumps(res, indent=2) if args.json else format_report(res))
    return 0
