"""The real-time controller loop: a deadline-driven fixed-step cycle, allocation-free.

Each cycle k: sleep to just before the absolute deadline t0 + k h, spin to
it, read the newest measurement (non-blocking), run one kernel step, send
the actuation and the telemetry, record the timing. Deadlines never drift
(they are computed from t0, not accumulated); a cycle that starts more than
``late_fraction * h`` late counts as an overrun, and cycles whose deadline
has already passed are skipped, not bunched (the ros2_control policy).

Loop hygiene: the garbage collector is frozen and disabled for the loop,
every buffer is allocated by :meth:`RealtimeController.__init__`, counters
are floats (CPython floats come from a free list; ints above 256 do not),
and frame decoding, the kernel and frame encoding run in one numba function
(:func:`rt_cycle`) writing into preallocated views. The only Python objects
created per cycle are floats; what the transport allocates is the
transport's (``bench/alloc.py`` measures both).
"""

from __future__ import annotations

import gc
import math
import time

import ctypes

import numpy as np
from numba import carray, njit, types
from llvmlite import ir
from numba.core import cgutils
from numba.core.extending import intrinsic

from controller.command import Command, command_value
from controller.kernel import DirectSTR, kernel_step

__all__ = ["RealtimeController", "RealtimeResult", "rt_cycle", "rt_cycle_at", "address_of", "rt_stamp_header",
           "spin_until", "FrozenGC", "LOG_COLUMNS"]

_VERSION = 1
_KIND_MEAS = 1
_KIND_ACT = 2
_KIND_TELE = 3

# rt_cycle status codes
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
    u16[1] = tag
    u32[1] = seq
    i64[1] = send_ns


# Workspace layout (float64): coefficients, loop memory, scalars, command parameters.
_WS_COEF = 0
_WS_MEM = 20  # [last meas seq, overruns, skipped, cycles done, bad frames, reused]
_WS_H = 26
_WS_TAG = 27
_WS_THB = 28
_WS_CK = 29
_WS_CP = 30
# Frame area (uint8): measurement [0:48], actuation [48:96], telemetry [96:160].
_F_MEAS = 0
_F_ACT = 48
_F_TELE = 96
_F_SIZE = 160


@intrinsic
def _ptr(typingctx, addr, dtype):
    """An integer address as a pointer to ``dtype`` (a number class such as ``np.float64``),
    for carray views of the loop's buffers."""
    elt = dtype.instance_type
    sig = types.CPointer(elt)(types.intp, dtype)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.CPointer(elt)))

    return sig, codegen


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
def spin_until(deadline_s):
    """Busy-wait until ``time.monotonic() >= deadline_s`` with the interpreter lock released
    (the bus's delivery thread runs meanwhile); returns the time it saw (s). Loop-safe."""
    now = _monotonic_s()
    while now < deadline_s:
        now = _monotonic_s()
    return now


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


def address_of(buf) -> int:
    """Address of a bytearray's or a C-contiguous float64 array's first byte (kept alive by the caller)."""
    if isinstance(buf, bytearray):
        return ctypes.addressof((ctypes.c_char * len(buf)).from_buffer(buf))
    if not (buf.flags.c_contiguous and buf.flags.writeable):
        raise ValueError("loop buffers must be C-contiguous and writeable")
    return int(buf.ctypes.data)


@njit(cache=True, nogil=True)
def rt_cycle_at(ws_addr, ws_n, st_addr, m_addr, a_addr, t_addr, log_addr, log_rows, m_len, kf, wall_s, late_s,
                prev_step_s):
    """:func:`rt_cycle` on buffers given by address.

    Calling a numba function with array arguments allocates a small
    MemInfo per array for arrays numba did not allocate; with addresses
    (int objects made once) and bytearray frames the call allocates nothing.
    """
    ws = carray(_ptr(ws_addr, np.float64), (ws_n,))
    st = carray(_ptr(st_addr, np.float64), (5,))
    frames_m = carray(_ptr(m_addr, np.uint8), (48,))
    frames_a = carray(_ptr(a_addr, np.uint8), (48,))
    frames_t = carray(_ptr(t_addr, np.uint8), (64,))
    LOG = carray(_ptr(log_addr, np.float64), (log_rows, 14))
    return _rt_cycle(ws, st, frames_m, frames_a, frames_t, m_len, LOG, kf, wall_s, late_s, prev_step_s)


