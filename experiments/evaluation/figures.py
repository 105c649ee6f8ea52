"""Figures of an evaluation: the Pareto plot of events against convergence time, and one episode.

matplotlib (the ``plot`` extra) is imported only when a figure is drawn (:mod:`experiments.figures`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..figures import figure, save

__all__ = ["plot_pareto", "plot_episode", "record_episode"]

_FRONT_STYLE = {
    "gamma": ("distributed, γ sweep (sampled)", "C0", "o-"),
    "c": ("threshold |δ| ≥ c|g|, c sweep (sampled)", "C1", "s-"),
    "period": ("periodic, period sweep (sampled)", "C2", "^-"),
    "exact_gamma": ("distributed, γ sweep (exact simulator)", "C0", "x--"),
    "sigma": ("margin −g·u ≤ σ|g|², σ sweep (sampled)", "C4", "D-"),
}


def plot_pareto(fronts: dict, points: list[dict], path, title: str = "") -> Path:
    """Events to convergence (per agent) against convergence time.

    ``fronts``: ``{kind: [row, ...]}`` with ``kind`` in ``gamma``, ``c``, ``sigma``,
    ``period``, ``exact_gamma``; each row has ``param``, ``events_to_convergence``
    and ``convergence_time`` (``{"mean", "ci95"}`` objects) and
    ``converged_fraction``. ``points``: single policies (the descent rule,
    learned policies, the paper), same keys plus ``policy``. Sweep points where
    some episode did not converge are drawn hollow (their means cover the
    converged episodes only).
    """
    fig = figure(figsize=(10.5, 5.6), dpi=110)
    ax = fig.subplots()
    for kind, rows in fronts.items():
        rows = [r for r in rows if r["events_to_convergence"]["mean"] is not None]
        if not rows:
            continue
        label, color, style = _FRONT_STYLE[kind]
        x = [r["convergence_time"]["mean"] for r in rows]
        y = [r["events_to_convergence"]["mean"] for r in rows]
        ax.plot(x, y, style, color=color, label=label, lw=1.2, ms=5, mfc=color)
        for r, xi, yi in zip(rows, x, y):
            if r["converged_fraction"] < 1:
                ax.plot(xi, yi, "o", ms=10, mfc="none", mec="red", mew=1.2)
            ax.annotate(f"{r['param']:g}", (xi, yi), textcoords="offset points", xytext=(4, 3), fontsize=7, color=color)
    markers = ["*", "D", "P", "X", "v", "h"]
    for k, p in enumerate(points):
        ev, ct = p["events_to_convergence"], p["convergence_time"]
        if ev["mean"] is None:
            continue
        ax.errorbar(
            ct["mean"],
            ev["mean"],
            xerr=ct["ci95"] or 0,
            yerr=ev["ci95"] or 0,
            fmt=markers[k % len(markers)],
            ms=11 if p["policy"].startswith("learned") else 8,
            capsize=3,
            label=f"{p['policy']}"
            + ("" if p["converged_fraction"] == 1 else f" ({p['converged_fraction']:.0%} converged)"),
            zorder=5,
        )
    ax.plot([], [], "o", ms=10, mfc="none", mec="red", label="not every episode converged")
    ax.set_xlabel("convergence time (s)")
    ax.set_ylabel("events to convergence per agent")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save(fig, path)


def record_episode(policy, seed: int, **env_kwargs) -> dict:
    """One episode of ``policy`` in ``parallel_env``, recorded: positions ``(T+1, n, d)``, fired ``(T, n)``,
    errors ``(T+1, m)``."""
    from formation_env import parallel_env

    env = parallel_env(**env_kwargs)
    policy.bind(env).reset()
    obs, _ = env.reset(seed=seed)
    agents = env.possible_agents
    positions, fired, errors = [env.positions], [], [env._engine.errors[0].copy()]
    while env.agents:
        o = np.stack([obs[a] for a in agents])
        before = env._engine.events[0].copy()
        act = policy.act(o, env.state() if policy.needs_state else None)
        obs, _, _, _, _ = env.step({a: int(act[i]) for i, a in enumerate(agents)})
        fired.append(env._engine.events[0] > before)
        positions.append(env.positions)
        errors.append(env._engine.errors[0].copy())
    out = {
        "positions": np.array(positions),
        "fired": np.array(fired),
        "errors": np.array(errors),
        "dt": env.config.dt,
        "formation": env.formation,
        "metrics": env.last_episode_metrics,
        "policy": policy.name,
    }
    env.close()
    return out


def plot_episode(ep: dict, path, title: str = "") -> Path:
    """Trajectories, event raster and distance errors of a :func:`record_episode` recording."""
    from formation_env.core import align_shape

    f = ep["formation"]
    p, fired, e, dt = ep["positions"], ep["fired"], ep["errors"], ep["dt"]
    t = np.arange(len(p)) * dt
    fig = figure(figsize=(12, 4.6), dpi=100)
    ax = fig.add_subplot(1, 3, 1, projection="3d" if f.dim == 3 else None)
    for i in range(f.n):
        ax.plot(*p[:, i].T, lw=1)
        ax.scatter(*p[0, i], marker="o", s=14, color="grey")
    final = p[-1]
    for i, j in f.edges:
        ax.plot(*np.stack([final[i], final[j]]).T, color="k", lw=1.2)
    if f.target_positions is not None:
        target = align_shape(f.target_positions, final)
        for i, j in f.edges:
            ax.plot(*np.stack([target[i], target[j]]).T, color="r", lw=0.8, ls="--")
    ax.set_title("trajectories (grey: start; black: end; red dashed: target)", fontsize=8)

    ax2 = fig.add_subplot(1, 3, 2)
    for i in range(f.n):
        times = (np.flatnonzero(fired[:, i])) * dt  # an event fires at the step's start
        ax2.vlines(np.concatenate([[0.0], times]), i + 0.6, i + 1.4, lw=0.8)
    counts = fired.sum(axis=0) + 1
    ax2.set_yticks(range(1, f.n + 1), [f"{i + 1} ({c})" for i, c in enumerate(counts)], fontsize=7)
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("agent (events)")
    conv = ep["metrics"]["convergence_time"]
    if conv is not None:
        ax2.axvline(conv, color="g", ls=":", lw=1)
    ax2.set_title(f"events (green: converged at {conv if conv is None else round(conv, 3)} s)", fontsize=8)

    ax3 = fig.add_subplot(1, 3, 3)
    rel = np.abs(e) / f.distances**2
    ax3.semilogy(t, np.maximum(rel, 1e-18), lw=0.8)  # (float64 roundoff sits near 1e-16)
    ax3.axhline(1e-3, color="k", ls=":", lw=1)
    ax3.set_xlabel("t (s)")
    ax3.set_ylabel("|e_k| / d_k²")
    ax3.set_title("distance errors (dotted: tolerance)", fontsize=8)
    fig.suptitle(title or f"{ep['policy']} on {f.name}, dt = {dt} s", fontsize=10)
    fig.tight_layout()
    return save(fig, path)
