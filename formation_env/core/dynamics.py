"""Agent dynamics: the single integrator of the paper and a double integrator, batched.

Single integrator (the paper): ``p_i' = u_i``; an event of agent i sets its
held input to ``u_i := -g_i(p(t_h))`` (:mod:`formation_env.core.geometry`).

Double integrator (the paper's future work, "rigid flocking"):
``p_i' = v_i``, ``v_i' = u_i``, with the damped-gradient law

    u_i = -G_i,   G_i = g_i + k_v nu_i,

held between events like the paper's input, where ``nu_i`` is the agent's own
velocity (``damping="absolute"``: every agent comes to rest) or the sum of its
relative velocities ``sum_{j in N_i} (v_i - v_j)`` (``damping="relative"``:
velocity consensus, the formation moves on rigidly at the initial mean
velocity under continuous updates). The gain is scale-free:
``k_v = damping * sqrt(time_unit)`` with ``time_unit = mean_k d_k^2``
(:attr:`Formation.time_unit`), because scaling every length by ``s`` and
time by ``1/s`` maps the double-integrator law to itself only if ``k_v``
scales like ``s``. See ``docs/double_integrator.md`` for where the law comes
from and what it converges to.

``G_i`` plays the role that ``g_i`` plays for the single integrator: an event
sets ``u_i := -G_i`` (for the single integrator ``G_i = g_i``), the staleness
is ``delta_i = -u_i - G_i`` and the paper's distributed rule, transferred,
fires when ``|delta_i|^2 >= c |G_i|^2``. No proof of the paper covers that
transfer.

Between events ``u`` is constant, so one step of length ``dt`` is exact:
``p += v dt + u dt^2 / 2``, ``v += u dt`` (:func:`integrate`).

Every function is elementwise over leading (or, with ``batch_last``,
trailing) batch axes: positions and velocities ``(..., n, d)``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DYNAMICS_MODES",
    "DAMPING_MODES",
    "DEFAULT_DAMPING",
    "DEFAULT_RELATIVE_DAMPING",
    "default_damping",
    "damping_gain",
    "double_time_scale",
    "damping_velocity",
    "damping_velocity_edges",
    "law_gradient",
    "integrate",
    "resolve_damping",
    "MAX_DAMPING",
    "SAMPLED_STABILITY_LIMIT",
    "damping_eigenvalue",
    "max_sampled_damping",
]

#: ``dynamics=`` values: the paper's single integrator, or a double integrator.
DYNAMICS_MODES = ("single", "double")
#: ``damping_mode=`` values of the double-integrator law (see the module docstring).
DAMPING_MODES = ("absolute", "relative")
#: Default dimensionless damping: ``k_v = 2 sqrt(time_unit)`` (4 / s on the paper's
#: scenario, d = 2). Under continuous updates from the paper's start this reaches
#: max |e_k| / d_k^2 <= 1e-3 fastest among 0.25..4 (4.7 s; 7.1 s at 1, 7.5 s at 4),
#: measured with ``solve_ivp`` (``formation-env double`` sweeps damping against the event rules).
DEFAULT_DAMPING = 2.0
#: Default damping of ``damping_mode="relative"``: the graph Laplacian's eigenvalues (up to about twice
#: the degree) multiply it, so its best value is lower; from perturbed starts of the paper's shape (16
#: starts, init_noise 0.3, updates every 0.01 s) it converges fastest near 0.375 (4.1-5.6 s; 0.25: 5.9-8.4 s,
#: 0.5: 4.4-8.3 s), and 2.0 takes far longer than 20 s.
DEFAULT_RELATIVE_DAMPING = 0.4


def default_damping(mode: str) -> float:
    """The default dimensionless damping of a damping mode."""
    if mode not in DAMPING_MODES:
        raise ValueError(f"unknown damping mode {mode!r}; expected one of {DAMPING_MODES}")
    return DEFAULT_RELATIVE_DAMPING if mode == "relative" else DEFAULT_DAMPING


#: Largest accepted dimensionless ``damping``, for the environment and the exact simulators alike: far past
#: critical damping (about 2 on the library's shapes), where the exact law only crawls (the sampled
#: environment refuses far less: :data:`SAMPLED_STABILITY_LIMIT`); below it the exact simulator's
#: degree-12 event polynomials stay finite (their coefficients grow like ``k_v^12``:
#: (1e6 * 2)^12 ~ 4e75 times the squared input on the paper's scenario, far inside float64's 1.8e308).
MAX_DAMPING = 1e6
#: Stability limit of the sampled law (the environment): an event holds ``u = -(g + k_v nu)`` for the whole
#: step ``dt``, so always triggering updates ``nu`` by the explicit step ``nu += -k_v lambda nu dt``
#: (``lambda`` an eigenvalue of the damping operator, :func:`damping_eigenvalue`), which grows once
#: ``k_v lambda dt > 2`` (factor ``|1 - k_v lambda dt| > 1``). For absolute damping with the gradient's
#: stiffness ``kappa`` the exact condition is the same: the step matrix ``[[1 - kappa dt^2/2, dt - k_v dt^2/2],
#: [-kappa dt, 1 - k_v dt]]`` is stable only while ``k_v dt < 2`` (Jury's ``1 + trace + det = 4 - 2 k_v dt``).
SAMPLED_STABILITY_LIMIT = 2.0


def damping_eigenvalue(graph, mode: str) -> float:
    """The largest eigenvalue of the damping operator ``v -> nu``: 1 for absolute damping (``nu = v``), the
    graph Laplacian's largest (``nu = L v``, at most twice the largest degree) for relative damping."""
    if mode == "absolute":
        return 1.0
    if mode != "relative":
        raise ValueError(f"unknown damping mode {mode!r}; expected one of {DAMPING_MODES}")
    H = np.asarray(graph.incidence, dtype=np.float64)
    return float(np.linalg.eigvalsh(H.T @ H)[-1])


