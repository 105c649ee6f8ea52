"""One-step, agent-by-agent rollout over a base policy: how much better than the base one policy-improvement
step gets (issue 18, item 4).

At every step of the real episode, the base policy proposes an action for every agent; then each agent ``i``
in turn (agents before ``i`` take the action already decided for them, agents after ``i`` the base's proposal)
compares "fire" and "hold" by playing the rest of the episode under the base policy in exact copies of the
environment (:meth:`formation_env.vector.FormationVecEnv.copy_state` into scratch copies of one batched env),
and keeps the one with the higher team return (the env's own reward). Ties go to "hold".

This cannot act from observations: it needs the environment's whole state (positions, held inputs, event
counters, random generators), so :class:`RolloutTrigger` runs whole episodes itself (:meth:`RolloutTrigger.run`,
:func:`run_planner`, in the style of :func:`baselines.rollout.run_batch`) and its ``act`` refuses.

It is a policy-improvement step, not the optimum: with exact copies, a deterministic base and the full episode
as horizon, its return is never below the base's (the candidate it keeps is at least as good as the base's own
choice, which it always compares), but a better trigger may exist that no single deviation from the base finds.
"""

from __future__ import annotations

import json
import numbers
import warnings

import numpy as np

from formation_env.vector import FormationVecEnv

from .learned import SHIPPED_MODEL
from .policies import Policy, Shielded

__all__ = ["RolloutTrigger", "run_planner", "planning_env_kwargs", "PLANNING_KEYS", "is_memoryless"]

#: The environment arguments the planner takes from the shipped policy's training env (its reward and
#: termination at convergence) unless the caller gives them.
PLANNING_KEYS = ("trigger_cost", "time_cost", "error_weight", "divergence_penalty", "reward_mode")


def planning_env_kwargs(**env_kwargs) -> dict:
    """``env_kwargs`` completed with the shipped policy's training reward (its ``config.json`` ``env_kwargs``:
    :data:`PLANNING_KEYS`) and ``terminate_on_convergence=True``, where ``env_kwargs`` does not set them."""
    trained = json.loads((SHIPPED_MODEL / "config.json").read_text())["env_kwargs"][0]
    defaults = {k: trained[k] for k in PLANNING_KEYS}
    defaults["terminate_on_convergence"] = True
    return {**defaults, **env_kwargs}


def is_memoryless(policy: Policy) -> bool:
    """Whether ``policy`` keeps no per-episode memory (its ``reset`` is :class:`Policy`'s no-op; a
    :class:`Shielded` policy: whether the one it wraps is), so that it acts the same from any copy of a state."""
    if isinstance(policy, Shielded):
        return is_memoryless(policy.policy)
    return type(policy).reset is Policy.reset


