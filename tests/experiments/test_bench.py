"""The benchmark command runs end to end and reports every figure (tiny budgets; no timing asserted)."""

import json
import sys
import types

from experiments.bench import envs as bench
from experiments.bench.envs import find_versioned_module, format_report, format_scale, run_benchmarks, run_scale
from formation_cli import main


def test_run_benchmarks_reports_every_figure():
    res = run_benchmarks(seconds=0.005)
    rates = res["agent_steps_per_s"]
    for key in (
        "parallel_env n=5",
        "parallel_env n=20",
        "FormationVecEnv B=1 n=5",
        "FormationVecEnv B=64 n=5",
        "FormationVecEnv B=1024 n=5",
        "SB3 adapter B=256 n=5",
    ):
        assert rates[key] > 0
    mpe = [k for k in rates if k.startswith("mpe2 ")]
    assert len(mpe) == 1 and "VMAS navigation n=5 batch=1024 (CPU, 1 thread)" in rates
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


def _fake_package(monkeypatch, name, modules):
    pkg = types.ModuleType(name)
    monkeypatch.setitem(sys.modules, name, pkg)
    for sub, mod in modules.items():
        setattr(pkg, sub, mod)
        monkeypatch.setitem(sys.modules, f"{name}.{sub}", mod)
    return pkg


def test_the_highest_simple_spread_version_is_picked(monkeypatch):
    v3, v4 = types.ModuleType("mpe2.simple_spread_v3"), types.ModuleType("mpe2.simple_spread_v4")
    _fake_package(monkeypatch, "mpe2", {"simple_spread_v3": v3, "simple_spread_v4": v4, "simple_tag_v9": v3})
    module, name = find_versioned_module("mpe2", "simple_spread")
    assert module is v4 and name == "simple_spread_v4"
    assert bench._mpe2_label(5) == "mpe2 simple_spread_v4 N=5"


def test_an_installed_peer_that_fails_is_reported_with_its_reason(monkeypatch):
    _fake_package(monkeypatch, "mpe2", {"simple_adversary_v3": types.ModuleType("x")})
    module, reason = find_versioned_module("mpe2", "simple_spread")
    assert module is None and reason == "installed, but has no simple_spread_v* module"

    broken = types.ModuleType("mpe2.simple_spread_v4")
    broken.parallel_env = lambda **kw: (_ for _ in ()).throw(RuntimeError("pygame missing"))
    _fake_package(monkeypatch, "mpe2", {"simple_spread_v4": broken})
    rate = bench.bench_mpe2(5, seconds=0.001)
    assert rate == "simple_spread_v4 fails to run: RuntimeError: pygame missing"
    assert "not installed" not in rate


def test_a_missing_peer_is_not_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "mpe2", None)  # import raises ModuleNotFoundError(name="mpe2")
    assert find_versioned_module("mpe2", "simple_spread") == (None, "not installed")


def test_scale_section_runs_small_sizes():
    res = run_scale(sizes=(6, 12))
    assert [(r["dim"], r["n"]) for r in res["rows"]] == [(2, 6), (3, 6), (2, 12), (3, 12)]
    for r in res["rows"]:
        assert r["build_s"] > 0 and r["parallel_step_s"] > 0 and r["vector_step_s"] > 0 and r["obs_size"] > 0
    text = format_scale(res)
    assert "FormationVecEnv(64) step" in text and "random_3d | 12" in text


def test_bench_cli_scale_refuses_bad_sizes(capsys):
    assert main(["bench", "--section", "scale", "--sizes", "ten"]) != 0
    assert "--sizes must be comma-separated integers, got 'ten'" in capsys.readouterr().err
    assert main(["bench", "--sizes", "10"]) != 0
    assert "--sizes does not apply to --section main" in capsys.readouterr().err
    assert main(["bench", "--section", "scale", "--runners", "2"]) != 0
    assert "--runners does not apply to --section scale" in capsys.readouterr().err


def test_options_section_measures_every_option_against_the_paper(capsys):
    from experiments.bench.envs import OPTION_CONFIGS

    assert main(["bench", "--section", "options", "--seconds", "0.01", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert list(res["agent_steps_per_s"]) == list(OPTION_CONFIGS)
    assert all(rate > 0 for rate in res["agent_steps_per_s"].values())
    assert res["relative_to_paper"]["paper (all off)"] == 1.0