def max_sampled_damping(time_unit: float, graph, mode: str, dt: float) -> float:
    """The damping at which the sampled law turns unstable at step ``dt``: ``k_v lambda dt =``
    :data:`SAMPLED_STABILITY_LIMIT` with ``k_v = damping sqrt(time_unit)``."""
    return SAMPLED_STABILITY_LIMIT / (math.sqrt(float(time_unit)) * damping_eigenvalue(graph, mode) * float(dt))


def resolve_damping(damping, damping_mode, *, formation=None, dt: float | None = None) -> tuple[float, str]:
    """``(damping, mode)`` checked, defaults filled in: the mode ``"absolute"`` when None, the damping
    :func:`default_damping` of the mode when None, else a real number in ``(0, MAX_DAMPING]``.

    The one check of the damping, for the environment and both exact simulators. 0 is refused: the
    undamped law does not converge (it conserves ``V + |v|^2 / 2`` under continuous updates), and sampled it
    is unstable (the step matrix's determinant is ``1 + kappa dt^2 / 2 > 1``). With ``formation`` and ``dt``
    (the sampled environment) it is also refused at or past the stability limit
    :func:`max_sampled_damping`."""
    from .events import check_real

    mode = "absolute" if damping_mode is None else damping_mode
    if not isinstance(mode, str) or mode not in DAMPING_MODES:
        raise ValueError(f"damping_mode must be one of {DAMPING_MODES}, got {mode!r}")
    if damping is None:
        return default_damping(mode), mode
    value = check_real("damping", damping, low=0.0)
    if value > MAX_DAMPING:
        raise ValueError(
            f"damping must be at most MAX_DAMPING = {MAX_DAMPING:g} (far past critical damping, "
            f"about 2), got {damping!r}"
        )
    if dt is not None:
        limit = max_sampled_damping(formation.time_unit, formation.graph, mode, dt)
        if not value < limit:
            lam = damping_eigenvalue(formation.graph, mode)
            where = "" if mode == "absolute" else f" times the graph Laplacian's largest eigenvalue {lam:.4g}"
            raise ValueError(
                f"damping={value:g} ({mode}) is unstable at dt={dt:g}: an event holds -k_v nu for the whole step, "
                f"which diverges once k_v{where} * dt >= {SAMPLED_STABILITY_LIMIT:g} (k_v = damping * "
                f"sqrt(time_unit) = {damping_gain(formation.time_unit, value):.4g}/s); at this dt damping must "
                f"be below {limit:.4g} (or lower dt)"
            )
    return value, mode


