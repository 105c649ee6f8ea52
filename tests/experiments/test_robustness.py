"""The robustness sweep (experiments.robustness, ``formation-env robustness``) on tiny budgets."""

from __future__ import annotations

import json
import math

import pytest
from conftest import random_run_folder
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines.rollout import run_batch
from baselines.specs import policy_from_spec
from experiments.evaluation.protocol import EvalArgs, env_kwargs_for, evaluate
from experiments.robustness import (
    OFF_LEVEL,
    RobustnessArgs,
    check_levels,
    effect_kwargs,
    noise_floor,
    parse_levels,
    post_convergence,
    reference_input,
    sweep,
)
from formation_cli import main

#: A short horizon (4 s: the paper's trigger converges from these starts in under 3 s) and a few starts.
STEPS, EPISODES = 400, 4
OFF = {f"{e}_levels": (lv,) for e, lv in OFF_LEVEL.items()}


def _args(**kw) -> RobustnessArgs:
    return RobustnessArgs(**{"episodes": EPISODES, "max_cycles": STEPS, **OFF, **kw})


def _delay_args(**kw) -> RobustnessArgs:
    """Only the delay effect swept (the others' levels at their defaults, as the fields require)."""
    return RobustnessArgs(**{"episodes": EPISODES, "max_cycles": STEPS, "effects": ("delay",), **kw})


def _row(report, effect, level, policy="paper"):
    (r,) = [r for r in report["results"] if r["effect"] == effect and r["level"] == level and r["policy"] == policy]
    return r


def test_with_every_effect_off_the_sweep_is_evaluate():
    """The off level is exactly evaluate's protocol: the same episodes, the same numbers, for every effect."""
    report = sweep(_args(policies=("paper", "modified")))
    ev = evaluate(EvalArgs(policies=("paper", "modified"), episodes=EPISODES, max_cycles=STEPS))
    for expected in ev["results"]:
        for effect in OFF_LEVEL:
            got = _row(report, effect, OFF_LEVEL[effect], expected["policy"])
            assert got["env"] == {} and got["convergence_tol"] == 1e-3
            for key in (
                "converged_fraction",
                "diverged_fraction",
                "events_to_convergence",
                "convergence_time",
                "events_per_agent",
                "control_effort",
            ):
                assert got[key] == expected[key], key
    assert report["tolerances"] == {}


def test_post_convergence_rate_by_hand():
    m = {"convergence_time": 1.0, "time": 3.0, "events_per_agent": [30, 50], "events_to_convergence": [10, 10]}
    rate, frac = post_convergence(m, 0.01)
    assert rate == pytest.approx(15.0) and frac == pytest.approx(0.15)  # (40 - 10) / 2 s, / 200 steps
    assert post_convergence({**m, "convergence_time": None, "events_to_convergence": None}, 0.01) == (None, None)
    assert post_convergence({**m, "convergence_time": 3.0}, 0.01) == (None, None)  # converged at the last step


def test_run_batch_calls_on_step_every_step_with_the_live_copies():
    kw = env_kwargs_for(EvalArgs(max_cycles=50), "double_tetrahedron")
    calls = []
    eps = run_batch(
        policy_from_spec("paper"),
        [1, 2, 3],
        on_step=lambda env, a, infos, live: calls.append((a.shape, live.copy(), infos["done"].copy())),
        **kw,
    )
    assert len(calls) == 50 and all(shape == (3, 5) for shape, _, _ in calls)
    assert all(live.all() for _, live, _ in calls) and calls[-1][2].all() and not calls[-2][2].any()
    assert eps == run_batch(policy_from_spec("paper"), [1, 2, 3], **kw)  # the hook changes nothing


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1e3, allow_nan=False), min_size=1, max_size=6, unique=True))
def test_levels_parse_back_and_must_increase(values):
    inc = sorted(values)
    assert parse_levels("noise=" + ",".join(map(repr, inc))) == ("noise", tuple(inc))
    bounds = [v for v in inc[::-1] if v > 0]
    assert parse_levels("saturation=" + ",".join(["inf", *map(repr, bounds)])) == ("saturation", (math.inf, *bounds))
    if len(values) > 1:
        with pytest.raises(ValueError, match="strictly increasing"):
            check_levels("noise", inc[::-1])


