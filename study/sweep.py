"""Sweeps of the sampled-data loop over sample period h and latency tau.

What a sweep measures, per (h, tau) on the DESIGN's sampled-data convention:
the DESIGN's run metrics (:class:`study.metrics.Metrics`), and the departure
from the continuous theorem -- ``sup_dep_e`` = sup_k |e_k - e_c(t_k)|_inf and
``dep_theta`` = |theta_N - theta_c(t_N)|_inf, where the continuous closed loop
(tau = 0, h -> 0) is integrated once by ``solve_ivp`` DOP853 (rtol 1e-10,
atol 1e-12) and its dense output is evaluated on each h's own grid t_k = k h.

On top of the grid: fitted log-log orders of the departures (and of the
largest sampled increase of V) against h at tau = 0, and stability boundaries
found by a scan followed by bisection (:func:`boundary_h`, :func:`boundary_tau`,
:func:`boundary_h_dV`).

"Bounded" always means: over the horizon, every sample has finite |x| <=
``limits.x_bound`` and |theta| <= ``limits.theta_bound`` -- the runner's
``diverged`` flag, negated. It is a finite-horizon statement; near a boundary
growth is slow, so a longer horizon can only move a boundary down.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from study.metrics import Metrics
from study.continuous import simulate_continuous
from study.sampled import Lane, run_batch
from study.system import System, n_samples

__all__ = [
    "GridError",
    "REFERENCE_METHOD",
    "FIT_H_MAX",
    "N_SCAN",
    "ContinuousReference",
    "continuous_reference",
    "SweepRow",
    "run_grid",
    "Fit",
    "fit_order",
    "sweep_orders",
    "Boundary",
    "bisect",
    "boundary_h",
    "boundary_tau",
    "boundary_h_dV",
    "SweepResult",
    "run_sweep",
    "check_grid",
    "clean_json",
]

#: How the continuous reference is computed (reported in every sweep's JSON).
REFERENCE_METHOD = "solve_ivp DOP853 rtol=1e-10 atol=1e-12, dense output evaluated at t_k = k h"

#: Departure orders are fitted over tau = 0 runs with h <= FIT_H_MAX (s), the
#: asymptotic range (measured: local slopes 1.00-1.01 for h <= 16 ms, 1.06 at 64 ms).
FIT_H_MAX = 0.02

#: The max-dV exponent is fitted over tau = 0 runs with max_dV > 0, h <= FIT_DV_H_MAX (s)
#: and h >= 2 x the largest grid h with max_dV <= 0: right above that sign change the
#: -h e'Qe term still competes with the O(h^2) remainder and local slopes run to ~4.
FIT_DV_H_MAX = 0.1

#: Points of the linear scan that brackets a stability boundary before bisection.
#: Linear, because the resolution that matters is absolute: on the seed config the
#: tau = 0 h-boundary (0.4315 s) is followed by bounded islands ~0.007 s wide.
N_SCAN = 256

#: Points of the geometric scan of the V-decrease boundary (it lies near a few ms).
N_SCAN_DV = 64


# --------------------------------------------------------------------------- reference


@dataclass(frozen=True)
class ContinuousReference:
    """The continuous closed loop (the theorem's trajectory) as a dense function of t.

    Attributes
    ----------
    t_end : float
        Last time the integration covers (s).
    dense : callable
        ``dense(t) -> (7, n)`` states [x1, x2, xm1, xm2, th1, th2, thr].
    nfev : int
        Right-hand-side evaluations of the solver.
    """

    t_end: float
    dense: Callable
    nfev: int
    method: str = REFERENCE_METHOD

    def error_on_grid(self, h: float, N: int) -> np.ndarray:
        """e_c(k h) for k = 0..N, shape (N + 1, 2)."""
        t = np.arange(N + 1) * h
        if t[-1] > self.t_end * (1.0 + 1e-12):
            raise ValueError(f"reference covers t <= {self.t_end} s, grid needs {t[-1]} s")
        Z = self.dense(t)
        return np.ascontiguousarray((Z[0:2] - Z[2:4]).T)

    def theta_at(self, t: float) -> np.ndarray:
        """theta_c(t), shape (3,)."""
        return np.asarray(self.dense(float(t)))[4:7].copy()


def continuous_reference(sys: System, t_end: float) -> ContinuousReference:
    """Integrate the continuous closed loop on [0, t_end] with dense output.

    Uses :func:`study.continuous.simulate_continuous` (method ``"ivp"``), so the
    reference is the same 7-state system that ``dstr continuous`` integrates.
    Its interpolation error (~1e-9, the RK4/ivp agreement measured in
    tests/test_continuous.py) is five orders below the smallest departure fitted.
    """
    # Output grid of 1000 intervals ending exactly at t_end (the dense function is what we use).
    tr = simulate_continuous(sys, "ivp", duration=t_end, dt=t_end / 1000.0)
    return ContinuousReference(float(tr.t[-1]), tr.extra["dense"], int(tr.extra["nfev"]))



class GridError(ValueError):
    """A sweep grid or boundary setting that cannot be run (the message names the value)."""

# --------------------------------------------------------------------------- grid


def check_grid(hs: Sequence[float], taus: Sequence[float], duration: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Validate a sweep grid; return sorted, de-duplicated (h, tau) tuples.

    Raises
    ------
    GridError
        Empty list, non-finite value, h <= 0, tau < 0, h > duration, or duration <= 0.
    """
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0.0):
        raise GridError(f"sweep duration must be a finite number > 0 s, got {duration!r}")
    if len(hs) == 0:
        raise GridError("sweep h list must not be empty")
    if len(taus) == 0:
        raise GridError("sweep tau list must not be empty")
    for v in hs:
        if not math.isfinite(v) or not v > 0.0:
            raise GridError(f"sweep h values must be finite and > 0 s, got {v!r}")
        if v > duration:
            raise GridError(f"sweep h value {v!r} s exceeds the duration {duration!r} s")
    for v in taus:
        if not math.isfinite(v) or v < 0.0:
            raise GridError(f"sweep tau values must be finite and >= 0 s, got {v!r}")
    return tuple(sorted({float(v) for v in hs})), tuple(sorted({float(v) for v in taus}))


