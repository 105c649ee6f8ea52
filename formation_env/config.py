"""The environment's configuration: :class:`EnvConfig`, every argument validated at construction.

Kept apart from :mod:`formation_env.engine` (which imports it back), so the
engine holds only the batched physics, observations and rewards.
"""

from __future__ import annotations

import numbers
import warnings
from dataclasses import dataclass, fields

import numpy as np

from .core import Formation, check_positions, distance_errors, normalized_errors, resolve_formation

__all__ = ["EnvConfig", "INIT_MODES", "REWARD_MODES", "OBSERVATION_MODES"]

#: Initial-condition names accepted by ``init``.
INIT_MODES = ("formation", "paper", "perturbed")
#: Reward modes: one shared team reward, or each agent's own.
REWARD_MODES = ("team", "local")
#: Observation forms: the raw measurement row, or the frame-invariant, scale-free
#: features of :mod:`formation_env.core.features` (the same size for every formation).
OBSERVATION_MODES = ("raw", "invariant")
#: How many times a perturbed start is redrawn before giving up (it is redrawn
#: when neighbours coincide or its error is already past the divergence bound).
_MAX_REDRAWS = 100


def _positive(name: str, value, *, integer: bool = False, allow_zero: bool = False):
    kind = numbers.Integral if integer else numbers.Real
    if isinstance(value, bool) or not isinstance(value, kind):
        raise TypeError(f"{name} must be {'an integer' if integer else 'a number'}, got {value!r}")
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'non-negative' if allow_zero else 'positive'} and finite, got {value!r}")
    return int(value) if integer else float(value)


@dataclass
class EnvConfig:
    """Every argument of the environment, validated. See ``FormationParallelEnv``."""

    formation: Formation | str = "double_tetrahedron"
    dt: float = 0.01
    max_cycles: int = 600
    init: str | np.ndarray | None = None
    init_noise: float = 0.3
    local_frames: bool = False
    observation: str = "raw"
    trigger_cost: float = 0.01
    time_cost: float = 0.25
    error_weight: float = 0.0
    divergence_penalty: float = 10.0
    reward_mode: str = "team"
    convergence_tol: float = 1e-3
    terminate_on_convergence: bool = False
    divergence_bound: float = 10.0
    render_mode: str | None = None

    @classmethod
    def from_kwargs(cls, **kwargs) -> "EnvConfig":
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(known))
        if unknown:
            raise TypeError(f"unknown argument(s) {', '.join(map(repr, unknown))}; known arguments: {', '.join(known)}")
        cfg = cls(**kwargs)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        self.formation = resolve_formation(self.formation)
        f = self.formation
        self.dt = _positive("dt", self.dt)
        self.max_cycles = _positive("max_cycles", self.max_cycles, integer=True)
        self.init_noise = _positive("init_noise", self.init_noise, allow_zero=True)
        for name in ("trigger_cost", "time_cost", "error_weight", "divergence_penalty"):
            setattr(self, name, _positive(name, getattr(self, name), allow_zero=True))
        self.convergence_tol = _positive("convergence_tol", self.convergence_tol)
        self.divergence_bound = _positive("divergence_bound", self.divergence_bound)
        episode_time_cost = self.time_cost * f.time_unit * self.dt * self.max_cycles
        if self.divergence_penalty < episode_time_cost:
            warnings.warn(
                f"divergence_penalty={self.divergence_penalty} is less than the time cost of a whole episode away from "
                f"the shape (time_cost * mean(d_k^2) * dt * max_cycles = {episode_time_cost:.3g}): diverging can "
                "then return more than never converging", UserWarning, stacklevel=4)
        if self.divergence_bound <= self.convergence_tol:
            raise ValueError(
                f"divergence_bound ({self.divergence_bound}) must exceed convergence_tol ({self.convergence_tol})"
            )
        for flag in ("local_frames", "terminate_on_convergence"):
            if not isinstance(getattr(self, flag), (bool, np.bool_)):
                raise TypeError(f"{flag} must be True or False, got {getattr(self, flag)!r}")
        if self.observation not in OBSERVATION_MODES:
            raise ValueError(f"unknown observation {self.observation!r}; expected one of {OBSERVATION_MODES}")
        if self.reward_mode not in REWARD_MODES:
            raise ValueError(f"unknown reward_mode {self.reward_mode!r}; expected one of {REWARD_MODES}")
        if self.render_mode not in (None, "human", "rgb_array"):
            raise ValueError(f"unknown render_mode {self.render_mode!r}; expected None, 'human' or 'rgb_array'")
        if self.init is None:
            self.init = "formation" if f.initial_positions is not None else "perturbed"
        if isinstance(self.init, str):
            if self.init not in INIT_MODES:
                raise ValueError(f"unknown init {self.init!r}; expected one of {INIT_MODES} or an (n, d) array")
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
            worst = np.abs(normalized_errors(distance_errors(start, f.graph, f.distances), f.distances)).max()
            if worst > self.divergence_bound:
                raise ValueError(
                    f"the initial condition is already diverged: max |e_k|/d_k^2 = {worst:.3g} exceeds "
                    f"divergence_bound={self.divergence_bound}"
                )
