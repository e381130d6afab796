"""`dstr record`: the MCAP recorder, a process of its own on the bus (like a bag recorder).

It stays off the control loop: it only listens. configure (transport, MCAP
writer, metadata) -> run (receive -> decode -> write; flush a chunk every
``flush_s``) -> close (finalise the file on SIGINT/SIGTERM or when idle).
After a SIGKILL the file has no footer, and :func:`dstr.mcaplog.read_log`
recovers every message up to the last flushed chunk.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

from bus.codec import Actuation, End, Measurement, Telemetry, decode, run_tag_for
from bus.errors import CodecError
from bus.transport import Channel, open_transport
from dstr.config import Config, config_to_dict
from dstr.mcaplog import LogWriter, versions

__all__ = ["run_recorder", "frame_to_body"]

_CH_KEY = {Channel.MEAS: "meas", Channel.ACT: "act", Channel.TELE: "tele", Channel.END: "end"}


def frame_to_body(msg, h: float) -> tuple[str, dict]:
    """The channel key and JSON body of a decoded frame."""
    if isinstance(msg, Measurement):
        return "meas", {"seq": msg.seq, "t": msg.t, "x1": msg.x1, "x2": msg.x2, "u_applied": msg.u_applied,
                        "send_ns": msg.send_ns}
    if isinstance(msg, Actuation):
        return "act", {"seq": msg.seq, "t": msg.t, "u": msg.u, "meas_recv_ns": msg.meas_recv_ns,
                       "step_ns": msg.step_ns, "send_ns": msg.send_ns}
    if isinstance(msg, Telemetry):
        return "tele", {"seq": msg.seq, "t": msg.seq * h, "r": msg.r, "xm1": msg.xm1, "xm2": msg.xm2,
                        "theta1": msg.th1, "theta2": msg.th2, "theta_r": msg.thr, "send_ns": msg.send_ns}
    if isinstance(msg, End):
        return "end", {"seq": msg.seq, "status": msg.status, "send_ns": msg.send_ns}
    raise TypeError(type(msg))


def run_recorder(cfg: Config, settings, run_id: str, log_path: str, out: str | None,
                 flush_s: float = 0.05) -> int:
    """Record every frame of run ``run_id`` into ``log_path`` until stopped or idle."""
    stop = {"flag": False}

    def handler(signum, frame):
        stop["flag"] = True

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    tag = run_tag_for(run_id)
    h = cfg.simulation.h
    subscribe = frozenset({Channel.MEAS, Channel.ACT, Channel.TELE, Channel.END})
    idle_limit = max(3.0 * cfg.run.peer_timeout_s, 10.0)
    w = LogWriter(log_path)
    try:
        w.metadata("dstr.config", {"config": json.dumps(config_to_dict(cfg))})
        w.metadata("dstr.run", {"run_id": run_id, "transport": cfg.transport.kind, "mode": cfg.run.mode,
                                "h": repr(h), "tau": repr(cfg.simulation.tau),
                                "duration": repr(cfg.simulation.duration),
                                "clock": "time.time_ns(): CLOCK_REALTIME, ns since the Unix epoch",
                                "started_ns": str(time.time_ns())})
        w.metadata("dstr.versions", versions())
        with open_transport(settings, run_id, subscribe) as tr:
            if out:
                Path(str(out) + ".ready").write_text("ready")
            t_start = time.monotonic()
            last_rx = None
            last_flush = time.monotonic()
            draining_until = None
            while True:
                now = time.monotonic()
                if stop["flag"] and draining_until is None:
                    draining_until = now + 0.2  # take what is still in flight, then close
                if draining_until is not None and now >= draining_until:
                    break
                if last_rx is None and now - t_start > cfg.run.startup_timeout_s + idle_limit:
                    print("dstr record: no frame received; closing the log", file=sys.stderr)
                    break
                if last_rx is not None and now - last_rx > idle_limit:
                    print(f"dstr record: bus idle for {idle_limit:g} s; closing the log", file=sys.stderr)
                    break
                rx = tr.recv(0.02)
                if rx is not None:
                    last_rx = time.monotonic()
                    try:
                        msg = decode(rx.data, tag)
                    except CodecError as exc:
                        w.write("rejected", {"reason": exc.kind_name, "channel": rx.channel.value,
                                             "length": len(rx.data), "hex": bytes(rx.data).hex()},
                                rx.recv_ns, rx.recv_ns, 0)
                    else:
                        key, body = frame_to_body(msg, h)
                        w.write(key, body, rx.recv_ns, msg.send_ns, msg.seq)
                if time.monotonic() - last_flush >= flush_s:
                    w.flush()
                    last_flush = time.monotonic()
    finally:
        w.close()
    if out:
        from dstr.processes import save_result_dict

        save_result_dict(out, {"status": "complete", "counts": w.counts, "log": str(log_path)})
    return 0
