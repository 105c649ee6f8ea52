"""Agent-steps per second of the TorchRL faces, measured in one run (the numbers of docs/torchrl.md).

Run in a venv with the torchrl extra::

    python examples/torchrl_speed.py                # double tetrahedron, 64 copies
    python examples/torchrl_speed.py --copies 256 --formation random_3d_30

Each row steps random actions for about ``--seconds`` seconds (after a short warm-up) with episodes of
``--max-cycles`` steps, so resets are part of the cost; the TorchRL rows as a collector steps (the policy, then
``step_and_maybe_reset``). The batched paths step ``--copies`` copies at once;
``PettingZooWrapper(parallel_env)`` steps one (it wraps a single environment). One torch thread, as on a
sampler. The table is for ratios on one machine, not absolute claims.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def _timed(step, agents_per_step: int, seconds: float) -> float:
    """Agent-steps/s of ``step()`` (called repeatedly) over about ``seconds``, after a warm-up."""
    for _ in range(5):
        step()
    calls, start = 0, time.perf_counter()
    while True:
        step()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return calls * agents_per_step / elapsed


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--formation", default="double_tetrahedron")
    parser.add_argument("--copies", type=int, default=64)
    parser.add_argument("--max-cycles", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=3.0, help="per row")
    args = parser.parse_args(argv)

    import torch
    import torchrl
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import RandomPolicy

    from formation_env import make_formation, parallel_env
    from formation_env.torchrl import FormationTorchRLEnv
    from formation_env.vector import FormationVecEnv

    torch.set_num_threads(1)
    formation = args.formation
    if formation.startswith("random_3d_"):
        formation = make_formation("random_3d", n=int(formation.split("_")[-1]), seed=0)
    kw = dict(formation=formation, init="perturbed", max_cycles=args.max_cycles)
    B = args.copies
    rng = np.random.default_rng(0)

    vec = FormationVecEnv(B, **kw)
    vec.reset(seed=0)
    n = vec.n_agents

    def vec_step():
        vec.step(rng.integers(0, 2, (B, n)))

    rows = [(f"FormationVecEnv (numpy), {B} copies", _timed(vec_step, B * n, args.seconds))]

    def torchrl_loop(env):
        """One ``policy`` + ``step_and_maybe_reset`` call per step: what TorchRL's collectors do each step."""
        policy = RandomPolicy(env.full_action_spec)
        td = [env.reset(seed=0)]

        def step():
            _, td[0] = env.step_and_maybe_reset(policy(td[0]))

        return step

    for copies in (B, 1):
        env = FormationTorchRLEnv(copies, **kw)
        label = f"FormationTorchRLEnv, {copies} cop{'ies' if copies > 1 else 'y'}"
        rows.append((label, _timed(torchrl_loop(env), copies * n, args.seconds)))
    pz = PettingZooWrapper(parallel_env(**kw), use_mask=False, return_state=True)
    base = _timed(torchrl_loop(pz), n, args.seconds)
    rows.append(("PettingZooWrapper(parallel_env), 1 copy", base))

    name = formation if isinstance(formation, str) else formation.name
    print(
        f"machine: {os.cpu_count()} cores, {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"torchrl {torchrl.__version__}; {name} (n={n}), episodes of {args.max_cycles} steps, random actions, "
        f"one torch thread"
    )
    print()
    vec_rate = rows[0][1]
    print(f"| path | agent-steps/s | vs FormationVecEnv ({B} copies) | vs PettingZooWrapper |")
    print("|---|---|---|---|")
    for label, rate in rows:
        print(f"| {label} | {rate:,.0f} | {rate / vec_rate:.3g}x | {rate / base:.3g}x |")


if __name__ == "__main__":
    main()
