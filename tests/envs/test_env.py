"""Environment semantics: arguments, errors, determinism, invariance, rewards."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_env
from formation_env import Formation, make_formation, parallel_env
from formation_env.core import local_gradients, random_rotations
from formation_env.parallel import (
    EPISODE_PREFIX,
    episode_entries,
    episode_metric_names,
    episode_metrics_from_infos,
    per_agent_metric_names,
)


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(dt=0), ValueError, "dt must be positive and finite, got 0"),
        (dict(dt=-0.1), ValueError, "dt must be positive"),
        (dict(dt="fast"), TypeError, "dt must be a number, got 'fast'"),
        (dict(max_cycles=0), ValueError, "max_cycles must be positive and finite, got 0"),
        (dict(max_cycles=2.5), TypeError, "max_cycles must be an integer, got 2.5"),
        (dict(trigger_cost=-1), ValueError, "trigger_cost must be non-negative and finite, got -1"),
        (dict(convergence_tol=0), ValueError, "convergence_tol must be positive"),
        (dict(convergence_tol=-1e-3), ValueError, "convergence_tol must be positive"),
        (dict(divergence_bound=1e-4), ValueError, r"divergence_bound \(0.0001\) must exceed convergence_tol"),
        (dict(reward_mode="selfish"), ValueError, "unknown reward_mode 'selfish'; expected one of"),
        (dict(render_mode="ascii"), ValueError, "unknown render_mode 'ascii'"),
        (dict(init="random"), ValueError, "unknown init 'random'"),
        (dict(init=np.zeros((4, 3))), ValueError, r"init must have shape \(5, 3\)"),
        (dict(init=np.full((5, 3), np.nan)), ValueError, "init must be finite, got nan"),
        (dict(init=np.zeros((5, 3))), ValueError, "neighbours 0 and 1 coincide"),
        (dict(init=make_formation("double_tetrahedron").initial_positions * 10), ValueError, "already diverged"),
        (dict(formation="hexagon", init="paper"), ValueError, "needs the formation's initial_positions"),
        (dict(formation="cube"), ValueError, "unknown formation 'cube'"),
        (dict(formation=3), TypeError, "formation must be a Formation"),
        (dict(local_frames="yes"), TypeError, "local_frames must be True or False"),
        (dict(max_cycle=10), TypeError, r"unknown argument\(s\) 'max_cycle'; known arguments: formation, dt"),
    ],
)
def test_bad_arguments_raise_at_construction(kwargs, error, match):
    with pytest.raises(error, match=match):
        parallel_env(**kwargs)


@pytest.mark.parametrize(
    "actions,error,match",
    [
        ({"agent_0": 2}, ValueError, r"action for 'agent_0' must be 0 \(hold\) or 1 \(trigger\), got 2"),
        ({"agent_0": 0.5}, TypeError, "must be the integer 0"),
        ({"agent_0": "1"}, TypeError, "must be the integer 0"),
        ({"agent_9": 1}, ValueError, r"unknown or finished agents \['agent_9'\]"),
        ("trigger", TypeError, "actions must be a dict"),
    ],
)
def test_bad_actions_raise(actions, error, match):
    env = parallel_env()
    env.reset(seed=0)
    full = dict.fromkeys(env.agents, 0)
    if isinstance(actions, dict):
        full.update(actions)
    else:
        full = actions
    with pytest.raises(error, match=match):
        env.step(full)


def test_missing_agent_and_step_after_end_raise():
    env = parallel_env(max_cycles=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"missing actions for agents \['agent_4'\]"):
        env.step({a: 0 for a in env.agents[:-1]})
    env.step(dict.fromkeys(env.agents, 0))
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({})


def _rollout(env, seed, steps, rng_seed=0, p=0.3):
    rng = np.random.default_rng(rng_seed)
    obs, _ = env.reset(seed=seed)
    trace = [np.stack(list(obs.values()))]
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
            trace.append(np.stack(list(obs.values())))
        actions = {a: int(rng.random() < p) for a in env.agents}
        obs, rew, term, trunc, _ = env.step(actions)
        trace += [np.stack(list(obs.values())), np.array(list(rew.values())), np.array(list(term.values()))]
    return trace


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(formation="hexagon", init="perturbed", local_frames=True),
        dict(formation="double_tetrahedron", init="perturbed", max_cycles=120),
    ],
)
def test_determinism_over_hundreds_of_steps_and_resets(kwargs):
    a = _rollout(parallel_env(**kwargs), seed=7, steps=600)
    b = _rollout(parallel_env(**kwargs), seed=7, steps=600)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    c = _rollout(parallel_env(**kwargs), seed=8, steps=50)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_reset_performs_the_t0_event_and_first_trigger_is_free():
    env = parallel_env(trigger_cost=1.0, time_cost=0.0)
    obs, infos = env.reset(seed=0)
    f = env.formation
    g = local_gradients(f.initial_positions, f.graph, f.distances)
    for i, a in enumerate(env.agents):
        parts = env.layout.split(obs[a])
        np.testing.assert_allclose(parts["held_input"], -g[i], rtol=1e-6)
        assert infos[a]["events"] == 1
    _, rew, *_ = env.step(dict.fromkeys(env.agents, 1))
    assert all(r == 0.0 for r in rew.values())  # the t = 0 event already happened
    _, rew, _, _, infos = env.step(dict.fromkeys(env.agents, 1))
    assert all(r == -1.0 for r in rew.values()) and infos["agent_0"]["events"] == 2


def test_observation_gives_gradient_and_staleness():
    env = parallel_env(local_frames=True)
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        obs, *_ = env.step(dict.fromkeys(env.agents, 0))
    p = env.positions
    f = env.formation
    g_world = local_gradients(p, f.graph, f.distances)
    frames = env._engine.frames[0]
    for i, a in enumerate(env.agents):
        np.testing.assert_allclose(env.layout.gradient(obs[a]), frames[i] @ g_world[i], rtol=1e-4, atol=1e-5)
        delta = env.layout.staleness(obs[a])
        held = env.layout.split(obs[a])["held_input"]
        np.testing.assert_allclose(delta, -held - env.layout.gradient(obs[a]), rtol=1e-6)
    assert env.layout.split(obs["agent_0"])["time"] == pytest.approx(5 * env.config.dt)


@pytest.mark.numerics
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift=st.floats(-100, 100), formation=st.sampled_from(["hexagon", "octahedron"]))
def test_observations_invariant_to_global_rotation_and_translation(seed, shift, formation):
    """Rotating and translating the world (agents' frames moving with it) changes no observation."""
    f = make_formation(formation)
    rng = np.random.default_rng(seed)
    p0 = f.target_positions + 0.2 * rng.standard_normal((f.n, f.dim))
    rot = random_rotations(rng, (), f.dim)
    p1 = p0 @ rot.T + shift

    def observations(p, world_rot):
        env = parallel_env(formation=f, init=p, local_frames=True)
        env.reset(seed=seed)
        eng = env._engine
        eng.frames[0] = eng.frames[0] @ world_rot.T  # the agents' frames turn with the world
        out = []
        for k in range(4):
            obs, *_ = env.step({a: int((k + i) % 2) for i, a in enumerate(env.agents)})
            out.append(np.stack(list(obs.values())))
        return np.stack(out)

    base = observations(p0, np.eye(f.dim))
    moved = observations(p1, rot)
    np.testing.assert_allclose(moved, base, rtol=1e-4, atol=1e-4 * f.scale)


@pytest.mark.parametrize("max_cycles", [50, 5000])
def test_divergence_terminates_with_a_bounded_horizon_independent_penalty(max_cycles):
    f = make_formation("hexagon")
    kwargs = dict(
        formation=f,
        init="perturbed",
        init_noise=0.05,
        dt=0.2,
        max_cycles=max_cycles,
        divergence_bound=2.0,
        trigger_cost=0.01,
        time_cost=1.0,
        divergence_penalty=5.0,
    )
    unit = float(np.mean(f.distances**2))
    # both horizons (10 s, 1000 s) exceed the penalty's break-even, 5 / (1.0 * 1.78) = 2.8 s: construction says so
    with pytest.warns(UserWarning, match="diverging can then return more than never converging"):
        env = parallel_env(**kwargs)
    env.reset(seed=0)
    ret, steps, term, last = 0.0, 0, False, 0.0
    while env.agents:
        _, rew, terms, _, infos = env.step(dict.fromkeys(env.agents, 1))
        ret += rew["agent_0"]
        last = rew["agent_0"]
        steps += 1
        term = terms["agent_0"]
    assert term and steps < 50 and infos["agent_0"]["max_normalized_error"] > 2.0
    # the last step: one step of time, everyone's trigger, and the lump penalty; nothing depends on max_cycles
    assert last == pytest.approx(-(0.2 * unit + 0.01 + 5.0), rel=1e-12)
    assert ret == pytest.approx(-(steps * 0.2 * unit + (steps - 1) * 0.01 + 5.0), rel=1e-12)
    assert np.all(np.isfinite(np.stack(list(env._observations().values()))))


def test_reward_charges_events_and_time_outside_tolerance_only():
    """The default reward's return is -(trigger_cost * events/n + time_cost * dimensionless time outside tolerance)."""
    env = parallel_env(init="perturbed", max_cycles=400, trigger_cost=0.01, time_cost=0.25)
    _, infos = env.reset(seed=4)
    ret, k, unconverged_steps = 0.0, 0, 0
    while env.agents:
        unconverged_steps += not infos["agent_0"]["converged"]  # (at the step's start)
        _, rew, _, _, infos = env.step({a: int((k + i) % 3 == 0) for i, a in enumerate(env.agents)})
        ret += rew["agent_0"]
        k += 1
    m = env.last_episode_metrics
    assert m["convergence_time"] is not None and 0 < unconverged_steps < 400
    extra_events = sum(m["events_per_agent"]) - env.formation.n  # the t = 0 events are free
    time_unit = np.mean(env.formation.distances**2)  # 4 for the double tetrahedron (d = 2)
    assert time_unit == pytest.approx(4.0)
    assert ret == pytest.approx(
        -(0.01 * extra_events / env.formation.n + 0.25 * unconverged_steps * 0.01 * time_unit), rel=1e-9
    )


def test_return_at_termination_on_convergence_is_the_evaluation_metrics():
    env = parallel_env(init="perturbed", terminate_on_convergence=True, trigger_cost=0.01, time_cost=0.25)
    env.reset(seed=11)
    ret, k = 0.0, 0
    while env.agents:
        _, rew, _, _, _ = env.step({a: int((k + i) % 4 == 0) for i, a in enumerate(env.agents)})
        ret += rew["agent_0"]
        k += 1
    m = env.last_episode_metrics
    expected = -(0.01 * (np.mean(m["events_to_convergence"]) - 1) + 0.25 * 4.0 * m["convergence_time"])
    assert ret == pytest.approx(expected, rel=1e-9)


def test_terminate_on_convergence_and_metrics():
    env = parallel_env(terminate_on_convergence=True, max_cycles=1000)
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, terms, truncs, infos = env.step(dict.fromkeys(env.agents, 1))
        steps += 1
    assert terms["agent_0"] and not truncs["agent_0"]
    m = episode_metrics_from_infos(infos)  # (the infos' flat entries hold the same dict)
    assert m == env.last_episode_metrics
    assert infos["agent_0"]["converged"] and m["convergence_time"] == pytest.approx(steps * 0.01)
    assert m["events_to_convergence"] == m["events_per_agent"] == [steps] * 5
    assert m["centroid_drift"] < 1e-12  # everyone fires together: the centroid is fixed
    assert m["min_inter_event_time"] == pytest.approx(0.01)


def test_local_reward_differs_per_agent_and_team_reward_is_shared():
    for weight in (0.0, 1.0):  # per-agent events alone, and with the per-agent error term
        team = parallel_env(formation="pentagon", init="perturbed", error_weight=weight)
        local = parallel_env(formation="pentagon", init="perturbed", reward_mode="local", error_weight=weight)
        team.reset(seed=1)
        local.reset(seed=1)
        actions = {f"agent_{i}": i % 2 for i in range(5)}
        for _ in range(2):  # (the first step's triggers are free: everyone fired at t = 0)
            _, rt, *_ = team.step(actions)
            _, rl, *_ = local.step(actions)
        assert len(set(rt.values())) == 1
        assert len(set(rl.values())) > 1


def test_reward_error_term_is_scale_free():
    small = make_formation("hexagon")
    big = Formation.from_positions(small.target_positions * 10, small.edges)
    rng = np.random.default_rng(0)
    p = small.target_positions + 0.1 * rng.standard_normal(small.target_positions.shape)
    r = []
    for f, init in [(small, p), (big, p * 10)]:
        env = parallel_env(formation=f, init=init, dt=1e-7, trigger_cost=0.0, time_cost=0.0, error_weight=1.0)
        env.reset(seed=0)
        _, rew, *_ = env.step(dict.fromkeys(env.agents, 0))
        r.append(rew["agent_0"])
    assert r[0] < 0 and r[1] == pytest.approx(r[0], rel=1e-3)


def test_rgb_array_frame_shape():
    env = parallel_env(formation="triangle", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 1))
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # something was drawn


