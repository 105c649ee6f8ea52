"""The library of formations: the named shapes, random minimally rigid ones, and :func:`resolve_formation`.

Every formation here is a :class:`~formation_env.core.formation.Formation`, validated on construction like any
other; this module only builds them (and parses the names and specs that pick one).
"""

from __future__ import annotations

import functools
import os

import numpy as np

from .formation import Formation, _is_int

__all__ = [
    "FORMATION_NAMES",
    "MAX_RANDOM_AGENTS",
    "RANDOM_FAMILY_SEED",
    "make_formation",
    "random_family",
    "resolve_formation",
]


# ---------------------------------------------------------------- named shapes
def _regular_polygon(n: int, side: float = 1.0) -> np.ndarray:
    radius = side / (2 * np.sin(np.pi / n))
    a = 2 * np.pi * np.arange(n) / n + np.pi / 2
    return radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def _fan_polygon(n: int, name: str) -> Formation:
    """A regular n-gon: the cycle plus the fan of diagonals from vertex 0."""
    edges = [(i, (i + 1) % n) for i in range(n)] + [(0, k) for k in range(2, n - 1)]
    return Formation.from_positions(_regular_polygon(n), edges, name=name)


def _double_tetrahedron() -> Formation:
    # Two regular tetrahedra with side 2 sharing the face {0, 1, 2}; apex 3 on
    # the side of the paper's p4 (z > 0), apex 4 on the side of p5 (z < 0).
    side = 2.0
    tri = np.c_[_regular_polygon(3, side), np.zeros(3)]
    height = side * np.sqrt(2.0 / 3.0)
    target = np.vstack([tri, [0, 0, height], [0, 0, -height]])
    edges = [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3), (0, 4), (1, 4), (2, 4)]
    paper_initial = [
        [0.0, -1.0, 0.5],
        [1.8, 1.6, -0.1],
        [-0.2, 1.8, 0.05],
        [1.2, 1.9, 1.7],
        [-1.0, -1.5, -1.2],
    ]
    return Formation(3, edges, np.full(9, side), target, paper_initial, name="double_tetrahedron")


def _tetrahedron() -> Formation:
    tri = np.c_[_regular_polygon(3), np.zeros(3)]
    target = np.vstack([tri, [0, 0, np.sqrt(2.0 / 3.0)]])
    edges = [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3)]
    return Formation.from_positions(target, edges, name="tetrahedron")


def _octahedron() -> Formation:
    s = 1.0 / np.sqrt(2.0)  # edge length 1
    target = s * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    opposite = {(0, 1), (2, 3), (4, 5)}
    edges = [(i, j) for i in range(6) for j in range(i + 1, 6) if (i, j) not in opposite]
    return Formation.from_positions(target, edges, name="octahedron")


def _icosahedron() -> Formation:
    """The regular icosahedron, edge 2 (as the paper's scenario): 12 agents, 30 = 3n - 6 edges (Cauchy: rigid)."""
    phi = (1 + np.sqrt(5.0)) / 2
    pts = []
    for a in (-1.0, 1.0):
        for b in (-phi, phi):
            pts += [(0.0, a, b), (a, b, 0.0), (b, 0.0, a)]
    target = np.array(pts)
    d = np.linalg.norm(target[:, None] - target[None], axis=-1)
    edges = [(i, j) for i in range(12) for j in range(i + 1, 12) if abs(d[i, j] - 2.0) < 1e-9]
    return Formation.from_positions(target, edges, name="icosahedron")


def _triangle_strip(n: int = 10) -> Formation:
    """A strip of n - 2 unit equilateral triangles in the plane (2n - 3 edges): a long, thin 2-D formation."""
    pts = np.array([(k / 2, (k % 2) * np.sqrt(3) / 2) for k in range(n)])
    edges = [(k, k + 1) for k in range(n - 1)] + [(k, k + 2) for k in range(n - 2)]
    return Formation.from_positions(pts, edges, name="triangle_strip")


