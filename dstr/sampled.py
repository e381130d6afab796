"""In-process sampled-data loop: the fixed-step kernel coupled to the exact plant.

One numba lane function (:func:`_run_lane`) runs one config through samples
k = 0..N following the DESIGN's convention; :func:`run_single` records the
whole trajectory, :func:`run_batch` runs many lanes in parallel (one array
row per config) with the *same* lane function, so both agree bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from controller.command import command_value
from controller.kernel import NCOEF, NSTATE, build_coefficients, kernel_step
from dstr.analysis import ACC_SIZE, Metrics, acc_finish, acc_init, acc_sample, lyapunov_value, tail_start
from dstr.system import System, build_system, design_from_config, n_samples
from plant_sim.exact import NPCOEF, build_plant_coefficients, plant_step

__all__ = ["Lane", "SampledRun", "BatchResult", "run_single", "run_batch", "REC_COLUMNS"]

#: Columns of a recorded trajectory.
REC_COLUMNS = ("t", "r", "x1", "x2", "xm1", "xm2", "th1", "th2", "thr", "u", "V")
_NREC = len(REC_COLUMNS)


@njit(cache=True, nogil=True)
def _run_lane(c, st, pc, x, line, m, ck, cp, N, h, P, Ginv, absb, ts, xb, thb,
              eref, use_ref, acc, fin, rec, rec_on):
    """Run one lane; returns samples processed (N + 1 unless diverged) and a diverged flag."""
    k_tail = int(0.75 * (N + 1))
    acc_init(acc)
    for k in range(N + 1):
        t = k * h
        r = command_value(ck, cp, t)
        x1 = x[0]
        x2 = x[1]
        fin[0] = x1
        fin[1] = x2
        for i in range(NSTATE):
            fin[2 + i] = st[i]
        bad = not (abs(x1) <= xb and abs(x2) <= xb)
        for i in range(2, 5):
            if not abs(st[i]) <= thb:
                bad = True
        if bad:
            return k, True
        e1 = x1 - st[0]
        e2 = x2 - st[1]
        V = lyapunov_value(P, Ginv, absb, ts, e1, e2, st[2], st[3], st[4])
        dep = 0.0
        if use_ref:
            dep = max(abs(e1 - eref[k, 0]), abs(e2 - eref[k, 1]))
        acc_sample(acc, k, k_tail, e1, V, dep)
        if rec_on:
            rec[k, 0] = t
            rec[k, 1] = r
            rec[k, 2] = x1
            rec[k, 3] = x2
            rec[k, 4] = st[0]
            rec[k, 5] = st[1]
            rec[k, 6] = st[2]
            rec[k, 7] = st[3]
            rec[k, 8] = st[4]
            rec[k, 10] = V
        u = kernel_step(c, st, x1, x2, r)
        if rec_on:
            rec[k, 9] = u
        if k < N:
            plant_step(pc, x, line, k, m, u)
    return N + 1, False


@njit(cache=True, nogil=True, parallel=True)
def _run_lanes(C, ST, PC, X, LINE, M, ck, cp, NN, H, P, GINV, ABSB, TS, xb, thb,
               EREF, REFIDX, ACC, FIN, STEPS, DIV):
    dummy = np.zeros((1, _NREC))
    for i in prange(C.shape[0]):
        j = REFIDX[i]
        use = j >= 0
        jj = j if use else 0
        s, d = _run_lane(C[i], ST[i], PC[i], X[i], LINE[i], M[i], ck, cp, NN[i], H[i], P, GINV[i],
                         ABSB, TS, xb, thb, EREF[jj], use, ACC[i], FIN[i], dummy, False)
        STEPS[i] = s
        DIV[i] = d


@dataclass(frozen=True)
class Lane:
    """One configuration of a batch: sample period h (s), latency tau (s), Gamma scale (-)."""

    h: float
    tau: float = 0.0
    gamma_scale: float = 1.0


@dataclass(frozen=True)
class SampledRun:
    """A recorded single run: ``rec`` columns are :data:`REC_COLUMNS`."""

    rec: np.ndarray
    metrics: Metrics
    h: float
    tau: float

    def col(self, name: str) -> np.ndarray:
        return self.rec[: self.metrics.steps, REC_COLUMNS.index(name)]

    @property
    def x(self) -> np.ndarray:
        return self.rec[: self.metrics.steps, 2:4]

    @property
    def xm(self) -> np.ndarray:
        return self.rec[: self.metrics.steps, 4:6]

    @property
    def e(self) -> np.ndarray:
        return self.x - self.xm

    @property
    def theta(self) -> np.ndarray:
        return self.rec[: self.metrics.steps, 6:9]

    @property
    def u(self) -> np.ndarray:
        return self.rec[: self.metrics.steps, 9]

    @property
    def V(self) -> np.ndarray:
        return self.rec[: self.metrics.steps, 10]


@dataclass(frozen=True)
class BatchResult:
    """Per-lane results of :func:`run_batch`."""

    lanes: tuple[Lane, ...]
    metrics: tuple[Metrics, ...]
    final: np.ndarray  # (L, 7): x1, x2, xm1, xm2, th1, th2, thr at the last sample reached
    steps: np.ndarray


def _lane_arrays(sys: System, lane: Lane, duration: float):
    cfg = sys.cfg
    design = sys.design if lane.gamma_scale == 1.0 else design_from_config(cfg, lane.gamma_scale)
    c = build_coefficients(design, lane.h)
    pc, m = build_plant_coefficients(sys.plant, lane.h, lane.tau)
    st = np.zeros(NSTATE)
    st[0:2] = cfg.adaptation.xm0
    st[2:5] = cfg.adaptation.theta0
    return c, pc, m, st, np.linalg.inv(design.Gamma), n_samples(duration, lane.h)


def run_single(sys: System, h: float | None = None, tau: float | None = None, duration: float | None = None,
               gamma_scale: float = 1.0, eref: np.ndarray | None = None) -> SampledRun:
    """Run one config in process and record every sample.

    Parameters
    ----------
    sys : System
        From :func:`dstr.system.build_system`.
    h, tau, duration : float, optional
        Sample period, latency, horizon (s); default from the config.
    gamma_scale : float
        Multiplies Gamma.
    eref : (N+1, 2) ndarray, optional
        Reference tracking error at the samples (for the departure metric).
    """
    cfg = sys.cfg
    h = cfg.simulation.h if h is None else h
    tau = cfg.simulation.tau if tau is None else tau
    T = cfg.simulation.duration if duration is None else duration
    lane = Lane(h, tau, gamma_scale)
    c, pc, m, st, Ginv, N = _lane_arrays(sys, lane, T)
    x = np.array(cfg.plant.x0, dtype=float)
    line = np.zeros(m + 2)
    rec = np.full((N + 1, _NREC), np.nan)
    acc = np.zeros(ACC_SIZE)
    fin = np.zeros(7)
    ck, cp = sys.command.compile()
    use = eref is not None
    er = np.ascontiguousarray(eref) if use else np.zeros((1, 2))
    steps, div = _run_lane(c, st, pc, x, line, m, ck, cp, N, h, sys.design.P, Ginv, sys.absb, sys.theta_star,
                           cfg.limits.x_bound, cfg.limits.theta_bound, er, use, acc, fin, rec, True)
    metrics = acc_finish(acc, fin[4:7], bool(div), int(steps), use)
    return SampledRun(rec, metrics, h, tau)


def run_batch(sys: System, lanes, duration: float | None = None,
              erefs: list[np.ndarray] | None = None, ref_index=None) -> BatchResult:
    """Run many configs at once (numba, parallel over lanes).

    Parameters
    ----------
    sys : System
        Base system (plant, command, design).
    lanes : sequence of Lane
        One per configuration.
    duration : float, optional
        Horizon (s).
    erefs : list of (n_j, 2) ndarrays, optional
        Reference error trajectories; lane i uses ``erefs[ref_index[i]]``
        sampled on its own grid (``ref_index[i] = -1``: none).
    """
    cfg = sys.cfg
    lanes = tuple(lanes)
    T = cfg.simulation.duration if duration is None else duration
    L = len(lanes)
    C = np.zeros((L, NCOEF))
    PC = np.zeros((L, NPCOEF))
    ST = np.zeros((L, NSTATE))
    GINV = np.zeros((L, 3, 3))
    M = np.zeros(L, dtype=np.int64)
    NN = np.zeros(L, dtype=np.int64)
    H = np.zeros(L)
    cache: dict = {}
    for i, ln in enumerate(lanes):
        key = (ln.h, ln.tau, ln.gamma_scale)
        if key not in cache:
            cache[key] = _lane_arrays(sys, ln, T)
        c, pc, m, st, Ginv, N = cache[key]
        C[i], PC[i], ST[i], GINV[i], M[i], NN[i], H[i] = c, pc, st, Ginv, m, N, ln.h
    LINE = np.zeros((L, int(M.max()) + 2))
    X = np.tile(np.array(cfg.plant.x0, dtype=float), (L, 1))
    if erefs:
        nmax = max(e.shape[0] for e in erefs)
        EREF = np.zeros((len(erefs), nmax, 2))
        for j, e in enumerate(erefs):
            EREF[j, : e.shape[0]] = e
        REFIDX = np.asarray(ref_index, dtype=np.int64)
    else:
        EREF = np.zeros((1, 1, 2))
        REFIDX = np.full(L, -1, dtype=np.int64)
    ACC = np.zeros((L, ACC_SIZE))
    FIN = np.zeros((L, 7))
    STEPS = np.zeros(L, dtype=np.int64)
    DIV = np.zeros(L, dtype=np.bool_)
    ck, cp = sys.command.compile()
    _run_lanes(C, ST, PC, X, LINE, M, ck, cp, NN, H, sys.design.P, GINV, sys.absb, sys.theta_star,
               cfg.limits.x_bound, cfg.limits.theta_bound, EREF, REFIDX, ACC, FIN, STEPS, DIV)
    metrics = tuple(
        acc_finish(ACC[i], FIN[i, 4:7], bool(DIV[i]), int(STEPS[i]), REFIDX[i] >= 0) for i in range(L)
    )
    return BatchResult(lanes, metrics, FIN, STEPS)
