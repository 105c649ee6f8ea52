"""What the ``python -m experiments.<name>`` scripts share: their arguments from a dataclass, their CSV logs."""

from __future__ import annotations

import argparse
import csv
import dataclasses
from pathlib import Path

__all__ = ["parse_dataclass", "write_rows"]


def parse_dataclass(cls, argv, description: str):
    """An instance of the dataclass ``cls`` from command-line flags, one per field (``--field-name``): a
    bool is ``--x / --no-x``, a tuple takes one or more values of its default's element type, anything else
    one value of its default's type. The dataclass's own checks (``__post_init__``) run on the result; a
    value they refuse is a usage error naming it."""
    parser = argparse.ArgumentParser(description=description)
    defaults = cls()
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        value = getattr(defaults, f.name)
        if isinstance(value, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=value)
        elif isinstance(value, tuple):
            kind = type(value[0]) if value else str
            parser.add_argument(flag, nargs="+", type=kind, default=value)
        else:
            parser.add_argument(flag, type=type(value), default=value)
    cli = vars(parser.parse_args(argv))
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in cli.items()})
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))


def write_rows(path: Path, rows: list[dict]) -> None:
    """``rows`` as a CSV with the union of their keys as columns, in first-seen order (rewritten each time)."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with Path(path).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, keys)
        writer.writeheader()
        writer.writerows(rows)
