"""The rollout planner as a teacher: distil its decisions into the trigger network (behaviour cloning, then
DAgger rounds), and measure whether that closes the gap between the learned policy and the planner.

The flow, top to bottom:

1. **Teach.** The planner (:class:`baselines.planner.RolloutTrigger` over a base policy, by default the
   shipped policy with the margin shield) plays training starts of the double tetrahedron and records every
   action it takes. Each step's observation rows are replayed in an env with ``observation="invariant"``
   (the same trajectory: the observation mode changes no dynamics), giving one labelled row per agent and
   step: the six features the network reads, and the planner's fire / hold.
2. **Fit.** The 128x128 tanh network, started from the base's weights, is fitted by cross-entropy to the rows
   (:func:`experiments.iteration.fit`, unweighted here: every decision counts once).
3. **DAgger rounds** (``--rounds``): the fitted student drives the real episodes while the planner labels
   the states the student visits (``behaviour=`` of :meth:`RolloutTrigger.run`), the labels are added, and the
   network is fitted again. This corrects what cloning alone gets wrong: the states the student reaches and
   the planner never does.
4. **Check.** Each round's student is a run folder (``OUT/round_<k>``, read by ``learned:PATH``, acting with
   the shield it was taught under) evaluated on selection starts against the paper's trigger.

Needs the ``train`` extra (torch)::

    python -m experiments.distill --starts 100 --rounds 1 --out runs/distill
    python -m experiments.distill --starts 100 --rounds 1 --seed 1 --out runs/distill_seeds/seed_1  # other data
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from baselines.learned import LearnedPolicy
from baselines.planner import RolloutTrigger, planning_env_kwargs
from baselines.specs import policy_from_spec
from experiments.evaluation.protocol import SELECTION_SEED
from experiments.iteration import IterationArgs, _selection, _write, env_kwargs_of, fit
from experiments.scripts import parse_dataclass, write_rows
from formation_env.core import INVARIANT_FEATURES, resolve_formation
from formation_env.vector import FormationVecEnv

__all__ = ["DistillArgs", "FIRST_SEED", "SEED_BLOCK", "planner_rows", "distill", "main"]

#: First training start of the distillation (apart from PPO's and the iteration's training seeds).
FIRST_SEED = 200_000
#: Training starts per training seed: seed ``k`` plays starts from ``FIRST_SEED + k * SEED_BLOCK`` on.
SEED_BLOCK = 10_000


@dataclass
class DistillArgs:
    """Arguments of the distillation (each field is a flag: ``--base``, ``--starts``, ...)."""

    base: str = "shielded:learned"
    """the planner's base policy (its rollouts); the student starts from its network's weights"""
    formation: str = "double_tetrahedron"
    """the formation taught on"""
    seed: int = 0
    """training seed: which training starts the planner plays (block ``seed`` of SEED_BLOCK starts from
    FIRST_SEED), so that seeds 0-4 are five distillations from disjoint data"""
    starts: int = 100
    """training starts the planner plays per round"""
    rounds: int = 1
    """DAgger rounds after the first cloning (0: behaviour cloning only)"""
    fit_seeds: tuple[int, ...] = (0,)
    """seeds of the network's fit (minibatch order), each its own student: the spread over fits"""
    epochs: int = 40
    """passes over the rows per fit"""
    learning_rate: float = 1e-3
    """Adam step size"""
    batch_size: int = 1024
    """rows per gradient step"""
    selection_episodes: int = 100
    """selection starts for each student's check"""
    out: str = "runs/distill"
    """output folder (created)"""
    torch_threads: int = 1
    """torch threads (1 is fastest on 2 cores)"""

    def __post_init__(self) -> None:
        if any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) for s in self.fit_seeds):
            raise ValueError(f"fit_seeds must be integers, got {self.fit_seeds!r}")
        self.fit_seeds = tuple(int(s) for s in self.fit_seeds)
        if not (
            isinstance(self.learning_rate, (int, float)) and np.isfinite(self.learning_rate) and self.learning_rate > 0
        ):
            raise ValueError(f"learning_rate must be a positive finite number, got {self.learning_rate!r}")
        for name in ("starts", "epochs", "batch_size", "selection_episodes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.rounds, bool) or not isinstance(self.rounds, int) or self.rounds < 0:
            raise ValueError(f"rounds must be a non-negative integer, got {self.rounds!r}")
        if not self.fit_seeds:
            raise ValueError("fit_seeds must name at least one seed")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if (self.rounds + 1) * self.starts > SEED_BLOCK:
            raise ValueError(
                f"(rounds + 1) x starts = {(self.rounds + 1) * self.starts} training starts would reach the next "
                f"training seed's (SEED_BLOCK = {SEED_BLOCK}): use fewer"
            )
        if self.first_start + SEED_BLOCK > SELECTION_SEED:
            raise ValueError(
                f"seed {self.seed}'s training starts from {self.first_start} would reach the selection starts "
                f"({SELECTION_SEED}): use a seed below {(SELECTION_SEED - FIRST_SEED) // SEED_BLOCK}"
            )
        resolve_formation(self.formation)

    @property
    def first_start(self) -> int:
        """The first training start of this seed."""
        return FIRST_SEED + self.seed * SEED_BLOCK


def _learned_of(policy):
    """The :class:`LearnedPolicy` inside ``policy`` (itself, or the one a ``Shielded`` wraps), or None."""
    inner = getattr(policy, "policy", policy)
    return inner if isinstance(inner, LearnedPolicy) else None


def planner_rows(planner: RolloutTrigger, seeds, behaviour=None, **env_kwargs) -> tuple[np.ndarray, np.ndarray, list]:
    """The planner's decisions on ``seeds`` as labelled rows: features ``(N, 6)`` float64, actions ``(N,)``,
    and the episodes' metrics. With ``behaviour`` (a policy), it drives the episodes and the planner only
    labels the states it visits (DAgger); without, the planner's own actions drive them."""
    episodes = planner.run(seeds, record_actions=True, behaviour=behaviour, **env_kwargs)
    kwargs = {**planning_env_kwargs(**env_kwargs), "observation": "invariant"}
    env = FormationVecEnv(len(seeds), **kwargs)
    obs, _ = env.reset(seed=list(seeds))
    driven = [m["driven"] if behaviour is not None else m["actions"] for m in episodes]
    labels = [m["actions"] for m in episodes]
    xs, ys = [], []
    live = np.ones(len(seeds), dtype=bool)
    t = 0
    while live.any():
        act = np.zeros((len(seeds), env.n_agents), dtype=np.int64)
        for b in np.flatnonzero(live):
            act[b] = driven[b][t]
            xs.append(obs[b].astype(np.float64))
            ys.append(labels[b][t])
        obs, _, _, _, infos = env.step(act)
        t += 1
        for b in np.flatnonzero(infos["done"] & live):  # (and it must not end before it)
            if t != len(driven[b]):
                raise RuntimeError(
                    f"start {seeds[b]}: the replay ended at step {t}, its recorded episode at {len(driven[b])}"
                )
        live &= ~infos["done"]
        for b in np.flatnonzero(live):
            if t >= len(driven[b]):  # (the replay must end where the recorded episode did)
                raise RuntimeError(f"start {seeds[b]}: the replay outlived its recorded episode")
    env.close()
    return np.concatenate(xs), np.concatenate(ys), episodes


def distill(args: DistillArgs, say=print) -> Path:
    import torch

    torch.set_num_threads(args.torch_threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = policy_from_spec(args.base)
    learned = _learned_of(base)
    if learned is None or list(learned.config["features"]) != list(INVARIANT_FEATURES):
        raise ValueError(f"base {args.base!r} must be a learned policy on all six features (optionally shielded)")
    shield = getattr(base, "sigma", None) or learned.shield_margin
    start_weights = {f"{kind}{k}": a for k, (W, b) in enumerate(learned.layers) for kind, a in (("W", W), ("b", b))}
    planner = RolloutTrigger(base)
    env_kwargs = dict(formation=args.formation, init="perturbed", init_noise=0.3, dt=0.01, local_frames=True)
    # The students' run folders record the teaching env with the shield, so that they act with it (certified).
    iteration_args = IterationArgs(
        formations=(args.formation,),
        episodes=args.starts,
        shield_margin=shield or 0.0,
        selection_episodes=args.selection_episodes,
        epochs=args.epochs,
        learning_rate=args.learning_rate,
        batch_size=args.batch_size,
        **{k: planning_env_kwargs(**env_kwargs)[k] for k in ("trigger_cost", "time_cost", "divergence_penalty")},
    )
    kwargs = {resolve_formation(args.formation).name: env_kwargs_of(iteration_args, args.formation)}
    # The students' training starts: the base's own and this run's (evaluate refuses any start in the range).
    base_seeds = learned.config.get("training_seeds") or {"first": FIRST_SEED, "last": FIRST_SEED}
    first = args.first_start
    seeds_used = {"first": min(base_seeds["first"], first), "last": max(base_seeds["last"], first)}
    history: list[dict] = []
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    students = {s: None for s in args.fit_seeds}
    for k in range(args.rounds + 1):
        began = time.perf_counter()
        seeds = list(range(first + k * args.starts, first + (k + 1) * args.starts))
        seeds_used["last"] = max(seeds_used["last"], seeds[-1])
        behaviour = None
        if k:  # (DAgger: the first fit seed's student drives; the planner labels where it goes)
            behaviour = LearnedPolicy(students[args.fit_seeds[0]])
        x, y, episodes = planner_rows(planner, seeds, behaviour=behaviour, **env_kwargs)
        xs.append(x)
        ys.append(y)
        X, Y = np.concatenate(xs), np.concatenate(ys)
        say(
            f"distill: round {k}: {len(x)} rows from {len(seeds)} starts ({float(np.mean(y)):.1%} fire), "
            f"{len(X)} in all, planner labels in {time.perf_counter() - began:.0f} s"
        )
        for s in args.fit_seeds:
            weights, info = fit(start_weights, X, Y, np.ones(len(X)), iteration_args, np.random.default_rng(s))
            path = out / f"round_{k}" / f"seed_{s}"
            method = {**asdict(args), "method": "the planner distilled (experiments.distill)", "round": k}
            _write(path, weights, iteration_args, kwargs, 0, len(X), seeds_used, method=method)
            students[s] = path
            row = {"round": k, "fit_seed": s, "rows": len(X), **info}
            for name, m in _selection(path, iteration_args, kwargs).items():
                row.update({f"{name}/{key}": v for key, v in m.items()})
            history.append(row)
            say(f"distill: round {k} fit seed {s}: " + ", ".join(f"{key} {v:.3f}" for key, v in row.items()
                                                                 if isinstance(v, float)))  # fmt: skip
        write_rows(out / "progress.csv", history)
    (out / "args.json").write_text(json.dumps(asdict(args), indent=2) + "\n")
    return out


def main(argv=None) -> int:
    args = parse_dataclass(DistillArgs, argv, __doc__.splitlines()[0])
    distill(args, say=lambda text: print(text, file=sys.stderr, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
