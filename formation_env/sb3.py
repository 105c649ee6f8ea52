"""Stable-Baselines3 adapter: one VecEnv slot per (copy, agent), for a shared policy.

Needs the ``train`` extra (stable-baselines3, torch)::

    from stable_baselines3 import PPO
    from formation_env.sb3 import SB3FormationVecEnv

    venv = SB3FormationVecEnv(num_envs=64, formation="double_tetrahedron", local_frames=True)
    model = PPO("MlpPolicy", venv).learn(200_000)

Every agent of every copy is one SB3 environment slot (``num_envs = B * n``,
slot ``b * n + i`` is agent i of copy b), so PPO trains one policy shared by
all agents on their local observations. Episodes end for all agents of a copy
together; the finished slots carry ``terminal_observation`` and
``TimeLimit.truncated`` (True when the episode was cut at ``max_cycles``
rather than terminated), so truncated episodes are bootstrapped. As in SB3's
own vector envs, a finished slot's info describes only the ended episode
(``terminal_observation``, ``TimeLimit.truncated``, ``episode_metrics``),
while the observation returned for it is the new episode's first; other
slots' infos are empty. ``step`` before the first ``reset`` raises
``RuntimeError``. A finished slot's info also names the ended episode's
formation (``formation``, its name) and its ``time_unit`` (so convergence
times can be read in dimensionless time, ``t * time_unit``).

:class:`SB3ResampledVecEnv` is one such part whose formation changes every
episode (a new random N-agent formation, ``random_2d:N:*``), to train one
policy on a distribution of formations; :class:`SB3ConcatVecEnv` puts parts
side by side.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvStepReturn

from .config import SETTABLE_FIELDS
from .core.formation import _is_int
from .core.library import random_family
from .observation import check_same_observations
from .vector import FormationVecEnv

__all__ = ["SB3FormationVecEnv", "SB3ResampledVecEnv", "SB3ConcatVecEnv", "SETTABLE", "RESAMPLE_STREAM"]

#: Arguments that may change between episodes (the rest fix array shapes or the start).
SETTABLE = SETTABLE_FIELDS


def _slot_actions(actions, num_slots: int) -> np.ndarray:
    """One action per slot, ``(num_slots,)`` (or ``(num_slots, 1)``), or a clear error."""
    a = np.asarray(actions)
    if a.shape not in ((num_slots,), (num_slots, 1)):
        raise ValueError(f"expected {num_slots} actions (one per slot), shape ({num_slots},); got shape {a.shape}")
    return a.reshape(num_slots)


class SB3FormationVecEnv(VecEnv):
    """``num_envs`` copies of the environment as ``num_envs * n`` SB3 slots."""

    def __init__(self, num_envs: int = 16, **env_kwargs):
        self.venv = FormationVecEnv(num_envs, **env_kwargs)
        self.copies = self.venv.num_envs
        self.n_agents = self.venv.n_agents
        self.render_mode = "rgb_array" if env_kwargs.get("render_mode") else None
        super().__init__(self.copies * self.n_agents, self.venv.observation_space, self.venv.action_space)
        self._actions: np.ndarray | None = None  # (copies, n), set by step_async
        self._seed: int | None = None

    # ------------------------------------------------------------------ core
    def reset(self):
        obs, _ = self.venv.reset(seed=self._seed)
        self._seed = None
        self._reset_seeds()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs.reshape(self.num_envs, -1)

    def seed(self, seed: int | None = None):
        """Seed the next reset: copy b gets ``seed + b``. Returns the slots' seeds."""
        self._seed = seed
        if seed is None:
            return [None] * self.num_envs
        return [seed + b for b in range(self.copies) for _ in range(self.n_agents)]

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = _slot_actions(actions, self.num_envs).reshape(self.copies, self.n_agents)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, terms, truncs, info = self.venv.step(self._actions)
        n = self.n_agents
        dones = (terms | truncs).reshape(-1)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if info["done"].any():
            for b in np.flatnonzero(info["done"]):
                truncated = bool(truncs[b, 0])
                for i in range(n):
                    slot = infos[b * n + i]
                    slot["terminal_observation"] = info["final_observation"][b, i]
                    slot["TimeLimit.truncated"] = truncated and not bool(terms[b, 0])
                    slot["episode_metrics"] = info["episode_metrics"][b]
                    slot["formation"] = self.venv.formation.name
                    slot["time_unit"] = self.venv.formation.time_unit
        return obs.reshape(self.num_envs, -1), rewards.reshape(-1).astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    # ----------------------------------------------------------- attributes
    def _slots(self, indices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """Attributes of the (shared) environment, one entry per requested slot."""
        value = getattr(self.venv, attr_name) if hasattr(self.venv, attr_name) else getattr(self.venv.config, attr_name)
        return [value for _ in self._slots(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an argument (e.g. ``trigger_cost``) for every copy.

        All slots share one configuration, so ``indices`` must cover them all.
        """
        if len(set(self._slots(indices))) != self.num_envs:
            raise ValueError("all slots share one configuration: set_attr applies to every slot (indices=None)")
        if attr_name not in SETTABLE:
            raise ValueError(f"cannot set {attr_name!r} after construction; settable: {', '.join(SETTABLE)}")
        self.venv.set_argument(attr_name, value)  # (validated; a refused value changes nothing)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call a method of the shared vector environment once; its result is given to each slot."""
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._slots(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._slots(indices)]

    def get_images(self):
        frame = self.venv.render()
        return [frame] + [None] * (self.num_envs - 1)

    def render(self, mode: str | None = None):
        """Copy 0 as an RGB array."""
        return self.venv.render()


#: Tag of a resampled part's generators, ``default_rng([seed + c, RESAMPLE_STREAM])``: a stream apart from the
#: ``default_rng(seed + c)`` that a fixed part's copy seeded ``seed + c`` draws its starts from.
RESAMPLE_STREAM = 0x5EED_F0A1


def _seed_range(formation_seeds) -> tuple[int, int]:
    """``(first, last)``, inclusive, of non-negative integers with first <= last, or a clear error."""
    if isinstance(formation_seeds, (str, bytes)) or not isinstance(formation_seeds, Sequence):
        raise TypeError(f"formation_seeds must be a pair (first, last) of integers, got {formation_seeds!r}")
    if len(formation_seeds) != 2 or not all(_is_int(s) for s in formation_seeds):
        raise ValueError(f"formation_seeds must be a pair (first, last) of integers, got {formation_seeds!r}")
    first, last = (int(s) for s in formation_seeds)
    if not 0 <= first <= last:
        raise ValueError(f"formation_seeds must satisfy 0 <= first <= last, got {formation_seeds!r}")
    return first, last


class SB3ResampledVecEnv(VecEnv):
    """``copies`` environments of a formation family ``"random_2d:N:*"`` / ``"random_3d:N:*"``, each on a new
    random N-agent formation every episode, as ``copies * N`` SB3 slots (slot ``c * N + i`` is agent i of
    copy c).

    Each copy is a one-copy :class:`FormationVecEnv`. When copy c's episode ends it is rebuilt on a new
    formation ``random_2d:N:S``, ``S`` drawn uniformly from ``formation_seeds = (first, last)`` (inclusive),
    and reset: the observation returned for its slots is the new formation's first, while the slots' infos
    describe the ended episode (``terminal_observation``, ``TimeLimit.truncated``, ``episode_metrics``, and
    ``formation`` / ``time_unit`` of the ended episode's formation), as in :class:`SB3FormationVecEnv`. Every
    :meth:`reset` starts every copy on a new formation. N and the dimension are fixed, so the slot count is,
    and with ``observation="invariant"`` the observation space too (it composes in :class:`SB3ConcatVecEnv`
    with fixed parts).

    Randomness: copy c draws its formation seeds and the seeds of its starts from its own generator,
    ``np.random.default_rng([seed + c, RESAMPLE_STREAM])``, so a copy's sequence of formations depends on the
    seed alone, not on the policy or on when the other copies' episodes end. ``seed(s)`` reseeds them at the
    next reset (SB3 does at the start of training); ``seed`` here is the one used until then (None: fresh
    entropy, not reproducible).

    ``dtau`` > 0: each formation's ``dt`` is ``dtau / time_unit`` (a step of ``dtau`` in dimensionless time
    ``t * mean(d_k^2)``), and ``env_kwargs`` give no ``dt``. ``set_attr`` applies to every copy, and to the
    copies built later. ``formations`` lists the copies' current formation names.
    """

    def __init__(
        self,
        spec: str,
        copies: int,
        formation_seeds: tuple[int, int],
        seed: int | None = None,
        dtau: float = 0.0,
        **env_kwargs,
    ):
        family = random_family(spec)
        if family is None:
            raise ValueError(f"spec must be a formation family random_2d:N:* or random_3d:N:*, got {spec!r}")
        if not _is_int(copies) or copies < 1:
            raise ValueError(f"copies must be a positive integer, got {copies!r}")
        if seed is not None and (not _is_int(seed) or seed < 0):
            raise ValueError(f"seed must be None or a non-negative integer, got {seed!r}")
        if isinstance(dtau, bool) or not isinstance(dtau, (int, float, np.integer, np.floating)):
            raise TypeError(f"dtau must be a number (0: every formation at dt), got {dtau!r}")
        if not (np.isfinite(dtau) and dtau >= 0):
            raise ValueError(f"dtau must be non-negative and finite (0: every formation at dt), got {dtau!r}")
        for key, why in (
            ("formation", f"the family {spec!r} chooses each episode's formation"),
            ("autoreset", "the copies restart in the step their episode ends, as SB3 expects"),
        ):
            if key in env_kwargs:
                raise ValueError(f"{key} cannot be given to SB3ResampledVecEnv: {why}")
        if dtau > 0 and "dt" in env_kwargs:
            raise ValueError(f"give dt ({env_kwargs['dt']!r}) or dtau ({dtau!r}), not both: dtau sets each dt")
        self.spec, self.kind = spec, spec.split(":")[0]
        self.dim, self.n_agents = family
        self.copies = int(copies)
        self.formation_seeds = _seed_range(formation_seeds)
        self.dtau = float(dtau)
        self._env_kwargs = dict(env_kwargs)
        self._settings: dict[str, Any] = {}
        self._rngs = self._generators(seed)
        self._seed: int | None = None  # set by seed(): the generators are rebuilt from it at the next reset
        self.envs: list[FormationVecEnv] = [None] * self.copies  # type: ignore[list-item]
        # The first episodes, built now (the spaces come from them) and used by the first reset.
        self._fresh: np.ndarray | None = np.stack([self._new_episode(c) for c in range(self.copies)])
        self._started = False
        self.render_mode = "rgb_array" if env_kwargs.get("render_mode") else None
        first = self.envs[0]
        super().__init__(self.copies * self.n_agents, first.observation_space, first.action_space)
        self._actions: np.ndarray | None = None  # (copies, n), set by step_async

    # ------------------------------------------------------------- episodes
    def _generators(self, seed: int | None) -> list[np.random.Generator]:
        if seed is None:
            return [np.random.default_rng() for _ in range(self.copies)]
        return [np.random.default_rng([seed + c, RESAMPLE_STREAM]) for c in range(self.copies)]

    def _new_episode(self, c: int) -> np.ndarray:
        """Copy ``c`` rebuilt on the next formation of its generator and reset; its first observation ``(n, obs)``."""
        from .core import resolve_formation

        rng = self._rngs[c]
        first, last = self.formation_seeds
        formation_seed = int(rng.integers(first, last + 1))
        start_seed = int(rng.integers(2**63))
        formation = resolve_formation(f"{self.kind}:{self.n_agents}:{formation_seed}")
        kwargs = dict(self._env_kwargs)
        if self.dtau > 0:
            kwargs["dt"] = self.dtau / formation.time_unit
        env = FormationVecEnv(1, formation=formation, **kwargs)
        for name, value in self._settings.items():
            env.set_argument(name, value)
        if self.envs[c] is not None:
            self.envs[c].close()
        self.envs[c] = env
        obs, _ = env.reset(seed=start_seed)
        return obs[0]

    @property
    def venv(self) -> FormationVecEnv:
        """Copy 0's current environment (what :class:`SB3ConcatVecEnv` compares observation layouts on)."""
        return self.envs[0]

    @property
    def formations(self) -> list[str]:
        """The copies' current formations, by name (``random_2d:N:SEED``)."""
        return [env.formation.name for env in self.envs]

    # ------------------------------------------------------------------ core
    def reset(self):
        if self._seed is not None:
            self._rngs = self._generators(self._seed)
            self._seed = None
            self._fresh = None
        if self._fresh is not None:
            obs, self._fresh = self._fresh, None
        else:
            obs = np.stack([self._new_episode(c) for c in range(self.copies)])
        self._started = True
        self._reset_seeds()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs.reshape(self.num_envs, -1)

    def seed(self, seed: int | None = None):
        """Seed the next reset: copy c's generator becomes ``default_rng([seed + c, RESAMPLE_STREAM])``.
        Returns the slots' seeds (``seed + c``)."""
        if seed is not None and (not _is_int(seed) or seed < 0):
            raise ValueError(f"seed must be None or a non-negative integer, got {seed!r}")
        self._seed = seed
        if seed is None:
            return [None] * self.num_envs
        return [seed + c for c in range(self.copies) for _ in range(self.n_agents)]

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = _slot_actions(actions, self.num_envs).reshape(self.copies, self.n_agents)

    def step_wait(self) -> VecEnvStepReturn:
        if not self._started or self._actions is None:
            raise RuntimeError("call reset() before step()")
        n = self.n_agents
        obs = np.empty((self.copies, n, self.envs[0].obs_size), dtype=np.float32)
        rewards = np.empty((self.copies, n), dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for c, env in enumerate(self.envs):
            o, r, terms, truncs, info = env.step(self._actions[c : c + 1])
            rewards[c] = r[0]
            obs[c] = o[0]
            if info["done"][0]:
                truncated = bool(truncs[0, 0]) and not bool(terms[0, 0])
                final, metrics = info["final_observation"][0], info["episode_metrics"][0]
                name, unit = env.formation.name, env.formation.time_unit
                for i in range(n):
                    infos[c * n + i] = {
                        "terminal_observation": final[i],
                        "TimeLimit.truncated": truncated,
                        "episode_metrics": metrics,
                        "formation": name,
                        "time_unit": unit,
                    }
                dones[c * n : (c + 1) * n] = True
                obs[c] = self._new_episode(c)
        self._actions = None
        return obs.reshape(self.num_envs, -1), rewards.reshape(-1), dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    # ----------------------------------------------------------- attributes
    def _copies_of(self, indices) -> list[int]:
        return [slot // self.n_agents for slot in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """An attribute of each requested slot's copy (its current environment, or that environment's config)."""
        out = []
        for c in self._copies_of(indices):
            env = self.envs[c]
            out.append(getattr(env, attr_name) if hasattr(env, attr_name) else getattr(env.config, attr_name))
        return out

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an argument (e.g. ``trigger_cost``) for every copy, now and in the copies built later."""
        if len(set(self._get_indices(indices))) != self.num_envs:
            raise ValueError("all slots share one configuration: set_attr applies to every slot (indices=None)")
        if attr_name not in SETTABLE:
            raise ValueError(f"cannot set {attr_name!r} after construction; settable: {', '.join(SETTABLE)}")
        self.envs[0].set_argument(attr_name, value)  # (validated first: a refused value changes nothing)
        for env in self.envs[1:]:
            env.set_argument(attr_name, value)
        self._settings[attr_name] = value

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Call a method of each requested slot's copy once; its result is given to each of the copy's slots."""
        copies = self._copies_of(indices)
        results = {c: getattr(self.envs[c], method_name)(*method_args, **method_kwargs) for c in dict.fromkeys(copies)}
        return [results[c] for c in copies]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self):
        frame = self.envs[0].render()
        return [frame] + [None] * (self.num_envs - 1)

    def render(self, mode: str | None = None):
        """Copy 0 as an RGB array."""
        return self.envs[0].render()


class SB3ConcatVecEnv(VecEnv):
    """Several :class:`SB3FormationVecEnv` / :class:`SB3ResampledVecEnv` side by side as one SB3 ``VecEnv`` (e.g.
    one per formation, and one per formation family).

    The parts must share one observation space (``observation="invariant"``
    makes it the same for every formation) and action space. Slots are the
    parts' slots in order; ``seed(s)`` seeds part k's copies from
    ``s + (copies of the parts before k)``, so no two copies share a seed.
    ``get_attr`` / ``env_method`` answer per slot from the slot's own part;
    ``set_attr`` applies to every part.
    """

    def __init__(self, parts: Sequence[SB3FormationVecEnv | SB3ResampledVecEnv]):
        parts = list(parts)
        if not parts:
            raise ValueError("SB3ConcatVecEnv needs at least one part")
        first = parts[0]
        check_same_observations([p.venv for p in parts])
        for p in parts[1:]:
            if p.observation_space != first.observation_space or p.action_space != first.action_space:
                raise ValueError(
                    f"all parts must share one observation and action space; got {first.observation_space} and "
                    f"{p.observation_space} (use observation='invariant' to mix formations)"
                )
        self.parts = parts
        self._bounds = np.cumsum([0] + [p.num_envs for p in parts])
        self.render_mode = first.render_mode
        super().__init__(int(self._bounds[-1]), first.observation_space, first.action_space)
        self._actions: np.ndarray | None = None  # (num_envs,), set by step_async

    def _part_slots(self, indices):
        """``(part, local slot)`` of each requested slot."""
        for slot in self._get_indices(indices):
            k = int(np.searchsorted(self._bounds, slot, side="right") - 1)
            yield self.parts[k], slot - int(self._bounds[k])

    def reset(self):
        obs = [p.reset() for p in self.parts]
        self.reset_infos = [info for p in self.parts for info in p.reset_infos]
        return np.concatenate(obs)

    def seed(self, seed: int | None = None):
        out, offset = [], 0
        for p in self.parts:
            out += p.seed(None if seed is None else seed + offset)
            offset += p.copies
        return out

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = _slot_actions(actions, self.num_envs)

    def step_wait(self):
        obs, rewards, dones, infos = [], [], [], []
        for k, p in enumerate(self.parts):
            p.step_async(self._actions[self._bounds[k] : self._bounds[k + 1]])
            o, r, d, i = p.step_wait()
            obs.append(o), rewards.append(r), dones.append(d), infos.extend(i)
        return np.concatenate(obs), np.concatenate(rewards), np.concatenate(dones), infos

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [p.get_attr(attr_name, [local])[0] for p, local in self._part_slots(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        if len(set(self._get_indices(indices))) != self.num_envs:
            raise ValueError("set_attr applies to every slot (indices=None)")
        for p in self.parts:
            p.set_attr(attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        return [
            p.env_method(method_name, *method_args, indices=[local], **method_kwargs)[0]
            for p, local in self._part_slots(indices)
        ]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self):
        return [img for p in self.parts for img in p.get_images()]
