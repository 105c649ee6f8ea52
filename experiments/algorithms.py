"""The algorithm table: PPO (Stable-Baselines3) and BenchMARL's algorithms at one budget of agent-steps on one
formation, several training seeds each, scored by the evaluation protocol against the paper::

    python -m experiments.algorithms --runs runs/algorithms --out docs/learning/algorithms

The flow, top to bottom:

1. every (algorithm, seed) run is planned as the :class:`~experiments.training.TrainArgs` of ``formation-env train
   --backend sb3`` (``ppo``) or ``--backend benchmarl --algorithm ALGO`` with the table's budget, reward and seed,
   into ``RUNS/ALGO/seed_<s>``; a run folder already there is reused when its ``config.json`` records exactly those
   arguments (so an interrupted table resumes), and refused when it records others;
2. the missing runs train, ``workers`` at a time, each in its own process with one torch thread, all under the
   same load, so that their wall-clock and agent-steps/s compare (a reused run keeps the cost it recorded when it
   trained);
3. each algorithm's seed runs are evaluated as one folder (``learned:RUNS/ALGO``: a row across seeds) beside the
   paper, on the protocol's held-out starts (:func:`experiments.evaluation.protocol.evaluate`);
4. ``OUT.md`` (the table and its reading), ``OUT.json`` (the evaluation and each run's cost) and ``OUT_curves.png``
   (each run's training curve: converged fraction and events to convergence of its training episodes against
   agent-steps).

Training a BenchMARL algorithm needs the ``benchmarl`` extra (its own venv, see docs/benchmarl.md); a table of
runs that exist already needs neither torch nor BenchMARL (``--no-train``).
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.evaluation.protocol import EVAL_SEED, REFERENCE, EvalArgs, evaluate, seed_runs
from experiments.scripts import parse_dataclass
from experiments.training.args import ALGORITHMS, TrainArgs, available_cores, recorded_args, seed_folder

__all__ = ["TableArgs", "plan_runs", "run_cost", "table_rows", "markdown", "plot_curves", "main"]

#: The algorithm name of Stable-Baselines3's PPO in the table (BenchMARL's names are its own).
PPO = "ppo"
#: Recorded training arguments that do not change what is learned (where it is written, what is printed).
_NOT_TRAINING = ("out", "progress", "verbose")


@dataclass
class TableArgs:
    """Arguments of the algorithm table (each field is a flag: ``--algorithms``, ``--seeds``, ...)."""

    algorithms: tuple[str, ...] = (PPO, "mappo", "ippo", "qmix", "vdn", "iql", "masac", "isac")
    """``ppo`` (Stable-Baselines3) and any of BenchMARL's (``formation-env train --backend benchmarl``)"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """training seeds of every algorithm (the unit of replication: the table reports across them)"""
    timesteps: int = 2_000_000
    """the matched budget: agent-steps of experience per run (the README's quick PPO recipe)"""
    formation: str = "double_tetrahedron"
    """the formation every run trains and is evaluated on"""
    divergence_penalty: float = 20.0
    """reward: one-off cost of diverging (the README's quick recipe; every other reward term at train's default)"""
    workers: int = 2
    """runs trained at once, one process and one torch thread each (at most this machine's cores)"""
    episodes: int = 100
    """held-out starts of the evaluation (seeds from the protocol's first evaluation seed on)"""
    runs: str = "runs/algorithms"
    """the run folders: RUNS/ALGO/seed_<s>"""
    out: str = "docs/learning/algorithms"
    """writes OUT.md, OUT.json and OUT_curves.png"""
    train: bool = True
    """train the missing runs (--no-train: refuse a missing run, e.g. to rebuild the table without torch)"""

    def __post_init__(self) -> None:
        known = (PPO, *ALGORITHMS)
        bad = [a for a in self.algorithms if a not in known]
        if bad or not self.algorithms:
            raise ValueError(f"algorithms {list(self.algorithms)!r}: expected one or more of {', '.join(known)}")
        if len(set(self.algorithms)) != len(self.algorithms):
            raise ValueError(f"algorithms {list(self.algorithms)!r} names one twice")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds {list(self.seeds)!r}: expected one or more distinct training seeds")
        for name in ("timesteps", "workers", "episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)!r}")
        if self.workers > available_cores():  # (more runs than cores: every run slower, their costs not comparable)
            raise ValueError(f"workers must be at most this machine's {available_cores()} cores, got {self.workers}")
        for algorithm in self.algorithms:  # (the formation and the rest, as train checks them, before anything runs)
            train_args(self, algorithm, self.seeds[0])


