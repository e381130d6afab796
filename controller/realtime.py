"""The real-time controller loop: a deadline-driven fixed-step cycle, allocation-free.

Each cycle k: sleep to just before the absolute deadline t0 + k h, spin to
it, read the newest measurement (non-blocking), run one kernel step, send
the actuation and the telemetry, record the timing. Deadlines never drift
(they are computed from t0, not accumulated); a cycle that starts more than
``late_fraction * h`` late counts as an overrun, and cycles whose deadline
has already passed are skipped, not bunched (the ros2_control policy).
An overrun whose deadline passed while the loop was already waiting for it
is the platform's (the timer woke the loop late, or the CPU was taken from a
loop doing nothing but read the clock); the others are the loop's own (the
previous cycle ran long).

The deadlines sit at a phase after the plant's sample grid k h: the nominal
``phase_fraction * h``, or, with ``align_phase``, the phase in
[phase_fraction, 0.9] h that a start-up probe of the CPU's periodic stalls
(:mod:`controller.clock`) finds quiet. The loop thread stays on the CPU
it probed until the loop ends.

Loop hygiene: the garbage collector is frozen and disabled for the loop,
every buffer is allocated by :meth:`RealtimeController.__init__`, counters
are floats (CPython floats come from a free list; ints above 256 do not),
and frame decoding, the kernel and frame encoding run in one numba function
(:func:`rt_cycle_at`) writing into preallocated views. The only Python objects
created per cycle are floats; what the transport allocates is the
transport's (``bench/alloc.py`` measures both).
"""

from __future__ import annotations

import array
import gc
import math
import time

import ctypes
import dataclasses

import numpy as np
from numba import carray, njit, types
from numba.core.extending import intrinsic

from bus import layout as L
from controller.clock import PhaseChoice, choose_phase, grid_start, spin_until
from controller.command import Command, command_value
from controller.kernel import NCOEF, DirectSTR, kernel_step

__all__ = ["RealtimeController", "RealtimeResult", "rt_cycle_at", "address_of", "rt_stamp_header",
           "spin_until", "FrozenGC", "LOG_COLUMNS", "cycle_workspace"]

# The wire layout's one definition (kinds, version, sizes, word offsets), as compile-time constants.
_VERSION = L.VERSION
_KIND_MEAS = L.KIND_MEAS
_KIND_ACT = L.KIND_ACT
_KIND_TELE = L.KIND_TELE
_MS, _AS, _TS = L.MEAS_SIZE, L.ACT_SIZE, L.TELE_SIZE

# rt_cycle_at status codes
CYCLE_OK = 0
CYCLE_NO_DATA = 1
CYCLE_BAD_FRAME = 2
CYCLE_STALE = 3
CYCLE_DIVERGED = 4


@njit(cache=True, nogil=True)
def rt_stamp_header(u8, u16, u32, i64, kind, tag, seq, send_ns):
    """Write a frame header in place (loop-safe)."""
    u8[0] = kind
    u8[1] = _VERSION
    u16[L.HDR_U16_TAG] = tag
    u32[L.HDR_U32_SEQ] = seq
    i64[L.HDR_W_SEND_NS] = send_ns


# Workspace layout (float64): coefficients, loop memory, scalars, command parameters.
_WS_COEF = 0
_WS_MEM = _WS_COEF + NCOEF  # [last meas seq, overruns, skipped, cycles done, bad frames, reused]
_WS_H = _WS_MEM + 6
_WS_TAG = _WS_H + 1
_WS_THB = _WS_TAG + 1
_WS_CK = _WS_THB + 1
_WS_CP = _WS_CK + 1
def cycle_workspace(coef: np.ndarray, h: float, tag: int, theta_bound: float, kind: int,
                    params: np.ndarray) -> np.ndarray:
    """The workspace :func:`rt_cycle_at` reads: the kernel's coefficients, zeroed loop memory, h (s),
    the run tag, limits.theta_bound, the command's kind and parameters (the layout above)."""
    ws = np.zeros(_WS_CP + params.size)
    ws[_WS_COEF:_WS_COEF + NCOEF] = coef
    ws[_WS_H] = h
    ws[_WS_TAG] = float(tag)
    ws[_WS_THB] = theta_bound
    ws[_WS_CK] = float(kind)
    ws[_WS_CP:] = params
    return ws


