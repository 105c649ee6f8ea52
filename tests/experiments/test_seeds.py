"""Numbers across training seeds (train --seeds, evaluate over a folder of seed runs) and the hardening of
train / evaluate (run folders not overwritten silently, env options recorded, flags named, caps on size)."""

import json
from pathlib import Path

import numpy as np
import pytest

from experiments.training import TrainArgs, available_cores
from formation_cli import main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sb3():
    return pytest.importorskip("stable_baselines3")


def _tiny(out, **kw):
    base = dict(
        formations=("triangle",),
        timesteps=1500,
        copies=2,
        n_steps=32,
        batch_size=96,
        n_epochs=1,
        net_arch=(8,),
        out=str(out),
        progress=False,
        verbose=0,
    )
    base.update(kw)
    return TrainArgs(**base)


def _config_without_timing(run: Path) -> dict:
    cfg = json.loads((run / "config.json").read_text())
    for key in ("wall_time_s", "fps"):  # (the only fields that depend on the machine's load)
        cfg.pop(key)
    return cfg


def _assert_same_run(a: Path, b: Path) -> None:
    wa, wb = np.load(a / "policy.npz"), np.load(b / "policy.npz")
    assert sorted(wa.files) == sorted(wb.files)
    for k in wa.files:
        np.testing.assert_array_equal(wa[k], wb[k])
    ca, cb = _config_without_timing(a), _config_without_timing(b)
    ca["args"].pop("out"), cb["args"].pop("out")
    assert ca == cb


# ------------------------------------------------------------------ train --seeds
def test_each_seed_folder_is_the_run_train_seed_writes_in_workers_and_in_sequence(sb3, tmp_path, capsys):
    from experiments.training import train

    root = train(_tiny(tmp_path / "seeds", seeds=(3, 5), workers=min(2, available_cores())))
    assert root == tmp_path / "seeds" and sorted(p.name for p in root.iterdir()) == ["seed_3", "seed_5"]
    sequential = train(_tiny(tmp_path / "sequential", seeds=(5,)))
    for s in (3, 5):
        alone = train(_tiny(tmp_path / f"alone_{s}", seed=s))
        _assert_same_run(root / f"seed_{s}", alone)
    _assert_same_run(sequential / "seed_5", root / "seed_5")
    cfg = json.loads((root / "seed_3" / "config.json").read_text())
    assert cfg["args"]["seed"] == 3 and not {"seeds", "workers", "overwrite"} & set(cfg["args"])
    assert not np.array_equal(
        np.load(root / "seed_3" / "policy.npz")["W0"], np.load(root / "seed_5" / "policy.npz")["W0"]
    )