def train_args(args: TableArgs, algorithm: str, seed: int) -> TrainArgs:
    """The one run of ``algorithm`` at ``seed``: ``formation-env train`` with the table's budget and reward."""
    backend = {"backend": "sb3"} if algorithm == PPO else {"backend": "benchmarl", "algorithm": algorithm}
    return TrainArgs(
        formations=(args.formation,),
        timesteps=args.timesteps,
        divergence_penalty=args.divergence_penalty,
        seed=seed,
        out=str(seed_folder(Path(args.runs) / algorithm, seed)),
        progress=False,
        verbose=0,
        **backend,
    )


def _training_fields(recorded: dict) -> dict:
    """The recorded arguments that decide what a run learns, as JSON has them (tuples as lists), with the
    defaults of fields added since the run trained (a run from before a field existed trained at its default)."""
    defaults = json.loads(json.dumps(recorded_args(TrainArgs())))
    full = {**defaults, **json.loads(json.dumps(recorded))}
    return {k: v for k, v in full.items() if k not in _NOT_TRAINING}


def plan_runs(args: TableArgs) -> tuple[list[TrainArgs], list[TrainArgs]]:
    """``(every run, the runs still to train)``. A run folder with a ``config.json`` is done if it records the
    planned arguments; one that records others, or that holds files but no config (an interrupted run), is a
    ``ValueError`` naming it and what differs (remove it, or choose another ``runs``)."""
    every, todo = [], []
    for algorithm in args.algorithms:
        stray = [s for s, _ in seed_runs(Path(args.runs) / algorithm) if s not in args.seeds]
        if stray:  # (the evaluation reads every seed_<s> folder there: one not planned would join the row)
            raise ValueError(
                f"{Path(args.runs) / algorithm} holds runs of seeds {stray} the table does not train "
                f"(seeds {list(args.seeds)}): add them to seeds, or move them out"
            )
        for seed in args.seeds:
            run = train_args(args, algorithm, seed)
            every.append(run)
            folder = Path(run.out)
            config = folder / "config.json"
            if config.is_file():
                theirs = _training_fields(json.loads(config.read_text())["args"])
                ours = _training_fields(recorded_args(run))
                differ = sorted(k for k in ours.keys() | theirs.keys() if theirs.get(k) != ours.get(k))
                if differ:
                    what = ", ".join(f"{k}={theirs.get(k)!r} there, {ours.get(k)!r} here" for k in differ)
                    raise ValueError(f"run folder {str(folder)!r} was trained with other arguments: {what}")
            elif folder.is_dir() and any(folder.iterdir()):
                raise ValueError(
                    f"run folder {str(folder)!r} holds files but no config.json (an interrupted run?): remove it "
                    "to train it again"
                )
            else:
                todo.append(run)
    return every, todo


def _train(run: TrainArgs) -> str:
    """One run (module level: a spawned worker gets it by name)."""
    from experiments.training.run import train

    return str(train(run))


def check_backends(todo: list[TrainArgs]) -> None:
    """Refuse, before any run starts, to train with a backend this environment cannot import (a BenchMARL run
    failing in its worker would otherwise surface only after the runs queued before it)."""
    from importlib.util import find_spec

    need = {"stable_baselines3": "the train extra"} if any(r.backend == "sb3" for r in todo) else {}
    if any(r.backend == "benchmarl" for r in todo):
        need["benchmarl"] = "the benchmarl extra, in its own venv: docs/benchmarl.md"
    missing = [f"{module} ({extra})" for module, extra in need.items() if find_spec(module) is None]
    if missing:
        raise SystemExit(f"algorithms: training these runs needs {', '.join(missing)}")


