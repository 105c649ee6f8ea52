"""The exact event-driven simulator: no time grid.

Between events every input is constant, so positions are linear in the time
``s`` since the last event, ``e_k`` is quadratic, ``g_i`` cubic and each event
function ``f_i(s) = |delta_i|^2 - c |g_i|^2 - b exp(-theta (t + s))`` is a
degree-6 polynomial (plus, for the modified rule, the decaying exponential).
The next event is the first upward zero crossing of any ``f_i``, found exactly:

1. ``q_i(s) = (f_i(s) + b e^{-theta (t+s)}) e^{theta s} - b e^{-theta t}``
   has the sign of ``f_i`` and ``q_i' = (F_i' + theta F_i) e^{theta s}`` with
   ``F_i`` the polynomial part; so ``f_i`` changes sign at most once between
   consecutive real roots of the polynomial ``F_i' + theta F_i``
   (``F_i'`` when there is no decay term). Those roots (all eigenvalues'
   real parts, which can only add break points) cut the search window into
   pieces on which the sign changes at most once. The windows are the
   formation's time scale (``WINDOW_UNITS / time_unit``, growing by
   ``WINDOW_GROWTH`` while empty), never the time left to the horizon: the
   events up to any ``T`` are the same bits for every horizon ``>= T``, and no
   polynomial is evaluated at a huge ``s``.
2. The first piece whose right end has ``f_i >= 0`` brackets the crossing;
   safeguarded Newton (bisection whenever Newton leaves the bracket) refines
   it to a few ulps.

The squared-distance errors are carried from segment to segment through their
exact quadratic rather than recomputed as ``|z|^2 - d^2``, which would lose
everything to cancellation once ``e`` nears roundoff; tolerances (which agents
fire together, whether an agent is already at its threshold) are relative to
the size of the terms in ``f``, never absolute.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .dynamics import DYNAMICS_MODES
from .events import EventRule, PeriodicRule, check_real, make_trigger
from .formation import Formation, check_positions, resolve_formation
from .geometry import distance_errors, edge_vectors, gradient_from_edge_errors, normalized_errors

__all__ = ["simulate", "SimulationResult", "ZenoError"]

#: Events of different agents closer than this (relative to the time since the
#: segment began) are one simultaneous event.
SIMULTANEOUS_RTOL = 1e-10
#: An agent whose event function is within this fraction of the size of its
#: terms from zero at an event instant is at its threshold and fires too.
THRESHOLD_RTOL = 1e-12
#: Stop refining an event time when the bracket is this many ulps wide, or
#: when a Newton step is below this relative size (f's own roundoff limits
#: how far Newton can go; 1e-12 is far inside the 1e-9 accuracy promised).
_ULPS = 4.0
_STEP_RTOL = 1e-12

def conv_matrix(a: int, b: int) -> np.ndarray:
    """``(a b, a + b - 1)`` anti-diagonal sums: the flattened ``(a, b)`` outer product of two
    coefficient vectors (ascending) times this matrix is their product polynomial's coefficients."""
    out = np.zeros((a * b, a + b - 1))
    for i in range(a):
        for j in range(b):
            out[i * b + j, i + j] = 1.0
    return out


# (4 x 4) outer products of cubic coefficients -> degree 6.
_CONV44 = conv_matrix(4, 4)


#: Extra break points, geometric in (0, 1] times the search window: they only
#: narrow the monotone pieces, so Newton starts within a factor ~1.8 of the root.
_GRID = np.geomspace(1e-12, 1.0, 48)
#: The next event is searched for in windows of the formation's own time scale,
#: never of the time left to the horizon, so the events up to any T are the same
#: for every horizon >= T (and no polynomial is evaluated at a huge s). The first
#: window is this many time units (a time unit is 1 / Formation.time_unit, 0.25 s
#: on the paper's scenario, whose events come every few hundredths of a second);
#: each next one, searched only while the last held no event, is WINDOW_GROWTH
#: times longer.
WINDOW_UNITS = 4.0
WINDOW_GROWTH = 16.0
#: The longest window, in time units (2^64, ~5e18 s on the paper's scenario):
#: f's coefficients scale as d^6 time_unit^j, so on it |F(s)| stays below
#: d^6 2^384, far from overflow. A stretch this long without any event is split
#: there (no event recorded) and counts one against ``max_events``.
MAX_WINDOW_UNITS = 2.0**64
#: Default Zeno floor, in time units (t * time_unit): 1e-9 s on the paper's
#: scenario (time_unit = 4 / s) as before, and the same floor relative to the
#: dynamics for a formation of any size.
ZENO_FLOOR_UNITS = 4e-9
#: Degree of the single integrator's event polynomials (|delta|^2, |g|^2: g is cubic in s).
SINGLE_DEGREE = 6


#: Carry errors and inputs in units of 2^-k once max_k |e_k| / d_k^2 falls below
#: 2^-RESCALE_EXPONENT. |g|^2 (the leading term of f) is then about
#: 2^-2*RESCALE_EXPONENT d^6, still far above float64's 2^-1022; and the paper's
#: scenario gets there only after ~45 s, so every earlier instant is bit for bit
#: what it was before rescaling existed (the rescale itself is exact anyway).
RESCALE_EXPONENT = 400
_RESCALE_BELOW = 2.0**-RESCALE_EXPONENT
_LN2 = math.log(2.0)
#: Roundings in |z_k|^2 - d_k^2 from positions (d + 1 for the squared norm, one
#: for the subtraction, doubled for margin): the start is "at the target" when
#: every |e_k| is within this many eps of the terms' size.
_ROUNDOFF_ROUNDINGS = 8.0
#: Default budget of agent events: about 100k * (2nd + n + m) * 8 bytes (~30 MB for
#: the paper's scenario) and tens of seconds, so that a huge horizon stops clearly.
DEFAULT_MAX_EVENTS = 100_000


