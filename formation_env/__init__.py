"""formation_env: event-triggered rigid formation control as a multi-agent RL environment.

Layers (each calls only the ones above it in this list):

- :mod:`formation_env.core`: numpy only; geometry, rigidity, the formation
  library, event functions and the exact event-driven simulator.
- :mod:`formation_env.engine`: the sampled environment's batched logic.
- :mod:`formation_env.view`: what every wrapper shares over the engine.
- :mod:`formation_env.parallel` (PettingZoo; :mod:`formation_env.aec` is its
  AEC form), :mod:`formation_env.gym_env` (Gymnasium), :mod:`formation_env.vector`
  (batched) wrap the engine.
"""

from __future__ import annotations

import gymnasium

from .aec import FormationAECEnv, FormationOrderEnforcingWrapper
from .core import FORMATION_NAMES, Formation, SimulationResult, ZenoError, make_formation, make_trigger, simulate
from .gym_env import FormationGymEnv
from .observation import ObservationLayout, split_observation
from .parallel import FormationParallelEnv, parallel_env

__version__ = "0.1.0"

__all__ = [
    "Formation",
    "FORMATION_NAMES",
    "make_formation",
    "simulate",
    "SimulationResult",
    "ZenoError",
    "make_trigger",
    "parallel_env",
    "env",
    "raw_env",
    "FormationParallelEnv",
    "FormationGymEnv",
    "ObservationLayout",
    "split_observation",
]


def raw_env(**kwargs):
    """The AEC form of :func:`parallel_env` (``parallel_to_aec``), checking each action as it is given."""
    return FormationAECEnv(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC form with PettingZoo's call-order checks.

    Each action is checked by :class:`formation_env.aec.FormationAECEnv`
    (``ValueError`` / ``TypeError`` naming the agent and the value), in place
    of PettingZoo's ``AssertOutOfBoundsWrapper`` (a bare ``AssertionError``).
    """
    return FormationOrderEnforcingWrapper(raw_env(**kwargs))


if "formation_env/Formation-v0" not in gymnasium.registry:
    gymnasium.register(id="formation_env/Formation-v0", entry_point="formation_env.gym_env:FormationGymEnv")
