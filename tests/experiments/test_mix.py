"""One policy for every formation: training on a mix of library shapes and random families, in dimensionless time
(``--dtau``, ``--mix-sizes``), and its evaluation on formations never trained on."""

import json
import warnings

import numpy as np
import pytest
from conftest import random_run_folder

from baselines import LearnedPolicy
from baselines.rollout import run_batch
from experiments.evaluation.protocol import EvalArgs, env_kwargs_for, evaluate, option_mismatch, step_for
from experiments.training import TrainArgs, args_from_config, env_kwargs_of
from experiments.training.args import MIX_SIZE_RANGE, TRAIN_FORMATION_SEEDS, training_formations
from formation_cli import main
from formation_env.core import resolve_formation

#: The smoke training's parts: two library shapes (2-D and 3-D) and two random families.
MIX = ("square", "double_tetrahedron", "random_2d:4:*", "random_3d:5:*")
#: A random formation never trained on (formation seeds from TRAIN_FORMATION_SEEDS' end on are held out).
UNSEEN = "random_3d:6:1000003"


def _quiet(**kw):
    return TrainArgs(progress=False, verbose=0, **kw)


# ----------------------------------------------------------------- arguments
def test_mix_sizes_add_both_families_after_the_formations():
    args = _quiet(formations=("square", "random_3d:7:*"), mix_sizes=(4, 12))
    assert training_formations(args) == ["square", "random_3d:7:*", "random_2d:4:*", "random_3d:4:*"] + [
        "random_2d:12:*",
        "random_3d:12:*",
    ]
    assert TRAIN_FORMATION_SEEDS == (0, 999_999) and MIX_SIZE_RANGE == (4, 20)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(mix_sizes=(3,)), ValueError, "mix_sizes must be from 4 to 20 agents, got 3"),
        (dict(mix_sizes=(8, 21)), ValueError, "mix_sizes must be from 4 to 20 agents, got 21"),
        (dict(mix_sizes=(4.5,)), TypeError, "mix_sizes must be integers .*got 4.5"),
        (dict(mix_sizes=(True,)), TypeError, "mix_sizes must be integers"),
        (dict(mix_sizes=(6, 6)), ValueError, "mix_sizes must all differ"),
        (dict(mix_copies=0), ValueError, "mix_copies must be a positive integer, got 0"),
        (dict(formations=("random_2d:3:*",)), ValueError, "'random_2d:3:\\*' must have from 4 to 20 agents .*got 3"),
        (dict(formations=("random_3d:30:*",)), ValueError, "must have from 4 to 20 agents .*got 30"),
        (dict(formations=("random_5d:8:*",)), ValueError, "bad formation family 'random_5d:8:\\*'"),
        (dict(formations=("random_2d:x:*",)), ValueError, "N must be an integer, got 'x'"),
        (
            dict(formations=("random_2d:4:*",), mix_sizes=(4,)),
            ValueError,
            "random_2d:4:\\* is given twice .*mix_sizes",
        ),
        (dict(dtau=-0.01), ValueError, "dtau must be non-negative and finite"),
        (dict(dtau=float("nan")), ValueError, "dtau must be non-negative and finite"),
        (dict(dtau="0.04"), TypeError, "dtau must be a number"),
        (dict(dtau=0.04, dt=0.02), ValueError, "give dt \\(0.02\\) or dtau \\(0.04\\), not both"),
        (dict(dtau=2e6), ValueError, "dt must be at most MAX_STEP_UNITS"),  # (the environment's own check, now)
        (dict(mix_sizes=(4,), backend="rllib"), ValueError, "train on backend='sb3' only"),
    ],
)
def test_mix_fields_are_checked_at_construction(kwargs, error, match):
    with pytest.raises(error, match=match):
        _quiet(**kwargs)


