"""A soak run: the vector environment driven by random triggers for a while, watched for what long runs break.

Training runs for hours; the faults that matter then (a NaN that appears once in
ten million steps, memory that creeps up, an auto-reset that fails on the
thousandth episode) never show in a unit test. :func:`soak` steps a
:class:`~formation_env.vector.FormationVecEnv` with random actions, auto-reset,
perturbed starts and local frames for a wall-clock budget and counts them.

Each copy triggers with its own probability, drawn uniformly from [0, 1] when
the run starts, so the batch spans never-triggering copies (which diverge) to
always-triggering ones (which converge): both ends of an episode get exercised.

The number of copies is checked against memory before any is built
(:func:`check_num_envs`: bytes per copy measured on two small probes, against
:data:`MEMORY_FRACTION` of the available memory,
:func:`formation_env._memory.available_memory`).
"""

from __future__ import annotations

import os
import resource
import sys
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

from formation_env._memory import available_memory
from formation_env.vector import FormationVecEnv

__all__ = ["rss_bytes", "soak", "soak_markdown", "available_memory", "bytes_per_copy", "check_num_envs"]

#: Seconds between two progress lines.
PROGRESS_EVERY = 5.0
#: Steps between two clock reads (a clock read per step would be part of what is measured).
STEPS_PER_CHECK = 50
#: Copies of the two probe environments whose peak memory, built, reset and stepped once, differs by the bytes
#: of PROBE_COPIES[1] - PROBE_COPIES[0] copies (the difference cancels what does not grow with the copies).
PROBE_COPIES = (2, 10)
#: Share of the available memory a soak's copies may take: the rest is for the interpreter, the libraries,
#: temporaries the one-step probe does not see (a longer episode's metrics, the renderer) and other programs.
MEMORY_FRACTION = 0.5


def rss_bytes() -> int:
    """This process's resident set size now, in bytes (Linux ``/proc``; else the peak from ``getrusage``)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak if sys.platform == "darwin" else peak * 1024


def bytes_per_copy(**env_kwargs) -> int:
    """Peak bytes one more copy of ``FormationVecEnv(num_envs, **env_kwargs)`` takes, built, reset and stepped
    once with every agent triggering (tracemalloc, which numpy reports its arrays to: the difference of two
    probes of PROBE_COPIES copies, after an unmeasured one that pays the first use's one-time costs)."""

    def probe(copies: int) -> None:
        env = FormationVecEnv(copies, **env_kwargs)
        env.reset(seed=0)
        env.step(np.ones((copies, env.n_agents), dtype=np.int64))
        env.close()

    probe(PROBE_COPIES[0])
    peaks = []
    for copies in PROBE_COPIES:
        tracing = tracemalloc.is_tracing()
        if not tracing:
            tracemalloc.start()
        try:
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            probe(copies)
            peaks.append(tracemalloc.get_traced_memory()[1] - before)
        finally:
            if not tracing:
                tracemalloc.stop()
    return max(1, -(-(peaks[1] - peaks[0]) // (PROBE_COPIES[1] - PROBE_COPIES[0])))  # (rounded up)


def check_num_envs(num_envs, name: str = "num_envs", **env_kwargs) -> None:
    """Refuse ``num_envs`` copies that would need more than MEMORY_FRACTION of the available memory
    (:func:`bytes_per_copy` times ``num_envs``), before any is built; ``name`` is the argument's name in the
    message (the CLI passes its flag)."""
    shown = f"{name} {num_envs!r}" if name.startswith("--") else f"{name}={num_envs!r}"
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"{shown}: expected a positive number of copies")
    per_copy = bytes_per_copy(**env_kwargs)
    available, source = available_memory()
    allowed = int(MEMORY_FRACTION * available)
    if num_envs * per_copy > allowed:
        raise ValueError(
            f"{shown} needs about {num_envs * per_copy / 2**30:.3g} GiB ({per_copy:,} bytes per copy, measured) but "
            f"{available / 2**30:.3g} GiB are available ({source}) and a soak takes at most {MEMORY_FRACTION:.0%} "
            f"of it: use at most {max(allowed // per_copy, 0):,} copies"
        )


def soak(
    seconds: float, *, num_envs: int = 64, seed: int = 0, progress: Callable[[str], None] | None = None, **env_kwargs
) -> dict:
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
    check_num_envs(num_envs, **kwargs)
    env = FormationVecEnv(num_envs, **kwargs)
    rng = np.random.default_rng(seed)
    trigger_prob = rng.uniform(0.0, 1.0, size=(env.num_envs, 1))
    obs, _ = env.reset(seed=seed)
    counts = {
        "env_steps": 0,
        "episodes": 0,
        "divergences": 0,
        "converged_episodes": 0,
        "nonfinite_observations": int(np.size(obs) - np.isfinite(obs).sum()),
        "nonfinite_rewards": 0,
    }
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
            progress(
                f"soak: {now - start:6.0f} s  {counts['env_steps'] * env.num_envs * env.n_agents:,} agent-steps  "
                f"{counts['episodes']:,} episodes  rss {rss_bytes() / 2**20:.0f} MB"
            )
        if now - start >= seconds:
            break
    env.close()
    return {
        "formation": env.formation.name,
        "num_envs": env.num_envs,
        "n_agents": env.n_agents,
        "seed": seed,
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