def test_split_observation_helper():
    env = parallel_env(formation="square")
    obs, _ = env.reset(seed=0)
    parts = formation_env.split_observation(obs["agent_1"], "square")
    assert parts["offsets"].shape == (3, 2) and parts["mask"].sum() == 2  # agent 1 has two neighbours
    with pytest.raises(ValueError, match="expected 19"):
        env.layout.split(np.zeros(3))


# ------------------------------------------------- infos: numbers only, the metrics as "episode/<name>"
INFO_KW = dict(formation="square", init="perturbed", init_noise=0.5, max_cycles=25, dt=0.05)


def _is_number(v) -> bool:
    return isinstance(v, (bool, int, float, np.integer, np.floating))


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    p=st.floats(0.0, 1.0),
    extra=st.sampled_from([{}, {"event_dropout": 0.3}, {"shield_margin": 0.14}, {"terminate_on_convergence": True}]),
)
def test_infos_hold_numbers_with_the_same_keys_and_the_metrics_at_the_end(seed, p, extra):
    """Every info of every step (reset included) holds only numbers under one key set (what TorchRL's
    PettingZooWrapper stacks); the "episode/<name>" entries are 0 until the last step, then the ended
    episode's metrics, which episode_metrics_from_infos turns back into exactly last_episode_metrics."""
    kw = {**INFO_KW, "convergence_tol": 0.05, **extra}
    env = parallel_env(**kw)
    rng = np.random.default_rng(seed)
    _, infos = env.reset(seed=seed)
    keys = set(infos["agent_0"])
    names = episode_metric_names(env.config)
    assert {k for k in keys if k.startswith(EPISODE_PREFIX)} == {EPISODE_PREFIX + m for m in names}
    while True:
        for info in infos.values():
            assert set(info) == keys and all(_is_number(v) for v in info.values())
        if not env.agents:
            break
        assert all(infos[a][EPISODE_PREFIX + m] == 0 for a in env.possible_agents for m in names)
        _, _, _, _, infos = env.step({a: int(rng.random() < p) for a in env.agents})
    m = env.last_episode_metrics
    assert list(m) == list(names)  # (the engine's metrics, in its order: episode_metric_names knows them all)
    assert episode_metrics_from_infos(infos) == m
    per_agent = per_agent_metric_names(env.config)
    for i, a in enumerate(env.possible_agents):
        for name in per_agent:
            v = infos[a][EPISODE_PREFIX + name]
            assert v == (math.inf if m[name] is None else m[name][i])


def test_last_episode_metrics_outlives_the_reset_and_is_a_copy():
    env = parallel_env(**INFO_KW)
    env.reset(seed=0)
    assert env.last_episode_metrics is None
    while env.agents:
        env.step(dict.fromkeys(env.agents, 1))
    m = env.last_episode_metrics
    assert m == env.metrics() and m["steps"] == 25
    kept = env.metrics()
    m["events_per_agent"].append(99)  # (the caller's copy: the env's stays as it was)
    m["return"] = 1.0
    env.reset()
    assert env.last_episode_metrics == kept and env.metrics()["steps"] == 0


def test_episode_metrics_from_infos_refuses_infos_of_a_running_episode():
    env = parallel_env(**INFO_KW)
    _, infos = env.reset(seed=0)
    with pytest.raises(ValueError, match="no ended episode"):
        episode_metrics_from_infos(infos)
    with pytest.raises(ValueError, match="at least one agent"):
        episode_metrics_from_infos({})


def _full_metrics(**changes) -> dict:
    """A whole metrics dict of a 2-agent episode (every name ``metrics()`` always gives), with ``changes``."""
    m = {
        "events_per_agent": [3, 1],
        "events_to_convergence": None,
        "convergence_time": None,
        "min_inter_event_time": 0.02,
        "final_error_norm": 0.5,
        "centroid_drift": 0.0,
        "control_effort": 1.5,
        "time": 0.35,
        "steps": 7,
        "converged_at_end": False,
        "diverged": True,
    }
    return {**m, **changes}


def test_episode_entries_round_trip_none_and_flags():
    m = _full_metrics()
    entries = episode_entries(m, 2)
    assert entries[1]["episode/events_per_agent"] == 1.0 and entries[0]["episode/events_to_convergence"] == math.inf
    assert entries[0]["episode/diverged"] == 1.0 and entries[0]["episode/convergence_time"] == math.inf
    back = episode_metrics_from_infos(entries)
    assert back == m and type(back["steps"]) is int and type(back["diverged"]) is bool


def test_a_nan_metric_is_inf_in_the_infos():
    """No NaN reaches an info (equal runs give equal infos): a NaN metric, which only an episode whose positions
    overflowed could give, is +inf there."""
    entries = episode_entries(_full_metrics(final_error_norm=math.nan, centroid_drift=math.nan), 2)
    assert all(e["episode/final_error_norm"] == e["episode/centroid_drift"] == math.inf for e in entries)
    assert not any(math.isnan(v) for e in entries for v in e.values())


def _ended_infos() -> tuple[dict, dict]:
    """The last infos and last_episode_metrics of a triangle episode in which agent 0 fires at every step and
    the others every third."""
    env = parallel_env(formation="triangle", max_cycles=30)
    env.reset(seed=0)
    k = 0
    while env.agents:
        _, _, _, _, infos = env.step({a: int(i == 0 or k % 3 == 0) for i, a in enumerate(env.agents)})
        k += 1
    return infos, env.last_episode_metrics


def test_episode_metrics_from_infos_orders_a_dict_by_the_agent_index():
    infos, m = _ended_infos()
    assert m["events_per_agent"][0] > m["events_per_agent"][1]  # (agent 0 is told apart)
    assert episode_metrics_from_infos(dict(reversed(infos.items()))) == m
    assert episode_metrics_from_infos(dict(sorted(infos.items(), key=lambda kv: kv[0][::-1]))) == m
    # agent_10 after agent_9, not after agent_1 (string order)
    rows = episode_entries(_full_metrics(events_per_agent=list(range(12)), time=1.0), 12)
    shuffled = {f"agent_{i}": rows[i] for i in sorted(range(12), key=str)}
    assert episode_metrics_from_infos(shuffled)["events_per_agent"] == list(range(12))


@pytest.mark.parametrize(
    "make,error,match",
    [
        (lambda infos: {**infos, "agent_x": infos["agent_0"]}, ValueError, r"agent_<i>, got 'agent_x'"),
        (lambda infos: {"a0": infos["agent_0"]}, ValueError, r"agent_<i>, got 'a0'"),
        (
            lambda infos: {k: v for k, v in infos.items() if k != "agent_1"},
            ValueError,
            r"every agent, agent_0 \.\. agent_1, got the indices \[0, 2\]",
        ),
        (lambda infos: infos["agent_0"], TypeError, r"one agent's info\?"),
        (lambda infos: None, TypeError, r"dict .* or a sequence .*, got NoneType"),
        (lambda infos: 5, TypeError, r"got int"),
        (lambda infos: "abc", TypeError, r"got str"),
        (lambda infos: [infos["agent_0"], 3], TypeError, r"infos\[1\] .* dict, got int"),
        (lambda infos: [{"episode/steps": 3}], ValueError, r"miss .*events_per_agent"),
        (lambda infos: [{}], ValueError, r"no 'episode/' entries"),
        (lambda infos: [{**infos["agent_0"], "episode/colour": 1.0}], ValueError, r"unknown .*'colour'"),
        (
            lambda infos: [infos["agent_0"], {k: v for k, v in infos["agent_1"].items() if k != "episode/time"}],
            ValueError,
            r"infos\[1\].*episode/ entries.*infos\[0\].*'time'",
        ),
        (
            lambda infos: [{**infos["agent_0"], "episode/time": "soon"}],
            TypeError,
            r"infos\[0\]\['episode/time'\] must be a number, got 'soon'",
        ),
    ],
)
def test_episode_metrics_from_infos_refuses_bad_infos_naming_them(make, error, match):
    infos, _ = _ended_infos()
    with pytest.raises(error, match=match):
        episode_metrics_from_infos(make(infos))
