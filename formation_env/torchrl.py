"""TorchRL: :class:`~formation_env.vector.FormationVecEnv` as a batched multi-agent ``EnvBase`` (VMAS's layout).

Needs the ``torchrl`` extra (torch, torchrl, tensordict; install the CPU build of torch first: on plain PyPI
``torch==2.13.0`` can be a multi-GB CUDA build, ``--index-url https://download.pytorch.org/whl/cpu`` gives the CPU
one)::

    pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu && pip install "formation-env[torchrl]"

    from formation_env.torchrl import FormationTorchRLEnv

    env = FormationTorchRLEnv(32, formation="double_tetrahedron", observation="invariant")
    td = env.rollout(100, break_when_any_done=False)  # (100 steps of 32 copies: batch (32, 100))

This module imports torch and torchrl when it is imported; ``import formation_env`` does not import it, so the
library itself needs neither. The stock ``torchrl.envs.PettingZooWrapper(formation_env.parallel_env(...))``
works too (one copy; its infos are the parallel env's numbers).
"""

from __future__ import annotations

import numpy as np

try:
    import torch
    from tensordict import TensorDict, TensorDictBase
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase
except ImportError as e:  # (the library runs without torch: only this module needs it)
    raise ImportError(
        "formation_env.torchrl needs the torchrl extra: pip install torch==2.13.0 (the CPU build; on plain PyPI "
        'add --index-url https://download.pytorch.org/whl/cpu) && pip install "formation-env[torchrl]"'
    ) from e

from .parallel import episode_metric_names, metric_numbers, per_agent_metric_names
from .vector import FormationVecEnv

__all__ = ["FormationTorchRLEnv", "GROUP", "METRICS_KEY"]

#: The agents' group: ``(GROUP, "observation")``, ``(GROUP, "action")``, ``(GROUP, "reward")`` (VMAS's name).
GROUP = "agents"
#: The root entry holding the ended episodes' metrics, ``(METRICS_KEY, name)``.
METRICS_KEY = "episode_metrics"


