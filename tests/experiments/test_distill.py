"""experiments.distill: the planner's decisions become labelled rows of the states they were taken in, and a
round of cloning and one of DAgger write students evaluate can load."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from baselines import make_policy  # noqa: E402
from baselines.learned import LearnedPolicy  # noqa: E402
from baselines.planner import RolloutTrigger, planning_env_kwargs  # noqa: E402
from experiments.distill import FIRST_SEED, SEED_BLOCK, DistillArgs, distill, planner_rows  # noqa: E402
from formation_env.vector import FormationVecEnv  # noqa: E402

KW = dict(formation="triangle", init="perturbed", local_frames=True, max_cycles=60)


@pytest.mark.parametrize("behaviour", [None, "always"])
def test_rows_are_the_invariant_observations_the_planner_decided_on(behaviour):
    planner = RolloutTrigger(make_policy("margin"))
    driver = None if behaviour is None else make_policy(behaviour)
    x, y, episodes = planner_rows(planner, [1, 2], behaviour=driver, **KW)
    assert len(x) == len(y) == 3 * sum(m["steps"] for m in episodes)
    assert x.shape[1] == 6 and set(np.unique(y)) <= {0, 1}
    np.testing.assert_array_equal(y, _interleaved(episodes))
    env = FormationVecEnv(2, **{**planning_env_kwargs(**KW), "observation": "invariant"})
    obs, _ = env.reset(seed=[1, 2])
    np.testing.assert_array_equal(x[:3], obs[0].astype(np.float64))  # (the first rows: start 1 at t = 0)


def _interleaved(episodes):
    """The planner's actions in the order rows are taken: step by step, the live starts in order."""
    out, t = [], 0
    while any(t < len(m["actions"]) for m in episodes):
        for m in episodes:
            if t < len(m["actions"]):
                out.append(m["actions"][t])
        t += 1
    return np.concatenate(out)


def test_a_cloning_round_and_a_dagger_round_write_shielded_students(tmp_path):
    args = DistillArgs(
        formation="triangle", starts=2, rounds=1, fit_seeds=(0, 1), epochs=2, selection_episodes=3, seed=1,
        out=str(tmp_path / "d"),
    )  # fmt: skip
    out = distill(args, say=lambda text: None)
    rows = (out / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 and rows[0].startswith("round,fit_seed,rows")
    import csv

    for row in csv.DictReader(rows):  # (the fit learned the planner's labels: its loss on them fell)
        assert float(row["loss"]) < float(row["loss_before"])
    for k in (0, 1):
        for s in (0, 1):
            student = LearnedPolicy(out / f"round_{k}" / f"seed_{s}")
            assert student.shield_margin == pytest.approx(0.14)  # (taught under the shield: acts with it)
    a, b = (np.load(out / "round_1" / f"seed_{s}" / "policy.npz") for s in (0, 1))
    assert any(not np.array_equal(a[k], b[k]) for k in a.files)  # (two fit seeds, two students)
    config = json.loads((out / "round_1" / "seed_0" / "config.json").read_text())
    assert config["training_seeds"]["last"] == FIRST_SEED + SEED_BLOCK + 2 * args.starts - 1  # (seed 1's block)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="rounds"):
        DistillArgs(rounds=-1)
    with pytest.raises(ValueError, match="fit_seeds"):
        DistillArgs(fit_seeds=())
    with pytest.raises(ValueError, match="fit_seeds must be integers"):
        DistillArgs(fit_seeds=("x",))
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        DistillArgs(seed=-1)
    with pytest.raises(ValueError, match="learning_rate"):
        DistillArgs(learning_rate=-1.0)
    with pytest.raises(ValueError, match="learned"):
        distill(DistillArgs(base="paper", starts=1), say=lambda text: None)


def test_the_training_starts_stay_below_the_selection_starts_and_behaviour_is_a_policy():
    DistillArgs(seed=(1_000_000 - FIRST_SEED) // SEED_BLOCK - 1)  # (the last seed whose block fits)
    with pytest.raises(ValueError, match="selection starts"):
        DistillArgs(seed=(1_000_000 - FIRST_SEED) // SEED_BLOCK)
    with pytest.raises(ValueError, match="next training seed"):
        DistillArgs(starts=SEED_BLOCK // 2 + 1, rounds=1)
    with pytest.raises(TypeError, match="behaviour"):
        RolloutTrigger(make_policy("margin")).run([0], behaviour="always", **KW)
