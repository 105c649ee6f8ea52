"""The PettingZoo parallel environment (a batch of one over the engine)."""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Sequence

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .render import FormationRenderer
from .view import EngineView

__all__ = [
    "FormationParallelEnv",
    "parallel_env",
    "validate_action_value",
    "EPISODE_PREFIX",
    "episode_metric_names",
    "per_agent_metric_names",
    "episode_entries",
    "episode_metrics_from_infos",
    "metric_number",
    "metric_numbers",
]

#: The prefix of the episode-metric keys of every agent's info (``"episode/convergence_time"``, ...).
EPISODE_PREFIX = "episode/"
#: docs/model.md's metrics of one episode (the engine's ``metrics()``), in its order; the optional last two
#: come with ``event_dropout > 0`` and ``shield_margin > 0``.
_METRICS = (
    "events_per_agent",
    "events_to_convergence",
    "convergence_time",
    "min_inter_event_time",
    "final_error_norm",
    "centroid_drift",
    "control_effort",
    "time",
    "steps",
    "converged_at_end",
    "diverged",
    "dropped_events",
    "forced_events",
)
#: The metrics that hold one entry per agent (lists of n); the others are one number per episode.
_PER_AGENT = frozenset({"events_per_agent", "events_to_convergence", "dropped_events", "forced_events"})
#: The metrics an episode has only with ``event_dropout > 0`` / ``shield_margin > 0``; it has all the others.
_CONDITIONAL = {"dropped_events": "event_dropout", "forced_events": "shield_margin"}
#: The metrics that are None when there is nothing to measure (no convergence, fewer than two events): +inf
#: as numbers (never converged, no gap between events; no finite value of theirs is infinite).
_OPTIONAL = frozenset({"events_to_convergence", "convergence_time", "min_inter_event_time"})
_INTEGER = frozenset({"events_per_agent", "events_to_convergence", "steps", "dropped_events", "forced_events"})
_BOOLEAN = frozenset({"converged_at_end", "diverged"})


def episode_metric_names(config) -> tuple[str, ...]:
    """The names of the metrics an episode of ``config`` (an :class:`~formation_env.config.EnvConfig`) has,
    in the order of ``metrics()``."""
    skip = {m for m, option in _CONDITIONAL.items() if not getattr(config, option)}
    return tuple(m for m in _METRICS if m not in skip)


def per_agent_metric_names(config) -> tuple[str, ...]:
    """The names among :func:`episode_metric_names` that hold one entry per agent (a list of n)."""
    return tuple(m for m in episode_metric_names(config) if m in _PER_AGENT)


def metric_number(value) -> float:
    """One metric value as the number infos and tensors hold: None (nothing measured: never converged, no two
    events) is +inf, a flag 0 / 1; NaN is +inf too (only an episode whose positions overflowed could give one),
    so that equal runs give equal numbers."""
    if value is None:
        return math.inf
    x = float(value)
    return math.inf if math.isnan(x) else x


def metric_numbers(metrics: dict, n: int) -> dict[str, float | list[float]]:
    """docs/model.md's ``metrics`` of one episode of n agents as numbers (:func:`metric_number`): a float per
    metric, a list of n floats per per-agent metric (all +inf when the metric is None), in ``metrics``'
    order."""
    out: dict[str, float | list[float]] = {}
    for k, v in metrics.items():
        if k in _PER_AGENT:
            out[k] = [math.inf] * n if v is None else [metric_number(x) for x in v]
        else:
            out[k] = metric_number(v)
    return out


def episode_entries(metrics: dict, n: int) -> list[dict[str, float]]:
    """docs/model.md's ``metrics`` of one episode as n flat info entries, one dict per agent.

    Agent i's dict holds ``"episode/<name>"`` for every metric: a float (:func:`metric_number`: +inf for None,
    i.e. never converged or no gap between two events, and for NaN; 0 / 1 for a flag);
    for a per-agent metric (``events_per_agent``, ``events_to_convergence``, ``dropped_events``,
    ``forced_events``) agent i's own entry, so the agents' values stacked in order are the metric's list.
    :func:`episode_metrics_from_infos` turns the n dicts back into ``metrics``.
    """
    values = metric_numbers(metrics, n)
    return [{EPISODE_PREFIX + k: v[i] if isinstance(v, list) else v for k, v in values.items()} for i in range(n)]


_AGENT_KEY = re.compile(r"agent_(0|[1-9][0-9]*)")


