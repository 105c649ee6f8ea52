"""Ray RLlib adapters (new API stack): a batched vector env for a shared policy, and a MultiAgentEnv.

Needs the ``rllib`` extra (``ray[rllib]``, torch; RLlib pins gymnasium)::

    from ray.rllib.algorithms.ppo import PPOConfig
    from formation_env.rllib import SLOTS_ENV, register_envs

    register_envs()
    n = 5  # agents of the formation
    config = (PPOConfig()
              .environment(SLOTS_ENV, env_config={"formation": "double_tetrahedron", "observation": "invariant"})
              .env_runners(num_env_runners=2, num_envs_per_env_runner=16 * n,  # 16 copies per runner
                           gym_env_vectorize_mode="vector_entry_point"))
    algo = config.build_algo()

- :class:`FormationSlotVectorEnv` (registered as :data:`SLOTS_ENV`): a
  ``gymnasium.vector.VectorEnv`` with one slot per (copy, agent) over
  :class:`~formation_env.vector.FormationVecEnv` in its ``next_step``
  autoreset mode (what gymnasium and RLlib expect). To RLlib it is a
  single-agent env, so one RLModule is shared by every agent: the fast path.
  RLlib's ``num_envs_per_env_runner`` counts *slots*, so it must be a multiple
  of the agents (``copies * n``).
- :class:`FormationMultiAgentEnv` (registered as :data:`MULTI_AGENT_ENV`): a
  ``MultiAgentEnv`` over :func:`formation_env.parallel_env` for per-agent or
  grouped policies, with ordered ``possible_agents``, the
  ``observation_spaces`` / ``action_spaces`` dicts and a working ``render()``
  (RLlib's stock ``ParallelPettingZooEnv`` orders agents from a set, sets
  neither dict and calls ``render(render_mode)``).

Both are built from RLlib's ``env_config``: the environment arguments of
:func:`formation_env.parallel_env`, plus for the slot env ``copies`` or
RLlib's ``num_envs`` (slots), ``parts`` (a list of argument dicts, one per
formation, side by side: their observation spaces must agree, e.g.
``observation="invariant"``) and ``features`` (the invariant features each
part's rows hold, in that order: EnvConfig's ``features``, the six's subsets
or the optional ones of :mod:`formation_env.core.features`).

Seeding: RLlib seeds env runner w with ``seed + w``. The slot env seeded with
``s`` seeds its copy c (over all parts, in order) with ``s * copies_total + c``,
so different runners never share a seed (``FormationVecEnv``'s ``s + c`` would
overlap between runners ``s`` and ``s + 1``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = [
    "FormationSlotVectorEnv",  # noqa: F822 (built on first access by the module __getattr__: needs ray)
    "FormationMultiAgentEnv",  # noqa: F822 (likewise)
    "make_slot_vector_env",
    "make_multi_agent_env",
    "register_envs",
    "SLOTS_ENV",
    "MULTI_AGENT_ENV",
    "slot_seeds",
]

#: Names the two adapters are registered under (``ray.tune.register_env``) by :func:`register_envs`.
SLOTS_ENV = "formation_env_slots"
MULTI_AGENT_ENV = "formation_env_multi_agent"


def slot_seeds(seed: int, copies_total: int) -> range:
    """The seeds of the copies of a slot env (all parts, in order) reset with ``seed``."""
    return range(int(seed) * copies_total, (int(seed) + 1) * copies_total)


def _plain(config: Mapping | None) -> dict:
    """``env_config`` (RLlib's ``EnvContext`` is a dict) as a plain dict, checked."""
    if config is None:
        return {}
    if not isinstance(config, Mapping):
        raise TypeError(f"env_config must be a dict of environment arguments, got {type(config).__name__}")
    return dict(config)


def _make_slot_class():
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode

    from .observation import check_same_observations
    from .vector import FormationVecEnv

    class FormationSlotVectorEnv(gym.vector.VectorEnv):
        """``copies`` copies of each part as ``copies * sum(n)`` gymnasium vector slots (next-step autoreset).

        Slot ``offset_k + c * n_k + i`` is agent i of copy c of part k. Every
        agent of a copy ends together. Infos (gymnasium's dict-of-arrays form)
        per slot: ``copy`` (over all parts), ``agent``, ``events``,
        ``error_norm``, ``converged``, ``autoreset`` (this step was the slot's
        reset) and, masked by ``_episode_metrics``, the ended episode's
        ``episode_metrics`` (docs/model.md's names; the same dict in each of the
        copy's slots) in the step its episode ends.
        """

        metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

        def __init__(self, copies: int = 16, parts: list[dict] | None = None, features=None, **env_kwargs):
            if parts is None:
                parts = [env_kwargs]
            elif env_kwargs:
                raise TypeError(
                    f"give the environment arguments in parts or as keywords, not both (got "
                    f"{sorted(env_kwargs)} besides parts)"
                )
            if not isinstance(parts, (list, tuple)) or not parts or not all(isinstance(p, Mapping) for p in parts):
                raise TypeError(f"parts must be a non-empty list of environment-argument dicts, got {parts!r}")
            if features is not None:  # (each part computes them: EnvConfig's features, checked by name there)
                features = (features,) if isinstance(features, str) else tuple(features)
                parts = [{**dict(p), "features": features} for p in parts]
            self.parts = [FormationVecEnv(copies, autoreset="next_step", **dict(p)) for p in parts]
            first = self.parts[0]
            check_same_observations(self.parts)
            for p in self.parts[1:]:
                if p.observation_space != first.observation_space:
                    raise ValueError(
                        f"all parts must share one observation space; got {first.observation_space} and "
                        f"{p.observation_space} (use observation='invariant' to mix formations)"
                    )
            self.copies = first.num_envs
            self.copies_total = self.copies * len(self.parts)
            box = first.observation_space
            self.features = features
            self._bounds = np.cumsum([0] + [p.num_envs * p.n_agents for p in self.parts])
            self.num_envs = int(self._bounds[-1])
            self.single_observation_space = box
            self.single_action_space = spaces.Discrete(2)
            self.observation_space = gym.vector.utils.batch_space(box, self.num_envs)
            self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
            self.render_mode = "rgb_array"
            self._copy = np.concatenate(
                [np.repeat(np.arange(p.num_envs), p.n_agents) + k * self.copies for k, p in enumerate(self.parts)]
            )
            self._agent = np.concatenate([np.tile(np.arange(p.n_agents), p.num_envs) for p in self.parts])

        def _obs(self, rows: list[np.ndarray]) -> np.ndarray:
            obs = np.concatenate([r.reshape(-1, r.shape[-1]) for r in rows])
            return obs

        def _infos(self, infos: list[dict]) -> dict:
            def per_slot(key):
                return np.concatenate(
                    [
                        np.repeat(np.asarray(i[key]), p.n_agents, axis=0).reshape(-1)
                        if np.ndim(i[key]) == 1
                        else np.asarray(i[key]).reshape(-1)
                        for i, p in zip(infos, self.parts)
                    ]
                )

            out = {
                "copy": self._copy.copy(),
                "agent": self._agent.copy(),
                "events": per_slot("events"),
                "error_norm": per_slot("error_norm"),
                "converged": per_slot("converged"),
            }
            out["autoreset"] = per_slot("autoreset")
            per_copy = []
            for i, p in zip(infos, self.parts):  # one entry per copy, repeated over its agents as arrays
                ms = np.empty(p.num_envs, dtype=object)
                ms[:] = i["episode_metrics"]
                per_copy.append(np.repeat(ms, p.n_agents))
            metrics = np.concatenate(per_copy)
            out["episode_metrics"] = metrics
            out["_episode_metrics"] = metrics != None  # noqa: E711 (elementwise on an object array)
            return out

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
                raise TypeError(f"seed must be None or a non-negative int, got {seed!r}")
            results = []
            for k, p in enumerate(self.parts):
                s = (
                    None
                    if seed is None
                    else [slot_seeds(seed, self.copies_total)[k * self.copies + c] for c in range(self.copies)]
                )
                results.append(p.reset(seed=s))
            return self._obs([o for o, _ in results]), self._infos([i for _, i in results])

        def step(self, actions):
            a = np.asarray(actions)
            if a.shape not in ((self.num_envs,), (self.num_envs, 1)):
                raise ValueError(f"actions must have shape ({self.num_envs},) (one per slot), got {a.shape}")
            a = a.reshape(self.num_envs)
            results = [
                p.step(a[self._bounds[k] : self._bounds[k + 1]].reshape(p.num_envs, p.n_agents))
                for k, p in enumerate(self.parts)
            ]
            obs = self._obs([r[0] for r in results])
            rewards = np.concatenate([r[1].reshape(-1) for r in results]).astype(np.float32)
            terms = np.concatenate([r[2].reshape(-1) for r in results])
            truncs = np.concatenate([r[3].reshape(-1) for r in results])
            return obs, rewards, terms, truncs, self._infos([r[4] for r in results])

        def render(self):
            """An ``rgb_array`` frame of copy 0 of the first part."""
            return self.parts[0].render()

        def close_extras(self, **kwargs):
            for p in getattr(self, "parts", ()):  # (also when the constructor failed)
                p.close()

    return FormationSlotVectorEnv


def _make_multi_agent_class():
    from ray.rllib.env.multi_agent_env import MultiAgentEnv

    from .parallel import parallel_env

    class FormationMultiAgentEnv(MultiAgentEnv):
        """:func:`formation_env.parallel_env` as an RLlib ``MultiAgentEnv`` (new API stack).

        ``possible_agents`` and ``agents`` are ``agent_0 .. agent_{n-1}`` in
        order; ``observation_spaces`` / ``action_spaces`` map each to its
        space; the ``terminateds`` / ``truncateds`` dicts carry ``__all__``;
        ``render()`` returns an RGB frame (``render_mode`` defaults to
        ``"rgb_array"``). Infos are the parallel env's per-agent infos.
        """

        metadata = {"render_modes": ["rgb_array"]}

        def __init__(self, config: Mapping | None = None):
            super().__init__()
            kwargs = _plain(config)
            kwargs.setdefault("render_mode", "rgb_array")
            self.env = parallel_env(**kwargs)
            self.render_mode = self.env.render_mode
            self.possible_agents = list(self.env.possible_agents)
            self.agents = list(self.possible_agents)
            self.observation_spaces = {a: self.env.observation_space(a) for a in self.possible_agents}
            self.action_spaces = {a: self.env.action_space(a) for a in self.possible_agents}

        def reset(self, *, seed=None, options=None):
            obs, infos = self.env.reset(seed=seed, options=options)
            self.agents = list(self.possible_agents)
            return obs, infos

        def step(self, action_dict):
            obs, rewards, terms, truncs, infos = self.env.step(action_dict)
            terms["__all__"] = all(terms.values())
            truncs["__all__"] = all(truncs.values())
            if terms["__all__"] or truncs["__all__"]:
                self.agents = []
            return obs, rewards, terms, truncs, infos

        def render(self):
            return self.env.render()

        def close(self):
            self.env.close()

    return FormationMultiAgentEnv


_CLASSES: dict[str, type] = {}


def __getattr__(name: str):
    """The classes are built on first use, so this module imports without ray or the rllib extra."""
    builders = {"FormationSlotVectorEnv": _make_slot_class, "FormationMultiAgentEnv": _make_multi_agent_class}
    if name in builders:
        if name not in _CLASSES:
            cls = builders[name]()
            cls.__module__ = __name__
            cls.__qualname__ = name
            _CLASSES[name] = cls
        return _CLASSES[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_slot_vector_env(config: Mapping | None = None, num_envs: int | None = None):
    """A :class:`FormationSlotVectorEnv` from RLlib's ``env_config`` (``num_envs``: slots, RLlib's count).

    ``num_envs`` (an argument or in ``config``) must be ``copies * sum(n)``;
    give ``copies`` instead to say it directly.
    """
    cfg = _plain(config)
    num_envs = cfg.pop("num_envs", num_envs)
    copies = cfg.pop("copies", None)
    parts, features = cfg.pop("parts", None), cfg.pop("features", None)
    cls = __getattr__("FormationSlotVectorEnv")
    if num_envs is None:
        return cls(copies=16 if copies is None else copies, parts=parts, features=features, **cfg)
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs <= 0:
        raise ValueError(f"num_envs (RLlib's num_envs_per_env_runner) must be a positive integer, got {num_envs!r}")
    probe = cls(copies=1, parts=parts, features=features, **cfg)
    per_copy = probe.num_envs
    probe.close()
    if num_envs % per_copy:
        raise ValueError(
            f"num_envs_per_env_runner counts slots (copies x agents): it must be a multiple of "
            f"{per_copy} (the agents of one copy of every part), got {num_envs}"
        )
    if copies is not None and copies * per_copy != num_envs:
        raise ValueError(f"copies={copies} gives {copies * per_copy} slots, but num_envs is {num_envs}")
    return cls(copies=num_envs // per_copy, parts=parts, features=features, **cfg)


def make_multi_agent_env(config: Mapping | None = None):
    """A :class:`FormationMultiAgentEnv` from RLlib's ``env_config``."""
    return __getattr__("FormationMultiAgentEnv")(config)


def _slot_creator(config):
    return make_slot_vector_env(config)


def register_envs() -> None:
    """Register :data:`SLOTS_ENV` and :data:`MULTI_AGENT_ENV` with Ray Tune's registry (for RLlib)."""
    from ray.tune.registry import register_env

    register_env(SLOTS_ENV, _slot_creator)
    register_env(MULTI_AGENT_ENV, make_multi_agent_env)
