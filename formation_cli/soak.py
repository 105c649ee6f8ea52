"""``formation-env soak``: the vector env under random triggers for a while; counts what long runs break."""

from __future__ import annotations

import json
import sys

from .common import add_formation_arguments, check_output_file, load_formation, seed_type

HELP = (
    "drive FormationVecEnv with random triggers, auto-reset, perturbed starts and local frames for --seconds; "
    "report agent-steps, episodes, divergences, non-finite values and resident memory"
)


def add_arguments(p) -> None:
    add_formation_arguments(p)
    p.add_argument("--seconds", type=float, default=60.0, help="wall-clock budget (s)")
    p.add_argument("--num-envs", type=int, default=64, help="copies stepped together")
    p.add_argument("--observation", choices=["raw", "invariant"], default="raw")
    p.add_argument("--init-noise", type=float, default=0.3, help="perturbation, fraction of the mean desired distance")
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the starts and of the random triggers")
    p.add_argument("--markdown", metavar="FILE", help="also write the report as a markdown table")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def run(args) -> int:
    from experiments.bench.soak import check_num_envs, soak, soak_markdown

    formation = load_formation(args)
    kwargs = {"formation": formation, "observation": args.observation, "init_noise": args.init_noise}
    check_num_envs(args.num_envs, "--num-envs", init="perturbed", local_frames=True, **kwargs)  # (soak's own env)
    markdown = check_output_file(args.markdown, "--markdown", (".md",))
    report = soak(
        args.seconds,
        num_envs=args.num_envs,
        seed=args.seed,
        **kwargs,
        progress=lambda msg: print(msg, file=sys.stderr, flush=True),
    )
    table = soak_markdown(report)
    if markdown is not None:
        markdown.write_text("# Soak run\n\nWritten by `formation-env soak " + " ".join(sys.argv[2:]) + "`.\n\n" + table)
    print(json.dumps(report, indent=2) if args.json else table, end="" if not args.json else "\n")
    return 0 if report["nonfinite_observations"] == 0 and report["nonfinite_rewards"] == 0 else 1
