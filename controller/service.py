"""The controller process's service: a thin shell around the fixed-step kernel.

configure (allocate every buffer, validate) -> run (read -> step -> write) -> close.

Lockstep protocol (DESIGN.md): the plant simulator is the time master. For
each measurement k the service computes r_k = r(k h), runs one kernel step,
and publishes actuation k and telemetry k. A repeated measurement k (the
plant retransmits when an actuation was lost) is answered with the cached
actuation without stepping again, so a retransmission never changes the
trajectory. Frames that fail decoding, belong to another run, or carry a
stale or out-of-order sequence number never reach the kernel; each is
counted by kind. If the plant stops answering within ``peer_timeout_s``
the service publishes u = 0 (the safe state) and returns a ``peer_lost``
status.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from bus.codec import (
    ACTUATION_STRUCT,
    TELEMETRY_STRUCT,
    End,
    Measurement,
    decode,
    pack_actuation_into,
    pack_telemetry_into,
)
from bus.errors import CodecError
from bus.transport import Channel, Transport
from controller.command import Command, command_value
from controller.kernel import DirectSTR, kernel_step

__all__ = ["ControllerResult", "ControllerService", "FrameCounters"]


class FrameCounters(dict):
    """Rejected or ignored frames, counted by kind (``bad_length``, ``duplicate``, ...)."""

    def add(self, kind: str) -> None:
        self[kind] = self.get(kind, 0) + 1


@dataclass
class ControllerResult:
    """What the controller saw and did, per sample (arrays of length N + 1).

    ``status`` is ``"complete"``, ``"peer_lost"``, ``"plant_aborted"`` or
    ``"interrupted"``; ``steps`` counts kernel steps taken.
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
    """

    def __init__(self, kernel: DirectSTR, command: Command, transport: Transport, run_tag: int,
                 n_samples: int, peer_timeout_s: float = 2.0, startup_timeout_s: float = 60.0,
                 linger_s: float | None = None) -> None:
        self.kernel = kernel
        self.kernel.reset()
        self.kind, self.params = command.compile()
        self.transport = transport
        self.run_tag = int(run_tag)
        self.N = int(n_samples)
        self.h = kernel.h
        self.peer_timeout_s = float(peer_timeout_s)
        self.startup_timeout_s = float(startup_timeout_s)
        self.linger_s = self.peer_timeout_s if linger_s is None else float(linger_s)
        n = self.N + 1
        # Preallocated: the loop writes into these and allocates no containers.
        self.r = np.full(n, np.nan)
        self.xm = np.full((n, 2), np.nan)
        self.theta = np.full((n, 3), np.nan)
        self.u = np.full(n, np.nan)
        self.x = np.full((n, 2), np.nan)
        self.meas_send_ns = np.zeros(n, dtype=np.int64)
        self.meas_recv_ns = np.zeros(n, dtype=np.int64)
        self.act_send_ns = np.zeros(n, dtype=np.int64)
        self.step_ns = np.zeros(n, dtype=np.int64)
        self._act = bytearray(ACTUATION_STRUCT.size)
        self._tele = bytearray(TELEMETRY_STRUCT.size)
        self.counters = FrameCounters()
        self._stop = False

    def request_stop(self) -> None:
        """Ask the loop to stop at its next wake-up (signal handlers call this)."""
        self._stop = True

    def _safe_state(self, seq: int) -> None:
        # u = 0 on the actuation channel: whatever still listens gets a zero command.
        t = seq * self.h
        pack_actuation_into(self._act, 0, self.run_tag, seq & 0xFFFFFFFF, time.time_ns(), t, 0.0, 0, 0)
        try:
            self.transport.send(Channel.ACT, self._act)
        except Exception:  # the bus itself may be gone; the safe state is best effort
            pass

    def run(self) -> ControllerResult:
        """Serve measurements until the plant's END, a fault, or a stop request."""
        st = self.kernel.state
        c = self.kernel.coef
        tr = self.transport
        k_next = 0
        status = "complete"
        message = ""
        dup_answers = 0
        last_rx = time.monotonic()
        while True:
            if self._stop:
                status, message = "interrupted", "controller stopped by signal"
                self._safe_state(k_next)
                break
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
                status = "peer_lost"
                message = (f"controller: lost the plant simulator: no measurement for {budget:g} s "
                           f"after sample {k_next - 1}; output set to u = 0")
                self._safe_state(k_next)
                break
            rx = tr.recv(min(left, 0.2))
            if rx is None:
                continue
            try:
                msg = decode(rx.data, self.run_tag)
            except CodecError as exc:
                self.counters.add(exc.kind_name)
                continue
            last_rx = time.monotonic()
            if isinstance(msg, End):
                if msg.status != 0:
                    status, message = "plant_aborted", f"controller: the plant simulator aborted the run (status {msg.status})"
                    self._safe_state(k_next)
                break
            if not isinstance(msg, Measurement):
                self.counters.add("wrong_channel")
                continue
            k = msg.seq
            if k == k_next and k <= self.N:
                t = k * self.h
                r = command_value(self.kind, self.params, t)
                self.r[k] = r
                self.x[k, 0] = msg.x1
                self.x[k, 1] = msg.x2
                self.xm[k, 0] = st[0]
                self.xm[k, 1] = st[1]
                self.theta[k, 0] = st[2]
                self.theta[k, 1] = st[3]
                self.theta[k, 2] = st[4]
                t0 = time.perf_counter_ns()
                u = kernel_step(c, st, msg.x1, msg.x2, r)
                dt_ns = time.perf_counter_ns() - t0
                self.u[k] = u
                self.step_ns[k] = dt_ns
                self.meas_send_ns[k] = msg.send_ns
                self.meas_recv_ns[k] = rx.recv_ns
                send_ns = time.time_ns()
                self.act_send_ns[k] = send_ns
                pack_actuation_into(self._act, 0, self.run_tag, k, send_ns, t, u, rx.recv_ns, dt_ns)
                tr.send(Channel.ACT, self._act)
                pack_telemetry_into(self._tele, 0, self.run_tag, k, send_ns, r, self.xm[k, 0], self.xm[k, 1],
                                    self.theta[k, 0], self.theta[k, 1], self.theta[k, 2])
                tr.send(Channel.TELE, self._tele)
                k_next = k + 1
            elif k == k_next - 1:
                # The plant retransmitted: our actuation was lost. Answer again, do not step again.
                tr.send(Channel.ACT, self._act)
                self.counters.add("duplicate")
                dup_answers += 1
            elif k < k_next - 1:
                self.counters.add("stale")
            else:
                self.counters.add("out_of_order")
        return ControllerResult(status, k_next, self.r, self.xm, self.theta, self.u, self.x, self.meas_send_ns,
                                self.meas_recv_ns, self.act_send_ns, self.step_ns, dict(self.counters), message,
                                dup_answers)
