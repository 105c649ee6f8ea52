"""The bar of certified learned triggering, checked by one command: a (shielded) policy against the paper, the
margin rule's whole sigma-front and the descent rule, on the formations it was trained on and on unseen ones.

For every formation, on the evaluation protocol's held-out starts (:mod:`experiments.evaluation.protocol`):
the candidate's events and convergence time as ratios to the paper's (the mean over training seeds for a
folder of seed runs, and its worst seed), the fraction of starts the paper converges on and the candidate does
not (``missed_fraction``, worst seed), its certificate, and whether some margin rule of the sigma-front
dominates it (fewer events *and* less time, both as means of per-start ratios to the paper on the same starts,
each over the starts that policy converged on; a front point counts only if it converges wherever the paper
does, while a candidate that misses starts is judged for that by its own line). Then the bar's lines, each
met or not with its numbers: the ratio lines judge the mean over training seeds (as the issue's bar does; the
table shows the worst seed beside it), the convergence line the worst seed::

    python -m experiments.certified --policy shielded:learned:runs/mix --trained double_tetrahedron \\
        --unseen hexagon --unseen icosahedron --out docs/certified

writes ``docs/certified.md`` and ``docs/certified.json``. ``--planner FILE`` (a JSON of ``python -m
experiments.planner`` with the candidate as a base, ``--base CANDIDATE``; repeatable) adds, on the planner's starts, the
candidate's events and time over the planner's: the bar's "within 10% of the planner".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from baselines.specs import SHIELD_PREFIX
from experiments.evaluation.protocol import EVAL_SEED, REFERENCE, SIGMA_SWEEP, EvalArgs, evaluate, seed_runs

__all__ = ["BarArgs", "check_bar", "markdown", "planner_ratios", "main"]

#: The margin rule at the paper's guarantee, the descent rule: the hand-designed references of the table.
MARGIN = "margin:0.14"
DESCENT = "descent"


@dataclass
class BarArgs:
    """Arguments of the bar check (each field is a flag: ``--policy``, ``--trained``, ...)."""

    policy: str = "shielded:learned"
    """the candidate: a policy spec, e.g. ``shielded:learned:runs/mix`` (a folder of seed runs: across seeds)"""
    trained: tuple[str, ...] = ("double_tetrahedron",)
    """formations the candidate was trained on (the double tetrahedron's bar is the strict one)"""
    unseen: tuple[str, ...] = ("hexagon", "icosahedron")
    """formations it never saw in training (library shapes left out, random ones from other seeds)"""
    episodes: int = 100
    """held-out starts per formation"""
    seed: int = EVAL_SEED
    """first evaluation seed (the protocol's)"""
    sigmas: tuple[float, ...] = SIGMA_SWEEP
    """the margin rule's sigma-front the candidate must not be dominated by"""
    planner: tuple[str, ...] = ()
    """JSONs of ``python -m experiments.planner`` whose bases include the candidate (or, for a folder, each of
    its seed runs), their reports merged per formation (empty: no planner line); read after the evaluation, so
    a planner run may finish while it runs"""
    eval_options: tuple[str, ...] = field(default=())
    """extra EvalArgs fields as KEY=VALUE (e.g. ``dtau=0.04``), passed to the evaluation as they are"""


#: The bar (issue "Certified learned triggering"): events and time ratios on the double tetrahedron, on unseen
#: formations, and the planner's margin.
STRICT = {"formation": "double_tetrahedron", "events": 0.55, "time": 0.85}
UNSEEN = {"events": 0.75, "time": 1.0}
PLANNER = {"events": 1.10, "time": 1.10}


def _eval_args(args: BarArgs) -> EvalArgs:
    from dataclasses import fields as dataclass_fields

    own = {"policies", "formations", "episodes", "seed"}
    known = {f.name for f in dataclass_fields(EvalArgs)} - own
    extra = {}
    for item in args.eval_options:
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"eval option {item!r}: expected KEY=VALUE")
        if key not in known:
            why = "set by the bar's own arguments" if key in own else "not an evaluation argument"
            raise ValueError(f"eval option {key!r} is {why}; expected one of {', '.join(sorted(known))}")
        try:
            extra[key] = json.loads(value)
        except json.JSONDecodeError:
            extra[key] = value  # (a bare word such as init=formation)
    formations = tuple(dict.fromkeys((*args.trained, *args.unseen)))
    policies = (args.policy, REFERENCE, MARGIN, DESCENT, *(f"margin:{s:g}" for s in args.sigmas))
    return EvalArgs(
        policies=tuple(dict.fromkeys(policies)),
        formations=formations,
        episodes=args.episodes,
        seed=args.seed,
        **extra,
    )


