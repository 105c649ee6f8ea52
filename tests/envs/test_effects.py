"""Sensing and actuation effects (issue 10 §2) and the double integrator, in the sampled environment.

Each option through PettingZoo's and Gymnasium's checkers and the vector-equivalence test; each option's law
checked exactly where it has one (noise statistics, delay, saturation, dropout bookkeeping); options at zero
are the paper's environment bit for bit; noise and dropout replay by seed.
"""

import functools
import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test

import formation_env
from baselines.policies import CentralizedEventTrigger, DistributedEventTrigger
from formation_env import FormationGymEnv, parallel_env
from formation_env.core import distance_errors, make_formation, neighbour_offsets
from formation_env.core.effects import DelayLine, saturate
from formation_env.vector import FormationVecEnv

#: One configuration per option (and all together, and the double integrator with each damping).
OPTIONS = {
    "noise": dict(sensing_noise=0.02),
    "delay": dict(actuation_delay=3),
    "dropout": dict(event_dropout=0.3),
    "saturation": dict(input_bound=0.5),
    "double": dict(dynamics="double"),
    "double-relative": dict(dynamics="double", damping_mode="relative", init_velocity_noise=0.2),
    "all": dict(dynamics="double", sensing_noise=0.02, actuation_delay=2, event_dropout=0.2, input_bound=1.0),
}
IDS = list(OPTIONS)
ZERO = dict(sensing_noise=0.0, actuation_delay=0, event_dropout=0.0, input_bound=None)


def _rollout(env_kwargs, seed=5, steps=120, B=2, p=0.3):
    """Observations, rewards and states of a vector env under random triggers: three arrays."""
    env = FormationVecEnv(B, **env_kwargs)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    out_obs, out_rew, out_state = [obs.copy()], [], [env.state().copy()]
    for _ in range(steps):
        obs, rew, *_ = env.step((rng.random((B, env.n_agents)) < p).astype(np.int64))
        out_obs.append(obs.copy())
        out_rew.append(rew.copy())
        out_state.append(env.state().copy())
    return np.array(out_obs), np.array(out_rew), np.array(out_state)


# ----------------------------------------------------------------- checkers
@pytest.mark.parametrize("name", IDS)
def test_parallel_and_aec_api(name):
    kw = dict(formation="hexagon", local_frames=True, **OPTIONS[name])
    parallel_api_test(parallel_env(**kw), num_cycles=200)
    api_test(formation_env.env(**kw), num_cycles=50)


@pytest.mark.parametrize("name", IDS)
def test_seed_tests(name):
    kw = dict(formation="square", init="perturbed", **OPTIONS[name])
    seed_test(functools.partial(formation_env.env, **kw), num_cycles=50)
    parallel_seed_test(functools.partial(formation_env.parallel_env, **kw), num_cycles=50)


@pytest.mark.parametrize("name", IDS)
def test_gymnasium_check_env(name):
    gym_check_env(FormationGymEnv(**OPTIONS[name]), skip_render_check=True)


@pytest.mark.parametrize("name", IDS)
def test_vector_env_equals_parallel_envs_across_resets(name):
    kw = dict(formation="hexagon", init="perturbed", local_frames=True, max_cycles=40, dt=0.03, **OPTIONS[name])
    B = 3
    venv = FormationVecEnv(B, **kw)
    envs = [parallel_env(**kw) for _ in range(B)]
    vobs, _ = venv.reset(seed=11)
    pobs = [e.reset(seed=11 + b)[0] for b, e in enumerate(envs)]
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(130):
        for b, e in enumerate(envs):
            np.testing.assert_array_equal(vobs[b], np.stack([pobs[b][a] for a in e.possible_agents]))
        actions = (rng.random((B, venv.n_agents)) < 0.3).astype(np.int64)
        vobs, vrew, vterm, vtrunc, info = venv.step(actions)
        for b, e in enumerate(envs):
            o, r, te, tr, _ = e.step({a: int(actions[b, i]) for i, a in enumerate(e.possible_agents)})
            np.testing.assert_array_equal(vrew[b], [r[a] for a in e.possible_agents])
            if info["done"][b]:
                resets += 1
                assert info["episode_metrics"][b] == e.metrics()
                o, _ = e.reset()
            pobs[b] = o
    assert resets >= 2 * B


