"""Exact zero-order-hold discretisation: the one ZOH helper of the project.

Both the controller's reference model and the plant simulator discretise with
this module, so that every part of dstr agrees on what "exact" means.
Pure: no I/O, clock or logging.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import expm

__all__ = ["zoh", "zoh_delayed", "zoh_advance", "expm_small"]

#: Taylor terms of :func:`expm_small` after scaling to a 1-norm <= 1/2: the remainder is below
#: 0.5**19 / 19! ~ 2e-23, far under one ulp.
_TAYLOR_TERMS = 18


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


@njit(cache=True)
def _matmul(P, Q, out):
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += P[i, k] * Q[k, j]
            out[i, j] = acc


@njit(cache=True)
def expm_small(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small square matrix by scaling and squaring with a Taylor
    polynomial, compiled (numba): for the per-event steps of the real-time plant, where SciPy's
    ``expm`` costs ~100 µs of interpreter time per call. Agrees with :func:`scipy.linalg.expm`
    to a few ulps on the plants of dstr (``tests/test_zoh.py``).

    Parameters
    ----------
    M : (n, n) ndarray of float64

    Returns
    -------
    (n, n) ndarray
        ``expm(M)``.
    """
    n = M.shape[0]
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(M[i, j])
        norm = max(norm, col)
    s = 0
    if norm > 0.5:
        s = int(math.ceil(math.log2(norm / 0.5)))
    scale = 0.5 ** s
    X = M * scale
    E = np.eye(n)
    term = np.eye(n)
    tmp = np.empty((n, n))
    for k in range(1, _TAYLOR_TERMS + 1):
        _matmul(term, X, tmp)
        for i in range(n):
            for j in range(n):
                term[i, j] = tmp[i, j] / k
                E[i, j] += term[i, j]
    for _ in range(s):
        _matmul(E, E, tmp)
        # element by element: a slice assignment from an array compiles numba's shape-mismatch
        # message (its string formatting), which made this function ~10 s slower to compile
        for i in range(n):
            for j in range(n):
                E[i, j] = tmp[i, j]
    return E


@njit(cache=True)
def zoh_advance(A: np.ndarray, B: np.ndarray, x: np.ndarray, u: float, dt: float) -> np.ndarray:
    """``x(dt)`` of ``xdot = A x + B u`` from ``x(0) = x`` with ``u`` held, exactly (the
    augmented exponential of :func:`zoh`, by :func:`expm_small`); ``dt`` [s] >= 0, ``B`` (n,)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    for i in range(n):
        for j in range(n):
            M[i, j] = A[i, j] * dt
        M[i, n] = B[i] * dt
    E = expm_small(M)
    out = np.empty(n)
    for i in range(n):
        acc = E[i, n] * u
        for j in range(n):
            acc += E[i, j] * x[j]
        out[i] = acc
    return out
