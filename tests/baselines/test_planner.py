"""The rollout planner: its episodes are ordinary runs of the actions it chose, it never does worse than its base
over the full episode (one-step policy improvement with exact copies), and it refuses what it cannot plan with."""

import copy

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines import LearnedPolicy, Policy, Shielded, make_policy
from baselines.planner import RolloutTrigger, is_memoryless, planning_env_kwargs, run_planner
from baselines.rollout import run_batch
from formation_env import parallel_env

#: Short episodes (truncated at MAX_CYCLES steps when not converged), so a planned episode takes seconds.
KW = dict(formation="triangle", init="perturbed", local_frames=True, max_cycles=80)


def _replay(actions: np.ndarray, seed: int, **env_kwargs) -> dict:
    """The metrics and return of ``actions`` ``(steps, n)`` played in a fresh parallel env seeded ``seed``."""
    env = parallel_env(**env_kwargs)
    env.reset(seed=seed)
    total = 0.0
    for a in actions:
        assert env.agents, "the replayed episode ended before the planner's"
        _, rewards, _, _, _ = env.step({agent: int(a[i]) for i, agent in enumerate(env.possible_agents)})
        total += rewards[env.possible_agents[0]]
    assert not env.agents, "the replayed episode goes on after the planner's ended"
    return {**env.last_episode_metrics, "return": total}


@pytest.mark.parametrize(
    "base, horizon, extra",
    [("distributed", None, {}), ("always", 4, {}), ("margin", None, dict(event_dropout=0.2, sensing_noise=0.01))],
)
def test_planned_episode_is_an_ordinary_run_of_its_actions(base, horizon, extra):
    kw = {**KW, **extra}
    seeds = [3, 4]
    planned = RolloutTrigger(make_policy(base), horizon).run(seeds, record_actions=True, **kw)
    for seed, m in zip(seeds, planned):
        actions = m.pop("actions")
        assert actions.shape == (m["steps"], 3) and set(np.unique(actions)) <= {0, 1}
        assert m.pop("seed") == seed
        np.testing.assert_equal(_replay(actions, seed, **planning_env_kwargs(**kw)), m)


def _naive_plan(base, seed: int, **env_kwargs) -> np.ndarray:
    """The agent-by-agent rollout the plain way, one candidate at a time in deep copies of one parallel env
    (the issue's first measurement): the actions it takes ``(steps, n)``."""
    env = parallel_env(**env_kwargs)
    base.bind(env)
    obs, _ = env.reset(seed=seed)
    agents = env.possible_agents

    def play(first: np.ndarray) -> float:
        sim = copy.deepcopy(env)
        a, total = first, 0.0
        while sim.agents:
            o, rewards, _, _, _ = sim.step({agent: int(a[i]) for i, agent in enumerate(agents)})
            total += rewards[agents[0]]
            if sim.agents:
                a = base.act(np.stack([o[agent] for agent in agents]))
        return total

    taken = []
    while env.agents:
        decided = base.act(np.stack([obs[a] for a in agents])).copy()
        for i in range(len(agents)):
            fire, hold = decided.copy(), decided.copy()
            fire[i], hold[i] = 1, 0
            decided[i] = int(play(fire) > play(hold))
        taken.append(decided)
        obs, *_ = env.step({agent: int(decided[i]) for i, agent in enumerate(agents)})
    return np.array(taken)


@pytest.mark.parametrize("base", ["distributed", "always"])
def test_batched_speculative_planner_takes_the_plain_planners_actions(base):
    """The planner's batched, speculative rounds decide exactly what the plain sequential algorithm does."""
    kw = planning_env_kwargs(**{**KW, "max_cycles": 30})
    planned = RolloutTrigger(make_policy(base)).run([7], record_actions=True, **kw)
    np.testing.assert_array_equal(planned[0]["actions"], _naive_plan(make_policy(base), 7, **kw))


@pytest.mark.numerics
@settings(max_examples=6, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    formation=st.sampled_from(["triangle", "square"]),
    base=st.sampled_from(["always", "distributed", "margin"]),
)
def test_planner_never_returns_less_than_its_base(seed, formation, base):
    """One-step rollout over the full episode compares the base's own choice too, with exact copies: its
    return is at least the base's on the same start (up to the roundoff of summing in another order)."""
    kw = {**KW, "formation": formation, "max_cycles": 60}
    planned = run_planner(make_policy(base), [seed], **kw)[0]
    ref = run_batch(make_policy(base), [seed], **planning_env_kwargs(**kw))[0]
    assert planned["return"] >= ref["return"] - 1e-9, (planned["return"], ref["return"])


