"""`dstr record`: the MCAP recorder, a process of its own on the bus (like a bag recorder).

It stays off the control loop: it only listens. configure (transport, MCAP
writer, metadata) -> run (receive -> decode -> write; flush a chunk every
``flush_s``) -> close (finalise the file on SIGINT/SIGTERM or when idle).
After a SIGKILL the file has no footer, and :func:`recording.logread.read_log`
recovers every message up to the last flushed chunk.

Frames that fail decoding, whose kind does not belong on the channel they
came on (``wrong_channel``) or, in lockstep, whose sequence number lies
outside the run (``out_of_order``: past N + 1) go to ``/dstr/rejected``
with the reason, never to the loop's channels; the recorder's result
counts them by reason. When the launcher hands over the run's outcome
(statuses, exits and the controller's and plant's frame counters, in
``<out>.outcome.json``) before stopping the recorder, it is stored as the
metadata record ``dstr.outcome`` so that `dstr report` can show it.

A run until stopped (``simulation.duration = inf``) has no N: no seq is out of
the run. A stop signal that reaches the recorder with the loop (a signal to the
process group) still records what the loop sends while it stops
(:data:`STOP_GRACE_S`, by send time), and waits up to :data:`SERVICE_OUTCOME_WAIT_S` for the
launcher's account of what was sent, so that such a stop leaves a complete log.
Its real-time channels (``/dstr/timing``, ``/dstr/applied``) come from the
processes' windows: the last ``run.window_samples`` cycles and actuations,
which the ``dstr.log`` record states (``timing_cycles``, ``applied_events``).
The MCAP writer's chunk index, which grows with the file, is kept on disk
instead of in memory (:class:`recording.mcaplog.LogWriter` ``spool_index``).
"""

from __future__ import annotations

import faulthandler
import json
import os
import signal
import sys
import time
from pathlib import Path

from bus.codec import Actuation, End, Measurement, Telemetry, decode, run_tag_for
from bus.errors import CodecError
from bus.transport import Channel, open_transport
from recording.mcaplog import EFFECTS_ATTACHMENT, DiskError, LogWriter, versions
from recording.results import load_result, save_result_dict
from recording.seqranges import SeqRanges, count_in, missing_ranges

__all__ = ["run_recorder", "frame_values", "read_progress", "DRAIN_QUIET_S", "DRAIN_MAX_S", "RECORDER_NICE", "STACKS_SIGNAL",
           "STOP_GRACE_S", "SERVICE_OUTCOME_WAIT_S", "BARE_ENV",
           "IDLE_LEAVE_LAG_S", "IDLE_ENTER_LAG_S", "RECORDER_BUS_NICE"]

_CHANNEL_OF = {Measurement: Channel.MEAS, Actuation: Channel.ACT, Telemetry: Channel.TELE, End: Channel.END}
#: the channels a recorder subscribes to: every kind of frame the loop sends
_SUBSCRIBE = frozenset(_CHANNEL_OF.values())


def frame_values(msg, h: float) -> tuple[str, tuple]:
    """The channel key and field values (in ``recording.mcaplog.FIELDS`` order) of a decoded
    frame; telemetry's ``t`` is seq * h."""
    t = type(msg)
    if t is Measurement:
        return "meas", (msg.seq, msg.t, msg.x1, msg.x2, msg.u_applied, msg.send_ns)
    if t is Actuation:
        return "act", (msg.seq, msg.t, msg.u, msg.meas_recv_ns, msg.step_ns, msg.send_ns)
    if t is Telemetry:
        return "tele", (msg.seq, msg.seq * h, msg.r, msg.xm1, msg.xm2, msg.th1, msg.th2, msg.thr, msg.send_ns)
    if t is End:
        return "end", (msg.seq, msg.status, msg.send_ns)
    raise TypeError(t)


