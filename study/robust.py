"""The robust laws' Lyapunov bounds, as numbers for a given system (docs/robust_laws.md).

Continuous time, V = e'Pe + |b| th~' Gamma^-1 th~, an input disturbance |d(t)| <= d_bar
(x2' = ... + b (u + d)). Each law's V-derivative is <= 0 outside a compact set S; on S,
V <= V_bar; hence V(t) <= max(V(0), V_bar) for all t, and the gain error obeys
|b| th~' Gamma^-1 th~ <= V, so |th| <= |theta*| + sqrt(lambda_max(Gamma) max(V(0), V_bar) / |b|).
The plain law has no such bound when d_bar > 0 (its gains may drift). The analysis reads the
plant (|b|, theta*): it is the analyst's, never the controller's. Pure functions, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.laws import AdaptiveLaw
from study.system import System

__all__ = ["ResidualBound", "residual_bound", "sigma_envelope", "lyapunov_constants", "drift_config", "window_max_norm",
           "one_step_remainders"]


@dataclass(frozen=True)
class ResidualBound:
    """V(t) <= max(V(0), V_bar) and |th(t)| <= theta_max for all t (inf: no bound).

    Attributes
    ----------
    V_bar : float
        Largest V on the set where V' may be >= 0.
    e_max : float
        Largest |e| on that set.
    theta_max : float
        The bound on |th| that V's bound gives (``th_max`` itself for projection).
    """

    V_bar: float
    e_max: float
    theta_max: float


def lyapunov_constants(sys: System) -> dict[str, float]:
    """lambda_min(Q), lambda_max(P), lambda_min(Gamma), lambda_max(Gamma), |PB|, |b|, |theta*|."""
    d = sys.design
    return {
        "lam_Q": float(np.linalg.eigvalsh(d.Q).min()),
        "lam_P": float(np.linalg.eigvalsh(d.P).max()),
        "lam_P_min": float(np.linalg.eigvalsh(d.P).min()),
        "gam_min": float(np.linalg.eigvalsh(d.Gamma).min()),
        "gam_max": float(np.linalg.eigvalsh(d.Gamma).max()),
        "PB": float(np.linalg.norm(d.PB)),
        "b": float(abs(sys.plant.b)),
        "ts": float(np.linalg.norm(sys.theta_star)),
    }


def sigma_envelope(sys: System, sigma: float, V0: float, t: np.ndarray) -> np.ndarray:
    """sigma-modification, ideal case (d = 0): V(t) <= V0 e^{-a t} + (|b| sigma |theta*|^2 / a)(1 - e^{-a t}),
    a = min(lambda_min(Q) / lambda_max(P), sigma lambda_min(Gamma)) (1/s); ``t`` in s."""
    k = lyapunov_constants(sys)
    a = min(k["lam_Q"] / k["lam_P"], sigma * k["gam_min"])
    ex = np.exp(-a * np.asarray(t, dtype=float))
    return V0 * ex + k["b"] * sigma * k["ts"] ** 2 / a * (1.0 - ex)


def residual_bound(sys: System, law: AdaptiveLaw, d_bar: float = 0.0, V0: float = 0.0) -> ResidualBound:
    """The residual set's bound of ``law`` with an input disturbance |d| <= ``d_bar``.

    ``switching_sigma`` needs m0 >= |theta*| and ``projection`` th_max >= |theta*| (their
    assumptions; a ValueError otherwise). ``plain``, ``normalised`` and ``dead_zone`` give no
    bound on the gains when d_bar > 0: all inf. With d_bar = 0 the plain law's V is
    non-increasing: V_bar = 0.
    """
    k = lyapunov_constants(sys)
    lq, lp, gmin, pb, b, ts = k["lam_Q"], k["lam_P"], k["gam_min"], k["PB"], k["b"], k["ts"]
    n = law.name
    if n in ("plain", "normalised", "dead_zone"):
        if d_bar == 0.0 and n == "plain":
            return ResidualBound(0.0, 0.0, _theta_bound(k, V0))
        return ResidualBound(math.inf, math.inf, math.inf)
    if n == "sigma":
        s = law.sigma
        c = b * pb * d_bar / lq
        th2 = ts ** 2 + lq * c * c / (b * s)
        e = c + math.sqrt((b * s * ts ** 2 + lq * c * c) / lq)
        vb = lp * e * e + b * th2 / gmin
    elif n == "e_mod":
        mu = law.mu
        r = ts / 2.0 + math.sqrt(d_bar / mu + ts ** 2 / 4.0)
        e = 2.0 * b * pb * (d_bar + mu * ts ** 2 / 4.0) / lq
        vb = lp * e * e + b * r * r / gmin
    elif n == "switching_sigma":
        if law.m0 < ts:
            raise ValueError(f"switching_sigma's bound needs m0 >= |theta*| = {ts:.6g}, got m0 = {law.m0!r}")
        kk = (b * pb * d_bar) ** 2 / lq
        th_s = (ts + math.sqrt(ts * ts + 2.0 * kk / (law.sigma * b))) / 2.0
        e = 2.0 * b * pb * d_bar / lq
        vb = lp * e * e + b * (max(2.0 * law.m0, th_s) + ts) ** 2 / gmin
    elif n == "projection":
        if law.th_max < ts:
            raise ValueError(f"projection's bound needs th_max >= |theta*| = {ts:.6g}, got {law.th_max!r}")
        e = 2.0 * b * pb * d_bar / lq
        vb = lp * e * e + b * (law.th_max + ts) ** 2 / gmin
        return ResidualBound(vb, e, law.th_max)
    else:  # pragma: no cover - LAWS is closed
        raise ValueError(n)
    return ResidualBound(vb, e, _theta_bound(k, max(V0, vb)))


def _theta_bound(k: dict, V: float) -> float:
    # |b| th~' Gamma^-1 th~ <= V  =>  |th~| <= sqrt(lambda_max(Gamma) V / |b|)
    return k["ts"] + math.sqrt(k["gam_max"] * V / k["b"])


# --------------------------------------------------------------------------- failure-mode studies


def drift_config(cfg, kind: str, law: str, duration: float = 2000.0, h: float = 0.005, level: float | None = None):
    """The parameter-drift scenario: a unit step command for ``duration`` s at sample period
    ``h``, with sensor noise (``kind = "noise"``: sigma ``level`` = 0.05 on both states, seed 1)
    or an input disturbance (``kind = "disturbance"``: d(t) = ``level`` sin t, level 0.5), under
    ``law`` (its parameters from ``cfg``'s tables)."""
    from dataclasses import replace

    c = replace(cfg, command=replace(cfg.command, kind="step", amplitude=1.0, offset=0.0, t0=0.0),
                simulation=replace(cfg.simulation, duration=float(duration), h=float(h), tau=0.0),
                limits=replace(cfg.limits, theta_bound=1e6),
                adaptation=replace(cfg.adaptation, law=law, normalise=False))
    if kind == "noise":
        s = 0.05 if level is None else level
        return replace(c, sensor=replace(c.sensor, noise_sigma=(s, s)), network=replace(c.network, seed=1))
    if kind == "disturbance":
        return replace(c, disturbance=replace(c.disturbance, d0=0.0, d1=0.5 if level is None else level, w_d=1.0,
                                              phase=0.0))
    raise ValueError(f"kind must be 'noise' or 'disturbance', got {kind!r}")


def window_max_norm(t: np.ndarray, theta: np.ndarray, width: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """max |th| over consecutive windows of ``width`` s: (window starts (s), maxima)."""
    n = np.linalg.norm(theta, axis=1)
    starts = np.arange(0.0, float(t[-1]) - width + 1e-9, width)
    return starts, np.array([n[(t >= a) & (t < a + width)].max() for a in starts])


def one_step_remainders(sys: System, run) -> tuple[np.ndarray, np.ndarray]:
    """Along a sampled run (tau = 0): the one-step remainder R_k = V_k+1 - V_k + h e_k'Q e_k, and
    h times the normalised law's uncancelled continuous cross term at sample k,
    h 2 b s_k th~_k'phi_k phi_k'phi_k / (1 + phi_k'phi_k) (docs/robust_laws.md, section 3); k = 0..N-1."""
    h = run.h
    V = run.col("V")
    x = np.c_[run.col("x1"), run.col("x2")]
    e = x - np.c_[run.col("xm1"), run.col("xm2")]
    R = V[1:] - V[:-1] + h * np.einsum("ij,jk,ik->i", e, sys.design.Q, e)[:-1]
    phi = np.c_[x, run.col("r")]
    pp = np.sum(phi * phi, axis=1)
    th = np.c_[run.col("th1"), run.col("th2"), run.col("thr")]
    cross = 2.0 * sys.plant.b * (e @ sys.design.PB) * np.sum((th - sys.theta_star) * phi, axis=1) * pp / (1.0 + pp)
    return R, h * cross[:-1]
