"""Evaluate trigger policies against the paper, by docs/model.md's protocol.

Every policy runs in the same sampled environment, at the same ``dt``, from
the same starts (one per evaluation seed, disjoint from training seeds), with
no termination at convergence and a horizon long enough for every compared
policy to converge. Per policy and formation: means with 95% confidence
intervals, the converged / diverged / stays-converged fractions, and paired
per-seed ratios against the paper's distributed trigger at its defaults.

``learned:PATH`` of a folder of seed runs (``PATH/seed_<s>/``, each a run folder, as ``formation-env train
--seeds`` writes) evaluates every seed on the same starts, each as its own row, and adds an across-seed
summary per formation (:func:`across_seeds`): training seeds are the unit of replication of a learning
result, so each metric gets its mean over seeds with a 95% bootstrap interval over seeds (the per-start
interval beside it), the interquartile mean, the worst seed, the fraction of seeds converging on every start,
and the median seed by events-to-convergence ratio (the one to ship).
"""

from __future__ import annotations

import itertools
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from baselines.policies import Policy, certificate
from baselines.rollout import run_batch
from baselines.specs import SHIELD_PREFIX, policy_from_spec
from formation_env._memory import available_memory
from formation_env.config import parse_env_options
from formation_env.core import resolve_formation

from .stats import BOOTSTRAP_RESAMPLES, bootstrap_ci, mean_ci, scipy_stats

__all__ = [
    "EvalArgs",
    "summarize",
    "evaluate",
    "certified",
    "check_disjoint_seeds",
    "horizon_steps",
    "env_kwargs_for",
    "step_for",
    "seed_runs",
    "across_seeds",
    "check_eval_fields",
    "plan_evaluation",
    "option_mismatch",
    "memory_estimate",
    "check_memory",
    "EVAL_SEED",
    "SELECTION_SEED",
    "REFERENCE",
    "DEFAULT_POLICIES",
    "HORIZON_UNITS",
    "ACROSS_SEED_METRICS",
    "expand_seed_runs",
    "BOOTSTRAP_SEED",
]

#: First evaluation seed. Training seeds are ``seed + k`` for a few hundred k
#: at most (``config.json`` records the range), far below this. (Seeds
#: 1,000,000-1,000,099 were used to choose the shipped policy's recipe among
#: candidates; these were used for nothing before its reported numbers.)
EVAL_SEED = 10_000_000
#: First selection seed: starts for choosing among trained candidates (recipes, the median seed to ship), kept
#: apart from the evaluation seeds the chosen one is then reported on.
SELECTION_SEED = 1_000_000
#: The policy every ratio is taken against: the paper's distributed trigger at its defaults.
REFERENCE = "paper"
#: Default horizon in dimensionless time ``t * mean_k d_k^2``: 12 s on the double
#: tetrahedron (d = 2), where the paper's trigger needs at most about 2.9 s and
#: the descent rule's slowest of the default 100 starts 9.2 s.
HORIZON_UNITS = 48.0
#: What ``formation-env evaluate`` compares with no ``--policy``.
DEFAULT_POLICIES = ("learned", "paper", "modified", "centralized", "descent")

