"""Bounded command generators r(t).

A command is a small typed spec (:class:`Command`) that compiles to a kind code
and a flat parameter vector evaluated by :func:`command_value`, a numba
function. Every part of dstr (continuous integration, the sampled kernel, the
controller process, replay) evaluates r through this one function, so r_k is
bit-identical everywhere. Pure: no I/O, clock or logging.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.jit import loop_safe

__all__ = [
    "Command",
    "SEED_MULTISINE",
    "KIND_SINES",
    "KIND_STEP",
    "KIND_SQUARE",
    "command_value",
]

KIND_SINES = 0
KIND_STEP = 1
KIND_SQUARE = 2

#: The seed lesson's multisine: r(t) = 0.8 sin 0.5t + 0.5 sin 1.3t + 0.3 sin 2.1t.
SEED_MULTISINE = ((0.8, 0.5, 0.0), (0.5, 1.3, 0.0), (0.3, 2.1, 0.0))

_KINDS = ("multisine", "sines", "step", "square")


@dataclass(frozen=True)
class Command:
    """A bounded reference command.

    Parameters
    ----------
    kind : {"multisine", "sines", "step", "square"}
        ``multisine`` is the seed's command; ``sines`` is a sum of
        ``amplitude * sin(omega t + phase)`` terms from ``sines``; ``step``
        jumps from ``offset`` to ``offset + amplitude`` at ``t0``; ``square``
        alternates ``offset +/- amplitude`` with ``period``.
    amplitude : float
        Step or square amplitude (command units).
    offset : float
        Constant added to every kind (command units).
    t0 : float
        Step time (s).
    period : float
        Square-wave period (s), > 0.
    sines : tuple of (amplitude, omega, phase)
        Terms for ``sines``: amplitude (units), omega (rad/s), phase (rad).
    """

    kind: str = "multisine"
    amplitude: float = 1.0
    offset: float = 0.0
    t0: float = 0.0
    period: float = 10.0
    sines: tuple[tuple[float, float, float], ...] = SEED_MULTISINE

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"command.kind must be one of {_KINDS}, got {self.kind!r}")
        for name in ("amplitude", "offset", "t0", "period"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"command.{name} must be finite, got {v!r}")
        if self.kind == "square" and not self.period > 0.0:
            raise ValueError(f"command.period must be > 0, got {self.period!r}")
        for term in self.sines:
            if len(term) != 3 or not all(math.isfinite(float(v)) for v in term):
                raise ValueError(f"command.sines terms must be finite [amplitude, omega, phase], got {term!r}")

    def compile(self) -> tuple[int, np.ndarray]:
        """Return ``(kind_code, params)`` for :func:`command_value`."""
        if self.kind in ("multisine", "sines"):
            terms = SEED_MULTISINE if self.kind == "multisine" else self.sines
            p = [self.offset, float(len(terms))]
            for a, w, ph in terms:
                p += [float(a), float(w), float(ph)]
            return KIND_SINES, np.array(p, dtype=np.float64)
        if self.kind == "step":
            return KIND_STEP, np.array([self.offset, self.amplitude, self.t0], dtype=np.float64)
        return KIND_SQUARE, np.array([self.offset, self.amplitude, self.period], dtype=np.float64)

    def bound(self) -> float:
        """An upper bound on ``|r(t)|`` over all t (command units)."""
        if self.kind in ("multisine", "sines"):
            terms = SEED_MULTISINE if self.kind == "multisine" else self.sines
            return abs(self.offset) + sum(abs(a) for a, _, _ in terms)
        return abs(self.offset) + abs(self.amplitude)

    def __call__(self, t: float) -> float:
        kind, params = self.compile()
        return float(command_value(kind, params, float(t)))


@loop_safe
def command_value(kind: int, params: np.ndarray, t: float) -> float:
    """Evaluate r(t) (loop-safe: no allocation).

    Parameters
    ----------
    kind : int
        Kind code from :meth:`Command.compile`.
    params : ndarray
        Parameter vector from :meth:`Command.compile`.
    t : float
        Time (s).
    """
    if kind == KIND_SINES:
        n = int(params[1])
        acc = 0.0
        for i in range(n):
            j = 2 + 3 * i
            acc += params[j] * math.sin(params[j + 1] * t + params[j + 2])
        return params[0] + acc
    if kind == KIND_STEP:
        if t >= params[2]:
            return params[0] + params[1]
        return params[0]
    # square: +amplitude on the first half period
    ph = t - params[2] * math.floor(t / params[2])
    if ph < 0.5 * params[2]:
        return params[0] + params[1]
    return params[0] - params[1]
