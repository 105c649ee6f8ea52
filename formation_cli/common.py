"""Arguments shared by several subcommands."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import tempfile
from pathlib import Path

#: Image formats ``--out`` may name (``matplotlib.image.imsave`` writes each;
#: others, e.g. ``.tif`` or ``.raw``, fail inside it after the work is done).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tiff", ".webp", ".pdf", ".svg", ".eps", ".ps")


def need_matplotlib(what: str) -> None:
    """Refuse now, before any work, a command that will draw (``what``) when matplotlib is missing: a
    ``ValueError`` the command line prints as one line, naming the extra to install."""
    from experiments.figures import require_matplotlib

    try:
        require_matplotlib()
    except ImportError as exc:
        raise ValueError(f"{what} draws figures: {exc}") from None


def seed_type(text: str) -> int:
    """argparse ``type`` of a seed: a non-negative integer (argparse names the flag in its error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {value}")
    return value


#: Folders that output checks created in this process: removed again (when still empty) if the command fails.
CREATED_DIRS: list[Path] = []


def remove_created_dirs() -> None:
    """Remove the folders :func:`check_output_dir` / :func:`check_output_file` made, deepest first, if empty."""
    while CREATED_DIRS:
        folder = CREATED_DIRS.pop()
        try:
            folder.rmdir()
        except OSError:  # not empty (the command wrote into it) or already gone
            pass


def add_formation_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--formation", default="double_tetrahedron", help="library name or a formation JSON file")
    parser.add_argument("--n", type=int, default=None, help="number of agents (random_2d / random_3d only)")
    parser.add_argument(
        "--formation-seed",
        type=seed_type,
        default=None,
        help="seed of a random formation (random_2d / random_3d only; default 0)",
    )


def load_formation(args):
    """The formation of ``--formation``/``--n``/``--formation-seed``; a flag that does not apply is refused."""
    from formation_env.core import FORMATION_NAMES, make_formation, resolve_formation

    if args.formation in FORMATION_NAMES:
        kwargs = {} if args.n is None else {"n": args.n}  # (a fixed shape refuses n: make_formation says so)
        if args.formation_seed is not None:
            if not args.formation.startswith("random"):
                raise ValueError(f"--formation-seed applies only to random_2d / random_3d, not {args.formation!r}")
            kwargs["seed"] = args.formation_seed
        return make_formation(args.formation, **kwargs)
    for flag, value in (("--n", args.n), ("--formation-seed", args.formation_seed)):
        if value is not None:
            raise ValueError(
                f"{flag} {value} applies only to random_2d / random_3d, not {args.formation!r} "
                "(a spec random_3d:N:SEED or a JSON file carries its own)"
            )
    if os.path.isdir(args.formation):
        raise ValueError(
            f"--formation {args.formation!r} is a directory; expected a library name or a formation JSON file"
        )
    return resolve_formation(args.formation)


def check_positive(**values) -> None:
    """Refuse any ``--flag value`` that is not a positive finite number (keyword: the flag's name)."""
    for name, value in values.items():
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be positive and finite, got {v}")


def _probe_directory(directory: Path, flag: str, path) -> None:
    """Create ``directory`` (as the command would) and check that a file can be written in it."""
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"{flag} {str(path)!r}: {str(directory)!r} is a file, not a directory")
    missing = []
    parent = directory
    while not parent.exists() and parent != parent.parent:
        missing.append(parent)
        parent = parent.parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
        CREATED_DIRS.extend(reversed(missing))
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as exc:
        raise ValueError(f"{flag} {str(path)!r} is not writable: {exc.strerror or exc}") from None


def check_output_dir(path, flag: str) -> Path:
    """``path`` as an output folder, created and checked writable now, before any work."""
    out = Path(path)
    _probe_directory(out, flag, path)
    return out


def check_output_file(path, flag: str, suffixes: tuple[str, ...] | None = None) -> Path | None:
    """``path`` as an output file (``-``/None: stdout, returned as None), checked now, before any work:
    its folder is created and writable, it is not a folder, and its suffix is one of ``suffixes``."""
    if path is None or path == "-":
        return None
    out = Path(path)
    if suffixes is not None and out.suffix.lower() not in suffixes:
        raise ValueError(
            f"{flag} {str(path)!r} has an unknown extension {out.suffix or '(none)'!r}; "
            f"expected one of {', '.join(suffixes)}"
        )
    if out.is_dir():
        raise ValueError(f"{flag} {str(path)!r} is a directory; expected a file name")
    _probe_directory(out.parent, flag, path)
    return out


