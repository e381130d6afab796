"""Frozen-gain analysis: the sampled loop at theta = theta*, as a linear time-invariant system.

With the gains frozen at the ideal theta* (validation-only, :attr:`study.system.System.theta_star`)
and r = 0, the sampled loop of DESIGN.md ("The sampled-data loop") is linear and time-invariant:

    x_k+1 = Phi x_k + G_old v_{k-m-1} + G_new v_{k-m},     v_k = K x_k,   K = theta*_x,

where tau = m h + delta (0 <= delta < h, split as :func:`plant_sim.exact.split_delay` splits it)
and ``Phi, G_old, G_new`` come from the project's one ZOH helper
(:func:`controller.zoh.zoh_delayed`). ``v_k`` is the input the plant applies over
[t_k + tau, t_k+1 + tau). The lifted state is

    z_k = [x_k; v_{k-1}; v_{k-2}; ...; v_{k-m-1}]        (2 + m + 1 states),

and z_0 = [x_0; 0; ...; 0] is the convention u_j = 0 for j < 0.

Loss (DESIGN.md, "Network, sensor and plant effects"). A lost measurement k means the controller
sends no actuation k; a lost actuation k never arrives. Either way nothing arrives at t_k + tau,
and the plant keeps the input it is applying then. Without jitter the arrivals come in order, so
that input is v_{k-1}, the value of the newest *delivered* actuation before k -- not the input
acting at t_k (v_{k-m-1}, when tau >= h) and not u_{k-1} (which may itself have been lost). So

    v_k = K x_k  (delivered, probability q = (1 - p_m)(1 - p_a)),     v_k = v_{k-1}  (held),

two modes z_k+1 = A_i z_k chosen i.i.d. per sample: a Markov jump linear system whose second moment
X_k = E[z_k z_k'] obeys X_k+1 = q A_s X_k A_s' + (1 - q) A_h X_k A_h'. It is mean-square stable iff
rho(q kron(A_s, A_s) + (1 - q) kron(A_h, A_h)) < 1 (Jitterbug's criterion). With the gains
frozen, a lost measurement and a lost actuation do the same thing to the plant, so only q matters.

Pure numerics (NumPy, SciPy); no I/O. docs/frozen_gain.md writes the matrices out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_lyapunov
from scipy.optimize import brentq

from controller.zoh import zoh, zoh_delayed
from plant_sim.exact import split_delay

__all__ = [
    "FrozenLoop",
    "Crossing",
    "frozen_loop",
    "lifted_matrices",
    "lifted_matrix",
    "spectral_radius",
    "critical_eigenvalue",
    "boundary_h",
    "boundary_tau",
    "delivery_probability",
    "ms_operator",
    "ms_spectral_radius",
    "ms_margin",
    "ms_second_moment",
    "critical_loss",
]

#: Default scan of :func:`boundary_h`: (h_min, h_max) in s and points. It starts at 1 ms as the
#: sweep's boundary scans do, and has their 256 points (a resolution of 20 ms).
H_SCAN = (1.0e-3, 5.0, 256)
#: brentq tolerance of every boundary (s, or - for a probability).
XTOL = 1.0e-12


@dataclass(frozen=True, eq=False)
class FrozenLoop:
    """The plant and the frozen state-feedback gains.

    Attributes
    ----------
    A : (2, 2) ndarray
        Plant state matrix ``[[0, 1], [-a0, -a1]]`` (1/s, 1/s^2).
    Bb : (2,) ndarray
        Plant input matrix ``B b = [0, b]`` (state units per input unit per s^2).
    K : (2,) ndarray
        Frozen gains on x: ``u = K x`` (input units per state unit); theta*_x by default.
    """

    A: np.ndarray
    Bb: np.ndarray
    K: np.ndarray

    def with_gains(self, K) -> "FrozenLoop":
        """The same plant with other frozen gains: theta_x (2,) or theta (3,), e.g. an adaptive run's."""
        return FrozenLoop(self.A, self.Bb, np.asarray(K, dtype=float).ravel()[:2].copy())


