"""The plant with its effects, integrated exactly: augmented states, arrivals, newest wins.

State z = [x1, x2, (ua, ua'), (dc), (ds, dcos)]: the plant, then the actuator dynamics
wa^2 / (s^2 + 2 za wa s + wa^2) (when wa > 0), then the input disturbance's exosystem
(dc = d0 when d0 != 0; ds = d1 sin(w_d t + phase), dcos = d1 cos(w_d t + phase) when
d1 != 0), so that

    x2' = -a0 x1 - a1 x2 + b (ua + d),    ua'' = wa^2 (v - ua) - 2 za wa ua'

with v the applied input (ua = v without actuator dynamics). Between samples z' = A z + B v
with v piecewise constant, so the state at t_k+1 is exact:

    z_k+1 = Phi z_k + sum over the pieces [o_a, o_b) of [Gamma(h - o_a) - Gamma(h - o_b)] v,

Gamma(s) = int_0^s expm(A r) dr B. Actuation j, sent at t_j, arrives at t_j + tau + j_j: in
interval k = j + m_j at offset o_j (the split of :func:`plant_sim.exact.split_delay`). The plant
applies an arrival only if it is newer than the input it applies (newest wins); a stale arrival
is dropped and counted; u = 0 before the first. Offsets 0 and delta (the split of tau itself)
use the matrices of :func:`controller.zoh.zoh_delayed`, so a run without jitter has the
arithmetic of :func:`plant_sim.exact.plant_step` exactly. Any other offset reads Gamma from a
table: ``ncell`` cells of width h / ncell, in each Gamma(s_i + b) = Gamma(s_i) + Phi(s_i)
sum_j A^j B b^(j+1) / (j+1)!, with ||A|| h / ncell <= 1/8 and 11 terms (remainder < 3e-18
relative); Gamma(s_i) and Phi(s_i) come from SciPy's expm.

Pure: no I/O, clock or logging. The numba functions are loop-safe (no allocation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from controller.jit import loop_safe
from controller.zoh import zoh, zoh_delayed
from plant_sim.effects import EC_AL, EC_ML, EC_TAL, EC_TML, Effects, actuate, draw_jitter, draw_lost, sense
from plant_sim.exact import split_delay
from plant_sim.plant import Plant

__all__ = ["NZ_MAX", "NAPC", "AugmentedPlant", "augment", "build_augmented", "ring_slots", "schedule",
           "advance", "GAMMA_TERMS", "MAX_CELLS", "A_OFF", "A_N", "A_M", "A_DELTA", "A_H"]

#: Most augmented states: plant 2, actuator 2, disturbance 3.
NZ_MAX = 7
#: Taylor terms of the Gamma table.
GAMMA_TERMS = 11
#: Most cells of a Gamma table (the jitter plant refuses an ||A|| h that would need more).
MAX_CELLS = 1 << 16

# Layout of the augmented plant's coefficient vector.
A_N = 0        # n, the states
A_M = 1        # whole-sample part m of tau
A_DELTA = 2    # fractional part delta of tau (s)
A_H = 3        # h (s)
A_NCELL = 4    # cells of the Gamma table (0: no table)
A_WCELL = 5    # cell width (s)
A_OFF = 8      # Phi (n x n, row-major), then G_old, G_new, Gh (n each)
NAPC = A_OFF + NZ_MAX * NZ_MAX + 3 * NZ_MAX


@dataclass(frozen=True)
class AugmentedPlant:
    """The augmented continuous plant: z' = A z + B v, z(0) = z0."""

    A: np.ndarray
    B: np.ndarray
    z0: np.ndarray

    @property
    def n(self) -> int:
        return int(self.A.shape[0])


