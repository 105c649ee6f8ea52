"""Rollout policy iteration: improve a trigger policy by asking, state by state, whether firing or holding is
cheaper, and teaching the answer to the network (approximate policy iteration as classification).

One iteration, CleanRL style, top to bottom:

1. **Visit.** Run the current policy ``pi`` (a run folder, acting in numpy) on training starts of every
   formation, with the margin rule as the environment's shield (``shield_margin``: the policy learned carries
   the paper's guarantee), and note each episode's length.
2. **Ask.** Pick ``labels_per_episode`` (step, agent) pairs per episode. For each, two *twin* copies of the
   episode run in one batched :class:`~formation_env.vector.FormationVecEnv`: same seed, so the same start and
   the same actions of ``pi`` up to that step; there the agent fires in one twin and holds in the other, and
   from then on both follow ``pi`` to the episode's end (convergence, divergence or ``max_cycles``). The
   environment is deterministic, so the twins' return difference is exactly ``Q_pi(fire) - Q_pi(hold)`` under
   the training reward (events and time outside tolerance, with the reward's weights): no noise, no critic.
   Pairs where the two are equal (the shield fires anyway, or the step changes nothing) carry no label.
3. **Teach.** Add the labelled features to the dataset (DAgger-style aggregation over iterations) and fit the
   network (the same 128x128 tanh MLP, started from the current weights) by cross-entropy weighted by
   ``|Q(fire) - Q(hold)|``: the greedy policy of ``Q_pi`` is the one-step improvement of ``pi``.
4. **Check.** Evaluate the new policy on selection starts (never trained on, never reported on) against the
   paper's trigger; keep every iteration's run folder and copy the best (by the training reward's return on
   those starts) to ``OUT``.

Needs the ``train`` extra (torch)::

    python -m experiments.iteration --start learned --out runs/iteration --iterations 6

Every iteration writes ``OUT/iter_<k>/`` (a run folder ``learned:PATH`` reads: policy.npz, config.json) and a
line of ``OUT/progress.csv``; ``OUT`` itself is the chosen iteration's run folder.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from baselines.learned import LearnedPolicy, write_run
from baselines.rollout import run_batch
from baselines.specs import policy_from_spec
from experiments.evaluation.protocol import REFERENCE, SELECTION_SEED
from experiments.scripts import parse_dataclass, write_rows
from formation_env.core import INVARIANT_FEATURES, resolve_formation
from formation_env.vector import FormationVecEnv

__all__ = ["IterationArgs", "label_twins", "iterate", "main"]

#: First training seed of the iterations (above any PPO run's training seeds, below the selection seeds).
FIRST_SEED = 100_000
#: Where the next block of training starts begins (experiments.distill's), which the iterations must not reach.
NEXT_BLOCK = 200_000
#: Return differences at or below this are ties (float64 roundoff of returns of order 1).
TIE = 1e-9


@dataclass
class IterationArgs:
    """Arguments of rollout policy iteration (each field is a flag: ``--start``, ``--formations``, ...)."""

    start: str = "learned"
    """the policy improved first: ``learned`` (the shipped model) or ``learned:PATH`` (a run folder)"""
    formations: tuple[str, ...] = ("double_tetrahedron",)
    """formations trained on (their starts alternate in every iteration)"""
    iterations: int = 6
    """policy-improvement steps"""
    episodes: int = 256
    """training episodes per formation and iteration (each a fresh start)"""
    labels_per_episode: int = 16
    """(step, agent) pairs asked per episode (two twin rollouts each)"""
    shield_margin: float = 0.14
    """the environment's margin shield while visiting and asking (0: none; 0.14 is the paper's guarantee)"""
    trigger_cost: float = 0.15
    """reward: cost of one event (team mean per step), the shipped recipe's"""
    time_cost: float = 0.25
    """reward: cost per unit of dimensionless time outside tolerance"""
    divergence_penalty: float = 20.0
    """reward: one-off cost of diverging"""
    max_cycles: int = 500
    """steps per training episode (it ends at convergence)"""
    epochs: int = 40
    """passes over the aggregated dataset per iteration"""
    learning_rate: float = 1e-3
    """Adam step size"""
    batch_size: int = 1024
    """labels per gradient step"""
    aggregate: bool = True
    """keep every iteration's labels (DAgger); False: fit on the current iteration's only"""
    selection_episodes: int = 100
    """selection starts per formation for the per-iteration check (seeds from the protocol's SELECTION_SEED)"""
    seed: int = 0
    """seed of the label sampling and the network's minibatches (training starts: FIRST_SEED + ...)"""
    out: str = "runs/iteration"
    """output folder (created)"""
    torch_threads: int = 1
    """torch threads (1 is fastest on 2 cores)"""

    def __post_init__(self) -> None:
        if isinstance(self.formations, str):
            self.formations = (self.formations,)
        self.formations = tuple(self.formations)
        if not self.formations:
            raise ValueError("formations must name at least one formation")
        if not (
            isinstance(self.learning_rate, (int, float))
            and math.isfinite(self.learning_rate)
            and self.learning_rate > 0
        ):
            raise ValueError(f"learning_rate must be a positive finite number, got {self.learning_rate!r}")
        names = (
            "iterations",
            "episodes",
            "labels_per_episode",
            "epochs",
            "batch_size",
            "max_cycles",
            "selection_episodes",
        )
        for name in names:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not 0.0 <= self.shield_margin < 1.0:
            raise ValueError(f"shield_margin must be 0 (no shield) or a margin in (0, 1), got {self.shield_margin!r}")
        last = FIRST_SEED + self.iterations * len(self.formations) * self.episodes - 1
        if last >= NEXT_BLOCK:
            raise ValueError(
                f"iterations x formations x episodes = {last - FIRST_SEED + 1} training starts from {FIRST_SEED} would "
                f"reach {NEXT_BLOCK} (the distillation's starts, and above them the selection starts): use fewer"
            )
        if not self.start.startswith("learned"):
            raise ValueError(f"start must be learned or learned:PATH (a run folder), got {self.start!r}")
        for spec in self.formations:
            resolve_formation(spec)