@njit(cache=True, nogil=True)
def rt_cycle(ws, st, frames, m_len, LOG, kf, wall_s, late_s, prev_step_s):
    """One cycle on a contiguous frame area ``frames`` = measurement, actuation, telemetry (160 bytes)."""
    return _rt_cycle(ws, st, frames[_F_MEAS:_F_MEAS + 48], frames[_F_ACT:_F_ACT + 48],
                     frames[_F_TELE:_F_TELE + 64], m_len, LOG, kf, wall_s, late_s, prev_step_s)


@njit(cache=True, nogil=True)
def _rt_cycle(ws, st, m_u8, a_u8, t_u8, m_len, LOG, kf, wall_s, late_s, prev_step_s):
    """Decode the newest measurement, step the kernel, encode the actuation and the telemetry.

    Parameters
    ----------
    ws : float64 ndarray
        Workspace: coefficients, loop memory [last measurement seq used,
        overruns, skipped, cycles done, bad frames, reused measurements],
        h (s), run tag, theta bound, command kind and parameters.
    st : (5,) ndarray
        Kernel state, advanced in place.
    frames : (160,) uint8 ndarray
        Measurement in, actuation and telemetry out.
    m_len : int
        Length of the newest measurement frame (0: none yet).
    LOG : (n, 13) ndarray
        Row k receives [meas seq, wake late (s), measurement age (s), u, r,
        xm1, xm2, th1, th2, thr, x1, x2]; column 12 of row k-1 the step time
        of the previous cycle (s).
    kf : float
        Cycle index k.
    wall_s, late_s, prev_step_s : float
        Wall-clock time now (s since the epoch), wake-up lateness (s),
        compute time of the previous cycle (s).

    Returns
    -------
    int
        A CYCLE_* status. Loop-safe; nine arguments, so the call builds its
        argument tuple from CPython's free list.
    """
    mem = ws[_WS_MEM:_WS_MEM + 6]
    c = ws[_WS_COEF:_WS_COEF + 20]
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
    if k > 0:
        LOG[k - 1, 12] = prev_step_s
    if m_len != 48 or m_u8[0] != _KIND_MEAS or m_u8[1] != _VERSION or m_u16[1] != tag:
        if m_len != 0:
            mem[4] += 1.0
            return CYCLE_BAD_FRAME
        return CYCLE_NO_DATA
    x1 = m_f64[3]
    x2 = m_f64[4]
    if not (math.isfinite(x1) and math.isfinite(x2) and math.isfinite(m_f64[2])):
        mem[4] += 1.0
        return CYCLE_BAD_FRAME
    seq = float(m_u32[1])
    if seq <= mem[0] and mem[3] > 0.0:
        mem[5] += 1.0  # no newer measurement since the last cycle: used again, counted
    mem[0] = seq
    now_ns = wall_s * 1e9
    t = kf * h
    r = command_value(ck, cp, t)
    LOG[k, 0] = seq
    LOG[k, 1] = late_s
    LOG[k, 2] = (now_ns - float(m_i64[1])) * 1e-9
    LOG[k, 4] = r
    xm1 = st[0]
    xm2 = st[1]
    th1 = st[2]
    th2 = st[3]
    thr = st[4]
    LOG[k, 5] = xm1
    LOG[k, 6] = xm2
    LOG[k, 7] = th1
    LOG[k, 8] = th2
    LOG[k, 9] = thr
    LOG[k, 10] = x1
    LOG[k, 11] = x2
    LOG[k, 13] = wall_s
    u = kernel_step(c, st, x1, x2, r)
    LOG[k, 3] = u
    mem[3] += 1.0
    bad = not (abs(st[2]) <= thb and abs(st[3]) <= thb and abs(st[4]) <= thb and math.isfinite(u))
    if bad:
        u = 0.0  # safe state
    send_ns = np.int64(now_ns)
    seq_out = np.uint32(k)
    rt_stamp_header(a_u8, a_u16, a_u32, a_i64, _KIND_ACT, tag, seq_out, send_ns)
    a_f64[2] = m_f64[2]  # plant time of the measurement answered: the plant measures latency from it
    a_f64[3] = u
    a_i64[4] = send_ns  # the controller took the measurement at its wake-up
    a_i64[5] = np.int64(prev_step_s * 1e9)
    rt_stamp_header(t_u8, t_u16, t_u32, t_i64, _KIND_TELE, tag, seq_out, send_ns)
    t_f64[2] = r
    t_f64[3] = xm1
    t_f64[4] = xm2
    t_f64[5] = th1
    t_f64[6] = th2
    t_f64[7] = thr
    if bad:
        return CYCLE_DIVERGED
    return CYCLE_OK