@dataclass(frozen=True)
class SweepRow:
    """One (h, tau) run of a sweep.

    Attributes
    ----------
    h, tau : float
        Sample period and latency (s).
    metrics : Metrics
        The run's figures (``sup_dep_e`` set when a reference was given).
    dep_theta : float or None
        |theta_N - theta_c(N h)|_inf; None if diverged or no reference.
    """

    h: float
    tau: float
    metrics: Metrics
    dep_theta: float | None = None

    def as_dict(self) -> dict:
        m = self.metrics
        return clean_json({
            "h": self.h,
            "tau": self.tau,
            "diverged": m.diverged,
            "tail_rms_e1": m.tail_rms_e1,
            "max_dV": m.max_dV,
            "sum_pos_dV": m.sum_pos_dV,
            "theta_final": m.theta_final,
            "steps": m.steps,
            "sup_dep_e": m.sup_dep_e,
            "dep_theta": self.dep_theta,
            "V0": m.V0,
            "VT": m.VT,
        })


def run_grid(sys: System, hs: Sequence[float], taus: Sequence[float], duration: float,
             ref: ContinuousReference | None = None, progress: Callable[[int], None] | None = None,
             n_chunks: int = 16) -> list[SweepRow]:
    """Run every (h, tau) of the grid; rows in h-major order.

    Parameters
    ----------
    sys : System
        Base system.
    hs, taus : sequence of float
        Sample periods and latencies (s).
    duration : float
        Horizon (s).
    ref : ContinuousReference, optional
        For the departure metrics.
    progress : callable, optional
        Called with the number of planned samples just completed (for a progress bar).
    n_chunks : int
        The grid is run in about this many batches, so that progress moves.
    """
    lanes = [Lane(float(h), float(t)) for h in hs for t in taus]
    Ns = {ln.h: n_samples(duration, ln.h) for ln in lanes}
    eref_of = {h: ref.error_on_grid(h, N) for h, N in Ns.items()} if ref is not None else {}
    # Strided chunks (lane j in chunk j % n): every chunk mixes all h, so chunks cost
    # about the same and each still has enough lanes to keep every thread busy.
    n = max(1, min(n_chunks, len(lanes)))
    metrics: list = [None] * len(lanes)
    finals: list = [None] * len(lanes)
    for c in range(n):
        idx = list(range(c, len(lanes), n))
        part = [lanes[j] for j in idx]
        erefs, eidx = None, None
        if ref is not None:
            hs_c = sorted({ln.h for ln in part})
            erefs = [eref_of[h] for h in hs_c]
            pos = {h: q for q, h in enumerate(hs_c)}
            eidx = [pos[ln.h] for ln in part]
        res = run_batch(sys, part, duration, erefs, eidx)
        for q, j in enumerate(idx):
            metrics[j] = res.metrics[q]
            finals[j] = res.final[q]
        if progress is not None:
            # planned samples (a diverged lane stops early but its share is done)
            progress(sum(Ns[ln.h] + 1 for ln in part))
    rows = []
    for ln, m, fin in zip(lanes, metrics, finals):
        dth = None
        if ref is not None and not m.diverged:
            th_c = ref.theta_at(Ns[ln.h] * ln.h)
            dth = float(np.max(np.abs(fin[4:7] - th_c)))
        rows.append(SweepRow(ln.h, ln.tau, m, dth))
    return rows


