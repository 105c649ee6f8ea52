"""Train a trigger policy with PPO and compare it with the paper's distributed trigger.

One readable flow on the public API (``formation-env train`` / ``evaluate``
wrap the same steps with more options)::

    python examples/train_ppo.py --timesteps 2000000 --out runs/example

Needs the ``train`` extra. The settings are the SB3 block of docs/sb3.md (the shipped
recipe's reward and network at 2 M steps); how they do across training seeds is
that page's table written by ``examples/sb3_seeds.py``. The shipped policy's
recipe (``formation-env train``, 15 M steps) is reported across five seeds in
the README's results.
"""

import argparse

import torch
from stable_baselines3 import PPO

from baselines import DistributedEventTrigger, LearnedPolicy
from baselines.rollout import run_batch
from experiments.evaluation.protocol import EVAL_SEED, EvalArgs, env_kwargs_for, summarize
from experiments.training import save_run
from formation_env.sb3 import SB3FormationVecEnv

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--timesteps", type=int, default=2_000_000)
parser.add_argument("--out", default="runs/example")
cli = parser.parse_args()

# 1. The environment for learning: invariant observations (one size for every formation),
#    a fresh perturbed start per episode, the episode ends at convergence, so the return is
#    -(trigger_cost * (events to convergence per agent - 1) + time_cost * 4 * seconds to converge)
#    (the t = 0 event is free; 4 = mean d_k^2 on the double tetrahedron).
env_kwargs = dict(
    formation="double_tetrahedron",
    observation="invariant",
    init="perturbed",
    local_frames=True,
    terminate_on_convergence=True,
    max_cycles=500,
    trigger_cost=0.15,
    time_cost=0.25,
    divergence_penalty=20.0,
)
venv = SB3FormationVecEnv(16, **env_kwargs)  # 16 copies x 5 agents = 80 slots of one shared policy

# 2. PPO, one torch thread (several times faster than two on a 2-core machine).
torch.set_num_threads(1)
model = PPO(
    "MlpPolicy",
    venv,
    n_steps=128,
    batch_size=2048,
    n_epochs=5,
    gamma=0.995,
    seed=0,
    device="cpu",
    policy_kwargs=dict(net_arch=[128, 128]),
)
model.learn(cli.timesteps)
run = save_run(model, cli.out, [env_kwargs])  # model.zip, policy.npz, config.json

# 3. Evaluate on held-out perturbed starts by the evaluation protocol: no termination at
#    convergence, the same seeds for both policies, seeds disjoint from training.
seeds = range(EVAL_SEED, EVAL_SEED + 50)
eval_kwargs = env_kwargs_for(EvalArgs(), "double_tetrahedron")  # the protocol's env: 12 s, no termination
paper = run_batch(DistributedEventTrigger(), seeds, **eval_kwargs)
learned = run_batch(LearnedPolicy(cli.out), seeds, **eval_kwargs)
for name, episodes in (("paper", paper), ("learned", learned)):
    s = summarize(episodes, reference=paper)
    ev, ct, ratio = (
        s["events_to_convergence"]["mean"],
        s["convergence_time"]["mean"],
        s["ratio_events_to_convergence"]["mean"],
    )
    print(
        f"{name:8s} converged {s['converged_fraction']:.0%}   events to convergence per agent "
        f"{'-' if ev is None else f'{ev:.1f}'}   convergence time {'-' if ct is None else f'{ct:.3f}'} s   "
        f"events / paper {'-' if ratio is None else f'{ratio:.3f}'}"
    )
