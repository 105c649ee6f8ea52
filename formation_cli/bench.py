"""``formation-env bench``: throughput, memory and the simulator against their peers, in one run."""

from __future__ import annotations

import json
import sys

HELP = (
    "benchmark the environments and the simulator against mpe2, VMAS and solve_ivp (ratios in one run); "
    "--section rllib: training throughput, SB3 vs RLlib's stock wrapper vs the batched adapter"
)

#: The sections ``--section`` can pick.
SECTIONS = ("main", "scale", "rllib", "options")


def add_arguments(p) -> None:
    p.add_argument(
        "--section",
        choices=SECTIONS,
        default="main",
        help="main: environment steps and the simulator against the peers (default); scale: formations "
        "at n = 10, 100, 1000; rllib: PPO training throughput (needs the rllib extra); options: the "
        "cost of each dynamics/sensing/actuation option against the paper's setting",
    )
    p.add_argument(
        "--seconds", type=float, default=1.0, help="main, options: minimum time per measurement (each repeated 3x)"
    )
    p.add_argument("--sizes", default=None, help="scale: comma-separated formation sizes (default 10,100,1000)")
    p.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help="rllib: agent-steps of training per row (default: experiments.bench.training.BENCH_ARGS)",
    )
    p.add_argument(
        "--runners", type=int, nargs="+", default=None, help="rllib: env-runner counts to measure (default: 0 2)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _sizes(text: str | None) -> tuple[int, ...]:
    from experiments.bench.envs import SCALE_SIZES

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
    stray = [
        flag
        for flag, value, section in (
            ("--sizes", args.sizes, "scale"),
            ("--timesteps", args.timesteps, "rllib"),
            ("--runners", args.runners, "rllib"),
        )
        if value is not None and args.section != section
    ]
    if stray:
        raise ValueError(f"{stray[0]} does not apply to --section {args.section}")
    if args.section == "rllib":
        return _run_rllib(args)
    from experiments.bench.envs import (
        format_options,
        format_report,
        format_scale,
        run_benchmarks,
        run_options,
        run_scale,
    )

    if not args.seconds > 0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    if args.section == "scale":
        res = run_scale(_sizes(args.sizes), progress=say)
        print(json.dumps(res, indent=2) if args.json else format_scale(res))
        return 0
    if args.section == "options":
        res = run_options(seconds=args.seconds, progress=say)
        print(json.dumps(res, indent=2) if args.json else format_options(res))
        return 0
    res = run_benchmarks(args.seconds, progress=say)
    print(json.dumps(res, indent=2) if args.json else format_report(res))
    return 0


def _run_rllib(args) -> int:
    try:
        import ray.rllib  # noqa: F401
    except ImportError:
        raise ValueError(
            "--section rllib needs Ray RLlib: pip install -e '.[rllib,train]' in its own virtual "
            "environment (RLlib pins gymnasium)"
        ) from None
    from experiments.bench.training import BENCH_ARGS, format_training_report, run_training_benchmarks

    timesteps = BENCH_ARGS.timesteps if args.timesteps is None else args.timesteps
    if isinstance(timesteps, bool) or timesteps <= 0:
        raise ValueError(f"--timesteps must be a positive integer, got {timesteps}")
    runners = (0, 2) if args.runners is None else tuple(args.runners)
    bad = [r for r in runners if r < 0]
    if bad:
        raise ValueError(f"--runners must be non-negative integers, got {bad[0]}")
    res = run_training_benchmarks(timesteps, runners, progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(json.dumps(res, indent=2) if args.json else format_training_report(res))
    return 0
