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
is the same as ``formation-env train ...``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

__all__ = ["TrainArgs", "train", "save_run", "export_actor", "env_kwargs_of", "args_from_config", "EPISODE_METRICS"]

#: The episode metrics logged during training, as ``trigger/<name>``.
EPISODE_METRICS = ("events_to_convergence", "convergence_time", "converged_fraction", "diverged_fraction")


@dataclass
class TrainArgs:
    """Arguments of ``formation-env train`` (each field is a flag: ``--timesteps``, ``--formations``, ...)."""

    formations: tuple[str, ...] = field(default=("double_tetrahedron",), metadata={
        "help": "formations trained on together, 2-D and 3-D mixed (library names, random_3d:N[:SEED], or JSON)"})
    init: str = field(default="perturbed", metadata={"help": "starting state: perturbed (fresh each episode) or formation"})
    init_noise: float = field(default=0.3, metadata={"help": "perturbation, fraction of the mean desired distance"})
    dt: float = field(default=0.01, metadata={"help": "sampling period (s)"})
    trigger_cost: float = field(default=0.01, metadata={"help": "reward: cost of one event (team mean per step)"})
    time_cost: float = field(default=0.25, metadata={
        "help": "reward: cost per unit of dimensionless time t * mean(d_k^2) outside tolerance (1/s on the paper's)"})
    divergence_penalty: float = field(default=5.0, metadata={"help": "reward: one-off cost of diverging"})
    max_cycles: int = field(default=500, metadata={"help": "steps per episode (it ends at convergence)"})
    local_frames: bool = field(default=True, metadata={"help": "each agent observes in its own random frame"})
    timesteps: int = field(default=2_000_000, metadata={"help": "agent-steps of experience (SB3 timesteps)"})
    copies: int = field(default=16, metadata={"help": "environment copies per formation (slots: copies x n)"})
    n_steps: int = field(default=128, metadata={"help": "PPO rollout length per slot"})
    batch_size: int = field(default=2048, metadata={"help": "PPO minibatch size (agent-steps)"})
    n_epochs: int = field(default=5, metadata={"help": "PPO epochs per rollout"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam step size"})
    gamma: float = field(default=0.995, metadata={"help": "discount per step"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip_range: float = field(default=0.2, metadata={"help": "PPO clip range"})
    ent_coef: float = field(default=0.0, metadata={"help": "entropy bonus"})
    net_arch: tuple[int, ...] = field(default=(64, 64), metadata={"help": "hidden layer sizes (actor and critic)"})
    seed: int = field(default=0, metadata={"help": "seed of PPO and of the training copies (seed + k)"})
    torch_threads: int = field(default=1, metadata={"help": "torch threads (1 is fastest on 2 cores)"})
    out: str = field(default="runs/ppo", metadata={"help": "run folder (created)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})
    verbose: int = field(default=1, metadata={"help": "SB3 verbosity (0: quiet)"})

    def __post_init__(self) -> None:
        if isinstance(self.formations, str):
            self.formations = (self.formations,)
        self.formations = tuple(self.formations)
        self.net_arch = tuple(int(h) for h in self.net_arch)
        if not self.formations:
            raise ValueError("formations must name at least one formation")
        for name in ("timesteps", "copies", "n_steps", "batch_size", "n_epochs", "torch_threads", "max_cycles"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not all(h > 0 for h in self.net_arch):
            raise ValueError(f"net_arch must be positive layer sizes, got {self.net_arch}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"gamma must lie in (0, 1] and gae_lambda in [0, 1], got {self.gamma}, {self.gae_lambda}")


def env_kwargs_of(args: TrainArgs, formation: str) -> dict:
    """The environment arguments a training copy of ``formation`` runs with."""
    return dict(formation=formation, observation="invariant", init=args.init, init_noise=args.init_noise, dt=args.dt,
                trigger_cost=args.trigger_cost, time_cost=args.time_cost, error_weight=0.0,
                divergence_penalty=args.divergence_penalty, max_cycles=args.max_cycles,
                local_frames=args.local_frames, terminate_on_convergence=True)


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


def export_actor(model) -> dict[str, np.ndarray]:
    """The deterministic actor of an SB3 ``MlpPolicy`` as numpy weights ``W0, b0, ..., W_out, b_out``."""
    import torch

    pol = model.policy
    if not pol.share_features_extractor and type(pol.pi_features_extractor).__name__ != "FlattenExtractor":
        raise TypeError("only the default flatten feature extractor can be exported")
    layers = [m for m in pol.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)] + [pol.action_net]
    out = {}
    for k, layer in enumerate(layers):
        out[f"W{k}"] = layer.weight.detach().cpu().numpy().astype(np.float64)
        out[f"b{k}"] = layer.bias.detach().cpu().numpy().astype(np.float64)
    return out


def train(args: TrainArgs) -> Path:
    """Train PPO as ``args`` says; returns the run folder."""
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
    # (SB3's rollout is n_steps per slot: say so, since slots = copies x agents)
    rollout = args.n_steps * venv.num_envs
    if args.verbose:
        names = ", ".join(f"{f.name} (n={f.n}, {f.dim}-D)" for f in formations)
        print(f"train: {names}; {venv.num_envs} slots, rollout {rollout} agent-steps, {args.timesteps} timesteps")

    model = PPO(
        "MlpPolicy", venv, learning_rate=args.learning_rate, n_steps=args.n_steps,
        batch_size=min(args.batch_size, rollout), n_epochs=args.n_epochs, gamma=args.gamma,
        gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef,
        policy_kwargs=dict(net_arch=list(args.net_arch)), seed=args.seed, device="cpu", verbose=0,
    )
    formats = ["csv"] + (["stdout"] if args.verbose else [])
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:  # pragma: no cover - tensorboard comes with the train extra
        print("train: tensorboard is not installed; logging to stdout and CSV only")
    model.set_logger(configure(str(out), formats))
    start = time.perf_counter()
    model.learn(args.timesteps, callback=_episode_callback(), progress_bar=args.progress)
    wall = time.perf_counter() - start
    venv.close()

    config = save_run(model, out, kwargs, args=asdict(args), hidden=args.net_arch,
                      training_seeds={"first": args.seed, "last": args.seed + args.copies * len(parts) - 1},
                      wall_time_s=round(wall, 1), fps=round(model.num_timesteps / wall))
    if args.verbose:
        print(f"train: {model.num_timesteps} timesteps in {wall:.0f} s ({config['fps']} agent-steps/s) -> {out}")
    return out


def save_run(model, out, env_kwargs: list[dict], hidden, **extra) -> dict:
    """Write a run folder for an SB3 PPO ``MlpPolicy`` trained on ``observation="invariant"``.

    ``model.zip``, ``policy.npz`` (the actor for :class:`baselines.LearnedPolicy`) and
    ``config.json`` (``env_kwargs``, the features, the network, anything in ``extra``).
    Returns the config.
    """
    import formation_env
    from formation_env.core import INVARIANT_FEATURES

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "model.zip")
    np.savez(out / "policy.npz", **export_actor(model))
    config = {
        "format": "formation_env.learned_policy/1",
        "env_kwargs": env_kwargs,
        "observation": "invariant",
        "features": list(INVARIANT_FEATURES),
        "policy": {"hidden": list(hidden), "activation": "tanh", "action": "argmax of the logits"},
        "normalization": None,
        "timesteps": int(model.num_timesteps),
        **extra,
        "versions": _versions(formation_env.__version__),
    }
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return config


def _versions(own: str) -> dict:
    import platform

    import stable_baselines3
    import torch

    return {"formation_env": own, "stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
            "numpy": np.__version__, "python": platform.python_version()}


def args_from_config(path: str | os.PathLike) -> TrainArgs:
    """The :class:`TrainArgs` a run folder was trained with (to retrain it)."""
    data = json.loads((Path(path) / "config.json").read_text())["args"]
    known = {f.name for f in fields(TrainArgs)}
    return TrainArgs(**{k: v for k, v in data.items() if k in known})
