"""The target formation: graph, desired distances, optional shapes.

A :class:`Formation` is validated on construction: it is refused unless its
graph is connected, generically rigid and (unless ``allow_redundant=True``)
minimally rigid, and its target realization (when given) is infinitesimally
rigid with the stated distances. The named shapes and random formations are
built in :mod:`formation_env.core.library`.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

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

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["UnrealisedDistancesWarning", "Formation", "check_positions"]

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
        raise ValueError(f"edge {k} = {tuple(edges[k].tolist())} is out of range for n={n} agents (indices 0..{n - 1})")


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
        raise ValueError(
            f"agent {lonely} has no edge (n={n}, but the edges touch only {len(used)} agents; "
            "every agent needs a neighbour)"
        )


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
        raise ValueError(
            f"distances must lie in [{MIN_DISTANCE:g}, {MAX_DISTANCE:g}] (their squares, which the "
            f"law reads, must stay normal float64 numbers), got d[{k}] = {distances[k]:.6g}"
        )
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
        raise ValueError(
            f"distances admit no {dim}-D shape: {flat[0]}" + (f" (and {len(flat) - 1} more)" if len(flat) > 1 else "")
        )
    if n * dim > SEARCH_MAX_UNKNOWNS:
        warnings.warn(
            f"formation {name!r}: no realization of the distances was searched for ({n} agents in "
            f"{dim}-D is {n * dim} unknowns, more than SEARCH_MAX_UNKNOWNS = {SEARCH_MAX_UNKNOWNS}); "
            "only triangles and tetrahedra were checked. If the distances are unrealisable the agents will "
            "never converge: pass target_positions",
            UnrealisedDistancesWarning,
            stacklevel=4,
        )
        return None
    found, residual, ok = find_realization(
        n,
        dim,
        edges,
        distances,
        np.random.default_rng(VALIDATION_SEED),
        accept=lambda p: is_infinitesimally_rigid(p, edges),
    )
    if not ok:
        # Finding a realization is NP-hard in general and the search can miss one
        # that exists (large 3-D graphs): only the exact checks above refuse.
        warnings.warn(
            f"formation {name!r}: no infinitesimally rigid {dim}-D realization of the distances "
            f"was found (the best of several searches leaves max_k |e_k| / d_k^2 = {residual:.3g}, accepted "
            f"at {REALIZATION_RTOL:g}); if the distances are unrealisable the agents will never converge. "
            "Check the distances, or pass target_positions",
            UnrealisedDistancesWarning,
            stacklevel=4,
        )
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

    # The fields' types are those of a constructed formation (what __post_init__ stores); the constructor
    # takes array-likes and ``n=None``, as the signature below says.
    dim: int
    edges: np.ndarray
    distances: np.ndarray
    target_positions: np.ndarray | None = None
    initial_positions: np.ndarray | None = None
    name: str = "formation"
    allow_redundant: bool = False
    n: int = None  # type: ignore[assignment]  # None asks __post_init__ to infer it: an int on every instance
    graph: Graph = field(init=False, repr=False)

    realization: np.ndarray | None = field(init=False, repr=False, default=None)

    if TYPE_CHECKING:  # the dataclass's own __init__ at run time; this only types its arguments

        def __init__(
            self,
            dim: int,
            edges: ArrayLike,
            distances: ArrayLike,
            target_positions: ArrayLike | None = None,
            initial_positions: ArrayLike | None = None,
            name: str = "formation",
            allow_redundant: bool = False,
            n: int | None = None,
        ) -> None: ...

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
    def from_positions(cls, positions, edges, name: str = "formation", **kwargs) -> Formation:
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
    def from_dict(cls, data: dict, **kwargs) -> Formation:
        if not isinstance(data, dict):
            raise TypeError(f"a formation dict must be a dict, got {type(data).__name__}")
        known = {"name", "dim", "edges", "distances", "target_positions", "initial_positions", "allow_redundant"}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown formation keys {sorted(unknown)}; expected some of {sorted(known)}")
        missing = {"dim", "edges", "distances"} - set(data)
        if missing:
            raise ValueError(f"formation is missing required keys {sorted(missing)}")
        if (
            "allow_redundant" in data
            and "allow_redundant" in kwargs
            and kwargs["allow_redundant"] != data["allow_redundant"]
        ):
            raise ValueError(
                f"allow_redundant={kwargs['allow_redundant']!r} contradicts the formation's "
                f"allow_redundant={data['allow_redundant']!r}"
            )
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
    def from_json(cls, path: str | os.PathLike, **kwargs) -> Formation:
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise ValueError(f"{path} must hold a JSON object, got {type(data).__name__}")
        data.setdefault("name", Path(path).stem)
        return cls.from_dict(data, **kwargs)
