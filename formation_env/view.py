"""What every wrapper of the engine (parallel, Gymnasium, vector) sets up the same way.

:class:`EngineView` binds a :class:`~formation_env.engine.FormationEngine` to an environment class: it
builds the configuration from the environment's keyword arguments, keeps those arguments read-only, and
gives the Gymnasium observation space. It lives apart from :mod:`formation_env.engine` so that the engine
holds only numpy arrays and needs no Gymnasium.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
from gymnasium import spaces

from .config import SETTABLE_FIELDS, EnvConfig, read_only_message
from .core.features import feature_bounds
from .engine import FormationEngine

if TYPE_CHECKING:  # (the environments import the renderer only once they render)
    from .render import FormationRenderer

__all__ = ["EngineView"]

#: The environment's argument names (``EnvConfig``'s fields): read-only attributes of every view.
_ARGUMENTS = frozenset(f.name for f in dataclasses.fields(EnvConfig))


class EngineView:
    """What every wrapper of the engine (parallel, Gymnasium, vector) sets up the same way.

    The environment's arguments are read-only after construction: assigning one (``env.dt = 0.02``) raises
    ``AttributeError`` saying how to change it (:meth:`set_argument` for :data:`SETTABLE_FIELDS`, else a new
    environment), where a plain attribute would silently change nothing. ``max_cycles`` stays
    assignable (PettingZoo's API test sets it), through :meth:`set_argument`.
    """

    #: Each environment sets it (None without a render_mode, or until the vector env first renders).
    _renderer: FormationRenderer | None

    def _bind_engine(self, num_envs: int, kwargs: dict) -> None:
        self.config = EnvConfig.from_kwargs(**kwargs)
        self._engine = FormationEngine(self.config, num_envs)
        self.formation = self.config.formation
        self.layout = self._engine.layout
        self.obs_size = self._engine.obs_size
        self.render_mode = self.config.render_mode
        self._arguments_fixed = True

    def __setattr__(self, name: str, value) -> None:
        if (
            name in _ARGUMENTS
            and self.__dict__.get("_arguments_fixed")
            and not isinstance(getattr(type(self), name, None), property)
        ):
            raise AttributeError(read_only_message(name, value, "env"))
        super().__setattr__(name, value)

    def set_argument(self, name: str, value) -> None:
        """Change a settable argument (:data:`SETTABLE_FIELDS`: the reward's coefficients, ``max_cycles``,
        the tolerances, ...), validated as at construction (a refused value changes nothing); it applies
        from the next step. The others fix the physics, array shapes or caches: build a new environment."""
        if name not in SETTABLE_FIELDS:
            raise AttributeError(read_only_message(name, value, "env"))
        config = dataclasses.replace(self.config, **{name: value})
        self.config = config
        self._engine.config = config

    @property
    def max_cycles(self) -> int:
        """Steps per episode; assignable (validated): ``env.max_cycles = 100``."""
        return self.config.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self.set_argument("max_cycles", value)

    def _observation_box(self, lead: tuple[int, ...] = ()) -> spaces.Box:
        """One agent's observation space (``lead`` prepends axes): unbounded raw rows, or the features' clip ranges."""
        if self.config.observation == "raw":
            return spaces.Box(-np.inf, np.inf, (*lead, self.obs_size), np.float32)
        shape = (*lead, self.obs_size)
        low, high = feature_bounds(self._engine.feature_names)
        return spaces.Box(
            np.broadcast_to(low, shape).astype(np.float32),
            np.broadcast_to(high, shape).astype(np.float32),
            dtype=np.float32,
        )

    def _trail_restart(self) -> None:
        """A new episode: the renderer's trail (of copy 0) starts again."""
        if self._renderer is not None:
            self._renderer.reset()
            self._renderer.record(self._engine.positions[0])

    def _trail_record(self) -> None:
        if self._renderer is not None:
            self._renderer.record(self._engine.positions[0])
