"""Sensing and actuation effects of the sampled environment, one function per concern.

The paper assumes perfect sensing, instant actuation and unbounded inputs.
These are what a robot has instead; each is off by default (the paper's
setting), and each is a batched numpy function the engine composes between
the controller (the held input ``u_i`` an agent commands at its events) and
the plant (the input that moves it):

- :func:`sensing_noise`: Gaussian noise on every relative position an agent
  measures, fresh each step (std in length units);
- :func:`trigger_outcomes`: event dropout, a trigger fails with a probability
  and the commanded input stays as it was;
- :func:`saturate`: each agent's applied input norm is clipped to a bound;
- :class:`DelayLine`: the applied input is the one commanded ``k`` steps ago.

Randomness comes from one ``numpy.random.Generator`` per batch copy, drawn in
copy order, so copy ``b`` of a batch is exactly a single environment seeded
like it. Shapes use the engine's batch-last layout: ``(..., B)`` with the
batch axis last.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sensing_noise", "trigger_outcomes", "saturate", "DelayLine", "MAX_DELAY_BYTES"]

#: Largest delay line (bytes): ``actuation_delay * n * d * copies`` float64 inputs wait in it.
MAX_DELAY_BYTES = 2**31


def sensing_noise(rngs, shape: tuple[int, ...], std: float, mask: np.ndarray) -> np.ndarray:
    """Measurement noise ``(*shape, B)`` for ``B = len(rngs)`` copies: N(0, std^2) per component.

    ``shape`` is one copy's ``(n, D, d)``: agent i's error on its measurement
    of neighbour slot j (``p_j - p_i`` as i senses it; i's and j's
    measurements of their common edge are independent). ``mask`` ``(n, D)``
    zeroes the padding slots (nothing is measured there). Each copy draws
    ``prod(shape)`` normals from its own generator, in order.
    """
    out = np.empty((*shape, len(rngs)))
    for b, rng in enumerate(rngs):
        out[..., b] = rng.standard_normal(shape)
    out *= std
    out *= np.asarray(mask, dtype=np.float64).reshape(mask.shape + (1,) * (len(shape) - mask.ndim + 1))
    return out


def trigger_outcomes(rngs, fire: np.ndarray, dropout: float) -> np.ndarray:
    """Which of the triggers ``fire`` ``(B, n)`` go through: ``(B, n)`` bool.

    Each trigger fails independently with probability ``dropout``. Every
    copy draws ``n`` uniforms from its own generator at every step (whether
    or not its agents fire), so its random stream does not depend on what
    the policy did before.
    """
    ok = np.empty(fire.shape, dtype=bool)
    for b, rng in enumerate(rngs):
        ok[b] = rng.random(fire.shape[1]) >= dropout
    return fire & ok


def saturate(u: np.ndarray, bound: float | None, axis: int = -1) -> np.ndarray:
    """``u`` with each vector's norm along ``axis`` clipped to ``bound`` (direction kept); ``u`` itself if None.

    ``u * min(1, bound / |u|)``: unchanged inside the bound, bit for bit.
    """
    if bound is None:
        return u
    norm = np.sqrt(np.sum(u * u, axis=axis, keepdims=True))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # (bound / a tiny norm: not selected)
        scale = np.where(norm > bound, bound / norm, 1.0)
    return u * scale


class DelayLine:
    """A fixed delay of ``steps`` samples on an array of a given shape (a ring buffer).

    ``push(x)`` stores this step's value and returns the one pushed
    ``steps`` calls earlier (zeros until then): the plant's input under an
    actuation delay of ``steps * dt``. ``steps = 0`` returns ``x`` itself.
    ``reset(index)`` clears the copies ``index`` along the last (batch) axis.
    """

    def __init__(self, steps: int, shape: tuple[int, ...]):
        self.steps = int(steps)
        size = self.steps * int(np.prod(shape)) * 8
        if size > MAX_DELAY_BYTES:
            raise ValueError(
                f"an actuation delay of {self.steps} steps on inputs of shape {shape} needs "
                f"{size / 2**30:.1f} GiB (at most {MAX_DELAY_BYTES / 2**30:g} GiB): shorten the delay or "
                "use fewer copies"
            )
        self._buf = np.zeros((self.steps, *shape)) if self.steps else None  # (steps, *shape); None: no delay
        self._head = 0

    def push(self, x: np.ndarray) -> np.ndarray:
        if self._buf is None:
            return x
        out = self._buf[self._head].copy()
        self._buf[self._head] = x
        self._head = (self._head + 1) % self.steps
        return out

    def peek(self) -> np.ndarray:
        """The value the next ``push`` returns (a read-only view of the line's shape): what the plant applies in
        the coming step. A line of 0 steps refuses (its next output is its next input, not known yet)."""
        if self._buf is None:
            raise ValueError("a delay line of 0 steps holds nothing: its next output is the next input")
        out = self._buf[self._head]
        out = out.view()
        out.flags.writeable = False
        return out

    def reset(self, index) -> None:
        if self._buf is not None:
            self._buf[..., index] = 0.0

    def copy_from(self, other: DelayLine, src: int, index) -> None:
        """Copy the inputs waiting for copy ``src`` (along the last, batch axis) of ``other`` (this line, or
        another of the same delay and shape) into the copies ``index`` of this line, in the order they will
        come out (the two lines' heads may differ: they were pushed a different number of times)."""
        if self._buf is None:
            return
        if other._buf is None or other._buf.shape[:-1] != self._buf.shape[:-1]:
            raise ValueError("copy_from needs a delay line of the same delay and per-copy shape")
        for k in range(self.steps):  # (the k-th next push returns slot head + k)
            here, there = (self._head + k) % self.steps, (other._head + k) % self.steps
            self._buf[here][..., index] = other._buf[there][..., src : src + 1]
