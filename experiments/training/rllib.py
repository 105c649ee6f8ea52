"""``train`` on Ray RLlib (new API stack): the same :class:`~experiments.training.TrainArgs`, the same run folder.

The flow: arguments -> Ray (``ray_address``, or a local one) -> PPO with one
RLModule shared by every agent, sampling the batched adapter
:class:`formation_env.rllib.FormationSlotVectorEnv` (one slot per (copy, agent),
``gym_env_vectorize_mode="vector_entry_point"``) in ``num_env_runners`` Ray
actors (0: in the driver), each holding ``envs_per_runner`` (default
``copies``) copies of every formation -> a run folder::

    RUN/checkpoint/    RLlib's checkpoint (Algorithm.from_checkpoint / save_to_path)
    RUN/policy.npz     the RLModule's actor (encoder + pi head), for numpy inference (baselines.LearnedPolicy)
    RUN/config.json    as the SB3 backend's (arguments, env kwargs, features, network, seeds, versions, fps)
    RUN/progress.csv   one row per RLlib iteration: time/total_timesteps, time/fps,
                       rollout/ep_rew_mean (per agent), rollout/ep_len_mean and trigger/... (EPISODE_METRICS),
                       over the episodes that ended in that iteration

The network matches the SB3 backend's and :class:`~baselines.LearnedPolicy`:
``net_arch`` hidden layers with tanh, separate actor and critic (no shared
layers), a linear pi head with two logits. PPO's settings follow SB3's
defaults where RLlib's differ (no KL penalty, ``vf_loss_coeff=0.5``, gradients
clipped to global norm 0.5, value loss unclipped); RLlib has no per-minibatch
advantage normalisation switch, so the two backends are close, not identical.
The rollout is ``n_steps`` per slot, on every runner.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from baselines.learned import write_run
from formation_env.core import INVARIANT_FEATURES
from formation_env.parallel import episode_metrics_from_infos

from .args import EPISODE_METRICS, TrainArgs, env_kwargs_of, recorded_args
from .export import tanh_mlp_weights

__all__ = [
    "train_rllib",
    "build_config",
    "export_rl_module",
    "episode_callback_class",
    "CSV_FIELDS",
    "training_seed_range",
]

#: Columns of ``progress.csv`` (the names SB3's logger uses for the same quantities).
CSV_FIELDS = (
    "training_iteration",
    "time/total_timesteps",
    "time/fps",
    "time/time_elapsed",
    "rollout/ep_rew_mean",
    "rollout/ep_len_mean",
    "trigger/episodes",
    *(f"trigger/{m}" for m in EPISODE_METRICS),
)

#: Per-iteration sums the env runners log (summed over runners, reset each iteration).
_COUNTS = (
    "formation_episodes",
    "formation_converged",
    "formation_diverged",
    "formation_events_sum",
    "formation_time_sum",
    "formation_length_sum",
)
#: Per-iteration sums over every slot's episode (one per agent): the returns.
_SLOT_COUNTS = ("formation_slot_episodes", "formation_return_sum")

#: A value loss clip this large never binds (SB3 does not clip the value loss by default).
_NO_VF_CLIP = 1e9
#: SB3's PPO defaults where RLlib's differ.
_SB3_VF_COEF = 0.5
_SB3_MAX_GRAD_NORM = 0.5


def _set_torch_threads(threads: int) -> None:
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def episode_callback_class(torch_threads: int = 1):
    """An ``RLlibCallback`` that sets torch threads in each runner and logs each ended episode's metrics.

    Each episode counts once: only the slot of agent 0 of a copy logs (every
    slot of the copy carries the same ``episode_metrics``).
    """
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class FormationMetrics(RLlibCallback):
        def on_environment_created(self, *, env_runner, metrics_logger=None, env=None, env_context=None, **kw):
            _set_torch_threads(torch_threads)  # (2 cores: one thread per runner is 8x faster than torch's default)

        def on_episode_end(self, *, episode, prev_episode_chunks=None, metrics_logger=None, **kwargs):
            # (RLlib's own episode_len_mean read 102 at max_cycles=100, above the horizon: the returns here are
            # the whole episodes', from the final chunk and the earlier ones; the lengths the env's own.)
            infos = episode.get_infos(-1)
            agents = 1
            if not isinstance(infos, dict) or "episode_metrics" not in infos:  # a MultiAgentEpisode: {agent: info}
                agents = max(1, len(infos)) if isinstance(infos, dict) else 1
                per_agent = list(infos.values()) if isinstance(infos, dict) else []
                # (the parallel env's infos hold the metrics as flat "episode/<name>" numbers, per agent)
                try:
                    m = episode_metrics_from_infos(per_agent)
                except ValueError:
                    m = None
                infos = per_agent[0] if per_agent else {}
            else:
                m = infos.get("episode_metrics")
            if m is None or metrics_logger is None:
                return
            # (a MultiAgentEpisode's return is the sum over its agents: log the mean per agent)
            ret = (float(episode.get_return()) + sum(float(c.get_return()) for c in prev_episode_chunks or ())) / agents
            for key, v in zip(_SLOT_COUNTS, (1, ret)):
                metrics_logger.log_value(key, v, reduce="sum")
            if int(infos.get("agent", 0)) != 0:
                return
            converged = m["convergence_time"] is not None
            values = (
                1,
                int(converged),
                int(m["diverged"]),
                float(np.mean(m["events_to_convergence"])) if converged else 0.0,
                float(m["convergence_time"]) if converged else 0.0,
                int(m["steps"]),
            )  # (our own count: RLlib's env_t read one short in 1 of ~10 runs)
            for key, v in zip(_COUNTS, values):
                metrics_logger.log_value(key, v, reduce="sum")

    return FormationMetrics


def training_seed_range(args: TrainArgs, copies_total: int) -> dict:
    """The environment seeds the runners start from: runner w seeds its copies from ``(seed + w) * copies_total``."""
    from formation_env.rllib import slot_seeds

    first_runner = 0 if args.num_env_runners == 0 else 1
    last_runner = args.num_env_runners
    return {
        "first": slot_seeds(args.seed + first_runner, copies_total)[0],
        "last": slot_seeds(args.seed + last_runner, copies_total)[-1],
    }


def _own_packages() -> list:
    """The project's packages, for Ray's ``runtime_env`` ``py_modules``."""
    import baselines
    import formation_env

    return [formation_env, baselines]


def _layout(args: TrainArgs) -> tuple[list[dict], int, int]:
    """Env kwargs per formation, copies per runner, slots per runner."""
    from formation_env.core import resolve_formation

    kwargs = [env_kwargs_of(args, spec) for spec in args.formations]
    copies = args.envs_per_runner or args.copies
    agents = sum(resolve_formation(spec).n for spec in args.formations)
    return kwargs, copies, copies * agents


def build_config(args: TrainArgs):
    """RLlib's ``PPOConfig`` for ``args`` (the batched adapter, a shared module)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    from formation_env.rllib import SLOTS_ENV, register_envs

    register_envs()
    kwargs, copies, slots = _layout(args)
    env_config = {"parts": kwargs, "copies": copies}
    if args.features != INVARIANT_FEATURES:
        env_config["features"] = list(args.features)
    batch = args.n_steps * slots * max(1, args.num_env_runners)
    lr = args.learning_rate if args.lr_schedule == "constant" else [[0, args.learning_rate], [args.timesteps, 0.0]]
    return (
        PPOConfig()
        .environment(SLOTS_ENV, env_config=env_config)
        .env_runners(
            num_env_runners=args.num_env_runners,
            num_envs_per_env_runner=slots,
            gym_env_vectorize_mode="vector_entry_point",
            rollout_fragment_length=args.n_steps,
        )
        .training(
            train_batch_size_per_learner=batch,
            minibatch_size=min(args.batch_size, batch),
            num_epochs=args.n_epochs,
            lr=lr,
            gamma=args.gamma,
            lambda_=args.gae_lambda,
            clip_param=args.clip_range,
            entropy_coeff=args.ent_coef,
            use_kl_loss=False,
            vf_loss_coeff=_SB3_VF_COEF,
            vf_clip_param=_NO_VF_CLIP,
            grad_clip=_SB3_MAX_GRAD_NORM,
            grad_clip_by="global_norm",
        )
        .rl_module(
            model_config=DefaultModelConfig(
                fcnet_hiddens=list(args.net_arch), fcnet_activation="tanh", vf_share_layers=False, head_fcnet_hiddens=[]
            )
        )
        .callbacks(episode_callback_class(args.torch_threads))
        .debugging(seed=args.seed)
    )


