"""A soak run: the vector environment driven by random triggers for a while, watched for what long runs break.

Training runs for hours; the faults that matter then (a NaN that appears once in
ten million steps, memory that creeps up, an auto-reset that fails on the
thousandth episode) never show in a unit test. :func:`soak` steps a
:class:`~formation_env.FormationVecEnv` with random actions, auto-reset,
perturbed starts and local frames for a wall-clock budget and counts them.

Each copy triggers with its own probability, drawn uniformly from [0, 1] when
the run starts, so the batch spans never-triggering copies (which diverge) to
always-triggering ones (which converge): both ends of an episode get exercised.
"""

from __future__ import annotations

import os
import resource
import sys
import time
from typing import Callable

import numpy as np

from .vector import FormationVecEnv

__all__ = ["rss_bytes", "soak", "soak_markdown"]

#: Seconds between two progress lines.
PROGRESS_EVERY = 5.0
#: Steps between two clock reads (a clock read per step would be part of what is measured).
STEPS_PER_CHECK = 50


def rss_bytes() -> int:
    """This process's resident set size now, in bytes (Linux ``/proc``; else the peak from ``getrusage``)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak if sys.platform == "darwin" else peak * 1024


def soak(seconds: float, *, num_envs: int = 64, seed: int = 0,
         progress: Callable[[str], None] | None = None, **env_kwargs) -> dict:
    """Drive ``FormationVecEnv(num_envs, **env_kwargs)`` with random triggers for ``seconds`` of wall time.

    ``env_kwargs`` default to ``init="perturbed"``, ``local_frames=True`` on the
    double tetrahedron; any of them can be overridden. Returns a dict:
    ``agent_steps``, ``env_steps``, ``episodes``, ``divergences``,
    ``converged_episodes``, ``nonfinite_observations`` / ``nonfinite_rewards``
    (count of array entries that were NaN or inf), ``rss_start_mb`` /
    ``rss_end_mb`` (resident memory once the env is built and at the end),
    ``seconds`` (measured) and the arguments.
    """
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not np.isfinite(seconds) or seconds <= 0:
        raise ValueError(f"seconds must be a positive finite number, got {seconds!r}")
    kwargs = {"init": "perturbed", "local_frames": True, **env_kwargs}
    env = FormationVecEnv(num_envs, **kwargs)
    rng = np.random.default_rng(seed)
    trigger_prob = rng.uniform(0.0, 1.0, size=(env.num_envs, 1))
    obs, _ = env.reset(seed=seed)
    counts = {"env_steps": 0, "episodes": 0, "divergences": 0, "converged_episodes": 0,
              "nonfinite_observations": int(np.size(obs) - np.isfinite(obs).sum()), "nonfinite_rewards": 0}
    rss_start = rss_bytes()
    start = last_report = time.perf_counter()
    while True:
        for _ in range(STEPS_PER_CHECK):
            actions = (rng.random((env.num_envs, env.n_agents)) < trigger_prob).astype(np.int64)
            obs, rewards, _, _, infos = env.step(actions)
            counts["env_steps"] += 1
            counts["nonfinite_observations"] += int(np.size(obs) - np.isfinite(obs).sum())
            counts["nonfinite_rewards"] += int(np.size(rewards) - np.isfinite(rewards).sum())
            for m in infos["episode_metrics"]:
                if m is not None:
                    counts["episodes"] += 1
                    counts["divergences"] += m["diverged"]
                    counts["converged_episodes"] += m["converged_at_end"]
        now = time.perf_counter()
        if progress is not None and now - last_report >= PROGRESS_EVERY:
            last_report = now
            progress(f"soak: {now - start:6.0f} s  {counts['env_steps'] * env.num_envs * env.n_agents:,} agent-steps  "
                     f"{counts['episodes']:,} episodes  rss {rss_bytes() / 2**20:.0f} MB")
        if now - start >= seconds:
            break
    env.close()
    return {
        "formation": env.formation.name, "num_envs": env.num_envs, "n_agents": env.n_agents, "seed": seed,
        "env_kwargs": {k: v for k, v in kwargs.items() if isinstance(v, (str, int, float, bool))},
        "seconds": now - start,
        "agent_steps": counts["env_steps"] * env.num_envs * env.n_agents,
        **counts,
        "rss_start_mb": rss_start / 2**20,
        "rss_end_mb": rss_bytes() / 2**20,
    }


def soak_markdown(report: dict) -> str:
    """A two-column table of one soak report."""
    rows = [
        ("formation", f"{report['formation']} ({report['n_agents']} agents), {report['num_envs']} copies"),
        ("environment arguments", ", ".join(f"{k}={v!r}" for k, v in report["env_kwargs"].items())),
        ("wall time", f"{report['seconds']:.0f} s"),
        ("agent-steps", f"{report['agent_steps']:,}"),
        ("env steps (batched)", f"{report['env_steps']:,}"),
        ("episodes ended", f"{report['episodes']:,}"),
        ("of which diverged", f"{report['divergences']:,}"),
        ("of which converged at the end", f"{report['converged_episodes']:,}"),
        ("non-finite observation entries", f"{report['nonfinite_observations']:,}"),
        ("non-finite rewards", f"{report['nonfinite_rewards']:,}"),
        ("resident memory, start -> end", f"{report['rss_start_mb']:.0f} MB -> {report['rss_end_mb']:.0f} MB"),
    ]
    return "\n".join(["| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]) + "\n"