def test_train_cli_seeds_prints_one_progress_line_per_seed_and_tenth(sb3, tmp_path, capsys):
    out = tmp_path / "cli"
    assert (
        main(
            [
                "train",
                "--formations",
                "triangle",
                "--timesteps",
                "1500",
                "--copies",
                "2",
                "--n-steps",
                "32",
                "--batch-size",
                "96",
                "--n-epochs",
                "1",
                "--net-arch",
                "8",
                "--seeds",
                "0",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    for s in (0, 1):
        assert (out / f"seed_{s}" / "policy.npz").is_file()
        assert f"train [seed {s}]: 100% (" in text and f"train [seed {s}]: 10% (" in text
        assert f"-> {out / f'seed_{s}'}" in text
    assert "| time/" not in text  # (SB3's stdout tables would interleave between seeds)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(seeds=(1, 1)), r"seeds must all differ, got \[1, 1\]"),
        (dict(seeds=(-1,)), r"seeds must be integers in \[0, 2\*\*32\), got -1"),
        (dict(seeds=(1.5,)), r"seeds must be integers"),
        (dict(seeds=(1, 2), seed=4), r"give seed \(4\) or seeds \(\[1, 2\]\), not both"),
        (dict(workers=0), r"workers must be a positive integer, got 0"),
        (dict(workers=2), r"workers \(2\) trains several seeds at once: give seeds too"),
        (dict(seeds=(0, 1), workers=10**6), r"workers must be at most this machine's \d+ cores, got 1000000"),
        (dict(backend="rllib", seeds=(0, 1), workers=2), r"workers applies to backend='sb3' only"),
        (dict(backend="rllib", num_env_runners=10**6), r"num_env_runners must be at most this machine's \d+ cores"),
        (dict(overwrite="yes"), r"overwrite must be True or False"),
    ],
)
def test_seed_worker_and_runner_fields_are_refused_at_construction(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        TrainArgs(**kwargs)


def test_runner_and_worker_caps_follow_the_cores(monkeypatch):
    import experiments.training.args as bt

    monkeypatch.setattr(bt, "available_cores", lambda: 4)
    TrainArgs(backend="rllib", num_env_runners=4)
    TrainArgs(seeds=(0, 1, 2, 3), workers=4)
    with pytest.raises(ValueError, match="at most this machine.s 4 cores for a local Ray, got 5"):
        TrainArgs(backend="rllib", num_env_runners=5)
    TrainArgs(backend="rllib", num_env_runners=5, ray_address="auto")  # (a cluster brings its own CPUs)


# ------------------------------------------------------------------ train --out over a run (issue 16, item 8)
def test_train_refuses_a_non_empty_out_unless_overwrite_which_clears_only_the_runs_files(sb3, tmp_path, capsys):
    from experiments.training import train

    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text('{"mine": true}')  # the user's own file
    assert main(["train", "--formations", "triangle", "--timesteps", "200", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--out {str(out)!r} is not empty (config.json)" in err and "--overwrite" in err and err.count("\n") == 1
    assert json.loads((out / "config.json").read_text()) == {"mine": True}
    with pytest.raises(ValueError, match="is not empty"):
        train(_tiny(out))
    run = train(_tiny(out, overwrite=True))
    first_tb = sorted(p.name for p in run.glob("events.out.tfevents.*"))
    (run / "notes.txt").write_text("keep me")
    train(_tiny(out, overwrite=True, seed=1))
    tb = sorted(p.name for p in run.glob("events.out.tfevents.*"))
    assert len(tb) == 1 and len(first_tb) == 1  # the old TensorBoard file went with the old run
    assert json.loads((run / "config.json").read_text())["args"]["seed"] == 1
    assert (run / "notes.txt").read_text() == "keep me"  # not the run's: kept


def test_train_seeds_checks_every_seed_folder_before_any_training(sb3, tmp_path, capsys):
    root = tmp_path / "seeds"
    (root / "seed_2").mkdir(parents=True)
    (root / "seed_2" / "progress.csv").write_text("old")
    assert (
        main(["train", "--formations", "triangle", "--timesteps", "200", "--seeds", "0", "1", "2", "--out", str(root)])
        == 2
    )
    err = capsys.readouterr().err
    assert f"--out {str(root / 'seed_2')!r} is not empty (progress.csv)" in err
    assert not (root / "seed_0").exists() and not (root / "seed_1").exists()  # no seed trained before the check
    # A folder that is one run is not a folder of seed runs (the run would hide them from evaluate), and back.
    single = tmp_path / "single"
    single.mkdir()
    (single / "policy.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="holds a run .*policy.npz.* would hide them from evaluate"):
        from experiments.training import check_folders

        check_folders(_tiny(single, seeds=(0,)))
    (root / "seed_2" / "config.json").write_text("{}")
    with pytest.raises(ValueError, match=r"holds seed runs \(seed_2\)"):
        check_folders(_tiny(root, overwrite=True))


# ------------------------------------------------------------------ evaluate over a folder of seed runs
def _seed_runs(root: Path, seeds=(0, 1, 2), shifts=None) -> Path:
    """A folder of seed runs without training: the shipped actor with its trigger logit shifted per seed (so
    the seeds differ, as trained seeds do, and still converge)."""
    import shutil

    from baselines.learned import SHIPPED_MODEL

    for k, s in enumerate(seeds):
        d = root / f"seed_{s}"
        shutil.copytree(SHIPPED_MODEL, d)
        w = dict(np.load(d / "policy.npz"))
        last = len(w) // 2 - 1
        shift = 0.3 * (k - 1) if shifts is None else shifts[k]
        w[f"b{last}"] = w[f"b{last}"] + np.array([0.0, shift])
        np.savez(d / "policy.npz", **w)
    return root


def test_evaluate_a_folder_of_seed_runs_reports_numbers_across_seeds(tmp_path, capsys):
    root = _seed_runs(tmp_path / "runs", seeds=(0, 2, 7))
    flags = [
        "evaluate",
        "--policy",
        f"learned:{root}",
        "--policy",
        "paper",
        "--episodes",
        "6",
        "--max-cycles",
        "300",
        "--quiet",
    ]
    assert main([*flags, "--json", "-"]) == 0
    report = json.loads(capsys.readouterr().out)
    rows = {r["policy"]: r for r in report["results"]}
    assert set(rows) == {f"learned:{root / f'seed_{s}'}" for s in (0, 2, 7)} | {"paper"}
    (g,) = report["across_seeds"]
    assert g["policy"] == f"learned:{root}" and g["formation"] == "double_tetrahedron" and g["seeds"] == [0, 2, 7]
    seed_rows = {s: rows[f"learned:{root / f'seed_{s}'}"] for s in (0, 2, 7)}
    ratio = {s: r["ratio_events_to_convergence"]["mean"] for s, r in seed_rows.items()}
    m = g["metrics"]["ratio_events_to_convergence"]
    assert m["n"] == 3 and m["mean"] == pytest.approx(np.mean(list(ratio.values())), rel=1e-12)
    # (a resample of the smallest seed three times has a mean one ulp off that seed's value: compare to 1e-12)
    assert m["ci95"][0] <= m["mean"] <= m["ci95"][1] and min(ratio.values()) <= m["ci95"][0] + 1e-12
    assert m["ci95"][1] <= max(ratio.values()) and min(ratio.values()) <= m["iqm"] <= max(ratio.values())
    assert m["worst_seed"] == max(ratio, key=ratio.get) and m["worst"] == max(ratio.values())
    assert m["per_start_ci95"] == pytest.approx(
        np.mean([r["ratio_events_to_convergence"]["ci95"] for r in seed_rows.values()])
    )
    assert g["median_seed"] == sorted(ratio, key=ratio.get)[1]
    assert g["all_starts_converged_fraction"] == np.mean([r["converged_fraction"] == 1.0 for r in seed_rows.values()])
    assert g["metrics"]["converged_fraction"]["worst_seed"] in (0, 2, 7)
    assert "bootstrap" in report["protocol"]["across_seeds"]["ci"]
    # The markdown and the CSV carry the same table; the bootstrap is seeded, so a rerun is the same report.
    assert main([*flags, "--markdown", "-", "--csv", str(tmp_path / "r.csv"), "--json", str(tmp_path / "r.json")]) == 0
    md = capsys.readouterr().out
    assert "### Across training seeds" in md and f"**learned:{root}** on double_tetrahedron: 3 seeds (0, 2, 7)" in md
    assert f"median seed by events / paper: **{g['median_seed']}**" in md
    assert json.loads((tmp_path / "r.json").read_text())["across_seeds"] == report["across_seeds"]
    import csv

    table = list(csv.DictReader((tmp_path / "r.csv").open()))
    across = [r for r in table if r["table"] == "across_seeds"]
    assert {r["metric"] for r in across} >= {"converged_fraction", "ratio_events_to_convergence"}
    assert float(next(r for r in across if r["metric"] == "ratio_events_to_convergence")["mean"]) == m["mean"]
    assert len([r for r in table if r["table"] == "policies"]) == 4


def test_a_single_run_folder_keeps_the_per_policy_table_alone(tmp_path, capsys):
    from baselines.learned import SHIPPED_MODEL

    assert (
        main(
            [
                "evaluate",
                "--policy",
                f"learned:{SHIPPED_MODEL}",
                "--episodes",
                "2",
                "--max-cycles",
                "100",
                "--quiet",
                "--json",
                "-",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert "across_seeds" not in report and "across_seeds" not in report["protocol"]
    assert (
        main(["evaluate", "--policy", "never", "--episodes", "2", "--max-cycles", "50", "--quiet", "--csv", "-"]) == 0
    )
    assert capsys.readouterr().out.startswith("policy,formation,")  # (no table column without seed runs)


def test_bootstrap_interval_over_seeds_is_seeded_and_handles_few_or_equal_values():
    from experiments.evaluation.stats import bootstrap_ci

    vals = [0.62, 0.70, 0.65, 0.74, 0.64]
    a = bootstrap_ci(vals, np.random.default_rng(0))
    assert a == bootstrap_ci(vals, np.random.default_rng(0))
    assert min(vals) <= a[0] < np.mean(vals) < a[1] <= max(vals)
    assert bootstrap_ci([0.7], np.random.default_rng(0)) is None
    assert bootstrap_ci([1.0, 1.0, 1.0], np.random.default_rng(0)) == [1.0, 1.0]


def test_median_seed_ranks_a_seed_that_never_converged_last():
    from experiments.evaluation.protocol import across_seeds

    def row(ratio, conv):
        stat = None if ratio is None else {"mean": ratio, "ci95": 0.01, "n": 10}
        return {"converged_fraction": conv, "ratio_events_to_convergence": stat or {"mean": None, "ci95": None}}

    rows = {0: row(0.7, 1.0), 1: row(None, 0.0), 2: row(0.6, 1.0), 3: row(0.9, 0.9), 4: row(0.65, 1.0)}
    out = across_seeds(rows)
    assert out["median_seed"] == 0  # ranks 2 (0.6), 4 (0.65), 0 (0.7), 3 (0.9), 1 (never)
    assert out["all_starts_converged_fraction"] == 0.6
    m = out["metrics"]["ratio_events_to_convergence"]
    assert m["n"] == 4 and m["worst_seed"] == 3 and out["metrics"]["converged_fraction"]["worst_seed"] == 1
    assert out["metrics"]["return"] == {"mean": None, "n": 0}


# ------------------------------------------------------------------ evaluate: hardening (issue 16)
def test_evaluate_warns_when_a_run_was_trained_with_other_env_options(tmp_path, capsys):
    import shutil

    from baselines.learned import SHIPPED_MODEL

    run = tmp_path / "noisy"
    shutil.copytree(SHIPPED_MODEL, run)
    cfg = json.loads((run / "config.json").read_text())
    for kw in cfg["env_kwargs"]:
        kw["sensing_noise"] = 0.002
    (run / "config.json").write_text(json.dumps(cfg))
    flags = ["evaluate", "--policy", f"learned:{run}", "--episodes", "2", "--max-cycles", "100", "--quiet"]
    assert main([*flags, "--json", "-"]) == 0
    captured = capsys.readouterr()
    (line,) = [x for x in captured.err.splitlines() if "warning" in x]
    assert line.startswith("formation-env evaluate: warning: ") and "sensing_noise=0.002 (here 0.0)" in line
    assert json.loads(captured.out)["protocol"]["warnings"] == [line.split("warning: ", 1)[1]]
    assert main([*flags, "--env-option", "sensing_noise=0.002", "--json", "-"]) == 0
    captured = capsys.readouterr()
    assert "warning" not in captured.err and "warnings" not in json.loads(captured.out)["protocol"]
    from experiments.evaluation.protocol import EvalArgs, evaluate

    with pytest.warns(UserWarning, match="off its training conditions"):
        evaluate(EvalArgs(policies=(f"learned:{run}",), episodes=1, max_cycles=20, dt=0.02))


@pytest.mark.parametrize(
    "argv,excerpt",
    [
        (["--dt", "0"], "--dt must be positive and finite, got 0.0"),
        (["--dt", "nan"], "--dt must be positive and finite, got nan"),
        (["--dt", "inf"], "--dt must be positive and finite, got inf"),
        (["--dt", "-0.01"], "--dt must be positive and finite, got -0.01"),
        (["--dt", "1e-8"], "--dt 1e-08 makes the default horizon"),
        (["--dt", "1e-300"], "--dt 1e-300 makes the default horizon"),
        (["--max-cycles", "0"], "--max-cycles must be an integer from 1"),
        (["--max-cycles", "2000000000"], "--max-cycles must be an integer from 1"),
        (["--episodes", "0"], "--episodes must be a positive integer, got 0"),
    ],
)
def test_evaluate_flag_mistakes_are_one_line_naming_the_flag_before_any_work(argv, excerpt, capsys, monkeypatch):
    import experiments.evaluation.protocol as be

    def no_work(*a, **k):
        raise AssertionError("an episode ran")

    monkeypatch.setattr(be, "run_batch", no_work)
    assert main(["evaluate", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("formation-env evaluate: error: ") and excerpt in err, err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_evaluate_refuses_more_episodes_than_memory_holds_before_any_work(capsys, monkeypatch):
    import experiments.evaluation.protocol as be

    monkeypatch.setattr(be, "available_memory", lambda: (8 * 10**9, "test"))
    assert main(["evaluate", "--episodes", "10000000"]) == 2
    err = capsys.readouterr().err
    assert "--episodes 10000000 would need about" in err and "of the 8 GB available (test)" in err
    assert "Traceback" not in err
    ok = int(err.split("; at most ")[1].split()[0])
    assert 10_000 <= ok < 10_000_000  # (the default 100 and thousands fit easily in 4 GB)
    be.plan_evaluation(be.EvalArgs(episodes=ok))
    with pytest.raises(ValueError, match="episodes 400000 would need"):
        be.plan_evaluation(be.EvalArgs(episodes=400_000))


def test_two_folders_of_one_seed_are_refused_not_merged(tmp_path):
    """seed_1 and seed_01 both parse as seed 1: the across-seed table (keyed by seed) would keep one of the two
    runs and drop the other without a word."""
    from experiments.evaluation.protocol import seed_runs

    root = _seed_runs(tmp_path / "runs", seeds=(0, 1))
    (root / "seed_1").rename(root / "seed_01")
    assert seed_runs(root) == [(0, root / "seed_0"), (1, root / "seed_01")]
    _seed_runs(root, seeds=(1,), shifts=(0.0,))
    with pytest.raises(ValueError, match=r"seed_01.*seed_1.*both"):
        seed_runs(root)


def test_only_ascii_digits_name_a_seed_folder(tmp_path):
    from experiments.evaluation.protocol import seed_runs

    root = _seed_runs(tmp_path / "runs", seeds=(0,))
    (root / "seed_\u0661").mkdir()  # (ARABIC-INDIC DIGIT ONE: \d matches it, train never writes it)
    assert seed_runs(root) == [(0, root / "seed_0")]


@pytest.mark.parametrize("episodes", [10**12, 10**20])
def test_evaluate_refuses_a_huge_episode_count_before_listing_its_seeds(episodes, capsys):
    """The memory check comes before the seeds are listed: 10**12 seeds as a Python list is a MemoryError traceback
    (and 10**9 tens of GB: an OOM kill, not tried here), 10**20 an OverflowError traceback."""
    assert main(["evaluate", "--policy", "paper", "--episodes", str(episodes)]) == 2
    err = capsys.readouterr().err
    assert f"--episodes {episodes} would need about" in err and err.count("\n") == 1, err


def test_an_integer_option_at_training_matches_the_same_number_as_a_float(tmp_path):
    """damping=1 in config.json and --env-option damping=1.0 are one setting: no 'off its training conditions'."""
    import shutil

    from baselines.learned import SHIPPED_MODEL, LearnedPolicy
    from experiments.evaluation.protocol import EvalArgs, env_kwargs_for, option_mismatch

    run = tmp_path / "double"
    shutil.copytree(SHIPPED_MODEL, run)
    cfg = json.loads((run / "config.json").read_text())
    for kw in cfg["env_kwargs"]:
        kw.update(dynamics="double", damping=1)
    (run / "config.json").write_text(json.dumps(cfg))
    policy = LearnedPolicy(run)

    def note(*options):
        return option_mismatch(policy, env_kwargs_for(EvalArgs(env_options=options), "double_tetrahedron"))

    assert note("dynamics=double", "damping=1.0") is None and note("dynamics=double", "damping=1") is None
    assert "damping=1.0 (here 2.0)" in note("dynamics=double", "damping=2")
    assert "dynamics" in note("damping=1")


# ------------------------------------------------------------------ review of the hardening
def test_train_refuses_seed_and_seeds_also_at_seed_0(tmp_path, capsys, monkeypatch):
    """`--seed 0 --seeds 1 2` was accepted silently: the check compared seed with its default, 0."""
    import experiments.training as bt

    trained = []
    monkeypatch.setattr(bt, "train", trained.append)  # (no training: what it would train is recorded)
    assert main(["train", "--seed", "0", "--seeds", "1", "2", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("formation-env train: error: give --seed (0) or --seeds (1 2), not both")
        and err.count("\n") == 1
    ), err
    pytest.importorskip("stable_baselines3")  # (the CLI checks it before training)
    assert main(["train", "--seeds", "1", "2", "--out", str(tmp_path / "b")]) == 0
    assert main(["train", "--seed", "7", "--out", str(tmp_path / "c")]) == 0
    assert main(["train", "--out", str(tmp_path / "d")]) == 0
    assert [(t.seed, t.seeds) for t in trained] == [(0, (1, 2)), (7, ()), (TrainArgs.seed, ())]


def test_evaluate_plans_once_and_loads_each_policy_once(capsys, monkeypatch):
    """The command line planned (every policy loaded) and then evaluate() planned again."""
    import baselines.learned as bl
    import baselines.specs as bs
    import experiments.evaluation.protocol as be

    plans, loads = [], []
    real_plan = be.plan_evaluation

    def plan(args):
        plans.append(args)
        return real_plan(args)

    class Counted(bl.LearnedPolicy):
        def __init__(self, *a, **k):
            loads.append(a)
            super().__init__(*a, **k)

    monkeypatch.setattr(be, "plan_evaluation", plan)
    monkeypatch.setattr(bs, "LearnedPolicy", Counted)  # (policy specs build the learned policies)
    assert (
        main(
            [
                "evaluate",
                "--policy",
                "paper",
                "--policy",
                f"learned:{bl.SHIPPED_MODEL}",
                "--episodes",
                "2",
                "--max-cycles",
                "20",
                "--quiet",
                "--json",
                "-",
            ]
        )
        == 0
    )
    assert len(plans) == 1 and len(loads) == 1
    assert [r["policy"] for r in json.loads(capsys.readouterr().out)["results"]] == [
        "paper",
        f"learned:{bl.SHIPPED_MODEL}",
    ]
    ev = be.EvalArgs(policies=("paper",), episodes=1, max_cycles=5)
    with pytest.raises(ValueError, match="plan must be plan_evaluation"):
        be.evaluate(ev, plan=real_plan(be.EvalArgs(policies=("paper",), episodes=1, max_cycles=5)))