# --------------------------------------------------------------------------- orders


@dataclass(frozen=True)
class Fit:
    """A log-log least-squares fit y ~ coefficient * h**order.

    Attributes
    ----------
    quantity : str
        What was fitted.
    order : float
        Fitted slope (-).
    coefficient : float
        Prefactor (units of y per s**order).
    n : int
        Points used.
    h_min, h_max : float
        Range of h used (s).
    local : list of float
        Slopes between consecutive points, smallest h first.
    """

    quantity: str
    order: float
    coefficient: float
    n: int
    h_min: float
    h_max: float
    local: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return clean_json({"quantity": self.quantity, "order": self.order, "coefficient": self.coefficient,
                           "n": self.n, "h_min": self.h_min, "h_max": self.h_max, "local": self.local})


def fit_order(h: Sequence[float], y: Sequence[float], quantity: str = "y") -> Fit | None:
    """Fit log y = log C + p log h by least squares over the positive, finite points.

    Returns None when fewer than two distinct usable h remain.
    """
    h = np.asarray(h, dtype=float)
    y = np.asarray([np.nan if v is None else v for v in y], dtype=float)
    ok = np.isfinite(h) & np.isfinite(y) & (h > 0) & (y > 0)
    h, y = h[ok], y[ok]
    if np.unique(h).size < 2:
        return None
    o = np.argsort(h)
    h, y = h[o], y[o]
    lh, ly = np.log(h), np.log(y)
    p, c = np.polyfit(lh, ly, 1)
    local = [float(v) for v in np.diff(ly) / np.diff(lh)]
    return Fit(quantity, float(p), float(math.exp(c)), int(h.size), float(h[0]), float(h[-1]), local)


def sweep_orders(rows: Sequence[SweepRow], tau: float = 0.0, h_max: float = FIT_H_MAX,
                 dv_h_max: float = FIT_DV_H_MAX, h_dV: float | None = None) -> dict:
    """Fitted orders at latency ``tau`` (default 0): departures and the max increase of V.

    ``sup_dep_e`` and ``dep_theta`` are fitted over bounded runs with h <= h_max;
    if fewer than two such h exist, over the three smallest bounded h (then
    ``asymptotic`` is False). ``max_dV`` is fitted over runs with max_dV > 0,
    h <= dv_h_max and h >= 2 h_V, where h_V is ``h_dV`` (the bisected largest h
    with max_dV <= 0) if given, else the largest grid h with max_dV <= 0
    (see :data:`FIT_DV_H_MAX`).
    """
    sel = sorted((r for r in rows if r.tau == tau and not r.metrics.diverged), key=lambda r: r.h)
    out: dict = {"tau": tau, "h_max": h_max}
    small = [r for r in sel if r.h <= h_max]
    asym = len({r.h for r in small}) >= 2
    use = small if asym else sel[:3]
    out["asymptotic"] = asym
    for name, get in (("sup_dep_e", lambda r: r.metrics.sup_dep_e), ("dep_theta", lambda r: r.dep_theta)):
        f = fit_order([r.h for r in use], [get(r) for r in use], name)
        out[name] = None if f is None else f.as_dict()
    nonpos = [r.h for r in sel if r.metrics.max_dV is not None and r.metrics.max_dV <= 0.0]
    h_from = 2.0 * (h_dV if h_dV is not None else (max(nonpos) if nonpos else 0.0))
    dv = [r for r in sel if h_from <= r.h <= dv_h_max and r.metrics.max_dV is not None and r.metrics.max_dV > 0.0]
    f = fit_order([r.h for r in dv], [r.metrics.max_dV for r in dv], "max_dV")
    out["max_dV"] = None if f is None else f.as_dict()
    out["max_dV_nonpositive_h"] = nonpos
    out["max_dV_fit_h_from"] = h_from
    out["dv_h_max"] = dv_h_max
    return out


