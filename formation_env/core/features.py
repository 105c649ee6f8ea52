"""Frame-invariant, scale-free features of one agent's own measurements.

A policy shared by every agent of every formation needs an input whose size
and meaning do not depend on the formation (its degree, dimension, size or
scale) or on the agent's frame. These are built from what agent i measures
alone: the neighbour offsets ``p_j - p_i`` and their squared-distance errors,
the desired distances, its held input ``u_i`` and the time since its last
event. With ``g_i`` the local gradient, ``delta_i = -u_i - g_i`` the
staleness (docs/model.md) and ``s_i^2 = mean_j d_ij^2``:

| # | name | value | range |
|---|---|---|---|
| 0 | ``descent_cosine`` | ``cos(u_i, -g_i)``: is the held input still a descent direction? | [-1, 1] |
| 1 | ``log_staleness_ratio`` | ``log10(|delta_i| / |g_i|)`` (the paper's rules threshold this) | [-4, 2] |
| 2 | ``log_input_ratio`` | ``log10(|u_i| / |g_i|)`` | [-4, 2] |
| 3 | ``staleness_cosine`` | ``cos(delta_i, g_i)`` (0 while ``|delta_i| < 1e-4 |g_i|``) | [-1, 1] |
| 4 | ``scaled_time_since_event`` | ``(t - t_h^i) s_i^2`` (time in the dynamics' own unit) | [0, 10] |
| 5 | ``log_local_error`` | ``log10`` of the RMS of ``e_ij / d_ij^2`` over i's edges | [-2, 1] |

Every value is a ratio of like quantities, so rotating, reflecting or
translating the world (or the agent's frame) leaves it unchanged, and so does
scaling every length by ``s`` together with time by ``1/s^2`` (the law
``p' = -g`` is homogeneous of degree 3 in length). The clip ranges keep
every feature finite (also at ``g_i = 0``). The lower clip of the local
error, ``1e-2``, sits above the default convergence tolerance on purpose:
below it a policy sees only scale-free ratios, so the linearised dynamics
look the same at every error level and a policy that converges from there
keeps converging after the tolerance is met.

For the double integrator (:mod:`formation_env.core.dynamics`) ``g_i`` is
replaced everywhere by the law's ``G_i = g_i + k_v nu_i`` (what an event sets
``-u_i`` to), so the same six features describe the same decision; its law is
invariant under lengths times ``s`` and time times ``1/s`` (not ``1/s^2``), so
feature 4 is then ``(t - t_h^i) s_i``.
"""

from __future__ import annotations

import numpy as np

from .geometry import gradient_from_errors

__all__ = [
    "INVARIANT_FEATURES",
    "FEATURE_RANGES",
    "FEATURE_LOW",
    "FEATURE_HIGH",
    "invariant_features",
    "feature_columns",
]

#: Name and clip range of each feature, in order.
FEATURE_RANGES = {
    "descent_cosine": (-1.0, 1.0),
    "log_staleness_ratio": (-4.0, 2.0),
    "log_input_ratio": (-4.0, 2.0),
    "staleness_cosine": (-1.0, 1.0),
    "scaled_time_since_event": (0.0, 10.0),
    "log_local_error": (-2.0, 1.0),
}
INVARIANT_FEATURES = tuple(FEATURE_RANGES)
#: ``(6,)`` lower and upper clip bounds, in the order of :data:`INVARIANT_FEATURES`.
FEATURE_LOW = np.array([lo for lo, _ in FEATURE_RANGES.values()])
FEATURE_HIGH = np.array([hi for _, hi in FEATURE_RANGES.values()])


