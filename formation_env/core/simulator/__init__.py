"""The exact event-driven simulator: no time grid.

Between events every input is constant, so positions are linear in the time
``s`` since the last event, ``e_k`` is quadratic, ``g_i`` cubic and each event
function ``f_i(s) = |delta_i|^2 - c |g_i|^2 - b exp(-theta (t + s))`` is a
degree-6 polynomial (plus, for the modified rule, the decaying exponential).
The next event is the first upward zero crossing of any ``f_i``, found exactly:

1. ``q_i(s) = (f_i(s) + b e^{-theta (t+s)}) e^{theta s} - b e^{-theta t}``
   has the sign of ``f_i`` and ``q_i' = (F_i' + theta F_i) e^{theta s}`` with
   ``F_i`` the polynomial part; so ``f_i`` changes sign at most once between
   consecutive real roots of the polynomial ``F_i' + theta F_i``
   (``F_i'`` when there is no decay term). Those roots (all eigenvalues'
   real parts, which can only add break points) cut the search window into
   pieces on which the sign changes at most once. The windows are the
   formation's time scale (``WINDOW_UNITS / time_unit``, growing by
   ``WINDOW_GROWTH`` while empty), never the time left to the horizon: the
   events up to any ``T`` are the same bits for every horizon ``>= T``, and no
   polynomial is evaluated at a huge ``s``.
2. The first piece whose right end has ``f_i >= 0`` brackets the crossing;
   safeguarded Newton (bisection whenever Newton leaves the bracket) refines
   it to a few ulps.

The squared-distance errors are carried from segment to segment through their
exact quadratic rather than recomputed as ``|z|^2 - d^2``, which would lose
everything to cancellation once ``e`` nears roundoff; tolerances (which agents
fire together, whether an agent is already at its threshold) are relative to
the size of the terms in ``f``, never absolute.

The package: :mod:`.loop` is the event loop and the event search both dynamics share, :mod:`.single` the
single integrator (``p' = u``), :mod:`.double` the double integrator (``p'' = u``); :func:`simulate` picks one.
"""

from __future__ import annotations

from ..dynamics import DYNAMICS_MODES
from .double import DOUBLE_DEGREE, DoubleSimulationResult, simulate_double
from .loop import DEFAULT_MAX_EVENTS, RESCALE_EXPONENT, SimulationResult, ZenoError
from .single import SINGLE_DEGREE, simulate_single

__all__ = [
    "simulate",
    "simulate_single",
    "simulate_double",
    "SimulationResult",
    "DoubleSimulationResult",
    "ZenoError",
    "DEFAULT_MAX_EVENTS",
    "RESCALE_EXPONENT",
    "SINGLE_DEGREE",
    "DOUBLE_DEGREE",
]