class ZenoError(RuntimeError):
    """An agent's events piled up faster than the simulator's floor allows."""


@dataclass
class SimulationResult:
    """What :func:`simulate` returns.

    Attributes:
        formation, trigger, horizon: what was simulated.
        times: ``(K,)`` the instants at which any agent fired (``times[0] = 0``).
        positions: ``(K, n, d)`` positions at those instants.
        inputs: ``(K, n, d)`` held inputs from each instant on.
        fired: ``(K, n)`` which agents fired at each instant.
        errors: ``(K, m)`` squared-distance errors at each instant (carried
            exactly, not recomputed from positions).
        final_positions: ``(n, d)`` at the horizon (or where the run stopped).
        final_errors: ``(m,)`` errors there.
        end_time: the horizon, or the time the run stopped.
        status: ``"ok"``, or ``"zeno"`` / ``"event_budget"`` / ``"diverged"``
            with ``message``.
        at_rest_from: the time from which the formation is an exact
            equilibrium (errors and inputs zero, no event), or None.
        convergence_tol: the tolerance used for ``convergence_time``.
    """

    formation: Formation
    trigger: EventRule | PeriodicRule
    horizon: float
    times: np.ndarray
    positions: np.ndarray
    inputs: np.ndarray
    fired: np.ndarray
    errors: np.ndarray
    final_positions: np.ndarray
    final_errors: np.ndarray
    end_time: float
    convergence_time: float | None
    convergence_tol: float
    status: str = "ok"
    message: str = ""
    at_rest_from: float | None = None
    _metrics: dict = field(default=None, repr=False)
    #: ``"single"`` here; ``"double"`` for :class:`~formation_env.core.simulator_double.DoubleSimulationResult`.
    dynamics: ClassVar[str] = "single"

    @property
    def event_times(self) -> list[np.ndarray]:
        """Each agent's event times (t = 0 included)."""
        return [self.times[self.fired[:, i]] for i in range(self.formation.n)]

    def _segments(self, t):
        """``(k, s)``: the segment (event instant) holding each time ``t`` in ``[0, end_time]``, ``t - times[k]``."""
        t = np.asarray(t, dtype=np.float64)
        if np.any(t < 0) or np.any(t > self.end_time * (1 + 1e-12)):
            raise ValueError(f"times must lie in [0, {self.end_time}], got {t.min()}..{t.max()}")
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 1)
        return k, t - self.times[k]

    def positions_at(self, t) -> np.ndarray:
        """Exact dense output: ``(..., n, d)`` positions at times ``t`` in ``[0, end_time]``."""
        k, s = self._segments(t)
        return self.positions[k] + self.inputs[k] * s[..., None, None]

    def errors_at(self, t) -> np.ndarray:
        """``(..., m)`` squared-distance errors at times ``t``, exactly.

        From each segment's carried errors and its quadratic
        ``e_k + 2 z_k.w_k s + |w_k|^2 s^2``, so they stay accurate long after
        ``|z|^2 - d^2`` from positions would be roundoff.
        """
        k, s = self._segments(t)
        g = self.formation.graph
        coef = _error_quadratic(edge_vectors(self.positions[k], g), edge_vectors(self.inputs[k], g), self.errors[k])
        return _horner(coef, s[..., None, None])[..., 0]

    @property
    def metrics(self) -> dict:
        """DESIGN.md's metrics (exact event times, no sampling)."""
        if self._metrics is None:
            ev = self.event_times
            gaps = [np.diff(t) for t in ev if len(t) > 1]
            seg = np.diff(np.append(self.times, self.end_time))
            effort = float(np.sum(np.einsum("knd,knd->k", self.inputs, self.inputs) * seg))
            conv = self.convergence_time
            self._metrics = {
                "events_per_agent": [int(len(t)) for t in ev],
                "events_to_convergence": None if conv is None else [int(np.sum(t <= conv)) for t in ev],
                "convergence_time": conv,
                "min_inter_event_time": float(min(g.min() for g in gaps)) if gaps else None,
                "final_error_norm": float(np.linalg.norm(self.final_errors)),
                "centroid_drift": float(np.linalg.norm(self.final_positions.mean(0) - self.positions[0].mean(0))),
                "control_effort": effort,
            }
        return self._metrics


