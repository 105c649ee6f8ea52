"""The target formation: graph, desired distances, optional shapes; a library.

A :class:`Formation` is validated on construction: it is refused unless its
graph is connected, generically rigid and (unless ``allow_redundant=True``)
minimally rigid, and its target realization (when given) is infinitesimally
rigid with the stated distances.
"""

from __future__ import annotations

import functools
import json
import os
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .geometry import Graph, edge_lengths, edge_vectors, read_only_state
from .realization import REALIZATION_RTOL, SEARCH_MAX_UNKNOWNS, cayley_menger_violations, find_realization
from .rigidity import (
    generic_rigidity_rank,
    is_connected,
    is_generically_rigid,
    is_infinitesimally_rigid,
    rigid_rank,
    rigidity_rank,
)

__all__ = ["UnrealisedDistancesWarning", "Formation", "make_formation", "resolve_formation", "FORMATION_NAMES", "check_positions"]

#: Relative tolerance when checking that target positions realize the distances.
DISTANCE_RTOL = 1e-6
#: Range of a desired distance: the law reads ``d_k^2`` (the time unit ``mean_k d_k^2``, the normalized
#: errors ``e_k / d_k^2``), which stays a normal float64 (2.2e-308 .. 1.8e308) for every edge of the largest
#: formation (6,000 edges: their sum of squares stays below 6e307) only inside this range.
MIN_DISTANCE, MAX_DISTANCE = 1e-152, 1e152
#: Neighbours closer than this times the largest coordinate magnitude coincide
#: (p_i - p_j is then mostly roundoff: ~1e4 ulps of the coordinates).
COINCIDENT_RTOL = 1e-12
class UnrealisedDistancesWarning(UserWarning):
    """No realization of a formation's distances was found (they may admit no shape)."""


#: Seed of the Generator that draws the generic realizations of the rigidity
#: test and the starts of the realization search: a formation's validation is
#: deterministic.
VALIDATION_SEED = 0


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _check_index_range(edges: np.ndarray) -> None:
    """Refuse edge indices that do not fit an int64 (a cast would wrap them to nonsense), naming the value."""
    limit = np.iinfo(np.int64).max
    if edges.dtype.kind == "u" and edges.max() <= limit:
        return
    if edges.dtype.kind == "i":
        return
    with np.errstate(invalid="ignore"):
        bad = (edges > limit) | (edges < -limit)
    if bad.any():
        k = int(np.argwhere(bad.any(axis=1))[0, 0])
        shown = tuple(float(x) if edges.dtype.kind == "f" else int(x) for x in edges[k])
        raise ValueError(f"edge {k} = {shown} holds an agent index beyond any formation (at most {limit})")


def _reject_non_numbers(value, what: str, allow_float: bool = True) -> None:
    """Refuse strings, booleans and other non-numbers anywhere inside ``value`` (numpy would coerce them)."""
    arr = np.asarray(value, dtype=object) if not isinstance(value, np.ndarray) else value
    if isinstance(arr, np.ndarray) and arr.dtype != object:
        kinds = "iuf" if allow_float else "iu"
        if arr.dtype.kind not in kinds:
            raise TypeError(f"{what} must hold numbers, got dtype {arr.dtype} ({value!r:.200})")
        return
    for x in np.ravel(arr):
        if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
            raise TypeError(f"{what} must hold numbers, got {x!r} ({type(x).__name__}) in {value!r:.200}")