#: Across-seed metrics and which way is worse (``max``: a larger value is the worse seed).
ACROSS_SEED_METRICS = {
    "converged_fraction": "min",
    "stays_converged_fraction": "min",
    "diverged_fraction": "max",
    "events_to_convergence": "max",
    "convergence_time": "max",
    "ratio_events_to_convergence": "max",
    "ratio_convergence_time": "max",
    "events_per_agent": "max",
    "return": "min",
    "control_effort": "max",
    "missed_fraction": "max",
}
#: Sweeps drawn on the Pareto plot (``formation-env evaluate --plot``): the paper's gamma (a = 0.6), the
#: threshold c, the period, and the margin rule's sigma (the paper's guarantee is sigma = 0.14 at its gamma, a).
GAMMA_SWEEP = (0.05, 0.2, 0.4, 0.6, 0.8, 0.95, 0.999)
C_SWEEP = (0.3, 0.6, 0.9, 1.1, 1.3, 1.5, 1.7)
PERIOD_SWEEP = (0.01, 0.02, 0.03, 0.04, 0.06)
SIGMA_SWEEP = (0.02, 0.05, 0.1, 0.14, 0.2, 0.3, 0.45, 0.6)
#: The seed of the bootstrap over seeds (the report is reproducible; the resample count: stats.BOOTSTRAP_RESAMPLES).
BOOTSTRAP_SEED = 0
#: A seed-runs folder's subfolders: ``seed_<s>``.
_SEED_DIR = re.compile(r"seed_([0-9]+)")  # (ASCII digits, as train writes: \d matches other scripts' too)
#: Memory per episode, measured with tracemalloc on this project's policies (the shipped 128x128 network is the
#: largest): a batch holds about 4 KB per agent per start while it runs (activations, state, observations), and
#: each finished episode's metrics about 1 KB, kept for every policy run and formation (2 KB: a margin).
_BYTES_IN_FLIGHT_PER_AGENT = 4_000
_BYTES_KEPT_PER_EPISODE = 2_000
#: A float64 recorded per episode and step, twice at the peak (the per-step arrays and their concatenation).
_BYTES_PER_RECORDED_STEP = 16
#: Share of the available memory an evaluation may plan to use (the rest: Python, numpy, plots, other programs).
_MEMORY_SHARE = 0.5


@dataclass
class EvalArgs:
    """Arguments of ``formation-env evaluate`` (each field is a flag; the command line is generated from them)."""

    policies: tuple[str, ...] = field(
        default=DEFAULT_POLICIES,
        metadata={
            "flag": "--policy",
            "repeatable": True,
            "metavar": "SPEC",
            "help": "a policy spec: paper, modified, centralized, distributed:GAMMA, threshold:C, descent, "
            "margin:SIGMA, "
            "periodic:PERIOD, always, never, learned (the shipped model), learned:PATH (a run folder, or a folder "
            "of seed runs)",
        },
    )
    formations: tuple[str, ...] = field(
        default=("double_tetrahedron",),
        metadata={
            "flag": "--formation",
            "repeatable": True,
            "metavar": "NAME",
            "help": "a formation: library name, random_3d:N[:SEED] or JSON",
        },
    )
    init: str = field(
        default="perturbed",
        metadata={"choices": ("formation", "perturbed"), "help": "formation (its initial positions) or perturbed"},
    )
    init_noise: float = field(default=0.3, metadata={"help": "perturbation, fraction of the mean desired distance"})
    episodes: int = field(default=100, metadata={"help": "episodes (starts) per policy and formation"})
    seed: int = field(
        default=EVAL_SEED, metadata={"help": "first evaluation seed, disjoint from training (episode k uses seed + k)"}
    )
    dt: float = field(default=0.01, metadata={"help": "sampling period (s), the same for every policy"})
    dtau: float = field(
        default=0.0,
        metadata={
            "help": "step in dimensionless time t * mean(d_k^2), the same for every policy: each formation's dt is "
            "dtau / mean(d_k^2) (0.04 gives the double tetrahedron's 0.01 s); 0: every formation at --dt seconds"
        },
    )
    max_cycles: int | None = field(
        default=None,
        metadata={
            "type": int,
            "help": f"horizon in steps; default: {HORIZON_UNITS:g} units of dimensionless time t * mean(d_k^2) "
            "(12 s on the paper's double tetrahedron)",
        },
    )
    local_frames: bool = field(default=True, metadata={"help": "each agent observes in its own random frame"})
    env_options: tuple[str, ...] = field(
        default=(),
        metadata={
            "flag": "--env-option",
            "repeatable": True,
            "metavar": "KEY=VALUE",
            "help": "an environment option beyond the paper, the same for every policy (dynamics, damping, "
            "damping_mode, init_velocity_noise, sensing_noise, actuation_delay, event_dropout, input_bound), "
            "e.g. --env-option sensing_noise=0.002",
        },
    )

    def __post_init__(self) -> None:
        """The scalar fields checked now (formations, policies and memory: :func:`plan_evaluation`)."""
        for name in ("policies", "formations", "env_options"):
            value = getattr(self, name)
            setattr(self, name, (value,) if isinstance(value, str) else tuple(value))
        check_eval_fields(self)


