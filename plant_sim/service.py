"""The plant simulator's service: the lockstep time master.

configure -> run -> close. For k = 0..N it publishes measurement k, waits
for actuation k (retransmitting measurement k every ``retransmit_s`` in case
a frame was lost), pushes u_k into the exact delay line and integrates to
t_k+1. After actuation N it publishes END. Because the plant decides when
time advances, the trajectory depends on the config alone: the same config
gives bit-identical numbers in process, over Zenoh and over CAN.

If no valid actuation k arrives within ``peer_timeout_s`` the controller is
declared lost: the plant applies its safe input (hold the last input or
zero, ``loss_action``), publishes END with a nonzero status and returns.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from bus.codec import END_STRUCT, MEASUREMENT_STRUCT, Actuation, decode, pack_end_into, pack_measurement_into
from bus.errors import CodecError
from bus.transport import Channel, Transport
from plant_sim.exact import ExactPlant

__all__ = ["PlantResult", "PlantService", "END_COMPLETE", "END_PEER_LOST", "END_INTERRUPTED"]

END_COMPLETE = 0
END_PEER_LOST = 1
END_INTERRUPTED = 2


@dataclass
class PlantResult:
    """The plant's side of a run (arrays of length N + 1).

    ``status`` is ``"complete"``, ``"peer_lost"`` or ``"interrupted"``;
    ``steps`` counts actuations applied; ``wall_s`` is the lockstep loop's
    wall time from the first measurement to the last actuation.
    """

    status: str
    steps: int
    x: np.ndarray
    u: np.ndarray
    meas_send_ns: np.ndarray
    act_recv_ns: np.ndarray
    wall_s: float
    retransmissions: int
    counters: dict = field(default_factory=dict)
    message: str = ""
    safe_input: float = 0.0


class PlantService:
    """Lockstep plant loop over a transport.

    Parameters
    ----------
    plant : ExactPlant
        Exact sampled plant (reset here).
    transport : Transport
        Opened by the caller; subscribed to ACT.
    run_tag : int
        Expected run tag.
    n_samples : int
        N.
    peer_timeout_s, startup_timeout_s : float
        Longest wait for an actuation after / before the first one (s).
    retransmit_s : float
        Measurement retransmission interval while waiting (s).
    loss_action : {"hold", "zero"}
        Safe input when the controller is lost.
    """

    def __init__(self, plant: ExactPlant, transport: Transport, run_tag: int, n_samples: int,
                 peer_timeout_s: float = 2.0, startup_timeout_s: float = 60.0, retransmit_s: float = 0.05,
                 loss_action: str = "hold") -> None:
        if loss_action not in ("hold", "zero"):
            raise ValueError(f"loss_action must be 'hold' or 'zero', got {loss_action!r}")
        self.plant = plant
        self.plant.reset()
        self.transport = transport
        self.run_tag = int(run_tag)
        self.N = int(n_samples)
        self.h = plant.h
        self.peer_timeout_s = float(peer_timeout_s)
        self.startup_timeout_s = float(startup_timeout_s)
        self.retransmit_s = float(retransmit_s)
        self.loss_action = loss_action
        n = self.N + 1
        self.x = np.full((n, 2), np.nan)
        self.u = np.full(n, np.nan)
        self.meas_send_ns = np.zeros(n, dtype=np.int64)
        self.act_recv_ns = np.zeros(n, dtype=np.int64)
        self._meas = bytearray(MEASUREMENT_STRUCT.size)
        self._end = bytearray(END_STRUCT.size)
        self.counters: dict = {}
        self._stop = False

    def request_stop(self) -> None:
        """Ask the loop to stop at its next wake-up (signal handlers call this)."""
        self._stop = True

    def _count(self, kind: str) -> None:
        self.counters[kind] = self.counters.get(kind, 0) + 1

    def _send_end(self, seq: int, status: int) -> None:
        pack_end_into(self._end, 0, self.run_tag, seq & 0xFFFFFFFF, time.time_ns(), status)
        for _ in range(3):  # END is not acknowledged; repeat it so one lost frame does not matter
            try:
                self.transport.send(Channel.END, self._end)
            except Exception:
                return

    def run(self) -> PlantResult:
        """Run samples 0..N in lockstep with the controller."""
        tr = self.transport
        p = self.plant
        status, message = "complete", ""
        retx = 0
        t_start = None
        steps = 0
        safe = 0.0
        for k in range(self.N + 1):
            x1 = float(p.x[0])
            x2 = float(p.x[1])
            self.x[k, 0] = x1
            self.x[k, 1] = x2
            t = k * self.h
            send_ns = time.time_ns()
            self.meas_send_ns[k] = send_ns
            pack_measurement_into(self._meas, 0, self.run_tag, k, send_ns, t, x1, x2, p.applied())
            tr.send(Channel.MEAS, self._meas)
            if t_start is None:
                t_start = time.perf_counter()
            budget = self.startup_timeout_s if k == 0 else self.peer_timeout_s
            now = time.monotonic()
            deadline = now + budget
            next_retx = now + self.retransmit_s
            u_k = None
            while u_k is None:
                if self._stop:
                    status, message = "interrupted", "plant stopped by signal"
                    break
                now = time.monotonic()
                if now >= deadline:
                    status = "peer_lost"
                    message = (f"plant: lost the controller: no actuation {k} within {budget:g} s; "
                               f"input {'held at the last value' if self.loss_action == 'hold' else 'set to 0'}")
                    break
                if now >= next_retx:
                    # Lost frame, or the controller is not up yet: send measurement k again.
                    tr.send(Channel.MEAS, self._meas)
                    retx += 1
                    next_retx = now + self.retransmit_s
                rx = tr.recv(max(0.0, min(deadline, next_retx) - now))
                if rx is None:
                    continue
                try:
                    msg = decode(rx.data, self.run_tag)
                except CodecError as exc:
                    self._count(exc.kind_name)
                    continue
                if not isinstance(msg, Actuation):
                    self._count("wrong_channel")
                    continue
                if msg.seq == k:
                    u_k = msg.u
                    self.act_recv_ns[k] = rx.recv_ns
                elif msg.seq < k:
                    self._count("duplicate" if msg.seq == k - 1 else "stale")
                else:
                    self._count("out_of_order")
            if u_k is None:
                last = float(self.u[k - 1]) if k > 0 else 0.0
                safe = last if self.loss_action == "hold" else 0.0
                self._send_end(k, END_PEER_LOST if status == "peer_lost" else END_INTERRUPTED)
                break
            self.u[k] = u_k
            steps = k + 1
            if k < self.N:
                p.step(u_k)
        wall = time.perf_counter() - t_start if t_start is not None else 0.0
        if status == "complete":
            self._send_end(self.N + 1, END_COMPLETE)
        return PlantResult(status, steps, self.x, self.u, self.meas_send_ns, self.act_recv_ns, wall, retx,
                           dict(self.counters), message, safe)
