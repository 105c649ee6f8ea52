"""How far one policy-improvement step gets: the rollout planner beside the learned policy, the margin rule,
the shielded learned policy and the paper, on the evaluation protocol's starts.

For each formation: the evaluation protocol's starts (:func:`experiments.evaluation.protocol.env_kwargs_for`:
``init="perturbed"``, ``init_noise`` 0.3, ``dt`` 0.01, its horizon, seeds from ``--seed``), every compared
policy in the protocol's environment, and :class:`baselines.planner.RolloutTrigger` over each ``--base`` in
the planning environment (the same starts, with the shipped policy's training reward and termination at
convergence: :func:`baselines.planner.planning_env_kwargs`). Events to convergence and convergence time are
the same in both environments (nothing before convergence depends on the reward or on stopping there; the
script checks it on the compared policies). Ratios are against the paper on the same starts (the mean of
per-start ratios, as the protocol reports them)::

    python -m experiments.planner --formation double_tetrahedron --episodes 20 --base learned \\
        --base shielded:learned --horizon 0 --seed 10000000 --out runs/planner/double_tetrahedron
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from baselines.planner import PLANNING_KEYS, RolloutTrigger, planning_env_kwargs
from baselines.rollout import run_batch
from baselines.specs import policy_from_spec
from experiments.evaluation.protocol import (
    EVAL_SEED,
    REFERENCE,
    EvalArgs,
    check_disjoint_seeds,
    env_kwargs_for,
    summarize,
)
from experiments.evaluation.stats import mean_ci
from experiments.formatting import format_stat
from formation_env.core import resolve_formation

__all__ = ["COMPARED", "measure", "markdown", "main"]

#: The policies the planner is set beside (the paper is the reference of every ratio).
COMPARED = ("learned", "margin:0.14", "shielded:learned", REFERENCE)


def _planning_kwargs(eval_kwargs: dict) -> dict:
    """The planning environment on the evaluation's starts: its reward and termination replaced."""
    keep = {k: v for k, v in eval_kwargs.items() if k not in (*PLANNING_KEYS, "terminate_on_convergence")}
    return planning_env_kwargs(**keep)


def _row(name: str, episodes: list[dict], reference: list[dict], planning: list[dict], **extra) -> dict:
    """One policy's summary (the protocol's :func:`summarize` against the paper), with its return under the
    planning reward (``planning``: its episodes in the planning environment)."""
    s = summarize(episodes, reference)
    return {
        "policy": name,
        **{k: s[k] for k in ("episodes", "converged_fraction", "diverged_fraction")},
        **{
            k: s[k]
            for k in (
                "events_to_convergence",
                "convergence_time",
                "ratio_events_to_convergence",
                "ratio_convergence_time",
            )
        },
        "planning_return": summarize(planning)["return"],
        "per_start": [
            {
                "seed": m["seed"],
                "events_to_convergence": None
                if m["events_to_convergence"] is None
                else float(np.mean(m["events_to_convergence"])),
                "convergence_time": m["convergence_time"],
                "planning_return": p["return"],
            }
            for m, p in zip(episodes, planning)
        ],
        **extra,
    }


def _base_over_planner(base: list[dict], planned: list[dict]) -> dict:
    """The base's events to convergence and convergence time over the planner's on the same starts: the mean of
    per-start ratios (over the starts where both converged), as the protocol's ratios to the paper."""
    etc_b, etc_p = (
        [None if m["events_to_convergence"] is None else float(np.mean(m["events_to_convergence"])) for m in eps]
        for eps in (base, planned)
    )
    return {
        "base_over_planner_events": mean_ci([a / b if a is not None and b else None for a, b in zip(etc_b, etc_p)]),
        "base_over_planner_time": mean_ci(
            [
                a["convergence_time"] / b["convergence_time"]
                if a["convergence_time"] is not None and b["convergence_time"]
                else None
                for a, b in zip(base, planned)
            ]
        ),
    }


