"""PPO training into run folders: Stable-Baselines3 (:mod:`.sb3`, the ``train`` extra) and Ray RLlib
(:mod:`.rllib`, the ``rllib`` extra), from one set of arguments (:mod:`.args`).

``train(TrainArgs(...))`` is ``formation-env train ...``; :mod:`.run` checks the run folders and hands each
run to its backend. The run-folder format itself (``config.json``, ``policy.npz``) is
:mod:`baselines.learned`'s, which reads it.
"""

from .args import (
    BACKENDS,
    EPISODE_METRICS,
    RUN_CONTROL_FIELDS,
    TrainArgs,
    args_from_config,
    available_cores,
    env_kwargs_of,
    recorded_args,
    seed_folder,
)
from .run import check_folders, check_out_folder, train, train_seeds
from .sb3 import export_actor, save_run

__all__ = [
    "TrainArgs",
    "train",
    "train_seeds",
    "save_run",
    "export_actor",
    "env_kwargs_of",
    "args_from_config",
    "recorded_args",
    "check_folders",
    "check_out_folder",
    "seed_folder",
    "available_cores",
    "EPISODE_METRICS",
    "BACKENDS",
    "RUN_CONTROL_FIELDS",
]
