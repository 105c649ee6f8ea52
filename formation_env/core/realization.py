"""Do the desired distances describe a shape at all? Exact pre-checks and a search.

A set of distances on a rigid graph need not be realisable: a triangle that
violates the triangle inequality, a tetrahedron with one edge far too long.
Such a formation would make the environment and the simulator run forever
without converging (``V`` has no zero). Before a formation without target
positions is accepted:

1. every triangle (and, in 3-D, every tetrahedron) of the graph is checked
   with its Cayley-Menger determinant: exact conditions, fast;
2. a realization is searched for by minimising ``V = 1/4 sum_k e_k^2``
   (Levenberg-Marquardt on ``e``, Jacobian ``2 R(p)``) from several random
   starts drawn from a passed Generator; it is accepted when
   ``max_k |e_k| / d_k^2`` is below :data:`REALIZATION_RTOL`.

The search can miss a realization that exists: V has local minima, and
deciding realisability is NP-hard in general (random 3-D formations of 20-30
agents are found from only some starts). So only the exact checks of step 1
refuse a formation; a miss is reported (see ``Formation``), not refused.
"""

from __future__ import annotations

import numpy as np

from .geometry import Graph, distance_errors, normalized_errors, rigidity_matrix

__all__ = [
    "cayley_menger_violations",
    "find_realization",
    "REALIZATION_RTOL",
    "REALIZATION_STARTS",
    "SEARCH_MAX_UNKNOWNS",
    "SEARCH_WORK",
    "search_solves",
]

#: A realization is accepted when ``max_k |e_k| / d_k^2`` is at most this
#: (dimensionless: invariant under scaling every distance).
REALIZATION_RTOL = 1e-10
#: Random starts of the search before the distances are declared unrealisable.
REALIZATION_STARTS = 32
#: Largest search, in unknowns n * dim: each iteration solves a dense system of
#: that size, so beyond it the search would take minutes (n = 300 in 2-D took
#: 66 s) and is skipped, with a warning (pass ``target_positions``).
SEARCH_MAX_UNKNOWNS = 300
#: Linear solves (Levenberg-Marquardt steps, rejected ones included) of one
#: start, and at most of the whole search.
_LM_ITERATIONS = 200
_SEARCH_ITERATIONS = 1500
#: The search's work budget, in arithmetic rather than seconds (the same on
#: every machine): solves x unknowns^3 (the order of one dense solve and of
#: forming R^T R) at most this. Formations up to 60 unknowns (20 agents in
#: 3-D, 30 in 2-D) keep all _SEARCH_ITERATIONS solves, and every library shape
#: and random one of n <= 12 is found well within them; 150 unknowns get 96
#: solves, SEARCH_MAX_UNKNOWNS = 300 get 12 (a 3-D n = 100 search: 0.4 s,
#: where counting only accepted steps took 67 s).
SEARCH_WORK = 1_500 * 60**3
#: A step that lowers |e|^2 by less than this fraction counts as stalled ...
_LM_STALL = 1e-3
#: ... and a stalled run still this far from a realization (max_k |e_k| / d_k^2)
#: is in a local minimum of V, abandoned for the next start. Near a
#: realization the convergence is quadratic, so a stall there is not abandoned.
_LM_LOCAL_MINIMUM = 1e-4
#: Initial damping of Levenberg-Marquardt, relative to the largest diagonal entry of R^T R.
_LM_DAMPING = 1e-3
#: A triangle's 16 A^2 / d_max^4 (or a tetrahedron's 288 V^2 / d_max^6) at or
#: below this counts as flat: such a shape is realised only degenerately (not
#: infinitesimally rigid) or not at all. Roundoff of the products is ~1e-15.
CM_RTOL = 1e-12


def _adjacency(n: int, edges: np.ndarray) -> tuple[list[set[int]], dict[tuple[int, int], int]]:
    adj: list[set[int]] = [set() for _ in range(n)]
    index = {}
    for k, (i, j) in enumerate(edges.tolist()):
        adj[i].add(j)
        adj[j].add(i)
        index[(min(i, j), max(i, j))] = k
    return adj, index


def _triangle_area_term(a: float, b: float, c: float) -> float:
    """``16 A^2`` by Heron in its factored form (accurate for thin triangles), any side order."""
    return (a + b + c) * (-a + b + c) * (a - b + c) * (a + b - c)


def _tetra_volume_term(d2: np.ndarray) -> float:
    """``288 V^2`` from the 4x4 matrix of squared distances (the Cayley-Menger determinant)."""
    cm = np.ones((5, 5))
    cm[0, 0] = 0.0
    cm[1:, 1:] = d2
    return float(np.linalg.det(cm))