# Columns of the cycle log (LOG_COLUMNS)
_LOG_N = 15


@intrinsic
def _ptr(typingctx, addr, dtype):
    """An integer address as a pointer to ``dtype`` (a number class such as ``np.float64``),
    for carray views of the loop's buffers."""
    elt = dtype.instance_type
    sig = types.CPointer(elt)(types.intp, dtype)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.CPointer(elt)))

    return sig, codegen


class FrozenGC:
    """Loop hygiene as a context manager: one collection, then the collector frozen and
    disabled inside; ``collections`` counts those that still happened inside (0 expected)."""

    __slots__ = ("collections", "_before")

    def __enter__(self) -> "FrozenGC":
        gc.collect()
        gc.freeze()
        gc.disable()
        self._before = _gc_collections()
        self.collections = 0
        return self

    def __exit__(self, *exc_info) -> None:
        self.collections = _gc_collections() - self._before
        gc.enable()
        gc.unfreeze()


def _gc_collections() -> int:
    return sum(s["collections"] for s in gc.get_stats())


def _stay_on_this_cpu() -> set | None:
    """Pin the calling thread to the CPU it runs on: the phase of a hypervisor's periodic stalls
    differs between CPUs, so the loop must stay where it was probed. Best effort; returns the
    CPU set it replaced (None: nothing changed)."""
    import os

    try:
        before = os.sched_getaffinity(0)
        if len(before) > 1:
            cpu = ctypes.CDLL(None, use_errno=True).sched_getcpu()
            if cpu >= 0:
                os.sched_setaffinity(0, {cpu})
                return before
    except (OSError, AttributeError):
        pass
    return None


def _restore_affinity(before: set | None) -> None:
    """Undo :func:`_stay_on_this_cpu` (an in-process caller gets its thread back as it was)."""
    import os

    if before:
        try:
            os.sched_setaffinity(0, before)
        except OSError:
            pass


def address_of(buf) -> int:
    """Address of a bytearray's or a C-contiguous float64 array's first byte (kept alive by the caller)."""
    if isinstance(buf, bytearray):
        return ctypes.addressof((ctypes.c_char * len(buf)).from_buffer(buf))
    if not (buf.flags.c_contiguous and buf.flags.writeable):
        raise ValueError("loop buffers must be C-contiguous and writeable")
    return int(buf.ctypes.data)


@njit(cache=True, nogil=True)
def rt_cycle_at(ws_addr, ws_n, st_addr, m_addr, a_addr, t_addr, log_addr, log_rows, m_len, kf, wall_s, late_s,
                prev_row, prev_step_s, prev_cycle_s):
    """One real-time cycle (:func:`_rt_cycle`) on buffers given by address.

    Calling a numba function with array arguments allocates a small
    MemInfo per array for arrays numba did not allocate; with addresses
    (int objects made once) and bytearray frames the call allocates nothing.
    """
    ws = carray(_ptr(ws_addr, np.float64), (ws_n,))
    st = carray(_ptr(st_addr, np.float64), (5,))
    frames_m = carray(_ptr(m_addr, np.uint8), (_MS,))
    frames_a = carray(_ptr(a_addr, np.uint8), (_AS,))
    frames_t = carray(_ptr(t_addr, np.uint8), (_TS,))
    LOG = carray(_ptr(log_addr, np.float64), (log_rows, _LOG_N))
    return _rt_cycle(ws, st, frames_m, frames_a, frames_t, m_len, LOG, kf, wall_s, late_s, prev_row, prev_step_s,
                     prev_cycle_s)


