"""Distance-based formation geometry, batched over leading axes.

Everything here is plain numpy and is the single implementation of the
formation's math that the simulator, the environments and the baselines call.

Notation (docs/model.md): edge k = (i, j), ``z_k = p_i - p_j``,
``e_k = |z_k|^2 - d_k^2``, ``V = 1/4 sum_k e_k^2`` and agent i's local gradient
``g_i = {R^T e}_i = sum_{j in N_i} (p_i - p_j) e_ij``.

Shapes: positions are ``(..., n, d)``; any number of leading batch axes is
allowed and is carried through unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "DENSE_GRAPH_MAX_N",
    "Graph",
    "edge_vectors",
    "distance_errors",
    "normalized_errors",
    "potential",
    "neighbour_offsets",
    "gradient_from_offsets",
    "gradient_from_errors",
    "local_gradients",
    "gradient_from_edge_errors",
    "rigidity_matrix",
    "align_shape",
    "random_rotations",
]


#: Largest graph whose neighbour offsets and edge vectors are dense products
#: with ``offset_matrix`` / ``incidence``; above it they are gathered by index.
#: Both give the same bits (one subtraction per entry); the dense product is
#: faster for small graphs, the gather from about 200 agents on (70x at 1,000
#: agents, one copy), and the dense matrix would take n^2 D floats of memory.
DENSE_GRAPH_MAX_N = 200


@dataclass(frozen=True, eq=False)
class Graph:
    """Index structure of an undirected graph, precomputed once.

    Attributes:
        n: number of vertices (agents).
        edges: ``(m, 2)`` int array of 0-based pairs ``(i, j)``, ``i != j``.
        incidence: ``(m, n)`` float array, ``+1`` at ``(k, i)``, ``-1`` at ``(k, j)``.
        max_degree: largest vertex degree ``D``.
        neighbours: ``(n, D)`` int array; row i lists i's neighbours, padded with
            ``i`` itself (so a padded offset ``p_i - p_i`` is exactly zero).
        neighbour_edges: ``(n, D)`` int array; the edge index of each neighbour
            slot (padding points at edge 0 and is masked).
        mask: ``(n, D)`` bool array; True for real neighbour slots.
        offset_matrix: ``(n D, n)`` float array with ``+1`` at (slot, j) and
            ``-1`` at (slot, i) for each real slot of agent i: ``offset_matrix @ p``
            gives all neighbour offsets as one dense product (much faster than
            fancy indexing for batched positions, and exact: one subtraction
            per entry, the rest exact zeros). None when ``n >``
            :data:`DENSE_GRAPH_MAX_N`: its size and cost grow as ``n^2 D``, and
            the offsets are then gathered instead (the same values, bit for bit).
        edge_slots: ``(m,)`` flat slot index ``i * D + slot`` of each edge's
            first endpoint, to read per-edge values out of per-slot ones.
    """

    n: int
    edges: np.ndarray
    incidence: np.ndarray = field(repr=False)
    max_degree: int
    neighbours: np.ndarray = field(repr=False)
    neighbour_edges: np.ndarray = field(repr=False)
    mask: np.ndarray = field(repr=False)
    offset_matrix: np.ndarray | None = field(repr=False)
    edge_slots: np.ndarray = field(repr=False)

    @classmethod
    def from_edges(cls, n: int, edges) -> Graph:
        edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        m = len(edges)
        incidence = np.zeros((m, n))
        incidence[np.arange(m), edges[:, 0]] = 1.0
        incidence[np.arange(m), edges[:, 1]] = -1.0
        adjacency: list[list[tuple[int, int]]] = [[] for _ in range(n)]
        for k, (i, j) in enumerate(edges):
            adjacency[i].append((int(j), k))
            adjacency[j].append((int(i), k))
        max_degree = max((len(a) for a in adjacency), default=0)
        neighbours = np.tile(np.arange(n)[:, None], (1, max(max_degree, 1)))
        neighbour_edges = np.zeros((n, max(max_degree, 1)), dtype=np.int64)
        mask = np.zeros((n, max(max_degree, 1)), dtype=bool)
        width = max(max_degree, 1)
        dense = n <= DENSE_GRAPH_MAX_N
        offset_matrix = np.zeros((n * width, n)) if dense else None
        edge_slots = np.zeros(m, dtype=np.int64)
        for i, row in enumerate(adjacency):
            for slot, (j, k) in enumerate(row):
                neighbours[i, slot] = j
                neighbour_edges[i, slot] = k
                mask[i, slot] = True
                if offset_matrix is not None:
                    offset_matrix[i * width + slot, j] = 1.0
                    offset_matrix[i * width + slot, i] = -1.0
                if edges[k, 0] == i:
                    edge_slots[k] = i * width + slot
        arrays = (edges, incidence, neighbours, neighbour_edges, mask, offset_matrix, edge_slots)
        for a in arrays:
            if a is not None:
                a.setflags(write=False)
        return cls(n, edges, incidence, max_degree, neighbours, neighbour_edges, mask, offset_matrix, edge_slots)

    def __setstate__(self, state: dict) -> None:
        read_only_state(self, state)

    @property
    def m(self) -> int:
        return len(self.edges)

    def degrees(self) -> np.ndarray:
        """``(n,)`` degree of every vertex."""
        return self.mask.sum(axis=1)


def read_only_state(obj, state: dict) -> None:
    """Restore ``obj``'s ``__dict__`` from a copy (pickle, ``copy.deepcopy``) with its arrays read-only again:
    numpy's copies come back writeable, and a writeable copy of a frozen object could be changed into an
    inconsistent state (distances that its graph, target and cached time unit no longer match)."""
    for value in state.values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    obj.__dict__.update(state)


def edge_lengths(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """``(m,)`` lengths ``|p_i - p_j|`` of the edges ``(m, 2)`` of positions ``(n, d)``, without overflow or
    underflow: the plain norm where it is a normal number (bit for bit), else the norm of the edge vector
    divided by its largest component, times that component."""
    z = positions[edges[:, 0]] - positions[edges[:, 1]]
    with np.errstate(over="ignore", under="ignore"):
        d = np.linalg.norm(z, axis=-1)
    bad = ~(np.isfinite(d) & (d >= np.finfo(np.float64).tiny))
    if bad.any():
        big = np.abs(z[bad]).max(axis=-1, keepdims=True)
        safe = np.where(big > 0, big, 1.0)
        d[bad] = big[:, 0] * np.linalg.norm(z[bad] / safe, axis=-1)
    return d


def edge_vectors(positions: np.ndarray, graph: Graph) -> np.ndarray:
    """``z_k = p_i - p_j`` for every edge: ``(..., n, d) -> (..., m, d)``."""
    p = np.asarray(positions, dtype=np.float64)
    if graph.n <= DENSE_GRAPH_MAX_N:
        return graph.incidence @ p
    return np.take(p, graph.edges[:, 0], axis=-2) - np.take(p, graph.edges[:, 1], axis=-2)


def distance_errors(positions: np.ndarray, graph: Graph, distances: np.ndarray) -> np.ndarray:
    """Squared-distance errors ``e_k = |z_k|^2 - d_k^2``: ``(..., n, d) -> (..., m)``."""
    z = edge_vectors(positions, graph)
    return np.einsum("...kd,...kd->...k", z, z) - np.asarray(distances) ** 2


def normalized_errors(errors: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """Dimensionless errors ``e_k / d_k^2``: ``(..., m) -> (..., m)``.

    ``max_k |e_k| / d_k^2 <= tol`` is docs/model.md's definition of converged.
    """
    return np.asarray(errors) / np.asarray(distances) ** 2


def potential(positions: np.ndarray, graph: Graph, distances: np.ndarray) -> np.ndarray:
    """``V = 1/4 sum_k e_k^2``: ``(..., n, d) -> (...)``."""
    e = distance_errors(positions, graph, distances)
    return 0.25 * np.einsum("...k,...k->...", e, e)


def neighbour_offsets(positions: np.ndarray, graph: Graph, batch_last: bool = False) -> np.ndarray:
    """Relative positions ``p_j - p_i`` of every agent's neighbour slots.

    ``(..., n, d) -> (..., n, D, d)``; padded slots are exactly zero. With
    ``batch_last=True`` the batch axes trail instead: ``(n, d, ...) -> (n, D,
    d, ...)``, one dense product over the whole batch (the engine's layout:
    every later operation then runs on long contiguous rows).
    """
    p = np.asarray(positions, dtype=np.float64)
    D = graph.neighbours.shape[1]
    if graph.offset_matrix is None:  # a large graph: gather (the same values as the product)
        if batch_last:
            return p[graph.neighbours] - p[:, None]
        return np.take(p, graph.neighbours, axis=-2) - p[..., :, None, :]
    if batch_last:
        n, d, *batch = p.shape
        flat = graph.offset_matrix @ p.reshape(n, -1)
        return flat.reshape(n, D, d, *batch)
    flat = graph.offset_matrix @ p
    return flat.reshape(*flat.shape[:-2], graph.n, D, p.shape[-1])


def gradient_from_offsets(offsets: np.ndarray, desired: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Agent i's local gradient from what agent i senses.

    ``g_i = sum_j (p_i - p_j) (|p_j - p_i|^2 - d_ij^2)``, computed from the
    neighbour offsets ``r_j = p_j - p_i`` (in any frame: the result is in the
    same frame as the offsets).

    Args:
        offsets: ``(..., D, d)`` relative positions of the neighbour slots.
        desired: ``(..., D)`` desired distances of those slots.
        mask: ``(..., D)`` 1/True for a real neighbour, 0/False for padding.

    Returns:
        ``(..., d)`` gradient ``g_i``. The control law is ``u_i = -g_i``.
    """
    sq = np.einsum("...kd,...kd->...k", offsets, offsets)
    return gradient_from_errors(offsets, sq - np.asarray(desired) ** 2, mask)


