"""Run the Stable-Baselines3 block of docs/sb3.md for several training seeds and tabulate what each learned.

docs/sb3.md claims its SB3 block trains a policy that converges on every held-out
start with fewer events than the paper's trigger, for *every* seed; this script
is how that claim (and the page's table of it) is produced::

    python examples/sb3_seeds.py                    # seeds 0-4, prints the markdown table
    python examples/sb3_seeds.py --write-page       # ... and puts it in docs/sb3.md
    python examples/sb3_seeds.py --reuse            # re-evaluate runs/sb3/seed_<s> without retraining

For each seed it executes the page's block verbatim except for ``seed=<s>``
(taken from docs/sb3.md the way ``tests/experiments/test_learning.py`` takes it), saves the
model as a run folder ``runs/sb3/seed_<s>`` (``experiments.training.save_run``),
and evaluates every seed's policy and the paper's distributed trigger on the
same held-out perturbed starts (seeds from 4,000,000, disjoint from training and from the starts that chose
the block's settings;
the evaluation protocol's 12 s horizon, no termination at convergence). Needs
the ``train`` extra. Seeds run one after another, each with one torch thread
(what the block sets).
"""

import argparse
import ast
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from experiments.formatting import format_value

ROOT = Path(__file__).resolve().parent.parent
#: First held-out start of the table: starts used for nothing before it. (Starts from 3,000,000 chose the
#: block's settings among the candidates of docs/learning/experiments.md, and the block-verbatim test draws its
#: starts there; the README's headline results use experiments.evaluation.protocol.EVAL_SEED = 10,000,000.)
HELD_OUT_SEED = 4_000_000
#: The page that holds the block and its table (the one copy of both: the README links to it).
PAGE = ROOT / "docs" / "sb3.md"
#: Markers around the generated table in PAGE.
BEGIN, END = "<!-- sb3_seeds: begin -->", "<!-- sb3_seeds: end -->"


def sb3_block(page: Path = PAGE) -> str:
    """The page's one python block that builds an ``SB3FormationVecEnv``."""
    blocks = [b for b in re.findall(r"```python\n(.*?)```", page.read_text(), re.S) if "SB3FormationVecEnv(" in b]
    if len(blocks) != 1:
        raise ValueError(f"{page} must have exactly one python block with SB3FormationVecEnv(, found {len(blocks)}")
    return blocks[0]


def with_seed(block: str, seed: int) -> str:
    """``block`` with its one ``seed=<int>`` replaced by ``seed=<seed>``."""
    text, count = re.subn(r"\bseed=\d+", f"seed={int(seed)}", block)
    if count != 1:
        raise ValueError(f"the SB3 block must contain exactly one seed=<int>, found {count}")
    return text


def block_env_kwargs(block: str) -> dict:
    """The keyword arguments of the block's ``SB3FormationVecEnv(...)`` call (literals only), for config.json."""
    for node in ast.walk(ast.parse(block)):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "SB3FormationVecEnv":
            return {kw.arg: ast.literal_eval(kw.value) for kw in node.keywords}
    raise ValueError("the SB3 block has no SB3FormationVecEnv(...) call")


def train_seed(block: str, seed: int, out: Path) -> float:
    """Execute the block with ``seed``, save its model as the run folder ``out``; returns the training seconds."""
    from experiments.training import save_run

    scope: dict = {}
    start = time.perf_counter()
    exec(with_seed(block, seed), scope)  # noqa: S102 - the page's own code
    wall = time.perf_counter() - start
    model, copies = scope["model"], scope["venv"].copies
    save_run(
        model,
        out,
        [block_env_kwargs(block)],
        wall_time_s=round(wall, 1),
        training_seeds={"first": seed, "last": seed + copies - 1},
    )  # copy b is seeded seed + b
    return wall