@njit(cache=True, nogil=True)
def _rt_cycle(ws, st, m_u8, a_u8, t_u8, m_len, LOG, kf, wall_s, late_s, prev_row, prev_step_s, prev_cycle_s):
    """Decode the newest measurement, step the kernel, encode the actuation and the telemetry.

    Parameters
    ----------
    ws : float64 ndarray
        Workspace: coefficients, loop memory [last measurement seq used,
        overruns, skipped, cycles done, bad frames, reused measurements],
        h (s), run tag, theta bound, command kind and parameters.
    st : (5,) ndarray
        Kernel state, advanced in place.
    m_u8, a_u8, t_u8 : uint8 ndarrays
        Measurement in, actuation and telemetry out (48, 48 and 64 bytes).
    m_len : int
        Length of the newest measurement frame (0: none yet).
    LOG : (n, 15) ndarray
        Row k % n receives [meas seq, wake late (s), measurement age (s), u, r,
        xm1, xm2, th1, th2, thr, x1, x2, -, wall time]; columns 12 and 14 of
        the previous stepped cycle's row its step time and cycle time (s). A log
        of fewer rows than cycles is a ring of the last n.
    kf : float
        Cycle index k.
    wall_s, late_s : float
        Wall-clock time now (s since the epoch), wake-up lateness (s).
    prev_row, prev_step_s, prev_cycle_s : float
        Row of the last cycle that stepped (negative: none yet; skipped and
        empty cycles in between have no row), and that cycle's step time (s)
        and whole time from wake-up to the last send (s), known only now.

    Returns
    -------
    int
        A CYCLE_* status. Loop-safe; nine arguments, so the call builds its
        argument tuple from CPython's free list.
    """
    mem = ws[_WS_MEM:_WS_MEM + 6]
    c = ws[_WS_COEF:_WS_COEF + NCOEF]
    h = ws[_WS_H]
    tag = int(ws[_WS_TAG])
    thb = ws[_WS_THB]
    ck = int(ws[_WS_CK])
    cp = ws[_WS_CP:]
    m_u16 = m_u8.view(np.uint16)
    m_u32 = m_u8.view(np.uint32)
    m_i64 = m_u8.view(np.int64)
    m_f64 = m_u8.view(np.float64)
    a_u16 = a_u8.view(np.uint16)
    a_u32 = a_u8.view(np.uint32)
    a_i64 = a_u8.view(np.int64)
    a_f64 = a_u8.view(np.float64)
    t_u16 = t_u8.view(np.uint16)
    t_u32 = t_u8.view(np.uint32)
    t_i64 = t_u8.view(np.int64)
    t_f64 = t_u8.view(np.float64)
    k = int(kf)
    rows = LOG.shape[0]
    row = k % rows  # a ring of the last `rows` cycles (k itself when the log holds every cycle)
    if prev_row >= 0.0:
        pr = int(prev_row) % rows
        LOG[pr, 12] = prev_step_s
        LOG[pr, 14] = prev_cycle_s
    if m_len != _MS or m_u8[0] != _KIND_MEAS or m_u8[1] != _VERSION or m_u16[L.HDR_U16_TAG] != tag:
        if m_len != 0:
            mem[4] += 1.0
            return CYCLE_BAD_FRAME
        return CYCLE_NO_DATA
    x1 = m_f64[L.MEAS_W_X1]
    x2 = m_f64[L.MEAS_W_X2]
    if not (math.isfinite(x1) and math.isfinite(x2) and math.isfinite(m_f64[L.MEAS_W_T])):
        mem[4] += 1.0
        return CYCLE_BAD_FRAME
    seq = float(m_u32[L.HDR_U32_SEQ])
    if seq <= mem[0] and mem[3] > 0.0:
        mem[5] += 1.0  # no newer measurement since the last cycle: used again, counted
    mem[0] = seq
    now_ns = wall_s * 1e9
    t = kf * h
    r = command_value(ck, cp, t)
    LOG[row, 0] = seq
    LOG[row, 1] = late_s
    LOG[row, 2] = (now_ns - float(m_i64[L.HDR_W_SEND_NS])) * 1e-9
    LOG[row, 4] = r
    xm1 = st[0]
    xm2 = st[1]
    th1 = st[2]
    th2 = st[3]
    thr = st[4]
    LOG[row, 5] = xm1
    LOG[row, 6] = xm2
    LOG[row, 7] = th1
    LOG[row, 8] = th2
    LOG[row, 9] = thr
    LOG[row, 10] = x1
    LOG[row, 11] = x2
    LOG[row, 13] = wall_s
    u = kernel_step(c, st, x1, x2, r)
    LOG[row, 3] = u
    mem[3] += 1.0
    bad = not (abs(st[2]) <= thb and abs(st[3]) <= thb and abs(st[4]) <= thb and math.isfinite(u))
    if bad:
        u = 0.0  # safe state
    send_ns = np.int64(now_ns)
    seq_out = np.uint32(k)
    rt_stamp_header(a_u8, a_u16, a_u32, a_i64, _KIND_ACT, tag, seq_out, send_ns)
    a_f64[L.ACT_W_T] = m_f64[L.MEAS_W_T]  # plant time of the measurement answered: the plant measures latency from it
    a_f64[L.ACT_W_U] = u
    a_i64[L.ACT_W_RECV_NS] = send_ns  # the controller took the measurement at its wake-up
    a_i64[L.ACT_W_STEP_NS] = np.int64(prev_step_s * 1e9)
    rt_stamp_header(t_u8, t_u16, t_u32, t_i64, _KIND_TELE, tag, seq_out, send_ns)
    t_f64[L.TELE_W_R] = r
    t_f64[L.TELE_W_XM1] = xm1
    t_f64[L.TELE_W_XM2] = xm2
    t_f64[L.TELE_W_TH1] = th1
    t_f64[L.TELE_W_TH2] = th2
    t_f64[L.TELE_W_THR] = thr
    if bad:
        return CYCLE_DIVERGED
    return CYCLE_OK


