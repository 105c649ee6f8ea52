"""The ``formation-env`` command line.

It sits at the top of the dependency graph: it imports :mod:`formation_env`
and :mod:`baselines`; neither imports it. Each subcommand module has
``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ["main"]

#: Subcommand name -> module (imported only when that subcommand runs).
COMMANDS = {
    "rollout": "formation_cli.rollout",
    "simulate": "formation_cli.simulate",
    "reproduce": "formation_cli.reproduce",
    "compare-sampled": "formation_cli.compare_sampled",
    "bench": "formation_cli.bench",
    "train": "formation_cli.train",
    "evaluate": "formation_cli.evaluate",
    "soak": "formation_cli.soak",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="formation-env", description="Event-triggered rigid formation control.")
    sub = parser.add_subparsers(dest="command", required=True)
    modules = {}
    for name, module in COMMANDS.items():
        mod = importlib.import_module(module)
        modules[name] = mod
        mod.add_arguments(sub.add_parser(name, help=mod.HELP, description=mod.HELP))
    args = parser.parse_args(argv)
    try:
        return modules[args.command].run(args)
    except (ValueError, TypeError) as exc:
        print(f"formation-env {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