def test_dtau_gives_each_formation_its_dt():
    args = _quiet(dtau=0.04, formations=MIX)
    for spec in ("double_tetrahedron", "hexagon", "random_3d:12:1000001"):
        kw = env_kwargs_of(args, spec)
        assert kw["dt"] * resolve_formation(spec).time_unit == pytest.approx(0.04, rel=1e-12)
    assert env_kwargs_of(args, "double_tetrahedron")["dt"] == pytest.approx(0.01)  # (time unit 4)
    assert "dt" not in env_kwargs_of(args, "random_2d:4:*")  # (each member has its own)
    assert env_kwargs_of(_quiet(formations=MIX), "random_2d:4:*")["dt"] == 0.01  # (no dtau: --dt for all)
    assert env_kwargs_of(_quiet(), "hexagon")["dt"] == 0.01
    ev = EvalArgs(dtau=0.04)
    for spec in ("double_tetrahedron", "hexagon"):
        f = resolve_formation(spec)
        kw = env_kwargs_for(ev, f)
        assert kw["dt"] == step_for(ev, f) and kw["dt"] * f.time_unit == pytest.approx(0.04, rel=1e-12)
        assert kw["max_cycles"] == 1200  # (HORIZON_UNITS = 48 of dimensionless time, whatever the formation)
    with pytest.raises(ValueError, match="give dt \\(0.02\\) or dtau \\(0.04\\), not both"):
        EvalArgs(dtau=0.04, dt=0.02)
    with pytest.raises(ValueError, match="dtau must be non-negative"):
        EvalArgs(dtau=-1.0)


def test_the_cli_takes_mix_sizes_dtau_and_family_specs(tmp_path, capsys, monkeypatch):
    import experiments.training as bt

    trained = []
    monkeypatch.setattr(bt, "train", trained.append)  # (no training: what it would train is recorded)
    flags = ["train", "--formations", "square", "random_3d:6:*", "--mix-sizes", "4", "8", "--mix-copies", "3"]
    assert main([*flags, "--dtau", "0.04", "--out", str(tmp_path / "r")]) == 0
    (args,) = trained
    assert args.mix_sizes == (4, 8) and args.mix_copies == 3 and args.dtau == 0.04
    assert args.formations == ("square", "random_3d:6:*")
    assert main(["train", "--mix-sizes", "2", "--out", str(tmp_path / "s")]) == 2
    assert "--mix-sizes must be from 4 to 20 agents, got 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--mix-sizes", "4.5", "--out", str(tmp_path / "s")])
    assert "--mix-sizes: invalid int value: '4.5'" in capsys.readouterr().err


# ----------------------------------------------------------------- evaluation at the training's dtau
def _dtau_run(path, dtau):
    """A random-weight run folder whose config says it was trained at ``dtau`` (0: at dt = 0.01 s)."""
    run = random_run_folder(path, env_kwargs=[{"formation": "double_tetrahedron", "dt": 0.01}])
    cfg = json.loads((run / "config.json").read_text())
    cfg["args"] = {"dtau": dtau, "dt": 0.01}
    (run / "config.json").write_text(json.dumps(cfg))
    return LearnedPolicy(run)


def test_option_mismatch_compares_a_dtau_run_by_its_dimensionless_step(tmp_path):
    by_dtau, by_dt = _dtau_run(tmp_path / "tau", 0.04), _dtau_run(tmp_path / "dt", 0.0)

    def note(policy, spec, **ev):
        return option_mismatch(policy, env_kwargs_for(EvalArgs(**ev), spec))

    for spec in ("double_tetrahedron", "hexagon", "icosahedron", "random_3d:20:1000001"):
        assert note(by_dtau, spec, dtau=0.04) is None, spec
    assert note(by_dtau, "double_tetrahedron") is None  # (0.01 s there is a step of 0.04: the same)
    assert "dtau=0.04 (here dt * mean(d_k^2) = 0.01)" in note(by_dtau, "hexagon", dtau=0.01)
    assert "dtau=0.04 (here dt * mean(d_k^2) =" in note(by_dtau, "hexagon")  # (hexagon's time unit is not 4)
    assert note(by_dt, "double_tetrahedron", dtau=0.04) is None  # (dt 0.01 s, as trained)
    assert "dt=0.01 (here 0.0" in note(by_dt, "hexagon", dtau=0.04)


# ----------------------------------------------------------------- a smoke training on a mix
@pytest.fixture(scope="module")
def mix_run(tmp_path_factory):
    """A tiny PPO training on MIX at dtau 0.04 (short episodes from near the shape, so that every part ends some
    in the budget and the library shapes converge in some)."""
    pytest.importorskip("stable_baselines3")
    from experiments.training import train

    out = tmp_path_factory.mktemp("mix") / "run"
    args = _quiet(
        formations=MIX,
        dtau=0.04,
        timesteps=4000,
        copies=2,
        mix_copies=2,
        n_steps=64,
        batch_size=512,
        n_epochs=4,
        net_arch=(16, 16),
        max_cycles=60,
        init_noise=0.05,
        out=str(out),
    )
    return train(args)


