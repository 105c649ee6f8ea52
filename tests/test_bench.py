"""The benchmark command runs end to end and reports every figure (tiny budgets; no timing asserted)."""

import json

from formation_cli import main
from formation_env.bench import format_report, run_benchmarks


def test_run_benchmarks_reports_every_figure():
    res = run_benchmarks(seconds=0.005)
    rates = res["agent_steps_per_s"]
    for key in ("parallel_env n=5", "parallel_env n=20", "FormationVecEnv B=1 n=5", "FormationVecEnv B=64 n=5",
                "FormationVecEnv B=1024 n=5", "SB3 adapter B=256 n=5"):
        assert rates[key] > 0
    assert "mpe2 simple_spread_v3 N=5" in rates and "VMAS navigation n=5 batch=1024 (CPU, 1 thread)" in rates
    sim = res["simulate"]
    assert sim["simulate_events"] == sim["solve_ivp_events"] == 234
    assert res["memory"]["vector_bytes_per_copy"] > 0
    assert len(res["ratios"]) == 3
    text = format_report(res)
    assert "solve_ivp time / simulate time" in text and "KiB per copy" in text


def test_bench_cli_json(capsys):
    assert main(["bench", "--seconds", "0.002", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"machine", "agent_steps_per_s", "simulate", "memory", "ratios"}
