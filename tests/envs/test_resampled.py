"""Training on a distribution of formations: the family spec ``random_2d:N:*`` and SB3ResampledVecEnv."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("stable_baselines3")
from formation_env.core import resolve_formation  # noqa: E402
from formation_env.core.library import random_family  # noqa: E402
from formation_env.sb3 import RESAMPLE_STREAM, SB3ConcatVecEnv, SB3FormationVecEnv, SB3ResampledVecEnv  # noqa: E402
from formation_env.vector import FormationVecEnv  # noqa: E402

#: Every episode of these ends by truncation after MAX_CYCLES steps, whatever the actions.
MAX_CYCLES = 4
KW = dict(observation="invariant", init="perturbed", max_cycles=MAX_CYCLES, terminate_on_convergence=False)


def _resampled(spec="random_2d:5:*", copies=2, seeds=(0, 999_999), seed=3, **kw):
    return SB3ResampledVecEnv(spec, copies, formation_seeds=seeds, seed=seed, **{**KW, **kw})


def _episodes(venv, episodes: int, rng=None):
    """Step ``venv`` through ``episodes`` episodes of every copy; the formation names of each episode, per copy
    (``[copy][episode]``), and the ``(obs, infos)`` of every step that ended one."""
    names = [[f] for f in venv.formations]
    ends = []
    for _ in range(episodes * MAX_CYCLES):
        actions = np.ones(venv.num_envs, np.int64) if rng is None else rng.integers(0, 2, venv.num_envs)
        obs, _, dones, infos = venv.step(actions)
        if dones.any():
            ends.append((obs, infos))
            for c, f in enumerate(venv.formations):
                if dones[c * venv.n_agents]:
                    names[c].append(f)
    return names, ends


def test_a_family_spec_is_not_one_formation():
    assert random_family("random_2d:8:*") == (2, 8) and random_family("random_3d:20:*") == (3, 20)
    assert random_family("random_2d:8:3") is None and random_family("hexagon") is None and random_family(7) is None
    with pytest.raises(ValueError, match=r"'random_2d:8:\*' is a family of formations .*\(random_2d:8:SEED\)"):
        resolve_formation("random_2d:8:*")
    for bad, match in (
        ("random_4d:8:*", "expected random_2d:N:\\* or random_3d:N:\\*"),
        ("hexagon:*", "expected random_2d:N:\\* or random_3d:N:\\*"),
        ("random_2d:*", "expected random_2d:N:\\*"),
        ("random_2d:x:*", "N must be an integer, got 'x'"),
        ("random_3d:3:*", "random_3d needs N from 4 to"),
    ):
        with pytest.raises(ValueError, match=match):
            random_family(bad)


def test_each_episode_is_on_a_new_formation_whose_first_observation_is_returned():
    """After copy c's episode ends, its slots return the first observation of the next formation its generator
    names (per episode: the formation seed, then the start's seed), while their infos describe the ended one."""
    venv = _resampled()
    venv.seed(11)
    first = venv.reset()
    n = venv.n_agents
    assert venv.num_envs == 2 * n and first.shape == (2 * n, venv.observation_space.shape[0])
    for c in range(2):
        rng = np.random.default_rng([11 + c, RESAMPLE_STREAM])
        seeds = [(int(rng.integers(0, 1_000_000)), int(rng.integers(2**63))) for _ in range(2)]
        expected = []
        for formation_seed, start in seeds:
            env = FormationVecEnv(1, formation=f"random_2d:5:{formation_seed}", **KW)
            expected.append((env.formation.name, env.reset(seed=start)[0][0]))
        assert venv.formations[c] == expected[0][0]
        np.testing.assert_array_equal(first[c * n : (c + 1) * n], expected[0][1])
        if c == 0:
            ended_name, (new_name, new_obs) = expected[0][0], expected[1]
    for _ in range(MAX_CYCLES):
        obs, _, dones, infos = venv.step(np.ones(2 * n, np.int64))
    assert dones.all() and venv.formations[0] == new_name != ended_name
    np.testing.assert_array_equal(obs[:n], new_obs)
    for i in range(n):
        info = infos[i]
        assert info["formation"] == ended_name and info["TimeLimit.truncated"] is True
        assert info["time_unit"] == pytest.approx(resolve_formation(ended_name).time_unit)
        assert info["episode_metrics"]["steps"] == MAX_CYCLES
        assert not np.array_equal(info["terminal_observation"], obs[i])
    assert infos[0]["episode_metrics"] is infos[n - 1]["episode_metrics"]


def test_the_slot_count_and_observation_space_stay_fixed_across_formations():
    venv = _resampled("random_3d:6:*", copies=3)
    space = venv.observation_space
    obs = venv.reset()
    names, ends = _episodes(venv, 3)
    assert all(len(set(per_copy)) == 4 for per_copy in names)  # four episodes, four formations per copy
    assert len(ends) == 3 and all(o.shape == obs.shape == (18, space.shape[0]) for o, _ in ends)
    assert venv.num_envs == 18 and venv.observation_space == space
    assert all(space.contains(o[k]) for o, _ in ends for k in range(18))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), first=st.integers(0, 10**6), span=st.integers(0, 3))
