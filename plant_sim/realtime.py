"""The plant simulator in real-time mode: the wall clock sets the timing.

The plant publishes measurement k at t0 + k h, holding the exact state
x(k h), with t0 on the grid of multiples of h of CLOCK_MONOTONIC (so the
controller knows the sample instants); it applies each actuation at the moment it arrives plus the
injected latency ``tau`` from the config, and integrates exactly (matrix
exponentials of the ZOH helper) between these events. So the latency the
loop experiences is the real one of the bus and the operating system, plus
what the config adds on purpose. The sensor, actuator and plant effects of
the config apply (noise and quantum on what is published, quantum and
saturation on what is applied, the disturbance and actuator dynamics as
augmented states); the network's jitter and loss are the real ones.

Loss of the controller (no actuation for ``timeout_periods`` periods after
the first one) puts the input in the safe state (hold or zero), publishes
END with a nonzero status and returns ``peer_lost``. The garbage collector
is frozen and disabled for the loop, as in the controller.

A run until stopped (``until_stopped``) keeps a ring of the last ``window``
samples (state, send times) and of the last ``window`` applied actuations, and
ends ``stopped`` on a stop request; the result's arrays are in time order.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from bus.codec import END_STRUCT, MEASUREMENT_STRUCT, Actuation, decode, pack_end_into, pack_measurement_into
from bus.errors import CodecError
from bus.transport import Channel
from controller.clock import grid_start
from controller.realtime import FrozenGC
from controller.zoh import zoh, zoh_advance
from plant_sim.augmented import augment
from plant_sim.effects import Effects, actuate, effect_coefficients, sense, stream_keys
from plant_sim.plant import Plant
from controller.ring import unroll

__all__ = ["RealtimePlant", "RealtimePlantResult"]


class RealtimePlantResult:
    """The plant's record of a real-time run.

    Attributes
    ----------
    x : (N+1, 2) ndarray
        Exact plant state at t_k = k h (the measurement published adds the sensor's effects).
    meas_send_ns : (N+1,) int64 ndarray
        When measurement k was sent (ns since the epoch).
    events : (M, 4) ndarray
        Applied actuations: [apply time (s, plant clock), u applied (after the actuator's quantum
        and saturation), measurement time it answers (s),
        sensor-to-actuator latency (s) = arrival - measurement time].
    first : int
        Sample of row 0 of ``x`` and ``meas_send_ns`` (0 unless a window wrapped).
    events_first : int
        Index (from 0, in the order applied) of the first row of ``events``.
    meas_sent : int
        Measurements 0..meas_sent - 1 were sent.
    """

    __slots__ = ("status", "message", "steps", "x", "meas_send_ns", "events", "counters", "wall_s", "safe_input",
                 "t0_ns", "first", "events_first", "meas_sent")

    def __init__(self, status, message, steps, x, meas_send_ns, events, counters, wall_s, safe_input, t0_ns=0,
                 first=0, events_first=0, meas_sent=0):
        self.first = int(first)
        self.events_first = int(events_first)
        self.meas_sent = int(meas_sent)
        self.t0_ns = t0_ns
        self.status = status
        self.message = message
        self.steps = steps
        self.x = x
        self.meas_send_ns = meas_send_ns
        self.events = events
        self.counters = counters
        self.wall_s = wall_s
        self.safe_input = safe_input



class RealtimePlant:
    """Wall-clock plant simulator.

    Parameters
    ----------
    plant : Plant
        Coefficients.
    h : float
        Measurement period (s).
    tau : float
        Injected extra latency added to every actuation (s).
    x0 : sequence of 2 floats
        Initial state.
    transport : Transport
        Opened; subscribed to ACT.
    run_tag : int
        Run tag.
    n_samples : int
        N: measurements k = 0..N are published.
    timeout_periods : int
        Periods without an actuation (after the first) before the controller is lost.
    startup_timeout_s : float
        Longest wait for the first actuation (s).
    loss_action : {"hold", "zero"}
        Safe input after a loss.
    window : int, optional
        Samples (and applied actuations) kept, a ring of the last ``window``; default
        every one.
    until_stopped : bool
        A service run: a stop request ends it as ``stopped``, its normal end.
    """

    def __init__(self, plant: Plant, h: float, tau: float, x0, transport, run_tag: int, n_samples: int,
                 timeout_periods: int = 3, startup_timeout_s: float = 30.0, loss_action: str = "hold",
                 x_bound: float = 1e6, window: int | None = None, until_stopped: bool = False,
                 effects: Effects | None = None) -> None:
        self.x_bound = float(x_bound)
        self.until_stopped = bool(until_stopped)
        fx = effects if effects is not None else Effects()
        # sensor, actuator and plant effects apply as configured; the network's are the real ones
        ap = augment(plant, fx, x0)
        self.A = ap.A
        self.B = ap.B
        self.ec = effect_coefficients(fx)
        self.keys = stream_keys(fx.seed)
        self._tn = np.zeros((1, 2))
        self.h = float(h)
        self.tau = float(tau)
        self.x0 = ap.z0.copy()
        self.tr = transport
        self.tag = int(run_tag)
        self.N = int(n_samples)
        self.timeout_periods = int(timeout_periods)
        self.startup_timeout_s = float(startup_timeout_s)
        self.loss_action = loss_action
        self.W = self.N + 1 if window is None else min(int(window), self.N + 1)
        self.x = np.full((self.W, 2), np.nan)
        self.meas_send_ns = np.full(self.W, 0, dtype=np.int64)  # touched now, not in the loop
        # applied actuations: a list for a finite run (as many as arrive), a ring of the last
        # W rows for a run until stopped
        self._ev_ring = np.full((self.W, 4), np.nan) if self.until_stopped else None
        self._buf = bytearray(MEASUREMENT_STRUCT.size)
        self._end = bytearray(END_STRUCT.size)
        self._stop = False
        self.Phi_h, self.G_h = zoh(self.A, self.B, self.h)

    def request_stop(self) -> None:
        self._stop = True

    def _advance(self, x: np.ndarray, dt: float, u: float) -> np.ndarray:
        if dt <= 0.0:
            return x
        if dt == self.h:
            return self.Phi_h @ x + self.G_h * u
        # arbitrary dt (an actuation's arrival): the compiled exponential; SciPy's expm per event
        # cost ~100 µs of interpreter time, twice a period, and starved the plant's CPU at 1 kHz
        return zoh_advance(self.A, self.B, x, float(u), float(dt))

    def _send_end(self, seq: int, status: int) -> None:
        pack_end_into(self._end, 0, self.tag, seq & 0xFFFFFFFF, time.time_ns(), status)
        for _ in range(3):
            try:
                self.tr.send(Channel.END, self._end)
            except Exception:
                return

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the per-event exponential before the run is
        announced ready."""
        zoh_advance(self.A, self.B, np.zeros(len(self.B)), 0.0, 0.5 * self.h)
        sense(self.ec, self.keys, self._tn, 0, 0.0, 0.0)
        actuate(self.ec, 0.0)

    def run(self) -> RealtimePlantResult:
        # A collection of the interpreter's heap (numpy, scipy, zenoh) stops this process for
        # tens of ms: longer than the controller's loss window. The loop's garbage is acyclic
        # (tuples of floats), so reference counting frees it and the collector can wait.
        with FrozenGC():
            return self._run()

    def _run(self) -> RealtimePlantResult:
        h, N, W = self.h, self.N, self.W
        ring = self._ev_ring
        n_ev = 0
        x = self.x0.copy()
        u_cur = 0.0
        t_last = 0.0  # plant time of x
        pending: deque = deque()
        events = []
        counters: dict = {}
        status, message = "complete", ""
        first_act = None
        last_act = None
        loss_after = self.timeout_periods * h
        # sample instants on the grid k h of CLOCK_MONOTONIC: the controller puts its deadlines at
        # a known phase after them without a handshake
        now_m, now_ns = time.monotonic(), time.time_ns()
        t0 = grid_start(now_m, h, 0.05)
        t0_ns = now_ns + int(round((t0 - now_m) * 1e9))  # plant time 0 on the common clock (ns since the epoch)
        k = 0
        safe = 0.0
        end_at = None
        last_seq = -1
        while True:
            if self._stop:
                status = "stopped" if self.until_stopped else "interrupted"
                message = "plant stopped by signal"
                break
            now = time.monotonic() - t0
            t_meas = k * h if k <= N else float("inf")
            t_apply = pending[0][0] if pending else float("inf")
            t_next = min(t_meas, t_apply, end_at if end_at is not None else float("inf"))
            if first_act is None and now > self.startup_timeout_s:
                status, message = "peer_lost", f"plant: no actuation from the controller within {self.startup_timeout_s:g} s"
                break
            if last_act is not None and end_at is None and now - last_act > loss_after:
                safe = u_cur if self.loss_action == "hold" else 0.0
                status = "peer_lost"
                message = (f"plant: lost the controller: no actuation for {self.timeout_periods} periods "
                           f"({loss_after * 1e3:g} ms) at t = {now:.3f} s; input "
                           f"{'held at %.6g' % safe if self.loss_action == 'hold' else 'set to 0'}")
                break
            wait = t_next - now
            if wait > 0.0:
                rx = self.tr.recv(min(wait, 0.5 * h))
                if rx is not None:
                    arrival = time.monotonic() - t0
                    try:
                        msg = decode(rx.data, self.tag)
                    except CodecError as exc:
                        counters[exc.kind_name] = counters.get(exc.kind_name, 0) + 1
                        continue
                    if not isinstance(msg, Actuation):
                        counters["wrong_channel"] = counters.get("wrong_channel", 0) + 1
                        continue
                    if msg.seq <= last_seq:
                        # a replayed or reordered actuation never reaches the input
                        counters["stale"] = counters.get("stale", 0) + 1
                        continue
                    last_seq = msg.seq
                    if first_act is None:
                        first_act = arrival
                    last_act = arrival
                    pending.append((max(arrival + self.tau, t_last), actuate(self.ec, msg.u), msg.t, arrival - msg.t))
                continue
            if t_apply <= t_meas and t_apply <= now:
                ta, u, tm, lat = pending.popleft()
                x = self._advance(x, ta - t_last, u_cur)
                t_last = ta
                u_cur = u
                if ring is None:
                    events.append((ta, u, tm, lat))
                else:
                    row = ring[n_ev % W]
                    row[0], row[1], row[2], row[3] = ta, u, tm, lat
                n_ev += 1
                continue
            if end_at is not None and now >= end_at:
                break
            if k <= N and t_meas <= now:
                x = self._advance(x, t_meas - t_last, u_cur)
                t_last = t_meas
                if not (abs(x[0]) <= self.x_bound and abs(x[1]) <= self.x_bound):
                    status = "diverged"
                    message = (f"plant: state diverged at t = {t_meas:.3f} s: |x| passed limits.x_bound = "
                               f"{self.x_bound:g} (or is not finite)")
                    break
                self.x[k % W] = x[0:2]
                y1, y2 = sense(self.ec, self.keys, self._tn, k, x[0], x[1])
                send_ns = time.time_ns()
                self.meas_send_ns[k % W] = send_ns
                pack_measurement_into(self._buf, 0, self.tag, k, send_ns, t_meas, y1, y2, u_cur)
                self.tr.send(Channel.MEAS, self._buf)
                k += 1
                if k > N:
                    end_at = t_meas + 2.0 * h  # let the last actuations arrive
        wall = time.monotonic() - t0
        if status == "complete":
            self._send_end(N + 1, 0)
        else:
            self._send_end(k, {"peer_lost": 1, "interrupted": 2, "stopped": 2, "diverged": 3}.get(status, 1))
        if ring is None:
            ev, ev_first = np.array(events, dtype=float).reshape(-1, 4), 0
        else:
            ev, ev_first = unroll(ring, n_ev)
            ev = ev[: min(n_ev, W)]
        xs, first = unroll(self.x, k)
        ms, _ = unroll(self.meas_send_ns, k)
        return RealtimePlantResult(status, message, k, xs, ms, ev, counters, wall, safe, t0_ns, first, ev_first, k)
