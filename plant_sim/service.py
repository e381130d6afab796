"""The plant simulator's service: the lockstep time master.

configure -> run -> close. For k = 0..N it publishes measurement k, waits
for actuation k (retransmitting measurement k every ``retransmit_s`` in case
a frame was lost), pushes u_k into the exact delay line and integrates to
t_k+1. After actuation N it publishes END. Because the plant decides when
time advances, the trajectory depends on the config alone: the same config
gives bit-identical numbers in process, over Zenoh and over CAN.

Faults. If no valid actuation k arrives within ``peer_timeout_s`` (wall
time: in lockstep a period has no wall-clock meaning) the controller is
declared lost: the plant applies its safe input (hold the last input or
zero, ``loss_action``), publishes END status 1 and returns ``peer_lost``.
After each step the state is checked against ``x_bound``: past it (or
non-finite) the run ends with END status 3 and ``diverged`` before any
overflow reaches the wire. An END from the controller (it lost the plant,
was interrupted, or its gains diverged) ends the run at once.

A run until stopped (``until_stopped``) keeps a ring of the last ``window``
samples in its arrays (row k % window) and ends ``stopped`` on a stop request
or on the controller's END status 2: for a service that is the normal end.
The result's arrays are unrolled to sample order, row 0 holding sample
``first``; ``meas_sent`` says which measurements went out (0..meas_sent - 1)
however long the run.

Bad frames on the actuation channel never reach the plant input; they are
counted by kind (codec errors, ``wrong_channel``, ``duplicate``, ``stale``,
``out_of_order``, ``inconsistent`` -- time field not seq * h).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from bus.codec import (END_STRUCT, MEASUREMENT_STRUCT, Actuation, End, decode, pack_end_into, pack_measurement_into,
                       unpack_actuation)
from bus.errors import CodecError
from bus.layout import ACT_SIZE, KIND_ACT
from bus.transport import Channel, Transport
from controller.ring import unroll
from plant_sim.exact import ExactPlant  # or plant_sim.augmented.EffectPlant: the same interface

__all__ = ["PlantResult", "PlantService", "END_COMPLETE", "END_PEER_LOST", "END_INTERRUPTED", "END_DIVERGED"]

# END status codes (the controller service uses the same numbers).
END_COMPLETE = 0
END_PEER_LOST = 1
END_INTERRUPTED = 2
END_DIVERGED = 3
_FROM_CONTROLLER = {END_PEER_LOST: ("peer_lost", "the controller lost the plant simulator"),
                    END_INTERRUPTED: ("interrupted", "the controller was interrupted"),
                    END_DIVERGED: ("diverged", "the controller's gains diverged")}


@dataclass
class PlantResult:
    """The plant's side of a run (arrays of length N + 1, or the window of a run until stopped).

    ``status`` is ``"complete"``, ``"peer_lost"``, ``"diverged"``, ``"interrupted"`` or
    (a run until stopped) ``"stopped"``; ``steps`` counts actuations applied; ``wall_s``
    is the lockstep loop's wall time from the first measurement to the last actuation.
    Row i of the arrays is sample ``first + i``; measurements 0..``meas_sent`` - 1 were sent.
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
    detect_ns: int = 0
    meas_sent: int = 0
    first: int = 0
    #: effects counted by the plant (:class:`plant_sim.augmented.EffectPlant`): measurements
    #: and actuations the injector lost, stale arrivals dropped; empty without effects
    effects: dict = field(default_factory=dict)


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
    x_bound : float
        ``limits.x_bound``: |x| past it ends the run as diverged.
    window : int, optional
        Rows kept per per-sample array (a ring of the last ``window`` samples);
        default N + 1, every sample.
    until_stopped : bool
        A service run: a stop request (or the controller's END status 2) ends it
        as ``stopped``, its normal end.
    """

    def __init__(self, plant: ExactPlant, transport: Transport, run_tag: int, n_samples: int,
                 peer_timeout_s: float = 2.0, startup_timeout_s: float = 60.0, retransmit_s: float = 0.05,
                 loss_action: str = "hold", x_bound: float = math.inf, window: int | None = None,
                 until_stopped: bool = False) -> None:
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
        self.x_bound = float(x_bound)
        self.until_stopped = bool(until_stopped)
        n = self.N + 1 if window is None else min(int(window), self.N + 1)
        self.W = n
        self.x = np.full((n, 2), np.nan)
        self.u = np.full(n, np.nan)
        # np.full, not np.zeros: every page is touched here, none in the loop
        self.meas_send_ns = np.full(n, 0, dtype=np.int64)
        self.act_recv_ns = np.full(n, 0, dtype=np.int64)
        self._meas = bytearray(MEASUREMENT_STRUCT.size)
        self._end = bytearray(END_STRUCT.size)
        self.counters: dict = {}
        # the seq of the last actuation taken: a later copy of it is a duplicate (the answer to a
        # retransmitted measurement), an older one stale; with simulated losses it need not be k - 1
        self._last_act = -1
        self.detect_ns = 0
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

    def _classify(self, rx, k: int):
        """u_k if ``rx`` is actuation k; else count why not. Returns (u or None, END status or None)."""
        data = rx.data
        if rx.channel is Channel.ACT and len(data) == ACT_SIZE and data[0] == KIND_ACT:
            # an actuation, the frame of every sample: decoded to a tuple (the checks and the
            # errors of decode, without building an Actuation)
            try:
                seq, _, t, u, _, _ = unpack_actuation(data, self.run_tag)
            except CodecError as exc:
                self._count(exc.kind_name)
                return None, None
            return self._actuation(k, seq, t, u), None
        try:
            msg = decode(data, self.run_tag)
        except CodecError as exc:
            self._count(exc.kind_name)
            return None, None
        if type(msg) is End:
            if rx.channel is not Channel.END:
                self._count("wrong_channel")
                return None, None
            if msg.status in _FROM_CONTROLLER:
                return None, msg.status
            self._count("unexpected_end")  # END 0 (or an unknown code) is never the controller's
            return None, None
        if type(msg) is not Actuation or rx.channel is not Channel.ACT:
            self._count("wrong_channel")
            return None, None
        return self._actuation(k, msg.seq, msg.t, msg.u), None

    def _actuation(self, k: int, seq: int, t: float, u: float):
        """u if actuation ``seq`` (for plant time ``t``) answers sample k; else count why not, None."""
        if seq == k:
            if t != k * self.h:
                self._count("inconsistent")
                return None
            return u
        if seq < k:
            self._count("duplicate" if seq == self._last_act else "stale")
        else:
            self._count("out_of_order")
        return None

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) every kernel the loop calls, before the run is
        announced ready: a cold cache must not cost the first exchange a peer timeout."""
        self.plant.warm_up()

    def run(self) -> PlantResult:
        """Run samples 0..N in lockstep with the controller."""
        tr = self.transport
        p = self.plant
        status, message = "complete", ""
        retx = 0
        t_start = None
        steps = 0
        safe = 0.0
        xb = self.x_bound
        end_code = END_COMPLETE
        meas_sent = 0
        W = self.W
        rows_end = 0  # one past the newest sample written to the arrays
        for k in range(self.N + 1):
            i = k % W  # the ring's row (k itself for a finite run: W = N + 1)
            rows_end = k + 1
            x1 = float(p.x[0])
            x2 = float(p.x[1])
            self.x[i, 0] = x1
            self.x[i, 1] = x2
            if not (abs(x1) <= xb and abs(x2) <= xb):
                # checked before packing: a NaN/inf state would not even encode
                status = "diverged"
                self.detect_ns = time.time_ns()
                message = (f"plant: state diverged at sample {k} (t = {k * self.h:g} s): x = [{x1:.6g}, {x2:.6g}] "
                           f"passed limits.x_bound = {xb:g}; run stopped")
                end_code = END_DIVERGED
                break
            t = k * self.h
            if p.begin(k):
                # measurement k is lost (the injector's decision): nothing is sent, nothing
                # awaited; the controller sees the gap and holds (DESIGN, effects)
                self.u[i] = 0.0
                meas_sent = k + 1
                steps = k + 1
                if k < self.N:
                    p.skip()
                continue
            y1, y2 = p.measure(k)
            send_ns = time.time_ns()
            self.meas_send_ns[i] = send_ns
            meas_sent = k + 1
            pack_measurement_into(self._meas, 0, self.run_tag, k, send_ns, t, y1, y2, p.applied())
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
                    status = "stopped" if self.until_stopped else "interrupted"
                    message = "plant stopped by signal"
                    end_code = END_INTERRUPTED
                    break
                now = time.monotonic()
                if now >= deadline:
                    status = "peer_lost"
                    self.detect_ns = time.time_ns()
                    end_code = END_PEER_LOST
                    safe = (float(self.u[(k - 1) % W]) if k > 0 else 0.0) if self.loss_action == "hold" else 0.0
                    what = "no actuation at all" if k == 0 else f"no actuation {k}"
                    message = (f"plant: lost the controller: {what} within {budget:g} s "
                               f"(run.{'startup' if k == 0 else 'peer'}_timeout_s); input "
                               + (f"held at the last value u = {safe:.6g}" if self.loss_action == "hold"
                                  else "set to u = 0") + f" (run.loss_action = {self.loss_action})")
                    break
                if now >= next_retx:
                    # Lost frame, or the controller is not up yet: send measurement k again.
                    tr.send(Channel.MEAS, self._meas)
                    retx += 1
                    next_retx = now + self.retransmit_s
                rx = tr.recv(max(0.0, min(deadline, next_retx) - now))
                if rx is None:
                    continue
                u, end = self._classify(rx, k)
                if end is not None:
                    status, why = _FROM_CONTROLLER[end]
                    if end == END_INTERRUPTED and self.until_stopped:
                        status = "stopped"  # the controller was stopped: a service's normal end
                    self.detect_ns = time.time_ns()
                    end_code = end
                    safe = (float(self.u[(k - 1) % W]) if k > 0 else 0.0) if self.loss_action == "hold" else 0.0
                    message = f"plant: {why} (END status {end} at sample {k}); run stopped"
                    break
                if u is not None:
                    u_k = u
                    self._last_act = k
                    self.act_recv_ns[i] = rx.recv_ns
            if u_k is None:
                break
            self.u[i] = u_k
            steps = k + 1
            if k < self.N:
                p.step(u_k)
            else:
                p.finish(u_k)  # actuation N acts on nothing, but a loss of it is counted
        wall = time.perf_counter() - t_start if t_start is not None else 0.0
        if status == "complete":
            self._send_end(self.N + 1, END_COMPLETE)
        else:
            self._send_end(steps, end_code)
        # after the loop (off the per-sample path): the ring in sample order
        x, first = unroll(self.x, rows_end)
        u, _ = unroll(self.u, rows_end)
        ms, _ = unroll(self.meas_send_ns, rows_end)
        ar, _ = unroll(self.act_recv_ns, rows_end)
        return PlantResult(status, steps, x, u, ms, ar, wall, retx, {**self.counters, **self.transport.frame_counters()}, message, safe,
                           self.detect_ns, meas_sent, first, p.counters())
