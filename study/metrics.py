"""Validation-only analysis: ideal gains theta*, the Lyapunov function V, and the metrics.

This module knows both sides of the loop (the plant's a0, a1, b and the
regulator's design). The controller never sees anything defined here. It is
the project's one metrics module: the sampled runners, the continuous
integrator, the bus runs and the log reports all compute their figures with
these functions.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from controller.jit import loop_safe

__all__ = [
    "theta_star",
    "lyapunov_series",
    "lyapunov_value",
    "tail_start",
    "Metrics",
    "ACC_SIZE",
    "acc_init",
    "acc_sample",
    "acc_finish",
    "metrics_from_trajectory",
    "closed_loop_metrics",
]


def theta_star(a0: float, a1: float, b: float, wn: float, zeta: float) -> np.ndarray:
    """Ideal gains from the matching conditions (seed section 2).

    theta1* = (a0 - wn^2)/b, theta2* = (a1 - 2 zeta wn)/b, theta_r* = wn^2/b.
    """
    return np.array([(a0 - wn * wn) / b, (a1 - 2.0 * zeta * wn) / b, wn * wn / b])


def tail_start(n_samples: int) -> int:
    """First sample index of the final quarter, ``int(0.75 n)`` (the seed's definition)."""
    return int(0.75 * n_samples)


@loop_safe
def lyapunov_value(
    P: np.ndarray, Ginv: np.ndarray, absb: float, ts: np.ndarray,
    e1: float, e2: float, th1: float, th2: float, thr: float,
) -> float:
    """V = e'P e + |b| th~' Gamma^-1 th~ at one instant (loop-safe)."""
    d1 = th1 - ts[0]
    d2 = th2 - ts[1]
    d3 = thr - ts[2]
    ve = P[0, 0] * e1 * e1 + 2.0 * P[0, 1] * e1 * e2 + P[1, 1] * e2 * e2
    vt = (
        Ginv[0, 0] * d1 * d1 + Ginv[1, 1] * d2 * d2 + Ginv[2, 2] * d3 * d3
        + 2.0 * (Ginv[0, 1] * d1 * d2 + Ginv[0, 2] * d1 * d3 + Ginv[1, 2] * d2 * d3)
    )
    return ve + absb * vt


@loop_safe
def _v_series(e, theta, ts, P, Ginv, absb, out):
    for k in range(e.shape[0]):
        out[k] = lyapunov_value(P, Ginv, absb, ts, e[k, 0], e[k, 1], theta[k, 0], theta[k, 1], theta[k, 2])


def lyapunov_series(e: np.ndarray, theta: np.ndarray, ts: np.ndarray, P: np.ndarray, Ginv: np.ndarray, absb: float) -> np.ndarray:
    """V at every sample, with the same arithmetic as the runners' per-sample V.

    Parameters
    ----------
    e : (n, 2) ndarray
        Tracking error.
    theta : (n, 3) ndarray
        Gains.
    ts : (3,) ndarray
        Ideal gains theta*.
    P, Ginv : ndarray
        Lyapunov matrix and Gamma^-1.
    absb : float
        |b|.
    """
    out = np.empty(e.shape[0])
    _v_series(np.ascontiguousarray(e, dtype=float), np.ascontiguousarray(theta, dtype=float),
              np.asarray(ts, dtype=float), np.asarray(P, dtype=float), np.asarray(Ginv, dtype=float), float(absb), out)
    return out


# Accumulator slots, so that the numba runners and trajectory analysis share one definition.
_SUMSQ, _NTAIL, _MAXDV, _SUMPOS, _VPREV, _V0, _DEP = range(7)
ACC_SIZE = 7


@loop_safe
def acc_init(acc: np.ndarray) -> None:
    """Reset a metrics accumulator (length :data:`ACC_SIZE`)."""
    for i in range(ACC_SIZE):
        acc[i] = 0.0
    acc[_MAXDV] = -np.inf


@loop_safe
def acc_sample(acc: np.ndarray, k: int, k_tail: int, e1: float, V: float, dep: float) -> None:
    """Fold sample k into the accumulator (loop-safe).

    Parameters
    ----------
    k, k_tail : int
        Sample index and first index of the tail window.
    e1 : float
        Position tracking error at k.
    V : float
        Lyapunov function at k.
    dep : float
        Departure from a reference trajectory at k (0 if none).
    """
    if k >= k_tail:
        acc[_SUMSQ] += e1 * e1
        acc[_NTAIL] += 1.0
    if k > 0:
        d = V - acc[_VPREV]
        if d > acc[_MAXDV]:
            acc[_MAXDV] = d
        if d > 0.0:
            acc[_SUMPOS] += d
    else:
        acc[_V0] = V
    acc[_VPREV] = V
    if dep > acc[_DEP]:
        acc[_DEP] = dep


@dataclass(frozen=True)
class Metrics:
    """The DESIGN's per-run figures.

    Attributes
    ----------
    tail_rms_e1 : float or None
        RMS of e1 over samples k >= int(0.75 (N+1)); None if diverged first.
    max_dV : float or None
        max_k (V_k+1 - V_k).
    sum_pos_dV : float or None
        Sum of the positive increments of V.
    theta_final : list of 3 floats
        Gains at the last sample reached.
    diverged : bool
        Non-finite, or |x| or |theta| past the configured bound.
    steps : int
        Samples processed (N + 1 for a complete run).
    V0, VT : float
        V at the first and last sample.
    sup_dep_e : float or None
        sup_k |e_k - e_ref(t_k)|_inf, when a reference trajectory was given.
    """

    tail_rms_e1: float | None
    max_dV: float | None
    sum_pos_dV: float | None
    theta_final: list
    diverged: bool
    steps: int
    V0: float | None = None
    VT: float | None = None
    sup_dep_e: float | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def _clean(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def acc_finish(acc: np.ndarray, theta_final, diverged: bool, steps: int, has_ref: bool = False) -> Metrics:
    """Turn an accumulator into :class:`Metrics`; a diverged run never yields NaN."""
    ntail = acc[_NTAIL]
    rms = math.sqrt(acc[_SUMSQ] / ntail) if (ntail > 0 and not diverged) else None
    th = [float(v) for v in theta_final]
    return Metrics(
        tail_rms_e1=_clean(rms) if rms is not None else None,
        max_dV=None if diverged or steps < 2 else _clean(acc[_MAXDV]),
        sum_pos_dV=None if diverged else _clean(acc[_SUMPOS]),
        theta_final=[v if math.isfinite(v) else None for v in th],
        diverged=bool(diverged),
        steps=int(steps),
        V0=_clean(acc[_V0]) if steps > 0 else None,
        VT=_clean(acc[_VPREV]) if (steps > 0 and not diverged) else None,
        sup_dep_e=(_clean(acc[_DEP]) if not diverged else None) if has_ref else None,
    )


@loop_safe
def _fold(acc, e, V, k_tail):
    acc_init(acc)
    for k in range(e.shape[0]):
        acc_sample(acc, k, k_tail, e[k, 0], V[k], 0.0)


def metrics_from_trajectory(e: np.ndarray, V: np.ndarray, theta: np.ndarray, *, x: np.ndarray | None = None,
                            x_bound: float = math.inf, theta_bound: float = math.inf) -> Metrics:
    """Metrics of a recorded trajectory (samples k = 0..N).

    Parameters
    ----------
    e : (n, 2) ndarray
        Tracking error at the samples.
    V : (n,) ndarray
        Lyapunov function at the samples.
    theta : (n, 3) ndarray
        Gains at the samples.
    x : (n, 2) ndarray, optional
        Plant state, for the divergence check.
    x_bound, theta_bound : float
        Divergence bounds.
    """
    n = e.shape[0]
    bad = ~np.isfinite(theta).all(axis=1) | (np.abs(theta) > theta_bound).any(axis=1)
    if x is not None:
        bad |= ~np.isfinite(x).all(axis=1) | (np.abs(x) > x_bound).any(axis=1)
    diverged = bool(bad.any())
    steps = int(np.argmax(bad)) if diverged else n
    acc = np.zeros(ACC_SIZE)
    _fold(acc, np.ascontiguousarray(e[:steps]), np.ascontiguousarray(V[:steps]), tail_start(n))
    last = theta[steps - 1] if steps > 0 else theta[0]
    return acc_finish(acc, last, diverged, steps)


def closed_loop_metrics(x: np.ndarray, xm: np.ndarray, theta: np.ndarray, ts: np.ndarray, P: np.ndarray,
                        Ginv: np.ndarray, absb: float, x_bound: float, theta_bound: float) -> tuple[Metrics, np.ndarray]:
    """Metrics and V of a recorded closed loop (bus runs, logs): the one path for both.

    Parameters
    ----------
    x, xm : (n, 2) ndarray
        Plant and reference model state at the samples.
    theta : (n, 3) ndarray
        Gains at the samples (before each update).
    ts, P, Ginv, absb
        theta*, the Lyapunov matrix, Gamma^-1 and |b|.
    x_bound, theta_bound : float
        Divergence bounds.
    """
    e = x - xm
    V = lyapunov_series(e, theta, ts, P, Ginv, absb)
    return metrics_from_trajectory(e, V, theta, x=x, x_bound=x_bound, theta_bound=theta_bound), V
