"""The algorithm table (``python -m experiments.algorithms``): its plan of runs, reuse and refusal of run folders,
and the table, reading and curves it writes from an evaluation."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from baselines.learned import SHIPPED_MODEL
from experiments.algorithms import PPO, TableArgs, main, plan_runs, reading, train_args
from experiments.training import recorded_args


def _fake_run(run, progress_rows, backend_columns: bool):
    """A run folder for ``run`` (TrainArgs): the shipped policy's weights, a config.json recording ``run``'s
    arguments and a cost, and a progress.csv in the SB3 layout or the rllib/benchmarl one."""
    out = Path(run.out)
    out.mkdir(parents=True)
    shutil.copy(Path(SHIPPED_MODEL) / "policy.npz", out / "policy.npz")
    config = json.loads((Path(SHIPPED_MODEL) / "config.json").read_text())
    config.update(args=recorded_args(run), timesteps=run.timesteps, wall_time_s=100.0, fps=None)
    (out / "config.json").write_text(json.dumps(config))
    first = ["training_iteration"] if backend_columns else ["time/iterations", "train/loss"]
    names = [*first, "time/total_timesteps", "trigger/converged_fraction", "trigger/events_to_convergence"]
    with (out / "progress.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        for k, (steps, conv, events) in enumerate(progress_rows):
            writer.writerow([k + 1, "" if backend_columns else 0.1][: len(first)] + [steps, conv, events])
    return out


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(algorithms=("ppo", "a2c")), "a2c"),
        (dict(algorithms=()), "one or more"),
        (dict(algorithms=("qmix", "qmix")), "twice"),
        (dict(seeds=()), "seeds"),
        (dict(seeds=(1, 1)), "distinct"),
        (dict(timesteps=0), "timesteps"),
        (dict(episodes=0), "episodes"),
        (dict(workers=10_000), "cores"),
        (dict(formation="hexagn"), "hexagn"),
    ],
)
def test_bad_table_arguments_are_refused_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TableArgs(**kwargs)


def test_every_planned_run_is_a_train_run_at_the_matched_budget(tmp_path):
    args = TableArgs(algorithms=(PPO, "mappo", "qmix"), seeds=(0, 4), runs=str(tmp_path))
    every, todo = plan_runs(args)
    assert [(r.backend, r.algorithm, r.seed) for r in every] == [
        ("sb3", "", 0), ("sb3", "", 4), ("benchmarl", "mappo", 0), ("benchmarl", "mappo", 4),
        ("benchmarl", "qmix", 0), ("benchmarl", "qmix", 4),
    ]  # fmt: skip
    assert todo == every  # (nothing trained yet)
    assert {(r.timesteps, r.divergence_penalty, r.formations) for r in every} == {
        (2_000_000, 20.0, ("double_tetrahedron",))
    }
    assert every[3].out == str(tmp_path / "mappo" / "seed_4")


def test_a_trained_run_is_reused_and_one_trained_otherwise_is_refused(tmp_path):
    args = TableArgs(algorithms=(PPO,), seeds=(0, 1), runs=str(tmp_path))
    run0, run1 = (train_args(args, PPO, s) for s in (0, 1))
    _fake_run(run0, [(10, 0.5, 40.0)], backend_columns=False)
    every, todo = plan_runs(args)
    assert [r.seed for r in todo] == [1]
    # (what a run prints, or where: not what it learned)
    _fake_run(replace(run1, progress=True, verbose=1), [(10, 0.5, 40.0)], backend_columns=False)
    assert plan_runs(args)[1] == []
    shutil.rmtree(run1.out)
    _fake_run(replace(run1, gamma=0.9), [(10, 0.5, 40.0)], backend_columns=False)
    with pytest.raises(ValueError, match=r"seed_1.*gamma=0.9 there, 0.995 here"):
        plan_runs(args)
    shutil.rmtree(run1.out)
    Path(run1.out).mkdir()
    (Path(run1.out) / "progress.csv").write_text("x\n")
    with pytest.raises(ValueError, match="no config.json"):
        plan_runs(args)


def test_reading_names_the_best_usable_algorithm_and_the_ones_that_miss_starts():
    def row(name, ratio, missed, wall):
        return {
            "algorithm": name,
            "events_ratio": {"mean": ratio},
            "time_ratio": {"mean": 1.0},
            "missed_worst": missed,
            "converged": 1.0 - missed,
            "wall_time_s": wall,
            "fps": 1000.0,
        }

    rows = [{"algorithm": "paper"}, row("ppo", 0.8, 0.0, 100.0), row("qmix", 0.5, 0.2, 300.0)]
    rows.append(row("ippo", 0.7, 0.0, 200.0))
    text = reading(rows)
    assert "**ippo**, 0.700x" in text and "2.00x PPO's wall-clock" in text
    assert "Then: ppo 0.800x" in text
    assert "qmix (worst seed misses 20%" in text
    assert "No algorithm" in reading([rows[0], row("qmix", 0.5, 0.2, 1.0)])


def test_the_table_from_trained_runs_evaluates_them_and_writes_table_json_and_curves(tmp_path, capsys):
    """--no-train over run folders that are there: each algorithm's seeds as one across-seed row beside the
    paper, from both progress.csv layouts (SB3's and the rllib/benchmarl one)."""
    pytest.importorskip("matplotlib")
    runs, out = tmp_path / "runs", tmp_path / "docs" / "algorithms"
    args = TableArgs(algorithms=(PPO, "ippo"), seeds=(0, 1), runs=str(runs))
    for algorithm in args.algorithms:
        for s in args.seeds:
            curve = [(10_000.0 * (k + 1), min(1.0, 0.3 * k), 60.0 - 5 * k) for k in range(4)]
            _fake_run(train_args(args, algorithm, s), curve, backend_columns=algorithm != PPO)
    argv = ["--algorithms", PPO, "ippo", "--seeds", "0", "1", "--runs", str(runs), "--out", str(out)]
    assert main([*argv, "--episodes", "3", "--no-train"]) == 0
    text = out.with_suffix(".md").read_text()
    assert "| paper |" in text and "| ppo |" in text and "| ippo |" in text
    data = json.loads(out.with_suffix(".json").read_text())
    assert [r["algorithm"] for r in data["rows"]] == ["paper", PPO, "ippo"]
    ppo = data["rows"][1]
    assert ppo["seeds"] == [0, 1] and ppo["wall_time_s"] == 100.0 and ppo["fps"] == pytest.approx(20_000)
    # (the same weights in every seed: the across-seed means are the shipped policy's, below the paper's events)
    assert ppo["events_ratio"]["mean"] < 1.0 and data["rows"][2]["events_ratio"]["mean"] == ppo["events_ratio"]["mean"]
    png = out.with_name("algorithms_curves.png")
    assert png.is_file() and png.stat().st_size > 10_000
    shutil.rmtree(runs / "ippo" / "seed_1")
    with pytest.raises(SystemExit, match="missing"):
        main([*argv, "--episodes", "3", "--no-train"])


def test_a_seed_run_the_table_does_not_plan_is_refused_not_averaged_in(tmp_path):
    """The evaluation reads every seed_<s> of RUNS/ALGO: a stray seed (trained otherwise) must not join the row."""
    args = TableArgs(algorithms=(PPO,), seeds=(0,), runs=str(tmp_path))
    _fake_run(train_args(args, PPO, 0), [(10, 0.5, 40.0)], backend_columns=False)
    _fake_run(replace(train_args(args, PPO, 5), gamma=0.9), [(10, 0.5, 40.0)], backend_columns=False)
    with pytest.raises(ValueError, match=r"seeds \[5\] the table does not train"):
        plan_runs(args)


def test_a_run_recorded_before_a_field_existed_counts_as_trained_at_its_default(tmp_path):
    args = TableArgs(algorithms=(PPO,), seeds=(0,), runs=str(tmp_path))
    out = _fake_run(train_args(args, PPO, 0), [(10, 0.5, 40.0)], backend_columns=False)
    config = json.loads((out / "config.json").read_text())
    for name in ("conditions", "init_from"):
        del config["args"][name]
    (out / "config.json").write_text(json.dumps(config))
    assert plan_runs(args)[1] == []
