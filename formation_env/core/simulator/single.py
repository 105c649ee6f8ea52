"""The exact simulator of the single integrator ``p' = u``: on a segment ``p`` is linear in the time ``s``
since it began, ``e`` quadratic, ``g`` cubic and the event polynomials of degree 6 (see the package docstring,
:mod:`formation_env.core.simulator`)."""

from __future__ import annotations

import math

import numpy as np

from ..formation import Formation
from ..geometry import edge_vectors, gradient_from_edge_errors
from .loop import (
    DEFAULT_MAX_EVENTS,
    WINDOW_UNITS,
    ZENO_FLOOR_UNITS,
    Dynamics,
    SimulationResult,
    check_arguments,
    conv_matrix,
    error_quadratic,
    run_segments,
    staleness_polynomials,
)

__all__ = ["simulate_single", "SingleIntegrator", "segment_polynomials", "SINGLE_DEGREE", "MAX_WINDOW_UNITS"]

# (4 x 4) outer products of cubic coefficients -> degree 6.
_CONV44 = conv_matrix(4, 4)


#: The longest window, in time units (2^64, ~5e18 s on the paper's scenario):
#: f's coefficients scale as d^6 time_unit^j, so on it |F(s)| stays below
#: d^6 2^384, far from overflow. A stretch this long without any event is split
#: there (no event recorded) and counts one against ``max_events``.
MAX_WINDOW_UNITS = 2.0**64


#: Degree of the single integrator's event polynomials (|delta|^2, |g|^2: g is cubic in s).
SINGLE_DEGREE = 6


_LN2 = math.log(2.0)


def segment_polynomials(z0, w, e0, held, graph, fresh=None, scale_exp: int = 0):
    """Coefficients (ascending in s) of ``|delta_i|^2`` and ``|g_i|^2``: two ``(n, 7)``.

    ``z_k(s) = z0 + w s``, ``e_k(s) = e0 + 2 (z0.w) s + |w|^2 s^2`` (e0 carried
    exactly from the previous segment), ``g_i(s) = sum_k H_ki z_k(s) e_k(s)``,
    ``delta_i(s) = -u_i - g_i(s)``. Agents in ``fresh`` fired at ``s = 0``:
    their ``delta_i(0)`` is exactly zero by definition (not ``-u_i - g_i(0)``
    left to roundoff, which near convergence would fire them again at once).

    With ``scale_exp = k``, ``w``, ``e0`` and ``held`` are given times ``2^k``
    (see :func:`simulate`); the results are then the same polynomials times
    ``2^k`` (errors) and ``4^k`` (squared norms), bit for bit what unscaled
    arithmetic would give wherever that does not underflow.
    """
    wz = np.ldexp(w, -scale_exp) if scale_exp else w  # the true relative velocity, for z(s)
    e_coef = error_quadratic(z0, w, e0, scale_exp)
    e1, e2 = e_coef[:, 1], e_coef[:, 2]
    ze = np.stack(
        [z0 * e0[:, None], z0 * e1[:, None] + wz * e0[:, None], z0 * e2[:, None] + wz * e1[:, None], wz * e2[:, None]],
        axis=-1,
    )  # (m, d, 4)
    g = np.einsum("kn,kdc->ndc", graph.incidence, ze)  # (n, d, 4)
    return (*staleness_polynomials(g, held, fresh, _CONV44), e_coef)


def simulate_single(
    formation,
    trigger="distributed",
    horizon: float = 3.0,
    p0=None,
    *,
    convergence_tol: float = 1e-3,
    min_inter_event_time: float | None = None,
    max_events: int = DEFAULT_MAX_EVENTS,
    on_zeno: str = "flag",
    divergence_bound: float = 1e3,
    **trigger_params,
) -> SimulationResult:
    """Simulate the event-triggered single integrator exactly on ``[0, horizon]``.

    :func:`formation_env.core.simulate` (``dynamics="single"``, the default) calls this and documents the
    arguments; the default Zeno floor is ``ZENO_FLOOR_UNITS / time_unit``.
    """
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
        lambda f: ZENO_FLOOR_UNITS / f.time_unit,
    )
    return SimulationResult(
        formation=args.formation,
        trigger=args.rule,
        horizon=args.horizon,
        convergence_tol=args.convergence_tol,
        **run_segments(SingleIntegrator(args.formation, args.p0, args.convergence_tol), args),
    )


