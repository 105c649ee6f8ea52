"""``FormationVecEnv(autoreset="next_step")``: the same episodes as the default same-step mode."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation_env.vector import FormationVecEnv

# Short episodes that end all three ways: truncated, converged (terminated) and, with a big dt, diverged.
KW = dict(
    formation="square",
    init="perturbed",
    init_noise=0.4,
    local_frames=True,
    max_cycles=40,
    terminate_on_convergence=True,
    convergence_tol=0.05,
    dt=0.05,
)
DIVERGING = {**KW, "dt": 0.6, "init_noise": 0.8}


def _episodes(mode: str, kw: dict, copies: int, seed: int, p: float, real_steps: int):
    """Per copy: its finished episodes as lists of (obs, action, reward, terminated, truncated), plus metrics.

    Copy b's k-th real step (not counting next-step resets) takes action ``stream[b][k]``, so both modes
    see the same actions."""
    env = FormationVecEnv(copies, autoreset=mode, **kw)
    n = env.n_agents
    stream = np.random.default_rng(seed).random((copies, real_steps, n)) < p
    obs, _ = env.reset(seed=seed)
    eps = [[[]] for _ in range(copies)]
    metrics = [[] for _ in range(copies)]
    taken = np.zeros(copies, dtype=int)
    reset_next = np.zeros(copies, dtype=bool)
    while taken.min() < real_steps:
        a = stream[np.arange(copies), np.minimum(taken, real_steps - 1)].astype(np.int64)
        new, rew, term, trunc, info = env.step(a)
        for b in range(copies):
            if mode == "next_step" and reset_next[b]:
                assert info["autoreset"][b] and rew[b].sum() == 0 and not term[b].any() and not trunc[b].any()
                eps[b].append([])
                continue
            assert mode == "same_step" or not info["autoreset"][b]
            record = taken[b] < real_steps
            taken[b] += 1
            if not record:
                continue
            eps[b][-1].append((obs[b], a[b].copy(), rew[b], bool(term[b, 0]), bool(trunc[b, 0])))
            if info["done"][b]:
                metrics[b].append(info["episode_metrics"][b])
                last = info["final_observation"][b] if mode == "same_step" else new[b]
                eps[b][-1].append(("end", last))
                if mode == "same_step":
                    eps[b].append([])
        reset_next = info["done"].copy() if mode == "next_step" else reset_next
        obs = new
    return [[e for e in copy if e] for copy in eps], metrics


def _assert_same(x, y):
    assert len(x) == len(y)
    for ex, ey in zip(x, y):
        assert len(ex) == len(ey)
        for sx, sy in zip(ex, ey):
            assert len(sx) == len(sy)
            for u, v in zip(sx, sy):
                np.testing.assert_array_equal(u, v)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**16), p=st.floats(0.05, 0.9), diverging=st.booleans())
def test_next_step_mode_gives_the_same_episodes_as_same_step(seed, p, diverging):
    kw = DIVERGING if diverging else KW
    same, m_same = _episodes("same_step", kw, 3, seed, p, 120)
    nxt, m_next = _episodes("next_step", kw, 3, seed, p, 120)
    assert sum(len(m) for m in m_same) >= 3  # several episodes ended, so resets were compared
    for b in range(3):
        _assert_same(same[b], nxt[b])
        assert m_same[b] == m_next[b]


def test_next_step_mode_returns_the_last_observation_then_the_reset():
    env = FormationVecEnv(2, autoreset="next_step", **KW)
    obs, info = env.reset(seed=3)
    assert not info["autoreset"].any()
    ones = np.ones((2, env.n_agents), dtype=np.int64)
    for _ in range(KW["max_cycles"]):
        obs, rew, term, trunc, info = env.step(ones)
        if info["done"].any():
            break
    b = int(np.flatnonzero(info["done"])[0])
    assert info["episode_metrics"][b] is not None and "final_observation" not in info
    ended_events = info["events"][b].copy()
    obs, rew, term, trunc, info = env.step(ones)
    assert info["autoreset"][b] and not info["done"][b] and not term[b].any() and not trunc[b].any()
    np.testing.assert_array_equal(rew[b], 0.0)
    np.testing.assert_array_equal(info["events"][b], 1)  # the new episode's t = 0 event
    assert ended_events.sum() >= env.n_agents


@pytest.mark.parametrize("bad", ["next", "NEXT_STEP", None, 1])
def test_autoreset_mode_is_checked_by_name(bad):
    with pytest.raises(ValueError, match=r"autoreset must be one of 'same_step', 'next_step', got"):
        FormationVecEnv(2, autoreset=bad, **KW)


@pytest.mark.parametrize(
    "effects",
    [
        dict(sensing_noise=0.02),
        dict(event_dropout=0.3),
        dict(dynamics="double", sensing_noise=0.02, event_dropout=0.3, actuation_delay=2, input_bound=1.0),
    ],
    ids=["noise", "dropout", "all"],
)
def test_next_step_mode_gives_the_same_episodes_with_random_effects(effects):
    """The discarded step of a finished copy draws no random numbers of its next episode."""
    kw = {**KW, **effects}
    same, m_same = _episodes("same_step", kw, 3, 7, 0.4, 120)
    nxt, m_next = _episodes("next_step", kw, 3, 7, 0.4, 120)
    assert sum(len(m) for m in m_same) >= 3
    for b in range(3):
        _assert_same(same[b], nxt[b])
        assert m_same[b] == m_next[b]