def check_eval_fields(args) -> None:
    """``episodes``, ``seed``, ``dt``, ``max_cycles`` of ``args``, each refused naming the field, its value and
    what is expected (the command line names its flags instead: ``formation_cli.common.flags_in_errors``)."""
    from formation_env.config import MAX_CYCLES

    def integer(v) -> bool:
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    if not integer(args.episodes) or args.episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {args.episodes!r}")
    if not integer(args.seed) or args.seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {args.seed!r}")
    if isinstance(args.dt, bool) or not isinstance(args.dt, (int, float, np.floating, np.integer)):
        raise TypeError(f"dt must be a number, got {args.dt!r}")
    if not (math.isfinite(args.dt) and args.dt > 0):
        raise ValueError(f"dt must be positive and finite, got {args.dt!r}")
    dtau = getattr(args, "dtau", 0.0)
    if isinstance(dtau, bool) or not isinstance(dtau, (int, float, np.floating, np.integer)):
        raise TypeError(f"dtau must be a number (0: every formation at dt), got {dtau!r}")
    if not (math.isfinite(dtau) and dtau >= 0):
        raise ValueError(f"dtau must be non-negative and finite (0: every formation at dt), got {dtau!r}")
    if dtau > 0 and args.dt != EvalArgs.dt:
        raise ValueError(f"give dt ({args.dt!r}) or dtau ({dtau!r}), not both: dtau sets each formation's dt")
    if args.max_cycles is not None and (not integer(args.max_cycles) or not 1 <= args.max_cycles <= MAX_CYCLES):
        raise ValueError(
            f"max_cycles must be an integer from 1 to the environment's MAX_CYCLES = "
            f"{MAX_CYCLES:.0e}, got {args.max_cycles!r}"
        )


def _events_to_convergence(episodes: list[dict]) -> list[float | None]:
    """Per episode: events to convergence per agent, or None where it never converged."""
    return [
        None if m["events_to_convergence"] is None else float(np.mean(m["events_to_convergence"])) for m in episodes
    ]