def _cosine(x: np.ndarray, y: np.ndarray, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    den = xn * yn
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.einsum("...d,...d->...", x, y) / den
    return np.where(den > 0, c, 0.0)


def _log_ratio(num: np.ndarray, den: np.ndarray, low: float, high: float) -> np.ndarray:
    """``log10(num / den)`` clipped to ``[low, high]``; ``0/0`` gives ``low``, ``x/0`` and NaN give ``high``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.log10(num) - np.log10(den)
    r = np.where(den > 0, r, np.where(num > 0, high, low))
    r = np.where(num > 0, r, low)
    return np.where(np.isnan(num) | np.isnan(den), high, r)  # a NaN is never "small"


def invariant_features(offsets, errors, mask, desired, held, time_since_event, law_gradient=None) -> np.ndarray:
    """The features above, batched over leading axes.

    Args:
        offsets: ``(..., D, d)`` neighbour offsets ``p_j - p_i`` (agent's frame; length).
        errors: ``(..., D)`` squared-distance errors ``|p_j - p_i|^2 - d_ij^2`` (length^2).
        mask: ``(..., D)`` 1 for a real neighbour, 0 for padding.
        desired: ``(..., D)`` desired distances ``d_ij`` (length; anything on padding).
        held: ``(..., d)`` held input ``u_i`` in the same frame (length/s).
        time_since_event: ``(...)`` seconds since the agent's last event.
        law_gradient: ``(..., d)`` the law's ``G_i`` to use in place of ``g_i`` (the
            double integrator's ``g_i + k_v nu_i``, :mod:`formation_env.core.dynamics`);
            None: ``g_i`` from the offsets and errors (the single integrator). With it,
            the time since the event is scaled by ``s_i`` (the double integrator's time
            unit is ``1 / s_i``), not ``s_i^2``.

    Returns:
        ``(..., 6)`` float64, every entry finite and within its clip range.
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    errors = np.asarray(errors, dtype=np.float64)
    mask = np.asarray(mask, dtype=np.float64)
    desired = np.asarray(desired, dtype=np.float64)
    held = np.asarray(held, dtype=np.float64)
    since = np.asarray(time_since_event, dtype=np.float64)

    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):  # non-finite input: clipped below
        g = (
            gradient_from_errors(offsets, errors, mask)
            if law_gradient is None
            else np.asarray(law_gradient, dtype=np.float64)
        )
        delta = -held - g
        gn = np.sqrt(np.einsum("...d,...d->...", g, g))
        un = np.sqrt(np.einsum("...d,...d->...", held, held))
        dn = np.sqrt(np.einsum("...d,...d->...", delta, delta))

        degree = np.maximum(mask.sum(axis=-1), 1.0)
        d2 = np.where(mask > 0, desired * desired, 1.0)  # padding: any positive value, masked below
        scale_sq = (mask * d2).sum(axis=-1) / degree
        rel = mask * errors / d2
        local_error = np.sqrt((rel * rel).sum(axis=-1) / degree)

        out = np.stack(
            [
                _cosine(held, -g, un, gn),
                _log_ratio(dn, gn, *FEATURE_RANGES["log_staleness_ratio"]),
                _log_ratio(un, gn, *FEATURE_RANGES["log_input_ratio"]),
                # (a staleness below the ratio's clip is float32 roundoff: its direction means nothing)
                np.where(dn > 10.0 ** FEATURE_RANGES["log_staleness_ratio"][0] * gn, _cosine(delta, g, dn, gn), 0.0),
                since * (scale_sq if law_gradient is None else np.sqrt(scale_sq)),
                _log_ratio(local_error, np.ones_like(local_error), *FEATURE_RANGES["log_local_error"]),
            ],
            axis=-1,
        )
    out = np.nan_to_num(out, nan=0.0)  # (only cosines and time can still be NaN: no direction, no time)
    return np.clip(out, FEATURE_LOW, FEATURE_HIGH)


def feature_columns(features) -> list[int]:
    """Columns of the invariant observation for ``features`` (one name, or distinct names of
    :data:`INVARIANT_FEATURES`, in the order given); a ``ValueError`` naming them otherwise."""
    names = (features,) if isinstance(features, str) else tuple(features)
    if not names or len(set(names)) != len(names) or any(f not in INVARIANT_FEATURES for f in names):
        raise ValueError(f"features must be distinct names from {list(INVARIANT_FEATURES)}, got {list(names)}")
    return [INVARIANT_FEATURES.index(f) for f in names]