class RolloutTrigger(Policy):
    """The one-step, agent-by-agent rollout over ``base`` (see the module docstring).

    ``horizon``: None (default) plays each alternative to the episode's end (termination at convergence or
    divergence, or ``max_cycles``); a positive integer plays at most that many steps (the decision's step
    included) and ignores the cost-to-go beyond it, so the improvement guarantee no longer holds.

    ``base`` must be memoryless (:func:`is_memoryless`: the learned policy, the margin rule, the paper's
    triggers, ``Shielded`` ones), since it is restarted from copies of states mid-episode.
    """

    def __init__(self, base: Policy, horizon: int | None = None):
        if not isinstance(base, Policy) or isinstance(base, RolloutTrigger):
            raise TypeError(f"base must be a baselines Policy other than a RolloutTrigger, got {base!r:.80}")
        if not is_memoryless(base):
            raise ValueError(
                f"base {base!r:.80} keeps per-episode memory (it overrides reset()): the planner restarts it from "
                "copied states mid-episode, which needs a memoryless policy"
            )
        if horizon is not None and (
            isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, numbers.Integral) or horizon < 1
        ):
            raise ValueError(f"horizon must be None (the whole episode) or a positive number of steps, got {horizon!r}")
        self.base = base
        self.horizon = None if horizon is None else int(horizon)
        self.needs_raw = base.needs_raw
        self.name = f"rollout:{base.name}"

    def bind(self, env) -> RolloutTrigger:
        super().bind(env)
        self.base.bind(env)
        return self

    def act(self, observations, state=None) -> np.ndarray:
        raise TypeError(
            "RolloutTrigger plans from the environment's whole state (positions, inputs, counters, generators), "
            "not from observations: run it with RolloutTrigger.run(seeds, **env_kwargs) or run_planner(...)"
        )

    def __repr__(self) -> str:
        return f"RolloutTrigger({self.base!r}, horizon={self.horizon})"

    # ------------------------------------------------------------- episodes
    def run(
        self, seeds, *, record_actions: bool = False, progress=None, behaviour: Policy | None = None, **env_kwargs
    ) -> list[dict]:
        """One planned episode per seed, all at once: docs/model.md's metrics of each, plus ``return`` (the team
        return, agent 0's reward summed, as :func:`baselines.rollout.run_batch` reports it) and ``seed``; with
        ``record_actions`` also ``actions`` ``(steps, n)`` int64, the actions taken.

        ``behaviour`` (a policy, e.g. a student being taught): it drives the real episodes instead, and the
        planner only says at each state what it would do (its decision there, as above, in ``actions``; what
        ``behaviour`` did in ``driven``, with ``record_actions``): the labels of DAgger. The metrics and
        return are then ``behaviour``'s episode's.

        The environment is ``FormationVecEnv(len(seeds), **planning_env_kwargs(**env_kwargs))``, stepped only
        with the chosen actions, so the metrics are those of an ordinary run of those actions. The alternatives
        are played in a second env of ``(n + 1) len(seeds)`` scratch copies. ``progress(k, metrics)``, if
        given, is called when start ``k``'s episode ends.
        """
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seeds must name at least one start")
        kwargs = planning_env_kwargs(**env_kwargs)
        if kwargs["reward_mode"] != "team":
            raise ValueError(
                f"the planner compares team returns: reward_mode must be 'team', got {kwargs['reward_mode']!r}"
            )
        S = len(seeds)
        real = FormationVecEnv(S, **kwargs)
        with warnings.catch_warnings():  # (the scratch env would repeat the real one's warnings about its reward)
            warnings.simplefilter("ignore", UserWarning)
            scratch = FormationVecEnv((real.n_agents + 1) * S, **kwargs)
        self.bind(real)
        if behaviour is not None:
            if not isinstance(behaviour, Policy) or isinstance(behaviour, RolloutTrigger):
                raise TypeError(
                    f"behaviour must be a policy that acts from observations (a baseline or LearnedPolicy), got "
                    f"{behaviour!r}"
                )
            behaviour.bind(real).reset()
        obs, _ = real.reset(seed=seeds)
        scratch.reset(seed=0)  # (every scratch copy is overwritten before use; reset makes the env steppable)
        live = np.ones(S, dtype=bool)
        returns = np.zeros(S)
        taken: list[list[np.ndarray]] = [[] for _ in range(S)]
        driven: list[list[np.ndarray]] = [[] for _ in range(S)]
        results: list[dict | None] = [None] * S
        while live.any():
            starts = np.flatnonzero(live)
            state = real.state() if self.base.needs_state else None
            decided = np.asarray(self.base.act(obs, state), dtype=np.int64).copy()
            decided = self._decide(real, scratch, starts, decided)
            decided[~live] = 0
            acting = decided
            if behaviour is not None:
                acting = np.asarray(behaviour.act(obs, real.state() if behaviour.needs_state else None), np.int64)
                acting[~live] = 0
            obs, rewards, _, _, infos = real.step(acting)
            returns[live] += rewards[live, 0]
            for s in starts:
                taken[s].append(decided[s].copy())
                driven[s].append(acting[s].copy())
            for s in np.flatnonzero(infos["done"] & live):
                m = {**infos["episode_metrics"][s], "return": float(returns[s]), "seed": seeds[s]}
                if record_actions:
                    m["actions"] = np.array(taken[s], dtype=np.int64)
                    if behaviour is not None:
                        m["driven"] = np.array(driven[s], dtype=np.int64)
                results[s] = m
                if progress is not None:
                    progress(int(s), m)
            live &= ~infos["done"]
        real.close()
        scratch.close()
        return results  # type: ignore[return-value]  # (every start's episode has ended: no None is left)

    def _decide(self, real: FormationVecEnv, scratch: FormationVecEnv, starts: np.ndarray, proposal: np.ndarray):
        """The planner's actions ``(S, n)`` for the real copies ``starts`` from the base's ``proposal`` ``(S, n)``.

        Agent by agent, each compares its fire and hold candidates (earlier agents at their decided actions,
        later ones at the base's). Done speculatively, with the same result: one round plays the current
        actions and each remaining agent's deviation from them at once; the agents are then walked in order
        while none switches (their comparisons were made with the right prefix); at the first that switches,
        the rest are played again in the next round, from the new actions.
        """
        n = real.n_agents
        decided = proposal.copy()
        value = np.full(decided.shape[0], np.nan)  # return of ``decided`` per start, once played
        nxt = np.zeros(decided.shape[0], dtype=np.int64)  # the next agent to decide, per start
        nxt[np.setdiff1d(np.arange(decided.shape[0]), starts)] = n
        while (nxt < n).any():
            plans: list[tuple[int, np.ndarray]] = []
            slots: dict[tuple[int, int], int] = {}  # slots[(s, j)]: the plan of start s, agent j flipped (-1: none)
            for s in np.flatnonzero(nxt < n):
                for j in range(-1 if np.isnan(value[s]) else nxt[s], n):
                    if j >= 0 and j < nxt[s]:
                        continue
                    a = decided[s].copy()
                    if j >= 0:
                        a[j] = 1 - a[j]
                    slots[(int(s), j)] = len(plans)
                    plans.append((int(s), a))
            values = self._rollouts(real, scratch, plans)
            for s in np.flatnonzero(nxt < n):
                if np.isnan(value[s]):
                    value[s] = values[slots[(int(s), -1)]]
                for j in range(nxt[s], n):
                    other = values[slots[(int(s), j)]]
                    fires = decided[s, j] == 1
                    v_fire, v_hold = (value[s], other) if fires else (other, value[s])
                    nxt[s] = j + 1
                    if (v_fire > v_hold) != fires:  # (ties hold)
                        decided[s, j] = 1 - decided[s, j]
                        value[s] = other
                        break
        return decided

    def _rollouts(self, real: FormationVecEnv, scratch: FormationVecEnv, plans) -> np.ndarray:
        """The team return of each plan ``(start, first actions (n,))``: real copy ``start``'s state copied into a
        scratch copy, the first step with those actions, then the base policy to the episode's end (or the
        horizon). Returns ``(len(plans),)`` float64."""
        k = len(plans)
        by_start: dict[int, list[int]] = {}
        for j, (s, _) in enumerate(plans):
            by_start.setdefault(int(s), []).append(j)
        for s, slots in by_start.items():
            scratch.copy_state(s, slots, source=real)
        actions = np.zeros((scratch.num_envs, real.n_agents), dtype=np.int64)
        actions[:k] = np.stack([a for _, a in plans])
        alive = np.zeros(scratch.num_envs, dtype=bool)
        alive[:k] = True
        ret = np.zeros(scratch.num_envs)
        steps = 0
        while True:
            obs, rewards, _, _, infos = scratch.step(actions)
            ret[alive] += rewards[alive, 0]
            alive &= ~infos["done"]
            steps += 1
            if not alive.any() or (self.horizon is not None and steps >= self.horizon):
                break
            rows = np.flatnonzero(alive)
            state = scratch.state()[rows] if self.base.needs_state else None
            actions[:] = 0
            actions[rows] = self.base.act(obs[rows], state)
        return ret[:k]


def run_planner(base: Policy, seeds, horizon: int | None = None, **env_kwargs) -> list[dict]:
    """``RolloutTrigger(base, horizon).run(seeds, **env_kwargs)``: the planned episodes' metrics (see there)."""
    return RolloutTrigger(base, horizon).run(seeds, **env_kwargs)
