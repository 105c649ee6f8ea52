"""Numbers across training seeds (train --seeds, evaluate over a folder of seed runs) and the hardening of
train / evaluate (run folders not overwritten silently, env options recorded, flags named, caps on size)."""

import json
from pathlib import Path

import numpy as np
import pytest

from baselines.train import TrainArgs, available_cores
from formation_cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sb3():
    return pytest.importorskip("stable_baselines3")


def _tiny(out, **kw):
    base = dict(formations=("triangle",), timesteps=1500, copies=2, n_steps=32, batch_size=96, n_epochs=1,
                net_arch=(8,), out=str(out), progress=False, verbose=0)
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
    from baselines.train import train

    root = train(_tiny(tmp_path / "seeds", seeds=(3, 5), workers=min(2, available_cores())))
    assert root == tmp_path / "seeds" and sorted(p.name for p in root.iterdir()) == ["seed_3", "seed_5"]
    sequential = train(_tiny(tmp_path / "sequential", seeds=(5,)))
    for s in (3, 5):
        alone = train(_tiny(tmp_path / f"alone_{s}", seed=s))
        _assert_same_run(root / f"seed_{s}", alone)
    _assert_same_run(sequential / "seed_5", root / "seed_5")
    cfg = json.loads((root / "seed_3" / "config.json").read_text())
    assert cfg["args"]["seed"] == 3 and not {"seeds", "workers", "overwrite"} & set(cfg["args"])
    assert not np.array_equal(np.load(root / "seed_3" / "policy.npz")["W0"],
                              np.load(root / "seed_5" / "policy.npz")["W0"])


def test_train_cli_seeds_prints_one_progress_line_per_seed_and_tenth(sb3, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["train", "--formations", "triangle", "--timesteps", "1500", "--copies", "2", "--n-steps", "32",
                 "--batch-size", "96", "--n-epochs", "1", "--net-arch", "8", "--seeds", "0", "1",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for s in (0, 1):
        assert (out / f"seed_{s}" / "policy.npz").is_file()
        assert f"train [seed {s}]: 100% (" in text and f"train [seed {s}]: 10% (" in text
        assert f"-> {out / f'seed_{s}'}" in text
    assert "| time/" not in text  # (SB3's stdout tables would interleave between seeds)


@pytest.mark.parametrize("kwargs,match", [
    (dict(seeds=(1, 1)), r"seeds must not repeat a seed, got \[1, 1\]"),
    (dict(seeds=(-1,)), r"seeds must be integers in \[0, 2\*\*32\), got -1"),
    (dict(seeds=(1.5,)), r"seeds must be integers"),
    (dict(seeds=(1, 2), seed=4), r"give seed \(4\) or seeds \(\[1, 2\]\), not both"),
    (dict(workers=0), r"workers must be a positive integer, got 0"),
    (dict(workers=2), r"workers \(2\) trains several seeds at once: give seeds too"),
    (dict(seeds=(0, 1), workers=10**6), r"workers must be at most this machine's \d+ cores, got 1000000"),
    (dict(backend="rllib", seeds=(0, 1), workers=2), r"workers applies to backend='sb3' only"),
    (dict(backend="rllib", num_env_runners=10**6), r"num_env_runners must be at most this machine's \d+ cores"),
    (dict(overwrite="yes"), r"overwrite must be True or False"),
])
def test_seed_worker_and_runner_fields_are_refused_at_construction(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        TrainArgs(**kwargs)


def test_runner_and_worker_caps_follow_the_cores(monkeypatch):
    import baselines.train as bt

    monkeypatch.setattr(bt, "available_cores", lambda: 4)
    TrainArgs(backend="rllib", num_env_runners=4)
    TrainArgs(seeds=(0, 1, 2, 3), workers=4)
    with pytest.raises(ValueError, match="at most this machine.s 4 cores for a local Ray, got 5"):
        TrainArgs(backend="rllib", num_env_runners=5)
    TrainArgs(backend="rllib", num_env_runners=5, ray_address="auto")  # (a cluster brings its own CPUs)


# ------------------------------------------------------------------ train --out over a run (issue 16, item 8)
def test_train_refuses_a_non_empty_out_unless_overwrite_which_clears_only_the_runs_files(sb3, tmp_path, capsys):
    from baselines.train import train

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
    assert main(["train", "--formations", "triangle", "--timesteps", "200", "--seeds", "0", "1", "2",
                 "--out", str(root)]) == 2
    err = capsys.readouterr().err
    assert f"--out {str(root / 'seed_2')!r} is not empty (progress.csv)" in err
    assert not (root / "seed_0").exists() and not (root / "seed_1").exists()  # no seed trained before the check
    # A folder that is one run is not a folder of seed runs (the run would hide them from evaluate), and back.
    single = tmp_path / "single"
    single.mkdir()
    (single / "policy.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="holds a run .*policy.npz.* would hide them from evaluate"):
        from baselines.train import check_folders

        check_folders(_tiny(single, seeds=(0,)))
    (root / "seed_2" / "config.json").write_text("{}")
    with pytest.raises(ValueError, match=r"holds seed runs \(seed_2\)"):
        check_folders(_tiny(root, overwrite=True))