def frozen_loop(sys, gains=None) -> FrozenLoop:
    """The frozen loop of a :class:`study.system.System`.

    Parameters
    ----------
    sys : System
        Its ``plant`` (a0, a1, b of the config's ``[plant]``) and ``theta_star``.
    gains : array_like, optional
        theta_x (2,) or theta (3,) to freeze at (the r gain is irrelevant at r = 0); default theta*.
    """
    th = sys.theta_star if gains is None else np.asarray(gains, dtype=float)
    return FrozenLoop(sys.plant.A, sys.plant.B, np.asarray(th, dtype=float)[:2].copy())


def _split(h: float, tau: float) -> tuple[int, float]:
    return split_delay(float(tau), float(h))


def _zoh_split(loop: FrozenLoop, h: float, delta: float, cache: dict | None):
    """(Phi, G_old, G_new) of one interval switching at ``delta``, by the project's ZOH helper."""
    key = (h, delta)
    if cache is not None and key in cache:
        return cache[key]
    if delta == 0.0:
        # zoh_delayed's own numbers at delta = 0 (G_old = Phi_rest Bd(0) = 0) with one exponential
        Phi, G_new = zoh(loop.A, loop.Bb, h)
        out = (Phi, np.zeros(2), G_new)
    else:
        out = zoh_delayed(loop.A, loop.Bb, h, delta)
    if cache is not None:
        cache[key] = out
    return out


def _parts(loop: FrozenLoop, h: float, tau: float, cache: dict | None = None):
    """(F, g, r_sent, r_held, m): A_i = F + g r_i' for the two modes (the v_k row is r_i' z)."""
    m, delta = _split(h, tau)
    Phi, G_old, G_new = _zoh_split(loop, h, delta, cache)
    n = 3 + m
    F = np.zeros((n, n))
    F[0:2, 0:2] = Phi
    # x_k+1 gains G_old v_{k-m-1} (slot m+1, index 2+m) and, for m >= 1, G_new v_{k-m} (slot m);
    # for m = 0 v_{k-m} is v_k itself, which goes through g below
    F[0:2, 2 + m] += G_old
    if m >= 1:
        F[0:2, 1 + m] += G_new
    # the delay line shifts: slot j+1 <- slot j
    F[3:n, 2:n - 1] = np.eye(m)
    g = np.zeros(n)
    g[2] = 1.0
    if m == 0:
        g[0:2] = G_new
    r_sent = np.zeros(n)
    r_sent[0:2] = loop.K
    r_held = np.zeros(n)
    r_held[2] = 1.0  # v_k = v_{k-1}: the newest delivered actuation
    return F, g, r_sent, r_held, m