# ------------------------------------------------------ off = the paper's env
@pytest.mark.parametrize(
    "kw",
    [
        dict(),
        dict(formation="hexagon", local_frames=True, observation="invariant"),
        dict(reward_mode="local", error_weight=0.3, init="perturbed"),
    ],
)
def test_options_at_zero_are_the_paper_env_bit_for_bit(kw):
    plain = _rollout(kw)
    explicit = _rollout({**kw, **ZERO, "dynamics": "single"})
    for a, b in zip(plain, explicit):
        np.testing.assert_array_equal(a, b)
    assert (
        parallel_env(**kw).observation_space("agent_0").shape
        == parallel_env(**kw, **ZERO).observation_space("agent_0").shape
    )


@pytest.mark.parametrize("name", ["noise", "dropout", "all"])
def test_random_effects_replay_by_seed_and_differ_across_seeds(name):
    kw = dict(formation="hexagon", local_frames=True, **OPTIONS[name])
    first, again, other = _rollout(kw, seed=3), _rollout(kw, seed=3), _rollout(kw, seed=4)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])


def test_each_option_changes_the_episode():
    base = _rollout(dict(formation="hexagon"))
    for name, kw in OPTIONS.items():
        changed = _rollout(dict(formation="hexagon", **kw))
        same_shape = changed[2].shape == base[2].shape
        assert not same_shape or not np.array_equal(changed[2], base[2]), name


# --------------------------------------------------------------- the laws
def test_sensing_noise_is_gaussian_of_the_given_std_on_each_measurement():
    std = 0.05
    env = FormationVecEnv(64, formation="hexagon", sensing_noise=std)
    env.reset(seed=0)
    eng = env._engine
    for _ in range(3):
        env.step(np.zeros((64, 6), np.int64))
        noise = (eng._measured_offsets - eng._offsets)[eng.graph.mask]  # (slots, d, B): real slots only
        assert abs(noise.std() / std - 1) < 0.03 and abs(noise.mean()) < 3 * std / np.sqrt(noise.size)
        assert np.all((eng._measured_offsets - eng._offsets)[~eng.graph.mask] == 0)  # padding is not measured
        # The observation's errors are those of the noisy offsets (computed in float64).
        sq = np.einsum("nkdb,nkdb->nkb", eng._measured_offsets, eng._measured_offsets)
        np.testing.assert_allclose(
            eng._measured_slot_errors, (sq - eng._slot_desired_sq) * eng._slot_mask, rtol=1e-12, atol=1e-12
        )
    # The true errors (reward, convergence) are those of the true positions, untouched by the noise.
    f = env.formation
    np.testing.assert_allclose(eng.errors, distance_errors(eng.positions, f.graph, f.distances), rtol=1e-12, atol=1e-12)


def test_an_event_sets_the_input_from_the_noisy_measurement():
    env = parallel_env(formation="square", sensing_noise=0.1)
    obs, _ = env.reset(seed=2)
    eng = env._engine
    expected = -env.layout.gradient(np.stack(list(obs.values())).astype(np.float64))
    np.testing.assert_allclose(eng.held[0], expected, rtol=1e-5, atol=1e-6)  # float32 observation
    true_g = eng.gradients()[0]
    assert np.abs(eng.held[0] + true_g).max() > 1e-3  # not the noise-free input


@pytest.mark.parametrize("k", [1, 4])
@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_actuation_delay_holds_the_agents_still_then_applies_the_first_input_k_steps_late(k, dynamics):
    dt = 0.01
    env = parallel_env(formation="hexagon", dt=dt, actuation_delay=k, dynamics=dynamics)
    env.reset(seed=0)
    p0, u0 = env.positions, env._engine.held[0].copy()
    hold = {a: 0 for a in env.possible_agents}
    for step in range(1, k + 8):
        env.step(hold)
        moving = max(step - k, 0) * dt
        expected = p0 + u0 * moving if dynamics == "single" else p0 + 0.5 * u0 * moving**2
        np.testing.assert_allclose(env.positions, expected, rtol=1e-12, atol=1e-14)


