"""An independent SciPy implementation of the event-triggered system.

What a user would write to reproduce the paper: ``solve_ivp`` on ``p' = u``
(or, with ``dynamics="double"``, on ``p' = v, v' = u``) with one event function
per agent (the team one for the centralized rule), restarted at every event. It shares only the formation's
data and the core's gradient/event-function evaluations (not the exact simulator's polynomial
machinery), so it is the cross-check of :func:`formation_env.simulate` and its
peer in the benchmark. Needs SciPy (the ``test`` extra).
"""

from __future__ import annotations

import numpy as np

from formation_env.core import (
    EventRule,
    PeriodicRule,
    local_gradients,
    make_trigger,
    neighbour_offsets,
    resolve_formation,
)
from formation_env.core.dynamics import damping_gain, damping_velocity, law_gradient, resolve_damping
from formation_env.core.events import check_real
from formation_env.core.formation import check_positions
from formation_env.core.simulator.loop import check_max_events

__all__ = ["simulate_scipy"]


def simulate_scipy(
    formation,
    trigger="distributed",
    horizon=3.0,
    p0=None,
    *,
    max_step=1e-2,
    rtol=1e-12,
    atol=1e-12,
    max_events=20_000,
    dynamics="single",
    damping=None,
    damping_mode=None,
    v0=None,
    **trigger_params,
):
    """Event times per agent, from ``solve_ivp`` with event functions.

    ``dynamics="double"`` (with ``damping``, ``damping_mode``, ``v0`` as for
    :func:`formation_env.simulate`) integrates ``p' = v, v' = u`` under the
    damped-gradient law instead, its event functions evaluated from positions
    and velocities through the observation-side functions
    (:func:`~formation_env.core.dynamics.damping_velocity` on neighbour
    offsets), and also takes the ``"periodic"`` rule (``solve_ivp`` from one
    sampling instant to the next); it returns
    ``(event_times, final_positions, final_velocities)``.

    ``max_step`` bounds the integrator's steps: with a constant right-hand side
    its error control would otherwise take one step to the horizon and see only
    the event functions' values at its ends, missing crossings in between.

    It evaluates the event functions from positions, so it is meaningful only
    while the errors are well above roundoff of the positions (a few seconds
    on the paper's scenario), where :func:`formation_env.simulate` carries
    them exactly. ``max_events`` (agent events, t = 0 included) bounds a long
    run: past it a ``RuntimeError`` says so (one ``solve_ivp`` per event).

    Returns:
        ``(event_times, final_positions)``: a list of n arrays, and ``(n, d)``.
    """
    from scipy.integrate import solve_ivp

    f = resolve_formation(formation)
    rule = make_trigger(trigger, **trigger_params)
    if dynamics == "double":
        return _simulate_scipy_double(f, rule, horizon, p0, v0, damping, damping_mode, max_step, rtol, atol, max_events)
    if dynamics != "single":
        raise ValueError(f"dynamics must be 'single' or 'double', got {dynamics!r}")
    if not isinstance(rule, EventRule):
        raise ValueError("the SciPy reference covers the event-triggered rules only")
    horizon, max_step, rtol, atol, max_events, p = _check_run(f, rule, horizon, p0, max_step, rtol, atol, max_events)
    n, d = f.n, f.dim
    total = n
    held = -local_gradients(p, f.graph, f.distances)
    events = [[0.0] for _ in range(n)]
    t = 0.0

    def law(y):
        return local_gradients(y.reshape(n, d), f.graph, f.distances)

    rows = 1 if rule.team else n
    while t < horizon:
        velocity = held.reshape(-1)  # constant until the next event
        sol = solve_ivp(
            lambda s, y, velocity=velocity: velocity,
            (t, horizon),
            p.reshape(-1),
            events=_event_functions(rule, rows, held, law),
            max_step=max_step,
            rtol=rtol,
            atol=atol,
        )
        hit = [r for r in range(rows) if len(sol.t_events[r])]
        p = sol.y[:, -1].reshape(n, d)  # a terminal event ends the solution at the event
        if not hit:
            break
        t = min(sol.t_events[r][0] for r in hit)
        firing = range(n) if rule.team else [r for r in hit if abs(sol.t_events[r][0] - t) <= 1e-10 * t]
        held, total = _fire(held, law(p.reshape(-1)), firing, events, t, total, max_events, horizon)
    return [np.asarray(e) for e in events], p


