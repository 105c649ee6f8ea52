"""The paper's event functions, written once, batched over leading axes.

Every rule is ``f = |delta|^2 - c |g|^2 - b exp(-theta t)`` with the staleness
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

The centralized rule is the paper's ``||delta|| >= gamma ||R^T e||`` squared
(both sides are non-negative). Since ``f`` is linear in ``|delta|^2`` and
``|g|^2``, :meth:`EventRule.combine` applies equally to values and to the
polynomial coefficients the exact simulator builds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "EventRule",
    "PeriodicRule",
    "centralized",
    "distributed",
    "modified",
    "periodic",
    "threshold",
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


@dataclass(frozen=True)
class EventRule:
    """``f = |delta|^2 - c |g|^2 - b exp(-theta t)``; see the module docstring.

    Attributes:
        name: ``"centralized"``, ``"distributed"`` or ``"modified"``.
        team: True when the rule is evaluated on the stacked vectors and fires
            every agent at once (the centralized rule).
        c, b, theta: scalars or ``(n,)`` per-agent arrays.
        params: the paper's parameters the rule was built from.
    """

    name: str
    team: bool
    c: np.ndarray
    b: np.ndarray
    theta: np.ndarray
    params: dict

    @property
    def has_decay(self) -> bool:
        return bool(np.any(self.b != 0))

    def check_agents(self, n: int) -> None:
        for key, value in self.params.items():
            arr = np.asarray(value)
            if arr.ndim == 1 and len(arr) != n:
                raise ValueError(f"{self.name} trigger: {key} has {len(arr)} entries, the formation has {n} agents")

    def combine(self, delta_sq: np.ndarray, grad_sq: np.ndarray, axis: int = -1) -> np.ndarray:
        """The part of ``f`` that is linear in ``|delta|^2`` and ``|g|^2``.

        ``axis`` is the agent axis of the inputs (e.g. ``-2`` for ``(n, K)``
        polynomial coefficients). Team rules sum over it, keeping it as length 1.
        """
        c = np.expand_dims(np.asarray(self.c), tuple(range(1, -axis))) if np.ndim(self.c) else self.c
        out = delta_sq - c * grad_sq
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

    def value(self, delta_sq: np.ndarray, grad_sq: np.ndarray, t, per_agent: bool = False) -> np.ndarray:
        """``f`` for ``(..., n)`` squared norms at times ``t``; ``(..., n)``, or ``(..., 1)`` for team rules.

        ``t`` is ``(...)``, or ``(..., n)`` with ``per_agent=True``.
        """
        decay = self.decay(t, per_agent)
        if self.team and self.has_decay:  # pragma: no cover - no team rule has a decay term
            # (with a decay term, decay() gives an array or a numpy scalar, never the float 0.0)
            decay = decay.sum(axis=-1, keepdims=True)  # type: ignore[union-attr]
        return self.combine(np.asarray(delta_sq), np.asarray(grad_sq)) - decay

    def fires(self, delta: np.ndarray, grad: np.ndarray, t, per_agent: bool = False) -> np.ndarray:
        """Which agents fire, from ``(..., n, d)`` staleness and gradients: ``(..., n)`` bool.

        ``f >= 0`` with a non-zero staleness (the team's, for a team rule): an
        agent whose held input is already its gradient has nothing to update.

        ``t`` is ``(...)``, or each agent's own ``(..., n)`` with ``per_agent=True``.
        """
        delta_sq = np.einsum("...d,...d->...", delta, delta)
        grad_sq = np.einsum("...d,...d->...", grad, grad)
        f = self.value(delta_sq, grad_sq, t, per_agent)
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