# --------------------------------------------------------------------------- boundaries


@dataclass(frozen=True)
class Boundary:
    """A stability (or V-decrease) boundary: the property holds at ``lo``, fails at ``hi``.

    Attributes
    ----------
    name : str
        ``"h_at_tau"``, ``"tau_at_h"`` or ``"h_dV_at_tau"``.
    variable : str
        The swept variable, ``"h"`` or ``"tau"``.
    fixed : float
        The other variable's value (s).
    lo, hi : float or None
        Largest value found where the property holds, smallest where it
        fails (s); ``hi - lo <= tol``. ``hi`` is None if nothing failed up to
        the scan's end, ``lo`` is None if the scan's first point already failed.
    tol : float
        Bisection tolerance (s).
    scan : tuple (start, stop, n)
        The bracketing scan (s, s, points).
    evaluations : int
        Runs made (scan plus bisection).
    monotone : bool
        Whether every scan point past the first failure also failed (if not,
        the property comes back above the boundary: ``lo`` is the largest value
        below which the scan saw no failure).
    criterion : str
        What "holds" means.
    duration : float
        Horizon of the runs (s).
    """

    name: str
    variable: str
    fixed: float
    lo: float | None
    hi: float | None
    tol: float
    scan: tuple
    evaluations: int
    monotone: bool
    criterion: str
    duration: float

    @property
    def found(self) -> bool:
        return self.lo is not None and self.hi is not None

    def as_dict(self) -> dict:
        return clean_json({
            "name": self.name, "variable": self.variable, "fixed": self.fixed,
            "bounded": self.lo, "fails": self.hi, "value": self.lo, "tol": self.tol, "found": self.found,
            "scan": list(self.scan), "evaluations": self.evaluations, "monotone_scan": self.monotone,
            "criterion": self.criterion, "duration": self.duration,
        })


def bisect(fails: Callable[[float], bool], lo: float, hi: float, tol: float) -> tuple[float, float, int]:
    """Shrink a bracket (``fails(lo)`` False, ``fails(hi)`` True) to ``hi - lo <= tol``.

    Returns ``(lo, hi, evaluations)``.
    """
    if not tol > 0.0:
        raise ValueError(f"bisection tolerance must be > 0, got {tol!r}")
    n = 0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        n += 1
        if fails(mid):
            hi = mid
        else:
            lo = mid
    return lo, hi, n