def cayley_menger_violations(n: int, edges, distances, dim: int) -> list[str]:
    """Messages for every triangle (and, in 3-D, tetrahedron) whose distances admit no proper shape.

    A triangle needs ``16 A^2 > 0`` (the strict triangle inequality); in 3-D
    a tetrahedron needs ``288 V^2 > 0``; in 2-D four mutually joined agents
    are not checked here (their condition is an equality, left to the search).
    Flat counts as a violation (see :data:`CM_RTOL`): the paper's local
    convergence needs an infinitesimally rigid target.
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    d = np.asarray(distances, dtype=np.float64)
    adj, index = _adjacency(n, edges)

    def dist(i: int, j: int) -> float:
        return float(d[index[(min(i, j), max(i, j))]])

    out: list[str] = []
    triangles = []
    for i, j in edges.tolist():
        i, j = min(i, j), max(i, j)
        for k in sorted(adj[i] & adj[j]):
            if k > j:
                triangles.append((i, j, k))
    for i, j, k in triangles:
        a, b, c = dist(i, j), dist(j, k), dist(i, k)
        big = max(a, b, c)
        # Sides normalised by the longest: the term is then in [0, 3] at any scale
        # (raw fourth powers overflow above ~1e77 and underflow below ~1e-77).
        if _triangle_area_term(a / big, b / big, c / big) <= CM_RTOL:
            out.append(
                f"triangle ({i}, {j}, {k}) with sides {a:.6g}, {b:.6g}, {c:.6g} violates the strict "
                f"triangle inequality (longest {big:.6g} >= sum of the others {a + b + c - big:.6g})"
            )
    if dim == 3:
        for i, j, k in triangles:
            for h in sorted(adj[i] & adj[j] & adj[k]):
                if h > k:
                    q = (i, j, k, h)
                    side = np.array([[0.0 if x == y else dist(x, y) for y in q] for x in q])
                    big = float(side.max())
                    term = _tetra_volume_term((side / big) ** 2)  # normalised by the longest edge, as triangles
                    if term <= CM_RTOL:
                        out.append(
                            f"tetrahedron {q} has no proper shape: its Cayley-Menger determinant "
                            f"(288 V^2 / d_max^6) is {term:.6g} <= 0"
                        )
    return out


def _levenberg_marquardt(p: np.ndarray, graph: Graph, distances: np.ndarray, solves: int) -> tuple[np.ndarray, int]:
    """Minimise ``|e(p)|^2`` from ``p`` (Jacobian ``2 R(p)``) with at most ``solves`` linear solves.

    Returns the best positions found and the solves used (every damped solve
    counts, accepted or not: each costs ``O((n d)^3)``).
    """
    e = distance_errors(p, graph, distances)
    cost = float(e @ e)
    lam = None
    used = 0
    while used < solves:
        if np.abs(normalized_errors(e, distances)).max() <= REALIZATION_RTOL:
            break
        j = 2.0 * rigidity_matrix(p, graph)
        jtj = j.T @ j
        if lam is None:
            lam = _LM_DAMPING * float(np.max(np.diag(jtj)))
        grad = j.T @ e
        while True:
            if used >= solves:
                return p, used
            used += 1
            step = np.linalg.solve(jtj + lam * np.eye(len(jtj)), -grad)
            trial = p + step.reshape(p.shape)
            e_trial = distance_errors(trial, graph, distances)
            c_trial = float(e_trial @ e_trial)
            if c_trial < cost:
                stalled = c_trial > (1.0 - _LM_STALL) * cost
                p, e, cost = trial, e_trial, c_trial
                lam = max(lam / 3.0, 1e-300)
                break
            lam *= 4.0
            if not np.isfinite(lam) or lam > 1e300:
                return p, used
        if stalled and np.abs(normalized_errors(e, distances)).max() > _LM_LOCAL_MINIMUM:
            return p, used  # creeping into a local minimum of V: give the next start the time
    return p, used


def search_solves(unknowns: int) -> int:
    """Linear solves the whole search may use for ``unknowns = n * dim``: ``SEARCH_WORK / unknowns^3``, at most
    ``_SEARCH_ITERATIONS`` (a budget in arithmetic, not seconds, so the same on every machine)."""
    return int(min(_SEARCH_ITERATIONS, SEARCH_WORK // max(int(unknowns), 1) ** 3))


def find_realization(
    n: int, dim: int, edges, distances, rng: np.random.Generator, starts: int = REALIZATION_STARTS, accept=None
) -> tuple[np.ndarray | None, float, bool]:
    """Search for positions ``(n, dim)`` realising the distances.

    Returns ``(positions, residual, accepted)``: the best positions found (None when no start gave a
    finite residual), their residual ``max_k |e_k| / d_k^2``, and whether they realise the distances
    (residual at most :data:`REALIZATION_RTOL`) and pass ``accept(positions)``
    (e.g. infinitesimal rigidity; a degenerate solution sends the search on to
    the next start). Starts are drawn from ``rng`` at the formation's own scale.
    The work is bounded by :func:`search_solves` (see :data:`SEARCH_WORK`).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    graph = Graph.from_edges(n, edges)
    distances = np.asarray(distances, dtype=np.float64)
    # Solved at unit scale (|e|^2 ~ d^4 would overflow above d ~ 1e77 and
    # underflow below 1e-77), the positions scaled back at the end.
    top = float(distances.max())
    spread = top * float(np.mean(distances / top))  # the mean distance, without overflowing the sum
    unit = distances / spread
    budget = search_solves(n * dim)
    best, best_res = None, np.inf
    for _ in range(max(int(starts), 1)):
        if budget <= 0:
            break
        p0 = rng.normal(scale=1.0, size=(n, dim))
        p, used = _levenberg_marquardt(p0, graph, unit, min(_LM_ITERATIONS, budget))
        budget -= used
        res = float(np.max(np.abs(normalized_errors(distance_errors(p, graph, unit), unit))))
        if res <= REALIZATION_RTOL and (accept is None or accept(p * spread)):
            return p * spread, res, True
        if res < best_res:
            best, best_res = p, res
    return (None if best is None else best * spread), best_res, False
