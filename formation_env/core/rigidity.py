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
    "generic_rigidity_rank",
    "rank_mod_p",
    "rigidity_margin",
    "rigidity_singular_values",
    "GENERIC_PRIME",
]

#: A prime below 2**23: products of two residues are below 2**46, so a dot
#: product of up to 2**53 / 2**46 = 128 such products is exact in float64 and
#: the modular elimination can run its trailing updates as BLAS matrix products.
GENERIC_PRIME = 8388593
#: Columns per panel of the blocked modular elimination; the inner dimension of
#: every float64 product, so it must stay <= 128 (see GENERIC_PRIME).
_MODULAR_BLOCK = 128
#: Independent random realizations tried before a graph is called flexible.
GENERIC_TRIALS = 2
#: Relative tolerance on singular values when counting the rank of R(p) at a
#: given realization, times max(m, n d): numpy's ``matrix_rank`` convention
#: (the roundoff of a backward-stable SVD is about eps * sigma_max * size).
RANK_RTOL = float(np.finfo(np.float64).eps)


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


def rigidity_singular_values(positions: np.ndarray, edges) -> np.ndarray:
    """Singular values of ``R(p)`` for one ``(n, d)`` realization, largest first."""
    p = np.asarray(positions, dtype=float)
    graph = Graph.from_edges(len(p), edges)
    r = rigidity_matrix(p, graph)
    if r.size == 0:
        return np.zeros(0)
    return np.linalg.svd(r, compute_uv=False)


def _numerical_rank(s: np.ndarray, shape: tuple[int, int]) -> int:
    if s.size == 0 or s[0] == 0:
        return 0
    return int(np.sum(s > RANK_RTOL * max(shape) * s[0]))


def rigidity_rank(positions: np.ndarray, edges) -> int:
    """Numerical rank of ``R(p)`` for one ``(n, d)`` realization.

    Vertices of degree <= d are peeled off (exact: see :func:`_peel_low_degree`),
    each adding the rank of its own ``deg x d`` block; the SVD runs only on the
    remaining core. Every rank counts singular values above
    ``eps * max(rows, cols) * sigma_max`` of its own block (:data:`RANK_RTOL`,
    numpy's ``matrix_rank`` convention): invariant under scaling the positions,
    and following the SVD's roundoff as the matrix grows.
    """
    p = np.asarray(positions, dtype=float)
    n, d = p.shape
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    removed, core = _peel_low_degree(n, e, d)
    rank = 0
    for v, nbrs in removed:
        if nbrs:
            block = p[v] - p[nbrs]
            rank += _numerical_rank(np.linalg.svd(block, compute_uv=False), block.shape)
    if len(core):
        labels, inv = np.unique(core, return_inverse=True)
        s = rigidity_singular_values(p[labels], inv.reshape(-1, 2))
        rank += _numerical_rank(s, (len(core), len(labels) * d))
    return rank


def rigidity_margin(positions: np.ndarray, edges) -> float:
    """``sigma_r / sigma_max`` of ``R(p)``, r = :func:`rigid_rank`: 0 when the realization is degenerate.

    A scale-free measure of how far a realization is from losing infinitesimal
    rigidity (the rate of the paper's local exponential convergence degrades with it).
    """
    p = np.asarray(positions, dtype=float)
    s = rigidity_singular_values(p, edges)
    r = rigid_rank(*p.shape)
    if s.size < r or s[0] == 0:
        return 0.0
    return float(s[r - 1] / s[0])


def is_infinitesimally_rigid(positions: np.ndarray, edges) -> bool:
    """Rank test at a realization ``(n, d)``, with the scale-aware tolerance of :func:`rigidity_rank`."""
    p = np.asarray(positions, dtype=float)
    n, d = p.shape
    return rigidity_rank(p, edges) == rigid_rank(n, d)


def _mod(x: np.ndarray, p: int) -> np.ndarray:
    """``x mod p`` for float64 integers ``|x| < 2**53``, in place (floor by a multiply, then one correction)."""
    q = np.floor(x * (1.0 / p))
    x -= q * p
    x[x < 0] += p
    x[x >= p] -= p
    return x


def rank_mod_p(matrix, p: int = GENERIC_PRIME) -> int:
    """Exact rank over the field Z/p of an integer matrix (blocked Gaussian elimination).

    Panels of ``_MODULAR_BLOCK`` columns are eliminated one pivot at a time;
    the rest of the matrix is then updated by one float64 product per panel,
    exact because every entry is an integer below ``p <= GENERIC_PRIME``.
    """
    if not 2 <= p <= GENERIC_PRIME:
        raise ValueError(f"p must be a prime in [2, {GENERIC_PRIME}] for exact float64 updates, got {p}")
    a = np.mod(np.asarray(matrix, dtype=np.int64), p).astype(np.float64)
    rank = 0
    while a.size:
        b = min(_MODULAR_BLOCK, a.shape[1])
        panel = a[:, :b].astype(np.int64)
        rows = a.shape[0]
        free = np.ones(rows, dtype=bool)  # rows not yet chosen as pivots
        pivots: list[int] = []
        factors = np.zeros((rows, b), dtype=np.int64)  # multipliers, one column per pivot
        for k in range(b):
            col = panel[:, k]
            cand = np.flatnonzero(free & (col != 0))
            if cand.size == 0:
                continue
            r = int(cand[0])
            free[r] = False
            live = np.flatnonzero(free & (col != 0))  # rows this pivot has to clear
            pivots.append(r)
            if live.size == 0:
                continue
            f = (col[live] * pow(int(col[r]), p - 2, p)) % p
            factors[live, len(pivots) - 1] = f
            panel[live, k:] = (panel[live, k:] - np.outer(f, panel[r, k:])) % p
        s = len(pivots)
        rank += s
        rest = a[:, b:]
        others = np.flatnonzero(free)
        if s == 0 or rest.shape[1] == 0 or others.size == 0:
            a = rest[others]
            continue
        # Rows of U in the trailing columns: forward substitution over the pivots.
        piv = np.asarray(pivots)
        lower = factors[piv, :s].astype(np.float64)  # strictly lower triangular (pivot order)
        u = rest[piv]
        for t in range(1, s):
            if lower[t, :t].any():
                u[t] = _mod(u[t] - lower[t, :t] @ u[:t], p)
        a = _mod(rest[others] - factors[others, :s].astype(np.float64) @ u, p)
    return rank