def _search(name: str, variable: str, fixed: float, points: np.ndarray, fails_many: Callable,
            tol: float, criterion: str, duration: float) -> Boundary:
    """Find where ``fails`` first turns True along ``points`` (ascending).

    1. one batch over ``points``; the first failure i brackets [points[i-1], points[i]];
    2. one batch over ``points.size - 1`` equally spaced interior points of that
       bracket, whose first failure tightens it;
    3. bisection to ``hi - lo <= tol``.

    So no failure was seen below ``lo`` at the scans' resolutions; ``monotone``
    reports whether the coarse scan also saw no recovery above ``hi``.
    """
    f = np.asarray(fails_many(points), dtype=bool)
    scan = (float(points[0]), float(points[-1]), int(points.size))
    if not f.any():
        return Boundary(name, variable, fixed, float(points[-1]), None, tol, scan, points.size, True,
                        criterion, duration)
    i = int(np.argmax(f))
    monotone = bool(f[i:].all())
    if i == 0:
        return Boundary(name, variable, fixed, None, float(points[0]), tol, scan, points.size, monotone,
                        criterion, duration)
    lo, hi = float(points[i - 1]), float(points[i])
    evals = points.size
    if hi - lo > tol:
        # A second, finer scan of the bracket, so that a failure island narrower
        # than the coarse spacing below the first failure is not skipped.
        fine = np.linspace(lo, hi, points.size + 1)[1:-1]
        ff = np.asarray(fails_many(fine), dtype=bool)
        evals += fine.size
        if ff.any():
            j = int(np.argmax(ff))
            hi = float(fine[j])
            lo = float(fine[j - 1]) if j > 0 else lo
    lo, hi, n = bisect(lambda v: bool(fails_many(np.array([v]))[0]), lo, hi, tol)
    return Boundary(name, variable, fixed, lo, hi, tol, scan, evals + n, monotone, criterion, duration)


_BOUNDED = "bounded: every sample finite with |x| <= limits.x_bound and |theta| <= limits.theta_bound"


def boundary_h(sys: System, tau: float, duration: float, tol: float,
               h_min: float = 1e-3, h_max: float | None = None, n_scan: int = N_SCAN) -> Boundary:
    """Largest h that stays bounded over the horizon at latency ``tau``.

    A linear scan of ``n_scan`` h values on [h_min, h_max] (default
    h_max = min(2 s, duration / 8)) brackets the first divergence, a second
    scan refines the bracket, bisection narrows it to ``tol``
    (see :func:`_search`).
    """
    h_max = min(2.0, duration / 8.0) if h_max is None else h_max
    pts = np.linspace(h_min, h_max, n_scan)

    def fails(hv: np.ndarray) -> np.ndarray:
        res = run_batch(sys, [Lane(float(v), tau) for v in hv], duration)
        return np.array([m.diverged for m in res.metrics])

    return _search("h_at_tau", "h", float(tau), pts, fails, tol, _BOUNDED, duration)


def boundary_tau(sys: System, h: float, duration: float, tol: float,
                 tau_max: float | None = None, n_scan: int = N_SCAN) -> Boundary:
    """Largest latency tau that stays bounded over the horizon at sample period ``h``.

    A linear scan of ``n_scan`` tau values on [0, tau_max] (default
    tau_max = min(2 s, duration / 8)) brackets the first divergence, a second
    scan refines the bracket, bisection narrows it to ``tol``.
    """
    tau_max = min(2.0, duration / 8.0) if tau_max is None else tau_max
    pts = np.linspace(0.0, tau_max, n_scan)

    def fails(tv: np.ndarray) -> np.ndarray:
        res = run_batch(sys, [Lane(h, float(v)) for v in tv], duration)
        return np.array([m.diverged for m in res.metrics])

    return _search("tau_at_h", "tau", float(h), pts, fails, tol, _BOUNDED, duration)


def boundary_h_dV(sys: System, tau: float, duration: float, tol: float,
                  h_min: float = 1e-4, h_max: float = 0.1, n_scan: int = N_SCAN_DV) -> Boundary:
    """Largest h at which the sampled V never increases: max_k (V_k+1 - V_k) <= 0.

    The sampled counterpart of the theorem's V' = -e'Qe <= 0. A geometric
    scan on [h_min, h_max] brackets the first h with an increase; a diverged
    run counts as a failure.
    """
    pts = np.geomspace(h_min, h_max, n_scan)

    def fails(hv: np.ndarray) -> np.ndarray:
        res = run_batch(sys, [Lane(float(v), tau) for v in hv], duration)
        return np.array([m.diverged or m.max_dV is None or m.max_dV > 0.0 for m in res.metrics])

    return _search("h_dV_at_tau", "h", float(tau), pts, fails, tol,
                   "max_k (V_k+1 - V_k) <= 0 over the horizon (and bounded)", duration)


# --------------------------------------------------------------------------- the whole sweep


