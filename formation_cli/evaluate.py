"""``formation-env evaluate``: learned policies against the paper's triggers, by docs/model.md's protocol."""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

from experiments.evaluation.protocol import C_SWEEP, GAMMA_SWEEP, PERIOD_SWEEP, SIGMA_SWEEP  # the Pareto sweeps
from experiments.formatting import format_stat

from .common import add_dataclass_arguments, dataclass_from_args, need_matplotlib, seed_type

HELP = "compare trigger policies (learned and hand-designed) on events to convergence and convergence time"

#: Starts of the exact simulator's reference front (each a full exact run per gamma).
EXACT_EPISODES = 20


def add_arguments(p) -> None:
    from experiments.evaluation.protocol import EvalArgs

    add_dataclass_arguments(p, EvalArgs, types={"seed": seed_type})
    p.add_argument("--json", metavar="FILE", help="write the results as JSON ('-' for stdout)")
    p.add_argument("--csv", metavar="FILE", help="write one CSV row per policy and formation ('-' for stdout)")
    p.add_argument("--markdown", metavar="FILE", help="write the results table as markdown ('-' for stdout)")
    p.add_argument("--plot", metavar="DIR", help="write the Pareto plot and one episode per learned policy")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def run(args) -> int:
    import warnings

    from experiments.evaluation.protocol import EvalArgs, evaluate, plan_evaluation

    from .common import check_output_dir, check_output_file, flags_in_errors

    ev = dataclass_from_args(EvalArgs, args)  # (--episodes, --seed, --dt, --max-cycles: before anything else)
    for flag in ("json", "csv", "markdown"):  # (checked before the evaluation, not after)
        check_output_file(getattr(args, flag), f"--{flag}")
    if args.plot:
        need_matplotlib("--plot")
        check_output_dir(args.plot, "--plot")
    with flags_in_errors(args, EvalArgs):
        plan = plan_evaluation(ev)  # (horizon steps, environments, memory, policies: before any work)
    for note in plan["mismatches"]:  # (always shown, even with --quiet: the numbers depend on it)
        print(f"formation-env evaluate: warning: {note}", file=sys.stderr, flush=True)
    say = (lambda text: None) if args.quiet else (lambda text: print(f"evaluate: {text}", file=sys.stderr, flush=True))
    references: dict = {}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*off its training conditions", category=UserWarning)
        report = evaluate(ev, progress=say, references=references, plan=plan)  # (planned once: policies loaded once)
    _write(args, report, say)  # (the tables first: a plotting failure must not lose them)
    if args.plot:
        report["plots"] = [str(p) for p in _plots(ev, report, references, Path(args.plot), say)]
        if args.json and args.json != "-":
            _write(args, report, say, only_json=True)
    return 0


def _write(args, report: dict, say, only_json: bool = False) -> None:
    md = markdown(report)
    outputs = [(args.json, lambda: json.dumps(report, indent=2) + "\n")]
    if not only_json:
        outputs += [(args.csv, lambda: to_csv(report)), (args.markdown, lambda: md)]
    wrote = False
    for target, text in outputs:
        if target:
            wrote = True
            if target == "-":
                sys.stdout.write(text())
            else:
                Path(target).write_text(text())
                say(f"wrote {target}")
    if not wrote and not only_json:
        sys.stdout.write(md)


