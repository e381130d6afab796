"""Monte Carlo sweeps of the loop under network, sensor and plant effects.

A grid point fixes h, tau and the effects' levels (jitter bound, measurement and actuation
loss rates, sensor noise); ``seeds`` replications run it with the seeds ``network.seed + i``,
i = 0..seeds - 1, so replication i of a point is exactly `dstr run` of that config with
``network.seed = network.seed + i``. Per point the sweep reports, over the seeds:

- ``diverged_fraction``, the analogue of Jitterbug's J = inf, with its Wilson 95 % interval;
- the mean and a 95 % interval (Student t) of the tail RMS of e1, the largest sampled
  increase of V and the gain error |theta_N - theta*|_inf, over the seeds that stayed bounded.

A stability boundary under randomness is where the diverged fraction crosses
:data:`DIVERGED_LIMIT` (5 %): :func:`boundary_tau_random` scans tau, then bisects between the
last point at or under the limit and the first over it. Every probe runs the same seeds (common
random numbers), so the fraction is a deterministic, piecewise-constant function of tau and the
bisection is well defined; its result is the largest tau probed at or under the limit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from itertools import product
from typing import Callable, Sequence

import numpy as np
from scipy import stats

from plant_sim.effects import Effects, Loss
from study.sampled import Lane, run_batch
from study.system import System, n_samples

__all__ = ["DIVERGED_LIMIT", "EffectPoint", "PointStats", "point_effects", "run_points", "grid_points",
           "boundary_tau_random", "boundary_h_random", "RandomBoundary", "wilson", "mean_ci", "MAX_MC_LANES"]

#: The diverged fraction above which a point counts as unstable (5 %).
DIVERGED_LIMIT = 0.05

#: Most lanes (grid points x seeds) one Monte Carlo sweep runs.
MAX_MC_LANES = 2_000_000


@dataclass(frozen=True)
class EffectPoint:
    """One point of a Monte Carlo grid: h, tau, jitter bound (s); loss rates (-); noise (state units).

    ``None`` keeps the config's setting of that effect; a number replaces it: jitter is then
    uniform on [0, jitter] (0: none), a loss rate is Bernoulli, and ``noise`` is the standard
    deviation of the noise on both states.
    """

    h: float
    tau: float
    jitter: float | None = None
    meas_loss: float | None = None
    act_loss: float | None = None
    noise: float | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def point_effects(base: Effects, p: EffectPoint, seed: int) -> Effects:
    """The effects of replication ``seed`` of point ``p`` (the config's effects, with the point's levels)."""
    fx = dataclasses.replace(base, seed=int(seed))
    if p.jitter is not None:
        fx = dataclasses.replace(fx, jitter_max=float(p.jitter))
    if p.meas_loss is not None:
        fx = dataclasses.replace(fx, meas_loss=Loss(p=float(p.meas_loss)))
    if p.act_loss is not None:
        fx = dataclasses.replace(fx, act_loss=Loss(p=float(p.act_loss)))
    if p.noise is not None:
        fx = dataclasses.replace(fx, noise_sigma=(float(p.noise), float(p.noise)))
    return fx


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score 95 % interval of a proportion k / n (defined for k = 0 and k = n too)."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1.0 + z * z / n
    c = (p + z * z / (2 * n)) / d
    w = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - w), min(1.0, c + w))


def mean_ci(v: Sequence[float]) -> tuple[float | None, float | None, float | None]:
    """(mean, low, high) with a Student-t 95 % interval; None where fewer values than needed."""
    a = np.asarray([x for x in v if x is not None and math.isfinite(x)], dtype=float)
    if a.size == 0:
        return (None, None, None)
    m = float(a.mean())
    if a.size < 2:
        return (m, None, None)
    half = float(stats.t.ppf(0.975, a.size - 1) * a.std(ddof=1) / math.sqrt(a.size))
    return (m, m - half, m + half)


@dataclass(frozen=True)
class PointStats:
    """What the seeds of one point gave (see the module docstring)."""

    point: EffectPoint
    seeds: int
    diverged: int
    tail_rms_e1: tuple
    max_dV: tuple
    gain_error: tuple
    counters: dict

    @property
    def diverged_fraction(self) -> float:
        return self.diverged / self.seeds

    def as_dict(self) -> dict:
        lo, hi = wilson(self.diverged, self.seeds)

        def triple(t):
            return {"mean": t[0], "ci95": [t[1], t[2]]}

        return {**self.point.as_dict(), "seeds": self.seeds, "diverged": self.diverged,
                "diverged_fraction": self.diverged_fraction, "diverged_fraction_ci95": [lo, hi],
                "tail_rms_e1": triple(self.tail_rms_e1), "max_dV": triple(self.max_dV),
                "gain_error": triple(self.gain_error), "counters_mean": self.counters}


def grid_points(hs, taus, jitters=(None,), meas_losses=(None,), act_losses=(None,), noises=(None,)) -> list[EffectPoint]:
    """Every combination, h-major (h, tau, jitter, meas loss, act loss, noise)."""
    return [EffectPoint(float(h), float(t), j, ml, al, n)
            for h, t, j, ml, al, n in product(hs, taus, jitters, meas_losses, act_losses, noises)]


def run_points(sys: System, points: Sequence[EffectPoint], seeds: int, duration: float,
               progress: Callable[[int], None] | None = None, lanes_per_batch: int = 4096,
               runner=None) -> list[PointStats]:
    """Run ``seeds`` replications of every point in process (batch lanes) and summarise them.

    Parameters
    ----------
    sys : System
        Base system (its effects are the base of every point's).
    points : sequence of EffectPoint
    seeds : int
        Replications per point (>= 1), seeds ``network.seed + i``.
    duration : float
        Horizon (s).
    progress : callable, optional
        Called with the planned samples of each batch when it is done.
    lanes_per_batch : int
        Lanes per :func:`study.sampled.run_batch` call (a Dask task runs one such block).
    runner : callable, optional
        ``runner(blocks) -> list of BatchResult``, to run the blocks elsewhere (Dask); default
        runs them here, one after the other.
    """
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds!r}")
    base = sys.effects
    s0 = int(base.seed)
    lanes = [Lane(p.h, p.tau, 1.0, point_effects(base, p, s0 + i)) for p in points for i in range(seeds)]
    if len(lanes) > MAX_MC_LANES:
        raise ValueError(f"{len(points)} points x {seeds} seeds = {len(lanes):,} runs exceed the limit of "
                         f"{MAX_MC_LANES:,}")
    blocks = [lanes[i:i + lanes_per_batch] for i in range(0, len(lanes), lanes_per_batch)]
    if runner is None:
        results = []
        for b in blocks:
            results.append(run_batch(sys, b, duration))
            if progress is not None:
                progress(sum(n_samples(duration, ln.h) + 1 for ln in b))
    else:
        results = runner(blocks)
    metrics = [m for r in results for m in r.metrics]
    counters = np.concatenate([r.counters for r in results]) if results else np.zeros((0, 3))
    ts = sys.theta_star
    out = []
    for j, p in enumerate(points):
        ms = metrics[j * seeds:(j + 1) * seeds]
        ok = [m for m in ms if not m.diverged]
        cnt = counters[j * seeds:(j + 1) * seeds].mean(axis=0) if seeds else np.zeros(3)
        out.append(PointStats(
            p, seeds, sum(m.diverged for m in ms),
            mean_ci([m.tail_rms_e1 for m in ok]), mean_ci([m.max_dV for m in ok]),
            mean_ci([float(np.max(np.abs(np.asarray(m.theta_final) - ts))) for m in ok]),
            {"meas_lost": float(cnt[0]), "act_lost": float(cnt[1]), "stale": float(cnt[2])}))
    return out


@dataclass(frozen=True)
class RandomBoundary:
    """The largest value of ``variable`` ("tau" at the point's h, or "h" at its tau) [s] at which
    at most 5 % of the seeds diverged (``value``), and the first value probed above the limit."""

    variable: str
    value: float | None
    first_over: float | None
    fraction_at: float | None
    fraction_over: float | None
    seeds: int
    probes: int
    point: EffectPoint

    @property
    def h(self) -> float:
        return self.value if self.variable == "h" else self.point.h

    @property
    def tau(self) -> float:
        return self.value if self.variable == "tau" else self.point.tau

    def as_dict(self) -> dict:
        fixed = "h" if self.variable == "tau" else "tau"
        return {"kind": f"{self.variable}_random", "variable": self.variable, self.variable: self.value,
                fixed: getattr(self.point, fixed), "first_over": self.first_over,
                "diverged_fraction_at": self.fraction_at, "diverged_fraction_over": self.fraction_over,
                "limit": DIVERGED_LIMIT, "seeds": self.seeds, "probes": self.probes, **{
                    k: v for k, v in self.point.as_dict().items() if k not in ("h", "tau")}}


def _bisect_random(sys: System, point: EffectPoint, variable: str, grid: np.ndarray, seeds: int, duration: float,
                   tol: float) -> RandomBoundary:
    """Scan ``variable`` over ``grid``, then bisect the first crossing of the 5 % limit."""
    probes = 0

    def frac(values) -> list[float]:
        nonlocal probes
        pts = [dataclasses.replace(point, **{variable: float(v)}) for v in values]
        probes += len(pts)
        return [s.diverged_fraction for s in run_points(sys, pts, seeds, duration)]

    fr = frac(grid)
    if fr[0] > DIVERGED_LIMIT:
        return RandomBoundary(variable, None, float(grid[0]), None, fr[0], seeds, probes, point)
    over = next((i for i, f in enumerate(fr) if f > DIVERGED_LIMIT), None)
    if over is None:
        return RandomBoundary(variable, float(grid[-1]), None, fr[-1], None, seeds, probes, point)
    lo, hi, f_lo, f_hi = float(grid[over - 1]), float(grid[over]), fr[over - 1], fr[over]
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        (f,) = frac([mid])
        if f > DIVERGED_LIMIT:
            hi, f_hi = mid, f
        else:
            lo, f_lo = mid, f
    return RandomBoundary(variable, lo, hi, f_lo, f_hi, seeds, probes, point)


def boundary_tau_random(sys: System, point: EffectPoint, seeds: int, duration: float, tau_max: float,
                        tol: float, n_scan: int = 32) -> RandomBoundary:
    """The tau boundary of ``point`` (its h and effect levels) under randomness.

    Scan tau on ``n_scan`` points of [0, tau_max], then bisect between the last scanned tau
    whose diverged fraction is <= 5 % and the first above it until the bracket is under
    ``tol`` (s). Each probe runs the same ``seeds`` (common random numbers).
    """
    return _bisect_random(sys, point, "tau", np.linspace(0.0, tau_max, n_scan), seeds, duration, tol)


def boundary_h_random(sys: System, point: EffectPoint, seeds: int, duration: float, h_min: float, h_max: float,
                      tol: float, n_scan: int = 32) -> RandomBoundary:
    """The h boundary of ``point`` (its tau and effect levels) under randomness: the same scan
    and bisection over h in [h_min, h_max]. Above the first crossing the fraction need not stay
    over the limit (the seed config has bounded islands of h); the first crossing is the boundary."""
    return _bisect_random(sys, point, "h", np.linspace(h_min, h_max, n_scan), seeds, duration, tol)