#: Columns of :attr:`RealtimeResult.log`.
LOG_COLUMNS = ("meas_seq", "wake_late_s", "meas_age_s", "u", "r", "xm1", "xm2", "th1", "th2", "thr", "x1", "x2",
               "step_s", "wall_s")


class RealtimeResult:
    """Per-cycle record of a real-time run (rows of cycles that ran; NaN rows were skipped)."""

    __slots__ = ("status", "message", "log", "cycles", "overruns", "skipped", "bad_frames", "reused",
                 "gc_collections", "wall_s")

    def __init__(self, status, message, log, mem, gc_collections, wall_s):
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
    """

    def __init__(self, kernel: DirectSTR, command: Command, transport, run_tag: int, n_cycles: int,
                 late_fraction: float = 0.1, timeout_periods: int = 3, startup_timeout_s: float = 30.0,
                 spin_s: float = 2e-4, theta_bound: float = 1e6, phase: float = 0.25) -> None:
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
        # every buffer of the loop, allocated once; frames are bytearrays because the transports
        # copy bytearray to bytearray without allocating (any other source is copied first)
        self.meas_buf = bytearray(48)
        self.act_buf = bytearray(48)
        self.tele_buf = bytearray(64)
        self.act_arr = np.frombuffer(self.act_buf, dtype=np.uint8)
        self.ws = np.zeros(_WS_CP + self.params.size)
        self.ws[_WS_COEF:_WS_COEF + 20] = kernel.coef
        self.ws[_WS_H] = self.h
        self.ws[_WS_TAG] = float(self.tag)
        self.ws[_WS_THB] = self.thb
        self.ws[_WS_CK] = float(self.kind)
        self.ws[_WS_CP:] = self.params
        self.mem = self.ws[_WS_MEM:_WS_MEM + 6]
        self.mem[0] = -1.0
        self.log = np.full((self.n, len(LOG_COLUMNS)), np.nan)
        self.end_buf = bytearray(24)
        # addresses for rt_cycle_at (the buffers above live as long as this object)
        self._addr = (address_of(self.ws), self.ws.size, address_of(self.kernel.state), address_of(self.meas_buf),
                      address_of(self.act_buf), address_of(self.tele_buf), address_of(self.log), self.n)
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
            if self.tr.poll_latest_into(self._ch_meas, self.meas_buf) == 48:
                return True
            time.sleep(0.0005)
        return False

    def _warm_up(self) -> None:
        # compile / load every numba function the loop calls, on copies, before the clock starts
        ws, st, log = self.ws.copy(), self.kernel.state.copy(), np.zeros((1, len(LOG_COLUMNS)))
        m, a, t = bytearray(48), bytearray(48), bytearray(64)
        mu = np.frombuffer(m, dtype=np.uint8)
        rt_stamp_header(mu, mu.view(np.uint16), mu.view(np.uint32), mu.view(np.int64), _KIND_MEAS, self.tag,
                        np.uint32(0), 0)
        rt_cycle_at(address_of(ws), ws.size, address_of(st), address_of(m), address_of(a), address_of(t),
                    address_of(log), 1, 48, 0.0, time.time(), 0.0, 0.0)
        spin_until(0.0)

    def _safe_state(self, kf: float) -> None:
        a = self.act_arr
        rt_stamp_header(a, a.view(np.uint16), a.view(np.uint32), a.view(np.int64), _KIND_ACT, self.tag,
                        np.uint32(int(kf)), int(time.time() * 1e9))
        a.view(np.float64)[3] = 0.0
        try:
            self.tr.send(self._ch_act, self.act_buf)
        except Exception:  # the bus may be gone: the safe state is best effort
            pass

    def run(self) -> RealtimeResult:
        """Run the loop; returns when all cycles ran, the plant is lost, or a stop was requested."""
        self._warm_up()
        if not self._wait_first():
            return RealtimeResult("peer_lost", "controller: no measurement from the plant simulator within "
                                  f"{self.startup_timeout_s:g} s", self.log, self.mem, 0, 0.0)
        # loop-safe references: no attribute lookups that allocate inside the loop
        LOG, mem, h = self.log, self.mem, self.h
        ws_a, ws_n, st_a, m_a, a_a, t_a, log_a, log_n = self._addr
        m_buf, a_buf, t_buf, end_buf = self.meas_buf, self.act_buf, self.tele_buf, self.end_buf
        poll, send = self.tr.poll_latest_into, self.tr.send
        ch_m, ch_a, ch_t, ch_e = self._ch_meas, self._ch_act, self._ch_tele, self._ch_end
        late_limit, spin = self.late, self.spin_s
        n_f = float(self.n)
        lost_after = float(self.timeout_periods)
        mono, wall, perf, sleep = time.monotonic, time.time, time.perf_counter, time.sleep
        status, message = "complete", ""
        m_len = 48  # the first measurement is in the buffer already
        with FrozenGC() as frozen:
            t0 = mono() + self.phase * h
            start_wall = wall()
            kf = 0.0
            silent = 0.0
            prev_step = 0.0
            overruns = 0.0
            skipped = 0.0
            try:
                while kf < n_f:
                    if self._stop:
                        status, message = "interrupted", "controller stopped by signal"
                        break
                    deadline = t0 + kf * h
                    now = mono()
                    if deadline - now > spin:
                        sleep(deadline - now - spin)
                    woke = spin_until(deadline)
                    late = woke - deadline
                    if late > late_limit:
                        overruns += 1.0  # Python floats: a numpy scalar read would allocate
                        if late >= h:
                            # missed whole periods: skip to the current one, do not bunch
                            missed = late // h
                            skipped += missed
                            kf += missed
                            if kf >= n_f:
                                break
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
                            if end_buf[16] != 0:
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
                                       prev_step)
                    prev_step = perf() - ts
                    if code == CYCLE_OK or code == CYCLE_DIVERGED:
                        send(ch_a, a_buf)
                        send(ch_t, t_buf)
                        if code == CYCLE_DIVERGED:
                            status = "diverged"
                            message = ("controller: gains passed limits.theta_bound or became non-finite; "
                                       "output set to u = 0")
                            break
                    kf += 1.0
            finally:
                mem[1] = overruns
                mem[2] = skipped
        if kf >= 1.0 and kf <= n_f:
            LOG[int(kf) - 1, 12] = prev_step
        return RealtimeResult(status, message, LOG, mem, frozen.collections, wall() - start_wall)
