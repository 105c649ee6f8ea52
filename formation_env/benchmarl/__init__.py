"""BenchMARL: every library formation as a BenchMARL task over :class:`~formation_env.torchrl.FormationTorchRLEnv`.

Needs the ``benchmarl`` extra (benchmarl 1.5.2, torchrl, tensordict; the CPU torch named in the same command,
installed first: on plain PyPI ``torch==2.13.0`` can be a multi-GB CUDA build,
``pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu`` gives the CPU one)::

    pip install torch==2.13.0 "formation-env[torchrl,benchmarl]"

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig
    from formation_env.benchmarl import FormationTask

    task = FormationTask.HEXAGON.get_from_yaml()          # formation_env/benchmarl/conf/task/formation/hexagon.yaml
    task = FormationTask.CUSTOM.get_task({"formation": "random_3d:8:123"})   # or a JSON file's path
    Experiment(task, MappoConfig.get_from_yaml(), MlpConfig.get_from_yaml(), 0, ExperimentConfig.get_from_yaml()).run()

and from BenchMARL's own command line, through the Hydra search-path plugin this project ships
(``hydra_plugins/formation_env_benchmarl``)::

    python -m benchmarl.run task=formation/hexagon algorithm=mappo
    python -m benchmarl.run task=formation/custom task.formation=random_3d:8:123 algorithm=qmix

This module imports torch and benchmarl when it is imported (``import formation_env`` does not). Importing it
registers the tasks in BenchMARL's registry (``formation/<name>``) and their schema in Hydra's ConfigStore.

What a task adds to the plain TorchRL env:

- ``log_info``: docs/model.md's episode metrics of the episodes that ended in a collected batch, under the
  names the SB3 backend logs them (``trigger/converged_fraction``, ``trigger/events_to_convergence``, ...:
  :func:`episode_log`).
- a normalised global ``state`` for the centralised critics and the mixers (:class:`StateNormalization`): the
  raw state holds world positions, the held inputs (length^3: tens on a unit-size formation, unbounded on a
  diverging episode) and the time; on it QMIX's loss on the hexagon started 185 times higher than on the
  normalised state (74.9 against 0.405, docs/benchmarl.md's ``qmix_state.py``).
- the observation is always the invariant features (``observation="invariant"``): bounded, and what
  :class:`baselines.LearnedPolicy` reads, so a trained actor exports to ``policy.npz`` (:func:`export_actor`).
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

try:
    import torch
    from benchmarl.environments import Task, TaskClass
    from benchmarl.utils import _read_yaml_config
    from tensordict import TensorDictBase
    from torchrl.data import Bounded, Composite
    from torchrl.envs import EnvBase, Transform
except ImportError as e:  # (the library runs without torch: only this module needs it)
    raise ImportError(
        'formation_env.benchmarl needs the benchmarl extra: pip install torch==2.13.0 "formation-env[benchmarl]" '
        "(the CPU torch first; on plain PyPI: pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu)"
    ) from e

from ..core import FORMATION_NAMES, resolve_formation
from ..core.library import random_family
from ..torchrl import GROUP, METRICS_KEY, FormationTorchRLEnv

__all__ = [
    "ENV_NAME",
    "CONFIG_DIR",
    "TASK_CONFIG_DIR",
    "FormationTaskConfig",
    "FormationTaskClass",
    "FormationTask",
    "StateNormalization",
    "episode_log",
    "env_kwargs_of_config",
    "export_actor",
    "register",
]

#: The environment's name in BenchMARL: tasks are ``formation/<task>`` (``task=formation/hexagon``).
ENV_NAME = "formation"
#: The Hydra config folder the search-path plugin adds (``pkg://formation_env.benchmarl.conf``).
CONFIG_DIR = Path(__file__).parent / "conf"
#: The tasks' yaml configs, one per :class:`FormationTask` member.
TASK_CONFIG_DIR = CONFIG_DIR / "task" / ENV_NAME
#: What :class:`StateNormalization` bounds each state entry by (a soft clip: ``b tanh(x / b)``).
STATE_BOUND = 5.0


@dataclass
class FormationTaskConfig:
    """A task's configuration: the formation and the training environment's arguments.

    The defaults are ``formation-env train``'s (:class:`experiments.training.TrainArgs`). ``formation`` is a
    library name, ``random_2d:N[:SEED]`` / ``random_3d:N[:SEED]``, or a JSON file's path; the library tasks
    fix it to their own name, ``formation/custom`` takes any. ``features``: the invariant features the agents
    observe (empty: ``formation_env.core.INVARIANT_FEATURES``). ``env_options``: any other
    :func:`formation_env.parallel_env` argument (``dynamics``, ``sensing_noise``, ...). ``normalize_state``:
    give the critics and mixers :class:`StateNormalization`'s state (False: the raw one).
    """

    formation: str = MISSING  # type: ignore[assignment]
    max_cycles: int = 500
    dt: float = 0.01
    init: str = "perturbed"
    init_noise: float = 0.3
    trigger_cost: float = 0.15
    time_cost: float = 0.25
    divergence_penalty: float = 5.0
    error_weight: float = 0.0
    convergence_tol: float = 1e-3
    reward_mode: str = "team"
    local_frames: bool = True
    terminate_on_convergence: bool = True
    features: list[str] = field(default_factory=list)
    env_options: dict[str, Any] = field(default_factory=dict)
    normalize_state: bool = True


_CONFIG_FIELDS = tuple(f.name for f in fields(FormationTaskConfig))
#: Fields that are not environment arguments.
_TASK_ONLY = ("env_options", "normalize_state", "features")


def env_kwargs_of_config(config: dict) -> dict:
    """The :class:`FormationTorchRLEnv` arguments of a task config (a dict of :class:`FormationTaskConfig`'s
    fields): ``observation="invariant"``, the fields, the features when given, then ``env_options``."""
    kwargs = {k: v for k, v in config.items() if k not in _TASK_ONLY}
    if config.get("features"):
        kwargs["features"] = tuple(config["features"])
    clash = sorted(set(config.get("env_options") or {}) & (set(kwargs) | {"observation", "features"}))
    if clash:
        raise ValueError(f"env_options must not repeat a task field ({', '.join(clash)}): set the field itself")
    return {"observation": "invariant", **kwargs, **dict(config.get("env_options") or {})}


def _checked_config(name: str, config) -> dict:
    """``config`` (a mapping or a :class:`FormationTaskConfig`) with every field, checked: unknown keys are a
    ``TypeError``, a missing formation, a library task given another formation, a family spec or an argument
    the environment refuses a ``ValueError``."""
    if isinstance(config, FormationTaskConfig):
        config = asdict(config)
    if not isinstance(config, dict):
        raise TypeError(f"a formation task's config must be a dict, got {type(config).__name__}")
    unknown = sorted(set(config) - set(_CONFIG_FIELDS))
    if unknown:
        raise TypeError(f"unknown formation task config keys {unknown}; expected some of {list(_CONFIG_FIELDS)}")
    task = name.lower()
    if "formation" not in config:
        if task == "custom":
            raise ValueError("formation/custom needs a formation (task.formation=random_3d:8:123, or a JSON path)")
        config = {**config, "formation": task if task not in ("random_2d", "random_3d") else f"{task}:8:0"}
    full = {**asdict(FormationTaskConfig(formation=config["formation"])), **config}
    full["features"] = list(full["features"] or [])
    full["env_options"] = dict(full["env_options"] or {})
    spec = full["formation"]
    if not isinstance(spec, str):
        raise TypeError(f"formation must be a string (a name, a spec or a JSON path), got {spec!r}")
    if task in FORMATION_NAMES and task not in ("random_2d", "random_3d") and spec != task:
        raise ValueError(f"task formation/{task} trains on {task}, got formation={spec!r}: use formation/custom")
    if task in ("random_2d", "random_3d") and spec.split(":")[0] != task:
        raise ValueError(f"task formation/{task} takes a {task}:N[:SEED] formation, got {spec!r}")
    if random_family(spec) is not None:
        raise ValueError(f"{spec!r} is a family (a new formation each episode); a BenchMARL task trains on one")
    if not isinstance(full["normalize_state"], bool):
        raise TypeError(f"normalize_state must be True or False, got {full['normalize_state']!r}")
    from ..config import EnvConfig

    EnvConfig.from_kwargs(**env_kwargs_of_config(full))  # (the environment's own checks, now)
    return full


class StateNormalization(Transform):
    """The global ``"state"`` ``(..., 2 n d + 1)`` (``3 n d + 1`` with ``dynamics="double"``) made O(1) for the
    critics and mixers, by the formation's own scale ``L`` (its mean desired distance) rather than by running
    statistics (the same state gives the same input throughout training, and on any formation size):

    - positions: centred on their centroid (the task is translation invariant) and divided by ``L``;
    - held inputs: divided by ``L^3`` (``u = -g`` is length^3: a velocity in the single integrator's time unit
      ``1 / L^2``, an acceleration in the double integrator's ``1 / L``);
    - velocities (``dynamics="double"``): divided by ``L^2``, a length per the double integrator's time unit
      ``1 / L`` (:func:`formation_env.core.dynamics.double_time_scale`; the engine's initial velocities have
      std ``init_velocity_noise * L * sqrt(mean_k d_k^2)``);
    - time: divided by the horizon ``max_cycles * dt`` (0 to 1);

    then soft-clipped, ``b tanh(x / b)`` with ``b`` = :data:`STATE_BOUND`, so that a diverging episode (inputs
    growing without bound, float64's maximum in the raw state) stays bounded; NaN becomes 0.
    """

    def __init__(
        self, n: int, dim: int, scale: float, horizon: float, double: bool = False, bound: float = STATE_BOUND
    ):
        super().__init__(in_keys=["state"], out_keys=["state"])
        if not (scale > 0 and horizon > 0 and bound > 0):
            raise ValueError(f"scale, horizon and bound must be positive, got {scale!r}, {horizon!r}, {bound!r}")
        nd = n * dim
        weights = [np.full(nd, 1 / scale), np.full(nd, 1 / scale**3)]
        if double:  # (state() puts the velocities after the held inputs)
            weights.append(np.full(nd, 1 / scale**2))
        weights.append(np.full(1, 1 / horizon))
        self.n, self.dim, self.bound = int(n), int(dim), float(bound)
        self.register_buffer("weights", torch.as_tensor(np.concatenate(weights), dtype=torch.float32))

    @classmethod
    def of_env(cls, env: FormationTorchRLEnv) -> StateNormalization:
        """The normalisation of ``env``'s formation, horizon and dynamics."""
        c = env.vec_env.config
        f = c.formation
        return cls(env.n_agents, f.dim, f.scale, c.max_cycles * c.dt, double=c.dynamics == "double")

    def _apply_transform(self, state: torch.Tensor) -> torch.Tensor:
        if state.shape[-1] != self.weights.shape[0]:
            raise ValueError(f"state has {state.shape[-1]} entries, expected {self.weights.shape[0]}")
        big = 1e30  # (the env's float64 maximum is +inf in float32; centring inf would give NaN)
        x = torch.nan_to_num(state.to(torch.float32), nan=0.0, posinf=big, neginf=-big)
        nd = self.n * self.dim
        p = x[..., :nd].unflatten(-1, (self.n, self.dim))
        p = (p - p.mean(-2, keepdim=True)).flatten(-2)
        x = torch.cat([p, x[..., nd:]], dim=-1) * self.weights.to(x.device)
        return torch.nan_to_num(self.bound * torch.tanh(x / self.bound), nan=0.0)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        old = observation_spec["state"]
        observation_spec["state"] = Bounded(
            low=-self.bound, high=self.bound, shape=old.shape, dtype=torch.float32, device=old.device
        )
        return observation_spec


def episode_log(batch: TensorDictBase) -> dict[str, float]:
    """docs/model.md's metrics of the episodes that end in ``batch`` (a collected batch of
    :class:`FormationTorchRLEnv` steps, any batch shape), under the SB3 backend's names: ``trigger/episodes``,
    ``trigger/converged_fraction``, ``trigger/diverged_fraction`` and, over the converged ones,
    ``trigger/events_to_convergence`` (mean over agents) and ``trigger/convergence_time`` (s); with a
    RewardSum's ``episode_reward`` (BenchMARL's training env) ``rollout/ep_rew_mean`` (per agent) too, and
    ``rollout/ep_len_mean`` (steps). Empty when no episode ended. Only the episodes that ended count, not the
    copies still running: until a copy has run ``max_cycles`` steps nothing ends by truncation, so
    ``trigger/converged_fraction`` then counts converged against diverged episodes only."""
    nxt = batch.get("next")
    done = nxt.get("done")[..., 0]
    episodes = int(done.sum())
    if not episodes:
        return {}
    m = nxt.get(METRICS_KEY)

    def ended(name: str) -> np.ndarray:
        return m.get(name)[done].detach().cpu().numpy().astype(np.float64)

    time = ended("convergence_time")
    conv = np.isfinite(time)
    out = {
        "trigger/episodes": float(episodes),
        "trigger/converged_fraction": float(conv.mean()),
        "trigger/diverged_fraction": float(ended("diverged").mean()),
    }
    if conv.any():
        out["trigger/events_to_convergence"] = float(ended("events_to_convergence")[conv].mean(axis=-1).mean())
        out["trigger/convergence_time"] = float(time[conv].mean())
    reward = nxt.get((GROUP, "episode_reward"), None)
    if reward is not None:
        out["rollout/ep_rew_mean"] = float(reward[done].mean())
    out["rollout/ep_len_mean"] = float(ended("steps").mean())
    return out


class FormationTaskClass(TaskClass):
    """A formation task (``name``: the :class:`FormationTask` member's name; ``config``: a dict of
    :class:`FormationTaskConfig`'s fields, checked here, every field filled in)."""

    def __init__(self, name: str, config: dict[str, Any] | None):
        super().__init__(name=name, config=_checked_config(name, {} if config is None else config))

    def env_kwargs(self) -> dict:
        """The :class:`FormationTorchRLEnv` arguments (:func:`env_kwargs_of_config`)."""
        return env_kwargs_of_config(self.config)

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device) -> Any:
        if continuous_actions:
            raise ValueError("formation tasks have discrete actions (hold / trigger) only")
        kwargs = self.env_kwargs()

        def make() -> FormationTorchRLEnv:
            env = FormationTorchRLEnv(num_envs, return_state=True, device=device, **kwargs)
            if seed is not None:
                env.set_seed(seed)
            return env

        return make

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(self.config["max_cycles"])

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return {GROUP: [f"agent_{i}" for i in range(env.full_action_spec[GROUP, "action"].shape[-1])]}

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()
        return Composite({GROUP: Composite({"observation": spec[GROUP, "observation"]}, shape=spec[GROUP].shape)})

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    def get_env_transforms(self, env: EnvBase) -> list:
        if not self.config["normalize_state"]:
            return []
        return [StateNormalization.of_env(env)]

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        return episode_log(batch)

    @staticmethod
    def env_name() -> str:
        return ENV_NAME


class FormationTask(Task):
    """Every library formation (``formation_env.core.FORMATION_NAMES``; ``RANDOM_2D`` / ``RANDOM_3D``: the
    8-agent seed-0 ones, ``task.formation=random_3d:N:SEED`` for others) and ``CUSTOM`` (any formation:
    ``get_task({"formation": "random_3d:8:123"})`` or a JSON path). ``get_from_yaml()`` reads
    ``formation_env/benchmarl/conf/task/formation/<name>.yaml``."""

    TRIANGLE = None
    SQUARE = None
    PENTAGON = None
    HEXAGON = None
    TETRAHEDRON = None
    DOUBLE_TETRAHEDRON = None
    OCTAHEDRON = None
    ICOSAHEDRON = None
    TRIANGLE_STRIP = None
    RANDOM_2D = None
    RANDOM_3D = None
    CUSTOM = None

    @staticmethod
    def associated_class():
        return FormationTaskClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with the config of ``path`` (default: this package's yaml of the task)."""
        file = TASK_CONFIG_DIR / f"{self.name.lower()}.yaml" if path is None else Path(path)
        return self.get_task(config=_read_yaml_config(str(file)))


def register() -> None:
    """Make the tasks known to BenchMARL's Hydra loader (``task_config_registry["formation/<task>"]``) and
    their schema (``task/formation_config``, the yaml files' default) to Hydra's ConfigStore. Idempotent;
    runs when this module is imported."""
    import benchmarl.environments as envs

    for task in FormationTask.__members__.values():  # (members: mypy sees Task as Any without benchmarl)
        envs.task_config_registry[f"{ENV_NAME}/{task.name.lower()}"] = task
    try:
        from hydra.core.config_store import ConfigStore
    except ImportError:  # pragma: no cover - hydra comes with benchmarl
        return
    ConfigStore.instance().store(name="formation_config", group="task", node=FormationTaskConfig)


register()


# ------------------------------------------------------------------------------------------- export
def export_actor(experiment) -> dict[str, np.ndarray]:
    """The shared actor of a BenchMARL ``experiment`` on a formation task as numpy weights ``W0, b0, ...,
    W_out, b_out`` (:func:`baselines.learned.write_run`'s ``policy.npz``): tanh hidden layers, a head with two
    outputs, whose argmax is the greedy action.

    What the two outputs are depends on the algorithm: MAPPO / IPPO / MASAC / ISAC's categorical actor's logits
    (argmax: the mode, BenchMARL's deterministic action), QMIX / VDN / IQL's per-agent Q-values (argmax: the
    greedy action, without the epsilon-greedy exploration). Only BenchMARL's MLP model with ``torch.nn.Linear``
    layers, ``torch.nn.Tanh`` activations, no norm layers and shared parameters can be exported (a
    ``TypeError`` otherwise)."""
    from benchmarl.models.mlp import Mlp

    if not experiment.config.share_policy_params:
        raise TypeError("only a shared actor can be exported (ExperimentConfig.share_policy_params=True)")
    policy = experiment.group_policies[GROUP]
    models = [m for m in policy.modules() if isinstance(m, Mlp)]
    if len(models) != 1:
        raise TypeError(f"expected one BenchMARL Mlp in the {GROUP} policy, found {len(models)}")
    return mlp_weights(models[0])


def mlp_weights(model) -> dict[str, np.ndarray]:
    """``W0, b0, ...`` of a BenchMARL :class:`~benchmarl.models.mlp.Mlp` (shared parameters, Linear + Tanh)."""
    mlp = model.mlp  # torchrl MultiAgentMLP
    if not getattr(mlp, "share_params", False):
        raise TypeError("only an Mlp with shared parameters can be exported (share_policy_params=True)")
    if getattr(mlp, "centralized", False) or getattr(mlp, "centralised", False):
        raise TypeError("a centralised Mlp reads every agent's observation; LearnedPolicy reads one agent's")
    if model.input_has_agent_dim is False:
        raise TypeError("the Mlp must read each agent's own observation")
    if model.output_features != 2:
        raise TypeError(f"the actor must have two outputs (hold, trigger), got {model.output_features}")
    net = mlp._empty_net if hasattr(mlp, "_empty_net") else None
    params = mlp.params
    if net is None or params is None:
        raise TypeError("unexpected MultiAgentMLP layout (no _empty_net / params): not exportable")
    layers = list(net.children()) if not isinstance(net, torch.nn.Sequential) else list(net)
    linear_names = []
    for k, layer in enumerate(layers):
        want = torch.nn.Linear if k % 2 == 0 else torch.nn.Tanh
        if not isinstance(layer, want):
            raise TypeError(
                f"only Linear layers with tanh between them can be exported; layer {k} is {type(layer).__name__} "
                "(MlpConfig(layer_class=torch.nn.Linear, activation_class=torch.nn.Tanh, norm_class=None))"
            )
        if k % 2 == 0:
            linear_names.append(str(k))
    out = {}
    for j, name in enumerate(linear_names):
        w, b = params[name, "weight"], params[name, "bias"]
        out[f"W{j}"] = w.detach().cpu().numpy().astype(np.float64)
        out[f"b{j}"] = b.detach().cpu().numpy().astype(np.float64)
    if out[f"W{len(linear_names) - 1}"].shape[0] != 2:
        raise TypeError("the actor's head must have two outputs (hold, trigger)")
    return out


def task_of(formation: str, **config) -> FormationTaskClass:
    """The task training on ``formation`` (a library name: its own task; anything else: ``CUSTOM``)."""
    name = formation.upper() if formation in FORMATION_NAMES and ":" not in formation else "CUSTOM"
    if formation in ("random_2d", "random_3d"):
        name = "CUSTOM"
    if name == "CUSTOM":
        resolve_formation(formation)  # (a bad spec or a missing file: its own message)
    return FormationTask.__members__[name].get_task({"formation": formation, **config})
