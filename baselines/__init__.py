"""Reference policies: the paper's event functions, acting from the environment's observations.

This package sits on top of :mod:`formation_env` and depends on it, never
the other way round.
"""

from . import policies
from .learned import SHIPPED_MODEL, SHIPPED_NOISE_MODEL, LearnedPolicy
from .planner import RolloutTrigger, run_planner
from .policies import (  # noqa: F401  (re-exported)
    POLICY_NAMES,
    AlwaysTrigger,
    CentralizedEventTrigger,
    DeadbandTrigger,
    DescentTrigger,
    DistributedEventTrigger,
    EventTriggerPolicy,
    MarginDeadbandTrigger,
    MarginTrigger,
    ModifiedEventTrigger,
    NeverTrigger,
    PeriodicTrigger,
    Policy,
    Shielded,
    ThresholdTrigger,
    make_policy,
)
from .rollout import run_episode

__all__ = [
    *policies.__all__,
    "LearnedPolicy",
    "SHIPPED_MODEL",
    "SHIPPED_NOISE_MODEL",
    "RolloutTrigger",
    "run_episode",
    "run_planner",
]