def _info_rows(infos) -> tuple[list[str], list[dict]]:
    """The agents' infos in agent order and how to name each: a dict ``{"agent_<i>": info}`` sorted by i (the
    indices must be 0 .. k-1), or a sequence of dicts in its own order."""
    if isinstance(infos, dict):
        if infos and not any(isinstance(v, dict) for v in infos.values()):
            raise TypeError(
                "infos must be the dict {agent: info} of every agent (or a sequence of their infos), got a dict "
                f"of {type(next(iter(infos.values()))).__name__} values: one agent's info?"
            )
        index = {}
        for key in infos:
            match = _AGENT_KEY.fullmatch(key) if isinstance(key, str) else None
            if match is None:
                raise ValueError(f"infos keys must be the agents' names agent_<i>, got {key!r}")
            index[key] = int(match.group(1))
        if sorted(index.values()) != list(range(len(index))):
            raise ValueError(
                f"infos must hold every agent, agent_0 .. agent_{len(index) - 1}, got the indices "
                f"{sorted(index.values())}"
            )
        labels = sorted(infos, key=index.__getitem__)
        rows = [infos[k] for k in labels]
    elif isinstance(infos, Sequence) and not isinstance(infos, (str, bytes)):
        rows = list(infos)
        labels = [f"infos[{i}]" for i in range(len(rows))]
    else:
        raise TypeError(
            f"infos must be a dict {{agent: info}} or a sequence of the agents' info dicts, got {type(infos).__name__}"
        )
    for label, row in zip(labels, rows):
        if not isinstance(row, dict):
            raise TypeError(f"{label} must be an agent's info dict, got {type(row).__name__}")
    return labels, rows


def episode_metrics_from_infos(infos) -> dict:
    """The metrics dict (docs/model.md's, as ``metrics()`` gives it) from the ``"episode/<name>"`` entries
    of every agent's info, in agent order: ``infos`` is the parallel env's ``{agent: info}`` of an episode's
    last step (ordered by the index in ``agent_<i>``, whatever the dict's order), or a sequence of the agents'
    infos (in its order). The inverse of :func:`episode_entries`: +inf is None again for the metrics that may
    be None, integers and flags get their types back.

    Raises TypeError for infos that are not a dict or sequence of info dicts (one agent's info, say) or an
    entry that is not a number, and ValueError for keys other than ``agent_0 .. agent_<k-1>``, agents with
    different ``"episode/"`` keys, unknown or missing metrics, and infos of a step that ended no episode
    (``"episode/steps"`` 0)."""
    labels, rows = _info_rows(infos)
    if not rows:
        raise ValueError("episode_metrics_from_infos needs the infos of at least one agent, got none")

    def names_of(row: dict) -> list[str]:
        return [k[len(EPISODE_PREFIX) :] for k in row if isinstance(k, str) and k.startswith(EPISODE_PREFIX)]

    names = names_of(rows[0])
    if not names:
        raise ValueError(f"these infos hold no {EPISODE_PREFIX!r} entries (the parallel env's infos do)")
    for label, row in zip(labels[1:], rows[1:]):
        other = names_of(row)
        if set(other) != set(names):
            diff = sorted(set(other) ^ set(names))
            raise ValueError(f"{label} has other {EPISODE_PREFIX} entries than {labels[0]}: they differ in {diff}")
    unknown = [m for m in names if m not in _METRICS]
    if unknown:
        raise ValueError(f"unknown episode metrics {unknown}; the metrics are {list(_METRICS)}")
    missing = [m for m in _METRICS if m not in _CONDITIONAL and m not in names]
    if missing:
        raise ValueError(f"these infos miss the episode metrics {missing} (every ended episode has them)")
    for label, row in zip(labels, rows):
        for m in names:
            v = row[EPISODE_PREFIX + m]
            if not isinstance(v, numbers.Real):
                raise TypeError(f"{label}[{EPISODE_PREFIX + m!r}] must be a number, got {v!r}")
    if not rows[0][EPISODE_PREFIX + "steps"]:
        raise ValueError("these infos hold no ended episode's metrics (they are 0 before an episode's last step)")

    def typed(name: str, value: float):
        if name in _OPTIONAL and value == math.inf:
            return None
        if name in _INTEGER:
            return int(value)
        if name in _BOOLEAN:
            return bool(value)
        return value

    out: dict = {}
    for name in names:
        key = EPISODE_PREFIX + name
        if name in _PER_AGENT:
            values = [float(r[key]) for r in rows]
            if name in _OPTIONAL and all(v == math.inf for v in values):
                out[name] = None
            else:
                out[name] = [typed(name, v) for v in values]
        else:
            out[name] = typed(name, float(rows[0][key]))
    return out