def gradient_from_errors(offsets: np.ndarray, errors: np.ndarray, mask=None, batch_last: bool = False) -> np.ndarray:
    """``g_i = -sum_j e_ij r_j`` from offsets and their errors.

    Shapes ``(..., D, d)`` and ``(..., D)`` -> ``(..., d)``; with
    ``batch_last=True``, ``(n, D, d, ...)`` and ``(n, D, ...)`` -> ``(n, d, ...)``.
    ``mask`` (broadcastable to ``errors``) zeroes padded slots; pass None when
    ``errors`` are already zero there. Given the errors directly, the result
    keeps its relative accuracy when ``e`` is far below the offsets' own
    precision (float32 observations).
    """
    w = np.asarray(errors) if mask is None else np.asarray(errors) * mask
    if batch_last:
        return -np.einsum("nk...,nkd...->nd...", w, offsets)
    return -np.einsum("...k,...kd->...d", w, offsets)


def local_gradients(positions: np.ndarray, graph: Graph, distances: np.ndarray) -> np.ndarray:
    """All agents' local gradients ``g = {R^T e}``: ``(..., n, d) -> (..., n, d)``."""
    offsets = neighbour_offsets(positions, graph)
    desired = np.asarray(distances)[graph.neighbour_edges]
    return gradient_from_offsets(offsets, desired, graph.mask)