# -------------------------------------------------------------- simulate
def simulate(
    formation,
    trigger="distributed",
    horizon: float = 3.0,
    p0=None,
    *,
    convergence_tol: float = 1e-3,
    min_inter_event_time: float | None = None,
    max_events: int = DEFAULT_MAX_EVENTS,
    on_zeno: str = "flag",
    divergence_bound: float = 1e3,
    dynamics: str = "single",
    damping: float | None = None,
    damping_mode: str | None = None,
    v0=None,
    **trigger_params,
) -> SimulationResult:
    """Simulate the event-triggered formation exactly on ``[0, horizon]``.

    ``dynamics="double"`` simulates the double integrator ``p'' = u`` under the
    damped-gradient law of :mod:`formation_env.core.dynamics` instead, exactly
    too (:func:`formation_env.core.simulator.double.simulate_double`, which
    documents ``damping`` (default ``DEFAULT_DAMPING``), ``damping_mode``
    (default ``"absolute"``) and ``v0`` (default at rest); the three apply only
    to it).

    Args:
        formation: a :class:`Formation`, library name or JSON path.
        trigger: ``"centralized"``, ``"distributed"``, ``"modified"``,
            ``"threshold"``, ``"periodic"`` or a rule from
            :mod:`formation_env.core.events`.
        horizon: end time (s), positive and finite.
        p0: ``(n, d)`` initial positions; default the formation's
            ``initial_positions``.
        convergence_tol: converged when ``max_k |e_k| / d_k^2 <= tol``.
        min_inter_event_time: Zeno floor (s): two events of one agent closer
            than this stop the run. Default ``ZENO_FLOOR_UNITS / time_unit``
            (``time_unit = mean d_k^2``, :attr:`Formation.time_unit`): 1e-9 s on
            the paper's scenario, and relative to the dynamics' speed for any
            size (a formation 1e4 times larger runs 1e8 times faster).
        max_events: budget on the total number of agent events (an int, at
            least ``n``: the update at t = 0 is n events). It bounds time and
            memory: every event instant stores about ``(2 n d + n + m) * 8``
            bytes, and after convergence the paper's triggers fire at a
            constant rate for ever, so a long horizon ends with
            ``status="event_budget"`` rather than running on.
        on_zeno: ``"flag"`` (stop, set ``status`` and ``message``) or ``"raise"``
            (:class:`ZenoError`).
        divergence_bound: stop with ``status="diverged"`` once
            ``max_k |e_k| / d_k^2`` exceeds this (positive and finite), or
            once anything is non-finite, the segment's polynomials included
            (a state too large for float64); a too-long periodic sampling
            does that.
        **trigger_params: the trigger's parameters (``gamma``, ``a``, ``v``,
            ``theta``, ``c``, ``period``); the paper's are the defaults.

    After convergence (docs/simulator.md):

    - The paper's triggers are homogeneous: ``|delta|^2`` and ``c |g|^2``
      both scale as ``e^2``, so once the formation is near its target the
      events keep coming at a constant rate, at any size of the errors (the
      convention of docs/model.md). The errors are carried exactly, so that rate
      holds far below roundoff of the positions; to keep it below float64's
      range too (``|g|^2`` would underflow near ``e ~ 1e-154`` and stop the
      run as a false "zeno"), errors and inputs are carried in units of
      ``2^-k``: whenever ``max_k |e_k| / d_k^2`` falls below
      ``2^-RESCALE_EXPONENT`` they are multiplied by a power of two, which is
      exact, so every result is what arithmetic without an exponent range
      would give (and, before the first rescale, bit for bit what unscaled
      float64 arithmetic gives). Returned errors and inputs are in true units
      (they underflow to 0 in the end; event times do not).
    - No event is needed where an update would change nothing: an agent whose
      staleness ``delta_i`` is identically zero on a segment does not fire,
      even though ``0 >= c * 0``. This differs from the paper's ``f >= 0`` only
      where ``delta_i = g_i = 0``, i.e. at an equilibrium.
    - A start that the positions cannot tell from the target (every
      ``|e_k|`` within the roundoff of computing ``|z_k|^2 - d_k^2`` from
      them, a bound relative to ``|z_k|^2``, ``d_k^2`` and ``|p|``) is the
      target: errors and inputs are exactly zero, nothing moves, no agent
      fires after ``t = 0``, and the run reaches the horizon with
      ``status="ok"``, ``at_rest_from = 0`` and a message saying so.
    """
    if not isinstance(dynamics, str) or dynamics not in DYNAMICS_MODES:
        raise ValueError(f"dynamics must be one of {DYNAMICS_MODES}, got {dynamics!r}")
    common = dict(
        convergence_tol=convergence_tol,
        min_inter_event_time=min_inter_event_time,
        max_events=max_events,
        on_zeno=on_zeno,
        divergence_bound=divergence_bound,
        **trigger_params,
    )
    if dynamics == "double":
        return simulate_double(
            formation, trigger, horizon, p0, v0=v0, damping=damping, damping_mode=damping_mode, **common
        )
    for name, value in (("damping", damping), ("damping_mode", damping_mode), ("v0", v0)):
        if value is not None:
            raise ValueError(
                f"{name} applies only to dynamics='double' (the single integrator has no velocity "
                f"state), got {name}={value!r:.60}"
            )
    return simulate_single(formation, trigger, horizon, p0, **common)
