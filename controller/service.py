"""The controller process's service: a thin shell around the fixed-step kernel.

configure (allocate every buffer, validate) -> run (read -> step -> write) -> close.

Lockstep protocol (DESIGN.md): the plant simulator is the time master. For
each measurement k the service computes r_k = r(k h), runs one kernel step,
and publishes actuation k and telemetry k. A repeated measurement k (the
plant retransmits when an actuation was lost) is answered with the cached
actuation without stepping again, so a retransmission never changes the
trajectory.

Bad input never reaches the kernel. Each rejected or ignored frame is
counted by kind in :attr:`ControllerService.counters`:

* codec errors (``bad_length``, ``unknown_kind``, ``bad_version``,
  ``non_finite``, ``foreign_run``; see :mod:`bus.errors`);
* ``wrong_channel``: a valid frame whose kind does not belong on the channel
  it came on (only MEASUREMENT on ``meas``, only END on ``end``);
* ``duplicate`` (seq = k - 1, answered with the cached actuation),
  ``stale`` (older) and ``out_of_order`` (ahead of the next expected
  sample, or past N);
* ``inconsistent``: a measurement whose time field is not seq * h;
* ``out_of_range``: a measurement with |x| > ``x_bound`` (a live plant ends
  the run as diverged before it would send one).

Faults. If the plant stops answering within ``peer_timeout_s`` the service
publishes u = 0 (the safe state), tells the plant with END status 1 and
returns ``peer_lost``. If the gains pass ``theta_bound`` (or a step would
make any value non-finite) the state is left at its last finite value, END
status 3 is published and the status is ``diverged``: no overflow ever
reaches the wire or the gains.

A run until stopped (``until_stopped``) keeps a ring of the last ``window``
samples (row k % window) and ends ``stopped`` on a stop request or on the
plant's END status 2, its normal end. The result's arrays are in sample order
(row 0 is sample ``first``); actuation and telemetry 0..``steps`` - 1 were sent.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from bus.codec import (
    ACTUATION_STRUCT,
    END_STRUCT,
    TELEMETRY_STRUCT,
    End,
    Measurement,
    decode,
    pack_actuation_into,
    pack_end_into,
    pack_telemetry_into,
    unpack_measurement,
)
from bus.errors import CodecError
from bus.layout import KIND_MEAS, MEAS_SIZE
from bus.transport import Channel, Received, Transport
from controller.command import Command, command_value
from controller.kernel import NSTATE, DirectSTR, kernel_hold, kernel_step
from controller.ring import unroll

__all__ = ["ControllerResult", "ControllerService", "FrameCounters", "END_COMPLETE", "END_PEER_LOST",
           "END_INTERRUPTED", "END_DIVERGED", "END_STATUS_NAMES"]

# END status codes, shared with the plant simulator (same numbers in plant_sim.service).
END_COMPLETE = 0
END_PEER_LOST = 1
END_INTERRUPTED = 2
END_DIVERGED = 3
END_STATUS_NAMES = {END_COMPLETE: "complete", END_PEER_LOST: "peer_lost", END_INTERRUPTED: "interrupted",
                    END_DIVERGED: "diverged"}

_isfinite = math.isfinite


class FrameCounters(dict):
    """Rejected or ignored frames, counted by kind (``bad_length``, ``duplicate``, ...)."""

    def add(self, kind: str) -> None:
        self[kind] = self.get(kind, 0) + 1


@dataclass
class ControllerResult:
    """What the controller saw and did, per sample (arrays of length N + 1, or the window
    of a run until stopped: row i is sample ``first + i``).

    ``status`` is ``"complete"``, ``"peer_lost"``, ``"plant_aborted"``,
    ``"diverged"``, ``"interrupted"`` or (a run until stopped) ``"stopped"``; ``steps``
    counts kernel steps taken, and actuations and telemetry 0..steps - 1 were sent.
    """

    status: str
    steps: int
    r: np.ndarray
    xm: np.ndarray
    theta: np.ndarray
    u: np.ndarray
    x: np.ndarray
    meas_send_ns: np.ndarray
    meas_recv_ns: np.ndarray
    act_send_ns: np.ndarray
    step_ns: np.ndarray
    counters: dict = field(default_factory=dict)
    message: str = ""
    answered_duplicates: int = 0
    detect_ns: int = 0
    first: int = 0
    #: samples without a measurement (lost on the bus: no update, nothing sent)
    held: int = 0


class ControllerService:
    """Lockstep controller loop over a transport.

    Parameters
    ----------
    kernel : DirectSTR
        The configured regulator (reset to its initial state here).
    command : Command
        r(t), evaluated at t_k = k h.
    transport : Transport
        Opened by the caller; subscribed to MEAS and END.
    run_tag : int
        Expected run tag (frames of other runs are rejected).
    n_samples : int
        N: samples run k = 0..N.
    peer_timeout_s, startup_timeout_s : float
        Longest silence tolerated before and after the first measurement (s).
    linger_s : float
        After answering measurement N, how long to wait for the plant's END
        (answering retransmissions meanwhile) (s).
    x_bound, theta_bound : float
        ``limits.x_bound`` (plausibility of a measurement) and
        ``limits.theta_bound`` (divergence of the gains).
    window : int, optional
        Rows kept per per-sample array (a ring of the last ``window`` samples);
        default N + 1, every sample.
    until_stopped : bool
        A service run: a stop request (or the plant's END status 2) ends it as
        ``stopped``, its normal end.
    accept_gaps : bool
        The bus may lose measurements (``[network]`` loss in lockstep): a measurement
        ahead of the next expected one means those between were lost, and they get the
        no-measurement rule (no update, the model advances, nothing sent) instead of
        being refused as ``out_of_order``. The controller learns nothing else of the loss.
    """

    def __init__(self, kernel: DirectSTR, command: Command, transport: Transport, run_tag: int,
                 n_samples: int, peer_timeout_s: float = 2.0, startup_timeout_s: float = 60.0,
                 linger_s: float | None = None, x_bound: float = math.inf,
                 theta_bound: float = math.inf, window: int | None = None, until_stopped: bool = False,
                 accept_gaps: bool = False) -> None:
        self.kernel = kernel
        self.accept_gaps = bool(accept_gaps)
        self.kind, self.params = command.compile()
        self.transport = transport
        self.run_tag = int(run_tag)
        self.N = int(n_samples)
        self.h = kernel.h
        self.peer_timeout_s = float(peer_timeout_s)
        self.startup_timeout_s = float(startup_timeout_s)
        self.linger_s = self.peer_timeout_s if linger_s is None else float(linger_s)
        self.x_bound = float(x_bound)
        self.theta_bound = float(theta_bound)
        self.until_stopped = bool(until_stopped)
        n = self.N + 1 if window is None else min(int(window), self.N + 1)
        self.W = n
        # Preallocated: the loop writes into these and allocates no containers.
        self.r = np.full(n, np.nan)
        self.xm = np.full((n, 2), np.nan)
        self.theta = np.full((n, 3), np.nan)
        self.u = np.full(n, np.nan)
        self.x = np.full((n, 2), np.nan)
        # np.full, not np.zeros: every page is touched here, none in the loop, so a run until
        # stopped has its whole resident size from the start
        self.meas_send_ns = np.full(n, 0, dtype=np.int64)
        self.meas_recv_ns = np.full(n, 0, dtype=np.int64)
        self.act_send_ns = np.full(n, 0, dtype=np.int64)
        self.step_ns = np.full(n, 0, dtype=np.int64)
        self._act = bytearray(ACTUATION_STRUCT.size)
        self._tele = bytearray(TELEMETRY_STRUCT.size)
        self._end = bytearray(END_STRUCT.size)
        self._st_bad = np.zeros(NSTATE)
        self._stop = False
        self.reset()

    def reset(self) -> None:
        """Back to sample 0: initial gains and model state, nothing counted."""
        self.kernel.reset()
        self.k_next = 0
        self.status = "complete"
        self.message = ""
        self.dup_answers = 0
        self.detect_ns = 0
        self.counters = FrameCounters()
        self._answered = False  # an actuation is cached in self._act
        self.held = 0  # samples without a measurement (accept_gaps)
        self._overflow_at = -1  # sample at which an overflowed gain update shows
        self._rows_end = 0  # one past the newest sample written to the arrays

    def request_stop(self) -> None:
        """Ask the loop to stop at its next wake-up (signal handlers call this)."""
        self._stop = True

    def _safe_state(self, seq: int) -> None:
        # u = 0 on the actuation channel: whatever still listens gets a zero command.
        t = seq * self.h
        try:
            pack_actuation_into(self._act, 0, self.run_tag, seq & 0xFFFFFFFF, time.time_ns(), t, 0.0, 0, 0)
            self.transport.send(Channel.ACT, self._act)
        except Exception:  # the bus itself may be gone; the safe state is best effort
            pass
        self._answered = False

    def _send_end(self, status: int) -> None:
        # The plant subscribes to END in lockstep: it stops at once instead of timing out.
        try:
            pack_end_into(self._end, 0, self.run_tag, self.k_next & 0xFFFFFFFF, time.time_ns(), status)
            self.transport.send(Channel.END, self._end)
        except Exception:
            pass

    def _diverged(self, k: int, what: str) -> bool:
        self.status = "diverged"
        self.message = (f"controller: diverged at sample {k} (t = {k * self.h:g} s): {what}; "
                        f"output set to u = 0 and the run stopped")
        self.detect_ns = time.time_ns()
        self._send_end(END_DIVERGED)
        self._safe_state(k)
        return True

    def handle(self, rx: Received) -> bool:
        """Process one received frame; True when the run is over (END, divergence).

        Never raises for any frame content: every bad frame is counted and
        dropped before it can touch the kernel state.
        """
        data = rx.data
        if rx.channel is Channel.MEAS and len(data) == MEAS_SIZE and data[0] == KIND_MEAS:
            # a measurement, the frame of every sample: decoded to a tuple (the checks and the
            # errors of decode, without building a Measurement)
            try:
                seq, send_ns, t, x1, x2, _ = unpack_measurement(data, self.run_tag)
            except CodecError as exc:
                self.counters.add(exc.kind_name)
                return False
            return self._measurement(rx, seq, send_ns, t, x1, x2)
        try:
            msg = decode(data, self.run_tag)
        except CodecError as exc:
            self.counters.add(exc.kind_name)
            return False
        if type(msg) is End:
            if rx.channel is not Channel.END:
                self.counters.add("wrong_channel")
                return False
            if msg.status == END_COMPLETE and self.accept_gaps and self.k_next <= self.N < msg.seq:
                self._hold(self.k_next, self.N + 1)  # the last measurements were lost
            if msg.status != END_COMPLETE:
                name = END_STATUS_NAMES.get(msg.status)
                if msg.status == END_INTERRUPTED:
                    # the plant was stopped: for a service that is the normal end
                    self.status = "stopped" if self.until_stopped else "interrupted"
                elif msg.status == END_DIVERGED:
                    self.status = "diverged"
                else:
                    self.status = "plant_aborted"
                if self.status == "stopped":
                    self.message = (f"controller: the plant simulator was stopped at sample {msg.seq}; output set "
                                    "to u = 0")
                else:
                    self.message = (f"controller: the plant simulator ended the run at sample {msg.seq} with END "
                                    f"status {msg.status} ({name or 'abort'}); output set to u = 0")
                self.detect_ns = time.time_ns()
                self._safe_state(self.k_next)
            return True
        if type(msg) is not Measurement or rx.channel is not Channel.MEAS:
            self.counters.add("wrong_channel")
            return False
        return self._measurement(rx, msg.seq, msg.send_ns, msg.t, msg.x1, msg.x2)

    def _measurement(self, rx: Received, k: int, meas_send_ns: int, t_msg: float, x1: float, x2: float) -> bool:
        """Measurement k (its send time, t, x1, x2) has arrived: answer it, hold over a gap,
        answer a retransmission again, or count it; True when the run is over (divergence)."""
        k_next = self.k_next
        if k > k_next and self.accept_gaps and k <= self.N:
            # measurements k_next..k-1 were lost on the way (the plant, the time master, has
            # moved on): no update for them, the model advances, nothing is sent (DESIGN, effects)
            if t_msg != k * self.h:
                self.counters.add("inconsistent")
                return False
            self._hold(k_next, k)
            k_next = k
        if k == k_next and k <= self.N:
            t = k * self.h
            if t_msg != t:
                self.counters.add("inconsistent")
                return False
            xb = self.x_bound
            if not (abs(x1) <= xb and abs(x2) <= xb):
                self.counters.add("out_of_range")
                return False
            st = self.kernel.state
            r = command_value(self.kind, self.params, t)
            i = k % self.W  # the ring's row (k itself for a finite run: W = N + 1)
            self._rows_end = k + 1
            self.r[i] = r
            self.x[i, 0] = x1
            self.x[i, 1] = x2
            if self._overflow_at == k:
                # the previous step's update overflowed: these are the gains of sample k (logged,
                # never installed in the kernel, never sent)
                bad = self._st_bad
                self.xm[i, 0], self.xm[i, 1] = bad[0], bad[1]
                self.theta[i, 0], self.theta[i, 1], self.theta[i, 2] = bad[2], bad[3], bad[4]
                return self._diverged(k, "the adaptive gains overflowed to a non-finite value")
            # sample k's reference state and gains, before the update: logged, sent as its
            # telemetry, and put back should the update overflow (one read of the state)
            xm1, xm2, th1, th2, thr = prev = st.tolist()
            self.xm[i, 0] = xm1
            self.xm[i, 1] = xm2
            self.theta[i, 0] = th1
            self.theta[i, 1] = th2
            self.theta[i, 2] = thr
            thb = self.theta_bound
            if not (abs(th1) <= thb and abs(th2) <= thb and abs(thr) <= thb):
                return self._diverged(k, f"|theta| = {float(np.max(np.abs(st[2:5]))):.6g} passed "
                                         f"limits.theta_bound = {thb:g}")
            t0 = time.perf_counter_ns()
            u = kernel_step(self.kernel.coef, st, x1, x2, r)
            dt_ns = time.perf_counter_ns() - t0
            if not _isfinite(u):
                st[:] = prev  # keep the last finite state; never publish an overflow
                return self._diverged(k, "the control u overflowed to a non-finite value")
            if not (_isfinite(st[0]) and _isfinite(st[1]) and _isfinite(st[2]) and _isfinite(st[3])
                    and _isfinite(st[4])):
                # u_k (from the gains before the update) is fine and goes out; the overflowed update
                # is kept aside and the run stops at sample k + 1, as the sampled runner does
                self._st_bad[:] = st
                st[:] = prev
                self._overflow_at = k + 1
            tr = self.transport
            self.u[i] = u
            self.step_ns[i] = dt_ns
            self.meas_send_ns[i] = meas_send_ns
            self.meas_recv_ns[i] = rx.recv_ns
            send_ns = time.time_ns()
            self.act_send_ns[i] = send_ns
            pack_actuation_into(self._act, 0, self.run_tag, k, send_ns, t, u, rx.recv_ns, dt_ns)
            self._answered = True
            tr.send(Channel.ACT, self._act)
            pack_telemetry_into(self._tele, 0, self.run_tag, k, send_ns, r, xm1, xm2, th1, th2, thr)
            tr.send(Channel.TELE, self._tele)
            self.k_next = k + 1
        elif k == k_next - 1:
            # The plant retransmitted: our actuation was lost. Answer again, do not step again.
            if self._answered:
                self.transport.send(Channel.ACT, self._act)
                self.dup_answers += 1
            self.counters.add("duplicate")
        elif k < k_next - 1:
            self.counters.add("stale")
        else:
            self.counters.add("out_of_order")
        return False

    def _hold(self, j0: int, j1: int) -> None:
        """Samples j0..j1-1 had no measurement: record them (u = 0, x = NaN: nothing was
        measured, no actuation sent), publish their telemetry, and advance the reference
        model over them."""
        st = self.kernel.state
        for j in range(j0, j1):
            i = j % self.W
            r = command_value(self.kind, self.params, j * self.h)
            self.r[i] = r
            self.xm[i, 0] = st[0]
            self.xm[i, 1] = st[1]
            self.theta[i, 0] = st[2]
            self.theta[i, 1] = st[3]
            self.theta[i, 2] = st[4]
            self.u[i] = 0.0
            self.x[i, 0] = math.nan
            self.x[i, 1] = math.nan
            # no actuation, but the telemetry of sample j: the log keeps the gains' whole path
            pack_telemetry_into(self._tele, 0, self.run_tag, j, time.time_ns(), r, st[0], st[1], st[2], st[3], st[4])
            self.transport.send(Channel.TELE, self._tele)
            kernel_hold(self.kernel.coef, st, r)
            self.held += 1
        self._rows_end = j1
        self.k_next = j1
        self._answered = False

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) every kernel the loop calls, on copies, before
        the service is announced ready: no lazily compiled code may run inside the loop."""
        kernel_step(self.kernel.coef, self.kernel.state.copy(), 0.0, 0.0, command_value(self.kind, self.params, 0.0))
        kernel_hold(self.kernel.coef, self.kernel.state.copy(), 0.0)

    def run(self) -> ControllerResult:
        """Serve measurements until the plant's END, a fault, or a stop request."""
        tr = self.transport
        last_rx = time.monotonic()
        while True:
            if self._stop:
                self.status = "stopped" if self.until_stopped else "interrupted"
                self.message = "controller stopped by signal; output set to u = 0"
                self._send_end(END_INTERRUPTED)  # END first: a live plant must not take the u = 0 as u_k
                self._safe_state(self.k_next)
                break
            k_next = self.k_next
            if k_next == 0:
                budget = self.startup_timeout_s
            elif k_next > self.N:
                budget = self.linger_s
            else:
                budget = self.peer_timeout_s
            left = last_rx + budget - time.monotonic()
            if left <= 0.0:
                if k_next > self.N:
                    break  # all samples answered; the END was lost or late: done
                self.status = "peer_lost"
                self.detect_ns = time.time_ns()
                what = "no measurement at all" if k_next == 0 else f"no measurement {k_next}"
                self.message = (f"controller: lost the plant simulator: {what} within {budget:g} s "
                                f"(run.{'startup' if k_next == 0 else 'peer'}_timeout_s); output set to u = 0")
                self._send_end(END_PEER_LOST)
                self._safe_state(k_next)
                break
            rx = tr.recv(min(left, 0.2))
            if rx is None:
                continue
            before_k, before_dup = self.k_next, self.dup_answers
            if self.handle(rx):
                break
            if self.k_next != before_k or self.dup_answers != before_dup:
                # only the plant's own traffic (a new sample, a retransmission) proves it is alive;
                # a stream of bad or stale frames does not keep a dead plant "alive"
                last_rx = time.monotonic()
        # after the loop (off the per-sample path): the ring in sample order
        end = self._rows_end
        arrays = [unroll(a, end)[0] for a in (self.r, self.xm, self.theta, self.u, self.x, self.meas_send_ns,
                                               self.meas_recv_ns, self.act_send_ns, self.step_ns)]
        return ControllerResult(self.status, self.k_next, *arrays, {**self.counters, **self.transport.frame_counters()}, self.message,
                                self.dup_answers, self.detect_ns, unroll(self.r, end)[1], self.held)
