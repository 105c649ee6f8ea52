"""Drawing a formation with matplotlib (imported lazily, only when rendering).

The :class:`FormationRenderer` keeps a short trail of past positions and draws
agents, edges, the target shape (rigidly aligned onto the agents) and the
trails, in 2-D or 3-D, to an ``(H, W, 3)`` uint8 array or a window.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .core import Formation, align_shape

__all__ = ["FormationRenderer"]

#: Number of past frames kept for the trails.
TRAIL_LENGTH = 60
#: Figure size in inches and resolution (so frames are 480 x 480 pixels).
FIGSIZE, DPI = (4.8, 4.8), 100


class FormationRenderer:
    def __init__(self, formation: Formation, mode: str):
        self.formation = formation
        self.mode = mode
        self.trail: deque[np.ndarray] = deque(maxlen=TRAIL_LENGTH)
        self._fig = None

    def __getstate__(self) -> dict:
        # A copy (pickle, deepcopy) keeps the trail but not the matplotlib
        # figure: a figure does not survive a copy with its canvas (an Agg
        # canvas comes back as a bare FigureCanvasBase, a window not at all),
        # so the copy draws a new one on its first render.
        state = self.__dict__.copy()
        state["_fig"] = None
        return state

    def reset(self) -> None:
        self.trail.clear()

    def record(self, positions: np.ndarray) -> None:
        self.trail.append(np.array(positions, dtype=float))

    def _figure(self):
        if self._fig is None:
            _require_matplotlib()
            if self.mode == "human":
                import matplotlib.pyplot as plt

                plt.ion()
                self._fig = plt.figure(figsize=FIGSIZE, dpi=DPI)
            else:
                from matplotlib.backends.backend_agg import FigureCanvasAgg
                from matplotlib.figure import Figure

                self._fig = Figure(figsize=FIGSIZE, dpi=DPI)
                FigureCanvasAgg(self._fig)
        return self._fig

    def draw(self, positions: np.ndarray, fired: np.ndarray | None = None, title: str = ""):
        """Draw one frame; returns the RGB array in ``rgb_array`` mode, else None."""
        f = self.formation
        p = np.asarray(positions, dtype=float)
        fig = self._figure()
        fig.clf()
        three_d = f.dim == 3
        ax = fig.add_subplot(projection="3d") if three_d else fig.add_subplot()
        colours = [f"C{i % 10}" for i in range(f.n)]
        if f.target_positions is not None and np.all(np.isfinite(p)):
            target = align_shape(f.target_positions, p)
            for i, j in f.edges:
                ax.plot(*target[[i, j]].T, color="0.6", ls="--", lw=1)
        trail = np.asarray(self.trail) if self.trail else p[None]
        for i in range(f.n):
            ax.plot(*trail[:, i].T, color=colours[i], lw=1, alpha=0.5)
        for i, j in f.edges:
            ax.plot(*p[[i, j]].T, color="k", lw=1.5)
        sizes = np.full(f.n, 40.0)
        if fired is not None:
            sizes = np.where(np.asarray(fired, bool), 120.0, 40.0)
        ax.scatter(*p.T, c=colours, s=sizes, edgecolors="k", zorder=3, depthshade=False) if three_d else ax.scatter(
            *p.T, c=colours, s=sizes, edgecolors="k", zorder=3
        )
        pts = np.vstack([trail.reshape(-1, f.dim), p])
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        centre = pts.mean(axis=0) if len(pts) else np.zeros(f.dim)
        half = 0.6 * max(float(np.ptp(pts, axis=0).max()) if len(pts) else 1.0, 2 * f.scale)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        if three_d:
            ax.set_zlim(centre[2] - half, centre[2] + half)
            ax.set_box_aspect((1, 1, 1))
        else:
            ax.set_aspect("equal")
        ax.set_title(title or f.name, fontsize=9)
        fig.tight_layout()
        if self.mode == "human":
            import matplotlib.pyplot as plt

            fig.canvas.draw_idle()
            plt.pause(0.001)
            return None
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        if self._fig is not None and self.mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = None


def _require_matplotlib() -> None:
    """Rendering needs matplotlib, the ``plot`` extra; say so instead of a bare ``ModuleNotFoundError``."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise ImportError(
            'rendering needs matplotlib: pip install "formation-env[plot]" (or pip install matplotlib)'
        ) from None
