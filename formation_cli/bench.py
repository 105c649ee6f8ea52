"""``formation-env bench``: throughput, memory and the simulator against their peers, in one run."""

from __future__ import annotations

import json
import sys

HELP = ("benchmark the environments and the simulator against mpe2, VMAS and solve_ivp (ratios in one run); "
        "--section rllib: training throughput, SB3 vs RLlib's stock wrapper vs the batched adapter")

#: What ``--section`` may name.
SECTIONS = ("env", "rllib")


def add_arguments(p) -> None:
    p.add_argument("--section", choices=SECTIONS, default="env",
                   help="env: environment steps and the simulator (default); rllib: PPO training throughput "
                        "(needs the rllib extra)")
    p.add_argument("--seconds", type=float, default=1.0, help="env: minimum time per measurement (each repeated 3x)")
    p.add_argument("--timesteps", type=int, default=None,
                   help="rllib: agent-steps of training per row (default: baselines.bench_rllib.BENCH_ARGS)")
    p.add_argument("--runners", type=int, nargs="+", default=[0, 2],
                   help="rllib: env-runner counts to measure (default: 0 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    if args.section == "rllib":
        return _run_rllib(args)
    from formation_env.bench import format_report, run_benchmarks

    if not args.seconds > 0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    res = run_benchmarks(args.seconds, progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(json.dumps(res, indent=2) if args.json else format_report(res))
    return 0


def _run_rllib(args) -> int:
    try:
        import ray.rllib  # noqa: F401
    except ImportError:
        raise ValueError("--section rllib needs Ray RLlib: pip install -e '.[rllib,train]' in its own virtual "
                         "environment (RLlib pins gymnasium)") from None
    from baselines.bench_rllib import BENCH_ARGS, format_training_report, run_training_benchmarks

    timesteps = BENCH_ARGS.timesteps if args.timesteps is None else args.timesteps
    if isinstance(timesteps, bool) or timesteps <= 0:
        raise ValueError(f"--timesteps must be a positive integer, got {timesteps}")
    bad = [r for r in args.runners if r < 0]
    if bad:
        raise ValueError(f"--runners must be non-negative integers, got {bad[0]}")
    res = run_training_benchmarks(timesteps, tuple(args.runners),
                                  progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(json.dumps(res, indent=2) if args.json else format_training_report(res))
    return 0
