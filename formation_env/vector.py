"""B independent copies of the environment as numpy arrays, reset on their own.

The same engine as :func:`formation_env.parallel_env` (which is a batch of one
over it), so both produce identical observations, rewards and terminations for
the same seeds.
"""

from __future__ import annotations

import numbers

import numpy as np
from gymnasium import spaces

from .view import EngineView

__all__ = ["FormationVecEnv", "AUTORESET_MODES"]

#: When a finished copy restarts: in the step it ended, or in the step after (gymnasium's names).
AUTORESET_MODES = ("same_step", "next_step")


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
    | ``final_state`` | (B, state_size) | ended | its last global state (rows where ``done``; present when any is) |
    | ``episode_metrics`` | list of B | ended | docs/model.md's metrics of each ended episode, else None |

    ``autoreset`` chooses when a copy whose episode ended starts its next one
    (the two modes of ``gymnasium.vector.AutoresetMode``):

    | ``autoreset`` | the step an episode ends returns | the step after it, for that copy |
    |---|---|---|
    | ``"same_step"`` (default) | the new episode's first observation (the last one in ``final_observation``) | an ordinary step of the new episode |
    | ``"next_step"`` | the ended episode's last observation (no ``final_*`` keys) | the reset: the action is ignored, the observation is the new episode's first, reward 0, not terminated or truncated, ``autoreset`` True |

    With ``"next_step"`` the infos of a copy that just ended describe the
    ended episode (``events``, ``error_norm``, ``converged`` at its end, and
    ``episode_metrics``), and there is one more key, ``autoreset`` ``(B,)``:
    this step was the copy's reset. Each copy draws its new start from its own
    generator in both modes, so for the same seeds and actions both modes
    give the same episodes (the reset steps of ``"next_step"`` removed). This
    is the mode gymnasium's vector API and RLlib expect.

    ``reset_copies(copies, seed=None)`` starts new episodes in some copies
    only (a boolean mask ``(B,)`` or indices) and returns their first
    observations ``(k, n, obs_dim)``; the other copies go on untouched, bit for
    bit. A batched wrapper whose framework decides when a finished copy
    restarts (TorchRL's partial ``reset``) uses ``autoreset="next_step"`` and
    calls it for the copies that ended: they then never take the discarded
    reset step. ``seed(seed)`` seeds the copies' generators without a reset.

    The arrays returned are fresh copies. ``observation_space`` /
    ``action_space`` are one agent's (``Box``, ``Discrete(2)``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, num_envs: int, autoreset: str = "same_step", **env_kwargs):
        if not isinstance(autoreset, str) or autoreset not in AUTORESET_MODES:
            raise ValueError(f"autoreset must be one of {', '.join(map(repr, AUTORESET_MODES))}, got {autoreset!r}")
        self.autoreset = autoreset
        self._bind_engine(num_envs, env_kwargs)
        self.num_envs = self._engine.num_envs
        self.n_agents = self.formation.n
        self.observation_space = self._observation_box()
        self.action_space = spaces.Discrete(2)
        self.state_space = spaces.Box(-np.inf, np.inf, (self._engine.state_size,), np.float64)
        self._renderer = None
        self._last_fired = np.ones((self.num_envs, self.n_agents), dtype=bool)
        # next_step mode: copies whose episode ended at the last step, to be reset at this one.
        self._pending = np.zeros(self.num_envs, dtype=bool)

    # --------------------------------------------------------------- seeding
    def _seeds(self, seed, copies: np.ndarray | None = None, what: str = "one per copy") -> list:
        """One seed per copy of ``copies`` (indices; None: every copy), every one checked before any is used
        (a refused seed then changes nothing): None gives Nones, an int s gives copy b ``s + b``, a sequence
        its own entries (None for a copy whose generator stays as it is). TypeError or ValueError name the
        bad seed."""
        idx = np.arange(self.num_envs) if copies is None else copies
        if seed is None:
            return [None] * idx.size
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            seeds = [int(seed) + int(b) for b in idx]
        elif isinstance(seed, (str, bytes, bool, np.bool_)) or not hasattr(seed, "__len__"):
            raise TypeError(f"seed must be None, an int or a sequence of {idx.size} ints, got {seed!r}")
        else:
            seeds = list(seed)
            if len(seeds) != idx.size:
                raise ValueError(f"seed must be an int or {idx.size} seeds ({what}), got {len(seeds)}")
        for s in seeds:
            if s is None:
                continue
            if isinstance(s, (bool, np.bool_)) or not isinstance(s, numbers.Integral):
                raise TypeError(f"seed must be None or a non-negative integer, got {s!r}")
            if s < 0:
                raise ValueError(f"seed must be None or a non-negative integer, got {s!r}")
        return seeds

    def seed(self, seed) -> None:
        """Seed every copy's generator (copy b with ``seed + b``, or ``seed[b]`` for a sequence) without
        starting new episodes: each copy's next start (and its sensing noise and dropout draws from now on)
        come from its new generator, so ``seed(s)`` then ``reset()`` is ``reset(seed=s)``. ``None`` changes
        nothing, and so does a None entry of a sequence (for its copy) or a refused sequence: every seed is
        checked before any is used."""
        for b, s in enumerate(self._seeds(seed)):
            if s is not None:
                self._engine.seed(b, s)

    def reset(self, seed=None, options=None):
        self.seed(seed)
        self._engine.reset(np.arange(self.num_envs))
        self._pending[:] = False
        self._last_fired[:] = True
        self._trail_restart()
        infos = self._current_infos()
        infos.update(done=np.zeros(self.num_envs, dtype=bool), episode_metrics=[None] * self.num_envs)
        if self.autoreset == "next_step":
            infos["autoreset"] = np.zeros(self.num_envs, dtype=bool)
        return self._engine.observe().copy(), infos

    def reset_copies(self, copies, seed=None) -> np.ndarray:
        """Start new episodes in some copies only; the others go on untouched.

        ``copies``: a boolean mask ``(B,)`` or a sequence of distinct copy indices. ``seed``: None (each copy
        draws its start from its own generator, as an autoreset does), an int (copy b is seeded with
        ``seed + b``, as :meth:`reset` seeds it) or one seed per copy reset, in the order given (None: that
        copy keeps its generator), all checked before any is used. Returns the
        new episodes' first observations, ``(k, n, obs_dim)`` float32 in the order of ``copies`` (a mask: in
        index order). A copy pending its ``"next_step"`` reset is reset here instead (its next step is an
        ordinary one). Bad copies raise TypeError (not a mask or integers) or ValueError (out of range,
        repeated, a mask of the wrong length), naming them.
        """
        idx = self._copy_indices(copies)
        if idx.size:
            for b, s in zip(idx, self._seeds(seed, idx, "one per copy reset")):
                if s is not None:
                    self._engine.seed(int(b), s)
            self._engine.reset(idx)
            self._pending[idx] = False
            self._last_fired[idx] = True
            if 0 in idx:
                self._trail_restart()
        return self._engine.observe(idx)[idx].copy()

    def _copy_indices(self, copies) -> np.ndarray:
        """``copies`` (a boolean mask of B or distinct indices) as an int64 array of indices, checked."""
        if isinstance(copies, (bool, np.bool_, str, bytes)) or not hasattr(copies, "__len__"):
            raise TypeError(
                f"copies must be a boolean mask of {self.num_envs} or a sequence of indices, got {copies!r}"
            )
        a = np.asarray(copies)
        if a.ndim != 1:
            raise ValueError(
                f"copies must be one-dimensional (a mask of {self.num_envs} or indices), got shape {a.shape}"
            )
        if a.dtype.kind == "b":
            if a.size != self.num_envs:
                raise ValueError(f"a mask of copies must have {self.num_envs} entries, got {a.size}")
            return np.flatnonzero(a)
        if a.size == 0:
            return np.zeros(0, dtype=np.int64)
        if a.dtype.kind not in "iu":
            raise TypeError(f"copies must be a boolean mask or integer indices, got {copies!r}")
        bad = a[(a < 0) | (a >= self.num_envs)]
        if bad.size:
            raise ValueError(f"copy index {int(bad[0])} out of range: there are {self.num_envs} copies")
        if np.unique(a).size != a.size:
            raise ValueError(f"copies must be distinct, got {a.tolist()}")
        return a.astype(np.int64)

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
        if self.autoreset == "next_step":
            return self._step_next(a)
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
        return (
            obs,
            rewards,
            np.repeat(terminated[:, None], n, axis=1),
            np.repeat(truncated[:, None], n, axis=1),
            infos,
        )

    def _step_next(self, a: np.ndarray):
        """One step in ``autoreset="next_step"`` mode (see the class docstring)."""
        eng = self._engine
        pending = self._pending.copy()
        idx = np.flatnonzero(pending)
        if idx.size:
            # The ended copies are stepped with the rest (the engine steps all
            # copies) and then restarted, so that step is discarded; a diverged
            # copy may hold huge or non-finite values, hence the errstate.
            a = a.copy()
            a[idx] = 0
            # The discarded step must not use up their random numbers (sensing noise and dropout
            # draw every step): their next episode is then the one same_step mode starts.
            saved = {int(b): eng.rngs[b].bit_generator.state for b in idx}
            with np.errstate(over="ignore", invalid="ignore"):
                rewards, terminated, truncated = eng.step(a)
            for i, state in saved.items():
                eng.rngs[i].bit_generator.state = state
            eng.reset(idx)
            rewards[idx] = 0.0
            terminated[idx] = False
            truncated[idx] = False
        else:
            rewards, terminated, truncated = eng.step(a)
        self._last_fired = a.astype(bool)
        self._last_fired[idx] = True
        done = terminated | truncated
        metrics: list[dict | None] = [None] * self.num_envs
        for b in np.flatnonzero(done):
            metrics[b] = eng.metrics(int(b))
        self._pending = done.copy()
        if pending[0]:
            self._trail_restart()
        else:
            self._trail_record()
        infos = self._current_infos()
        infos.update(done=done.copy(), episode_metrics=metrics, autoreset=pending)
        n = self.n_agents
        return (
            eng.observe().copy(),
            rewards,
            np.repeat(terminated[:, None], n, axis=1),
            np.repeat(truncated[:, None], n, axis=1),
            infos,
        )

    def _current_infos(self) -> dict:
        """The current-episode keys (for a copy just reset: its new episode's)."""
        eng = self._engine
        out = {
            "events": eng.events.copy(),
            "error_norm": eng.error_norms(),
            "converged": eng.worst <= self.config.convergence_tol,
        }
        if self.config.shield_margin:  # (B, n): the triggers the shield forced at the last step
            out["forced"] = eng.last_forced.copy()
        return out

    # ---------------------------------------------------------------- copies
    def copy_state(self, src, dst, source: FormationVecEnv | None = None) -> None:
        """Make the copies ``dst`` (an index or a sequence of indices, not ``src``) exact copies of copy ``src``.

        After the copy, each copy in ``dst`` is indistinguishable from ``src``: for the same actions it gives
        bit for bit the same observations, rewards, flags, infos, metrics and ``state()``, through episode ends
        (its generator is an independent one in ``src``'s exact state, so it draws the same next start). The
        engine's state (:meth:`FormationEngine.copy_state`) and this env's own per-copy arrays (the last
        triggers and, in ``"next_step"`` mode, the pending resets) are copied; copy 0's render trail restarts
        when copy 0 is overwritten. ``source``: another ``FormationVecEnv`` of the same configuration and
        autoreset mode to copy ``src`` from (default: this one), so that a batch can hold scratch copies of
        episodes that run elsewhere. Bad indices raise ValueError (out of range, or ``dst`` containing
        ``src``) or TypeError (not integers), naming them.
        """
        origin = self if source is None else source
        if not isinstance(origin, FormationVecEnv):
            raise TypeError(f"source must be a FormationVecEnv, got {type(origin).__name__}")
        if origin.autoreset != self.autoreset:
            raise ValueError(f"source has autoreset={origin.autoreset!r}, this env {self.autoreset!r}")
        eng = self._engine
        other = None if origin is self else origin._engine
        src, idx = eng.copy_indices(src, dst, other)
        eng.copy_state(src, idx, other)
        # (this env's per-copy arrays: every (B, ...) array __init__ allocates)
        self._last_fired[idx] = origin._last_fired[src]
        self._pending[idx] = origin._pending[src]
        if 0 in idx:
            self._trail_restart()

    # ----------------------------------------------------------------- views
    def state(self) -> np.ndarray:
        """``(B, 2 n d + 1)`` float64 global states (``3 n d + 1`` for the double integrator; see the engine's ``state``)."""
        self._engine.require_reset("state()")
        return self._engine.state()

    @property
    def positions(self) -> np.ndarray:
        """``(B, n, d)`` world positions (a copy)."""
        return self._engine.positions.copy()

    def metrics(self, index: int) -> dict:
        """docs/model.md's metrics of copy ``index``'s current episode so far."""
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
        return self._renderer.draw(
            self._engine.positions[0], self._last_fired[0], f"{self.formation.name}  copy 0  t = {t:.2f} s"
        )

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