# ------------------------------------------------------------ polynomials
def _horner(coef: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Evaluate ascending coefficients ``(..., R, K)`` at points ``(..., R, P)`` (broadcast): ``(..., R, P)``."""
    out = np.zeros(s.shape)
    for k in range(coef.shape[-1] - 1, -1, -1):
        out = out * s + coef[..., k : k + 1]
    return out


def _segment_polynomials(z0, w, e0, held, graph, fresh=None, scale_exp: int = 0):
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
    e_coef = _error_quadratic(z0, w, e0, scale_exp)
    e1, e2 = e_coef[:, 1], e_coef[:, 2]
    ze = np.stack([z0 * e0[:, None], z0 * e1[:, None] + wz * e0[:, None],
                   z0 * e2[:, None] + wz * e1[:, None], wz * e2[:, None]], axis=-1)  # (m, d, 4)
    g = np.einsum("kn,kdc->ndc", graph.incidence, ze)  # (n, d, 4)
    return (*staleness_polynomials(g, held, fresh, _CONV44), e_coef)


def staleness_polynomials(G: np.ndarray, held: np.ndarray, fresh, conv: np.ndarray):
    """``(|delta_i|^2, |G_i|^2)``: two ``(n, 2K - 1)`` ascending coefficients, from the law's gradient
    ``G`` ``(n, d, K)`` (ascending in s) and the held inputs ``(n, d)``; ``delta_i = -u_i - G_i``, exactly
    zero at ``s = 0`` for the agents in ``fresh`` (``(n,)`` bool or None). ``conv`` is ``conv_matrix(K, K)``."""
    delta = -G
    delta[..., 0] -= held
    if fresh is not None:
        delta[fresh, :, 0] = 0.0
    n, _, K = G.shape
    dd = np.einsum("ndi,ndj->nij", delta, delta).reshape(n, K * K) @ conv
    GG = np.einsum("ndi,ndj->nij", G, G).reshape(n, K * K) @ conv
    return dd, GG


def _error_quadratic(z0: np.ndarray, w: np.ndarray, e0: np.ndarray, scale_exp: int = 0) -> np.ndarray:
    """``(..., m, 3)`` ascending coefficients of ``e_k(s) = e0 + 2 (z0.w) s + |w|^2 s^2`` from the edge vectors
    ``(..., m, d)`` of the positions and held inputs and the carried errors ``e0`` ``(..., m)``; with
    ``scale_exp = k``, ``w`` and ``e0`` are given times ``2^k`` and so is the result."""
    e2 = np.einsum("...kd,...kd->...k", w, w)
    if scale_exp:
        e2 = np.ldexp(e2, -scale_exp)
    return np.stack([e0, 2.0 * np.einsum("...kd,...kd->...k", z0, w), e2], axis=-1)


def _companion_template(size: int) -> np.ndarray:
    """``(size, size)`` companion matrix with ones below the diagonal and an empty last column."""
    comp = np.zeros((size, size))
    comp[1:, :-1] = np.eye(size - 1)
    return comp


def root_real_parts(Q: np.ndarray, upper: float, comp: np.ndarray | None = None) -> np.ndarray:
    """``(R, K - 1)`` real parts of all roots of each row of ascending coefficients ``Q`` ``(R, K)``.

    Taking every eigenvalue's real part (not only the numerically real
    ones) can only add candidate points, which is safe: it cannot lose a real
    root. Time is scaled by ``upper`` so the coefficients are comparable;
    a leading coefficient that is negligible on the window (or zero) is
    replaced by a tiny one, which only adds a root far outside it.
    ``comp`` is :func:`_companion_template` of size ``K - 1`` (built when None).
    """
    if comp is None:
        comp = _companion_template(Q.shape[1] - 1)
    c = Q * upper ** np.arange(Q.shape[1], dtype=np.float64)
    scale = np.abs(c).max(axis=1, keepdims=True)
    scale[scale == 0] = 1.0
    c /= scale
    lead = c[:, -1:]
    floor = 1e-14
    lead = np.where(np.abs(lead) < floor, np.copysign(floor, lead), lead)
    comp = np.repeat(comp[None], len(c), axis=0)
    comp[:, :, -1] = -c[:, :-1] / lead
    return np.linalg.eigvals(comp).real * upper


class _EventSearch:
    """Finds the next upward zero crossing of a rule's event functions on a segment.

    Everything that depends only on the rule (per-row parameters, the
    companion-matrix template) is built once per simulation. ``degree`` is the
    event polynomials' degree: 6 for the single integrator, 12 for the double
    integrator (:mod:`formation_env.core.simulator_double`).
    """

    def __init__(self, rule: EventRule, n: int, degree: int = SINGLE_DEGREE):
        self.rule = rule
        self.rows = rows = 1 if rule.team else n
        self.decay = rule.has_decay and not rule.team
        self.b = np.zeros(rows) + (rule.b if self.decay else 0.0)
        self.theta = np.zeros(rows) + (rule.theta if self.decay else 0.0)
        self.K = K = degree + 1 if self.decay else degree  # coefficients of F' + theta F
        self.powers = np.arange(K, dtype=np.float64)
        self.powers_f = np.arange(degree + 1, dtype=np.float64)  # F has degree `degree`
        self.deriv = np.arange(1, degree + 1, dtype=np.float64)
        self.never = np.zeros(degree + 1)  # the event polynomial of a row that cannot fire:
        self.never[0] = -1.0  # negative everywhere
        self.comp = _companion_template(K - 1)
        self.grid = len(_GRID)

    def breakpoints(self, Q: np.ndarray, upper: float) -> np.ndarray:
        """``(rows, K - 1)`` real parts of all roots of each row of ``Q`` (:func:`root_real_parts`)."""
        return root_real_parts(Q, upper, self.comp)

    def next_event(self, F: np.ndarray, t0: float, upper: float, first_window: float, max_window: float,
                   log_gain: float = 0.0, idle=None):
        """``(s, rows that fire)`` of the next event, ``(upper, None)`` if none by ``upper`` (the
        horizon), or ``(max_window, None)`` if none within ``max_window < upper``.

        The windows searched are ``first_window * WINDOW_GROWTH**j`` (capped at
        ``max_window``), whatever ``upper`` is: a window is extended only while
        it held no event and ends before ``upper``, and an event found past
        ``upper`` is reported as none. So the events before a horizon do not
        depend on how far off it is, and ``s`` stays of the dynamics' size.
        """
        if idle is not None and idle.all():
            return upper, None  # nobody can fire while nobody fires: no event ever
        window = min(first_window, max_window)
        while True:
            s, fire = self._in_window(F, t0, window, log_gain, idle)
            if fire is not None:
                return (s, fire) if s <= upper else (upper, None)
            if window >= upper:
                return upper, None
            if window >= max_window:
                return max_window, None
            window = min(window * WINDOW_GROWTH, max_window)

    def _in_window(self, F: np.ndarray, t0: float, upper: float, log_gain: float = 0.0, idle=None):
        """``(s, rows that fire)`` of the first event in ``(0, upper]``, or ``(upper, None)``.

        ``log_gain`` multiplies the decay term by ``exp(log_gain)`` (``F``
        given times ``4^k`` in :func:`simulate`'s scaled units: ``2 k ln 2``).
        Rows in ``idle`` (a staleness identically zero on the segment) cannot
        fire: an update there would leave the input as it is.

        1. The geometric grid alone, all rows in one product, gives ``T``: the
           first grid point where any row has ``f >= 0`` (the next event is at
           or before it), or the window's end.
        2. A row is certainly negative on ``[0, T]`` when
           ``F_0 + sum_k max(F_k, 0) T^k < 0`` (the decay term only lowers f):
           it cannot fire next and needs no roots.
        3. The remaining rows get their break points (roots of ``F' + theta F``)
           on ``(0, T]`` — none when the same kind of bound shows that
           polynomial positive there (almost always, measured) — then a
           bracket of their first crossing and a refinement.
        """
        if idle is not None and idle.any():
            F = np.where(idle[:, None], self.never, F)
        grid = upper * _GRID
        vals = F @ (grid[None, :] ** self.powers_f[:, None])
        if self.decay:
            vals -= self.b[:, None] * np.exp(-self.theta[:, None] * (t0 + grid) + log_gain)
        nonneg = vals >= 0
        hit = nonneg.any(axis=1)
        T = float(grid[nonneg[hit].argmax(axis=1)].min()) if hit.any() else upper
        bound = F[:, 0] + np.maximum(F[:, 1:], 0.0) @ (T ** self.powers_f[1:])
        cand = np.flatnonzero(bound >= 0)
        if not len(cand):
            return upper, None
        Fc = F[cand]
        Q = Fc[:, 1:] * self.deriv  # F'
        if self.decay:
            Q = np.concatenate([Q, np.zeros((len(cand), 1))], axis=1) + self.theta[cand, None] * Fc
        # Where Q's coefficient lower bound on [0, T] is positive, Q has no root
        # there: f has a single monotone piece and needs no eigenvalues.
        lower = Q[:, 0] - np.maximum(-Q[:, 1:], 0.0) @ (T ** self.powers[1:])
        roots = np.full((len(cand), Q.shape[1] - 1), T)
        need = np.flatnonzero(lower <= 0)
        if len(need):
            r = self.breakpoints(Q[need], T)
            roots[need] = np.where((r > 0) & (r < T), r, T)
        pts = np.empty((len(cand), self.grid + roots.shape[1] + 1))
        pts[:, 0] = 0.0
        pts[:, 1 : 1 + self.grid] = np.minimum(grid, T)
        pts[:, 1 + self.grid :] = roots
        pts.sort(axis=1)
        pv = _horner(Fc, pts)
        if self.decay:
            pv -= self.b[cand, None] * np.exp(-self.theta[cand, None] * (t0 + pts) + log_gain)
        above = pv[:, 1:] >= 0
        has = above.any(axis=1)
        if not has.any():
            return upper, None
        k = above.argmax(axis=1)
        r_idx = np.arange(len(cand))
        lo, hi = pts[r_idx, k], pts[r_idx, k + 1]
        f_lo, f_hi = pv[r_idx, k], pv[r_idx, k + 1]
        best = float(hi[has].min())
        found = np.full(self.rows, np.inf)
        # Refine in order of the brackets' left ends; a bracket starting after
        # the earliest crossing found so far cannot hold the next event.
        for j in np.flatnonzero(has)[np.argsort(lo[has])]:
            if lo[j] >= best * (1 + SIMULTANEOUS_RTOL):
                break
            r = cand[j]
            found[r] = _refine(Fc[j].tolist(), float(self.b[r]), float(self.theta[r]), t0,
                               float(lo[j]), float(hi[j]), float(f_lo[j]), float(f_hi[j]), log_gain)
            best = min(best, found[r])
        s_star = float(found.min())
        return s_star, found <= s_star + SIMULTANEOUS_RTOL * s_star


def _refine(c: list, b: float, theta: float, t0: float, lo: float, hi: float, f_lo: float, f_hi: float,
            log_gain: float = 0.0) -> float:
    """The crossing in ``(lo, hi]`` of ``f(s) = sum_k c_k s^k - b exp(log_gain - theta (t0 + s))``.

    ``f(lo) < 0 <= f(hi)`` with one sign change in between. Safeguarded Newton
    from the secant point (bisection whenever Newton leaves the bracket); it
    stops when the step is below roundoff in f and returns a point with
    ``f >= 0`` (the event fires there), or the bracket's right end.
    """
    dc = [k * c[k] for k in range(1, len(c))]
    rc, rdc = c[::-1], dc[::-1]

    def f_df(s):
        v = 0.0
        for x in rc:
            v = v * s + x
        d = 0.0
        for x in rdc:
            d = d * s + x
        if b:
            ex = b * math.exp(-theta * (t0 + s) + log_gain)
            v -= ex
            d += theta * ex
        return v, d

    x = lo - f_lo * (hi - lo) / (f_hi - f_lo) if f_hi > f_lo else 0.5 * (lo + hi)
    if not lo < x < hi:
        x = 0.5 * (lo + hi)
    for _ in range(200):
        fx, d = f_df(x)
        if fx >= 0:
            hi = x
        else:
            lo = x
        if hi - lo <= _ULPS * math.ulp(hi):
            return hi
        nx = x - fx / d if d > 0 else 0.5 * (lo + hi)
        if not lo < nx < hi:
            nx = 0.5 * (lo + hi)
        if abs(nx - x) <= _STEP_RTOL * x:
            # Converged as far as roundoff in f allows: a nearby point on the
            # non-negative side.
            for y in (nx, nx * (1 + _STEP_RTOL), nx * (1 + 10 * _STEP_RTOL)):
                if y < hi and f_df(y)[0] >= 0:
                    return y
            return hi
        x = nx
    return hi


# -------------------------------------------------------------- simulate
def simulate(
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
    dynamics: str = "single",
    damping: float | None = None,
    damping_mode: str | None = None,
    v0=None,
    **trigger_params,
) -> SimulationResult:
    """Simulate the event-triggered formation exactly on ``[0, horizon]``.

    ``dynamics="double"`` simulates the double integrator ``p'' = u`` under the
    damped-gradient law of :mod:`formation_env.core.dynamics` instead, exactly
    too (:func:`formation_env.core.simulator_double.simulate_double`, which
    documents ``damping`` (default ``DEFAULT_DAMPING``), ``damping_mode``
    (default ``"absolute"``) and ``v0`` (default at rest); the three apply only
    to it).

    Args:
        formation: a :class:`Formation`, library name or JSON path.
        trigger: ``"centralized"``, ``"distributed"``, ``"modified"``,
            ``"threshold"``, ``"periodic"`` or a rule from
            :mod:`formation_env.core.events`.
        horizon: end time (s), positive and finite.
        p0: ``(n, d)`` initial positions; default the formation's
            ``initial_positions``.
        convergence_tol: converged when ``max_k |e_k| / d_k^2 <= tol``.
        min_inter_event_time: Zeno floor (s): two events of one agent closer
            than this stop the run. Default ``ZENO_FLOOR_UNITS / time_unit``
            (``time_unit = mean d_k^2``, :attr:`Formation.time_unit`): 1e-9 s on
            the paper's scenario, and relative to the dynamics' speed for any
            size (a formation 1e4 times larger runs 1e8 times faster).
        max_events: budget on the total number of agent events (an int, at
            least ``n``: the update at t = 0 is n events). It bounds time and
            memory: every event instant stores about ``(2 n d + n + m) * 8``
            bytes, and after convergence the paper's triggers fire at a
            constant rate for ever, so a long horizon ends with
            ``status="event_budget"`` rather than running on.
        on_zeno: ``"flag"`` (stop, set ``status`` and ``message``) or ``"raise"``
            (:class:`ZenoError`).
        divergence_bound: stop with ``status="diverged"`` once
            ``max_k |e_k| / d_k^2`` exceeds this (positive and finite), or
            once anything is non-finite, the segment's polynomials included
            (a state too large for float64); a too-long periodic sampling
            does that.
        **trigger_params: the trigger's parameters (``gamma``, ``a``, ``v``,
            ``theta``, ``c``, ``period``); the paper's are the defaults.

    After convergence (docs/simulator.md):

    - The paper's triggers are homogeneous: ``|delta|^2`` and ``c |g|^2``
      both scale as ``e^2``, so once the formation is near its target the
      events keep coming at a constant rate, at any size of the errors (the
      convention of DESIGN.md). The errors are carried exactly, so that rate
      holds far below roundoff of the positions; to keep it below float64's
      range too (``|g|^2`` underflows near ``e ~ 1e-154``, once a false
      "zeno"), errors and inputs are carried in units of ``2^-k``: whenever
      ``max_k |e_k| / d_k^2`` falls below ``2^-RESCALE_EXPONENT`` they are
      multiplied by a power of two, which is exact, so every result is what
      arithmetic without an exponent range would give (and, before the first
      rescale, bit for bit what it was). Returned errors and inputs are in true
      units (they underflow to 0 in the end; event times do not).
    - No event is needed where an update would change nothing: an agent whose
      staleness ``delta_i`` is identically zero on a segment does not fire,
      even though ``0 >= c * 0``. This differs from the paper's ``f >= 0`` only
      where ``delta_i = g_i = 0``, i.e. at an equilibrium.
    - A start that the positions cannot tell from the target (every
      ``|e_k|`` within the roundoff of computing ``|z_k|^2 - d_k^2`` from
      them, a bound relative to ``|z_k|^2``, ``d_k^2`` and ``|p|``) is the
      target: errors and inputs are exactly zero, nothing moves, no agent
      fires after ``t = 0``, and the run reaches the horizon with
      ``status="ok"``, ``at_rest_from = 0`` and a message saying so.
    """
    if not isinstance(dynamics, str) or dynamics not in DYNAMICS_MODES:
        raise ValueError(f"dynamics must be one of {DYNAMICS_MODES}, got {dynamics!r}")
    if dynamics == "double":
        from .simulator_double import simulate_double

        return simulate_double(formation, trigger, horizon, p0, v0=v0, damping=damping, damping_mode=damping_mode,
                               convergence_tol=convergence_tol, min_inter_event_time=min_inter_event_time,
                               max_events=max_events, on_zeno=on_zeno, divergence_bound=divergence_bound,
                               **trigger_params)
    for name, value in (("damping", damping), ("damping_mode", damping_mode), ("v0", v0)):
        if value is not None:
            raise ValueError(f"{name} applies only to dynamics='double' (the single integrator has no velocity "
                             f"state), got {name}={value!r:.60}")
    f, rule, horizon, convergence_tol, min_inter_event_time, divergence_bound, max_events, p = _check_arguments(
        formation, trigger, horizon, p0, convergence_tol, min_inter_event_time, max_events, on_zeno,
        divergence_bound, trigger_params, lambda f: ZENO_FLOOR_UNITS / f.time_unit)
    return SimulationResult(formation=f, trigger=rule, horizon=horizon, convergence_tol=convergence_tol,
                            **_run_segments(_SingleIntegrator(f, p, convergence_tol), rule, horizon, max_events,
                                            min_inter_event_time, divergence_bound, on_zeno))


class _Dynamics:
    """One dynamics' side of :func:`_run_segments`: the state carried between segments, and the law.

    Subclasses hold the state (at least errors ``e`` ``(m,)`` and held inputs ``held`` ``(n, d)``, carried
    times ``2^k``), set ``degree``, ``first_window`` and ``max_window`` (s), ``window_units`` and
    ``at_rest_message``, and give ``tiny_errors(worst, t)`` ("" to go on, else why to stop: "underflow"),
    ``segment(fresh, polynomials)`` -> ``(e_coef, |delta|^2, |G|^2)`` (None, None unless ``polynomials``),
    ``first_converged(e_coef, length, t0)``, ``advance(e_coef, s)`` -> ``(max_k |e_k| / d_k^2, finite)``,
    ``law()`` (``G`` ``(n, d)`` now) and ``snapshot()`` (this instant's state by result field).
    """

    k = 0  # the carried errors and inputs are 2^k times the true ones (the single integrator rescales)
    log_gain = 0.0  # the decay term's log factor (the single integrator's rescaling sets it)

    def __init__(self, f: Formation, p: np.ndarray, convergence_tol: float, still: bool = True):
        """``still``: the velocities (if any) cannot change the shape, so a start at the target is at rest."""
        self.graph, self.distances, self.d_sq = f.graph, f.distances, f.distances**2
        self.tol_sq = convergence_tol * self.d_sq
        self.e = distance_errors(p, f.graph, f.distances)
        self.at_rest = bool(np.all(np.abs(self.e) <= _roundoff_floor(p, f.graph, f.distances)) and still)
        if self.at_rest:
            self.e = np.zeros_like(self.e)
        self.records = {}

    def _true(self, x: np.ndarray) -> np.ndarray:
        """A carried quantity in true units, as a new array."""
        return np.ldexp(x, -self.k) if self.k else x.copy()

    def _worst(self) -> float:
        """``max_k |e_k| / d_k^2`` in true units."""
        return np.abs(normalized_errors(self._true(self.e), self.distances)).max()

    def record(self) -> None:
        for name, x in self.snapshot().items():
            self.records.setdefault(name, []).append(x)

    def results(self) -> dict:
        """The recorded instants' arrays, and the final state as the ``final_`` fields (all but inputs)."""
        return {**{name: np.asarray(rows) for name, rows in self.records.items()},
                **{f"final_{name}": x for name, x in self.snapshot().items() if name != "inputs"}}


class _SingleIntegrator(_Dynamics):
    """``p' = u``: on a segment ``p`` is linear in ``s``, ``e`` quadratic, the event polynomials of degree 6;
    errors and inputs are rescaled by powers of two once they get tiny (see :func:`simulate`)."""

    degree = SINGLE_DEGREE
    at_rest_message = ("the start is the target up to roundoff of the positions (every |e_k| within it): "
                       "at rest, no event after t = 0")

    def __init__(self, f: Formation, p: np.ndarray, convergence_tol: float):
        super().__init__(f, p, convergence_tol)
        # The windows in the formation's time scale, MAX_WINDOW_UNITS read per call (a test shrinks it).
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
            return _error_quadratic(z0, w, self.e, self.k), None, None
        dd, gg, e_coef = _segment_polynomials(z0, w, self.e, self.held, self.graph, fresh, self.k)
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


def _run_segments(dyn: _Dynamics, rule, horizon: float, max_events: int, min_inter_event_time: float,
                  divergence_bound: float, on_zeno: str) -> dict:
    """The event loop of both exact simulators, from ``t = 0`` (every agent's first event) to ``horizon``.

    A segment ends at the next event (the periodic rule's sampling instant, or the first upward crossing
    of the rule's event functions), at the horizon, or after ``max_window`` without one (a quiet split:
    nothing recorded, one event of the budget). At an event the agents at their threshold fire too, the
    Zeno floor and the budget are checked, and the firing agents take ``-G``. Returns the result's fields.
    """
    n = len(dyn.held)
    fresh = np.ones(n, bool)
    t = 0.0
    last = np.zeros(n)
    times, fired = [0.0], [np.ones(n, bool)]
    dyn.record()
    n_events = n
    conv_time = 0.0 if np.all(np.abs(dyn.e) <= dyn.tol_sq) else None
    status, message = "ok", ""
    periods_done = 0
    search = _EventSearch(rule, n, dyn.degree) if isinstance(rule, EventRule) else None
    while t < horizon:
        worst_now = float(np.max(np.abs(dyn.e) / dyn.d_sq)) if len(dyn.e) else 0.0
        if 0.0 < worst_now < _RESCALE_BELOW:
            message = dyn.tiny_errors(worst_now, t)
            if message:
                status = "underflow"
                break
        upper = horizon - t
        with np.errstate(over="ignore", invalid="ignore"):  # (an overflow is caught just below)
            e_coef, dd, gg = dyn.segment(fresh, polynomials=search is not None)
            F = None if search is None else rule.combine(dd, gg, axis=-2)
        if not (np.isfinite(e_coef).all() and (F is None or np.isfinite(F).all())):
            # A state so large that the segment's polynomials overflow float64: no event search (NaN would
            # read as "no event") and no convergence test can run on them.
            which = "error" if F is None or np.isfinite(F).all() else "event"
            status, message = "diverged", (f"the segment's {which} polynomials overflow float64 at t = {t:.6g} "
                                           f"(max |e_k|/d_k^2 = {dyn._worst():.3g}): the state is too large to "
                                           "simulate on")
            break
        fire = None
        if search is None:  # periodic
            s_star = rule.period * (periods_done + 1) - t
            if s_star <= upper:
                fire = np.ones(n, bool)
                periods_done += 1
        else:
            idle = ~dd.any(axis=1)  # staleness identically zero: an update would change nothing
            if rule.team:
                idle = np.array([idle.all()])
            s_star, fire = search.next_event(F, t, upper, dyn.first_window, dyn.max_window, dyn.log_gain, idle)
            if fire is not None and rule.team:
                fire = np.ones(n, bool)
        quiet = fire is None and s_star < upper  # no event for max_window: split the segment there
        if fire is None and not quiet:
            s_star = upper
        if conv_time is None:  # convergence inside this segment, exactly (e is a polynomial in s)
            conv_time = dyn.first_converged(e_coef, s_star, t)
        worst, finite = dyn.advance(e_coef, s_star)
        if not np.isfinite(worst) or worst > divergence_bound or not finite:
            t = t + s_star
            status, message = "diverged", (f"max |e_k|/d_k^2 = {worst:.3g} passed divergence_bound="
                                           f"{divergence_bound:g} by t = {t:.6g}")
            break
        if fire is None and not quiet:
            t = horizon
            break
        t = t + s_star
        if quiet:
            # Nobody fires for max_window: carry the state on from here (not an event
            # instant, nothing recorded) at the cost of one event of the budget.
            if n_events + 1 > max_events:
                status, message = "event_budget", (
                    f"event budget of max_events={max_events} spent: no agent fires within "
                    f"{dyn.window_units:g} time units (t = {t:.12g} of horizon {horizon:g}); raise "
                    f"max_events to go on")
                break
            n_events += 1
            fresh = np.zeros(n, bool)
            continue
        G_now = dyn.law()
        if search is not None and not rule.team:
            fire = fire | at_threshold(rule, dyn.held, G_now, t, dyn.log_gain)
        message = zeno_message(fire, t - last, t, min_inter_event_time, dyn.held)
        if message:
            status = "zeno"
            break
        if n_events + int(fire.sum()) > max_events:
            i = int(np.argmax(fire))
            status, message = "event_budget", (f"event budget of max_events={max_events} spent: agent {i} at "
                                               f"t = {t:.12g} of horizon {horizon:g}; raise max_events to go on")
            break
        dyn.held = dyn.held.copy()
        dyn.held[fire] = -G_now[fire]
        fresh = fire
        last[fire] = t
        n_events += int(fire.sum())
        times.append(t)
        fired.append(fire.copy())
        dyn.record()

    if dyn.at_rest:
        message = dyn.at_rest_message
    if status in ("zeno", "event_budget") and on_zeno == "raise":
        raise ZenoError(message)
    return dict(times=np.asarray(times), fired=np.asarray(fired), end_time=t, convergence_time=conv_time,
                status=status, message=message, at_rest_from=0.0 if dyn.at_rest else None, **dyn.results())


def at_threshold(rule: EventRule, held: np.ndarray, grad: np.ndarray, t: float, log_gain: float = 0.0) -> np.ndarray:
    """``(n,)`` agents at their threshold at an event instant, who fire too (a relative test).

    ``held`` and ``grad`` are ``(n, d)``: the held inputs and the law's current
    gradients (``g``, or ``G`` for the double integrator). An agent whose
    staleness ``-held - grad`` is exactly zero does not (nothing to update).
    """
    n = len(held)
    delta = -held - grad
    dsq = np.einsum("nd,nd->n", delta, delta)
    gsq = np.einsum("nd,nd->n", grad, grad)
    decay = rule.decay_rows(np.full((n, 1), t), n, log_gain)[:, 0]
    fval = rule.combine(dsq, gsq) - decay
    size = dsq + np.broadcast_to(rule.c, (n,)) * gsq + decay
    return (fval >= -THRESHOLD_RTOL * size) & (dsq > 0)


def zeno_message(fire: np.ndarray, gaps: np.ndarray, t: float, floor: float, held: np.ndarray) -> str:
    """Why the run stops as Zeno (an agent in ``fire`` whose gap since its last event is below ``floor``), or ""."""
    zeno = fire & (gaps < floor)
    if not zeno.any():
        return ""
    i = int(np.argmax(zeno))
    message = f"agent {i} fired twice within {gaps[i]:.3g} s (floor {floor:g} s) at t = {t:.12g}"
    if not held[i].any():
        # Its gradient was exactly zero at its last event while its neighbours moved:
        # |delta_i| = |g_i| >= c |g_i| from then on, events accumulate there (true Zeno).
        message += ("; its gradient was exactly zero at its previous event while its neighbours "
                    "moved, where a rule without a decay term fires at once (the modified rule's "
                    "decay term prevents it)")
    return message


def _check_arguments(formation, trigger, horizon, p0, convergence_tol, min_inter_event_time, max_events, on_zeno,
                     divergence_bound, trigger_params, default_floor):
    """The arguments every exact simulator shares, checked: ``(formation, rule, horizon, convergence_tol,
    min_inter_event_time, divergence_bound, max_events, p0)``; ``default_floor(formation)`` is the Zeno
    floor (s) used when ``min_inter_event_time`` is None."""
    f = resolve_formation(formation)
    rule = make_trigger(trigger, **trigger_params) if isinstance(trigger, str) else trigger
    if not isinstance(rule, (EventRule, PeriodicRule)):
        raise TypeError(f"trigger must be a name or an event rule, got {type(trigger).__name__}")
    if isinstance(trigger, (EventRule, PeriodicRule)) and trigger_params:
        raise TypeError(f"trigger parameters {sorted(trigger_params)} given with a ready-made rule; "
                        f"build the rule with them instead")
    rule.check_agents(f.n)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, float, np.floating, np.integer)):
        raise TypeError(f"horizon must be a number of seconds, got {horizon!r}")
    try:
        finite, shown = math.isfinite(horizon), horizon
    except OverflowError:  # an int too large for a float
        finite, shown = False, f"{len(str(abs(horizon))) - 1}-digit int {str(horizon)[:8]}..."
    if not finite or horizon <= 0:
        raise ValueError(f"horizon must be positive and finite, got {shown}")
    convergence_tol = check_real("convergence_tol", convergence_tol, low=0.0)
    if min_inter_event_time is None:
        min_inter_event_time = default_floor(f)
    min_inter_event_time = check_real("min_inter_event_time", min_inter_event_time, low=0.0, inclusive=True)
    divergence_bound = check_real("divergence_bound", divergence_bound, low=0.0)
    if not divergence_bound > convergence_tol:
        raise ValueError(f"divergence_bound must exceed convergence_tol, got {divergence_bound}")
    max_events = _check_max_events(max_events, f.n)
    if not isinstance(on_zeno, str) or on_zeno not in ("flag", "raise"):
        raise ValueError(f"on_zeno must be 'flag' or 'raise', got {on_zeno!r}")
    if p0 is None:
        if f.initial_positions is None:
            raise ValueError(f"formation {f.name!r} has no initial_positions; pass p0 as an (n, d) array")
        p0 = f.initial_positions
    p = check_positions(p0, f.n, f.dim, "p0", f.graph)
    return f, rule, float(horizon), convergence_tol, min_inter_event_time, divergence_bound, max_events, p


