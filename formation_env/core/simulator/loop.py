"""The event loop and the exact event search that both exact simulators share.

:func:`run_segments` runs a :class:`Dynamics` (the single integrator's, :mod:`.single`; the double
integrator's, :mod:`.double`) from ``t = 0`` to the horizon; :class:`EventSearch` finds the next event of an
event rule on a segment, whatever the degree of its polynomials. How the search works is in the package
docstring (:mod:`formation_env.core.simulator`).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from ..events import EventRule, PeriodicRule, check_real, make_trigger
from ..formation import Formation, check_positions
from ..geometry import distance_errors, edge_vectors, normalized_errors
from ..library import resolve_formation

__all__ = [
    "SimulationResult",
    "ZenoError",
    "Dynamics",
    "EventSearch",
    "SimulationArguments",
    "run_segments",
    "check_arguments",
    "check_max_events",
    "roundoff_floor",
    "root_real_parts",
    "staleness_polynomials",
    "error_quadratic",
    "conv_matrix",
    "horner",
    "at_threshold",
    "zeno_message",
    "DEFAULT_MAX_EVENTS",
    "RESCALE_EXPONENT",
    "WINDOW_UNITS",
    "WINDOW_GROWTH",
    "ZENO_FLOOR_UNITS",
    "SIMULTANEOUS_RTOL",
    "THRESHOLD_RTOL",
]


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


#: Default Zeno floor, in time units (t * time_unit): 1e-9 s on the paper's
#: scenario (time_unit = 4 / s), and the same floor relative to the dynamics
#: for a formation of any size.
ZENO_FLOOR_UNITS = 4e-9


#: Carry errors and inputs in units of 2^-k once max_k |e_k| / d_k^2 falls below
#: 2^-RESCALE_EXPONENT. |g|^2 (the leading term of f) is then about
#: 2^-2*RESCALE_EXPONENT d^6, still far above float64's 2^-1022. The paper's
#: scenario gets there only after ~45 s, so every earlier instant is bit for bit
#: what unscaled float64 arithmetic gives; the rescale itself is exact, so every
#: later one is what arithmetic without an exponent range would give.
RESCALE_EXPONENT = 400


_RESCALE_BELOW = 2.0**-RESCALE_EXPONENT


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
    _metrics: dict | None = field(default=None, repr=False)
    #: ``"single"`` here; ``"double"`` for :class:`~formation_env.core.simulator.double.DoubleSimulationResult`.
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
        coef = error_quadratic(edge_vectors(self.positions[k], g), edge_vectors(self.inputs[k], g), self.errors[k])
        return horner(coef, s[..., None, None])[..., 0]

    @property
    def metrics(self) -> dict:
        """docs/model.md's metrics (exact event times, no sampling)."""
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


def conv_matrix(a: int, b: int) -> np.ndarray:
    """``(a b, a + b - 1)`` anti-diagonal sums: the flattened ``(a, b)`` outer product of two
    coefficient vectors (ascending) times this matrix is their product polynomial's coefficients."""
    out = np.zeros((a * b, a + b - 1))
    for i in range(a):
        for j in range(b):
            out[i * b + j, i + j] = 1.0
    return out


