"""The AEC (agent-by-agent) form of the parallel environment, with our own checks.

PettingZoo's ``parallel_to_aec`` buffers each agent's action until the last
agent of the cycle has acted, so a bad action would be reported late, under
the parallel env's step; its ``AssertOutOfBoundsWrapper`` and
``OrderEnforcingWrapper`` report mistakes as bare ``AssertionError``. Here
every action is checked when it is given (``ValueError`` / ``TypeError``
naming the agent and the value), and stepping (or observing) before
``reset()`` is a ``RuntimeError``, as in every other form of the environment.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from .parallel import validate_action_value

__all__ = ["FormationAECEnv", "FormationOrderEnforcingWrapper"]


def _before_reset(call: str) -> RuntimeError:
    return RuntimeError(f"{call} called before reset(): call reset() first")


class FormationAECEnv(parallel_to_aec_wrapper):
    """``parallel_to_aec`` of :class:`FormationParallelEnv`, checking each action as it is given.

    A live agent's action must be 0 (hold) or 1 (trigger) (as in the parallel
    env: Python or numpy integers, or booleans); a done agent's must be None.
    """

    def _require_reset(self, call: str) -> None:
        self.env._engine.require_reset(call)  # (the engine's own check: one flag, one message, for every form)

    def step(self, action):
        self._require_reset("step()")
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            if action is not None:
                raise ValueError(
                    f"{agent!r} is done (terminated or truncated): its action must be None, got {action!r}"
                )
        else:
            if action is None:
                raise TypeError(
                    f"action for {agent!r} must be 0 (hold) or 1 (trigger), got None (None is only "
                    "for an agent that is done)"
                )
            action = validate_action_value(agent, action)
        super().step(action)

    def observe(self, agent):
        self._require_reset("observe()")
        return super().observe(agent)

    def last(self, observe=True):
        self._require_reset("last()")
        return super().last(observe)


class FormationOrderEnforcingWrapper(OrderEnforcingWrapper):
    """PettingZoo's call-order checks, raising ``RuntimeError`` (not ``AssertionError``) before ``reset()``."""

    def _require_reset(self, call: str) -> None:
        if not self._has_reset:
            raise _before_reset(call)

    def step(self, action) -> None:
        self._require_reset("step()")
        super().step(action)

    def observe(self, agent):
        self._require_reset("observe()")
        return super().observe(agent)

    def last(self, observe: bool = True):
        self._require_reset("last()")
        return super().last(observe)

    def state(self):
        self._require_reset("state()")
        return super().state()

    def render(self):
        self._require_reset("render()")
        return super().render()

    def agent_iter(self, max_iter: int = 2**63):
        self._require_reset("agent_iter()")
        return super().agent_iter(max_iter)
