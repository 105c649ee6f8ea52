"""How the reports write numbers: one module, so that every table reads the same.

A statistic (``{"mean", "ci95", "n"}``, as :func:`experiments.evaluation.stats.mean_ci` returns it) is written
``mean ± ci``, with ``(n=…)`` when the mean covers fewer than all episodes; a single value with a format spec.
What is undefined (no converged episode, a run that never converged) is written as a dash: ``-`` for a
statistic, ``–`` for a value in a table cell.
"""

from __future__ import annotations

__all__ = ["format_stat", "format_value"]


def format_stat(stat: dict | None, digits: int = 2, episodes: int | None = None, sig: bool = False) -> str:
    """``mean ± ci`` with ``digits`` decimals (significant digits with ``sig``), and ``(n=…)`` when the mean
    covers fewer than all ``episodes``; ``-`` when undefined."""
    if stat is None or stat["mean"] is None:
        return "-"

    def f(x: float) -> str:
        return f"{x:.{digits}g}" if sig else f"{x:.{digits}f}"

    out = f(stat["mean"]) + ("" if stat["ci95"] is None else f" ± {f(stat['ci95'])}")
    return out + (f" (n={stat['n']})" if episodes is not None and stat["n"] < episodes else "")


def format_value(x, spec: str) -> str:
    """``format(x, spec)``, or ``–`` for None."""
    return "–" if x is None else format(x, spec)