def run_recorder(cfg, cfg_dict: dict, settings, run_id: str, log_path: str, out: str | None,
                 flush_s: float = 0.05, on_loop_end=None, effects: str | None = None) -> int:
    """Record every frame of run ``run_id`` into ``log_path`` until stopped or idle.

    Parameters
    ----------
    cfg : dstr.config.Config
        The run's config (read by attribute).
    cfg_dict : dict
        The same config as plain data, stored in the log's ``dstr.config`` record.
    settings : bus.settings.TransportSettings
        The recorder's transport endpoints.
    out : str, optional
        The result path the launcher reads; ``<out>.progress`` holds the number of
        frames written so far (the launcher waits while it grows), and
        ``<out>.outcome.json``, when the launcher writes it, the run's outcome and the
        frames each loop process sent (``expected``).
    on_loop_end : callable, optional
        Called once the recording loop has ended, before the file is finalised
        (the process shell makes late stop signals harmless there).
    effects : str, optional
        The run's realised effects (CSV), stored as the attachment
        :data:`recording.mcaplog.EFFECTS_ATTACHMENT`.

    Returns
    -------
    int
        0 when the log was finalised (complete or not: the result says which), 1 when
        the disk was full or failed (what was written before stays readable).
    """
    stop = {"flag": False}

    def handler(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    if os.environ.get(BARE_ENV):
        return _run_bare(cfg, settings, run_id, out, stop, on_loop_end)
    # every thread's stack to stderr on SIGUSR1, from C (no bytecode needs to run): the
    # launcher asks for it before it kills a recorder it judged stalled
    faulthandler.register(STACKS_SIGNAL, all_threads=True)
    tag = run_tag_for(run_id)
    h = cfg.simulation.h
    from study.samples import n_samples, until_stopped

    service = until_stopped(cfg)
    # lockstep: every loop frame has seq <= N + 1 (N + 1: a safe-state actuation after the last
    # sample); a run until stopped has no N
    max_seq = n_samples(cfg.simulation.duration, h) + 1 if cfg.run.mode == "lockstep" and not service else None
    rejected: dict = {}
    got = {k: SeqRanges() for k in ("meas", "act", "tele")}

    def reject(rx, reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1
        w.write("rejected", {"reason": reason, "channel": rx.channel.value, "length": len(rx.data),
                             "hex": bytes(rx.data).hex()}, rx.recv_ns, rx.recv_ns, 0)

    idle_limit = max(3.0 * cfg.run.peer_timeout_s, 10.0)
    progress = _Progress(out)
    outcome_file = Path(str(out) + ".outcome.json") if out else None
    expected = None
    w = LogWriter(log_path, chunk_size=cfg.log.chunk_kib * 1024, spool_index=service,
                  compression=cfg.log.compression, attachments=bool(effects), encoding=cfg.log.encoding)
    try:
        w.metadata("dstr.config", {"config": json.dumps(cfg_dict)})
        w.metadata("dstr.run", {"run_id": run_id, "transport": cfg.transport.kind, "mode": cfg.run.mode,
                                "h": repr(h), "tau": repr(cfg.simulation.tau),
                                "duration": repr(cfg.simulation.duration),
                                "clock": "time.time_ns(): CLOCK_REALTIME, ns since the Unix epoch",
                                "started_ns": str(time.time_ns())})
        w.metadata("dstr.versions", versions())
        if effects:
            w.attachment(EFFECTS_ATTACHMENT, "text/csv", Path(effects).read_bytes())
        from bus.settings import ZenohSettings

        cap = int(os.environ.get(QUEUE_FRAMES_ENV, "0") or 0) or RECORDER_QUEUE_FRAMES
        # a recorder takes the loop's three frames a period: a deeper preallocated ring (4 MiB,
        # 22 s of 1 kHz) keeps a backlog out of its memory's high-water mark
        backend = ({"queue_frames": cap, "ring_frames": RECORDER_RING_FRAMES, "take_period_s": RECORDER_TAKE_S}
                   if isinstance(settings, ZenohSettings) else {})
        with open_transport(settings, run_id, _SUBSCRIBE, profile=cfg.wire.profile, h=h, **backend) as tr:
            _widen_receive_buffer(tr)
            # Lower this thread, after the transport's own threads have started: they keep taking
            # frames off the bus into memory (in real time a little below the loop's priority)
            # while this thread (formatting and writing, the costly part) waits for a CPU.
            prio = _WriterPriority(realtime=cfg.run.mode == "realtime")
            newest_ns = 0  # send_ns of the newest loop frame written: how far behind the log is
            if out:
                Path(str(out) + ".ready").write_text("ready")
            t_start = time.monotonic()
            outcome_until = 0.0
            seen_end = False
            last_rx = None
            last_flush = time.monotonic()
            draining = False
            drain_cap = 0.0
            close_at = float("inf")
            stop_ns = 0
            armed_frames = 0  # frames written when the stall trace was last armed
            keep_ns = 0  # frames sent up to this [ns, the senders' clock] are the loop's, and recorded
            while True:
                now = time.monotonic()
                if stop["flag"] and not draining:
                    # Take every frame sent before the stop, in flight or queued (a recorder that
                    # fell behind has a backlog). Close once every frame the loop sent is in, or
                    # when a poll finds the bus empty and it has been quiet for DRAIN_QUIET_S.
                    draining = True
                    drain_cap = now + DRAIN_MAX_S
                    stop_ns = time.time_ns()  # the senders' clock: send_ns is time.time_ns() too
                    # should draining ever hang, say where (stderr goes into the launcher's
                    # report) before the launcher's stall limit kills us; re-armed at each flush
                    # that writes frames, as the launcher's limit is
                    faulthandler.dump_traceback_later(FINALISE_TRACE_S, exit=False)
                    armed_frames = w.frames
                    # a Ctrl-C reaches every process at once: once the loop has ended (an END was
                    # seen) give the launcher a moment to hand over the run's outcome (it writes it
                    # when the loop processes have exited)
                    # (a finite run too: a busy CPU can keep the launcher from handing it over for
                    # seconds after the loop's END, and a log without it lacks dstr.outcome)
                    outcome_until = now + SERVICE_OUTCOME_WAIT_S
                    # a run until stopped: by the frame's send time, not by when it comes in (a
                    # recorder that fell behind reads the loop's last frames long after the stop)
                    keep_ns = stop_ns + (int(STOP_GRACE_S * 1e9) if service else 0)
                if draining and expected is None and outcome_file is not None and outcome_file.exists():
                    expected = _expected(outcome_file)
                if draining and now >= close_at:
                    break
                if draining and now >= drain_cap:
                    print(f"dstr record: still draining after {DRAIN_MAX_S:g} s; closing the log", file=sys.stderr)
                    break
                if last_rx is None and now - t_start > cfg.run.startup_timeout_s + idle_limit:
                    print("dstr record: no frame received; closing the log", file=sys.stderr)
                    break
                rx = tr.recv(0.02)
                for bad, reason in tr.take_rejected():  # frames the classic profile's wrapper refused
                    reject(bad, reason)
                if rx is None:
                    # an empty poll: nothing is queued. Only now may quiet time close the log, so a
                    # recorder that was off the CPU for a while reads its backlog before it decides.
                    now = time.monotonic()
                    quiet = now - (last_rx if last_rx is not None else t_start)
                    # a run until stopped waits for the outcome even before an END: its realtime
                    # controller sends none when it stops
                    wait_outcome = (outcome_file is not None and expected is None and now < outcome_until
                                    and (seen_end or service))
                    if draining and expected is not None and _have_all(got, expected):
                        break  # every frame the loop sent is in, and nothing more is queued
                    if draining and quiet >= DRAIN_QUIET_S and not wait_outcome:
                        break
                    if last_rx is not None and quiet > idle_limit:
                        print(f"dstr record: bus idle for {idle_limit:g} s; closing the log", file=sys.stderr)
                        break
                else:
                    last_rx = time.monotonic()
                    try:
                        msg = decode(rx.data, tag)
                    except CodecError as exc:
                        reject(rx, exc.kind_name)
                    else:
                        if _CHANNEL_OF[type(msg)] is not rx.channel:
                            reject(rx, "wrong_channel")
                        elif max_seq is not None and not isinstance(msg, End) and msg.seq > max_seq:
                            reject(rx, "out_of_order")
                        elif draining and msg.send_ns > keep_ns and not isinstance(msg, End):
                            # sent after the stop: the backlog is taken. Not recorded; close soon,
                            # but take the ENDs a Ctrl-C to the whole group makes the loop send
                            close_at = min(close_at, last_rx + DRAIN_QUIET_S)
                        else:
                            key, values = frame_values(msg, h)
                            w.write_values(key, values, rx.recv_ns, msg.send_ns, msg.seq)
                            if msg.send_ns > newest_ns:
                                newest_ns = msg.send_ns
                            if key == "end":
                                seen_end = True
                            else:
                                got[key].add(msg.seq)
                if time.monotonic() - last_flush >= flush_s:
                    w.flush()
                    progress.update(w.frames)
                    last_flush = time.monotonic()
                    prio.update((time.time_ns() - newest_ns) * 1e-9 if newest_ns else 0.0, draining)
                    if draining and w.frames != armed_frames:
                        faulthandler.dump_traceback_later(FINALISE_TRACE_S, exit=False)
                        armed_frames = w.frames
            prio.update(0.0, True)  # finalising: at nice RECORDER_NICE, never starved
            if on_loop_end is not None:
                on_loop_end()  # the loop has ended; a late signal must not kill the finalising
            # finalising writes a few records and a small result: should it ever hang, say where
            # before the launcher's stall limit (dstr.launcher.RECORDER_STALL_S) kills us
            faulthandler.dump_traceback_later(FINALISE_TRACE_S, exit=False)
            if expected is None and outcome_file is not None and outcome_file.exists():
                expected = _expected(outcome_file)
            completeness = _completeness(got, expected)
            dropped = {k: v for k, v in getattr(tr, "dropped", {}).items() if v}
            if dropped:
                completeness["queue_dropped"] = dropped
                print(f"dstr record: the receive queue was full ({cap} frames); frames dropped, not logged: "
                      + ", ".join(f"{k} {v}" for k, v in dropped.items()), file=sys.stderr)
            # Finalise the file (and hand back the result) before the bus is closed: a transport
            # that is slow to close must not cost the log its summary if the launcher loses
            # patience and kills us.
            _store_outcome(w, out)
            windows = _store_realtime_timing(w, out)
            w.metadata("dstr.log", {k: json.dumps(v) for k, v in {**completeness, **windows}.items()})
            w.close()
            progress.update(w.frames)
            if out:
                save_result_dict(out, {"status": "complete", "counts": w.counts, "rejected": rejected,
                                       "log": str(log_path), **completeness})
    except DiskError as exc:
        # the disk is full or failing: stop writing, keep what is on disk readable, say so
        if on_loop_end is not None:
            on_loop_end()  # a stop signal must not turn this exit into a kill
        print(f"dstr record: {exc}", file=sys.stderr)
        w.abandon()
        if out:
            save_result_dict(out, {"status": "disk_error", "message": str(exc), "counts": w.counts,
                                   "rejected": rejected, "log": str(log_path), "log_complete": False,
                                   "disk_error_at": w.first_failed_sample, "disk_on_disk": w.on_disk,
                                   **{k: v for k, v in _completeness(got, expected).items() if k != "log_complete"}})
        faulthandler.cancel_dump_traceback_later()
        return 1
    finally:
        w.close()
        progress.close()
    faulthandler.cancel_dump_traceback_later()
    return 0


def _run_bare(cfg, settings, run_id: str, out: str | None, stop: dict, on_loop_end) -> int:
    """Benchmarks only (:data:`BARE_ENV`): subscribe to the run's channels as the recorder
    does and take nothing off the bus, until stopped or until the launcher's outcome file says
    the loop has ended. Zenoh: frames reach the session and go to zenoh's own ring of one,
    and no Python code runs for them; CAN: the socket joins the group and is never read. No
    log is written. What this costs the loop is the floor of any listener on the bus."""
    from bus.settings import ZenohSettings

    backend = {"discard": True} if isinstance(settings, ZenohSettings) else {}
    outcome_file = Path(str(out) + ".outcome.json") if out else None
    # a bound on the wait: the run's start-up, then its samples at 1,000 lockstep steps/s at least
    from study.samples import n_samples, until_stopped

    limit = cfg.run.startup_timeout_s + (3600.0 if until_stopped(cfg)
                                         else n_samples(cfg.simulation.duration, cfg.simulation.h) / 1000.0 + 60.0)
    with open_transport(settings, run_id, _SUBSCRIBE, profile=cfg.wire.profile, h=cfg.simulation.h, **backend):
        if out:
            Path(str(out) + ".ready").write_text("ready")
        t0 = time.monotonic()
        while not stop["flag"] and time.monotonic() - t0 < limit:
            if outcome_file is not None and outcome_file.exists():
                break
            time.sleep(0.02)
        if on_loop_end is not None:
            on_loop_end()
    if out:
        save_result_dict(out, {"status": "bare", "counts": {}, "rejected": {}, "log": None, "log_complete": False})
    return 0


class _Progress:
    """``<out>.progress``: frames written so far, as 8 bytes rewritten in place (the launcher
    waits for the recorder while this grows)."""

    def __init__(self, out: str | None) -> None:
        self._fd = None
        if out:
            self._fd = os.open(str(out) + ".progress", os.O_RDWR | os.O_CREAT, 0o644)
            self.update(0)

    def update(self, frames: int) -> None:
        if self._fd is not None:
            os.pwrite(self._fd, int(frames).to_bytes(8, "little"), 0)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_progress(out: str | Path) -> int | None:
    """The frame count a recorder last wrote to ``<out>.progress`` (None: no such file yet)."""
    try:
        b = Path(str(out) + ".progress").read_bytes()
    except OSError:
        return None
    return int.from_bytes(b[:8], "little") if len(b) >= 8 else None


def _expected(outcome_file: Path) -> dict | None:
    """The frames each loop process sent, from the launcher's outcome file ({key: ranges})."""
    try:
        data = json.loads(outcome_file.read_text())
    except (OSError, ValueError):
        return None
    exp = data.get("expected")
    return {k: exp[k] for k in ("meas", "act", "tele") if k in exp} if isinstance(exp, dict) else None


def _have_all(got: dict, expected: dict) -> bool:
    return all(got[k].count >= count_in(r) and not missing_ranges(r, got[k].ranges()) for k, r in expected.items())


def _completeness(got: dict, expected: dict | None) -> dict:
    """``log_complete``, the frames the log misses per channel (``log_missing``: ranges of seq)
    and how many (``log_missing_count``); without the loop's counts, only the gaps inside
    what was received can be told."""
    out_missing, n_missing = {}, {}
    for k, g in got.items():
        have = g.ranges()
        if expected is not None and k in expected:
            miss = missing_ranges(expected[k], have)
        else:
            miss = [[a[1] + 1, b[0] - 1] for a, b in zip(have, have[1:])]
        out_missing[k] = miss
        n_missing[k] = count_in(miss)
    return {"log_complete": expected is not None and not any(n_missing.values()),
            "log_expected_known": expected is not None,
            "log_missing": out_missing, "log_missing_count": n_missing,
            "log_received": {k: g.count for k, g in got.items()}}


#: On a stop request the recorder keeps reading until every frame the loop sent is in, or
#: until a poll finds the bus empty after this long without a frame [s] ...
DRAIN_QUIET_S = 0.5
#: ... or, for a bus that never goes quiet (a peer still sending), this long [s]. A backlog the
#: recorder has fallen behind on is already queued, so this does not bound catching up: the
#: launcher waits as long as the recorder makes progress.
DRAIN_MAX_S = 600.0

#: A run until stopped: frames the loop sends within this long [s] after the recorder's own
#: stop signal (by their send time) are still recorded. A signal to the whole process group reaches the recorder as
#: it reaches the loop, which takes a moment to stop; what it sent in that moment belongs in
#: the log. Past it (only the recorder was signalled, the loop goes on) the recorder closes.
STOP_GRACE_S = 3.0
#: A recorder that has written no new frame this long [s] after its stop signal, or is still
#: finalising this long after its loop ended, writes every thread's stack to stderr (the
#: launcher's report shows it): less than the launcher's stall limit.
FINALISE_TRACE_S = 20.0
#: The signal on which the recorder writes every thread's stack to its stderr.
STACKS_SIGNAL = signal.SIGUSR1
#: How long [s] a stopped recorder waits for the launcher's account of the frames the loop sent
#: (it writes it once plant and controller have exited, the plant first): a run until stopped,
#: and a finite run whose END the recorder has seen (a Ctrl-C to the process group).
SERVICE_OUTCOME_WAIT_S = 10.0

#: Scheduling niceness the recorder's writing thread adds to its own, in both modes. The recorder
#: stays off the control loop in CPU too: when the loop's processes and the recorder want a core
#: at once, the loop gets it (a nice 10 thread weighs ~1/9 of a nice 0 one in CFS); the recorder
#: catches up from its receive queue (Zenoh: in memory; CAN: a 32 MiB socket buffer) while the loop
#: waits on the bus. In lockstep its bus threads keep the loop's priority (in real time see
#: :data:`RECORDER_BUS_NICE`): they only move frames into that queue, and a bus thread starved of
#: the CPU would fill the link to it and lose frames.
RECORDER_NICE = 10
#: Real time: the writing thread runs in the SCHED_IDLE class (a CPU's leftovers only) while the
#: log keeps up with the loop, and at :data:`RECORDER_NICE` once the newest frame it wrote was
#: sent more than :data:`IDLE_LEAVE_LAG_S` [s] ago; it goes back to SCHED_IDLE when it has caught
#: up to within :data:`IDLE_ENTER_LAG_S` [s], and it drains and finalises the log at
#: RECORDER_NICE. The loop's plant, bus threads and recorder share the CPUs that the isolated
#: loop thread leaves, and at nice 10 the writing still took enough of them to put 1 ms on the
#: Zenoh latency's p99 (docs/realtime.md, "Where the latency goes"); with both CPUs busy, a
#: SCHED_IDLE writer alone would fall behind without bound, hence the way back. Only where the
#: thread may leave SCHED_IDLE again (CAP_SYS_NICE, or RLIMIT_NICE allowing nice 10): elsewhere
#: it stays at RECORDER_NICE.
IDLE_LEAVE_LAG_S = 1.0
IDLE_ENTER_LAG_S = 0.2
#: Real time: niceness the recorder's other threads (its transport's: Zenoh's runtime threads and
#: the taker) add to theirs. They only move frames from the bus into the recorder's queue, and
#: they wake for every frame on the CPUs the plant and the loop's own bus threads use, where at
#: the loop's priority they lengthened the Zenoh latency's tail (docs/realtime.md). Not
#: SCHED_IDLE, nor as low as the writer: with both CPUs busy, a nice 5 thread still gets about a
#: quarter of one, many times what moving 3,000 frames a second takes, so the link to the
#: recorder never fills (with SCHED_IDLE it did, and frames were lost).
RECORDER_BUS_NICE = 5


class _WriterPriority:
    """The recorder's writing thread's scheduling: :data:`RECORDER_NICE` in both modes, and in real
    time SCHED_IDLE while the log keeps up (:data:`IDLE_LEAVE_LAG_S`), with the process's other
    threads at :data:`RECORDER_BUS_NICE`. Make it from the writing thread, after the transport
    has started its threads."""

    def __init__(self, realtime: bool) -> None:
        self.idle = False
        #: times the thread left SCHED_IDLE because the log fell behind
        self.left_idle = 0
        try:
            os.nice(RECORDER_NICE)  # Linux: a thread's niceness is its own
        except (OSError, AttributeError) as exc:  # not permitted or not POSIX: normal priority
            print(f"dstr record: warning: cannot lower priority ({exc})", file=sys.stderr)
        self.may_idle = realtime and _may_leave_idle()
        if self.may_idle:
            self._set(True)
        if realtime:
            _lower_other_threads(RECORDER_BUS_NICE)

    def update(self, lag_s: float, draining: bool) -> None:
        """After a flush: ``lag_s`` [s] since the newest frame written was sent."""
        if not self.may_idle:
            return
        if self.idle and (draining or lag_s > IDLE_LEAVE_LAG_S):
            if not draining:
                self.left_idle += 1
            self._set(False)
        elif not self.idle and not draining and lag_s < IDLE_ENTER_LAG_S:
            self._set(True)

    def _set(self, idle: bool) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE if idle else os.SCHED_OTHER, os.sched_param(0))
        except OSError as exc:  # cannot happen once _may_leave_idle said yes; say so, and stop trying
            print(f"dstr record: warning: cannot change the writing thread's class ({exc})", file=sys.stderr)
            self.may_idle = False
            return
        self.idle = idle


def _lower_other_threads(nice: int) -> None:
    """Add ``nice`` to the niceness of every other thread of this process (the transport's, started
    before): Linux only, best effort (a thread that ended meanwhile is skipped)."""
    import threading

    me = threading.get_native_id()
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return
    for tid in tids:
        if tid == me:
            continue
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(os.getpriority(os.PRIO_PROCESS, tid) + nice, 19))
        except OSError:
            pass


