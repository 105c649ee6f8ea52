"""The environment's configuration: :class:`EnvConfig`, every argument validated at construction.

Kept apart from :mod:`formation_env.engine` (which imports it back), so the
engine holds only the batched physics, observations and rewards. Every bad
value is refused here, naming the argument, the value and what was expected,
so that nothing a user chose can fail later in ``reset()`` or ``step()``
(e.g. in an auto-reset after thousands of episodes):

- numbers must be real numbers (not strings, not booleans), finite, and
  within the ranges below; counts must be integers;
- flags must be ``True``/``False``; mode names must be exactly one of the
  listed strings;
- the reward coefficients are bounded together (:data:`MAX_STEP_REWARD`),
  so no accepted configuration gives a non-finite reward;
- a perturbed start never fails (:func:`perturbed_start`), whatever ``init_noise``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import os
import sys
import warnings
from dataclasses import dataclass, fields
from types import FrameType

import numpy as np

from .core import Formation, check_positions, distance_errors, normalized_errors, resolve_formation
from .core.dynamics import DAMPING_MODES, DYNAMICS_MODES, MAX_DAMPING, resolve_damping
from .core.features import check_features

__all__ = [
    "EnvConfig",
    "INIT_MODES",
    "REWARD_MODES",
    "OBSERVATION_MODES",
    "RENDER_MODES",
    "MAX_STEP_REWARD",
    "MAX_CYCLES",
    "MAX_DIVERGENCE_BOUND",
    "MAX_INIT_NOISE",
    "MAX_DAMPING",
    "MIN_SCALE",
    "MAX_SCALE",
    "MAX_STEP_UNITS",
    "MAX_SENSING_NOISE",
    "MAX_ACTUATION_DELAY",
    "OPTION_FIELDS",
    "SETTABLE_FIELDS",
    "parse_env_options",
    "perturbed_start",
]

#: Initial-condition names accepted by ``init``.
INIT_MODES = ("formation", "paper", "perturbed")
#: Reward modes: one shared team reward, or each agent's own.
REWARD_MODES = ("team", "local")
#: Observation forms: the raw measurement row, or the frame-invariant, scale-free
#: features of :mod:`formation_env.core.features` (the same size for every formation).
OBSERVATION_MODES = ("raw", "invariant")
#: Render modes accepted by ``render_mode``.
RENDER_MODES = (None, "human", "rgb_array")
#: How many times a perturbed start is redrawn before it is shrunk instead (it
#: is redrawn when neighbours coincide or its error is already past the
#: divergence bound; see :func:`perturbed_start`).
_MAX_REDRAWS = 100
#: Largest magnitude one step's reward may reach in the worst case: an event by
#: every agent, a step outside tolerance, the error term at the divergence bound
#: and the divergence penalty, all at once. Learners keep rewards and returns in
#: float32 (SB3's buffers); with :data:`MAX_CYCLES` steps an episode's return
#: stays below 1e15, far inside float32's range (3.4e38), so no accepted
#: configuration can give an infinite or NaN reward or return.
MAX_STEP_REWARD = 1e6
#: Longest accepted episode (steps). Far beyond any training run; it keeps the
#: step counters and episode returns (see :data:`MAX_STEP_REWARD`) finite.
MAX_CYCLES = 10**9
#: Largest accepted ``divergence_bound`` (on max_k |e_k| / d_k^2). A copy that is
#: not yet diverged then has squared distances of at most (1 + 1e12) d_k^2, which
#: float32 observations hold with 26 orders of magnitude to spare for the
#: formation's own scale (a larger bound only lets positions run off to
#: overflow before the episode ends).
MAX_DIVERGENCE_BOUND = 1e12
#: Largest accepted ``init_noise`` (std of the perturbation, in units of the mean
#: desired distance). Beyond a perturbation of a million mean distances a start
#: says nothing about the shape, and its squared distances approach float64's
#: precision limits relative to d_k^2.
MAX_INIT_NOISE = 1e6
# ``damping`` (``k_v = damping * sqrt(time_unit)``) is checked by :func:`.core.dynamics.resolve_damping`, the
# one check the exact simulators use too: positive, at most MAX_DAMPING (re-exported here), and, sampled at
# ``dt``, below the stability limit ``k_v * lambda * dt < 2`` (``lambda`` = 1 for absolute damping, the graph
# Laplacian's largest eigenvalue for relative damping): damping 100 at dt = 0.01 on the paper's scenario
# (20 relative) is the limit, past which even always-trigger diverges in a few steps.
#: Range of the desired distances the environment accepts (length units). Observations are float32
#: (normal from 1.2e-38 to 3.4e38, 7 digits), and their largest-ranging entry, the held input
#: ``|g_i| ~ |z| |e| ~ d^3 r^(3/2)`` (``r = |e_k| / d_k^2``; the double integrator's ``G_i`` scales the same
#: way), must stay normal from ``r = 1e-20`` (far past convergence) up to ``MAX_DIVERGENCE_BOUND = 1e12``:
#: ``d^3 * 1e18`` below 3.4e38 and ``d^3 * 1e-20`` above 1.2e-38 hold for d in [1e-6, 1e6]. Inside it a
#: formation scaled by s (dt by 1/s^2, 1/s for "double") gives the same invariant features and the same
#: decisions of the paper's rule (tested at both ends); measured, they first differ near s = 1e-15 and 1e13.
MIN_SCALE, MAX_SCALE = 1e-6, 1e6
#: Longest accepted step ``dt``, in the dynamics' own time units (``1 / time_unit`` for the single
#: integrator, ``1 / sqrt(time_unit)`` for the double; 0.25 s and 0.5 s on the paper's scenario, which
#: converges in about 10 of them): a million. The input an agent holds is bounded while the episode lives
#: (by the divergence bound), so over such a step the control effort ``|u|^2 dt`` and the distance the
#: agents run off stay far inside float64 (dt = 1e300 with time_cost = 0 made them inf).
MAX_STEP_UNITS = 1e6
#: Largest accepted ``sensing_noise``, in mean desired distances (the argument itself is in length units):
#: a measurement error this large against the shape says nothing about it (as for :data:`MAX_INIT_NOISE`).
MAX_SENSING_NOISE = MAX_INIT_NOISE
#: Largest accepted ``actuation_delay`` (steps): the delay line holds ``delay * n * d`` inputs per copy.
MAX_ACTUATION_DELAY = 100_000
#: A perturbed start is redrawn when two neighbours are closer than this
#: fraction of their desired distance (the gradient's direction is then
#: roundoff; the target itself, at d_k, always passes).
_COINCIDENT_FRACTION = 1e-9
#: Halvings, then bisection steps, of the fallback's shrink factor (see
#: :func:`perturbed_start`): 1100 halvings reach below float64's smallest
#: positive number, 60 bisections resolve the factor to float64 precision.
_SHRINK_HALVINGS, _SHRINK_BISECTIONS = 1100, 60


#: The arguments that may change after construction (between episodes: they are read at every step and
#: fix no array shape, cache or start): ``env.set_argument(name, value)`` (SB3: ``venv.set_attr``) validates
#: the change as at construction. Every other argument is fixed: build a new environment to change it.
SETTABLE_FIELDS = (
    "trigger_cost",
    "time_cost",
    "divergence_penalty",
    "error_weight",
    "reward_mode",
    "max_cycles",
    "convergence_tol",
    "terminate_on_convergence",
    "divergence_bound",
)


def read_only_message(name: str, value, owner: str) -> str:
    """Why ``owner.name = value`` is refused, and how to change the argument instead."""
    shown = f"{value!r:.60}"
    if name in SETTABLE_FIELDS:
        how = f"change it with env.set_argument({name!r}, {shown}) (validated as at construction; SB3: venv.set_attr)"
    else:
        how = (
            f"it is fixed at construction (it sets the physics, array shapes or caches): build a new environment "
            f"with {name}={shown}; settable after construction: {', '.join(SETTABLE_FIELDS)}"
        )
    return f"cannot assign {owner}.{name}: the environment's arguments are read-only after construction; {how}"


#: The environment arguments beyond the paper that ``env_options`` (``formation-env train``, ``evaluate``,
#: ``robustness``) may set: the dynamics and the sensing and actuation effects.
OPTION_FIELDS = (
    "dynamics",
    "damping",
    "damping_mode",
    "init_velocity_noise",
    "sensing_noise",
    "actuation_delay",
    "event_dropout",
    "input_bound",
    "shield_margin",
)


def parse_env_options(items) -> dict:
    """``("KEY=VALUE", ...)`` (or a dict) as environment keyword arguments, keys from :data:`OPTION_FIELDS`.

    A value is read as JSON when it is one (``0.01``, ``3``, ``null`` for None), else kept as a string
    (``double``); :class:`EnvConfig` then checks it. An unknown or repeated key is refused, with the closest
    known name.
    """
    import json

    if isinstance(items, dict):
        pairs = list(items.items())
    else:
        if isinstance(items, str):
            items = (items,)
        pairs = []
        for item in items:
            key, eq, text = str(item).partition("=")
            if not eq or not key:
                raise ValueError(f"an environment option is KEY=VALUE (e.g. sensing_noise=0.01), got {item!r}")
            try:
                value = json.loads(text)
            except ValueError:
                value = text
            pairs.append((key.strip(), value))
    out: dict = {}
    for key, value in pairs:
        if key not in OPTION_FIELDS:
            close = difflib.get_close_matches(key, OPTION_FIELDS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown environment option {key!r}{hint}; options: {', '.join(OPTION_FIELDS)}")
        if key in out:
            raise ValueError(f"environment option {key!r} given twice")
        out[key] = value
    return out


def _positive(name: str, value, *, integer: bool = False, allow_zero: bool = False, maximum=None):
    """``value`` as a float (or int), refused unless a real number (not a bool or a string), finite, positive
    (or zero with ``allow_zero``) and at most ``maximum`` (a named constant)."""
    kind = numbers.Integral if integer else numbers.Real
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, kind):
        what = "an integer" if integer else "a number"
        hint = "; strings are not parsed" if isinstance(value, str) else ""
        raise TypeError(f"{name} must be {what}, got {value!r} (type {type(value).__name__}{hint})")
    finite = True if integer else math.isfinite(float(value))
    if not finite or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'non-negative' if allow_zero else 'positive'} and finite, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be at most {maximum:g}, got {value!r}")
    # (an Integral when integer; typeshed's numbers.Real declares no __int__)
    return int(value) if integer else float(value)  # type: ignore[call-overload]


def _choice(name: str, value, options: tuple) -> None:
    """Refuse ``value`` unless it is exactly one of ``options`` (strings compared as strings, no coercion)."""
    ok = any(value is o for o in options if o is None) or (isinstance(value, str) and value in options)
    if not ok:
        close = difflib.get_close_matches(str(value).strip().lower(), [o for o in options if o is not None], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown {name} {value!r}; expected one of {options}{hint}")


def _flag(name: str, value) -> None:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r} (type {type(value).__name__})")


def _caller_stacklevel() -> int:
    """The ``stacklevel`` of the first frame outside this package (and dataclass-made code): a warning points
    at the user's line, however deep the construction path."""
    frame: FrameType | None
    level, frame = 1, sys._getframe(1)
    while frame is not None and (
        frame.f_globals.get("__name__", "").startswith("formation_env") or frame.f_code.co_filename.startswith("<")
    ):
        frame, level = frame.f_back, level + 1
    return level


