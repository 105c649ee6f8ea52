"""Training throughput on one machine, in one run: SB3 vs RLlib's stock PettingZoo wrapper vs the batched adapter.

``formation-env bench --section rllib`` (the ``rllib`` extra, plus
stable-baselines3 for the SB3 row). Every row trains PPO with the same
:class:`~experiments.training.TrainArgs` (the double tetrahedron, invariant
observation, ``copies`` copies per sampler, ``n_steps`` per slot, the same
network and epochs) for ``timesteps`` agent-steps, and reports agent-steps
per second of the training loop (sampling and PPO updates; building the
algorithm excluded), and the ratio to the stock wrapper at the same runner
count:

- ``sb3``: ``train(backend="sb3")`` (``SB3FormationVecEnv``, ``copies x n`` slots);
- ``rllib stock wrapper``: ``ParallelPettingZooEnv(parallel_env(...))``, a
  shared module over all agents, ``copies`` sync-vectorized envs per runner
  (RLlib refuses any other vectorization of a multi-agent env), and once with
  RLlib's default of one env per runner (the batch then is ``n_steps`` env
  steps per runner);
- ``rllib MultiAgentEnv``: :class:`formation_env.rllib.FormationMultiAgentEnv`,
  the same way (so the stock wrapper's cost is RLlib's multi-agent path, not
  the wrapper);
- ``rllib batched``: ``train(backend="rllib")``, the slot vector env.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import replace

from experiments.training import TrainArgs, env_kwargs_of

__all__ = ["run_training_benchmarks", "format_training_report", "BENCH_ARGS"]

#: The workload of every row (the README's table): the shipped recipe's env and PPO, a short budget.
BENCH_ARGS = TrainArgs(timesteps=20_480, copies=16, progress=False, verbose=0, out="")
#: The stock wrapper's name in Ray Tune's registry (the benchmark registers it).
STOCK_ENV = "formation_env_stock_pettingzoo"


def _multi_agent_rate(args: TrainArgs, env_name: str, runners: int, envs_per_runner: int | None = None) -> float:
    """Agent-steps/s of PPO with one shared module over a multi-agent env (stock wrapper or ours).

    ``envs_per_runner`` sync-vectorized envs per runner (default ``args.copies``)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    from experiments.training.rllib import episode_callback_class
    from formation_env.core import resolve_formation

    (spec,) = args.formations
    n = resolve_formation(spec).n
    envs = args.copies if envs_per_runner is None else envs_per_runner
    batch = args.n_steps * envs * max(1, runners)  # env steps: each carries n agent-steps
    config = (
        PPOConfig()
        .environment(env_name, env_config=env_kwargs_of(args, spec))
        .env_runners(num_env_runners=runners, num_envs_per_env_runner=envs, rollout_fragment_length=args.n_steps)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent, episode, **kw: "shared")
        .training(
            train_batch_size_per_learner=batch * n,
            minibatch_size=min(args.batch_size, batch * n),
            num_epochs=args.n_epochs,
            lr=args.learning_rate,
            gamma=args.gamma,
            lambda_=args.gae_lambda,
            clip_param=args.clip_range,
            use_kl_loss=False,
        )
        .rl_module(
            model_config=DefaultModelConfig(
                fcnet_hiddens=list(args.net_arch), fcnet_activation="tanh", vf_share_layers=False
            )
        )
        .callbacks(episode_callback_class(args.torch_threads))
        .debugging(seed=args.seed)
    )
    algo = config.build_algo()
    try:
        steps, start = 0, time.perf_counter()
        while steps < args.timesteps:
            result = algo.train()
            steps = int(result["num_env_steps_sampled_lifetime"]) * n
        return steps / (time.perf_counter() - start)
    finally:
        algo.stop()


def _train_rate(args: TrainArgs, out: str) -> float:
    import json
    from pathlib import Path

    from experiments.training import train

    run = train(replace(args, out=out))
    return json.loads((Path(run) / "config.json").read_text())["fps"]


