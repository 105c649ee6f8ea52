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
    assert main(["rollout", "--formation", "random_3d", "--n", "7", "--actions", "random", "--max-cycles", "20",
                 "--out", str(out)]) == 0
    assert "events_per_agent" in capsys.readouterr().out and out.exists()


def test_bad_cli_input_is_a_clear_error(capsys, tmp_path):
    assert main(["rollout", "--dt", "-1", "--out", str(tmp_path / "x.png")]) == 2
    assert "dt must be positive" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["rollout", "--actions", "sometimes"])


def test_simulate_json_has_design_metric_names(capsys):
    assert main(["simulate", "--trigger", "modified", "--horizon", "1.0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("events_per_agent", "events_to_convergence", "convergence_time", "min_inter_event_time",
                "final_error_norm", "centroid_drift", "control_effort", "event_times"):
        assert key in out
    assert [len(t) for t in out["event_times"]] == out["events_per_agent"]


def test_simulate_table_and_perturbed_2d(capsys):
    assert main(["simulate", "--formation", "hexagon", "--init", "perturbed", "--noise", "0.1",
                 "--trigger", "centralized", "--gamma", "0.5", "--horizon", "1"]) == 0
    assert "centralized trigger on hexagon" in capsys.readouterr().out
    assert main(["simulate", "--trigger", "centralized", "--a", "0.3"]) == 2
    assert "takes ['gamma'], not --a" in capsys.readouterr().err


def test_reproduce_writes_figures_and_claims(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--horizon", "1.5"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"fig2_trajectories_centralized.png", "fig3_errors_centralized.png", "fig4_staleness_centralized.png",
            "fig5_trajectories_distributed.png", "fig6_distributed.png", "fig7_modified.png",
            "claims.md", "claims.json"} <= names
    claims = json.loads((tmp_path / "claims.json").read_text())["claims"]
    assert {c["claim"] for c in claims} == {"exponential convergence", "centroid",
                                            "positive minimum inter-event time (no Zeno)", "SE(d) invariance"}
    assert all(c["holds"] for c in claims)
    assert matplotlib.image.imread(tmp_path / "fig6_distributed.png").shape[2] in (3, 4)
