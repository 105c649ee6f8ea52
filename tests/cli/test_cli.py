"""The formation-env command line."""

import json

import matplotlib.image
import pytest

from formation_cli import main


def test_rollout_prints_metrics_and_writes_png(tmp_path, capsys):
    out = tmp_path / "frame.png"
    assert main(["rollout", "--formation", "hexagon", "--max-cycles", "40", "--out", str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["events_per_agent"] == [40] * 6
    img = matplotlib.image.imread(out)
    assert img.shape[0] == 480 and img.shape[1] == 960


def test_rollout_random_3d(tmp_path, capsys):
    out = tmp_path / "r.png"
    assert (
        main(
            [
                "rollout",
                "--formation",
                "random_3d",
                "--n",
                "7",
                "--actions",
                "random",
                "--max-cycles",
                "20",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "events_per_agent" in capsys.readouterr().out and out.exists()


def test_bad_cli_input_is_a_clear_error(capsys, tmp_path):
    assert main(["rollout", "--dt", "-1", "--out", str(tmp_path / "x.png")]) == 2
    assert "dt must be positive" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["rollout", "--actions", "sometimes"])


def test_simulate_json_has_design_metric_names(capsys):
    assert main(["simulate", "--trigger", "modified", "--horizon", "1.0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "events_per_agent",
        "events_to_convergence",
        "convergence_time",
        "min_inter_event_time",
        "final_error_norm",
        "centroid_drift",
        "control_effort",
        "event_times",
    ):
        assert key in out
    assert [len(t) for t in out["event_times"]] == out["events_per_agent"]


def test_simulate_table_and_perturbed_2d(capsys):
    assert (
        main(
            [
                "simulate",
                "--formation",
                "hexagon",
                "--init",
                "perturbed",
                "--noise",
                "0.1",
                "--trigger",
                "centralized",
                "--gamma",
                "0.5",
                "--horizon",
                "1",
            ]
        )
        == 0
    )
    assert "centralized trigger on hexagon" in capsys.readouterr().out
    assert main(["simulate", "--trigger", "centralized", "--a", "0.3"]) == 2
    assert "takes ['gamma'], not --a" in capsys.readouterr().err


def test_reproduce_writes_figures_and_claims(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--horizon", "1.5"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {
        "fig2_trajectories_centralized.png",
        "fig3_errors_centralized.png",
        "fig4_staleness_centralized.png",
        "fig5_trajectories_distributed.png",
        "fig6_distributed.png",
        "fig7_modified.png",
        "claims.md",
        "claims.json",
    } <= names
    claims = json.loads((tmp_path / "claims.json").read_text())["claims"]
    assert {c["claim"] for c in claims} == {
        "exponential convergence",
        "centroid",
        "positive minimum inter-event time (no Zeno)",
        "SE(d) invariance",
    }
    assert all(c["holds"] for c in claims)
    assert matplotlib.image.imread(tmp_path / "fig6_distributed.png").shape[2] in (3, 4)


# ------------------------------------------------------------ user mistakes: exit 2, one line, no traceback
from formation_cli import COMMANDS  # noqa: E402


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert f"usage: formation-env {command}" in capsys.readouterr().out


def _mistakes(tmp):
    """(argv, excerpt of the message) for user mistakes; files are set up in ``tmp``."""
    (tmp / "adir").mkdir()
    (tmp / "afile").write_text("x")
    (tmp / "bad.json").write_text('{"dim": 2, "edges": [[0, 1]')
    (tmp / "list.json").write_text("[1, 2]")
    png = str(tmp / "r.png")
    d, f = str(tmp / "adir"), str(tmp / "afile")
    return [
        (["rollout", "--formation", d, "--out", png], f"--formation {d!r} is a directory"),
        (["simulate", "--formation", d], f"--formation {d!r} is a directory"),
        (["rollout", "--formation", str(tmp / "nope.json"), "--out", png], "nope.json' does not exist"),
        (["simulate", "--formation", str(tmp / "bad.json")], "bad.json is not valid JSON"),
        (["simulate", "--formation", str(tmp / "list.json")], "must hold a JSON object, got list"),
        (["evaluate", "--formation", d, "--policy", "never", "--episodes", "1"], "Is a directory"),
        (["rollout", "--formation", "hexagon", "--n", "7", "--out", png], "n=7 applies only to random_2d"),
        (["simulate", "--formation", "double_tetrahedron", "--n", "4"], "n=4 applies only to random_2d"),
        (["simulate", "--formation", "random_3d:6", "--n", "4"], "--n 4 applies only to random_2d / random_3d"),
        (["simulate", "--formation", "hexagon", "--formation-seed", "1"], "--formation-seed applies only"),
        (["rollout", "--out", str(tmp / "r.txt")], "unknown extension '.txt'"),
        (["rollout", "--out", str(tmp / "r.tif")], "unknown extension '.tif'"),
        (["rollout", "--out", d], "unknown extension"),
        (["rollout", "--out", f + "/r.png"], "is a file, not a directory"),
        (["rollout", "--p", "nan", "--out", png], "--p must be a probability in [0, 1], got nan"),
        (["reproduce", "--out", f], f"--out {f!r}: {f!r} is a file, not a directory"),
        (["reproduce", "--out", str(tmp / "o"), "--horizon", "0"], "--horizon must be positive and finite, got 0.0"),
        (["compare-sampled", "--dt", "0"], "--dt must be positive and finite, got 0.0"),
        (["compare-sampled", "--dt", "-0.01"], "--dt must be positive and finite, got -0.01"),
        (["compare-sampled", "--dt", "0.01", "nan"], "--dt must be positive and finite, got nan"),
        (["compare-sampled", "--horizon", "inf"], "--horizon must be positive and finite, got inf"),
        (["evaluate", "--policy", "bogus", "--episodes", "1"], "unknown policy 'bogus'"),
        (["evaluate", "--policy", f"learned:{tmp / 'norun'}", "--episodes", "1"], "norun"),
        (["evaluate", "--policy", "never", "--episodes", "1", "--json", f + "/x.json"], "is a file, not a directory"),
        (["evaluate", "--policy", "never", "--episodes", "1", "--csv", d], f"--csv {d!r} is a directory"),
        (["evaluate", "--policy", "never", "--episodes", "1", "--plot", f], f"--plot {f!r}"),
        (["evaluate", "--policy", "never", "--episodes", "1", "--init-noise", "nan"], "--init-noise must be"),
        (["rollout", "--dt", "nan", "--out", png], "dt must be positive and finite, got nan"),
        (["train", "--out", f + "/run", "--timesteps", "10"], "is not writable"),
        (["train", "--dt", "0", "--out", str(tmp / "run")], "dt must be positive"),
        (["compare-sampled", "--dt", "1e-300"], "is 3e+300 steps, more than the environment's MAX_CYCLES"),
        (["compare-sampled", "--dt", "10", "--horizon", "1"], "--dt 10.0 is longer than --horizon 1.0"),
        (["rollout", "--formation", "bogus", "--out", str(tmp / "new" / "deeper" / "r.png")], "bogus"),
        (["evaluate", "--formation", "bogus", "--json", str(tmp / "e_new" / "e.json")], "bogus"),
    ]


def test_user_mistakes_are_one_line_errors_before_any_work(tmp_path, capsys):
    for argv, excerpt in _mistakes(tmp_path):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith(f"formation-env {argv[0]}: error: ") and excerpt in err, (argv, err)
        assert "Traceback" not in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "r.png").exists() and not (tmp_path / "run").exists()  # no work, no output
    # Folders an output check created are removed again when the command then fails.
    assert not (tmp_path / "new").exists() and not (tmp_path / "e_new").exists() and not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["rollout", "simulate", "reproduce", "evaluate", "soak"])
@pytest.mark.parametrize("value", ["-3", "x", "1.5"])
def test_a_bad_seed_flag_is_named(command, value, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--seed", value])
    assert exit_.value.code == 2
    assert f"argument --seed: must be a non-negative integer, got {value!r}" in capsys.readouterr().err.replace(
        "got -3", "got '-3'"
    )


def test_a_numerical_failure_keeps_its_traceback(monkeypatch):
    """numpy's LinAlgError is a ValueError, but a bug or a numerical failure, not a user mistake."""
    import numpy as np

    import formation_cli.simulate as sim

    def broken(args):
        np.linalg.inv(np.zeros((2, 2)))

    monkeypatch.setattr(sim, "run", broken)
    with pytest.raises(np.linalg.LinAlgError):
        main(["simulate"])


def test_an_oserror_about_a_file_the_user_did_not_name_keeps_its_traceback(monkeypatch, tmp_path):
    """A bug (e.g. a missing package file) must not be reported as a user mistake."""
    import formation_cli.simulate as sim

    def broken(args):
        open(tmp_path / "not_given" / "data.npz")

    monkeypatch.setattr(sim, "run", broken)
    with pytest.raises(FileNotFoundError):
        main(["simulate"])


def test_python_dash_m_runs_the_command_line():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "formation_cli", "simulate", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "usage: formation-env simulate" in out.stdout
