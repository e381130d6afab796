"""In-process sampled-data loop: the fixed-step kernel coupled to the exact plant.

One numba lane function (:func:`_run_lane`) runs one config through samples
k = 0..N following the DESIGN's convention; :func:`run_single` records the
whole trajectory, :func:`run_batch` runs many lanes in parallel (one array
row per config) with the *same* lane function, so both agree bit for bit.

The per-sample arithmetic is exactly that of the bus processes: r_k =
``command_value(kind, params, k * h)``, then :func:`controller.kernel.kernel_step`
and :func:`plant_sim.exact.plant_step`. The batch runner only changes *where*
r_k comes from: it evaluates ``command_value`` once per distinct h into a
table (same call, same argument ``k * h``, hence the same double), because
the three sines per sample were most of a lane's cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
from numba import njit

from controller.command import command_value
from controller.jit import loop_safe
from controller.kernel import NCOEF, NSTATE, build_coefficients, kernel_hold, kernel_step
from study.metrics import ACC_SIZE, Metrics, acc_finish, acc_init, acc_sample, lyapunov_value
from study.system import System, design_from_config, n_samples
from plant_sim.augmented import NZ_MAX, GAMMA_TERMS, advance, augment, build_augmented, ring_slots, schedule
from plant_sim.effects import (EC_AL, EC_JMAX, EC_ML, EC_SENSE, EC_SIGMA, EC_SQ, EC_TAL, EC_TJ, EC_TML, EC_TN,
                               Effects, effect_coefficients, jitter_scalar, lost_scalar, noise_scalar, quantise,
                               stream_keys, trace_arrays)
from plant_sim.exact import NPCOEF, build_plant_coefficients, plant_step

__all__ = ["Lane", "SampledRun", "BatchResult", "run_single", "run_batch", "REC_COLUMNS", "RTAB_MAX_BYTES",
           "SERIAL_MAX_SAMPLES", "FX_COUNTERS"]

#: Columns of a recorded trajectory: x is the plant's state, y what the controller measured,
#: ``sent`` 1.0 where the controller updated and sent u_k (0.0: measurement k lost, u_k = 0
#: recorded), ``ua`` the input acting on the plant just before t_k.
REC_COLUMNS = ("t", "r", "x1", "x2", "xm1", "xm2", "th1", "th2", "thr", "u", "V", "y1", "y2", "sent", "ua")
_NREC = len(REC_COLUMNS)

#: Memory budget (bytes) of the batch runner's r_k tables; h values beyond it
#: evaluate the command in the lane instead (same numbers, slower).
RTAB_MAX_BYTES = 256 * 2**20


@loop_safe
def _command_table(ck, cp, h, N, out):
    """out[k] = r(k h) for k = 0..N, by the very call the lane makes."""
    for k in range(N + 1):
        t = k * h
        out[k] = command_value(ck, cp, t)


@loop_safe
def _run_lane(c, st, pc, x, line, m, ck, cp, rtab, use_tab, N, h, P, Ginv, absb, ts, xb, thb,
              eref, use_ref, acc, fin, rec, rec_on):
    """Run one lane; returns samples processed (N + 1 unless diverged) and a diverged flag.

    ``use_tab`` takes r_k from ``rtab[k]`` (built by :func:`_command_table`)
    instead of calling ``command_value``; the value is the same double.
    """
    k_tail = int(0.75 * (N + 1))
    acc_init(acc)
    for k in range(N + 1):
        t = k * h
        if use_tab:
            r = rtab[k]
        else:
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


#: Counters of an effects lane: measurements lost, actuations lost, stale arrivals dropped.
FX_COUNTERS = ("meas_lost", "act_lost", "stale")


@loop_safe
def _run_lane_fx(c, st, apc, table, z, ring, aps, ev, tmp, m_lo, m_hi, ec, keys, gst, tj, tml, tal, tn,
                 ck, cp, rtab, use_tab, N, h, P, Ginv, absb, ts, xb, thb, eref, use_ref, acc, fin, cnt, rec,
                 rec_on):
    """:func:`_run_lane` with effects: the augmented exact plant, arrivals with jitter and loss
    (newest wins), the sensor and the actuator (DESIGN, "Network, sensor and plant effects").

    Metrics and V use the plant's state x; the controller sees the measurement y.
    """
    k_tail = int(0.75 * (N + 1))
    acc_init(acc)
    # The effects' settings as scalars, and the draws by the scalar functions of
    # plant_sim.effects (the dispatch of draw_lost, draw_jitter and sense, written out here
    # because a call that passes arrays costs more than the whole step without effects).
    tj_on = ec[EC_TJ] != 0.0
    tml_on = ec[EC_TML] != 0.0
    tal_on = ec[EC_TAL] != 0.0
    tn_on = ec[EC_TN] != 0.0
    ml_on = ec[EC_ML] != 0.0
    al_on = ec[EC_AL] != 0.0
    jmax = ec[EC_JMAX]
    sense_on = ec[EC_SENSE] != 0.0
    s1 = ec[EC_SIGMA]
    s2 = ec[EC_SIGMA + 1]
    q1 = ec[EC_SQ]
    q2 = ec[EC_SQ + 1]
    m_bad = False
    a_bad = False
    for k in range(N + 1):
        t = k * h
        if use_tab:
            r = rtab[k]
        else:
            r = command_value(ck, cp, t)
        x1 = z[0]
        x2 = z[1]
        fin[0] = x1
        fin[1] = x2
        for i in range(NSTATE):
            fin[2 + i] = st[i]
        bad = not (abs(x1) <= xb and abs(x2) <= xb)
        for i in range(2, 5):
            if not abs(st[i]) <= thb:
                bad = True
        if bad:
            cnt[2] = aps[2]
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
            rec[k, 14] = aps[0]
        if tml_on:
            m_lost = tml[k] != 0.0
        elif ml_on:
            m_lost, m_bad = lost_scalar(keys[1], k, m_bad, ec[EC_ML + 1], ec[EC_ML + 2], ec[EC_ML + 3], ec[EC_ML + 4])
        else:
            m_lost = False
        if tal_on:
            a_lost = tal[k] != 0.0
        elif al_on:
            a_lost, a_bad = lost_scalar(keys[2], k, a_bad, ec[EC_AL + 1], ec[EC_AL + 2], ec[EC_AL + 3], ec[EC_AL + 4])
        else:
            a_lost = False
        jit = tj[k] if tj_on else jitter_scalar(keys[0], k, jmax)
        u = 0.0
        if m_lost:
            cnt[0] += 1.0
            kernel_hold(c, st, r)
            y1 = math.nan
            y2 = math.nan
        else:
            y1 = x1
            y2 = x2
            if sense_on:
                if tn_on:
                    n1 = tn[k, 0]
                    n2 = tn[k, 1]
                else:
                    n1, n2 = noise_scalar(keys[3], k, s1, s2)
                y1 = quantise(x1 + n1, q1)
                y2 = quantise(x2 + n2, q2)
            u = kernel_step(c, st, y1, y2, r)
            if a_lost:
                cnt[1] += 1.0
            else:
                schedule(apc, ec, ring, k, u, jit)
        if rec_on:
            rec[k, 9] = u
            rec[k, 11] = y1
            rec[k, 12] = y2
            rec[k, 13] = 0.0 if m_lost else 1.0
        if k < N:
            advance(apc, table, z, ring, aps, k, m_lo, m_hi, ev, tmp)
    cnt[2] = aps[2]
    return N + 1, False


@njit(cache=True, nogil=True)
def _lane_rows(i, REFIDX, RIDX):
    """Lane i's rows of the shared tables: (reference row, whether it has one, r_k table row,
    whether it has one); a lane without one reads row 0, unused."""
    j = REFIDX[i]
    q = RIDX[i]
    return (j if j >= 0 else 0), j >= 0, (q if q >= 0 else 0), q >= 0


@njit(cache=True, nogil=True)
def _run_lanes(lo, hi, C, ST, PC, X, LINE, M, ck, cp, RTAB, RIDX, NN, H, P, GINV, ABSB, TS, xb, thb,
               EREF, REFIDX, ACC, FIN, STEPS, DIV):
    """Lanes lo..hi-1 of a batch, each its rows through the shared lane function (one call
    level: every level numba compiles re-optimises its callees, seconds per level)."""
    dummy = np.zeros((1, _NREC))
    # a run-time False, not the constant: numba would compile the lane function a second time
    # for a literal argument (seconds of a cold start)
    no_rec = dummy.shape[0] == 0
    for i in range(lo, hi):
        jj, use, qq, tab = _lane_rows(i, REFIDX, RIDX)
        s, d = _run_lane(C[i], ST[i], PC[i], X[i], LINE[i], M[i], ck, cp, RTAB[qq], tab, NN[i], H[i], P,
                         GINV[i], ABSB, TS, xb, thb, EREF[jj], use, ACC[i], FIN[i], dummy, no_rec)
        STEPS[i] = s
        DIV[i] = d


@njit(cache=True, nogil=True)
def _run_lanes_fx(lo, hi, C, ST, APC, TABLES, TIDX, Z, RING, APS, EV, TMP, MLO, MHI, EC, KEYS, GST, tj, tml, tal,
                  tn, ck, cp, RTAB, RIDX, NN, H, P, GINV, ABSB, TS, xb, thb, EREF, REFIDX, ACC, FIN, CNT, STEPS, DIV):
    """:func:`_run_lanes` for lanes with effects."""
    dummy = np.zeros((1, _NREC))
    no_rec = dummy.shape[0] == 0  # see _run_lanes
    for i in range(lo, hi):
        jj, use, qq, tab = _lane_rows(i, REFIDX, RIDX)
        s, d = _run_lane_fx(C[i], ST[i], APC[i], TABLES[TIDX[i]], Z[i], RING[i], APS[i], EV[i], TMP[i], MLO[i],
                            MHI[i], EC[i], KEYS[i], GST[i], tj, tml, tal, tn, ck, cp, RTAB[qq], tab, NN[i], H[i], P,
                            GINV[i], ABSB, TS, xb, thb, EREF[jj], use, ACC[i], FIN[i], CNT[i], dummy, no_rec)
        STEPS[i] = s
        DIV[i] = d


def _over_blocks(fn, bounds: list[int], *args) -> None:
    """``fn(lo, hi, *args)`` for each block [lo, hi) of ``bounds``, one thread per block.

    The lane functions release the interpreter lock (``nogil``) and each block writes only its
    own rows, so the threads run in parallel. Python threads rather than numba's ``prange``:
    the same speed for blocks this coarse, without a parallel variant to compile (13 s a cold
    cache) or a threading layer to start."""
    blocks = list(zip(bounds, bounds[1:]))
    if len(blocks) == 1:
        fn(blocks[0][0], blocks[0][1], *args)
        return
    with ThreadPoolExecutor(len(blocks), thread_name_prefix="dstr-lanes") as ex:
        for f in [ex.submit(fn, lo, hi, *args) for lo, hi in blocks]:
            f.result()


#: Batches smaller than this many samples (or of one lane) run on the calling
#: thread: starting threads costs more than it saves there, and far more when
#: the other core is busy (the batch then waits for a descheduled thread).
SERIAL_MAX_SAMPLES = 200_000


@dataclass(frozen=True)
class Lane:
    """One configuration of a batch: sample period h (s), latency tau (s), Gamma scale (-), and
    its effects (``None``: the system's, from the config; a Monte Carlo lane differs in the seed)."""

    h: float
    tau: float = 0.0
    gamma_scale: float = 1.0
    effects: Effects | None = None


@dataclass(frozen=True)
class SampledRun:
    """A recorded single run: ``rec`` columns are :data:`REC_COLUMNS`."""

    rec: np.ndarray
    metrics: Metrics
    h: float
    tau: float
    #: {name: count} of :data:`FX_COUNTERS` (all 0 without effects)
    counters: dict = field(default_factory=dict)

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
    """Per-lane results of :func:`run_batch`, in the order of ``lanes``.

    Attributes
    ----------
    lanes : tuple of Lane
    metrics : tuple of Metrics
    final : (L, 7) ndarray
        x1, x2, xm1, xm2, th1, th2, thr at the last sample reached (before its
        gain update), i.e. row ``steps - 1`` of a :func:`run_single` record.
    steps : (L,) ndarray of int
        Samples processed per lane.
    """

    lanes: tuple[Lane, ...]
    metrics: tuple[Metrics, ...]
    final: np.ndarray
    steps: np.ndarray
    #: (L, 3) per-lane counts of :data:`FX_COUNTERS` (zeros for lanes without effects)
    counters: np.ndarray | None = None


class _LaneBuilder:
    """Lane coefficient arrays, each matrix exponential computed once per distinct key.

    ``build_coefficients`` depends on (h, Gamma scale) only, the plant's on
    (h, tau) only, so a (h, tau, Gamma-scale) grid costs |h| x |scale| + |h| x |tau|
    discretisations instead of one per lane. Same calls, same numbers.
    """

    def __init__(self, sys: System, duration: float) -> None:
        self.sys = sys
        self.duration = duration
        self._design: dict = {1.0: (sys.design, sys.Ginv)}
        self._c: dict = {}
        self._pc: dict = {}
        self._apc: dict = {}
        st = np.zeros(NSTATE)
        st[0:2] = sys.cfg.adaptation.xm0
        st[2:5] = sys.cfg.adaptation.theta0
        self.st0 = st

    def effects_of(self, lane: Lane) -> Effects:
        return lane.effects if lane.effects is not None else self.sys.effects

    def uses_fx(self, lane: Lane) -> bool:
        """Does the lane run the effects lane? (Any effect, or a trace, even one of zeros.)"""
        return self.effects_of(lane).any() or self.sys.trace is not None

    def fx(self, lane: Lane):
        """The effects lane's coefficients: (apc, Gamma table, z0, m_lo, m_hi, W, ec, keys)."""
        fx = self.effects_of(lane)
        tr = self.sys.trace
        jmax = fx.jitter_max if tr is None or tr.jitter_s is None else float(np.max(tr.jitter_s, initial=0.0))
        kp = (lane.h, lane.tau, fx.wa, fx.za, fx.d0, fx.d1, fx.w_d, fx.phase, jmax > 0.0)
        if kp not in self._apc:
            ap = augment(self.sys.plant, fx, self.sys.cfg.plant.x0)
            apc, table = build_augmented(ap, lane.h, lane.tau, jmax > 0.0)
            self._apc[kp] = (apc, table, ap.z0)
        apc, table, z0 = self._apc[kp]
        m_lo, m_hi, W = ring_slots(lane.h, lane.tau, jmax)
        return apc, table, z0, m_lo, m_hi, W, effect_coefficients(fx, tr), stream_keys(fx.seed)

    def design(self, scale: float):
        if scale not in self._design:
            d = design_from_config(self.sys.cfg, scale)
            self._design[scale] = (d, np.linalg.inv(d.Gamma))
        return self._design[scale]

    def coefficients(self, lane: Lane):
        kc = (lane.h, lane.gamma_scale)
        if kc not in self._c:
            self._c[kc] = build_coefficients(self.design(lane.gamma_scale)[0], lane.h)
        kp = (lane.h, lane.tau)
        if kp not in self._pc:
            self._pc[kp] = build_plant_coefficients(self.sys.plant, lane.h, lane.tau)
        pc, m = self._pc[kp]
        return self._c[kc], pc, m, self.design(lane.gamma_scale)[1], n_samples(self.duration, lane.h)


def _check_lane(lane: Lane) -> None:
    for name in ("h", "tau", "gamma_scale"):
        v = getattr(lane, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise ValueError(f"lane {name} must be a finite number, got {v!r}")
    if not lane.h > 0.0:
        raise ValueError(f"lane sample period h must be > 0, got {lane.h!r}")
    if lane.tau < 0.0:
        raise ValueError(f"lane latency tau must be >= 0, got {lane.tau!r}")
    if not lane.gamma_scale > 0.0:
        raise ValueError(f"lane gamma_scale must be > 0 (Gamma must stay positive definite), got {lane.gamma_scale!r}")


def run_single(sys: System, h: float | None = None, tau: float | None = None, duration: float | None = None,
               gamma_scale: float = 1.0, eref: np.ndarray | None = None) -> SampledRun:
    """Run one config in process and record every sample.

    r_k is evaluated in the loop with ``command_value(kind, params, k * h)``,
    exactly as the controller process does.

    Parameters
    ----------
    sys : System
        From :func:`study.system.build_system`.
    h, tau, duration : float, optional
        Sample period, latency, horizon (s); default from the config.
    gamma_scale : float
        Multiplies Gamma (-).
    eref : (N+1, 2) ndarray, optional
        Reference tracking error at the samples t_k = k h (for the departure
        metric ``sup_dep_e``).
    """
    cfg = sys.cfg
    h = cfg.simulation.h if h is None else h
    tau = cfg.simulation.tau if tau is None else tau
    T = cfg.simulation.duration if duration is None else duration
    lane = Lane(h, tau, gamma_scale)
    _check_lane(lane)
    builder = _LaneBuilder(sys, T)
    c, pc, m, Ginv, N = builder.coefficients(lane)
    st = builder.st0.copy()
    x = np.array(cfg.plant.x0, dtype=float)
    line = np.zeros(m + 2)
    rec = np.full((N + 1, _NREC), np.nan)
    acc = np.zeros(ACC_SIZE)
    fin = np.zeros(7)
    ck, cp = sys.command.compile()
    use = eref is not None
    if use and eref.shape[0] < N + 1:
        raise ValueError(f"eref must have N + 1 = {N + 1} rows, got {eref.shape[0]}")
    er = np.ascontiguousarray(eref, dtype=np.float64) if use else np.zeros((1, 2))
    cnt = np.zeros(len(FX_COUNTERS))
    if builder.uses_fx(lane):
        apc, table, z0, m_lo, m_hi, W, ec, keys = builder.fx(lane)
        z = z0.copy()
        ring, aps, ev, tmp, gst = _fx_state(W)
        tj, tml, tal, tn = trace_arrays(sys.trace, N + 1)
        steps, div = _run_lane_fx(c, st, apc, table, z, ring, aps, ev, tmp, m_lo, m_hi, ec, keys, gst, tj, tml,
                                  tal, tn, ck, cp, np.zeros(1), False, N, h, sys.design.P, Ginv, sys.absb,
                                  sys.theta_star, cfg.limits.x_bound, cfg.limits.theta_bound, er, use, acc, fin,
                                  cnt, rec, True)
    else:
        steps, div = _run_lane(c, st, pc, x, line, m, ck, cp, np.zeros(1), False, N, h, sys.design.P, Ginv,
                               sys.absb, sys.theta_star, cfg.limits.x_bound, cfg.limits.theta_bound, er, use,
                               acc, fin, rec, True)
        n = int(steps)
        rec[:n, 11:13] = rec[:n, 2:4]
        rec[:n, 13] = 1.0
        ua = np.zeros(n)  # u_{k-m-1} acts just before t_k (u_j = 0 for j < 0)
        if n > m + 1:
            ua[m + 1:] = rec[: n - m - 1, 9]
        rec[:n, 14] = ua
    metrics = acc_finish(acc, fin[4:7], bool(div), int(steps), use)
    return SampledRun(rec, metrics, h, tau, dict(zip(FX_COUNTERS, (int(v) for v in cnt))))


def _fx_state(W: int, lanes: int | None = None):
    """Zeroed state of effects lanes: ring (seq -1: empty), applied [u, seq, stale], scratch, chains."""
    pre = () if lanes is None else (lanes,)
    ring = np.zeros(pre + (W, 4))
    ring[..., 3] = -1.0
    aps = np.zeros(pre + (3,))
    aps[..., 1] = -1.0
    return ring, aps, np.zeros(pre + (W, 2)), np.zeros(pre + (3 * NZ_MAX,)), np.zeros(pre + (2,))


def _balanced_blocks(cost: np.ndarray, n_threads: int) -> tuple[np.ndarray, list[int]]:
    """A lane order and its block bounds that give every thread about the same work.

    Dealing the lanes, most expensive first, in a snake over ``n_threads`` groups and
    concatenating the groups gives contiguous blocks of about the same total cost. Returns the
    order and the bounds ``[0, b1, ..., L]`` of its blocks. The order changes no lane's numbers.
    """
    L = cost.shape[0]
    if n_threads <= 1 or L <= 1:
        return np.arange(L), [0, L]
    n = min(n_threads, L)
    by_cost = np.argsort(-cost, kind="stable")
    groups: list[list[int]] = [[] for _ in range(n)]
    for pos, i in enumerate(by_cost):
        rnd, j = divmod(pos, n)
        groups[j if rnd % 2 == 0 else n - 1 - j].append(int(i))
    bounds = [0]
    for g in groups:
        bounds.append(bounds[-1] + len(g))
    return np.array([i for g in groups for i in g], dtype=np.int64), bounds


def run_batch(sys: System, lanes, duration: float | None = None,
              erefs: list[np.ndarray] | None = None, ref_index=None) -> BatchResult:
    """Run many configs at once (numba, parallel over lanes).

    Every lane gives the same numbers as :func:`run_single` with the same
    (h, tau, gamma_scale) and reference: the lane function is shared, and the
    r_k table holds the very doubles the in-loop command evaluation gives.

    Parameters
    ----------
    sys : System
        Base system (plant, command, design).
    lanes : sequence of Lane
        One per configuration.
    duration : float, optional
        Horizon (s); default from the config.
    erefs : list of (n_j, 2) ndarrays, optional
        Reference error trajectories; lane i uses ``erefs[ref_index[i]]``
        sampled on its own grid t_k = k h (``ref_index[i] = -1``: none).
    ref_index : sequence of int, optional
        Required with ``erefs``: one entry per lane.

    Returns
    -------
    BatchResult
        In the order of ``lanes``.
    """
    cfg = sys.cfg
    lanes = tuple(lanes)
    for ln in lanes:
        _check_lane(ln)
    T = cfg.simulation.duration if duration is None else duration
    L = len(lanes)
    if L == 0:
        return BatchResult((), (), np.zeros((0, 7)), np.zeros(0, dtype=np.int64))
    builder = _LaneBuilder(sys, T)
    C = np.zeros((L, NCOEF))
    PC = np.zeros((L, NPCOEF))
    ST = np.tile(builder.st0, (L, 1))
    GINV = np.zeros((L, 3, 3))
    M = np.zeros(L, dtype=np.int64)
    NN = np.zeros(L, dtype=np.int64)
    H = np.zeros(L)
    for i, ln in enumerate(lanes):
        c, pc, m, Ginv, N = builder.coefficients(ln)
        C[i], PC[i], GINV[i], M[i], NN[i], H[i] = c, pc, Ginv, m, N, ln.h
    # r_k tables, one row per distinct h (most-used h first, within the memory budget).
    ck, cp = sys.command.compile()
    hs, inv, counts = np.unique(H, return_inverse=True, return_counts=True)
    n_of_h = np.array([n_samples(T, float(v)) for v in hs], dtype=np.int64)
    rows: dict[int, int] = {}
    budget = RTAB_MAX_BYTES
    for u in np.argsort(-counts, kind="stable"):
        need = 8 * (int(n_of_h[u]) + 1)
        if need <= budget:
            rows[int(u)] = len(rows)
            budget -= need
    RTAB = np.zeros((max(1, len(rows)), (int(n_of_h.max()) + 1) if rows else 1))
    for u, q in rows.items():
        _command_table(ck, cp, float(hs[u]), int(n_of_h[u]), RTAB[q])
    RIDX = np.array([rows.get(int(u), -1) for u in inv], dtype=np.int64)
    LINE = np.zeros((L, int(M.max()) + 2))
    X = np.tile(np.array(cfg.plant.x0, dtype=float), (L, 1))
    if erefs:
        if ref_index is None or len(ref_index) != L:
            raise ValueError("ref_index must give one entry per lane when erefs are given")
        nmax = max(e.shape[0] for e in erefs)
        EREF = np.zeros((len(erefs), nmax, 2))
        for j, e in enumerate(erefs):
            EREF[j, : e.shape[0]] = e
        REFIDX = np.asarray(ref_index, dtype=np.int64)
        for i in range(L):
            j = REFIDX[i]
            if j >= 0 and erefs[j].shape[0] < NN[i] + 1:
                raise ValueError(f"erefs[{j}] has {erefs[j].shape[0]} rows, lane {i} needs N + 1 = {NN[i] + 1}")
    else:
        EREF = np.zeros((1, 1, 2))
        REFIDX = np.full(L, -1, dtype=np.int64)
    # Balance the two (or n) threads' blocks, then undo the permutation.
    order, bounds = _balanced_blocks(NN.astype(float), numba.get_num_threads())
    ACC = np.zeros((L, ACC_SIZE))
    FIN = np.zeros((L, 7))
    STEPS = np.zeros(L, dtype=np.int64)
    DIV = np.zeros(L, dtype=np.bool_)
    o = order
    acc_o, fin_o, steps_o, div_o = ACC[o], FIN[o], STEPS[o], DIV[o]
    if L == 1 or int(NN.sum()) + L < SERIAL_MAX_SAMPLES:
        bounds = [0, L]  # on the calling thread
    CNT = np.zeros((L, len(FX_COUNTERS)))
    if any(builder.uses_fx(ln) for ln in lanes):
        # every lane through the effects lane (a lane without effects gives the same numbers there)
        fx = [builder.fx(ln) for ln in lanes]
        W = max(f[5] for f in fx)
        APC = np.stack([f[0] for f in fx])
        tables: dict[int, int] = {}
        for f in fx:
            tables.setdefault(id(f[1]), len(tables))
        by_id = {id(f[1]): f[1] for f in fx}
        TABLES = np.zeros((len(tables), max(t.shape[0] for t in by_id.values()), (GAMMA_TERMS + 1) * NZ_MAX))
        for tid, q in tables.items():
            t = by_id[tid]
            TABLES[q, : t.shape[0], : t.shape[1]] = t
        TIDX = np.array([tables[id(f[1])] for f in fx], dtype=np.int64)
        Z = np.zeros((L, NZ_MAX))
        for i, f in enumerate(fx):
            Z[i, : f[2].shape[0]] = f[2]
        RING, APS, EV, TMP, GST = _fx_state(W, L)
        MLO = np.array([f[3] for f in fx], dtype=np.int64)
        MHI = np.array([f[4] for f in fx], dtype=np.int64)
        EC = np.stack([f[6] for f in fx])
        KEYS = np.stack([f[7] for f in fx])
        tj, tml, tal, tn = trace_arrays(sys.trace, int(NN.max()) + 1)
        z_o, ring_o, aps_o, cnt_o = Z[o], RING[o], APS[o], CNT[o]
        _over_blocks(_run_lanes_fx, bounds, C[o], ST[o], APC[o], TABLES, TIDX[o], z_o, ring_o, aps_o, EV[o],
                     TMP[o], MLO[o], MHI[o], EC[o], KEYS[o], GST[o], tj, tml, tal, tn, ck, cp, RTAB, RIDX[o], NN[o],
                     H[o], sys.design.P, GINV[o], sys.absb, sys.theta_star, cfg.limits.x_bound,
                     cfg.limits.theta_bound, EREF, REFIDX[o], acc_o, fin_o, cnt_o, steps_o, div_o)
        CNT[o] = cnt_o
    else:
        _over_blocks(_run_lanes, bounds, C[o], ST[o], PC[o], X[o], LINE[o], M[o], ck, cp, RTAB, RIDX[o], NN[o],
                     H[o], sys.design.P, GINV[o], sys.absb, sys.theta_star, cfg.limits.x_bound,
                     cfg.limits.theta_bound, EREF, REFIDX[o], acc_o, fin_o, steps_o, div_o)
    ACC[o], FIN[o], STEPS[o], DIV[o] = acc_o, fin_o, steps_o, div_o
    metrics = tuple(
        acc_finish(ACC[i], FIN[i, 4:7], bool(DIV[i]), int(STEPS[i]), REFIDX[i] >= 0) for i in range(L)
    )
    return BatchResult(lanes, metrics, FIN, STEPS, CNT.astype(np.int64))


# --------------------------------------------------------------------------- one-step analysis


@dataclass(frozen=True)
class OneStep:
    """The one-step Lyapunov analysis of docs/sampled_data.md along a recorded run.

    For k = 0..N-1 (tau = 0, no normalisation):
    ``V_k+1 - V_k = -h e_k'Q e_k + R_k`` with

    Attributes
    ----------
    R : (N,) ndarray
        Measured remainder ``V_k+1 - V_k + h e_k'Q e_k``.
    R_identity : (N,) ndarray
        The remainder from the exact identity (5 terms, eq. (R) of the doc).
    bound : (N,) ndarray
        The derived bound beta_k >= |R_k| (exact matrix norms), eq. (B).
    majorant : (N,) ndarray
        The explicit O(h^2) majorant h^2 C_k >= beta_k, eq. (C).
    leading : (N,) ndarray
        The leading term h^2 rho_k of R_k, eq. (L); R_k - h^2 rho_k = O(h^3).
    slack : (N,) ndarray
        Rounding allowance added to the comparison, 64 eps (|V_k| + |V_k+1|).
    h : float
        Sample period (s).
    """

    R: np.ndarray
    R_identity: np.ndarray
    bound: np.ndarray
    majorant: np.ndarray
    leading: np.ndarray
    slack: np.ndarray
    h: float

    @property
    def ratio(self) -> float:
        """max_k |R_k| / bound_k (<= 1 if the bound holds; how tight it is)."""
        return float(np.max(np.abs(self.R) / self.bound))


def one_step_remainder(sys: System, run: SampledRun) -> OneStep:
    """Measure the remainder R_k of the sampled V increment and evaluate its bounds.

    Parameters
    ----------
    sys : System
        The system ``run`` was made with (Gamma scale 1).
    run : SampledRun
        From :func:`run_single` with ``tau = 0`` that did not diverge.

    Notes
    -----
    Validation-side analysis (it uses theta* and the plant): see
    docs/sampled_data.md for the derivation and the notation.
    """
    from controller.design import B_INPUT
    from controller.zoh import zoh

    if run.tau != 0.0:
        raise ValueError(f"the one-step analysis is for tau = 0, got tau = {run.tau!r}")
    if run.metrics.diverged:
        raise ValueError("the one-step analysis needs a run that did not diverge")
    if sys.design.law.name != "plain":
        raise ValueError("the one-step analysis covers the plain law (adaptation.law = \"plain\"; "
                         f"got {sys.design.law.name!r}): docs/robust_laws.md gives the other laws' remainders")
    h = run.h
    d, p = sys.design, sys.plant
    P, Q, G, Am, B = d.P, d.Q, d.Gamma, d.Am, B_INPUT
    A = p.A
    b = p.b
    ts = sys.theta_star
    thx = ts[0:2]
    e = run.e
    th = run.theta
    x = run.x
    r = run.col("r")
    u = run.u
    V = run.V
    phi = np.column_stack([x, r])
    nu = np.einsum("ni,ni->n", th - ts, phi)
    s = e @ (P @ B)
    f = x @ A.T + np.outer(u, p.B)
    # Exact one-interval matrices (the one ZOH helper): F, g from (Am, B); M from the
    # augmented pair ([[Am, B thx'], [0, A]], [0; I]) whose held-input response is [M f; S(h) f].
    F, g = zoh(Am, B, h)
    Aaug = np.zeros((4, 4))
    Aaug[0:2, 0:2] = Am
    Aaug[0:2, 2:4] = np.outer(B, thx)
    Aaug[2:4, 2:4] = A
    Baug = np.zeros((4, 2))
    Baug[2:4, :] = np.eye(2)
    M = zoh(Aaug, Baug, h)[1][0:2, :]
    D1 = F.T @ P @ F - P + h * Q
    c2 = F.T @ P @ g - h * (P @ B)
    FPM = F.T @ P @ M
    eQe = np.einsum("ni,ij,nj->n", e, Q, e)
    phiGphi = np.einsum("ni,ij,nj->n", phi, G, phi)
    ek, nuk, fk, sk, pk = e[:-1], nu[:-1], f[:-1], s[:-1], phiGphi[:-1]
    R = V[1:] - V[:-1] + h * eQe[:-1]
    w = b * np.outer(nuk, g) - b * fk @ M.T
    R_id = (np.einsum("ni,ij,nj->n", ek, D1, ek) + 2.0 * b * nuk * (ek @ c2)
            - 2.0 * b * np.einsum("ni,ij,nj->n", ek, FPM, fk)
            + np.einsum("ni,ij,nj->n", w, P, w) + h * h * abs(b) * sk * sk * pk)
    n2 = lambda X: float(np.linalg.norm(X, 2))
    ne = np.linalg.norm(ek, axis=1)
    nf = np.linalg.norm(fk, axis=1)
    an = np.abs(nuk)
    lam = float(np.linalg.eigvalsh(P).max())
    ab = abs(b)
    bound = (n2(D1) * ne**2 + 2.0 * ab * an * ne * n2(c2.reshape(2, 1)) + 2.0 * ab * ne * n2(FPM) * nf
             + lam * b * b * (n2(g.reshape(2, 1)) * an + n2(M) * nf) ** 2 + h * h * ab * sk * sk * pk)
    km = math.exp(n2(Am) * h)
    kp = math.exp(n2(A) * h)
    tx = float(np.linalg.norm(thx))
    nP, nAm = n2(P), n2(Am)
    C = (0.5 * km**2 * n2(Am.T @ Q + Q @ Am) * ne**2 + 2.0 * ab * an * ne * nP * nAm * km * (km + 0.5)
         + ab * ne * km**2 * nP * kp * tx * nf + lam * b * b * km**2 * (an + 0.5 * h * kp * tx * nf) ** 2
         + ab * sk * sk * pk)
    rho = (-0.5 * np.einsum("ni,ij,nj->n", ek, Am.T @ Q + Q @ Am, ek)
           + 2.0 * b * nuk * (ek @ ((Am.T @ P + 0.5 * P @ Am) @ B)) - b * sk * (fk @ thx)
           + b * b * nuk**2 * float(B @ P @ B) + ab * sk * sk * pk)
    slack = 64.0 * np.finfo(float).eps * (np.abs(V[1:]) + np.abs(V[:-1]))
    return OneStep(R, R_id, bound + slack, h * h * C + slack, h * h * rho, slack, h)


__all__ += ["OneStep", "one_step_remainder"]
