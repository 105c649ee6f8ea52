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
``RuntimeError``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvStepReturn

from .config import SETTABLE_FIELDS
from .observation import check_same_observations
from .vector import FormationVecEnv

__all__ = ["SB3FormationVecEnv", "SB3ConcatVecEnv", "SETTABLE"]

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


class SB3ConcatVecEnv(VecEnv):
    """Several :class:`SB3FormationVecEnv` side by side as one SB3 ``VecEnv`` (e.g. one per formation).

    The parts must share one observation space (``observation="invariant"``
    makes it the same for every formation) and action space. Slots are the
    parts' slots in order; ``seed(s)`` seeds part k's copies from
    ``s + (copies of the parts before k)``, so no two copies share a seed.
    ``get_attr`` / ``env_method`` answer per slot from the slot's own part;
    ``set_attr`` applies to every part.
    """

    def __init__(self, parts: list[SB3FormationVecEnv]):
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