def flags_of(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each option's destination -> its long flag (``tol_factor`` -> ``--tol-factor``, ``policies`` ->
    ``--policy``); ``formation_cli.main`` stores it on the parsed arguments as ``_flags``."""
    # (argparse has no public list of a parser's actions; _actions is the one every version keeps)
    return {
        a.dest: next(o for o in a.option_strings if o.startswith("--"))
        for a in parser._actions
        if any(o.startswith("--") for o in a.option_strings) and a.dest != "help"
    }


@contextlib.contextmanager
def flags_in_errors(args: argparse.Namespace, cls):
    """Inside, a ``ValueError``/``TypeError`` whose message names a field of the dataclass ``cls`` that is a flag
    of this command is re-raised naming the flag instead (``tol_factor = 1e+300 is too large`` -> ``--tol-factor
    = 1e+300 is too large``). The Python API's messages name fields; the command line's, from the same text,
    name flags. A field is replaced where it stands as a word of its own: not inside another identifier, a
    quoted key or a flag (``seed_<s>``, ``'seed'``, ``--seed`` stay as they are)."""
    try:
        yield
    except (ValueError, TypeError) as exc:
        if type(exc) not in (ValueError, TypeError):
            raise  # (a subclass: numpy's LinAlgError, JSONDecodeError, ... are not about a field)
        text = name_flags(str(exc), args, cls)
        if text == str(exc):
            raise
        raise type(exc)(text) from exc


def name_flags(text: str, args: argparse.Namespace, cls) -> str:
    """``text`` with every field of ``cls`` that is a flag of this command (``args._flags``) replaced by the flag."""
    import re

    flags = getattr(args, "_flags", {})
    names = sorted((f.name for f in dataclasses.fields(cls) if f.name in flags), key=len, reverse=True)
    if not names:
        return text
    word = re.compile(r"(?<![\w\-.'\"`])(" + "|".join(map(re.escape, names)) + r")(?![\w\-'\"`])")
    return word.sub(lambda m: flags[m.group(1)], text)


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls, types: dict | None = None) -> None:
    """One flag per field of a dataclass (``--snake-case``), typed from its default, help from ``metadata``.

    Tuples take one or more values (of the type of their first default, or ``metadata["type"]`` when the
    default is empty); booleans take ``--flag`` / ``--no-flag``; a field whose default is None needs
    ``metadata["type"]``. Further ``metadata`` keys: ``flag`` (another flag name, e.g. ``--policy`` for
    ``policies``), ``repeatable`` (a tuple given one value per flag, ``--policy a --policy b``), ``metavar``,
    ``choices``, and ``cli=False`` for a field that is not a flag. ``types`` overrides the argparse ``type`` of
    some fields (e.g. ``{"seed": seed_type}``: argparse then names the flag in the message).
    """
    types = types or {}

    for f in dataclasses.fields(cls):
        meta = f.metadata
        if not meta.get("cli", True):
            continue
        flag = meta.get("flag", "--" + f.name.replace("_", "-"))
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        help_ = meta.get("help", "")
        extra = {k: meta[k] for k in ("metavar", "choices") if k in meta}
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, dest=f.name, help=help_)
            continue
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        help_ = f"{help_} (default: {shown if shown not in ('', None) else 'none'})"
        if isinstance(default, tuple):
            kind = types.get(f.name) or meta.get("type") or (type(default[0]) if default else str)
            if meta.get("repeatable"):  # (None when not given: dataclass_from_args takes the field's default)
                parser.add_argument(
                    flag, action="append", type=kind, default=None, dest=f.name, help=f"repeatable: {help_}", **extra
                )
            else:
                parser.add_argument(flag, nargs="+", type=kind, default=default, dest=f.name, help=help_, **extra)
        else:
            kind = types.get(f.name) or meta.get("type") or type(default)
            parser.add_argument(flag, type=kind, default=default, dest=f.name, help=help_, **extra)


def dataclass_from_args(cls, args: argparse.Namespace):
    """The dataclass ``cls`` built from the parsed flags of :func:`add_dataclass_arguments` (its messages name
    the flags: :func:`flags_in_errors`); a repeatable flag never given takes the field's default."""
    values = {}
    for f in dataclasses.fields(cls):
        if not f.metadata.get("cli", True):
            continue
        value = getattr(args, f.name)
        if value is None and f.metadata.get("repeatable"):
            continue
        values[f.name] = tuple(value) if isinstance(value, list) else value
    with flags_in_errors(args, cls):
        return cls(**values)
