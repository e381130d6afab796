"""How many samples a run has and keeps: pure arithmetic on the config, importable without
SciPy or numba (the recorder reads it and loads neither).

The config is :class:`dstr.config.Config`, read by attribute.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from bus import layout as L

if TYPE_CHECKING:
    from dstr.config import Config

__all__ = ["n_samples", "until_stopped", "run_samples", "window_samples", "UNTIL_STOPPED_N"]

#: N of a run with ``simulation.duration = inf``: the wire's sequence numbers are 32-bit and the
#: END that closes a run carries N + 1, so a run until stopped ends by itself (``complete``) at
#: most here (49.7 days at h = 1 ms), if no one stops it before.
UNTIL_STOPPED_N = L.SEQ_MAX - 1


def n_samples(duration: float, h: float) -> int:
    """N = round(T / h): samples run k = 0..N (a finite ``duration``, s)."""
    if math.isinf(duration):
        raise ValueError("n_samples: an infinite duration has no N (see run_samples)")
    return int(round(duration / h))


def until_stopped(cfg: "Config") -> bool:
    """True for ``simulation.duration = inf``: the run goes on until it is stopped."""
    return math.isinf(cfg.simulation.duration)


def run_samples(cfg: "Config") -> int:
    """N of a `dstr run`: round(T / h), or :data:`UNTIL_STOPPED_N` for a run until stopped."""
    if until_stopped(cfg):
        return UNTIL_STOPPED_N
    return n_samples(cfg.simulation.duration, cfg.simulation.h)


def window_samples(cfg: "Config") -> int:
    """Rows each process keeps per per-sample array: N + 1 (every sample) for a finite run,
    ``run.window_samples`` (a ring of the last W samples) for a run until stopped."""
    if until_stopped(cfg):
        return int(cfg.run.window_samples)
    return n_samples(cfg.simulation.duration, cfg.simulation.h) + 1