def _may_leave_idle() -> bool:
    """Whether a thread of this process, at its niceness, may go to SCHED_IDLE and come back to
    SCHED_OTHER (Linux: needs CAP_SYS_NICE, or an RLIMIT_NICE that allows the niceness). Tried on a
    thread of its own, which inherits the caller's niceness, so the caller is never left idle."""
    import threading

    if not hasattr(os, "SCHED_IDLE"):
        return False
    ok = []

    def trial() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            ok.append(True)
        except OSError:
            pass

    t = threading.Thread(target=trial, name="dstr-sched-trial", daemon=True)
    t.start()
    t.join(5.0)
    return bool(ok)


#: Most frames the recorder's Zenoh receive queue holds [frames]: ~220 MB at ~210 B per
#: queued frame, ~350 s of 1 kHz traffic (3 frames per sample) that the recorder may fall
#: behind by before it drops (and counts, and the log says which) rather than grow without
#: bound. The counterpart of the CAN socket buffer below.
RECORDER_QUEUE_FRAMES = 1 << 20
#: Zenoh: the recorder's preallocated receive slots [frames] (bus.zenoh_transport.RING_FRAMES)
RECORDER_RING_FRAMES = 1 << 16
#: Zenoh: how often the recorder's transport takes the frames that have come in, in one batch
#: [s] (bus.zenoh_transport, ``take_period_s``): no thread wakes per frame, which on a VM is
#: most of the cost of receiving one; ``log_time`` is when a frame was taken, this much late at most.
RECORDER_TAKE_S = 0.005
#: Fault injection for tests: a smaller bound on the Zenoh receive queue [frames].
QUEUE_FRAMES_ENV = "DSTR_FAULT_RECORDER_QUEUE_FRAMES"
#: Benchmarks only: with this environment variable set (non-empty), the recorder is a bare
#: subscriber that takes nothing off the bus and writes no log (:func:`_run_bare`).
BARE_ENV = "DSTR_BENCH_BARE_RECORDER"