#: Columns of :attr:`RealtimeResult.log`.
LOG_COLUMNS = ("meas_seq", "wake_late_s", "meas_age_s", "u", "r", "xm1", "xm2", "th1", "th2", "thr", "x1", "x2",
               "step_s", "wall_s", "cycle_s")
assert len(LOG_COLUMNS) == _LOG_N


class RealtimeResult:
    """Per-cycle record of a real-time run (rows of cycles that ran; NaN rows were skipped).

    Row i of ``log`` is cycle ``log_first + i`` (0 unless a run until stopped wrapped its
    window); ``ran`` lists the cycles that stepped and sent their actuation and telemetry
    (seq = cycle), as inclusive ranges ``[[lo, hi], ...]`` over the whole run.
    """

    __slots__ = ("status", "message", "log", "cycles", "overruns", "skipped", "bad_frames", "reused",
                 "gc_collections", "wall_s", "overruns_waiting", "phase_s", "probe", "log_first", "ran")

    def __init__(self, status, message, log, mem, gc_collections, wall_s, overruns_waiting=0.0, phase_s=None,
                 probe: PhaseChoice | None = None, log_first: int = 0, ran: list | None = None):
        self.log_first = int(log_first)
        self.ran = [] if ran is None else ran
        self.status = status
        self.message = message
        self.log = log
        self.cycles = int(mem[3])
        self.overruns = int(mem[1])
        self.skipped = int(mem[2])
        self.bad_frames = int(mem[4])
        self.reused = int(mem[5])
        self.gc_collections = gc_collections
        self.wall_s = wall_s
        #: overruns whose deadline passed while the loop was waiting for it (the platform's)
        self.overruns_waiting = int(overruns_waiting)
        #: deadline offset after the plant's sample grid k h (s)
        self.phase_s = phase_s
        #: the start-up stall probe, as a dict of PhaseChoice's fields (None: not aligned)
        self.probe = None if probe is None else dataclasses.asdict(probe)