class FormationTorchRLEnv(EnvBase):
    """``num_envs`` copies of the formation environment as one batched TorchRL environment.

    ## Description

    The environment of :class:`formation_env.FormationParallelEnv` (its docstring and docs/model.md give
    the model), B copies stepped together by :class:`~formation_env.vector.FormationVecEnv`, laid out as
    VMAS lays out its multi-agent tasks for TorchRL: ``batch_size`` ``[B]``, one group ``"agents"`` of the
    n agents, the done flags at the root. For the same seeds and actions it gives bit for bit the
    observations, rewards and ends of ``FormationVecEnv`` (and so of ``parallel_env``).

    ## Action Space

    ``("agents", "action")``: ``Categorical(2)`` of shape ``(B, n)``, int64 *indices* (1 = trigger now,
    0 = hold), not one-hot: what VMAS and PettingZooWrapper give with their default
    ``categorical_actions=True``, what TorchRL's multi-agent examples sample (a ``Categorical``
    distribution over 2 logits per agent) and what BenchMARL's discrete algorithms take from those envs.

    ## Observation Space

    | key | shape | dtype | meaning |
    |---|---|---|---|
    | ``("agents", "observation")`` | ``(B, n, obs_dim)`` | float32 | each agent's row (raw, or ``observation="invariant"``: bounded) |
    | ``"state"`` | ``(B, state_size)`` | float32 | the global state (``FormationVecEnv.state()``, world frame); ``return_state=False`` drops it |
    | ``("episode_metrics", name)`` | ``(B,)`` or ``(B, n)`` | float64 | the ended episode's metrics, valid where ``done`` (0 elsewhere) |

    ``("episode_metrics", name)`` holds each of docs/model.md's metrics (``convergence_time``,
    ``events_per_agent``, ``steps``, ``diverged``, ...: ``episode_metric_names``) in the step an episode
    ends, as float64: +inf where nothing was measured (``convergence_time`` and ``events_to_convergence``
    of an episode that did not converge, ``min_inter_event_time`` without two events) and for a NaN metric,
    0 / 1 for a flag (:func:`~formation_env.parallel.metric_numbers`, the infos' numbers); the per-agent metrics (``events_per_agent``, ``events_to_convergence``, ``dropped_events``,
    ``forced_events``) are ``(B, n)``, the others ``(B,)``. Rows of copies that did not end are 0 (so
    ``steps > 0`` marks the ended ones too; no NaN, so equal runs compare equal). The parallel env's infos
    carry the same numbers as ``"episode/<name>"``.

    ## Rewards

    ``("agents", "reward")``: ``(B, n, 1)`` float32, each agent's reward (the team reward repeated by
    default, ``reward_mode="local"`` per agent).

    ## Starting State

    As the parallel env's (``init``, ``init_noise``, ...). Copy b draws its starts from its own generator:
    ``set_seed(s)`` or ``reset(seed=s)`` seeds copy b with ``s + b`` (as ``FormationVecEnv.reset(seed=s)``
    and ``parallel_env(...).reset(seed=s + b)`` do), so the same seeds and actions replay step for step. The
    actions are the caller's: ``rollout``'s random ones come from torch's global generator, which ``set_seed``
    leaves alone (``torch.manual_seed`` seeds it).

    ## Episode End

    ``"done"``, ``"terminated"``, ``"truncated"``: ``(B, 1)`` bool at the root; all agents of a copy end
    together (terminated: diverged, or converged with ``terminate_on_convergence=True``; truncated: after
    ``max_cycles`` steps). The observation returned in the step an episode ends is its last one. TorchRL
    restarts the copies that ended (a partial ``reset`` with a ``"_reset"`` mask, as ``rollout`` and the
    collectors do): ``FormationVecEnv.reset_copies``, the other copies untouched. A copy stepped again
    without that reset restarts in that step instead (``FormationVecEnv``'s ``"next_step"`` autoreset:
    its action is ignored, its reward is 0).

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | num_envs | (required) | B, the copies |
    | return_state | True | include the root ``"state"`` entry |
    | device | None | where the tensors go (the simulation runs on the CPU in numpy) |
    | ``**env_kwargs`` | | every argument of :func:`formation_env.parallel_env` (``formation``, ``observation``, ``max_cycles``, ...), checked by ``FormationVecEnv`` |

    ``vec_env`` is the underlying ``FormationVecEnv`` (``"next_step"`` autoreset), ``n_agents`` the agents,
    ``group_map`` ``{"agents": ["agent_0", ...]}``.
    """

    def __init__(self, num_envs: int, *, return_state: bool = True, device=None, **env_kwargs):
        if "autoreset" in env_kwargs:
            raise TypeError(
                "FormationTorchRLEnv takes no autoreset: TorchRL resets the copies that ended (a partial reset)"
            )
        if not isinstance(return_state, (bool, np.bool_)):
            raise TypeError(f"return_state must be True or False, got {return_state!r}")
        vec = FormationVecEnv(num_envs, autoreset="next_step", **env_kwargs)
        super().__init__(device=device, batch_size=torch.Size([vec.num_envs]))
        self.vec_env = vec
        self.num_envs = vec.num_envs
        self.n_agents = vec.n_agents
        self.return_state = bool(return_state)
        self.group_map = {GROUP: [f"agent_{i}" for i in range(self.n_agents)]}
        self.metric_names = episode_metric_names(vec.config)
        self._per_agent = frozenset(per_agent_metric_names(vec.config))
        self._last_obs: np.ndarray | None = None
        self._make_specs()

    # ----------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        B, n, dev = self.num_envs, self.n_agents, self.device
        box = self.vec_env.observation_space
        shape = (B, n, self.vec_env.obs_size)
        if np.isfinite(box.low).all() and np.isfinite(box.high).all():
            obs_spec = Bounded(
                low=torch.as_tensor(np.broadcast_to(box.low, shape).copy()),
                high=torch.as_tensor(np.broadcast_to(box.high, shape).copy()),
                shape=shape,
                dtype=torch.float32,
                device=dev,
            )
        else:
            obs_spec = Unbounded(shape=shape, dtype=torch.float32, device=dev)
        metrics = Composite(
            {
                name: Unbounded(shape=(B, n) if name in self._per_agent else (B,), dtype=torch.float64, device=dev)
                for name in self.metric_names
            },
            shape=(B,),
            device=dev,
        )
        observation = {GROUP: Composite({"observation": obs_spec}, shape=(B, n), device=dev), METRICS_KEY: metrics}
        if self.return_state:
            size = self.vec_env.state_space.shape[0]
            observation["state"] = Unbounded(shape=(B, size), dtype=torch.float32, device=dev)
        self.full_observation_spec = Composite(observation, shape=(B,), device=dev)
        self.full_action_spec = Composite(
            {
                GROUP: Composite(
                    {"action": Categorical(2, shape=(B, n), dtype=torch.int64, device=dev)}, shape=(B, n), device=dev
                )
            },
            shape=(B,),
            device=dev,
        )
        self.full_reward_spec = Composite(
            {
                GROUP: Composite(
                    {"reward": Unbounded(shape=(B, n, 1), dtype=torch.float32, device=dev)}, shape=(B, n), device=dev
                )
            },
            shape=(B,),
            device=dev,
        )
        flag = Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev)
        self.full_done_spec = Composite(
            {"done": flag.clone(), "terminated": flag.clone(), "truncated": flag.clone()}, shape=(B,), device=dev
        )

    # ----------------------------------------------------------------- seeds
    def _set_seed(self, seed: int | None) -> None:
        """Seed copy b's generator with ``seed + b`` (its next start and draws); None changes nothing."""
        self.vec_env.seed(seed)

    # ---------------------------------------------------------------- tensors
    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(a)
        return t if self.device is None else t.to(self.device)

    def _metrics(self, ended: list) -> TensorDict:
        """``(METRICS_KEY, name)`` entries: the ended episodes' metrics in their rows (the infos' numbers,
        :func:`~formation_env.parallel.metric_numbers`: +inf for None), 0 elsewhere."""
        B, n = self.num_envs, self.n_agents
        out = {name: np.zeros((B, n) if name in self._per_agent else (B,)) for name in self.metric_names}
        for b, m in enumerate(ended):
            if m is not None:
                values = metric_numbers(m, n)
                for name in self.metric_names:
                    out[name][b] = values[name]
        return TensorDict({name: self._tensor(v) for name, v in out.items()}, batch_size=(B,), device=self.device)

    def _output(self, obs: np.ndarray, ended: list, flags: tuple[np.ndarray, ...], reward=None) -> TensorDict:
        B, n = self.num_envs, self.n_agents
        self._last_obs = obs.copy()  # (the tensor returned shares obs's memory: an in-place edit must not reach here)
        group = {"observation": self._tensor(obs)}
        if reward is not None:
            group["reward"] = self._tensor(np.ascontiguousarray(reward, dtype=np.float32).reshape(B, n, 1))
        done, terminated, truncated = (self._tensor(np.ascontiguousarray(f).reshape(B, 1)) for f in flags)
        out = {
            GROUP: TensorDict(group, batch_size=(B, n), device=self.device),
            METRICS_KEY: self._metrics(ended),
            "done": done,
            "terminated": terminated,
            "truncated": truncated,
        }
        if self.return_state:
            out["state"] = self._tensor(self.vec_env.state().astype(np.float32))
        return TensorDict(out, batch_size=(B,), device=self.device)

    # ------------------------------------------------------------ reset, step
    def _reset(self, tensordict: TensorDictBase | None = None, seed: int | None = None, **kwargs) -> TensorDictBase:
        B = self.num_envs
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or self._last_obs is None:
            obs, _ = self.vec_env.reset(seed=seed)
        else:
            rows = mask.reshape(B).cpu().numpy()
            obs = self._last_obs.copy()
            obs[rows] = self.vec_env.reset_copies(rows, seed=seed)
        no = np.zeros(B, dtype=bool)
        return self._output(obs, [None] * B, (no, no, no))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((GROUP, "action")).cpu().numpy()
        obs, rewards, terms, truncs, infos = self.vec_env.step(actions)
        terminated, truncated = terms[:, 0], truncs[:, 0]
        return self._output(obs, infos["episode_metrics"], (terminated | truncated, terminated, truncated), rewards)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.vec_env.close()
        super().close(raise_if_closed=raise_if_closed)
