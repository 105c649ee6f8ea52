"""``formation-env robustness``: the paper's triggers under sensing noise, actuation delay, event dropout and
saturation (each alone, at increasing levels), as a table and a plot."""

from __future__ import annotations

import json
import math
import shlex
import sys
from dataclasses import fields
from pathlib import Path

from .common import check_output_file, need_matplotlib, seed_type

HELP = (
    "the paper's distributed and modified triggers, a periodic one, the margin rule and the noise-aware deadband "
    "rules under increasing sensing noise, "
    "actuation delay, event dropout and input saturation: converged fraction, events to convergence, events "
    "per second after convergence"
)


def noise_doc(markdown_path) -> str:
    """The link from a table written to ``markdown_path`` to docs/noise.md (the deadband's derivation): relative
    to the nearest folder ``docs`` above the table, ``noise.md`` when there is none (a table outside the docs)."""
    import os

    if not markdown_path or markdown_path == "-":
        return "noise.md"
    here = Path(os.path.abspath(markdown_path)).parent
    for folder in (here, *here.parents):
        if folder.name == "docs":
            return Path(os.path.relpath(folder / "noise.md", here)).as_posix()
    return "noise.md"


def add_arguments(p) -> None:
    from experiments.robustness import DEFAULT_LEVELS, RobustnessArgs

    from .common import add_dataclass_arguments

    add_dataclass_arguments(p, RobustnessArgs, types={"seed": seed_type})
    defaults = "; ".join(f"{e}={','.join(f'{v:g}' for v in lv)}" for e, lv in DEFAULT_LEVELS.items())
    p.add_argument(
        "--levels",
        action="append",
        default=[],
        metavar="EFFECT=V1,V2,...",
        help="repeatable: one effect's levels (RobustnessArgs' EFFECT_levels), from off to most severe (noise: "
        "std / mean desired distance; delay: steps; dropout: probability; saturation: bound / largest |u| at the "
        f"paper's start, inf = none, decreasing). Defaults: {defaults}",
    )
    p.add_argument(
        "--markdown",
        metavar="FILE",
        help="write the table as markdown ('-' for stdout; the default when no output is named)",
    )
    p.add_argument("--plot", metavar="FILE", help="write the plot (PNG)")
    p.add_argument(
        "--front",
        metavar="FILE",
        help="write the noise front (PNG): events per second in the steady window against the steady error, one "
        "panel per noise level > 0, each policy a point and the deadband's kappa sweep a line",
    )
    p.add_argument("--json", metavar="FILE", help="write the results as JSON ('-' for stdout)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _robustness_args(args):
    """The :class:`RobustnessArgs` of the parsed flags: every field's flag, and ``--levels`` for the levels."""
    from dataclasses import fields

    from experiments.robustness import EFFECTS, RobustnessArgs, parse_levels

    from .common import flags_in_errors

    levels = {}
    effects = tuple(dict.fromkeys(args.effects)) if args.effects else EFFECTS
    for text in args.levels:
        effect, values = parse_levels(text)
        if f"{effect}_levels" in levels:
            raise ValueError(f"--levels names {effect!r} twice; give each effect once")
        if effect not in effects:
            raise ValueError(
                f"--levels {text!r}: {effect} is not swept (--effect names {', '.join(effects)}); add "
                f"--effect {effect} or drop these levels"
            )
        levels[f"{effect}_levels"] = values
    if args.max_cycles is not None and args.max_cycles < 1:
        raise ValueError(f"--max-cycles must be at least 1, got {args.max_cycles}")
    values = {f.name: getattr(args, f.name) for f in fields(RobustnessArgs) if f.metadata.get("cli", True)}
    values = {
        k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if v is not None or k == "max_cycles"
    }
    with flags_in_errors(args, RobustnessArgs):
        return RobustnessArgs(**{**values, "effects": effects, **levels})


def command_line(ra, outputs: dict) -> str:
    """The ``formation-env robustness`` command that reproduces ``ra`` (flags only where not the default) and
    writes ``outputs`` (``{"markdown": path, "plot": path, "json": path}``)."""
    from experiments.robustness import EFFECTS, RobustnessArgs

    default = RobustnessArgs()
    words = ["formation-env", "robustness"]
    if ra.policies != default.policies:
        words += [w for spec in ra.policies for w in ("--policy", spec)]
    if ra.kappas != default.kappas:
        words += [w for k in ra.kappas for w in ("--kappa", f"{k:g}")]
    if ra.effects != default.effects:
        words += [w for e in ra.effects for w in ("--effect", e)]
    for e in EFFECTS:
        if e in ra.effects and ra.levels(e) != default.levels(e):
            words += ["--levels", f"{e}=" + ",".join("inf" if math.isinf(v) else f"{v:g}" for v in ra.levels(e))]
    for f in fields(RobustnessArgs):
        if f.name in ("policies", "effects", "kappas") or f.name.endswith("_levels"):
            continue
        value = getattr(ra, f.name)
        if value != getattr(default, f.name):
            words += [f"--{f.name.replace('_', '-')}", str(value)]
    for flag in ("markdown", "plot", "front", "json"):
        if outputs.get(flag) and outputs[flag] != "-":
            words += [f"--{flag}", str(outputs[flag])]
    return shlex.join(words)


def run(args) -> int:
    from experiments.robustness import RobustnessArgs, markdown, plan_sweep, plot, plot_front, sweep

    from .common import flags_in_errors

    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    with flags_in_errors(args, RobustnessArgs):  # (messages name --tol-factor, not tol_factor)
        ra = _robustness_args(args)
        plan = plan_sweep(ra)  # (every setting, the memory, the policies: before any output file or run)
    for flag in ("json", "markdown"):  # (checked before the sweep, not after)
        check_output_file(getattr(args, flag), f"--{flag}")
    for flag in ("plot", "front"):
        if getattr(args, flag):
            need_matplotlib(f"--{flag}")
        check_output_file(getattr(args, flag), f"--{flag}", (".png",))
    if args.front and not (ra.noise_levels and max(ra.noise_levels) > 0 and "noise" in ra.effects):
        raise ValueError("--front needs a noise level > 0 (the front is drawn per noise level)")
    say = (
        (lambda text: None) if args.quiet else (lambda text: print(f"robustness: {text}", file=sys.stderr, flush=True))
    )
    with flags_in_errors(args, RobustnessArgs):  # (the tolerances, checked once the floors are measured)
        report = sweep(ra, progress=say, plan=plan)
    outputs = {"markdown": args.markdown, "plot": args.plot, "front": args.front, "json": args.json}
    report["protocol"]["command"] = command_line(ra, outputs)
    images: dict = {"plot": None, "front": None}
    if args.markdown and args.markdown != "-":
        import os

        for flag in images:
            if getattr(args, flag):
                here = os.path.dirname(os.path.abspath(args.markdown))
                images[flag] = os.path.relpath(os.path.abspath(getattr(args, flag)), here)
    md = markdown(report, report["protocol"]["command"], images["plot"], images["front"], noise_doc(args.markdown))
    targets = [
        (args.markdown if (args.markdown or args.json or args.plot or args.front) else "-", md),
        (args.json, json.dumps(report, indent=2) + "\n"),
    ]
    for target, text in targets:  # (the table first: a plotting failure must not lose it)
        if target == "-":
            sys.stdout.write(text)
        elif target:
            Path(target).write_text(text)
            say(f"wrote {target}")
    if args.plot:
        plot(report, args.plot)
        say(f"wrote {args.plot}")
    if args.front:
        plot_front(report, args.front)
        say(f"wrote {args.front}")
    return 0
