"""Formations at scale: exact generic rigidity, scale-aware rank, growth, realisability, strict parsing."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env import Formation, make_formation
from formation_env.core.realization import cayley_menger_violations, find_realization
from formation_env.core.rigidity import (
    GENERIC_PRIME,
    generic_rigidity_rank,
    is_generically_rigid,
    rank_mod_p,
    rigid_rank,
    rigidity_rank,
)

TRI = [(0, 1), (1, 2), (0, 2)]
K4 = [(i, j) for i in range(4) for j in range(i + 1, 4)]


def henneberg_graph(n, dim, seed, split=0.3):
    """Edges of a random minimally rigid graph (Henneberg I and II), positions not needed."""
    rng = np.random.default_rng(seed)
    edges = [(i, j) for i in range(dim + 1) for j in range(i + 1, dim + 1)]
    for v in range(dim + 1, n):
        if rng.random() < split:
            a, b = edges.pop(int(rng.integers(len(edges))))
            others = [k for k in range(v) if k not in (a, b)]
            anchors = [a, b, *rng.choice(others, size=dim - 1, replace=False).tolist()]
        else:
            anchors = rng.choice(v, size=dim, replace=False).tolist()
        edges += [(int(k), v) for k in anchors]
    return np.array(edges)


# ------------------------------------------------------------------ exact modular rank
@pytest.mark.parametrize(
    "shape,rank", [((6, 9, 3), 3), ((40, 30, 25), 25), ((200, 150, 140), 140), ((130, 260, 130), 130)]
)
def test_rank_mod_p_matches_the_constructed_rank(shape, rank):
    m, c, r = shape
    rng = np.random.default_rng(r)
    a = rng.integers(-50, 50, (m, r)) @ rng.integers(-50, 50, (r, c))
    assert rank_mod_p(a) == rank == np.linalg.matrix_rank(a.astype(float))
    assert rank_mod_p(a.T) == rank


def test_rank_mod_p_refuses_a_prime_too_large_for_exact_products():
    with pytest.raises(ValueError, match="p must be a prime in"):
        rank_mod_p(np.eye(3, dtype=np.int64), p=2**31 - 1)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n", [30, 400])
def test_generic_rank_of_henneberg_graphs_and_one_edge_less(dim, n):
    e = henneberg_graph(n, dim, seed=n)
    rng = np.random.default_rng(0)
    assert generic_rigidity_rank(n, e, dim, rng) == rigid_rank(n, dim)
    assert generic_rigidity_rank(n, e[1:], dim, rng) == rigid_rank(n, dim) - 1
    assert is_generically_rigid(n, e, dim) and not is_generically_rigid(n, e[1:], dim)


def test_random_3d_n200_is_rigid_again():
    # The former single-realization test with an absolute tolerance called this graph flexible.
    f = make_formation("random_3d", n=200, seed=1)
    assert (f.n, f.m) == (200, 3 * 200 - 6)
    assert is_generically_rigid(f.n, f.edges, 3)


def test_random_2d_grows_past_the_former_limit():
    # The whole-graph rejection sampler gave up at n=100 (seed 0).
    f = make_formation("random_2d", n=150, seed=0)
    assert f.m == 2 * 150 - 3 and f.distances.min() >= 0.3
    g = make_formation("random_2d", n=150, seed=0)
    np.testing.assert_array_equal(f.target_positions, g.target_positions)


# ------------------------------------------------------------------ against PyRigi
def _pyrigi_rigid(edges, dim):
    pyrigi = pytest.importorskip("pyrigi")
    g = pyrigi.Graph([tuple(map(int, e)) for e in edges])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return bool(g.is_rigid(dim=dim, algorithm="randomized" if dim == 3 else "default"))


@pytest.mark.parametrize("seed", range(6))
def test_2d_rigidity_agrees_with_pyrigi(seed):
    rng = np.random.default_rng(seed)
    n = 12
    e = henneberg_graph(n, 2, seed)
    if seed % 2:  # flexible: drop an edge and add a redundant one elsewhere
        e = e[1:]
    extra = [(i, j) for i in range(n) for j in range(i + 1, n) if (i, j) not in {tuple(x) for x in e.tolist()}]
    e = np.vstack([e, extra[int(rng.integers(len(extra)))]])
    assert is_generically_rigid(n, e, 2) == _pyrigi_rigid(e, 2)
    assert (generic_rigidity_rank(n, e, 2) == rigid_rank(n, 2)) == _pyrigi_rigid(e, 2)


@pytest.mark.parametrize(
    "edges",
    [
        K4,
        [(i, j) for i in range(5) for j in range(i + 1, 5) if (i, j) != (3, 4)],
        [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (0, 2), (0, 3), (1, 3), (1, 4)],
    ],
    ids=["K4", "K5-minus-edge", "flexible-9"],
)
def test_3d_rigidity_agrees_with_pyrigi(edges):
    n = int(np.max(edges)) + 1
    assert is_generically_rigid(n, edges, 3) == _pyrigi_rigid(edges, 3)


# ------------------------------------------------------------------ scale-aware rank at a realization
@settings(max_examples=30, deadline=None)
@given(st.floats(min_value=-12, max_value=12), st.integers(0, 1000))
def test_rank_at_a_realization_does_not_depend_on_its_scale(log_scale, seed):
    f = make_formation("random_3d", n=12, seed=seed % 7)
    p = f.target_positions * 10.0**log_scale
    assert rigidity_rank(p, f.edges) == rigid_rank(12, 3)


def test_degenerate_targets_are_refused_by_name():
    line = [[0, 0], [1, 0], [2, 0]]
    with pytest.raises(ValueError, match=r"not infinitesimally rigid \(rank R\(p\) = 2 < 3"):
        Formation.from_positions(line, TRI)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)  # a planar "tetrahedron"
    with pytest.raises(ValueError, match="not infinitesimally rigid"):
        Formation.from_positions(flat, K4)


# ------------------------------------------------------------------ realisable distances
@pytest.mark.parametrize(
    "dim,edges,d,match",
    [
        (2, TRI, [1, 1, 3], r"triangle \(0, 1, 2\) with sides 1, 1, 3 violates the strict triangle inequality"),
        (2, TRI, [1, 2, 1], "violates the strict triangle inequality"),  # flat: only a degenerate shape
        (3, K4, [1, 1, 1, 1, 1, 1.9], r"tetrahedron \(0, 1, 2, 3\) has no proper shape"),
        (3, K4, [1, 1, 1, 1, 1, 40.0], "violates the strict triangle inequality"),
    ],
)
def test_unrealisable_distances_are_refused(dim, edges, d, match):
    with pytest.raises(ValueError, match=match):
        Formation(dim, edges, d)
    assert cayley_menger_violations(int(np.max(edges)) + 1, edges, d, dim)


@pytest.mark.parametrize("name", ["square", "hexagon", "double_tetrahedron", "octahedron"])
def test_realisable_distances_without_positions_get_a_realization(name):
    f0 = make_formation(name)
    f = Formation(f0.dim, f0.edges, f0.distances, allow_redundant=True)
    assert f.target_positions is f.realization  # the found realization serves as the target
    lengths = np.linalg.norm(f.realization[f.edges[:, 0]] - f.realization[f.edges[:, 1]], axis=-1)
    np.testing.assert_allclose(lengths, f.distances, rtol=1e-8)
    assert rigidity_rank(f.realization, f.edges) == rigid_rank(f.n, f.dim)


def test_realization_search_is_deterministic_by_generator():
    f = make_formation("hexagon")
    a, ra, oka = find_realization(f.n, 2, f.edges, f.distances, np.random.default_rng(3))
    b, rb, okb = find_realization(f.n, 2, f.edges, f.distances, np.random.default_rng(3))
    assert oka and okb and ra == rb
    np.testing.assert_array_equal(a, b)


def test_given_target_must_match_the_distances_at_any_scale():
    p = np.array([[0, 0], [1, 0], [0.5, 0.8]]) * 1e-5
    d = np.linalg.norm(p[[0, 1, 0]] - p[[1, 2, 2]], axis=-1)
    Formation(2, TRI, d, target_positions=p)
    with pytest.raises(ValueError, match="do not realize the distances: edge 1"):
        Formation(2, TRI, d * [1, 1.001, 1], target_positions=p)


# ------------------------------------------------------------------ strict parsing
@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(dim=2, edges=TRI, distances=["1", "1", "1"]), TypeError, "distances must hold numbers"),
        (dict(dim=2, edges=TRI, distances=[1, True, 1]), TypeError, r"distances must hold numbers, got True"),
        (dict(dim=2, edges=TRI, distances=[1, np.inf, 1]), ValueError, r"d\[1\] = inf"),
        (dict(dim=2, edges=TRI, distances=[1, -1, 1]), ValueError, r"d\[1\] = -1"),
        (dict(dim=2, edges=TRI, distances=[1, 1, 1], n=3.7), TypeError, r"n must be an integer.*3\.7"),
        (dict(dim=2, edges=TRI, distances=[1, 1, 1], n=True), TypeError, r"n must be an integer.*True"),
        (dict(dim=2, edges=TRI, distances=[1, 1, 1], n=4), ValueError, r"agent 3 has no edge"),
        (
            dict(dim=2, edges=TRI, distances=[1, 1, 1], allow_redundant="no"),
            TypeError,
            r"allow_redundant must be True or False, got 'no'",
        ),
        (dict(dim=2.0, edges=TRI, distances=[1, 1, 1]), ValueError, "dim must be 2 or 3, got 2.0"),
        (dict(dim=True, edges=TRI, distances=[1, 1, 1]), ValueError, "dim must be 2 or 3, got True"),
        (dict(dim=2, edges=[(0, 1), (1, True), (0, 2)], distances=[1, 1, 1]), TypeError, "edges must hold numbers"),
        (dict(dim=2, edges=[(0, 1), (1, 2, 3)], distances=[1, 1]), ValueError, "edges must be an"),
        (dict(dim=2, edges=TRI, distances=[1, 1, 1], name=None), TypeError, "name must be a string, got None"),
        (
            dict(dim=2, edges=TRI, distances=[1, 1, 1], target_positions=[["0", "0"], [1, 0], [0, 1]]),
            TypeError,
            "target_positions must be a numeric array",
        ),
        (
            dict(dim=2, edges=TRI, distances=[1, 1, 1], target_positions=[[0, 0, 0], [1, 0, 0], [0, 1, 0]]),
            ValueError,
            r"target_positions must have shape \(3, 2\)",
        ),
    ],
)
def test_lenient_values_are_refused_with_their_name(kwargs, error, match):
    with pytest.raises(error, match=match):
        Formation(**kwargs)


@pytest.mark.parametrize(
    "call,error,match",
    [
        (lambda: make_formation("hexagon", n=7), ValueError, r"'hexagon' has a fixed size; n=7"),
        (lambda: make_formation("hexagon", seed=3), ValueError, r"'hexagon' is fixed; seed=3"),
        (lambda: make_formation("random_2d", n=3.7), ValueError, r"needs an integer n >= 3, got n=3.7"),
        (lambda: make_formation("random_2d", n=True), ValueError, r"got n=True"),
        (
            lambda: make_formation("random_3d", n=8, seed="1"),
            TypeError,
            r"seed must be a non-negative integer, got '1'",
        ),
        (lambda: make_formation("random_3d", n=8, seed=-1), ValueError, r"seed must be a non-negative integer, got -1"),
        (lambda: make_formation(["hexagon"]), TypeError, "formation name must be a string"),
        (lambda: Formation.from_positions([["a", "b"]] * 3, TRI), TypeError, "positions must hold numbers"),
        (lambda: Formation.from_positions([[0, 0], [1, 0], [np.nan, 1]], TRI), ValueError, "positions must be finite"),
        (
            lambda: Formation.from_positions([[0, 0], [1, 0], [0, 1]], [(0, 1), (1, 2), (0, True)]),
            TypeError,
            "edges must hold numbers, got True",
        ),
        (lambda: Formation.from_dict([1, 2]), TypeError, "a formation dict must be a dict, got list"),
        (
            lambda: make_formation("triangle").perturbed_positions(np.random.default_rng(0), "0.1"),
            TypeError,
            "noise must be a number",
        ),
    ],
)
def test_constructors_refuse_lenient_values(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_modular_prime_is_below_2_23():
    # Exactness of the float64 updates rests on this (see GENERIC_PRIME).
    assert GENERIC_PRIME < 2**23 and all(GENERIC_PRIME % q for q in range(2, int(GENERIC_PRIME**0.5) + 1))


def test_a_realization_the_search_misses_is_a_warning_not_a_silent_pass():
    # Realisable (they come from a target) but the search from random starts misses them:
    # only exact evidence refuses, and the miss is said out loud.
    from formation_env.core.formation import UnrealisedDistancesWarning

    r = make_formation("random_3d", n=30, seed=0)
    with pytest.warns(UnrealisedDistancesWarning, match=r"no infinitesimally rigid 3-D realization .* max_k"):
        f = Formation(3, r.edges, r.distances)
    assert f.realization is None


@pytest.mark.numerics
def test_rigidity_margin_is_scale_free_and_zero_when_degenerate():
    from formation_env.core.rigidity import rigidity_margin

    tri = np.array([[0, 0], [1, 0], [0.5, 0.8]])
    assert rigidity_margin(tri, TRI) > 0.1
    assert rigidity_margin(tri * 1e-7, TRI) == pytest.approx(rigidity_margin(tri, TRI), rel=1e-9)
    assert rigidity_margin([[0, 0], [1, 0], [2, 0]], TRI) < 1e-15


def test_large_graphs_gather_the_same_bits_as_the_dense_products(monkeypatch):
    from formation_env.core import geometry

    f = make_formation("random_3d", n=geometry.DENSE_GRAPH_MAX_N + 20, seed=0)
    assert f.graph.offset_matrix is None  # no n^2 D matrix for a large graph
    monkeypatch.setattr(geometry, "DENSE_GRAPH_MAX_N", 10**9)
    dense = geometry.Graph.from_edges(f.n, f.edges)
    rng = np.random.default_rng(0)
    p, p_last = rng.standard_normal((3, f.n, 3)), rng.standard_normal((f.n, 3, 5))
    want = (
        geometry.neighbour_offsets(p, dense),
        geometry.neighbour_offsets(p_last, dense, batch_last=True),
        geometry.edge_vectors(p, dense),
    )
    monkeypatch.undo()
    got = (
        geometry.neighbour_offsets(p, f.graph),
        geometry.neighbour_offsets(p_last, f.graph, batch_last=True),
        geometry.edge_vectors(p, f.graph),
    )
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)


def test_a_formation_too_large_to_search_warns_at_once_instead_of_searching_for_minutes(monkeypatch):
    from formation_env.core import formation as formation_module
    from formation_env.core.formation import UnrealisedDistancesWarning
    from formation_env.core.realization import SEARCH_MAX_UNKNOWNS

    def no_search(*args, **kwargs):  # the search it skips took 66 s at n = 300 in 2-D
        raise AssertionError("searched a formation past SEARCH_MAX_UNKNOWNS")

    monkeypatch.setattr(formation_module, "find_realization", no_search)
    r = make_formation("random_2d", n=SEARCH_MAX_UNKNOWNS // 2 + 1, seed=0)
    with pytest.warns(UnrealisedDistancesWarning, match="SEARCH_MAX_UNKNOWNS"):
        f = Formation(2, r.edges, r.distances)
    assert f.realization is None
    small = make_formation("random_2d", n=8, seed=0)
    with pytest.raises(AssertionError, match="searched"):  # below the limit it does search
        Formation(2, small.edges, small.distances)