def _mean(row: dict | None, metric: str):
    v = None if row is None else row.get(metric)
    return v.get("mean") if isinstance(v, dict) else v


def _candidate_rows(report: dict, spec: str) -> dict[str, dict]:
    """Per formation: the candidate's ratios (mean over seeds for a folder), worst seed's, missed, certified."""
    out = {}
    across = {a["formation"]: a for a in report.get("across_seeds", []) if a["policy"] == spec}
    for f in dict.fromkeys(r["formation"] for r in report["results"]):  # (the report's formations, in order)
        if f in across:
            m = across[f]["metrics"]
            rows = [x for x in report["results"] if x["formation"] == f and x["policy"].startswith(spec + "/")]
            if not rows:
                raise ValueError(f"{spec}: the report has its across-seed summary on {f} but none of its seed rows")
            out[f] = {
                "events": m["ratio_events_to_convergence"]["mean"],
                "time": m["ratio_convergence_time"]["mean"],
                "events_worst": m["ratio_events_to_convergence"]["worst"],
                "time_worst": m["ratio_convergence_time"]["worst"],
                "missed_worst": m["missed_fraction"]["worst"],
                "converged_worst": m["converged_fraction"]["worst"],
                "seeds": across[f]["seeds"],
                "certified": min((x["certified"] or 0.0) for x in rows) or None,
            }
            continue
        r = next((x for x in report["results"] if x["formation"] == f and x["policy"] == spec), None)
        if r is not None:
            out[f] = {
                "events": _mean(r, "ratio_events_to_convergence"),
                "time": _mean(r, "ratio_convergence_time"),
                "events_worst": _mean(r, "ratio_events_to_convergence"),
                "time_worst": _mean(r, "ratio_convergence_time"),
                "missed_worst": r["missed_fraction"],
                "converged_worst": r["converged_fraction"],
                "seeds": None,
                "certified": r["certified"],
            }
    return out


def check_bar(report: dict, args: BarArgs, planner: dict | None = None) -> dict:
    """The table rows and the bar's verdicts from an :func:`evaluate` report of :func:`_eval_args`."""
    cand = _candidate_rows(report, args.policy)
    by = {(r["formation"], r["policy"]): r for r in report["results"]}
    rows, verdicts = [], []
    for f, c in cand.items():
        front = []
        for s in args.sigmas:
            r = by[(f, f"margin:{s:g}")]
            e, t = _mean(r, "ratio_events_to_convergence"), _mean(r, "ratio_convergence_time")
            if e is not None and t is not None and r["missed_fraction"] == 0.0:
                front.append((s, e, t))
        dominated = [s for s, e, t in front if c["events"] is not None and e < c["events"] and t < c["time"]]
        plan = (planner or {}).get(f)
        rows.append(
            {
                "formation": f,
                "group": "trained" if f in args.trained else "unseen",
                **c,
                "margin_events": _mean(by[(f, MARGIN)], "ratio_events_to_convergence"),
                "margin_time": _mean(by[(f, MARGIN)], "ratio_convergence_time"),
                "descent_events": _mean(by[(f, DESCENT)], "ratio_events_to_convergence"),
                "descent_time": _mean(by[(f, DESCENT)], "ratio_convergence_time"),
                "paper_converged": by[(f, REFERENCE)]["converged_fraction"],
                "dominated_by_sigma": dominated,
                "planner": plan,
            }
        )

    def verdict(text, ok):
        verdicts.append({"bar": text, "met": bool(ok)})

    for r in rows:
        e, t = r["events"], r["time"]
        if e is None or t is None:
            verdict(f"{r['formation']}: converges at all", False)
            continue
        if r["formation"] == STRICT["formation"]:
            verdict(
                f"{r['formation']}: events {e:.3f}x <= {STRICT['events']}x at time {t:.3f}x <= {STRICT['time']}x",
                e <= STRICT["events"] and t <= STRICT["time"],
            )
        if r["group"] == "unseen":
            verdict(
                f"{r['formation']} (unseen): events {e:.3f}x <= {UNSEEN['events']}x at time {t:.3f}x <= "
                f"{UNSEEN['time']}x",
                e <= UNSEEN["events"] and t <= UNSEEN["time"],
            )
        verdict(
            f"{r['formation']}: the worst seed converges on every start the paper does (missed "
            f"{r['missed_worst']:.0%})",
            r["missed_worst"] == 0.0,
        )
        verdict(
            f"{r['formation']}: not dominated by the margin rule at any sigma"
            + (
                f" (dominated at sigma {', '.join(f'{s:g}' for s in r['dominated_by_sigma'])})"
                if r["dominated_by_sigma"]
                else ""
            ),
            not r["dominated_by_sigma"],
        )
        p = r["planner"]
        if planner is not None and not p and r["formation"] == STRICT["formation"]:
            verdict(f"{r['formation']}: within {PLANNER['events']}x the planner's events: no planner data", False)
        if p:
            worst = (
                f"; worst seed {p['events_vs_planner_worst']:.3f}x, {p['time_vs_planner_worst']:.3f}x"
                if "seeds" in p
                else ""
            )
            verdict(
                f"{r['formation']}: events {p['events_vs_planner']:.3f}x the planner's <= {PLANNER['events']}x at time "
                f"{p['time_vs_planner']:.3f}x <= {PLANNER['time']}x (on the planner's {p['episodes']} starts{worst})",
                p["events_vs_planner"] <= PLANNER["events"] and p["time_vs_planner"] <= PLANNER["time"],
            )
    return {"args": asdict(args), "rows": rows, "verdicts": verdicts}