@pytest.mark.parametrize(
    "text, excerpt",
    [
        ("noise=0,-1", "finite std >= 0"),
        ("bogus=1", "unknown effect 'bogus'"),
        ("delay=0,1.5", "whole number"),
        ("dropout=0,1", "probability in [0, 1)"),
        ("saturation=1,inf", "strictly decreasing"),
        ("noise", "expected EFFECT=V1,V2"),
        ("noise=0,x", "'x' is not a number"),
        ("saturation=inf,0", "bound > 0"),
    ],
)
def test_bad_levels_are_named(text, excerpt):
    with pytest.raises(ValueError, match="--levels") as exc:
        parse_levels(text)
    assert excerpt in str(exc.value)


def test_effect_kwargs_scale_with_the_formation():
    assert effect_kwargs("noise", 0.01, "double_tetrahedron", 1.0) == {"sensing_noise": pytest.approx(0.02)}
    assert effect_kwargs("saturation", 0.5, "double_tetrahedron", 90.0) == {"input_bound": 45.0}
    assert effect_kwargs("delay", 5, "double_tetrahedron", 1.0) == {"actuation_delay": 5}
    assert all(effect_kwargs(e, lv, "double_tetrahedron", 1.0) == {} for e, lv in OFF_LEVEL.items())
    assert reference_input(RobustnessArgs()) == (pytest.approx(93.92, abs=0.01), "the paper's start")
    u, where = reference_input(RobustnessArgs(formation="hexagon"))  # (no initial positions: the first start)
    assert where == f"the first evaluation start (seed {RobustnessArgs().seed})" and 0 < u < 100


def test_the_cli_writes_the_table_and_the_plot(tmp_path, capsys):
    import matplotlib.image

    md, png, js = tmp_path / "r.md", tmp_path / "r.png", tmp_path / "r.json"
    argv = [
        "robustness",
        "--episodes",
        "2",
        "--max-cycles",
        "300",
        "--policy",
        "paper",
        "--quiet",
        *[w for e, lv in OFF_LEVEL.items() if e != "saturation" for w in ("--levels", f"{e}={lv:g}")],
        "--levels",
        "saturation=inf,0.5",
        "--markdown",
        str(md),
        "--plot",
        str(png),
        "--json",
        str(js),
    ]
    assert main(argv) == 0
    text = md.read_text()
    command = json.loads(js.read_text())["protocol"]["command"]
    assert command.startswith("formation-env robustness ") and f"```bash\n{command}\n```" in text
    assert main(command.split()[1:]) == 0 and md.read_text() == text  # the command shown writes this table
    assert "| none (the paper's setting) | - | 0.001 | paper | 100% |" in text
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert any(line.startswith("| saturation | 0.5 ") for line in rows)
    assert len({line.count("|") for line in rows}) == 1  # (no '|' inside a cell: every row has its columns)
    assert matplotlib.image.imread(png).shape[2] in (3, 4)


