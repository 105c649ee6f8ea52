"""Train a trigger policy with PPO (Stable-Baselines3): one policy shared by every agent.

The flow, top to bottom (CleanRL style): arguments (:class:`TrainArgs`) ->
one :class:`~formation_env.sb3.SB3FormationVecEnv` per formation, side by side
-> PPO on torch with the threads this machine wants -> logs (stdout, CSV,
TensorBoard) with the episode metrics of DESIGN.md under ``trigger/`` -> a run
folder::

    RUN/model.zip      the SB3 model (PPO.load)
    RUN/policy.npz     the actor's weights, for numpy inference (baselines.LearnedPolicy)
    RUN/config.json    everything to rebuild env and policy: arguments, env kwargs,
                       feature names, network, normalisation (none), versions, fps
    RUN/progress.csv   SB3's logger (and RUN/events.out.tfevents.* for TensorBoard)

Needs the ``train`` extra (stable-baselines3, torch). ``train(TrainArgs(...))``
is the same as ``formation-env train ...``. With ``backend="rllib"`` the same
arguments train on Ray RLlib instead (:mod:`baselines.train_rllib`, the
``rllib`` extra), writing the same layout with ``RUN/checkpoint/`` (RLlib's)
in place of ``model.zip``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from formation_env.core import INVARIANT_FEATURES
from formation_env.core.features import feature_columns
from formation_env.config import parse_env_options

__all__ = ["TrainArgs", "train", "train_seeds", "save_run", "write_run", "export_actor", "env_kwargs_of",
           "args_from_config", "recorded_args", "check_folders", "check_out_folder", "seed_folder", "available_cores",
           "EPISODE_METRICS", "BACKENDS", "RUN_FILES", "RUN_CONTROL_FIELDS"]

#: The episode metrics logged during training, as ``trigger/<name>``.
EPISODE_METRICS = ("events_to_convergence", "convergence_time", "converged_fraction", "diverged_fraction")

#: Training libraries ``train`` can run on.
BACKENDS = ("sb3", "rllib")

#: What a run folder's layout owns (either backend): ``--overwrite`` removes these and nothing else.
RUN_FILES = ("model.zip", "policy.npz", "config.json", "progress.csv")
#: ... and these patterns (SB3's TensorBoard files) and folders (RLlib's checkpoint).
RUN_GLOBS = ("events.out.tfevents.*",)
RUN_DIRS = ("checkpoint",)

#: Fields that say how to run the training, not what is trained: not recorded in ``config.json``'s ``args``
#: (so a seed folder's config is the one ``--seed s`` writes, and a retrain from it never overwrites by itself).
RUN_CONTROL_FIELDS = ("seeds", "workers", "overwrite")

#: Progress lines per seed when several seeds train (one at each tenth of the budget).
_PROGRESS_LINES = 10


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

    formations: tuple[str, ...] = field(default=("double_tetrahedron",), metadata={
        "help": "formations trained on together, 2-D and 3-D mixed (library names, random_3d:N[:SEED], or JSON)"})
    features: tuple[str, ...] = field(default=INVARIANT_FEATURES, metadata={
        "help": "invariant features the policy reads (a subset of formation_env.core.INVARIANT_FEATURES)"})
    init: str = field(default="perturbed", metadata={"help": "starting state: perturbed (fresh each episode) or formation"})
    init_noise: float = field(default=0.3, metadata={"help": "perturbation, fraction of the mean desired distance"})
    dt: float = field(default=0.01, metadata={"help": "sampling period (s)"})
    trigger_cost: float = field(default=0.15, metadata={"help": "reward: cost of one event (team mean per step)"})
    time_cost: float = field(default=0.25, metadata={
        "help": "reward: cost per unit of dimensionless time t * mean(d_k^2) outside tolerance (1/s on the paper's)"})
    divergence_penalty: float = field(default=5.0, metadata={"help": "reward: one-off cost of diverging"})
    reward_mode: str = field(default="team", metadata={
        "help": "team: everyone pays the mean trigger cost; local: each agent pays for its own events"})
    max_cycles: int = field(default=500, metadata={"help": "steps per episode (it ends at convergence)"})
    local_frames: bool = field(default=True, metadata={"help": "each agent observes in its own random frame"})
    terminate_on_convergence: bool = field(default=True, metadata={
        "help": "end a training episode at convergence (the shipped recipe); --no-terminate-on-convergence keeps "
                "it running, so events after convergence cost too (what sensing noise needs: a policy that "
                "fires rarely once converged; raise --divergence-penalty with it)"})
    env_options: tuple[str, ...] = field(default=(), metadata={
        "help": "KEY=VALUE environment options beyond the paper: dynamics, damping, damping_mode, "
                "init_velocity_noise, sensing_noise, actuation_delay, event_dropout, input_bound"})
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
    seeds: tuple[int, ...] = field(default=(), metadata={
        "type": int, "help": "train one run per seed, OUT/seed_<s> for each (instead of --seed: one run at OUT)"})
    workers: int = field(default=1, metadata={
        "help": "with --seeds: seeds trained at once in worker processes, each with --torch-threads threads "
                "(at most this machine's cores)"})
    overwrite: bool = field(default=False, metadata={
        "help": "train into a run folder that is not empty: first remove the run's own files there (model.zip, "
                "policy.npz, config.json, progress.csv, events.out.tfevents.*, checkpoint/), keep anything else"})
    torch_threads: int = field(default=1, metadata={"help": "torch threads (1 is fastest on 2 cores)"})
    out: str = field(default="runs/ppo", metadata={"help": "run folder (created)"})
    backend: str = field(default="sb3", metadata={
        "help": "sb3 (Stable-Baselines3, the train extra) or rllib (Ray RLlib, the rllib extra)"})
    num_env_runners: int = field(default=0, metadata={
        "help": "rllib: Ray actors sampling in parallel (0: sample in the driver)"})
    envs_per_runner: int = field(default=0, metadata={
        "help": "rllib: environment copies per formation in each env runner (0: --copies)"})
    ray_address: str = field(default="", metadata={
        "help": "rllib: address of a running Ray cluster (e.g. auto or HOST:6379; empty: start a local Ray)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})
    verbose: int = field(default=1, metadata={"help": "SB3 verbosity (0: quiet)"})

    def __post_init__(self) -> None:
        """Check every field now (before any folder is made or any torch is imported)."""
        from formation_env.engine import EnvConfig

        if isinstance(self.formations, str):
            self.formations = (self.formations,)
        self.formations = tuple(self.formations)
        if not self.formations:
            raise ValueError("formations must name at least one formation")
        self.features = (self.features,) if isinstance(self.features, str) else tuple(self.features)
        feature_columns(self.features)  # checks the names
        if isinstance(self.net_arch, (int, np.integer)):
            self.net_arch = (self.net_arch,)
        arch = tuple(self.net_arch)
        if not arch or not all(isinstance(h, (int, np.integer)) and not isinstance(h, bool) and h > 0 for h in arch):
            raise ValueError(f"net_arch must be positive integer layer sizes, got {self.net_arch!r}")
        self.net_arch = tuple(int(h) for h in arch)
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
        for name, ok, want in (("learning_rate", self.learning_rate > 0, "positive"),
                               ("gamma", 0 < self.gamma <= 1, "in (0, 1]"),
                               ("gae_lambda", 0 <= self.gae_lambda <= 1, "in [0, 1]"),
                               ("clip_range", self.clip_range > 0, "positive"),
                               ("ent_coef", self.ent_coef >= 0, "non-negative")):
            if not ok or not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be {want}, got {getattr(self, name)!r}")
        if self.lr_schedule not in ("constant", "linear"):
            raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {self.lr_schedule!r}")
        if not isinstance(self.backend, str) or self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        for name in ("num_env_runners", "envs_per_runner"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
        if not isinstance(self.ray_address, str):
            raise TypeError(f"ray_address must be a string (empty: a local Ray), got {self.ray_address!r}")
        if self.backend == "rllib" and not self.ray_address and self.num_env_runners > cores:
            # (a local Ray queues the runners it has no CPU for: with 1,000,000 it started over 100 and hung)
            raise ValueError(f"num_env_runners must be at most this machine's {cores} cores for a local Ray, got "
                             f"{self.num_env_runners} (a cluster: --ray-address)")
        if self.backend == "rllib" and self.workers > 1:
            raise ValueError(f"workers applies to backend='sb3' only (RLlib samples in parallel itself: "
                             f"num_env_runners), got {self.workers}")
        if self.backend != "rllib":
            for name, default in (("num_env_runners", 0), ("envs_per_runner", 0), ("ray_address", "")):
                if getattr(self, name) != default:
                    raise ValueError(f"{name} applies to backend='rllib' only, got {getattr(self, name)!r} with "
                                     f"backend={self.backend!r}")
        self.env_options = (self.env_options,) if isinstance(self.env_options, str) else tuple(self.env_options)
        parse_env_options(self.env_options)  # (names and syntax; EnvConfig below checks the values)
        if self.init not in ("perturbed", "formation"):
            raise ValueError(f"init must be 'perturbed' or 'formation', got {self.init!r}")
        for spec in self.formations:  # the environment's own checks, now rather than after a minute of setup
            EnvConfig.from_kwargs(**env_kwargs_of(self, spec))


def env_kwargs_of(args: TrainArgs, formation: str) -> dict:
    """The environment arguments a training copy of ``formation`` runs with."""
    return dict(formation=formation, observation="invariant", init=args.init, init_noise=args.init_noise, dt=args.dt,
                trigger_cost=args.trigger_cost, time_cost=args.time_cost, error_weight=0.0,
                divergence_penalty=args.divergence_penalty, reward_mode=args.reward_mode, max_cycles=args.max_cycles,
                local_frames=args.local_frames, terminate_on_convergence=args.terminate_on_convergence,
                **parse_env_options(args.env_options))


def _episode_callback():
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeMetrics(BaseCallback):
        """Logs DESIGN.md's metrics of the episodes that ended since the last dump, as ``trigger/...``."""

        def _on_training_start(self) -> None:
            self._episodes: list[dict] = []

        def _on_step(self) -> bool:
            seen = {}
            for info in self.locals["infos"]:
                m = info.get("episode_metrics")
                if m is not None:
                    seen[id(m)] = m  # every agent slot of a copy carries the same dict
            self._episodes.extend(seen.values())
            return True

        def _on_rollout_end(self) -> None:
            eps = self._episodes
            if not eps:
                return
            conv = [m for m in eps if m["convergence_time"] is not None]
            self.logger.record("trigger/converged_fraction", len(conv) / len(eps))
            self.logger.record("trigger/diverged_fraction", float(np.mean([m["diverged"] for m in eps])))
            if conv:
                self.logger.record("trigger/events_to_convergence",
                                   float(np.mean([np.mean(m["events_to_convergence"]) for m in conv])))
                self.logger.record("trigger/convergence_time", float(np.mean([m["convergence_time"] for m in conv])))
            self.logger.record("trigger/episodes", len(eps))
            self._episodes = []

    return EpisodeMetrics()


