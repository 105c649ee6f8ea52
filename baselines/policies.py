"""The paper's event functions (and simple references) as policies.

Every policy acts for all agents of a batch of environments from the same
observations a learned policy sees:

    policy.bind(env)                      # read the observation layout, dt, formation
    actions = policy.act(obs, state)      # obs (..., n, obs_dim) -> actions (..., n) of 0/1

``state`` (the environment's ``state()``, ``(..., 2 n d + 1)``; ``3 n d + 1`` for the
double integrator) is read only by
policies with ``needs_state = True`` (the centralized trigger). Local
policies decide each agent's action from that agent's observation row alone,
through the core's event functions (:mod:`formation_env.core.events`).
"""

from __future__ import annotations

import abc

import numpy as np

from formation_env.core import EventRule, Formation, local_gradients, make_trigger
from formation_env.core.dynamics import damping_velocity_edges, law_gradient
from formation_env.core.events import DEADBAND_KAPPA, check_real, deadband_eps

__all__ = [
    "Policy",
    "EventTriggerPolicy",
    "DistributedEventTrigger",
    "ModifiedEventTrigger",
    "ThresholdTrigger",
    "DescentTrigger",
    "MarginTrigger",
    "DeadbandTrigger",
    "MarginDeadbandTrigger",
    "Shielded",
    "CentralizedEventTrigger",
    "PeriodicTrigger",
    "AlwaysTrigger",
    "NeverTrigger",
    "make_policy",
    "certificate",
    "POLICY_NAMES",
]


class Policy(abc.ABC):
    """Maps observations ``(..., n, obs_dim)`` to actions ``(..., n)``."""

    name: str = "policy"
    needs_state: bool = False
    needs_raw: bool = True

    def bind(self, env) -> Policy:
        """Read what the policy needs to parse observations from an environment.

        Works with the parallel env, the Gymnasium view and the vector env
        (anything with ``layout``, ``formation`` and ``config``). The rules
        read the raw observation (``observation="raw"``, the default).
        """
        if self.needs_raw and env.config.observation != "raw":
            raise ValueError(
                f"{type(self).__name__} reads raw observations; the env has observation={env.config.observation!r}"
            )
        self.layout = env.layout
        self.formation: Formation = env.formation
        self.dt = float(env.config.dt)
        return self

    def reset(self) -> None:  # noqa: B027 (a hook: most policies keep no per-episode memory)
        """Forget any per-episode memory (the paper's triggers have none)."""

    @abc.abstractmethod
    def act(self, observations: np.ndarray, state: np.ndarray | None = None) -> np.ndarray: ...

    def _check(self, observations) -> np.ndarray:
        if not hasattr(self, "layout"):
            raise RuntimeError(f"{type(self).__name__}.act() before bind(env)")
        obs = np.asarray(observations, dtype=np.float64)
        if obs.ndim < 2 or obs.shape[-1] != self.layout.size or obs.shape[-2] != self.formation.n:
            raise ValueError(
                f"observations must have shape (..., {self.formation.n}, {self.layout.size}), got {obs.shape}"
            )
        return obs

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class EventTriggerPolicy(Policy):
    """An agent fires when its event function ``f_i >= 0`` (a core :class:`EventRule`)."""

    def __init__(self, rule: EventRule):
        self.rule = rule
        self.name = rule.name

    def act(self, observations, state=None):
        obs = self._check(observations)
        if self.rule.team:
            raise TypeError("a team rule needs the global state; use CentralizedEventTrigger")
        grad = self.layout.gradient(obs)
        delta = self.layout.staleness(obs)
        t = self.layout.split(obs)["time"]  # each agent's own clock: (..., n)
        return self.rule.fires(delta, grad, t, per_agent=True).astype(np.int64)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in self.rule.params.items())
        return f"{type(self).__name__}({args})"


class DistributedEventTrigger(EventTriggerPolicy):
    """The paper's distributed trigger: ``|delta_i|^2 >= gamma a (2 - a) |g_i|^2``."""

    def __init__(self, gamma=0.8, a=0.6):
        super().__init__(make_trigger("distributed", gamma=gamma, a=a))


class ModifiedEventTrigger(EventTriggerPolicy):
    """The distributed trigger with the decay term ``2 a v exp(-theta t)``."""

    def __init__(self, gamma=0.8, a=0.6, v=1.0, theta=10.0):
        super().__init__(make_trigger("modified", gamma=gamma, a=a, v=v, theta=theta))


class ThresholdTrigger(EventTriggerPolicy):
    """``|delta_i| >= c |g_i|`` for any ``c > 0`` (the distributed rule past the paper's ``c < 1``; may diverge)."""

    def __init__(self, c=0.6):
        super().__init__(make_trigger("threshold", c=c))