def test_delay_line_returns_what_was_pushed_k_steps_before():
    line = DelayLine(3, (2, 1))
    outs = [line.push(np.full((2, 1), float(i))) for i in range(1, 7)]
    assert [o[0, 0] for o in outs] == [0, 0, 0, 1, 2, 3]
    line.reset(0)
    assert line.push(np.zeros((2, 1)))[0, 0] == 0  # (copy 0 cleared)


@given(st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=4), st.floats(1e-3, 1e3))
@settings(max_examples=60, deadline=None)
def test_saturate_clips_the_norm_and_keeps_the_direction(u, bound):
    u = np.array(u)
    out = saturate(u, bound)
    norm = np.linalg.norm(u)
    assert np.linalg.norm(out) <= bound * (1 + 1e-12)
    if norm <= bound:
        np.testing.assert_array_equal(out, u)
    else:
        np.testing.assert_allclose(out * norm / bound, u, rtol=1e-9, atol=1e-300)  # (subnormals)


def test_saturation_moves_each_agent_at_most_bound_dt_per_step_in_its_inputs_direction():
    bound, dt = 0.3, 0.01
    env = parallel_env(formation="hexagon", init="perturbed", dt=dt, input_bound=bound)
    env.reset(seed=1)
    u0 = env._engine.held[0].copy()
    assert np.linalg.norm(u0, axis=-1).max() > bound  # the bound binds on this start
    p0 = env.positions
    env.step({a: 0 for a in env.possible_agents})
    np.testing.assert_allclose(env.positions - p0, saturate(u0, bound) * dt, rtol=1e-12, atol=1e-15)
    obs = env.layout.split(np.stack(list(env._observations().values())))
    np.testing.assert_allclose(obs["held_input"], u0, rtol=1e-6)  # the commanded input, not clipped
    expected_effort = float((saturate(u0, bound) ** 2).sum() * dt)
    assert env.metrics()["control_effort"] == pytest.approx(expected_effort, rel=1e-12)


def test_dropout_keeps_the_input_counts_the_attempt_and_flags_it():
    p = 0.4
    env = FormationVecEnv(256, formation="hexagon", init="perturbed", event_dropout=p, max_cycles=1000)
    obs, _ = env.reset(seed=0)
    eng = env._engine
    fire = np.ones((256, 6), np.int64)
    env.step(0 * fire)  # (a trigger at t = 0, the reset's own event instant, is no event)
    tried = dropped_total = 0
    for _ in range(20):
        before_held, before_events = eng.held.copy(), eng.events.copy()
        obs, *_ = env.step(fire)
        ok = env.layout.split(obs)["trigger_ok"].astype(bool)
        kept = np.all(eng.held == before_held, axis=-1)
        # A failed trigger left its input as it was; one that went through changed it.
        assert np.all(kept[~ok]) and not np.any(kept[ok])
        assert np.all(eng.events == before_events + 1)  # every attempt is an event
        tried += fire.size
        dropped_total += int((~ok).sum())
    assert dropped_total == int(eng.dropped.sum())
    assert abs(dropped_total / tried - p) < 4 * np.sqrt(p * (1 - p) / tried)
    m = env.metrics(0)
    assert m["dropped_events"] == eng.dropped[0].tolist()


def test_dropout_stream_does_not_depend_on_the_actions():
    """Each copy draws its dropout uniforms every step, so the same seed gives the same outcome to the same
    (step, agent) whatever was fired before."""

    def outcomes(p_fire):
        env = FormationVecEnv(1, formation="hexagon", event_dropout=0.5)
        env.reset(seed=9)
        rng = np.random.default_rng(1)
        got = []
        for _ in range(50):
            a = (rng.random((1, 6)) < p_fire).astype(np.int64)
            a[0, 0] = 1  # agent 0 always tries
            obs, *_ = env.step(a)
            got.append(env.layout.split(obs)["trigger_ok"][0, 0])
        return got

    assert outcomes(0.2) == outcomes(0.9)