def perturbed_start(formation: Formation, rng: np.random.Generator, noise: float, bound: float) -> np.ndarray:
    """A perturbed start of ``formation`` that is never past ``bound`` (max_k |e_k|/d_k^2) and has no
    coincident neighbours: ``(n, d)``.

    Up to ``_MAX_REDRAWS`` draws of the target plus Gaussian noise (std ``noise * scale``), the first that
    passes (rejection sampling: the noise conditioned on starting inside the bound). If all fail (an
    ``init_noise`` large against ``divergence_bound``), the last draw's perturbation is shrunk toward the
    target by the largest factor found by bisection that passes; the target itself (factor 0) always passes,
    so a reset never fails. Deterministic in ``rng``.
    """
    f = formation
    target = np.asarray(f.target_positions, dtype=np.float64)
    d_sq = f.distances**2

    def passes(p: np.ndarray) -> bool:
        with np.errstate(over="ignore", invalid="ignore"):
            e = distance_errors(p, f.graph, f.distances)
            lengths_sq = e + d_sq  # |z_k|^2 = e_k + d_k^2
            worst = np.abs(normalized_errors(e, f.distances)).max(initial=0.0)
            return bool(np.all(lengths_sq > (_COINCIDENT_FRACTION**2) * d_sq) and worst <= bound)

    for _ in range(_MAX_REDRAWS):
        p = f.perturbed_positions(rng, noise)
        if passes(p):
            return p
    delta = p - target
    hi = 1.0  # fails
    lo = 0.5
    for _ in range(_SHRINK_HALVINGS):
        if passes(target + lo * delta):
            break
        hi, lo = lo, lo / 2
    else:
        return target.copy()
    for _ in range(_SHRINK_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if passes(target + mid * delta):
            lo = mid
        else:
            hi = mid
    return target + lo * delta


@dataclass
class EnvConfig:
    """Every argument of the environment, validated. See ``FormationParallelEnv``."""

    # A Formation, a library name or a JSON path as an argument; validate() resolves it to the Formation.
    formation: Formation = "double_tetrahedron"  # type: ignore[assignment]
    dt: float = 0.01
    max_cycles: int = 600
    init: str | np.ndarray | None = None
    init_noise: float = 0.3
    local_frames: bool = False
    observation: str = "raw"
    # The invariant features the rows hold (observation="invariant" only): names from
    # formation_env.core.features.FEATURE_NAMES, in order; None: the six INVARIANT_FEATURES.
    features: tuple[str, ...] | None = None
    trigger_cost: float = 0.01
    time_cost: float = 0.25
    error_weight: float = 0.0
    divergence_penalty: float = 10.0
    reward_mode: str = "team"
    convergence_tol: float = 1e-3
    terminate_on_convergence: bool = False
    divergence_bound: float = 10.0
    render_mode: str | None = None
    # Dynamics (formation_env.core.dynamics): the paper's single integrator, or a double integrator.
    dynamics: str = "single"
    damping: float | None = None  # dimensionless; k_v = damping * sqrt(time_unit) (double; default 2, relative 0.4)
    damping_mode: str | None = None  # "absolute" | "relative" (double only; default "absolute")
    init_velocity_noise: float = 0.0  # std of initial velocities, in mean distances * sqrt(time_unit) (double)
    # Sensing and actuation effects (formation_env.core.effects), all off by default (the paper's setting).
    sensing_noise: float = 0.0  # std of each measured relative-position component (length units)
    actuation_delay: int = 0  # steps from an event to its input acting on the agent
    event_dropout: float = 0.0  # probability that a trigger fails (the input stays as it was)
    input_bound: float | None = None  # largest applied input norm (length/s; length/s^2 for "double")
    # The margin rule as a shield (docs/margin.md): 0 = off; sigma in (0, 1) forces a trigger whenever an agent's
    # held input no longer descends by that margin, -G_i . u_i <= sigma |G_i|^2, from what it measures.
    shield_margin: float = 0.0

    def __post_init__(self) -> None:
        self.validate()
        object.__setattr__(self, "_frozen", True)

    def __setattr__(self, name: str, value) -> None:
        # Read-only once validated: a field set afterwards would skip validation (config.dt = nan gave NaN
        # rewards) or leave the engine's caches stale (config.event_dropout = 0.5: KeyError at the next step).
        if self.__dict__.get("_frozen"):
            raise AttributeError(read_only_message(name, value, "config"))
        object.__setattr__(self, name, value)

    @classmethod
    def from_kwargs(cls, **kwargs) -> EnvConfig:
        """The config of these keyword arguments; an unknown one is refused with the closest known name."""
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(known))
        if unknown:
            close = [c for name in unknown for c in difflib.get_close_matches(name, known, n=1)]
            hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
            raise TypeError(
                f"unknown argument(s) {', '.join(map(repr, unknown))}; known arguments: {', '.join(known)}{hint}"
            )
        return cls(**kwargs)

    def validate(self) -> None:
        """Check and normalise every field (run at construction; on a built, read-only config it checks a
        copy)."""
        if self.__dict__.get("_frozen"):
            dataclasses.replace(self)
            return
        if not isinstance(self.formation, (Formation, str, os.PathLike)):
            raise TypeError(
                f"formation must be a Formation, a library name or a JSON path, got {self.formation!r} "
                f"(type {type(self.formation).__name__})"
            )
        self.formation = resolve_formation(self.formation)
        f = self.formation
        out = (f.distances < MIN_SCALE) | (f.distances > MAX_SCALE)
        if out.any():
            k = int(np.argmax(out))
            raise ValueError(
                f"formation {f.name!r} has desired distance d[{k}] = {f.distances[k]:.3g}, outside the "
                f"environment's range [{MIN_SCALE:g}, {MAX_SCALE:g}] where float32 observations hold it "
                "faithfully (the exact simulator takes any); rescale its length unit"
            )
        self.dt = _positive("dt", self.dt)
        unit = 1.0 / math.sqrt(f.time_unit) if self.dynamics == "double" else 1.0 / f.time_unit
        if self.dt > MAX_STEP_UNITS * unit:
            raise ValueError(
                f"dt must be at most MAX_STEP_UNITS = {MAX_STEP_UNITS:g} time units of the dynamics "
                f"({unit:.3g} s each for {f.name!r}), i.e. {MAX_STEP_UNITS * unit:.3g} s, got {self.dt!r}"
            )
        self.max_cycles = _positive("max_cycles", self.max_cycles, integer=True, maximum=MAX_CYCLES)
        self.init_noise = _positive("init_noise", self.init_noise, allow_zero=True, maximum=MAX_INIT_NOISE)
        for name in ("trigger_cost", "time_cost", "error_weight", "divergence_penalty"):
            setattr(self, name, _positive(name, getattr(self, name), allow_zero=True))
        self.convergence_tol = _positive("convergence_tol", self.convergence_tol)
        self.divergence_bound = _positive("divergence_bound", self.divergence_bound, maximum=MAX_DIVERGENCE_BOUND)
        self._check_reward_range()
        episode_time_cost = self.time_cost * f.time_unit * self.dt * self.max_cycles
        if self.divergence_penalty < episode_time_cost:
            warnings.warn(
                f"divergence_penalty={self.divergence_penalty} is less than the time cost of a whole episode away from "
                f"the shape (time_cost * mean(d_k^2) * dt * max_cycles = {episode_time_cost:.3g}): diverging can "
                "then return more than never converging",
                UserWarning,
                stacklevel=_caller_stacklevel(),
            )
        if self.divergence_bound <= self.convergence_tol:
            raise ValueError(
                f"divergence_bound ({self.divergence_bound}) must exceed convergence_tol ({self.convergence_tol})"
            )
        for flag in ("local_frames", "terminate_on_convergence"):
            _flag(flag, getattr(self, flag))
            setattr(self, flag, bool(getattr(self, flag)))  # (np.bool_ -> bool; only booleans get here)
        _choice("observation", self.observation, OBSERVATION_MODES)
        if self.features is not None:
            if self.observation != "invariant":
                raise ValueError(
                    f"features={self.features!r} selects invariant features: it needs observation='invariant' "
                    f"(got observation={self.observation!r})"
                )
            self.features = check_features(self.features)
        _choice("reward_mode", self.reward_mode, REWARD_MODES)
        _choice("render_mode", self.render_mode, RENDER_MODES)
        self._validate_dynamics_and_effects()
        if isinstance(self.init, (bool, np.bool_, numbers.Number)):
            raise TypeError(f"init must be one of {INIT_MODES}, None or an (n, d) array, got {self.init!r}")
        if self.init is None:
            self.init = "formation" if f.initial_positions is not None else "perturbed"
        if isinstance(self.init, str):
            _choice("init", self.init, INIT_MODES)
            if self.init in ("formation", "paper") and f.initial_positions is None:
                raise ValueError(
                    f"init={self.init!r} needs the formation's initial_positions, and {f.name!r} has none; "
                    "use init='perturbed' or pass an (n, d) array"
                )
            if self.init == "perturbed" and f.target_positions is None:
                raise ValueError(f"init='perturbed' needs the formation's target_positions, and {f.name!r} has none")
        else:
            self.init = check_positions(self.init, f.n, f.dim, "init", f.graph)
        if not isinstance(self.init, str) or self.init != "perturbed":
            start = f.initial_positions if isinstance(self.init, str) else self.init
            assert start is not None  # (init="formation" / "paper" were refused above without them)
            worst = np.abs(normalized_errors(distance_errors(start, f.graph, f.distances), f.distances)).max()
            if worst > self.divergence_bound:
                raise ValueError(
                    f"the initial condition is already diverged: max |e_k|/d_k^2 = {worst:.3g} exceeds "
                    f"divergence_bound={self.divergence_bound}"
                )

    @property
    def double(self) -> bool:
        """Whether the agents are double integrators."""
        return self.dynamics == "double"

    def _validate_dynamics_and_effects(self) -> None:
        f = self.formation
        _choice("dynamics", self.dynamics, DYNAMICS_MODES)
        self.init_velocity_noise = _positive(
            "init_velocity_noise", self.init_velocity_noise, allow_zero=True, maximum=MAX_INIT_NOISE
        )
        double_only = {
            "damping": self.damping,
            "damping_mode": self.damping_mode,
            "init_velocity_noise": self.init_velocity_noise or None,
        }
        if not self.double:
            given = [k for k, v in double_only.items() if v is not None]
            if given:
                raise ValueError(f"{', '.join(given)} apply only to dynamics='double' (got dynamics={self.dynamics!r})")
        else:
            self.damping_mode = "absolute" if self.damping_mode is None else self.damping_mode
            _choice("damping_mode", self.damping_mode, DAMPING_MODES)
            self.damping, _ = resolve_damping(self.damping, self.damping_mode, formation=f, dt=self.dt)
        self.sensing_noise = _positive(
            "sensing_noise", self.sensing_noise, allow_zero=True, maximum=MAX_SENSING_NOISE * f.scale
        )
        self.actuation_delay = _positive(
            "actuation_delay", self.actuation_delay, integer=True, allow_zero=True, maximum=MAX_ACTUATION_DELAY
        )
        self.event_dropout = _positive("event_dropout", self.event_dropout, allow_zero=True)
        if not self.event_dropout < 1.0:
            raise ValueError(
                f"event_dropout must be a probability below 1 (at 1 no trigger ever goes through), "
                f"got {self.event_dropout!r}"
            )
        if self.input_bound is not None:
            self.input_bound = _positive("input_bound", self.input_bound)
        self.shield_margin = _positive("shield_margin", self.shield_margin, allow_zero=True)
        if not self.shield_margin < 1.0:
            raise ValueError(
                f"shield_margin must be a margin sigma in (0, 1) (0: no shield), got {self.shield_margin!r}"
            )

    def _check_reward_range(self) -> None:
        """Refuse reward coefficients whose worst one-step reward exceeds :data:`MAX_STEP_REWARD`."""
        f = self.formation
        terms = {  # each term at its worst: every agent fires, outside tolerance, the error at the bound, diverged
            "trigger_cost": self.trigger_cost,
            "time_cost * dt * mean(d_k^2)": self.time_cost * self.dt * f.time_unit,
            "error_weight * divergence_bound * dt": self.error_weight * self.divergence_bound * self.dt,
            "divergence_penalty": self.divergence_penalty,
        }
        total = math.fsum(terms.values()) if all(map(math.isfinite, terms.values())) else math.inf
        if not total <= MAX_STEP_REWARD:
            detail = ", ".join(f"{k} = {v:.3g}" for k, v in terms.items())
            raise ValueError(
                f"the reward's worst one-step magnitude {total:.3g} exceeds MAX_STEP_REWARD = "
                f"{MAX_STEP_REWARD:g} ({detail}): lower the largest term (rewards must stay finite "
                "in float32 learners)"
            )
