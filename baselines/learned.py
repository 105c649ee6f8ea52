"""A trained policy as a baseline :class:`~baselines.policies.Policy`, acting in numpy.

``LearnedPolicy(run_folder)`` reads ``config.json`` and ``policy.npz`` (written
by :func:`baselines.train.train`) and acts for each agent from that agent's own
observation row only: the row's invariant features (the very call the
environment's ``observation="invariant"`` makes) through the actor network,
then the argmax of its two logits (deterministic). It needs no torch, and it
acts on raw or invariant observations alike, on any formation.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from formation_env.core import INVARIANT_FEATURES

from .policies import Policy

__all__ = ["LearnedPolicy", "SHIPPED_MODEL"]

#: The model shipped with the project (``formation-env evaluate --policy learned``).
SHIPPED_MODEL = Path(__file__).parent / "models" / "ppo_trigger"


class LearnedPolicy(Policy):
    """The deterministic actor of a run folder; see the module docstring."""

    needs_raw = False

    def __init__(self, path: str | os.PathLike = SHIPPED_MODEL, name: str | None = None):
        self.path = Path(path)
        cfg_file, weights_file = self.path / "config.json", self.path / "policy.npz"
        for f in (cfg_file, weights_file):
            if not f.is_file():
                raise ValueError(f"{self.path} is not a run folder: {f.name} is missing (train one with formation-env train)")
        self.config = json.loads(cfg_file.read_text())
        if tuple(self.config.get("features", ())) != INVARIANT_FEATURES:
            raise ValueError(f"{self.path} was trained on features {self.config.get('features')}, "
                             f"this version computes {list(INVARIANT_FEATURES)}")
        with np.load(weights_file) as w:
            k = len(w.files) // 2
            self.layers = [(w[f"W{i}"], w[f"b{i}"]) for i in range(k)]
        self.name = name or "learned"

    def bind(self, env) -> "LearnedPolicy":
        super().bind(env)
        self._invariant_input = env.config.observation == "invariant"
        self._size = env.obs_size
        return self

    def features(self, observations) -> np.ndarray:
        """``(..., n, 6)`` invariant features of raw (or already invariant) observations ``(..., n, obs_dim)``."""
        if not hasattr(self, "layout"):
            raise RuntimeError("LearnedPolicy.features() before bind(env)")
        obs = np.asarray(observations)
        if obs.ndim < 2 or obs.shape[-1] != self._size or obs.shape[-2] != self.formation.n:
            raise ValueError(f"observations must have shape (..., {self.formation.n}, {self._size}), got {obs.shape}")
        if self._invariant_input:
            return obs.astype(np.float64)
        # The env casts its features to float32: do the same so both paths act identically.
        return self.layout.invariant(obs).astype(np.float32).astype(np.float64)

    def logits(self, features: np.ndarray) -> np.ndarray:
        """``(..., 2)`` logits of hold / trigger from ``(..., 6)`` features (tanh hidden layers)."""
        h = np.asarray(features, dtype=np.float64)
        for W, b in self.layers[:-1]:
            h = np.tanh(h @ W.T + b)
        W, b = self.layers[-1]
        return h @ W.T + b

    def act(self, observations, state=None) -> np.ndarray:
        z = self.logits(self.features(observations))
        return (z[..., 1] > z[..., 0]).astype(np.int64)

    def __repr__(self) -> str:
        return f"LearnedPolicy({str(self.path)!r})"
