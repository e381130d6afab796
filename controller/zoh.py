"""Exact zero-order-hold discretisation: the one ZOH helper of the project.

Both the controller's reference model and the plant simulator discretise with
this module, so that every part of dstr agrees on what "exact" means.
Pure: no I/O, clock or logging.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["zoh", "zoh_delayed"]


def zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Discretise ``xdot = A x + B u`` with ``u`` held constant over ``h``.

    Parameters
    ----------
    A : (n, n) array_like
        Continuous state matrix (1/s).
    B : (n,) or (n, m) array_like
        Continuous input matrix.
    h : float
        Hold interval (s), ``h >= 0``.

    Returns
    -------
    Ad : (n, n) ndarray
        ``expm(A h)``.
    Bd : ndarray, shape of ``B``
        ``int_0^h expm(A s) ds @ B``, from the augmented matrix exponential
        (Van Loan), which is exact also for singular ``A``.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if h < 0.0 or not np.isfinite(h):
        raise ValueError(f"ZOH interval must be finite and >= 0, got {h!r}")
    vec = B.ndim == 1
    B2 = B.reshape(A.shape[0], -1)
    n, m = B2.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * h
    M[:n, n:] = B2 * h
    E = expm(M)
    Ad = E[:n, :n].copy()
    Bd = E[:n, n:].copy()
    return Ad, (Bd[:, 0].copy() if vec else Bd)


def zoh_delayed(
    A: np.ndarray, B: np.ndarray, h: float, delta: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample of ``xdot = A x + B u`` whose input switches at ``delta``.

    Over ``[0, h)`` the input is ``u_old`` on ``[0, delta)`` and ``u_new`` on
    ``[delta, h)``, so ``x(h) = Phi x(0) + G_old u_old + G_new u_new`` exactly.

    Parameters
    ----------
    A, B : array_like
        Continuous system (as in :func:`zoh`).
    h : float
        Sample period (s), ``h > 0``.
    delta : float
        Switch time inside the interval (s), ``0 <= delta < h``.

    Returns
    -------
    Phi, G_old, G_new : ndarray
        ``expm(A h)``, ``expm(A (h - delta)) Bd(delta)`` and ``Bd(h - delta)``.
    """
    if not 0.0 <= delta < h:
        raise ValueError(f"switch time must satisfy 0 <= delta < h, got delta={delta!r}, h={h!r}")
    Phi, _ = zoh(A, B, h)
    A_rest, G_new = zoh(A, B, h - delta)
    _, B_first = zoh(A, B, delta)
    G_old = A_rest @ B_first
    return Phi, G_old, G_new
