"""The direct STR as numeric kernels: continuous right-hand side and fixed-step step.

Everything here is pure (no I/O, clock or logging) and loop-safe: the numba
functions allocate nothing, and :class:`DirectSTR` keeps its state in arrays
allocated once by :meth:`DirectSTR.configure`.

Sampled-data convention (DESIGN.md): at sample k the kernel reads x_k and r_k,
forms e_k = x_k - xm_k, s_k = e_k' P B, phi_k = [x1_k, x2_k, r_k] and returns
u_k = th_k' phi_k with the gains *before* the update; then
th_k+1 = th_k - h sgn(b) s_k Gamma phi_k (optionally divided by 1 + phi'phi)
and xm_k+1 = Ad xm_k + Bd r_k (exact ZOH of the reference model).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from controller.design import STRDesign
from controller.zoh import zoh

__all__ = [
    "NCOEF",
    "NSTATE",
    "DirectSTR",
    "build_coefficients",
    "kernel_step",
    "kernel_hold",
    "controller_rhs",
]

#: Length of the coefficient vector (layout in :func:`build_coefficients`).
NCOEF = 20
#: Length of the kernel state vector: xm1, xm2, th1, th2, thr.
NSTATE = 5


def build_coefficients(design: STRDesign, h: float) -> np.ndarray:
    """Pack a design and a sample period into the kernel's coefficient vector.

    Layout: ``[0:4]`` Ad (row-major), ``[4:6]`` Bd, ``[6:8]`` PB, ``[8:17]``
    Gamma (row-major), ``[17]`` h (s), ``[18]`` sgn(b), ``[19]`` normalise flag.
    For the continuous right-hand side, Ad and Bd entries hold Am and Bm.

    Parameters
    ----------
    design : STRDesign
        The regulator design.
    h : float
        Sample period (s); ``h = 0`` packs the continuous matrices instead.
    """
    c = np.zeros(NCOEF)
    if h > 0.0:
        Ad, Bd = zoh(design.Am, design.Bm, h)
    else:
        Ad, Bd = design.Am, design.Bm
    c[0:4] = Ad.ravel()
    c[4:6] = Bd
    c[6:8] = design.PB
    c[8:17] = design.Gamma.ravel()
    c[17] = h
    c[18] = float(design.sgn_b)
    c[19] = 1.0 if design.normalise else 0.0
    return c


@njit(cache=True, nogil=True)
def kernel_step(c: np.ndarray, st: np.ndarray, x1: float, x2: float, r: float) -> float:
    """One fixed-step control update (loop-safe, no allocation).

    Parameters
    ----------
    c : (NCOEF,) ndarray
        Coefficients from :func:`build_coefficients` with ``h > 0``.
    st : (NSTATE,) ndarray
        State [xm1, xm2, th1, th2, thr] at sample k, advanced in place to k+1.
    x1, x2 : float
        Measured plant state at sample k.
    r : float
        Command at sample k.

    Returns
    -------
    float
        u_k = th_k' phi_k.
    """
    xm1 = st[0]
    xm2 = st[1]
    th1 = st[2]
    th2 = st[3]
    thr = st[4]
    e1 = x1 - xm1
    e2 = x2 - xm2
    s = e1 * c[6] + e2 * c[7]
    u = th1 * x1 + th2 * x2 + thr * r
    g = c[17] * c[18] * s
    if c[19] != 0.0:
        g = g / (1.0 + x1 * x1 + x2 * x2 + r * r)
    st[2] = th1 - g * (c[8] * x1 + c[9] * x2 + c[10] * r)
    st[3] = th2 - g * (c[11] * x1 + c[12] * x2 + c[13] * r)
    st[4] = thr - g * (c[14] * x1 + c[15] * x2 + c[16] * r)
    st[0] = c[0] * xm1 + c[1] * xm2 + c[4] * r
    st[1] = c[2] * xm1 + c[3] * xm2 + c[5] * r
    return u


@njit(cache=True, nogil=True)
def kernel_hold(c: np.ndarray, st: np.ndarray, r: float) -> None:
    """Sample k without a measurement (it was lost): no control update (loop-safe).

    The reference model advances (the controller knows r_k), the gains stay, and no
    actuation is sent for k (DESIGN, "Network, sensor and plant effects"). The xm update
    is :func:`kernel_step`'s, term for term.
    """
    xm1 = st[0]
    xm2 = st[1]
    st[0] = c[0] * xm1 + c[1] * xm2 + c[4] * r
    st[1] = c[2] * xm1 + c[3] * xm2 + c[5] * r


@njit(cache=True, nogil=True)
def controller_rhs(
    c: np.ndarray, z: np.ndarray, x1: float, x2: float, r: float, dz: np.ndarray
) -> float:
    """Continuous-time controller part of the closed loop (seed section 5).

    Parameters
    ----------
    c : (NCOEF,) ndarray
        Coefficients from :func:`build_coefficients` with ``h = 0``.
    z : (NSTATE,) ndarray
        Controller state [xm1, xm2, th1, th2, thr].
    x1, x2, r : float
        Plant state and command at the evaluation time.
    dz : (NSTATE,) ndarray
        Output: d/dt of the controller state.

    Returns
    -------
    float
        The control u = th' phi.
    """
    xm1 = z[0]
    xm2 = z[1]
    e1 = x1 - xm1
    e2 = x2 - xm2
    s = e1 * c[6] + e2 * c[7]
    u = z[2] * x1 + z[3] * x2 + z[4] * r
    g = c[18] * s
    if c[19] != 0.0:
        g = g / (1.0 + x1 * x1 + x2 * x2 + r * r)
    dz[0] = c[0] * xm1 + c[1] * xm2 + c[4] * r
    dz[1] = c[2] * xm1 + c[3] * xm2 + c[5] * r
    dz[2] = -g * (c[8] * x1 + c[9] * x2 + c[10] * r)
    dz[3] = -g * (c[11] * x1 + c[12] * x2 + c[13] * r)
    dz[4] = -g * (c[14] * x1 + c[15] * x2 + c[16] * r)
    return u


class DirectSTR:
    """The fixed-step direct STR with preallocated state.

    configure (allocate, validate) -> :meth:`step` per sample (loop-safe) .

    Parameters
    ----------
    design : STRDesign
        Regulator design (reference model, Q, Gamma, sgn(b)).
    h : float
        Sample period (s), > 0.
    theta0 : sequence of 3 floats
        Initial gains.
    xm0 : sequence of 2 floats
        Initial reference model state.
    """

    __slots__ = ("design", "h", "coef", "state", "_theta0", "_xm0")

    def __init__(self, design: STRDesign, h: float, theta0=(0.0, 0.0, 0.0), xm0=(0.0, 0.0)) -> None:
        if not (h > 0.0 and np.isfinite(h)):
            raise ValueError(f"sample period h must be finite and > 0, got {h!r}")
        self.design = design
        self.h = float(h)
        self.coef = build_coefficients(design, self.h)
        self.state = np.zeros(NSTATE)
        self._theta0 = np.asarray(theta0, dtype=float).reshape(3)
        self._xm0 = np.asarray(xm0, dtype=float).reshape(2)
        self.reset()

    def reset(self) -> None:
        """Return to the initial model state and gains."""
        self.state[0:2] = self._xm0
        self.state[2:5] = self._theta0

    def step(self, x1: float, x2: float, r: float) -> float:
        """Apply sample k and return u_k (loop-safe)."""
        return kernel_step(self.coef, self.state, x1, x2, r)

    @property
    def theta(self) -> np.ndarray:
        """Current gains [th1, th2, thr] (a copy)."""
        return self.state[2:5].copy()

    @property
    def xm(self) -> np.ndarray:
        """Current reference model state (a copy)."""
        return self.state[0:2].copy()