def _roundoff_floor(p: np.ndarray, graph, distances: np.ndarray) -> np.ndarray:
    """``(m,)`` how far ``|z_k|^2 - d_k^2`` computed from ``p`` can be from the true value.

    Relative, so scale- and translation-aware: each coordinate of ``z_k``
    is rounded once (at most ``ulp`` of ``|p_i| + |p_j|``), which moves
    ``|z_k|^2`` by up to ``2 |z_k| eps (|p_i| + |p_j|)``; squaring, summing and
    subtracting ``d_k^2`` add a few ``eps (|z_k|^2 + d_k^2)``.
    """
    z = edge_vectors(p, graph)
    zn = np.linalg.norm(z, axis=-1)
    size = np.abs(p).max(axis=-1)
    reach = size[graph.edges[:, 0]] + size[graph.edges[:, 1]]
    eps = np.finfo(np.float64).eps
    return _ROUNDOFF_ROUNDINGS * eps * (zn**2 + distances**2 + 2 * zn * reach)


def _check_max_events(value, n: int) -> int:
    """``max_events`` as an int >= n (the t = 0 update is n events); refuses bools, floats, strings."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"max_events must be an int (a number of agent events), got {value!r}"
                        f" ({type(value).__name__})")
    if value < n:
        raise ValueError(f"max_events must be at least n = {n} (the update at t = 0 is n events), got {value}")
    return int(value)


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