def table(rows: list[dict], episodes: int) -> str:
    """The markdown table of ``rows`` (one per seed) and a one-line summary under it."""
    lines = [
        "| seed | converged | diverged | events / paper | time / paper | training (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['converged']:.0%} | {r['diverged']:.0%} | {format_value(r['events'], '.3f')} | "
            f"{format_value(r['time'], '.3f')} | {r['wall']:.0f} |"
        )
    every = sum(r["converged"] == 1.0 for r in rows)
    ev = [r["events"] for r in rows if r["events"] is not None]
    tm = [r["time"] for r in rows if r["time"] is not None]
    summary = (
        f"{every} of {len(rows)} seeds converge on all {episodes} held-out starts; events / paper "
        f"{min(ev):.3f}–{max(ev):.3f} (mean {np.mean(ev):.3f}), time / paper {min(tm):.3f}–{max(tm):.3f}, "
        f"training {min(r['wall'] for r in rows):.0f}–{max(r['wall'] for r in rows):.0f} s"
        if ev
        else f"{every} of {len(rows)} seeds converge on all {episodes} held-out starts"
    )
    return "\n".join(lines) + "\n\n" + summary + "."


def write_table(text: str, page: Path = PAGE) -> None:
    """Replace what stands between the markers in ``page`` with ``text``."""
    old = page.read_text()
    if old.count(BEGIN) != 1 or old.count(END) != 1:
        raise ValueError(f"{page} must contain {BEGIN} and {END} once each")
    head, rest = old.split(BEGIN)
    page.write_text(head + BEGIN + "\n" + text + "\n" + END + rest.split(END, 1)[1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="training seeds")
    parser.add_argument("--out", default="runs/sb3", help="run folders go to OUT/seed_<s>")
    parser.add_argument("--episodes", type=int, default=100, help="held-out starts per seed")
    parser.add_argument("--first-start", type=int, default=HELD_OUT_SEED, help="seed of the first held-out start")
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="evaluate run folders that already exist instead of retraining them (the table then "
        "reports the training seconds in their config.json)",
    )
    parser.add_argument("--write-page", action="store_true", help="put the table in docs/sb3.md between its markers")
    cli = parser.parse_args(argv)
    if cli.episodes <= 0:
        parser.error(f"--episodes must be a positive integer, got {cli.episodes}")
    if cli.first_start < 0:
        parser.error(f"--first-start must be a non-negative integer, got {cli.first_start}")
    if any(s < 0 for s in cli.seeds):
        parser.error(f"--seeds must be non-negative integers, got {cli.seeds}")

    from baselines import DistributedEventTrigger, LearnedPolicy
    from baselines.rollout import run_batch
    from experiments.evaluation.protocol import EvalArgs, env_kwargs_for, summarize

    block = sb3_block()
    eval_kwargs = env_kwargs_for(EvalArgs(), "double_tetrahedron")  # the protocol's env: 12 s, no termination
    starts = range(cli.first_start, cli.first_start + cli.episodes)
    paper = run_batch(DistributedEventTrigger(), starts, **eval_kwargs)
    rows = []
    for k, seed in enumerate(cli.seeds):
        folder = Path(cli.out) / f"seed_{seed}"
        if cli.reuse and (folder / "config.json").is_file():
            print(f"seed {seed} ({k + 1}/{len(cli.seeds)}): reusing {folder}", file=sys.stderr, flush=True)
            wall = json.loads((folder / "config.json").read_text())["wall_time_s"]
        else:
            print(
                f"seed {seed} ({k + 1}/{len(cli.seeds)}): training the SB3 block -> {folder}",
                file=sys.stderr,
                flush=True,
            )
            wall = train_seed(block, seed, folder)
        s = summarize(run_batch(LearnedPolicy(folder), starts, **eval_kwargs), reference=paper)
        rows.append(
            dict(
                seed=seed,
                converged=s["converged_fraction"],
                diverged=s["diverged_fraction"],
                events=s["ratio_events_to_convergence"]["mean"],
                time=s["ratio_convergence_time"]["mean"],
                wall=wall,
            )
        )
        print(
            f"seed {seed}: trained in {wall:.0f} s; converged {rows[-1]['converged']:.0%}, diverged "
            f"{rows[-1]['diverged']:.0%}, events / paper {format_value(rows[-1]['events'], '.3f')}",
            file=sys.stderr,
            flush=True,
        )
    text = table(rows, cli.episodes)
    print(text)
    if cli.write_page:
        write_table(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