def check_positions(positions, n: int, dim: int, what: str, graph: Graph | None = None) -> np.ndarray:
    """Validate an ``(n, dim)`` array of positions; returns a float64 copy.

    Raises ``ValueError`` naming ``what`` for a wrong shape or non-finite
    entries, and (when ``graph`` is given) for coincident neighbours, where the
    gradient would be undefined in direction.
    """
    try:
        _reject_non_numbers(positions, what)
        p = np.array(positions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{what} must be a numeric array of shape ({n}, {dim}), got {positions!r:.200}") from exc
    if p.shape != (n, dim):
        raise ValueError(f"{what} must have shape ({n}, {dim}) (n agents, dim), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = np.argwhere(~np.isfinite(p))[0]
        raise ValueError(f"{what} must be finite, got {p[tuple(bad)]} at index {tuple(int(b) for b in bad)}")
    if graph is not None and graph.m:
        lengths = np.linalg.norm(edge_vectors(p, graph), axis=-1)
        # Relative to the coordinates' own magnitude (the roundoff of p_i - p_j), never
        # to an absolute 1: a formation 1e-13 across is as good as one 1 across.
        scale = float(np.abs(p).max())
        if np.any(lengths <= COINCIDENT_RTOL * scale):
            k = int(np.argmin(lengths))
            i, j = graph.edges[k]
            raise ValueError(f"{what}: neighbours {i} and {j} coincide (edge {k} has length {lengths[k]:.3g})")
    return p


# ------------------------------------------------------------- validation
# The checks of Formation.__post_init__, one concern each, in the order it runs them: the order is part of
# the contract (an input wrong in two ways is refused for the first), and each needs what the earlier ones
# established (int64 edges before the agent count, the count before index ranges, a connected graph before
# its Graph, distances before a target is compared with them).


def _check_dim(dim) -> int:
    """The space dimension as an int: 2 or 3 (a bool is no dimension)."""
    if not _is_int(dim) or dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim!r}")
    return int(dim)


def _check_scalar_arguments(allow_redundant, name, n) -> None:
    """Refuse a non-bool ``allow_redundant``, a non-string ``name`` and a non-integer ``n`` (None infers it)."""
    if not isinstance(allow_redundant, (bool, np.bool_)):
        raise TypeError(f"allow_redundant must be True or False, got {allow_redundant!r}")
    if not isinstance(name, str):
        raise TypeError(f"name must be a string, got {name!r}")
    if n is not None and not _is_int(n):
        raise TypeError(f"n must be an integer number of agents, got {n!r}")


def _edge_array(edges_in) -> np.ndarray:
    """The edges as an int64 ``(m, 2)`` array, ``m >= 1``: refuses other shapes, non-numbers, non-integral
    floats and indices beyond int64 (integral floats are accepted, as JSON may give them)."""
    try:
        edges = np.asarray(edges_in)
    except ValueError as exc:
        raise ValueError(f"edges must be an (m, 2) array of vertex pairs, got {edges_in!r:.200}") from exc
    if edges.size == 0:
        raise ValueError("edges must hold at least one pair, got none")
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ValueError(f"edges must be an (m, 2) array of vertex pairs, got shape {edges.shape}")
    if edges.dtype.kind == "O" or not isinstance(edges_in, np.ndarray):
        _reject_non_numbers(edges_in, "edges")
    if edges.dtype.kind not in "iu":
        if edges.dtype.kind == "f" and np.all(edges == np.round(edges)):
            _check_index_range(edges)
            edges = edges.astype(np.int64)
        else:
            raise TypeError(f"edges must be integer vertex indices, got dtype {edges.dtype}")
    _check_index_range(edges)
    return edges.astype(np.int64)


def _agent_count(edges: np.ndarray, n) -> int:
    """``n``, or one more than the largest index of the ``(m, 2)`` edges when None; at least 2."""
    count = int(edges.max()) + 1 if n is None else int(n)
    if count < 2:
        raise ValueError(f"a formation needs at least 2 agents, got n={count}")
    return count


def _check_edge_indices(edges: np.ndarray, n: int) -> None:
    """Every index of the ``(m, 2)`` edges names one of the ``n`` agents."""
    bad = (edges < 0) | (edges >= n)
    if bad.any():
        k = int(np.argwhere(bad.any(axis=1))[0, 0])
        raise ValueError(f"edge {k} = {tuple(edges[k].tolist())} is out of range for n={n} agents "
                         f"(indices 0..{n - 1})")


def _check_no_self_loops(edges: np.ndarray) -> None:
    loops = edges[:, 0] == edges[:, 1]
    if loops.any():
        k = int(np.argmax(loops))
        raise ValueError(f"edge {k} = {tuple(edges[k].tolist())} is a self-loop")


def _check_no_duplicate_edges(edges: np.ndarray) -> None:
    """No pair appears twice, in either orientation (the graph is simple and undirected)."""
    seen: dict[tuple[int, int], int] = {}
    for k, (i, j) in enumerate(edges.tolist()):
        key = (min(i, j), max(i, j))
        if key in seen:
            raise ValueError(f"edge {k} = {(i, j)} duplicates edge {seen[key]}")
        seen[key] = k


def _check_every_agent_has_an_edge(edges: np.ndarray, n: int) -> None:
    """Every agent needs an edge, so n <= the number of distinct endpoints: checked on the edges alone
    (never allocating n entries, which n = 10**12 would exhaust)."""
    used = np.unique(edges)
    if len(used) < n:
        gaps = np.flatnonzero(used != np.arange(len(used)))
        lonely = int(gaps[0]) if gaps.size else len(used)
        raise ValueError(f"agent {lonely} has no edge (n={n}, but the edges touch only {len(used)} agents; "
                         "every agent needs a neighbour)")


def _distance_array(distances_in, m: int) -> np.ndarray:
    """The distances as a float64 ``(m,)`` array, each positive, finite and inside
    ``[MIN_DISTANCE, MAX_DISTANCE]``."""
    _reject_non_numbers(distances_in, "distances")
    try:
        distances = np.array(distances_in, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"distances must be numbers, got {distances_in!r:.200}") from exc
    if distances.shape != (m,):
        raise ValueError(f"distances must have one entry per edge ({m}), got {distances.size}")
    if not np.all(np.isfinite(distances)) or np.any(distances <= 0):
        k = int(np.argmax(~np.isfinite(distances) | (distances <= 0)))
        raise ValueError(f"distances must be positive and finite, got d[{k}] = {distances[k]}")
    out = (distances < MIN_DISTANCE) | (distances > MAX_DISTANCE)
    if out.any():
        k = int(np.argmax(out))
        raise ValueError(f"distances must lie in [{MIN_DISTANCE:g}, {MAX_DISTANCE:g}] (their squares, which the "
                         f"law reads, must stay normal float64 numbers), got d[{k}] = {distances[k]:.6g}")
    return distances


def _check_connected(n: int, edges: np.ndarray) -> None:
    if not is_connected(n, edges):
        raise ValueError(f"the graph is disconnected (n={n}, edges={str(edges.tolist())[:200]})")


def _target_array(target_positions, n: int, dim: int, graph: Graph, distances: np.ndarray) -> np.ndarray | None:
    """``target_positions`` as a float64 ``(n, dim)`` array (None stays None), refused unless its edge
    lengths are the ``(m,)`` distances to within :data:`DISTANCE_RTOL`."""
    if target_positions is None:
        return None
    target = check_positions(target_positions, n, dim, "target_positions", graph)
    lengths = np.linalg.norm(edge_vectors(target, graph), axis=-1)
    mismatch = np.abs(lengths - distances) > DISTANCE_RTOL * distances
    if mismatch.any():
        k = int(np.argmax(mismatch))
        raise ValueError(
            f"target_positions do not realize the distances: edge {k} has length "
            f"{lengths[k]:.6g}, desired {distances[k]:.6g}"
        )
    return target


def _check_generically_rigid(n: int, edges: np.ndarray, dim: int, target_rank: int | None) -> None:
    """The graph is generically rigid in ``dim``-D. An infinitesimally rigid target (``target_rank``, the rank
    of its rigidity matrix, at full rank) proves it; only without one (or when it fails) is the exact
    modular test needed."""
    need = rigid_rank(n, dim)
    if target_rank != need and not is_generically_rigid(n, edges, dim, np.random.default_rng(VALIDATION_SEED)):
        rank = generic_rigidity_rank(n, edges, dim, np.random.default_rng(VALIDATION_SEED))
        raise ValueError(
            f"the graph is not rigid in {dim}-D: its generic rigidity rank is {rank} < "
            f"{need}, so the shape can flex (n={n}, m={len(edges)})"
        )


def _check_minimally_rigid(n: int, m: int, dim: int, allow_redundant: bool) -> None:
    """A rigid graph has exactly the minimal number of edges, unless ``allow_redundant``."""
    need = rigid_rank(n, dim)
    if m != need and not allow_redundant:
        raise ValueError(
            f"the graph is rigid but not minimally rigid: m={m} edges, a minimally rigid "
            f"graph on n={n} agents in {dim}-D has {need}; pass allow_redundant=True to accept it"
        )


def _check_target_rigid(n: int, dim: int, target_rank: int | None) -> None:
    """A given target (``target_rank`` not None) is infinitesimally rigid: its rigidity matrix has full rank."""
    need = rigid_rank(n, dim)
    if target_rank is not None and target_rank != need:
        raise ValueError(
            f"target_positions are not infinitesimally rigid (rank R(p) = {target_rank} < {need}: "
            "a degenerate shape, e.g. collinear in 2-D, where the formation can flex to first order)"
        )


def _search_realization(name: str, n: int, dim: int, edges: np.ndarray, distances: np.ndarray) -> np.ndarray | None:
    """An ``(n, dim)`` infinitesimally rigid realization of the ``(m,)`` distances, or None.

    Distances that fail the exact Cayley-Menger check are refused; when the search is skipped (more than
    ``SEARCH_MAX_UNKNOWNS`` unknowns) or finds nothing, an :class:`UnrealisedDistancesWarning` says so
    (``stacklevel`` 4: this function, ``__post_init__``, the dataclass ``__init__``, then the caller, whose
    line the warning names)."""
    flat = cayley_menger_violations(n, edges, distances, dim)
    if flat:
        raise ValueError(f"distances admit no {dim}-D shape: {flat[0]}"
                         + (f" (and {len(flat) - 1} more)" if len(flat) > 1 else ""))
    if n * dim > SEARCH_MAX_UNKNOWNS:
        warnings.warn(
            f"formation {name!r}: no realization of the distances was searched for ({n} agents in "
            f"{dim}-D is {n * dim} unknowns, more than SEARCH_MAX_UNKNOWNS = {SEARCH_MAX_UNKNOWNS}); "
            "only triangles and tetrahedra were checked. If the distances are unrealisable the agents will "
            "never converge: pass target_positions", UnrealisedDistancesWarning, stacklevel=4)
        return None
    found, residual, ok = find_realization(
        n, dim, edges, distances, np.random.default_rng(VALIDATION_SEED),
        accept=lambda p: is_infinitesimally_rigid(p, edges))
    if not ok:
        # Finding a realization is NP-hard in general and the search can miss one
        # that exists (large 3-D graphs): only the exact checks above refuse.
        warnings.warn(
            f"formation {name!r}: no infinitesimally rigid {dim}-D realization of the distances "
            f"was found (the best of several searches leaves max_k |e_k| / d_k^2 = {residual:.3g}, accepted "
            f"at {REALIZATION_RTOL:g}); if the distances are unrealisable the agents will never converge. "
            "Check the distances, or pass target_positions", UnrealisedDistancesWarning, stacklevel=4)
        return None
    return found


def _read_only(array: np.ndarray | None) -> np.ndarray | None:
    if array is not None:
        array.setflags(write=False)
    return array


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

    ``realization`` (not an argument) is a realization of the distances:
    ``target_positions`` when given, else one found at construction
    (:func:`~formation_env.core.realization.find_realization`), which then
    also becomes ``target_positions`` (the shape that perturbed starts,
    ``simulate`` and the metrics refer to; any realization serves, as the
    control law depends on the distances only). Distances that fail an exact
    Cayley-Menger check (a triangle or tetrahedron with no proper shape) are
    refused; when the search finds no realization, ``realization`` and
    ``target_positions`` are None and an :class:`UnrealisedDistancesWarning`
    says so.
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

    realization: np.ndarray | None = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "dim", _check_dim(self.dim))
        _check_scalar_arguments(self.allow_redundant, self.name, self.n)
        edges = _edge_array(self.edges)
        n = _agent_count(edges, self.n)
        _check_edge_indices(edges, n)
        _check_no_self_loops(edges)
        _check_no_duplicate_edges(edges)
        _check_every_agent_has_an_edge(edges, n)
        m = len(edges)
        distances = _distance_array(self.distances, m)
        _check_connected(n, edges)
        graph = Graph.from_edges(n, edges)
        target = _target_array(self.target_positions, n, self.dim, graph, distances)
        target_rank = None if target is None else rigidity_rank(target, edges)
        _check_generically_rigid(n, edges, self.dim, target_rank)
        _check_minimally_rigid(n, m, self.dim, self.allow_redundant)
        _check_target_rigid(n, self.dim, target_rank)
        found = target if target is not None else _search_realization(self.name, n, self.dim, edges, distances)
        set_(self, "n", n)
        set_(self, "edges", graph.edges)
        set_(self, "distances", _read_only(distances))
        set_(self, "graph", graph)
        set_(self, "realization", _read_only(found))
        # A found realization serves as the target, so the env, the simulator and
        # perturbed starts work for a formation given by its distances only.
        set_(self, "target_positions", found)
        if self.initial_positions is not None:
            init = check_positions(self.initial_positions, n, self.dim, "initial_positions", graph)
            set_(self, "initial_positions", _read_only(init))

    def __setstate__(self, state: dict) -> None:
        read_only_state(self, state)  # a copy stays read-only, as the original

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
        try:
            _reject_non_numbers(positions, "positions")
            p = np.asarray(positions, dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"positions must be an (n, 2) or (n, 3) array, got {positions!r:.200}") from exc
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise ValueError(f"positions must be (n, 2) or (n, 3), got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"positions must be finite, got {p.tolist()!r:.200}")
        if not isinstance(edges, np.ndarray):
            _reject_non_numbers(edges, "edges")
        e = np.asarray(edges)
        if e.ndim != 2 or e.shape[-1] != 2 or e.size == 0 or e.dtype.kind not in "iu":
            # Let the constructor name the problem (shape, type, emptiness).
            return cls(p.shape[1], edges, np.ones(max(len(e), 1)), target_positions=p, name=name, **kwargs)
        if e.min() < 0 or e.max() >= len(p):
            raise ValueError(f"edges index agents 0..{len(p) - 1}, got {e.min()}..{e.max()}")
        d = edge_lengths(p, e)  # (finite for finite positions: the constructor then names a bad distance)
        kwargs.setdefault("n", len(p))
        return cls(p.shape[1], e, d, target_positions=p, name=name, **kwargs)

    def perturbed_positions(self, rng: np.random.Generator, noise: float) -> np.ndarray:
        """The target shape plus Gaussian noise of std ``noise * scale`` per coordinate: ``(n, d)``."""
        if self.target_positions is None:
            raise ValueError(f"formation {self.name!r} has no target_positions to perturb")
        if isinstance(noise, (bool, np.bool_)) or not isinstance(noise, (int, float, np.integer, np.floating)):
            raise TypeError(f"noise must be a number, got {noise!r}")
        if not np.isfinite(noise) or noise < 0:
            raise ValueError(f"noise must be non-negative and finite, got {noise}")
        return self.target_positions + rng.normal(scale=noise * self.scale, size=(self.n, self.dim))

    def to_dict(self) -> dict:
        out = {"name": self.name, "dim": self.dim, "edges": self.edges.tolist(), "distances": self.distances.tolist()}
        if self.target_positions is not None:
            out["target_positions"] = self.target_positions.tolist()
        if self.initial_positions is not None:
            out["initial_positions"] = self.initial_positions.tolist()
        if self.allow_redundant:
            out["allow_redundant"] = True
        return out

    @classmethod
    def from_dict(cls, data: dict, **kwargs) -> "Formation":
        if not isinstance(data, dict):
            raise TypeError(f"a formation dict must be a dict, got {type(data).__name__}")
        known = {"name", "dim", "edges", "distances", "target_positions", "initial_positions", "allow_redundant"}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown formation keys {sorted(unknown)}; expected some of {sorted(known)}")
        missing = {"dim", "edges", "distances"} - set(data)
        if missing:
            raise ValueError(f"formation is missing required keys {sorted(missing)}")
        if "allow_redundant" in data and "allow_redundant" in kwargs and kwargs["allow_redundant"] != data["allow_redundant"]:
            raise ValueError(f"allow_redundant={kwargs['allow_redundant']!r} contradicts the formation's "
                             f"allow_redundant={data['allow_redundant']!r}")
        if "allow_redundant" in data:
            kwargs["allow_redundant"] = data["allow_redundant"]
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


#: Smallest and largest desired distance of a random formation, relative to the
#: unit spacing of its seed simplex: a new vertex's edges are redrawn outside
#: this band, so no edge is negligible or dominant (convergence is judged per
#: edge, |e_k| / d_k^2, while the rate is set by mean d^2: measured on n = 8..20,
#: narrowing the band from [0.3, 3] to [0.6, 2] doubles sigma_r(R)^2 / mean d^2).
_MIN_RANDOM_DISTANCE = 0.6
_MAX_RANDOM_DISTANCE = 2.0
#: Floor on a new vertex's local conditioning, :func:`_vertex_conditioning`: the
#: smallest singular value of the unit directions of its edges (1 for orthogonal
#: edges, 0 when the vertex sits on the line / plane of its anchors, where the
#: framework loses infinitesimal rigidity), by dimension. 0.75 in 2-D is two
#: edges 64 to 116 degrees apart. Below it the vertex is redrawn. (Measured on
#: n = 30..300: raising the floor from 0.35 to 0.75 doubles the rigidity margin;
#: in 3-D a floor of 0.75 leaves some vertices no place among 1,000 choices of anchors.)
_MIN_VERTEX_CONDITIONING = {2: 0.75, 3: 0.6}
#: Fraction of Henneberg steps that are edge splits (type II) rather than type I.
_EDGE_SPLIT_FRACTION = 0.3
#: Where on the split edge (a, b) a type II vertex is drawn: a + t (b - a) with t
#: uniform in this range, plus a normal offset of this std relative to |ab|. On
#: the line ab the split framework is infinitesimally rigid exactly when the
#: old one is (Whiteley's proof of Henneberg II); near it, it stays as well
#: conditioned.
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
    """Smallest singular value of each ``(dim, dim)`` matrix of unit ``directions`` (``(..., dim, dim)``): 0 when dependent."""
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
                raise RuntimeError(f"{name}: no well-conditioned place for vertex {v} after {_ANCHOR_ATTEMPTS} "
                                   f"choices of anchors (n={n}, seed={seed})")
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
                points = pts[a] + t * ab + rng.normal(scale=_SPLIT_OFFSET * np.linalg.norm(ab), size=(_VERTEX_REDRAWS, dim))
                directions = np.concatenate([np.broadcast_to(ab, (_VERTEX_REDRAWS, 1, dim)),
                                             points[:, None] - pts[extra][None]], axis=1)
            else:
                points = centre + rng.normal(scale=1.0, size=(_VERTEX_REDRAWS, dim))
                directions = points[:, None] - anchor_pts[None]
            lengths = np.linalg.norm(points[:, None] - anchor_pts[None], axis=-1)
            good = ((lengths.min(axis=1) >= _MIN_RANDOM_DISTANCE) & (lengths.max(axis=1) <= _MAX_RANDOM_DISTANCE)
                    & (_vertex_conditioning(directions) >= _MIN_VERTEX_CONDITIONING[dim]))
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