def summarize(episodes: list[dict], reference: list[dict] | None = None) -> dict:
    """One policy's episodes on one formation as docs/model.md's evaluation metrics.

    ``events_to_convergence`` and ``events_per_agent`` are per agent (the mean
    over agents of each episode). Each statistic says over how many episodes it
    is taken (``n``): ``events_to_convergence``, ``convergence_time`` and the
    ratios over the converged episodes only; ``events_per_agent`` and
    ``control_effort`` over the episodes that did not diverge; ``return`` over
    all. ``reference`` (the paper's episodes from the same seeds) adds the
    paired per-seed ratios ``ratio_events_to_convergence`` and
    ``ratio_convergence_time`` (over the seeds where both converged), and
    ``missed_fraction``: the fraction of starts where the reference converged
    and this policy did not (0: it converges on every start the paper does).
    """
    conv = [m["convergence_time"] is not None for m in episodes]
    etc = _events_to_convergence(episodes)
    gaps = [m["min_inter_event_time"] for m in episodes if m["min_inter_event_time"] is not None]
    out = {
        "episodes": len(episodes),
        "converged_fraction": float(np.mean(conv)),
        "diverged_fraction": float(np.mean([m["diverged"] for m in episodes])),
        "stays_converged_fraction": float(np.mean([m["converged_at_end"] and not m["diverged"] for m in episodes])),
        "events_to_convergence": mean_ci(etc),
        "convergence_time": mean_ci([m["convergence_time"] for m in episodes]),
        "events_per_agent": mean_ci([float(np.mean(m["events_per_agent"])) for m in episodes if not m["diverged"]]),
        "return": mean_ci([m["return"] for m in episodes]),
        "control_effort": mean_ci([m["control_effort"] for m in episodes if not m["diverged"]]),
        "min_inter_event_time": min(gaps) if gaps else None,
    }
    if reference is not None:
        if [m["seed"] for m in reference] != [m["seed"] for m in episodes]:
            raise ValueError("paired ratios need the reference's episodes from the same seeds")
        ref_etc = _events_to_convergence(reference)
        missed = [
            b["convergence_time"] is not None and a["convergence_time"] is None for a, b in zip(episodes, reference)
        ]
        out["missed_fraction"] = float(np.mean(missed))
        out["ratio_events_to_convergence"] = mean_ci(
            [a / b if a is not None and b else None for a, b in zip(etc, ref_etc)]
        )
        out["ratio_convergence_time"] = mean_ci(
            [
                a["convergence_time"] / b["convergence_time"]
                if a["convergence_time"] is not None and b["convergence_time"]
                else None
                for a, b in zip(episodes, reference)
            ]
        )
    return out


def horizon_steps(args: EvalArgs, formation) -> int:
    """``args.max_cycles``, or :data:`HORIZON_UNITS` of the formation's dimensionless time in steps."""
    return _horizon_steps(args, formation)


def step_for(args: EvalArgs, formation) -> float:
    """The ``dt`` every policy runs ``formation`` at: ``args.dtau / time_unit`` when ``args.dtau`` > 0 (a step of
    ``dtau`` in dimensionless time), else ``args.dt``."""
    dtau = getattr(args, "dtau", 0.0)
    return dtau / resolve_formation(formation).time_unit if dtau > 0 else args.dt


def _horizon_steps(args: EvalArgs, formation) -> int:
    from formation_env.config import MAX_CYCLES

    if args.max_cycles is not None:
        return args.max_cycles
    f = resolve_formation(formation)
    dt = step_for(args, f)
    steps = HORIZON_UNITS / (f.time_unit * dt)
    if not steps <= MAX_CYCLES:  # (also NaN; ceil would overflow or fail there)
        raise ValueError(
            f"dt {dt:g} makes the default horizon ({HORIZON_UNITS:g} units of "
            f"dimensionless time on {f.name}) {steps:.3g} steps, more than the environment's "
            f"MAX_CYCLES = {MAX_CYCLES:.0e}; use a larger dt or set max_cycles"
        )
    # (the 1e-9: a horizon that is a whole number of steps up to roundoff is that number, not one more)
    return max(1, int(math.ceil(steps - 1e-9)))


def env_kwargs_for(args: EvalArgs, formation) -> dict:
    """The evaluation environment: the env's default reward, except a divergence penalty at least the time cost of
    the whole horizon (so that ``return`` never ranks a diverging episode above one that never converges)."""
    from formation_env.config import EnvConfig

    f = resolve_formation(formation)
    steps = _horizon_steps(args, f)
    base = EnvConfig()
    dt = step_for(args, f)
    penalty = max(base.divergence_penalty, base.time_cost * f.time_unit * dt * steps)
    return dict(
        formation=f,
        init=args.init,
        init_noise=args.init_noise,
        dt=dt,
        max_cycles=steps,
        local_frames=args.local_frames,
        terminate_on_convergence=False,
        divergence_penalty=penalty,
        **parse_env_options(args.env_options),
    )


#: Environment options under which no continuous-time bound on dV/dt holds (a policy's certificate is void).
_VOIDING_OPTIONS = {"sensing_noise": 0.0, "actuation_delay": 0, "event_dropout": 0.0, "input_bound": None}


