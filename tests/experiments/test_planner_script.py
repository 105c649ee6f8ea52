"""experiments.planner: the planner's rows beside the compared policies, on the protocol's starts only."""

import pytest

from experiments.planner import measure


def test_the_planner_row_is_never_below_its_base_and_names_its_cost():
    report = measure("triangle", 2, 10_000_000, ["margin"], None, progress=lambda text: None)
    rows = {r["policy"]: r for r in report["rows"]}
    planned = rows["rollout:margin"]
    assert planned["starts_below_base"] == 0 and planned["starts_above_base"] + planned["starts_below_base"] <= 2
    assert planned["cpu_s_per_start"] > 0 and "paper" in rows


def test_a_learned_base_is_refused_on_its_training_starts():
    with pytest.raises(ValueError, match="training seeds"):
        measure("triangle", 2, 5, ["learned"], None, progress=lambda text: None)