def augment(plant: Plant, fx: Effects, x0) -> AugmentedPlant:
    """The plant with its actuator dynamics and disturbance exosystem as states."""
    n = 2 + (2 if fx.wa > 0.0 else 0) + (1 if fx.d0 != 0.0 else 0) + (2 if fx.d1 != 0.0 else 0)
    A = np.zeros((n, n))
    B = np.zeros(n)
    z0 = np.zeros(n)
    A[0:2, 0:2] = plant.A
    z0[0:2] = x0
    i = 2
    if fx.wa > 0.0:
        A[1, i] = plant.b  # the plant sees the actuator's output
        A[i, i + 1] = 1.0
        A[i + 1, i] = -fx.wa * fx.wa
        A[i + 1, i + 1] = -2.0 * fx.za * fx.wa
        B[i + 1] = fx.wa * fx.wa
        i += 2
    else:
        B[1] = plant.b
    if fx.d0 != 0.0:
        A[1, i] = plant.b
        z0[i] = fx.d0
        i += 1
    if fx.d1 != 0.0:
        A[1, i] = plant.b
        A[i, i + 1] = fx.w_d
        A[i + 1, i] = -fx.w_d
        z0[i] = fx.d1 * math.sin(fx.phase)
        z0[i + 1] = fx.d1 * math.cos(fx.phase)
    return AugmentedPlant(A, B, z0)


def ring_slots(h: float, tau: float, jitter_max: float) -> tuple[int, int, int]:
    """(m_lo, m_hi, W): actuation j arrives in an interval j + m with m_lo <= m <= m_hi, and a
    ring of W >= m_hi + 2 slots holds every actuation that may still arrive. W is a power of
    two, so that actuation j's slot is ``j & (W - 1)`` (an integer division for every
    arrival considered was a large part of what jitter costs a batch lane)."""
    m_lo, _ = split_delay(tau, h)
    m_hi, _ = split_delay(tau + jitter_max, h)
    m_hi += 1  # the split of tau + j is computed per actuation; one spare for its rounding
    return m_lo, m_hi, 1 << (m_hi + 1).bit_length()


def _gamma_table(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, float]:
    n = A.shape[0]
    norm = float(np.abs(A).sum(axis=0).max())
    ncell = max(1, int(math.ceil(8.0 * norm * h)))
    if ncell > MAX_CELLS:
        raise ValueError(f"the plant's ||A|| h = {norm * h:.3g} is too large for jittered arrivals (the exact "
                         f"Gamma table would need {ncell} cells, the limit is {MAX_CELLS}): lower h")
    w = h / ncell
    s = np.array([i * w for i in range(ncell)])
    M = np.zeros((ncell, n + 1, n + 1))
    M[:, :n, :n] = A[None] * s[:, None, None]
    M[:, :n, n] = B[None] * s[:, None]
    E = expm(M)
    table = np.zeros((ncell, GAMMA_TERMS + 1, n))
    AjB = B.copy()
    fact = 1.0
    for j in range(GAMMA_TERMS):
        fact *= j + 1
        table[:, j, :] = np.einsum("cij,j->ci", E[:, :n, :n], AjB) / fact
        AjB = A @ AjB
    table[:, GAMMA_TERMS, :] = E[:, :n, n]
    return table.reshape(ncell, -1), w


def build_augmented(ap: AugmentedPlant, h: float, tau: float, jitter: bool) -> tuple[np.ndarray, np.ndarray]:
    """The coefficient vector of :func:`advance`, and the Gamma table (a 1-row dummy without jitter)."""
    n = ap.n
    m, delta = split_delay(tau, h)
    Phi, G_old, G_new = zoh_delayed(ap.A, ap.B, h, delta)
    _, Gh = zoh(ap.A, ap.B, h)
    apc = np.zeros(NAPC)
    apc[A_N] = n
    apc[A_M] = m
    apc[A_DELTA] = delta
    apc[A_H] = h
    o = A_OFF
    apc[o: o + n * n] = Phi.ravel()
    o += NZ_MAX * NZ_MAX
    apc[o: o + n] = G_old
    apc[o + NZ_MAX: o + NZ_MAX + n] = G_new
    apc[o + 2 * NZ_MAX: o + 2 * NZ_MAX + n] = Gh
    if jitter:
        table, w = _gamma_table(ap.A, ap.B, h)
        apc[A_NCELL] = table.shape[0]
        apc[A_WCELL] = w
    else:
        table = np.zeros((1, (GAMMA_TERMS + 1) * n))
    return apc, table