class DescentTrigger(Policy):
    """Fire when the held input is no longer a descent direction: ``u_i . (-g_i) <= 0``.

    Not from the paper: the simplest rule that never holds an input that
    increases V locally. It reads the agent's own row only. As the core's
    event rules, it never fires with a zero staleness (``u_i = -g_i``
    already: at the target, where ``u_i = g_i = 0``, there is nothing to update).
    """

    name = "descent"

    def act(self, observations, state=None):
        obs = self._check(observations)
        held = self.layout.split(obs)["held_input"]
        g = self.layout.gradient(obs)
        delta = -held - g
        stale = np.einsum("...d,...d->...", delta, delta) > 0
        return ((np.einsum("...d,...d->...", held, -g) <= 0) & stale).astype(np.int64)


class MarginTrigger(EventTriggerPolicy):
    """Fire when the held input no longer descends by a margin: ``-g_i . u_i <= sigma |g_i|^2``.

    The descent rule with a margin ``sigma`` in (0, 1): it keeps ``dV/dt <= -sigma sum_i |g_i|^2`` in
    continuous time (single integrator), the kind of bound the paper proves for its distributed trigger;
    at the paper's ``sigma = (1 - gamma)(2 - a) / 2 = 0.14`` it never fires before the paper's rule does
    (docs/margin.md). It reads the agent's own row only.
    """

    def __init__(self, sigma=0.14):
        super().__init__(make_trigger("margin", sigma=sigma))


class _OffsetTrigger(EventTriggerPolicy):
    """A rule with the offset ``eps`` (the core's deadband and margin rules), fixed or set from the noise.

    ``eps="auto"``: at :meth:`bind`, ``eps = kappa * noise_floor(formation, std)`` per agent
    (:func:`formation_env.core.events.deadband_eps`), with ``std`` the environment's ``sensing_noise`` (length
    units): without noise ``eps = 0``, the homogeneous rule exactly. A number or ``(n,)`` vector: that ``eps``.
    """

    _rule_name = ""

    def __init__(self, eps="auto", kappa=DEADBAND_KAPPA, **params):
        if isinstance(eps, str) and eps != "auto":
            raise ValueError(f"eps must be 'auto' or a number >= 0 (or per-agent vector), got {eps!r}")
        self.auto = isinstance(eps, str)
        self.kappa = check_real("kappa", kappa, low=0.0, inclusive=True)
        self._params = params
        super().__init__(self._build(eps=0.0 if self.auto else eps))

    def _build(self, eps) -> EventRule:
        rule = make_trigger(self._rule_name, **self._params, eps=eps)
        assert isinstance(rule, EventRule)  # (the deadband and margin rules are event rules)
        return rule

    def bind(self, env) -> _OffsetTrigger:
        super().bind(env)
        if self.auto:
            eps = deadband_eps(self.formation, float(env.config.sensing_noise or 0.0), self.kappa)
            self.rule = self._build(eps=eps)
        self.rule.check_agents(self.formation.n)
        return self

    @property
    def offset_free(self) -> bool:
        """True when ``eps = 0`` for every agent is known (fixed, or auto and bound): the homogeneous rule."""
        return (not self.auto or hasattr(self, "layout")) and not np.any(self.rule.b)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in self._params.items())
        eps = f"eps='auto', kappa={self.kappa:g}" if self.auto else f"eps={self.rule.params['eps']}"
        return f"{type(self).__name__}({args}, {eps})"


class DeadbandTrigger(_OffsetTrigger):
    """The paper's distributed trigger plus an offset: ``|delta_i|^2 >= gamma a (2 - a) |g_i|^2 + eps_i``.

    ``eps="auto"`` (the default) sets ``eps_i = kappa * noise_floor_i`` from the environment's sensing noise at
    :meth:`bind` (docs/noise.md: at the target a false fire has probability at most ``P(chi^2_1 >= kappa)``, 1e-3
    at the default kappa); without noise that is ``eps = 0``, the paper's rule exactly. Reads the agent's own
    row only.
    """

    _rule_name = "deadband"

    def __init__(self, gamma=0.8, a=0.6, eps="auto", kappa=DEADBAND_KAPPA):
        super().__init__(eps, kappa, gamma=gamma, a=a)


class MarginDeadbandTrigger(_OffsetTrigger):
    """The margin rule with an offset: fire when ``-g_i . u_i <= sigma |g_i|^2 - eps_i / 2``.

    ``eps`` as :class:`DeadbandTrigger`'s (the same bound on a false fire at the target holds: the margin's
    event function is at most ``|delta_i|^2``). With ``eps > 0`` the margin's certificate does not hold near
    the target (:func:`formation_env.core.events.margin`); without noise, ``eps="auto"`` is the margin rule.
    """

    _rule_name = "margin"

    def __init__(self, sigma=0.14, eps="auto", kappa=DEADBAND_KAPPA):
        super().__init__(eps, kappa, sigma=sigma)
        self.name = "margin-deadband"


