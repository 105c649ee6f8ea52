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
    "double": "formation_cli.double",
    "robustness": "formation_cli.robustness",
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="formation-env", description="Event-triggered rigid formation control.")
    sub = parser.add_subparsers(dest="command", required=True)
    from .common import flags_of, remove_created_dirs

    modules = {}
    for name, module in COMMANDS.items():
        mod = importlib.import_module(module)
        modules[name] = mod
        command = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(command)
        command.set_defaults(_flags=flags_of(command))  # (messages name flags, not fields: common.flags_in_errors)
    args = parser.parse_args(argv)

    try:
        return modules[args.command].run(args)
    except (ValueError, TypeError) as exc:  # (json.JSONDecodeError is a ValueError)
        remove_created_dirs()
        if _is_numeric_failure(exc):
            raise  # numpy's LinAlgError is a ValueError, but no user mistake: keep its traceback
        print(f"formation-env {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        remove_created_dirs()
        if not _names_a_given_path(exc, args):
            raise  # a file the user did not name: a bug, keep its traceback
        print(f"formation-env {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BaseException:
        remove_created_dirs()
        raise


def _is_numeric_failure(exc: Exception) -> bool:
    """A failure of the numerics (numpy's ``LinAlgError``), not a bad argument."""
    import numpy as np

    return isinstance(exc, np.linalg.LinAlgError)


def _names_a_given_path(exc: OSError, args: argparse.Namespace) -> bool:
    """Whether ``exc`` is about a path given on the command line (or one inside a given folder)."""
    import os

    given = [os.path.abspath(v) for v in vars(args).values() if isinstance(v, str) and v]
    given += [
        os.path.abspath(x)
        for v in vars(args).values()
        if isinstance(v, (list, tuple))
        for x in v
        if isinstance(x, str) and x
    ]
    for name in (exc.filename, exc.filename2):
        if isinstance(name, (str, os.PathLike)):
            path = os.path.abspath(os.fspath(name))
            if any(path == g or path.startswith(g.rstrip(os.sep) + os.sep) for g in given):
                return True
    return False


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
