"""The observation row: where each part of an agent's observation lives, and what a policy reads from it.

:class:`ObservationLayout` is the contract between the engine, which writes
the rows, and every policy, which parses them (the paper's rules through
:meth:`ObservationLayout.gradient` / :meth:`ObservationLayout.staleness`, the
invariant features through :meth:`ObservationLayout.invariant`). It knows the
formation's dimension and largest degree, the dynamics, and whether event
dropout or the margin shield adds its flag; nothing of the env API.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .core import INVARIANT_FEATURES, Formation, gradient_from_errors, invariant_features, resolve_formation
from .core.dynamics import damping_velocity, law_gradient
from .core.features import check_features, features_of

__all__ = ["ObservationLayout", "split_observation", "observation_meaning", "check_same_observations"]


@dataclass(frozen=True)
class ObservationLayout:
    """Where each part of an agent's observation lives (all float32).

    ``obs = [offsets (D*d) | desired (D) | errors (D) | mask (D) | held_input (d)
    | time_since_event (1) | time (1)]`` with ``D`` the formation's largest
    degree and ``d`` the dimension. ``offsets`` are ``p_j - p_i`` for each
    neighbour slot, in the agent's own frame (zero for padding); ``desired``
    the desired distances ``d_ij``; ``errors`` the squared-distance errors
    ``|p_j - p_i|^2 - d_ij^2`` (redundant with the two before, but computed in
    float64 so they stay accurate near convergence, where recomputing them from
    float32 offsets would give only roundoff); ``mask`` 1 for a real
    neighbour (padding slots are zero throughout); ``held_input`` the agent's
    current ``u_i`` in its frame.

    With ``dynamics="double"`` two parts follow: ``velocity (d)``, the agent's
    own velocity, and ``velocity_offsets (D*d)``, ``v_j - v_i`` per slot (both
    in its frame); with an actuation delay of ``k > 0`` steps two more (``delay``):
    ``applied_input (d)``, the input the plant applies to the agent in the coming
    step (what it commanded ``k`` steps before that step, saturated by
    ``input_bound`` if any: the ``held_input`` of the row ``k - 1`` steps earlier;
    its frame; zero until the first command arrives), and ``in_flight (1)``, the number
    of coming steps in which the plant still applies an input older than the agent's
    latest command (``max(0, t_c + k - t)`` in steps, ``t_c`` the step of its last event that went through: ``k``
    right after reset, ``k - 1`` in the row after an event, 0 once
    ``applied_input`` is that command); with event dropout one more, ``trigger_ok
    (1)``: 1 if the agent's last trigger went through; with the margin shield
    (``shield_margin``) one more, ``forced (1)``: 1 if the shield forced the
    agent's trigger at the last step. The paper's row is unchanged.
    ``noise_std`` (the env's ``sensing_noise``) adds no part: it is the sensor's
    known spec, which the optional features (:mod:`formation_env.core.features`)
    measure the row against.
    ``k_v`` and ``damping_mode`` are the double-integrator law's
    (:mod:`formation_env.core.dynamics`), so that :meth:`gradient` gives the
    law's ``G_i`` (``g_i`` for the single integrator).
    """

    dim: int
    max_degree: int
    dynamics: str = "single"
    damping_mode: str = "absolute"
    k_v: float = 0.0
    dropout: bool = False
    shield: bool = False
    delay: int = 0
    noise_std: float = 0.0

    @property
    def size(self) -> int:
        D, d = self.max_degree, self.dim
        flags = int(self.dropout) + int(self.shield)
        return (
            D * (d + 3) + d + 2 + (d + D * d if self.dynamics == "double" else 0) + (d + 1 if self.delay else 0) + flags
        )

    def slices(self) -> dict[str, slice]:
        return _layout_slices(
            self.max_degree, self.dim, self.dynamics == "double", self.dropout, self.shield, bool(self.delay)
        )

    @staticmethod
    def _compute_slices(
        D: int, d: int, double: bool = False, dropout: bool = False, shield: bool = False, delay: bool = False
    ) -> dict[str, slice]:
        bounds = {
            "offsets": D * d,
            "desired": D,
            "errors": D,
            "mask": D,
            "held_input": d,
            "time_since_event": 1,
            "time": 1,
        }
        if double:
            bounds.update(velocity=d, velocity_offsets=D * d)
        if delay:
            bounds.update(applied_input=d, in_flight=1)
        if dropout:
            bounds["trigger_ok"] = 1
        if shield:
            bounds["forced"] = 1
        out, start = {}, 0
        for name, width in bounds.items():
            out[name] = slice(start, start + width)
            start += width
        return out

    def columns(self) -> tuple[str, ...]:
        """Every column's meaning, in order: ``offsets[0].x``, ..., ``held_input.z``, ``time``, ...: two rows
        of one width can still mean different things (hexagon's 2-D row and the double tetrahedron's 3-D row
        are both 29 wide)."""
        axes = "xyz"[: self.dim]
        names: list[str] = []
        for part, sl in self.slices().items():
            width = sl.stop - sl.start
            if part in ("offsets", "velocity_offsets"):
                names += [f"{part}[{k}].{a}" for k in range(self.max_degree) for a in axes]
            elif part in ("held_input", "velocity", "applied_input"):
                names += [f"{part}.{a}" for a in axes]
            elif width == 1:
                names.append(part)
            else:
                names += [f"{part}[{k}]" for k in range(width)]
        return tuple(names)

    def split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Named views of ``(..., obs_dim)`` observations.

        ``offsets (..., D, d)``, ``desired (..., D)``, ``errors (..., D)``, ``mask (..., D)``,
        ``held_input (..., d)``, ``time_since_event (...)``, ``time (...)``.
        """
        obs = np.asarray(obs)
        if obs.shape[-1] != self.size:
            raise ValueError(
                f"observation has last axis {obs.shape[-1]}, expected {self.size} (a layout of "
                f"dynamics={self.dynamics!r}, delay={self.delay}, dropout={self.dropout}, shield={self.shield}; "
                "split an env's rows "
                "with its own env.layout.split)"
            )
        s = self.slices()
        lead = obs.shape[:-1]
        out = {
            "offsets": obs[..., s["offsets"]].reshape(*lead, self.max_degree, self.dim),
            "desired": obs[..., s["desired"]],
            "errors": obs[..., s["errors"]],
            "mask": obs[..., s["mask"]],
            "held_input": obs[..., s["held_input"]],
            "time_since_event": obs[..., s["time_since_event"]][..., 0],
            "time": obs[..., s["time"]][..., 0],
        }
        if "velocity" in s:  # velocity (..., d), velocity_offsets (..., D, d)
            out["velocity"] = obs[..., s["velocity"]]
            out["velocity_offsets"] = obs[..., s["velocity_offsets"]].reshape(*lead, self.max_degree, self.dim)
        if "applied_input" in s:  # applied_input (..., d), in_flight (...)
            out["applied_input"] = obs[..., s["applied_input"]]
            out["in_flight"] = obs[..., s["in_flight"]][..., 0]
        if "trigger_ok" in s:  # (...)
            out["trigger_ok"] = obs[..., s["trigger_ok"]][..., 0]
        if "forced" in s:  # (...)
            out["forced"] = obs[..., s["forced"]][..., 0]
        return out

    def gradient(self, obs: np.ndarray) -> np.ndarray:
        """The law's ``G_i`` in the agent's own frame, from its observation: ``(..., d)``.

        The local gradient ``g_i`` for the single integrator; ``g_i + k_v nu_i``
        for the double integrator (an event sets ``u_i := -G_i``).
        """
        return self._law_gradient(self.split(np.asarray(obs, dtype=np.float64)))

    def staleness(self, obs: np.ndarray) -> np.ndarray:
        """``delta_i = -u_i - G_i(t)`` (``= g_i(t_h) - g_i(t)`` for the paper's law), agent's frame: ``(..., d)``."""
        parts = self.split(np.asarray(obs, dtype=np.float64))
        return -parts["held_input"] - self._law_gradient(parts)

    def _law_gradient(self, parts: dict) -> np.ndarray:
        """``G`` from split (float64) parts."""
        g = gradient_from_errors(parts["offsets"], parts["errors"], parts["mask"])
        if self.dynamics != "double":
            return g
        nu = damping_velocity(parts["velocity"], parts["velocity_offsets"], parts["mask"], self.damping_mode)
        return law_gradient(g, nu, self.k_v)

    def invariant(self, obs: np.ndarray, features=None) -> np.ndarray:
        """The frame-invariant, scale-free features of raw observations: ``(..., obs_dim) -> (..., k)``.

        ``features``: names from :data:`formation_env.core.features.FEATURE_NAMES`, in the order wanted;
        None: the six :data:`INVARIANT_FEATURES` (``k = 6``). The optional ones read this layout's parts
        (``applied_input``, ``in_flight``, ``trigger_ok``) and constants (``noise_std``, ``delay``), with their
        neutral values where the row has no such part. Exactly what ``observation="invariant"`` gives (it is
        computed from the float32 raw row by this same call), so a policy trained on invariant observations
        acts identically from raw ones.
        """
        p = self.split(np.asarray(obs, dtype=np.float64))
        G = self._law_gradient(p) if self.dynamics == "double" else None
        args = (p["offsets"], p["errors"], p["mask"], p["desired"], p["held_input"], p["time_since_event"])
        if features is None:
            return invariant_features(*args, law_gradient=G)
        return features_of(
            check_features(features),
            *args,
            law_gradient=G,
            noise_std=self.noise_std,
            applied=p.get("applied_input"),
            in_flight=p.get("in_flight"),
            delay=self.delay,
            trigger_ok=p.get("trigger_ok"),
        )


@functools.cache
def _layout_slices(
    D: int, d: int, double: bool = False, dropout: bool = False, shield: bool = False, delay: bool = False
) -> dict[str, slice]:
    return ObservationLayout._compute_slices(D, d, double, dropout, shield, delay)


def split_observation(obs: np.ndarray, formation: Formation | str = "double_tetrahedron") -> dict[str, np.ndarray]:
    """Split observations of an environment on ``formation`` into named parts."""
    f = resolve_formation(formation)
    return ObservationLayout(f.dim, f.graph.max_degree).split(obs)  # (the paper's row; env.layout.split for others)


def observation_meaning(env) -> tuple:
    """What an environment's observation rows mean, for comparing two by meaning rather than width:
    ``("invariant", feature names)`` (the same for every formation and dimension), or ``("raw", dim,
    dynamics, column names)``."""
    if env.config.observation == "invariant":
        return ("invariant", tuple(env.config.features or INVARIANT_FEATURES))
    return ("raw", env.layout.dim, env.layout.dynamics, env.layout.columns())


def check_same_observations(envs, what: str = "parts") -> None:
    """Refuse environments whose observation rows mean different things (``ValueError`` naming the first
    difference): a policy shared by them would read one's columns as the other's."""
    envs = list(envs)
    first = observation_meaning(envs[0])
    for k, env in enumerate(envs[1:], start=1):
        other = observation_meaning(env)
        if other == first:
            continue
        if other[0] != first[0]:
            why = f"observation={first[0]!r} and {other[0]!r}"
        elif first[0] == "invariant":
            why = f"invariant features {list(first[1])} and {list(other[1])}"
        elif first[1] != other[1]:
            why = f"raw rows of {first[1]}-D and {other[1]}-D formations"
        elif first[2] != other[2]:
            why = f"raw rows of dynamics={first[2]!r} and {other[2]!r}"
        else:
            cols = [i for i, (a, b) in enumerate(zip(first[3], other[3])) if a != b]
            at = cols[0] if cols else min(len(first[3]), len(other[3]))
            why = (
                f"raw rows whose column {at} means {first[3][at] if at < len(first[3]) else 'nothing'!r} in one "
                f"and {other[3][at] if at < len(other[3]) else 'nothing'!r} in the other"
            )
        raise ValueError(
            f"all {what} must share one observation layout by meaning, not only by width: {what} 0 "
            f"({envs[0].formation.name}) and {k} ({env.formation.name}) have {why} (use "
            "observation='invariant' to mix formations)"
        )
