"""``train`` on BenchMARL (``backend="benchmarl"``): the same :class:`~experiments.training.TrainArgs`, the same run
folder, any of BenchMARL's discrete-action algorithms (``algorithm``: mappo, ippo, qmix, vdn, iql, masac, isac).

The flow: arguments -> the formation's BenchMARL task (:mod:`formation_env.benchmarl`: ``copies`` batched copies,
the invariant observation, the state normalised for the critics and mixers) -> a BenchMARL ``Experiment`` with
BenchMARL's MLP (``net_arch`` hidden layers, tanh, parameters shared by the agents) -> a run folder::

    RUN/checkpoint/    BenchMARL's experiment folder (config.json's "benchmarl_experiment"), with its checkpoint
                       at the end (checkpoints/checkpoint_<frames>.pt: Experiment.reload_from_file)
    RUN/policy.npz     the shared actor (formation_env.benchmarl.export_actor), for baselines.LearnedPolicy
    RUN/config.json    as the other backends' (arguments, env kwargs, features, network, seeds, versions, fps),
                       with "algorithm" and "exported" (what the two outputs of policy.npz are)
    RUN/progress.csv   one row per BenchMARL iteration, the rllib backend's columns (CSV_FIELDS): timesteps,
                       fps, returns, trigger/... over the episodes that ended in that iteration

The budget in TrainArgs' units: ``timesteps`` agent-steps (n per copy-step, BenchMARL's frames are copy-steps),
a rollout of ``n_steps`` steps of each of the ``copies`` copies per iteration, minibatches of ``batch_size``
agent-steps, ``n_epochs`` passes (on-policy: minibatch iterations; off-policy: optimizer steps enough to see
each collected frame ``n_epochs`` times); ``learning_rate``, ``gamma``; for mappo / ippo ``clip_range``,
``gae_lambda``, ``ent_coef`` too. Everything else is BenchMARL's yaml default (its ``ExperimentConfig`` and the
algorithm's config), with gradients clipped to norm 0.5 as SB3 does; BenchMARL's own evaluation and loggers are
off (``formation-env evaluate`` scores the run).
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

from benchmarl.experiment.callback import Callback

from baselines.learned import write_run
from formation_env.benchmarl import _CONFIG_FIELDS, env_kwargs_of_config, episode_log, export_actor, task_of
from formation_env.core import INVARIANT_FEATURES, resolve_formation

from .args import TrainArgs, env_kwargs_of, recorded_args
from .rllib import CSV_FIELDS

__all__ = [
    "train_benchmarl",
    "train_experiment",
    "task_config_of",
    "experiment_of",
    "ProgressRows",
    "EXPORTED",
    "ON_POLICY",
]

#: What ``policy.npz``'s two outputs are, per algorithm (argmax: the action the run's policy takes greedily).
EXPORTED = {
    "mappo": "actor logits (categorical policy; argmax: its mode)",
    "ippo": "actor logits (categorical policy; argmax: its mode)",
    "masac": "actor logits (categorical policy; argmax: its mode)",
    "isac": "actor logits (categorical policy; argmax: its mode)",
    "qmix": "per-agent Q-values (the mixer is training-only; argmax: the greedy action, no epsilon)",
    "vdn": "per-agent Q-values (the sum over agents is training-only; argmax: the greedy action, no epsilon)",
    "iql": "per-agent Q-values (argmax: the greedy action, no epsilon)",
}
#: The on-policy algorithms (the rest sample minibatches from a replay buffer).
ON_POLICY = ("mappo", "ippo")
#: SB3's max_grad_norm (BenchMARL's default clips at 5).
_GRAD_NORM = 0.5


def task_config_of(args: TrainArgs) -> dict:
    """The :class:`formation_env.benchmarl.FormationTaskConfig` fields of ``args``' one formation: the training
    environment :func:`~experiments.training.args.env_kwargs_of` gives, the env options under ``env_options``."""
    (spec,) = args.formations
    kwargs = env_kwargs_of(args, spec)
    config = {k: v for k, v in kwargs.items() if k in _CONFIG_FIELDS}
    config["env_options"] = {k: v for k, v in kwargs.items() if k not in _CONFIG_FIELDS and k != "observation"}
    config["features"] = [] if tuple(args.features) == INVARIANT_FEATURES else list(args.features)
    want = {**kwargs, **({"features": tuple(args.features)} if config["features"] else {})}
    if env_kwargs_of_config(config) != want:  # (the task builds exactly the env the other backends train on)
        raise AssertionError(f"task config {config} does not give the env kwargs {want}")
    return config


def experiment_of(args: TrainArgs, save_folder, callbacks=(), **task_config):
    """The BenchMARL ``Experiment`` ``args`` describe (see the module docstring), saving into ``save_folder``;
    ``task_config`` overrides task config fields (``normalize_state=False``: the raw state)."""
    import torch
    from benchmarl.algorithms import (
        IppoConfig,
        IqlConfig,
        IsacConfig,
        MappoConfig,
        MasacConfig,
        QmixConfig,
        VdnConfig,
    )
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    configs = {
        "mappo": MappoConfig,
        "ippo": IppoConfig,
        "qmix": QmixConfig,
        "vdn": VdnConfig,
        "iql": IqlConfig,
        "masac": MasacConfig,
        "isac": IsacConfig,
    }
    config = {**task_config_of(args), **task_config}
    task = task_of(config.pop("formation"), **config)
    n = resolve_formation(args.formations[0]).n
    frames = args.n_steps * args.copies  # (copy-steps per iteration: n_steps of each copy)
    minibatch = min(frames, max(1, args.batch_size // n))
    exp = ExperimentConfig.get_from_yaml()
    exp.sampling_device = exp.train_device = exp.buffer_device = "cpu"
    exp.share_policy_params = True
    exp.prefer_continuous_actions = False
    exp.gamma, exp.lr = args.gamma, args.learning_rate
    exp.clip_grad_norm, exp.clip_grad_val = True, _GRAD_NORM
    exp.max_n_iters = None
    exp.max_n_frames = -(-args.timesteps // n)
    exp.on_policy_collected_frames_per_batch = exp.off_policy_collected_frames_per_batch = frames
    exp.on_policy_n_envs_per_worker = exp.off_policy_n_envs_per_worker = args.copies
    exp.on_policy_minibatch_size = minibatch
    exp.on_policy_n_minibatch_iters = args.n_epochs
    exp.off_policy_train_batch_size = minibatch
    exp.off_policy_n_optimizer_steps = args.n_epochs * -(-frames // minibatch)
    exp.off_policy_memory_size = min(exp.off_policy_memory_size, max(frames, exp.max_n_frames))
    exp.evaluation = exp.render = exp.create_json = False
    exp.loggers = []
    exp.save_folder = str(Path(save_folder).resolve())
    exp.checkpoint_interval, exp.checkpoint_at_end, exp.keep_checkpoints_num = 0, True, 1
    exp.exclude_buffer_from_checkpoint = True
    algorithm = configs[args.algorithm].get_from_yaml()
    if args.algorithm in ON_POLICY:
        algorithm.clip_epsilon, algorithm.lmbda, algorithm.entropy_coef = (
            args.clip_range,
            args.gae_lambda,
            args.ent_coef,
        )
    model = MlpConfig(
        num_cells=list(args.net_arch),
        layer_class=torch.nn.Linear,
        activation_class=torch.nn.Tanh,
        activation_kwargs=None,
        norm_class=None,
        norm_kwargs=None,
    )
    return Experiment(
        task=task,
        algorithm_config=algorithm,
        model_config=model,
        critic_model_config=None,
        seed=args.seed,
        config=exp,
        callbacks=list(callbacks),
    )


class ProgressRows(Callback):
    """Writes ``path`` (progress.csv, :data:`CSV_FIELDS`) one row per iteration, at the end of its training step;
    with ``verbose``, a line per iteration too. (The experiment pickles its callbacks: module level, and a path
    and numbers only, no open file.)"""

    def __init__(self, path, n_agents: int, label: str = "", verbose: int = 1):
        super().__init__()
        self.path, self.n, self.label, self.verbose = str(path), int(n_agents), label, verbose
        self.start, self.iteration, self.frames = 0.0, 0, 0
        self.row: dict = {}

    def on_setup(self):
        with open(self.path, "w", newline="") as fh:
            csv.DictWriter(fh, fieldnames=CSV_FIELDS).writeheader()
        self.start = time.perf_counter()

    def on_batch_collected(self, batch):
        self.frames += batch.numel()
        self.row = episode_log(batch)

    def on_train_end(self, training_td, group):
        self.iteration += 1
        wall = time.perf_counter() - self.start
        steps = self.frames * self.n
        row = {
            "training_iteration": self.iteration,
            "time/total_timesteps": steps,
            "time/fps": round(steps / max(wall, 1e-9)),
            "time/time_elapsed": round(wall, 3),
            **self.row,
        }
        row["trigger/episodes"] = int(row.get("trigger/episodes", 0))
        with open(self.path, "a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=CSV_FIELDS).writerow({k: row.get(k, "") for k in CSV_FIELDS})
        if self.verbose:
            print(
                f"  {self.label + ' ' if self.label else ''}iter {self.iteration}: {steps} timesteps, "
                f"{row['time/fps']} agent-steps/s, return {row.get('rollout/ep_rew_mean', '')}, "
                f"converged {row.get('trigger/converged_fraction', '')}",
                flush=True,
            )


def train_benchmarl(args: TrainArgs, label: str = "") -> Path:
    """Train ``args.algorithm`` on BenchMARL as ``args`` says; returns the run folder (see the module docstring).
    The folder is not checked here (:func:`experiments.training.train` refuses a non-empty one first)."""
    return train_experiment(args, label)[0]


def train_experiment(args: TrainArgs, label: str = ""):
    """:func:`train_benchmarl`, returning ``(run folder, the trained Experiment)`` (its policy stays usable)."""
    import benchmarl
    import tensordict
    import torch
    import torchrl

    torch.set_num_threads(args.torch_threads)
    prefix = f"train (benchmarl) [{label}]" if label else "train (benchmarl)"
    out = Path(args.out)
    (out / "checkpoint").mkdir(parents=True, exist_ok=True)
    f = resolve_formation(args.formations[0])
    progress = ProgressRows(out / "progress.csv", f.n, label, args.verbose)
    experiment = experiment_of(args, out / "checkpoint", callbacks=[progress])
    if args.verbose:
        print(
            f"{prefix}: {args.algorithm} on {f.name} (n={f.n}, {f.dim}-D); {args.copies} copies, rollout "
            f"{args.n_steps * args.copies * f.n} agent-steps, {args.timesteps} timesteps",
            flush=True,
        )
    start = time.perf_counter()
    experiment.run()
    wall = time.perf_counter() - start
    steps = int(experiment.total_frames) * f.n
    write_run(
        out,
        export_actor(experiment),
        [env_kwargs_of(args, args.formations[0])],  # (as the other backends: the features are recorded beside)
        args.features,
        steps,
        {
            "benchmarl": benchmarl.__version__,
            "torchrl": torchrl.__version__,
            "tensordict": tensordict.__version__,
            "torch": torch.__version__,
        },
        args=recorded_args(args),
        backend="benchmarl",
        algorithm=args.algorithm,
        exported=EXPORTED[args.algorithm],
        checkpoint="checkpoint",
        benchmarl_experiment=experiment.folder_name.name,
        training_seeds={"first": args.seed, "last": args.seed + args.copies - 1},
        wall_time_s=round(wall, 1),
        fps=round(steps / wall),
    )
    if args.verbose:
        print(f"{prefix}: {steps} timesteps in {wall:.0f} s ({round(steps / wall)} agent-steps/s) -> {out}")
    return out, experiment