def _peel_low_degree(n: int, edges: np.ndarray, dim: int) -> tuple[list[tuple[int, list[int]]], np.ndarray]:
    """Remove, repeatedly, every vertex of degree <= dim.

    Returns the removed vertices with their neighbours at removal, in order,
    and the edges of the remaining core. Exact for ranks: the columns of such
    a vertex v appear only in its own deg(v) <= dim rows, so
    ``rank R(G) = rank R(G - v) + rank [p_v - p_u for u in N(v)]``, and the
    last term is deg(v) at a generic realization. A graph grown by Henneberg
    type I steps peels away completely, leaving nothing to eliminate.
    """
    adj: list[set[int]] = [set() for _ in range(n)]
    for i, j in edges.tolist():
        adj[i].add(j)
        adj[j].add(i)
    alive = np.ones(n, dtype=bool)
    stack = [v for v in range(n) if len(adj[v]) <= dim]
    removed: list[tuple[int, list[int]]] = []
    while stack:
        v = stack.pop()
        if not alive[v] or len(adj[v]) > dim:
            continue
        alive[v] = False
        removed.append((v, sorted(adj[v])))
        for u in adj[v]:
            adj[u].discard(v)
            if alive[u] and len(adj[u]) <= dim:
                stack.append(u)
        adj[v] = set()
    keep = alive[edges[:, 0]] & alive[edges[:, 1]]
    return removed, edges[keep]


def generic_rigidity_rank(
    n: int, edges, dim: int, rng: np.random.Generator | None = None, trials: int = GENERIC_TRIALS
) -> int:
    """The rank of the rigidity matrix at a generic realization, exactly modulo a prime.

    Integer coordinates are drawn uniformly from ``Z/p`` (``p =``
    :data:`GENERIC_PRIME`) and ``rank R`` is computed exactly over ``Z/p``.
    The result never exceeds the generic rank (a rank modulo p is at most the
    rank over the rationals of the same integers, which is at most the generic
    rank). It falls short only when a nonzero maximal minor, a polynomial of
    degree ``r = rigid_rank(n, dim)`` in the coordinates, vanishes at the draw:
    probability at most ``r / p`` per draw (Schwartz-Zippel), about 3.6e-4 at
    n = 1000 in 3-D. The largest rank over ``trials`` independent draws is
    returned (stopping early at the rigid rank), so a rigid graph is called
    flexible with probability at most ``(r / p) ** trials``.
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    rng = np.random.default_rng(0) if rng is None else rng
    target, best = rigid_rank(n, dim), 0
    m = len(edges)
    if m == 0:
        return 0
    removed, core = _peel_low_degree(n, edges, dim)
    peeled = sum(len(nbrs) for _, nbrs in removed)
    if len(core) == 0:
        return peeled
    # Relabel the core's vertices 0..c-1 so its matrix has no empty columns.
    labels, core = np.unique(core, return_inverse=True)
    core = core.reshape(-1, 2)
    c, mc = len(labels), len(core)
    for _ in range(max(int(trials), 1)):
        q = rng.integers(0, GENERIC_PRIME, size=(c, dim), dtype=np.int64)
        z = np.mod(q[core[:, 0]] - q[core[:, 1]], GENERIC_PRIME)
        r = np.zeros((mc, c, dim), dtype=np.int64)
        r[np.arange(mc), core[:, 0]] = z
        r[np.arange(mc), core[:, 1]] = GENERIC_PRIME - z
        best = max(best, peeled + rank_mod_p(r.reshape(mc, c * dim)))
        if best >= target:
            break
    return best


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

    2-D: the pebble game (exact, combinatorial; Laman). 3-D: no combinatorial
    characterization is known, so :func:`generic_rigidity_rank` computes the
    rank of R at random integer realizations exactly modulo a prime: "rigid"
    is always right, "not rigid" is wrong with probability at most
    ``(r / p) ** GENERIC_TRIALS`` (``rng`` makes it reproducible).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if n <= 1:
        return True
    if dim == 2:
        return int(pebble_game_independent_edges(n, edges).sum()) == rigid_rank(n, 2)
    return generic_rigidity_rank(n, edges, dim, rng) == rigid_rank(n, dim)