@loop_safe(inline=True)
def schedule(apc: np.ndarray, ec: np.ndarray, ring: np.ndarray, k: int, u: float, jit: float) -> None:
    """Actuation k, value u, sent: put the input it applies and its arrival into the ring.

    ``jit`` >= 0 is its jitter (s). Ring rows: [applied value, arrival interval, offset (s), seq].
    """
    h = apc[A_H]
    s = k & (ring.shape[0] - 1)  # ring_slots: a power of two
    ring[s, 0] = actuate(ec, u)
    if jit == 0.0:
        ring[s, 1] = k + apc[A_M]
        ring[s, 2] = apc[A_DELTA]
    else:
        # the split of plant_sim.exact.split_delay, for tau + jit
        tot = apc[A_M] * h + apc[A_DELTA] + jit
        q = tot / h
        mm = math.floor(q + 1e-9)
        dd = tot - mm * h
        if dd < 1e-9 * h:
            dd = 0.0
        ring[s, 1] = k + mm
        ring[s, 2] = dd
    ring[s, 3] = k


@loop_safe(inline=True)
def _gamma(apc, table, sig, out, off):
    """out[off:off + n] = Gamma(h - sig) for an offset sig in [0, h] (exact special offsets first)."""
    n = int(apc[A_N])
    o = A_OFF + NZ_MAX * NZ_MAX
    if sig == 0.0:
        for i in range(n):
            out[off + i] = apc[o + 2 * NZ_MAX + i]
        return
    if sig == apc[A_DELTA]:
        for i in range(n):
            out[off + i] = apc[o + NZ_MAX + i]
        return
    s = apc[A_H] - sig
    if s <= 0.0:
        for i in range(n):
            out[off + i] = 0.0
        return
    w = apc[A_WCELL]
    nc = int(apc[A_NCELL])
    c = int(s / w)
    if c >= nc:
        c = nc - 1
    b = s - c * w
    T = GAMMA_TERMS
    for i in range(n):
        acc = table[c, (T - 1) * n + i]
        for j in range(T - 2, -1, -1):
            acc = table[c, j * n + i] + b * acc
        out[off + i] = table[c, T * n + i] + b * acc


