"""EnvConfig: every bad value refused at construction, and every accepted one safe for a whole training run."""

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from formation_env import parallel_env
from formation_env.config import (
    MAX_CYCLES,
    MAX_DIVERGENCE_BOUND,
    MAX_INIT_NOISE,
    MAX_STEP_REWARD,
    EnvConfig,
    perturbed_start,
)
from formation_env.core import distance_errors, make_formation, normalized_errors
from formation_env.vector import FormationVecEnv

SEEDS = 40  # resets checked per drawn configuration (one batched reset)


def _worst(f, p):
    return np.abs(normalized_errors(distance_errors(p, f.graph, f.distances), f.distances)).max()


# ----------------------------------------------------------- 1. perturbed starts never fail


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    noise=st.one_of(st.floats(0.0, 3.0), st.floats(0.0, MAX_INIT_NOISE)),
    bound=st.floats(1e-2, 100.0),
    name=st.sampled_from(["hexagon", "double_tetrahedron"]),
)
def test_every_accepted_init_noise_resets_for_many_seeds(noise, bound, name):
    """(Before: init_noise=3 with divergence_bound=10 raised 'too large' from reset, at random.)"""
    env = FormationVecEnv(
        SEEDS,
        formation=name,
        init="perturbed",
        init_noise=noise,
        divergence_bound=bound,
        convergence_tol=min(1e-3, bound / 2),
    )
    obs, _ = env.reset(seed=list(range(SEEDS)))
    f = env.formation
    for p in env.positions:
        assert np.all(np.isfinite(p)) and _worst(f, p) <= bound
    assert np.all(np.isfinite(obs))
    env.step(np.ones((SEEDS, f.n), dtype=np.int8))  # and auto-reset keeps working


def test_huge_noise_start_is_shrunk_toward_the_target_and_deterministic():
    f = make_formation("double_tetrahedron")
    a = perturbed_start(f, np.random.default_rng(5), 1e3, 0.5)
    b = perturbed_start(f, np.random.default_rng(5), 1e3, 0.5)
    assert np.array_equal(a, b) and 0 < _worst(f, a) <= 0.5
    assert not np.allclose(a, f.target_positions)  # shrunk, not snapped to the target


def test_a_start_that_passes_is_the_plain_draw():
    """Rejection sampling first: a seed's start is unchanged whenever its first draw is inside the bound."""
    f = make_formation("double_tetrahedron")
    expected = f.perturbed_positions(np.random.default_rng(3), 0.3)
    assert np.array_equal(perturbed_start(f, np.random.default_rng(3), 0.3, 10.0), expected)


# ----------------------------------------------------------- 2. finite rewards for any accepted config

