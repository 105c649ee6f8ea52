"""experiments.iteration: the twins measure Q exactly, the fit learns its labels, an iteration writes a run."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from baselines import make_policy  # noqa: E402
from baselines.learned import LearnedPolicy  # noqa: E402
from baselines.rollout import run_batch  # noqa: E402
from experiments.iteration import (  # noqa: E402
    FIRST_SEED,
    IterationArgs,
    env_kwargs_of,
    fit,
    iterate,
    label_twins,
)
from formation_env.vector import FormationVecEnv  # noqa: E402


@pytest.mark.numerics
@pytest.mark.parametrize("shield", [0.0, 0.14])
@pytest.mark.parametrize("formation", ["square", "double_tetrahedron"])
def test_the_twin_that_takes_the_policys_own_action_replays_its_episode_exactly(formation, shield):
    """Of the two twins, the one whose forced action is what the policy would do anyway *is* the policy's
    episode: its return equals the undisturbed run's to the last bit (same seed, deterministic env); the other
    twin is the one deviation. A step past the episode's end gives NaN for both. (The paper's rule as the
    policy: its decision for a row is the same in any batch, where a network's matrix product over another
    batch size may round differently on another BLAS.)"""
    kw = {**env_kwargs_of(IterationArgs(shield_margin=shield, max_cycles=200), formation), "observation": "raw"}
    pi = make_policy("distributed")
    seeds = np.arange(7, 13)
    base = {m["seed"]: m for m in run_batch(pi, seeds, **kw)}
    rng = np.random.default_rng(1)
    pairs = np.repeat(seeds, 3)
    steps = np.array([rng.integers(1, base[s]["steps"]) for s in pairs])
    n = FormationVecEnv(1, **kw).n_agents
    agents = rng.integers(0, n, size=len(pairs))
    q_fire, q_hold, rows = label_twins(pi, pairs, steps, agents, **kw)
    env = FormationVecEnv(1, **kw)
    own = pi.bind(env).act(np.repeat(rows[:, None, :], n, axis=1))[:, 0]  # (a row's action: the row alone)
    np.testing.assert_array_equal(np.where(own == 1, q_fire, q_hold), [base[s]["return"] for s in pairs])
    assert np.any(q_fire != q_hold)
    late_fire, late_hold, _ = label_twins(pi, [7], [base[7]["steps"] + 5], [0], **kw)
    assert np.isnan(late_fire[0]) and np.isnan(late_hold[0])


def test_the_fit_learns_its_labels():
    """Labels a simple function of two features separates: the fitted network agrees with (much) more of them
    than the start did, weighted by the label weights."""
    rng = np.random.default_rng(0)
    start = LearnedPolicy()
    weights = {f"{kind}{k}": a for k, (W, b) in enumerate(start.layers) for kind, a in (("W", W), ("b", b))}
    x = rng.uniform(-1, 1, size=(3000, 6))
    y = (x[:, 0] + 0.5 * x[:, 2] > 0.2).astype(np.int64)
    w = rng.uniform(0.5, 1.5, size=3000)
    new, info = fit(weights, x, y, w, IterationArgs(epochs=30, batch_size=256), rng)
    assert info["acc"] > 0.95 and info["acc"] > info["acc_before"] + 0.2
    assert info["loss"] < info["loss_before"]
    assert set(new) == set(weights) and all(new[k].shape == weights[k].shape for k in weights)


def test_one_iteration_writes_run_folders_evaluate_can_load(tmp_path):
    args = IterationArgs(
        formations=("square",),
        iterations=1,
        episodes=8,
        labels_per_episode=4,
        epochs=3,
        selection_episodes=4,
        max_cycles=200,
        out=str(tmp_path / "it"),
    )
    out = iterate(args, say=lambda text: None)
    for folder in (out, out / "iter_0", out / "iter_1"):
        LearnedPolicy(folder)  # (loads: a run folder)
    config = json.loads((out / "iter_1" / "config.json").read_text())
    seeds = config["training_seeds"]
    assert seeds["first"] <= FIRST_SEED and seeds["last"] >= FIRST_SEED + args.episodes - 1
    assert config["env_kwargs"][0]["shield_margin"] == 0.14 and LearnedPolicy(out / "iter_1").shield_margin == 0.14
    w0, w1 = np.load(out / "iter_0" / "policy.npz"), np.load(out / "iter_1" / "policy.npz")
    assert any(not np.array_equal(w0[k], w1[k]) for k in w0.files)  # (the fit moved the network)
    rows = (out / "progress.csv").read_text().splitlines()
    assert len(rows) == 3 and "square/events" in rows[0]
    assert json.loads((out / "chosen.json").read_text())["iteration"] in (0, 1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"iterations": 0}, "iterations"),
        ({"episodes": 2.5}, "episodes"),
        ({"shield_margin": 1.0}, "shield_margin"),
        ({"start": "paper"}, "start"),
        ({"formations": ()}, "formations"),
        ({"formations": ("nonagon",)}, "nonagon"),
        ({"learning_rate": float("nan")}, "learning_rate"),
        ({"selection_episodes": 0}, "selection_episodes"),
    ],
)
def test_bad_arguments_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        IterationArgs(**kwargs)


def test_the_training_starts_stay_in_their_block():
    with pytest.raises(ValueError, match="200000"):
        IterationArgs(iterations=100, episodes=2000)
