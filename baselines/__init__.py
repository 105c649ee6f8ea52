"""Reference policies: the paper's event functions, acting from the environment's observations.

This package sits on top of :mod:`formation_env` and depends on it, never
the other way round.
"""

from .policies import (
    POLICY_NAMES,
    AlwaysTrigger,
    CentralizedEventTrigger,
    DistributedEventTrigger,
    EventTriggerPolicy,
    ModifiedEventTrigger,
    NeverTrigger,
    PeriodicTrigger,
    Policy,
    make_policy,
)
from .rollout import run_episode

__all__ = [
    "Policy",
    "EventTriggerPolicy",
    "DistributedEventTrigger",
    "ModifiedEventTrigger",
    "CentralizedEventTrigger",
    "PeriodicTrigger",
    "AlwaysTrigger",
    "NeverTrigger",
    "make_policy",
    "POLICY_NAMES",
    "run_episode",
]