_log = st.floats(-6, 6.5)  # exponents of the reward coefficients: up to past MAX_STEP_REWARD


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(
    dt=st.floats(-4, 4),
    bound=st.floats(-1, 12.5),
    trig=_log,
    time=_log,
    err=_log,
    pen=_log,
    cycles=st.integers(1, 2 * MAX_CYCLES),
    obs=st.sampled_from(["raw", "invariant"]),
    frames=st.booleans(),
    mode=st.sampled_from(["team", "local"]),
    seed=st.integers(0, 2**16),
)
def test_any_accepted_config_gives_finite_rewards_and_observations(
    dt, bound, trig, time, err, pen, cycles, obs, frames, mode, seed
):
    kwargs = dict(
        formation="hexagon",
        dt=10.0**dt,
        divergence_bound=10.0**bound,
        trigger_cost=10.0**trig,
        time_cost=10.0**time,
        error_weight=10.0**err,
        divergence_penalty=10.0**pen,
        max_cycles=cycles,
        observation=obs,
        local_frames=frames,
        reward_mode=mode,
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = FormationVecEnv(2, **kwargs)
    except ValueError as exc:
        assert "MAX_STEP_REWARD" in str(exc) or "at most" in str(exc), exc
        assume(False)
    rng = np.random.default_rng(seed)
    o, _ = env.reset(seed=seed)
    assert np.all(np.isfinite(o))
    for _ in range(4):
        o, r, term, trunc, info = env.step(rng.integers(0, 2, (2, env.n_agents)))
        assert np.all(np.isfinite(o)) and np.all(np.isfinite(r)), kwargs
        assert np.all(np.abs(r) <= MAX_STEP_REWARD)
        assert np.all(np.isfinite(info.get("final_observation", 0.0)))
        # Observations are sanitised by construction (NaN -> 0, inf -> float32 max), so check the physics too:
        # the engine's own positions and held inputs, and the ended episodes' metrics.
        assert np.all(np.isfinite(env._engine.positions)) and np.all(np.isfinite(env._engine.held)), kwargs
        for m in info["episode_metrics"]:
            if m is not None:
                assert all(np.isfinite(v) for v in (m["control_effort"], m["centroid_drift"], m["time"])), m


@pytest.mark.parametrize("observation", ["raw", "invariant"])
def test_observations_stay_finite_as_positions_run_off_before_divergence(observation):
    """The widest accepted bound and a step that overshoots: positions grow by orders of magnitude per step."""
    env = FormationVecEnv(
        1,
        formation="double_tetrahedron",
        dt=2.0,
        divergence_bound=MAX_DIVERGENCE_BOUND,
        time_cost=0.0,
        divergence_penalty=1.0,
        observation=observation,
        init="perturbed",
        init_noise=0.5,
    )
    env.reset(seed=0)
    largest = 0.0
    for _ in range(200):
        obs, r, term, trunc, info = env.step(np.ones((1, env.n_agents), dtype=np.int8))
        assert (
            np.all(np.isfinite(obs))
            and np.all(np.isfinite(r))
            and np.all(np.isfinite(info.get("final_observation", 0.0)))
        )
        if term[0, 0]:
            break
        largest = max(largest, float(np.abs(env.positions).max()))
    assert term[0, 0] and largest > 1e2  # it did run off, and it did end as a divergence


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(trigger_cost=2e6), r"MAX_STEP_REWARD = 1e\+06 \(trigger_cost = 2e\+06"),
        (dict(dt=1e5, time_cost=1e305), r"exceeds MAX_STEP_REWARD.*time_cost \* dt \* mean\(d_k\^2\) = inf"),
        (dict(dt=1e300, time_cost=1e300), r"dt must be at most MAX_STEP_UNITS"),  # (the step is refused first)
        (dict(error_weight=1e5, divergence_bound=1e6, dt=1.0), r"error_weight \* divergence_bound \* dt = 1e\+11"),
        (dict(divergence_penalty=1e300), r"divergence_penalty = 1e\+300"),
        (dict(divergence_bound=1e13), r"divergence_bound must be at most 1e\+12, got 1e\+13|10000000000000\.0"),
        (dict(max_cycles=MAX_CYCLES + 1), r"max_cycles must be at most 1e\+09, got 1000000001"),
        (dict(max_cycles=10**400), r"max_cycles must be at most 1e\+09"),
        (dict(init_noise=2e6), r"init_noise must be at most 1e\+06, got 2000000.0"),
    ],
)
def test_out_of_range_values_are_refused_with_their_bound(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EnvConfig.from_kwargs(**kwargs)


def test_largest_accepted_values_are_finite_in_float32():
    assert math.isfinite(np.float32(MAX_STEP_REWARD * MAX_CYCLES))
    cfg = EnvConfig.from_kwargs(
        trigger_cost=MAX_STEP_REWARD / 2,
        divergence_penalty=MAX_STEP_REWARD / 2,
        time_cost=0.0,
        max_cycles=MAX_CYCLES,
        divergence_bound=MAX_DIVERGENCE_BOUND,
    )
    assert cfg.max_cycles == MAX_CYCLES


# ----------------------------------------------------------- 3. no lenient parsing

BAD = [
    # (kwargs, error, message excerpt naming the field and the value)
    (dict(dt="0.5"), TypeError, r"dt must be a number, got '0\.5' \(type str; strings are not parsed\)"),
    (dict(dt=True), TypeError, r"dt must be a number, got True \(type bool\)"),
    (dict(dt=np.True_), TypeError, r"dt must be a number, got .*True"),
    (dict(dt=float("nan")), ValueError, r"dt must be positive and finite, got nan"),
    (dict(dt=float("inf")), ValueError, r"dt must be positive and finite, got inf"),
    (dict(dt=[0.1]), TypeError, r"dt must be a number, got \[0\.1\]"),
    (dict(dt=1 + 0j), TypeError, r"dt must be a number, got \(1\+0j\)"),
    (dict(max_cycles=100.0), TypeError, r"max_cycles must be an integer, got 100\.0"),
    (dict(max_cycles="100"), TypeError, r"max_cycles must be an integer, got '100'"),
    (dict(max_cycles=True), TypeError, r"max_cycles must be an integer, got True"),
    (dict(max_cycles=0), ValueError, r"max_cycles must be positive and finite, got 0"),
    (dict(init_noise=-0.1), ValueError, r"init_noise must be non-negative and finite, got -0\.1"),
    (dict(init_noise="0.3"), TypeError, r"init_noise must be a number, got '0\.3'"),
    (dict(trigger_cost=False), TypeError, r"trigger_cost must be a number, got False"),
    (dict(time_cost="1"), TypeError, r"time_cost must be a number, got '1'"),
    (dict(error_weight=float("-inf")), ValueError, r"error_weight must be non-negative and finite, got -inf"),
    (dict(divergence_penalty=None), TypeError, r"divergence_penalty must be a number, got None"),
    (dict(convergence_tol=0.0), ValueError, r"convergence_tol must be positive and finite, got 0\.0"),
    (dict(divergence_bound="10"), TypeError, r"divergence_bound must be a number, got '10'"),
    (dict(local_frames="no"), TypeError, r"local_frames must be True or False, got 'no'"),
    (dict(local_frames=1), TypeError, r"local_frames must be True or False, got 1 \(type int\)"),
    (dict(terminate_on_convergence=0), TypeError, r"terminate_on_convergence must be True or False, got 0"),
    (dict(terminate_on_convergence="False"), TypeError, r"terminate_on_convergence must be True or False"),
    (dict(observation="Raw"), ValueError, r"unknown observation 'Raw'; expected one of .*did you mean 'raw'"),
    (dict(observation=["raw"]), ValueError, r"unknown observation \['raw'\]"),
    (dict(observation=np.array(["raw", "raw"])), ValueError, r"unknown observation array"),
    (dict(reward_mode="Team "), ValueError, r"unknown reward_mode 'Team '.*did you mean 'team'"),
    (dict(render_mode="rgb"), ValueError, r"unknown render_mode 'rgb'; expected one of \(None, 'human'"),
    (dict(render_mode=False), ValueError, r"unknown render_mode False"),
    (dict(render_mode="None"), ValueError, r"unknown render_mode 'None'"),
    (dict(init="perturbed "), ValueError, r"unknown init 'perturbed '.*did you mean 'perturbed'"),
    (dict(init="Formation"), ValueError, r"unknown init 'Formation'"),
    (dict(init=True), TypeError, r"init must be one of .*got True"),
    (dict(init=3), TypeError, r"init must be one of .*got 3"),
    (dict(init=[[0.0, 0.0, 0.0]]), ValueError, r"init must have shape \(5, 3\)"),
    (dict(formation=3), TypeError, r"formation must be a Formation, a library name or a JSON path, got 3 \(type int\)"),
    (dict(formation=None), TypeError, r"formation must be .* got None"),
    (dict(formation=["hexagon"]), TypeError, r"got \['hexagon'\] \(type list\)"),
    (dict(formation="Hexagon"), ValueError, r"unknown formation 'Hexagon'"),
    (dict(max_cycle=10), TypeError, r"unknown argument\(s\) 'max_cycle'.*did you mean 'max_cycles'\?"),
    (dict(noise=0.1), TypeError, r"unknown argument\(s\) 'noise'.*did you mean 'init_noise'\?"),
    (dict(seed=0), TypeError, r"unknown argument\(s\) 'seed'; known arguments: formation, dt"),
]


@pytest.mark.parametrize(
    "kwargs, error, match", BAD, ids=[f"{next(iter(k))}={k[next(iter(k))]!r}"[:40] for k, _, _ in BAD]
)
def test_bad_values_are_refused_naming_field_and_value(kwargs, error, match):
    with pytest.raises(error, match=match):
        EnvConfig.from_kwargs(**kwargs)
    with pytest.raises(error, match=match):  # the same through the public constructor
        parallel_env(**kwargs)


def test_direct_construction_and_replace_validate_too():
    import dataclasses

    with pytest.raises(TypeError, match="dt must be a number"):
        EnvConfig(dt="0.1")
    cfg = EnvConfig.from_kwargs(formation="hexagon")
    with pytest.raises(ValueError, match="unknown observation 'Raw'"):
        dataclasses.replace(cfg, observation="Raw")


def test_numpy_scalars_are_accepted_as_their_values():
    cfg = EnvConfig.from_kwargs(
        dt=np.float32(0.02), max_cycles=np.int64(50), local_frames=np.bool_(True), observation=np.str_("invariant")
    )
    assert type(cfg.dt) is float and type(cfg.max_cycles) is int and cfg.local_frames is True
    assert cfg.observation == "invariant"


def test_the_penalty_warning_points_at_the_callers_line():
    with pytest.warns(UserWarning, match="divergence_penalty=0.01 is less than the time cost") as rec:
        parallel_env(divergence_penalty=0.01)
    assert rec[0].filename == __file__


def test_settable_arguments_are_validated_after_construction_too():
    from formation_env import parallel_env
    from formation_env.sb3 import SB3FormationVecEnv

    env = parallel_env()
    with pytest.raises(ValueError, match="max_cycles must be at most"):
        env.max_cycles = 10**12
    with pytest.raises(TypeError, match="max_cycles"):
        env.max_cycles = "100"
    venv = SB3FormationVecEnv(2)
    with pytest.raises(ValueError, match="MAX_STEP_REWARD"):
        venv.set_attr("trigger_cost", 1e9)
    assert venv.get_attr("trigger_cost")[0] == 0.01  # refused, so unchanged