def certified(policy: Policy, env_kwargs: dict) -> float | None:
    """The sigma of the bound ``dV/dt <= -sigma sum_i |g_i|^2`` that ``policy`` carries in this evaluation
    (:func:`baselines.policies.certificate`, or the environment's ``shield_margin``, whichever is larger), or
    None: the bound is a continuous-time property of the single integrator without sensing or actuation
    effects, so under the double integrator, noise, delay, dropout or saturation nothing is certified."""
    if env_kwargs.get("dynamics", "single") != "single":
        return None
    if any(env_kwargs.get(k, off) != off for k, off in _VOIDING_OPTIONS.items()):
        return None
    sigmas = [s for s in (certificate(policy), env_kwargs.get("shield_margin") or None) if s is not None]
    return max(sigmas) if sigmas else None


def check_disjoint_seeds(policy: Policy, seeds: list[int]) -> None:
    """Refuse to evaluate a learned policy on the seeds it was trained on (its ``config.json`` says which)."""
    rng = getattr(policy, "config", {}).get("training_seeds")
    if rng and max(seeds) >= rng["first"] and min(seeds) <= rng["last"]:
        raise ValueError(
            f"evaluation seeds {min(seeds)}..{max(seeds)} overlap {policy.name}'s training seeds "
            f"{rng['first']}..{rng['last']}; use --seed {EVAL_SEED} (the default) or another disjoint range"
        )


def seed_runs(path) -> list[tuple[int, Path]]:
    """``[(seed, PATH/seed_<seed>), ...]`` (by seed) when ``path`` is a folder of seed runs, else ``[]``.

    A folder of seed runs is one that is not itself a run folder (no ``config.json``) and holds ``seed_<s>/``
    folders, as ``formation-env train --seeds`` writes (each is then read as a run folder by LearnedPolicy).
    """
    folder = Path(path)
    if not folder.is_dir() or (folder / "config.json").exists():
        return []
    found = sorted((int(m.group(1)), d) for d in folder.iterdir() if d.is_dir() and (m := _SEED_DIR.fullmatch(d.name)))
    for (s, a), (t, b) in itertools.pairwise(found):  # (the across-seed table is keyed by seed: one run would be lost)
        if s == t:
            raise ValueError(
                f"{folder} holds {a.name} and {b.name}, both the run of seed_{s}: keep one (train writes seed_<s>)"
            )
    return found


def option_mismatch(policy: Policy, env_kwargs: dict) -> str | None:
    """How the environment a learned policy was trained in (its ``config.json``'s ``env_kwargs``) differs from
    ``env_kwargs`` in ``dt`` and the options beyond the paper (:data:`~formation_env.config.OPTION_FIELDS`), or
    None. The defaults fill what either side leaves out (a run trained without options trained at them)."""
    from formation_env.config import OPTION_FIELDS, EnvConfig

    config = getattr(policy, "config", {})
    trained = config.get("env_kwargs")
    if not isinstance(trained, list) or not trained:
        return None
    base = EnvConfig()
    # A run trained in dimensionless time (dtau > 0: each formation at dt = dtau / time_unit) is compared by its
    # step in dimensionless time, dt * time_unit here, not by one formation's dt.
    args = config.get("args")
    dtau = args.get("dtau") if isinstance(args, dict) else None
    dtau = float(dtau) if isinstance(dtau, (int, float)) and not isinstance(dtau, bool) and dtau > 0 else None
    keys = ("dt", *OPTION_FIELDS) if dtau is None else OPTION_FIELDS
    now = {k: env_kwargs.get(k, getattr(base, k)) for k in keys}
    # A policy that acts with the shield itself (a learned one, as trained; or wrapped in Shielded) meets the
    # trained shield_margin without the environment's.
    own = getattr(policy, "shield_margin", None) or getattr(policy, "sigma", None)
    if own and not now["shield_margin"]:
        now["shield_margin"] = own
    diffs = []
    if dtau is not None:
        here = env_kwargs.get("dt", base.dt) * resolve_formation(env_kwargs.get("formation", base.formation)).time_unit
        if not math.isclose(here, dtau, rel_tol=1e-9):
            diffs.append(f"dtau={json_key(dtau)} (here dt * mean(d_k^2) = {json_key(here)})")
    for k in keys:
        was = sorted({json_key(kw.get(k, getattr(base, k))) for kw in trained if isinstance(kw, dict)})
        if was and was != [json_key(now[k])]:
            diffs.append(f"{k}={'/'.join(was)} (here {json_key(now[k])})")
    if not diffs:
        return None
    return (
        f"{policy.name} was trained with {', '.join(diffs)}: this evaluation runs it off its training "
        "conditions (pass the same --env-option / --dt / --dtau to evaluate it as trained)"
    )


