"""Training runs: one run, or one per training seed (in worker processes), into run folders that are all
checked before anything trains. :func:`train` hands each run to its backend (:mod:`.sb3`, :mod:`.rllib`,
:mod:`.benchmarl`)."""

from __future__ import annotations

from pathlib import Path

from baselines.learned import RUN_DIRS, RUN_FILES, RUN_GLOBS

from .args import TrainArgs, seed_folder
from .rllib import train_rllib
from .sb3 import train_sb3

__all__ = ["train", "train_seeds", "check_folders", "check_out_folder"]


def train(args: TrainArgs) -> Path:
    """Train as ``args`` says (PPO on sb3 or rllib, ``args.algorithm`` on benchmarl); returns the run folder.

    With ``args.seeds``, one run per seed in ``args.out/seed_<s>`` (:func:`train_seeds`); returns ``args.out``.
    A non-empty run folder is refused unless ``args.overwrite`` (:func:`check_folders`), before any training.
    """
    if args.seeds:
        train_seeds(args)
        return Path(args.out)
    ((one, clear, label),) = check_folders(args)
    _remove(clear)
    return _train_one(one, label)


def _train_one(args: TrainArgs, label: str = "") -> Path:
    if args.backend == "benchmarl":
        from .benchmarl import train_benchmarl  # (imports benchmarl and torch: the benchmarl extra)

        return train_benchmarl(args, label=label)
    if args.backend == "rllib":
        return train_rllib(args, label=label)
    return train_sb3(args, label=label)


def check_folders(args: TrainArgs, flag: str = "out") -> list[tuple[TrainArgs, list[Path], str]]:
    """Every run folder ``args`` will write, checked now (:func:`check_out_folder`; with seeds, every seed's and
    the root's, before any training starts): ``[(arguments of one run, what overwrite removes first, label)]``.
    ``flag`` names the argument in messages (``--out`` on the command line)."""
    if not args.seeds:
        return [(args, check_out_folder(args.out, args.overwrite, flag), "")]
    root = Path(args.out)
    if root.exists() and not root.is_dir():
        raise ValueError(f"{flag} {str(root)!r} is a file, not a folder")
    root_clear = []
    if _is_run(root):
        if not args.overwrite:
            raise ValueError(
                f"{flag} {str(root)!r} holds a run ({', '.join(_run_entries(root))}); seed runs go into "
                "its seed_<s> folders, and a run beside them would hide them from evaluate: choose "
                "another folder, or pass --overwrite (overwrite=True) to remove that run's own files"
            )
        root_clear = _run_entries(root, full=True)
    plan = []
    for s in args.seeds:
        one = _seed_args(args, s)
        plan.append((one, check_out_folder(one.out, args.overwrite, flag), f"seed {s}"))
    if root_clear:
        plan[0] = (plan[0][0], root_clear + plan[0][1], plan[0][2])
    return plan


def _seed_args(args: TrainArgs, seed: int) -> TrainArgs:
    """The arguments of one seed of a seeds run: exactly ``train --seed SEED --out OUT/seed_SEED``."""
    from dataclasses import replace

    return replace(args, seed=seed, seeds=(), workers=1, out=str(seed_folder(args.out, seed)))


def train_seeds(args: TrainArgs) -> list[Path]:
    """One run per seed of ``args.seeds``, ``args.out/seed_<s>``, each the run ``--seed s --out`` that folder
    writes; ``args.workers`` at a time in worker processes (spawned: each its own torch threads). Every seed's
    folder is checked before the first starts. Returns the run folders, in the order of ``args.seeds``."""
    if not args.seeds:
        raise ValueError("train_seeds needs seeds, got none (train(args) trains the one seed of args.seed)")
    plan = check_folders(args)
    workers = min(args.workers, len(plan))
    if workers == 1:
        return [_clear_and_train(*job) for job in plan]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # (spawn, not fork: a forked torch can deadlock, and every worker then starts from the same clean state)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_clear_and_train, *job) for job in plan]
        try:
            return [f.result() for f in futures]
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _clear_and_train(args: TrainArgs, clear: list[Path], label: str) -> Path:
    """Remove what overwrite clears, then train (module level: a spawned worker gets it by name)."""
    _remove(clear)
    return _train_one(args, label)


def _run_entries(folder: Path, full: bool = False) -> list:
    """The entries of ``folder`` that a run's layout owns (names, or paths with ``full``)."""
    found = [folder / n for n in (*RUN_FILES, *RUN_DIRS) if (folder / n).exists()]
    for pattern in RUN_GLOBS:
        found += sorted(folder.glob(pattern))
    return found if full else [p.name + ("/" if p.is_dir() else "") for p in found]


def _is_run(folder: Path) -> bool:
    return folder.is_dir() and any((folder / n).is_file() for n in ("config.json", "policy.npz"))


def check_out_folder(out, overwrite: bool, flag: str = "out") -> list[Path]:
    """Refuse to train into a non-empty folder unless ``overwrite``; return what ``overwrite`` then removes.

    Only the run layout's own entries (:data:`RUN_FILES`, :data:`RUN_GLOBS`, :data:`RUN_DIRS`) are removed:
    a TensorBoard file of the old run must not sit beside the new one, and anything else of the user's stays.
    A folder of seed runs (``seed_<s>/`` run folders) is refused as the folder of one run even with
    ``overwrite``: the run would hide the seeds from ``evaluate``.
    """
    folder = Path(out)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{flag} {str(out)!r} is a file, not a folder")
    if not folder.is_dir():
        return []
    entries = sorted(p.name for p in folder.iterdir())
    if not entries:
        return []
    seeds = [e for e in entries if e.startswith("seed_") and _is_run(folder / e)]
    if seeds:
        more = ", ..." if len(seeds) > 3 else ""
        raise ValueError(
            f"{flag} {str(out)!r} holds seed runs ({', '.join(seeds[:3])}{more}): train one run "
            "elsewhere, or add seeds there with seeds (--seeds)"
        )
    if not overwrite:
        shown = ", ".join(entries[:4]) + (f", ... ({len(entries)} entries)" if len(entries) > 4 else "")
        raise ValueError(
            f"{flag} {str(out)!r} is not empty ({shown}); training would overwrite it: choose an "
            "empty folder, or pass --overwrite (overwrite=True) to remove the run's own files there "
            f"({', '.join((*RUN_FILES, *RUN_GLOBS, *(d + '/' for d in RUN_DIRS)))}) and keep the rest"
        )
    return _run_entries(folder, full=True)


def _remove(paths: list[Path]) -> None:
    import shutil

    for path in paths:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
