"""Hardening, second round (issue 16): the simulators, the environment, formations and the adapters.

Each test is a hostile probe that found a defect; docs/hardening.md's last section lists them.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formation_env import make_formation, parallel_env, simulate
from formation_env.core import dynamics

PAPER = make_formation("double_tetrahedron")
#: Few examples: each builds an environment (or a simulation); the law is checked on the draws, not proven.
FEW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------ damping: one bound (items 1, 4, 12, 17)
@pytest.mark.parametrize(
    "kw",
    [
        dict(damping=1e200),
        dict(damping=1e300),
        dict(damping=1e6 * 1.5),
        dict(damping=0.0),
        dict(damping=-1.0),
        dict(damping=float("inf")),
    ],
)
def test_the_double_simulator_refuses_the_damping_the_env_refuses(kw):
    with pytest.raises(ValueError, match="damping must be"):
        simulate(PAPER, "distributed", 1.0, dynamics="double", **kw)
    with pytest.raises(ValueError, match="damping"):
        parallel_env(dynamics="double", **kw)


def test_a_huge_initial_velocity_is_diverged_not_ok():
    # v0 = 1e200: |G|^2 overflows, the event polynomial is NaN; it used to read as "no event" and "ok".
    r = simulate(PAPER, "distributed", 1.0, dynamics="double", v0=np.full((5, 3), 1e200))
    assert r.status == "diverged" and "event polynomials overflow" in r.message
    # Velocities that differ by 1e200: the errors' quartic overflows too (the periodic rule has no event
    # polynomial; it used to end in LinAlgError from the convergence test's roots).
    v0 = np.random.default_rng(0).normal(size=(5, 3)) * 1e200
    for trigger, params in (("distributed", {}), ("periodic", {"period": 0.01})):
        r = simulate(PAPER, trigger, 1.0, dynamics="double", v0=v0, **params)
        assert r.status == "diverged" and "polynomials overflow" in r.message
    # A common velocity of 1e200 under the periodic rule is a rigid translation coming to rest: finite, "ok".
    r = simulate(PAPER, "periodic", 1.0, dynamics="double", v0=np.full((5, 3), 1e200), period=0.01)
    assert r.status == "ok" and np.all(np.isfinite(r.final_positions))


@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_a_huge_divergence_bound_ends_as_diverged(dynamics):
    # divergence_bound = 1e300 let the double integrator's errors overflow before the bound: LinAlgError.
    r = simulate(PAPER, "periodic", 50.0, dynamics=dynamics, divergence_bound=1e300, period=1.0)
    assert r.status == "diverged"
    assert np.isfinite(r.end_time) and r.end_time < 50.0


@pytest.mark.parametrize("bound", [np.inf, np.nan, 0.0, -1.0])
def test_an_infinite_divergence_bound_is_refused(bound):
    for mode in ("single", "double"):
        with pytest.raises(ValueError, match="divergence_bound must be > 0, finite"):
            simulate(PAPER, "distributed", 1.0, dynamics=mode, divergence_bound=bound)


@pytest.mark.parametrize("mode, limit", [("absolute", 100.0), ("relative", 20.0)])
def test_the_sampled_stability_limit_is_refused_naming_damping_dt_and_the_limit(mode, limit):
    # Paper's scenario: k_v = 2 damping / s; lambda = 1 (absolute) or 5 (the Laplacian of K5 minus an edge).
    assert dynamics.max_sampled_damping(PAPER.time_unit, PAPER.graph, mode, 0.01) == pytest.approx(limit)
    with pytest.raises(ValueError, match=rf"damping=.*unstable at dt=0.01.*must be below {limit:g}"):
        parallel_env(dynamics="double", damping_mode=mode, damping=limit * 1.01)
    # Half the step doubles the limit.
    parallel_env(dynamics="double", damping_mode=mode, damping=limit * 1.01, dt=0.005)


def test_damping_past_the_limit_really_diverges_and_below_it_does_not():
    # The limit is where always-trigger turns unstable: the exact simulator's periodic rule at period dt is
    # the sampled env with every agent triggering every step (exactly), and it accepts any damping up to
    # MAX_DAMPING. Just below the limit it crawls to rest (heavily overdamped), just past it it diverges.
    for mode in ("absolute", "relative"):
        limit = dynamics.max_sampled_damping(PAPER.time_unit, PAPER.graph, mode, 0.01)
        below = simulate(
            PAPER, "periodic", 20.0, dynamics="double", damping_mode=mode, damping=0.95 * limit, period=0.01
        )
        past = simulate(
            PAPER, "periodic", 20.0, dynamics="double", damping_mode=mode, damping=1.05 * limit, period=0.01
        )
        assert below.status == "ok" and np.abs(below.final_velocities).max() < 0.1, (mode, below.message)
        assert past.status == "diverged", (mode, past.status)


@FEW
@given(damping=st.floats(1e-3, 1e12), mode=st.sampled_from(["absolute", "relative"]), dt=st.floats(1e-4, 0.1))
def test_every_damping_is_refused_or_steps_finite(damping, mode, dt):
    limit = dynamics.max_sampled_damping(PAPER.time_unit, PAPER.graph, mode, dt)
    try:
        env = parallel_env(dynamics="double", damping=damping, damping_mode=mode, dt=dt, max_cycles=50, time_cost=0.0)
    except ValueError as exc:
        assert damping >= limit or damping > dynamics.MAX_DAMPING, exc
        assert "damping" in str(exc)
        return
    assert damping < limit
    obs, _ = env.reset(seed=0)
    for _ in range(50):
        obs, rew, *_ = env.step({a: 1 for a in env.agents})
        assert all(np.all(np.isfinite(o)) for o in obs.values()) and all(np.isfinite(list(rew.values())))
        if not env.agents:
            break


def test_the_relative_damping_eigenvalue_is_the_laplacians():
    assert dynamics.damping_eigenvalue(PAPER.graph, "absolute") == 1.0
    assert dynamics.damping_eigenvalue(PAPER.graph, "relative") == pytest.approx(5.0)  # K5 minus an edge: 0, 3, 5, 5, 5


def test_the_double_sweep_refuses_a_bad_damping_and_repeated_values():
    from experiments.double_integrator import SweepArgs

    with pytest.raises(ValueError, match="damping must be at most"):
        SweepArgs(dampings=(1e200,))
    for name, values in (("modes", ("absolute", "absolute")), ("dampings", (1.0, 1.0)), ("gammas", (0.5, 0.5))):
        with pytest.raises(ValueError, match=f"{name} lists .* more than once"):
            SweepArgs(**{name: values})


def test_double_cli_mistakes_are_one_line_and_modes_choose_the_figures(tmp_path, capsys):
    from formation_cli import main

    for argv in (["--dampings", "1e200"], ["--modes", "absolute", "absolute"]):
        assert main(["double", "--out", str(tmp_path / "x"), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error:" in err[0] and "Traceback" not in err[0]
    from experiments.double_integrator import figure_runs

    assert set(figure_runs(0.5, modes=("absolute",))) == {"absolute"}
    both = figure_runs(0.5)
    only = figure_runs(0.5, modes=("relative",))
    np.testing.assert_array_equal(only["relative"].times, both["relative"].times)  # the same run either way


# ------------------------------------------------------------ formations: copies, messages (items 7, 21)
def _copies(f):
    import copy
    import pickle

    return {"pickle": pickle.loads(pickle.dumps(f)), "deepcopy": copy.deepcopy(f), "copy": copy.copy(f)}


def test_formation_copies_stay_read_only_and_work_like_the_original():
    for how, g in _copies(PAPER).items():
        for name in ("distances", "edges", "target_positions", "initial_positions", "realization"):
            with pytest.raises(ValueError, match="read-only"):
                getattr(g, name)[0] = 1.9
        for name in ("incidence", "mask", "neighbours", "edge_slots"):
            assert not getattr(g.graph, name).flags.writeable, (how, name)
        a, b = simulate(PAPER, "distributed", 2.0), simulate(g, "distributed", 2.0)
        np.testing.assert_array_equal(a.times, b.times)
        env_a, env_b = parallel_env(formation=PAPER), parallel_env(formation=g)
        oa, _ = env_a.reset(seed=3)
        ob, _ = env_b.reset(seed=3)
        np.testing.assert_array_equal(oa["agent_0"], ob["agent_0"])


def test_huge_edge_indices_are_named_as_given():
    from formation_env import Formation

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no cast warning on the way
        with pytest.raises(ValueError, match=r"edge 0 = \(0.0, 1e\+20\) holds an agent index beyond"):
            Formation(2, [(0, 1e20), (1, 2), (0, 2)], [1.0, 1.0, 1.0])
        with pytest.raises(ValueError, match=r"edge 1 = \(1, 18446744073709551615\)"):
            Formation(2, np.array([[0, 1], [1, 2**64 - 1], [0, 2]], dtype=np.uint64), [1.0, 1.0, 1.0])


@pytest.mark.parametrize("s, shown", [(1e200, "1e+200"), (1e-200, "1e-200"), (1e160, "1e+160")])
def test_finite_positions_too_large_or_small_name_their_real_distance(s, shown):
    from formation_env import Formation

    tri = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=rf"must lie in \[1e-152, 1e\+152\].*got d\[0\] = {re.escape(shown)}"):
            Formation.from_positions(tri * s, [(0, 1), (1, 2), (0, 2)])
        with pytest.raises(ValueError, match=rf"got d\[0\] = {re.escape(shown)}"):
            Formation(2, [(0, 1), (1, 2), (0, 2)], [s, s, s])


# ------------------------------------------------------------ the environment's scale range (item 2)
def _scaled(s):
    from formation_env import Formation

    return Formation(
        3,
        PAPER.edges,
        PAPER.distances * s,
        PAPER.target_positions * s,
        PAPER.initial_positions * s,
        name=f"paper x {s:g}",
    )


def _decisions(s, dynamics, steps=100):
    """The paper's distributed rule on raw rows, and the invariant features, of the paper's start scaled by s
    (time by 1/s^2, or 1/s for the double integrator): ``(actions, features)``."""
    from baselines.policies import DistributedEventTrigger

    dt = 0.01 / s**2 if dynamics == "single" else 0.01 / s
    kw = dict(formation=_scaled(s), dt=dt, dynamics=dynamics, time_cost=0.0)
    raw, inv = parallel_env(**kw), parallel_env(observation="invariant", **kw)
    rule = DistributedEventTrigger().bind(raw)
    o, _ = raw.reset(seed=0)
    oi, _ = inv.reset(seed=0)
    actions, features = [], []
    for _ in range(steps):
        a = rule.act(np.stack([o[k] for k in raw.possible_agents]))
        actions.append(a)
        features.append(np.stack([oi[k] for k in inv.possible_agents]))
        act = {k: int(v) for k, v in zip(raw.possible_agents, a)}
        o, *_ = raw.step(act)
        oi, *_ = inv.step(act)
    return np.array(actions), np.array(features)


@pytest.mark.numerics  # (equal decisions at both ends of the range, compared within the run: rerun under other kernels)
@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_the_scale_range_is_faithful_at_both_ends_and_refused_past_them(dynamics):
    from formation_env.config import MAX_SCALE, MIN_SCALE

    unit_actions, unit_features = _decisions(1.0, dynamics)
    for s in (MIN_SCALE, MAX_SCALE):
        actions, features = _decisions(s / PAPER.scale, dynamics)  # (paper's d = 2: its scale is 2 s)
        np.testing.assert_array_equal(actions, unit_actions)
        np.testing.assert_allclose(features, unit_features, atol=1e-4)
    for s in (MIN_SCALE / 10, MAX_SCALE * 10):
        with pytest.raises(ValueError, match=r"desired distance d\[0\] = .* outside the environment's range"):
            parallel_env(formation=_scaled(s / PAPER.scale), dynamics=dynamics)


# ------------------------------------------------------------ read-only arguments, frozen config (item 6)
def _views():
    from formation_env import FormationGymEnv
    from formation_env.vector import FormationVecEnv

    return [parallel_env(), FormationVecEnv(2), FormationGymEnv()]


@pytest.mark.parametrize(
    "name, value",
    [
        ("trigger_cost", 0.5),
        ("sensing_noise", 0.1),
        ("event_dropout", 0.5),
        ("dt", 0.02),
        ("dynamics", "double"),
        ("observation", "invariant"),
        ("local_frames", True),
        ("formation", "hexagon"),
    ],
)
def test_assigning_an_argument_is_refused_saying_how_to_change_it(name, value):
    for env in _views():
        before = getattr(env.config, name)
        with pytest.raises(AttributeError, match=rf"cannot assign env\.{name}: .*read-only after construction"):
            setattr(env, name, value)
        with pytest.raises(AttributeError, match=rf"cannot assign config\.{name}"):
            setattr(env.config, name, value)
        assert getattr(env.config, name) is before and (name == "formation" or name not in vars(env))


def test_config_is_frozen_where_it_used_to_break_the_env():
    env = parallel_env(event_dropout=0.2)
    for name, value in (("dt", np.nan), ("event_dropout", 0.5), ("event_dropout", 0.0)):
        with pytest.raises(AttributeError, match="build a new environment"):
            setattr(env.config, name, value)
    env.reset(seed=0)
    _, rewards, *_ = env.step({a: 1 for a in env.agents})
    assert np.all(np.isfinite(list(rewards.values())))


def test_settable_arguments_change_through_set_argument_validated_in_every_view():
    from formation_env.sb3 import SB3FormationVecEnv

    for env in _views():
        env.set_argument("trigger_cost", 0.5)
        assert env.config.trigger_cost == 0.5 and env._engine.config is env.config
        with pytest.raises(ValueError, match="MAX_STEP_REWARD"):
            env.set_argument("trigger_cost", 1e9)
        assert env.config.trigger_cost == 0.5  # refused: unchanged
        with pytest.raises(AttributeError, match="build a new environment with dt=0.02"):
            env.set_argument("dt", 0.02)
        env.max_cycles = 7  # documented as assignable (PettingZoo's API test does it)
        assert env.config.max_cycles == 7
    env = parallel_env(trigger_cost=0.0, time_cost=0.0, max_cycles=3)
    env.reset(seed=0)
    env.set_argument("trigger_cost", 0.5)  # takes effect at the next step
    _, rewards, *_ = env.step({a: 1 for a in env.agents})
    assert rewards["agent_0"] == 0.0  # (a trigger at t = 0 is no event)
    env.step({a: 0 for a in env.agents})
    _, rewards, *_ = env.step({a: 1 for a in env.agents})
    assert rewards["agent_0"] < -0.4
    venv = SB3FormationVecEnv(2)
    venv.set_attr("time_cost", 0.5)
    assert venv.get_attr("time_cost") == [0.5] * venv.num_envs and venv.venv._engine.config.time_cost == 0.5


def test_wrappers_still_work_with_read_only_arguments():
    import gymnasium
    from pettingzoo.test import parallel_api_test

    parallel_api_test(parallel_env(max_cycles=20), num_cycles=20)
    env = gymnasium.make("formation_env/Formation-v0", max_cycles=5)
    env.reset(seed=0)
    for _ in range(5):
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
    assert truncated and env.unwrapped.config.max_cycles == 5


# ------------------------------------------------------------ the gym view's seed (item 16)
@pytest.mark.parametrize("seed, error", [(-1, ValueError), (1.5, TypeError), ("3", TypeError), (True, TypeError)])
def test_the_gym_view_refuses_a_bad_seed_with_value_or_type_error(seed, error):
    from formation_env import FormationGymEnv

    env = FormationGymEnv()
    with pytest.raises(error, match=r"seed must be None or a non-negative integer"):
        env.reset(seed=seed)
    env.reset(seed=3)  # a good seed still works, and replays
    a = env.reset(seed=3)[0]
    np.testing.assert_array_equal(a, env.reset(seed=3)[0])


# ------------------------------------------------------------ layouts compared by meaning (item 3)
def test_sb3_concat_refuses_raw_rows_of_equal_width_but_different_meaning():
    from formation_env.sb3 import SB3ConcatVecEnv, SB3FormationVecEnv

    hexagon, paper = SB3FormationVecEnv(1, formation="hexagon"), SB3FormationVecEnv(1)
    assert hexagon.observation_space == paper.observation_space  # both 29 wide: the old check passed
    with pytest.raises(ValueError, match=r"by meaning, not only by width: .*raw rows of 2-D and 3-D"):
        SB3ConcatVecEnv([hexagon, paper])
    invariant = [SB3FormationVecEnv(1, formation=f, observation="invariant") for f in ("hexagon", "double_tetrahedron")]
    assert SB3ConcatVecEnv(invariant).num_envs == 6 + 5
    same = [SB3FormationVecEnv(1, formation="triangle"), SB3FormationVecEnv(1, formation="triangle")]
    assert SB3ConcatVecEnv(same).num_envs == 6


def test_layouts_of_one_width_differ_by_their_column_names():
    from formation_env.observation import check_same_observations, observation_meaning

    hexagon, paper = parallel_env(formation="hexagon"), parallel_env()
    assert hexagon.layout.size == paper.layout.size == len(paper.layout.columns())
    assert paper.layout.columns()[:4] == ("offsets[0].x", "offsets[0].y", "offsets[0].z", "offsets[1].x")
    assert observation_meaning(hexagon) != observation_meaning(paper)
    with pytest.raises(ValueError, match="parts 0 \\(hexagon\\) and 1 \\(double_tetrahedron\\)"):
        check_same_observations([hexagon, paper])
    with pytest.raises(ValueError, match="dynamics='single' and 'double'"):
        check_same_observations(
            [parallel_env(formation="hexagon"), parallel_env(formation="hexagon", dynamics="double")]
        )


def test_the_rllib_slot_env_refuses_parts_of_different_meaning():
    from formation_env.rllib import make_slot_vector_env  # (the slot env needs gymnasium only, not Ray)

    with pytest.raises(ValueError, match="by meaning, not only by width"):
        make_slot_vector_env({"parts": [{"formation": "hexagon"}, {"formation": "double_tetrahedron"}]}, num_envs=11)
    both = [{"formation": f, "observation": "invariant"} for f in ("hexagon", "double_tetrahedron")]
    assert make_slot_vector_env({"parts": both}, num_envs=11).num_envs == 11


# ------------------------------------------------------------ huge steps and input bounds (item 18)
def test_a_step_of_more_than_a_million_time_units_is_refused():
    for mode, unit in (("single", 0.25), ("double", 0.5)):  # the paper's time units, 1/4 s and 1/2 s
        with pytest.raises(ValueError, match=r"dt must be at most MAX_STEP_UNITS = 1e\+06 time units"):
            parallel_env(dt=1e300, time_cost=0.0, dynamics=mode)
        parallel_env(dt=0.99e6 * unit, time_cost=0.0, dynamics=mode)
        with pytest.raises(ValueError, match="MAX_STEP_UNITS"):
            parallel_env(dt=1.01e6 * unit, time_cost=0.0, dynamics=mode)


@FEW
@given(
    log_dt=st.floats(-4, 6),
    dynamics=st.sampled_from(["single", "double"]),
    input_bound=st.sampled_from([None, 1e-3, 1.0, 1e308]),
    bound=st.sampled_from([10.0, 1e12]),
    seed=st.integers(0, 2**16),
)
def test_any_accepted_step_and_input_bound_give_finite_metrics_without_warnings(
    log_dt, dynamics, input_bound, bound, seed
):
    unit = 0.25 if dynamics == "single" else 0.5
    kw = dict(
        dt=10.0**log_dt * unit * 0.99,
        dynamics=dynamics,
        input_bound=input_bound,
        divergence_bound=bound,
        time_cost=0.0,
        init="perturbed",
        max_cycles=20,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # (the divergence-penalty advice)
        env = parallel_env(**kw)
    rng = np.random.default_rng(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        env.reset(seed=seed)
        while env.agents:
            _, rewards, *_ = env.step({a: int(rng.integers(2)) for a in env.agents})
            assert np.all(np.isfinite(list(rewards.values())))
        m = env.metrics()
    assert all(np.isfinite(m[k]) for k in ("control_effort", "final_error_norm", "centroid_drift")), m


def test_an_input_bound_of_1e308_warns_nothing_as_the_inputs_shrink():
    # bound / |u| overflowed (a RuntimeWarning every step) once |u| < 1e308 / float64 max, near convergence.
    env = parallel_env(input_bound=1e308, max_cycles=300)
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        while env.agents:
            env.step({a: 1 for a in env.agents})
    m = env.metrics()
    assert m["converged_at_end"] and np.isfinite(m["control_effort"])