def test_a_mix_run_records_its_formation_seeds_dtau_and_per_family_logs(mix_run):
    cfg = json.loads((mix_run / "config.json").read_text())
    assert cfg["formation_seeds"] == {"first": 0, "last": 999_999} and cfg["dtau"] == 0.04
    assert cfg["args"]["dtau"] == 0.04 and cfg["args"]["formations"] == list(MIX)
    assert [kw["formation"] for kw in cfg["env_kwargs"]] == list(MIX)
    assert cfg["env_kwargs"][1]["dt"] == pytest.approx(0.01) and "dt" not in cfg["env_kwargs"][2]
    assert cfg["training_seeds"] == {"first": 0, "last": 7}  # (2 copies of each of the 4 parts)
    again = args_from_config(mix_run)  # (what a retrain from the folder trains)
    assert again.formations == MIX and again.dtau == 0.04 and again.mix_sizes == ()
    header = set((mix_run / "progress.csv").read_text().splitlines()[0].split(","))
    for family in ("square", "double_tetrahedron", "random_2d", "random_3d"):
        assert f"trigger/{family}/converged_fraction" in header, family
    assert {"trigger/converged_fraction", "trigger/events_to_convergence", "trigger/convergence_time"} <= header
    for family in ("square", "double_tetrahedron"):
        assert {f"trigger/{family}/events_to_convergence", f"trigger/{family}/convergence_time_units"} <= header


@pytest.mark.numerics  # (a training's outcome: the margin below holds whatever the CPU's roundoff)
def test_a_mix_run_moved_and_evaluates_on_an_unseen_formation_at_its_dtau(mix_run, tmp_path):
    """The weights moved from PPO's initial ones (the same seed, network and observation build them) and the
    policy fires far less than at initialisation on an unseen random formation (measured here: 68 events per agent
    in 100 steps at initialisation, 5.7 after the 4000 steps); evaluate runs it there without a mismatch warning."""
    from stable_baselines3 import PPO

    from experiments.training import export_actor
    from formation_env.sb3 import SB3FormationVecEnv

    untrained = PPO(
        "MlpPolicy",
        SB3FormationVecEnv(1, observation="invariant"),
        seed=0,
        policy_kwargs=dict(net_arch=[16, 16]),
        device="cpu",
    )
    init = export_actor(untrained)
    start = random_run_folder(tmp_path / "init", hidden=(16, 16))
    np.savez(start / "policy.npz", **init)
    with np.load(mix_run / "policy.npz") as w:
        assert sorted(w.files) == sorted(init) and not np.array_equal(w["W0"], init["W0"])
    kw = env_kwargs_for(EvalArgs(dtau=0.04, max_cycles=100), UNSEEN)
    seeds = range(3_000_000, 3_000_010)

    def events(policy) -> float:
        return float(np.mean([np.mean(m["events_per_agent"]) for m in run_batch(policy, seeds, **kw)]))

    assert events(LearnedPolicy(mix_run)) < 0.5 * events(LearnedPolicy(start))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # (a mismatch warning would fail here)
        report = evaluate(
            EvalArgs(policies=(f"learned:{mix_run}", "paper"), formations=(UNSEEN,), episodes=2, dtau=0.04)
        )
    assert report["protocol"]["dtau"] == 0.04 and "warnings" not in report["protocol"]
    (row,) = [r for r in report["results"] if r["policy"].startswith("learned")]
    assert row["formation"] == UNSEEN and row["horizon_s"] == pytest.approx(
        1200 * step_for(EvalArgs(dtau=0.04), UNSEEN)
    )


def test_the_markdown_states_the_dimensionless_step_not_a_dt_it_did_not_use():
    from experiments.evaluation.protocol import EvalArgs, evaluate
    from formation_cli.evaluate import markdown

    report = evaluate(EvalArgs(policies=("paper",), formations=("hexagon",), episodes=2, dtau=0.08, max_cycles=50))
    text = markdown(report)
    assert "dtau = 0.08" in text and "dt = 0.01 s" not in text
    assert "dt = 0.01 s" in markdown(evaluate(EvalArgs(policies=("paper",), episodes=2, max_cycles=50)))
