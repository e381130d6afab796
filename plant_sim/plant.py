"""The canonical second-order plant (seed section 2). Pure: no I/O, clock or logging.

    x1' = x2,   x2' = -a0 x1 - a1 x2 + b u,   b != 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.jit import loop_safe

__all__ = ["PlantError", "Plant", "plant_rhs"]


class PlantError(ValueError):
    """Invalid plant parameters (the message names the parameter)."""


@dataclass(frozen=True)
class Plant:
    """Plant coefficients.

    Parameters
    ----------
    a0 : float
        Stiffness-like coefficient (1/s^2); any finite value.
    a1 : float
        Damping-like coefficient (1/s); any finite value.
    b : float
        Input gain (state units per input unit per s^2), nonzero.
    """

    a0: float
    a1: float
    b: float

    def __post_init__(self) -> None:
        for name in ("a0", "a1", "b"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PlantError(f"plant.{name} must be a finite number, got {v!r}")
        if self.b == 0.0:
            raise PlantError("plant.b must be nonzero (b = 0 makes the plant uncontrollable)")

    @property
    def A(self) -> np.ndarray:
        """State matrix Ap."""
        return np.array([[0.0, 1.0], [-self.a0, -self.a1]])

    @property
    def B(self) -> np.ndarray:
        """Input matrix B b."""
        return np.array([0.0, self.b])

    @property
    def sgn_b(self) -> int:
        """sgn(b), the only plant fact the controller may be given."""
        return 1 if self.b > 0 else -1


@loop_safe
def plant_rhs(a0: float, a1: float, b: float, x1: float, x2: float, u: float, dx: np.ndarray) -> None:
    """Continuous right-hand side; writes (x1', x2') into ``dx`` (loop-safe)."""
    dx[0] = x2
    dx[1] = -a0 * x1 - a1 * x2 + b * u
