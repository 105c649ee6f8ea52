"""B independent copies of the environment as numpy arrays, reset on their own.

The same engine as :func:`formation_env.parallel_env` (which is a batch of one
over it), so both produce identical observations, rewards and terminations for
the same seeds.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from .engine import EngineView

__all__ = ["FormationVecEnv"]


class FormationVecEnv(EngineView):
    """A batch of ``num_envs`` formation environments, stepped together.

    Same arguments and semantics as :class:`formation_env.FormationParallelEnv`
    (``**env_kwargs``), but arrays instead of dicts:

    - ``reset(seed=None)`` -> ``observations (B, n, obs_dim) float32, infos``;
      copy b is seeded with ``seed + b`` (or ``seed[b]`` for a sequence), so it
      replays exactly what ``parallel_env(...).reset(seed=seed + b)`` does.
    - ``step(actions (B, n) of 0/1)`` -> ``observations, rewards (B, n),
      terminations (B, n), truncations (B, n), infos``.

    A copy whose episode ends is reset in the same step (drawing from its own
    generator, as ``parallel_env.reset()`` without a seed does): the returned
    observation is the new episode's first, and ``infos`` carries the old
    one's end:

    | key | shape | meaning |
    |---|---|---|
    | ``events`` | (B, n) | events so far in the current episode |
    | ``error_norm`` | (B,) | ``||e||`` now |
    | ``converged`` | (B,) | converged now |
    | ``done`` | (B,) | the copy's episode ended this step (and it was reset) |
    | ``final_observation`` | (B, n, obs_dim) | the ended episode's last observation (rows where ``done``) |
    | ``final_state`` | (B, 2 n d + 1) | its last global state (rows where ``done``) |
    | ``episode_metrics`` | list of B | DESIGN.md's metrics of each ended episode, else None |

    The arrays returned are fresh copies. ``observation_space`` /
    ``action_space`` are one agent's (``Box``, ``Discrete(2)``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, num_envs: int, **env_kwargs):
        self._bind_engine(num_envs, env_kwargs)
        self.num_envs = self._engine.num_envs
        self.n_agents = self.formation.n
        self.observation_space = self._observation_box()
        self.action_space = spaces.Discrete(2)
        self.state_space = spaces.Box(-np.inf, np.inf, (self._engine.state_size,), np.float64)
        self._renderer = None
        self._last_fired = np.ones((self.num_envs, self.n_agents), dtype=bool)

    # --------------------------------------------------------------- seeding
    def _seeds(self, seed):
        if seed is None:
            return [None] * self.num_envs
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            return [int(seed) + b for b in range(self.num_envs)]
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"seed must be an int or {self.num_envs} seeds, got {len(seeds)}")
        return seeds

    def reset(self, seed=None, options=None):
        for b, s in enumerate(self._seeds(seed)):
            if s is not None:
                self._engine.seed(b, s)
        self._engine.reset(np.arange(self.num_envs))
        self._last_fired[:] = True
        self._trail_restart()
        return self._engine.observe().copy(), self._infos(np.zeros(self.num_envs, dtype=bool))

    # ------------------------------------------------------------------ step
    def _check_actions(self, actions) -> np.ndarray:
        a = np.asarray(actions)
        shape = (self.num_envs, self.n_agents)
        if a.shape != shape:
            raise ValueError(f"actions must have shape {shape} (copies, agents), got {a.shape}")
        if a.dtype.kind not in "biu":
            raise TypeError(f"actions must be integers 0 (hold) / 1 (trigger), got dtype {a.dtype}")
        if a.dtype.kind != "b" and (a.min() < 0 or a.max() > 1):
            bad = a[(a < 0) | (a > 1)][0]
            raise ValueError(f"actions must be 0 (hold) or 1 (trigger), got {bad}")
        return a

    def step(self, actions):
        a = self._check_actions(actions)
        eng = self._engine
        rewards, terminated, truncated = eng.step(a)
        self._last_fired = a.astype(bool)
        done = terminated | truncated
        infos = self._infos(done)
        obs = eng.observe()
        if done.any():
            idx = np.flatnonzero(done)
            infos["final_observation"][idx] = obs[idx]
            infos["final_state"][idx] = eng.state()[idx]
            for b in idx:
                infos["episode_metrics"][b] = eng.metrics(int(b))
            eng.reset(idx)
            obs = eng.observe(idx)  # only the restarted copies change
            infos["events"] = eng.events.copy()
        if done[0]:
            self._trail_restart()
        else:
            self._trail_record()
        obs = obs.copy()
        n = self.n_agents
        return (obs, rewards, np.repeat(terminated[:, None], n, axis=1),
                np.repeat(truncated[:, None], n, axis=1), infos)

    def _infos(self, done: np.ndarray) -> dict:
        eng = self._engine
        infos = {
            "events": eng.events.copy(),
            "error_norm": eng.error_norms(),
            "converged": eng.worst <= self.config.convergence_tol,
            "done": done.copy(),
            "episode_metrics": [None] * self.num_envs,
        }
        if done.any():
            infos["final_observation"] = np.zeros((self.num_envs, self.n_agents, self.obs_size), np.float32)
            infos["final_state"] = np.zeros((self.num_envs, eng.state_size))
        return infos

    # ----------------------------------------------------------------- views
    def state(self) -> np.ndarray:
        """``(B, 2 n d + 1)`` float64 global states."""
        return self._engine.state()

    @property
    def positions(self) -> np.ndarray:
        """``(B, n, d)`` world positions (a copy)."""
        return self._engine.positions.copy()

    def metrics(self, index: int) -> dict:
        """DESIGN.md's metrics of copy ``index``'s current episode so far."""
        return self._engine.metrics(index)

    def render(self):
        """An ``rgb_array`` frame of copy 0."""
        from .render import FormationRenderer

        if self._renderer is None:
            self._renderer = FormationRenderer(self.formation, "rgb_array")
            self._renderer.record(self._engine.positions[0])
        t = self._engine.steps[0] * self.config.dt
        return self._renderer.draw(self._engine.positions[0], self._last_fired[0],
                                   f"{self.formation.name}  copy 0  t = {t:.2f} s")

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
