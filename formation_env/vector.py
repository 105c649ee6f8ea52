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
    observation is the new episode's first. Each key of ``infos`` describes one
    episode: the current-episode keys describe the episode the returned
    observation belongs to (for a copy that just ended: the new one, at its
    t = 0), and the ended episode is only in the ``final_*`` keys and
    ``episode_metrics`` (its ``events_per_agent``, ``final_error_norm`` and
    ``converged_at_end`` are the ended episode's ``events``, ``error_norm``
    and ``converged``):

    | key | shape | episode | meaning |
    |---|---|---|---|
    | ``events`` | (B, n) | current | events so far (1 for a copy just reset: its t = 0 event) |
    | ``error_norm`` | (B,) | current | ``||e||`` now |
    | ``converged`` | (B,) | current | converged now |
    | ``done`` | (B,) | ended | the copy's episode ended this step (and it was reset) |
    | ``final_observation`` | (B, n, obs_dim) | ended | its last observation (rows where ``done``; present when any is) |
    | ``final_state`` | (B, 2 n d + 1) | ended | its last global state (rows where ``done``; present when any is) |
    | ``episode_metrics`` | list of B | ended | DESIGN.md's metrics of each ended episode, else None |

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
        if isinstance(seed, (str, bytes, bool)) or not hasattr(seed, "__len__"):
            raise TypeError(f"seed must be None, an int or a sequence of {self.num_envs} ints, got {seed!r}")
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
        infos = self._current_infos()
        infos.update(done=np.zeros(self.num_envs, dtype=bool), episode_metrics=[None] * self.num_envs)
        return self._engine.observe().copy(), infos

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
        obs = eng.observe()
        ended = {"done": done.copy(), "episode_metrics": [None] * self.num_envs}
        if done.any():
            # The ended episodes' last words, taken before their copies restart.
            idx = np.flatnonzero(done)
            ended["final_observation"] = np.zeros((self.num_envs, self.n_agents, self.obs_size), np.float32)
            ended["final_state"] = np.zeros((self.num_envs, eng.state_size))
            ended["final_observation"][idx] = obs[idx]
            ended["final_state"][idx] = eng.state()[idx]
            for b in idx:
                ended["episode_metrics"][b] = eng.metrics(int(b))
            eng.reset(idx)
            obs = eng.observe(idx)  # only the restarted copies change
        if done[0]:
            self._trail_restart()
        else:
            self._trail_record()
        infos = self._current_infos()
        infos.update(ended)
        obs = obs.copy()
        n = self.n_agents
        return (obs, rewards, np.repeat(terminated[:, None], n, axis=1),
                np.repeat(truncated[:, None], n, axis=1), infos)

    def _current_infos(self) -> dict:
        """The current-episode keys (for a copy just reset: its new episode's)."""
        eng = self._engine
        return {
            "events": eng.events.copy(),
            "error_norm": eng.error_norms(),
            "converged": eng.worst <= self.config.convergence_tol,
        }

    # ----------------------------------------------------------------- views
    def state(self) -> np.ndarray:
        """``(B, 2 n d + 1)`` float64 global states."""
        self._engine.require_reset("state()")
        return self._engine.state()

    @property
    def positions(self) -> np.ndarray:
        """``(B, n, d)`` world positions (a copy)."""
        return self._engine.positions.copy()

    def metrics(self, index: int) -> dict:
        """DESIGN.md's metrics of copy ``index``'s current episode so far."""
        self._engine.require_reset("metrics()")
        return self._engine.metrics(index)

    def render(self):
        """An ``rgb_array`` frame of copy 0."""
        from .render import FormationRenderer

        self._engine.require_reset("render()")
        if self._renderer is None:
            self._renderer = FormationRenderer(self.formation, "rgb_array")
            self._renderer.record(self._engine.positions[0])
        t = self._engine.steps[0] * self.config.dt
        return self._renderer.draw(self._engine.positions[0], self._last_fired[0],
                                   f"{self.formation.name}  copy 0  t = {t:.2f} s")

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