def export_rl_module(module) -> dict[str, np.ndarray]:
    """The actor of RLlib's default PPO torch RLModule as numpy weights ``W0, b0, ..., W_out, b_out``.

    Only what :class:`baselines.LearnedPolicy` computes can be exported: an MLP
    actor encoder of Linear layers with tanh between and after them, then a
    linear pi head with two logits (``fcnet_activation="tanh"``,
    ``head_fcnet_hiddens=[]``); anything else is a ``TypeError``.
    """
    import torch

    try:
        encoder = list(module.encoder.actor_encoder.net.mlp)
        head = list(module.pi.net.mlp)
    except AttributeError as exc:
        raise TypeError(f"only RLlib's default PPO MLP module can be exported ({exc})") from None
    if len(head) != 1 or not isinstance(head[0], torch.nn.Linear):
        raise TypeError(f"the pi head must be one Linear layer (head_fcnet_hiddens=[]), got {head}")
    return tanh_mlp_weights(encoder, head[0], "the encoder: use fcnet_activation='tanh'")


def _count(er: dict, key: str) -> float:
    """A per-iteration sum the runners logged (0 when none did: RLlib then reports nothing, or NaN)."""
    v = er.get(key, 0)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return 0.0
    return v if np.isfinite(v) else 0.0


def _row(result: dict, iteration: int, wall: float) -> dict:
    er = result.get("env_runners", {})
    steps = int(result.get("num_env_steps_sampled_lifetime", er.get("num_env_steps_sampled_lifetime", 0)))
    row = {
        "training_iteration": iteration,
        "time/total_timesteps": steps,
        "time/fps": round(steps / max(wall, 1e-9)),
        "time/time_elapsed": round(wall, 3),
    }
    episodes = _count(er, "formation_episodes")
    row["trigger/episodes"] = int(episodes)
    slot_episodes = _count(er, "formation_slot_episodes")
    if slot_episodes:
        row["rollout/ep_rew_mean"] = _count(er, "formation_return_sum") / slot_episodes
    if episodes:
        row["rollout/ep_len_mean"] = _count(er, "formation_length_sum") / episodes
        conv = _count(er, "formation_converged")
        row["trigger/converged_fraction"] = conv / episodes
        row["trigger/diverged_fraction"] = _count(er, "formation_diverged") / episodes
        if conv:
            row["trigger/events_to_convergence"] = _count(er, "formation_events_sum") / conv
            row["trigger/convergence_time"] = _count(er, "formation_time_sum") / conv
    return {k: row.get(k, "") for k in CSV_FIELDS}


