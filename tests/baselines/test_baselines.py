"""Baseline policies: locality, agreement with the core's rules, the sampled comparison."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines import (
    AlwaysTrigger,
    CentralizedEventTrigger,
    DistributedEventTrigger,
    ModifiedEventTrigger,
    NeverTrigger,
    PeriodicTrigger,
    make_policy,
    run_episode,
)
from experiments.paper.sampled import compare_sampled
from formation_env import parallel_env
from formation_env.core import local_gradients, make_trigger


def _obs_after(env, steps, seed=0):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        obs, *_ = env.step({a: int(rng.random() < 0.2) for a in env.agents})
    return np.stack([obs[a] for a in env.possible_agents])


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    agent=st.integers(0, 4),
    policy=st.sampled_from([DistributedEventTrigger(), ModifiedEventTrigger(), PeriodicTrigger(0.03)]),
)
def test_local_policies_read_only_their_own_row(seed, agent, policy):
    env = parallel_env(local_frames=True)
    policy.bind(env)
    obs = _obs_after(env, 7, seed)
    base = policy.act(obs)
    scrambled = np.random.default_rng(seed).standard_normal(obs.shape).astype(np.float32) * 5
    scrambled[agent] = obs[agent]
    assert policy.act(scrambled)[agent] == base[agent]


def test_distributed_policy_equals_the_rule_on_true_gradients():
    env = parallel_env(local_frames=True, init="perturbed")
    policy = DistributedEventTrigger().bind(env)
    rule = make_trigger("distributed")
    agree = 0
    for seed in range(20):
        obs = _obs_after(env, 3 + seed, seed)
        f = env.formation
        g = local_gradients(env.positions, f.graph, f.distances)
        held = env.state()[f.n * f.dim : 2 * f.n * f.dim].reshape(f.n, f.dim)
        truth = rule.fires(-held - g, g, env._engine.steps[0] * env.config.dt)
        agree += np.sum(policy.act(obs) == truth)
    assert agree >= 0.99 * 20 * 5  # float32 observations may flip a decision exactly at the threshold


def test_centralized_policy_reads_the_state_and_fires_everyone_together():
    env = parallel_env()
    pol = CentralizedEventTrigger().bind(env)
    m = run_episode(pol, seed=0)
    assert len(set(m["events_per_agent"])) == 1
    obs = _obs_after(env, 2)
    with pytest.raises(ValueError, match="needs the environment's state"):
        pol.act(obs)


def test_simple_policies_and_errors():
    env = parallel_env()
    obs = _obs_after(env, 1)
    assert AlwaysTrigger().bind(env).act(obs).tolist() == [1] * 5
    assert NeverTrigger().bind(env).act(obs[None]).shape == (1, 5)
    with pytest.raises(RuntimeError, match="before bind"):
        DistributedEventTrigger().act(obs)
    with pytest.raises(ValueError, match=r"observations must have shape \(\.\.\., 5, 29\)"):
        DistributedEventTrigger().bind(env).act(obs[:, :10])
    with pytest.raises(ValueError, match="unknown policy 'smart'"):
        make_policy("smart")
    with pytest.raises(ValueError, match=r"gamma must lie in \(0.0, 1.0\), got 2"):
        DistributedEventTrigger(gamma=2)


def test_periodic_policy_in_the_env_fires_every_period():
    m = run_episode(PeriodicTrigger(0.02), seed=0, max_cycles=100)
    assert m["steps"] == 100 and m["events_per_agent"] == [50] * 5  # t = 0, 0.02, ..., 0.98


def test_sampled_distributed_baseline_converges_within_ten_percent_of_exact():
    rows = compare_sampled("distributed", dts=(0.01,))
    exact, sampled = rows
    assert sampled["dt"] == 0.01  # the environment's default dt
    assert abs(sampled["convergence_time_rel_diff"]) <= 0.10
    assert sampled["min_inter_event_time"] >= 0.01 - 1e-12
    assert 0.5 * exact["events"] <= sampled["events"] <= 1.5 * exact["events"]


@pytest.mark.numerics
@pytest.mark.parametrize("policy", ["distributed", "modified"])
def test_local_frames_do_not_change_what_the_paper_triggers_do(policy):
    """SE(d) invariance in the sampled env: per-agent random frames leave the decisions unchanged
    (up to float32 observations flipping a decision that sits exactly at a threshold)."""
    world = run_episode(make_policy(policy), seed=0)
    local = run_episode(make_policy(policy), seed=0, local_frames=True)
    assert abs(sum(world["events_per_agent"]) - sum(local["events_per_agent"])) <= 0.02 * sum(world["events_per_agent"])
    assert local["convergence_time"] == pytest.approx(world["convergence_time"], abs=0.02)


@pytest.mark.parametrize("name", ["descent", "margin", "distributed"])
def test_a_rule_never_fires_at_the_target_where_there_is_nothing_to_update(name):
    """Started exactly at the target (``g_i = u_i = 0``), no rule fires after t = 0: the descent rule's
    ``u . (-g) <= 0`` holds there with equality, and a zero staleness is no reason for an event."""
    from baselines import make_policy
    from baselines.rollout import run_episode
    from formation_env.core import Formation, make_formation

    f = make_formation("square")
    at_target = Formation(f.dim, f.edges, f.distances, f.target_positions, f.target_positions, name="square_at_target")
    m = run_episode(make_policy(name), seed=0, formation=at_target, init="formation", max_cycles=50)
    assert m["events_per_agent"] == [1] * f.n  # (the t = 0 update only)
