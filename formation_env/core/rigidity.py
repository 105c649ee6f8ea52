"""Graph rigidity tools: counts, rank tests, the 2-D pebble game, connectivity.

A framework (graph + positions) in dimension d with n >= d + 1 vertices is
infinitesimally rigid when ``rank R(p) = d n - d (d + 1) / 2``; with fewer
vertices the graph must be complete and the rank ``n (n - 1) / 2``. It is
minimally rigid when, in addition, it has exactly that many edges.
"""

from __future__ import annotations

import numpy as np

from .geometry import Graph, rigidity_matrix

__all__ = [
    "rigid_rank",
    "is_connected",
    "is_minimally_rigid_count",
    "is_infinitesimally_rigid",
    "rigidity_rank",
    "pebble_game_independent_edges",
    "is_generically_rigid",
]

#: Relative tolerance on singular values when counting the rank of R(p).
RANK_RTOL = 1e-9


def rigid_rank(n: int, dim: int) -> int:
    """Rank of the rigidity matrix of a rigid framework of n points in R^dim."""
    if n <= dim + 1:
        return n * (n - 1) // 2
    return dim * n - dim * (dim + 1) // 2


def is_connected(n: int, edges) -> bool:
    """True when the undirected graph on ``range(n)`` is connected."""
    if n <= 1:
        return True
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    components = n
    for i, j in np.asarray(edges, dtype=np.int64).reshape(-1, 2):
        ri, rj = find(int(i)), find(int(j))
        if ri != rj:
            parent[ri] = rj
            components -= 1
    return components == 1


def is_minimally_rigid_count(n: int, m: int, dim: int) -> bool:
    """The edge count of a minimally rigid graph: ``m == rigid_rank(n, dim)``."""
    return m == rigid_rank(n, dim)


def rigidity_rank(positions: np.ndarray, edges) -> int:
    """Numerical rank of ``R(p)`` for one ``(n, d)`` realization."""
    p = np.asarray(positions, dtype=float)
    graph = Graph.from_edges(len(p), edges)
    r = rigidity_matrix(p, graph)
    if r.size == 0:
        return 0
    s = np.linalg.svd(r, compute_uv=False)
    return int(np.sum(s > RANK_RTOL * max(s[0], 1e-300)))


def is_infinitesimally_rigid(positions: np.ndarray, edges) -> bool:
    """Rank test at a realization ``(n, d)``."""
    p = np.asarray(positions, dtype=float)
    n, d = p.shape
    return rigidity_rank(p, edges) == rigid_rank(n, d)


def pebble_game_independent_edges(n: int, edges) -> np.ndarray:
    """The (2, 3) pebble game: which edges are independent in 2-D.

    Returns a bool ``(m,)`` array; the graph is generically rigid in the plane
    exactly when ``sum(result) == 2 n - 3`` (Laman's theorem), and minimally
    rigid when moreover every edge is independent.
    """
    pebbles = [2] * n
    out: list[set[int]] = [set() for _ in range(n)]

    def collect(root: int, keep: int) -> bool:
        # Depth-first search along directed edges for a free pebble, never
        # taking one from ``root`` or ``keep``; reverse the path when found.
        seen = {root, keep}
        stack = [(root, iter(tuple(out[root])))]
        path = [root]
        while stack:
            vertex, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop()
                path.pop()
                continue
            if nxt in seen:
                continue
            seen.add(nxt)
            path.append(nxt)
            if pebbles[nxt] > 0:
                pebbles[nxt] -= 1
                pebbles[root] += 1
                for a, b in zip(path[:-1], path[1:]):
                    out[a].discard(b)
                    out[b].add(a)
                return True
            stack.append((nxt, iter(tuple(out[nxt]))))
        return False

    independent = []
    for i, j in np.asarray(edges, dtype=np.int64).reshape(-1, 2):
        i, j = int(i), int(j)
        while pebbles[i] < 2 and collect(i, j):
            pass
        while pebbles[j] < 2 and collect(j, i):
            pass
        ok = pebbles[i] + pebbles[j] == 4
        if ok:
            pebbles[i] -= 1
            out[i].add(j)
        independent.append(ok)
    return np.asarray(independent, dtype=bool)


def is_generically_rigid(n: int, edges, dim: int, rng: np.random.Generator | None = None) -> bool:
    """Generic rigidity of a graph.

    2-D: the pebble game (exact, combinatorial). 3-D: no combinatorial
    characterization is known, so the rank of R at a random realization is
    used (correct with probability 1; ``rng`` makes it reproducible).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if n <= 1:
        return True
    if dim == 2:
        return int(pebble_game_independent_edges(n, edges).sum()) == rigid_rank(n, 2)
    rng = np.random.default_rng(0) if rng is None else rng
    p = rng.standard_normal((n, dim))
    return rigidity_rank(p, edges) == rigid_rank(n, dim)
