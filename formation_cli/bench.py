"""``formation-env bench``: throughput, memory and the simulator against their peers, in one run."""

from __future__ import annotations

import json
import sys

HELP = "benchmark the environments and the simulator against mpe2, VMAS and solve_ivp (ratios in one run)"

#: The sections ``--section`` can pick.
SECTIONS = ("main", "scale")


def add_arguments(p) -> None:
    p.add_argument("--seconds", type=float, default=1.0, help="minimum time per measurement (each repeated 3x)")
    p.add_argument("--section", choices=SECTIONS, default="main",
                   help="main: throughput against the peers; scale: formations at n = 10, 100, 1000")
    p.add_argument("--sizes", default=None,
                   help="comma-separated formation sizes for --section scale (default 10,100,1000)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _sizes(text: str | None) -> tuple[int, ...]:
    from formation_env.bench import SCALE_SIZES

    if text is None:
        return SCALE_SIZES
    try:
        sizes = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise ValueError(f"--sizes must be comma-separated integers, got {text!r}") from None
    if not sizes or min(sizes) < 4:
        raise ValueError(f"--sizes must be integers >= 4 (a 3-D formation needs 4 agents), got {text!r}")
    return sizes


def run(args) -> int:
    from formation_env.bench import format_report, format_scale, run_benchmarks, run_scale

    if not args.seconds > 0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    if args.section == "scale":
        res = run_scale(_sizes(args.sizes), progress=say)
        print(json.dumps(res, indent=2) if args.json else format_scale(res))
        return 0
    if args.sizes is not None:
        raise ValueError("--sizes applies only to --section scale")
    res = run_benchmarks(args.seconds, progress=say)
    print(json.dumps(res, indent=2) if args.json else format_report(res))
    return 0