# ---------------------------------------------------------------- random formations
#: Smallest and largest desired distance of a random formation, relative to the
#: unit spacing of its seed simplex: a new vertex's edges are redrawn outside
#: this band, so no edge is negligible or dominant (convergence is judged per
#: edge, |e_k| / d_k^2, while the rate is set by mean d^2: measured on n = 8..20,
#: the band [0.6, 2] gives twice the sigma_r(R)^2 / mean d^2 of the band [0.3, 3]).
_MIN_RANDOM_DISTANCE = 0.6
_MAX_RANDOM_DISTANCE = 2.0
#: Floor on a new vertex's local conditioning, :func:`_vertex_conditioning`: the
#: smallest singular value of the unit directions of its edges (1 for orthogonal
#: edges, 0 when the vertex sits on the line / plane of its anchors, where the
#: framework loses infinitesimal rigidity), by dimension. 0.75 in 2-D is two
#: edges 64 to 116 degrees apart. Below it the vertex is redrawn. (Measured on
#: n = 30..300: a floor of 0.75 gives twice the rigidity margin of a floor of 0.35;
#: in 3-D a floor of 0.75 leaves some vertices no place among 1,000 choices of
#: anchors, so 3-D takes 0.6.)
_MIN_VERTEX_CONDITIONING = {2: 0.75, 3: 0.6}
#: Fraction of Henneberg steps that are edge splits (type II) rather than type I.
_EDGE_SPLIT_FRACTION = 0.3
#: Where on the split edge (a, b) a type II vertex is drawn: a + t (b - a) with t
#: uniform in this range, plus a normal offset of this std relative to |ab|. On
#: the line ab the split framework is infinitesimally rigid exactly when the
#: framework before the split is (Whiteley's proof of Henneberg II); near it, it
#: stays as well conditioned.
_SPLIT_POSITION = (0.3, 0.7)
_SPLIT_OFFSET = 0.02
#: Redraws of one new vertex (same anchors) before new anchors are picked.
_VERTEX_REDRAWS = 20
#: Choices of anchors for one new vertex before the growth gives up (never
#: reached in practice: a choice succeeds with probability well above 1%).
_ANCHOR_ATTEMPTS = 1000
#: Whole-graph redraws if the grown realization is still not infinitesimally rigid.
_GRAPH_ATTEMPTS = 10
#: Largest n of a random formation. Validation runs a dense SVD of the rigidity
#: matrix's core (O(n^3)): n = 1,000 in 3-D takes ~8 s on a loaded 2-core
#: machine, so this cap is about a minute; far beyond it a build would run for hours.
MAX_RANDOM_AGENTS = 2_000


def _check_seed(seed, what: str = "seed") -> int:
    if not _is_int(seed):
        raise TypeError(f"{what} must be a non-negative integer, got {seed!r} ({type(seed).__name__})")
    if seed < 0:
        raise ValueError(f"{what} must be a non-negative integer, got {seed!r}")
    return int(seed)


def _vertex_conditioning(directions: np.ndarray) -> np.ndarray:
    """Smallest singular value of each ``(dim, dim)`` matrix of unit ``directions`` (``(..., dim, dim)``): 0 when
    they are dependent."""
    unit = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    return np.linalg.svd(unit, compute_uv=False)[..., -1]