def gradient_from_edge_errors(z: np.ndarray, errors: np.ndarray, graph: Graph) -> np.ndarray:
    """``g = R^T e`` from edge vectors ``(..., m, d)`` and errors ``(..., m)``: ``(..., n, d)``.

    The same gradient as :func:`local_gradients`, for callers that carry the
    errors themselves (the exact simulator keeps ``e`` accurate far below the
    roundoff of ``|z|^2 - d^2``).
    """
    return np.einsum("kn,...kd->...nd", graph.incidence, z * np.asarray(errors)[..., None])


def rigidity_matrix(positions: np.ndarray, graph: Graph) -> np.ndarray:
    """Rigidity matrix ``R(p)``: ``(..., n, d) -> (..., m, n*d)``.

    Row k is ``z_k^T`` in agent i's block and ``-z_k^T`` in agent j's block, so
    ``de/dt = 2 R p_dot`` and ``grad V = R^T e``.
    """
    z = edge_vectors(positions, graph)
    n, d = np.shape(positions)[-2:]
    # (..., m, 1, d) * (m, n, 1) -> (..., m, n, d)
    r = z[..., :, None, :] * graph.incidence[:, :, None]
    return r.reshape(*r.shape[:-2], n * d)


def align_shape(shape: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Rigidly move ``shape`` onto ``reference`` (Kabsch, no reflection).

    Both are ``(n, d)``; returns the rotated and translated ``shape`` that
    best matches ``reference`` in the least-squares sense. Used to draw the
    target shape where the agents are.
    """
    a = np.asarray(shape, dtype=float)
    b = np.asarray(reference, dtype=float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    sign = np.sign(np.linalg.det(u @ vt)) or 1.0
    s = np.eye(a.shape[1])
    s[-1, -1] = sign
    rot = u @ s @ vt
    return (a - ca) @ rot + cb


def random_rotations(rng: np.random.Generator, shape: tuple[int, ...], dim: int) -> np.ndarray:
    """Rotation matrices drawn uniformly (Haar) from SO(dim): ``shape + (dim, dim)``."""
    a = rng.standard_normal((*shape, dim, dim))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[..., None, :]
    flip = np.linalg.det(q) < 0
    q[flip, :, 0] *= -1
    return q