#: Receive buffer the recorder asks for on CAN [bytes]. The loop's endpoints recover a lost
#: frame by retransmission; the recorder cannot, and a 2 MiB buffer (the transport's 1 MiB,
#: doubled by the kernel) rides out only ~0.2 s of a starved recorder at lockstep rates (each
#: small datagram costs ~1.2 kB of buffer); 256 MiB hold ~200,000 frames, a whole 40 s seed run
#: at full lockstep speed, even if the recorder got no CPU. socketcan likewise: in the vcan VM a
#: recorder behind the loop lost the last frames of a 0.3 s run with the stock buffer.
RECORDER_RCVBUF_BYTES = 256 << 20


def _widen_receive_buffer(tr) -> int | None:
    """Grow the recorder's CAN socket buffer (udp_multicast or socketcan) as far as permitted;
    returns the size the kernel reports, or None when not applicable."""
    widen = getattr(tr, "widen_receive_buffer", None)  # a CAN endpoint, or the classic profile over one
    return widen(RECORDER_RCVBUF_BYTES) if widen is not None else None


def _store_outcome(w: LogWriter, out: str | None) -> None:
    """Copy the launcher's outcome file (if it wrote one) into the log as ``dstr.outcome``."""
    if not out:
        return
    p = Path(str(out) + ".outcome.json")
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return
    w.metadata("dstr.outcome", {k: v for k, v in data.items()})