def _random_henneberg(dim: int, n: int, seed: int, name: str) -> Formation:
    """A random minimally rigid formation grown by Henneberg extensions.

    Starts from a simplex (triangle / tetrahedron) and repeatedly adds a vertex:
    type I joins it to ``dim`` existing vertices; type II (edge split) removes
    an edge (a, b) and joins the new vertex to a, b and ``dim - 1`` others.
    Both keep the graph minimally rigid. Each new vertex is placed
    well-conditioned: a type I vertex is drawn near its anchors, a type II
    vertex near the segment ab (see :data:`_SPLIT_POSITION`), and it is redrawn
    (new anchors after ``_VERTEX_REDRAWS`` tries) while one of its new edges
    is outside ``[_MIN_RANDOM_DISTANCE, _MAX_RANDOM_DISTANCE]`` or its local
    conditioning (:func:`_vertex_conditioning` of its edge directions; for
    type II, of ab's direction and its edges to the others) is below
    :data:`_MIN_VERTEX_CONDITIONING`. So the target never sits near a
    degenerate shape, and the growth succeeds at any n up to
    :data:`MAX_RANDOM_AGENTS`.
    """
    if not _is_int(n) or n < dim + 1:
        raise ValueError(f"{name} needs an integer n >= {dim + 1}, got n={n!r}")
    if n > MAX_RANDOM_AGENTS:
        raise ValueError(f"{name} needs n <= MAX_RANDOM_AGENTS = {MAX_RANDOM_AGENTS}, got n={n}")
    seed = _check_seed(seed)
    n = int(n)
    rng = np.random.default_rng(seed)
    last_error = None
    for _attempt in range(_GRAPH_ATTEMPTS):
        pts = np.zeros((n, dim))
        pts[: dim + 1] = _regular_polygon(3) if dim == 2 else _tetrahedron().target_positions
        edges = [(i, j) for i in range(dim + 1) for j in range(i + 1, dim + 1)]
        v, tries = dim + 1, 0
        while v < n:
            tries += 1
            if tries > _ANCHOR_ATTEMPTS:
                raise RuntimeError(
                    f"{name}: no well-conditioned place for vertex {v} after {_ANCHOR_ATTEMPTS} "
                    f"choices of anchors (n={n}, seed={seed})"
                )
            split = rng.random() < _EDGE_SPLIT_FRACTION
            if split:
                k_split = int(rng.integers(len(edges)))
                a, b = edges[k_split]
                others = np.setdiff1d(np.arange(v), (a, b))
                extra = rng.choice(others, size=dim - 1, replace=False).tolist()
                anchors = [a, b, *extra]
                ab = pts[b] - pts[a]
            else:
                anchors = rng.choice(v, size=dim, replace=False).tolist()
            anchor_pts = pts[anchors]
            centre = anchor_pts.mean(axis=0)
            # All _VERTEX_REDRAWS candidate places at once; the first acceptable one is taken.
            if split:
                t = rng.uniform(*_SPLIT_POSITION, size=(_VERTEX_REDRAWS, 1))
                points = (
                    pts[a] + t * ab + rng.normal(scale=_SPLIT_OFFSET * np.linalg.norm(ab), size=(_VERTEX_REDRAWS, dim))
                )
                directions = np.concatenate(
                    [np.broadcast_to(ab, (_VERTEX_REDRAWS, 1, dim)), points[:, None] - pts[extra][None]], axis=1
                )
            else:
                points = centre + rng.normal(scale=1.0, size=(_VERTEX_REDRAWS, dim))
                directions = points[:, None] - anchor_pts[None]
            lengths = np.linalg.norm(points[:, None] - anchor_pts[None], axis=-1)
            good = (
                (lengths.min(axis=1) >= _MIN_RANDOM_DISTANCE)
                & (lengths.max(axis=1) <= _MAX_RANDOM_DISTANCE)
                & (_vertex_conditioning(directions) >= _MIN_VERTEX_CONDITIONING[dim])
            )
            if not good.any():
                continue  # this vertex's anchors leave no well-conditioned place: pick new ones
            point = points[int(np.argmax(good))]
            if split:
                edges.pop(k_split)
            pts[v] = point
            edges += [(int(k), v) for k in anchors]
            v, tries = v + 1, 0
        try:
            return Formation.from_positions(pts, edges, name=name)
        except ValueError as exc:  # a realization that is not infinitesimally rigid (measure zero)
            last_error = exc
    raise RuntimeError(f"could not draw an infinitesimally rigid {name} with n={n}, seed={seed}: {last_error}")


# ---------------------------------------------------------------- by name
_LIBRARY = {
    "triangle": lambda: Formation.from_positions(_regular_polygon(3), [(0, 1), (1, 2), (0, 2)], name="triangle"),
    "square": lambda: Formation.from_positions(
        _regular_polygon(4, 1.0), [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2)], name="square"
    ),
    "pentagon": lambda: _fan_polygon(5, "pentagon"),
    "hexagon": lambda: _fan_polygon(6, "hexagon"),
    "tetrahedron": _tetrahedron,
    "double_tetrahedron": _double_tetrahedron,
    "octahedron": _octahedron,
    "icosahedron": _icosahedron,
    "triangle_strip": _triangle_strip,
}
_RANDOM = {"random_2d": 2, "random_3d": 3}

#: Every name :func:`make_formation` knows.
FORMATION_NAMES = tuple(_LIBRARY) + tuple(_RANDOM)