def _select_features(venv, columns: list[int]):
    """``venv`` showing the policy only the invariant observation's ``columns``."""
    from gymnasium import spaces
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class SelectFeatures(VecEnvWrapper):
        def __init__(self):
            box = venv.observation_space
            super().__init__(venv, spaces.Box(box.low[columns], box.high[columns], dtype=box.dtype))

        def reset(self):
            return self.venv.reset()[:, columns]

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = info["terminal_observation"][columns]
            return obs[:, columns], rewards, dones, infos

    return SelectFeatures()


def export_actor(model) -> dict[str, np.ndarray]:
    """The deterministic actor of an SB3 ``MlpPolicy`` as numpy weights ``W0, b0, ..., W_out, b_out``.

    Only what :class:`baselines.LearnedPolicy` computes can be exported: a
    flatten feature extractor, Linear layers with tanh between them (SB3's
    default), a categorical action head. Anything else is a ``TypeError``.
    """
    import torch
    from stable_baselines3.common.torch_layers import FlattenExtractor

    pol = model.policy
    extractors = [pol.features_extractor] if pol.share_features_extractor else [pol.pi_features_extractor]
    if not all(isinstance(e, FlattenExtractor) for e in extractors):
        raise TypeError(f"only SB3's FlattenExtractor can be exported, got {type(extractors[0]).__name__}")
    return tanh_mlp_weights(pol.mlp_extractor.policy_net, pol.action_net, "use activation_fn=torch.nn.Tanh, SB3's default")


