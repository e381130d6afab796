"""The loop's clock: the stall probe, the quiet-phase choice, the sample grid."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from controller.clock import grid_start, monotonic_s, quiet_phase, spin_until, stall_probe

H = 1e-3


def _periodic(phase_s: float, length_s: float, period_s: float, duration_s: float, t0: float = 1000.0):
    """Stall rows [start, length] of a source with the given phase on CLOCK_MONOTONIC."""
    k0 = np.ceil((t0 - phase_s) / period_s)
    starts = phase_s + period_s * np.arange(k0, k0 + duration_s / period_s)
    return np.column_stack([starts, np.full(starts.size, length_s)])


def _covered(phase_s: float, stalls: np.ndarray, margin_s: float) -> bool:
    off = (phase_s - (stalls[:, 0] - margin_s)) % H
    return bool(np.any(off <= stalls[:, 1] + 2 * margin_s))


def test_quiet_phase_avoids_a_tick_and_a_host_timer():
    """A 4 ms tick at 0.95 ms and a 10 ms host timer at 0.80 ms (mod 1 ms), as measured on this
    VM. The tick's guarded stall ends at 0.15 ms: the nominal 0.25 h is free, but only 0.1 ms
    clear of it, so the choice moves to the full clearance (0.30 ms); a nominal inside a stall
    moves out of it."""
    stalls = np.vstack([_periodic(3.95e-3, 150e-6, 4e-3, 0.3), _periodic(5.80e-3, 120e-6, 10e-3, 0.3)])
    c = quiet_phase(stalls, 0.3, H, 0.25, 0.9, 0.25)
    assert c.phase_s == pytest.approx(0.30e-3, abs=6e-6), c
    assert c.hits_per_s == 0.0 and c.nominal_hits_per_s == 0.0, c
    # nominal 0.85 h sits inside the host timer's stall: moved to the nearest clear phase in the window
    c = quiet_phase(stalls, 0.3, H, 0.25, 0.9, 0.85)
    assert c.nominal_hits_per_s == pytest.approx(100.0), c  # the host timer's, not the tick's
    assert c.hits_per_s == 0.0, c
    assert 0.25e-3 <= c.phase_s <= 0.9e-3, c
    assert not _covered(c.phase_s, stalls, 50e-6), c
    assert c.stalls_per_s == pytest.approx(len(stalls) / 0.3)
    assert c.stall_max_s == pytest.approx(150e-6)


def test_quiet_phase_prefers_clearance_and_handles_wraparound():
    # a stall crossing the period boundary: [0.95 h, 1.1 h) mod h
    stalls = _periodic(0.95e-3, 150e-6, H, 0.2)
    c = quiet_phase(stalls, 0.2, H, 0.0, 0.9, 0.0)
    assert c.nominal_hits_per_s == pytest.approx(1000.0, rel=0.01), c
    assert c.hits_per_s == 0.0 and not _covered(c.phase_s, stalls, 50e-6), c
    # at least the clearance (150 us) from the guarded stall [0.90, 1.15) h
    assert 0.15e-3 + 0.15e-3 - 1e-9 <= c.phase_s <= 0.9e-3 - 0.15e-3 + 1e-9, c


def test_quiet_phase_ignores_short_stalls_and_keeps_nominal_without_stalls():
    short = _periodic(0.3e-3, 20e-6, H, 0.2)
    c = quiet_phase(short, 0.2, H, 0.25, 0.9, 0.3)
    assert c.phase_s == pytest.approx(0.3e-3) and c.hits_per_s == 0.0, c
    c = quiet_phase(np.zeros((0, 2)), 0.2, H, 0.25, 0.9, 0.4)
    assert c.phase_s == pytest.approx(0.4e-3) and c.stalls_per_s == 0.0 and c.stall_max_s == 0.0, c
    # everything covered: the least-hit phase wins
    every = np.vstack([_periodic(p, 100e-6, H, 0.1) for p in np.arange(0.0, H, 100e-6)])
    every = np.vstack([every, _periodic(0.55e-3, 100e-6, H, 0.1)])  # one phase hit twice
    c = quiet_phase(every, 0.1, H, 0.0, 0.9, 0.5)
    assert c.hits_per_s > 0.0 and not (0.45e-3 < c.phase_s < 0.75e-3), c


@pytest.mark.parametrize("lo, hi, nominal, h, dur", [(0.5, 0.4, 0.45, H, 1.0), (0.2, 1.0, 0.3, H, 1.0),
                                                     (0.2, 0.9, 0.1, H, 1.0), (0.2, 0.9, 0.3, 0.0, 1.0),
                                                     (0.2, 0.9, 0.3, H, 0.0)])
def test_quiet_phase_rejects_bad_arguments(lo, hi, nominal, h, dur):
    with pytest.raises(ValueError):
        quiet_phase(np.zeros((0, 2)), dur, h, lo, hi, nominal)


def test_grid_start_is_on_the_grid_and_far_enough():
    for now in (0.0, 12.3456789, 20741.730512):
        for h in (1e-3, 2e-3, 0.05):
            g = grid_start(now, h, 0.05)
            assert g >= now + 0.05 - 1e-9 and g < now + 0.05 + h + 1e-9, (now, h, g)
            assert abs(g / h - round(g / h)) < 1e-6, (now, h, g)


def test_clock_matches_time_monotonic_and_spin_reaches_the_deadline():
    a = time.monotonic()
    b = monotonic_s()
    c = time.monotonic()
    assert a - 1e-6 <= b <= c + 1e-6
    d = time.monotonic() + 2e-3
    assert spin_until(d) >= d


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity")
def test_stall_probe_sees_a_thread_that_shares_its_cpu():
    """A busy process pinned to the probe's CPU takes it for scheduler slices (milliseconds):
    the probe must record those gaps, with starts inside the probe and lengths above threshold."""
    import select

    cpu = min(os.sched_getaffinity(0))
    busy = subprocess.Popen([sys.executable, "-c", f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\n"
                             "print('ready', flush=True)\n"
                             "end = time.monotonic() + 10\nwhile time.monotonic() < end: pass"],
                            stdout=subprocess.PIPE, text=True)
    keep = os.sched_getaffinity(0)
    try:
        # probe only once the other process spins on that CPU (its start-up may be slow here)
        assert select.select([busy.stdout], [], [], 30)[0], "the busy process did not start within 30 s"
        assert busy.stdout.readline().strip() == "ready"
        os.sched_setaffinity(0, {cpu})
        out = np.zeros((5000, 2))
        t0 = time.monotonic()
        n = stall_probe(0.3, 10e-6, out)
        t1 = time.monotonic()
    finally:
        os.sched_setaffinity(0, keep)
        busy.kill()
        busy.wait(5)
    rows = out[:n]
    assert n > 0, "no gap recorded while another process shared the CPU"
    assert rows[:, 1].max() > 1e-3, f"longest gap {rows[:, 1].max() * 1e6:.0f} us: the other process never ran?"
    assert np.all(rows[:, 1] > 10e-6)
    assert np.all((rows[:, 0] >= t0 - 1e-3) & (rows[:, 0] <= t1)), "gap starts outside the probe"
    assert np.all(np.diff(rows[:, 0]) > 0)


def test_one_stray_stall_does_not_move_the_phase():
    """A one-off preemption next to the nominal phase is noise, not a source: the phase stays;
    a periodic source there (30 hits in 0.3 s) moves it."""
    stray = np.array([[1000.00055, 40e-6]])
    c = quiet_phase(stray, 0.3, H, 0.5, 0.9, 0.5)
    assert c.phase_s == pytest.approx(0.5e-3), c
    periodic = _periodic(0.55e-3, 40e-6, 10e-3, 0.3)
    c = quiet_phase(periodic, 0.3, H, 0.5, 0.9, 0.5)
    assert c.phase_s > 0.5e-3 + 0.04e-3 and not _covered(c.phase_s, periodic, 50e-6), c


@pytest.mark.parametrize("nominal", [0.999, 1 / 3, 0.5])
def test_the_phase_stays_in_its_window(nominal):
    """Rounding the nominal phase to the search grid never wraps it to 0 or leaves the window."""
    for h in (1e-3, 1.005e-3, 7e-3):
        c = quiet_phase(np.zeros((0, 2)), 0.3, h, nominal, max(nominal, 0.9), nominal)
        # within one step of the search grid (5 us) of the window, and never a wrapped 0
        assert nominal * h - 5e-6 <= c.phase_s <= max(nominal, 0.9) * h + 5e-6, (h, c)
        assert c.phase_s < h, (h, c)