@dataclass(frozen=True)
class SweepResult:
    """A finished sweep: the grid's rows, fitted orders, boundaries."""

    hs: tuple
    taus: tuple
    duration: float
    rows: list
    orders: dict
    boundaries: dict
    reference: dict
    timings: dict

    def row(self, h: float, tau: float) -> SweepRow:
        for r in self.rows:
            if r.h == h and r.tau == tau:
                return r
        raise KeyError((h, tau))

    def grid(self, key: str) -> np.ndarray:
        """(len(hs), len(taus)) array of a row field (NaN where None), for plots."""
        A = np.full((len(self.hs), len(self.taus)), np.nan)
        for r in self.rows:
            v = r.as_dict()[key]
            if v is not None:
                A[self.hs.index(r.h), self.taus.index(r.tau)] = float(v)
        return A

    def to_json(self) -> dict:
        return clean_json({
            "runs": [r.as_dict() for r in self.rows],
            "boundaries": {k: (None if v is None else v.as_dict()) for k, v in self.boundaries.items()},
            "orders": self.orders,
            "h": list(self.hs),
            "tau": list(self.taus),
            "duration": self.duration,
            "reference": self.reference,
            "timings_s": self.timings,
        })


def run_sweep(sys: System, hs: Sequence[float], taus: Sequence[float], duration: float, *,
              tol: float = 1e-4, tau_at_h: float | None = 0.01, h_at_tau: float | None = 0.0,
              boundaries: bool = True, progress: Callable[[int], None] | None = None) -> SweepResult:
    """Run a whole sweep: grid with departures, fitted orders, boundaries.

    Parameters
    ----------
    sys : System
        Base system (plant, design, command, limits).
    hs, taus : sequence of float
        Grid (s); validated by :func:`check_grid`.
    duration : float
        Horizon (s).
    tol : float
        Bisection tolerance of the boundaries (s).
    tau_at_h : float or None
        h (s) at which to find the largest bounded tau (None: skip).
    h_at_tau : float or None
        tau (s) at which to find the largest bounded h and the largest h with
        max dV <= 0 (None: skip).
    boundaries : bool
        Find the boundaries at all.
    progress : callable, optional
        Receives completed sample counts of the grid.
    """
    hs, taus = check_grid(hs, taus, duration)
    if not (math.isfinite(tol) and tol > 0.0):
        raise GridError(f"sweep.boundary_tol must be finite and > 0 s, got {tol!r}")
    if boundaries and tau_at_h is not None and not (math.isfinite(tau_at_h) and 0.0 < tau_at_h <= duration):
        raise GridError(f"sweep.boundary_tau_at_h must be a sample period in (0, duration] s, got {tau_at_h!r}")
    if boundaries and h_at_tau is not None and not (math.isfinite(h_at_tau) and h_at_tau >= 0.0):
        raise GridError(f"sweep.boundary_h_at_tau must be a latency >= 0 s, got {h_at_tau!r}")
    timings: dict = {}
    t0 = time.perf_counter()
    t_end = max(n_samples(duration, h) * h for h in hs)
    ref = continuous_reference(sys, t_end)
    timings["reference"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    rows = run_grid(sys, hs, taus, duration, ref, progress)
    timings["grid"] = time.perf_counter() - t1
    bnd: dict = {}
    t2 = time.perf_counter()
    if boundaries:
        if h_at_tau is not None:
            bnd["h_at_tau"] = boundary_h(sys, h_at_tau, duration, tol)
            bnd["h_dV_at_tau"] = boundary_h_dV(sys, h_at_tau, duration, tol)
        if tau_at_h is not None:
            bnd["tau_at_h"] = boundary_tau(sys, tau_at_h, duration, tol)
    timings["boundaries"] = time.perf_counter() - t2
    b_dV = bnd.get("h_dV_at_tau")
    h_dV = b_dV.lo if (b_dV is not None and b_dV.found and b_dV.fixed == 0.0) else None
    orders = sweep_orders(rows, 0.0, h_dV=h_dV) if 0.0 in taus else {}
    reference = {"method": ref.method, "t_end": ref.t_end, "nfev": ref.nfev,
                 "departure_norm": "max over components (inf-norm)"}
    return SweepResult(hs, taus, float(duration), rows, orders, bnd, reference, timings)


def clean_json(obj):
    """Recursively replace non-finite floats by None and NumPy scalars by Python ones."""
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj
