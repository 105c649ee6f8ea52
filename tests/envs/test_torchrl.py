"""TorchRL: the batched ``FormationTorchRLEnv`` and the stock ``PettingZooWrapper`` over ``parallel_env``.

Needs the ``torchrl`` extra (its own virtual environment in CI); skipped elsewhere, unless
``FORMATION_ENV_REQUIRE_TORCHRL=1`` (CI) makes a missing torchrl a failure. Run as
``pytest -n 0 -m torchrl tests/envs/test_torchrl.py``.
"""

import math
import os

import numpy as np
import pytest

if os.environ.get("FORMATION_ENV_REQUIRE_TORCHRL") == "1":
    import torchrl  # noqa: F401  (CI: the TorchRL tests must run, not skip)
else:
    pytest.importorskip("torchrl")

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import RandomPolicy, check_env_specs, step_mdp  # noqa: E402

from formation_env import parallel_env  # noqa: E402
from formation_env.parallel import episode_metric_names  # noqa: E402
from formation_env.torchrl import GROUP, METRICS_KEY, FormationTorchRLEnv  # noqa: E402
from formation_env.vector import FormationVecEnv  # noqa: E402

pytestmark = pytest.mark.torchrl

#: Short episodes that end by truncation and (with the perturbed start and a loose tolerance) by convergence.
KW = dict(
    formation="square",
    init="perturbed",
    init_noise=0.5,
    local_frames=True,
    max_cycles=12,
    terminate_on_convergence=True,
    convergence_tol=0.05,
    dt=0.08,
)


def _metric_rows(td, b: int, names) -> dict:
    """Copy b's ``(METRICS_KEY, name)`` entries of one step, as numpy."""
    return {name: td[METRICS_KEY, name][b].numpy() for name in names}


def _as_numbers(metrics: dict, name: str) -> np.ndarray:
    v = metrics[name]
    if v is None:
        return np.array(math.inf)
    return np.asarray(v, dtype=np.float64)


@pytest.mark.parametrize("return_state", [True, False])
@pytest.mark.parametrize("observation", ["raw", "invariant"])
def test_specs_hold_across_episode_ends(observation, return_state):
    env = FormationTorchRLEnv(3, observation=observation, return_state=return_state, **{**KW, "max_cycles": 3})
    check_env_specs(env, seed=0)
    td = env.rollout(8, break_when_any_done=False)  # (episodes of 3 steps: two end inside the rollout)
    assert td.batch_size == torch.Size([3, 8])
    assert td["next", "done"].sum() >= 6
    assert ("state" in td.keys()) == return_state
    obs = td[GROUP, "observation"]
    assert obs.shape == (3, 8, 4, env.vec_env.obs_size) and obs.dtype == torch.float32
    assert td["next", GROUP, "reward"].shape == (3, 8, 4, 1)
    assert td[GROUP, "action"].shape == (3, 8, 4) and td[GROUP, "action"].dtype == torch.int64
    if return_state:
        assert td["state"].shape == (3, 8, env.vec_env.state_space.shape[0]) and td["state"].dtype == torch.float32


def test_layout_and_names():
    env = FormationTorchRLEnv(2, formation="triangle", event_dropout=0.1, shield_margin=0.14)
    assert env.batch_size == torch.Size([2]) and env.n_agents == 3
    assert env.group_map == {"agents": ["agent_0", "agent_1", "agent_2"]}
    assert env.full_action_spec[GROUP, "action"].space.n == 2
    assert env.full_done_spec["done"].shape == (2, 1)
    assert set(env.full_observation_spec[METRICS_KEY].keys()) == set(episode_metric_names(env.vec_env.config))
    assert {"dropped_events", "forced_events"} <= set(env.metric_names)
    assert env.full_observation_spec[METRICS_KEY, "events_per_agent"].shape == (2, 3)
    assert env.full_observation_spec[METRICS_KEY, "convergence_time"].shape == (2,)
    env.close()
    assert env.is_closed


def test_arguments_are_checked_by_the_vector_env():
    with pytest.raises(TypeError, match="unknown_argument"):
        FormationTorchRLEnv(2, unknown_argument=1)
    with pytest.raises(ValueError, match="max_cycles"):
        FormationTorchRLEnv(2, max_cycles=0)
    with pytest.raises(TypeError, match="autoreset"):
        FormationTorchRLEnv(2, autoreset="same_step")
    with pytest.raises(TypeError, match="return_state"):
        FormationTorchRLEnv(2, return_state="yes")


@pytest.mark.parametrize("observation", ["raw", "invariant"])
def test_step_for_step_the_vector_env_across_resets(observation):
    """Same seed, same actions: bit for bit the observations, rewards, flags and metrics of FormationVecEnv
    (same_step autoreset: its returned observation of a copy that ended is the new episode's first, the last
    one is in final_observation), through many episode ends and TorchRL's partial resets."""
    B = 4
    env = FormationTorchRLEnv(B, observation=observation, **KW)
    ref = FormationVecEnv(B, observation=observation, **KW)
    names = env.metric_names
    td = env.reset(seed=7)
    ref_obs, _ = ref.reset(seed=7)
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(60):
        np.testing.assert_array_equal(td[GROUP, "observation"].numpy(), ref_obs)
        np.testing.assert_array_equal(td["state"].numpy(), ref.state().astype(np.float32))
        actions = rng.integers(0, 2, (B, env.n_agents))
        td[GROUP, "action"] = torch.from_numpy(actions)
        td, td_next = env.step_and_maybe_reset(td)
        ref_obs, rew, term, trunc, info = ref.step(actions)
        nxt = td["next"]
        done = info["done"]
        np.testing.assert_array_equal(nxt["done"].numpy()[:, 0], done)
        np.testing.assert_array_equal(nxt["terminated"].numpy()[:, 0], term[:, 0])
        np.testing.assert_array_equal(nxt["truncated"].numpy()[:, 0], trunc[:, 0])
        np.testing.assert_array_equal(nxt[GROUP, "reward"].numpy()[..., 0], rew.astype(np.float32))
        last = ref_obs.copy()
        if done.any():
            last[done] = info["final_observation"][done]
        np.testing.assert_array_equal(nxt[GROUP, "observation"].numpy(), last)
        for b in range(B):
            rows = _metric_rows(nxt, b, names)
            if done[b]:
                ended += 1
                for name in names:
                    np.testing.assert_array_equal(rows[name], _as_numbers(info["episode_metrics"][b], name))
            else:
                assert all((v == 0).all() for v in rows.values())
        td = td_next
    assert ended >= 8


def test_episodes_end_both_ways():
    env = FormationTorchRLEnv(4, **KW)
    env.set_seed(1)
    td = env.rollout(40, break_when_any_done=False)
    assert td["next", "terminated"].any() and td["next", "truncated"].any()


def test_seeds_replay_step_for_step():
    """``set_seed(s)`` then ``reset()``, and ``reset(seed=s)``, give the same run bit for bit; another seed
    another run."""
    runs = []
    for how, seed in (("set_seed", 3), ("reset", 3), ("reset", 4)):
        env = FormationTorchRLEnv(3, **KW)
        if how == "set_seed":
            env.set_seed(seed)
            td = env.reset()
        else:
            td = env.reset(seed=seed)
        torch.manual_seed(0)  # (the random policy's actions)
        runs.append(env.rollout(30, auto_reset=False, tensordict=td, break_when_any_done=False))
    a, b, c = runs
    for key in [(GROUP, "observation"), ("next", GROUP, "reward"), ("next", "done"), ("next", "state")]:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a[GROUP, "observation"], c[GROUP, "observation"])


def test_partial_reset_mid_episode_leaves_the_other_copies_untouched():
    B = 4
    kw = {**KW, "max_cycles": 50, "terminate_on_convergence": False}
    env, twin = FormationTorchRLEnv(B, **kw), FormationTorchRLEnv(B, **kw)
    td, td_twin = env.reset(seed=2), twin.reset(seed=2)
    rng = np.random.default_rng(5)

    def step_both(td, td_twin):
        a = torch.from_numpy(rng.integers(0, 2, (B, env.n_agents)))
        td[GROUP, "action"], td_twin[GROUP, "action"] = a, a.clone()
        return step_mdp(env.step(td)), step_mdp(twin.step(td_twin))

    for _ in range(5):
        td, td_twin = step_both(td, td_twin)
    mask = torch.tensor([True, False, True, False])
    td.set("_reset", mask.reshape(B, 1))
    td = env.reset(td)
    time = env.vec_env.layout.slices()["time"]
    obs, obs_twin = td[GROUP, "observation"].numpy(), td_twin[GROUP, "observation"].numpy()
    np.testing.assert_array_equal(obs[~mask.numpy()], obs_twin[~mask.numpy()])
    assert (obs[mask.numpy()][..., time] == 0).all() and (obs_twin[mask.numpy()][..., time] > 0).all()
    for _ in range(10):
        td, td_twin = step_both(td, td_twin)
        keep = ~mask.numpy()
        np.testing.assert_array_equal(
            td[GROUP, "observation"].numpy()[keep], td_twin[GROUP, "observation"].numpy()[keep]
        )
        np.testing.assert_array_equal(td["state"].numpy()[keep], td_twin["state"].numpy()[keep])
    assert not np.array_equal(env.vec_env.positions[0], twin.vec_env.positions[0])  # (a new episode there)


@pytest.mark.parametrize("when", ["reset", "step"])
def test_editing_a_returned_observation_in_place_does_not_reach_a_partial_reset(when):
    """The env keeps its own copy of the last observation: a user or transform that edits the returned tensor
    in place does not change the rows its partial ``_reset`` leaves alone. (TorchRL's public ``reset`` then
    takes those rows from the tensordict passed in; ``_reset`` is what the env itself gives.)"""
    env = FormationTorchRLEnv(3, **KW)
    td = env.reset(seed=0)
    if when == "step":
        td[GROUP, "action"] = torch.ones((3, env.n_agents), dtype=torch.int64)
        td = step_mdp(env.step(td))
    kept = td[GROUP, "observation"].clone()
    td[GROUP, "observation"].fill_(123.0)  # (in place, on the tensor the env returned)
    again = env._reset(TensorDict({"_reset": torch.tensor([[True], [False], [False]])}, batch_size=[3]))
    again = again[GROUP, "observation"]
    torch.testing.assert_close(again[1:], kept[1:], rtol=0, atol=0)


def test_partial_reset_with_a_seed_starts_what_parallel_env_starts():
    env = FormationTorchRLEnv(3, **KW)
    td = env.reset(seed=0)
    td.set("_reset", torch.tensor([[False], [True], [False]]))
    td = env.reset(td, seed=100)
    p = parallel_env(**KW)
    pobs, _ = p.reset(seed=101)  # (copy 1 is seeded with seed + 1, as FormationVecEnv.reset seeds it)
    np.testing.assert_array_equal(td[GROUP, "observation"][1].numpy(), np.stack([pobs[a] for a in p.possible_agents]))


def test_a_collector_moves_the_agents_and_reports_numeric_metrics():
    from torchrl import collectors

    # (torchrl 0.11 names SyncDataCollector Collector and deprecates the old name; 0.10 has only the old one)
    collector_class = getattr(collectors, "Collector", None) or collectors.SyncDataCollector
    env = FormationTorchRLEnv(4, **KW)
    env.set_seed(0)
    collector = collector_class(env, RandomPolicy(env.full_action_spec), frames_per_batch=4 * 30, total_frames=4 * 60)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    data = torch.cat([b.reshape(-1) for b in batches])
    assert torch.isfinite(data["next", GROUP, "reward"]).all()
    state = data["state"]
    assert (state[1:] != state[:-1]).any()  # the positions (and inputs, time) change step to step
    done = data["next", "done"][:, 0]
    assert done.any()
    steps = data["next", METRICS_KEY, "steps"]
    assert torch.isfinite(steps[done]).all() and (steps[done] >= 1).all() and (steps[~done] == 0).all()
    events = data["next", METRICS_KEY, "events_per_agent"][done]
    assert (events >= 1).all()  # (every agent's t = 0 event counts)


def test_stock_pettingzoo_wrapper_across_episode_ends():
    """The stock wrapper stacks every agent's info each step: the parallel env's infos are numbers only, the
    same keys at every step (the ended episode's metrics as "episode/<name>", 0 before its last step)."""
    kw = {**KW, "max_cycles": 3, "terminate_on_convergence": False}
    env = PettingZooWrapper(parallel_env(**kw), use_mask=False, return_state=True)
    check_env_specs(env)
    td = env.rollout(10, auto_reset=False, tensordict=env.reset(seed=0), break_when_any_done=False)
    done = td["next", "done"][:, 0]
    assert done.sum() == 3
    group = next(iter(env.group_map))
    info = td["next", group, "info"]
    steps = info["episode/steps"]
    assert (steps[done] == 3).all() and (steps[~done] == 0).all()
    # The same episodes in a plain parallel env: the wrapper's metric rows are each ended episode's.
    p = parallel_env(**kw)
    p.reset(seed=0)
    actions = td[group, "action"]
    metrics = []
    for t in range(10):
        if not p.agents:
            p.reset()
        p.step({a: int(actions[t, i]) for i, a in enumerate(p.possible_agents)})
        if not p.agents:
            metrics.append(p.last_episode_metrics)
    ends = torch.nonzero(done)[:, 0].tolist()
    assert len(metrics) == len(ends)
    for t, m in zip(ends, metrics):
        np.testing.assert_array_equal(info["episode/events_per_agent"][t].numpy(), np.float32(m["events_per_agent"]))
        assert info["episode/final_error_norm"][t, 0].item() == pytest.approx(m["final_error_norm"], rel=1e-6)
