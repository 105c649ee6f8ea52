"""Evaluate trigger policies against the paper, by DESIGN.md's protocol.

Every policy runs in the same sampled environment, at the same ``dt``, from
the same starts (one per evaluation seed, disjoint from training seeds), with
no termination at convergence and a horizon long enough for every compared
policy to converge. Per policy and formation: means with 95% confidence
intervals, the converged / diverged / stays-converged fractions, and paired
per-seed ratios against the paper's distributed trigger at its defaults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from formation_env.config import parse_env_options
from formation_env.core import resolve_formation
from formation_env.vector import FormationVecEnv

from .policies import POLICY_NAMES, Policy, make_policy

__all__ = ["EvalArgs", "run_batch", "summarize", "evaluate", "check_disjoint_seeds", "policy_from_spec", "horizon_steps", "env_kwargs_for",
           "mean_ci", "EVAL_SEED", "REFERENCE", "DEFAULT_POLICIES", "HORIZON_UNITS"]

#: First evaluation seed. Training seeds are ``seed + k`` for a few hundred k
#: at most (``config.json`` records the range), far below this. (Seeds
#: 1,000,000-1,000,099 were used to choose the shipped policy's recipe among
#: candidates; these were used for nothing before its reported numbers.)
EVAL_SEED = 10_000_000
#: The policy every ratio is taken against: the paper's distributed trigger at its defaults.
REFERENCE = "paper"
#: Default horizon in dimensionless time ``t * mean_k d_k^2``: 12 s on the double
#: tetrahedron (d = 2), where the paper's trigger needs at most about 2.9 s and
#: the descent rule's slowest of the default 100 starts 9.2 s.
HORIZON_UNITS = 48.0
#: What ``formation-env evaluate`` compares with no ``--policy``.
DEFAULT_POLICIES = ("learned", "paper", "modified", "centralized", "descent")


@dataclass
class EvalArgs:
    """Arguments of ``formation-env evaluate``."""

    policies: tuple[str, ...] = field(default=DEFAULT_POLICIES, metadata={"help": "policy specs (see policy_from_spec)"})
    formations: tuple[str, ...] = field(default=("double_tetrahedron",), metadata={"help": "formations"})
    init: str = field(default="perturbed", metadata={"help": "formation (its initial positions) or perturbed"})
    init_noise: float = field(default=0.3, metadata={"help": "perturbation, fraction of the mean desired distance"})
    episodes: int = field(default=100, metadata={"help": "episodes (starts) per policy and formation"})
    seed: int = field(default=EVAL_SEED, metadata={"help": "first evaluation seed (episode k uses seed + k)"})
    dt: float = field(default=0.01, metadata={"help": "sampling period (s), the same for every policy"})
    max_cycles: int | None = field(default=None, metadata={
        "help": "horizon in steps; default: HORIZON_UNITS of dimensionless time (12 s on the paper's scenario)"})
    local_frames: bool = field(default=True, metadata={"help": "each agent observes in its own random frame"})
    env_options: tuple[str, ...] = field(default=(), metadata={
        "help": "KEY=VALUE environment options beyond the paper (formation_env.config.OPTION_FIELDS), the same "
                "for every policy"})


def policy_from_spec(spec: str) -> Policy:
    """A policy from ``name`` or ``name:PARAM``.

    ``paper`` (= ``distributed``, the paper's defaults), ``modified``,
    ``centralized``, ``distributed:GAMMA``, ``threshold:C``, ``descent``,
    ``periodic:PERIOD``, ``always``, ``never``, ``learned`` (the shipped model)
    and ``learned:PATH`` (a run folder).
    """
    from .learned import LearnedPolicy

    if not isinstance(spec, str):
        raise TypeError(f"a policy spec is a string such as 'paper' or 'threshold:1.2', got {spec!r}")
    name, colon, arg = spec.partition(":")
    if colon and not arg:
        raise ValueError(f"policy spec {spec!r} ends with ':'; give a parameter or drop the colon")
    known = ("paper", "learned", *POLICY_NAMES)
    if name not in known:
        raise ValueError(f"unknown policy {spec!r}; expected one of {', '.join(known)} (some take ':PARAM', e.g. "
                         "threshold:1.2, learned:PATH)")
    if name == "learned":
        return LearnedPolicy(arg, name=f"learned:{arg}") if arg else LearnedPolicy()
    params = {"distributed": "gamma", "threshold": "c", "periodic": "period", "centralized": "gamma"}
    if name == "paper":
        if arg:
            raise ValueError("'paper' takes no parameter; use distributed:GAMMA")
        policy = make_policy("distributed")
    elif arg:
        if name not in params:
            raise ValueError(f"policy {name!r} takes no parameter, got {spec!r}")
        try:
            value = float(arg)
        except ValueError:
            raise ValueError(f"bad parameter in policy spec {spec!r}: {arg!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"bad parameter in policy spec {spec!r}: {arg!r} is not finite")
        policy = make_policy(name, **{params[name]: value})
    else:
        policy = make_policy(name)
    policy.name = spec
    return policy


def run_batch(policy: Policy, seeds, *, on_step=None, **env_kwargs) -> list[dict]:
    """One episode per seed, all at once in a :class:`FormationVecEnv`; DESIGN.md's metrics of each, plus ``return``.

    An episode ends at divergence or after ``max_cycles`` steps (no
    termination at convergence unless ``env_kwargs`` ask for it).
    ``on_step(env, actions, infos, live)``, if given, is called after every
    step, before the ended copies leave ``live`` (``(B,)`` bool: the copies
    whose episode that step belonged to; a copy that ended is already reset,
    so read its ``env`` arrays only where ``live & ~infos["done"]``).
    """
    seeds = [int(s) for s in seeds]
    env = FormationVecEnv(len(seeds), **env_kwargs)
    policy.bind(env).reset()
    obs, _ = env.reset(seed=seeds)
    results: list[dict | None] = [None] * len(seeds)
    returns = np.zeros(len(seeds))
    live = np.ones(len(seeds), dtype=bool)
    while live.any():
        actions = policy.act(obs, env.state() if policy.needs_state else None)
        obs, rewards, _, _, infos = env.step(actions)
        returns[live] += rewards[live, 0]
        if on_step is not None:
            on_step(env, actions, infos, live)
        for b in np.flatnonzero(infos["done"] & live):
            results[b] = {**infos["episode_metrics"][b], "return": float(returns[b]), "seed": seeds[b]}
        live &= ~infos["done"]
    env.close()
    return results


#: Student's t 0.975 quantiles for 1..30 degrees of freedom (beyond, the normal-approximation series below).
_T975 = (12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010, 2.1788, 2.1604,
         2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555,
         2.0518, 2.0484, 2.0452, 2.0423)


def _t975(df: int) -> float:
    """The 0.975 quantile of Student's t: tabulated to df = 30, then Cornish-Fisher (< 0.01% off there)."""
    if df <= 0:
        return math.nan
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959963984540054
    return (z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
            + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3))