@loop_safe(inline=True)
def advance(apc: np.ndarray, table: np.ndarray, z: np.ndarray, ring: np.ndarray, aps: np.ndarray, k: int,
            m_lo: int, m_hi: int, ev: np.ndarray, tmp: np.ndarray) -> None:
    """Integrate interval k, [t_k, t_k+1), exactly, applying the arrivals that fall in it.

    Parameters
    ----------
    apc, table : ndarray
        From :func:`build_augmented`.
    z : (n,) ndarray
        State at t_k, overwritten with the state at t_k+1.
    ring : (W, 4) ndarray
        From :func:`schedule`; a row whose seq is -1 holds nothing.
    aps : (3,) ndarray
        [applied value, its seq (-1: none yet), stale arrivals dropped], updated.
    m_lo, m_hi : int
        From :func:`ring_slots`.
    ev : (W, 2) ndarray
        Scratch: the interval's arrivals (offset, seq).
    tmp : (3 * n,) ndarray
        Scratch.
    """
    n = int(apc[A_N])
    mask = ring.shape[0] - 1  # ring_slots: a power of two
    og = A_OFF + NZ_MAX * NZ_MAX
    # Phi z
    for i in range(n):
        base = A_OFF + i * n
        acc = apc[base] * z[0]
        for q in range(1, n):
            acc += apc[base + q] * z[q]
        tmp[i] = acc
    cur = aps[0]
    delta = apc[A_DELTA]
    pos = 0.0
    have = False  # tmp[2n:3n] holds Gamma(h - pos)
    if apc[A_NCELL] == 0.0:
        # no jitter: the one actuation that can arrive in interval k is k - m, at delta
        j = k - m_lo
        s = j & mask
        if j >= 0 and ring[s, 3] == j and ring[s, 1] == k and j > aps[1]:
            for i in range(n):
                tmp[i] += apc[og + i] * cur  # G_old
            cur = ring[s, 0]
            aps[1] = j
            pos = delta
    else:
        ne = 0
        j0 = k - m_hi
        if j0 < 0:
            j0 = 0
        for j in range(j0, k - m_lo + 1):
            s = j & mask
            if ring[s, 3] == j and ring[s, 1] == k:
                o = ring[s, 2]
                # insertion by (offset, seq): at one instant the newer actuation comes last and wins
                p = ne
                while p > 0 and (ev[p - 1, 0] > o or (ev[p - 1, 0] == o and ev[p - 1, 1] > j)):
                    ev[p, 0] = ev[p - 1, 0]
                    ev[p, 1] = ev[p - 1, 1]
                    p -= 1
                ev[p, 0] = o
                ev[p, 1] = j
                ne += 1
        for e in range(ne):
            j = int(ev[e, 1])
            if j <= aps[1]:
                aps[2] += 1.0  # stale: an older actuation than the one applied
                continue
            o = ev[e, 0]
            v = ring[j & mask, 0]
            if pos == 0.0 and o == delta:
                for i in range(n):
                    tmp[i] += apc[og + i] * cur  # G_old
            else:
                if have:  # Gamma(h - pos) is the previous piece's end, in tmp[2n:3n]
                    for i in range(n):
                        tmp[n + i] = tmp[2 * n + i]
                else:
                    _gamma(apc, table, pos, tmp, n)
                _gamma(apc, table, o, tmp, 2 * n)
                have = True
                for i in range(n):
                    tmp[i] += (tmp[n + i] - tmp[2 * n + i]) * cur
            pos = o
            cur = v
            aps[1] = j
    if pos == delta:
        for i in range(n):
            tmp[i] += apc[og + NZ_MAX + i] * cur  # G_new
    elif pos == 0.0:
        for i in range(n):
            tmp[i] += apc[og + 2 * NZ_MAX + i] * cur  # Gh
    else:
        if not have:
            _gamma(apc, table, pos, tmp, 2 * n)
        for i in range(n):
            tmp[i] += tmp[2 * n + i] * cur
    aps[0] = cur
    for i in range(n):
        z[i] = tmp[i]