# ------------------------------------------------------- double integrator
def test_double_integrator_step_is_exact_under_a_held_input():
    dt = 0.02
    env = parallel_env(formation="hexagon", init="perturbed", dynamics="double", init_velocity_noise=0.3, dt=dt)
    env.reset(seed=4)
    eng = env._engine
    p0, v0, u0 = env.positions, eng.velocities[0].copy(), eng.held[0].copy()
    assert np.abs(v0).max() > 0
    for k in range(1, 6):
        env.step({a: 0 for a in env.possible_agents})
        t = k * dt
        np.testing.assert_allclose(env.positions, p0 + v0 * t + 0.5 * u0 * t * t, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(eng.velocities[0], v0 + u0 * t, rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("mode", ["absolute", "relative"])
def test_double_integrator_event_sets_the_damped_gradient_input(mode):
    env = FormationVecEnv(
        2,
        formation="hexagon",
        init="perturbed",
        dynamics="double",
        damping_mode=mode,
        init_velocity_noise=0.4,
        local_frames=True,
    )
    obs, _ = env.reset(seed=1)
    eng = env._engine
    obs, *_ = env.step(np.zeros((2, 6), np.int64))
    obs, *_ = env.step(np.ones((2, 6), np.int64))  # everyone fires at the start of this step ...
    # ... so the held input is -G at the positions and velocities of the step's start: recompute it.
    f = env.formation
    p, v = eng.positions, eng.velocities
    u = eng.held
    p_prev = p - (v - 0.5 * u * 0.01) * 0.01  # undo the exact step (u was constant over it)
    v_prev = v - u * 0.01
    g = formation_env.core.local_gradients(p_prev, f.graph, f.distances)
    nu = v_prev if mode == "absolute" else -neighbour_offsets(v_prev, f.graph).sum(axis=-2)
    k_v = eng.config.damping * np.sqrt(f.time_unit)
    np.testing.assert_allclose(u, -(g + k_v * nu), rtol=1e-9, atol=1e-11)
    # The observation (agent frames, float32) gives the same law's G at the current state.
    g_now = formation_env.core.local_gradients(p, f.graph, f.distances)
    nu_now = v if mode == "absolute" else -neighbour_offsets(v, f.graph).sum(axis=-2)
    G_local = np.einsum("bnij,bnj->bni", eng.frames, g_now + k_v * nu_now)
    np.testing.assert_allclose(env.layout.gradient(obs), G_local, rtol=1e-4, atol=1e-5 * np.abs(G_local).max())


def test_relative_damping_reaches_velocity_consensus_and_the_shape():
    env = FormationVecEnv(
        4,
        formation="hexagon",
        init="perturbed",
        dynamics="double",
        damping_mode="relative",
        init_velocity_noise=0.3,
        max_cycles=3000,
    )
    env.reset(seed=0)
    v0_mean = env._engine.velocities.mean(axis=1).copy()
    for _ in range(2500):  # (25 s: the slowest of these starts is still at max|e|/d^2 = 2e-3 after 15 s)
        env.step(np.ones((4, 6), np.int64))
    v = env._engine.velocities
    assert np.abs(v - v.mean(axis=1, keepdims=True)).max() < 1e-4 * np.abs(v0_mean).max()
    assert env._engine.worst.max() < 1e-4
    # Every agent updating every step: the inputs sum to zero (a Laplacian), the mean velocity is conserved.
    np.testing.assert_allclose(v.mean(axis=1), v0_mean, atol=1e-9)


def test_absolute_damping_comes_to_rest_on_the_shape_under_the_paper_rule():
    env = FormationVecEnv(4, formation="double_tetrahedron", init="perturbed", dynamics="double", max_cycles=1600)
    policy = DistributedEventTrigger().bind(env)
    obs, _ = env.reset(seed=0)
    for _ in range(1599):
        obs, *_ = env.step(policy.act(obs))
    assert env._engine.worst.max() < 1e-3
    assert np.abs(env._engine.velocities).max() < 1e-2
    assert env._engine.events.sum(axis=1).max() < 0.2 * 1600 * 5  # far fewer than updating every step


def test_centralized_policy_reads_the_double_integrators_state():
    env = FormationVecEnv(2, formation="hexagon", init="perturbed", dynamics="double")
    policy = CentralizedEventTrigger().bind(env)
    obs, _ = env.reset(seed=0)
    assert env.state().shape == (2, 3 * 6 * 2 + 1)
    fired = 0
    for _ in range(300):
        a = policy.act(obs, env.state())
        assert np.all(a == a[:, :1])  # the team fires together
        fired += int(a.sum())
        obs, *_ = env.step(a)
    assert 0 < fired < 300 * 12


# ------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kw,error,match",
    [
        (dict(sensing_noise=-0.1), ValueError, "sensing_noise"),
        (dict(sensing_noise="0.1"), TypeError, "sensing_noise"),
        (dict(actuation_delay=1.5), TypeError, "actuation_delay"),
        (dict(actuation_delay=-1), ValueError, "actuation_delay"),
        (dict(actuation_delay=True), TypeError, "actuation_delay"),
        (dict(event_dropout=1.0), ValueError, "event_dropout"),
        (dict(event_dropout=float("nan")), ValueError, "event_dropout"),
        (dict(input_bound=0.0), ValueError, "input_bound"),
        (dict(input_bound=float("inf")), ValueError, "input_bound"),
        (dict(dynamics="dubble"), ValueError, "did you mean 'double'"),
        (dict(damping=1.0), ValueError, "apply only to dynamics='double'"),
        (dict(damping_mode="relative"), ValueError, "apply only to dynamics='double'"),
        (dict(init_velocity_noise=0.1), ValueError, "apply only to dynamics='double'"),
        (dict(dynamics="double", damping=0.0), ValueError, "damping"),
        (dict(dynamics="double", damping_mode="relativ"), ValueError, "did you mean 'relative'"),
        (dict(sensing_noise=1e9), ValueError, "at most"),
    ],
)
def test_bad_options_are_refused_at_construction(kw, error, match):
    with pytest.raises(error, match=match):
        parallel_env(**kw)


@given(
    noise=st.floats(0, 0.2),
    delay=st.integers(0, 5),
    dropout=st.floats(0, 0.9),
    bound=st.one_of(st.none(), st.floats(0.01, 10)),
    double=st.booleans(),
)
@settings(max_examples=25, deadline=None)
def test_any_options_give_finite_observations_and_rewards(noise, delay, dropout, bound, double):
    kw = dict(
        formation="square",
        init="perturbed",
        sensing_noise=noise,
        actuation_delay=delay,
        event_dropout=dropout,
        input_bound=bound,
        dynamics="double" if double else "single",
        max_cycles=60,
    )
    obs, rew, state = _rollout(kw, steps=80, p=0.5)
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew)) and np.all(np.isfinite(state))


@pytest.mark.parametrize("dynamics", ["single", "double"])
def test_invariant_features_are_scale_free_for_either_dynamics(dynamics, tmp_path):
    """Every length times s, time times 1/s^2 (single integrator) or 1/s (double) is the same motion: the six
    invariant features agree step for step along the two runs."""
    s, dt = 3.0, 0.01
    f = make_formation("hexagon")
    p0 = np.asarray(f.target_positions) + np.random.default_rng(0).normal(scale=0.2, size=(f.n, f.dim))
    time_factor = 1 / s**2 if dynamics == "single" else 1 / s
    feats = []
    for scale, step in ((1.0, dt), (s, dt * time_factor)):
        path = tmp_path / f"hexagon_{scale}.json"
        path.write_text(
            json.dumps(
                {
                    "dim": 2,
                    "edges": f.edges.tolist(),
                    "distances": (f.distances * scale).tolist(),
                    "target_positions": (np.asarray(f.target_positions) * scale).tolist(),
                }
            )
        )
        env = FormationVecEnv(
            1, formation=str(path), init=p0 * scale, dt=step, observation="invariant", dynamics=dynamics
        )
        env.reset(seed=0)
        rows = [env.step(np.full((1, f.n), int(k % 7 == 3)))[0].copy() for k in range(30)]
        feats.append(np.array(rows))
    np.testing.assert_allclose(feats[0], feats[1], rtol=1e-4, atol=1e-4)