def markdown(report: dict) -> str:
    p = report["protocol"]
    out = [
        f"{p['episodes']} episodes per row (seeds {p['seeds'][0]}–{p['seeds'][1]}), init `{p['init']}` "
        f"(noise {p['init_noise']}), {_step(p)} (sampled: no inter-event time below dt), horizon "
        f"{_horizon(report)}, no termination at convergence. Events per agent (t = 0 included); "
        f"± is a {p['ci']}; ratios are per-seed against `{p['reference']}` (the paper's distributed trigger). "
        "(n=…): a mean over "
        f"fewer episodes (the converged ones; for events over the horizon, those that did not diverge)."
        + (
            f" Environment options: {', '.join(f'{k}={v}' for k, v in p['env_options'].items())}."
            if p.get("env_options")
            else ""
        )
        + " certified: the sigma of the continuous-time bound dV/dt <= -sigma sum_i |g_i|^2 the policy carries in "
        "this evaluation (docs/margin.md), none without one.",
        "",
        "| formation | policy | converged | stays converged | diverged | events to convergence | convergence "
        "time (s) | events / paper | time / paper | events over horizon | min inter-event (s) | certified |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        gap, n = r["min_inter_event_time"], r["episodes"]
        out.append(
            f"| {r['formation']} | {r['policy']} | {r['converged_fraction']:.0%} | "
            f"{r['stays_converged_fraction']:.0%} | {r['diverged_fraction']:.0%} | "
            f"{format_stat(r['events_to_convergence'], 1, n)} | {format_stat(r['convergence_time'], 3, n)} | "
            f"{format_stat(r['ratio_events_to_convergence'], 3, n)} | "
            f"{format_stat(r['ratio_convergence_time'], 3, n)} | "
            f"{format_stat(r['events_per_agent'], 1, n)} | {'-' if gap is None else f'{gap:.2g}'} | "
            f"{_certified(r.get('certified'))} |"
        )
    for note in p.get("warnings", ()):
        out += ["", f"**Warning:** {note}."]
    if report.get("across_seeds"):
        out += ["", *_across_markdown(report)]
    return "\n".join(out) + "\n"


#: Across-seed rows of the markdown table: metric, label, digits.
_ACROSS_ROWS = (
    ("converged_fraction", "converged", 3),
    ("diverged_fraction", "diverged", 3),
    ("missed_fraction", "not converged where the paper converges", 3),
    ("events_to_convergence", "events to convergence", 2),
    ("convergence_time", "convergence time (s)", 3),
    ("ratio_events_to_convergence", "events / paper", 3),
    ("ratio_convergence_time", "time / paper", 3),
    ("events_per_agent", "events over horizon", 1),
)


def _across_markdown(report: dict) -> list[str]:
    a = report["protocol"]["across_seeds"]
    out = [
        "### Across training seeds",
        "",
        f"Each training seed's value is its mean over the starts above; the mean over seeds with a {a['ci']}; "
        f"per-start ±: {a['per_start_ci95']}; IQM: {a['iqm']}; worst: the worst seed's value. Median seed: "
        f"{a['median_seed']}.",
    ]
    for g in report["across_seeds"]:
        seeds = g["seeds"]
        out += [
            "",
            f"**{g['policy']}** on {g['formation']}: {len(seeds)} seeds ({', '.join(map(str, seeds))}); "
            f"{g['all_starts_converged_fraction']:.0%} of them converge on every start; median seed by "
            f"events / paper: **{g['median_seed']}**.",
            "",
            "| metric | mean over seeds | 95% interval over seeds | per-start ± | IQM | worst (seed) | seeds |",
            "|---|---|---|---|---|---|---|",
        ]
        for metric, label, d in _ACROSS_ROWS:
            m = g["metrics"][metric]
            if m["mean"] is None:
                out.append(f"| {label} | - | - | - | - | - | 0 |")
                continue
            ci = "-" if m["ci95"] is None else f"[{m['ci95'][0]:.{d}f}, {m['ci95'][1]:.{d}f}]"
            half = "-" if m["per_start_ci95"] is None else f"{m['per_start_ci95']:.{d}f}"
            out.append(
                f"| {label} | {m['mean']:.{d}f} | {ci} | {half} | {m['iqm']:.{d}f} | "
                f"{m['worst']:.{d}f} ({m['worst_seed']}) | {m['n']} |"
            )
    return out


def _step(protocol: dict) -> str:
    """The sampling period as the evaluation set it: one ``dt`` in seconds, or a step ``dtau`` in dimensionless
    time that gives each formation its own ``dt = dtau / mean(d_k^2)``."""
    if protocol.get("dtau"):
        return f"dtau = {protocol['dtau']:g} (dimensionless: each formation at dt = dtau / mean(d_k^2) s)"
    return f"dt = {protocol['dt']} s"


def _certified(sigma) -> str:
    """``sigma 0.14`` for a certified row, ``none`` for one without a bound."""
    return "none" if sigma is None else f"sigma {sigma:.3g}"


def _horizon(report: dict) -> str:
    by_formation = {r["formation"]: r["horizon_s"] for r in report["results"]}
    return ", ".join(f"{h:g} s ({name})" for name, h in by_formation.items())


def to_csv(report: dict) -> str:
    """One row per policy and formation; with a folder of seed runs, a first column ``table`` and then one
    ``across_seeds`` row per (folder, formation, metric) after them (cells that do not apply left empty)."""
    buf = io.StringIO()
    rows = []
    across = report.get("across_seeds") or []
    for r in report["results"]:
        row = {"table": "policies"} if across else {}
        for k, v in r.items():
            if isinstance(v, dict):
                row[f"{k}_mean"], row[f"{k}_ci95"] = v["mean"], v["ci95"]
            else:
                row[k] = v
        rows.append(row)
    for g in across:
        for metric, m in g["metrics"].items():
            ci = m.get("ci95") or (None, None)
            rows.append(
                {
                    "table": "across_seeds",
                    "policy": g["policy"],
                    "formation": g["formation"],
                    "metric": metric,
                    "seeds": " ".join(map(str, g["seeds"])),
                    "n_seeds": m["n"],
                    "mean": m["mean"],
                    "ci95_low": ci[0],
                    "ci95_high": ci[1],
                    "per_start_ci95": m.get("per_start_ci95"),
                    "iqm": m.get("iqm"),
                    "worst": m.get("worst"),
                    "worst_seed": m.get("worst_seed"),
                    "all_starts_converged_fraction": g["all_starts_converged_fraction"],
                    "median_seed": g["median_seed"],
                }
            )
    fields = list(dict.fromkeys(k for row in rows for k in row))
    w = csv.DictWriter(buf, fieldnames=fields, restval="")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _plots(ev, report: dict, references: dict, out: Path, say) -> list[Path]:
    """Per formation: the Pareto plot (sweeps, exact gamma-front, the report's policies) and learned episodes."""
    import numpy as np

    from baselines.rollout import run_batch
    from baselines.specs import policy_from_spec
    from experiments.evaluation.figures import plot_episode, plot_pareto, record_episode
    from experiments.evaluation.protocol import env_kwargs_for, summarize
    from experiments.evaluation.stats import mean_ci
    from formation_env.core import resolve_formation, simulate
    from formation_env.vector import FormationVecEnv

    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(ev.seed, ev.seed + ev.episodes))
    written = []
    for spec_f in ev.formations:
        f = resolve_formation(spec_f)
        kwargs = env_kwargs_for(ev, f)
        ref = references[f.name]
        fronts = {}
        for kind, name, values in (
            ("gamma", "distributed", GAMMA_SWEEP),
            ("c", "threshold", C_SWEEP),
            ("period", "periodic", PERIOD_SWEEP),
            ("sigma", "margin", SIGMA_SWEEP),
        ):
            rows = []
            for v in values:
                say(f"{f.name}: {name}:{v:g} (Pareto sweep)")
                s = summarize(run_batch(policy_from_spec(f"{name}:{v}"), seeds, **kwargs), ref)
                rows.append({"param": v, **s})
                if kind == "c" and s["diverged_fraction"] > 0.5:
                    break  # the c-front ends where it diverges
            fronts[kind] = rows
        # The exact simulator's gamma-front from the first starts (continuous time: no dt floor).
        env = FormationVecEnv(min(EXACT_EPISODES, len(seeds)), **kwargs)
        env.reset(seed=seeds[:EXACT_EPISODES])
        starts = env.positions
        rows = []
        for g in GAMMA_SWEEP:
            say(f"{f.name}: exact simulator, gamma {g:g}")
            horizon = kwargs["dt"] * kwargs["max_cycles"]  # (the formation's own dt: under --dtau, dtau / time_unit)
            ms = [simulate(f, "distributed", horizon, p0=p0, gamma=g).metrics for p0 in starts]
            conv = [m for m in ms if m["convergence_time"] is not None]
            rows.append(
                {
                    "param": g,
                    "converged_fraction": len(conv) / len(ms),
                    "events_to_convergence": mean_ci([np.mean(m["events_to_convergence"]) for m in conv]),
                    "convergence_time": mean_ci([m["convergence_time"] for m in conv]),
                }
            )
        fronts["exact_gamma"] = rows
        points = [r for r in report["results"] if r["formation"] == f.name]
        report.setdefault("fronts", {})[f.name] = fronts
        report.setdefault("dominated_by", {})
        for r in points:
            if r["policy"].startswith("learned"):
                report["dominated_by"][f"{f.name}/{r['policy']}"] = dominating(r, fronts, points)
        title = (
            f"{f.name}: {ev.episodes} {ev.init} starts (noise {ev.init_noise}), sampled at dt = {kwargs['dt']:.4g} s; "
            "bars: 95% "
            f"intervals of the means\nexact front: the first {len(starts)} starts in continuous time (no dt floor)"
        )
        written.append(
            plot_pareto(
                {k: fronts[k] for k in ("exact_gamma", "gamma", "c", "period", "sigma")},
                points,
                out / f"pareto_{_slug(f.name)}.png",
                title,
            )
        )
        for r in points:
            if r["policy"].startswith("learned"):
                ep = record_episode(policy_from_spec(r["policy"]), seeds[0], **kwargs)
                written.append(plot_episode(ep, out / f"episode_{_slug(f.name)}_{_slug(r['policy'])}.png"))
    return written


def dominating(point: dict, fronts: dict, others: list[dict]) -> list[str]:
    """Sampled sweep points and other policies with fewer events *and* less time (means), among those that
    converge at least as often as ``point`` (a rule that converges less often does not dominate)."""
    out = []
    mine_e, mine_t = point["events_to_convergence"]["mean"], point["convergence_time"]["mean"]
    if mine_e is None or mine_t is None:
        return ["(never converged)"]
    cands = [(f"{k}={r['param']:g}", r) for k, rows in fronts.items() if k != "exact_gamma" for r in rows]
    cands += [(r["policy"], r) for r in others if r is not point]
    for label, r in cands:
        e, t = r["events_to_convergence"]["mean"], r["convergence_time"]["mean"]
        if r["converged_fraction"] >= point["converged_fraction"] and e is not None and e < mine_e and t < mine_t:
            out.append(label)
    return out


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text).strip("_")
