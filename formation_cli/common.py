"""Arguments shared by several subcommands."""

from __future__ import annotations

import argparse


def add_formation_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--formation", default="double_tetrahedron", help="library name or a formation JSON file")
    parser.add_argument("--n", type=int, default=None, help="number of agents (random_2d / random_3d only)")
    parser.add_argument("--formation-seed", type=int, default=0, help="seed of a random formation")


def load_formation(args):
    from formation_env.core import FORMATION_NAMES, make_formation, resolve_formation

    if args.formation in FORMATION_NAMES:
        kwargs = {"n": args.n, "seed": args.formation_seed} if args.formation.startswith("random") else {}
        return make_formation(args.formation, **kwargs)
    if args.n is not None:
        raise ValueError(f"--n applies only to random_2d / random_3d, not {args.formation!r}")
    return resolve_formation(args.formation)
