import os

import matplotlib
import pytest

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")

from formation_env import make_formation  # noqa: E402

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
