"""The actor of a trained torch policy as the numpy weights :class:`baselines.LearnedPolicy` computes with
(both backends export through :func:`tanh_mlp_weights`)."""

from __future__ import annotations

import numpy as np

__all__ = ["tanh_mlp_weights"]


def tanh_mlp_weights(hidden, head, hint: str) -> dict[str, np.ndarray]:
    """``W0, b0, ..., W_out, b_out`` of ``hidden`` (torch Linear layers with tanh between them) then the
    Linear ``head`` with two logits: what :class:`baselines.LearnedPolicy` computes (both backends export
    through this). ``hint`` says how to get that network from the backend, for the ``TypeError``."""
    import torch

    modules = list(hidden)
    for k, m in enumerate(modules):
        want = torch.nn.Linear if k % 2 == 0 else torch.nn.Tanh
        if not isinstance(m, want):
            raise TypeError(
                f"only Linear layers with tanh between them can be exported; layer {k} is {type(m).__name__} ({hint})"
            )
    layers = [m for m in modules if isinstance(m, torch.nn.Linear)] + [head]
    out = {}
    for k, layer in enumerate(layers):
        out[f"W{k}"] = layer.weight.detach().cpu().numpy().astype(np.float64)
        out[f"b{k}"] = layer.bias.detach().cpu().numpy().astype(np.float64)
    if out[f"W{len(layers) - 1}"].shape[0] != 2:
        raise TypeError("the action head must have two logits (hold, trigger)")
    return out
