"""The statistics of the evaluation: a mean with its t interval over episodes, and a bootstrap interval
(over training seeds; ``scipy.stats.bootstrap``, so scipy is needed only for that)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["mean_ci", "bootstrap_ci", "scipy_stats", "BOOTSTRAP_RESAMPLES"]

#: Bootstrap resamples of an across-seed interval.
BOOTSTRAP_RESAMPLES = 9999


#: Student's t 0.975 quantiles for 1..30 degrees of freedom (beyond, the normal-approximation series below).
_T975 = (
    12.7062,
    4.3027,
    3.1824,
    2.7764,
    2.5706,
    2.4469,
    2.3646,
    2.3060,
    2.2622,
    2.2281,
    2.2010,
    2.1788,
    2.1604,
    2.1448,
    2.1314,
    2.1199,
    2.1098,
    2.1009,
    2.0930,
    2.0860,
    2.0796,
    2.0739,
    2.0687,
    2.0639,
    2.0595,
    2.0555,
    2.0518,
    2.0484,
    2.0452,
    2.0423,
)


def _t975(df: int) -> float:
    """The 0.975 quantile of Student's t: tabulated to df = 30, then Cornish-Fisher (< 0.01% off there)."""
    if df <= 0:
        return math.nan
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959963984540054
    return (
        z
        + (z**3 + z) / (4 * df)
        + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
        + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3)
    )


def mean_ci(values) -> dict:
    """``{"mean", "ci95", "n"}`` of the finite values (``ci95``: half-width of a t interval; None if n < 2)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "ci95": None, "n": 0}
    half = _t975(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size) if v.size > 1 else None
    return {"mean": float(v.mean()), "ci95": None if half is None else float(half), "n": int(v.size)}


def scipy_stats():
    """``scipy.stats``, which only the across-seed statistics need (the ``train`` extra installs it)."""
    try:
        from scipy import stats
    except ImportError:
        raise ImportError(
            "evaluating a folder of training-seed runs needs scipy (its bootstrap intervals): "
            'pip install scipy, or the train extra: pip install -e ".[train]"'
        ) from None
    return stats


def bootstrap_ci(values, rng: np.random.Generator, resamples: int = BOOTSTRAP_RESAMPLES) -> list[float] | None:
    """``[low, high]``: the 95% percentile bootstrap interval of the mean of ``values`` (None below 2 values;
    ``[v, v]`` when they are all equal, where the bootstrap has nothing to resample)."""
    import inspect

    stats = scipy_stats()

    v = np.asarray(values, dtype=np.float64)
    if v.size < 2:
        return None
    if np.all(v == v[0]):
        return [float(v[0]), float(v[0])]
    # (scipy >= 1.15 takes rng=, older versions random_state=; both accept a Generator)
    key = "rng" if "rng" in inspect.signature(stats.bootstrap).parameters else "random_state"
    res = stats.bootstrap(
        (v,), np.mean, n_resamples=resamples, confidence_level=0.95, method="percentile", **{key: rng}
    )
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]
