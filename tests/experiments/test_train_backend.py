"""``train``'s backend fields and ``learned:PATH`` of an RLlib checkpoint folder (the main venv: no ray needed)."""

import importlib.util
import json
import shutil

import numpy as np
import pytest

from baselines.learned import SHIPPED_MODEL, LearnedPolicy
from experiments.training import TrainArgs
from formation_cli import main

HAS_RAY = importlib.util.find_spec("ray") is not None
HAS_BENCHMARL = importlib.util.find_spec("benchmarl") is not None


@pytest.mark.parametrize(
    "kwargs,error,match",
    [
        (dict(backend="ray"), ValueError, r"backend must be one of sb3, rllib, benchmarl, got 'ray'"),
        (
            dict(backend="rllib", num_env_runners=-1),
            ValueError,
            r"num_env_runners must be a non-negative integer, got -1",
        ),
        (dict(backend="rllib", envs_per_runner=1.5), ValueError, r"envs_per_runner must be a non-negative integer"),
        (dict(backend="rllib", ray_address=6379), TypeError, r"ray_address must be a string"),
        (
            dict(num_env_runners=2),
            ValueError,
            r"num_env_runners applies to backend='rllib' only, got 2 with backend='sb3'",
        ),
        (dict(ray_address="auto"), ValueError, r"ray_address applies to backend='rllib' only"),
        (dict(algorithm="qmix"), ValueError, r"algorithm applies to backend='benchmarl' only .* backend='sb3'"),
        (dict(backend="rllib", algorithm="mappo"), ValueError, r"algorithm applies to backend='benchmarl' only"),
        (dict(backend="benchmarl", algorithm="ppo"), ValueError, r"algorithm must be one of mappo, ippo, qmix, vdn, "),
        (dict(backend="benchmarl", algorithm=3), TypeError, r"algorithm must be a string, got 3"),
        (
            dict(backend="benchmarl", formations=("triangle", "square")),
            ValueError,
            r"backend='benchmarl' trains on one formation .* got triangle, square",
        ),
        (dict(backend="benchmarl", mix_sizes=(4,)), ValueError, r"backend='benchmarl' trains on one formation"),
        (dict(backend="benchmarl", formations=("random_2d:6:*",)), ValueError, r"train on backend='sb3' only"),
        (dict(backend="benchmarl", lr_schedule="linear"), ValueError, r"constant learning rate only"),
        (dict(backend="benchmarl", num_env_runners=1), ValueError, r"num_env_runners applies to backend='rllib'"),
    ],
)
def test_backend_fields_are_checked_by_name(kwargs, error, match):
    with pytest.raises(error, match=match):
        TrainArgs(**kwargs)


@pytest.mark.parametrize("algorithm", ["mappo", "ippo", "qmix", "vdn", "iql", "masac", "isac"])
def test_benchmarl_takes_each_algorithm(algorithm):
    args = TrainArgs(backend="benchmarl", algorithm=algorithm, formations=("hexagon",))
    assert (args.backend, args.algorithm, args.formations) == ("benchmarl", algorithm, ("hexagon",))


def test_benchmarl_trains_mappo_unless_told_otherwise_and_records_it():
    from experiments.training import recorded_args

    args = TrainArgs(backend="benchmarl")
    assert args.algorithm == "mappo" and recorded_args(args)["algorithm"] == "mappo"
    assert TrainArgs().algorithm == ""  # (sb3 and rllib train PPO: no algorithm)


def test_benchmarl_fields_reach_the_cli():
    import argparse

    from formation_cli.common import add_dataclass_arguments, dataclass_from_args

    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, TrainArgs)
    args = dataclass_from_args(TrainArgs, p.parse_args(["--backend", "benchmarl", "--algorithm", "qmix"]))
    assert (args.backend, args.algorithm) == ("benchmarl", "qmix")


@pytest.mark.skipif(HAS_BENCHMARL, reason="checks the message shown when benchmarl is missing")
def test_benchmarl_training_without_benchmarl_says_how_to_install_it(capsys, tmp_path):
    argv = ["train", "--backend", "benchmarl", "--timesteps", "10", "--out", str(tmp_path / "run")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "needs BenchMARL" in err and "benchmarl]" in err and not (tmp_path / "run").exists()


def test_rllib_fields_reach_the_cli():
    import argparse

    from formation_cli.common import add_dataclass_arguments, dataclass_from_args

    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, TrainArgs)
    args = dataclass_from_args(
        TrainArgs,
        p.parse_args(
            ["--backend", "rllib", "--num-env-runners", "2", "--envs-per-runner", "8", "--ray-address", "auto"]
        ),
    )
    assert (args.backend, args.num_env_runners, args.envs_per_runner, args.ray_address) == ("rllib", 2, 8, "auto")


@pytest.mark.skipif(HAS_RAY, reason="checks the message shown when ray is missing")
@pytest.mark.parametrize(
    "argv", [["train", "--backend", "rllib", "--timesteps", "10"], ["bench", "--section", "rllib"]]
)
def test_rllib_commands_without_ray_say_how_to_install_it(argv, capsys, tmp_path):
    assert main(argv + (["--out", str(tmp_path / "run")] if argv[0] == "train" else [])) == 2
    err = capsys.readouterr().err
    assert "needs Ray RLlib" in err and "[rllib" in err


def _fake_rllib_run(tmp_path, checkpoint="checkpoint"):
    run = tmp_path / "run"
    shutil.copytree(SHIPPED_MODEL, run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["checkpoint"] = checkpoint
    (run / "config.json").write_text(json.dumps(cfg))
    (run / "checkpoint").mkdir()
    (run / "checkpoint" / "rllib_checkpoint.json").write_text("{}")
    return run


def test_learned_path_may_name_the_runs_checkpoint_folder(tmp_path):
    run = _fake_rllib_run(tmp_path)
    a, b = LearnedPolicy(run / "checkpoint"), LearnedPolicy(run)
    assert a.path == b.path == run
    for (wa, ba), (wb, bb) in zip(a.layers, b.layers):
        np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(ba, bb)


def test_a_folder_inside_a_run_that_is_not_its_checkpoint_is_refused(tmp_path):
    run = _fake_rllib_run(tmp_path, checkpoint="elsewhere")
    with pytest.raises(ValueError, match=r"is not a run folder: config.json is missing"):
        LearnedPolicy(run / "checkpoint")
