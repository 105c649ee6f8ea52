"""The exact event-driven simulator of the double integrator: no time grid either.

``p_i'' = u_i``, and an event of agent i sets its held input to ``u_i := -G_i``
with ``G_i = g_i + k_v nu_i`` (:mod:`formation_env.core.dynamics`: absolute
damping ``nu_i = v_i``, relative damping ``nu_i = sum_j (v_i - v_j)``). Between
events every input is constant, so with ``s`` the time since the segment began

    v(s) = v + u s,    p(s) = p + v s + u s^2 / 2,

``z_k`` is quadratic in ``s``, ``e_k`` quartic (carried exactly from segment to
segment through its polynomial, as :mod:`.simulator` carries the quadratic),
``g_i`` of degree 6, ``nu_i`` linear, ``G_i`` of degree 6, and every event
function ``f_i = |delta_i|^2 - c |G_i|^2 - b exp(-theta t)`` with the staleness
``delta_i = -u_i - G_i`` is a degree-12 polynomial plus the decay term. The next
event is found by the single integrator's search (:class:`.simulator._EventSearch`
at degree 12: break points at the real parts of the roots of ``F' + theta F``,
a bracket, safeguarded Newton), on windows of the double integrator's own time
scale ``1 / sqrt(time_unit)`` (:func:`.dynamics.double_time_scale`).

The rules are the single integrator's :class:`~formation_env.core.events.EventRule`
objects, applied to ``(delta, G)`` in place of ``(delta, g)``: the paper's
distributed rule transferred to the held input of the damped law. No proof of
the paper (nor of the continuous-time laws' sources) covers that transfer:
``docs/double_integrator.md`` measures where it converges.

Unlike the single integrator's, this simulator does not rescale errors far
below float64's range: once ``max_k |e_k| / d_k^2`` falls below
``2^-RESCALE_EXPONENT`` it stops with ``status="underflow"`` and says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dynamics import (
    DAMPING_MODES,
    DEFAULT_DAMPING,
    default_damping,
    damping_gain,
    damping_velocity_edges,
    double_time_scale,
    integrate,
    law_gradient,
)
from .events import EventRule, PeriodicRule, check_real
from .formation import check_positions
from .geometry import distance_errors, edge_vectors, gradient_from_edge_errors, normalized_errors
from .simulator import (
    _RESCALE_BELOW,
    DEFAULT_MAX_EVENTS,
    RESCALE_EXPONENT,
    WINDOW_UNITS,
    ZENO_FLOOR_UNITS,
    SimulationResult,
    ZenoError,
    _check_arguments,
    _EventSearch,
    _horner,
    _roundoff_floor,
    at_threshold,
    conv_matrix,
    root_real_parts,
    zeno_message,
)

__all__ = ["simulate_double", "DoubleSimulationResult", "DOUBLE_DEGREE", "error_coefficients",
           "segment_polynomials_double"]

#: Degree of the double integrator's event polynomials: G is of degree 6 in s (z quadratic, e quartic).
DOUBLE_DEGREE = 12
#: The longest search window, in the double integrator's time units (2^32 of 1 / sqrt(time_unit)):
#: F has degree 12 and its j-th coefficient scales as |G|^2 / tau^j, so on it |F(s)| stays below
#: |G|^2 2^384 (the single integrator's bound, reached there with degree 6 on 2^64 of its units).
MAX_WINDOW_UNITS = 2.0**32
#: Errors, positions and coefficients of z(s) = z0 + wv s + (wu / 2) s^2 and e(s) (quartic).
_CONV33 = conv_matrix(3, 3)
_CONV35 = conv_matrix(3, 5)
_CONV77 = conv_matrix(7, 7)


@dataclass
class DoubleSimulationResult(SimulationResult):
    """What :func:`simulate_double` returns: a :class:`SimulationResult` with velocities.

    Attributes (beyond :class:`SimulationResult`'s; ``inputs`` are the held
    accelerations ``u``):
        velocities: ``(K, n, d)`` velocities at the event instants.
        final_velocities: ``(n, d)`` at the end.
        damping, damping_mode, k_v: the law's parameters (``k_v`` in 1/s).
        status: also ``"underflow"`` (see :func:`simulate_double`).
    """

    velocities: np.ndarray = None
    final_velocities: np.ndarray = None
    damping: float = DEFAULT_DAMPING
    damping_mode: str = "absolute"
    k_v: float = 0.0
    dynamics = "double"

    def _segments(self, t):
        t = np.asarray(t, dtype=np.float64)
        if np.any(t < 0) or np.any(t > self.end_time * (1 + 1e-12)):
            raise ValueError(f"times must lie in [0, {self.end_time}], got {t.min()}..{t.max()}")
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 1)
        return k, t - self.times[k]

    def positions_at(self, t) -> np.ndarray:
        """Exact dense output: ``(..., n, d)`` positions ``p + v s + u s^2 / 2`` at times ``t``."""
        k, s = self._segments(t)
        return integrate(self.positions[k], self.velocities[k], self.inputs[k], s[..., None, None])[0]

    def velocities_at(self, t) -> np.ndarray:
        """Exact dense output: ``(..., n, d)`` velocities ``v + u s`` at times ``t``."""
        k, s = self._segments(t)
        return self.velocities[k] + self.inputs[k] * s[..., None, None]

    def errors_at(self, t) -> np.ndarray:
        """``(..., m)`` squared-distance errors at times ``t``, exactly, from each segment's carried
        errors and its quartic (:func:`error_coefficients`)."""
        k, s = self._segments(t)
        g = self.formation.graph
        coef = error_coefficients(edge_vectors(self.positions[k], g), edge_vectors(self.velocities[k], g),
                                  edge_vectors(self.inputs[k], g), self.errors[k])
        out = np.zeros(coef.shape[:-1])
        for j in range(coef.shape[-1] - 1, -1, -1):
            out = out * s[..., None] + coef[..., j]
        return out

    @property
    def metrics(self) -> dict:
        """:class:`SimulationResult`'s metrics plus the velocities': ``mean_velocity_drift``
        ``|mean v(end) - mean v(0)|``, ``final_velocity_spread`` ``max_i |v_i - mean v|`` and
        ``final_speed`` ``max_i |v_i|`` at the end."""
        if self._metrics is None:
            m = SimulationResult.metrics.fget(self)
            vbar = self.final_velocities.mean(0)
            m["mean_velocity_drift"] = float(np.linalg.norm(vbar - self.velocities[0].mean(0)))
            m["final_velocity_spread"] = float(np.linalg.norm(self.final_velocities - vbar, axis=-1).max())
            m["final_speed"] = float(np.linalg.norm(self.final_velocities, axis=-1).max())
        return self._metrics


def error_coefficients(z0: np.ndarray, wv: np.ndarray, wu: np.ndarray, e0: np.ndarray) -> np.ndarray:
    """``(..., m, 5)`` ascending coefficients of ``e_k(s)`` on a segment.

    ``z_k(s) = z0 + wv s + (wu / 2) s^2`` (edge vectors of the positions,
    velocities and held inputs, each ``(..., m, d)``), so
    ``e_k(s) = |z_k(s)|^2 - d_k^2`` with the constant term the carried ``e0``
    ``(..., m)`` rather than ``|z0|^2 - d^2`` (which would be roundoff near the
    target).
    """
    zc = np.stack([z0, wv, 0.5 * wu], axis=-1)  # (..., m, d, 3)
    sq = np.einsum("...di,...dj->...ij", zc, zc)
    coef = sq.reshape(*sq.shape[:-2], 9) @ _CONV33
    coef[..., 0] = e0
    return coef


def segment_polynomials_double(z0, wv, e_coef, v, held, graph, mode: str, k_v: float, fresh=None):
    """Coefficients (ascending in s) of ``|delta_i|^2`` and ``|G_i|^2``: two ``(n, 13)``.

    ``z0``, ``wv``: ``(m, d)`` edge vectors of positions and velocities;
    ``e_coef``: ``(m, 5)`` from :func:`error_coefficients`; ``v``, ``held``:
    ``(n, d)`` velocities and held inputs. ``g_i(s) = sum_k H_ki z_k(s) e_k(s)``
    (degree 6), ``nu_i(s) = nu_i(v) + nu_i(u) s`` (``nu`` is linear in the
    velocities), ``G = g + k_v nu``, ``delta_i = -u_i - G_i``. Agents in
    ``fresh`` fired at ``s = 0``: their ``delta_i(0)`` is exactly zero.
    """
    wu = edge_vectors(held, graph)
    zc = np.stack([z0, wv, 0.5 * wu], axis=-1)  # (m, d, 3)
    m, d = z0.shape
    ze = np.einsum("kdi,kj->kdij", zc, e_coef).reshape(m, d, 15) @ _CONV35  # (m, d, 7)
    g = np.einsum("kn,kdc->ndc", graph.incidence, ze)  # (n, d, 7)
    n = g.shape[0]
    nu = np.zeros_like(g)
    nu[..., 0] = damping_velocity_edges(v, graph, mode)
    nu[..., 1] = damping_velocity_edges(held, graph, mode)
    G = law_gradient(g, nu, k_v)
    delta = -G
    delta[..., 0] -= held
    if fresh is not None:
        delta[fresh, :, 0] = 0.0
    dd = np.einsum("ndi,ndj->nij", delta, delta).reshape(n, 49) @ _CONV77
    GG = np.einsum("ndi,ndj->nij", G, G).reshape(n, 49) @ _CONV77
    return dd, GG


def _first_converged(e_coef: np.ndarray, tol_sq: np.ndarray, length: float, t0: float) -> float | None:
    """First ``s`` in ``[0, length]`` with every ``|e_k(s)| <= tol_k``, as ``t0 + s``; None if none.

    ``e_coef`` ``(m, K)`` ascending. The candidates are 0, ``length`` and
    every root of ``e_k(s) = +-tol_k`` (real parts of the companion
    eigenvalues, :func:`root_real_parts`: extra candidates are harmless,
    each is checked).
    """
    c0 = e_coef[:, 0]
    # Quick exit: an edge whose |e_k| stays above its tolerance on the whole segment
    # (|e_k(s) - e_k(0)| <= sum_j |c_j| length^j) rules the segment out.
    reach = np.abs(e_coef[:, 1:]) @ (length ** np.arange(1, e_coef.shape[1], dtype=np.float64))
    if np.any(np.abs(c0) - reach > tol_sq):
        return None
    shifted = np.concatenate([e_coef - np.eye(e_coef.shape[1])[0] * tol_sq[:, None],
                              e_coef + np.eye(e_coef.shape[1])[0] * tol_sq[:, None]])
    with np.errstate(all="ignore"):
        roots = root_real_parts(shifted, length) if length > 0 else np.zeros((1, 1))
    s = np.concatenate([[0.0, length], roots.ravel()])
    s = np.unique(s[np.isfinite(s) & (s >= 0) & (s <= length)])
    ek = _horner(e_coef, np.broadcast_to(s, (len(e_coef), len(s))))
    ok = np.all(np.abs(ek) <= tol_sq[:, None] * (1 + 1e-9), axis=0)
    return float(t0 + s[np.argmax(ok)]) if ok.any() else None


def simulate_double(
    formation,
    trigger="distributed",
    horizon: float = 3.0,
    p0=None,
    *,
    v0=None,
    damping: float | None = None,
    damping_mode: str | None = None,
    convergence_tol: float = 1e-3,
    min_inter_event_time: float | None = None,
    max_events: int = DEFAULT_MAX_EVENTS,
    on_zeno: str = "flag",
    divergence_bound: float = 1e3,
    **trigger_params,
) -> DoubleSimulationResult:
    """Simulate the event-triggered double integrator exactly on ``[0, horizon]``.

    ``formation_env.simulate(..., dynamics="double")`` calls this. The
    arguments are :func:`formation_env.core.simulate`'s, plus:

    Args:
        v0: ``(n, d)`` initial velocities; default zero (at rest).
        damping: dimensionless damping, ``>= 0``: ``k_v = damping *
            sqrt(time_unit)`` (default :func:`default_damping`: 2, relative 0.4; 0 is the
            undamped law, which conserves ``V + |v|^2 / 2`` under continuous
            updates and does not converge).
        damping_mode: ``"absolute"`` (default; ``nu_i = v_i``) or ``"relative"``
            (``nu_i = sum_j (v_i - v_j)``: velocity consensus).
        min_inter_event_time: as for the single integrator, but the default is
            ``ZENO_FLOOR_UNITS`` of the double integrator's time scale
            ``1 / sqrt(time_unit)`` (2e-9 s on the paper's scenario).

    The trigger's rule is applied to ``(delta, G)`` (see the module
    docstring); ``"periodic"`` updates every agent every ``period``. The at-rest
    start carries over: when the positions cannot tell the start from the
    target and ``nu(v0)`` is exactly zero (at rest for absolute damping; one
    common velocity for relative damping, a rigid translation) nothing
    changes shape and no agent fires after ``t = 0`` (``at_rest_from = 0``).
    Statuses: ``"ok"``, ``"zeno"``, ``"event_budget"``, ``"diverged"`` as for
    the single integrator, and ``"underflow"``: this simulator carries no
    power-of-two rescaling, so once ``max_k |e_k| / d_k^2 < 2^-400`` (far
    past any convergence tolerance) it stops there rather than lose accuracy
    as ``|G|^2`` nears float64's underflow.
    """
    f, rule, horizon, convergence_tol, min_inter_event_time, divergence_bound, max_events, p = _check_arguments(
        formation, trigger, horizon, p0, convergence_tol, min_inter_event_time, max_events, on_zeno,
        divergence_bound, trigger_params, lambda f: ZENO_FLOOR_UNITS * double_time_scale(f.time_unit))
    if damping_mode is None:
        damping_mode = "absolute"
    if not isinstance(damping_mode, str) or damping_mode not in DAMPING_MODES:
        raise ValueError(f"damping_mode must be one of {DAMPING_MODES}, got {damping_mode!r}")
    damping = (default_damping(damping_mode) if damping is None
               else check_real("damping", damping, low=0.0, inclusive=True))
    v = np.zeros((f.n, f.dim)) if v0 is None else check_positions(v0, f.n, f.dim, "v0")
    graph, n = f.graph, f.n
    d_sq = f.distances**2
    tol_sq = convergence_tol * d_sq
    k_v = damping_gain(f.time_unit, damping)

    e = distance_errors(p, graph, f.distances)
    at_rest = bool(np.all(np.abs(e) <= _roundoff_floor(p, graph, f.distances))
                   and not damping_velocity_edges(v, graph, damping_mode).any())
    if at_rest:
        e = np.zeros_like(e)

    def law(p, v, e):
        g = gradient_from_edge_errors(edge_vectors(p, graph), e, graph)
        return law_gradient(g, damping_velocity_edges(v, graph, damping_mode), k_v)

    held = -law(p, v, e)
    fresh = np.ones(n, bool)
    t = 0.0
    last = np.zeros(n)
    times, positions, velocities, inputs, fired, errors = [0.0], [p.copy()], [v.copy()], [held.copy()], \
        [np.ones(n, bool)], [e.copy()]
    n_events = n
    conv_time = 0.0 if np.all(np.abs(e) <= tol_sq) else None
    status, message = "ok", ""
    periods_done = 0
    search = _EventSearch(rule, n, DOUBLE_DEGREE) if isinstance(rule, EventRule) else None
    tau = double_time_scale(f.time_unit)
    first_window, max_window = WINDOW_UNITS * tau, MAX_WINDOW_UNITS * tau
    while t < horizon:
        worst_now = float(np.max(np.abs(e) / d_sq)) if len(e) else 0.0
        if 0.0 < worst_now < _RESCALE_BELOW:
            status, message = "underflow", (
                f"max |e_k|/d_k^2 = {worst_now:.3g} < 2^-{RESCALE_EXPONENT} at t = {t:.12g}: the double-integrator "
                f"simulator carries no rescaling, so it stops here rather than lose accuracy to underflow")
            break
        upper = horizon - t
        z0, wv = edge_vectors(p, graph), edge_vectors(v, graph)
        e_coef = error_coefficients(z0, wv, edge_vectors(held, graph), e)
        fire = None
        if isinstance(rule, PeriodicRule):
            s_star = rule.period * (periods_done + 1) - t
            if s_star <= upper:
                fire = np.ones(n, bool)
                periods_done += 1
        else:
            dd, GG = segment_polynomials_double(z0, wv, e_coef, v, held, graph, damping_mode, k_v, fresh)
            idle = ~dd.any(axis=1)  # staleness identically zero: an update would change nothing
            if rule.team:
                idle = np.array([idle.all()])
            s_star, fire = search.next_event(rule.combine(dd, GG, axis=-2), t, upper, first_window, max_window,
                                             0.0, idle)
            if fire is not None and rule.team:
                fire = np.ones(n, bool)
        quiet = fire is None and s_star < upper  # no event for max_window: split the segment there
        if fire is None and not quiet:
            s_star = upper
        if conv_time is None:
            conv_time = _first_converged(e_coef, tol_sq, s_star, t)
        e = _horner(e_coef, np.full((len(e), 1), s_star))[:, 0]
        p, v = integrate(p, v, held, s_star)
        worst = np.abs(normalized_errors(e, f.distances)).max()
        if not np.isfinite(worst) or worst > divergence_bound or not (np.all(np.isfinite(p))
                                                                     and np.all(np.isfinite(v))):
            t = t + s_star
            status, message = "diverged", (f"max |e_k|/d_k^2 = {worst:.3g} passed divergence_bound="
                                           f"{divergence_bound:g} by t = {t:.6g}")
            break
        if fire is None and not quiet:
            t = horizon
            break
        t = t + s_star
        if quiet:
            if n_events + 1 > max_events:
                status, message = "event_budget", (
                    f"event budget of max_events={max_events} spent: no agent fires within "
                    f"{MAX_WINDOW_UNITS:g} time units (t = {t:.12g} of horizon {horizon:g}); raise "
                    f"max_events to go on")
                break
            n_events += 1
            fresh = np.zeros(n, bool)
            continue
        G_now = law(p, v, e)
        if isinstance(rule, EventRule) and not rule.team:
            fire = fire | at_threshold(rule, held, G_now, t)
        message = zeno_message(fire, t - last, t, min_inter_event_time, held)
        if message:
            status = "zeno"
            break
        if n_events + int(fire.sum()) > max_events:
            i = int(np.argmax(fire))
            status, message = "event_budget", (f"event budget of max_events={max_events} spent: agent {i} at "
                                               f"t = {t:.12g} of horizon {horizon:g}; raise max_events to go on")
            break
        held = held.copy()
        held[fire] = -G_now[fire]
        fresh = fire
        last[fire] = t
        n_events += int(fire.sum())
        times.append(t)
        positions.append(p.copy())
        velocities.append(v.copy())
        inputs.append(held.copy())
        fired.append(fire.copy())
        errors.append(e.copy())

    if at_rest:
        message = ("the start is the target up to roundoff of the positions (every |e_k| within it) with "
                   "nu(v0) = 0: no change of shape, no event after t = 0")
    if status in ("zeno", "event_budget") and on_zeno == "raise":
        raise ZenoError(message)
    return DoubleSimulationResult(
        formation=f, trigger=rule, horizon=horizon, times=np.asarray(times), positions=np.asarray(positions),
        inputs=np.asarray(inputs), fired=np.asarray(fired), errors=np.asarray(errors), final_positions=p,
        final_errors=e, end_time=t, convergence_time=conv_time, convergence_tol=convergence_tol, status=status,
        message=message, at_rest_from=0.0 if at_rest else None, velocities=np.asarray(velocities),
        final_velocities=v, damping=damping, damping_mode=damping_mode, k_v=k_v,
    )
