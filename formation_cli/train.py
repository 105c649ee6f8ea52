"""``formation-env train``: PPO (Stable-Baselines3, or Ray RLlib) on the invariant observation, one policy for all
agents."""

from __future__ import annotations

HELP = (
    "train a shared trigger policy with PPO (needs the train extra, or the rllib extra with --backend rllib), or "
    "with a BenchMARL algorithm (--backend benchmarl --algorithm mappo|ippo|qmix|vdn|iql|masac|isac); "
    "writes a run folder (with --seeds, one per seed: OUT/seed_<s>)"
)


def add_arguments(p) -> None:
    from experiments.training import TrainArgs

    from .common import add_dataclass_arguments

    add_dataclass_arguments(p, TrainArgs)
    # (a sentinel, not TrainArgs' 0: run tells "--seed 0 --seeds 1 2", refused, from "--seeds 1 2")
    p.set_defaults(seed=None)


def run(args) -> int:
    from experiments.training import TrainArgs, check_folders, train

    from .common import check_output_dir, dataclass_from_args

    if args.seed is not None and args.seeds:
        raise ValueError(
            f"give --seed ({args.seed}) or --seeds ({' '.join(map(str, args.seeds))}), not both: "
            "--seeds trains one run per seed, each at its own seed"
        )
    if args.seed is None:
        args.seed = TrainArgs.seed  # (the dataclass default)
    targs = dataclass_from_args(TrainArgs, args)  # (every field checked; messages name the flags)
    if targs.backend == "benchmarl":
        try:
            import benchmarl  # noqa: F401
        except ImportError:
            raise ValueError(
                "--backend benchmarl needs BenchMARL: pip install torch==2.13.0 -e '.[torchrl,benchmarl]' "
                "(torch named in the same command, so pip keeps the CPU build)"
            ) from None
    elif targs.backend == "rllib":
        try:
            import ray.rllib  # noqa: F401
        except ImportError:
            raise ValueError(
                "--backend rllib needs Ray RLlib: pip install -e '.[rllib]' in its own virtual "
                "environment (RLlib pins gymnasium; the CPU build of torch first: "
                "pip install torch==2.13.0)"
            ) from None
    else:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            raise ValueError(
                "training needs Stable-Baselines3: pip install -e '.[train]' "
                "(the CPU build of torch first: pip install torch==2.13.0)"
            ) from None
    check_folders(targs, "--out")  # (every run folder, before any training: not empty unless --overwrite)
    check_output_dir(targs.out, "--out")  # (writable, before the training, not after)
    train(targs)
    return 0