def measure(formation: str, episodes: int, seed: int, bases, horizon: int | None, progress=print) -> dict:
    """Every compared policy and the planner over each base on ``episodes`` starts of ``formation``."""
    f = resolve_formation(formation)
    args = EvalArgs(formations=(f.name,), episodes=episodes, seed=seed)
    eval_kwargs = env_kwargs_for(args, f)
    plan_kwargs = _planning_kwargs(eval_kwargs)
    seeds = list(range(seed, seed + episodes))
    for spec in dict.fromkeys((*COMPARED, *bases)):  # (as evaluate does: no learned policy on its training starts)
        check_disjoint_seeds(policy_from_spec(spec), seeds)
    with warnings.catch_warnings():  # (the planning reward's penalty is below a whole horizon's time cost)
        warnings.simplefilter("ignore", UserWarning)
        runs, planned = {}, {}
        for spec in COMPARED:
            progress(f"{f.name}: {spec}")
            runs[spec] = run_batch(policy_from_spec(spec), seeds, **eval_kwargs)
            planned[spec] = run_batch(policy_from_spec(spec), seeds, **plan_kwargs)
            for a, b in zip(runs[spec], planned[spec]):  # (stopping at convergence changes nothing before it)
                if (a["events_to_convergence"], a["convergence_time"]) != (
                    b["events_to_convergence"],
                    b["convergence_time"],
                ):
                    raise AssertionError(
                        f"{spec} seed {a['seed']}: the planning env changed the run before convergence"
                    )
        ref = runs[REFERENCE]
        rows = [_row(spec, runs[spec], ref, planned[spec]) for spec in COMPARED]
        for base in bases:
            planner = RolloutTrigger(policy_from_spec(base), horizon)
            begun, cpu = time.perf_counter(), time.process_time()
            start = [begun]

            def report(k, m, base=base, start=start):
                etc = m["events_to_convergence"]
                progress(
                    f"{f.name}: planner over {base}: start {k} (seed {m['seed']}) ended after {m['steps']} steps, "
                    f"events to convergence {'-' if etc is None else f'{np.mean(etc):.2f}'}, "
                    f"t_c {m['convergence_time']}, {time.perf_counter() - start[0]:.0f} s in"
                )

            eps = planner.run(seeds, progress=report, **plan_kwargs)
            wall, cpu = time.perf_counter() - begun, time.process_time() - cpu
            base_return = {m["seed"]: m["return"] for m in planned[base]} if base in planned else None
            if base_return is None:
                base_return = {m["seed"]: m["return"] for m in run_batch(policy_from_spec(base), seeds, **plan_kwargs)}
            rows.append(
                _row(
                    planner.name,
                    eps,
                    ref,
                    eps,
                    wall_s_per_start=wall / episodes,
                    cpu_s_per_start=cpu / episodes,
                    starts_above_base=int(sum(m["return"] > base_return[m["seed"]] for m in eps)),
                    starts_below_base=int(sum(m["return"] < base_return[m["seed"]] for m in eps)),
                    **_base_over_planner(
                        runs[base] if base in runs else run_batch(policy_from_spec(base), seeds, **eval_kwargs), eps
                    ),
                )
            )
    return {
        "formation": f.name,
        "n": f.n,
        "dim": f.dim,
        "episodes": episodes,
        "seeds": [seeds[0], seeds[-1]],
        "horizon_steps": eval_kwargs["max_cycles"],
        "planner_horizon": horizon,
        "planning_reward": {k: plan_kwargs[k] for k in (*PLANNING_KEYS, "terminate_on_convergence")},
        "rows": rows,
    }


def markdown(report: dict, command: str) -> str:
    """One formation's table."""
    out = [
        f"### {report['formation']} (n = {report['n']}, {report['dim']}-D), {report['episodes']} starts "
        f"(seeds {report['seeds'][0]}-{report['seeds'][1]})",
        "",
        f"`{command}`; planner horizon: "
        + ("the whole episode" if report["planner_horizon"] is None else f"{report['planner_horizon']} steps")
        + f"; episode horizon {report['horizon_steps']} steps.",
        "",
        "| policy | events to convergence | convergence time (s) | converged | events / paper | time / paper "
        "| return (planning reward) | starts above / below base | base / planner: events | base / planner: time "
        "| wall s / start | CPU s / start |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        timing = (
            f"{r['starts_above_base']} / {r['starts_below_base']} | {format_stat(r['base_over_planner_events'], 3)} | "
            f"{format_stat(r['base_over_planner_time'], 3)} | {r['wall_s_per_start']:.1f} | {r['cpu_s_per_start']:.1f}"
            if "wall_s_per_start" in r
            else " | | | | "
        )
        out.append(
            f"| {r['policy']} | {format_stat(r['events_to_convergence'])} | {format_stat(r['convergence_time'])} | "
            f"{r['converged_fraction']:.2f} | {format_stat(r['ratio_events_to_convergence'], 3)} | "
            f"{format_stat(r['ratio_convergence_time'], 3)} | {format_stat(r['planning_return'], 3)} | {timing} |"
        )
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--formation", action="append", help="a formation (repeatable; default double_tetrahedron)")
    parser.add_argument("--episodes", type=int, default=20, help="starts per formation")
    parser.add_argument("--base", action="append", help="a policy spec to plan over (repeatable; default learned)")
    parser.add_argument("--horizon", type=int, default=0, help="planner horizon in steps; 0: the whole episode")
    parser.add_argument("--seed", type=int, default=EVAL_SEED, help="first evaluation seed")
    parser.add_argument("--out", help="write OUT.json and OUT.md (default: the markdown to stdout only)")
    cli = parser.parse_args(argv)
    if cli.episodes < 1:
        parser.error(f"--episodes must be a positive integer, got {cli.episodes}")
    if cli.horizon < 0:
        parser.error(f"--horizon must be 0 (the whole episode) or a positive number of steps, got {cli.horizon}")
    if cli.seed < 0:
        parser.error(f"--seed must be a non-negative integer, got {cli.seed}")
    bases = cli.base or ["learned"]
    for spec in bases:
        try:
            policy_from_spec(spec)
        except (ValueError, TypeError) as exc:
            parser.error(f"--base {spec!r}: {exc}")
    command = "python -m experiments.planner " + " ".join(sys.argv[1:] if argv is None else argv)
    reports = []
    for formation in cli.formation or ["double_tetrahedron"]:
        reports.append(
            measure(
                formation,
                cli.episodes,
                cli.seed,
                bases,
                cli.horizon or None,
                progress=lambda text: print(text, file=sys.stderr, flush=True),
            )
        )
    text = "\n".join(markdown(r, command) for r in reports)
    if cli.out:
        out = Path(cli.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps({"command": command, "reports": reports}, indent=2) + "\n")
        out.with_suffix(".md").write_text(text)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
