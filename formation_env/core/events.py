"""The paper's event functions, written once, batched over leading axes.

Every rule is ``f = |delta|^2 - c |g|^2 - w |u|^2 - b exp(-theta t)`` with the staleness
``delta_i = g_i(t_h) - g_i(t)`` (``= -u_i - g_i(t)``) and the local gradient
``g_i``; an agent fires when ``f >= 0`` and ``delta_i != 0``. The second
condition changes nothing where ``g != 0`` (``f >= 0`` then forces
``|delta|^2 >= c |g|^2 > 0``, or ``>=`` the decay term); at an equilibrium
``g_i = delta_i = 0`` it says that no event is needed, since the update would
leave the input as it is (``0 >= c * 0`` would otherwise fire every step, or in
continuous time accumulate at once). See docs/simulator.md.

| rule | scope | c | b | theta |
|---|---|---|---|---|
| centralized(gamma) | team: sums over agents, all fire | gamma^2 | 0 | 0 |
| distributed(gamma, a) | each agent alone | gamma a (2 - a) | 0 | 0 |
| modified(gamma, a, v, theta) | each agent alone | gamma a (2 - a) | 2 a v | theta |
| threshold(c) | each agent alone | c^2 (any c > 0, no guarantee past the paper's bound) | 0 | 0 |
| margin(sigma, eps) | each agent alone | 1 - 2 sigma (and w = 1) | eps (0: the margin rule) | 0 |
| deadband(gamma, a, eps) | each agent alone | gamma a (2 - a) | eps (0: the distributed rule) | 0 |

``w`` (``u_weight``) is zero except for the margin rule, where ``u_i`` is the held input. The margin rule
fires when the held input no longer descends by a margin, ``-g_i . u_i <= sigma |g_i|^2``: with
``delta_i = -u_i - g_i``, ``g_i . u_i = (|delta_i|^2 - |g_i|^2 - |u_i|^2) / 2``, so that condition is
``|delta_i|^2 - (1 - 2 sigma) |g_i|^2 - |u_i|^2 >= 0``, a rule of the same form (``|u_i|^2`` is constant
between agent i's events). While no agent fires, ``dV/dt = sum_i g_i . u_i <= -sigma sum_i |g_i|^2``;
``sigma = (1 - gamma)(2 - a) / 2`` is the bound the paper's proof gives its distributed rule, whose
condition implies the margin's (so at that sigma the margin rule never fires before the paper's): see
docs/margin.md.

The offset rules (``eps > 0``, with ``theta = 0`` the decay term is the constant ``eps``) are meant for sensing
noise: the paper's threshold ``c |g_i|^2`` vanishes at the target, but a measured ``|delta_i|^2`` does not
(two noisy measurements of ``g_i``), so the homogeneous rules fire on most steps there. :func:`noise_floor`
gives the mean of that ``|delta_i|^2`` at the target per agent, and :func:`deadband_eps` the offset that makes a
false fire at the target rare (docs/noise.md). With ``eps = 0`` each is its homogeneous rule exactly.

The centralized rule is the paper's ``||delta|| >= gamma ||R^T e||`` squared
(both sides are non-negative). Since ``f`` is linear in ``|delta|^2`` and
``|g|^2``, :meth:`EventRule.combine` applies equally to values and to the
polynomial coefficients the exact simulator builds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .features import staleness_floor

__all__ = [
    "EventRule",
    "PeriodicRule",
    "centralized",
    "distributed",
    "modified",
    "periodic",
    "threshold",
    "margin",
    "paper_margin",
    "deadband",
    "noise_floor",
    "deadband_eps",
    "DEADBAND_KAPPA",
    "FALSE_FIRE_TARGET",
    "make_trigger",
    "check_real",
    "PAPER_PARAMETERS",
    "TRIGGER_NAMES",
]

#: The paper's Section V parameters, the default of each trigger.
PAPER_PARAMETERS = {
    "centralized": {"gamma": 0.6},
    "distributed": {"gamma": 0.8, "a": 0.6},
    "modified": {"gamma": 0.8, "a": 0.6, "v": 1.0, "theta": 10.0},
    "periodic": {"period": 0.01},  # not in the paper: the environment's default dt
    "threshold": {"c": 0.6},  # not in the paper: c is free (the paper's rule is c^2 = gamma a (2 - a) < 1)
    # not in the paper: the margin of its proof, sigma = (1 - gamma)(2 - a) / 2 at its gamma = 0.8, a = 0.6
    "margin": {"sigma": 0.14, "eps": 0.0},
    # not in the paper: its distributed rule plus a constant offset eps (0: the paper's rule exactly)
    "deadband": {"gamma": 0.8, "a": 0.6, "eps": 0.0},
}
TRIGGER_NAMES = tuple(PAPER_PARAMETERS)


def _numeric_array(name: str, value) -> np.ndarray:
    """``value`` as float64, refusing what only looks numeric: strings, booleans, objects.

    ``np.asarray("0.5", float)`` is 0.5 and ``True`` is 1.0; accepting either
    hides a mistake (a parameter read from text, a flag passed by position).
    """
    raw = np.asarray(value)
    mixed = isinstance(value, (list, tuple)) and any(isinstance(x, (str, bytes, bool, np.bool_)) for x in value)
    if raw.dtype.kind not in "iuf" or mixed or isinstance(value, (str, bytes, bool, np.bool_)):
        raise TypeError(f"{name} must be a number or an array of numbers, got {value!r} ({type(value).__name__})")
    return raw.astype(np.float64)


def check_real(
    name: str, value, *, low: float | None = None, inclusive: bool = False, allow_inf: bool = False
) -> float:
    """A scalar real parameter: a number (not a string or bool), not NaN, above ``low``.

    ``inclusive`` accepts ``low`` itself; ``allow_inf`` accepts ``+inf``.
    Raises ``TypeError``/``ValueError`` naming ``name`` and the value.
    """
    arr = _numeric_array(name, value)
    if arr.ndim:
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    x = float(arr)
    bad = np.isnan(x) or (np.isinf(x) and not (allow_inf and x > 0))
    if low is not None and not bad:
        bad = x < low if inclusive else x <= low
    if bad:
        what = "a number" if low is None else (f"{'>=' if inclusive else '>'} {low:g}")
        what += ", finite" if not allow_inf else " (inf allowed)"
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return x


def _param(name: str, value, low: float | None, high: float | None) -> np.ndarray:
    """A scalar or per-agent parameter, checked to lie in the open interval (low, high)."""
    arr = _numeric_array(name, value)
    if arr.ndim > 1:
        raise ValueError(f"{name} must be a scalar or a per-agent vector, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if low is not None:
        bad |= arr <= low
    if high is not None:
        bad |= arr >= high
    if bad.any():
        where = f"lie in ({low}, {high})" if high is not None else f"be greater than {low}"
        shown = value if arr.ndim == 0 else arr[bad][0]
        raise ValueError(f"{name} must {where}, got {shown}")
    return arr


def _offset(value) -> np.ndarray:
    """The offset ``eps`` of the deadband and margin rules: a scalar or per-agent vector, finite, ``>= 0``."""
    arr = _numeric_array("eps", value)
    if arr.ndim > 1:
        raise ValueError(f"eps must be a scalar or a per-agent vector, got shape {arr.shape}")
    bad = ~np.isfinite(arr) | (arr < 0)
    if bad.any():
        shown = value if arr.ndim == 0 else arr[bad][0]
        raise ValueError(f"eps must be a finite offset >= 0 (squared gradient units), got {shown}")
    return arr


@dataclass(frozen=True)
class EventRule:
    """``f = |delta|^2 - c |g|^2 - w |u|^2 - b exp(-theta t)``; see the module docstring.

    Attributes:
        name: the trigger's name (``"centralized"``, ``"distributed"``, ``"modified"``, ``"threshold"``,
            ``"margin"``, ``"deadband"``).
        team: True when the rule is evaluated on the stacked vectors and fires
            every agent at once (the centralized rule).
        c, b, theta: scalars or ``(n,)`` per-agent arrays.
        params: the parameters the rule was built from.
        u_weight: ``w``, the weight of the held input's ``|u|^2`` (the margin rule's 1; else 0).
    """

    name: str
    team: bool
    c: np.ndarray
    b: np.ndarray
    theta: np.ndarray
    params: dict
    u_weight: np.ndarray = field(default_factory=lambda: np.zeros(()))

    @property
    def has_decay(self) -> bool:
        return bool(np.any(self.b != 0))

    @property
    def has_input_term(self) -> bool:
        return bool(np.any(self.u_weight != 0))

    def check_agents(self, n: int) -> None:
        for key, value in self.params.items():
            arr = np.asarray(value)
            if arr.ndim == 1 and len(arr) != n:
                raise ValueError(f"{self.name} trigger: {key} has {len(arr)} entries, the formation has {n} agents")

    def combine(
        self, delta_sq: np.ndarray, grad_sq: np.ndarray, axis: int = -1, input_sq: np.ndarray | None = None
    ) -> np.ndarray:
        """The part of ``f`` that is linear in ``|delta|^2``, ``|g|^2`` and ``|u|^2``.

        ``axis`` is the agent axis of the inputs (e.g. ``-2`` for ``(n, K)``
        polynomial coefficients). Team rules sum over it, keeping it as length 1.
        ``input_sq`` (``|u|^2``, shaped as ``grad_sq``) is needed by a rule with an input term only.
        """
        c = np.expand_dims(np.asarray(self.c), tuple(range(1, -axis))) if np.ndim(self.c) else self.c
        out = delta_sq - c * grad_sq
        if self.has_input_term:
            if input_sq is None:
                raise ValueError(f"the {self.name} trigger needs the held inputs' |u|^2 (input_sq)")
            w = self.u_weight
            w = np.expand_dims(np.asarray(w), tuple(range(1, -axis))) if np.ndim(w) else w
            out = out - w * input_sq
        return out.sum(axis=axis, keepdims=True) if self.team else out

    def decay(self, t, per_agent: bool = False) -> np.ndarray | float:
        """``b exp(-theta t)`` (zero for rules without the decay term).

        ``t`` is ``(...)`` (one time for all agents), or ``(..., n)`` with
        ``per_agent=True`` (each agent's own clock, as a local policy reads it).
        """
        if not self.has_decay:
            return 0.0
        t = np.asarray(t, dtype=np.float64)
        return self.b * np.exp(-self.theta * (t if per_agent else t[..., None]))

    def decay_rows(self, t: np.ndarray, n: int, log_gain: float = 0.0) -> np.ndarray:
        """``b_i exp(log_gain - theta_i t_ik)`` for times ``t`` of shape ``(n, K)`` (one row per agent;
        ``log_gain`` is the simulator's power-of-two rescaling, 0 in true units)."""
        if not self.has_decay:
            return np.zeros_like(t)
        b = np.broadcast_to(self.b, (n,))[:, None]
        theta = np.broadcast_to(self.theta, (n,))[:, None]
        return b * np.exp(-theta * t + log_gain)

    def value(self, delta_sq: np.ndarray, grad_sq: np.ndarray, t, per_agent: bool = False, input_sq=None) -> np.ndarray:
        """``f`` for ``(..., n)`` squared norms at times ``t``; ``(..., n)``, or ``(..., 1)`` for team rules.

        ``t`` is ``(...)``, or ``(..., n)`` with ``per_agent=True``; ``input_sq`` is ``|u|^2`` ``(..., n)``
        (needed by a rule with an input term only).
        """
        decay = self.decay(t, per_agent)
        if self.team and self.has_decay:  # pragma: no cover - no team rule has a decay term
            # (with a decay term, decay() gives an array or a numpy scalar, never the float 0.0)
            decay = decay.sum(axis=-1, keepdims=True)  # type: ignore[union-attr]
        usq = None if input_sq is None else np.asarray(input_sq)
        return self.combine(np.asarray(delta_sq), np.asarray(grad_sq), input_sq=usq) - decay

    def fires(self, delta: np.ndarray, grad: np.ndarray, t, per_agent: bool = False) -> np.ndarray:
        """Which agents fire, from ``(..., n, d)`` staleness and gradients: ``(..., n)`` bool.

        ``f >= 0`` with a non-zero staleness (the team's, for a team rule): an
        agent whose held input is already its gradient has nothing to update.

        ``t`` is ``(...)``, or each agent's own ``(..., n)`` with ``per_agent=True``.
        """
        delta_sq = np.einsum("...d,...d->...", delta, delta)
        grad_sq = np.einsum("...d,...d->...", grad, grad)
        held = -(delta + grad) if self.has_input_term else None  # (delta = -u - g)
        input_sq = None if held is None else np.einsum("...d,...d->...", held, held)
        f = self.value(delta_sq, grad_sq, t, per_agent, input_sq=input_sq)
        stale = delta_sq.sum(axis=-1, keepdims=True) > 0 if self.team else delta_sq > 0
        return np.broadcast_to((f >= 0) & stale, delta_sq.shape)


@dataclass(frozen=True)
class PeriodicRule:
    """Time-triggered: every agent updates at ``t = k * period``."""

    period: float
    name: str = "periodic"

    @property
    def params(self) -> dict:
        return {"period": self.period}

    def check_agents(self, n: int) -> None:
        pass


def centralized(gamma: float = 0.6) -> EventRule:
    """The paper's centralized trigger ``||delta|| >= gamma ||R^T e||``, gamma in (0, 1)."""
    g = _param("gamma", gamma, 0.0, 1.0)
    if g.ndim:
        raise ValueError(f"the centralized trigger has one gamma for the team, got shape {g.shape}")
    return EventRule("centralized", True, g**2, np.zeros(()), np.zeros(()), {"gamma": float(g)})


def distributed(gamma: float = 0.8, a: float = 0.6) -> EventRule:
    """The paper's distributed trigger ``|delta_i|^2 >= gamma_i a_i (2 - a_i) |g_i|^2``."""
    g, a_ = _param("gamma", gamma, 0.0, 1.0), _param("a", a, 0.0, 1.0)
    return EventRule(
        "distributed", False, g * a_ * (2 - a_), np.zeros(()), np.zeros(()), {"gamma": g.tolist(), "a": a_.tolist()}
    )


def modified(gamma: float = 0.8, a: float = 0.6, v: float = 1.0, theta: float = 10.0) -> EventRule:
    """The distributed trigger with the decay term ``+ 2 a_i v_i exp(-theta_i t)``."""
    g, a_ = _param("gamma", gamma, 0.0, 1.0), _param("a", a, 0.0, 1.0)
    v_, th = _param("v", v, 0.0, None), _param("theta", theta, 0.0, None)
    return EventRule(
        "modified",
        False,
        g * a_ * (2 - a_),
        2 * a_ * v_,
        th,
        {"gamma": g.tolist(), "a": a_.tolist(), "v": v_.tolist(), "theta": th.tolist()},
    )


def threshold(c: float = 0.6) -> EventRule:
    """``|delta_i| >= c |g_i|`` for any ``c > 0``: the distributed rule without the paper's bound ``c < 1``.

    ``c^2 = gamma a (2 - a)`` is the paper's distributed trigger; past ``c = 1``
    no proof covers it (it can diverge), which is why it is a baseline to sweep.
    """
    c_ = _param("c", c, 0.0, None)
    return EventRule("threshold", False, c_**2, np.zeros(()), np.zeros(()), {"c": c_.tolist()})


def margin(sigma: float = PAPER_PARAMETERS["margin"]["sigma"], eps: float = 0.0) -> EventRule:
    """Fire when the held input no longer descends by a margin: ``-g_i . u_i <= sigma_i |g_i|^2``,
    sigma in (0, 1); as ``f`` (module docstring) ``|delta_i|^2 - (1 - 2 sigma_i) |g_i|^2 - |u_i|^2``.

    While no agent fires ``dV/dt <= -sigma sum_i |g_i|^2`` (single integrator; docs/margin.md). The default
    is the paper's sigma, :func:`paper_margin` of its gamma = 0.8, a = 0.6.

    ``eps >= 0`` (scalar or ``(n,)``, squared gradient units) is an offset for sensing noise: the rule fires
    when ``f >= eps_i``, i.e. when ``-g_i . u_i <= sigma_i |g_i|^2 - eps_i / 2`` (since
    ``|delta_i|^2 - (1 - 2 sigma) |g_i|^2 - |u_i|^2 = 2 (g_i . u_i + sigma |g_i|^2)``). It holds an input that
    descends by less than the margin, and, once ``sigma |g_i|^2 < eps_i / 2``, even one that ascends. The
    certificate ``dV/dt <= -sigma sum_i |g_i|^2`` then no longer holds near the target; what holds while no
    agent fires (same conditions) is ``dV/dt <= -sum_i (sigma |g_i|^2 - eps_i / 2)``: the margin's decrease as
    long as ``sum_i |g_i|^2`` is well above ``sum_i eps_i / (2 sigma)`` (at least half of it while
    ``sum_i |g_i|^2 >= sum_i eps_i / sigma``), an ultimate bound and not convergence below that
    (docs/noise.md). ``eps = 0`` is the margin rule exactly.
    """
    s = _param("sigma", sigma, 0.0, 1.0)
    off = _offset(eps)
    return EventRule(
        "margin",
        False,
        1.0 - 2.0 * s,
        off,
        np.zeros(()),
        {"sigma": s.tolist(), "eps": off.tolist()},
        u_weight=np.ones(()),
    )


def deadband(gamma: float = 0.8, a: float = 0.6, eps: float = 0.0) -> EventRule:
    """The paper's distributed trigger plus a constant offset: ``|delta_i|^2 >= gamma_i a_i (2 - a_i) |g_i|^2 +
    eps_i``, ``eps >= 0`` a scalar or ``(n,)`` per agent (squared gradient units).

    The offset is the decay term with ``theta = 0`` and ``b = eps``. Its threshold is never below the paper's,
    so in the same state it never fires where the paper's rule holds. ``eps = 0`` is the paper's rule exactly
    (the same rule: no decay term). For sensing noise, :func:`deadband_eps` gives ``eps`` from the noise level
    and the formation. No guarantee of the paper's carries over near the target: while it holds,
    ``|delta_i| < sqrt(c) |g_i| + sqrt(eps_i)``, so ``-g_i . u_i >= (1 - sqrt(c)) |g_i|^2 - sqrt(eps_i) |g_i|``:
    a descent at rate ``(1 - sqrt(c)) |g_i|^2`` only while ``|g_i|`` is well above ``sqrt(eps_i) / (1 - sqrt(c))``.
    """
    g, a_ = _param("gamma", gamma, 0.0, 1.0), _param("a", a, 0.0, 1.0)
    off = _offset(eps)
    return EventRule(
        "deadband",
        False,
        g * a_ * (2 - a_),
        off,
        np.zeros(()),
        {"gamma": g.tolist(), "a": a_.tolist(), "eps": off.tolist()},
    )


#: The false-fire probability per agent and step at the target that :func:`deadband_eps`'s default aims at.
FALSE_FIRE_TARGET = 1e-3
#: ``kappa`` with ``P(chi^2_1 >= kappa) = FALSE_FIRE_TARGET``: the chi-square(1) quantile 10.83 (docs/noise.md).
DEADBAND_KAPPA = 10.83


def noise_floor(formation, std: float) -> np.ndarray:
    """``(n,)``: the mean of ``|delta_i|^2`` at the target under sensing noise of std ``std`` per coordinate,
    ``8 std^2 sum_j d_ij^4`` (squared gradient units).

    Agent i measures each neighbour offset as ``r_j + n_j``, ``n_j ~ N(0, std^2 I_d)`` independent over slots
    and steps, and computes ``g_i = -sum_j (|r_j + n_j|^2 - d_ij^2)(r_j + n_j)``. At the target (``|r_j| =
    d_ij``), to first order in the noise, ``g_i = -2 sum_j (r_j . n_j) r_j``: Gaussian, mean 0, covariance
    ``4 std^2 sum_j d_ij^2 rhat_j rhat_j^T d_ij^2``, so ``E |g_i|^2 = 4 std^2 sum_j d_ij^4`` (in any
    dimension). The staleness ``delta_i = g_i(t_h) - g_i(t)`` differs two independent measurements: twice that.
    The terms dropped are smaller by a factor of order ``std^2 / d^2`` (docs/noise.md).
    """
    s = check_real("std", std, low=0.0, inclusive=True)
    graph = formation.graph
    d = np.asarray(formation.distances, dtype=np.float64)[graph.neighbour_edges]  # (n, D): agent i's d_ij per slot
    return staleness_floor(d, graph.mask, float(s))


def deadband_eps(formation, std: float, kappa: float = DEADBAND_KAPPA) -> np.ndarray:
    """``(n,)``: ``kappa * noise_floor(formation, std)``, the deadband's offset for sensing noise ``std``.

    At the target ``|delta_i|^2`` is (to first order) a weighted sum of chi-square(1) variables with total weight
    ``noise_floor``; the weights depend on the formation's directions. Its tail above ``kappa`` times its mean is
    largest when all the weight is on one direction (for thresholds above about 1.54 times the mean: Szekely
    and Bakirov 2003), so ``P(fire at the target) <= P(chi^2_1 >= kappa)``, whatever the formation and the
    dimension: 1e-3 at the default ``kappa`` (:data:`FALSE_FIRE_TARGET`). ``std = 0`` gives ``eps = 0``.
    """
    k = check_real("kappa", kappa, low=0.0, inclusive=True)
    return k * noise_floor(formation, std)


def paper_margin(gamma: float = 0.8, a: float = 0.6) -> float:
    """``sigma = (1 - gamma)(2 - a) / 2``: the margin the paper's proof guarantees its distributed rule at
    ``gamma``, ``a`` (Young's inequality with weight ``a`` and ``|delta_i|^2 < gamma a (2 - a) |g_i|^2``)."""
    g, a_ = _param("gamma", gamma, 0.0, 1.0), _param("a", a, 0.0, 1.0)
    return float((1.0 - g) * (2.0 - a_) / 2.0)


def periodic(period: float = PAPER_PARAMETERS["periodic"]["period"]) -> PeriodicRule:
    """Every agent updates every ``period`` seconds (default: the one ``make_trigger("periodic")`` uses)."""
    p = _param("period", period, 0.0, None)
    if p.ndim:
        raise ValueError(f"period must be a scalar, got shape {p.shape}")
    return PeriodicRule(float(p))


_BUILDERS: dict[str, Callable[..., EventRule | PeriodicRule]] = {
    "centralized": centralized,
    "distributed": distributed,
    "modified": modified,
    "periodic": periodic,
    "threshold": threshold,
    "margin": margin,
    "deadband": deadband,
}


def make_trigger(name: str | EventRule | PeriodicRule, **params) -> EventRule | PeriodicRule:
    """A trigger by name, the paper's parameters filling whatever is not given (a parameter given as None
    counts as not given: that is how the command line passes a flag left out)."""
    if isinstance(name, (EventRule, PeriodicRule)):
        return name
    if name not in _BUILDERS:
        raise ValueError(f"unknown trigger {name!r}; expected one of {', '.join(TRIGGER_NAMES)}")
    unknown = set(params) - set(PAPER_PARAMETERS[name])
    if unknown:
        raise TypeError(f"the {name} trigger takes {sorted(PAPER_PARAMETERS[name])}, got unknown {sorted(unknown)}")
    merged = {**PAPER_PARAMETERS[name], **{k: v for k, v in params.items() if v is not None}}
    return _BUILDERS[name](**merged)
