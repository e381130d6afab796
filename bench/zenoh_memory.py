"""Resident memory of a Zenoh receiver per frame received, by the way it takes frames.

Usage::

    python bench/zenoh_memory.py [--json] [--seconds 90] [--rate 3000] [--warmup 10]
                                 [--receivers callback,fifo,transport,transport-spin]

For each receiver, two fresh processes on a per-run unix socket: a sender that
publishes 48-byte frames at about ``--rate`` per second through
:class:`bus.zenoh_transport.ZenohTransport`, and a receiver that takes them

* ``callback``: with a Python callback subscriber (``declare_subscriber(key, fn)``),
* ``fifo``: from a ``zenoh.handlers.FifoChannel`` drained by ``try_recv``,
* ``transport`` / ``transport-spin``: through ``ZenohTransport`` (``wait = "block"`` / ``"spin"``).

The receiver samples its ``VmRSS`` every 5 s after ``--warmup`` seconds. The row gives
the growth from the first sample to the last, in KiB and in bytes per frame received in
between, and the least-squares slope of RSS against frames over the second half of the
samples. A receiver that holds no per-frame state shows a slope near 0: its RSS rises
in the first minute or so (allocator arenas and zenoh's buffers reaching their working
size) and then holds. Everything stays on this host and every process ends by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parent
if sys.path and Path(sys.path[0] or ".").resolve() == _HERE:
    sys.path[0] = str(_HERE.parent)

from bench.soak import rss_kib  # noqa: E402  (after the checkout root is on sys.path)

__all__ = ["main"]

RECEIVERS = ("callback", "fifo", "transport", "transport-spin")
#: the receiver samples its RSS this often after the warm-up [s]
SAMPLE_EVERY_S = 5.0
_RUN_ID = "memory"


def _settings(d: str, me: str, other: str):
    from bus.ports import unixsock_endpoint
    from bus.settings import ZenohSettings

    return ZenohSettings(listen=(unixsock_endpoint(d, me),), connect=(unixsock_endpoint(d, other),))


def _sender(d: str, seconds: float, rate: float) -> dict:
    from bus.transport import Channel
    from bus.zenoh_transport import ZenohTransport

    frame = bytearray(48)
    per_ms = max(1, int(round(rate / 1000.0)))
    sent = 0
    with ZenohTransport(_settings(d, "tx", "rx"), _RUN_ID, frozenset()) as tr:
        time.sleep(1.0)  # the link comes up
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for _ in range(per_ms):
                tr.send(Channel.TELE, frame)
            sent += per_ms
            time.sleep(0.001)
    return {"sent": sent}


def _receiver(d: str, kind: str, seconds: float, warmup: float) -> dict:
    import zenoh

    from bus.transport import Channel
    from bus.zenoh_transport import ZenohTransport, key_expr

    settings = _settings(d, "rx", "tx")
    n = [0]
    marks = []
    end = time.monotonic() + seconds + 3.0  # the sender's link-up second, and its last frames
    t0 = time.monotonic()
    nxt = [t0 + 1.0 + warmup]

    def mark() -> None:
        now = time.monotonic()
        if now >= nxt[0] and now < end - 3.0:
            marks.append((now - t0, n[0], rss_kib(os.getpid())))
            nxt[0] += SAMPLE_EVERY_S

    if kind.startswith("transport"):
        wait = "spin" if kind == "transport-spin" else "block"
        with ZenohTransport(settings, _RUN_ID, frozenset({Channel.TELE}), wait=wait) as tr:
            while time.monotonic() < end:
                if tr.recv(0.05) is not None:
                    n[0] += 1
                mark()
        return {"marks": marks}
    from bus.zenoh_transport import zenoh_config

    session = zenoh.open(zenoh_config(settings))
    key = key_expr(settings, _RUN_ID, Channel.TELE)
    try:
        if kind == "callback":
            def on_sample(sample):
                str(sample.key_expr)
                sample.payload.to_bytes()
                n[0] += 1

            sub = session.declare_subscriber(key, on_sample)
        else:
            sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(4096))
        while time.monotonic() < end:
            if kind == "fifo":
                while (sample := sub.try_recv()) is not None:
                    str(sample.key_expr)
                    sample.payload.to_bytes()
                    n[0] += 1
            time.sleep(0.002)
            mark()
        sub.undeclare()
    finally:
        session.close()
    return {"marks": marks}


def _row(kind: str, seconds: float, rate: float, warmup: float) -> dict:
    me = str(Path(__file__).resolve())
    with tempfile.TemporaryDirectory(prefix="dstr-zmem-") as d:
        rx = subprocess.Popen([sys.executable, me, "--role", "rx", "--dir", d, "--receivers", kind,
                               "--seconds", repr(seconds), "--warmup", repr(warmup)],
                              stdout=subprocess.PIPE, text=True)
        tx = subprocess.Popen([sys.executable, me, "--role", "tx", "--dir", d, "--seconds", repr(seconds),
                               "--rate", repr(rate)], stdout=subprocess.PIPE, text=True)
        try:
            out_rx, _ = rx.communicate(timeout=seconds + 120)
            out_tx, _ = tx.communicate(timeout=60)
        finally:
            for p in (rx, tx):
                if p.poll() is None:
                    p.kill()
                    p.wait()
    if rx.returncode != 0 or tx.returncode != 0:
        return {"receiver": kind, "error": f"receiver exit {rx.returncode}, sender exit {tx.returncode}"}
    marks = json.loads(out_rx)["marks"]
    if len(marks) < 4:
        return {"receiver": kind, "error": f"only {len(marks)} RSS samples: run longer than --warmup + 20 s"}
    (_, n0, r0), (_, n1, r1) = marks[0], marks[-1]
    half = marks[len(marks) // 2:]
    # least-squares slope of RSS against frames over the second half: growth that goes on,
    # not the warm-up's
    fs = np.array([m[1] for m in half], float)
    rs = np.array([m[2] for m in half], float) * 1024.0
    slope = float(np.polyfit(fs, rs, 1)[0]) if np.ptp(fs) > 0 else None
    frames = n1 - n0
    return {"receiver": kind, "sent": json.loads(out_tx)["sent"], "frames_measured": frames,
            "rss_kib_after_warmup": r0, "rss_kib_end": r1, "growth_kib": r1 - r0,
            "bytes_per_frame": (r1 - r0) * 1024.0 / frames if frames > 0 else None,
            "bytes_per_frame_second_half": slope, "rss_kib_samples": [m[2] for m in marks]}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    ap = argparse.ArgumentParser(description="Zenoh receiver memory per frame, by receive path.")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seconds", type=float, default=90.0, help="sending time per receiver [s]")
    ap.add_argument("--rate", type=float, default=3000.0, help="frames per second sent")
    ap.add_argument("--warmup", type=float, default=10.0, help="time before the first RSS sample [s]")
    ap.add_argument("--receivers", default=",".join(RECEIVERS), help="comma-separated: " + ", ".join(RECEIVERS))
    ap.add_argument("--role", choices=("tx", "rx"), help=argparse.SUPPRESS)
    ap.add_argument("--dir", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    kinds = [k for k in args.receivers.split(",") if k]
    bad = [k for k in kinds if k not in RECEIVERS]
    if bad or not kinds:
        ap.error(f"--receivers: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(RECEIVERS)}")
    if not (args.seconds > args.warmup >= 0 and args.rate > 0):
        ap.error("need --seconds > --warmup >= 0 and --rate > 0")
    if args.role == "tx":
        print(json.dumps(_sender(args.dir, args.seconds, args.rate)))
        return 0
    if args.role == "rx":
        print(json.dumps(_receiver(args.dir, kinds[0], args.seconds, args.warmup)))
        return 0
    rows = [_row(k, args.seconds, args.rate, args.warmup) for k in kinds]
    if args.json:
        print(json.dumps({"seconds": args.seconds, "rate": args.rate, "warmup": args.warmup,
                          "rows": rows}))
        return 0
    print(f"{'receiver':<16}{'frames':>10}{'RSS KiB':>10}{'growth KiB':>12}{'B/frame':>9}{'2nd half':>10}")
    for r in rows:
        if "error" in r:
            print(f"{r['receiver']:<16}{r['error']}")
            continue
        bpf, b2 = r["bytes_per_frame"], r["bytes_per_frame_second_half"]
        print(f"{r['receiver']:<16}{r['frames_measured']:>10}{r['rss_kib_after_warmup']:>10}{r['growth_kib']:>12}"
              f"{bpf if bpf is None else round(bpf, 2):>9}{b2 if b2 is None else round(b2, 2):>10}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.exit(main())