def tanh_mlp_weights(hidden, head, hint: str) -> dict[str, np.ndarray]:
    """``W0, b0, ..., W_out, b_out`` of ``hidden`` (torch Linear layers with tanh between them) then the
    Linear ``head`` with two logits: what :class:`baselines.LearnedPolicy` computes (both backends export
    through this). ``hint`` says how to get that network from the backend, for the ``TypeError``."""
    import torch

    modules = list(hidden)
    for k, m in enumerate(modules):
        want = torch.nn.Linear if k % 2 == 0 else torch.nn.Tanh
        if not isinstance(m, want):
            raise TypeError(f"only Linear layers with tanh between them can be exported; layer {k} is "
                            f"{type(m).__name__} ({hint})")
    layers = [m for m in modules if isinstance(m, torch.nn.Linear)] + [head]
    out = {}
    for k, layer in enumerate(layers):
        out[f"W{k}"] = layer.weight.detach().cpu().numpy().astype(np.float64)
        out[f"b{k}"] = layer.bias.detach().cpu().numpy().astype(np.float64)
    if out[f"W{len(layers) - 1}"].shape[0] != 2:
        raise TypeError("the action head must have two logits (hold, trigger)")
    return out


def train(args: TrainArgs) -> Path:
    """Train PPO as ``args`` says (on ``args.backend``); returns the run folder.

    With ``args.seeds``, one run per seed in ``args.out/seed_<s>`` (:func:`train_seeds`); returns ``args.out``.
    A non-empty run folder is refused unless ``args.overwrite`` (:func:`check_folders`), before any training.
    """
    if args.seeds:
        train_seeds(args)
        return Path(args.out)
    ((one, clear, label),) = check_folders(args)
    _remove(clear)
    return _train_one(one, label)