def json_key(value) -> str:
    """A value as ``config.json`` would spell it (so 0.3 read back and 0.3 given compare equal), a number as a
    float (``damping=1`` at training and ``damping=1.0`` here are one setting: EnvConfig reads both as 1.0)."""
    import json

    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
        value = float(value)
    return json.dumps(value)


def memory_estimate(episodes: int, agents: int, runs: int, formations: int, recorded_steps: int = 0) -> int:
    """Bytes an evaluation keeps at its peak: one batch of ``episodes`` starts of the largest formation
    (``agents``) in flight, the metrics of every episode of ``runs`` policy runs on ``formations``, and
    ``recorded_steps`` steps of one float per episode recorded during a run (robustness' steady error)."""
    return (
        episodes * agents * _BYTES_IN_FLIGHT_PER_AGENT
        + episodes * runs * formations * _BYTES_KEPT_PER_EPISODE
        + episodes * recorded_steps * _BYTES_PER_RECORDED_STEP
    )


def check_memory(episodes: int, need: int, what: str) -> None:
    """Refuse ``episodes`` whose :func:`memory_estimate` ``need`` exceeds :data:`_MEMORY_SHARE` of the memory
    available now (:func:`formation_env._memory.available_memory`), naming ``what`` the estimate counts and the
    largest count that fits; before anything of the size of ``episodes`` is built."""
    have, source = available_memory()
    if need > _MEMORY_SHARE * have:
        raise ValueError(
            f"episodes {episodes} would need about {need / 1e9:.3g} GB of memory ({what}), more than "
            f"{_MEMORY_SHARE:.0%} of the {have / 1e9:.3g} GB available ({source}); at most "
            f"{int(_MEMORY_SHARE * have / (need / episodes))} fit at once"
        )


def expand_seed_runs(policies) -> tuple[list, dict[str, dict[str, int]]]:
    """``(specs, groups)``: the policy specs to run, with each ``learned:PATH`` (or ``shielded:learned:PATH``) of
    a folder of seed runs replaced by one ``learned:PATH/seed_<s>`` per seed (in seed order, repeats dropped), and
    ``groups`` ``{folder spec: {seed spec: seed}}``."""
    specs: list = []
    groups: dict[str, dict[str, int]] = {}
    for spec in dict.fromkeys(policies):
        shield = SHIELD_PREFIX if isinstance(spec, str) and spec.startswith(SHIELD_PREFIX) else ""
        name, _, path = spec[len(shield) :].partition(":") if isinstance(spec, str) else ("", "", "")
        runs = seed_runs(path) if name == "learned" and path else []
        if runs:
            groups[spec] = {f"{shield}learned:{d}": s for s, d in runs}
            specs += [x for x in groups[spec] if x not in specs]
        elif spec not in specs:
            specs.append(spec)
    return specs, groups


