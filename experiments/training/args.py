"""The arguments of a training run (:class:`TrainArgs`; the command line is generated from it) and what
follows from them alone: each formation's environment, each seed's run folder, what ``config.json`` records."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from formation_env.config import parse_env_options
from formation_env.core import INVARIANT_FEATURES, resolve_formation
from formation_env.core.features import DELAY_FEATURES, check_features
from formation_env.core.library import random_family

__all__ = [
    "TrainArgs",
    "env_kwargs_of",
    "training_formations",
    "step_of",
    "TRAIN_FORMATION_SEEDS",
    "MIX_SIZE_RANGE",
    "args_from_config",
    "recorded_args",
    "seed_folder",
    "available_cores",
    "EPISODE_METRICS",
    "BACKENDS",
    "ALGORITHMS",
    "RUN_CONTROL_FIELDS",
]

#: The episode metrics logged during training, as ``trigger/<name>``.
EPISODE_METRICS = ("events_to_convergence", "convergence_time", "converged_fraction", "diverged_fraction")

#: Formation seeds (first, last; inclusive) the training's random formations are drawn from (``random_2d:N:*``):
#: random formations from seeds outside it (1,000,000 on) were never trained on.
TRAIN_FORMATION_SEEDS = (0, 999_999)
#: Agents (first, last; inclusive) of a family trained on (``--mix-sizes``, ``random_2d:N:*``): the issue's
#: training distribution is n = 4..16, and its evaluation goes up to n = 20.
MIX_SIZE_RANGE = (4, 20)

#: Training libraries ``train`` can run on.
BACKENDS = ("sb3", "rllib", "benchmarl")
#: The run's own fields a training condition (``conditions``) may override beside the environment options.
CONDITION_FIELDS = ("error_weight", "convergence_tol", "divergence_penalty", "trigger_cost", "time_cost")

#: The algorithms ``backend="benchmarl"`` trains (BenchMARL's discrete-action ones; sb3 and rllib train PPO).
ALGORITHMS = ("mappo", "ippo", "qmix", "vdn", "iql", "masac", "isac")

#: Fields that say how to run the training, not what is trained: not recorded in ``config.json``'s ``args``
#: (so a seed folder's config is the one ``--seed s`` writes, and a retrain from it never overwrites by itself).
RUN_CONTROL_FIELDS = ("seeds", "workers", "overwrite")


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS tells it, else ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # (macOS and Windows have no sched_getaffinity)
        return max(1, os.cpu_count() or 1)


def seed_folder(root, seed: int) -> Path:
    """The run folder of training seed ``seed`` inside a folder of seed runs: ``ROOT/seed_<seed>``."""
    return Path(root) / f"seed_{int(seed)}"


@dataclass
class TrainArgs:
    """Arguments of ``formation-env train`` (each field is a flag: ``--timesteps``, ``--formations``, ...).

    The defaults are the recipe of the shipped policy (``baselines/models/ppo_trigger``):
    ``formation-env train --out baselines/models/ppo_trigger`` retrains it.

    ``seed`` or ``seeds``, not both: with ``seeds`` (one run per seed, each at its own seed), leave ``seed`` at
    its default 0. A ``seed`` other than 0 beside ``seeds`` is refused; an explicit ``seed=0`` cannot be told
    from the default here and is ignored (the command line tells them apart and refuses ``--seed 0 --seeds``).
    """

    formations: tuple[str, ...] = field(
        default=("double_tetrahedron",),
        metadata={
            "help": "formations trained on together, 2-D and 3-D mixed (library names, random_3d:N[:SEED], JSON, "
            "or random_2d:N:* / random_3d:N:*: a new random formation each episode)"
        },
    )
    features: tuple[str, ...] = field(
        default=INVARIANT_FEATURES,
        metadata={
            "help": "invariant features the policy reads, in order: the six of formation_env.core.INVARIANT_FEATURES "
            "(the default) and/or the optional ones (formation_env.core.features.OPTIONAL_FEATURES: "
            "log_staleness_over_floor, log_error_over_floor, applied_descent_cosine, in_flight_fraction, "
            "last_trigger_ok)"
        },
    )
    init: str = field(
        default="perturbed", metadata={"help": "starting state: perturbed (fresh each episode) or formation"}
    )
    init_noise: float = field(default=0.3, metadata={"help": "perturbation, fraction of the mean desired distance"})
    dt: float = field(default=0.01, metadata={"help": "sampling period (s)"})
    dtau: float = field(
        default=0.0,
        metadata={
            "help": "step in dimensionless time t * mean(d_k^2): each formation's dt is dtau / mean(d_k^2) (0.04 "
            "gives the double tetrahedron's 0.01 s); 0: every formation at --dt seconds"
        },
    )
    mix_sizes: tuple[int, ...] = field(
        default=(),
        metadata={
            "type": int,
            "help": f"train also on random_2d:N:* and random_3d:N:* (a new random N-agent formation each episode, "
            f"formation seeds {TRAIN_FORMATION_SEEDS[0]}..{TRAIN_FORMATION_SEEDS[1]}) for each N given "
            f"({MIX_SIZE_RANGE[0]}..{MIX_SIZE_RANGE[1]})",
        },
    )
    mix_copies: int = field(
        default=2, metadata={"help": "environment copies per random family (random_2d:N:*; slots: copies x N)"}
    )
    trigger_cost: float = field(default=0.15, metadata={"help": "reward: cost of one event (team mean per step)"})
    time_cost: float = field(
        default=0.25,
        metadata={
            "help": "reward: cost per unit of dimensionless time t * mean(d_k^2) outside tolerance (1/s on the paper's)"
        },
    )
    divergence_penalty: float = field(default=5.0, metadata={"help": "reward: one-off cost of diverging"})
    error_weight: float = field(
        default=0.0,
        metadata={
            "help": "reward: cost per second of the rms normalized edge error |e_k|/d_k^2 (what makes steady "
            "accuracy pay when episodes run on past convergence, as under sensing noise)"
        },
    )
    convergence_tol: float = field(
        default=1e-3,
        metadata={
            "help": "training episodes' convergence tolerance on max_k |e_k|/d_k^2; under sensing noise it must lie "
            "above the noise floor (formation-env robustness prints the tol of each noise level), else no "
            "episode ever converges and the time cost cannot be escaped"
        },
    )
    reward_mode: str = field(
        default="team",
        metadata={"help": "team: everyone pays the mean trigger cost; local: each agent pays for its own events"},
    )
    max_cycles: int = field(default=500, metadata={"help": "steps per episode (it ends at convergence)"})
    local_frames: bool = field(default=True, metadata={"help": "each agent observes in its own random frame"})
    terminate_on_convergence: bool = field(
        default=True,
        metadata={
            "help": "end a training episode at convergence (the shipped recipe); --no-terminate-on-convergence keeps "
            "it running, so events after convergence cost too (what sensing noise needs: a policy that "
            "fires rarely once converged; raise --divergence-penalty with it)"
        },
    )
    env_options: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "KEY=VALUE environment options beyond the paper: dynamics, damping, damping_mode, "
            "init_velocity_noise, sensing_noise, actuation_delay, event_dropout, input_bound"
        },
    )
    conditions: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "train one policy across several conditions at once (sb3): each a quoted list of KEY=VALUE, "
            "environment options and the reward fields "
            f"{', '.join(CONDITION_FIELDS)}, overriding the run's own for a part of its copies (--copies per "
            "formation and condition), e.g. --conditions 'sensing_noise=0.0002 error_weight=100000' "
            "'sensing_noise=0.02 error_weight=1000 convergence_tol=0.026'; empty: one condition, the run's own"
        },
    )
    timesteps: int = field(default=15_000_000, metadata={"help": "agent-steps of experience (SB3 timesteps)"})
    copies: int = field(default=16, metadata={"help": "environment copies per formation (slots: copies x n)"})
    n_steps: int = field(default=128, metadata={"help": "PPO rollout length per slot"})
    batch_size: int = field(default=2048, metadata={"help": "PPO minibatch size (agent-steps)"})
    n_epochs: int = field(default=5, metadata={"help": "PPO epochs per rollout"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam step size (at the start)"})
    lr_schedule: str = field(default="constant", metadata={"help": "constant, or linear (decays to 0 at the end)"})
    gamma: float = field(default=0.995, metadata={"help": "discount per step"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip_range: float = field(default=0.2, metadata={"help": "PPO clip range"})
    ent_coef: float = field(default=0.0, metadata={"help": "entropy bonus"})
    net_arch: tuple[int, ...] = field(default=(128, 128), metadata={"help": "hidden layer sizes (actor and critic)"})
    seed: int = field(default=0, metadata={"help": "seed of PPO and of the training copies (seed + k)"})
    init_from: str = field(
        default="",
        metadata={
            "help": "start from the weights of a run folder's model.zip (sb3; the same features and net_arch), "
            "e.g. baselines/models/ppo_trigger to fine-tune the shipped policy under another condition; empty: "
            "fresh weights"
        },
    )
    seeds: tuple[int, ...] = field(
        default=(),
        metadata={
            "type": int,
            "help": "train one run per seed, OUT/seed_<s> for each (instead of --seed: one run at OUT)",
        },
    )
    workers: int = field(
        default=1,
        metadata={
            "help": "with --seeds: seeds trained at once in worker processes, each with --torch-threads threads "
            "(at most this machine's cores)"
        },
    )
    overwrite: bool = field(
        default=False,
        metadata={
            "help": "train into a run folder that is not empty: first remove the run's own files there (model.zip, "
            "policy.npz, config.json, progress.csv, events.out.tfevents.*, checkpoint/), keep anything else"
        },
    )
    torch_threads: int = field(default=1, metadata={"help": "torch threads (1 is fastest on 2 cores)"})
    out: str = field(default="runs/ppo", metadata={"help": "run folder (created)"})
    backend: str = field(
        default="sb3",
        metadata={
            "help": "sb3 (Stable-Baselines3, the train extra), rllib (Ray RLlib, the rllib extra) or benchmarl "
            "(BenchMARL, the benchmarl extra)"
        },
    )
    algorithm: str = field(
        default="",
        metadata={
            "help": f"benchmarl: the algorithm, one of {', '.join(ALGORITHMS)} (empty: mappo); sb3 and rllib train "
            "PPO and take none"
        },
    )
    num_env_runners: int = field(
        default=0, metadata={"help": "rllib: Ray actors sampling in parallel (0: sample in the driver)"}
    )
    envs_per_runner: int = field(
        default=0, metadata={"help": "rllib: environment copies per formation in each env runner (0: --copies)"}
    )
    ray_address: str = field(
        default="",
        metadata={"help": "rllib: address of a running Ray cluster (e.g. auto or HOST:6379; empty: start a local Ray)"},
    )
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})
    verbose: int = field(default=1, metadata={"help": "SB3 verbosity (0: quiet)"})

    def __post_init__(self) -> None:
        """Check every field now (before any folder is made or any torch is imported)."""
        from formation_env.config import EnvConfig

        if isinstance(self.formations, str):
            self.formations = (self.formations,)
        self.formations = tuple(self.formations)
        if not self.formations:
            raise ValueError("formations must name at least one formation")
        self.features = (self.features,) if isinstance(self.features, str) else tuple(self.features)
        self.features = check_features(self.features)  # (names from FEATURE_NAMES, distinct)
        if isinstance(self.net_arch, (int, np.integer)):
            self.net_arch = (self.net_arch,)
        arch = tuple(self.net_arch)
        if not arch or not all(isinstance(h, (int, np.integer)) and not isinstance(h, bool) and h > 0 for h in arch):
            raise ValueError(f"net_arch must be positive integer layer sizes, got {self.net_arch!r}")
        self.net_arch = tuple(int(h) for h in arch)
        self._check_mix()
        for name in ("timesteps", "copies", "n_steps", "batch_size", "n_epochs", "torch_threads", "max_cycles"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be an integer in [0, 2**32), got {self.seed!r}")
        self.seeds = (self.seeds,) if isinstance(self.seeds, (int, np.integer)) else tuple(self.seeds)
        for s in self.seeds:
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= s < 2**32:
                raise ValueError(f"seeds must be integers in [0, 2**32), got {s!r} in {list(self.seeds)}")
        self.seeds = tuple(int(s) for s in self.seeds)
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must all differ, got {list(self.seeds)}")
        if self.seeds and self.seed != 0:
            raise ValueError(f"give seed ({self.seed}) or seeds ({list(self.seeds)}), not both")
        cores = available_cores()
        if isinstance(self.workers, bool) or not isinstance(self.workers, (int, np.integer)) or self.workers < 1:
            raise ValueError(f"workers must be a positive integer, got {self.workers!r}")
        if self.workers > 1 and not self.seeds:
            raise ValueError(f"workers ({self.workers}) trains several seeds at once: give seeds too")
        if self.workers > cores:  # (more processes than cores only slows every seed down)
            raise ValueError(f"workers must be at most this machine's {cores} cores, got {self.workers}")
        if not isinstance(self.overwrite, bool):
            raise TypeError(f"overwrite must be True or False, got {self.overwrite!r}")
        if isinstance(self.verbose, bool) or self.verbose not in (0, 1, 2):
            raise ValueError(f"verbose must be 0, 1 or 2, got {self.verbose!r}")
        for name in ("progress", "local_frames", "terminate_on_convergence"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be True or False, got {getattr(self, name)!r}")
        for name, ok, want in (
            ("learning_rate", self.learning_rate > 0, "positive"),
            ("gamma", 0 < self.gamma <= 1, "in (0, 1]"),
            ("gae_lambda", 0 <= self.gae_lambda <= 1, "in [0, 1]"),
            ("clip_range", self.clip_range > 0, "positive"),
            ("ent_coef", self.ent_coef >= 0, "non-negative"),
        ):
            if not ok or not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be {want}, got {getattr(self, name)!r}")
        if self.lr_schedule not in ("constant", "linear"):
            raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {self.lr_schedule!r}")
        if not isinstance(self.backend, str) or self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        self._check_benchmarl()
        self._check_init_from()
        for name in ("num_env_runners", "envs_per_runner"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
        if not isinstance(self.ray_address, str):
            raise TypeError(f"ray_address must be a string (empty: a local Ray), got {self.ray_address!r}")
        if self.backend == "rllib" and not self.ray_address and self.num_env_runners > cores:
            # (a local Ray queues the runners it has no CPU for: with 1,000,000 it started over 100 and hung)
            raise ValueError(
                f"num_env_runners must be at most this machine's {cores} cores for a local Ray, got "
                f"{self.num_env_runners} (a cluster: --ray-address)"
            )
        if self.backend == "rllib" and self.workers > 1:
            raise ValueError(
                f"workers applies to backend='sb3' only (RLlib samples in parallel itself: "
                f"num_env_runners), got {self.workers}"
            )
        if self.backend != "rllib":
            for name, default in (("num_env_runners", 0), ("envs_per_runner", 0), ("ray_address", "")):
                if getattr(self, name) != default:
                    raise ValueError(
                        f"{name} applies to backend='rllib' only, got {getattr(self, name)!r} with "
                        f"backend={self.backend!r}"
                    )
        self.env_options = (self.env_options,) if isinstance(self.env_options, str) else tuple(self.env_options)
        parse_env_options(self.env_options)  # (names and syntax; EnvConfig below checks the values)
        self._check_conditions()
        if self.init not in ("perturbed", "formation"):
            raise ValueError(f"init must be 'perturbed' or 'formation', got {self.init!r}")
        if self.backend != "sb3" and any(random_family(spec) for spec in training_formations(self)):
            raise ValueError(
                f"random formation families (random_2d:N:*, mix_sizes) train on backend='sb3' only, got "
                f"backend={self.backend!r}"
            )
        delay_features = [f for f in self.features if f in DELAY_FEATURES]
        # (the options of each condition, read off one formation: conditions override the same keys on every one)
        options = {c: env_kwargs_of(self, self.formations[0], c) for c in self.conditions or ("",)}
        for condition, kwargs in options.items():
            if delay_features and not kwargs.get("actuation_delay"):
                under = f"condition {condition!r} has" if condition else "the training env has"
                raise ValueError(
                    f"features {delay_features} describe an actuation delay, and {under} none: add "
                    "--env-options actuation_delay=K (K > 0 steps), or actuation_delay=K to every condition, or "
                    "drop them (a policy reading them acts only under one)"
                )
        margins = {kwargs.get("shield_margin", 0.0) for kwargs in options.values()}
        if len(margins) > 1:  # (a run records one shield: LearnedPolicy applies it to every evaluation)
            raise ValueError(f"conditions must share one shield_margin, got {sorted(margins)}")
        for spec, condition in training_parts(self):  # the environment's own checks, now rather than after setup
            family = random_family(spec)
            kwargs = env_kwargs_of(self, spec, condition)
            if family is not None:  # (one member stands for the family: the same n, dimension and options)
                member = resolve_formation(f"{spec.split(':')[0]}:{family[1]}:{TRAIN_FORMATION_SEEDS[0]}")
                kwargs = {**kwargs, "formation": member, "dt": step_of(self, member)}
            try:
                EnvConfig.from_kwargs(**kwargs)
            except (TypeError, ValueError) as exc:
                if not condition:
                    raise
                raise type(exc)(f"condition {condition!r}: {exc}") from None

    def _check_conditions(self) -> None:
        """``conditions``: distinct, each KEY=VALUE items of environment options and :data:`CONDITION_FIELDS`
        (values checked with the environment's own checks in ``__post_init__``); sb3 only."""
        self.conditions = (self.conditions,) if isinstance(self.conditions, str) else tuple(self.conditions)
        if not self.conditions:
            return
        if self.backend != "sb3":
            raise ValueError(f"conditions train on backend='sb3' only, got backend={self.backend!r}")
        seen = set()
        for text in self.conditions:
            parsed = parse_condition(text)
            key = tuple(sorted(parsed.items()))
            if key in seen:
                raise ValueError(f"conditions must differ, got {text!r} twice")
            seen.add(key)

    def _check_init_from(self) -> None:
        """``init_from``: a run folder of the sb3 backend whose policy reads the same features through the same
        network (its weights then fit this run's policy exactly), and not a folder this run writes (overwrite
        would remove the weights before they are read)."""
        from baselines.learned import check_run_config, read_config

        if not isinstance(self.init_from, str):
            raise TypeError(f"init_from must be a run folder's path (a string), got {self.init_from!r}")
        if not self.init_from:
            return
        if self.backend != "sb3":
            raise ValueError(f"init_from applies to backend='sb3' only, got backend={self.backend!r}")
        folder = Path(self.init_from)
        if not (folder / "model.zip").is_file() or not (folder / "config.json").is_file():
            seeds = sorted(d.name for d in folder.glob("seed_*") if (d / "model.zip").is_file())
            hint = f": a folder of seed runs, pick one of {', '.join(seeds)}" if seeds else " (moved or removed?)"
            raise ValueError(
                f"init_from {self.init_from!r} is not an sb3 run folder (expected model.zip and config.json in "
                f"it){hint}"
            )
        written = [Path(self.out)] + [seed_folder(self.out, s) for s in self.seeds]
        if any(folder.resolve() == w.resolve() for w in written):
            raise ValueError(
                f"init_from {self.init_from!r} is a folder this run writes (out {self.out!r}): train into "
                "another folder (overwrite would remove the weights to start from)"
            )
        config = read_config(folder / "config.json")
        hidden = check_run_config(config, folder / "config.json")
        theirs = tuple(config.get("features") or INVARIANT_FEATURES)
        if theirs != tuple(self.features):
            raise ValueError(
                f"init_from {self.init_from!r} reads features {list(theirs)}, this run {list(self.features)}: "
                "give this run the same features (--features ...)"
            )
        if tuple(hidden or ()) != tuple(self.net_arch):
            raise ValueError(
                f"init_from {self.init_from!r} has hidden layers {list(hidden or ())}, this run net_arch "
                f"{list(self.net_arch)}: give the same net_arch"
            )

    def _check_benchmarl(self) -> None:
        """``algorithm``, and what a BenchMARL run cannot do (one task per experiment, no lr schedule)."""
        if not isinstance(self.algorithm, str):
            raise TypeError(f"algorithm must be a string, got {self.algorithm!r}")
        if self.backend != "benchmarl":
            if self.algorithm:
                raise ValueError(
                    f"algorithm applies to backend='benchmarl' only (sb3 and rllib train PPO), got "
                    f"{self.algorithm!r} with backend={self.backend!r}"
                )
            return
        if not self.algorithm:
            self.algorithm = "mappo"
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        if len(self.formations) != 1 or self.mix_sizes:
            raise ValueError(
                f"backend='benchmarl' trains on one formation (a BenchMARL experiment runs one task), got "
                f"{', '.join(training_formations(self))}"
            )
        if self.lr_schedule != "constant":
            raise ValueError(
                f"backend='benchmarl' has a constant learning rate only, got lr_schedule={self.lr_schedule!r}"
            )

    def _check_mix(self) -> None:
        """``dtau``, ``mix_sizes``, ``mix_copies`` and the families among ``formations``."""
        if isinstance(self.dtau, bool) or not isinstance(self.dtau, (int, float, np.integer, np.floating)):
            raise TypeError(f"dtau must be a number (0: every formation at dt), got {self.dtau!r}")
        if not (np.isfinite(self.dtau) and self.dtau >= 0):
            raise ValueError(f"dtau must be non-negative and finite (0: every formation at dt), got {self.dtau!r}")
        self.dtau = float(self.dtau)
        default_dt = next(f.default for f in fields(TrainArgs) if f.name == "dt")
        if self.dtau > 0 and self.dt != default_dt:
            raise ValueError(f"give dt ({self.dt!r}) or dtau ({self.dtau!r}), not both: dtau sets each formation's dt")
        if (
            isinstance(self.mix_copies, bool)
            or not isinstance(self.mix_copies, (int, np.integer))
            or self.mix_copies < 1
        ):
            raise ValueError(f"mix_copies must be a positive integer, got {self.mix_copies!r}")
        self.mix_copies = int(self.mix_copies)
        sizes = (self.mix_sizes,) if isinstance(self.mix_sizes, (int, np.integer)) else tuple(self.mix_sizes)
        low, high = MIX_SIZE_RANGE
        for n in sizes:
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
                raise TypeError(f"mix_sizes must be integers (agents per formation), got {n!r} in {list(sizes)}")
            if not low <= n <= high:
                raise ValueError(f"mix_sizes must be from {low} to {high} agents, got {n} in {list(sizes)}")
        self.mix_sizes = tuple(int(n) for n in sizes)
        if len(set(self.mix_sizes)) != len(self.mix_sizes):
            raise ValueError(f"mix_sizes must all differ, got {list(self.mix_sizes)}")
        for spec in self.formations:
            family = random_family(spec)  # (a malformed family spec is refused here, naming it)
            if family is not None and not low <= family[1] <= high:
                raise ValueError(
                    f"formation family {spec!r} must have from {low} to {high} agents (the training distribution), "
                    f"got {family[1]}"
                )
        specs = training_formations(self)
        repeated = sorted({s for s in specs if specs.count(s) > 1})
        if repeated:
            raise ValueError(
                f"formations are trained on once each: {', '.join(repeated)} is given twice (in formations, or by "
                "formations and mix_sizes)"
            )


def training_formations(args: TrainArgs) -> list[str]:
    """Every part a training runs on, in order: ``args.formations``, then ``random_2d:N:*`` and ``random_3d:N:*``
    for each N of ``args.mix_sizes``."""
    return [*args.formations, *(f"random_{d}d:{n}:*" for n in args.mix_sizes for d in (2, 3))]


def parse_condition(text) -> dict:
    """One training condition (``TrainArgs.conditions``): ``"KEY=VALUE KEY=VALUE"`` -> ``{key: value}``, the
    environment options parsed as ``env_options`` are, the fields of :data:`CONDITION_FIELDS` as floats. A
    malformed item, an unknown key or one given twice is a ``ValueError`` naming it."""
    if not isinstance(text, str):
        raise TypeError(f"a condition is a string of KEY=VALUE items, got {text!r}")
    items = text.split()
    if not items:
        raise ValueError(f"a condition holds at least one KEY=VALUE item, got {text!r}")
    own, options = {}, []
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"condition {text!r}: {item!r} is not KEY=VALUE")
        if key in own or any(o.partition("=")[0] == key for o in options):
            raise ValueError(f"condition {text!r} gives {key!r} twice")
        if key in CONDITION_FIELDS:
            try:
                own[key] = float(value)
            except ValueError:
                raise ValueError(f"condition {text!r}: `{key}` must be a number, got {value!r}") from None
        else:
            options.append(item)
    try:
        parsed = parse_env_options(tuple(options))
    except ValueError as exc:
        keys = ", ".join(f"`{k}`" for k in CONDITION_FIELDS)
        raise ValueError(f"condition {text!r}: {exc} (or one of the reward fields {keys})") from None
    return {**own, **parsed}


