"""Figures of exact simulation results (matplotlib, imported lazily, Agg backend).

Each function takes a :class:`~formation_env.core.SimulationResult` and a path,
writes one PNG, and returns the path. They are the counterparts of the
paper's Figs. 2-7, plus the double integrator's velocities
(:func:`plot_velocities`) and a sweep's heatmaps (:func:`plot_grid_heatmaps`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from formation_env.core import SimulationResult, local_gradients

from ..figures import figure, require_matplotlib, save

__all__ = [
    "plot_trajectories",
    "plot_errors",
    "plot_centralized_staleness",
    "plot_events_and_errors",
    "plot_velocities",
    "plot_grid_heatmaps",
]

#: Points of dense output per figure (positions are exact at every one).
DENSE_POINTS = 3000
DPI = 120


def _dense_times(result: SimulationResult) -> np.ndarray:
    return np.unique(np.concatenate([np.linspace(0.0, result.end_time, DENSE_POINTS), result.times]))


def plot_trajectories(result: SimulationResult, path, title: str = "") -> Path:
    """Agent paths with the initial shape dashed, the final shape solid, centroids starred (Figs. 2, 5)."""
    f = result.formation
    t = _dense_times(result)
    p = result.positions_at(t)  # (T, n, d)
    three_d = f.dim == 3
    fig = figure(figsize=(6, 5.5))
    ax = fig.add_subplot(projection="3d") if three_d else fig.add_subplot()
    for i in range(f.n):
        ax.plot(*p[:, i].T, color=f"C{i}", lw=1.2, label=f"agent {i + 1}")
    for i, j in f.edges:
        ax.plot(*p[0, [i, j]].T, color="0.4", ls="--", lw=1)
        ax.plot(*p[-1, [i, j]].T, color="red", lw=1.6)
    ax.scatter(*p[0].T, marker="o", s=40, facecolors="none", edgecolors="k", label="initial")
    ax.scatter(*p[-1].T, marker="s", s=40, color="k", label="final")
    c0, c1 = p[0].mean(axis=0), p[-1].mean(axis=0)
    ax.scatter(*c0, marker="*", s=320, facecolors="none", edgecolors="k", label="centroid (initial)")
    ax.scatter(*c1, marker="*", s=90, color="gold", edgecolors="k", lw=0.5, label="centroid (final)")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if three_d:
        ax.set_zlabel("z")
        ax.set_box_aspect(np.ptp(p.reshape(-1, 3), axis=0))
    else:
        ax.set_aspect("equal")
    drift = np.linalg.norm(c1 - c0)
    ax.set_title(title or f"{result.trigger.name} trigger: trajectories (centroid drift {drift:.2e})", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")
    return save(fig, path, dpi=DPI, bbox_inches="tight")


def _plot_errors_on(ax, result: SimulationResult) -> None:
    t = _dense_times(result)
    e = result.errors_at(t)
    for k, (i, j) in enumerate(result.formation.edges):
        ax.semilogy(t, np.abs(e[:, k]) + 1e-300, lw=1, label=f"e({i + 1},{j + 1})")
    ax.axhline(
        result.convergence_tol * result.formation.distances.min() ** 2,
        color="k",
        ls=":",
        lw=1,
        label="converged (tol d²)",
    )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|e_k| = | ‖z_k‖² − d_k² |")
    ax.legend(fontsize=6, ncol=2)
    ax.grid(alpha=0.3, which="both")


def plot_errors(result: SimulationResult, path, title: str = "") -> Path:
    """Distance errors on a log scale (Fig. 3)."""
    fig = figure(figsize=(6, 4))
    ax = fig.add_subplot()
    _plot_errors_on(ax, result)
    ax.set_title(title or f"{result.trigger.name} trigger: distance errors", fontsize=10)
    return save(fig, path, dpi=DPI, bbox_inches="tight")


def plot_centralized_staleness(result: SimulationResult, path) -> Path:
    """``||delta||`` against ``gamma ||R^T e||`` with the event instants (Fig. 4)."""
    f = result.formation
    gamma = result.trigger.params["gamma"]
    # Just before and at every event, so the saw-tooth resets are drawn sharp.
    before = np.maximum(result.times[1:] - 1e-12 * np.maximum(result.times[1:], 1.0), 0)
    t = np.unique(np.concatenate([_dense_times(result), before]))
    k = np.clip(np.searchsorted(result.times, t, side="right") - 1, 0, len(result.times) - 1)
    p = result.positions_at(t)
    g = local_gradients(p, f.graph, f.distances)
    delta = -result.inputs[k] - g
    fig = figure(figsize=(6, 5))
    ax1, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    threshold = gamma * np.linalg.norm(g.reshape(len(t), -1), axis=1)
    ax1.semilogy(t, np.linalg.norm(delta.reshape(len(t), -1), axis=1), lw=0.8, label="‖δ‖ (resets to 0 at events)")
    ax1.semilogy(t, threshold, lw=1.2, label=f"γ‖Rᵀe‖, γ = {gamma}")
    ax1.set_ylim(threshold.min() * 1e-2, threshold.max() * 3)
    ax1.set_ylabel("norm")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3, which="both")
    ax1.set_title("centralized trigger: staleness against threshold", fontsize=10)
    ax2.vlines(result.times, 0, 1, lw=0.6)
    ax2.set_yticks([])
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("events")
    return save(fig, path, dpi=DPI, bbox_inches="tight")


def plot_events_and_errors(result: SimulationResult, path, title: str = "") -> Path:
    """Per-agent event raster (left) and distance errors (right) (Figs. 6, 7)."""
    fig = figure(figsize=(11, 4))
    ax1, ax2 = fig.subplots(1, 2)
    for i, times in enumerate(result.event_times):
        ax1.vlines(times, i + 0.6, i + 1.4, color=f"C{i}", lw=0.8)
    ax1.set_yticks(range(1, result.formation.n + 1))
    ax1.set_ylabel("agent")
    ax1.set_xlabel("t (s)")
    counts = result.metrics["events_per_agent"]
    ax1.set_title(f"event instants ({sum(counts)} events: {counts})", fontsize=9)
    _plot_errors_on(ax2, result)
    ax2.set_title("distance errors", fontsize=9)
    fig.suptitle(title or f"{result.trigger.name} trigger", fontsize=10)
    return save(fig, path, dpi=DPI, bbox_inches="tight")


def plot_velocities(result, path, title: str = "") -> Path:
    """Velocity consensus of a double-integrator run: ``|v_i - mean v|`` (log) and ``|v_i|`` over time,
    with the drift of the mean velocity ``|mean v(t) - mean v(0)|``."""
    t = _dense_times(result)
    v = result.velocities_at(t)  # (T, n, d)
    vbar = v.mean(axis=1)
    fig = figure(figsize=(11, 4))
    ax1, ax2 = fig.subplots(1, 2)
    for i in range(result.formation.n):
        ax1.semilogy(t, np.linalg.norm(v[:, i] - vbar, axis=-1) + 1e-300, color=f"C{i}", lw=1, label=f"agent {i + 1}")
        ax2.plot(t, np.linalg.norm(v[:, i], axis=-1), color=f"C{i}", lw=1, label=f"agent {i + 1}")
    ax1.set_ylabel("‖v_i − v̄‖")
    ax1.set_title("velocity consensus: spread about the mean velocity", fontsize=9)
    ax2.plot(t, np.linalg.norm(vbar - vbar[0], axis=-1), color="k", ls="--", lw=1.2, label="‖v̄(t) − v̄(0)‖")
    ax2.plot(t, np.linalg.norm(vbar, axis=-1), color="k", lw=1.6, label="‖v̄(t)‖")
    ax2.set_ylabel("speed")
    ax2.set_title("speeds, mean velocity and its drift", fontsize=9)
    for ax in (ax1, ax2):
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(title or f"{result.trigger.name} trigger: velocities", fontsize=10)
    return save(fig, path, dpi=DPI, bbox_inches="tight")


def _tick(x) -> str:
    return x if isinstance(x, str) else f"{x:g}"


def plot_grid_heatmaps(
    panels: list, row_values, col_values, path, row_label: str, col_label: str, title: str = ""
) -> Path:
    """Heatmaps over a (rows x columns) parameter grid, one panel per entry of ``panels``.

    ``row_values`` / ``col_values`` are numbers or strings (the tick labels).
    Each panel is a dict with ``values`` ``(R, C)`` (NaN: no value, drawn grey), ``labels`` ``(R, C)``
    strings written in the cells, ``title`` and optional ``log`` (log colour scale) and ``cbar`` label.
    """
    require_matplotlib()
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.ticker import FormatStrFormatter, NullFormatter

    cols = min(len(panels), 2)
    rows = -(-len(panels) // cols)
    fig = figure(figsize=(6.2 * cols, 4.4 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, panel in zip(axes, panels):
        values = np.asarray(panel["values"], dtype=np.float64)
        finite = values[np.isfinite(values)]
        if panel.get("log") and finite.size and finite.min() > 0:
            norm = LogNorm(finite.min(), max(finite.max(), finite.min() * 1.01))
        else:
            norm = Normalize(*(finite.min(), finite.max()) if finite.size else (0, 1))
        ax.set_facecolor("0.8")
        im = ax.imshow(np.ma.masked_invalid(values), origin="lower", aspect="auto", cmap="viridis", norm=norm)
        for (r, c), text in np.ndenumerate(np.asarray(panel["labels"], dtype=object)):
            ax.text(
                c,
                r,
                text,
                ha="center",
                va="center",
                fontsize=7,
                color="k" if not np.isfinite(values[r, c]) or norm(values[r, c]) > 0.5 else "w",
            )
        ax.set_xticks(range(len(col_values)), [_tick(x) for x in col_values])
        ax.set_yticks(range(len(row_values)), [_tick(x) for x in row_values])
        ax.set_xlabel(col_label)
        ax.set_ylabel(row_label)
        ax.set_title(panel["title"], fontsize=9)
        cbar = fig.colorbar(im, ax=ax, label=panel.get("cbar", ""))
        cbar.ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        cbar.ax.yaxis.set_minor_formatter(NullFormatter())
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, path, dpi=DPI, bbox_inches="tight")