def mean_ci(values) -> dict:
    """``{"mean", "ci95", "n"}`` of the finite values (``ci95``: half-width of a t interval; None if n < 2)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "ci95": None, "n": 0}
    half = _t975(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size) if v.size > 1 else None
    return {"mean": float(v.mean()), "ci95": None if half is None else float(half), "n": int(v.size)}


def _events_to_convergence(episodes: list[dict]) -> list[float | None]:
    """Per episode: events to convergence per agent, or None where it never converged."""
    return [None if m["events_to_convergence"] is None else float(np.mean(m["events_to_convergence"]))
            for m in episodes]


def summarize(episodes: list[dict], reference: list[dict] | None = None) -> dict:
    """One policy's episodes on one formation as DESIGN.md's evaluation metrics.

    ``events_to_convergence`` and ``events_per_agent`` are per agent (the mean
    over agents of each episode). Each statistic says over how many episodes it
    is taken (``n``): ``events_to_convergence``, ``convergence_time`` and the
    ratios over the converged episodes only; ``events_per_agent`` and
    ``control_effort`` over the episodes that did not diverge; ``return`` over
    all. ``reference`` (the paper's episodes from the same seeds) adds the
    paired per-seed ratios ``ratio_events_to_convergence`` and
    ``ratio_convergence_time`` (over the seeds where both converged).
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
        out["ratio_events_to_convergence"] = mean_ci(
            [a / b if a is not None and b else None for a, b in zip(etc, ref_etc)])
        out["ratio_convergence_time"] = mean_ci(
            [a["convergence_time"] / b["convergence_time"]
             if a["convergence_time"] is not None and b["convergence_time"] else None
             for a, b in zip(episodes, reference)])
    return out


def horizon_steps(args: EvalArgs, formation) -> int:
    """``args.max_cycles``, or :data:`HORIZON_UNITS` of the formation's dimensionless time in steps."""
    if args.max_cycles is not None:
        return args.max_cycles
    f = resolve_formation(formation)
    return int(math.ceil(HORIZON_UNITS / (f.time_unit * args.dt) - 1e-9))


def env_kwargs_for(args: EvalArgs, formation) -> dict:
    """The evaluation environment: the env's default reward, except a divergence penalty at least the time cost of
    the whole horizon (so that ``return`` never ranks a diverging episode above one that never converges)."""
    from formation_env.engine import EnvConfig

    f = resolve_formation(formation)
    steps = horizon_steps(args, f)
    base = EnvConfig()
    penalty = max(base.divergence_penalty, base.time_cost * f.time_unit * args.dt * steps)
    return dict(formation=f, init=args.init, init_noise=args.init_noise, dt=args.dt, max_cycles=steps,
                local_frames=args.local_frames, terminate_on_convergence=False, divergence_penalty=penalty,
                **parse_env_options(args.env_options))


def check_disjoint_seeds(policy: Policy, seeds: list[int]) -> None:
    """Refuse to evaluate a learned policy on the seeds it was trained on (its ``config.json`` says which)."""
    rng = getattr(policy, "config", {}).get("training_seeds")
    if rng and max(seeds) >= rng["first"] and min(seeds) <= rng["last"]:
        raise ValueError(f"evaluation seeds {min(seeds)}..{max(seeds)} overlap {policy.name}'s training seeds "
                         f"{rng['first']}..{rng['last']}; use --seed {EVAL_SEED} (the default) or another disjoint range")


def evaluate(args: EvalArgs, progress=None, references: dict | None = None) -> dict:
    """Every policy on every formation; ``{"protocol": ..., "results": [one object per policy and formation]}``.

    ``progress(text)`` is called before each run, if given; ``references``, if
    a dict, receives the paper's episodes per formation name (for plots).
    """
    if isinstance(args.seed, bool) or not isinstance(args.seed, (int, np.integer)) or args.seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {args.seed!r}")
    if isinstance(args.episodes, bool) or not isinstance(args.episodes, (int, np.integer)) or args.episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {args.episodes!r}")
    seeds = list(range(args.seed, args.seed + args.episodes))
    options = parse_env_options(args.env_options)  # (names checked before any run; EnvConfig checks values)
    specs = list(dict.fromkeys(args.policies))
    policies = {spec: policy_from_spec(spec) for spec in specs}  # (every spec checked before any run)
    for p in policies.values():
        check_disjoint_seeds(p, seeds)
    results = []
    for spec_f in args.formations:
        f = resolve_formation(spec_f)
        kwargs = env_kwargs_for(args, f)
        ref = run_batch(policy_from_spec(REFERENCE), seeds, **kwargs)
        if references is not None:
            references[f.name] = ref
        for spec in specs:
            if progress is not None:
                progress(f"{f.name}: {spec}")
            eps = ref if spec == REFERENCE else run_batch(policies[spec], seeds, **kwargs)
            results.append({"policy": spec, "formation": f.name, "horizon_s": round(kwargs["max_cycles"] * args.dt, 9),
                            **summarize(eps, ref)})
    protocol = {"dt": args.dt, "max_cycles": args.max_cycles, "horizon_units": HORIZON_UNITS,
                "init": args.init, "init_noise": args.init_noise, "episodes": args.episodes,
                "seeds": [seeds[0], seeds[-1]], "local_frames": args.local_frames, "reference": REFERENCE,
                "events": "per agent, t = 0 included", "ci": "95% t interval of the mean",
                "return": "the env's default reward; divergence_penalty at least the whole horizon's time cost",
                **({"env_options": options} if options else {})}
    return {"protocol": protocol, "results": results}