class EffectPlant:
    """The plant with its effects, one sample at a time: the plant simulator's side of
    :func:`study.sampled._run_lane_fx`, with the same compiled functions in the same order.

    Per sample k: :meth:`begin` (the loss draws of k; True: measurement k is lost), then
    :meth:`measure` (what the plant publishes) and :meth:`step` with actuation k, or
    :meth:`skip` when measurement k was lost. Loop-safe after construction.

    Parameters
    ----------
    plant : Plant
    fx : Effects
    trace : Trace or None
        Columns that replace the seeded draws (at least ``n`` rows).
    h, tau : float
        Sample period and latency (s).
    x0 : sequence of 2 floats
    n : int
        Samples the run may take (N + 1).
    """

    def __init__(self, plant: Plant, fx: Effects, trace, h: float, tau: float, x0, n: int) -> None:
        from plant_sim.effects import effect_coefficients, stream_keys, trace_arrays

        self.plant = plant
        self.fx = fx
        self.h = float(h)
        self.tau = float(tau)
        jmax = fx.jitter_max
        if trace is not None and trace.jitter_s is not None:
            jmax = float(np.max(trace.jitter_s, initial=0.0))
        ap = augment(plant, fx, x0)
        self.apc, self.table = build_augmented(ap, self.h, self.tau, jmax > 0.0)
        self.m_lo, self.m_hi, W = ring_slots(self.h, self.tau, jmax)
        self.ec = effect_coefficients(fx, trace)
        self.keys = stream_keys(fx.seed)
        self.tj, self.tml, self.tal, self.tn = trace_arrays(trace, n)
        self._z0 = ap.z0.copy()
        self.z = ap.z0.copy()
        self.x = self.z[0:2]  # a view: ExactPlant's attribute
        self.ring = np.zeros((W, 4))
        self.aps = np.zeros(3)
        self.ev = np.zeros((W, 2))
        self.tmp = np.zeros(3 * NZ_MAX)
        self.gst = np.zeros(2)
        self.flags = np.zeros(2, dtype=np.bool_)
        self.k = 0
        self.meas_lost = 0
        self.act_lost = 0
        self.reset()

    def reset(self) -> None:
        self.z[:] = self._z0
        self.ring[:] = 0.0
        self.ring[:, 3] = -1.0
        self.aps[:] = (0.0, -1.0, 0.0)
        self.gst[:] = 0.0
        self.k = 0
        self.meas_lost = 0
        self.act_lost = 0
        self._a_lost = False
        self._jit = 0.0

    def begin(self, k: int) -> bool:
        """Draw sample k's effects (call for k = 0, 1, ... in order); True if measurement k is lost."""
        m_lost, self._a_lost, self._jit = _begin(self.ec, self.keys, self.tml, self.tal, self.tj, k, self.gst)
        if m_lost:
            self.meas_lost += 1
        return m_lost

    def measure(self, k: int) -> tuple[float, float]:
        """The measurement the plant publishes at sample k (noise, then quantum)."""
        return sense(self.ec, self.keys, self.tn, k, self.z[0], self.z[1])

    def step(self, u_k: float) -> None:
        """Actuation k arrived at the plant: schedule it (unless sample k's draw lost it) and
        integrate interval k."""
        if self._a_lost:
            self.act_lost += 1
        else:
            schedule(self.apc, self.ec, self.ring, self.k, u_k, self._jit)
        self.skip()

    def finish(self, u_N: float) -> None:
        """Actuation N arrived: nothing to integrate (the run ends at t_N), but a loss of it is
        counted, as the in-process lane counts it."""
        if self._a_lost:
            self.act_lost += 1

    def skip(self) -> None:
        """Integrate interval k with no actuation k (measurement k was lost)."""
        advance(self.apc, self.table, self.z, self.ring, self.aps, self.k, self.m_lo, self.m_hi, self.ev, self.tmp)
        self.k += 1

    def applied(self) -> float:
        """The input acting on the plant just before the current sample (after the actuator)."""
        return float(self.aps[0])

    @property
    def stale(self) -> int:
        return int(self.aps[2])

    def counters(self) -> dict:
        """Effects counted so far: measurements and actuations lost, stale arrivals dropped."""
        return {"meas_lost": self.meas_lost, "act_lost": self.act_lost, "stale": self.stale}

    def warm_up(self) -> None:
        """Run every compiled function once on copies (compiles or loads them)."""
        z, ring, aps, gst = self.z.copy(), self.ring.copy(), self.aps.copy(), self.gst.copy()
        _begin(self.ec, self.keys, self.tml, self.tal, self.tj, 0, gst)
        self.measure(0)
        schedule(self.apc, self.ec, ring, 0, 0.0, 0.0)
        advance(self.apc, self.table, z, ring, aps, 0, self.m_lo, self.m_hi, self.ev.copy(), self.tmp.copy())


@loop_safe
def _begin(ec, keys, tml, tal, tj, k, gst):
    m_lost = draw_lost(ec, EC_ML, EC_TML, keys[1], tml, k, gst, 0)
    a_lost = draw_lost(ec, EC_AL, EC_TAL, keys[2], tal, k, gst, 1)
    return m_lost, a_lost, draw_jitter(ec, keys, tj, k)


__all__ += ["EffectPlant"]
