"""The formation-env command line."""

import json

import matplotlib.image
import pytest

from formation_env.cli import main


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