class Shielded(Policy):
    """``policy``, with the margin rule as a shield: an agent fires when ``policy`` says so **or**
    ``-g_i . u_i <= sigma |g_i|^2``.

    Firing more than the margin rule asks never breaks its bound, so in continuous time (the rule checked at
    every instant, single integrator, no sensing or actuation effects; docs/margin.md) whatever ``policy``
    does the shielded one keeps ``dV/dt <= -sigma sum_i |g_i|^2``: at the default, the paper's sigma = 0.14,
    the paper's guarantee. In the sampled environment the shield decides every ``dt`` only, so between
    decisions an input may lose its margin for up to one step (as every rule's may there): the certificate
    is the continuous-time rule's, not a property of a sampled run. Needs raw observations (the shield computes
    ``g_i`` and reads ``u_i`` from them); any ``policy``, learned or a rule, acts on the same rows.

    ``forced(obs)`` says which agents the shield made fire that ``policy`` would have held.
    """

    def __init__(self, policy: Policy, sigma: float = 0.14):
        if not isinstance(policy, Policy):
            raise TypeError(f"Shielded wraps a baselines Policy, got {type(policy).__name__}: {policy!r:.80}")
        self.policy = policy
        self.shield = MarginTrigger(sigma)
        self.sigma = float(self.shield.rule.params["sigma"])
        self.needs_state = policy.needs_state
        self.name = f"shielded:{policy.name}"

    def bind(self, env) -> Shielded:
        super().bind(env)
        self.policy.bind(env)
        self.shield.bind(env)
        return self

    @property
    def config(self) -> dict:
        """The wrapped policy's run configuration, if any (a learned policy's ``config.json``): what evaluate
        checks a policy's training seeds and conditions against."""
        return getattr(self.policy, "config", {})

    def reset(self) -> None:
        self.policy.reset()

    def act(self, observations, state=None) -> np.ndarray:
        return self.policy.act(observations, state) | self.shield.act(observations)

    def forced(self, observations, state=None) -> np.ndarray:
        """``(..., n)`` bool: the agents the shield makes fire where ``policy`` would hold."""
        return (self.shield.act(observations) == 1) & (self.policy.act(observations, state) == 0)

    def __repr__(self) -> str:
        return f"Shielded({self.policy!r}, sigma={self.sigma})"


class CentralizedEventTrigger(Policy):
    """The paper's centralized trigger: everyone fires when ``||delta|| >= gamma ||R^T e||``.

    Reads the environment's global state (world positions, held inputs, [velocities,] time). Under
    ``sensing_noise`` it still reads the true state (it is the centralized reference, not a sensor model).
    """

    needs_state = True

    def __init__(self, gamma=0.6):
        self.rule = make_trigger("centralized", gamma=gamma)
        self.name = "centralized"

    def act(self, observations, state=None):
        obs = self._check(observations)
        if state is None:
            raise ValueError("CentralizedEventTrigger needs the environment's state()")
        f = self.formation
        s = np.asarray(state, dtype=np.float64)
        nd = f.n * f.dim
        double = self.layout.dynamics == "double"
        size = (3 if double else 2) * nd + 1
        if s.shape[-1] != size:
            raise ValueError(f"state must have last axis {size}, got {s.shape}")
        p = s[..., :nd].reshape(*s.shape[:-1], f.n, f.dim)
        held = s[..., nd : 2 * nd].reshape(*s.shape[:-1], f.n, f.dim)
        g = local_gradients(p, f.graph, f.distances)
        if double:  # the law's G = g + k_v nu (formation_env.core.dynamics), from the world velocities
            v = s[..., 2 * nd : 3 * nd].reshape(*s.shape[:-1], f.n, f.dim)
            g = law_gradient(g, damping_velocity_edges(v, f.graph, self.layout.damping_mode), self.layout.k_v)
        fires = self.rule.fires(-held - g, g, s[..., -1])
        return np.broadcast_to(fires, obs.shape[:-1]).astype(np.int64)

    def __repr__(self) -> str:
        return f"CentralizedEventTrigger(gamma={self.rule.params['gamma']})"


