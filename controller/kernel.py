"""The direct STR as numeric kernels: continuous right-hand side and fixed-step step.

Everything here is pure (no I/O, clock or logging) and loop-safe: the numba
functions allocate nothing, and :class:`DirectSTR` keeps its state in arrays
allocated once by :meth:`DirectSTR.configure`.

Sampled-data convention (DESIGN.md): at sample k the kernel reads x_k and r_k,
forms e_k = x_k - xm_k, s_k = e_k' P B, phi_k = [x1_k, x2_k, r_k] and returns
u_k = th_k' phi_k with the gains *before* the update; then th_k+1 is the forward-Euler step
of the configured law (:mod:`controller.laws`; plain: th_k+1 = th_k - h sgn(b) s_k Gamma phi_k)
and xm_k+1 = Ad xm_k + Bd r_k (exact ZOH of the reference model). One branch per law, in
the one kernel, so every runner (real time, lockstep, batch lanes, replay, continuous) runs
the same law.
"""

from __future__ import annotations

import math

import numpy as np

from controller.design import STRDesign
from controller.jit import loop_safe
from controller.laws import LAW_ID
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
NCOEF = 22
#: Length of the kernel state vector: xm1, xm2, th1, th2, thr.
NSTATE = 5

# the law ids the kernel branches on (controller.laws.LAW_ID), as numba-global constants
_PLAIN = float(LAW_ID["plain"])
_NORMALISED = float(LAW_ID["normalised"])
_SIGMA = float(LAW_ID["sigma"])
_SWITCHING_SIGMA = float(LAW_ID["switching_sigma"])
_E_MOD = float(LAW_ID["e_mod"])
_PROJECTION = float(LAW_ID["projection"])
_DEAD_ZONE = float(LAW_ID["dead_zone"])
_EPS = float(np.finfo(np.float64).eps)


def build_coefficients(design: STRDesign, h: float) -> np.ndarray:
    """Pack a design and a sample period into the kernel's coefficient vector.

    Layout: ``[0:4]`` Ad (row-major), ``[4:6]`` Bd, ``[6:8]`` PB, ``[8:17]``
    Gamma (row-major), ``[17]`` h (s), ``[18]`` sgn(b), ``[19:22]`` the law's id and two
    parameters (:meth:`controller.laws.AdaptiveLaw.coefficients`). For the continuous
    right-hand side, Ad and Bd entries hold Am and Bm.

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
    c[19:22] = design.law.coefficients()
    return c


@loop_safe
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
    law = c[19]
    if law != _PLAIN:
        if law == _NORMALISED:
            g = g / (1.0 + x1 * x1 + x2 * x2 + r * r)
        elif law == _DEAD_ZONE and _in_dead_zone(c, s, e1, e2):
            g = 0.0  # th_k+1 = th_k exactly
    n1 = th1 - g * (c[8] * x1 + c[9] * x2 + c[10] * r)
    n2 = th2 - g * (c[11] * x1 + c[12] * x2 + c[13] * r)
    n3 = thr - g * (c[14] * x1 + c[15] * x2 + c[16] * r)
    if law >= _SIGMA and law <= _E_MOD:
        lk = c[17] * _leak(c, law, s, th1, th2, thr)
        n1 -= lk * (c[8] * th1 + c[9] * th2 + c[10] * thr)
        n2 -= lk * (c[11] * th1 + c[12] * th2 + c[13] * thr)
        n3 -= lk * (c[14] * th1 + c[15] * th2 + c[16] * thr)
    elif law == _PROJECTION:
        nn = math.sqrt(n1 * n1 + n2 * n2 + n3 * n3)
        if nn > c[20]:
            # onto the ball, a few ulps inside it, so |th_k+1| <= th_max holds for any rounding
            # of the norm a reader computes
            f = c[20] / nn * (1.0 - 8.0 * _EPS)
            n1 *= f
            n2 *= f
            n3 *= f
    st[2] = n1
    st[3] = n2
    st[4] = n3
    st[0] = c[0] * xm1 + c[1] * xm2 + c[4] * r
    st[1] = c[2] * xm1 + c[3] * xm2 + c[5] * r
    return u


@loop_safe
def _in_dead_zone(c: np.ndarray, s: float, e1: float, e2: float) -> bool:
    """Inside the dead zone: |s| <= s0 (c[20] >= 0), or |e| <= e0 (c[21] >= 0)."""
    if c[20] >= 0.0:
        return abs(s) <= c[20]
    return e1 * e1 + e2 * e2 <= c[21] * c[21]


@loop_safe
def _leak(c: np.ndarray, law: float, s: float, th1: float, th2: float, thr: float) -> float:
    """The leakage rate (1/s) multiplying Gamma th: sigma, sigma_s(|th|) or mu |s|."""
    if law == _SIGMA:
        return c[20]
    if law == _SWITCHING_SIGMA:
        w = math.sqrt(th1 * th1 + th2 * th2 + thr * thr) / c[21] - 1.0
        return c[20] * min(max(w, 0.0), 1.0)
    return c[20] * abs(s)


@loop_safe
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


@loop_safe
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
    th1 = z[2]
    th2 = z[3]
    thr = z[4]
    u = th1 * x1 + th2 * x2 + thr * r
    g = c[18] * s
    law = c[19]
    if law == _NORMALISED:
        g = g / (1.0 + x1 * x1 + x2 * x2 + r * r)
    elif law == _DEAD_ZONE and _in_dead_zone(c, s, e1, e2):
        g = 0.0
    dz[0] = c[0] * xm1 + c[1] * xm2 + c[4] * r
    dz[1] = c[2] * xm1 + c[3] * xm2 + c[5] * r
    d1 = -g * (c[8] * x1 + c[9] * x2 + c[10] * r)
    d2 = -g * (c[11] * x1 + c[12] * x2 + c[13] * r)
    d3 = -g * (c[14] * x1 + c[15] * x2 + c[16] * r)
    # Gamma th (the leakage direction; projection's normal in the Gamma metric)
    gt1 = c[8] * th1 + c[9] * th2 + c[10] * thr
    gt2 = c[11] * th1 + c[12] * th2 + c[13] * thr
    gt3 = c[14] * th1 + c[15] * th2 + c[16] * thr
    if law >= _SIGMA and law <= _E_MOD:
        lk = _leak(c, law, s, th1, th2, thr)
        d1 -= lk * gt1
        d2 -= lk * gt2
        d3 -= lk * gt3
    elif law == _PROJECTION:
        out = th1 * d1 + th2 * d2 + thr * d3
        if out > 0.0 and th1 * th1 + th2 * th2 + thr * thr >= c[20] * c[20]:
            # on the boundary and moving out: remove the outward part, d - Gamma th (th'd) / (th' Gamma th)
            f = out / (th1 * gt1 + th2 * gt2 + thr * gt3)
            d1 -= f * gt1
            d2 -= f * gt2
            d3 -= f * gt3
    dz[2] = d1
    dz[3] = d2
    dz[4] = d3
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
