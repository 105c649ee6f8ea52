import json
import os
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")

from formation_env import make_formation  # noqa: E402
from formation_env.core import INVARIANT_FEATURES  # noqa: E402

#: Formations exercised by the environment tests: 2-D and 3-D, small and random.
ENV_FORMATIONS = ["triangle", "hexagon", "double_tetrahedron", "octahedron"]


def library_formations():
    out = [
        make_formation(name)
        for name in ("triangle", "square", "pentagon", "hexagon", "tetrahedron", "double_tetrahedron", "octahedron")
    ]
    out += [make_formation("random_2d", n=n, seed=s) for n, s in [(4, 0), (9, 1), (15, 2)]]
    out += [make_formation("random_3d", n=n, seed=s) for n, s in [(5, 0), (10, 1), (20, 2)]]
    return out


@pytest.fixture(params=library_formations(), ids=lambda f: f"{f.name}-n{f.n}")
def formation(request):
    return request.param


def random_run_folder(path: Path, seed=0, hidden=(16, 16), env_kwargs=None) -> Path:
    """A run folder with random actor weights (what LearnedPolicy reads; no training needed); ``env_kwargs``
    (a list of dicts) is recorded in config.json when given, as a training run records its environments."""
    rng = np.random.default_rng(seed)
    sizes = [len(INVARIANT_FEATURES), *hidden, 2]
    weights = {}
    for k in range(len(sizes) - 1):
        weights[f"W{k}"] = rng.normal(size=(sizes[k + 1], sizes[k]))
        weights[f"b{k}"] = rng.normal(size=sizes[k + 1])
    path.mkdir(parents=True, exist_ok=True)
    np.savez(path / "policy.npz", **weights)
    config = {"features": list(INVARIANT_FEATURES), **({"env_kwargs": env_kwargs} if env_kwargs is not None else {})}
    (path / "config.json").write_text(json.dumps(config))
    return path