def horner(coef: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Evaluate ascending coefficients ``(..., R, K)`` at points ``(..., R, P)`` (broadcast): ``(..., R, P)``."""
    out = np.zeros(s.shape)
    for k in range(coef.shape[-1] - 1, -1, -1):
        out = out * s + coef[..., k : k + 1]
    return out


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


def error_quadratic(z0: np.ndarray, w: np.ndarray, e0: np.ndarray, scale_exp: int = 0) -> np.ndarray:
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


class EventSearch:
    """Finds the next upward zero crossing of a rule's event functions on a segment.

    Everything that depends only on the rule (per-row parameters, the
    companion-matrix template) is built once per simulation. ``degree`` is the
    event polynomials' degree: 6 for the single integrator, 12 for the double
    integrator (:mod:`formation_env.core.simulator.double`).
    """

    def __init__(self, rule: EventRule, n: int, degree: int):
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

    def next_event(
        self,
        F: np.ndarray,
        t0: float,
        upper: float,
        first_window: float,
        max_window: float,
        log_gain: float = 0.0,
        idle=None,
    ):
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
        T = self._grid_stop(F, t0, grid, upper, log_gain)
        # Step 2: the rows certainly negative on [0, T] cannot fire next.
        bound = F[:, 0] + np.maximum(F[:, 1:], 0.0) @ (T ** self.powers_f[1:])
        cand = np.flatnonzero(bound >= 0)
        if not len(cand):
            return upper, None
        Fc = F[cand]
        brackets = self._brackets(Fc, cand, t0, grid, T, log_gain)
        if brackets is None:
            return upper, None
        return self._first_crossing(Fc, cand, t0, log_gain, *brackets)

    def _decay(self, rows: np.ndarray | slice, t0: float, s: np.ndarray, log_gain: float) -> np.ndarray:
        """The decay term ``b exp(log_gain - theta (t0 + s))`` of ``rows``, at the points ``s`` (one row of
        points for all, or one per row)."""
        return self.b[rows, None] * np.exp(-self.theta[rows, None] * (t0 + s) + log_gain)

    def _grid_stop(self, F: np.ndarray, t0: float, grid: np.ndarray, upper: float, log_gain: float) -> float:
        """Step 1: the first point of ``grid`` ``(P,)`` where any row of ``F`` has ``f >= 0``, or ``upper``."""
        vals = F @ (grid[None, :] ** self.powers_f[:, None])
        if self.decay:
            vals -= self._decay(slice(None), t0, grid, log_gain)
        nonneg = vals >= 0
        hit = nonneg.any(axis=1)
        return float(grid[nonneg[hit].argmax(axis=1)].min()) if hit.any() else upper

    def _break_points(self, Fc: np.ndarray, cand: np.ndarray, T: float) -> np.ndarray:
        """Step 3's break points: ``(C, K - 1)`` the roots in ``(0, T)`` of ``F' + theta F`` for the rows
        ``cand`` (their ``F`` is ``Fc`` ``(C, degree + 1)``), ``T`` in place of every other root."""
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
        return roots

    def _brackets(self, Fc: np.ndarray, cand: np.ndarray, t0: float, grid: np.ndarray, T: float, log_gain: float):
        """Step 3's brackets: ``(has, lo, hi, f_lo, f_hi)``, each ``(C,)`` for the rows ``cand``, of the first
        piece of ``[0, T]`` (cut at 0, the grid and the break points) whose right end has ``f >= 0``
        (``has``: there is one); None if no row has one."""
        roots = self._break_points(Fc, cand, T)
        pts = np.empty((len(cand), self.grid + roots.shape[1] + 1))
        pts[:, 0] = 0.0
        pts[:, 1 : 1 + self.grid] = np.minimum(grid, T)
        pts[:, 1 + self.grid :] = roots
        pts.sort(axis=1)
        pv = horner(Fc, pts)
        if self.decay:
            pv -= self._decay(cand, t0, pts, log_gain)
        above = pv[:, 1:] >= 0
        has = above.any(axis=1)
        if not has.any():
            return None
        k = above.argmax(axis=1)
        r_idx = np.arange(len(cand))
        return has, pts[r_idx, k], pts[r_idx, k + 1], pv[r_idx, k], pv[r_idx, k + 1]

    def _first_crossing(
        self,
        Fc: np.ndarray,
        cand: np.ndarray,
        t0: float,
        log_gain: float,
        has: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        f_lo: np.ndarray,
        f_hi: np.ndarray,
    ):
        """``(s, rows that fire)``: the earliest crossing of the bracketed rows, refined, and every row whose
        crossing is within ``SIMULTANEOUS_RTOL`` of it."""
        best = float(hi[has].min())
        found = np.full(self.rows, np.inf)
        # Refine in order of the brackets' left ends; a bracket starting after
        # the earliest crossing found so far cannot hold the next event.
        for j in np.flatnonzero(has)[np.argsort(lo[has])]:
            if lo[j] >= best * (1 + SIMULTANEOUS_RTOL):
                break
            r = cand[j]
            found[r] = _refine(
                Fc[j].tolist(),
                float(self.b[r]),
                float(self.theta[r]),
                t0,
                float(lo[j]),
                float(hi[j]),
                float(f_lo[j]),
                float(f_hi[j]),
                log_gain,
            )
            best = min(best, found[r])
        s_star = float(found.min())
        return s_star, found <= s_star + SIMULTANEOUS_RTOL * s_star


def _refine(
    c: list, b: float, theta: float, t0: float, lo: float, hi: float, f_lo: float, f_hi: float, log_gain: float = 0.0
) -> float:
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


class Dynamics(abc.ABC):
    """One dynamics' side of :func:`run_segments`: the state carried between segments, and the law.

    Subclasses hold the state (at least errors ``e`` ``(m,)`` and held inputs ``held`` ``(n, d)``, carried
    times ``2^k``), set ``degree``, ``first_window`` and ``max_window`` (s), ``window_units`` and
    ``at_rest_message``, and implement the abstract methods below.
    """

    degree: ClassVar[int]  # of the event polynomials in s
    at_rest_message: ClassVar[str]  # the result's message for a start at the target
    first_window: float  # (s) the first search window
    max_window: float  # (s) the longest search window (a quiet stretch this long is split there)
    window_units: float  # max_window in the dynamics' time units
    held: np.ndarray  # (n, d) the held inputs (carried, times 2^k), set by the subclass

    k = 0  # the carried errors and inputs are 2^k times the true ones (the single integrator rescales)
    log_gain = 0.0  # the decay term's log factor (the single integrator's rescaling sets it)

    def __init__(self, f: Formation, p: np.ndarray, convergence_tol: float, still: bool = True):
        """``still``: the velocities (if any) cannot change the shape, so a start at the target is at rest."""
        self.graph, self.distances, self.d_sq = f.graph, f.distances, f.distances**2
        self.tol_sq = convergence_tol * self.d_sq
        self.e = distance_errors(p, f.graph, f.distances)
        self.at_rest = bool(np.all(np.abs(self.e) <= roundoff_floor(p, f.graph, f.distances)) and still)
        if self.at_rest:
            self.e = np.zeros_like(self.e)
        self.records: dict[str, list[np.ndarray]] = {}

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
        return {
            **{name: np.asarray(rows) for name, rows in self.records.items()},
            **{f"final_{name}": x for name, x in self.snapshot().items() if name != "inputs"},
        }

    @abc.abstractmethod
    def tiny_errors(self, worst: float, t: float) -> str:
        """Called once ``max_k |e_k| / d_k^2`` (``worst``) falls below ``2^-RESCALE_EXPONENT``: rescale and
        return "", or return why the run stops there (its status becomes ``"underflow"``)."""

    @abc.abstractmethod
    def segment(self, fresh: np.ndarray, polynomials: bool):
        """``(e_coef, |delta|^2, |G|^2)`` of the segment from now: the errors' polynomials ``(m, K_e)`` and, if
        ``polynomials``, the event rule's two terms ``(n, K)`` (else None, None); ``fresh`` ``(n,)`` marks
        the agents whose staleness is zero at ``s = 0``."""

    @abc.abstractmethod
    def first_converged(self, e_coef: np.ndarray, length: float, t0: float) -> float | None:
        """The first time in ``[t0, t0 + length]`` at which every edge is within tolerance, or None."""

    @abc.abstractmethod
    def advance(self, e_coef: np.ndarray, s: float) -> tuple[float, bool]:
        """Move the state ``s`` seconds along the segment: ``(max_k |e_k| / d_k^2, all finite)``."""

    @abc.abstractmethod
    def law(self) -> np.ndarray:
        """``(n, d)`` the law's ``G`` now (``g`` for the single integrator): what an event sets ``-u`` to."""

    @abc.abstractmethod
    def snapshot(self) -> dict:
        """This instant's state, by result field (``positions``, ``inputs``, ``errors``, ...)."""


@dataclass
class _Run:
    """The running quantities of :func:`run_segments` (``n`` agents): the time, the events so far, the outcome."""

    t: float  # (s) where the segment begins
    last: np.ndarray  # (n,) each agent's last event time (s), for the Zeno floor
    fresh: np.ndarray  # (n,) bool: the agents that fired at t, whose staleness is exactly zero there
    times: list  # the event instants so far (s)
    fired: list  # (n,) bool per event instant: who fired there
    n_events: int  # agent events spent of the budget (a quiet split spends one)
    convergence_time: float | None  # the first time every edge is within tolerance, once there is one
    periods_done: int = 0  # the periodic rule's sampling instants so far
    status: str = "ok"
    message: str = ""

    @classmethod
    def start(cls, dyn: Dynamics) -> _Run:
        """``t = 0``, every agent's first event, recorded."""
        n = len(dyn.held)
        dyn.record()
        converged = bool(np.all(np.abs(dyn.e) <= dyn.tol_sq))
        return cls(
            t=0.0,
            last=np.zeros(n),
            fresh=np.ones(n, bool),
            times=[0.0],
            fired=[np.ones(n, bool)],
            n_events=n,
            convergence_time=0.0 if converged else None,
        )

    @property
    def n(self) -> int:
        return len(self.last)


def run_segments(dyn: Dynamics, args: SimulationArguments) -> dict:
    """The event loop of both exact simulators, from ``t = 0`` (every agent's first event) to ``args.horizon``.

    A segment ends at the next event (the periodic rule's sampling instant, or the first upward crossing
    of the rule's event functions), at the horizon, or after ``max_window`` without one (a quiet split:
    nothing recorded, one event of the budget). At an event the agents at their threshold fire too, the
    Zeno floor and the budget are checked, and the firing agents take ``-G``. Returns the result's fields.
    """
    search = EventSearch(args.rule, len(dyn.held), dyn.degree) if isinstance(args.rule, EventRule) else None
    run = _Run.start(dyn)
    while run.t < args.horizon:
        if not _rescale_tiny_errors(dyn, run):
            break
        polynomials = _segment_polynomials(dyn, run, args.rule, search)
        if polynomials is None:
            break
        e_coef, dd, F = polynomials
        s, fire, quiet = _segment_end(dyn, run, args.rule, search, args.horizon - run.t, dd, F)
        if not _move_along(dyn, run, e_coef, s, args.divergence_bound):
            break
        if fire is None and not quiet:
            run.t = args.horizon  # the horizon itself: t + (horizon - t) can round off it
            break
        run.t = run.t + s
        go_on = _quiet_split(dyn, run, args) if quiet else _fire(dyn, run, fire, args)
        if not go_on:
            break
    message = dyn.at_rest_message if dyn.at_rest else run.message
    if run.status in ("zeno", "event_budget") and args.on_zeno == "raise":
        raise ZenoError(message)
    return dict(
        times=np.asarray(run.times),
        fired=np.asarray(run.fired),
        end_time=run.t,
        convergence_time=run.convergence_time,
        status=run.status,
        message=message,
        at_rest_from=0.0 if dyn.at_rest else None,
        **dyn.results(),
    )


def _rescale_tiny_errors(dyn: Dynamics, run: _Run) -> bool:
    """Hand errors below ``2^-RESCALE_EXPONENT`` of ``d_k^2`` to the dynamics (which rescales them, or stops
    the run as ``"underflow"``); False if the run stops."""
    worst = float(np.max(np.abs(dyn.e) / dyn.d_sq)) if len(dyn.e) else 0.0
    if 0.0 < worst < _RESCALE_BELOW:
        message = dyn.tiny_errors(worst, run.t)
        if message:
            run.status, run.message = "underflow", message
            return False
    return True


def _segment_polynomials(dyn: Dynamics, run: _Run, rule: EventRule | PeriodicRule, search: EventSearch | None):
    """``(e_coef, |delta|^2, F)`` of the segment from ``run.t`` (:meth:`Dynamics.segment`; ``F`` the rule's
    event polynomials ``(rows, K)``, and ``|delta|^2`` and ``F`` None for the periodic rule), or None when
    they overflow float64 (the run stops as ``"diverged"``)."""
    with np.errstate(over="ignore", invalid="ignore"):  # (an overflow is caught just below)
        e_coef, dd, gg = dyn.segment(run.fresh, polynomials=search is not None)
        F = rule.combine(dd, gg, axis=-2, input_sq=_held_sq(dyn, rule, gg)) if isinstance(rule, EventRule) else None
    if not (np.isfinite(e_coef).all() and (F is None or np.isfinite(F).all())):
        # A state so large that the segment's polynomials overflow float64: no event search (NaN would
        # read as "no event") and no convergence test can run on them.
        which = "error" if F is None or np.isfinite(F).all() else "event"
        run.status, run.message = (
            "diverged",
            (
                f"the segment's {which} polynomials overflow float64 at "
                f"t = {run.t:.6g} (max |e_k|/d_k^2 = {dyn._worst():.3g}): the "
                "state is too large to simulate on"
            ),
        )
        return None
    return e_coef, dd, F


def _segment_end(
    dyn: Dynamics,
    run: _Run,
    rule: EventRule | PeriodicRule,
    search: EventSearch | None,
    upper: float,
    dd: np.ndarray | None,
    F: np.ndarray | None,
):
    """``(s, fire, quiet)``: the segment from ``run.t`` lasts ``s`` seconds and ends

    - at the next event, ``s <= upper``: ``fire`` ``(n,)`` marks who fires there (before the agents at
      their threshold join), ``quiet`` False;
    - at the horizon, ``s = upper`` (the time left): ``fire`` None, ``quiet`` False;
    - at a quiet split, ``s = max_window < upper`` without an event: ``fire`` None, ``quiet`` True.
    """
    if isinstance(rule, PeriodicRule):  # everybody at the next sampling instant
        s = rule.period * (run.periods_done + 1) - run.t
        fire = None
        if s <= upper:
            fire = np.ones(run.n, bool)
            run.periods_done += 1
    else:
        # (an event rule: run_segments built its search, and segment() gave the polynomials)
        assert search is not None and dd is not None and F is not None
        idle = ~dd.any(axis=1)  # staleness identically zero: an update would change nothing
        if rule.team:
            idle = np.array([idle.all()])
        s, fire = search.next_event(F, run.t, upper, dyn.first_window, dyn.max_window, dyn.log_gain, idle)
        if fire is not None and rule.team:
            fire = np.ones(run.n, bool)
    quiet = fire is None and s < upper  # no event for max_window: split the segment there
    if fire is None and not quiet:
        s = upper
    return s, fire, quiet


def _move_along(dyn: Dynamics, run: _Run, e_coef: np.ndarray, s: float, divergence_bound: float) -> bool:
    """Look for convergence on the segment's first ``s`` seconds, then move the state there; False (the
    run stops as ``"diverged"`` at ``run.t + s``) once the state is non-finite or past ``divergence_bound``."""
    if run.convergence_time is None:  # convergence inside this segment, exactly (e is a polynomial in s)
        run.convergence_time = dyn.first_converged(e_coef, s, run.t)
    worst, finite = dyn.advance(e_coef, s)
    if not np.isfinite(worst) or worst > divergence_bound or not finite:
        run.t = run.t + s
        run.status, run.message = (
            "diverged",
            (f"max |e_k|/d_k^2 = {worst:.3g} passed divergence_bound={divergence_bound:g} by t = {run.t:.6g}"),
        )
        return False
    return True


def _quiet_split(dyn: Dynamics, run: _Run, args: SimulationArguments) -> bool:
    """Nobody fired for ``max_window``: carry the state on from ``run.t`` (not an event instant, nothing
    recorded) at the cost of one event of the budget; False (``"event_budget"``) if none is left."""
    if run.n_events + 1 > args.max_events:
        run.status, run.message = (
            "event_budget",
            (
                f"event budget of max_events={args.max_events} spent: no agent fires within "
                f"{dyn.window_units:g} time units (t = {run.t:.12g} of horizon {args.horizon:g}); raise "
                f"max_events to go on"
            ),
        )
        return False
    run.n_events += 1
    run.fresh = np.zeros(run.n, bool)
    return True


def _fire(dyn: Dynamics, run: _Run, fire: np.ndarray, args: SimulationArguments) -> bool:
    """The event at ``run.t``: the agents in ``fire`` ``(n,)`` and, under a per-agent event rule (not
    team), those at their threshold take ``-G``, and the instant is recorded. False if the run stops there
    instead: ``"zeno"`` (one of them fired within the floor) or ``"event_budget"``."""
    G_now = dyn.law()
    if isinstance(args.rule, EventRule) and not args.rule.team:
        fire = fire | at_threshold(args.rule, dyn.held, G_now, run.t, dyn.log_gain)
    message = zeno_message(fire, run.t - run.last, run.t, args.min_inter_event_time, dyn.held)
    if message:
        run.status, run.message = "zeno", message
        return False
    if run.n_events + int(fire.sum()) > args.max_events:
        i = int(np.argmax(fire))
        run.status, run.message = (
            "event_budget",
            (
                f"event budget of max_events={args.max_events} spent: agent "
                f"{i} at t = {run.t:.12g} of horizon {args.horizon:g}; raise "
                f"max_events to go on"
            ),
        )
        return False
    dyn.held = dyn.held.copy()
    dyn.held[fire] = -G_now[fire]
    run.fresh = fire
    run.last[fire] = run.t
    run.n_events += int(fire.sum())
    run.times.append(run.t)
    run.fired.append(fire.copy())
    dyn.record()
    return True


def _held_sq(dyn: Dynamics, rule: EventRule | PeriodicRule, gg: np.ndarray | None) -> np.ndarray | None:
    """``|u_i|^2`` as polynomials shaped like ``gg`` ``(n, K)`` (constant on the segment: column 0), for a rule
    with an input term (the margin rule); else None. In carried units, as ``|delta|^2`` and ``|g|^2``."""
    if gg is None or not isinstance(rule, EventRule) or not rule.has_input_term:
        return None
    out = np.zeros_like(gg)
    out[:, 0] = np.einsum("nd,nd->n", dyn.held, dyn.held)
    return out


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
    usq = np.einsum("nd,nd->n", held, held)
    fval = rule.combine(dsq, gsq, input_sq=usq) - decay
    size = (
        dsq + np.abs(np.broadcast_to(rule.c, (n,))) * gsq + np.abs(np.broadcast_to(rule.u_weight, (n,))) * usq + decay
    )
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
        message += (
            "; its gradient was exactly zero at its previous event while its neighbours "
            "moved, where a rule without a decay term fires at once (the modified rule's "
            "decay term prevents it)"
        )
    return message


@dataclass(frozen=True)
class SimulationArguments:
    """The arguments every exact simulator shares, checked (:func:`check_arguments`)."""

    formation: Formation
    rule: EventRule | PeriodicRule
    horizon: float  # (s)
    convergence_tol: float
    min_inter_event_time: float  # the Zeno floor (s)
    divergence_bound: float
    max_events: int
    p0: np.ndarray  # (n, d) initial positions
    on_zeno: str


def check_arguments(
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
    default_floor,
) -> SimulationArguments:
    """The arguments every exact simulator shares, checked; ``default_floor(formation)`` is the Zeno floor (s)
    used when ``min_inter_event_time`` is None."""
    f = resolve_formation(formation)
    rule = make_trigger(trigger, **trigger_params) if isinstance(trigger, str) else trigger
    if not isinstance(rule, (EventRule, PeriodicRule)):
        raise TypeError(f"trigger must be a name or an event rule, got {type(trigger).__name__}")
    if isinstance(trigger, (EventRule, PeriodicRule)) and trigger_params:
        raise TypeError(
            f"trigger parameters {sorted(trigger_params)} given with a ready-made rule; "
            f"build the rule with them instead"
        )
    rule.check_agents(f.n)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, float, np.floating, np.integer)):
        raise TypeError(f"horizon must be a number of seconds, got {horizon!r}")
    shown: object  # (the horizon, or a short form of an int too large to print)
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
    max_events = check_max_events(max_events, f.n)
    if not isinstance(on_zeno, str) or on_zeno not in ("flag", "raise"):
        raise ValueError(f"on_zeno must be 'flag' or 'raise', got {on_zeno!r}")
    if p0 is None:
        if f.initial_positions is None:
            raise ValueError(f"formation {f.name!r} has no initial_positions; pass p0 as an (n, d) array")
        p0 = f.initial_positions
    p = check_positions(p0, f.n, f.dim, "p0", f.graph)
    return SimulationArguments(
        f, rule, float(horizon), convergence_tol, min_inter_event_time, divergence_bound, max_events, p, on_zeno
    )


def roundoff_floor(p: np.ndarray, graph, distances: np.ndarray) -> np.ndarray:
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


def check_max_events(value, n: int) -> int:
    """``max_events`` as an int >= n (the t = 0 update is n events); refuses bools, floats, strings."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"max_events must be an int (a number of agent events), got {value!r} ({type(value).__name__})")
    if value < n:
        raise ValueError(f"max_events must be at least n = {n} (the update at t = 0 is n events), got {value}")
    return int(value)