def env_kwargs_of(args: IterationArgs, formation: str) -> dict:
    """The training environment of ``formation``: invariant observations, the reward, termination at
    convergence, the shield."""
    return dict(
        formation=formation,
        observation="invariant",
        init="perturbed",
        init_noise=0.3,
        dt=0.01,
        trigger_cost=args.trigger_cost,
        time_cost=args.time_cost,
        error_weight=0.0,
        divergence_penalty=args.divergence_penalty,
        reward_mode="team",
        max_cycles=args.max_cycles,
        local_frames=True,
        terminate_on_convergence=True,
        **({"shield_margin": args.shield_margin} if args.shield_margin else {}),
    )


def label_twins(policy, seeds, steps, agents, **env_kwargs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Q(fire)`` and ``Q(hold)`` of agent ``agents[k]`` at step ``steps[k]`` of the episode of ``seeds[k]``
    under ``policy`` (the whole episode's return with that one action set), and that agent's observation row
    there: ``(K,)``, ``(K,)`` float64 and ``(K, obs_dim)`` float32.

    Two copies per pair (``2k``: fire, ``2k + 1``: hold) of one batched env, reset with the pair's seed; every
    copy follows ``policy`` except for its one agent at its one step; each copy's return is summed until its
    episode ends (the env's team reward: agent 0's). A pair whose episode ends before its step gets NaN.
    ``policy`` must be memoryless and deterministic (a :class:`LearnedPolicy`, a rule).
    """
    seeds, steps, agents = (np.asarray(x, dtype=np.int64) for x in (seeds, steps, agents))
    K = len(seeds)
    env = FormationVecEnv(2 * K, **env_kwargs)
    policy.bind(env).reset()
    obs, _ = env.reset(seed=np.repeat(seeds, 2).tolist())
    at = np.repeat(steps, 2)
    who = np.repeat(agents, 2)
    variant = np.tile([1, 0], K)
    rows = np.zeros((K, obs.shape[-1]), dtype=np.float32)
    asked = np.zeros(2 * K, dtype=bool)
    returns = np.zeros(2 * K)
    live = np.ones(2 * K, dtype=bool)
    copies = np.arange(2 * K)
    t = 0  # (the step every live copy is at: all were reset together, and an ended one leaves ``live``)
    while live.any():
        actions = policy.act(obs, env.state() if policy.needs_state else None)
        now = live & (at == t)
        if now.any():
            actions[copies[now], who[now]] = variant[now]
            asked |= now
            fire = now & (variant == 1)
            rows[copies[fire] // 2] = obs[copies[fire], who[fire]]
        obs, rewards, _, _, infos = env.step(actions)
        returns[live] += rewards[live, 0]
        live &= ~infos["done"]
        t += 1
    env.close()
    q_fire, q_hold = returns[0::2].copy(), returns[1::2].copy()
    missed = ~(asked[0::2] & asked[1::2])
    q_fire[missed] = q_hold[missed] = np.nan
    return q_fire, q_hold, rows


def _mlp(weights: dict):
    import torch

    n = len(weights) // 2
    layers: list = []
    for k in range(n):
        W, b = weights[f"W{k}"], weights[f"b{k}"]
        lin = torch.nn.Linear(W.shape[1], W.shape[0], dtype=torch.float64)
        with torch.no_grad():
            lin.weight.copy_(torch.as_tensor(W))
            lin.bias.copy_(torch.as_tensor(b))
        layers += [lin] + ([torch.nn.Tanh()] if k < n - 1 else [])
    return torch.nn.Sequential(*layers)


def _weights_of(model) -> dict[str, np.ndarray]:
    import torch

    lins = [m for m in model if isinstance(m, torch.nn.Linear)]
    out = {}
    for k, lin in enumerate(lins):
        out[f"W{k}"] = lin.weight.detach().numpy().copy()
        out[f"b{k}"] = lin.bias.detach().numpy().copy()
    return out


def fit(weights: dict, x: np.ndarray, y: np.ndarray, w: np.ndarray, args: IterationArgs, rng) -> tuple[dict, dict]:
    """The network of ``weights`` fitted to labels ``y`` (0 hold / 1 fire) of features ``x`` ``(N, k)`` by
    cross-entropy weighted by ``w`` ``(N,)`` (normalised to mean 1); returns the new weights and the fit's
    numbers (weighted loss and weighted accuracy before and after)."""
    import torch

    torch.set_num_threads(args.torch_threads)
    model = _mlp(weights)
    opt = torch.optim.Adam(model.parameters(), lr=args.learning_rate)
    X, Y = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y, dtype=torch.int64)
    W = torch.as_tensor(w / w.mean(), dtype=torch.float64)

    def measure():
        with torch.no_grad():
            z = model(X)
            loss = (torch.nn.functional.cross_entropy(z, Y, reduction="none") * W).mean().item()
            acc = ((z.argmax(1) == Y).double() * W).sum().item() / W.sum().item()
        return loss, acc

    before = measure()
    for _ in range(args.epochs):
        order = rng.permutation(len(x))
        for start in range(0, len(x), args.batch_size):
            idx = torch.as_tensor(order[start : start + args.batch_size])
            loss = (torch.nn.functional.cross_entropy(model(X[idx]), Y[idx], reduction="none") * W[idx]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    after = measure()
    return _weights_of(model), {"loss_before": before[0], "acc_before": before[1], "loss": after[0], "acc": after[1]}


def _selection(path: Path, args: IterationArgs, kwargs: dict[str, dict]) -> dict:
    """Per formation on the selection starts, as ``formation-env evaluate --policy learned:PATH --seed
    SELECTION_SEED`` runs it (the protocol's environment; the run acts with the shield it records): events and
    time ratios to the paper, converged and missed fractions, the protocol's return; and ``objective``, the
    mean return of the training environment (its reward, ending at convergence) on the same starts: what the
    iterations optimise, and what chooses among them."""
    from experiments.evaluation.protocol import EvalArgs, env_kwargs_for, summarize

    ev = EvalArgs(formations=tuple(kwargs), episodes=args.selection_episodes, seed=SELECTION_SEED)
    seeds = range(SELECTION_SEED, SELECTION_SEED + args.selection_episodes)
    out = {}
    for name in kwargs:
        kw = env_kwargs_for(ev, resolve_formation(kwargs[name]["formation"]))
        ref = run_batch(policy_from_spec(REFERENCE), seeds, **kw)
        s = summarize(run_batch(LearnedPolicy(path), seeds, **kw), ref)
        out[name] = {
            "events": s["ratio_events_to_convergence"]["mean"],
            "time": s["ratio_convergence_time"]["mean"],
            "converged": s["converged_fraction"],
            "missed": s["missed_fraction"],
            "return": s["return"]["mean"],
            "objective": float(
                np.mean([m["return"] for m in run_batch(LearnedPolicy(path, shield=0.0), seeds, **kwargs[name])])
            ),
        }
    return out


def _write(
    path: Path,
    weights: dict,
    args: IterationArgs,
    kwargs: dict[str, dict],
    k: int,
    labels: int,
    seeds: dict,
    method: dict | None = None,
) -> None:
    """Iteration ``k``'s run folder (``k = -1``: the start's weights); ``seeds``: the start's training seeds,
    which the recorded range covers beside this method's own (evaluate refuses starts in it). ``method``: what
    ``config.json`` records as the run's arguments (default: this iteration's); ``seeds`` then is the whole
    range already."""
    import torch

    path.mkdir(parents=True, exist_ok=True)
    if method is None:
        last = FIRST_SEED + (k + 1) * len(args.formations) * args.episodes - 1
        first, last = min(seeds["first"], FIRST_SEED), max(seeds["last"], last)
        method = {**asdict(args), "method": "rollout policy iteration (experiments.iteration)", "iteration": k}
    else:
        first, last = seeds["first"], seeds["last"]
    write_run(
        path,
        weights,
        list(kwargs.values()),
        INVARIANT_FEATURES,
        labels,
        {"torch": torch.__version__},
        args=method,
        training_seeds={"first": first, "last": last},
    )


def iterate(args: IterationArgs, say=print) -> Path:
    """Run the iterations; returns ``OUT`` (the chosen iteration's run folder)."""
    import torch

    torch.set_num_threads(args.torch_threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    kwargs = {resolve_formation(f).name: env_kwargs_of(args, f) for f in args.formations}
    start = policy_from_spec(args.start)
    assert isinstance(start, LearnedPolicy)
    if list(start.config["features"]) != list(INVARIANT_FEATURES):
        raise ValueError(f"{args.start} reads {start.config['features']}; iteration trains on all six features")
    weights = {f"{kind}{k}": a for k, (W, b) in enumerate(start.layers) for kind, a in (("W", W), ("b", b))}
    start_seeds = start.config.get("training_seeds") or {"first": FIRST_SEED, "last": FIRST_SEED}
    current = out / "iter_0"
    _write(current, weights, args, kwargs, -1, 0, start_seeds)
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    ws: list[np.ndarray] = []
    history = [{"iteration": 0, **_flat(_selection(current, args, kwargs))}]
    say(f"iteration: 0 (start {args.start}): {_show(history[-1])}")
    for k in range(args.iterations):
        began = time.perf_counter()
        pi = LearnedPolicy(current, shield=0.0)  # (the environment's shield acts for it)
        x_k, y_k, w_k = [], [], []
        for j, (name, kw) in enumerate(kwargs.items()):
            first = FIRST_SEED + (k * len(kwargs) + j) * args.episodes
            seeds = np.arange(first, first + args.episodes)
            lengths = np.array([m["steps"] for m in run_batch(pi, seeds, **kw)])
            per = args.labels_per_episode
            ep_seeds = np.repeat(seeds, per)
            steps = np.concatenate([rng.integers(1, max(int(L), 2), size=per) for L in lengths])
            n = resolve_formation(kw["formation"]).n
            agents = rng.integers(0, n, size=len(ep_seeds))
            q_fire, q_hold, rows = label_twins(pi, ep_seeds, steps, agents, **kw)
            diff = q_fire - q_hold
            keep = np.isfinite(diff) & (np.abs(diff) > TIE)
            x_k.append(rows[keep].astype(np.float64))
            y_k.append((diff[keep] > 0).astype(np.int64))
            w_k.append(np.abs(diff[keep]))
            say(
                f"iteration {k + 1}: {name}: {len(diff)} pairs asked, {int(keep.sum())} labelled, "
                f"{float(np.mean(diff[keep] > 0)) if keep.any() else 0:.0%} say fire"
            )
        if args.aggregate:
            xs, ys, ws = xs + x_k, ys + y_k, ws + w_k
        else:
            xs, ys, ws = x_k, y_k, w_k
        x, y, w = np.concatenate(xs), np.concatenate(ys), np.concatenate(ws)
        weights, fit_info = fit(weights, x, y, w, args, rng)
        current = out / f"iter_{k + 1}"
        _write(current, weights, args, kwargs, k, len(x), start_seeds)
        row = {"iteration": k + 1, "labels": len(x), **fit_info, **_flat(_selection(current, args, kwargs))}
        row["seconds"] = round(time.perf_counter() - began, 1)
        history.append(row)
        say(f"iteration: {k + 1}: {_show(row)}")
        write_rows(out / "progress.csv", history)
    best = max(history, key=lambda r: r["mean_objective"])
    chosen = out / f"iter_{best['iteration']}"
    for name in ("policy.npz", "config.json"):
        shutil.copy(chosen / name, out / name)
    (out / "chosen.json").write_text(
        json.dumps({"iteration": best["iteration"], "by": "mean training-reward return on the selection starts"}) + "\n"
    )
    say(
        f"iteration: chose iteration {best['iteration']} (best training-reward return on the selection starts) -> {out}"
    )
    return out


def _flat(selection: dict) -> dict:
    row: dict = {}
    for name, m in selection.items():
        for key, v in m.items():
            row[f"{name}/{key}"] = v
    row["mean_objective"] = float(np.mean([m["objective"] for m in selection.values()]))
    return row


def _show(row: dict) -> str:
    parts = []
    for key, v in row.items():
        if key.endswith(("/events", "/time", "/converged")) and v is not None:
            parts.append(f"{key} {v:.3f}")
    if "acc" in row:
        parts.append(f"fit acc {row['acc_before']:.3f} -> {row['acc']:.3f}")
    return ", ".join(parts)


def main(argv=None) -> int:
    args = parse_dataclass(IterationArgs, argv, __doc__.splitlines()[0])
    iterate(args, say=lambda text: print(text, file=sys.stderr, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
