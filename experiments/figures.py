"""The one way this project draws: a matplotlib ``Figure`` on its own Agg canvas (no pyplot, so no global
figure state and no display needed), saved as a PNG into a folder that is created if missing.

matplotlib is the ``plot`` extra (in ``test`` and ``all``): the library steps environments without it, and
every command that draws says which extra to install when it is missing.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["figure", "save", "require_matplotlib", "PLOT_EXTRA_HINT"]

#: What to install for figures.
PLOT_EXTRA_HINT = 'pip install "formation-env[plot]" (or pip install matplotlib)'


def require_matplotlib():
    """The ``matplotlib`` module, or an ``ImportError`` that says how to install it."""
    try:
        import matplotlib
    except ImportError:
        raise ImportError(f"drawing figures needs matplotlib: {PLOT_EXTRA_HINT}") from None
    return matplotlib


def figure(**kwargs):
    """A new ``matplotlib.figure.Figure(**kwargs)`` with an Agg canvas (``fig.subplots(...)`` adds axes)."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def save(fig, path, **kwargs) -> Path:
    """``fig.savefig(path, **kwargs)``, creating ``path``'s folder; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, **kwargs)
    return path