def _ns(seconds: float) -> int:
    """A duration of the controller's per-cycle record [s, from a ns clock] in whole ns (the
    clock's resolution; an integer compresses to a few bytes where the float's last digits do
    not); a cycle without that figure (not finite) is 0."""
    import math

    return round(seconds * 1e9) if math.isfinite(seconds) else 0


def _store_realtime_timing(w: LogWriter, out: str | None) -> dict:
    """Real-time runs: write the controller's per-cycle timing and the plant's applied actuations.

    The loop processes write their records when they exit, before the
    launcher stops the recorder, so they are read from the run directory here
    (off the control loop) instead of being sent over the bus every cycle. Of a
    run until stopped they hold the last ``run.window_samples`` cycles and
    actuations; returns what the channels cover, for the ``dstr.log`` record:
    ``timing_cycles`` ([first, last] cycle) and ``applied_events`` ([first, last]
    actuation applied, counted from 0), each with ``*_window`` true when earlier
    ones were not kept.
    """
    if not out:
        return {}
    import numpy as np

    cover: dict = {}
    run_dir = Path(out).parent
    c, p = run_dir / "controller.npz", run_dir / "plant.npz"
    if c.exists():
        res = load_result(c)
        if "log" in res:
            from controller.realtime import LOG_COLUMNS

            col = {n: i for i, n in enumerate(LOG_COLUMNS)}
            L = res["log"]
            first = int(res.get("log_first", 0))  # row i is cycle first + i
            rows = np.flatnonzero(np.isfinite(L[:, 0]))
            if rows.size:
                cover["timing_cycles"] = [first + int(rows[0]), first + int(rows[-1])]
            cover["timing_window"] = first > 0
            for i in rows:
                k = first + int(i)
                row = L[i]
                t_ns = int(row[col["wall_s"]] * 1e9)
                w.write("timing", {"seq": int(k), "meas_seq": int(row[col["meas_seq"]]),
                                   "wake_late_ns": _ns(row[col["wake_late_s"]]),
                                   "meas_age_ns": _ns(row[col["meas_age_s"]]),
                                   "step_ns": _ns(row[col["step_s"]]), "cycle_ns": _ns(row[col["cycle_s"]])},
                        t_ns, t_ns, int(k))
            w.metadata("dstr.realtime", {k: res[k] for k in ("status", "cycles", "overruns", "overruns_waiting",
                                                             "skipped", "bad_frames", "reused", "gc_collections",
                                                             "phase_s", "probe") if k in res})
    if p.exists():
        res = load_result(p)
        if "events" in res:
            ev = np.asarray(res["events"]).reshape(-1, 4)
            base = int(res.get("t0_ns", 0))
            e0 = int(res.get("events_first", 0))  # row i is the (e0 + i)-th actuation applied
            if len(ev):
                cover["applied_events"] = [e0, e0 + len(ev) - 1]
            cover["applied_window"] = e0 > 0
            for i, (ta, u, tm, lat) in enumerate(ev):
                t_ns = base + int(ta * 1e9)
                w.write("applied", {"t_apply": float(ta), "u": float(u), "t_meas": float(tm), "latency_s": float(lat)},
                        t_ns, t_ns, e0 + i)
    return cover