class RealtimeController:
    """Deadline-driven controller loop.

    configure (this constructor: every buffer) -> :meth:`run` -> the caller closes the transport.

    Parameters
    ----------
    kernel : DirectSTR
        Configured regulator.
    command : Command
        r(t), evaluated on the controller's own clock at t_k = k h.
    transport : Transport
        Opened; subscribed to MEAS (and END). Needs ``poll_latest_into``.
    run_tag : int
        Run tag for the frames.
    n_cycles : int
        Cycles to run (N + 1).
    late_fraction : float
        A wake-up later than ``late_fraction * h`` is an overrun.
    timeout_periods : int
        Periods without a new measurement before the plant is declared lost.
    startup_timeout_s : float
        Longest wait for the first measurement (s).
    spin_s : float
        Sleep until this long before the deadline, then spin (s).
    theta_bound : float
        Divergence bound on the gains.
    phase : float
        Deadline offset after the plant's sample grid k h, as a fraction of h (the nominal
        phase, and the low end of the aligned search).
    align_phase : bool
        Probe the CPU's periodic stalls at start-up and put the deadlines at the quietest
        phase in [phase, max(phase, controller.clock.PHASE_HI)] h (:func:`controller.clock.choose_phase`),
        probed once the first measurement is in.
    window : int, optional
        Rows of the cycle log, a ring of the last ``window`` cycles; default
        ``n_cycles``, every cycle.
    until_stopped : bool
        A service run: a stop request (or the plant's END status 2) ends it as
        ``stopped``, its normal end.
    """

    def __init__(self, kernel: DirectSTR, command: Command, transport, run_tag: int, n_cycles: int,
                 late_fraction: float = 0.1, timeout_periods: int = 3, startup_timeout_s: float = 30.0,
                 spin_s: float = 2e-4, theta_bound: float = 1e6, phase: float = 0.5,
                 align_phase: bool = True, window: int | None = None, until_stopped: bool = False) -> None:
        from bus.transport import Channel

        self.kernel = kernel
        kernel.reset()
        self.kind, self.params = command.compile()
        self.tr = transport
        self.tag = int(run_tag)
        self.n = int(n_cycles)
        self.h = kernel.h
        self.late = float(late_fraction) * self.h
        self.timeout_periods = int(timeout_periods)
        self.startup_timeout_s = float(startup_timeout_s)
        self.spin_s = float(spin_s)
        self.thb = float(theta_bound)
        self.phase = float(phase)
        if not 0.0 <= self.phase < 1.0:
            raise ValueError(f"phase must be in [0, 1) (a fraction of h), got {phase!r}")
        self.align_phase = bool(align_phase)
        # every buffer of the loop, allocated once; frames are bytearrays because the transports
        # copy bytearray to bytearray without allocating (any other source is copied first)
        self.meas_buf = bytearray(_MS)
        self.act_buf = bytearray(_AS)
        self.tele_buf = bytearray(_TS)
        self.act_arr = np.frombuffer(self.act_buf, dtype=np.uint8)
        self.ws = cycle_workspace(kernel.coef, self.h, self.tag, self.thb, self.kind, self.params)
        self.mem = self.ws[_WS_MEM:_WS_MEM + 6]
        self.mem[0] = -1.0
        self.until_stopped = bool(until_stopped)
        self.W = self.n if window is None else min(int(window), self.n)
        self.log = np.full((self.W, len(LOG_COLUMNS)), np.nan)
        #: cycles that did not step, as flat (first, last) pairs of doubles (16 B a gap): appended
        #: only when a gap shows (a skip, a bad frame), never on the per-step path
        self.gaps = array.array("d")
        self.end_buf = bytearray(L.END_SIZE)
        # addresses for rt_cycle_at (the buffers above live as long as this object)
        self._addr = (address_of(self.ws), self.ws.size, address_of(self.kernel.state), address_of(self.meas_buf),
                      address_of(self.act_buf), address_of(self.tele_buf), address_of(self.log), self.W)
        self._ch_meas = Channel.MEAS
        self._ch_act = Channel.ACT
        self._ch_tele = Channel.TELE
        self._ch_end = Channel.END
        self._stop = False

    def request_stop(self) -> None:
        """Stop at the next cycle (signal handlers call this)."""
        self._stop = True

    def _wait_first(self) -> bool:
        end = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < end and not self._stop:
            if self.tr.poll_latest_into(self._ch_meas, self.meas_buf) == _MS:
                return True
            time.sleep(0.0005)
        return False

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) every numba function the loop and its start-up
        probe call, on copies, before the service is announced ready and the clock starts."""
        from controller.clock import PROBE_THRESHOLD_S, probe_buffer, stall_probe

        stall_probe(1e-4, PROBE_THRESHOLD_S, probe_buffer(1e-4))
        ws, st, log = self.ws.copy(), self.kernel.state.copy(), np.zeros((1, len(LOG_COLUMNS)))
        m, a, t = bytearray(_MS), bytearray(_AS), bytearray(_TS)
        mu = np.frombuffer(m, dtype=np.uint8)
        rt_stamp_header(mu, mu.view(np.uint16), mu.view(np.uint32), mu.view(np.int64), _KIND_MEAS, self.tag,
                        np.uint32(0), 0)
        rt_cycle_at(address_of(ws), ws.size, address_of(st), address_of(m), address_of(a), address_of(t),
                    address_of(log), 1, _MS, 0.0, time.time(), 0.0, 0.0, 0.0, 0.0)
        spin_until(0.0)

    def _choose_phase(self) -> tuple[float, PhaseChoice | None]:
        """The deadline offset after the grid k h (s), and the probe behind it (on this CPU:
        the caller keeps the thread here for the loop)."""
        if not self.align_phase:
            return self.phase * self.h, None
        choice = choose_phase(self.h, self.phase)
        return choice.phase_s, choice

    def _safe_state(self, kf: float) -> None:
        a = self.act_arr
        rt_stamp_header(a, a.view(np.uint16), a.view(np.uint32), a.view(np.int64), _KIND_ACT, self.tag,
                        np.uint32(int(kf)), int(time.time() * 1e9))
        a.view(np.float64)[L.ACT_W_U] = 0.0
        try:
            self.tr.send(self._ch_act, self.act_buf)
        except Exception:  # the bus may be gone: the safe state is best effort
            pass

    def run(self) -> RealtimeResult:
        """Run the loop; returns when all cycles ran, the plant is lost, or a stop was requested."""
        self.warm_up()
        if not self._wait_first():
            if self._stop:  # stopped before the first measurement came in: nothing was lost
                return RealtimeResult("stopped" if self.until_stopped else "interrupted",
                                      "controller stopped by signal before the first measurement", self.log,
                                      self.mem, 0, 0.0)
            return RealtimeResult("peer_lost", "controller: no measurement from the plant simulator within "
                                  f"{self.startup_timeout_s:g} s", self.log, self.mem, 0, 0.0)
        # probe once every process of the run is up (and off this CPU with run.isolate_cpu)
        before = _stay_on_this_cpu() if self.align_phase else None
        try:
            phase_s, probe = self._choose_phase()
            return self._loop(phase_s, probe)
        finally:
            _restore_affinity(before)

    def _loop(self, phase_s: float, probe: PhaseChoice | None) -> RealtimeResult:
        # loop-safe references: no attribute lookups that allocate inside the loop
        LOG, mem, h = self.log, self.mem, self.h
        gaps = self.gaps
        ws_a, ws_n, st_a, m_a, a_a, t_a, log_a, log_n = self._addr
        m_buf, a_buf, t_buf, end_buf = self.meas_buf, self.act_buf, self.tele_buf, self.end_buf
        poll, send = self.tr.poll_latest_into, self.tr.send
        ch_m, ch_a, ch_t, ch_e = self._ch_meas, self._ch_act, self._ch_tele, self._ch_end
        late_limit, spin = self.late, self.spin_s
        n_f = float(self.n)
        lost_after = float(self.timeout_periods)
        mono, wall, perf, sleep = time.monotonic, time.time, time.perf_counter, time.sleep
        status, message = "complete", ""
        # take what queued up during the probe before the clock starts; the first measurement
        # is in the buffer already
        m_len = poll(ch_m, m_buf) or 48
        with FrozenGC() as frozen:
            # the plant samples at k h on CLOCK_MONOTONIC: the first deadline is phase_s after
            # the next sample instant
            t0 = grid_start(mono(), h, 0.0) + phase_s
            start_wall = wall()
            kf = 0.0
            silent = 0.0
            prev_row = -1.0  # the last cycle that stepped, and its step and cycle times
            prev_step = 0.0
            prev_cycle = 0.0
            overruns = 0.0
            waiting = 0.0
            skipped = 0.0
            try:
                while kf < n_f:
                    if self._stop:
                        status = "stopped" if self.until_stopped else "interrupted"
                        message = "controller stopped by signal"
                        break
                    deadline = t0 + kf * h
                    now = mono()  # the loop is done with the previous cycle and starts to wait
                    if deadline - now > spin:
                        sleep(deadline - now - spin)
                    woke = spin_until(deadline)
                    late = woke - deadline
                    if late > late_limit:
                        overruns += 1.0  # Python floats: a numpy scalar read would allocate
                        if now < deadline:
                            waiting += 1.0  # passed while the loop slept or read the clock: the platform's
                        if late >= h:
                            # missed whole periods: skip to the current one, do not bunch
                            missed = late // h
                            if kf + missed >= n_f:
                                # past the run's last cycle: only the cycles of the run were skipped
                                skipped += n_f - kf
                                kf = n_f
                                break
                            skipped += missed
                            kf += missed
                            deadline = t0 + kf * h
                            late = woke - deadline
                    got = poll(ch_m, m_buf)
                    if got:
                        m_len = got
                        silent = 0.0
                    else:
                        silent += 1.0
                        if poll(ch_e, end_buf) == 24:
                            # the plant finished (or aborted) before our last cycle
                            if end_buf[16] == 2 and self.until_stopped:
                                status, message = "stopped", "controller: the plant simulator was stopped"
                            elif end_buf[16] != 0:
                                status, message = "plant_aborted", "controller: the plant simulator aborted the run"
                            break
                        if silent > lost_after:
                            status = "peer_lost"
                            message = (f"controller: lost the plant simulator: no measurement for "
                                       f"{self.timeout_periods} periods ({self.timeout_periods * h * 1e3:g} ms); "
                                       "output set to u = 0")
                            self._safe_state(kf)
                            break
                    ts = perf()
                    code = rt_cycle_at(ws_a, ws_n, st_a, m_a, a_a, t_a, log_a, log_n, m_len, kf, wall(), late,
                                       prev_row, prev_step, prev_cycle)
                    step = perf() - ts
                    if code == CYCLE_OK or code == CYCLE_DIVERGED:
                        send(ch_a, a_buf)
                        send(ch_t, t_buf)
                        if kf != prev_row + 1.0:
                            # cycles since the last that stepped did not (skipped, bad frame):
                            # kept for the log's completeness check; allocates only here
                            gaps.append(prev_row + 1.0)
                            gaps.append(kf - 1.0)
                        prev_row = kf
                        prev_step = step
                        prev_cycle = mono() - woke  # wake-up to the last send: poll, step, sends
                        if code == CYCLE_DIVERGED:
                            status = "diverged"
                            message = ("controller: gains passed limits.theta_bound or became non-finite; "
                                       "output set to u = 0")
                            break
                    kf += 1.0
            finally:
                mem[1] = overruns
                mem[2] = skipped
        wall_s = wall() - start_wall
        if prev_row >= 0.0:
            LOG[int(prev_row) % self.W, 12] = prev_step
            LOG[int(prev_row) % self.W, 14] = prev_cycle
        log, first, ran = self._window(int(prev_row) + 1)
        return RealtimeResult(status, message, log, mem, frozen.collections, wall_s, waiting, phase_s, probe,
                              first, ran)

    def _window(self, end: int) -> tuple[np.ndarray, int, list]:
        """After the loop: the cycle log in cycle order, its first cycle, and the ranges of the
        cycles that stepped, 0..end - 1 less the gaps. A ring row of a cycle that did not step
        still holds the cycle one window before it: cleared here, so every consumer reads
        NaN rows as cycles that did not run, as in a log that holds every cycle."""
        W, LOG = self.W, self.log
        ran, lo = [], 0
        g = self.gaps
        for j in range(0, len(g), 2):
            a, b = int(g[j]), int(g[j + 1])
            if a > lo:
                ran.append([lo, a - 1])
            lo = b + 1
            if end > W and b >= end - W:  # the gap reaches into the window: stale rows
                for c in range(max(a, end - W), b + 1):
                    LOG[c % W, :] = np.nan
        if end > lo:
            ran.append([lo, end - 1])
        if end <= W:
            return LOG, 0, ran
        return np.roll(LOG, -(end % W), axis=0), end - W, ran