def lifted_matrices(loop: FrozenLoop, h: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """The lifted one-sample maps of the two modes.

    Parameters
    ----------
    loop : FrozenLoop
    h : float
        Sample period (s), > 0.
    tau : float
        Total sensor-to-actuator latency (s), >= 0; any value (fractional, many samples).

    Returns
    -------
    A_sent, A_held : (3 + m, 3 + m) ndarray
        ``z_k+1 = A z_k`` with z = [x_k; v_{k-1}; ...; v_{k-m-1}], m = floor(tau / h): actuation k
        delivered (``v_k = K x_k``), or lost / not sent (``v_k = v_{k-1}``).
    """
    F, g, rs, rh, _ = _parts(loop, h, tau)
    return F + np.outer(g, rs), F + np.outer(g, rh)


def lifted_matrix(loop: FrozenLoop, h: float, tau: float, _cache: dict | None = None) -> np.ndarray:
    """The loss-free lifted closed-loop matrix (``A_sent`` of :func:`lifted_matrices`)."""
    F, g, rs, _, _ = _parts(loop, h, tau, _cache)
    return F + np.outer(g, rs)


def _rho(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def spectral_radius(loop: FrozenLoop, h: float, tau: float = 0.0, _cache: dict | None = None) -> float:
    """Spectral radius (-) of the loss-free lifted matrix: < 1 iff the frozen loop is stable.

    Cost: one eigenvalue problem of size 3 + floor(tau / h).
    """
    return _rho(lifted_matrix(loop, h, tau, _cache))


def critical_eigenvalue(loop: FrozenLoop, h: float, tau: float = 0.0) -> complex:
    """The eigenvalue of largest modulus of the loss-free lifted matrix; at a boundary its angle
    over h (rad/s) is the frequency at which the loop starts to oscillate."""
    ev = np.linalg.eigvals(lifted_matrix(loop, h, tau))
    return complex(ev[int(np.argmax(np.abs(ev)))])


# --------------------------------------------------------------------------- boundaries


@dataclass(frozen=True)
class Crossing:
    """Where a spectral radius first reaches 1 along a scan of one variable.

    Attributes
    ----------
    name : str
        ``"h_at_tau"``, ``"tau_at_h"`` or ``"loss"``.
    variable : str
        ``"h"`` (s), ``"tau"`` (s) or ``"p"`` (-, a loss probability).
    fixed : dict
        The other arguments (s, -).
    value : float or None
        The first crossing (brentq to ``xtol``); None if the scan never reached 1.
    stable_at_start : bool
        rho < 1 at the scan's first point (False: ``value`` is the scan's start).
    islands : tuple of (float, float)
        Scan intervals above ``value`` where rho < 1 again: non-empty means the stable set is not
        an interval (``value`` is still the first crossing).
    scan : tuple
        (start, end, points) of the scan.
    evaluations : int
        Spectral radii (or margins) computed, scan plus root-finding.
    rho_at_value : float or None
        The spectral radius at ``value`` (1 up to the tolerance).
    xtol : float
        Root-finding tolerance.
    note : str
        What the radius is (and what an open end means).
    """

    name: str
    variable: str
    fixed: dict
    value: float | None
    stable_at_start: bool
    islands: tuple
    scan: tuple
    evaluations: int
    rho_at_value: float | None
    xtol: float
    note: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def interval(self) -> bool:
        """The stable set seen by the scan is one interval ending at ``value``."""
        return self.stable_at_start and not self.islands

    def as_dict(self) -> dict:
        d = {"name": self.name, "variable": self.variable, **self.fixed, "value": self.value,
             "stable_at_start": self.stable_at_start, "interval": self.interval,
             "islands": [list(i) for i in self.islands], "scan": list(self.scan), "evaluations": self.evaluations,
             "rho_at_value": self.rho_at_value, "xtol": self.xtol, "note": self.note}
        d.update(self.extra)
        return d


def _first_crossing(f, pts: np.ndarray, xtol: float, stop_after: float | None = None):
    """Scan ``f`` (rho - 1) over ascending ``pts``, then brentq the first sign change.

    ``stop_after``: stop the scan once it is past ``stop_after`` times the first crossing (saves
    the expensive end of a tau scan). Returns (value, stable_at_start, islands, evaluations, scanned end).
    """
    vals = []
    first = None
    for i, p in enumerate(pts):
        v = f(float(p))
        vals.append(v)
        if first is None and v >= 0.0:
            first = i
        if first is not None and stop_after is not None and p > stop_after * pts[first] and i > first:
            break
    vals = np.array(vals)
    used = pts[: vals.size]
    evals = vals.size
    if first is None:
        return None, True, (), evals, float(used[-1])
    if first == 0:
        value = float(used[0])
    else:
        lo, hi = float(used[first - 1]), float(used[first])
        n = [0]

        def g(x):
            n[0] += 1
            return f(x)

        value = float(brentq(g, lo, hi, xtol=xtol, rtol=4 * np.finfo(float).eps, maxiter=200))
        evals += n[0]
    islands = []
    i = first
    while i < vals.size:
        if vals[i] < 0.0:
            j = i
            while j + 1 < vals.size and vals[j + 1] < 0.0:
                j += 1
            islands.append((float(used[i]), float(used[j])))
            i = j + 1
        else:
            i += 1
    return value, first != 0, tuple(islands), evals, float(used[-1])


def _at_crossing(loop: FrozenLoop, h: float, tau: float) -> dict:
    """The critical eigenvalue [re, im] and its |angle| / h (rad/s): pi / h for a real crossing at
    -1 (the input alternates sign every sample), 0 at +1, else the frequency of the growing oscillation."""
    lam = critical_eigenvalue(loop, h, tau)
    return {"eigenvalue": [lam.real, lam.imag], "omega": abs(float(np.angle(lam))) / h}


def boundary_h(loop: FrozenLoop, tau: float = 0.0, h_min: float = H_SCAN[0], h_max: float = H_SCAN[1],
               n_scan: int = H_SCAN[2], xtol: float = XTOL) -> Crossing:
    """Smallest h > 0 at which the frozen loop's spectral radius reaches 1, at latency ``tau``.

    rho -> 1 as h -> 0 (every eigenvalue tends to 1), so the scan starts at ``h_min`` (s) and the
    boundary is the first h >= h_min with rho >= 1: a linear scan of ``n_scan`` points on
    [h_min, h_max] (s) brackets it, brentq narrows it to ``xtol`` (s). The stable set need not be
    an interval: :attr:`Crossing.islands` lists the scan's stable stretches above the boundary,
    and ``value`` is the first crossing in any case.

    Returns
    -------
    Crossing
        ``value`` in s; ``extra`` the critical eigenvalue there ([re, im]) and its |angle| / h
        (``omega``, rad/s).
    """
    pts = np.linspace(h_min, h_max, int(n_scan))
    value, start, islands, evals, end = _first_crossing(lambda h: spectral_radius(loop, h, tau) - 1.0, pts, xtol)
    extra = {"eigenvalue": None, "omega": None} if value is None else _at_crossing(loop, value, tau)
    return Crossing("h_at_tau", "h", {"tau": float(tau)}, value, start, islands, (float(h_min), end, int(n_scan)),
                    evals, None if value is None else spectral_radius(loop, value, tau), xtol,
                    "spectral radius of the loss-free lifted matrix at the frozen gains", extra)


def boundary_tau(loop: FrozenLoop, h: float = 0.01, tau_max: float = 2.0, step: float | None = None,
                 xtol: float = XTOL, extend: float = 1.25) -> Crossing:
    """Smallest latency tau >= 0 at which the frozen loop's spectral radius reaches 1, at period ``h``.

    Scans tau = 0, step, 2 step, ... (default step = h: the whole-sample delays, which share one
    ZOH) and brentq-refines the first crossing to ``xtol`` (s) through fractional delays; rho is
    continuous in tau (as delta -> h the map tends to that of m + 1 samples, delta = 0). A step
    of h turns the delay's phase at the crossing frequency omega by omega h per point (0.026 rad
    for the seed loop at h = 10 ms), far finer than any stability switch. The scan stops at
    ``extend`` times the first crossing (or ``tau_max``, s): islands are looked for up to there.
    Each point is an eigenvalue problem of size 3 + floor(tau / h), so the cost grows like
    (tau / h)^4 over a scan.

    Returns
    -------
    Crossing
        ``value`` in s; ``extra`` the critical eigenvalue there ([re, im]) and its |angle| / h
        (``omega``, rad/s).
    """
    step = float(h) if step is None else float(step)
    if not (math.isfinite(step) and step > 0.0):
        raise ValueError(f"scan step must be finite and > 0 s, got {step!r}")
    pts = np.arange(0.0, tau_max + 0.5 * step, step)
    cache: dict = {}
    value, start, islands, evals, end = _first_crossing(lambda t: spectral_radius(loop, h, t, cache) - 1.0, pts,
                                                       xtol, stop_after=extend)
    extra = {"eigenvalue": None, "omega": None} if value is None else _at_crossing(loop, h, value)
    return Crossing("tau_at_h", "tau", {"h": float(h)}, value, start, islands, (0.0, end, int(pts.size)), evals,
                    None if value is None else spectral_radius(loop, h, value), xtol,
                    f"spectral radius of the loss-free lifted matrix at the frozen gains; islands looked for up "
                    f"to {end:g} s", extra)


# --------------------------------------------------------------------------- mean-square stability


def delivery_probability(p_meas: float, p_act: float) -> float:
    """q = (1 - p_m)(1 - p_a) (-): actuation k reaches the plant (i.i.d. Bernoulli losses)."""
    for name, p in (("p_meas", p_meas), ("p_act", p_act)):
        if not (isinstance(p, (int, float)) and math.isfinite(p) and 0.0 <= p <= 1.0):
            raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
    return (1.0 - p_meas) * (1.0 - p_act)


def ms_operator(loop: FrozenLoop, h: float, tau: float, p_meas: float = 0.0, p_act: float = 0.0) -> np.ndarray:
    """The second-moment matrix ``T = q kron(A_s, A_s) + (1 - q) kron(A_h, A_h)`` (Jitterbug's form).

    vec(X_k+1) = T vec(X_k) for X_k = E[z_k z_k'] (row-major vec). Size (3 + m)^2: for small m
    (tests, checks); :func:`ms_spectral_radius` gets its spectral radius without forming it.
    """
    q = delivery_probability(p_meas, p_act)
    As, Ah = lifted_matrices(loop, h, tau)
    return q * np.kron(As, As) + (1.0 - q) * np.kron(Ah, Ah)


def ms_second_moment(loop: FrozenLoop, h: float, tau: float, p_meas: float, p_act: float, X0,
                     steps: int) -> np.ndarray:
    """E[z_k z_k'] for k = 0..``steps`` from E[z_0 z_0'] = ``X0`` ((3 + m, 3 + m), state units^2).

    The recursion X_k+1 = q A_s X_k A_s' + (1 - q) A_h X_k A_h' (modes i.i.d. per sample, chosen
    independently of z_k). Returns an array (steps + 1, 3 + m, 3 + m).
    """
    q = delivery_probability(p_meas, p_act)
    As, Ah = lifted_matrices(loop, h, tau)
    out = np.empty((steps + 1,) + As.shape)
    X = np.asarray(X0, dtype=float)
    out[0] = X
    for k in range(steps):
        X = q * As @ X @ As.T + (1.0 - q) * Ah @ X @ Ah.T
        out[k + 1] = X
    return out


@dataclass(frozen=True, eq=False)
class _MSParts:
    """A_i = F + g r_i' of the two modes, so that
    E[A X A'] = Abar X Abar' + q (1 - q) (d'X d) g g' with Abar = F + g (q r_s + (1 - q) r_h)' and
    d = r_s - r_h: a Stein operator plus a rank-one positive term."""

    F: np.ndarray
    g: np.ndarray
    rs: np.ndarray
    rh: np.ndarray

    def at(self, q: float):
        Abar = self.F + np.outer(self.g, q * self.rs + (1.0 - q) * self.rh)
        return Abar, self.rs - self.rh, q * (1.0 - q)


def _ms_parts(loop: FrozenLoop, h: float, tau: float) -> _MSParts:
    F, g, rs, rh, _ = _parts(loop, h, tau)
    return _MSParts(F, g, rs, rh)


def _f(Abar, g, d, lam):
    """d' (lam I - S)^-1 (g g') d with S(X) = Abar X Abar', for lam > rho(S)."""
    s = math.sqrt(lam)
    W = solve_discrete_lyapunov(Abar / s, np.outer(g, g) / lam)
    return float(d @ W @ d)


def _margin(parts: _MSParts, q: float) -> float:
    Abar, d, s2 = parts.at(q)
    if _rho(Abar) >= 1.0:
        return math.inf
    return s2 * _f(Abar, parts.g, d, 1.0)


def ms_margin(loop: FrozenLoop, h: float, tau: float, p_meas: float = 0.0, p_act: float = 0.0) -> float:
    """The mean-square margin q (1 - q) d'W d (-), W = Abar W Abar' + g g'; inf if rho(Abar) >= 1.

    The loop is mean-square stable iff rho(Abar) < 1 and the margin is < 1: for the positive
    operator L = S + R (S the Stein operator of Abar, R the rank-one term), rho(L) < 1 iff
    rho(S) < 1 and rho(R (I - S)^-1) < 1, and R (I - S)^-1 has the single nonzero eigenvalue
    q (1 - q) d'W d. One Lyapunov equation of size 3 + m instead of an eigenproblem of size (3 + m)^2.
    """
    return _margin(_ms_parts(loop, h, tau), delivery_probability(p_meas, p_act))


def ms_spectral_radius(loop: FrozenLoop, h: float, tau: float, p_meas: float = 0.0, p_act: float = 0.0) -> float:
    """Spectral radius (-) of the second-moment operator: < 1 iff the loop is mean-square stable.

    Equal to rho(:func:`ms_operator`) (``tests/test_frozen.py`` checks it), computed without forming
    it: rho(L) = max(rho(S), lam*) with rho(S) = rho(Abar)^2 and lam* > rho(S) the root of
    q (1 - q) d'(lam I - S)^-1 (g g') d = 1. The left side decreases in lam (a series of positive
    terms), so there is at most one root; an eigenvalue lam > rho(S) of L must solve it (its
    eigenvector X has d'X d != 0), and rho(L) is an eigenvalue because L is positive.
    """
    parts = _ms_parts(loop, h, tau)
    Abar, d, s2 = parts.at(delivery_probability(p_meas, p_act))
    g = parts.g
    rs = _rho(Abar) ** 2
    if s2 == 0.0:
        return rs
    lo = rs * (1.0 + 1e-9) + 1e-300
    if s2 * _f(Abar, g, d, lo) <= 1.0:
        return rs
    hi = max(2.0 * lo, 1.0)
    while s2 * _f(Abar, g, d, hi) > 1.0:
        hi *= 2.0
    return float(brentq(lambda lam: s2 * _f(Abar, g, d, lam) - 1.0, lo, hi, xtol=1e-15, rtol=1e-14))


#: Loss probabilities scanned by :func:`critical_loss`: 1 - p geometric from 1 down to 1e-6 (dense
#: near p = 1, where a fast-sampled loop's critical loss lies), 160 points after p = 0.
LOSS_SCAN = np.concatenate([[0.0], 1.0 - np.geomspace(1.0 - 1e-6, 1e-6, 160)])


def critical_loss(loop: FrozenLoop, h: float, tau: float, direction: str = "meas", other: float = 0.0,
                  xtol: float = XTOL) -> Crossing:
    """Smallest i.i.d. loss probability at which the frozen loop stops being mean-square stable.

    Parameters
    ----------
    loop : FrozenLoop
    h, tau : float
        Sample period and latency (s).
    direction : {"meas", "act"}
        Which loss probability p varies; the other direction is held at ``other``. With the gains
        frozen both directions act through q = (1 - p_m)(1 - p_a) only, so they give the same
        critical p for the same ``other``.
    other : float
        The other direction's loss probability (-), < 1.
    xtol : float
        brentq tolerance on p (-).

    Notes
    -----
    The scan is :data:`LOSS_SCAN`; the root is found on log of :func:`ms_margin`, which is
    continuous where rho(Abar) < 1 and crosses 0 exactly where the spectral radius of the
    second-moment operator crosses 1. At p = 1 (every frame lost) the input is held for ever:
    rho = 1 exactly (a stable plant under a constant input), so ``value`` None means "mean-square
    stable for every p in the scan, up to 1 - 1e-6".

    Returns
    -------
    Crossing
        ``value`` is p (-); ``extra["q"]`` the critical delivery probability and
        ``extra["mean_interval"]`` h / q, the mean time between delivered actuations there (s).
    """
    if direction not in ("meas", "act"):
        raise ValueError(f"direction must be 'meas' or 'act', got {direction!r}")
    delivery_probability(other, 0.0)
    if other >= 1.0:
        raise ValueError("the other direction's loss must be < 1 (with every frame lost there is nothing to vary)")
    parts = _ms_parts(loop, h, tau)

    def q_of(p: float) -> float:
        return delivery_probability(p, other) if direction == "meas" else delivery_probability(other, p)

    def f(p: float) -> float:
        m = _margin(parts, q_of(p))
        if m == 0.0:
            return -1e3  # no loss: no second-moment term at all
        return min(math.log(m), 1e3)  # clipped where rho(Abar) >= 1 (margin inf)

    value, start, islands, evals, end = _first_crossing(f, LOSS_SCAN, xtol)
    extra: dict = {"q": None, "mean_interval": None}
    rho = None
    if value is not None:
        q = q_of(value)
        pm, pa = (value, other) if direction == "meas" else (other, value)
        extra = {"q": q, "mean_interval": h / q if q > 0.0 else None}
        rho = ms_spectral_radius(loop, h, tau, pm, pa)
    return Crossing("loss", "p", {"h": float(h), "tau": float(tau), "direction": direction, "other": float(other)},
                    value, start, islands, (0.0, end, int(LOSS_SCAN.size)), evals, rho, xtol,
                    "mean-square stability of the two-mode jump system (i.i.d. Bernoulli loss, the plant holds)",
                    extra)