@pytest.mark.parametrize(
    "levels, excerpt",
    [("noise=0,-1", "finite std >= 0"), ("dropout=0.5,0.1", "strictly"), ("speed=1", "unknown effect 'speed'")],
)
def test_the_cli_refuses_bad_levels_in_one_line(levels, excerpt, tmp_path, capsys):
    out = tmp_path / "out" / "r.md"
    assert main(["robustness", "--levels", levels, "--markdown", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("formation-env robustness: error: --levels") and excerpt in err and err.count("\n") == 1
    assert not out.parent.exists()  # refused before any work or output


@pytest.fixture(scope="module")
def severe():
    """Each effect off and at one severe level, the paper's rule, a few starts (one sweep for the tests below)."""
    return sweep(
        _args(
            policies=("paper",),
            noise_levels=(0.0, 1e-3),
            delay_levels=(0, 10),
            dropout_levels=(0.0, 0.5),
            saturation_levels=(math.inf, 0.01),
        )
    )


def test_noise_makes_the_paper_rule_fire_most_steps_after_convergence(severe):
    clean, noisy = _row(severe, "noise", 0.0), _row(severe, "noise", 1e-3)
    assert clean["converged_fraction"] == noisy["converged_fraction"] == 1
    fires = [r["fire_fraction_after_convergence"]["mean"] for r in (clean, noisy)]
    assert fires[0] < 0.2 < 0.6 < fires[1]
    r = noisy["events_per_second_after_convergence"]["mean"]
    assert r == pytest.approx(noisy["fire_fraction_after_convergence"]["mean"] / 0.01)  # per second = per step / dt
    assert noisy["env"] == {"sensing_noise": pytest.approx(2e-3)}  # 1e-3 of the mean desired distance, 2


def test_the_tolerance_under_noise_is_the_factor_times_the_floor(severe):
    (t,) = severe["tolerances"].values()
    assert t["convergence_tol"] == pytest.approx(3 * t["floor"]) and t["convergence_tol"] > 1e-3
    assert _row(severe, "noise", 1e-3)["convergence_tol"] == t["convergence_tol"]
    assert t["floor"] < t["floor_p99"] < 3 * t["floor"]  # the factor covers the floor's fluctuations
    # The paper's rule holds the shape about as well as the continuous law under the same noise.
    assert _row(severe, "noise", 1e-3)["steady_error"]["median"] < 1.5 * t["floor"]


def test_dropout_costs_events_and_delay_and_saturation_cost_time(severe):
    off = _row(severe, "dropout", 0.0)
    drop = _row(severe, "dropout", 0.5)
    assert drop["events_to_convergence"]["mean"] > 1.5 * off["events_to_convergence"]["mean"]
    assert 0.4 < drop["dropped_fraction"]["mean"] < 0.6 and "dropped_fraction" not in off
    assert _row(severe, "delay", 10)["converged_fraction"] == 0  # 0.1 s late: the law oscillates or diverges
    sat = _row(severe, "saturation", 0.01)  # (0.94 length/s: a tenth of the median start's initial |u|)
    assert sat["converged_fraction"] == 1 and sat["convergence_time"]["mean"] > 1.3 * off["convergence_time"]["mean"]


def test_the_noise_floor_is_linear_in_the_noise():
    """A linear system driven by additive noise: the floor scales with sigma (about 0.87 sigma / mean d here)."""
    kw = env_kwargs_for(EvalArgs(max_cycles=300, init_noise=0.0), "double_tetrahedron")  # (start on the shape)
    lo, hi = (noise_floor([5, 6], 100, **kw, sensing_noise=s)["median"] for s in (2e-5, 2e-3))
    assert hi / lo == pytest.approx(100, rel=0.1)
    assert hi / 1e-3 == pytest.approx(0.87, rel=0.2)


def test_the_cli_writes_the_noise_aware_rows_the_kappa_sweep_and_the_front(tmp_path):
    import matplotlib.image

    md, front, js = tmp_path / "r.md", tmp_path / "front.png", tmp_path / "r.json"
    argv = [
        "robustness",
        "--episodes",
        "2",
        "--max-cycles",
        "300",
        *[w for spec in ("paper", "deadband", "margin-deadband") for w in ("--policy", spec)],
        "--kappa",
        "1",
        "--kappa",
        "10.83",
        "--effect",
        "noise",
        "--levels",
        "noise=0,0.001",
        "--quiet",
        "--markdown",
        str(md),
        "--front",
        str(front),
        "--json",
        str(js),
    ]
    assert main(argv) == 0
    report = json.loads(js.read_text())
    text = md.read_text()
    command = report["protocol"]["command"]
    assert "--kappa 1 --kappa 10.83" in command and "--front" in command
    assert main(command.split()[1:]) == 0 and md.read_text() == text  # the command shown writes this table
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert any(line.startswith("| noise | 0.001 σ / mean d | ") and "| deadband |" in line for line in rows)
    assert any(line.startswith("| 0.001 | 1 | ") for line in rows)  # the sweep's row at kappa = 1
    assert len({line.count("|") for line in rows if "deadband" in line and line.startswith("| noise")}) == 1
    assert f"![events against steady error under noise]({front.name})" in text
    assert matplotlib.image.imread(front).shape[2] in (3, 4)
    sweep_rows = {r["kappa"]: r for r in report["kappa_sweep"]}
    assert set(sweep_rows) == {1.0, 10.83}
    # kappa = 10.83 is the `deadband` spec itself: one run, listed in both places.
    dead = _row(report, "noise", 0.001, "deadband")
    assert sweep_rows[10.83]["events_per_agent"] == dead["events_per_agent"]
    # A larger offset: fewer events in the steady window, a larger steady error (the front's trade).
    lo, hi = sweep_rows[1.0], sweep_rows[10.83]
    assert hi["events_per_second_steady"]["mean"] < lo["events_per_second_steady"]["mean"]
    assert hi["steady_error"]["median"] > lo["steady_error"]["median"]
    # Without noise the offset rules are the paper's and the margin rule: the same episodes.
    assert _row(report, "noise", 0.0, "deadband")["events_per_agent"] == _row(report, "noise", 0.0)["events_per_agent"]


@pytest.mark.parametrize(
    "kappas, match", [((-1.0,), "kappas must be finite numbers >= 0"), ((1.0, 1.0), "distinct"), (("1",), "numbers")]
)
def test_bad_kappas_are_refused(kappas, match):
    with pytest.raises(ValueError, match=match):
        RobustnessArgs(kappas=kappas)


def test_the_front_needs_a_noise_level(tmp_path, capsys):
    argv = ["robustness", "--effect", "delay", "--levels", "delay=0", "--front", str(tmp_path / "f.png")]
    assert main(argv) == 2
    assert "--front needs a noise level > 0" in capsys.readouterr().err


def test_a_folder_of_seed_runs_gets_one_row_across_its_seeds(tmp_path):
    """learned:FOLDER of seed runs: each seed runs on the same starts as every other policy (its own rows, in the
    JSON), and the folder's row is each number's mean over the seeds, with a t interval over seeds."""
    folder = tmp_path / "runs"
    for s in (0, 1, 2):
        random_run_folder(folder / f"seed_{s}", seed=s, hidden=(8,))
    spec = f"learned:{folder}"
    report = sweep(_delay_args(policies=("paper", spec), delay_levels=(0, 2)))
    assert report["protocol"]["policies"] == ["paper", spec]
    for level in (0, 2):
        seeds = [r for r in report["results"] if r.get("seed_of") == spec and r["level"] == level]
        assert [r["seed"] for r in seeds] == [0, 1, 2]
        alone = [_row(report, "delay", level, f"learned:{folder / f'seed_{s}'}") for s in (0, 1, 2)]
        assert seeds == alone
        row = _row(report, "delay", level, spec)
        assert row["seeds"] == [0, 1, 2] and row["episodes"] == EPISODES
        assert row["converged_fraction"] == pytest.approx(sum(r["converged_fraction"] for r in seeds) / 3)
        assert row["worst_diverged_fraction"] == max(r["diverged_fraction"] for r in seeds)
        for key in ("return", "events_per_agent"):  # (a seed whose mean is undefined, none converged, is left out)
            means = [r[key]["mean"] for r in seeds if r[key]["mean"] is not None]
            assert row[key]["n"] == len(means)
            assert row[key]["mean"] == pytest.approx(sum(means) / len(means))
        medians = [r["steady_error"]["median"] for r in seeds if r["steady_error"] is not None]
        assert row["steady_error"]["median"] == pytest.approx(sum(medians) / len(medians))
        assert row["steady_error"]["worst"] == max(medians)
    # A seed of the folder is a run like any other: alone, it gives its own row's numbers.
    alone = sweep(_delay_args(policies=(f"learned:{folder / 'seed_1'}",), delay_levels=(2,)))
    assert (
        alone["results"][0]["events_per_agent"]
        == _row(report, "delay", 2, f"learned:{folder / 'seed_1'}")["events_per_agent"]
    )
    from experiments.robustness import markdown

    assert markdown(report).startswith("# Robustness of the triggers, learned and hand-designed\n")
    assert markdown(alone).startswith("# Robustness of the triggers, learned")
    hand = sweep(_delay_args(policies=("paper",), delay_levels=(2,), episodes=2))
    assert markdown(hand).startswith("# Robustness of the hand-designed triggers\n")
    lines = [line for line in markdown(report).splitlines() if line.startswith("| delay | 2 ")]
    assert len(lines) == 2 and f"| {spec} (3 seeds) |" in lines[1]  # (no per-seed rows in the table)


def test_a_folder_named_twice_runs_once_and_a_seed_named_alone_keeps_its_row(tmp_path):
    from experiments.robustness import markdown

    folder = tmp_path / "runs"
    for s in (0, 1):
        random_run_folder(folder / f"seed_{s}", seed=s, hidden=(8,))
    spec, seed_1 = f"learned:{folder}", f"learned:{folder / 'seed_1'}"
    report = sweep(_delay_args(policies=(spec, f"{spec}/", seed_1), delay_levels=(2,), episodes=2))
    assert report["protocol"]["policies"] == [spec, seed_1]
    assert [r["seed"] for r in report["results"] if r.get("seed_of") == spec] == [0]  # (seed 1 has its own row)
    table = markdown(report)
    assert f"| {seed_1} |" in table and table.count(f"| {spec} (2 seeds) |") == 1
    assert _row(report, "delay", 2, spec)["seeds"] == [0, 1]


@pytest.mark.parametrize(
    "where, link",
    [
        ("docs/robustness.md", "noise.md"),
        ("docs/learning/t.md", "../noise.md"),
        ("out/t.md", "noise.md"),
        ("-", "noise.md"),
    ],
)
def test_the_table_links_the_deadband_derivation_from_where_it_is_written(tmp_path, where, link):
    from formation_cli.robustness import noise_doc

    assert noise_doc(where if where == "-" else str(tmp_path / where)) == link
