"""Random formations are well-conditioned; found realizations serve as targets; scale; messages."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_env.core.formation as core
import formation_env.core.library as library
from formation_cli import main
from formation_env import Formation, make_formation, parallel_env, simulate
from formation_env.core.formation import UnrealisedDistancesWarning
from formation_env.core.library import MAX_RANDOM_AGENTS
from formation_env.core.realization import SEARCH_WORK, cayley_menger_violations, search_solves
from formation_env.core.rigidity import rigidity_margin
from formation_env.vector import FormationVecEnv

#: Dimensionless time (t * Formation.time_unit) given to a perturbed start to converge under
#: the always-trigger policy. The linearised flow contracts e at a rate ~ sigma_r(R)^2, and
#: sigma_r^2 / time_unit is >= ~0.03 for the n <= 20 shapes below (margin >= 0.04, sigma_max^2 /
#: time_unit >= ~5), so ln(noise / tol) = ln(100) needs <= ~150 units: 300 leaves a factor 2.
#: (Measured: every episode below converges by 120 units; today's random_2d:20:2 never does.)
HORIZON_UNITS = 300.0
#: Step of the sampled env in dimensionless time: small against 2 / (sigma_max^2 / time_unit)
#: (~0.2 here), so the always-trigger sampled law is a stable Euler step of the gradient flow.
STEP_UNITS = 0.02
#: Episodes per formation, and how many of them may fail ("nearly all").
EPISODES, ALLOWED_MISSES = 8, 1

SHAPES = [
    ("random_2d", 6, 0),
    ("random_2d", 8, 0),
    ("random_2d", 20, 2),
    ("random_3d", 8, 0),
    ("random_3d", 12, 1),
    ("random_3d", 20, 2),
]


def converged_fraction(f) -> float:
    dt = STEP_UNITS / f.time_unit
    steps = int(HORIZON_UNITS / STEP_UNITS)
    env = FormationVecEnv(
        EPISODES,
        formation=f,
        init="perturbed",
        init_noise=0.1,
        dt=dt,
        max_cycles=steps,
        terminate_on_convergence=True,
        divergence_penalty=1e3,
    )
    env.reset(seed=0)
    actions = np.ones((EPISODES, f.n), dtype=np.int64)
    result = np.full(EPISODES, np.nan)
    for _ in range(steps):
        *_, infos = env.step(actions)
        for b in np.flatnonzero(infos["done"] & np.isnan(result)):
            result[b] = infos["episode_metrics"][b]["convergence_time"] is not None
        if not np.isnan(result).any():
            break
    return float(np.nansum(result)) / EPISODES


@pytest.mark.parametrize("kind,n,seed", SHAPES, ids=[f"{k}:{n}:{s}" for k, n, s in SHAPES])
def test_random_formations_converge_under_the_always_trigger_policy(kind, n, seed):
    # Today's growth gave near-degenerate targets: random_2d:8:0 converged in 3/8 episodes, random_2d:20:2 in 0/8.
    f = make_formation(kind, n=n, seed=seed)
    assert converged_fraction(f) >= (EPISODES - ALLOWED_MISSES) / EPISODES


#: The margin of a random formation decays slowly with n (measured 0.08-0.15 at n = 10,
#: 0.010-0.023 at n = 100, 0.002-0.004 at n = 1,000), but never collapses: margin * n stays above this.
MARGIN_TIMES_N = 0.5


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n", [6, 10, 20, 60])
def test_random_formations_are_far_from_degenerate(dim, n):
    # Today: random_2d:8:0 has margin 8e-4, random_2d n=20 2.4e-4 (library shapes 0.14-0.41).
    for seed in range(3):
        f = make_formation(f"random_{dim}d", n=n, seed=seed)
        assert rigidity_margin(f.target_positions, f.edges) * n >= MARGIN_TIMES_N, (dim, n, seed)
        assert library._MIN_RANDOM_DISTANCE <= f.distances.min() and f.distances.max() <= library._MAX_RANDOM_DISTANCE


# ------------------------------------------------------------------ a found realization is the target
def _distances_only(kind="random_2d", n=7, seed=3):
    g = make_formation(kind, n=n, seed=seed)
    return g, Formation(g.dim, g.edges, g.distances, name="from-distances")


def test_a_found_realization_serves_as_the_target():
    # Today: .realization is set but target_positions stays None, and the env/simulator refuse the formation.
    g, f = _distances_only()
    assert f.target_positions is not None and f.target_positions is f.realization
    lengths = np.linalg.norm(f.target_positions[f.edges[:, 0]] - f.target_positions[f.edges[:, 1]], axis=1)
    np.testing.assert_allclose(lengths, g.distances, rtol=1e-8)
    env = parallel_env(formation=f, init="perturbed", init_noise=0.05)
    obs, _ = env.reset(seed=0)
    assert len(obs) == f.n
    p0 = f.perturbed_positions(np.random.default_rng(0), 0.05)
    result = simulate(f, "distributed", 1.0, p0=p0)
    assert np.isfinite(result.positions).all()


def test_an_unfound_realization_leaves_no_target(monkeypatch):
    monkeypatch.setattr(core, "find_realization", lambda n, dim, *a, **k: (np.zeros((n, dim)), 1.0, False))
    g = make_formation("random_2d", n=7, seed=3)
    with pytest.warns(UnrealisedDistancesWarning):
        f = Formation(g.dim, g.edges, g.distances)
    assert f.target_positions is None and f.realization is None


# ------------------------------------------------------------------ allow_redundant through JSON
def _redundant():
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return Formation.from_positions(
        sq, [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (1, 3)], name="braced", allow_redundant=True
    )


def test_redundant_formation_round_trips_through_json(tmp_path):
    # Today: to_dict drops allow_redundant and from_dict refuses the key.
    f = _redundant()
    assert f.to_dict()["allow_redundant"] is True
    path = tmp_path / "braced.json"
    f.to_json(path)
    g = Formation.from_json(path)
    assert g.allow_redundant and g.m == 6
    np.testing.assert_array_equal(g.target_positions, f.target_positions)
    with pytest.raises(ValueError, match="allow_redundant=False contradicts"):
        Formation.from_json(path, allow_redundant=False)
    data = f.to_dict()
    data["allow_redundant"] = "yes"
    with pytest.raises(TypeError, match="allow_redundant must be True or False"):
        Formation.from_dict(data)
    assert "allow_redundant" not in make_formation("hexagon").to_dict()


def test_cli_simulates_a_redundant_formation_from_json(tmp_path, capsys):
    path = tmp_path / "braced.json"
    _redundant().to_json(path)
    assert main(["simulate", "--formation", str(path), "--horizon", "0.5", "--json"]) == 0
    assert "events_per_agent" in capsys.readouterr().out


# ------------------------------------------------------------------ messages
def test_a_negative_seed_is_a_value_error():
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        make_formation("random_2d", n=6, seed=-1)
    with pytest.raises(TypeError, match="seed must be a non-negative integer"):
        make_formation("random_2d", n=6, seed=1.5)


def test_a_huge_n_is_refused_before_allocating():
    # Today: MemoryError from allocating n entries.
    with pytest.raises(ValueError, match=r"agent 3 has no edge \(n=1000000000000, but the edges touch only 3"):
        Formation(2, [(0, 1), (1, 2), (0, 2)], [1.0, 1.0, 1.0], n=10**12)
    with pytest.raises(ValueError, match="agent 1 has no edge"):
        Formation(2, [(0, 2), (2, 3), (0, 3)], [1.0, 1.0, 1.0])


@pytest.mark.parametrize("kind", ["random_2d", "random_3d"])
def test_an_absurd_random_n_is_refused_up_front(kind):
    with pytest.raises(ValueError, match=f"n <= MAX_RANDOM_AGENTS = {MAX_RANDOM_AGENTS}, got n=100000000"):
        make_formation(kind, n=10**8)


# ------------------------------------------------------------------ the realization search is bounded by work
def _count_solves(monkeypatch):
    import formation_env.core.realization as real

    calls = []
    solve = np.linalg.solve

    def counting(a, b):
        calls.append(len(a))
        return solve(a, b)

    monkeypatch.setattr(real.np.linalg, "solve", counting)
    return calls


@pytest.mark.parametrize("kind,n", [("random_3d", 100), ("random_2d", 150), ("random_3d", 50)])
def test_the_realization_search_is_bounded_by_a_work_budget(monkeypatch, kind, n):
    # Today (counting accepted steps only): 67 s, 31 s and 3.9 s, thousands of solves.
    g = make_formation(kind, n=n, seed=0)
    calls = _count_solves(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnrealisedDistancesWarning)
        Formation(g.dim, g.edges, g.distances)
    unknowns = g.n * g.dim
    assert calls and set(calls) == {unknowns}
    assert len(calls) <= search_solves(unknowns) and len(calls) * unknowns**3 <= SEARCH_WORK


def test_small_formations_are_still_realised_from_their_distances():
    shapes = [
        make_formation(name)
        for name in ("square", "hexagon", "double_tetrahedron", "octahedron", "icosahedron", "triangle_strip")
    ]
    shapes += [make_formation(k, n=n, seed=s) for k in ("random_2d", "random_3d") for n in (6, 9, 12) for s in (0, 1)]
    for g in shapes:
        with warnings.catch_warnings():
            warnings.simplefilter("error", UnrealisedDistancesWarning)
            f = Formation(g.dim, g.edges, g.distances)
        assert f.realization is not None, g.name


# ------------------------------------------------------------------ scale
TRI = [(0, 1), (1, 2), (0, 2)]
EQUILATERAL = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3) / 2]])
TETRA = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, np.sqrt(3) / 2, 0.0], [0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)]])
K4 = [(i, j) for i in range(4) for j in range(i + 1, 4)]


def test_cayley_menger_checks_hold_at_extreme_scales():
    # Today: OverflowError from the raw fourth powers at 1e78, and a refusal of a sound triangle at 1e-150.
    for s in (1e-150, 1e78, 1e150):
        assert cayley_menger_violations(3, TRI, [s, s, s], 2) == []
        assert cayley_menger_violations(4, K4, [s] * 6, 3) == []
        assert cayley_menger_violations(3, TRI, [s, s, 3 * s], 2)
        assert cayley_menger_violations(4, K4, [s] * 5 + [3 * s], 3)


def test_a_tiny_formation_is_not_refused_as_coincident():
    # Today: "neighbours 0 and 1 coincide" (an absolute 1e-12 floor).
    f = Formation.from_positions(EQUILATERAL * 1e-13, TRI)
    assert f.distances.max() < 2e-13
    coincident = np.array([[1e-13, 0.0], [1e-13, 0.0], [0.5e-13, 1e-13]])
    with pytest.raises(ValueError, match="target_positions: neighbours 0 and 1 coincide"):
        Formation(2, TRI, f.distances, target_positions=coincident)
    with pytest.raises(ValueError, match="initial_positions: neighbours 0 and 1 coincide"):
        Formation(2, TRI, f.distances, initial_positions=coincident + 1e6)
    with pytest.raises(ValueError, match="initial_positions: neighbours 0 and 1 coincide"):
        Formation(2, TRI, f.distances, initial_positions=np.zeros((3, 2)))


@settings(max_examples=25, deadline=None)
@given(st.floats(-150, 150), st.booleans())
def test_formations_build_at_every_scale(log_scale, in_3d):
    s = 10.0**log_scale
    shape, edges = (TETRA, K4) if in_3d else (EQUILATERAL, TRI)
    f = Formation.from_positions(shape * s, edges)
    np.testing.assert_allclose(f.distances, s, rtol=1e-12)
    g = Formation(f.dim, edges, f.distances)  # from distances only: checks and search at this scale
    assert g.target_positions is not None
    lengths = np.linalg.norm(g.target_positions[g.edges[:, 0]] - g.target_positions[g.edges[:, 1]], axis=1)
    np.testing.assert_allclose(lengths, s, rtol=1e-8)
