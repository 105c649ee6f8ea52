"""Formation construction, validation messages, JSON and the library."""

import json

import numpy as np
import pytest

from formation_env import FORMATION_NAMES, Formation, make_formation

TRI = [(0, 1), (1, 2), (0, 2)]


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(dim=4, edges=TRI, distances=[1, 1, 1]), ValueError, "dim must be 2 or 3, got 4"),
        (dict(dim=2, edges=[(0, 1), (1, 1), (0, 2)], distances=[1, 1, 1]), ValueError, r"self-loop"),
        (dict(dim=2, edges=[(0, 1), (1, 2), (1, 0)], distances=[1, 1, 1]), ValueError, r"duplicates edge 0"),
        (dict(dim=2, edges=[(0, 1), (1, 2), (0, 2)], distances=[1, 1, 1], n=2), ValueError, r"out of range for n=2"),
        (dict(dim=2, edges=[(0, 1), (1, -2), (0, 2)], distances=[1, 1, 1]), ValueError, r"out of range"),
        (dict(dim=2, edges=TRI, distances=[1, 0, 1]), ValueError, r"positive and finite, got d\[1\] = 0"),
        (dict(dim=2, edges=TRI, distances=[1, np.nan, 1]), ValueError, r"d\[1\] = nan"),
        (dict(dim=2, edges=TRI, distances=[1, 1]), ValueError, r"one entry per edge \(3\)"),
        (dict(dim=2, edges=[(0, 1), (2, 3), (0, 2), (1, 3)], distances=[1] * 4), ValueError, "not rigid"),
        (dict(dim=2, edges=[(0, 1), (2, 3)], distances=[1, 1]), ValueError, "disconnected"),
        (dict(dim=2, edges=[(0.5, 1), (1, 2), (0, 2)], distances=[1, 1, 1]), TypeError, "integer vertex indices"),
        (dict(dim=2, edges=[], distances=[]), ValueError, "at least one pair"),
        (
            dict(dim=2, edges=TRI, distances=[1, 1, 1], target_positions=[[0, 0], [1, 0], [0, 1]]),
            ValueError,
            "do not realize the distances",
        ),
        (
            dict(dim=2, edges=TRI, distances=[1, 1, 1], initial_positions=[[0, 0], [1, 0]]),
            ValueError,
            r"initial_positions must have shape \(3, 2\)",
        ),
        (
            dict(dim=2, edges=TRI, distances=[1, 1, 1], initial_positions=[[0, 0], [0, 0], [1, 1]]),
            ValueError,
            "neighbours 0 and 1 coincide",
        ),
        (
            dict(dim=2, edges=TRI, distances=[1, 1, 1], initial_positions=[[0, 0], [np.inf, 0], [1, 1]]),
            ValueError,
            "must be finite",
        ),
    ],
)
def test_bad_formation_is_refused_with_a_message(kwargs, error, match):
    with pytest.raises(error, match=match):
        Formation(**kwargs)


def test_redundant_edges_need_opt_in():
    k4 = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    with pytest.raises(ValueError, match="not minimally rigid: m=6 edges.*has 5; pass allow_redundant=True"):
        Formation.from_positions(square, k4)
    f = Formation.from_positions(square, k4, allow_redundant=True)
    assert f.m == 6


def test_collinear_target_is_not_infinitesimally_rigid():
    line = [[0, 0], [1, 0], [2, 0]]
    with pytest.raises(ValueError, match="not infinitesimally rigid"):
        Formation.from_positions(line, TRI)


def test_json_round_trip(tmp_path):
    f = make_formation("double_tetrahedron")
    path = tmp_path / "dt.json"
    f.to_json(path)
    data = json.loads(path.read_text())
    assert set(data) == {"name", "dim", "edges", "distances", "target_positions", "initial_positions"}
    g = Formation.from_json(path)
    np.testing.assert_array_equal(g.edges, f.edges)
    np.testing.assert_array_equal(g.distances, f.distances)
    np.testing.assert_array_equal(g.initial_positions, f.initial_positions)
    assert g.name == "double_tetrahedron"


def test_json_minimal_and_bad_keys(tmp_path):
    path = tmp_path / "tri.json"
    path.write_text(json.dumps({"dim": 2, "edges": TRI, "distances": [1, 1, 1]}))
    f = Formation.from_json(path)
    assert f.name == "tri" and f.target_positions is f.realization  # found from the distances
    path.write_text(json.dumps({"dim": 2, "edges": TRI, "distance": [1, 1, 1]}))
    with pytest.raises(ValueError, match=r"unknown formation keys \['distance'\]"):
        Formation.from_json(path)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Formation.from_json(path)


def test_unknown_library_name_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown formation 'cube'; known formations: triangle, square"):
        make_formation("cube")


def test_library_names_and_paper_scenario():
    assert set(FORMATION_NAMES) >= {
        "triangle",
        "square",
        "pentagon",
        "hexagon",
        "tetrahedron",
        "double_tetrahedron",
        "octahedron",
        "random_2d",
        "random_3d",
    }
    f = make_formation("double_tetrahedron")
    assert (f.n, f.m, f.dim) == (5, 9, 3)
    np.testing.assert_array_equal(f.distances, 2.0)
    expected = [(0, 1), (0, 2), (1, 2), (0, 3), (1, 3), (2, 3), (0, 4), (1, 4), (2, 4)]
    assert [tuple(e) for e in f.edges.tolist()] == expected
    np.testing.assert_array_equal(f.initial_positions[3], [1.2, 1.9, 1.7])


@pytest.mark.parametrize("name", ["random_2d", "random_3d"])
def test_random_formations_are_seeded(name):
    a = make_formation(name, n=12, seed=4)
    b = make_formation(name, n=12, seed=4)
    c = make_formation(name, n=12, seed=5)
    np.testing.assert_array_equal(a.target_positions, b.target_positions)
    assert not np.array_equal(a.target_positions, c.target_positions)
    with pytest.raises(ValueError, match="needs an integer n >= "):
        make_formation(name, n=2)