def test_formations_come_from_the_seed_range_and_replay_for_the_same_seed(seed, first, span):
    """The same seed gives the same formations and starts; copy c's formations depend on seed + c alone (not on
    the other copies, nor on the actions); every formation seed is in the range."""
    seeds = (first, first + span)
    a, b = _resampled(seeds=seeds, seed=None), _resampled(seeds=seeds, seed=None)
    alone = _resampled(copies=1, seeds=seeds, seed=None)
    a.seed(seed), b.seed(seed), alone.seed(seed + 1)
    oa, ob = a.reset(), b.reset()
    alone.reset()
    np.testing.assert_array_equal(oa, ob)
    names_a, ends_a = _episodes(a, 2)
    names_b, ends_b = _episodes(b, 2, rng=np.random.default_rng(seed))  # other actions, same formations
    names_alone, _ = _episodes(alone, 2)
    assert names_a == names_b and names_alone[0] == names_a[1]
    for (o, _), (p, _) in zip(ends_a, ends_b):
        np.testing.assert_array_equal(o, p)  # (each step that ends episodes returns the new starts)
    assert all(first <= int(name.split(":")[2]) <= first + span for per_copy in names_a for name in per_copy)


def test_another_seed_gives_other_formations():
    a, b = _resampled(), _resampled()
    a.seed(1), b.seed(2)
    a.reset(), b.reset()
    assert _episodes(a, 2)[0] != _episodes(b, 2)[0]


def test_dtau_sets_each_formations_dt():
    venv = _resampled("random_3d:5:*", copies=2, dtau=0.04)
    venv.reset()
    names, _ = _episodes(venv, 2)
    for env in venv.envs:
        assert env.config.dt * env.formation.time_unit == pytest.approx(0.04, rel=1e-12)
    dts = {env.config.dt for env in venv.envs}
    assert len(dts) == 2  # (two formations, two time units: one dt each)


def test_composes_with_fixed_parts_in_a_concat():
    fixed = SB3FormationVecEnv(2, formation="double_tetrahedron", **KW)
    mixed = _resampled("random_3d:4:*", copies=2)
    venv = SB3ConcatVecEnv([fixed, mixed])
    assert venv.num_envs == 10 + 8
    assert venv.seed(5)[10:] == [7] * 4 + [8] * 4  # (the resampled part's copies follow the fixed part's)
    obs = venv.reset()
    assert obs.shape == (18, fixed.observation_space.shape[0])
    venv.set_attr("trigger_cost", 0.5)
    names = venv.get_attr("formation")
    assert names[0].name == "double_tetrahedron" and names[10].name == mixed.formations[0]
    for _ in range(MAX_CYCLES):
        obs, rewards, dones, infos = venv.step(np.zeros(18, np.int64))
    assert dones.all() and rewards.shape == (18,)
    assert {infos[k]["formation"] for k in range(10)} == {"double_tetrahedron"}
    assert all(infos[k]["formation"].startswith("random_3d:4:") for k in range(10, 18))
    assert venv.get_attr("trigger_cost") == [0.5] * 18  # (the rebuilt copies keep what set_attr set)
    assert venv.env_method("metrics", 0, indices=[11, 14]) == [mixed.envs[0].metrics(0), mixed.envs[1].metrics(0)]
    with pytest.raises(ValueError, match="cannot set 'formation'"):
        mixed.set_attr("formation", "hexagon")
    with pytest.raises(ValueError, match="trigger_cost must be non-negative"):
        mixed.set_attr("trigger_cost", -1.0)
    assert mixed.get_attr("trigger_cost") == [0.5] * 8


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(RuntimeError, match="reset"):
        _resampled().step(np.zeros(10, np.int64))
    for kwargs, error, match in (
        (dict(spec="hexagon"), ValueError, "spec must be a formation family random_2d:N:\\*"),
        (dict(spec="random_2d:5:7"), ValueError, "spec must be a formation family"),
        (dict(copies=0), ValueError, "copies must be a positive integer, got 0"),
        (dict(seeds=(5, 4)), ValueError, "0 <= first <= last, got \\(5, 4\\)"),
        (dict(seeds=(0,)), ValueError, "formation_seeds must be a pair"),
        (dict(seeds=7), TypeError, "formation_seeds must be a pair"),
        (dict(seed=-1), ValueError, "seed must be None or a non-negative integer, got -1"),
        (dict(dtau=-0.1), ValueError, "dtau must be non-negative"),
        (dict(dtau="0.1"), TypeError, "dtau must be a number"),
        (dict(dtau=0.04, dt=0.01), ValueError, "give dt \\(0.01\\) or dtau \\(0.04\\), not both"),
        (dict(formation="square"), ValueError, "formation cannot be given"),
        (dict(autoreset="next_step"), ValueError, "autoreset cannot be given"),
    ):
        with pytest.raises(error, match=match):
            _resampled(**kwargs)