def run_training_benchmarks(
    timesteps: int = BENCH_ARGS.timesteps, runners: tuple[int, ...] = (0, 2), progress=None
) -> dict:
    """Agent-steps/s of each training path (see the module docstring); ratios to the stock wrapper."""
    import tempfile

    import ray
    import torch
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    from ray.tune.registry import register_env

    from formation_env import parallel_env
    from formation_env.rllib import MULTI_AGENT_ENV, register_envs

    say = progress or (lambda msg: None)
    args = replace(BENCH_ARGS, timesteps=timesteps)
    torch.set_num_threads(args.torch_threads)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        try:
            import stable_baselines3  # noqa: F401

            say("measuring sb3 ...")
            rows.append(
                {
                    "path": "sb3 (SB3FormationVecEnv)",
                    "runners": "-",
                    "rate": _train_rate(args, os.path.join(tmp, "sb3")),
                }
            )
        except ImportError:
            rows.append({"path": "sb3 (SB3FormationVecEnv)", "runners": "-", "rate": None})
        ray.init(address="local", num_cpus=max(runners) + 1, include_dashboard=False, log_to_driver=False)
        try:
            register_envs()
            register_env(STOCK_ENV, lambda cfg: ParallelPettingZooEnv(parallel_env(**cfg)))
            for r in runners:
                say(f"measuring rllib at {r} env runner(s) ...")
                rows.append(
                    {
                        "path": "rllib stock ParallelPettingZooEnv, 1 env per runner (RLlib's default)",
                        "runners": r,
                        "rate": _multi_agent_rate(args, STOCK_ENV, r, envs_per_runner=1),
                    }
                )
                rows.append(
                    {
                        "path": "rllib stock ParallelPettingZooEnv",
                        "runners": r,
                        "rate": _multi_agent_rate(args, STOCK_ENV, r),
                    }
                )
                rows.append(
                    {
                        "path": "rllib FormationMultiAgentEnv",
                        "runners": r,
                        "rate": _multi_agent_rate(args, MULTI_AGENT_ENV, r),
                    }
                )
                rows.append(
                    {
                        "path": "rllib batched (FormationSlotVectorEnv)",
                        "runners": r,
                        "rate": _train_rate(
                            replace(args, backend="rllib", num_env_runners=r), os.path.join(tmp, f"rllib{r}")
                        ),
                    }
                )
        finally:
            ray.shutdown()
    stock = {row["runners"]: row["rate"] for row in rows if row["path"] == "rllib stock ParallelPettingZooEnv"}
    for row in rows:
        ref = stock.get(row["runners"], stock.get(0))
        row["vs_stock"] = None if row["rate"] is None or not ref else row["rate"] / ref
    return {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "ray": ray.__version__,
            "torch": torch.__version__,
        },
        "workload": {
            "formation": args.formations[0],
            "copies": args.copies,
            "n_steps": args.n_steps,
            "net_arch": list(args.net_arch),
            "n_epochs": args.n_epochs,
            "timesteps": args.timesteps,
        },
        "rows": rows,
    }


def format_training_report(res: dict) -> str:
    m, w = res["machine"], res["workload"]
    lines = [
        f"machine: {m['cores']} cores, ray {m['ray']}, torch {m['torch']}; PPO on {w['formation']}, "
        f"{w['copies']} copies per sampler, n_steps {w['n_steps']}, net {w['net_arch']}, {w['n_epochs']} epochs, "
        f"{w['timesteps']} agent-steps per row",
        "",
        "| training path | env runners | agent-steps/s | vs stock wrapper (same runners; sb3: vs 0) |",
        "|---|---|---|---|",
    ]
    for row in res["rows"]:
        rate = "not installed" if row["rate"] is None else f"{row['rate']:,.0f}"
        ratio = "-" if row["vs_stock"] is None else f"{row['vs_stock']:.1f}x"
        lines.append(f"| {row['path']} | {row['runners']} | {rate} | {ratio} |")
    return "\n".join(lines)
