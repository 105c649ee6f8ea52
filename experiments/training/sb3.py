"""Train a trigger policy with PPO (Stable-Baselines3): one policy shared by every agent.

The flow, top to bottom (CleanRL style): arguments (:class:`TrainArgs`) ->
one :class:`~formation_env.sb3.SB3FormationVecEnv` per formation, side by side
-> PPO on torch with the threads this machine wants -> logs (stdout, CSV,
TensorBoard) with the episode metrics of docs/model.md under ``trigger/`` -> a run
folder::

    RUN/model.zip      the SB3 model (PPO.load)
    RUN/policy.npz     the actor's weights, for numpy inference (baselines.LearnedPolicy)
    RUN/config.json    everything to rebuild env and policy: arguments, env kwargs,
                       feature names, network, normalisation (none), versions, fps
    RUN/progress.csv   SB3's logger (and RUN/events.out.tfevents.* for TensorBoard)

Needs the ``train`` extra (stable-baselines3, torch). ``train(TrainArgs(...))``
is the same as ``formation-env train ...``. With ``backend="rllib"`` the same
arguments train on Ray RLlib instead (:mod:`experiments.training.rllib`, the
``rllib`` extra), writing the same layout with ``RUN/checkpoint/`` (RLlib's)
in place of ``model.zip``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from baselines.learned import write_run
from formation_env.core import INVARIANT_FEATURES

from .args import TRAIN_FORMATION_SEEDS, TrainArgs, env_kwargs_of, recorded_args, training_parts
from .export import tanh_mlp_weights

__all__ = ["train_sb3", "save_run", "export_actor"]

#: Progress lines per seed when several seeds train (one at each tenth of the budget).
_PROGRESS_LINES = 10


def family_of(formation: str) -> str:
    """The family an episode's formation is logged under: ``random_2d`` / ``random_3d`` for any random one
    (``random_3d:12:7``, or a member of ``random_3d:12:*``), else the formation's own name."""
    return formation.split(":")[0]


def _episode_callback():
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeMetrics(BaseCallback):
        """Logs docs/model.md's metrics of the episodes that ended since the last dump, as ``trigger/...``."""

        def _on_training_start(self) -> None:
            self._episodes: list[dict] = []

        def _on_step(self) -> bool:
            seen = {}
            for info in self.locals["infos"]:
                m = info.get("episode_metrics")
                if m is not None:  # every agent slot of a copy carries the same dict
                    seen[id(m)] = (m, family_of(info.get("formation", "")), info.get("time_unit"))
            self._episodes.extend(seen.values())
            return True

        def _on_rollout_end(self) -> None:
            eps = self._episodes
            if not eps:
                return
            metrics = [m for m, _, _ in eps]
            conv = [m for m in metrics if m["convergence_time"] is not None]
            self.logger.record("trigger/converged_fraction", len(conv) / len(metrics))
            self.logger.record("trigger/diverged_fraction", float(np.mean([m["diverged"] for m in metrics])))
            if conv:
                self.logger.record(
                    "trigger/events_to_convergence", float(np.mean([np.mean(m["events_to_convergence"]) for m in conv]))
                )
                self.logger.record("trigger/convergence_time", float(np.mean([m["convergence_time"] for m in conv])))
            self.logger.record("trigger/episodes", len(metrics))
            # Per family, in dimensionless time (seconds of different formations are not comparable).
            for family in sorted({f for _, f, _ in eps if f}):
                mine = [(m, unit) for m, f, unit in eps if f == family]
                done = [(m, unit) for m, unit in mine if m["convergence_time"] is not None]
                key = f"trigger/{family}"
                self.logger.record(f"{key}/converged_fraction", len(done) / len(mine))
                if done:
                    self.logger.record(
                        f"{key}/events_to_convergence",
                        float(np.mean([np.mean(m["events_to_convergence"]) for m, _ in done])),
                    )
                    self.logger.record(
                        f"{key}/convergence_time_units", float(np.mean([m["convergence_time"] * u for m, u in done]))
                    )
            self._episodes = []

    return EpisodeMetrics()


def export_actor(model) -> dict[str, np.ndarray]:
    """The deterministic actor of an SB3 ``MlpPolicy`` as numpy weights ``W0, b0, ..., W_out, b_out``.

    Only what :class:`baselines.LearnedPolicy` computes can be exported: a
    flatten feature extractor, Linear layers with tanh between them (SB3's
    default), a categorical action head. Anything else is a ``TypeError``.
    """
    from stable_baselines3.common.torch_layers import FlattenExtractor

    pol = model.policy
    extractors = [pol.features_extractor] if pol.share_features_extractor else [pol.pi_features_extractor]
    if not all(isinstance(e, FlattenExtractor) for e in extractors):
        raise TypeError(f"only SB3's FlattenExtractor can be exported, got {type(extractors[0]).__name__}")
    return tanh_mlp_weights(
        pol.mlp_extractor.policy_net, pol.action_net, "use activation_fn=torch.nn.Tanh, SB3's default"
    )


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
                print(
                    f"train [{label}]: {self._next * 100 // _PROGRESS_LINES}% ({self.num_timesteps}/{total} "
                    f"timesteps, {fps:.0f} agent-steps/s)",
                    flush=True,
                )
                self._next += 1
            return True

    return ProgressLines()