def train_missing(todo: list[TrainArgs], workers: int, progress=print) -> None:
    """Train ``todo``, ``workers`` at a time in spawned processes (spawn: a forked torch can deadlock),
    calling ``progress(text)`` as each run ends; the first failure cancels the runs not yet started."""
    label = {run.out: f"{run.algorithm or PPO} seed {run.seed}" for run in todo}
    progress(f"training {len(todo)} run(s), {workers} at a time: {', '.join(label.values())}")
    begun = time.perf_counter()
    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_train, run): run for run in todo}
        try:
            for k, future in enumerate(as_completed(futures), 1):
                folder, run = future.result(), futures[future]
                progress(f"[{k}/{len(todo)}] {label[run.out]} -> {folder} ({time.perf_counter() - begun:.0f} s)")
        except BaseException:
            pool.shutdown(cancel_futures=True)
            raise


def run_cost(folder) -> dict:
    """What a run folder's ``config.json`` says training cost: ``wall_time_s`` and agent-steps/s (``fps``;
    computed from ``timesteps`` and the wall time where a backend did not record it)."""
    config = json.loads((Path(folder) / "config.json").read_text())
    wall, steps = float(config["wall_time_s"]), int(config["timesteps"])
    return {"wall_time_s": wall, "agent_steps": steps, "fps": float(config.get("fps") or steps / wall)}


def _metric(row: dict, name: str) -> dict:
    return row["metrics"].get(name) or {"mean": None}


def table_rows(args: TableArgs, report: dict, costs: dict[str, list[dict]]) -> list[dict]:
    """One row per algorithm (and the paper's first): across-seed means and worst seeds of the evaluation, and
    the median training cost over seeds."""
    paper = next(r for r in report["results"] if r["policy"] == REFERENCE)
    rows = [
        {
            "algorithm": "paper",
            "events": paper["events_to_convergence"]["mean"],
            "time": paper["convergence_time"]["mean"],
            "converged": paper["converged_fraction"],
        }
    ]
    across = {r["policy"]: r for r in report.get("across_seeds", [])}
    for algorithm in args.algorithms:
        a = across[f"learned:{Path(args.runs) / algorithm}"]
        runs = costs[algorithm]
        rows.append(
            {
                "algorithm": algorithm,
                "events": _metric(a, "events_to_convergence")["mean"],
                "time": _metric(a, "convergence_time")["mean"],
                "converged": _metric(a, "converged_fraction")["mean"],
                "converged_worst": _metric(a, "converged_fraction").get("worst"),
                "diverged": _metric(a, "diverged_fraction")["mean"],
                "events_ratio": _metric(a, "ratio_events_to_convergence"),
                "time_ratio": _metric(a, "ratio_convergence_time"),
                "missed_worst": _metric(a, "missed_fraction").get("worst"),
                "all_starts_seeds": a["all_starts_converged_fraction"],
                "seeds": a["seeds"],
                # (medians: one seed slowed by other work on the machine moves a mean, not the median)
                "wall_time_s": float(np.median([c["wall_time_s"] for c in runs])),
                "fps": float(np.median([c["fps"] for c in runs])),
            }
        )
    return rows