def validate_action_value(agent, value) -> int:
    """A single agent's action as 0 or 1, or a clear error."""
    if type(value) is int or type(value) is np.int64:  # the common cases, fast
        if value == 0 or value == 1:
            return int(value)
        raise ValueError(f"action for {agent!r} must be 0 (hold) or 1 (trigger), got {value}")
    a = np.asarray(value)
    if a.shape != () or a.dtype.kind not in "biu":
        raise TypeError(f"action for {agent!r} must be the integer 0 (hold) or 1 (trigger), got {value!r}")
    v = int(a)
    if v not in (0, 1):
        raise ValueError(f"action for {agent!r} must be 0 (hold) or 1 (trigger), got {v}")
    return v


class FormationParallelEnv(EngineView, ParallelEnv):
    """Event-triggered rigid formation control as a PettingZoo parallel game.

    ## Description

    n agents with single-integrator dynamics ``p_i' = u_i`` must reach a rigid
    shape given by desired inter-agent distances (Sun, Liu, Huang, Yu,
    Anderson, "Cooperative event-based rigid formation control"). Each agent
    holds its control input constant between its own *events*; at an event it
    resets it to ``u_i = -g_i``, the gradient-descent input computed from its
    neighbours' relative positions (``g_i = sum_j (p_i - p_j) e_ij``). The
    agent's only decision is *when* to fire an event: fire too rarely and the
    stale input slows or breaks convergence, fire too often and communication
    is wasted. Between decisions (every ``dt`` seconds) the motion is exact:
    positions are linear in time.

    ``dynamics="double"`` (the paper's future work): ``p_i'' = u_i``, and an
    event sets ``u_i := -G_i = -(g_i + k_v nu_i)``, a damped gradient law with
    ``nu_i = v_i`` (``damping_mode="absolute"``: the agents come to rest on the
    shape) or ``nu_i = sum_j (v_i - v_j)`` (``"relative"``: velocity consensus,
    the shape moves on rigidly) and ``k_v = damping * sqrt(mean_k d_k^2)``
    (1/s). Positions are then quadratic in time between decisions, still
    exact. No proof of the paper covers events on this law; see
    ``docs/double_integrator.md`` and :mod:`formation_env.core.dynamics`.

    ## Sensing and actuation

    The paper's setting is perfect: exact measurements, inputs that act at
    once and without bound. Four arguments make it realistic, each off by
    default (then the environment is bit for bit the paper's) and each drawn
    from the environment's own generator (reproducible by seed):

    - ``sensing_noise`` (length units): every relative position ``p_j - p_i``
      an agent measures carries independent Gaussian noise of this std per
      component, fresh each step. The observation's offsets and errors and the
      input set at an event come from the noisy measurement; rewards,
      convergence and divergence from the true positions. Velocities are
      measured exactly.
    - ``actuation_delay`` (steps): an event's new input acts on the agent that
      many steps later (the agent moves under no input before its first one
      arrives). ``held_input`` in the observation is the input the agent
      commanded last, not the one acting yet.
    - ``event_dropout`` (probability in [0, 1)): each trigger fails with this
      probability; its input stays as it was. The attempt still counts as an
      event (the communication was spent); the observation gains a last entry,
      ``trigger_ok``: 1 if the agent's last trigger went through. The update at
      t = 0 never fails. The episode metrics gain ``dropped_events``;
      ``time_since_event`` and ``min_inter_event_time`` count from the last
      attempt, failed or not (a periodic trigger keeps its clock).
    - ``input_bound`` (length/s; length/s^2 for ``"double"``): the input that
      acts on each agent has its norm clipped to this (direction kept); the
      commanded ``held_input`` is not clipped. ``control_effort`` is that of
      the applied input.
    - ``shield_margin`` (sigma in (0, 1); 0 = off): the margin rule as a
      shield. An agent whose held input no longer descends by that margin,
      ``-G_i . u_i <= sigma |G_i|^2`` from what it measures, fires whatever its
      action (docs/margin.md: in continuous time this keeps ``dV/dt <= -sigma
      sum_i |g_i|^2``; 0.14 is the paper's guarantee). ``infos[agent]["forced"]``
      says whether the shield forced its trigger at the last step (the vector
      env: ``infos["forced"]`` ``(B, n)``), the raw observation gains a last
      entry, ``forced`` (the same flag), and the episode metrics gain
      ``forced_events``. Forced triggers are events: they count and cost as any.
      The invariant observation is unchanged: whether the shield fires now is a
      function of its ``descent_cosine`` and ``log_input_ratio``
      (``cos(u_i, -G_i) |u_i| / |G_i| <= sigma``).

    ``state()`` holds neither the inputs still in the delay line nor the
    dropout flags: under ``actuation_delay`` it is not the whole state.

    ## Action Space

    ``Discrete(2)`` per agent: ``1`` = trigger now (``u_i := -g_i(p(t))``),
    ``0`` = hold the current input. ``reset`` performs every agent's t = 0 event,
    so a trigger in the first step (also at t = 0) adds no event and costs nothing.

    ## Observation Space

    ``Box(-inf, inf, (obs_dim,), float32)`` per agent, the same shape for all
    agents so one policy can serve every agent. With ``D`` the largest degree
    in the graph and ``d`` the dimension, ``obs_dim = D (d + 3) + d + 2``:

    | slice | name | meaning (agent i's own frame) |
    |---|---|---|
    | ``D*d`` | offsets | ``p_j - p_i`` for each neighbour slot; 0 for padding (length units) |
    | ``D`` | desired | desired distance ``d_ij`` of each slot; 0 for padding |
    | ``D`` | errors | ``|p_j - p_i|^2 - d_ij^2`` of each slot, computed in float64 (accurate near convergence) |
    | ``D`` | mask | 1 for a real neighbour, 0 for padding |
    | ``d`` | held_input | the input ``u_i`` held since the last event (length/s) |
    | 1 | time_since_event | seconds since agent i's last event |
    | 1 | time | seconds since the episode began |
    | ``d`` | velocity | ``dynamics="double"`` only: agent i's own velocity ``v_i`` (length/s) |
    | ``D*d`` | velocity_offsets | ``dynamics="double"`` only: ``v_j - v_i`` per slot; 0 for padding |
    | 1 | trigger_ok | ``event_dropout > 0`` only: 1 if agent i's last trigger went through |
    | 1 | forced | ``shield_margin > 0`` only: 1 if the shield forced agent i's trigger at the last step |

    (``obs_dim`` grows by ``d + D d`` for the double integrator, by ``d + 1`` under an actuation delay
    (``applied_input``, ``in_flight``: what the plant applies in the coming step and how many steps the
    latest command still waits; :class:`~formation_env.observation.ObservationLayout`), by 1 with dropout,
    by 1 with the shield.)

    From this alone the agent can compute ``g_i`` (the law's ``G_i`` for the
    double integrator) and the staleness ``delta_i = -u_i - G_i``, so the paper's
    distributed event functions can be
    evaluated (see ``env.layout.gradient`` / ``env.layout.staleness`` and
    ``env.layout.split`` or :func:`formation_env.split_observation`). With
    ``local_frames=True`` each agent's frame is a random rotation, redrawn each
    episode; physics is unaffected (the law is SE(d)-invariant).

    ``observation="invariant"``: ``Box(low, high, (6,), float32)`` per agent,
    the same size for every formation, 2-D or 3-D, computed from the raw row
    above (agent i's own measurements only; :mod:`formation_env.core.features`):

    | # | name | meaning | range |
    |---|---|---|---|
    | 0 | descent_cosine | ``cos(u_i, -g_i)``: is the held input still a descent direction? | [-1, 1] |
    | 1 | log_staleness_ratio | ``log10(|delta_i| / |g_i|)``, what the paper's rules threshold | [-4, 2] |
    | 2 | log_input_ratio | ``log10(|u_i| / |g_i|)`` | [-4, 2] |
    | 3 | staleness_cosine | ``cos(delta_i, g_i)`` (0 while ``|delta_i| < 1e-4 |g_i|``) | [-1, 1] |
    | 4 | scaled_time_since_event | seconds since the last event times ``mean_j d_ij^2`` (its square root for ``"double"``; dimensionless) | [0, 10] |
    | 5 | log_local_error | ``log10`` RMS of ``e_ij / d_ij^2`` over agent i's edges | [-2, 1] |

    Each is invariant to rotations, reflections and translations of the agent's
    frame and to scaling the formation (lengths by s, time by 1/s^2). Below
    ``1e-2`` the local error is clipped, so near the target a policy sees only
    scale-free ratios and behaves the same at every error level. ``features=(...)``
    chooses the rows' features by name, in order: any of the six, and the
    optional ones of :mod:`formation_env.core.features` (where the staleness and
    error sit against the sensing noise's floor, what is in flight under a
    delay, whether the last trigger went through), ``Box(low, high, (k,))``.

    ``state()``: ``Box(-inf, inf, (2 n d + 1,), float64)``: all positions and
    held inputs in the world frame (then the velocities, ``(3 n d + 1,)``, for
    the double integrator), then the time (float64 so a centralized
    rule can evaluate errors from it near convergence).

    ## Rewards

    The reward states the research question: events cost, time away from the
    shape costs, divergence costs a fixed amount. With ``a_i`` the actions,
    ``tau_unit = mean_k d_k^2`` (the law runs at rates proportional to it, so
    ``t * tau_unit`` is dimensionless time) and ``[not converged]`` 1 when
    ``max_k |e_k| / d_k^2 > convergence_tol`` at the step's start (so a step
    spent reaching the tolerance is charged, the steps after it are not, as
    long as the formation stays within tolerance):

    - ``reward_mode="team"`` (default): every agent gets
      ``-(trigger_cost * mean_j a_j + time_cost * dt * tau_unit * [not converged])``;
    - ``reward_mode="local"``: agent i gets
      ``-(trigger_cost * a_i + time_cost * dt * tau_unit * [not converged])``.

    With ``terminate_on_convergence=True`` an episode's team return is
    therefore exactly ``-(trigger_cost * (events to convergence per agent - 1)
    + time_cost * tau_unit * convergence_time)``: the evaluation's two metrics.
    On the paper's double tetrahedron (``d = 2``, ``tau_unit = 4``) the default
    ``time_cost = 0.25`` costs 1 per second. On divergence the step also costs
    ``divergence_penalty`` (default 10), whatever the step or the horizon; a
    diverging episode is worse than any live one that spends less than
    ``divergence_penalty / (time_cost * tau_unit)`` seconds away from the shape
    (10 s at the defaults; a ``UserWarning`` says so when a whole episode is
    longer than that). A lump much larger than an episode's other costs
    dominates PPO's advantage normalisation: with 25, PPO had not learned to
    converge after 600k steps where 5 and 10 had. An
    optional ``error_weight`` adds ``error_weight * eps * dt`` with ``eps =
    sqrt(mean_k (e_k/d_k^2)^2)`` (team; agent i's own edges with "local"),
    the integrated scale-free error (off by default). Every term is
    dimensionless.

    ## Starting State

    ``init="formation"`` (alias ``"paper"``): the formation's
    ``initial_positions`` (the double tetrahedron carries the paper's).
    ``init="perturbed"``: the target shape plus Gaussian noise of standard
    deviation ``init_noise * mean(d_k)`` per coordinate (redrawn in the rare case
    that it starts past the divergence bound). An ``(n, d)`` array: exactly
    that. Default: the formation's initial positions if it has them, else
    perturbed. Double integrator: at rest, or with ``init_velocity_noise``
    Gaussian velocities of std ``init_velocity_noise * mean(d_k) * sqrt(mean_k
    d_k^2)`` per coordinate.

    ## Episode End

    - Termination (all agents): divergence, ``max_k |e_k| / d_k^2 >
      divergence_bound`` or any non-finite value; and, with
      ``terminate_on_convergence=True``, convergence ``max_k |e_k| / d_k^2 <=
      convergence_tol``.
    - Truncation (all agents): after ``max_cycles`` steps.

    "Converged" is docs/model.md's, on the shape alone, for either dynamics: an
    underdamped double integrator (small ``damping``) can pass through the
    tolerance while still moving and leave it again, so with
    ``terminate_on_convergence=True`` keep ``damping`` near its default, and
    in evaluation read ``converged_at_end`` (still within tolerance at the
    horizon) beside ``convergence_time``.

    ``infos[agent]`` holds ``events`` (this agent's, t = 0 included),
    ``error_norm`` (``||e||``), ``max_normalized_error``, ``converged`` and
    ``time``, and ``"episode/<metric>"`` for each of docs/model.md's metrics of
    the episode: 0 until the episode's last step, then the ended episode's
    value as a float (:func:`metric_number`: +inf for a metric that is None,
    i.e. never converged or no two events, and for a NaN one; 0 / 1 for a
    flag; for a per-agent metric such as ``events_per_agent``, this agent's
    own entry), so ``"episode/steps" > 0`` marks the last step. Every info
    holds only numbers, the same keys at every step, so frameworks that stack
    infos into arrays (TorchRL's ``PettingZooWrapper``) can, and equal runs
    have equal infos: the ``"episode/"`` entries are never NaN (0 before the
    last step, +inf for a NaN metric). ``error_norm`` and
    ``max_normalized_error`` are NaN only once positions overflow, and that
    step ends the episode as diverged.
    ``env.last_episode_metrics`` is the ended episode's metrics as a dict
    (lists per agent, None where nothing was measured), and
    :func:`episode_metrics_from_infos` rebuilds that dict from the last infos.

    ## Arguments

    | argument | default | meaning |
    |---|---|---|
    | formation | ``"double_tetrahedron"`` | library name, :class:`Formation`, or JSON path |
    | dt | 0.01 | sampling period (s) |
    | max_cycles | 600 | steps per episode (6 s at the default dt: past the paper's slowest perturbed start, 2.9 s) |
    | init | see above | ``"formation"``/``"paper"``, ``"perturbed"``, or an (n, d) array |
    | init_noise | 0.3 | perturbation scale, fraction of the mean desired distance |
    | local_frames | False | each agent observes in its own random frame |
    | observation | ``"raw"`` | ``"raw"`` (the row above) or ``"invariant"`` (6 features, any formation) |
    | features | None | invariant features the rows hold, in order (invariant only; None: the six; see core.features) |
    | trigger_cost | 0.01 | cost of one event |
    | time_cost | 0.25 | cost per unit of dimensionless time ``t * mean_k d_k^2`` outside tolerance |
    | divergence_penalty | 10.0 | one-off cost of diverging |
    | error_weight | 0.0 | weight of the integrated scale-free error |
    | reward_mode | ``"team"`` | ``"team"`` or ``"local"`` |
    | convergence_tol | 1e-3 | converged when ``max_k |e_k|/d_k^2`` is at most this |
    | terminate_on_convergence | False | end the episode once converged |
    | divergence_bound | 10.0 | diverged when ``max_k |e_k|/d_k^2`` exceeds this |
    | render_mode | None | ``"rgb_array"`` or ``"human"`` |
    | dynamics | ``"single"`` | ``"single"`` (the paper: ``p' = u``) or ``"double"`` (``p'' = u``) |
    | damping | 2.0 (0.4 relative) | double only: dimensionless damping, ``k_v = damping * sqrt(mean_k d_k^2)`` |
    | damping_mode | ``"absolute"`` | double only: ``"absolute"`` (``nu_i = v_i``) or ``"relative"`` |
    | init_velocity_noise | 0.0 | double only: initial velocity std, in ``mean(d_k) sqrt(mean_k d_k^2)`` |
    | sensing_noise | 0.0 | std of the noise on each measured relative-position component (length) |
    | actuation_delay | 0 | steps from an event to its input acting |
    | event_dropout | 0.0 | probability that a trigger fails |
    | input_bound | None | largest norm of the input acting on an agent |
    | shield_margin | 0.0 | the margin rule as a shield: sigma in (0, 1), 0 = off |

    Unknown arguments raise ``TypeError``; bad values raise ``ValueError``.
    ``step`` before the first ``reset`` raises ``RuntimeError``. The env can
    be copied (pickle, ``copy.deepcopy``, cloudpickle) at any point: the copy
    continues exactly as the original would.
    """

    metadata = {
        "name": "formation_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 30,
        "is_parallelizable": True,
    }

    def __init__(self, **kwargs) -> None:
        self._bind_engine(1, kwargs)
        self.possible_agents = [f"agent_{i}" for i in range(self.formation.n)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._observation_spaces: dict = {}
        self._action_spaces: dict = {}
        self.state_space = spaces.Box(-np.inf, np.inf, (self._engine.state_size,), np.float64)
        self._renderer = FormationRenderer(self.formation, self.render_mode) if self.render_mode else None
        self._last_fired = np.zeros(self.formation.n, dtype=bool)
        self._last_metrics: dict | None = None
        # The episode entries of every info before the episode's last step (0: no ended episode's value yet; not
        # NaN, so that two equal runs have equal infos, as PettingZoo's seed_test checks).
        self._no_entries = dict.fromkeys((EPISODE_PREFIX + m for m in episode_metric_names(self.config)), 0.0)

    # (PettingZoo's parallel_api_test assigns ``env.max_cycles``: EngineView.max_cycles keeps it live.)

    # One space object per agent, the same on every call (PettingZoo's
    # convention), built on first use and kept by this env alone (a cache on
    # the method would hold every env ever made).
    def observation_space(self, agent):
        return self._space(self._observation_spaces, agent, self._observation_box)

    def action_space(self, agent):
        return self._space(self._action_spaces, agent, lambda: spaces.Discrete(2))

    def _space(self, cache: dict, agent, build):
        space = cache.get(agent)
        if space is None:
            if agent not in self._index:
                raise ValueError(
                    f"unknown agent {agent!r}; agents are {self.possible_agents[0]!r} .. {self.possible_agents[-1]!r}"
                )
            space = cache[agent] = build()
        return space

    def _observations(self) -> dict:
        # One fresh copy; each agent gets a row of it (they don't share memory with the engine).
        return dict(zip(self.possible_agents, self._engine.observe()[0].copy()))

    def _infos(self) -> dict:
        infos = self._engine.agent_info(0)
        for info in infos:
            info.update(self._no_entries)
        return dict(zip(self.possible_agents, infos))

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._engine.seed(0, seed)
        self._engine.reset([0])
        self.agents = self.possible_agents[:]
        self._last_fired[:] = True
        self._trail_restart()
        return self._observations(), self._infos()

    def step(self, actions):
        if not self.agents:
            self._engine.require_reset("step()")
            raise RuntimeError("step() called on a finished episode; call reset() first")
        if not isinstance(actions, dict):
            raise TypeError(f"actions must be a dict {{agent: 0 or 1}}, got {type(actions).__name__}")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions for unknown or finished agents {sorted(map(str, unknown))}; live: {self.agents}")
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"missing actions for agents {sorted(missing)}")
        row = [0] * self.formation.n
        for agent, value in actions.items():
            row[self._index[agent]] = validate_action_value(agent, value)
        a = np.array([row], dtype=np.int64)
        rewards, terminated, truncated = self._engine.step(a)
        self._last_fired = a[0].astype(bool)
        obs = self._observations()
        infos = self._infos()
        done = bool(terminated[0] or truncated[0])
        if done:
            metrics = self._last_metrics = self._engine.metrics(0)
            for info, entries in zip(infos.values(), episode_entries(metrics, self.formation.n)):
                info.update(entries)
        rew = dict(zip(self.possible_agents, rewards[0].tolist()))
        terms = dict.fromkeys(self.possible_agents, bool(terminated[0]))
        truncs = dict.fromkeys(self.possible_agents, bool(truncated[0]))
        self._trail_record()
        if self.render_mode == "human":
            self.render()
        if done:
            self.agents = []
        return obs, rew, terms, truncs, infos

    def state(self) -> np.ndarray:
        self._engine.require_reset("state()")
        return self._engine.state()[0]

    def metrics(self) -> dict:
        """docs/model.md's metrics of the current episode so far."""
        self._engine.require_reset("metrics()")
        return self._engine.metrics(0)

    @property
    def last_episode_metrics(self) -> dict | None:
        """docs/model.md's metrics of the last episode that ended (None until one has), as a dict: what the
        ``"episode/<metric>"`` info entries of its last step hold, with the per-agent lists and None where
        nothing was measured. A reset keeps it (the new episode has not ended)."""
        if self._last_metrics is None:
            return None
        return {k: list(v) if isinstance(v, list) else v for k, v in self._last_metrics.items()}

    @property
    def positions(self) -> np.ndarray:
        """``(n, d)`` current world positions (a copy)."""
        return self._engine.positions[0].copy()

    def render(self):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        self._engine.require_reset("render()")
        t = self._engine.steps[0] * self.config.dt
        worst = float(self._engine.worst[0])
        title = f"{self.formation.name}  t = {t:.2f} s  max|e|/d² = {worst:.2e}"
        return self._renderer.draw(self._engine.positions[0], self._last_fired, title)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()


def parallel_env(**kwargs) -> FormationParallelEnv:
    """The parallel environment; see :class:`FormationParallelEnv` for the arguments."""
    return FormationParallelEnv(**kwargs)