@pytest.mark.numerics
def test_planner_improves_on_always_trigger_by_firing_less():
    """Against the sampled law (every agent fires every step), the planner holds most of the time."""
    planned = run_planner(make_policy("always"), [0, 1], **KW)
    ref = run_batch(make_policy("always"), [0, 1], **planning_env_kwargs(**KW))
    for p, r in zip(planned, ref):
        assert p["return"] > r["return"]
        assert np.mean(p["events_per_agent"]) < 0.5 * np.mean(r["events_per_agent"])


def test_planning_env_takes_the_shipped_policys_training_reward():
    kw = planning_env_kwargs(formation="square")
    trained = LearnedPolicy().config["env_kwargs"][0]
    for key in ("trigger_cost", "time_cost", "error_weight", "divergence_penalty", "reward_mode"):
        assert kw[key] == trained[key]
    assert kw["terminate_on_convergence"] is True
    assert planning_env_kwargs(trigger_cost=0.5)["trigger_cost"] == 0.5  # the caller's wins


class _Counting(Policy):
    """A policy with per-episode memory (the planner cannot restart it from a copied state)."""

    def reset(self):
        self.count = 0

    def act(self, observations, state=None):
        return np.zeros(np.shape(observations)[:-1], dtype=np.int64)


def test_memoryless_bases():
    assert is_memoryless(LearnedPolicy())
    assert is_memoryless(Shielded(make_policy("distributed")))
    assert is_memoryless(make_policy("margin"))
    assert not is_memoryless(_Counting())
    assert not is_memoryless(Shielded(_Counting()))


def test_planner_refuses_bad_arguments():
    with pytest.raises(TypeError, match="base must be a baselines Policy"):
        RolloutTrigger("paper")
    with pytest.raises(TypeError, match="base must be a baselines Policy"):
        RolloutTrigger(RolloutTrigger(make_policy("always")))
    with pytest.raises(ValueError, match="keeps per-episode memory"):
        RolloutTrigger(Shielded(_Counting()))
    for bad in (0, -3, 2.5, True, "10"):
        with pytest.raises(ValueError, match=f"horizon must be None .* got {bad!r}"):
            RolloutTrigger(make_policy("always"), bad)
    planner = RolloutTrigger(make_policy("always"))
    with pytest.raises(ValueError, match="seeds must name at least one start"):
        planner.run([], **KW)
    with pytest.raises(ValueError, match="reward_mode must be 'team', got 'local'"):
        planner.run([0], reward_mode="local", **KW)
    env = parallel_env(**KW)
    obs, _ = env.reset(seed=0)
    planner.bind(env)
    with pytest.raises(TypeError, match="not from observations: run it with RolloutTrigger.run"):
        planner.act(np.stack(list(obs.values())))


@pytest.mark.parametrize("driver", ["distributed", "always"])
def test_a_behaviour_drives_the_episodes_and_the_planner_labels_the_states_it_visits(driver):
    """With ``behaviour``, the episodes are the behaviour's (its metrics, bit for bit, and its actions in
    ``driven``), and ``actions`` holds the planner's decision at each of those states; at t = 0, where both
    runs stand in the same state, that decision is the one the planner takes driving itself."""
    base, seeds = make_policy("margin"), [5, 6]
    planner = RolloutTrigger(base)
    led = planner.run(seeds, record_actions=True, behaviour=make_policy(driver), **KW)
    alone = planner.run(seeds, record_actions=True, **KW)
    plain = run_batch(make_policy(driver), seeds, **planning_env_kwargs(**KW))
    for m, solo, ref in zip(led, alone, plain):
        actions, driven = m.pop("actions"), m.pop("driven")
        assert actions.shape == driven.shape == (m["steps"], 3)
        np.testing.assert_array_equal(actions[0], solo["actions"][0])
        np.testing.assert_equal(m, ref)
        np.testing.assert_array_equal(_replay(driven, m["seed"], **planning_env_kwargs(**KW))["events_per_agent"],
                                      m["events_per_agent"])  # fmt: skip
