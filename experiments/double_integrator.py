"""Where the transferred distributed rule converges for the double integrator: a sweep, its table and figures.

No proof covers the paper's distributed rule applied to the held input of the
damped double-integrator law (``|delta_i|^2 >= gamma a (2 - a) |G_i|^2``,
:mod:`formation_env.core.simulator.double`), so this measures it: the exact
simulator over a grid of ``gamma`` (``a`` = 0.6 as the paper) by the
dimensionless ``damping``, for both damping modes, from the paper's start and
perturbed starts (one seeded Generator), with the periodic rule beside it.
``formation-env double`` (:mod:`formation_cli.double`) runs it and writes
``docs/double/``; ``docs/double_integrator.md`` discusses the result.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from formation_env.config import perturbed_start
from formation_env.core import make_formation, normalized_errors, simulate
from formation_env.core.dynamics import DAMPING_MODES, default_damping, double_time_scale, resolve_damping

from .formatting import format_value

__all__ = [
    "SweepArgs",
    "SweepRow",
    "run_sweep",
    "sweep_markdown",
    "initial_velocities",
    "figure_runs",
    "PAPER_A",
    "SWEEP_FORMATION",
]

#: The paper's a_i of the distributed rule (c = gamma a (2 - a)).
PAPER_A = 0.6
#: The sweep's formation: the paper's scenario.
SWEEP_FORMATION = "double_tetrahedron"
#: Relative damping starts with this common velocity (per second, in units of the formation's
#: scale per double-integrator time unit 1 / sqrt(time_unit)): (0.5, 0.25, 0) length/s on the
#: paper's scenario (scale 2, time unit 0.5 s -> 4 length/s per unit).
COMMON_VELOCITY_UNITS = (0.125, 0.0625, 0.0)
#: ... plus zero-mean per-agent deviations of this std (same units; 0.2 length/s on the paper's
#: scenario), so that velocity consensus has something to do while the mean stays the common velocity.
VELOCITY_SPREAD_UNITS = 0.05
#: The divergence bound of the sweep's runs (max_k |e_k| / d_k^2), simulate()'s default.
DIVERGENCE_BOUND = 1e3


@dataclass(frozen=True)
class SweepArgs:
    """The sweep's grid and starts (the defaults run in about 2 minutes on one core)."""

    gammas: tuple = field(default=(0.1, 0.3, 0.5, 0.7, 0.9), metadata={"help": "gamma values of the rule"})
    dampings: tuple = field(default=(0.25, 0.5, 1.0, 2.0, 4.0), metadata={"help": "dimensionless dampings"})
    modes: tuple = field(default=DAMPING_MODES, metadata={"help": "damping modes"})
    perturbed: int = field(default=2, metadata={"help": "perturbed starts besides the paper's"})
    init_noise: float = field(default=0.3, metadata={"help": "perturbation, fraction of the mean distance"})
    horizon: float = field(default=40.0, metadata={"help": "simulated time per run (s)"})
    period: float = field(default=0.01, metadata={"help": "period of the periodic baseline (s)"})
    seed: int = field(default=0, metadata={"help": "seed of the perturbed starts and velocities"})

    def __post_init__(self):
        for name in ("gammas", "dampings"):
            values = getattr(self, name)
            if not values or not all(isinstance(x, (int, float)) and np.isfinite(x) and x > 0 for x in values):
                raise ValueError(f"{name} must be positive finite numbers, got {values!r}")
        if any(not 0 < g < 1 for g in self.gammas):
            raise ValueError(f"gammas must lie in (0, 1) (the paper's rule), got {self.gammas!r}")
        if not self.modes or any(m not in DAMPING_MODES for m in self.modes):
            raise ValueError(f"modes must be among {DAMPING_MODES}, got {self.modes!r}")
        for name in ("gammas", "dampings", "modes"):  # a repeated value would repeat a table's rows
            values = list(getattr(self, name))
            twice = sorted({x for x in values if values.count(x) > 1}, key=values.index)
            if twice:
                raise ValueError(
                    f"{name} lists {', '.join(map(repr, twice))} more than once, got {getattr(self, name)!r}"
                )
        for damping in self.dampings:  # the exact simulator's bound (the environment's check, without dt)
            for mode in self.modes:
                resolve_damping(damping, mode)
        if isinstance(self.perturbed, bool) or not isinstance(self.perturbed, int) or self.perturbed < 0:
            raise ValueError(f"perturbed must be a non-negative int, got {self.perturbed!r}")
        for name in ("init_noise", "horizon", "period"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")


@dataclass
class SweepRow:
    """One cell of the sweep: a rule (``gamma`` of the distributed rule, or None: periodic), damping, mode."""

    mode: str
    damping: float
    gamma: float | None
    runs: int
    converged: int
    stays_converged: int
    events_to_convergence: float | None  # mean over converged runs (all agents' events)
    convergence_time: float | None  # mean over converged runs (s)
    events: float  # mean events over the horizon (or until the run stopped)
    statuses: dict  # status -> count (ok, zeno, diverged, event_budget, underflow)
    mean_velocity_drift: float  # mean over runs of |mean v(end) - mean v(0)|

    @property
    def converged_fraction(self) -> float:
        return self.converged / self.runs


def initial_velocities(formation, mode: str, rng: np.random.Generator) -> np.ndarray | None:
    """``v0`` of a sweep run: None (at rest) for absolute damping; for relative damping the common
    velocity plus zero-mean per-agent deviations (``COMMON_VELOCITY_UNITS``, ``VELOCITY_SPREAD_UNITS``)."""
    if mode == "absolute":
        return None
    unit = formation.scale / double_time_scale(formation.time_unit)  # length per time unit
    common = np.zeros(formation.dim)
    common[:] = np.asarray(COMMON_VELOCITY_UNITS)[: formation.dim] * unit
    spread = rng.normal(scale=VELOCITY_SPREAD_UNITS * unit, size=(formation.n, formation.dim))
    return common + spread - spread.mean(axis=0)


def _starts(args: SweepArgs, formation):
    """``[(p0, rng_for_v0)]``: the paper's start, then ``args.perturbed`` perturbed ones (one Generator)."""
    rng = np.random.default_rng(args.seed)
    starts = [formation.initial_positions]
    starts += [perturbed_start(formation, rng, args.init_noise, DIVERGENCE_BOUND) for _ in range(args.perturbed)]
    return starts, rng


def _summarise(mode, damping, gamma, results) -> SweepRow:
    conv = [r for r in results if r.convergence_time is not None]
    statuses: dict = {}
    for r in results:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    # ("underflow": the errors fell below 2^-400, far inside the tolerance; the run stopped there, converged)
    stays = sum(
        1
        for r in results
        if r.status in ("ok", "underflow")
        and np.abs(normalized_errors(r.final_errors, r.formation.distances)).max() <= r.convergence_tol
    )
    return SweepRow(
        mode=mode,
        damping=damping,
        gamma=gamma,
        runs=len(results),
        converged=len(conv),
        stays_converged=stays,
        events_to_convergence=float(np.mean([sum(r.metrics["events_to_convergence"]) for r in conv])) if conv else None,
        convergence_time=float(np.mean([r.convergence_time for r in conv])) if conv else None,
        events=float(np.mean([sum(r.metrics["events_per_agent"]) for r in results])),
        statuses=statuses,
        mean_velocity_drift=float(np.mean([r.metrics["mean_velocity_drift"] for r in results])),
    )


def run_sweep(args: SweepArgs = SweepArgs(), progress=None) -> list[SweepRow]:
    """Every (mode, damping, rule) cell over every start: ``[SweepRow]``, periodic rows (gamma None) first
    in each (mode, damping). ``progress(text)`` is called after each cell (default: print to stderr)."""
    if progress is None:

        def progress(text):
            print(text, file=sys.stderr, flush=True)

    f = make_formation(SWEEP_FORMATION)
    starts, rng = _starts(args, f)
    velocities = {mode: [initial_velocities(f, mode, rng) for _ in starts] for mode in args.modes}
    rows = []
    cells = len(args.modes) * len(args.dampings) * (len(args.gammas) + 1)
    begun = time.perf_counter()
    for mode in args.modes:
        for damping in args.dampings:
            for gamma in (None, *args.gammas):
                rule = (
                    dict(trigger="periodic", period=args.period)
                    if gamma is None
                    else dict(trigger="distributed", gamma=gamma, a=PAPER_A)
                )
                results = [
                    simulate(
                        f,
                        horizon=args.horizon,
                        p0=p0,
                        dynamics="double",
                        damping=damping,
                        damping_mode=mode,
                        v0=v0,
                        divergence_bound=DIVERGENCE_BOUND,
                        **rule,
                    )
                    for p0, v0 in zip(starts, velocities[mode])
                ]
                rows.append(_summarise(mode, damping, gamma, results))
                row = rows[-1]
                progress(
                    f"[{len(rows)}/{cells}] {mode} damping={damping:g} "
                    f"{'periodic' if gamma is None else f'gamma={gamma:g}'}: converged "
                    f"{row.converged}/{row.runs}, {time.perf_counter() - begun:.0f} s"
                )
    return rows


def sweep_markdown(rows: list[SweepRow], args: SweepArgs) -> str:
    """The sweep's tables (one per damping mode) as markdown."""
    out = [
        "# Double integrator: the transferred distributed rule over gamma x damping",
        "",
        f'Exact simulator (`simulate(..., dynamics="double")`), {SWEEP_FORMATION} (the paper\'s scenario), '
        f"{1 + args.perturbed} starts per cell (the paper's and {args.perturbed} perturbed at init_noise "
        f"{args.init_noise:g}, seed {args.seed}), horizon {args.horizon:g} s, converged = max_k |e_k|/d_k^2 "
        f"<= 1e-3 (docs/model.md). Rule: |delta_i|^2 >= gamma a (2 - a) |G_i|^2, a = {PAPER_A}, G_i = g_i + "
        f"k_v nu_i, k_v = damping sqrt(time_unit) (= 2 damping / s here); `periodic` is every agent "
        f"every {args.period:g} s. Absolute damping starts at rest; relative damping with a common velocity "
        f"plus zero-mean spread. Event counts are all agents' events (t = 0 included); times and events "
        f"to convergence are means over the converged runs. No proof covers this rule.",
        "",
    ]
    for mode in args.modes:
        out += [
            f"## {mode} damping",
            "",
            "| damping | rule | converged | stays converged | events to conv. | conv. time (s) | "
            "events over run | statuses | mean-velocity drift |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            if r.mode != mode:
                continue
            rule = "periodic" if r.gamma is None else f"gamma {r.gamma:g}"
            statuses = ", ".join(f"{k} {v}" for k, v in sorted(r.statuses.items()))
            out.append(
                f"| {r.damping:g} | {rule} | {r.converged}/{r.runs} | {r.stays_converged}/{r.runs} | "
                f"{format_value(r.events_to_convergence, '.0f')} | {format_value(r.convergence_time, '.2f')} | "
                f"{r.events:.0f} | {statuses} | {r.mean_velocity_drift:.3g} |"
            )
        out.append("")
    return "\n".join(out)


def figure_runs(horizon: float = 30.0, seed: int = 0, modes=DAMPING_MODES) -> dict:
    """The runs the reproduce-style figures show, one per damping mode in ``modes``: the paper's start, the
    paper's distributed rule (gamma 0.8, a 0.6) transferred, default damping, absolute damping from rest
    and relative damping with a common initial velocity (``initial_velocities``, seeded; absolute damping
    draws nothing, so a mode's run is the same whichever others are drawn): ``{mode: DoubleSimulationResult}``."""
    f = make_formation(SWEEP_FORMATION)
    rng = np.random.default_rng(seed)
    return {
        mode: simulate(
            f,
            "distributed",
            horizon,
            dynamics="double",
            damping=default_damping(mode),
            damping_mode=mode,
            v0=initial_velocities(f, mode, rng),
        )
        for mode in DAMPING_MODES
        if mode in modes
    }