def plan_evaluation(args: EvalArgs) -> dict:
    """Everything :func:`evaluate` checks before it runs anything: every policy spec built (a folder of seed
    runs expanded into one ``learned:PATH/seed_<s>`` per seed), the seeds disjoint from training, every
    formation's environment, the memory the run needs against what is available, and the env-option mismatches
    of learned policies. Messages name the fields (``dt``; the command line names its flags: ``--dt``)."""
    check_eval_fields(args)
    seeds = range(args.seed, args.seed + args.episodes)  # (listed after the memory check: 10**9 of them is 36 GB)
    options = parse_env_options(args.env_options)  # (names checked before any run; EnvConfig checks values)
    from formation_env.config import EnvConfig

    formations = [resolve_formation(spec) for spec in args.formations]
    kwargs = {}
    for f in formations:
        kwargs[f.name] = env_kwargs_for(args, f)
        EnvConfig.from_kwargs(**kwargs[f.name])
    specs, groups = expand_seed_runs(args.policies)
    agents = max(f.n for f in formations)
    check_memory(
        args.episodes,
        memory_estimate(args.episodes, agents, len(specs) + 1, len(formations)),
        f"{len(specs) + 1} policy runs on {len(formations)} formation(s), up to {agents} agents",
    )
    seeds = list(seeds)
    policies = {spec: policy_from_spec(spec) for spec in specs}  # (every spec checked before any run)
    for pol in policies.values():
        check_disjoint_seeds(pol, seeds)
    mismatches = []
    for f in formations:
        for spec in specs:
            note = option_mismatch(policies[spec], kwargs[f.name])
            if note and note not in mismatches:
                mismatches.append(note)
    return {
        "args": args,
        "seeds": seeds,
        "options": options,
        "formations": formations,
        "env_kwargs": kwargs,
        "specs": specs,
        "policies": policies,
        "groups": groups,
        "mismatches": mismatches,
    }


def evaluate(args: EvalArgs, progress=None, references: dict | None = None, plan: dict | None = None) -> dict:
    """Every policy on every formation; ``{"protocol": ..., "results": [one object per policy and formation]}``,
    and ``"across_seeds"`` (one object per folder of seed runs and formation, :func:`across_seeds`) when a
    ``learned:PATH`` names such a folder.

    ``progress(text)`` is called before each run, if given; ``references``, if
    a dict, receives the paper's episodes per formation name (for plots). A learned policy trained with other
    env options or ``dt`` than the evaluation's is run, with a ``UserWarning`` and a note in the protocol
    (a policy off its training conditions is a fair question, e.g. under noise, but never a silent one).
    ``plan``: :func:`plan_evaluation` of these ``args``, when the caller has made it already (every policy is
    then loaded once, not twice); None: made here.
    """
    if plan is None:
        plan = plan_evaluation(args)
    elif plan.get("args") is not args:
        raise ValueError("plan must be plan_evaluation(args) of these args (pass plan=None to plan here)")
    seeds, specs, policies = plan["seeds"], plan["specs"], plan["policies"]
    for note in plan["mismatches"]:
        warnings.warn(note, UserWarning, stacklevel=2)
    results = []
    for f in plan["formations"]:
        kwargs = plan["env_kwargs"][f.name]
        ref = run_batch(policy_from_spec(REFERENCE), seeds, **kwargs)
        if references is not None:
            references[f.name] = ref
        for spec in specs:
            if progress is not None:
                progress(f"{f.name}: {spec}")
            eps = ref if spec == REFERENCE else run_batch(policies[spec], seeds, **kwargs)
            results.append(
                {
                    "policy": spec,
                    "formation": f.name,
                    "horizon_s": round(kwargs["max_cycles"] * kwargs["dt"], 9),
                    **summarize(eps, ref),
                    "certified": certified(policies[spec], kwargs),
                }
            )
    across = []
    for group, members in plan["groups"].items():
        for f in plan["formations"]:
            rows = {members[r["policy"]]: r for r in results if r["formation"] == f.name and r["policy"] in members}
            across.append({"policy": group, "formation": f.name, **across_seeds(rows)})
    protocol = {
        "dt": args.dt,
        "dtau": args.dtau,
        "max_cycles": args.max_cycles,
        "horizon_units": HORIZON_UNITS,
        "init": args.init,
        "init_noise": args.init_noise,
        "episodes": args.episodes,
        "seeds": [seeds[0], seeds[-1]],
        "local_frames": args.local_frames,
        "reference": REFERENCE,
        "events": "per agent, t = 0 included",
        "ci": "95% t interval of the mean",
        "return": "the env's default reward; divergence_penalty at least the whole horizon's time cost",
        **({"env_options": plan["options"]} if plan["options"] else {}),
        **({"warnings": plan["mismatches"]} if plan["mismatches"] else {}),
    }
    if across:
        protocol["across_seeds"] = {
            "unit": "training seed (each seed's value is its mean over the same starts)",
            "ci": f"95% percentile bootstrap interval of the mean over seeds (scipy.stats.bootstrap, "
            f"{BOOTSTRAP_RESAMPLES} resamples, Generator seed {BOOTSTRAP_SEED})",
            "per_start_ci95": "mean over seeds of each seed's 95% t half-width over starts",
            "iqm": "interquartile mean over seeds (scipy.stats.trim_mean, 25% cut from each end)",
            "median_seed": "the seed whose events-to-convergence ratio is the median (the lower one of an even "
            "count; a seed that never converged ranks last)",
        }
    report = {"protocol": protocol, "results": results}
    if across:
        report["across_seeds"] = across
    return report