def training_parts(args: TrainArgs) -> list[tuple[str, str]]:
    """Every (formation spec, condition) part a training runs on, each with its own copies: the formations of
    :func:`training_formations`, each under every condition of ``args.conditions`` (``""``: the run's own)."""
    return [(spec, c) for spec in training_formations(args) for c in (args.conditions or ("",))]


def step_of(args, formation) -> float:
    """The ``dt`` of ``formation`` (a Formation or a spec naming one) under ``args``' ``dt`` and ``dtau``:
    ``dtau / time_unit`` when ``dtau`` > 0, else ``dt``."""
    if args.dtau > 0:
        return args.dtau / resolve_formation(formation).time_unit
    return args.dt


def env_kwargs_of(args: TrainArgs, formation: str, condition: str = "") -> dict:
    """The environment arguments a training copy of ``formation`` runs with, under ``condition`` (one of
    ``args.conditions``, overriding the run's own reward fields and environment options; ``""``: none). For a
    family ``random_2d:N:*`` (``formation`` is the spec) under ``dtau`` there is no one ``dt``: each member's is
    ``dtau / time_unit``, and the key is left out."""
    family = random_family(formation)
    step = {} if family is not None and args.dtau > 0 else {"dt": args.dt if family else step_of(args, formation)}
    kwargs = dict(
        formation=formation,
        observation="invariant",
        init=args.init,
        init_noise=args.init_noise,
        **step,
        trigger_cost=args.trigger_cost,
        time_cost=args.time_cost,
        error_weight=args.error_weight,
        divergence_penalty=args.divergence_penalty,
        convergence_tol=args.convergence_tol,
        reward_mode=args.reward_mode,
        max_cycles=args.max_cycles,
        local_frames=args.local_frames,
        terminate_on_convergence=args.terminate_on_convergence,
        **parse_env_options(args.env_options),
    )
    return {**kwargs, **(parse_condition(condition) if condition else {})}


def recorded_args(args: TrainArgs) -> dict:
    """``args`` as ``config.json`` records them: every field but :data:`RUN_CONTROL_FIELDS`."""
    return {k: v for k, v in asdict(args).items() if k not in RUN_CONTROL_FIELDS}


def args_from_config(path: str | os.PathLike) -> TrainArgs:
    """The :class:`TrainArgs` a run folder was trained with (to retrain it)."""
    data = json.loads((Path(path) / "config.json").read_text())["args"]
    known = {f.name for f in fields(TrainArgs)}
    return TrainArgs(**{k: v for k, v in data.items() if k in known})
