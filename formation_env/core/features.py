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

Optional features (:data:`OPTIONAL_FEATURES`): a run may list any of these after or instead of the six
(``features=(...)`` of an ``observation="invariant"`` env, ``formation-env train --features``). Each is
computed from the agent's own (noisy) row and the env's known constants (the sensing noise's std ``sigma``,
the actuation delay ``k`` in steps), never from the true state; each is defined for every env, with the
neutral value given where its condition is off:

| name | value | range | neutral value |
|---|---|---|---|
| ``log_staleness_over_floor`` | ``log10(|delta_i|^2 / f_i)`` | [-3, 3] | 3 without noise |
| ``log_error_over_floor`` | ``log10(r_i / r0_i)`` | [-1, 4] | 4 without noise |
| ``applied_descent_cosine`` | ``cos(a_i, -g_i)`` | [-1, 1] | ``descent_cosine`` without delay |
| ``in_flight_fraction`` | ``in_flight / k`` | [0, 1] | 0 without delay |
| ``last_trigger_ok`` | the raw row's ``trigger_ok`` | {0, 1} | 1 without dropout |

with ``f_i = 8 sigma^2 sum_j d_ij^4`` the noise floor of ``|delta_i|^2`` at the target (core
``noise_floor``), ``r_i`` the local error of feature 5 unclipped and ``r0_i = 2 sigma sqrt(mean_j d_ij^-2)``
the one noise alone gives at the target, ``a_i`` the input the plant applies in the coming step (the raw
row's ``applied_input``; ``u_i`` without delay), ``in_flight`` the raw row's count of coming steps before the
agent's latest command takes effect (so the fraction is the share of the delay it still waits), and
``trigger_ok`` 1 if the agent's last trigger went through.

``log_staleness_over_floor`` says "this staleness is (or is not) only noise": at the target ``|delta_i|^2``
has mean ``f_i`` (two independent noisy measurements of ``g_i``), so values near 0 are the floor and the
deadband rule fires from about ``log10(DEADBAND_KAPPA) = 1``. ``log_error_over_floor`` says "the measured
error is (or is not) what noise alone would show": at the target each measured ``e_ij / d_ij^2`` is, to first
order, ``2 r_j . n_j / d_ij^2`` of std ``2 sigma / d_ij``, so the RMS over i's edges is about ``r0_i``; values
near 0 mean "converged as far as this sensor can tell". A ratio to the floor is chosen over the local error
with a lower clip because it is the same statement at every noise level (a policy trained at one ``sigma``
reads it the same at another), and it stays scale-free: under lengths times ``s``, time times ``1 / s^2`` and
``sigma`` times ``s``, ``|delta_i|^2`` and ``f_i`` both scale by ``s^6`` and ``r_i``, ``r0_i`` not at all.
The first-order floors are exact up to terms of relative order ``sigma^2 / d^2`` (docs/noise.md).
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
    "OPTIONAL_FEATURE_RANGES",
    "OPTIONAL_FEATURES",
    "FEATURE_NAMES",
    "DELAY_FEATURES",
    "check_features",
    "feature_bounds",
    "features_of",
    "staleness_floor",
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
#: Name and clip range of each optional feature (see the module docstring).
OPTIONAL_FEATURE_RANGES = {
    "log_staleness_over_floor": (-3.0, 3.0),
    "log_error_over_floor": (-1.0, 4.0),
    "applied_descent_cosine": (-1.0, 1.0),
    "in_flight_fraction": (0.0, 1.0),
    "last_trigger_ok": (0.0, 1.0),
}
OPTIONAL_FEATURES = tuple(OPTIONAL_FEATURE_RANGES)
#: Every feature a run may read: the six, then the optional ones.
FEATURE_NAMES = INVARIANT_FEATURES + OPTIONAL_FEATURES
#: The features that describe an actuation delay: a policy reading them acts only where there is one.
DELAY_FEATURES = ("applied_descent_cosine", "in_flight_fraction")
_ALL_RANGES = {**FEATURE_RANGES, **OPTIONAL_FEATURE_RANGES}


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
        local_error = _local_error(errors, mask, d2, degree)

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


def _local_error(errors, mask, d2, degree):
    """``(...)`` the RMS of ``e_ij / d_ij^2`` over the agent's edges (feature 5 before its clip)."""
    rel = mask * errors / d2
    return np.sqrt((rel * rel).sum(axis=-1) / degree)


def staleness_floor(desired, mask, std: float) -> np.ndarray:
    """``(...)``: the mean of ``|delta_i|^2`` at the target under sensing noise of std ``std`` per coordinate,
    ``8 std^2 sum_j d_ij^4``, from rows of desired distances ``desired`` ``(..., D)`` and slot mask ``mask``
    ``(..., D)`` (the derivation: :func:`formation_env.core.events.noise_floor`, which calls this)."""
    desired = np.asarray(desired, dtype=np.float64)
    d2 = np.where(np.asarray(mask) > 0, desired * desired, 0.0)
    return 8.0 * std * std * (d2 * d2).sum(axis=-1)


def check_features(features) -> tuple[str, ...]:
    """``features`` (one name, or distinct names of :data:`FEATURE_NAMES`) as a tuple; a ``ValueError`` naming
    the unknown or repeated ones (and the known names) otherwise, a ``TypeError`` for a non-string."""
    names = (features,) if isinstance(features, str) else features
    try:
        names = tuple(names)
    except TypeError:
        raise TypeError(f"features must be a feature name or a sequence of them, got {features!r}") from None
    odd = [f for f in names if not isinstance(f, str)]
    if odd:
        raise TypeError(f"features must be names (strings) from {list(FEATURE_NAMES)}, got {odd[0]!r}")
    unknown = [f for f in names if f not in _ALL_RANGES]
    repeated = sorted({f for f in names if names.count(f) > 1})
    if not names or unknown or repeated:
        why = f"unknown {unknown}" if unknown else f"repeated {repeated}" if repeated else "none given"
        raise ValueError(f"features must be distinct names from {list(FEATURE_NAMES)} ({why}), got {list(names)}")
    return names


def feature_bounds(features) -> tuple[np.ndarray, np.ndarray]:
    """``(k,)`` lower and ``(k,)`` upper clip bounds of ``features`` (checked by :func:`check_features`)."""
    names = check_features(features)
    return np.array([_ALL_RANGES[f][0] for f in names]), np.array([_ALL_RANGES[f][1] for f in names])


def features_of(
    features,
    offsets,
    errors,
    mask,
    desired,
    held,
    time_since_event,
    law_gradient=None,
    *,
    noise_std: float = 0.0,
    applied=None,
    in_flight=None,
    delay: int = 0,
    trigger_ok=None,
) -> np.ndarray:
    """The named features (the six of :func:`invariant_features` and any optional ones), in the order given.

    Args:
        features: distinct names of :data:`FEATURE_NAMES` (:func:`check_features`).
        offsets: ``(..., D, d)``, as :func:`invariant_features`.
        errors: ``(..., D)``, as :func:`invariant_features`.
        mask: ``(..., D)``, as :func:`invariant_features`.
        desired: ``(..., D)``, as :func:`invariant_features`.
        held: ``(..., d)``, as :func:`invariant_features`.
        time_since_event: ``(...)``, as :func:`invariant_features`.
        law_gradient: ``(..., d)``, as :func:`invariant_features`.
        noise_std: the sensing noise's std per coordinate (length; the env's ``sensing_noise``), 0 without.
        applied: ``(..., d)`` the input the plant applies next step, agent's frame (the raw row's
            ``applied_input``); None without delay (then ``held`` is what the plant applies).
        in_flight: ``(...)`` steps until the agent's latest command takes effect (the raw row's ``in_flight``);
            None without delay.
        delay: the actuation delay in steps (the env's ``actuation_delay``), 0 without.
        trigger_ok: ``(...)`` 1 if the agent's last trigger went through (the raw ``trigger_ok``); None without
            dropout.

    Returns:
        ``(..., len(features))`` float64, every entry finite and within its clip range.
    """
    names = check_features(features)
    if delay and (applied is None or in_flight is None):
        raise ValueError(f"a delay of {delay} steps needs the applied input and in_flight (the raw row's parts)")
    mask64 = np.asarray(mask, dtype=np.float64)
    lead = mask64.shape[:-1]
    six = None
    g = None  # (the gradient, computed once for every optional feature that needs it)
    out = []
    for name in names:
        if name in FEATURE_RANGES:
            if six is None:
                six = invariant_features(
                    offsets, errors, mask, desired, held, time_since_event, law_gradient=law_gradient
                )
            out.append(six[..., INVARIANT_FEATURES.index(name)])
        elif name == "last_trigger_ok":
            ok = np.ones(lead) if trigger_ok is None else np.asarray(trigger_ok, dtype=np.float64)
            out.append(np.broadcast_to(np.where(ok > 0.5, 1.0, 0.0), lead))
        elif name == "in_flight_fraction":
            frac = np.zeros(lead) if not delay else np.asarray(in_flight, dtype=np.float64) / float(delay)
            out.append(np.broadcast_to(np.nan_to_num(frac, nan=0.0), lead))
        else:
            if g is None:
                with np.errstate(invalid="ignore", over="ignore"):  # non-finite input: clipped below
                    g = (
                        gradient_from_errors(np.asarray(offsets, dtype=np.float64), errors, mask64)
                        if law_gradient is None
                        else np.asarray(law_gradient, dtype=np.float64)
                    )
            out.append(
                _noise_and_delay_feature(name, g, errors, mask64, desired, held, noise_std, applied if delay else None)
            )
    f = np.stack(out, axis=-1)
    low, high = feature_bounds(names)
    return np.clip(f, low, high)


def _noise_and_delay_feature(name, g, errors, mask, desired, held, noise_std, applied):
    """``(...)`` one of log_staleness_over_floor, log_error_over_floor, applied_descent_cosine (unclipped), from
    the agent's gradient ``g`` ``(..., d)`` (the law's ``G_i`` for the double integrator)."""
    errors = np.asarray(errors, dtype=np.float64)
    desired = np.asarray(desired, dtype=np.float64)
    held = np.asarray(held, dtype=np.float64)
    low, high = _ALL_RANGES[name]
    sigma = float(noise_std)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):  # non-finite input: clipped by the caller
        if name == "applied_descent_cosine":
            a = held if applied is None else np.asarray(applied, dtype=np.float64)
            an = np.sqrt(np.einsum("...d,...d->...", a, a))
            gn = np.sqrt(np.einsum("...d,...d->...", g, g))
            return np.nan_to_num(_cosine(a, -g, an, gn), nan=0.0)
        if not sigma:
            return np.full(mask.shape[:-1], high)
        if name == "log_staleness_over_floor":
            delta = -held - g
            dn2 = np.einsum("...d,...d->...", delta, delta)
            return _log_ratio(dn2, staleness_floor(desired, mask, sigma), low, high)
        # log_error_over_floor
        d2 = np.where(mask > 0, desired * desired, 1.0)  # padding: any positive value, masked below
        degree = np.maximum(mask.sum(axis=-1), 1.0)
        floor = 2.0 * sigma * np.sqrt((mask / d2).sum(axis=-1) / degree)
        return _log_ratio(_local_error(errors, mask, d2, degree), floor, low, high)


def feature_columns(features) -> list[int]:
    """Columns of the invariant observation for ``features`` (one name, or distinct names of
    :data:`INVARIANT_FEATURES`, in the order given); a ``ValueError`` naming them otherwise."""
    names = (features,) if isinstance(features, str) else tuple(features)
    if not names or len(set(names)) != len(names) or any(f not in INVARIANT_FEATURES for f in names):
        raise ValueError(f"features must be distinct names from {list(INVARIANT_FEATURES)}, got {list(names)}")
    return [INVARIANT_FEATURES.index(f) for f in names]
