"""The sampled environment's logic, batched over B independent copies.

This is the middle layer (MPE's ``scenario``): configuration, initial
conditions, observations, rewards and episode ends, as numpy arrays with a
leading batch axis. It knows nothing of the PettingZoo or Gymnasium APIs;
:mod:`formation_env.parallel`, :mod:`formation_env.gym_env` and
:mod:`formation_env.vector` wrap it. All formation math comes from
:mod:`formation_env.core`.

One step of length ``dt`` from time ``t``: agents with action 1 fire an event
at ``t`` (``u_i := -g_i(p(t))``), then every agent moves exactly,
``p(t + dt) = p(t) + u dt`` (u is constant in between), and the observation,
reward and episode flags are those at ``t + dt``.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from .config import EnvConfig, _positive, perturbed_start
from .core import INVARIANT_FEATURES, EventRule, gradient_from_errors, neighbour_offsets, random_rotations
from .core.dynamics import damping_gain, damping_velocity, integrate, law_gradient
from .core.effects import DelayLine, saturate, sensing_noise, trigger_outcomes
from .core.events import margin
from .observation import ObservationLayout

__all__ = ["FormationEngine"]


class FormationEngine:
    """B copies of the sampled event-triggered formation system.

    Arrays (float64 physics, float32 observations):
        positions ``(B, n, d)``, held inputs ``u`` ``(B, n, d)`` in the world
        frame, agent frames ``(B, n, d, d)`` (rows: the agent's axes), step
        counters ``(B,)``, last event step ``(B, n)``, event counts ``(B, n)``,
        errors ``(B, m)``.

    Physics is stored agent-major with the batch last (``(n, d, B)``; the
    attributes above are views), so the geometry is one dense product over the
    whole batch. Every reduction over a copy's own entries runs on contiguous
    per-copy rows, so copy b is bitwise the same in a batch of any size (the
    tests check B = 1, 2, 64, 1024). Each copy has its own
    ``numpy.random.Generator``; reseeding copy b with s makes it replay
    exactly what a single environment seeded with s does.
    """

    def __init__(self, config: EnvConfig, num_envs: int = 1):
        self.config = config
        self.num_envs = _positive("num_envs", num_envs, integer=True)
        f = config.formation
        self.formation = f
        self.graph = f.graph
        self.n, self.dim = f.n, f.dim
        self.double = config.double
        self.k_v = 0.0
        if self.double:
            assert config.damping is not None  # (validate() sets it for the double integrator)
            self.k_v = damping_gain(f.time_unit, config.damping)
        self.layout = ObservationLayout(
            f.dim,
            f.graph.max_degree,
            config.dynamics,
            config.damping_mode or "absolute",
            self.k_v,
            config.event_dropout > 0,
            config.shield_margin > 0,
            config.actuation_delay,
            config.sensing_noise,
        )
        #: The invariant features ``observe`` gives with ``observation="invariant"`` (names, in order).
        self.feature_names: tuple[str, ...] = tuple(config.features or INVARIANT_FEATURES)
        B, n, d = self.num_envs, self.n, self.dim
        self._desired_slots = np.where(self.graph.mask, f.distances[self.graph.neighbour_edges], 0.0)
        self._degree = self.graph.degrees().astype(np.float64)
        # Physics is stored agent-major with the batch last, so the offsets are one dense product and every
        # later operation runs on long contiguous rows. The state carries the paper's symbols: p the positions,
        # u the commanded (held) inputs, v the velocities (double integrator only, else None), each (n, d, B);
        # ``positions`` / ``held`` / ``velocities`` are their (B, n, d) views.
        self._p = np.zeros((n, d, B))
        self._u = np.zeros((n, d, B))
        self._v = np.zeros((n, d, B)) if self.double else None
        # Actuation: the plant applies the commanded input, saturated, `actuation_delay` steps late.
        self._delay = DelayLine(config.actuation_delay, (n, d, B))
        self.dropped = np.zeros((B, n), dtype=np.int64)  # triggers that did not go through (event dropout)
        self.last_ok = np.ones((B, n), dtype=bool)  # whether each agent's last trigger went through
        self.forced = np.zeros((B, n), dtype=np.int64)  # triggers the shield forced (shield_margin)
        self.last_forced = np.zeros((B, n), dtype=bool)  # which agents the shield forced at the last step
        self.last_command_step = np.zeros((B, n), dtype=np.int64)  # the step each agent's u was last set at
        #: The margin rule the shield applies (shield_margin), or None.
        self._shield: EventRule | None = margin(config.shield_margin) if config.shield_margin else None
        self.frames = np.broadcast_to(np.eye(d), (B, n, d, d)).copy()
        self.initial_centroid = np.zeros((B, d))
        self.steps = np.zeros(B, dtype=np.int64)
        self.last_event_step = np.zeros((B, n), dtype=np.int64)
        self.events = np.zeros((B, n), dtype=np.int64)
        self.events_to_convergence = np.zeros((B, n), dtype=np.int64)
        self.min_gap_steps = np.full((B, n), np.iinfo(np.int64).max)
        self.convergence_step = np.full(B, -1, dtype=np.int64)
        self.control_effort = np.zeros(B)
        self._e = np.zeros((f.m, B))  # e: the squared-distance error of each edge, (m, B); ``errors`` is (B, m)
        self._all = np.arange(B)
        self._inv_d2 = 1.0 / f.distances**2
        self.time_unit = f.time_unit  # t * time_unit is dimensionless time
        self.worst = np.zeros(B)  # max_k |e_k| / d_k^2 of each copy, kept current by step and reset
        D = self.graph.neighbours.shape[1]
        # The geometry at the current positions per neighbour slot (0 on padding), kept by _refresh: the
        # offsets p_j - p_i (n, D, d, B) and their squared-distance errors (n, D, B).
        self._offsets = np.zeros((n, D, d, B))
        self._slot_errors = np.zeros((n, D, B))
        # What the agents measure, same shapes: the true offsets and errors, or noisy ones (sensing noise).
        if config.sensing_noise:
            self._measured_offsets = np.zeros_like(self._offsets)
            self._measured_slot_errors = np.zeros_like(self._slot_errors)
        else:
            self._measured_offsets, self._measured_slot_errors = self._offsets, self._slot_errors
        # The relative velocities v_j - v_i per slot (n, D, d, B), kept by _refresh (double integrator only).
        self._velocity_offsets = np.zeros((n, D, d, B)) if self.double else None
        # Per-slot constants shaped (n, D, 1) to broadcast over the batch: d_ij^2, and 1 for a real neighbour.
        self._slot_desired_sq = (self._desired_slots**2)[:, :, None]
        self._slot_mask = self.graph.mask[:, :, None]
        self.rngs = [np.random.default_rng() for _ in range(B)]
        # Copies reset at least once; stepping before every copy has a start
        # would move agents sitting at the origin (``_ready``: all have one).
        self._started = np.zeros(B, dtype=bool)
        self._ready = False
        self._obs = np.zeros((B, n, self.layout.size), dtype=np.float32)
        self._obs[..., self.layout.slices()["desired"]] = self._desired_slots
        self._obs[..., self.layout.slices()["mask"]] = self.graph.mask
        self._features = np.zeros((B, n, len(self.feature_names)), dtype=np.float32)

    # Views of the batch-last storage, made on each access: a view kept as an
    # attribute would detach from the storage in a copy (pickle, deepcopy).
    @property
    def positions(self) -> np.ndarray:
        """``(B, n, d)`` world positions (a view: writes go to the physics)."""
        return self._p.transpose(2, 0, 1)

    @property
    def held(self) -> np.ndarray:
        """``(B, n, d)`` held inputs, world frame (a view)."""
        return self._u.transpose(2, 0, 1)

    @property
    def velocities(self) -> np.ndarray | None:
        """``(B, n, d)`` world velocities (a view), or None for the single integrator."""
        return None if self._v is None else self._v.transpose(2, 0, 1)

    @property
    def errors(self) -> np.ndarray:
        """``(B, m)`` squared-distance errors (a view)."""
        return self._e.T

    # ------------------------------------------------------------ episodes
    def require_reset(self, call: str) -> None:
        """Refuse ``call`` until every copy has been reset (before that, agents sit at the origin)."""
        if not self._ready:
            never = "" if self.num_envs == 1 else f" (copies never reset: {np.flatnonzero(~self._started).tolist()})"
            raise RuntimeError(f"{call} called before reset(): call reset() first{never}")

    def seed(self, index: int, seed: int | None) -> None:
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
                raise TypeError(f"seed must be None or a non-negative integer, got {seed!r}")
            if seed < 0:
                raise ValueError(f"seed must be None or a non-negative integer, got {seed!r}")
        self.rngs[index] = np.random.default_rng(seed)

    def _initial_positions(self, rng: np.random.Generator) -> np.ndarray:
        cfg, f = self.config, self.formation
        if not isinstance(cfg.init, str):
            assert cfg.init is not None  # (validate() replaces None by a mode)
            return cfg.init.copy()
        if cfg.init in ("formation", "paper"):
            return np.array(f.initial_positions)
        return perturbed_start(f, rng, cfg.init_noise, cfg.divergence_bound)  # (never fails: see its doc)

    def _initial_velocities(self, rng: np.random.Generator) -> np.ndarray:
        """``(n, d)``: at rest, or Gaussian of std ``init_velocity_noise * scale * sqrt(time_unit)`` (the
        double integrator's speed scale: lengths per its time unit ``1 / sqrt(time_unit)``)."""
        noise = self.config.init_velocity_noise
        if not noise:
            return np.zeros((self.n, self.dim))
        return rng.normal(scale=noise * self.formation.scale * math.sqrt(self.time_unit), size=(self.n, self.dim))

    def reset(self, indices) -> None:
        """Start new episodes in the copies ``indices`` (each draws from its own generator)."""
        for b in np.atleast_1d(indices):
            rng = self.rngs[b]
            self.positions[b] = self._initial_positions(rng)
            if self.config.local_frames:
                self.frames[b] = random_rotations(rng, (self.n,), self.dim)
            if self.double:
                assert self.velocities is not None
                self.velocities[b] = self._initial_velocities(rng)
        idx = np.atleast_1d(indices)
        if not self._ready:
            self._started[idx] = True
            self._ready = bool(self._started.all())
        self.initial_centroid[idx] = np.ascontiguousarray(self.positions[idx]).mean(axis=1)
        self.steps[idx] = 0
        self.events[idx] = 0
        self.events_to_convergence[idx] = 0
        self.min_gap_steps[idx] = np.iinfo(np.int64).max
        self.convergence_step[idx] = -1
        self.control_effort[idx] = 0.0
        self.dropped[idx] = 0
        self.last_ok[idx] = True
        self.forced[idx] = 0
        self.last_forced[idx] = False
        self.last_command_step[idx] = 0
        self._delay.reset(idx)
        self._refresh(idx)
        self._measure(idx)
        # The t = 0 update is every agent's first event (for these copies only; it never drops).
        self._u[..., idx] = -self._law_gradients(idx)
        self.last_event_step[idx] = 0
        self.events[idx] = 1
        self._note_convergence(idx)

    # ---------------------------------------------------------------- copies
    #: Every per-copy array of the engine, by attribute name, with its batch axis. The list is complete because
    #: it is every array ``__init__`` allocates with a ``num_envs``-long axis (the other arrays are
    #: per-formation constants: ``_desired_slots``, ``_degree``, ``_inv_d2``, ``_slot_desired_sq``,
    #: ``_slot_mask``), and ``reset`` and ``step`` write no other per-copy state than these, the delay line's
    #: buffer and the generators ``rngs`` (both copied apart in :meth:`copy_state`); ``_ready`` follows from
    #: ``_started``. ``_all`` is ``arange(B)``, an index, not state.
    #: tests/envs/test_copies.py finds the per-copy arrays afresh (every attribute whose shape changes with B)
    #: and fails on one this list forgets.
    _PER_COPY = {
        "_p": -1,
        "_u": -1,
        "_v": -1,
        "_e": -1,
        "_offsets": -1,
        "_slot_errors": -1,
        "_measured_offsets": -1,
        "_measured_slot_errors": -1,
        "_velocity_offsets": -1,
        "frames": 0,
        "initial_centroid": 0,
        "steps": 0,
        "last_event_step": 0,
        "events": 0,
        "events_to_convergence": 0,
        "min_gap_steps": 0,
        "convergence_step": 0,
        "control_effort": 0,
        "worst": 0,
        "dropped": 0,
        "last_ok": 0,
        "forced": 0,
        "last_forced": 0,
        "last_command_step": 0,
        "_obs": 0,
        "_features": 0,
        "_started": 0,
    }

    def copy_indices(self, src, dst, source: FormationEngine | None = None) -> tuple[int, np.ndarray]:
        """``src`` and ``dst`` checked as :meth:`copy_state` takes them: ``(src, dst as an int64 array)``."""

        def index(value, what: str, size: int) -> int:
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
                raise TypeError(f"{what} must be an integer copy index, got {value!r}")
            k = int(value)
            if not 0 <= k < size:
                raise ValueError(f"{what} {k} is not a copy index: expected 0 <= {what} < {size}")
            return k

        src = index(src, "src", (source or self).num_envs)
        items = [dst] if isinstance(dst, numbers.Integral) or isinstance(dst, (bool, np.bool_)) else dst
        if isinstance(items, (str, bytes)) or not hasattr(items, "__iter__"):
            raise TypeError(f"dst must be a copy index or a sequence of copy indices, got {dst!r}")
        out = np.array([index(v, "dst", self.num_envs) for v in items], dtype=np.int64)
        if source is None and src in out:
            raise ValueError(f"dst {out.tolist()} contains src {src}: a copy cannot be copied into itself")
        return src, out

    def copy_state(self, src, dst, source: FormationEngine | None = None) -> None:
        """Make the copies ``dst`` (an index or a sequence of them, not ``src``) exact copies of copy ``src``.

        Every per-copy array (:attr:`_PER_COPY`), the actuation delay line's buffer and the random generator
        (each ``rngs[k]`` for k in ``dst`` becomes an independent generator in ``rngs[src]``'s exact state) are
        copied, so from now on each copy in ``dst`` gives bit for bit what ``src`` gives for the same actions,
        through episode ends (the generators draw the same next starts). ``source``: another engine of the
        same configuration to copy ``src`` from (default: this one); bad indices or a different configuration
        raise ValueError / TypeError naming them.
        """
        import copy as _copy

        if source is not None:
            if not isinstance(source, FormationEngine):
                raise TypeError(f"source must be a FormationEngine, got {type(source).__name__}")
            if source is self:
                source = None
            else:
                self._check_same_setup(source)
        src, idx = self.copy_indices(src, dst, source)
        origin = source or self
        if not idx.size:
            return
        for name, axis in self._PER_COPY.items():
            to, frm = getattr(self, name), getattr(origin, name)
            if to is None:
                continue  # (the single integrator has no velocities)
            if axis == 0:
                to[idx] = frm[src]
            else:
                to[..., idx] = frm[..., src : src + 1]
        self._delay.copy_from(origin._delay, src, idx)
        for k in idx.tolist():
            self.rngs[k] = _copy.deepcopy(origin.rngs[src])
        self._ready = bool(self._started.all())

    def _check_same_setup(self, other: FormationEngine) -> None:
        """Refuse to copy from an engine whose configuration differs from this one's (naming the field)."""
        from dataclasses import fields

        for fld in fields(self.config):
            if fld.name == "render_mode":
                continue
            a, b = getattr(self.config, fld.name), getattr(other.config, fld.name)
            if fld.name == "formation":
                same = a is b or (
                    a.name == b.name
                    and np.array_equal(a.distances, b.distances)
                    and np.array_equal(a.graph.neighbours, b.graph.neighbours)
                )
            elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                same = isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
            else:
                same = a == b
            if not same:
                raise ValueError(f"source engine has {fld.name}={b!r}, this one {a!r}: copies need one configuration")

    # --------------------------------------------------------------- physics
    def _refresh(self, idx=None) -> None:
        """Recompute the cached geometry at the current positions (all copies, or ``idx``).

        One dense product gives every neighbour offset ``(n, D, d, B)``; the
        per-slot errors ``(n, D, B)`` and per-edge errors ``(m, B)`` follow.
        Observations, gradients and rewards all read this cache.
        """
        if idx is None:
            offsets = neighbour_offsets(self._p, self.graph, batch_last=True)
        else:
            idx = np.atleast_1d(idx)
            offsets = neighbour_offsets(self._p[:, :, idx], self.graph, batch_last=True)
        slot_errors = self._slot_errors_of(offsets)
        edge_errors = slot_errors.reshape(-1, slot_errors.shape[-1])[self.graph.edge_slots]
        if idx is None:
            self._offsets, self._slot_errors, self._e[:] = offsets, slot_errors, edge_errors
        else:
            self._offsets[..., idx] = offsets
            self._slot_errors[..., idx] = slot_errors
            self._e[:, idx] = edge_errors
        if self.double:  # relative velocities v_j - v_i: the observation's and the relative-damping law's
            assert self._v is not None and self._velocity_offsets is not None
            sel = slice(None) if idx is None else idx
            self._velocity_offsets[..., sel] = neighbour_offsets(self._v[..., sel], self.graph, batch_last=True)

    def _slot_errors_of(self, offsets: np.ndarray) -> np.ndarray:
        """``(n, D, b)`` squared-distance errors ``|o|^2 - d^2`` of slot offsets ``(n, D, d, b)`` (0 on padding),
        ``|o|^2`` one component at a time over contiguous rows."""
        sq = offsets[:, :, 0] * offsets[:, :, 0]
        for c in range(1, self.dim):
            sq += offsets[:, :, c] * offsets[:, :, c]
        return (sq - self._slot_desired_sq) * self._slot_mask

    def _measure(self, idx=None) -> None:
        """What the agents sense at the current positions: the true offsets, or with ``sensing_noise`` fresh
        noisy ones (and their errors, in float64) for all copies, or those in ``idx``, each from its own
        generator."""
        std = self.config.sensing_noise
        if not std:
            # (re-pointed every time: a refresh of all copies rebinds the true caches)
            self._measured_offsets, self._measured_slot_errors = self._offsets, self._slot_errors
            return
        sel = slice(None) if idx is None else np.atleast_1d(idx)
        rngs = self.rngs if isinstance(sel, slice) else [self.rngs[b] for b in sel]
        offsets = self._offsets[..., sel] + sensing_noise(rngs, self._offsets.shape[:3], std, self.graph.mask)
        self._measured_offsets[..., sel] = offsets
        self._measured_slot_errors[..., sel] = self._slot_errors_of(offsets)

    def _law_gradients(self, idx=None) -> np.ndarray:
        """``(n, d, b)`` the law's ``G`` (world frame) from what the agents measure, for all copies or ``idx``:
        the local gradient ``g`` (single integrator) or ``g + k_v nu`` (double; velocities are sensed exactly)."""
        sel = slice(None) if idx is None else np.atleast_1d(idx)
        g = gradient_from_errors(
            self._measured_offsets[..., sel], self._measured_slot_errors[..., sel], batch_last=True
        )
        if not self.double:
            return g
        assert self._v is not None and self._velocity_offsets is not None and self.config.damping_mode is not None
        nu = damping_velocity(
            self._v[..., sel],
            self._velocity_offsets[..., sel],
            self._slot_mask[..., 0],
            self.config.damping_mode,
            batch_last=True,
        )
        return law_gradient(g, nu, self.k_v)

    def _local_gradients(self) -> np.ndarray:
        """``(n, d, B)`` local gradients at the current positions (world frame)."""
        return gradient_from_errors(self._offsets, self._slot_errors, batch_last=True)

    def gradients(self) -> np.ndarray:
        """``(B, n, d)`` local gradients at the current positions (world frame)."""
        return self._local_gradients().transpose(2, 0, 1)

    def _triggers(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Which agents fire an event now, ``(B, n)`` bool, which of those go through (all of them without
        event dropout; with it, every copy draws its outcomes here, first in the step), and the law's ``G``
        ``(n, d, B)`` when the shield computed it (else None)."""
        # An agent that already fired at this instant (every agent at t = 0,
        # by reset) has u = -g(p(t)) already: a trigger adds no event.
        fresh = self.last_event_step != self.steps[:, None]
        fire = actions.astype(bool) & fresh
        law = None
        if self._shield is not None:
            law = self._law_gradients()
            self.last_forced[...] = self._shield_fires(law) & fresh & ~fire
            self.forced += self.last_forced
            fire |= self.last_forced
        dropout = self.config.event_dropout
        went = trigger_outcomes(self.rngs, fire, dropout) if dropout else fire
        return fire, went, law

    def _shield_fires(self, law: np.ndarray) -> np.ndarray:
        """``(B, n)``: the agents whose held input no longer descends by the shield's margin, from what they
        measure (``law``: the law's ``G`` ``(n, d, B)``): the core's margin rule
        (:func:`formation_env.core.events.margin`) on ``(delta, G)``, ``delta = -u - G``."""
        assert self._shield is not None  # (called only with a shield)
        grad = law.transpose(2, 0, 1)  # (B, n, d)
        delta = -self._u.transpose(2, 0, 1) - grad
        return self._shield.fires(delta, grad, 0.0)  # (the margin rule has no decay term: t plays no part)

    def _set_held_inputs(self, went: np.ndarray, law: np.ndarray | None = None) -> None:
        """The agents in ``went`` ``(B, n)`` set ``u_i := -G_i`` from what they measure (a masked write, no
        fancy indexing); ``law`` is ``G`` ``(n, d, B)`` when already computed this step."""
        if not went.any():
            return
        g = self._law_gradients() if law is None else law.copy()
        np.negative(g, out=g)
        # (np.where then one plain copy is several times faster than copyto(where=))
        self._u[...] = np.where(np.ascontiguousarray(went.T)[:, None, :], g, self._u)

    def _record_events(self, fire: np.ndarray, went: np.ndarray) -> None:
        """The event counters for the agents in ``fire`` ``(B, n)`` (``went``: the triggers that went through):
        counts, last event step, shortest gap, and with event dropout the failed triggers."""
        if self.config.event_dropout:
            self.dropped += fire & ~went
            self.last_ok[...] = np.where(fire, went, self.last_ok)
        if not fire.any():
            return
        now = self.steps[:, None]
        gap = now - self.last_event_step
        np.minimum(self.min_gap_steps, gap, out=self.min_gap_steps, where=fire & (self.events > 0))
        self.last_event_step[...] = np.where(fire, now, self.last_event_step)
        self.events += fire

    def _advance_plant(self) -> np.ndarray:
        """Move every copy exactly for ``dt`` under the inputs the plant applies: the commanded ones,
        saturated, then delayed. Returns those applied inputs ``(n, d, B)``."""
        cfg = self.config
        applied = self._delay.push(saturate(self._u, cfg.input_bound, axis=1))
        integrate(self._p, self._v, applied, cfg.dt, out_p=self._p, out_v=self._v)
        return applied

    def _charge_control_effort(self, applied: np.ndarray) -> None:
        """Add ``|u|^2 dt`` of the applied inputs ``(n, d, B)`` to each copy's control effort."""
        # Reductions over a copy's own entries run on (B, k) rows, so every
        # copy is summed in the same order whatever B is (bitwise equal to a
        # batch of one).
        held = np.ascontiguousarray(applied.transpose(2, 0, 1)).reshape(self.num_envs, -1)
        self.control_effort += (held * held).sum(axis=-1) * self.config.dt

    def _note_convergence(self, idx, worst=None) -> None:
        if worst is None:
            worst = np.abs(self.errors[idx] * self._inv_d2).max(axis=-1)
        self.worst[idx] = worst
        newly = (worst <= self.config.convergence_tol) & (self.convergence_step[idx] < 0)
        if not newly.any():
            return
        hit = np.asarray(idx)[newly]
        self.convergence_step[hit] = self.steps[hit]
        self.events_to_convergence[hit] = self.events[hit]

    def _update_convergence(self) -> tuple[np.ndarray, np.ndarray]:
        """Bring ``worst`` and the convergence records up to the new positions.

        Returns:
            the normalized errors ``e_k / d_k^2`` ``(m, B)``, and ``(B,)`` whether each copy was outside
            tolerance at the step's start (its ``dt`` is charged time).
        """
        normalized = self._e * self._inv_d2[:, None]
        with np.errstate(invalid="ignore", over="ignore"):
            worst = np.abs(normalized).max(axis=0)  # a max is exact in any order: use the fast layout
        away = self.worst > self.config.convergence_tol  # (read before _note_convergence replaces it)
        self._note_convergence(self._all, worst)
        return normalized, away

    def _diverged(self) -> np.ndarray:
        """``(B,)`` whether each copy's worst normalized error is non-finite or beyond the divergence bound."""
        return ~np.isfinite(self.worst) | (self.worst > self.config.divergence_bound)

    def _error_sizes(self, normalized: np.ndarray) -> np.ndarray:
        """The reward's error term from the normalized errors ``(m, B)``: their rms over all edges ``(B, 1)``
        (team reward) or over each agent's edges ``(B, n)`` (local), summed over contiguous rows."""
        per_copy = np.ascontiguousarray(normalized.T)  # (B, m)
        if self.config.reward_mode == "team":
            return np.sqrt((per_copy * per_copy).sum(axis=-1) / self.formation.m)[:, None]
        # (fancy indexing may return a non-C-ordered array; make rows contiguous)
        sq = np.ascontiguousarray(np.where(self.graph.mask, per_copy[:, self.graph.neighbour_edges] ** 2, 0.0))
        return np.sqrt(sq.sum(axis=-1) / self._degree)

    def _rewards(self, fire: np.ndarray, normalized: np.ndarray, away: np.ndarray, diverged: np.ndarray) -> np.ndarray:
        """``(B, n)`` float64 rewards of the step: minus the events' ``fire`` ``(B, n)`` cost, the time outside
        tolerance (``away`` ``(B,)``), the error term (from ``normalized`` ``(m, B)``), and the divergence
        penalty of the copies in ``diverged`` ``(B,)``."""
        cfg = self.config
        dt = cfg.dt
        if cfg.reward_mode == "team":
            triggers = fire.sum(axis=-1, keepdims=True) / self.n
        else:
            triggers = fire.astype(np.float64)
        # Each unit of dimensionless time (t * mean_k d_k^2) outside tolerance costs time_cost; each event trigger_cost.
        cost = cfg.trigger_cost * triggers + (cfg.time_cost * dt * self.time_unit) * away[:, None]
        if cfg.error_weight:
            eps = self._error_sizes(normalized)
            with np.errstate(invalid="ignore", over="ignore"):  # (fmin: a NaN error counts as the bound)
                cost = cost + cfg.error_weight * np.fmin(eps, cfg.divergence_bound) * dt
        rewards = np.empty(fire.shape)
        rewards[...] = -cost
        if diverged.any():
            # A lump cost, the same whatever the horizon or the step it happens at.
            rewards[diverged] -= cfg.divergence_penalty
        return rewards

    def _episode_ends(self, diverged: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(B,)`` terminated (diverged, or converged where that ends the episode) and ``(B,)`` truncated
        (out of steps and not terminated)."""
        cfg = self.config
        converged = self.worst <= cfg.convergence_tol
        terminated = diverged | (converged & cfg.terminate_on_convergence)
        truncated = (self.steps >= cfg.max_cycles) & ~terminated
        return terminated, truncated

    def step(self, actions: np.ndarray):
        """Advance every copy by ``dt``.

        Args:
            actions: ``(B, n)`` of 0 (hold) / 1 (trigger now).

        Returns:
            rewards ``(B, n)`` float64, terminated ``(B,)`` bool, truncated ``(B,)`` bool.
        """
        self.require_reset("step()")
        # At t: the events (their inputs from what the agents measured at t), then the motion to t + dt.
        fire, went, law = self._triggers(actions)
        self._set_held_inputs(went, law)
        self._record_events(fire, went)
        if self.config.actuation_delay:  # (what the observation's in_flight counts from)
            self.last_command_step[...] = np.where(went, self.steps[:, None], self.last_command_step)
        applied = self._advance_plant()
        self._charge_control_effort(applied)
        # At t + dt: the clock, the geometry, what the agents measure (sensing noise draws here), convergence.
        self.steps += 1
        self._refresh()
        self._measure()
        normalized, away = self._update_convergence()
        diverged = self._diverged()
        rewards = self._rewards(fire, normalized, away, diverged)
        terminated, truncated = self._episode_ends(diverged)
        return rewards, terminated, truncated

    # ---------------------------------------------------------- observations
    @property
    def obs_size(self) -> int:
        """Length of one agent's observation: the raw layout's, or one per invariant feature."""
        return len(self.feature_names) if self.config.observation == "invariant" else self.layout.size

    def observe(self, idx=None) -> np.ndarray:
        """``(B, n, obs_size)`` float32 observations (a buffer reused every call: copy to keep).

        With ``idx``, only those copies' rows are rewritten (the rest keep
        what the last call wrote); the whole buffer is returned either way.
        With ``observation="invariant"`` the features are computed from the
        float32 raw rows (see :meth:`ObservationLayout.invariant`).
        """
        raw = self._observe_raw(idx)
        if self.config.observation == "raw":
            return raw
        sel = slice(None) if idx is None else np.atleast_1d(idx)
        names = None if self.config.features is None else self.feature_names
        self._features[sel] = self.layout.invariant(raw[sel], features=names)
        return self._features

    def _observe_raw(self, idx=None) -> np.ndarray:
        s = self.layout.slices()
        sel = slice(None) if idx is None else np.atleast_1d(idx)
        offsets = self._measured_offsets[..., sel].transpose(3, 0, 1, 2)  # (b, n, D, d) views
        held = self._u[..., sel].transpose(2, 0, 1)
        if self.double:
            assert self._v is not None and self._velocity_offsets is not None
            vel = self._v[..., sel].transpose(2, 0, 1)
            voff = self._velocity_offsets[..., sel].transpose(3, 0, 1, 2)
        delay = self.config.actuation_delay
        if delay:  # the input the plant applies in the coming step: the delay line's next output
            applied = self._delay.peek()[..., sel].transpose(2, 0, 1)
        if self.config.local_frames:
            frames = self.frames[sel]
            offsets = np.einsum("bnij,bnkj->bnki", frames, offsets)
            held = np.einsum("bnij,bnj->bni", frames, held)
            if self.double:
                vel = np.einsum("bnij,bnj->bni", frames, vel)
                voff = np.einsum("bnij,bnkj->bnki", frames, voff)
            if delay:
                applied = np.einsum("bnij,bnj->bni", frames, applied)
        obs = self._obs[sel]
        # Straight from the (n, ..., B) caches into the (B, n, ...) buffer:
        # one strided cast-copy per part, no intermediate arrays. (Positions running off before the
        # divergence bound stops the episode can exceed float32: clamped below, without a warning.)
        with np.errstate(over="ignore", invalid="ignore"):
            errors = self._measured_slot_errors[..., sel].transpose(2, 0, 1)
            np.copyto(obs[..., s["errors"]], errors, casting="same_kind")
            np.copyto(obs[..., s["offsets"]].reshape(offsets.shape), offsets, casting="same_kind")
            np.copyto(obs[..., s["held_input"]], held, casting="same_kind")
            if self.double:
                np.copyto(obs[..., s["velocity"]], vel, casting="same_kind")
                np.copyto(obs[..., s["velocity_offsets"]].reshape(voff.shape), voff, casting="same_kind")
            if delay:
                np.copyto(obs[..., s["applied_input"]], applied, casting="same_kind")
        if delay:
            pending = self.last_command_step[sel] + delay - self.steps[sel][:, None]
            obs[..., s["in_flight"]] = np.maximum(pending, 0)[..., None]
        if self.config.event_dropout:
            obs[..., s["trigger_ok"]] = self.last_ok[sel][..., None]
        if self.config.shield_margin:
            obs[..., s["forced"]] = self.last_forced[sel][..., None]
        dt = self.config.dt
        steps = self.steps[sel]
        obs[..., s["time_since_event"]] = ((steps[:, None] - self.last_event_step[sel]) * dt)[..., None]
        obs[..., s["time"]] = (steps * dt)[:, None, None]
        if not np.all(np.isfinite(obs)):
            np.nan_to_num(obs, copy=False, nan=0.0, posinf=np.finfo(np.float32).max, neginf=np.finfo(np.float32).min)
        if idx is not None:
            self._obs[sel] = obs  # fancy selection gave a copy: write it back
        return self._obs

    @property
    def state_size(self) -> int:
        return (3 if self.double else 2) * self.n * self.dim + 1

    def state(self) -> np.ndarray:
        """``(B, 2 n d + 1)`` float64 global state: positions, held inputs (world frame), time; with
        ``dynamics="double"`` ``(B, 3 n d + 1)``, the velocities before the time.

        float64 (unlike the observations) so that a centralized rule can
        evaluate ``e`` from positions near convergence without roundoff noise.
        """
        B = self.num_envs
        parts = [self.positions.reshape(B, -1), self.held.reshape(B, -1)]
        if self.double:
            assert self.velocities is not None
            parts.append(self.velocities.reshape(B, -1))
        out = np.concatenate([*parts, (self.steps * self.config.dt)[:, None]], axis=1)
        return np.nan_to_num(out, nan=0.0, posinf=np.finfo(np.float64).max, neginf=np.finfo(np.float64).min)

    # --------------------------------------------------------------- metrics
    def agent_info(self, b: int) -> list[dict]:
        """Running per-agent infos of copy ``b``."""
        norm = self._error_norm(b)
        worst = float(self.worst[b])
        converged = worst <= self.config.convergence_tol
        t = float(self.steps[b] * self.config.dt)
        out = [
            {"events": ev, "error_norm": norm, "max_normalized_error": worst, "converged": converged, "time": t}
            for ev in self.events[b].tolist()
        ]
        if self.config.shield_margin:  # (whether the shield forced this agent's trigger at the last step)
            for info, forced in zip(out, self.last_forced[b].tolist()):
                info["forced"] = forced
        return out

    def _error_norm(self, b: int) -> float:
        """``||e||`` of copy b, summed over a contiguous copy (the same for any B)."""
        e = np.ascontiguousarray(self._e[:, b])
        return math.sqrt(float((e * e).sum()))

    def error_norms(self) -> np.ndarray:
        """``(B,)`` ``||e||`` of every copy, summed row by row as :meth:`_error_norm` does."""
        e = np.ascontiguousarray(self.errors)
        return np.sqrt((e * e).sum(axis=-1))

    def metrics(self, b: int) -> dict:
        """docs/model.md's metrics for copy ``b``'s episode so far (sampled times: multiples of dt)."""
        dt = self.config.dt
        gaps = self.min_gap_steps[b]
        has_gap = gaps < np.iinfo(np.int64).max
        conv = int(self.convergence_step[b])
        return {
            "events_per_agent": self.events[b].tolist(),
            "events_to_convergence": self.events_to_convergence[b].tolist() if conv >= 0 else None,
            "convergence_time": conv * dt if conv >= 0 else None,
            "min_inter_event_time": float(gaps[has_gap].min() * dt) if has_gap.any() else None,
            "final_error_norm": self._error_norm(b),
            "centroid_drift": math.sqrt(
                float(np.square(np.ascontiguousarray(self._p[:, :, b]).mean(axis=0) - self.initial_centroid[b]).sum())
            ),
            "control_effort": float(self.control_effort[b]),
            "time": float(self.steps[b] * dt),
            "steps": int(self.steps[b]),
            "converged_at_end": bool(self.worst[b] <= self.config.convergence_tol),
            "diverged": bool(not np.isfinite(self.worst[b]) or self.worst[b] > self.config.divergence_bound),
            **({"dropped_events": self.dropped[b].tolist()} if self.config.event_dropout else {}),
            **({"forced_events": self.forced[b].tolist()} if self.config.shield_margin else {}),
        }