def make_formation(name: str, *, n: int | None = None, seed: int = 0) -> Formation:
    """A formation from the library by name.

    ``random_2d`` / ``random_3d`` take ``n`` (number of agents, default 8) and
    ``seed``; the fixed shapes take neither.
    """
    if not isinstance(name, str):
        raise TypeError(f"formation name must be a string, got {name!r}")
    if name in _RANDOM:
        return _random_henneberg(_RANDOM[name], 8 if n is None else n, seed, name)
    if name not in _LIBRARY:
        raise ValueError(f"unknown formation {name!r}; known formations: {', '.join(FORMATION_NAMES)}")
    if n is not None:
        raise ValueError(f"formation {name!r} has a fixed size; n={n!r} applies only to random_2d / random_3d")
    if not (_is_int(seed) and seed == 0):
        raise ValueError(f"formation {name!r} is fixed; seed={seed!r} applies only to random_2d / random_3d")
    return _LIBRARY[name]()


@functools.lru_cache(maxsize=32)
def _random_spec(text: str) -> Formation:
    """``"random_3d:12"`` or ``"random_3d:12:7"`` (n, then the seed, default 0), named by the spec.

    Cached: a spec names one immutable formation, and building and validating a large one takes
    seconds (training resolves the same spec in every config copy and env runner)."""
    kind, *rest = text.split(":")
    if len(rest) > 2 or not all(r.strip().isdigit() for r in rest):
        raise ValueError(f"bad formation spec {text!r}; expected {kind}:N or {kind}:N:SEED with integers")
    n, seed = int(rest[0]), int(rest[1]) if len(rest) > 1 else 0
    f = make_formation(kind, n=n, seed=seed)
    object.__setattr__(f, "name", f"{kind}:{n}:{seed}")
    return f


#: The seed of a family spec ``random_2d:N:*``: a new random formation each episode (training only).
RANDOM_FAMILY_SEED = "*"


def random_family(spec) -> tuple[int, int] | None:
    """``(dim, n)`` of a family spec ``"random_2d:N:*"`` / ``"random_3d:N:*"`` (a new random N-agent formation
    each episode, as training's resampled parts draw them), or None for anything that is not such a spec.

    A spec whose seed is ``*`` but whose kind or ``N`` is wrong is a ``ValueError`` naming what is expected."""
    if not isinstance(spec, str) or not spec.endswith(":" + RANDOM_FAMILY_SEED):
        return None
    kind, *rest = spec.split(":")
    if kind not in _RANDOM or len(rest) != 2:
        raise ValueError(
            f"bad formation family {spec!r}; expected random_2d:N:{RANDOM_FAMILY_SEED} or "
            f"random_3d:N:{RANDOM_FAMILY_SEED} with an integer N"
        )
    dim, text = _RANDOM[kind], rest[0].strip()
    if not text.isdigit():
        raise ValueError(f"bad formation family {spec!r}; N must be an integer, got {rest[0]!r}")
    n = int(text)
    if not dim + 1 <= n <= MAX_RANDOM_AGENTS:
        raise ValueError(
            f"bad formation family {spec!r}; {kind} needs N from {dim + 1} to MAX_RANDOM_AGENTS = "
            f"{MAX_RANDOM_AGENTS}, got {n}"
        )
    return dim, n


def resolve_formation(spec) -> Formation:
    """A :class:`Formation` from a Formation, a library name, ``"random_2d:N[:SEED]"``, or a JSON path.

    A family ``"random_2d:N:*"`` (:func:`random_family`) is refused: it names a formation per episode, not one."""
    if isinstance(spec, Formation):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        text = os.fspath(spec)
        if text in FORMATION_NAMES:
            return make_formation(text)
        if random_family(text) is not None:
            raise ValueError(
                f"{text!r} is a family of formations (a new random one each episode, for training), not one "
                f"formation: give a seed ({text[: -len(RANDOM_FAMILY_SEED)]}SEED) for one of them"
            )
        if text.split(":")[0] in _RANDOM and ":" in text:
            return _random_spec(text)
        if text.endswith(".json") or os.path.exists(text):
            if not os.path.exists(text):
                raise ValueError(f"formation file {text!r} does not exist")
            return Formation.from_json(text)
        raise ValueError(f"unknown formation {text!r}; known formations: {', '.join(FORMATION_NAMES)}, or a .json file")
    raise TypeError(f"formation must be a Formation, a library name or a JSON path, got {type(spec).__name__}")
