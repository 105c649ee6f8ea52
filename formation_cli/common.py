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


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls) -> None:
    """One flag per field of a dataclass (``--snake-case``), typed from its default, help from ``metadata``.

    Tuples take one or more values; booleans take ``--flag`` / ``--no-flag``.
    """
    import dataclasses

    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        help_ = f.metadata.get("help", "")
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_)
        elif isinstance(default, tuple):
            kind = type(default[0]) if default else str
            parser.add_argument(flag, nargs="+", type=kind, default=default, dest=f.name,
                                help=f"{help_} (default: {' '.join(map(str, default))})")
        else:
            parser.add_argument(flag, type=type(default), default=default, dest=f.name,
                                help=f"{help_} (default: {default})")


def dataclass_from_args(cls, args: argparse.Namespace):
    """The dataclass ``cls`` built from the parsed flags of :func:`add_dataclass_arguments`."""
    import dataclasses

    return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})
