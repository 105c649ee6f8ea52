"""Robustness of the triggers (hand-designed, and learned ones given by spec) to sensing noise, actuation delay,
event dropout and saturation.

Each effect is applied alone, at increasing levels from its "off" level (the
paper's setting, shared by every effect), to the paper's distributed trigger,
its modified form and a periodic trigger, by docs/model.md's evaluation protocol:
the same sampled environment and seeds for every policy and level (paired),
perturbed starts, local frames, no termination at convergence and
:data:`experiments.evaluation.protocol.HORIZON_UNITS` of dimensionless time. Episodes run
through :func:`baselines.rollout.run_batch`, as ``formation-env evaluate``
runs them.

**Converged under noise.** With sensing noise of std ``sigma`` on every
measured relative position, no rule can hold the true errors at zero: every
input is computed from a noisy ``e``, so the true state jitters around the
target. The tolerance at a noise level is therefore

    tol(sigma) = max(convergence_tol, TOL_FACTOR * floor(sigma))

where ``floor(sigma)`` is the noise floor of the continuous-update law (the
``always`` policy: every agent fires every step, the best any trigger can
track the noisy gradient): the median, over the evaluation episodes and the
steps of the second half of the horizon (far past convergence), of the true
``max_k |e_k| / d_k^2``. The same tolerance is used for every policy at that
level, and its value is in the table. The other effects are deterministic
(delay, saturation) or leave the target a fixed point of every update
(dropout: a failed event keeps the held input, which the next event replaces),
so their floor is zero and they use ``convergence_tol`` itself.

**Noise-aware rules.** ``deadband`` (the paper's rule plus a constant offset ``eps``) and ``margin-deadband``
(the margin rule with that offset) read the environment's noise and set ``eps = kappa x`` the noise floor of
``|delta_i|^2`` at the target (:func:`formation_env.core.events.deadband_eps`; without noise they are the paper's
and the margin rule exactly). At every noise level the deadband also runs at each of :data:`DEFAULT_KAPPAS`
(``kappas``): its accuracy-for-events front, which :func:`plot_front` draws beside every policy's point
(docs/noise.md).

Metrics per (effect, level, policy): converged / diverged fractions, events
to convergence (per agent, t = 0 included, as ``evaluate`` counts them) and
convergence time over the converged episodes, and after convergence the
event rate per agent, ``(events over the horizon - events to convergence) /
(horizon - convergence time)`` per second, and the same count per step (the
fraction of steps an agent fires; under noise the paper's rule compares two
noise samples near the target and can fire every step).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from baselines.rollout import run_batch
from baselines.specs import policy_from_spec
from experiments.evaluation.protocol import (
    EVAL_SEED,
    HORIZON_UNITS,
    EvalArgs,
    check_disjoint_seeds,
    check_memory,
    env_kwargs_for,
    expand_seed_runs,
    memory_estimate,
    summarize,
)
from experiments.evaluation.stats import mean_ci
from formation_env.core import distance_errors, local_gradients, normalized_errors, resolve_formation
from formation_env.core.events import DEADBAND_KAPPA

from .figures import figure, require_matplotlib, save
from .formatting import format_stat

__all__ = [
    "RobustnessArgs",
    "sweep",
    "plan_sweep",
    "run_recorded",
    "noise_floor",
    "tolerance",
    "effect_kwargs",
    "reference_input",
    "post_convergence",
    "parse_levels",
    "markdown",
    "plot",
    "plot_front",
    "EFFECTS",
    "OFF_LEVEL",
    "DEFAULT_LEVELS",
    "DEFAULT_POLICIES",
    "DEFAULT_KAPPAS",
    "FLOOR_POLICY",
    "TOL_FACTOR",
    "FLOOR_START_FRACTION",
]

#: The effects, in the order of the table and the plot's panels.
EFFECTS = ("noise", "delay", "dropout", "saturation")
#: Each effect's "off" level: the paper's setting, shared by every effect (run once).
OFF_LEVEL = {"noise": 0.0, "delay": 0, "dropout": 0.0, "saturation": math.inf}
#: Default levels, from off to most severe (see docs/robustness.md for why these).
#: noise: std of each measured offset component, as a fraction of the mean desired distance;
#: delay: steps between an event and its input taking effect (dt = 0.01 s: up to 0.1 s);
#: dropout: probability that a trigger fails (the attempt still counts as an event);
#: saturation: bound on each agent's applied |u| as a fraction of the largest |u| at the paper's start (for a
#: formation without one, the first evaluation start)
#: (smaller = more severe; inf = no bound).
DEFAULT_LEVELS = {
    "noise": (0.0, 1e-6, 1e-4, 1e-3, 1e-2, 3e-2),
    "delay": (0, 1, 2, 3, 4, 5, 10),
    "dropout": (0.0, 0.1, 0.3, 0.5, 0.7, 0.9),
    "saturation": (math.inf, 0.3, 0.1, 0.03, 0.01, 0.003),
}
#: Units of each effect's level (for tables and axes).
LEVEL_UNITS = {"noise": "σ / mean d", "delay": "steps", "dropout": "p", "saturation": "bound / max ‖u(0)‖"}
#: The compared policies: the paper's distributed trigger, its modified form, and the periodic trigger at
#: 0.02 s, the longest period of evaluate's sweep that converges from every one of the 100 default starts
#: (0.03 s misses 2%; 0.01 s, every step, is the ``always`` policy that sets the noise floor).
#: The noise-aware rules (``deadband``, ``margin-deadband``) set their offset from the noise (none without it: there
#: they are the paper's and the margin rule).
DEFAULT_POLICIES = ("paper", "modified", "periodic:0.02", "margin", "deadband", "margin-deadband")
#: The deadband's kappa sweep at every noise level (``deadband:KAPPA``): from an offset of a tenth of the noise
#: floor to the default's (:data:`formation_env.core.events.DEADBAND_KAPPA`, a false fire at the target at most
#: once in 1,000 steps) and above.
DEFAULT_KAPPAS = (0.1, 0.3, 1.0, 3.0, 10.83, 30.0)
#: The continuous-update law whose noise floor sets the tolerance under noise.
FLOOR_POLICY = "always"
#: tol(sigma) = max(convergence_tol, TOL_FACTOR * floor(sigma)). The floor is a median: a factor of 3
#: puts the tolerance above the bulk of the continuous law's steady fluctuations (its 99th percentile is
#: 1.85 times its median at every noise level of the default sweep: see docs/robustness.md), so
#: "converged" means "reached the shape as well as the noise lets the best update track it", not "hit a
#: lucky noise sample".
TOL_FACTOR = 3.0
#: The floor is measured over the steps from this fraction of the horizon on (half of 12 s on the paper's
#: scenario: the slowest default start converges in under 3 s).
FLOOR_START_FRACTION = 0.5


@dataclass
class RobustnessArgs:
    """Arguments of ``formation-env robustness`` (each field is a flag; the command line is generated from them,
    except the four ``*_levels`` fields, which it takes as ``--levels EFFECT=V1,V2,...``). Checked at
    construction (:meth:`validate`)."""

    policies: tuple[str, ...] = field(
        default=DEFAULT_POLICIES,
        metadata={
            "flag": "--policy",
            "repeatable": True,
            "metavar": "SPEC",
            "help": "a policy spec (any of `formation-env evaluate --policy`, baselines.specs.policy_from_spec), "
            "run at every level of every effect; learned:FOLDER of training-seed runs (seed_<s>/) runs every "
            "seed and gets one row across them",
        },
    )
    kappas: tuple[float, ...] = field(
        default=DEFAULT_KAPPAS,
        metadata={
            "flag": "--kappa",
            "repeatable": True,
            "type": float,
            "metavar": "KAPPA",
            "help": "the deadband's offset in noise floors (deadband:KAPPA), swept at every noise level > 0 "
            "(repeatable; the default sweep unless given)",
        },
    )
    effects: tuple[str, ...] = field(
        default=EFFECTS,
        metadata={
            "flag": "--effect",
            "repeatable": True,
            "choices": EFFECTS,
            "help": "an effect to sweep, each alone",
        },
    )
    noise_levels: tuple[float, ...] = field(
        default=DEFAULT_LEVELS["noise"],
        metadata={"cli": False, "help": "sensing-noise std per offset component / mean desired distance (0: off)"},
    )
    delay_levels: tuple[int, ...] = field(
        default=DEFAULT_LEVELS["delay"], metadata={"cli": False, "help": "actuation delay in steps of dt (0: off)"}
    )
    dropout_levels: tuple[float, ...] = field(
        default=DEFAULT_LEVELS["dropout"],
        metadata={"cli": False, "help": "probability in [0, 1) that a trigger fails (0: off)"},
    )
    saturation_levels: tuple[float, ...] = field(
        default=DEFAULT_LEVELS["saturation"],
        metadata={
            "cli": False,
            "help": "bound on each agent's applied |u| / the largest |u| at the paper's start (or, for a formation "
            "without one, at the first evaluation start; inf: off)",
        },
    )
    formation: str = field(
        default="double_tetrahedron",
        metadata={
            "help": "library name or formation JSON (the saturation reference is its own initial positions, "
            "else the first evaluation start)"
        },
    )
    init: str = field(
        default="perturbed",
        metadata={
            "choices": ("formation", "perturbed"),
            "help": "starts: the formation's initial positions or perturbed",
        },
    )
    init_noise: float = field(default=0.3, metadata={"help": "perturbation, fraction of the mean desired distance"})
    episodes: int = field(
        default=100,
        metadata={"help": "starts per policy and level; episode k uses seed + k at every level (paired)"},
    )
    seed: int = field(default=EVAL_SEED, metadata={"help": "first evaluation seed (disjoint from training seeds)"})
    dt: float = field(default=0.01, metadata={"help": "sampling period (s), the same for every policy and level"})
    max_cycles: int | None = field(
        default=None,
        metadata={
            "type": int,
            "help": f"horizon in steps; default: {HORIZON_UNITS:g} units of dimensionless time (12 s on the "
            "paper's scenario)",
        },
    )
    convergence_tol: float = field(
        default=1e-3, metadata={"help": "tolerance without noise (docs/model.md's), and the least one under noise"}
    )
    tol_factor: float = field(
        default=TOL_FACTOR,
        metadata={"help": "tolerance under noise: this many times the continuous-update law's noise floor"},
    )

    def __post_init__(self) -> None:
        for name in ("policies", "effects", "kappas"):
            value = getattr(self, name)
            setattr(self, name, (value,) if isinstance(value, (str, int, float)) else tuple(value))
        self.validate()

    def levels(self, effect: str) -> tuple:
        return getattr(self, f"{effect}_levels")

    def validate(self) -> None:
        """Check every field; levels are checked by :func:`check_levels`."""
        if self.init not in ("formation", "perturbed"):
            raise ValueError(f"init must be 'formation' or 'perturbed', got {self.init!r}")
        if not self.policies:
            raise ValueError("policies must name at least one policy")
        for k in self.kappas:
            if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, float, np.integer, np.floating)):
                raise ValueError(f"kappas must be numbers >= 0, got {k!r}")
            if not (math.isfinite(k) and k >= 0):
                raise ValueError(f"kappas must be finite numbers >= 0 (offsets in noise floors), got {k!r}")
        if len(set(self.kappas)) != len(self.kappas):
            raise ValueError(f"kappas must be distinct, got {self.kappas!r}")
        bad = [e for e in self.effects if e not in EFFECTS]
        if bad or not self.effects or len(set(self.effects)) != len(self.effects):
            raise ValueError(f"effects must be distinct names among {', '.join(EFFECTS)}, got {self.effects!r}")
        for effect in EFFECTS:
            setattr(self, f"{effect}_levels", check_levels(effect, self.levels(effect)))
            if effect not in self.effects and self.levels(effect) != DEFAULT_LEVELS[effect]:
                raise ValueError(
                    f"{effect}_levels is set to {self.levels(effect)}, but {effect!r} is not among effects "
                    f"{self.effects}: add it to effects or leave its levels at the default"
                )
        for name in ("episodes", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (1 if name == "episodes" else 0):
                raise ValueError(
                    f"{name} must be a {'positive' if name == 'episodes' else 'non-negative'} integer, got {v!r}"
                )
        for name in ("convergence_tol", "tol_factor", "dt"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")


def check_levels(effect: str, levels) -> tuple:
    """``levels`` of ``effect`` as a tuple, refused unless valid and strictly increasing in severity.

    noise: finite, >= 0; delay: integers >= 0; dropout: in [0, 1); saturation: > 0 (``inf`` = off),
    given from the least severe (largest) to the most severe (smallest).
    """
    if effect not in EFFECTS:
        raise ValueError(f"unknown effect {effect!r}; expected one of {', '.join(EFFECTS)}")
    levels = tuple(levels)
    if not levels:
        raise ValueError(f"{effect} needs at least one level")
    out = []
    for v in levels:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"{effect} level {v!r} is not a number")
        v = float(v)
        if effect == "noise" and not (math.isfinite(v) and v >= 0):
            raise ValueError(f"noise level {v!r} must be a finite std >= 0 (a fraction of the mean desired distance)")
        if effect == "delay" and not (math.isfinite(v) and v >= 0 and v == int(v)):
            raise ValueError(f"delay level {v!r} must be a whole number of steps >= 0")
        if effect == "dropout" and not 0 <= v < 1:
            raise ValueError(f"dropout level {v!r} must be a probability in [0, 1)")
        if effect == "saturation" and not v > 0:
            raise ValueError(
                f"saturation level {v!r} must be a bound > 0 (a fraction of the largest initial |u|; inf = no bound)"
            )
        out.append(int(v) if effect == "delay" else v)
    severity = [-v for v in out] if effect == "saturation" else out
    if any(b <= a for a, b in zip(severity, severity[1:])):
        order = "decreasing (inf = no bound first)" if effect == "saturation" else "increasing"
        raise ValueError(f"{effect} levels must be strictly {order}, got {', '.join(map(str, out))}")
    return tuple(out)


def parse_levels(text: str) -> tuple[str, tuple]:
    """``"EFFECT=V1,V2,..."`` (the CLI's ``--levels``) as ``(effect, levels)``, checked by :func:`check_levels`."""
    effect, eq, values = text.partition("=")
    effect = effect.strip()
    if not eq or not values.strip():
        raise ValueError(f"--levels {text!r}: expected EFFECT=V1,V2,... with EFFECT one of {', '.join(EFFECTS)}")
    if effect not in EFFECTS:
        raise ValueError(f"--levels {text!r}: unknown effect {effect!r}; expected one of {', '.join(EFFECTS)}")
    parsed = []
    for item in values.split(","):
        try:
            parsed.append(float(item))
        except ValueError:
            raise ValueError(f"--levels {text!r}: {item.strip()!r} is not a number") from None
    try:
        return effect, check_levels(effect, parsed)
    except ValueError as exc:
        raise ValueError(f"--levels {text!r}: {exc}") from None


def reference_input(args: RobustnessArgs, formation=None) -> tuple[float, str]:
    """The saturation reference and where it comes from: the largest agent input norm ``max_i |g_i(p(0))|``
    at the formation's own initial positions (the paper's start: 93.9 length/s on the double tetrahedron),
    or, for a formation with none, at the first evaluation start."""
    f = resolve_formation(formation if formation is not None else args.formation)
    if f.initial_positions is not None:
        p0 = np.asarray(f.initial_positions, dtype=np.float64)
        where = "the paper's start" if f.name == "double_tetrahedron" else f"the {f.name}'s initial positions"
    else:
        where = f"the first evaluation start (seed {args.seed})"
        from formation_env.vector import FormationVecEnv

        env = FormationVecEnv(1, **_base_kwargs(args, f))
        env.reset(seed=[args.seed])
        p0 = env.positions[0]
    return float(np.linalg.norm(local_gradients(p0, f.graph, f.distances), axis=-1).max()), where


def _start_input_median(seeds, env_kwargs: dict) -> float:
    """The median over the evaluation starts of their largest initial |u| = max_i |g_i(p(0))|."""
    from formation_env.vector import FormationVecEnv

    f = resolve_formation(env_kwargs["formation"])
    env = FormationVecEnv(len(seeds), **env_kwargs)
    env.reset(seed=list(seeds))
    return float(np.median(np.linalg.norm(local_gradients(env.positions, f.graph, f.distances), axis=-1).max(-1)))


def effect_kwargs(effect: str, level, formation, u_ref: float) -> dict:
    """The environment arguments of one effect at one level (empty at the off level, so that the off level is
    exactly the environment without the option)."""
    if level == OFF_LEVEL[effect]:
        return {}
    if effect == "noise":
        return {"sensing_noise": float(level) * resolve_formation(formation).scale}
    if effect == "delay":
        return {"actuation_delay": int(level)}
    if effect == "dropout":
        return {"event_dropout": float(level)}
    if effect == "saturation":
        return {"input_bound": float(level) * u_ref}
    raise ValueError(f"unknown effect {effect!r}; expected one of {', '.join(EFFECTS)}")


def _eval_args(args: RobustnessArgs) -> EvalArgs:
    return EvalArgs(
        policies=tuple(args.policies),
        formations=(args.formation,),
        init=args.init,
        init_noise=args.init_noise,
        episodes=args.episodes,
        seed=args.seed,
        dt=args.dt,
        max_cycles=args.max_cycles,
        local_frames=True,
    )


def _base_kwargs(args: RobustnessArgs, formation) -> dict:
    """evaluate's environment (perturbed starts, local frames, no termination at convergence, its horizon)."""
    return env_kwargs_for(_eval_args(args), formation)


def run_recorded(policy, seeds, start_step: int, **env_kwargs) -> tuple[list[dict], np.ndarray]:
    """:func:`run_batch`, also recording the true ``max_k |e_k| / d_k^2`` of every running episode at every step
    from ``start_step`` on: ``(episodes, errors (samples,))`` (the last step, where every episode ends, is not
    recorded: its copies are already reset). Each episode's metrics get ``events_per_second_steady``: its events
    per agent and second over the same recorded steps (None if fewer than two were recorded)."""
    f = resolve_formation(env_kwargs["formation"])
    pooled = []
    first: dict[int, tuple[int, float]] = {}  # copy -> (step, its agents' total events) at its first recorded step
    last: dict[int, tuple[int, float]] = {}

    def record(env, actions, infos, live):
        keep = live & ~infos["done"]
        if record.step >= start_step and keep.any():
            e = distance_errors(env.positions[keep], f.graph, f.distances)
            pooled.append(np.abs(normalized_errors(e, f.distances)).max(axis=-1))
            totals = infos["events"].sum(axis=-1)
            for b in np.flatnonzero(keep):
                first.setdefault(int(b), (record.step, float(totals[b])))
                last[int(b)] = (record.step, float(totals[b]))
        record.step += 1

    record.step = 1  # on_step runs after each step: the first call sees the state at step 1
    episodes = run_batch(policy, seeds, on_step=record, **env_kwargs)
    dt = float(env_kwargs.get("dt", 0.01))
    for b, m in enumerate(episodes):
        rate = None
        if b in first and last[b][0] > first[b][0]:
            rate = (last[b][1] - first[b][1]) / (f.n * (last[b][0] - first[b][0]) * dt)
        m["events_per_second_steady"] = rate
    return episodes, (np.concatenate(pooled) if pooled else np.zeros(0))


def _quantiles(v: np.ndarray) -> dict | None:
    """``{"median", "p99", "samples"}`` of pooled errors (None if there are none)."""
    if v.size == 0:
        return None
    with np.errstate(invalid="ignore"):
        return {"median": float(np.median(v)), "p99": float(np.quantile(v, 0.99)), "samples": int(v.size)}


def noise_floor(seeds, start_step: int, **env_kwargs) -> dict:
    """The continuous-update law's steady error under ``env_kwargs`` (with its ``sensing_noise``).

    Runs :data:`FLOOR_POLICY` from ``seeds`` and pools the true ``max_k |e_k| / d_k^2`` of every episode at
    every step from ``start_step`` on. Returns ``{"median", "p99", "samples"}`` (the median is the floor).
    """
    _, v = run_recorded(policy_from_spec(FLOOR_POLICY), seeds, start_step, **env_kwargs)
    if v.size == 0:
        raise ValueError(
            f"no running episode from step {start_step} on to measure the noise floor: the horizon is "
            "too short, or every episode of the continuous-update law diverged before it"
        )
    return _quantiles(v)


def tolerance(floor: float | None, args: RobustnessArgs) -> float:
    """``max(convergence_tol, tol_factor * floor)`` (``floor`` None: no noise, ``convergence_tol``)."""
    if floor is None:
        return float(args.convergence_tol)
    return float(max(args.convergence_tol, args.tol_factor * floor))


def post_convergence(metrics: dict, dt: float) -> tuple[float | None, float | None]:
    """Per agent after convergence: ``(events per second, fraction of steps with an event)``; None if the
    episode never converged or ended at its convergence step.

    ``(mean_i events_i over the run - mean_i events_to_convergence_i) / (run time - convergence time)``;
    the per-step fraction divides the same count by the steps after convergence instead.
    """
    t_conv = metrics["convergence_time"]
    if t_conv is None:
        return None, None
    span = metrics["time"] - t_conv
    steps = int(round(span / dt))
    if steps <= 0:
        return None, None
    after = float(np.mean(metrics["events_per_agent"])) - float(np.mean(metrics["events_to_convergence"]))
    return after / span, after / steps


def _summary(episodes: list[dict], dt: float, errors: np.ndarray) -> dict:
    """evaluate's summary of one run, plus the post-convergence rates, the steady error (quantiles of the
    recorded ``errors``) and, when counted, the fraction of dropped attempts."""
    out = summarize(episodes)
    out["steady_error"] = _quantiles(errors)
    rates = [post_convergence(m, dt) for m in episodes]
    conv = [r for r, m in zip(rates, episodes) if m["convergence_time"] is not None]
    out["events_per_second_after_convergence"] = mean_ci([r[0] for r in conv])
    out["fire_fraction_after_convergence"] = mean_ci([r[1] for r in conv])
    out["events_per_second_steady"] = mean_ci(
        [m["events_per_second_steady"] for m in episodes if m.get("events_per_second_steady") is not None]
    )
    if all("dropped_events" in m for m in episodes):
        out["dropped_fraction"] = mean_ci(
            [float(np.sum(m["dropped_events"])) / float(np.sum(m["events_per_agent"])) for m in episodes]
        )
    return out


#: Summary entries that are one number per run (a fraction of its episodes): across seeds, their mean.
_FRACTIONS = ("converged_fraction", "diverged_fraction", "stays_converged_fraction")


def across_seed_summary(rows: list[dict], seeds: list[int]) -> dict:
    """One row of the table from the summaries ``rows`` of one policy's training seeds ``seeds`` at one setting:
    every mean replaced by ``{"mean", "ci95", "n"}`` across seeds (:func:`mean_ci` of the seeds' means: ``ci95``
    a t interval over seeds, ``n`` the seeds where it is defined), each fraction by its mean over seeds (and
    ``worst_<name>``), the steady error's median by the mean of the seeds' medians (``worst``: the largest);
    ``seeds`` and ``episodes`` (per seed) recorded."""
    out: dict = {"seeds": list(seeds), "episodes": rows[0]["episodes"], "across_seeds": True}
    for key, v in rows[0].items():
        if key in _FRACTIONS:
            vals = [r[key] for r in rows]
            out[key] = float(np.mean(vals))
            out[f"worst_{key}"] = float(max(vals) if key == "diverged_fraction" else min(vals))
        elif isinstance(v, dict) and "mean" in v:
            out[key] = mean_ci([r[key]["mean"] for r in rows])
    medians = [r["steady_error"]["median"] for r in rows if r.get("steady_error") is not None]
    out["steady_error"] = (
        {"median": float(np.mean(medians)), "worst": float(max(medians)), "n": len(medians)} if medians else None
    )
    return out


def _canonical(spec: str) -> str:
    """``spec`` with a learned run's path written one way (``learned:runs/x/`` is ``learned:runs/x``), so that one
    folder named twice runs once."""
    shield = "shielded:" if spec.startswith("shielded:") else ""
    name, colon, path = spec[len(shield) :].partition(":")
    return f"{shield}learned:{Path(path)}" if name == "learned" and colon and path else spec


def plan_sweep(args: RobustnessArgs) -> SimpleNamespace:
    """Everything :func:`sweep` needs before its first run, with every argument combination checked: the fields,
    the memory the episodes need (evaluate's estimate and check, before the seeds are listed), the policies (and
    their training seeds), the environment of every (effect, level) setting (EnvConfig's own checks), the
    horizon's room for a noise floor and a ``tol_factor`` that can fit under the divergence bound. Only the
    tolerances under noise wait for the floors (sweep checks them before any policy runs)."""
    from formation_env.config import EnvConfig

    given, args = args, replace(args)
    args.validate()
    f = resolve_formation(args.formation)
    base = _base_kwargs(args, f)
    start_step = int(math.ceil(FLOOR_START_FRACTION * base["max_cycles"]))
    # (one run's episodes at a time: each run is summarized before the next; every step from start_step recorded)
    check_memory(
        args.episodes,
        memory_estimate(args.episodes, f.n, 1, 1, base["max_cycles"] - start_step),
        f"one run at a time of {f.n} agents, {base['max_cycles'] - start_step} recorded steps",
    )
    seeds = list(range(args.seed, args.seed + args.episodes))
    shown = list(dict.fromkeys(_canonical(spec) for spec in args.policies))
    specs, groups = expand_seed_runs(shown)  # (a folder of seed runs: every seed runs; its row is across seeds)
    policies = {spec: policy_from_spec(spec) for spec in specs}
    kappa_specs = {k: _kappa_spec(k) for k in args.kappas}
    policies.update({spec: policy_from_spec(spec) for spec in kappa_specs.values() if spec not in policies})
    for p in policies.values():
        check_disjoint_seeds(p, seeds)
    u_ref, u_ref_from = reference_input(args, f) if "saturation" in args.effects else (None, None)
    settings = [(e, lv) for e in args.effects for lv in args.levels(e)]
    distinct = {_key(effect_kwargs(e, lv, f, u_ref)) for e, lv in settings}
    configs = [EnvConfig.from_kwargs(**base, convergence_tol=args.convergence_tol, **dict(kw)) for kw in distinct]
    bound = configs[0].divergence_bound  # (the same in every setting: no effect sets it)
    noisy = sorted({lv for e, lv in settings if e == "noise" and lv > 0})
    if noisy:
        if start_step > base["max_cycles"] - 1:  # (the last step is not recorded: its copies are already reset)
            raise ValueError(
                f"max_cycles = {base['max_cycles']} leaves no step to measure the noise floor on (from "
                f"step {start_step}, FLOOR_START_FRACTION = {FLOOR_START_FRACTION:g} of the horizon, to "
                "the step before the last): give a longer horizon"
            )
        if args.tol_factor * args.convergence_tol >= bound:
            raise ValueError(
                f"tol_factor = {args.tol_factor:g} is too large: the tolerance under noise, tol_factor x floor, must "
                f"stay below divergence_bound = {bound:g}, and from tol_factor = divergence_bound / convergence_tol "
                f"= {bound / args.convergence_tol:g} on it can only for floors below convergence_tol = "
                f"{args.convergence_tol:g}, where noise changes nothing (the default is {TOL_FACTOR:g})"
            )
    return SimpleNamespace(
        given=given,
        args=args,
        formation=f,
        base=base,
        seeds=seeds,
        specs=specs,
        shown=shown,
        groups=groups,
        kappa_specs=kappa_specs,
        policies=policies,
        u_ref=u_ref,
        u_ref_from=u_ref_from,
        settings=settings,
        distinct=distinct,
        noisy=noisy,
        start_step=start_step,
        divergence_bound=bound,
    )


def _kappa_spec(kappa: float) -> str:
    """The policy spec of the deadband at ``kappa`` (``deadband`` itself at the default kappa)."""
    return "deadband" if kappa == DEADBAND_KAPPA else f"deadband:{kappa:g}"


def sweep(args: RobustnessArgs, progress=None, plan: SimpleNamespace | None = None) -> dict:
    """Every policy at every level of every effect; ``{"protocol", "tolerances", "results"}``.

    ``results``: one object per (effect, level, policy) with ``effect``, ``level``, ``env`` (the effect's
    environment arguments), ``convergence_tol``, ``policy`` and the summary (evaluate's, plus
    ``events_per_second_after_convergence``, ``fire_fraction_after_convergence`` and ``events_per_second_steady``).
    The off level's runs are made once and listed under every effect. ``kappa_sweep``: the same for
    ``deadband:KAPPA`` at every noise level > 0 and every ``args.kappas`` (with ``level`` and ``kappa``).
    ``progress(text)`` is called before each run. ``plan``:
    :func:`plan_sweep` of these ``args``, when the caller has made it already (None: made here).
    """
    if plan is None:
        plan = plan_sweep(args)
    elif plan.given is not args:
        raise ValueError("plan must be plan_sweep(args) of these args (pass plan=None to plan here)")
    args, f, base, seeds, specs, u_ref = plan.args, plan.formation, plan.base, plan.seeds, plan.specs, plan.u_ref
    noisy, start_step = plan.noisy, plan.start_step
    start_u = _start_input_median(seeds, base) if u_ref is not None else None
    kappa_runs = {spec for spec in plan.kappa_specs.values() if spec not in specs}
    total = len(noisy) + len(plan.distinct) * len(specs) + len(noisy) * len(kappa_runs)
    done, started = 0, time.perf_counter()

    def say(text):
        nonlocal done
        done += 1
        if progress is not None:
            progress(f"[{done}/{total}, {time.perf_counter() - started:.0f} s] {text}")

    tolerances = {}
    for lv in noisy:
        say(f"noise floor at noise {lv:g} ({FLOOR_POLICY})")
        fl = noise_floor(seeds, start_step, **base, **effect_kwargs("noise", lv, f, u_ref))
        tolerances[lv] = {
            "floor": fl["median"],
            "floor_p99": fl["p99"],
            "floor_samples": fl["samples"],
            "convergence_tol": tolerance(fl["median"], args),
        }
    for lv, t in tolerances.items():  # (every tolerance checked before any policy runs)
        if not t["convergence_tol"] < plan.divergence_bound:
            raise ValueError(
                f"tol_factor = {args.tol_factor:g} times the noise floor at noise {lv:g} ({t['floor']:.3g}) "
                f"gives a tolerance of {t['convergence_tol']:.3g}, not below divergence_bound = "
                f"{plan.divergence_bound:g}: lower tol_factor or the noise level"
            )
    cache: dict = {}

    def summary(spec: str, kw: dict, tol: float, what: str) -> dict:
        """One policy's summary at one setting (each (policy, setting) runs once, whichever table asks)."""
        key = (spec, _key(kw))
        if key not in cache:
            say(f"{what} ({_setting(kw)}): {spec}")
            eps, errors = run_recorded(plan.policies[spec], seeds, start_step, **{**base, "convergence_tol": tol, **kw})
            cache[key] = _summary(eps, args.dt, errors)
        return cache[key]

    results = []
    seed_of = {run: folder for folder, runs in plan.groups.items() for run in runs}
    for effect, lv in plan.settings:
        kw = effect_kwargs(effect, lv, f, u_ref)
        tol = tolerances[lv]["convergence_tol"] if effect == "noise" and lv > 0 else tolerance(None, args)
        setting = {"effect": effect, "level": lv, "env": kw, "convergence_tol": tol}
        for spec in specs:
            row = summary(spec, kw, tol, f"{effect} {lv:g}")
            # (a seed's own row is in the table when it was asked for by name too, else only in the JSON)
            folder = seed_of.get(spec) if spec not in plan.shown else None
            extra = {"seed_of": folder, "seed": plan.groups[folder][spec]} if folder else {}
            results.append({**setting, "policy": spec, **extra, **row})
        for folder, runs in plan.groups.items():
            per_seed = [cache[(run, _key(kw))] for run in runs]
            results.append({**setting, "policy": folder, **across_seed_summary(per_seed, list(runs.values()))})
    front = []  # (the deadband's kappa sweep at every noise level > 0)
    for lv in noisy if "noise" in args.effects else ():
        kw = effect_kwargs("noise", lv, f, u_ref)
        tol = tolerances[lv]["convergence_tol"]
        for kappa, spec in plan.kappa_specs.items():
            row = summary(spec, kw, tol, f"noise {lv:g} (kappa sweep)")
            front.append({"level": lv, "kappa": kappa, "env": kw, "convergence_tol": tol, "policy": spec, **row})
    protocol = {
        "formation": f.name,
        "dt": args.dt,
        "horizon_steps": base["max_cycles"],
        "horizon_s": round(base["max_cycles"] * args.dt, 9),
        "horizon_units": HORIZON_UNITS,
        "init": args.init,
        "init_noise": args.init_noise,
        "episodes": args.episodes,
        "seeds": [seeds[0], seeds[-1]],
        "local_frames": True,
        "policies": plan.shown,
        "kappas": list(args.kappas),
        "effects": list(args.effects),
        "levels": {e: list(args.levels(e)) for e in args.effects},
        "saturation_reference_input": u_ref,
        "saturation_reference": plan.u_ref_from,
        "start_input_median": start_u,
        "convergence_tol": args.convergence_tol,
        "tol_factor": args.tol_factor,
        "floor_policy": FLOOR_POLICY,
        "floor_from_step": start_step,
        "events": "per agent, t = 0 included",
        "ci": "95% t interval of the mean",
        "wall_time_s": round(time.perf_counter() - started, 1),
    }
    return {
        "protocol": protocol,
        "tolerances": {str(k): v for k, v in tolerances.items()},
        "results": results,
        "kappa_sweep": front,
    }


def _key(kwargs: dict) -> tuple:
    return tuple(sorted(kwargs.items()))


def _setting(kwargs: dict) -> str:
    return ", ".join(f"{k}={v:.4g}" for k, v in kwargs.items()) or "off"


# ------------------------------------------------------------------ writers
def _steady(r: dict) -> str:
    st = r["steady_error"]
    if st is None:
        return "-"
    return f"{st['median']:.2g}" + (f" (worst {st['worst']:.2g})" if "worst" in st else "")


def _policy_label(r: dict) -> str:
    """The table's policy cell: the spec, and for a folder of seed runs how many seeds its row is across."""
    return f"{r['policy']} ({len(r['seeds'])} seeds)" if r.get("across_seeds") else r["policy"]


def _level_text(effect: str, level) -> str:
    if effect == "saturation":
        return "none" if math.isinf(level) else f"{level:g}"
    return f"{level:g}"


def _reading(report: dict) -> str:
    """What the table's words mean and why the default levels are these (numbers from ``report``)."""
    p, tols = report["protocol"], report["tolerances"]
    if tols:
        slopes = [t["floor"] / float(lv) for lv, t in tols.items()]
        spread = [t["floor_p99"] / t["floor"] for t in tols.values()]
        at_default = [float(lv) for lv, t in tols.items() if t["convergence_tol"] == p["convergence_tol"]]
        floor_text = (
            f"On this run the floor is {min(slopes):.2f}–{max(slopes):.2f} σ / mean d (linear in σ) and its 99th "
            f"percentile is {min(spread):.2f}–{max(spread):.2f} times its median. "
        )
        floor_text += (
            f"tol is the default {p['convergence_tol']:g} up to σ = {max(at_default):g}. " if at_default else ""
        )
    else:
        floor_text = ""
    sat = ""
    if p.get("saturation_reference_input") is not None:
        sat = (
            f" Saturation is relative to the largest |u| at {p['saturation_reference']} "
            f"({p['saturation_reference_input']:.3g} length/s; the median over these perturbed starts is "
            f"{p['start_input_median']:.3g})"
        )
        sat += (
            "; that start is farther out than most, so only bounds well below it bind for long: the default "
            "levels go down to 0.003 of it."
            if p["saturation_reference_input"] > p["start_input_median"]
            else "."
        )
    return f"""\
## How to read it

- **Effects** (the environment's options, each alone, every other one off): `noise` is the std of Gaussian
  noise on each component of every relative position an agent measures, fresh each step, as a fraction of
  the mean desired distance (the policy sees only noisy offsets and errors; physics, reward and convergence
  use the true positions); `delay` is the number of steps between an event and its input acting on the
  agent; `dropout` is the probability that a trigger fails (the held input stays; the attempt still counts
  as an event); `saturation` bounds each agent's applied input norm, as a fraction of the largest |u| at
  {p.get("saturation_reference") or "the paper's start"}.
- **Paired**: episode k starts from the same perturbed start (seed k) at every level and for every policy;
  the off level is one run shared by every effect (the paper's setting: `formation-env evaluate`'s numbers
  for these policies, exactly).
- **Converged under noise.** No rule can hold the true errors at zero when every input comes from a noisy
  measurement. The continuous-update law (`{p["floor_policy"]}`: every agent fires every step, the closest any
  trigger can follow the noisy gradient) settles to a noise floor, the median of its true max_k |e_k|/d_k²
  from step {p["floor_from_step"]} on. tol(σ) = max({p["convergence_tol"]:g}, {p["tol_factor"]:g} × floor(σ))
  sits above the floor's fluctuations, so "converged" means "as close as the noise lets the best update
  get", not "one lucky sample"; the same tol holds for every policy at a level. {floor_text}A larger
  tolerance is reached sooner: events to convergence and convergence time under noise compare policies at
  one level, not levels.
- **After convergence**: (events over the horizon − events to convergence) / (horizon − convergence time)
  per agent, averaged over the converged episodes; "fires per step" divides the same count by the steps
  instead (1 = an event every step). **Steady window**: events per second per agent over the steps the steady
  error is measured on (from step {p["floor_from_step"]} on), for every episode, converged or not (a rule whose
  steady error is above tol has no "after convergence"). **Steady error**: the median true max_k |e_k|/d_k²
  over every running episode's steps from step {p["floor_from_step"]} on (float64 roundoff, about 1e-16, without noise).
  Without noise, most steps after convergence have the errors at that roundoff (the homogeneous rules
  fire at a constant rate at any error size, but the sampled env's g is then roundoff too): the
  noise-free rate is a lower reference, not the rate of a formation just inside tolerance.
- **Why these levels** (the defaults). Noise from 1e-6 of the mean distance (far below the default
  tolerance) to 3% (0.06 on the paper's edges of length 2). Delay from one step ({p["dt"] * 1000:g} ms) to 10 steps.
  Dropout from 10% to 90% of triggers lost.{sat}
- The periodic trigger's default period, 0.02 s, is the longest of `formation-env evaluate`'s period sweep
  that converges from every default start (0.01 s, every step, is `{p["floor_policy"]}`).
"""


#: The table's title when every policy is hand-designed (with a learned one it says so).
TITLE = "# Robustness of the hand-designed triggers"


def markdown(
    report: dict,
    command: str | None = None,
    image: str | None = None,
    front_image: str | None = None,
    noise_doc: str = "noise.md",
) -> str:
    """The robustness table (one row per effect, level and policy; the off level once, first), the noise
    floors, the deadband's kappa sweep, and what the words mean; ``command`` (the command line that wrote it) on
    top, ``image`` and ``front_image`` (the plots' paths relative to the table) under the tables."""
    p = report["protocol"]
    learned = any(str(spec).removeprefix("shielded:").startswith("learned") for spec in p["policies"])
    out = ["# Robustness of the triggers, learned and hand-designed" if learned else TITLE, ""]
    if command:
        out += ["Written by", "", "```bash", command, "```", ""]
    out.append(
        f"{p['episodes']} perturbed starts (noise {p['init_noise']}) of the {p['formation']} per row, the same seeds "
        f"({p['seeds'][0]}–{p['seeds'][1]}) for every policy and level; dt = {p['dt']} s (sampled: no inter-event "
        f"time below dt), horizon {p['horizon_s']:g} s, local frames, no termination at convergence. Events per "
        f"agent (t = 0 included); ± is a {p['ci']}; (n=…): a mean over fewer episodes (the converged ones). "
        'A folder of training-seed runs (`learned:FOLDER`, "(K seeds)") has one row across its seeds: every '
        "number the mean over seeds of each seed's own, ± a 95% t interval over seeds, (n=…) fewer seeds, the "
        "steady error the mean of the seeds' medians (worst seed in brackets). "
        f"Converged: max_k |e_k|/d_k² ≤ tol, with tol = {p['convergence_tol']:g} except under noise, where "
        f"tol = max({p['convergence_tol']:g}, {p['tol_factor']:g} × floor) and floor is the median true error "
        f"of the continuous-update law (`{p['floor_policy']}`) from step {p['floor_from_step']} on at that "
        f"noise. After convergence: events per second per agent, and the fraction of steps an agent fires. "
        f"Steady error: the median true max_k |e_k|/d_k² over every running episode's steps from step "
        f"{p['floor_from_step']} on (float64 roundoff, about 1e-16, without noise)."
    )
    out.append(
        "`deadband` and `margin-deadband` are the paper's rule and the margin rule with the offset eps = kappa × "
        f"the noise floor of |δ_i|² at the target (kappa = {DEADBAND_KAPPA:g} unless named: `deadband:KAPPA`), "
        "set from each environment's noise (none without noise: there they are the paper's and the margin rule "
        f"exactly); the offset's derivation: [noise.md]({noise_doc})."
    )
    if p.get("saturation_reference_input") is not None:
        out.append(
            f"Saturation levels are fractions of {p['saturation_reference_input']:.4g} length/s, the "
            f"largest |u| at {p['saturation_reference']}."
        )
    out += [
        "",
        "| effect | level | tol | policy | converged | diverged | events to convergence | convergence "
        "time (s) | events/s after convergence | fires per step after convergence | events/s, steady window | "
        "steady error |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    shown_off = set()
    for r in report["results"]:
        if "seed_of" in r:  # (a training seed's own row: in the JSON; the table shows its folder's, across seeds)
            continue
        off = r["level"] == OFF_LEVEL[r["effect"]]
        if off and r["policy"] in shown_off:
            continue
        if off:
            shown_off.add(r["policy"])
        n = len(r["seeds"]) if r.get("across_seeds") else r["episodes"]
        effect, level = (
            ("none (the paper's setting)", "-")
            if off
            else (r["effect"], f"{_level_text(r['effect'], r['level'])} {LEVEL_UNITS[r['effect']]}")
        )
        out.append(
            f"| {effect} | {level} | {r['convergence_tol']:.2g} | {_policy_label(r)} | "
            f"{r['converged_fraction']:.0%} | {r['diverged_fraction']:.0%} | "
            f"{format_stat(r['events_to_convergence'], 1, n)} | {format_stat(r['convergence_time'], 3, n)} | "
            f"{format_stat(r['events_per_second_after_convergence'], 1, n)} | "
            f"{format_stat(r['fire_fraction_after_convergence'], 3, n)} | "
            f"{format_stat(r['events_per_second_steady'], 1, n)} | {_steady(r)} |"
        )
    if report["tolerances"]:
        out += [
            "",
            "Noise floors of the continuous-update law (true max_k |e_k|/d_k², pooled over episodes and steps):",
            "",
            "| noise (σ / mean d) | floor (median) | 99th percentile | tol |",
            "|---|---|---|---|",
        ]
        for lv, t in report["tolerances"].items():
            out.append(f"| {float(lv):g} | {t['floor']:.3g} | {t['floor_p99']:.3g} | {t['convergence_tol']:.3g} |")
    if report.get("kappa_sweep"):
        out += [
            "",
            "The deadband's kappa sweep (`deadband:KAPPA`, eps = KAPPA × the noise floor of |δ_i|² at the target; "
            f"`deadband` is KAPPA = {DEADBAND_KAPPA:g}):",
            "",
            "| noise (σ / mean d) | kappa | tol | converged | events to convergence | convergence time (s) | "
            "events/s after convergence | events/s, steady window | steady error |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in report["kappa_sweep"]:
            n = r["episodes"]
            out.append(
                f"| {r['level']:g} | {r['kappa']:g} | {r['convergence_tol']:.2g} | {r['converged_fraction']:.0%} | "
                f"{format_stat(r['events_to_convergence'], 1, n)} | {format_stat(r['convergence_time'], 3, n)} | "
                f"{format_stat(r['events_per_second_after_convergence'], 1, n)} | "
                f"{format_stat(r['events_per_second_steady'], 1, n)} | {_steady(r)} |"
            )
    if image:
        out += ["", f"![robustness]({image})"]
    if front_image:
        out += ["", f"![events against steady error under noise]({front_image})"]
    return "\n".join(out) + "\n\n" + _reading(report)


_ROWS = (
    ("converged_fraction", "converged fraction"),
    ("events_to_convergence", "events to convergence\nper agent"),
    ("events_per_second_after_convergence", "events / s per agent\nafter convergence"),
    ("steady_error", "steady error: median\nmax|e_k|/d_k², 2nd half"),
)
#: Horizontal offset between the policies' markers at one level (fraction of the level spacing), so that
#: equal values stay visible.
_JITTER = 0.07
#: Floor of the steady-error axis: noise-free errors reach float64 roundoff (about 1e-16) and below.
_ERROR_AXIS_FLOOR = 1e-17


def _stat(r: dict, key: str):
    """``(value, ci)`` of one cell of the plot (NaN where undefined)."""
    v = r[key]
    if key == "converged_fraction":
        return v, 0.0
    if key == "steady_error":
        return (np.nan, 0.0) if v is None else (max(v["median"], _ERROR_AXIS_FLOOR), 0.0)
    return (np.nan if v["mean"] is None else v["mean"]), (0.0 if v["ci95"] is None else v["ci95"])


def plot(report: dict, path) -> Path:
    """One column of panels per effect (rows: converged fraction, events to convergence, events per second
    after convergence, steady error) against the level, one line per policy; hollow markers where some
    episode did not converge (the means cover the converged ones); dashed grey: the tolerance at each level."""
    require_matplotlib()
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    p = report["protocol"]
    effects, specs = p["effects"], p["policies"]
    # (at least 9 inches wide: the legend and the title need the room when one effect is swept)
    fig = figure(figsize=(max(3.6 * len(effects) + 1.0, 9.0), 10.5), dpi=110)
    axes = fig.subplots(len(_ROWS), len(effects), squeeze=False, sharey="row")
    markers, styles = "osD^vP", ("-", "--", "-.", ":")
    for c, effect in enumerate(effects):
        levels = p["levels"][effect]
        tols = []
        for k, spec in enumerate(specs):
            rows = [r for r in report["results"] if r["effect"] == effect and r["policy"] == spec]
            tols = [r["convergence_tol"] for r in rows]
            x = np.arange(len(rows)) + _JITTER * (k - (len(specs) - 1) / 2)
            full = np.array([r["converged_fraction"] == 1 for r in rows])
            for row_i, (key, _) in enumerate(_ROWS):
                y, err = map(np.array, zip(*[_stat(r, key) for r in rows]))
                ax, color, m = axes[row_i, c], f"C{k}", markers[k % len(markers)]
                ax.errorbar(
                    x,
                    y,
                    yerr=err if err.any() else None,
                    color=color,
                    ls=styles[k % len(styles)],
                    lw=1.2,
                    capsize=2,
                    label=spec if (row_i, c) == (0, 0) else None,
                )
                ax.plot(x[full], y[full], m, color=color, ms=5)
                ax.plot(x[~full], y[~full], m, color=color, ms=6, mfc="white")
        axes[3, c].plot(np.arange(len(tols)), tols, color="grey", ls="--", lw=1, label="tolerance" if c == 0 else None)
        labels = [_level_text(effect, lv) for lv in levels]
        if effect == "noise":  # (the tolerance grows with the noise: say so under each level)
            labels = [f"{t}\ntol {tol:.2g}" for t, tol in zip(labels, tols)]
        for row_i, (key, label) in enumerate(_ROWS):
            ax = axes[row_i, c]
            ax.set_xticks(range(len(levels)), labels, fontsize=7)
            ax.grid(True, which="major", alpha=0.3)
            if key != "converged_fraction":
                ax.set_yscale("log")
                ax.yaxis.set_minor_formatter(NullFormatter())
            if key == "steady_error":
                ax.yaxis.set_major_locator(LogLocator(base=10, numticks=8))
            elif key != "converged_fraction":  # (counts and rates: plain numbers at 1, 2, 5 x 10^k)
                ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
                ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
            if c == 0:
                ax.set_ylabel(label, fontsize=9)
        axes[0, c].set_title(f"{effect}", fontsize=10)
        axes[-1, c].set_xlabel(f"{effect} level ({LEVEL_UNITS[effect]})", fontsize=8)
        axes[0, c].set_ylim(-0.05, 1.05)
    every_step = 1.0 / p["dt"]
    for c in range(len(effects)):
        axes[2, c].axhline(
            every_step, color="grey", ls=":", lw=1, label=f"an event every step ({every_step:g}/s)" if c == 0 else None
        )
    handles, names = [], []
    for ax in axes.flat:
        for h, n in zip(*ax.get_legend_handles_labels()):
            if n not in names:
                handles.append(h)
                names.append(n)
    ncol = min(len(names), max(2, len(effects) + 2))  # (a legend row no wider than the panels)
    # (beside the two-line title when the figure is wide, under it when it is narrow)
    narrow = len(effects) < 3
    top = 0.945 if narrow else 0.995
    fig.legend(handles, names, loc="upper right", fontsize=8, ncol=ncol, bbox_to_anchor=(0.99, top))
    fig.suptitle(
        f"{p['formation']}: {p['episodes']} perturbed starts per point (the same seeds everywhere), dt = "
        f"{p['dt']} s, horizon {p['horizon_s']:g} s\nbars: 95% intervals; hollow: not every episode "
        "converged (means over the converged ones); each effect alone",
        fontsize=9,
        x=0.01,
        ha="left",
        y=0.995,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.9 if narrow else 0.975))
    return save(fig, path)


def plot_front(report: dict, path) -> Path:
    """Events per second per agent in the steady window against the steady error (true, median), one panel per
    noise level > 0, log axes: each policy of the sweep a point, the deadband's kappa sweep a front (labelled by
    kappa); dashed: the continuous-update law's floor, dotted: the tolerance."""
    require_matplotlib()
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    p = report["protocol"]
    floors = {float(lv): t for lv, t in report["tolerances"].items()}
    levels = list(floors)
    if not levels:
        raise ValueError("the sweep has no noise level > 0: there is no front to plot")
    fig = figure(figsize=(max(4.2 * len(levels) + 0.8, 10.0), 4.8), dpi=110)
    axes = fig.subplots(1, len(levels), squeeze=False)[0]
    markers = "osD^vP<>"
    for ax, lv in zip(axes, levels):
        tol = floors[lv]
        for k, spec in enumerate(p["policies"]):
            (r,) = [r for r in report["results"] if r["effect"] == "noise" and r["level"] == lv and r["policy"] == spec]
            x, y = _stat(r, "steady_error")[0], _stat(r, "events_per_second_steady")[0]
            # (hollow, shrinking markers: a point drawn on an earlier one, e.g. modified on paper, leaves it visible)
            ms = max(12.0 - 1.5 * k, 4.0)
            m = markers[k % len(markers)]
            ax.plot([x], [y], m, color=f"C{k}", ms=ms, mfc="none", mew=1.6, label=spec, zorder=3)
            seeds = [
                s for s in report["results"] if s.get("seed_of") == spec and s["effect"] == "noise" and s["level"] == lv
            ]
            if seeds:  # (each training seed a dot around its folder's mean)
                xs = [_stat(s, "steady_error")[0] for s in seeds]
                ys = [_stat(s, "events_per_second_steady")[0] for s in seeds]
                ax.plot(xs, ys, ".", color=f"C{k}", ms=4, zorder=3)
        front = sorted((r for r in report.get("kappa_sweep", []) if r["level"] == lv), key=lambda r: r["kappa"])
        if front:
            xs = [_stat(r, "steady_error")[0] for r in front]
            ys = [_stat(r, "events_per_second_steady")[0] for r in front]
            ax.plot(xs, ys, "-", color="k", lw=1, marker=".", ms=5, label="deadband: kappa sweep", zorder=2)
            for r, x, y in zip(front, xs, ys):
                ax.annotate(f"{r['kappa']:g}", (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7)
        ax.axvline(tol["floor"], color="grey", ls="--", lw=1, label="floor (always)")
        ax.axvline(tol["convergence_tol"], color="grey", ls=":", lw=1, label="tolerance")
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):  # (plain numbers at 1, 2, 5 x 10^k, also on a panel under a decade wide)
            axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            axis.set_minor_formatter(NullFormatter())
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(True, which="major", alpha=0.3)
        ax.set_title(f"noise {lv:g} σ / mean d", fontsize=10)
        ax.set_xlabel("steady error (true median max_k |e_k|/d_k²)", fontsize=8)
    axes[0].set_ylabel(f"events / s per agent\n(steady window, from step {p['floor_from_step']})", fontsize=9)
    handles, names = [], []
    for ax in axes:
        for h, n in zip(*ax.get_legend_handles_labels()):
            if n not in names:
                handles.append(h)
                names.append(n)
    fig.legend(handles, names, loc="lower center", fontsize=8, ncol=min(len(names), 5), bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(
        f"{p['formation']}: {p['episodes']} perturbed starts per point, dt = {p['dt']} s, horizon {p['horizon_s']:g} s"
        ": lower left is better (fewer events for the same accuracy)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.12, 1, 0.96))
    return save(fig, path)
