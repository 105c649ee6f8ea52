"""A trained policy as a baseline :class:`~baselines.policies.Policy`, acting in numpy.

``LearnedPolicy(run_folder)`` reads ``config.json`` and ``policy.npz`` (written
by :func:`baselines.train.train`, either backend; for an RLlib run the
checkpoint folder inside it, ``RUN/checkpoint``, names the run too) and acts for each agent from that agent's own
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


def _load_layers(path: Path, n_inputs: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(W, b), ...]`` from ``policy.npz``, checked: chained shapes, ``n_inputs`` in, two logits out."""
    try:
        with np.load(path) as w:
            files = set(w.files)
            k = len(files) // 2
            if k < 1 or files != {f"{p}{i}" for i in range(k) for p in "Wb"}:
                raise ValueError(f"{path} must hold W0, b0, ..., W{{k}}, b{{k}}, got {sorted(files)}")
            layers = [(np.asarray(w[f"W{i}"], np.float64), np.asarray(w[f"b{i}"], np.float64)) for i in range(k)]
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read the actor weights {path}: {exc}") from None
    width = n_inputs
    for i, (W, b) in enumerate(layers):
        if W.ndim != 2 or W.shape[1] != width or b.shape != (W.shape[0],):
            raise ValueError(f"{path}: layer {i} has W {W.shape} and b {b.shape}; expected W (k, {width}), b (k,)")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
            raise ValueError(f"{path}: layer {i} holds non-finite weights")
        width = W.shape[0]
    if width != 2:
        raise ValueError(f"{path}: the last layer has {width} outputs, expected 2 (hold, trigger)")
    return layers


def _run_folder(path: Path) -> Path:
    """``path``, or the run folder holding it when ``path`` is that run's RLlib checkpoint folder."""
    parent = path.parent
    if path.is_dir() and not (path / "config.json").is_file() and (parent / "config.json").is_file():
        try:
            checkpoint = json.loads((parent / "config.json").read_text()).get("checkpoint")
        except (ValueError, AttributeError):
            return path  # (the run folder's own checks report a bad config.json)
        if checkpoint and (parent / checkpoint).resolve() == path.resolve():
            return parent
    return path


class LearnedPolicy(Policy):
    """The deterministic actor of a run folder; see the module docstring."""

    needs_raw = False

    def __init__(self, path: str | os.PathLike = SHIPPED_MODEL, name: str | None = None):
        self.path = _run_folder(Path(path))
        cfg_file, weights_file = self.path / "config.json", self.path / "policy.npz"
        for f in (cfg_file, weights_file):
            if not f.is_file():
                raise ValueError(f"{self.path} is not a run folder: {f.name} is missing (formation-env train writes "
                                 "one)")
        try:
            self.config = json.loads(cfg_file.read_text())
        except ValueError as exc:
            raise ValueError(f"{cfg_file} is not valid JSON: {exc}") from None
        if not isinstance(self.config, dict):
            raise ValueError(f"{cfg_file} must hold a JSON object, got {type(self.config).__name__}")
        names = list(self.config.get("features", ()))
        unknown = [f for f in names if f not in INVARIANT_FEATURES]
        if not names or unknown:
            raise ValueError(f"{self.path} was trained on features {names}; this version computes "
                             f"{list(INVARIANT_FEATURES)}")
        #: Columns of the invariant observation the network reads (all six, or the subset it was trained on).
        self.columns = [INVARIANT_FEATURES.index(f) for f in names]
        self.layers = _load_layers(weights_file, len(names))
        self.name = name or "learned"

    def bind(self, env) -> "LearnedPolicy":
        super().bind(env)
        self._invariant_input = env.config.observation == "invariant"
        self._size = env.obs_size
        return self

    def features(self, observations) -> np.ndarray:
        """``(..., n, k)`` features the network reads, from raw or invariant observations ``(..., n, obs_dim)``."""
        if not hasattr(self, "layout"):
            raise RuntimeError("LearnedPolicy.features() before bind(env)")
        obs = np.asarray(observations)
        if obs.ndim < 2 or obs.shape[-1] != self._size or obs.shape[-2] != self.formation.n:
            raise ValueError(f"observations must have shape (..., {self.formation.n}, {self._size}), got {obs.shape}")
        if self._invariant_input:
            return obs.astype(np.float64)[..., self.columns]
        # The env casts its features to float32: do the same so both paths act identically.
        return self.layout.invariant(obs).astype(np.float32).astype(np.float64)[..., self.columns]

    def logits(self, features: np.ndarray) -> np.ndarray:
        """``(..., 2)`` logits of hold / trigger from ``(..., k)`` features (tanh hidden layers)."""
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