def damping_gain(time_unit: float, damping: float) -> float:
    """``k_v = damping * sqrt(time_unit)`` (1/s): the law's velocity gain for a formation of this time unit."""
    return float(damping) * math.sqrt(float(time_unit))


def double_time_scale(time_unit: float) -> float:
    """The double integrator's time scale ``1 / sqrt(time_unit)`` (s): 0.5 s on the paper's scenario.

    ``p'' = -g`` with ``g`` cubic in lengths makes ``1 / t^2`` scale like a
    squared length (``time_unit = mean d_k^2``), where the single integrator's
    ``1 / t`` does (its time scale is ``1 / time_unit``).
    """
    return 1.0 / math.sqrt(float(time_unit))


def damping_velocity(
    velocities: np.ndarray, velocity_offsets: np.ndarray | None, mask, mode: str, batch_last: bool = False
) -> np.ndarray:
    """``nu_i`` of the law from what agent i measures: ``(..., n, d)`` (``(n, d, ...)`` with ``batch_last``).

    Args:
        velocities: ``(..., n, d)`` each agent's own velocity (any frame).
        velocity_offsets: ``(..., n, D, d)`` relative velocities ``v_j - v_i`` of
            its neighbour slots, in the same frame (``(n, D, d, ...)`` with
            ``batch_last``); read only by ``mode="relative"``.
        mask: ``(n, D)`` (or broadcastable) 1 for a real neighbour slot.
        mode: ``"absolute"`` (``nu_i = v_i``) or ``"relative"``
            (``nu_i = sum_j (v_i - v_j) = -sum_slots (v_j - v_i)``).
    """
    if mode == "absolute":
        return velocities
    if mode != "relative":
        raise ValueError(f"unknown damping mode {mode!r}; expected one of {DAMPING_MODES}")
    assert velocity_offsets is not None  # (the relative mode's callers pass them)
    m = np.asarray(mask, dtype=np.float64)
    if batch_last:  # (n, D, d, ...): slots on axis 1, the mask broadcast over d and the batch
        return -(velocity_offsets * m.reshape(m.shape[:2] + (1,) * (velocity_offsets.ndim - 2))).sum(axis=1)
    return -np.einsum("...k,...kd->...d", m, velocity_offsets)


def damping_velocity_edges(velocities: np.ndarray, graph, mode: str) -> np.ndarray:
    """``nu`` from world velocities ``(..., n, d)`` through the edges (the exact simulator's form).

    The same values as :func:`damping_velocity`: ``v`` itself, or
    ``sum_k H_ki (v_i - v_j)`` over the edges k = (i, j) of the graph.
    """
    if mode == "absolute":
        return velocities
    if mode != "relative":
        raise ValueError(f"unknown damping mode {mode!r}; expected one of {DAMPING_MODES}")
    v = np.asarray(velocities, dtype=np.float64)
    w = v[..., graph.edges[:, 0], :] - v[..., graph.edges[:, 1], :]
    return np.einsum("kn,...kd->...nd", graph.incidence, w)


def law_gradient(g: np.ndarray, nu: np.ndarray | None, k_v: float) -> np.ndarray:
    """``G = g + k_v nu`` (an event sets ``u := -G``); ``G = g`` for the single integrator (``nu`` None)."""
    if nu is None:
        return g
    return g + k_v * nu


def integrate(p: np.ndarray, v: np.ndarray | None, u: np.ndarray, dt: float, out_p=None, out_v=None):
    """One exact step of constant input ``u``: ``(p, v)`` at ``t + dt``.

    Single integrator (``v`` None): ``p + u dt``. Double: ``p + v dt + u dt^2 / 2``
    and ``v + u dt``. Elementwise, so any layout works; ``out_p`` / ``out_v``
    update in place (``p += ...``), which is what the engine does.
    """
    if v is None:
        if out_p is not None:
            out_p += u * dt
            return out_p, None
        return p + u * dt, None
    dp = (v + (0.5 * dt) * u) * dt
    if out_p is not None:
        out_p += dp
        out_v += u * dt
        return out_p, out_v
    return p + dp, v + u * dt