def _train_one(args: TrainArgs, label: str = "") -> Path:
    if args.backend == "rllib":
        from .train_rllib import train_rllib

        return train_rllib(args, label=label)
    return _train_sb3(args, label=label)


def check_folders(args: TrainArgs, flag: str = "out") -> list[tuple[TrainArgs, list[Path], str]]:
    """Every run folder ``args`` will write, checked now (:func:`check_out_folder`; with seeds, every seed's and
    the root's, before any training starts): ``[(arguments of one run, what overwrite removes first, label)]``.
    ``flag`` names the argument in messages (``--out`` on the command line)."""
    if not args.seeds:
        return [(args, check_out_folder(args.out, args.overwrite, flag), "")]
    root = Path(args.out)
    if root.exists() and not root.is_dir():
        raise ValueError(f"{flag} {str(root)!r} is a file, not a folder")
    root_clear = []
    if _is_run(root):
        if not args.overwrite:
            raise ValueError(f"{flag} {str(root)!r} holds a run ({', '.join(_run_entries(root))}); seed runs go into "
                             "its seed_<s> folders, and a run beside them would hide them from evaluate: choose "
                             "another folder, or pass --overwrite (overwrite=True) to remove that run's own files")
        root_clear = _run_entries(root, full=True)
    plan = []
    for s in args.seeds:
        one = _seed_args(args, s)
        plan.append((one, check_out_folder(one.out, args.overwrite, flag), f"seed {s}"))
    if root_clear:
        plan[0] = (plan[0][0], root_clear + plan[0][1], plan[0][2])
    return plan


def _seed_args(args: TrainArgs, seed: int) -> TrainArgs:
    """The arguments of one seed of a seeds run: exactly ``train --seed SEED --out OUT/seed_SEED``."""
    from dataclasses import replace

    return replace(args, seed=seed, seeds=(), workers=1, out=str(seed_folder(args.out, seed)))


def train_seeds(args: TrainArgs) -> list[Path]:
    """One run per seed of ``args.seeds``, ``args.out/seed_<s>``, each the run ``--seed s --out`` that folder
    writes; ``args.workers`` at a time in worker processes (spawned: each its own torch threads). Every seed's
    folder is checked before the first starts. Returns the run folders, in the order of ``args.seeds``."""
    if not args.seeds:
        raise ValueError("train_seeds needs seeds, got none (train(args) trains the one seed of args.seed)")
    plan = check_folders(args)
    workers = min(args.workers, len(plan))
    if workers == 1:
        return [_clear_and_train(*job) for job in plan]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # (spawn, not fork: a forked torch can deadlock, and every worker then starts from the same clean state)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_clear_and_train, *job) for job in plan]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _clear_and_train(args: TrainArgs, clear: list[Path], label: str) -> Path:
    """Remove what overwrite clears, then train (module level: a spawned worker gets it by name)."""
    _remove(clear)
    return _train_one(args, label)


