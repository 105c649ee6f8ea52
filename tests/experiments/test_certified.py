"""experiments.certified: the bar's table and verdicts follow from the evaluation's numbers."""

from __future__ import annotations

import pytest
from conftest import random_run_folder

from experiments.certified import BarArgs, _eval_args, check_bar, main, markdown
from experiments.evaluation.protocol import evaluate


def _ratios(report, formation, policy):
    r = next(x for x in report["results"] if x["formation"] == formation and x["policy"] == policy)
    return r["ratio_events_to_convergence"]["mean"], r["ratio_convergence_time"]["mean"], r["missed_fraction"]


@pytest.mark.parametrize("candidate", ["periodic:0.03", "margin:0.3"])
def test_dominance_is_exactly_the_front_points_below_and_left_of_the_candidate(candidate):
    args = BarArgs(
        policy=candidate,
        trained=("double_tetrahedron",),
        unseen=("square",),
        episodes=3,
        sigmas=(0.05, 0.3, 0.6),
        eval_options=("max_cycles=400",),  # (4 s on both: every policy here converges within it)
    )
    report = evaluate(_eval_args(args))
    result = check_bar(report, args)
    assert [r["formation"] for r in result["rows"]] == ["double_tetrahedron", "square"]
    for row in result["rows"]:
        ce, ct, _ = _ratios(report, row["formation"], candidate)
        assert (row["events"], row["time"]) == (ce, ct)
        for s in args.sigmas:
            e, t, missed = _ratios(report, row["formation"], f"margin:{s:g}")
            assert (s in row["dominated_by_sigma"]) == (e < ce and t < ct and missed == 0.0)
    if candidate == "margin:0.3":  # (a point of the front never dominates itself)
        assert all(0.3 not in r["dominated_by_sigma"] for r in result["rows"])
    bars = [v["bar"] for v in result["verdicts"]]
    assert sum("<= 0.55x" in b for b in bars) == 1  # the strict bar: the double tetrahedron only
    assert sum("(unseen)" in b for b in bars) == 1
    text = markdown(result, report, 1.0)
    assert f"of {len(bars)} lines met" in text and "| square | unseen |" in text


def test_a_folder_of_seed_runs_is_judged_by_its_mean_and_its_worst_seed(tmp_path):
    for s in (0, 1):
        random_run_folder(tmp_path / "runs" / f"seed_{s}", seed=s, hidden=(8,))
    spec = f"shielded:learned:{tmp_path / 'runs'}"  # (the shield makes the random actors converge)
    args = BarArgs(
        policy=spec, trained=("square",), unseen=(), episodes=3, sigmas=(0.14,), eval_options=("max_cycles=400",)
    )
    report = evaluate(_eval_args(args))
    (row,) = check_bar(report, args)["rows"]
    assert row["seeds"] == [0, 1]
    per_seed = [_ratios(report, "square", f"{spec}/seed_{s}") for s in (0, 1)]
    events = [e for e, _, _ in per_seed]
    assert row["events_worst"] == pytest.approx(max(events))
    assert row["events"] == pytest.approx(sum(events) / len(events))
    assert row["certified"] == pytest.approx(0.14)
    assert row["missed_worst"] == max(m for _, _, m in per_seed)


def test_the_command_writes_markdown_and_json(tmp_path, capsys):
    out = tmp_path / "bar"
    assert main(["--policy", "margin:0.3", "--trained", "square", "--unseen", "triangle", "--episodes", "2",
                 "--eval-option", "max_cycles=300", "--out", str(out)]) == 0  # fmt: skip
    assert (tmp_path / "bar.md").read_text().startswith("# The bar of certified learned triggering: `margin:0.3`")
    assert '"verdicts"' in (tmp_path / "bar.json").read_text()
    # A saved evaluation is judged again without running it (the same table), and only with its own arguments.
    again = tmp_path / "again"
    argv = ["--policy", "margin:0.3", "--trained", "square", "--unseen", "triangle", "--episodes", "2",
            "--eval-option", "max_cycles=300", "--from-json", str(tmp_path / "bar.json")]  # fmt: skip
    assert main([*argv, "--out", str(again)]) == 0
    table = lambda path: [ln for ln in path.read_text().splitlines() if ln.startswith("|")]  # noqa: E731
    assert table(tmp_path / "again.md") == table(tmp_path / "bar.md")
    with pytest.raises(ValueError, match="episodes=2 there, 3 here"):
        main([*[a if a != "2" else "3" for a in argv], "--out", str(again)])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        _eval_args(BarArgs(eval_options=("dt",)))