def _f(x, d=3) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def markdown(result: dict, report: dict, seconds: float | None) -> str:
    a, p = result["args"], report["protocol"]
    out = [
        f"# The bar of certified learned triggering: `{a['policy']}`",
        "",
        f"`python -m experiments.certified` ({'a saved evaluation' if seconds is None else f'{seconds:.0f} s'}): "
        f"{p['episodes']} held-out starts per formation "
        f"(seeds {p['seeds'][0]}-{p['seeds'][1]}, init `{p['init']}`, noise {p['init_noise']}, dt {p['dt']} s), "
        "ratios to the paper's distributed trigger on the same starts (mean of per-start ratios over the converged "
        "ones). For a folder of seed runs: the mean over training seeds, and the worst seed's. `missed`: starts "
        "the paper converges on and the candidate does not (worst seed). `dominated by`: the margin rule's sigmas "
        "with fewer events *and* less time than the candidate (means) while converging wherever the paper does.",
        "",
        "| formation | group | events / paper | time / paper | worst seed events, time | missed (worst) | "
        "certified | margin 0.14 events, time | descent events, time | dominated by sigma |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        cert = "none" if r["certified"] is None else f"sigma {r['certified']:.3g}"
        dom = ", ".join(f"{s:g}" for s in r["dominated_by_sigma"]) or "none"
        out.append(
            f"| {r['formation']} | {r['group']} | {_f(r['events'])} | {_f(r['time'])} | "
            f"{_f(r['events_worst'])}, {_f(r['time_worst'])} | {r['missed_worst']:.0%} | {cert} | "
            f"{_f(r['margin_events'])}, {_f(r['margin_time'])} | {_f(r['descent_events'])}, "
            f"{_f(r['descent_time'])} | {dom} |"
        )
    met = sum(v["met"] for v in result["verdicts"])
    out += ["", f"## The bar: {met} of {len(result['verdicts'])} lines met", ""]
    out += [f"- {'met' if v['met'] else '**not met**'}: {v['bar']}" for v in result["verdicts"]]
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=BarArgs.policy, help="the candidate policy spec")
    parser.add_argument("--trained", action="append", metavar="FORMATION", help="a formation trained on")
    parser.add_argument("--unseen", action="append", metavar="FORMATION", help="a formation never trained on")
    parser.add_argument("--episodes", type=int, default=BarArgs.episodes)
    parser.add_argument("--seed", type=int, default=BarArgs.seed)
    parser.add_argument(
        "--planner", action="append", default=[], help="a JSON of python -m experiments.planner over the candidate "
        "(repeatable: e.g. one per seed run)"
    )  # fmt: skip
    parser.add_argument("--eval-option", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", help="write OUT.md and OUT.json (default: markdown on stdout)")
    parser.add_argument(
        "--from-json", metavar="FILE", help="judge the evaluation saved in FILE (an OUT.json of this command with "
        "the same candidate, formations, episodes, seed and options) instead of running it again, e.g. with a "
        "planner run that finished later"
    )  # fmt: skip
    cli = parser.parse_args(argv)
    args = BarArgs(
        policy=cli.policy,
        trained=tuple(cli.trained or BarArgs.trained),
        unseen=tuple(cli.unseen or BarArgs.unseen),
        episodes=cli.episodes,
        seed=cli.seed,
        eval_options=tuple(cli.eval_option),
        planner=tuple(cli.planner),
    )
    begun = time.perf_counter()
    if cli.from_json:
        saved = json.loads(Path(cli.from_json).read_text())
        same = ("policy", "trained", "unseen", "episodes", "seed", "sigmas", "eval_options")
        theirs, ours = saved["args"], asdict(args)
        differ = [k for k in same if list(np.atleast_1d(theirs[k])) != list(np.atleast_1d(ours[k]))]
        if differ:
            mismatch = ", ".join(f"{k}={theirs[k]!r} there, {ours[k]!r} here" for k in differ)
            raise ValueError(f"--from-json {cli.from_json} evaluated other arguments: {mismatch}")
        report, seconds = saved["report"], saved.get("seconds")
    else:
        report = evaluate(
            _eval_args(args), progress=lambda text: print(f"certified: {text}", file=sys.stderr, flush=True)
        )
        seconds = time.perf_counter() - begun
    planner = planner_ratios(args.planner, args.policy) if args.planner else None
    result = check_bar(report, args, planner)
    text = markdown(result, report, seconds)
    if cli.out:
        Path(cli.out).parent.mkdir(parents=True, exist_ok=True)
        Path(f"{cli.out}.md").write_text(text)
        Path(f"{cli.out}.json").write_text(
            json.dumps({**result, "seconds": seconds, "report": report}, indent=2) + "\n"
        )
        print(f"wrote {cli.out}.md and {cli.out}.json", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def planner_ratios(paths, candidate: str) -> dict[str, dict]:
    """Per formation of planner JSONs (one path or several, their rows merged per formation): the candidate's
    events and time over the planner's over it (the planner's row ``rollout:CANDIDATE``, per-start ratios on its
    starts), and on how many starts.

    For a folder of seed runs (``learned:FOLDER``) the planner plans over each seed's run (rows
    ``rollout:learned:FOLDER/seed_<s>``, one ``--base`` per seed): the ratios are the mean over those seeds,
    with the worst seed's (``*_worst``) and the seeds (``seeds``)."""
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    path = ", ".join(map(str, paths))
    merged: dict[str, dict] = {}
    for p in paths:
        for report in json.loads(p.read_text()).get("reports", []):
            into = merged.setdefault(report["formation"], {"formation": report["formation"], "rows": []})
            into["rows"] += report["rows"]
    shield = SHIELD_PREFIX if candidate.startswith(SHIELD_PREFIX) else ""
    name, _, folder = candidate[len(shield) :].partition(":")
    runs = seed_runs(folder) if name == "learned" and folder else []
    out = {}
    for report in merged.values():
        rows = {r["policy"]: r for r in report["rows"]}
        if runs:
            wanted = {s: f"rollout:{shield}learned:{d}" for s, d in runs}
            missing = [s for s, key in wanted.items() if key not in rows]
            if missing:
                raise ValueError(
                    f"{path}: no planner over {candidate!r}'s seed(s) {missing} for {report['formation']} (its rows: "
                    f"{', '.join(rows)}); run python -m experiments.planner with one --base per seed run"
                )
            per = [rows[key] for key in wanted.values()]
            events = [_mean(r, "base_over_planner_events") for r in per]
            times = [_mean(r, "base_over_planner_time") for r in per]
            out[report["formation"]] = {
                "events_vs_planner": float(np.mean(events)),
                "time_vs_planner": float(np.mean(times)),
                "events_vs_planner_worst": float(np.max(events)),
                "time_vs_planner_worst": float(np.max(times)),
                "episodes": min(r["episodes"] for r in per),
                "seeds": sorted(wanted),
            }
            continue
        row = rows.get(f"rollout:{candidate}")
        if row is None:
            raise ValueError(
                f"{path}: no planner over {candidate!r} for {report['formation']} (its rows: {', '.join(rows)}); "
                f"run python -m experiments.planner --base {candidate}"
            )
        out[report["formation"]] = {
            "events_vs_planner": _mean(row, "base_over_planner_events"),
            "time_vs_planner": _mean(row, "base_over_planner_time"),
            "episodes": row["episodes"],
        }
    return out


if __name__ == "__main__":
    raise SystemExit(main())