def _check_run(f, rule, horizon, p0, max_step, rtol, atol, max_events):
    """The arguments both dynamics share, checked: ``(horizon, max_step, rtol, atol, max_events, p0)``."""
    rule.check_agents(f.n)
    horizon = check_real("horizon", horizon, low=0.0)
    max_step = check_real("max_step", max_step, low=0.0)
    rtol = check_real("rtol", rtol, low=0.0)
    atol = check_real("atol", atol, low=0.0)
    max_events = check_max_events(max_events, f.n)
    if p0 is None and f.initial_positions is None:
        raise ValueError(f"formation {f.name!r} has no initial_positions; pass p0 as an (n, d) array")
    p = check_positions(f.initial_positions if p0 is None else p0, f.n, f.dim, "p0", f.graph)
    return horizon, max_step, rtol, atol, max_events, p


def _event_functions(rule, rows, held, law):
    """One terminal, upward ``solve_ivp`` event function per row of ``rule``: its event function at the
    state ``y``, from the law's gradient ``law(y)`` ``(n, d)`` and the held inputs ``held`` ``(n, d)``."""

    def make_event(row):
        def event(s, y):
            G = law(y)
            delta = -held - G
            usq = np.einsum("nd,nd->n", held, held)  # (|u|^2: the margin rule's term, constant on the segment)
            val = rule.value(np.einsum("nd,nd->n", delta, delta), np.einsum("nd,nd->n", G, G), s, input_sq=usq)
            return float(val[row])

        event.terminal = True
        event.direction = 1.0
        return event

    return [make_event(r) for r in range(rows)]


def _fire(held, G, firing, events, t, total, max_events, horizon):
    """The agents in ``firing`` take ``-G`` at ``t`` (appended to their ``events``): ``(held, total events)``;
    a ``RuntimeError`` once the total passes ``max_events``."""
    held = held.copy()
    total += len(firing)
    if total > max_events:
        raise RuntimeError(
            f"simulate_scipy: event budget of max_events={max_events} spent at t = {t:.6g} of horizon {horizon:g}"
        )
    for i in firing:
        held[i] = -G[i]
        events[i].append(t)
    return held, total


def _simulate_scipy_double(f, rule, horizon, p0, v0, damping, damping_mode, max_step, rtol, atol, max_events):
    """:func:`simulate_scipy` for ``dynamics="double"``: state ``y = (p, v)``, ``y' = (v, u)``."""
    from scipy.integrate import solve_ivp

    if not isinstance(rule, (EventRule, PeriodicRule)):  # pragma: no cover - make_trigger builds only these
        raise TypeError(f"unknown rule {rule!r}")
    horizon, max_step, rtol, atol, max_events, p = _check_run(f, rule, horizon, p0, max_step, rtol, atol, max_events)
    damping, mode = resolve_damping(damping, damping_mode)
    n, d = f.n, f.dim
    v = np.zeros((n, d)) if v0 is None else check_positions(v0, n, d, "v0")
    k_v = damping_gain(f.time_unit, damping)

    def law(y):
        q, w = y[: n * d].reshape(n, d), y[n * d :].reshape(n, d)
        nu = damping_velocity(w, neighbour_offsets(w, f.graph), f.graph.mask, mode)
        return law_gradient(local_gradients(q, f.graph, f.distances), nu, k_v)

    y = np.concatenate([p.ravel(), v.ravel()])
    held = -law(y)
    events = [[0.0] for _ in range(n)]
    total, t = n, 0.0
    periodic = isinstance(rule, PeriodicRule)
    rows = 1 if (periodic or rule.team) else n
    while t < horizon:
        accel = held.ravel()  # constant until the next event
        # the k-th sampling instant k * period (k = len(events[0])), or the horizon
        end = min(rule.period * len(events[0]), horizon) if periodic else horizon
        fns = None if periodic else _event_functions(rule, rows, held, law)
        sol = solve_ivp(
            lambda s, y, accel=accel: np.concatenate([y[n * d :], accel]),
            (t, end),
            y,
            events=fns,
            max_step=max_step,
            rtol=rtol,
            atol=atol,
        )
        y = sol.y[:, -1]
        if periodic:
            if rule.period * len(events[0]) > horizon:
                break
            t, firing = end, range(n)
        else:
            hit = [r for r in range(rows) if len(sol.t_events[r])]
            if not hit:
                break
            t = min(sol.t_events[r][0] for r in hit)
            firing = range(n) if rule.team else [r for r in hit if abs(sol.t_events[r][0] - t) <= 1e-10 * t]
        held, total = _fire(held, law(y), firing, events, t, total, max_events, horizon)
    return [np.asarray(e) for e in events], y[: n * d].reshape(n, d), y[n * d :].reshape(n, d)