def test_the_planner_line_reads_the_candidates_ratio_over_its_own_planner(tmp_path):
    import json

    from experiments.certified import planner_ratios

    rows = [
        {"policy": "shielded:learned", "episodes": 3},
        {"policy": "rollout:shielded:learned", "episodes": 3, "base_over_planner_events": {"mean": 1.2, "ci95": 0.1},
         "base_over_planner_time": {"mean": 1.05, "ci95": 0.1}},
    ]  # fmt: skip
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"reports": [{"formation": "square", "rows": rows}]}))
    got = planner_ratios(path, "shielded:learned")
    assert got == {"square": {"events_vs_planner": 1.2, "time_vs_planner": 1.05, "episodes": 3}}
    with pytest.raises(ValueError, match="no planner over 'learned'"):
        planner_ratios(path, "learned")
    args = BarArgs(policy="margin:0.3", trained=("square",), unseen=(), episodes=2, sigmas=(0.14,),
                   eval_options=("max_cycles=1500",))  # fmt: skip
    report = evaluate(_eval_args(args))
    verdicts = check_bar(report, args, {"square": got["square"]})["verdicts"]
    line = [v for v in verdicts if "planner" in v["bar"]]
    assert len(line) == 1 and line[0]["met"] is False  # (1.2x the planner's events: more than 10% above)


def test_the_planner_line_of_a_folder_of_seed_runs_is_the_mean_over_each_seeds_planner(tmp_path):
    import json

    from experiments.certified import planner_ratios

    for s in (0, 1):
        random_run_folder(tmp_path / "runs" / f"seed_{s}")
    folder = tmp_path / "runs"
    rows = [
        {"policy": f"rollout:learned:{folder / f'seed_{s}'}", "episodes": 4,
         "base_over_planner_events": {"mean": e}, "base_over_planner_time": {"mean": t}}
        for s, e, t in [(0, 1.2, 1.0), (1, 1.4, 1.1)]
    ]  # fmt: skip
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"reports": [{"formation": "square", "rows": rows}]}))
    got = planner_ratios(path, f"learned:{folder}")["square"]
    assert got["events_vs_planner"] == pytest.approx(1.3) and got["events_vs_planner_worst"] == pytest.approx(1.4)
    assert got["time_vs_planner"] == pytest.approx(1.05) and got["time_vs_planner_worst"] == pytest.approx(1.1)
    assert got["seeds"] == [0, 1] and got["episodes"] == 4
    (tmp_path / "a.json").write_text(json.dumps({"reports": [{"formation": "square", "rows": rows[:1]}]}))
    (tmp_path / "b.json").write_text(json.dumps({"reports": [{"formation": "square", "rows": rows[1:]}]}))
    assert planner_ratios([tmp_path / "a.json", tmp_path / "b.json"], f"learned:{folder}")["square"] == got
    with pytest.raises(ValueError, match=r"seed\(s\) \[1\]"):
        planner_ratios(tmp_path / "a.json", f"learned:{folder}")


def _row(formation, policy, events, time, missed=0.0):
    stat = lambda v: {"mean": v, "ci95": 0.0, "n": 10}  # noqa: E731
    return {"formation": formation, "policy": policy, "ratio_events_to_convergence": stat(events),
            "ratio_convergence_time": stat(time), "missed_fraction": missed, "converged_fraction": 1.0 - missed,
            "certified": 0.14}  # fmt: skip


def test_dominance_on_a_report_built_by_hand():
    """sigma 0.1 has fewer events and less time (dominates); 0.2 fewer events but more time (does not); 0.3
    both fewer but misses a start the paper converges on (does not count)."""
    args = BarArgs(policy="shielded:learned", trained=("square",), unseen=(), sigmas=(0.1, 0.2, 0.3))
    results = [
        _row("square", "shielded:learned", 0.8, 0.9),
        _row("square", "paper", 1.0, 1.0),
        _row("square", "margin:0.14", 0.85, 0.95),
        _row("square", "descent", 0.9, 1.1),
        _row("square", "margin:0.1", 0.7, 0.85),
        _row("square", "margin:0.2", 0.6, 0.95),
        _row("square", "margin:0.3", 0.5, 0.5, missed=0.01),
    ]
    (row,) = check_bar({"results": results}, args)["rows"]
    assert row["dominated_by_sigma"] == [0.1]
    results[4] = _row("square", "margin:0.1", 0.8, 0.85)  # (equal events: not fewer)
    assert check_bar({"results": results}, args)["rows"][0]["dominated_by_sigma"] == []


def test_eval_options_are_parsed_as_json_or_words_and_checked_by_name():
    assert _eval_args(BarArgs(eval_options=("init=formation", "max_cycles=300"))).init == "formation"
    with pytest.raises(ValueError, match="set by the bar's own arguments"):
        _eval_args(BarArgs(eval_options=("episodes=3",)))
    with pytest.raises(ValueError, match="not an evaluation argument"):
        _eval_args(BarArgs(eval_options=("inti=formation",)))