class PeriodicTrigger(Policy):
    """Time-triggered: an agent fires once ``period`` seconds have passed since its last event."""

    def __init__(self, period=0.01):
        self.period = make_trigger("periodic", period=period).period
        self.name = "periodic"

    def bind(self, env) -> PeriodicTrigger:
        super().bind(env)
        if self.period < self.dt * (1 - 1e-9):
            raise ValueError(
                f"period {self.period} s is shorter than the environment's dt = {self.dt} s: a sampled "
                "environment cannot trigger more often than every step"
            )
        return self

    def act(self, observations, state=None):
        obs = self._check(observations)
        since = self.layout.split(obs)["time_since_event"]
        # Sampled times are multiples of dt held in float32: allow half a step.
        return (since >= self.period - 0.5 * self.dt).astype(np.int64)

    def __repr__(self) -> str:
        return f"PeriodicTrigger(period={self.period})"


class AlwaysTrigger(Policy):
    """Every agent fires every step: the sampled continuous-time law."""

    name = "always"

    def act(self, observations, state=None):
        return np.ones(self._check(observations).shape[:-1], dtype=np.int64)


class NeverTrigger(Policy):
    """No agent ever fires after t = 0: the inputs of the first instant, held forever."""

    name = "never"

    def act(self, observations, state=None):
        return np.zeros(self._check(observations).shape[:-1], dtype=np.int64)


_POLICIES = {
    "distributed": DistributedEventTrigger,
    "modified": ModifiedEventTrigger,
    "centralized": CentralizedEventTrigger,
    "threshold": ThresholdTrigger,
    "descent": DescentTrigger,
    "margin": MarginTrigger,
    "deadband": DeadbandTrigger,
    "margin-deadband": MarginDeadbandTrigger,
    "periodic": PeriodicTrigger,
    "always": AlwaysTrigger,
    "never": NeverTrigger,
}
POLICY_NAMES = tuple(_POLICIES)


def make_policy(name: str, **params) -> Policy:
    """A baseline policy by name, with the paper's parameters as defaults."""
    if name not in _POLICIES:
        raise ValueError(f"unknown policy {name!r}; expected one of {', '.join(POLICY_NAMES)}")
    return _POLICIES[name](**params)


def certificate(policy: Policy) -> float | None:
    """The largest sigma of a bound ``dV/dt <= -sigma sum_i |g_i|^2`` that ``policy``'s firing guarantees, or None.

    The bound is a property of the rule in continuous time for the single integrator without sensing or
    actuation effects (docs/margin.md); :func:`experiments.evaluation.protocol.evaluate` reports it only under
    those conditions. While a rule holds, ``-g_i . u_i = |g_i|^2 + g_i . delta_i``, so:

    - ``margin:SIGMA``: sigma (its definition);
    - the paper's ``distributed`` rule, ``|delta_i| < sqrt(c) |g_i|`` with ``c = gamma a (2 - a)``, and
      ``threshold:C`` with ``C < 1`` (``sqrt(c) = C``): ``1 - sqrt(c)`` by Cauchy-Schwarz (0.180 at the paper's
      parameters; the paper's proof, through Young's inequality, states the weaker ``(1 - gamma)(2 - a) / 2``
      = 0.14, the margin rule's default); the smallest over agents;
    - ``centralized``, ``||delta|| < gamma ||g||`` stacked: ``1 - gamma`` for the team sum;
    - ``always`` (``u = -g`` at every decision): 1;
    - a shielded policy: the larger of its shield's and its own;
    - ``deadband`` and ``margin-deadband`` with ``eps = 0`` for every agent (fixed, or ``auto`` once bound to an
      environment without noise): the paper's rule's and the margin's (they are those rules exactly).

    With an offset ``eps > 0`` (or ``auto`` before it is bound) the deadband and margin-deadband rules carry none:
    near the target they hold inputs that descend by less than any margin (they only keep V decreasing while
    ``|g_i|^2`` is well above ``eps_i``, docs/noise.md).
    The modified rule (its decay term lets ``delta`` exceed any multiple of ``g`` near the target), a threshold
    at ``C >= 1``, periodic, descent (sigma = 0) and learned policies carry none.
    """
    if isinstance(policy, Shielded):
        inner = certificate(policy.policy)
        return policy.sigma if inner is None else max(policy.sigma, inner)
    shield = getattr(policy, "shield", None)  # (a learned policy acting with the margin shield it was trained with)
    if isinstance(shield, MarginTrigger):
        return float(np.min(shield.rule.params["sigma"]))
    if isinstance(policy, AlwaysTrigger):
        return 1.0
    if isinstance(policy, CentralizedEventTrigger):
        return 1.0 - float(policy.rule.params["gamma"])
    if isinstance(policy, _OffsetTrigger) and not policy.offset_free:
        return None
    if isinstance(policy, EventTriggerPolicy):
        rule = policy.rule
        if rule.name == "margin" and not rule.has_decay:
            return float(np.min(rule.params["sigma"]))
        if rule.name in ("distributed", "threshold", "deadband") and not rule.has_decay:
            bound = 1.0 - float(np.max(np.sqrt(rule.c)))
            return bound if bound > 0 else None
    return None
