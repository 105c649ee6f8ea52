"""The numeric core: rigidity, gradients, V, and the library."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env.core import (
    Formation,
    Graph,
    distance_errors,
    gradient_from_offsets,
    is_generically_rigid,
    is_infinitesimally_rigid,
    local_gradients,
    make_formation,
    neighbour_offsets,
    pebble_game_independent_edges,
    potential,
    rigid_rank,
    rigidity_matrix,
    rigidity_rank,
)


def test_library_formation_is_minimally_and_infinitesimally_rigid(formation):
    f = formation
    assert f.m == rigid_rank(f.n, f.dim)
    assert is_infinitesimally_rigid(f.target_positions, f.edges)
    assert rigidity_rank(f.target_positions, f.edges) == f.dim * f.n - f.dim * (f.dim + 1) // 2


def test_library_agrees_with_pyrigi(formation):
    pyrigi = pytest.importorskip("pyrigi")
    f = formation
    g = pyrigi.Graph([tuple(map(int, e)) for e in f.edges])
    if f.dim == 2:
        assert g.is_min_rigid(dim=2)  # PyRigi's pebble game
    # PyRigi's exact 3-D graph test is symbolic and takes minutes beyond a few
    # agents; its numerical framework test at the target is the cross-check.
    fw = pyrigi.Framework(g, {i: list(map(float, p)) for i, p in enumerate(f.target_positions)})
    assert fw.is_inf_rigid(numerical=True)
    assert g.number_of_edges() == rigid_rank(f.n, f.dim)


def _double_banana():
    banana = lambda vs: [(a, b) for k, a in enumerate(vs) for b in vs[k + 1 :] if {a, b} != {0, 1}]  # noqa: E731
    return banana([0, 1, 2, 3, 4]) + banana([0, 1, 5, 6, 7])


FLEXIBLE = [
    (2, 4, [(0, 1), (1, 2), (2, 3), (3, 0)]),  # a quadrilateral without a diagonal
    (
        2,
        6,
        [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5), (3, 5), (0, 3), (1, 3), (2, 3)],
    ),  # 2n-3 edges, one redundant: 4, 5 swing about 3
    (3, 5, [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3), (0, 4), (1, 4)]),  # a vertex hinged on two
    (3, 8, _double_banana()),  # 3n-6 edges, yet it flexes about the hinge (0, 1)
]


@pytest.mark.parametrize("dim,n,edges", FLEXIBLE)
def test_flexible_graphs_are_rejected(dim, n, edges):
    assert not is_generically_rigid(n, edges, dim)
    with pytest.raises(ValueError, match="not rigid"):
        Formation(dim, edges, np.ones(len(edges)), n=n)
    pyrigi = pytest.importorskip("pyrigi")
    rng = np.random.default_rng(0)
    realization = {i: rng.standard_normal(dim).tolist() for i in range(n)}
    assert not pyrigi.Framework(pyrigi.Graph(edges), realization).is_inf_rigid(numerical=True)


@settings(max_examples=60, deadline=None)
@given(st.integers(4, 9), st.integers(0, 10_000))
def test_pebble_game_matches_rank_at_random_realization(n, seed):
    rng = np.random.default_rng(seed)
    all_pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    m = int(rng.integers(n - 1, min(len(all_pairs), 2 * n) + 1))
    edges = [all_pairs[k] for k in rng.choice(len(all_pairs), size=m, replace=False)]
    independent = int(pebble_game_independent_edges(n, edges).sum())
    assert independent == rigidity_rank(rng.standard_normal((n, 2)), edges)


@pytest.mark.numerics
def test_gradient_equals_finite_difference_of_potential(formation):
    f = formation
    rng = np.random.default_rng(1)
    p = f.target_positions + 0.2 * rng.standard_normal(f.target_positions.shape)
    g = local_gradients(p, f.graph, f.distances)
    h = 1e-6
    fd = np.zeros_like(p)
    for i in range(f.n):
        for k in range(f.dim):
            dp = np.zeros_like(p)
            dp[i, k] = h
            fd[i, k] = (potential(p + dp, f.graph, f.distances) - potential(p - dp, f.graph, f.distances)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
    # and grad V = R^T e
    r = rigidity_matrix(p, f.graph)
    e = distance_errors(p, f.graph, f.distances)
    np.testing.assert_allclose(g.reshape(-1), r.T @ e, rtol=1e-12, atol=1e-12)


def test_core_functions_are_batched():
    f = make_formation("double_tetrahedron")
    rng = np.random.default_rng(0)
    p = rng.standard_normal((3, 4, f.n, f.dim))
    g = local_gradients(p, f.graph, f.distances)
    assert g.shape == (3, 4, f.n, f.dim)
    assert distance_errors(p, f.graph, f.distances).shape == (3, 4, f.m)
    assert rigidity_matrix(p, f.graph).shape == (3, 4, f.m, f.n * f.dim)
    np.testing.assert_allclose(g[2, 1], local_gradients(p[2, 1], f.graph, f.distances))


def test_triggering_every_step_decreases_v_monotonically_to_convergence():
    f = make_formation("double_tetrahedron")
    p = np.array(f.initial_positions)
    dt = 1e-3
    values = [potential(p, f.graph, f.distances)]
    for _ in range(3000):
        p = p - dt * local_gradients(p, f.graph, f.distances)
        values.append(potential(p, f.graph, f.distances))
    values = np.asarray(values)
    assert np.all(np.diff(values) < 0)
    e = distance_errors(p, f.graph, f.distances)
    assert np.abs(e / f.distances**2).max() <= 1e-3


def test_gradient_from_offsets_pads_with_zeros():
    f = make_formation("hexagon")  # degrees differ, so rows are padded
    p = f.target_positions * 1.1
    off = neighbour_offsets(p, f.graph)
    assert np.all(off[~f.graph.mask] == 0)
    desired = f.distances[f.graph.neighbour_edges]
    np.testing.assert_allclose(
        gradient_from_offsets(off, desired, f.graph.mask), local_gradients(p, f.graph, f.distances)
    )


def test_graph_incidence():
    g = Graph.from_edges(3, [(0, 1), (1, 2)])
    np.testing.assert_array_equal(g.incidence, [[1, -1, 0], [0, 1, -1]])
    assert g.max_degree == 2 and g.degrees().tolist() == [1, 2, 1]
