"""The loop's clock: CLOCK_MONOTONIC read in compiled code, the busy-wait, and the phase that
keeps the loop's deadlines out of the platform's periodic stalls.

A virtualised CPU is taken from the guest for tens to hundreds of microseconds at every
timer interrupt: the guest kernel's tick (every 1/HZ s while the CPU is busy) and, on a
nested hypervisor, the host's own periodic work. Both are periodic on CLOCK_MONOTONIC, so a
loop with period h sees them at a fixed offset within its period when h and the source's
period are commensurate (1 ms against a 4 ms tick and a 10 ms host timer). A deadline that
lands inside such a stall is an overrun every few cycles; a deadline a few hundred
microseconds away from it never is. :func:`stall_probe` measures the stalls (a bare
clock-reading loop records every gap between two reads), and :func:`quiet_phase` folds them
modulo h and picks the deadline phase they hit least.

Everything here is pure: the probe reads the clock and nothing else, the phase choice is
arithmetic on the probe's record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core.extending import intrinsic

__all__ = ["monotonic_s", "spin_until", "stall_probe", "probe_buffer", "quiet_phase", "choose_phase", "PhaseChoice",
           "grid_start", "PROBE_S", "PROBE_THRESHOLD_S", "STALL_MARGIN_S", "PHASE_HI", "NOISE_HITS"]

#: Length of the start-up stall probe (s): 30 periods of a 10 ms host timer.
PROBE_S = 0.3
#: A gap between two clock reads longer than this is a stall (s). A clock read takes ~30 ns,
#: a tick on bare metal 1-5 us; on this VM's nested hypervisor 30-300 us.
PROBE_THRESHOLD_S = 10e-6
#: Guard band around each measured stall when scoring a phase (s): the onset jitters by a few
#: microseconds, the length by tens.
STALL_MARGIN_S = 50e-6
#: Latest deadline phase the aligned search considers, as a fraction of h: later phases cost
#: nearly a period of measurement age.
PHASE_HI = 0.9
#: Phases hit this many times more than the least-hit one still count as least hit: a periodic
#: source hits 30-75 times in a probe, a one-off preemption once or twice.
NOISE_HITS = 2


@intrinsic
def _monotonic_s(typingctx):
    """CLOCK_MONOTONIC in seconds (the clock of ``time.monotonic``), read in compiled code."""
    sig = types.float64()

    def codegen(context, builder, signature, args):
        i32, i64 = ir.IntType(32), ir.IntType(64)
        ts_t = ir.LiteralStructType([i64, i64])  # struct timespec on 64-bit Linux
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(i32, [i32, ts_t.as_pointer()]),
                                            "clock_gettime")
        ts = cgutils.alloca_once(builder, ts_t)
        builder.call(fn, [ir.Constant(i32, 1), ts])  # CLOCK_MONOTONIC = 1
        dbl = ir.DoubleType()
        sec = builder.sitofp(builder.load(cgutils.gep_inbounds(builder, ts, 0, 0)), dbl)
        nsec = builder.sitofp(builder.load(cgutils.gep_inbounds(builder, ts, 0, 1)), dbl)
        return builder.fadd(sec, builder.fmul(nsec, ir.Constant(dbl, 1e-9)))

    return sig, codegen


@njit(cache=True, nogil=True)
def monotonic_s():
    """``time.monotonic()`` from compiled code (s). Loop-safe."""
    return _monotonic_s()


@njit(cache=True, nogil=True)
def spin_until(deadline_s):
    """Busy-wait until ``time.monotonic() >= deadline_s`` with the interpreter lock released
    (the bus's delivery thread runs meanwhile). Loop-safe.

    Parameters
    ----------
    deadline_s : float
        Deadline on CLOCK_MONOTONIC (s).

    Returns
    -------
    float
        The first clock reading at or after the deadline (s).
    """
    now = _monotonic_s()
    while now < deadline_s:
        now = _monotonic_s()
    return now


@njit(cache=True, nogil=True)
def stall_probe(duration_s, threshold_s, out):
    """Read the clock back to back for ``duration_s`` and record every gap longer than
    ``threshold_s``. The interpreter lock is released: this measures the CPU, not Python.

    Parameters
    ----------
    duration_s : float
        How long to probe (s).
    threshold_s : float
        Shortest gap recorded (s).
    out : (n, 2) float64 ndarray
        Receives one row [start (s, CLOCK_MONOTONIC), length (s)] per gap;
        :func:`probe_buffer` sizes it so that it cannot fill.

    Returns
    -------
    int
        Rows written (at most ``out.shape[0]``).
    """
    t0 = _monotonic_s()
    prev = t0
    n = 0
    end = t0 + duration_s
    while prev < end:
        now = _monotonic_s()
        if now - prev > threshold_s and n < out.shape[0]:
            out[n, 0] = prev
            out[n, 1] = now - prev
            n += 1
        prev = now
    return n


def probe_buffer(duration_s: float = PROBE_S, threshold_s: float = PROBE_THRESHOLD_S) -> np.ndarray:
    """A record for :func:`stall_probe` that cannot fill: gaps longer than ``threshold_s`` fit
    at most ``duration_s / threshold_s`` times into the probe."""
    return np.zeros((int(duration_s / threshold_s) + 2, 2))


@dataclass(frozen=True)
class PhaseChoice:
    """The deadline phase chosen from a stall probe.

    Attributes
    ----------
    phase_s : float
        Deadline offset after the sample grid k h (s), in [lo, hi] of :func:`quiet_phase`.
    hits_per_s : float
        Stalls (of at least ``min_stall_s``) per second of the probe that covered a deadline
        at ``phase_s`` with the guard band: what the platform alone would make late at this
        phase.
    nominal_hits_per_s : float
        The same at the nominal phase, for comparison.
    stalls_per_s : float
        All stalls longer than the probe threshold, per second.
    stall_p50_s, stall_max_s : float
        Their median and longest length (s).
    """

    phase_s: float
    hits_per_s: float
    nominal_hits_per_s: float
    stalls_per_s: float
    stall_p50_s: float
    stall_max_s: float


def quiet_phase(stalls: np.ndarray, duration_s: float, h: float, lo: float, hi: float, nominal: float,
                min_stall_s: float = 30e-6, margin_s: float = STALL_MARGIN_S, clearance_s: float = 150e-6,
                resolution_s: float = 5e-6) -> PhaseChoice:
    """The deadline phase in ``[lo, hi] * h`` (after the grid k h) hit by the fewest stalls.

    Parameters
    ----------
    stalls : (n, 2) ndarray
        Rows [start (s), length (s)] from :func:`stall_probe`.
    duration_s : float
        Length of the probe (s), for the rates.
    h : float
        Loop period (s).
    lo, hi, nominal : float
        Search window and preferred phase, as fractions of h (0 <= lo <= nominal <= hi < 1).
    min_stall_s : float
        Stalls shorter than this (s) are left out of the score: they make a deadline late by
        less than this, which is jitter, not an overrun.
    margin_s : float
        Guard band added on both sides of every stall (s).
    clearance_s : float
        Among the phases hit least (within ``NOISE_HITS``), prefer those this far (s, at most
        h/4) from any phase hit more: a stall whose onset drifts by tens of microseconds then
        still misses.
    resolution_s : float
        Step of the phase search (s).

    Returns
    -------
    PhaseChoice
        The remaining ties go to the phase nearest ``nominal``; with no stalls, ``nominal``
        itself.
    """
    if not (0.0 <= lo <= nominal <= hi < 1.0):
        raise ValueError(f"need 0 <= lo <= nominal <= hi < 1, got {lo}, {nominal}, {hi}")
    if h <= 0.0 or duration_s <= 0.0:
        raise ValueError("h and duration_s must be positive")
    stalls = np.asarray(stalls, dtype=float).reshape(-1, 2)
    nb = max(1, int(round(h / resolution_s)))
    cover = np.zeros(nb + 1)  # difference array over the folded period
    for start, length in stalls:
        if length < min_stall_s:
            continue
        a = (start - margin_s) % h
        span = length + 2.0 * margin_s
        if span >= h:
            cover[0] += 1.0
            cover[nb] -= 1.0
            continue
        i0 = int(a / h * nb)
        i1 = int((a + span) / h * nb) + 1
        if i1 <= nb:
            cover[i0] += 1.0
            cover[i1] -= 1.0
        else:  # wraps past the end of the period
            cover[i0] += 1.0
            cover[nb] -= 1.0
            cover[0] += 1.0
            cover[i1 - nb] -= 1.0
    hits = np.cumsum(cover)[:nb]
    # the bins inside [lo, hi]; the nominal bin is one of them (clamped), never a wrapped 0
    i_lo = min(int(np.ceil(lo * nb - 1e-9)), nb - 1)
    i_hi = max(i_lo, min(int(np.floor(hi * nb + 1e-9)), nb - 1))
    idx = np.arange(i_lo, i_hi + 1)
    i_nom = min(max(int(np.floor(nominal * nb + 0.5)), i_lo), i_hi)
    tied = hits[idx].min() + NOISE_HITS  # hit at most this often: as good as the least-hit phase
    cand = idx[hits[idx] <= tied]
    worse = np.flatnonzero(hits > tied)
    if worse.size:
        # circular distance (bins) from each candidate to the nearest phase hit more
        ext = np.concatenate([worse - nb, worse, worse + nb])
        pos = np.searchsorted(ext, cand)
        dist = np.minimum(cand - ext[pos - 1], ext[pos] - cand)
        cap = max(1, int(min(clearance_s, h / 4.0) / h * nb))
        clear = np.minimum(dist, cap)
        cand = cand[clear == clear.max()]
    pick = cand[np.argmin(np.abs(cand - i_nom))]
    lengths = stalls[:, 1]
    return PhaseChoice(
        phase_s=float(pick / nb * h),
        hits_per_s=float(hits[pick] / duration_s),
        nominal_hits_per_s=float(hits[i_nom] / duration_s),
        stalls_per_s=float(len(stalls) / duration_s),
        stall_p50_s=float(np.median(lengths)) if lengths.size else 0.0,
        stall_max_s=float(lengths.max()) if lengths.size else 0.0,
    )


def choose_phase(h: float, phase: float, probe_s: float = PROBE_S) -> PhaseChoice:
    """Probe this CPU's stalls for ``probe_s`` (s) and choose the deadline phase in
    [``phase``, max(``phase``, PHASE_HI)] h (:func:`quiet_phase`); ``phase`` is also the nominal."""
    buf = probe_buffer(probe_s)
    n = stall_probe(probe_s, PROBE_THRESHOLD_S, buf)
    return quiet_phase(buf[:n], probe_s, h, phase, max(phase, PHASE_HI), phase)


def grid_start(now_s: float, h: float, lead_s: float) -> float:
    """The first sample instant of the grid k h on CLOCK_MONOTONIC at least ``lead_s`` after
    ``now_s``. The plant samples on this grid, so the controller knows where its samples fall
    without a handshake.

    Parameters
    ----------
    now_s : float
        Now, on CLOCK_MONOTONIC (s).
    h : float
        Grid step, the sample period (s).
    lead_s : float
        Least time from now to the instant returned (s).

    Returns
    -------
    float
        ``ceil((now_s + lead_s) / h) * h`` (s).
    """
    return float(np.ceil((now_s + lead_s) / h) * h)