def test_a_delay_line_too_large_for_memory_is_refused_naming_its_size():
    with pytest.raises(ValueError, match="GiB"):
        FormationVecEnv(1024, actuation_delay=100_000)


def test_a_double_integrator_row_split_with_the_papers_layout_says_what_to_use():
    env = parallel_env(dynamics="double")
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="env.layout.split"):
        formation_env.split_observation(obs["agent_0"])
    assert env.layout.split(obs["agent_0"])["velocity"].shape == (3,)


@pytest.mark.parametrize("mode", ["absolute", "relative"])
def test_sampled_double_integrator_equals_the_exact_simulator_under_periodic_updates(mode):
    """Every agent updating every step is the exact simulator's periodic rule with period dt: one law, two
    engines (the sampled env and simulate(dynamics="double")), the same trajectory up to roundoff."""
    dt, steps = 0.01, 150
    env = parallel_env(
        formation="double_tetrahedron",
        init="perturbed",
        dynamics="double",
        damping_mode=mode,
        init_velocity_noise=0.2,
        dt=dt,
        max_cycles=steps,
    )
    env.reset(seed=3)
    p0, v0 = env.positions, env._engine.velocities[0].copy()
    positions, velocities = [], []
    for _ in range(steps):
        env.step({a: 1 for a in env.possible_agents})
        positions.append(env.positions)
        velocities.append(env._engine.velocities[0].copy())
    r = formation_env.simulate(
        "double_tetrahedron",
        "periodic",
        steps * dt * (1 - 1e-9),
        p0,
        period=dt,
        dynamics="double",
        damping_mode=mode,
        v0=v0,
    )
    assert r.status == "ok"
    t = dt * np.arange(1, steps)
    np.testing.assert_allclose(r.positions_at(t), np.array(positions[:-1]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.velocities_at(t), np.array(velocities[:-1]), rtol=0, atol=1e-9)
    assert np.abs(np.array(positions[-1]) - p0).max() > 0.1  # (it moved: the comparison is not of a resting start)


def test_env_options_parse_json_values_and_keep_names_as_strings():
    from formation_env.config import parse_env_options

    got = parse_env_options(["dynamics=double", "actuation_delay=3", "input_bound=null", "sensing_noise=1e-3"])
    assert got == {"dynamics": "double", "actuation_delay": 3, "input_bound": None, "sensing_noise": 0.001}
    assert isinstance(got["actuation_delay"], int)
    assert parse_env_options({"event_dropout": 0.2}) == {"event_dropout": 0.2}
    with pytest.raises(ValueError, match="given twice"):
        parse_env_options(["event_dropout=0.1", "event_dropout=0.2"])
    with pytest.raises(ValueError, match="unknown environment option 'dt'"):
        parse_env_options(["dt=0.1"])  # (the paper's own arguments have their own flags)


@pytest.mark.parametrize("copy", ["pickle", "deepcopy"])
@pytest.mark.parametrize("name", ["all", "double-relative"])
def test_a_copy_mid_episode_with_every_option_continues_like_its_twin_and_resets_like_a_fresh_env(copy, name):
    """Delay lines, noisy measurement caches, dropout flags and velocities travel with the copy."""
    import copy as copy_module
    import pickle

    kw = dict(formation="hexagon", local_frames=True, max_cycles=60, **OPTIONS[name])
    env = FormationVecEnv(2, **kw)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(17):
        env.step((rng.random((2, 6)) < 0.4).astype(np.int64))
    twin = pickle.loads(pickle.dumps(env)) if copy == "pickle" else copy_module.deepcopy(env)
    for _ in range(90):  # across the autoreset at step 60
        a = (rng.random((2, 6)) < 0.4).astype(np.int64)
        o1, r1, *_ = env.step(a)
        o2, r2, *_ = twin.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
    fresh = FormationVecEnv(2, **kw)
    np.testing.assert_array_equal(twin.reset(seed=8)[0], fresh.reset(seed=8)[0])
    a = np.ones((2, 6), np.int64)
    np.testing.assert_array_equal(twin.step(a)[0], fresh.step(a)[0])
