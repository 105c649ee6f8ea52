"""The exact event-driven simulator of the double integrator: no time grid either.

``p_i'' = u_i``, and an event of agent i sets its held input to ``u_i := -G_i``
with ``G_i = g_i + k_v nu_i`` (:mod:`formation_env.core.dynamics`: absolute
damping ``nu_i = v_i``, relative damping ``nu_i = sum_j (v_i - v_j)``). Between
events every input is constant, so with ``s`` the time since the segment began

    v(s) = v + u s,    p(s) = p + v s + u s^2 / 2,

``z_k`` is quadratic in ``s``, ``e_k`` quartic (carried exactly from segment to
segment through its polynomial, as :mod:`.single` carries the quadratic),
``g_i`` of degree 6, ``nu_i`` linear, ``G_i`` of degree 6, and every event
function ``f_i = |delta_i|^2 - c |G_i|^2 - b exp(-theta t)`` with the staleness
``delta_i = -u_i - G_i`` is a degree-12 polynomial plus the decay term. The next
event is found by the search both simulators share (:class:`.loop.EventSearch`
at degree 12: break points at the real parts of the roots of ``F' + theta F``,
a bracket, safeguarded Newton), on windows of the double integrator's own time
scale ``1 / sqrt(time_unit)`` (:func:`.dynamics.double_time_scale`).

The rules are the single integrator's :class:`~formation_env.core.events.EventRule`
objects, applied to ``(delta, G)`` in place of ``(delta, g)``: the paper's
distributed rule transferred to the held input of the damped law. No proof of
the paper (nor of the continuous-time laws' sources) covers that transfer:
``docs/double_integrator.md`` measures where it converges.

The event loop is the shared one too (:func:`.loop.run_segments`), but these
dynamics carry no power-of-two rescaling: ``status="underflow"`` stops the run
where the single integrator would rescale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dynamics import (
    DEFAULT_DAMPING,
    damping_gain,
    damping_velocity_edges,
    double_time_scale,
    integrate,
    law_gradient,
    resolve_damping,
)
from ..formation import check_positions
from ..geometry import edge_vectors, gradient_from_edge_errors
from .loop import (
    DEFAULT_MAX_EVENTS,
    RESCALE_EXPONENT,
    WINDOW_UNITS,
    ZENO_FLOOR_UNITS,
    Dynamics,
    SimulationResult,
    check_arguments,
    conv_matrix,
    horner,
    root_real_parts,
    run_segments,
    staleness_polynomials,
)

__all__ = [
    "simulate_double",
    "DoubleSimulationResult",
    "DOUBLE_DEGREE",
    "error_coefficients",
    "segment_polynomials_double",
]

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

    # (None only as the defaults that fields after the base's need: simulate_double sets both)
    velocities: np.ndarray = None  # type: ignore[assignment]
    final_velocities: np.ndarray = None  # type: ignore[assignment]
    damping: float = DEFAULT_DAMPING
    damping_mode: str = "absolute"
    k_v: float = 0.0
    dynamics = "double"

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
        coef = error_coefficients(
            edge_vectors(self.positions[k], g),
            edge_vectors(self.velocities[k], g),
            edge_vectors(self.inputs[k], g),
            self.errors[k],
        )
        return horner(coef, s[..., None, None])[..., 0]

    @property
    def metrics(self) -> dict:
        """:class:`SimulationResult`'s metrics plus the velocities': ``mean_velocity_drift``
        ``|mean v(end) - mean v(0)|``, ``final_velocity_spread`` ``max_i |v_i - mean v|`` and
        ``final_speed`` ``max_i |v_i|`` at the end."""
        if self._metrics is None:
            m = super().metrics  # (computed and kept in _metrics, which these keys join)
            vbar = self.final_velocities.mean(0)
            m["mean_velocity_drift"] = float(np.linalg.norm(vbar - self.velocities[0].mean(0)))
            m["final_velocity_spread"] = float(np.linalg.norm(self.final_velocities - vbar, axis=-1).max())
            m["final_speed"] = float(np.linalg.norm(self.final_velocities, axis=-1).max())
            return m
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
    nu = np.zeros_like(g)
    nu[..., 0] = damping_velocity_edges(v, graph, mode)
    nu[..., 1] = damping_velocity_edges(held, graph, mode)
    return staleness_polynomials(law_gradient(g, nu, k_v), held, fresh, _CONV77)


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
    shifted = np.concatenate(
        [e_coef - np.eye(e_coef.shape[1])[0] * tol_sq[:, None], e_coef + np.eye(e_coef.shape[1])[0] * tol_sq[:, None]]
    )
    with np.errstate(all="ignore"):
        roots = root_real_parts(shifted, length) if length > 0 else np.zeros((1, 1))
    s = np.concatenate([[0.0, length], roots.ravel()])
    s = np.unique(s[np.isfinite(s) & (s >= 0) & (s <= length)])
    ek = horner(e_coef, np.broadcast_to(s, (len(e_coef), len(s))))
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
        damping: dimensionless damping in ``(0, MAX_DAMPING]``: ``k_v = damping *
            sqrt(time_unit)`` (default :func:`default_damping`: 2, relative 0.4), checked
            by :func:`~formation_env.core.dynamics.resolve_damping` as the environment's is
            (0, the undamped law, conserves ``V + |v|^2 / 2`` under continuous updates and
            does not converge; it is refused).
        damping_mode: ``"absolute"`` (default; ``nu_i = v_i``) or ``"relative"``
            (``nu_i = sum_j (v_i - v_j)``: velocity consensus).
        min_inter_event_time: as for the single integrator, but the default is
            ``ZENO_FLOOR_UNITS`` of the law's faster time scale, ``1 / sqrt(time_unit)``
            or ``1 / k_v`` (1e-9 s on the paper's scenario at the default damping 2).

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
    damping, damping_mode = resolve_damping(damping, damping_mode)

    def zeno_floor(f) -> float:  # the faster of the law's two time scales: 1 / sqrt(time_unit) and 1 / k_v
        k = damping_gain(f.time_unit, damping)
        return ZENO_FLOOR_UNITS * min(double_time_scale(f.time_unit), 1.0 / k if k > 0 else np.inf)

    args = check_arguments(
        formation,
        trigger,
        horizon,
        p0,
        convergence_tol,
        min_inter_event_time,
        max_events,
        on_zeno,
        divergence_bound,
        trigger_params,
        zeno_floor,
    )
    f = args.formation
    v = np.zeros((f.n, f.dim)) if v0 is None else check_positions(v0, f.n, f.dim, "v0")
    k_v = damping_gain(f.time_unit, damping)
    return DoubleSimulationResult(
        formation=f,
        trigger=args.rule,
        horizon=args.horizon,
        convergence_tol=args.convergence_tol,
        damping=damping,
        damping_mode=damping_mode,
        k_v=k_v,
        **run_segments(DoubleIntegrator(f, args.p0, v, args.convergence_tol, damping_mode, k_v), args),
    )


class DoubleIntegrator(Dynamics):
    """``p'' = u``: on a segment ``p`` is quadratic in ``s``, ``e`` quartic, the event polynomials of degree 12;
    no rescaling (tiny errors stop the run), windows in units of ``1 / sqrt(time_unit)``."""

    degree = DOUBLE_DEGREE
    at_rest_message = (
        "the start is the target up to roundoff of the positions (every |e_k| within it) with "
        "nu(v0) = 0: no change of shape, no event after t = 0"
    )

    def __init__(self, f, p: np.ndarray, v: np.ndarray, convergence_tol: float, mode: str, k_v: float):
        super().__init__(f, p, convergence_tol, still=not damping_velocity_edges(v, f.graph, mode).any())
        tau = double_time_scale(f.time_unit)
        self.window_units = MAX_WINDOW_UNITS  # (read at construction: the module's value applies to the next run)
        self.first_window, self.max_window = WINDOW_UNITS * tau, MAX_WINDOW_UNITS * tau
        self.mode, self.k_v = mode, k_v
        # Relative damping sees only velocity differences, so the state is carried in the frame moving at the
        # initial mean velocity c (p = q + c t, v = w + c): a large common velocity would otherwise swallow the
        # held inputs in v + u s once the spread nears roundoff of |c| (Galilean invariance, tested).
        # Absolute damping reads v itself and brings it to zero: no frame (c = 0).
        self.c = v.mean(axis=0) if mode == "relative" else np.zeros(f.dim)
        self.time = 0.0
        self.p, self.v = p, v - self.c
        self.held = -self.law()

    def tiny_errors(self, worst: float, t: float) -> str:
        return (
            f"max |e_k|/d_k^2 = {worst:.3g} < 2^-{RESCALE_EXPONENT} at t = {t:.12g}: the double-integrator "
            f"simulator carries no rescaling, so it stops here rather than lose accuracy to underflow"
        )

    def segment(self, fresh: np.ndarray, polynomials: bool):
        z0, wv = edge_vectors(self.p, self.graph), edge_vectors(self.v, self.graph)
        e_coef = error_coefficients(z0, wv, edge_vectors(self.held, self.graph), self.e)
        if not polynomials:
            return e_coef, None, None
        return (
            e_coef,
            *segment_polynomials_double(z0, wv, e_coef, self.v, self.held, self.graph, self.mode, self.k_v, fresh),
        )

    def first_converged(self, e_coef: np.ndarray, length: float, t0: float) -> float | None:
        return _first_converged(e_coef, self.tol_sq, length, t0)

    def advance(self, e_coef: np.ndarray, s: float):
        self.e = horner(e_coef, np.full((len(self.e), 1), s))[:, 0]
        self.p, self.v = integrate(self.p, self.v, self.held, s)  # (q and w: the moving frame's)
        self.time = self.time + s
        return self._worst(), np.all(np.isfinite(self.p)) and np.all(np.isfinite(self.v))

    def law(self) -> np.ndarray:
        g = gradient_from_edge_errors(edge_vectors(self.p, self.graph), self.e, self.graph)
        return law_gradient(g, damping_velocity_edges(self.v, self.graph, self.mode), self.k_v)

    def snapshot(self) -> dict:
        """The state in the world frame (``p = q + c t``, ``v = w + c``)."""
        moving = self.c.any()
        return {
            "positions": self.p + self.c * self.time if moving else self.p.copy(),
            "velocities": self.v + self.c if moving else self.v.copy(),
            "inputs": self.held.copy(),
            "errors": self.e.copy(),
        }