def train_rllib(args: TrainArgs, label: str = "") -> Path:
    """Train PPO on RLlib as ``args`` says; returns the run folder (see the module docstring).

    ``label`` (e.g. ``seed 3`` in a seeds run) prefixes every line it prints. The folder is not checked here
    (:func:`experiments.training.train` refuses a non-empty one first)."""
    import ray
    import torch

    _set_torch_threads(args.torch_threads)
    prefix = f"train (rllib) [{label}]" if label else "train (rllib)"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    kwargs, copies, slots = _layout(args)
    started = False
    if not ray.is_initialized():
        # A local Ray gets one CPU per runner plus the driver; a cluster brings its own.
        if args.ray_address:
            # The cluster's workers run this driver's formation_env and baselines (shipped to every node), not
            # whatever version the nodes have installed; their dependencies must be installed on each node.
            init = {"address": args.ray_address, "runtime_env": {"py_modules": _own_packages()}}
        else:
            # (address="local": a new Ray of our own, never a cluster some `ray start` left on this machine)
            init = {"address": "local", "num_cpus": max(1, args.num_env_runners) + 1, "include_dashboard": False}
        ray.init(log_to_driver=bool(args.verbose > 1), **init)
        started = True
    algo = None
    try:
        config = build_config(args)
        algo = config.build_algo()
        if args.verbose:
            print(
                f"{prefix}: {len(kwargs)} formation(s); {max(1, args.num_env_runners)} runner(s) x {slots} "
                f"slots ({copies} copies each), rollout {config.train_batch_size_per_learner} agent-steps, "
                f"{args.timesteps} timesteps; Ray at {ray.get_runtime_context().gcs_address}"
            )
        steps, iteration = 0, 0
        start = time.perf_counter()
        with open(out / "progress.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
            writer.writeheader()
            while steps < args.timesteps:
                result = algo.train()
                iteration += 1
                row = _row(result, iteration, time.perf_counter() - start)
                writer.writerow(row)
                fh.flush()
                steps = row["time/total_timesteps"]
                if args.verbose:
                    print(
                        f"  {label + ' ' if label else ''}iter {iteration}: {steps} timesteps, "
                        f"{row['time/fps']} agent-steps/s, "
                        f"return {row['rollout/ep_rew_mean']}, converged {row['trigger/converged_fraction']}"
                    )
        wall = time.perf_counter() - start
        algo.save_to_path(str((out / "checkpoint").resolve()))
        weights = export_rl_module(algo.get_module())
        copies_total = copies * len(kwargs)
        write_run(
            out,
            weights,
            kwargs,
            args.features,
            steps,
            {"ray": ray.__version__, "torch": torch.__version__},
            args=recorded_args(args),
            backend="rllib",
            checkpoint="checkpoint",
            training_seeds=training_seed_range(args, copies_total),
            wall_time_s=round(wall, 1),
            fps=round(steps / wall),
        )
        if args.verbose:
            print(f"{prefix}: {steps} timesteps in {wall:.0f} s ({round(steps / wall)} agent-steps/s) -> {out}")
    finally:
        if algo is not None:
            algo.stop()
        if started:
            ray.shutdown()
    return out