def _run_entries(folder: Path, full: bool = False) -> list:
    """The entries of ``folder`` that a run's layout owns (names, or paths with ``full``)."""
    found = [folder / n for n in (*RUN_FILES, *RUN_DIRS) if (folder / n).exists()]
    for pattern in RUN_GLOBS:
        found += sorted(folder.glob(pattern))
    return found if full else [p.name + ("/" if p.is_dir() else "") for p in found]


def _is_run(folder: Path) -> bool:
    return folder.is_dir() and any((folder / n).is_file() for n in ("config.json", "policy.npz"))


def check_out_folder(out, overwrite: bool, flag: str = "out") -> list[Path]:
    """Refuse to train into a non-empty folder unless ``overwrite``; return what ``overwrite`` then removes.

    Only the run layout's own entries (:data:`RUN_FILES`, :data:`RUN_GLOBS`, :data:`RUN_DIRS`) are removed:
    a TensorBoard file of the old run must not sit beside the new one, and anything else of the user's stays.
    A folder of seed runs (``seed_<s>/`` run folders) is refused as the folder of one run even with
    ``overwrite``: the run would hide the seeds from ``evaluate``.
    """
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{flag} {str(out)!r} is a file, not a folder")
    if not folder.is_dir():
        return []
    entries = sorted(p.name for p in folder.iterdir())
    if not entries:
        return []
    seeds = [e for e in entries if e.startswith("seed_") and _is_run(folder / e)]
    if seeds:
        more = ", ..." if len(seeds) > 3 else ""
        raise ValueError(f"{flag} {str(out)!r} holds seed runs ({', '.join(seeds[:3])}{more}): train one run "
                         "elsewhere, or add seeds there with seeds (--seeds)")
    if not overwrite:
        shown = ", ".join(entries[:4]) + (f", ... ({len(entries)} entries)" if len(entries) > 4 else "")
        raise ValueError(f"{flag} {str(out)!r} is not empty ({shown}); training would overwrite it: choose an "
                         "empty folder, or pass --overwrite (overwrite=True) to remove the run's own files there "
                         f"({', '.join((*RUN_FILES, *RUN_GLOBS, *(d + '/' for d in RUN_DIRS)))}) and keep the rest")
    return _run_entries(folder, full=True)