def across_seeds(rows: dict[int, dict]) -> dict:
    """One formation's summaries of the runs of several training seeds (``{seed: summarize(...)}``) as numbers
    across seeds: per metric of :data:`ACROSS_SEED_METRICS` the mean over seeds, its 95% bootstrap interval over
    seeds (a fresh Generator seeded :data:`BOOTSTRAP_SEED` per metric: the same numbers whatever else is in the
    report), the interquartile mean, the worst seed and its value, the mean per-start half-width, and over how
    many seeds (a seed whose metric is undefined, e.g. that never converged, is left out and counted apart);
    then the fraction of seeds converging on every start and the median seed by events-to-convergence ratio."""
    stats = scipy_stats()

    seeds = sorted(rows)
    out: dict = {"seeds": seeds, "metrics": {}}
    for metric, worse in ACROSS_SEED_METRICS.items():
        per_seed, halves = {}, []
        for s in seeds:
            v = rows[s].get(metric)
            if isinstance(v, dict):
                if v.get("ci95") is not None:
                    halves.append(v["ci95"])
                v = v.get("mean")
            if v is not None and np.isfinite(v):
                per_seed[s] = float(v)
        if not per_seed:
            out["metrics"][metric] = {"mean": None, "n": 0}
            continue
        vals = np.array(list(per_seed.values()))
        pick = max if worse == "max" else min
        worst = pick(per_seed, key=lambda s: per_seed[s])
        out["metrics"][metric] = {
            "mean": float(vals.mean()),
            "ci95": bootstrap_ci(vals, np.random.default_rng(BOOTSTRAP_SEED)),
            "iqm": float(stats.trim_mean(vals, 0.25)),
            "worst": per_seed[worst],
            "worst_seed": worst,
            "per_start_ci95": float(np.mean(halves)) if halves else None,
            "n": len(per_seed),
            "per_seed": per_seed,
        }
    out["all_starts_converged_fraction"] = float(np.mean([rows[s]["converged_fraction"] == 1.0 for s in seeds]))
    ratio = {s: (rows[s].get("ratio_events_to_convergence") or {}).get("mean") for s in seeds}
    ranked = sorted(seeds, key=lambda s: (ratio[s] is None, ratio[s] if ratio[s] is not None else 0.0, s))
    out["median_seed"] = ranked[(len(ranked) - 1) // 2]
    return out
