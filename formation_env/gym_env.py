"""A single-agent Gymnasium view: one decision-maker for all agents."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .render import FormationRenderer
from .view import EngineView

__all__ = ["FormationGymEnv"]


class FormationGymEnv(EngineView, gym.Env):
    """Centralized event triggering: one policy decides for every agent.

    Same dynamics, arguments, observations and episode ends as
    :class:`formation_env.FormationParallelEnv` (see its docstring), seen by one
    decision-maker:

    - Action Space: ``MultiBinary(n)``; entry i is agent i's trigger (1) / hold (0).
    - Observation Space: ``Box(-inf, inf, (n, obs_dim), float32)``: every
      agent's observation, row i being agent i's.
    - Rewards: the mean of the agents' rewards (with the default team reward,
      the team reward itself).
    - ``info`` holds ``events`` ``(n,)``, ``error_norm``, ``max_normalized_error``,
      ``converged``, ``time``; at the episode's end also ``episode_metrics``.

    ``step`` before the first ``reset`` raises ``RuntimeError``.

    Registered as ``formation_env/Formation-v0`` when :mod:`formation_env` is
    imported. A process that has not imported it (a ``SubprocVecEnv`` worker
    started by spawn or forkserver, e.g. from a notebook or under pytest) does
    not know that id: Gymnasium 1.x loads no plugin entry points. Use
    ``gymnasium.make("formation_env:formation_env/Formation-v0")`` there (the
    ``module:`` prefix imports the package first), or pass the class itself
    (``make_vec_env(FormationGymEnv, ...)``).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 30}

    def __init__(self, **kwargs):
        self._bind_engine(1, kwargs)
        n = self.formation.n
        self.observation_space = self._observation_box((n,))
        self.action_space = spaces.MultiBinary(n)
        self._renderer = FormationRenderer(self.formation, self.render_mode) if self.render_mode else None
        self._last_fired = np.ones(n, dtype=bool)
        self._finished = False  # the episode ended: step() refuses until reset(), like the parallel env

    def _info(self) -> dict:
        per_agent = self._engine.agent_info(0)
        info = {k: v for k, v in per_agent[0].items() if k != "events"}
        info["events"] = np.array([a["events"] for a in per_agent])
        return info

    def reset(self, *, seed=None, options=None):
        if seed is not None:  # (checked first: ValueError / TypeError naming the seed, not gymnasium.error.Error)
            self._engine.seed(0, seed)
        super().reset(seed=seed)
        self._engine.reset([0])
        self._finished = False
        self._last_fired[:] = True
        self._trail_restart()
        return self._engine.observe()[0].copy(), self._info()

    def step(self, action):
        if self._finished:
            raise RuntimeError("step() called on a finished episode (terminated or truncated); call reset() first")
        a = np.asarray(action)
        n = self.formation.n
        if a.shape != (n,) or a.dtype.kind not in "biu":
            raise TypeError(f"action must be an integer array of shape ({n},) of 0/1, got {action!r}")
        if np.any((a != 0) & (a != 1)):
            raise ValueError(f"action entries must be 0 (hold) or 1 (trigger), got {a.tolist()}")
        rewards, terminated, truncated = self._engine.step(a[None].astype(np.int64))
        self._last_fired = a.astype(bool)
        info = self._info()
        if terminated[0] or truncated[0]:
            info["episode_metrics"] = self._engine.metrics(0)
            self._finished = True
        self._trail_record()
        if self.render_mode == "human":
            self.render()
        obs = self._engine.observe()[0].copy()
        return obs, float(rewards[0].mean()), bool(terminated[0]), bool(truncated[0]), info

    def render(self):
        if self._renderer is None:
            gym.logger.warn("render() called without a render_mode")
            return None
        self._engine.require_reset("render()")
        t = self._engine.steps[0] * self.config.dt
        return self._renderer.draw(self._engine.positions[0], self._last_fired, f"{self.formation.name}  t = {t:.2f} s")

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