def _f(x, spec: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _ratio(stat: dict) -> str:
    if stat.get("mean") is None:
        return "-"
    ci = stat.get("ci95")
    band = f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else ""
    return f"{stat['mean']:.3f}{band} (worst {_f(stat.get('worst'))})"


def _usable(row: dict) -> bool:
    """An algorithm that learned a trigger worth ranking: every seed converges on every start the paper does."""
    return row.get("missed_worst") == 0.0 and row.get("events_ratio", {}).get("mean") is not None


def reading(rows: list[dict]) -> str:
    """Which algorithm learns best at this budget, and what it costs, in words from the rows."""
    learned = rows[1:]
    ppo = next((r for r in learned if r["algorithm"] == PPO), None)
    usable = sorted((r for r in learned if _usable(r)), key=lambda r: r["events_ratio"]["mean"])
    failed = [r["algorithm"] for r in learned if not _usable(r)]
    text = []
    if usable:
        best = usable[0]
        cost = f"{best['wall_time_s']:.0f} s a seed at {best['fps']:,.0f} agent-steps/s"
        if ppo is not None and best is not ppo:
            cost += f" ({best['wall_time_s'] / ppo['wall_time_s']:.2f}x PPO's wall-clock)"
        text.append(
            f"Fewest events among the algorithms whose every seed converges wherever the paper does: "
            f"**{best['algorithm']}**, {best['events_ratio']['mean']:.3f}x the paper's events at "
            f"{_f(best['time_ratio']['mean'])}x its time (mean over seeds), {cost}."
        )
        if len(usable) > 1:
            text.append(
                "Then: "
                + "; ".join(
                    f"{r['algorithm']} {r['events_ratio']['mean']:.3f}x at {_f(r['time_ratio']['mean'])}x"
                    for r in usable[1:]
                )
                + "."
            )
    else:
        text.append("No algorithm has every seed converging wherever the paper does at this budget.")
    if failed:
        text.append(
            "Some seed misses starts the paper converges on (or never converges): "
            + ", ".join(
                f"{r['algorithm']} (worst seed misses {_f(r['missed_worst'], '.0%')}, "
                f"{_f(r['converged'], '.0%')} converged on average)"
                for r in learned
                if r["algorithm"] in failed
            )
            + "."
        )
    return " ".join(text)


def markdown(args: TableArgs, rows: list[dict], report: dict, seconds: dict) -> str:
    p = report["protocol"]
    out = [
        f"# Algorithms compared: {', '.join(args.algorithms)}",
        "",
        f"`python -m experiments.algorithms` ({seconds['train']:.0f} s training this time, "
        f"{seconds['evaluate']:.0f} s evaluating): every algorithm trained for {args.timesteps:,} agent-steps on the "
        f"{args.formation.replace('_', ' ')} with divergence penalty {args.divergence_penalty:g} (every other reward "
        f"term and PPO setting at `formation-env train`'s defaults; BenchMARL's own settings otherwise, see "
        f"[BenchMARL](../benchmarl.md)), training seeds {', '.join(map(str, args.seeds))}, {args.workers} runs at "
        f"a time on one core each. Evaluated on {p['episodes']} held-out starts (seeds {p['seeds'][0]}-"
        f"{p['seeds'][1]}, init `{p['init']}`, noise {p['init_noise']}, dt {p['dt']} s) against the paper's "
        "distributed trigger on the same starts. Events are per agent, to convergence; ratios are means of "
        "per-start ratios over the converged starts, as mean over seeds [95% bootstrap interval over seeds] "
        "(worst seed). `missed`: starts the paper converges on and the worst seed does not. Wall-clock and "
        "agent-steps/s: what each run's `config.json` recorded when it trained, the median over seeds "
        "(`OUT.json` has every run's); runs trained by one invocation of this command share its load, runs it "
        "reused were timed when they trained.",
        "",
        reading(rows),
        "",
        "| algorithm | events | time (s) | converged (worst seed) | diverged | events / paper | time / paper | "
        "missed (worst) | wall-clock / seed (s) | agent-steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["algorithm"] == "paper":
            out.append(f"| paper | {_f(r['events'], '.2f')} | {_f(r['time'])} | {r['converged']:.0%} | | 1 | 1 | | | |")
            continue
        out.append(
            f"| {r['algorithm']} | {_f(r['events'], '.2f')} | {_f(r['time'])} | {_f(r['converged'], '.0%')} "
            f"({_f(r['converged_worst'], '.0%')}) | {_f(r['diverged'], '.0%')} | {_ratio(r['events_ratio'])} | "
            f"{_ratio(r['time_ratio'])} | {_f(r['missed_worst'], '.0%')} | {r['wall_time_s']:.0f} | "
            f"{r['fps']:,.0f} |"
        )
    out += [
        "",
        "The curves are the training episodes of the *sampling* policy (each action drawn from the policy, with "
        "exploration); the table scores the *greedy* actor that `policy.npz` holds (the argmax: the categorical "
        "policy's mode, or the greedy action of the Q-values, no epsilon), which is what `formation-env evaluate` "
        "and every learned policy of this project run. Where the two differ, the curve converges and the row "
        "does not.",
        "",
        f"![training curves]({Path(args.out).name}_curves.png)",
        "",
    ]
    return "\n".join(out)


def _curve(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(agent-steps, converged fraction, events to convergence) of a run's progress.csv, rows with episodes."""
    steps, conv, events = [], [], []
    with (folder / "progress.csv").open() as fh:
        for row in csv.DictReader(fh):
            c, e = row.get("trigger/converged_fraction", ""), row.get("trigger/events_to_convergence", "")
            if c == "" or row.get("time/total_timesteps", "") == "":
                continue
            steps.append(float(row["time/total_timesteps"]))
            conv.append(float(c))
            events.append(float(e) if e != "" else np.nan)
    return np.array(steps), np.array(conv), np.array(events)


#: Iterations each training curve is averaged over (a trailing mean: one iteration ends a handful of episodes).
SMOOTHING = 5


def _smooth(values: np.ndarray, window: int = SMOOTHING) -> np.ndarray:
    """The trailing mean of ``values`` over ``window`` entries, NaN (iterations without converged episodes) left
    out; NaN where the whole window is."""
    out = np.full(len(values), np.nan)
    for k in range(len(values)):
        part = values[max(0, k - window + 1) : k + 1]
        if np.isfinite(part).any():
            out[k] = np.nanmean(part)
    return out


def plot_curves(args: TableArgs, path, paper_events: float | None = None) -> Path:
    """Each run's training curve, one colour per algorithm, one line per seed: the converged fraction and the
    events to convergence of the training episodes that ended in each iteration (the sampling policy, not the
    greedy actor the table evaluates), a trailing mean over :data:`SMOOTHING` iterations, against agent-steps."""
    from experiments.figures import figure, save

    fig = figure(figsize=(11, 4.4), dpi=110)
    ax_c, ax_e = fig.subplots(1, 2)
    colours = [f"C{k}" for k in range(10)]
    for k, algorithm in enumerate(args.algorithms):
        for j, seed in enumerate(args.seeds):
            steps, conv, events = _curve(seed_folder(Path(args.runs) / algorithm, seed))
            label = algorithm if j == 0 else None
            ax_c.plot(steps, _smooth(conv), color=colours[k % 10], lw=1.0, alpha=0.85, label=label)
            ax_e.plot(steps, _smooth(events), color=colours[k % 10], lw=1.0, alpha=0.85, label=label)
    if paper_events is not None:
        ax_e.axhline(paper_events, color="k", ls="--", lw=1, label="paper (evaluation)")
    ax_c.set(xlabel="agent-steps", ylabel="converged fraction of training episodes", ylim=(-0.02, 1.02))
    ax_c.legend(fontsize=8, ncol=2, loc="center right")
    ax_e.set(xlabel="agent-steps", ylabel="events per agent to convergence (training episodes)")
    ax_e.set_yscale("log")
    if paper_events is not None:
        ax_e.legend(handles=ax_e.get_lines()[-1:], fontsize=8)
    fig.suptitle(
        f"Training curves on the {args.formation.replace('_', ' ')} (the sampling policy), one line per training "
        f"seed, mean over {SMOOTHING} iterations"
    )
    fig.tight_layout()
    return save(fig, path)


def main(argv=None) -> int:
    args = parse_dataclass(TableArgs, argv, __doc__.splitlines()[0])

    def progress(text: str) -> None:
        print(f"algorithms: {text}", file=sys.stderr, flush=True)

    every, todo = plan_runs(args)
    seconds = {"train": 0.0}
    if todo:
        if not args.train:
            missing = ", ".join(run.out for run in todo)
            raise SystemExit(f"algorithms: --no-train, and these runs are missing: {missing}")
        check_backends(todo)
        begun = time.perf_counter()
        train_missing(todo, args.workers, progress)
        seconds["train"] = time.perf_counter() - begun
    costs = {a: [run_cost(run.out) for run in every if (run.algorithm or PPO) == a] for a in args.algorithms}
    eval_args = EvalArgs(
        policies=(REFERENCE, *(f"learned:{Path(args.runs) / a}" for a in args.algorithms)),
        formations=(args.formation,),
        episodes=args.episodes,
        seed=EVAL_SEED,
    )
    begun = time.perf_counter()
    report = evaluate(eval_args, progress=progress)
    seconds["evaluate"] = time.perf_counter() - begun
    rows = table_rows(args, report, costs)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_curves(args, Path(f"{out}_curves.png"), rows[0]["events"])
    Path(f"{out}.md").write_text(markdown(args, rows, report, seconds))
    record = {"args": {k: getattr(args, k) for k in TableArgs.__dataclass_fields__}, "seconds": seconds}
    record.update(costs=costs, rows=rows, report=report)
    Path(f"{out}.json").write_text(json.dumps(record, indent=2) + "\n")
    progress(f"wrote {out}.md, {out}.json and {out}_curves.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
