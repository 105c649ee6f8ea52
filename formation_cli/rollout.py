"""``formation-env rollout``: a policy-free demo rollout, its metrics and a PNG."""

from __future__ import annotations

import json

import numpy as np

from .common import IMAGE_SUFFIXES, add_formation_arguments, check_output_file, load_formation, seed_type

HELP = "run a policy-free demo rollout, print its metrics, write a PNG"


def add_arguments(p) -> None:
    add_formation_arguments(p)
    p.add_argument(
        "--actions",
        choices=["always", "random"],
        default="always",
        help="'always': every agent triggers every step (the sampled continuous law); "
        "'random': each agent triggers with probability --p",
    )
    p.add_argument("--p", type=float, default=0.3, help="trigger probability for --actions random")
    p.add_argument("--dt", type=float, default=0.01, help="sampling period (s)")
    p.add_argument("--max-cycles", type=int, default=300, help="steps")
    p.add_argument("--init", default=None, help="'formation'/'paper' or 'perturbed' (default: the formation's own)")
    p.add_argument("--noise", type=float, default=0.3, help="perturbation scale (fraction of mean distance)")
    p.add_argument("--local-frames", action="store_true", help="each agent observes in a random frame")
    p.add_argument("--seed", type=seed_type, default=0)
    p.add_argument(
        "--out",
        default="rollout.png",
        help=f"image to write, first and last frame side by side ({', '.join(IMAGE_SUFFIXES)})",
    )
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")


def run(args) -> int:
    from .common import need_matplotlib

    need_matplotlib("rollout")
    import matplotlib.image

    from formation_env import parallel_env

    if not 0.0 <= args.p <= 1.0:
        raise ValueError(f"--p must be a probability in [0, 1], got {args.p}")
    out = check_output_file(args.out, "--out", IMAGE_SUFFIXES)  # (before the rollout, not after)
    env = parallel_env(
        formation=load_formation(args),
        dt=args.dt,
        max_cycles=args.max_cycles,
        init=args.init,
        init_noise=args.noise,
        local_frames=args.local_frames,
        render_mode="rgb_array",
    )
    rng = np.random.default_rng(args.seed)
    env.reset(seed=args.seed)
    first = env.render()
    total = 0.0
    while env.agents:
        if args.actions == "always":
            actions = dict.fromkeys(env.agents, 1)
        else:
            actions = {a: int(rng.random() < args.p) for a in env.agents}
        _, rewards, _, _, _ = env.step(actions)
        total += rewards[env.possible_agents[0]]
    last = env.render()
    env.close()
    metrics = env.last_episode_metrics
    metrics["return_agent_0"] = total
    matplotlib.image.imsave(out, np.concatenate([first, last], axis=1))
    if args.json:
        print(json.dumps(metrics))
    else:
        print(
            f"rollout on {env.formation.name} (n={env.formation.n}, dim={env.formation.dim}), "
            f"actions={args.actions}, dt={args.dt}, {args.max_cycles} steps"
        )
        for key, value in metrics.items():
            print(f"  {key:24s} {value}")
        print(f"wrote {out}")
    return 0
