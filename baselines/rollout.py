"""Running a policy in the sampled environment."""

from __future__ import annotations

import numpy as np

from formation_env import parallel_env

from .policies import Policy

__all__ = ["run_episode"]


def run_episode(policy: Policy, seed: int = 0, **env_kwargs) -> dict:
    """One episode of ``policy`` in ``parallel_env(**env_kwargs)``.

    Returns DESIGN.md's metrics plus ``return`` (agent 0's, the team return
    under the default team reward) and ``steps``.
    """
    env = parallel_env(**env_kwargs)
    policy.bind(env).reset()
    obs, _ = env.reset(seed=seed)
    total, steps, infos = 0.0, 0, {}
    while env.agents:
        o = np.stack([obs[a] for a in env.possible_agents])
        actions = policy.act(o, env.state() if policy.needs_state else None)
        obs, rewards, _, _, infos = env.step({a: int(actions[i]) for i, a in enumerate(env.possible_agents)})
        total += rewards[env.possible_agents[0]]
        steps += 1
    metrics = dict(infos[env.possible_agents[0]]["episode_metrics"])
    metrics.update({"return": total, "steps": steps})
    env.close()
    return metrics
