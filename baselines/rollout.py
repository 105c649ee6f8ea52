"""Running a policy in the sampled environment: one episode (:func:`run_episode`, the PettingZoo env) or one
episode per seed at once (:func:`run_batch`, the vector env)."""

from __future__ import annotations

import numpy as np

from formation_env import parallel_env
from formation_env.vector import FormationVecEnv

from .policies import Policy

__all__ = ["run_episode", "run_batch"]


def run_episode(policy: Policy, seed: int = 0, **env_kwargs) -> dict:
    """One episode of ``policy`` in ``parallel_env(**env_kwargs)``.

    Returns docs/model.md's metrics plus ``return`` (agent 0's, the team return
    under the default team reward) and ``steps``.
    """
    env = parallel_env(**env_kwargs)
    policy.bind(env).reset()
    obs, _ = env.reset(seed=seed)
    total, steps = 0.0, 0
    while env.agents:
        o = np.stack([obs[a] for a in env.possible_agents])
        actions = policy.act(o, env.state() if policy.needs_state else None)
        obs, rewards, _, _, _ = env.step({a: int(actions[i]) for i, a in enumerate(env.possible_agents)})
        total += rewards[env.possible_agents[0]]
        steps += 1
    metrics = env.last_episode_metrics
    assert metrics is not None  # (the loop ran to the episode's end)
    metrics.update({"return": total, "steps": steps})
    env.close()
    return metrics


def run_batch(policy: Policy, seeds, *, on_step=None, **env_kwargs) -> list[dict]:
    """One episode per seed, all at once in a :class:`FormationVecEnv`: docs/model.md's metrics of each, plus
    ``return``.

    An episode ends at divergence or after ``max_cycles`` steps (no
    termination at convergence unless ``env_kwargs`` ask for it).
    ``on_step(env, actions, infos, live)``, if given, is called after every
    step, before the ended copies leave ``live`` (``(B,)`` bool: the copies
    whose episode that step belonged to; a copy that ended is already reset,
    so read its ``env`` arrays only where ``live & ~infos["done"]``).
    """
    seeds = [int(s) for s in seeds]
    env = FormationVecEnv(len(seeds), **env_kwargs)
    policy.bind(env).reset()
    obs, _ = env.reset(seed=seeds)
    results: list[dict | None] = [None] * len(seeds)
    returns = np.zeros(len(seeds))
    live = np.ones(len(seeds), dtype=bool)
    while live.any():
        actions = policy.act(obs, env.state() if policy.needs_state else None)
        obs, rewards, _, _, infos = env.step(actions)
        returns[live] += rewards[live, 0]
        if on_step is not None:
            on_step(env, actions, infos, live)
        for b in np.flatnonzero(infos["done"] & live):
            results[b] = {**infos["episode_metrics"][b], "return": float(returns[b]), "seed": seeds[b]}
        live &= ~infos["done"]
    env.close()
    return results  # type: ignore[return-value]  # (every copy's episode has ended: no None is left)