def _remove(paths: list[Path]) -> None:
    import shutil

    for path in paths:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def _progress_callback(label: str, total: int):
    """Plain progress lines ``LABEL: 40% (N/TOTAL timesteps, F agent-steps/s)``, one per tenth of ``total``
    (several seeds share one terminal: progress bars and SB3's tables would overwrite or interleave there)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class ProgressLines(BaseCallback):
        def _on_training_start(self) -> None:
            self._next, self._start = 1, time.perf_counter()

        def _on_step(self) -> bool:
            while self.num_timesteps >= self._next * total / _PROGRESS_LINES and self._next <= _PROGRESS_LINES:
                fps = self.num_timesteps / max(time.perf_counter() - self._start, 1e-9)
                print(f"train [{label}]: {self._next * 100 // _PROGRESS_LINES}% ({self.num_timesteps}/{total} "
                      f"timesteps, {fps:.0f} agent-steps/s)", flush=True)
                self._next += 1
            return True

    return ProgressLines()


def _train_sb3(args: TrainArgs, label: str = "") -> Path:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from formation_env.core import resolve_formation
    from formation_env.sb3 import SB3ConcatVecEnv, SB3FormationVecEnv

    torch.set_num_threads(args.torch_threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    formations = [resolve_formation(f) for f in args.formations]
    kwargs = [env_kwargs_of(args, spec) for spec in args.formations]
    parts = [SB3FormationVecEnv(args.copies, **kw) for kw in kwargs]
    venv = parts[0] if len(parts) == 1 else SB3ConcatVecEnv(parts)
    if args.features != INVARIANT_FEATURES:
        venv = _select_features(venv, feature_columns(args.features))
    # (SB3's rollout is n_steps per slot: say so, since slots = copies x agents)
    rollout = args.n_steps * venv.num_envs
    prefix = f"train [{label}]" if label else "train"
    if args.verbose:
        names = ", ".join(f"{f.name} (n={f.n}, {f.dim}-D)" for f in formations)
        print(f"{prefix}: {names}; {venv.num_envs} slots, rollout {rollout} agent-steps, {args.timesteps} timesteps",
              flush=True)

    model = PPO(
        "MlpPolicy", venv, n_steps=args.n_steps,
        learning_rate=args.learning_rate if args.lr_schedule == "constant" else
        (lambda remaining, lr=args.learning_rate: lr * remaining),
        batch_size=min(args.batch_size, rollout), n_epochs=args.n_epochs, gamma=args.gamma,
        gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef,
        policy_kwargs=dict(net_arch=list(args.net_arch)), seed=args.seed, device="cpu", verbose=0,
    )
    formats = ["csv"] + (["stdout"] if args.verbose and not label else [])
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:  # pragma: no cover - tensorboard comes with the train extra
        print("train: tensorboard is not installed; logging to stdout and CSV only")
    model.set_logger(configure(str(out), formats))
    start = time.perf_counter()
    callbacks = [_episode_callback()] + ([_progress_callback(label, args.timesteps)] if label and args.progress else [])
    model.learn(args.timesteps, callback=callbacks, progress_bar=args.progress and not label)
    wall = time.perf_counter() - start
    venv.close()

    config = save_run(model, out, kwargs, features=args.features, args=recorded_args(args),
                      training_seeds={"first": args.seed, "last": args.seed + args.copies * len(parts) - 1},
                      wall_time_s=round(wall, 1), fps=round(model.num_timesteps / wall))
    if args.verbose:
        print(f"{prefix}: {model.num_timesteps} timesteps in {wall:.0f} s ({config['fps']} agent-steps/s) -> {out}",
              flush=True)
    return out


def save_run(model, out, env_kwargs: list[dict], features=INVARIANT_FEATURES, **extra) -> dict:
    """Write a run folder for an SB3 PPO ``MlpPolicy`` trained on ``observation="invariant"``.

    ``model.zip``, ``policy.npz`` (the actor for :class:`baselines.LearnedPolicy`) and
    ``config.json`` (``env_kwargs``, the features, the network, anything in ``extra``).
    Returns the config.
    """
    import stable_baselines3
    import torch

    weights = export_actor(model)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "model.zip")
    return write_run(out, weights, env_kwargs, features, int(model.num_timesteps),
                     {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__}, **extra)


def write_run(out, weights: dict[str, np.ndarray], env_kwargs: list[dict], features, timesteps: int, libraries: dict,
              **extra) -> dict:
    """``policy.npz`` and ``config.json`` of a run folder, for either backend (the model itself is the caller's)."""
    import formation_env

    if weights["W0"].shape[1] != len(features):
        raise ValueError(f"the model reads {weights['W0'].shape[1]} inputs, but features lists {len(features)}")
    hidden = [weights[f"W{k}"].shape[0] for k in range(len(weights) // 2 - 1)]
    out = Path(out)
    np.savez(out / "policy.npz", **weights)
    config = {
        "format": "formation_env.learned_policy/1",
        "env_kwargs": env_kwargs,
        "observation": "invariant",
        "features": list(features),
        "policy": {"hidden": list(hidden), "activation": "tanh", "action": "argmax of the logits"},
        "normalization": None,
        "timesteps": int(timesteps),
        **extra,
        "versions": _versions(formation_env.__version__, libraries),
    }
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return config


def _versions(own: str, libraries: dict) -> dict:
    import platform

    return {"formation_env": own, **libraries, "numpy": np.__version__, "python": platform.python_version()}


def recorded_args(args: TrainArgs) -> dict:
    """``args`` as ``config.json`` records them: every field but :data:`RUN_CONTROL_FIELDS`."""
    return {k: v for k, v in asdict(args).items() if k not in RUN_CONTROL_FIELDS}


def args_from_config(path: str | os.PathLike) -> TrainArgs:
    """The :class:`TrainArgs` a run folder was trained with (to retrain it)."""
    data = json.loads((Path(path) / "config.json").read_text())["args"]
    known = {f.name for f in fields(TrainArgs)}
    return TrainArgs(**{k: v for k, v in data.items() if k in known})