class SingleIntegrator(Dynamics):
    """``p' = u``: on a segment ``p`` is linear in ``s``, ``e`` quadratic, the event polynomials of degree 6;
    errors and inputs are rescaled by powers of two once they get tiny (see :func:`simulate`)."""

    degree = SINGLE_DEGREE
    at_rest_message = (
        "the start is the target up to roundoff of the positions (every |e_k| within it): at rest, no event after t = 0"
    )

    def __init__(self, f: Formation, p: np.ndarray, convergence_tol: float):
        super().__init__(f, p, convergence_tol)
        # The windows in the formation's time scale; MAX_WINDOW_UNITS is read here, at construction, so that
        # setting the module's value changes the longest window of the next run.
        self.window_units = MAX_WINDOW_UNITS
        self.first_window, self.max_window = WINDOW_UNITS / f.time_unit, MAX_WINDOW_UNITS / f.time_unit
        self.p = p
        self.held = -self.law()

    def tiny_errors(self, worst: float, t: float) -> str:
        j = -math.frexp(worst)[1]  # brings max |e_k| / d_k^2 into [1/2, 1), exactly
        self.k += j
        self.e, self.held = np.ldexp(self.e, j), np.ldexp(self.held, j)
        self.log_gain = 2 * self.k * _LN2  # the decay term in the units of |g|^2 (times 4^k)
        return ""

    def segment(self, fresh: np.ndarray, polynomials: bool):
        z0, w = edge_vectors(self.p, self.graph), edge_vectors(self.held, self.graph)
        if not polynomials:
            return error_quadratic(z0, w, self.e, self.k), None, None
        dd, gg, e_coef = segment_polynomials(z0, w, self.e, self.held, self.graph, fresh, self.k)
        return e_coef, dd, gg

    def first_converged(self, e_coef: np.ndarray, length: float, t0: float) -> float | None:
        return _first_converged(e_coef, np.ldexp(self.tol_sq, self.k) if self.k else self.tol_sq, length, t0)

    def advance(self, e_coef: np.ndarray, s: float):
        self.e = e_coef[:, 0] + s * (e_coef[:, 1] + s * e_coef[:, 2])
        self.p = self.p + self._true(self.held) * s
        return self._worst(), np.all(np.isfinite(self.p))

    def law(self) -> np.ndarray:
        return gradient_from_edge_errors(edge_vectors(self.p, self.graph), self.e, self.graph)

    def snapshot(self) -> dict:
        return {"positions": self.p.copy(), "inputs": self._true(self.held), "errors": self._true(self.e)}


def _first_converged(e_coef: np.ndarray, tol_sq: np.ndarray, length: float, t0: float) -> float | None:
    """First ``s`` in ``[0, length]`` with every ``|e_k(s)| <= tol_k``, as ``t0 + s``; None if none.

    The candidates are 0, ``length`` and every root of ``e_k(s) = +-tol_k``
    (quadratics), checked all at once.
    """
    c0, c1, c2 = e_coef.T
    # Quick exit: an edge whose |e_k| stays above its tolerance on the whole
    # segment (check both ends and the quadratic's vertex) rules it out.
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = np.clip(np.where(c2 != 0, -c1 / (2 * c2), 0.0), 0.0, length)
    ends = np.stack([c0, c0 + length * (c1 + length * c2), c0 + vertex * (c1 + vertex * c2)])
    if np.any(np.all(ends > tol_sq, axis=0) | np.all(ends < -tol_sq, axis=0)):
        return None
    cands = [np.array([0.0, length])]
    for sign in (1.0, -1.0):
        c = c0 - sign * tol_sq
        with np.errstate(divide="ignore", invalid="ignore"):
            disc = c1**2 - 4 * c2 * c
            sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
            quad = np.concatenate([(-c1 + sq) / (2 * c2), (-c1 - sq) / (2 * c2)])
            lin = np.where(c2 == 0, -c / c1, np.nan)
        cands += [quad, lin]
    s = np.concatenate(cands)
    s = np.unique(s[np.isfinite(s) & (s >= 0) & (s <= length)])
    ek = c0[None] + s[:, None] * (c1[None] + s[:, None] * c2[None])
    ok = np.all(np.abs(ek) <= tol_sq * (1 + 1e-9), axis=1)
    return float(t0 + s[np.argmax(ok)]) if ok.any() else None
