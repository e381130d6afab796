"""The plant integrated exactly between samples, with an exact input delay line.

Latency tau >= 0 is the total sensor-to-actuator delay: u_k acts on
[t_k + tau, t_k+1 + tau). Write tau = m h + delta with 0 <= delta < h; then on
[t_k, t_k+1) the plant sees u_{k-m-1} until t_k + delta and u_{k-m} after, so

    x_k+1 = Phi x_k + G_old u_{k-m-1} + G_new u_{k-m},   u_j = 0 for j < 0,

with Phi, G_old, G_new from matrix exponentials (one ZOH helper). Pure and
loop-safe: :func:`plant_step` allocates nothing.
"""

from __future__ import annotations

import math

import numpy as np

from controller.jit import loop_safe
from controller.zoh import zoh_delayed
from plant_sim.plant import Plant

__all__ = ["NPCOEF", "split_delay", "build_plant_coefficients", "plant_step", "applied_input", "ExactPlant"]

#: Plant coefficient vector: Phi (row-major, 4), G_old (2), G_new (2).
NPCOEF = 8


def split_delay(tau: float, h: float) -> tuple[int, float]:
    """Split ``tau`` into whole samples ``m`` and a remainder ``0 <= delta < h``.

    A remainder within 1e-9 h of a whole sample is snapped to it, so that
    ``tau = 2 h`` written in decimal gives ``m = 2, delta = 0`` and not
    ``m = 1, delta = h - eps``.
    """
    if not (math.isfinite(tau) and tau >= 0.0):
        raise ValueError(f"latency tau must be finite and >= 0, got {tau!r}")
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"sample period h must be finite and > 0, got {h!r}")
    q = tau / h
    m = int(math.floor(q + 1e-9))
    delta = tau - m * h
    if delta < 1e-9 * h:
        delta = 0.0
    return m, delta


def build_plant_coefficients(plant: Plant, h: float, tau: float) -> tuple[np.ndarray, int]:
    """Coefficients of one exact sample and the whole-sample delay ``m``."""
    m, delta = split_delay(tau, h)
    Phi, G_old, G_new = zoh_delayed(plant.A, plant.B, h, delta)
    pc = np.zeros(NPCOEF)
    pc[0:4] = Phi.ravel()
    pc[4:6] = G_old
    pc[6:8] = G_new
    return pc, m


@loop_safe
def plant_step(pc: np.ndarray, x: np.ndarray, line: np.ndarray, k: int, m: int, u_k: float) -> None:
    """Push u_k into the delay line and advance ``x`` from t_k to t_k+1 (loop-safe).

    Parameters
    ----------
    pc : (NPCOEF,) ndarray
        From :func:`build_plant_coefficients`.
    x : (2,) ndarray
        Plant state at t_k, overwritten with the state at t_k+1.
    line : (m + 2,) ndarray
        Delay line, zero-initialised; slot ``j % (m + 2)`` holds u_j.
    k : int
        Sample index (>= 0).
    m : int
        Whole-sample delay.
    u_k : float
        Actuation computed at sample k.
    """
    L = m + 2
    line[k % L] = u_k
    j_new = k - m
    u_new = line[j_new % L] if j_new >= 0 else 0.0
    u_old = line[(j_new - 1) % L] if j_new >= 1 else 0.0
    x1 = x[0]
    x2 = x[1]
    x[0] = pc[0] * x1 + pc[1] * x2 + pc[4] * u_old + pc[6] * u_new
    x[1] = pc[2] * x1 + pc[3] * x2 + pc[5] * u_old + pc[7] * u_new


@loop_safe
def applied_input(line: np.ndarray, k: int, m: int) -> float:
    """The input acting just before t_k (after sample k-1 was integrated)."""
    L = m + 2
    j = k - 1 - m
    return line[j % L] if j >= 0 else 0.0


class ExactPlant:
    """The exact sampled plant with its delay line (preallocated, loop-safe step).

    Parameters
    ----------
    plant : Plant
        Plant coefficients.
    h : float
        Sample period (s), > 0.
    tau : float
        Total sensor-to-actuator latency (s), >= 0.
    x0 : sequence of 2 floats
        Initial state.
    """

    __slots__ = ("plant", "h", "tau", "m", "pc", "x", "line", "k", "_x0")

    def __init__(self, plant: Plant, h: float, tau: float, x0=(0.0, 0.0)) -> None:
        self.plant = plant
        self.h = float(h)
        self.tau = float(tau)
        self.pc, self.m = build_plant_coefficients(plant, self.h, self.tau)
        self._x0 = np.asarray(x0, dtype=float).reshape(2)
        self.x = np.zeros(2)
        self.line = np.zeros(self.m + 2)
        self.k = 0
        self.reset()

    def reset(self) -> None:
        """Back to t = 0, x = x0, empty delay line."""
        self.x[:] = self._x0
        self.line[:] = 0.0
        self.k = 0

    def step(self, u_k: float) -> None:
        """Apply actuation k and advance to sample k+1."""
        plant_step(self.pc, self.x, self.line, self.k, self.m, u_k)
        self.k += 1

    def warm_up(self) -> None:
        """Run :func:`plant_step` and :func:`applied_input` once on copies (compiles them)."""
        x, line = self.x.copy(), self.line.copy()
        plant_step(self.pc, x, line, 0, self.m, 0.0)
        applied_input(line, 0, self.m)

    def applied(self) -> float:
        """Input acting just before the current sample."""
        return applied_input(self.line, self.k, self.m)

    def begin(self, k: int) -> bool:
        """Sample k's effects: this plant has none, so measurement k is never lost
        (:class:`plant_sim.augmented.EffectPlant` has the same interface)."""
        return False

    def measure(self, k: int) -> tuple[float, float]:
        """The measurement published at sample k: the state itself."""
        return float(self.x[0]), float(self.x[1])

    def counters(self) -> dict:
        """Effects counted: none."""
        return {}

    def finish(self, u_N: float) -> None:
        """Actuation N arrived: nothing to integrate (the run ends at t_N)."""
