"""The seed's 7-state continuous closed loop, by fixed-step RK4 or SciPy's DOP853.

z = [x1, x2, xm1, xm2, th1, th2, thr]; the plant part comes from
:mod:`plant_sim`, the controller part (u, xm', th') from :mod:`controller`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.integrate import solve_ivp

from controller.kernel import build_coefficients, controller_rhs
from controller.command import command_value
from study.metrics import Metrics, lyapunov_series, metrics_from_trajectory
from study.system import System, n_samples
from plant_sim.plant import plant_rhs

__all__ = ["Trajectory", "closed_loop_rhs", "simulate_continuous", "CSV_HEADER", "write_seed_csv"]

#: The seed's CSV header, exactly.
CSV_HEADER = "t,r,x1,x2,xm1,xm2,e1,e2,theta1_hat,theta2_hat,theta_r_hat,u,V,Vdot_theory"


@njit(cache=True, nogil=True)
def closed_loop_rhs(c, a0, a1, b, ck, cp, t, z, dz, tmp2, tmp5) -> float:
    """d/dt of the 7-state closed loop into ``dz``; returns u (loop-safe)."""
    r = command_value(ck, cp, t)
    u = controller_rhs(c, z[2:7], z[0], z[1], r, tmp5)
    plant_rhs(a0, a1, b, z[0], z[1], u, tmp2)
    dz[0] = tmp2[0]
    dz[1] = tmp2[1]
    for i in range(5):
        dz[2 + i] = tmp5[i]
    return u


@njit(cache=True, nogil=True)
def _rk4(c, a0, a1, b, ck, cp, z0, dt, n, Z):
    k1 = np.empty(7)
    k2 = np.empty(7)
    k3 = np.empty(7)
    k4 = np.empty(7)
    zt = np.empty(7)
    t2 = np.empty(2)
    t5 = np.empty(5)
    for i in range(7):  # element by element: see controller.zoh.expm_small
        Z[0, i] = z0[i]
    for k in range(n - 1):
        t = k * dt
        z = Z[k]
        closed_loop_rhs(c, a0, a1, b, ck, cp, t, z, k1, t2, t5)
        for i in range(7):
            zt[i] = z[i] + 0.5 * dt * k1[i]
        closed_loop_rhs(c, a0, a1, b, ck, cp, t + 0.5 * dt, zt, k2, t2, t5)
        for i in range(7):
            zt[i] = z[i] + 0.5 * dt * k2[i]
        closed_loop_rhs(c, a0, a1, b, ck, cp, t + 0.5 * dt, zt, k3, t2, t5)
        for i in range(7):
            zt[i] = z[i] + dt * k3[i]
        closed_loop_rhs(c, a0, a1, b, ck, cp, t + dt, zt, k4, t2, t5)
        for i in range(7):
            Z[k + 1, i] = z[i] + (dt / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True, nogil=True)
def _controls(c, ck, cp, t, Z, R, U):
    t5 = np.empty(5)
    for k in range(Z.shape[0]):
        R[k] = command_value(ck, cp, t[k])
        U[k] = controller_rhs(c, Z[k, 2:7], Z[k, 0], Z[k, 1], R[k], t5)


@dataclass(frozen=True)
class Trajectory:
    """Samples of a closed-loop run on t_k = k dt (or k h).

    Attributes
    ----------
    t, r, u, V : (n,) ndarray
    x, xm, e : (n, 2) ndarray
    theta : (n, 3) ndarray
    metrics : Metrics
    """

    t: np.ndarray
    r: np.ndarray
    x: np.ndarray
    xm: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    V: np.ndarray
    Vdot_theory: np.ndarray
    metrics: Metrics
    extra: dict

    @property
    def e(self) -> np.ndarray:
        return self.x - self.xm


def simulate_continuous(sys: System, method: str = "rk4", duration: float | None = None,
                        dt: float | None = None, with_energy: bool = False) -> Trajectory:
    """Integrate the continuous closed loop and sample it on t_k = k dt.

    Parameters
    ----------
    sys : System
        Built from a config.
    method : {"rk4", "ivp"}
        Fixed-step RK4 at ``dt`` (the seed's scheme), or ``solve_ivp`` DOP853
        with rtol 1e-10, atol 1e-12 and dense output on the same grid.
    duration, dt : float, optional
        Horizon and step (s); default from the config.
    with_energy : bool
        Also integrate int_0^t e'Qe as an extra state (ivp only), returned in
        ``extra["int_eQe"]``.
    """
    cfg = sys.cfg
    T = cfg.simulation.duration if duration is None else duration
    dt = cfg.simulation.dt if dt is None else dt
    n = n_samples(T, dt) + 1
    t = np.arange(n) * dt
    c = build_coefficients(sys.design, 0.0)
    ck, cp = sys.command.compile()
    p = sys.plant
    z0 = np.zeros(7)
    z0[0:2] = cfg.plant.x0
    z0[2:4] = cfg.adaptation.xm0
    z0[4:7] = cfg.adaptation.theta0
    extra: dict = {}
    if method == "rk4":
        Z = np.empty((n, 7))
        _rk4(c, p.a0, p.a1, p.b, ck, cp, z0, dt, n, Z)
    elif method == "ivp":
        Qm = sys.design.Q
        dz = np.empty(7)
        t2 = np.empty(2)
        t5 = np.empty(5)

        def f(tt, zz):
            out = np.empty(zz.shape[0])
            closed_loop_rhs(c, p.a0, p.a1, p.b, ck, cp, tt, np.ascontiguousarray(zz[:7]), dz, t2, t5)
            out[:7] = dz
            if zz.shape[0] == 8:
                e = zz[0:2] - zz[2:4]
                out[7] = e @ Qm @ e
            return out

        y0 = np.concatenate([z0, [0.0]]) if with_energy else z0
        sol = solve_ivp(f, (0.0, t[-1]), y0, method="DOP853", rtol=1e-10, atol=1e-12, dense_output=True)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        Y = sol.sol(t).T
        Z = np.ascontiguousarray(Y[:, :7])
        extra["nfev"] = int(sol.nfev)
        extra["dense"] = sol.sol
        if with_energy:
            extra["int_eQe"] = Y[:, 7]
    else:
        raise ValueError(f"method must be 'rk4' or 'ivp', got {method!r}")
    R = np.empty(n)
    U = np.empty(n)
    _controls(c, ck, cp, t, Z, R, U)
    x, xm, th = Z[:, 0:2], Z[:, 2:4], Z[:, 4:7]
    e = x - xm
    V = lyapunov_series(e, th, sys.theta_star, sys.design.P, sys.Ginv, sys.absb)
    Vdot = -np.einsum("ni,ij,nj->n", e, sys.design.Q, e)
    m = metrics_from_trajectory(e, V, th, x=x, x_bound=cfg.limits.x_bound, theta_bound=cfg.limits.theta_bound)
    return Trajectory(t, R, x.copy(), xm.copy(), th.copy(), U, V, Vdot, m, extra)


def write_seed_csv(path, tr: Trajectory) -> None:
    """Write every sample with the seed's exact header (full float precision)."""
    e = tr.e
    cols = np.column_stack([tr.t, tr.r, tr.x, tr.xm, e, tr.theta, tr.u, tr.V, tr.Vdot_theory])
    np.savetxt(path, cols, delimiter=",", header=CSV_HEADER, comments="", fmt="%.17g")
