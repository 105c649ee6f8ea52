"""The target formation: graph, desired distances, optional shapes; a library.

A :class:`Formation` is validated on construction: it is refused unless its
graph is connected, generically rigid and (unless ``allow_redundant=True``)
minimally rigid, and its target realization (when given) is infinitesimally
rigid with the stated distances.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .geometry import Graph, edge_vectors
from .rigidity import (
    is_connected,
    is_generically_rigid,
    is_infinitesimally_rigid,
    rigid_rank,
)

__all__ = ["Formation", "make_formation", "resolve_formation", "FORMATION_NAMES", "check_positions"]

#: Relative tolerance when checking that target positions realize the distances.
DISTANCE_RTOL = 1e-6


def check_positions(positions, n: int, dim: int, what: str, graph: Graph | None = None) -> np.ndarray:
    """Validate an ``(n, dim)`` array of positions; returns a float64 copy.

    Raises ``ValueError`` naming ``what`` for a wrong shape or non-finite
    entries, and (when ``graph`` is given) for coincident neighbours, where the
    gradient would be undefined in direction.
    """
    try:
        p = np.array(positions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{what} must be a numeric array of shape ({n}, {dim}), got {positions!r}") from exc
    if p.shape != (n, dim):
        raise ValueError(f"{what} must have shape ({n}, {dim}) (n agents, dim), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = np.argwhere(~np.isfinite(p))[0]
        raise ValueError(f"{what} must be finite, got {p[tuple(bad)]} at index {tuple(int(b) for b in bad)}")
    if graph is not None and graph.m:
        lengths = np.linalg.norm(edge_vectors(p, graph), axis=-1)
        scale = max(float(np.abs(p).max()), 1.0)
        if np.any(lengths <= 1e-12 * scale):
            k = int(np.argmin(lengths))
            i, j = graph.edges[k]
            raise ValueError(f"{what}: neighbours {i} and {j} coincide (edge {k} has length {lengths[k]:.3g})")
    return p


@dataclass(frozen=True, eq=False)
class Formation:
    """A rigid target formation.

    Arguments:
        dim: space dimension, 2 or 3.
        edges: ``(m, 2)`` 0-based vertex pairs (undirected, no duplicates).
        distances: ``(m,)`` desired distances ``d_k > 0`` (length units).
        target_positions: optional ``(n, dim)`` realization of the target shape.
        initial_positions: optional ``(n, dim)`` default start (the paper's, say).
        name: a label.
        allow_redundant: accept a rigid graph with more than the minimal number
            of edges (the paper's analysis assumes minimal rigidity).
        n: number of agents; inferred from the edges or the positions if omitted.
    """

    dim: int
    edges: np.ndarray
    distances: np.ndarray
    target_positions: np.ndarray | None = None
    initial_positions: np.ndarray | None = None
    name: str = "formation"
    allow_redundant: bool = False
    n: int | None = None
    graph: Graph = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if isinstance(self.dim, bool) or not isinstance(self.dim, (int, np.integer)) or self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim!r}")
        set_(self, "dim", int(self.dim))
        edges = np.asarray(self.edges)
        if edges.size == 0:
            raise ValueError("edges must hold at least one pair, got none")
        if edges.ndim != 2 or edges.shape[1] != 2:
            raise ValueError(f"edges must be an (m, 2) array of vertex pairs, got shape {edges.shape}")
        if edges.dtype.kind not in "iu":
            if edges.dtype.kind == "f" and np.all(edges == np.round(edges)):
                edges = edges.astype(np.int64)
            else:
                raise TypeError(f"edges must be integer vertex indices, got dtype {edges.dtype}")
        edges = edges.astype(np.int64)
        n = int(edges.max()) + 1 if self.n is None else self.n
        n = int(n)
        if n < 2:
            raise ValueError(f"a formation needs at least 2 agents, got n={n}")
        bad = (edges < 0) | (edges >= n)
        if bad.any():
            k = int(np.argwhere(bad.any(axis=1))[0, 0])
            raise ValueError(f"edge {k} = {tuple(edges[k].tolist())} is out of range for n={n} agents (indices 0..{n - 1})")
        loops = edges[:, 0] == edges[:, 1]
        if loops.any():
            k = int(np.argmax(loops))
            raise ValueError(f"edge {k} = {tuple(edges[k].tolist())} is a self-loop")
        seen: dict[tuple[int, int], int] = {}
        for k, (i, j) in enumerate(edges):
            key = (int(min(i, j)), int(max(i, j)))
            if key in seen:
                raise ValueError(f"edge {k} = {(int(i), int(j))} duplicates edge {seen[key]}")
            seen[key] = k
        m = len(edges)
        try:
            distances = np.array(self.distances, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"distances must be numbers, got {self.distances!r}") from exc
        if distances.shape != (m,):
            raise ValueError(f"distances must have one entry per edge ({m}), got {distances.size}")
        if not np.all(np.isfinite(distances)) or np.any(distances <= 0):
            k = int(np.argmax(~np.isfinite(distances) | (distances <= 0)))
            raise ValueError(f"distances must be positive and finite, got d[{k}] = {distances[k]}")
        if not is_connected(n, edges):
            raise ValueError(f"the graph is disconnected (n={n}, edges={edges.tolist()})")
        need = rigid_rank(n, self.dim)
        if not is_generically_rigid(n, edges, self.dim):
            raise ValueError(
                f"the graph is not rigid in {self.dim}-D: its generic rigidity rank is below "
                f"{need}, so the shape can flex (n={n}, m={m})"
            )
        if m != need and not self.allow_redundant:
            raise ValueError(
                f"the graph is rigid but not minimally rigid: m={m} edges, a minimally rigid "
                f"graph on n={n} agents in {self.dim}-D has {need}; pass allow_redundant=True to accept it"
            )
        graph = Graph.from_edges(n, edges)
        set_(self, "n", n)
        set_(self, "edges", graph.edges)
        distances.setflags(write=False)
        set_(self, "distances", distances)
        set_(self, "graph", graph)
        if self.target_positions is not None:
            target = check_positions(self.target_positions, n, self.dim, "target_positions", graph)
            lengths = np.linalg.norm(edge_vectors(target, graph), axis=-1)
            mismatch = np.abs(lengths - distances) > DISTANCE_RTOL * distances
            if mismatch.any():
                k = int(np.argmax(mismatch))
                raise ValueError(
                    f"target_positions do not realize the distances: edge {k} has length "
                    f"{lengths[k]:.6g}, desired {distances[k]:.6g}"
                )
            if not is_infinitesimally_rigid(target, edges):
                raise ValueError("target_positions are not infinitesimally rigid (rank R(p) too low)")
            target.setflags(write=False)
            set_(self, "target_positions", target)
        if self.initial_positions is not None:
            init = check_positions(self.initial_positions, n, self.dim, "initial_positions", graph)
            init.setflags(write=False)
            set_(self, "initial_positions", init)
        set_(self, "name", str(self.name))

    # ------------------------------------------------------------------ views
    @property
    def m(self) -> int:
        """Number of edges."""
        return len(self.edges)

    @cached_property
    def scale(self) -> float:
        """Mean desired distance (length units): the formation's size."""
        return float(self.distances.mean())

    @cached_property
    def time_unit(self) -> float:
        """``mean_k d_k^2`` (length^2): the law ``p' = -g`` runs at rates proportional to it, so
        ``t * time_unit`` is dimensionless time (4 per second on the paper's double tetrahedron)."""
        return float(np.mean(self.distances**2))

    def __repr__(self) -> str:
        return f"Formation(name={self.name!r}, dim={self.dim}, n={self.n}, m={self.m})"

    # ----------------------------------------------------------- constructors
    @classmethod
    def from_positions(cls, positions, edges, name: str = "formation", **kwargs) -> "Formation":
        """The formation whose desired distances are those of ``positions``."""
        p = np.asarray(positions, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise ValueError(f"positions must be (n, 2) or (n, 3), got shape {p.shape}")
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        if e.size and (e.min() < 0 or e.max() >= len(p)):
            raise ValueError(f"edges index agents 0..{len(p) - 1}, got {e.min()}..{e.max()}")
        d = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=-1)
        return cls(p.shape[1], e, d, target_positions=p, name=name, **kwargs)

    def perturbed_positions(self, rng: np.random.Generator, noise: float) -> np.ndarray:
        """The target shape plus Gaussian noise of std ``noise * scale`` per coordinate: ``(n, d)``."""
        if self.target_positions is None:
            raise ValueError(f"formation {self.name!r} has no target_positions to perturb")
        if not np.isfinite(noise) or noise < 0:
            raise ValueError(f"noise must be non-negative and finite, got {noise}")
        return self.target_positions + rng.normal(scale=noise * self.scale, size=(self.n, self.dim))

    def to_dict(self) -> dict:
        out = {"name": self.name, "dim": self.dim, "edges": self.edges.tolist(), "distances": self.distances.tolist()}
        if self.target_positions is not None:
            out["target_positions"] = self.target_positions.tolist()
        if self.initial_positions is not None:
            out["initial_positions"] = self.initial_positions.tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict, **kwargs) -> "Formation":
        known = {"name", "dim", "edges", "distances", "target_positions", "initial_positions"}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown formation keys {sorted(unknown)}; expected some of {sorted(known)}")
        missing = {"dim", "edges", "distances"} - set(data)
        if missing:
            raise ValueError(f"formation is missing required keys {sorted(missing)}")
        return cls(
            data["dim"],
            data["edges"],
            data["distances"],
            target_positions=data.get("target_positions"),
            initial_positions=data.get("initial_positions"),
            name=data.get("name", "formation"),
            **kwargs,
        )

    def to_json(self, path: str | os.PathLike) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_json(cls, path: str | os.PathLike, **kwargs) -> "Formation":
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise ValueError(f"{path} must hold a JSON object, got {type(data).__name__}")
        data.setdefault("name", Path(path).stem)
        return cls.from_dict(data, **kwargs)


# ---------------------------------------------------------------- library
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


#: Smallest desired distance of a random formation, relative to the unit spacing.
_MIN_RANDOM_DISTANCE = 0.3


def _random_henneberg(dim: int, n: int, seed: int, name: str) -> Formation:
    """A random minimally rigid formation grown by Henneberg extensions.

    Starts from a simplex (triangle / tetrahedron) and repeatedly adds a vertex:
    type I joins it to ``dim`` existing vertices; type II (edge split) removes
    an edge (a, b) and joins the new vertex to a, b and ``dim - 1`` others.
    Both keep the graph minimally rigid; each new point is drawn near its
    anchors, and a realization that is not infinitesimally rigid or has a
    too-short edge is redrawn.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < dim + 1:
        raise ValueError(f"{name} needs an integer n >= {dim + 1}, got n={n!r}")
    rng = np.random.default_rng(seed)
    for _attempt in range(100):
        if dim == 2:
            pts = list(_regular_polygon(3))
        else:
            pts = list(_tetrahedron().target_positions)
        edges = [(i, j) for i in range(dim + 1) for j in range(i + 1, dim + 1)]
        while len(pts) < n:
            v = len(pts)
            if rng.random() < 0.3 and len(pts) > dim + 1:
                a, b = edges.pop(int(rng.integers(len(edges))))
                others = [k for k in range(v) if k not in (a, b)]
                anchors = [a, b, *rng.choice(others, size=dim - 1, replace=False).tolist()]
            else:
                anchors = rng.choice(v, size=dim, replace=False).tolist()
            centre = np.mean([pts[k] for k in anchors], axis=0)
            pts.append(centre + rng.normal(scale=1.0, size=dim))
            edges += [(int(k), v) for k in anchors]
        p = np.asarray(pts)
        d = np.linalg.norm(p[[i for i, _ in edges]] - p[[j for _, j in edges]], axis=-1)
        if d.min() >= _MIN_RANDOM_DISTANCE and is_infinitesimally_rigid(p, edges):
            return Formation.from_positions(p, edges, name=name)
    raise RuntimeError(f"could not draw an infinitesimally rigid {name} with n={n}, seed={seed}")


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
    if name in _RANDOM:
        return _random_henneberg(_RANDOM[name], 8 if n is None else n, seed, name)
    if name not in _LIBRARY:
        raise ValueError(f"unknown formation {name!r}; known formations: {', '.join(FORMATION_NAMES)}")
    if n is not None:
        raise ValueError(f"formation {name!r} has a fixed size; n={n} applies only to random_2d / random_3d")
    return _LIBRARY[name]()


def _random_spec(text: str) -> Formation:
    """``"random_3d:12"`` or ``"random_3d:12:7"`` (n, then the seed, default 0), named by the spec."""
    kind, *rest = text.split(":")
    if len(rest) > 2 or not all(r.strip().isdigit() for r in rest):
        raise ValueError(f"bad formation spec {text!r}; expected {kind}:N or {kind}:N:SEED with integers")
    n, seed = int(rest[0]), int(rest[1]) if len(rest) > 1 else 0
    f = make_formation(kind, n=n, seed=seed)
    object.__setattr__(f, "name", f"{kind}:{n}:{seed}")
    return f


def resolve_formation(spec) -> Formation:
    """A :class:`Formation` from a Formation, a library name, ``"random_2d:N[:SEED]"``, or a JSON path."""
    if isinstance(spec, Formation):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        text = os.fspath(spec)
        if text in FORMATION_NAMES:
            return make_formation(text)
        if text.split(":")[0] in _RANDOM and ":" in text:
            return _random_spec(text)
        if text.endswith(".json") or os.path.exists(text):
            if not os.path.exists(text):
                raise ValueError(f"formation file {text!r} does not exist")
            return Formation.from_json(text)
        raise ValueError(f"unknown formation {text!r}; known formations: {', '.join(FORMATION_NAMES)}, or a .json file")
    raise TypeError(f"formation must be a Formation, a library name or a JSON path, got {type(spec).__name__}")
