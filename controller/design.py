"""Design of the direct self-tuning regulator (seed sections 2, 4, 5, 8).

The regulator is designed from what the theorem lets it know: the reference
model (omega_n, zeta), the weights Q and Gamma, and sgn(b). It never sees a0,
a1 or |b|. Pure: no I/O, clock or logging.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_continuous_lyapunov

from controller.laws import AdaptiveLaw

__all__ = ["DesignError", "STRDesign", "reference_model", "B_INPUT"]

#: Input direction of the canonical second-order form, B = [0, 1]'.
B_INPUT = np.array([0.0, 1.0])


class DesignError(ValueError):
    """An invalid regulator design (the message names the offending quantity)."""


def reference_model(wn: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(Am, Bm)`` of the second-order reference model.

    Parameters
    ----------
    wn : float
        Natural frequency omega_n (rad/s).
    zeta : float
        Damping ratio (-).
    """
    Am = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
    Bm = np.array([0.0, wn * wn])
    return Am, Bm


def _check_spd(name: str, M: np.ndarray, n: int) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.shape != (n, n):
        raise DesignError(f"{name} must be {n}x{n}, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise DesignError(f"{name} must be finite, got {M.tolist()}")
    if not np.allclose(M, M.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise DesignError(f"{name} must be symmetric, got {M.tolist()}")
    lam = np.linalg.eigvalsh(M)
    if lam.min() <= 0.0:
        raise DesignError(
            f"{name} must be positive definite, its smallest eigenvalue is {lam.min():.6g}"
        )
    return M


@dataclass(frozen=True)
class STRDesign:
    """The direct STR's design quantities.

    Parameters
    ----------
    wn, zeta : float
        Reference model natural frequency (rad/s) and damping ratio (-).
    Q : (2, 2) array_like
        Symmetric positive-definite weight of the Lyapunov equation.
    Gamma : (3, 3) array_like
        Symmetric positive-definite adaptation gain.
    sgn_b : int
        Sign of the plant's input gain, +1 or -1 (the only plant knowledge).
    law : AdaptiveLaw
        The gain update (:mod:`controller.laws`); the seed's law by default.

    Attributes
    ----------
    Am, Bm : ndarray
        Reference model.
    P : ndarray
        Solution of ``Am' P + P Am = -Q`` (SciPy), symmetric positive definite.
    PB : ndarray
        ``P @ B`` with ``B = [0, 1]'``; the adaptation signal is ``e' P B``.
    """

    wn: float
    zeta: float
    Q: np.ndarray
    Gamma: np.ndarray
    sgn_b: int
    law: AdaptiveLaw = AdaptiveLaw()
    Am: np.ndarray = field(init=False, repr=False)
    Bm: np.ndarray = field(init=False, repr=False)
    P: np.ndarray = field(init=False, repr=False)
    PB: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("wn", "zeta"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise DesignError(f"reference model {name} must be finite, got {v!r}")
        if self.sgn_b not in (1, -1):
            raise DesignError(
                f"sgn(b) must be +1 or -1 (b = 0 makes the plant uncontrollable), got {self.sgn_b!r}"
            )
        Am, Bm = reference_model(self.wn, self.zeta)
        eig = np.linalg.eigvals(Am)
        if not np.all(eig.real < 0.0):
            raise DesignError(
                "reference model is not Hurwitz (needs wn > 0 and zeta > 0): "
                f"wn={self.wn!r}, zeta={self.zeta!r}, eigenvalues {np.round(eig, 6).tolist()}"
            )
        Q = _check_spd("Q", self.Q, 2)
        G = _check_spd("Gamma", self.Gamma, 3)
        P = solve_continuous_lyapunov(Am.T, -Q)
        P = 0.5 * (P + P.T)
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "Gamma", G)
        object.__setattr__(self, "Am", Am)
        object.__setattr__(self, "Bm", Bm)
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "PB", P @ B_INPUT)

    @property
    def normalise(self) -> bool:
        """Whether the update is divided by ``1 + phi'phi`` (law ``normalised``)."""
        return self.law.name == "normalised"

    def lyapunov_residual(self) -> float:
        """Max-abs residual of ``Am' P + P Am + Q`` (should be ~1e-15)."""
        R = self.Am.T @ self.P + self.P @ self.Am + self.Q
        return float(np.abs(R).max())
