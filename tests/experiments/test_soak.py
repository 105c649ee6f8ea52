"""The soak run counts what it claims to count (the run itself is `formation-env soak`, not a CI job)."""

import numpy as np
import pytest

from experiments.bench import soak as soak_module
from experiments.bench.soak import soak
from formation_cli import main


def test_soak_counts_steps_episodes_and_memory():
    r = soak(0.3, num_envs=8, seed=1, max_cycles=40)
    assert r["env_steps"] > 0 and r["env_steps"] % soak_module.STEPS_PER_CHECK == 0
    assert r["agent_steps"] == r["env_steps"] * 8 * r["n_agents"]
    # Every copy ends an episode at least every max_cycles steps.
    assert r["episodes"] >= 8 * (r["env_steps"] // 40)
    assert 0 < r["divergences"] + r["converged_episodes"] <= r["episodes"]
    assert r["nonfinite_observations"] == r["nonfinite_rewards"] == 0
    assert r["rss_start_mb"] > 0 and r["rss_end_mb"] > 0


def test_soak_counts_a_non_finite_observation(monkeypatch):
    from formation_env.vector import FormationVecEnv

    real_step = FormationVecEnv.step

    def poisoned(self, actions):
        obs, rew, term, trunc, infos = real_step(self, actions)
        obs[0, 0, 0] = np.nan
        rew[1, 0] = np.inf
        return obs, rew, term, trunc, infos

    monkeypatch.setattr(FormationVecEnv, "step", poisoned)
    r = soak(0.1, num_envs=2, seed=0)
    assert r["nonfinite_observations"] == r["env_steps"]
    assert r["nonfinite_rewards"] == r["env_steps"]


@pytest.mark.parametrize("seconds", [0, -1.0, float("nan"), float("inf"), "5", True])
def test_soak_refuses_a_bad_budget(seconds):
    with pytest.raises(ValueError, match="seconds"):
        soak(seconds)


def test_soak_cli_writes_its_table(tmp_path, capsys):
    out = tmp_path / "soak.md"
    assert main(["soak", "--seconds", "0.2", "--num-envs", "4", "--formation", "triangle", "--markdown", str(out)]) == 0
    text = out.read_text()
    assert "| agent-steps |" in text and "triangle (3 agents), 4 copies" in text
    assert "| non-finite rewards | 0 |" in capsys.readouterr().out


@pytest.mark.parametrize("path", ["table.txt", "missing_dir_is_made/../table.csv"])
def test_soak_cli_refuses_a_bad_markdown_path(tmp_path, capsys, path):
    assert main(["soak", "--seconds", "0.1", "--markdown", str(tmp_path / path)]) == 2
    assert "--markdown" in capsys.readouterr().err