def train_sb3(args: TrainArgs, label: str = "") -> Path:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from formation_env.core import resolve_formation
    from formation_env.core.library import random_family
    from formation_env.sb3 import SB3ConcatVecEnv, SB3FormationVecEnv, SB3ResampledVecEnv

    torch.set_num_threads(args.torch_threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    parts_of = training_parts(args)
    kwargs = [env_kwargs_of(args, spec, condition) for spec, condition in parts_of]
    # The envs compute the features the policy reads (config.json records them beside the env kwargs).
    chosen = {} if args.features == INVARIANT_FEATURES else {"features": tuple(args.features)}
    parts: list[SB3FormationVecEnv | SB3ResampledVecEnv] = []
    names = []
    for (spec, condition), kw in zip(parts_of, ({**k, **chosen} for k in kwargs)):
        family = random_family(spec)
        under = f" under {condition}" if condition else ""
        if family is None:
            f = resolve_formation(spec)
            parts.append(SB3FormationVecEnv(args.copies, **kw))
            names.append(f"{f.name} (n={f.n}, {f.dim}-D){under}")
        else:
            rest = {k: v for k, v in kw.items() if k != "formation"}
            parts.append(
                SB3ResampledVecEnv(spec, args.mix_copies, TRAIN_FORMATION_SEEDS, seed=args.seed, dtau=args.dtau, **rest)
            )
            names.append(f"{spec} (a new formation each episode){under}")
    venv = parts[0] if len(parts) == 1 else SB3ConcatVecEnv(parts)
    # (SB3's rollout is n_steps per slot: say so, since slots = copies x agents)
    rollout = args.n_steps * venv.num_envs
    prefix = f"train [{label}]" if label else "train"
    if args.verbose:
        step = f"dtau {args.dtau:g} (dt = dtau / mean(d_k^2))" if args.dtau > 0 else f"dt {args.dt:g} s"
        print(
            f"{prefix}: {', '.join(names)}; {step}; {venv.num_envs} slots, rollout {rollout} agent-steps, "
            f"{args.timesteps} timesteps",
            flush=True,
        )

    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=args.n_steps,
        learning_rate=args.learning_rate
        if args.lr_schedule == "constant"
        else (lambda remaining, lr=args.learning_rate: lr * remaining),
        batch_size=min(args.batch_size, rollout),
        n_epochs=args.n_epochs,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        clip_range=args.clip_range,
        ent_coef=args.ent_coef,
        policy_kwargs=dict(net_arch=list(args.net_arch)),
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    if args.init_from:  # (TrainArgs checked that the features and the network match)
        model.policy.load_state_dict(PPO.load(Path(args.init_from) / "model.zip", device="cpu").policy.state_dict())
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

    seeds = {"first": args.seed, "last": args.seed + sum(p.copies for p in parts) - 1}
    start = _start_record(args.init_from) if args.init_from else None
    if start and start.get("training_seeds"):  # (the starts the weights saw: the start's and this run's)
        seeds = {k: pick(seeds[k], start["training_seeds"][k]) for k, pick in (("first", min), ("last", max))}
    config = save_run(
        model,
        out,
        kwargs,
        features=args.features,
        args=recorded_args(args),
        **({"init_from": start} if start else {}),
        training_seeds=seeds,
        dtau=args.dtau,
        **(
            {"formation_seeds": {"first": TRAIN_FORMATION_SEEDS[0], "last": TRAIN_FORMATION_SEEDS[1]}}
            if any(isinstance(p, SB3ResampledVecEnv) for p in parts)
            else {}
        ),
        wall_time_s=round(wall, 1),
        fps=round(model.num_timesteps / wall),
    )
    if args.verbose:
        print(
            f"{prefix}: {model.num_timesteps} timesteps in {wall:.0f} s ({config['fps']} agent-steps/s) -> {out}",
            flush=True,
        )
    return out


def _start_record(folder) -> dict:
    """What a fine-tuned run records of the run it started from (``init_from``): its resolved path, the sha256
    of its model.zip (the weights, should the folder be retrained later), its training seeds and env kwargs."""
    import hashlib

    from baselines.learned import read_config

    folder = Path(folder)
    config = read_config(folder / "config.json")
    return {
        "path": str(folder.resolve()),
        "model_sha256": hashlib.sha256((folder / "model.zip").read_bytes()).hexdigest(),
        "training_seeds": config.get("training_seeds"),
        "env_kwargs": config.get("env_kwargs"),
    }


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
    return write_run(
        out,
        weights,
        env_kwargs,
        features,
        int(model.num_timesteps),
        {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__},
        **extra,
    )
