"""Heap allocations per control step, counted exactly with valgrind DHAT.

Usage::

    python bench/alloc.py [--json] [--n1 2000] [--n2 12000] [--transports inproc,zenoh,can]

Each figure is ``(blocks(N2) - blocks(N1)) / (N2 - N1)``: the difference of
two runs of the same program with ``PYTHONMALLOC=malloc`` (so every CPython
object allocation is a malloc that DHAT sees) under ``valgrind --tool=dhat``,
which cancels start-up and tear-down. Rows:

* ``loop``: the real-time controller loop (:class:`controller.realtime.RealtimeController`)
  over the in-process transport, fed by an allocation-free feeder thread;
  this is our own loop, and the goal is 0.
* ``transport:<name>``: one send + newest-frame poll of a 48-byte frame over
  that transport (zenoh, can), i.e. what the library costs per step.

Python ints above 256 are heap objects, floats and small tuples come from
free lists; that is why the loop counts in floats.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

__all__ = ["main", "dhat_blocks", "per_step"]

_TOTAL = re.compile(r"Total:\s+([\d,]+) bytes in ([\d,]+) blocks")


# valgrind's virtual CPU reports other features than the host, so numba would miss its cache and
# compile under valgrind (minutes, and millions of allocations); a generic target keys the cache
# the same way natively (the warm-up) and under valgrind.
_NUMBA_ENV = {"NUMBA_CPU_NAME": "generic", "NUMBA_CPU_FEATURES": "", "OPENBLAS_NUM_THREADS": "1"}


def _start_dhat(args: list[str], tmp: str, tag: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONMALLOC="malloc", **_NUMBA_ENV)
    cmd = ["valgrind", "--tool=dhat", f"--dhat-out-file={tmp}/{tag}.json", sys.executable,
           str(Path(__file__).resolve()), *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)


def _finish_dhat(p: subprocess.Popen, timeout: float) -> tuple[int, str]:
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise RuntimeError(f"DHAT probe did not finish within {timeout:g} s") from None
    if p.returncode != 0:
        raise RuntimeError(f"probe failed ({p.returncode}): {err[-2000:]}")
    m = _TOTAL.search(err)
    if not m:
        raise RuntimeError("no DHAT total in valgrind output:\n" + err[-2000:])
    return int(m.group(2).replace(",", "")), out


def dhat_blocks(args: list[str], timeout: float = 900.0) -> tuple[int, str]:
    """Run ``python bench/alloc.py --probe ...`` under DHAT; return (total blocks, probe stdout)."""
    with tempfile.TemporaryDirectory(prefix="dstr-dhat-") as tmp:
        return _finish_dhat(_start_dhat(args, tmp, "one"), timeout)


def per_step(probe: list[str], n1: int, n2: int, timeout: float = 900.0) -> dict:
    """Blocks per step from two probe runs (run side by side, after a warm-up that fills numba's cache)."""
    subprocess.run([sys.executable, str(Path(__file__).resolve()), *probe, "--cycles", "20"], cwd=ROOT,
                   capture_output=True, timeout=600, check=True, env=dict(os.environ, **_NUMBA_ENV))
    with tempfile.TemporaryDirectory(prefix="dstr-dhat-") as tmp:
        p1 = _start_dhat(probe + ["--cycles", str(n1)], tmp, "n1")
        p2 = _start_dhat(probe + ["--cycles", str(n2)], tmp, "n2")
        b1, o1 = _finish_dhat(p1, timeout)
        b2, o2 = _finish_dhat(p2, timeout)
    s1 = json.loads(o1.strip().splitlines()[-1])["steps"]
    s2 = json.loads(o2.strip().splitlines()[-1])["steps"]
    return {"blocks_n1": b1, "blocks_n2": b2, "steps_n1": s1, "steps_n2": s2,
            "allocs_per_step": (b2 - b1) / (s2 - s1) if s2 != s1 else None}


# ---- probes (run under valgrind) ---------------------------------------------------------------


def _probe_loop(cycles: int) -> dict:
    """The real-time controller loop over the in-process transport."""
    from bus.codec import MEASUREMENT_STRUCT, pack_measurement_into
    from bus.settings import InprocSettings
    from bus.transport import Channel, open_transport
    from controller.realtime import RealtimeController
    from dstr.config import load_config
    from dstr.system import build_system, design_from_config
    from controller.kernel import DirectSTR

    cfg = load_config(ROOT / "configs" / "default.toml")
    sys_ = build_system(cfg)
    h = 0.004  # slow enough that the loop keeps its deadlines under valgrind
    kernel = DirectSTR(design_from_config(cfg), h, cfg.adaptation.theta0, cfg.adaptation.xm0)
    s = InprocSettings(hub_name="alloc")
    tag = 77
    with open_transport(s, "alloc", frozenset({Channel.MEAS, Channel.END})) as tc, \
            open_transport(s, "alloc", frozenset({Channel.ACT, Channel.TELE})) as tf:
        ctrl = RealtimeController(kernel, sys_.command, tc, tag, cycles, timeout_periods=10 ** 6,
                                  spin_s=0.0, late_fraction=0.5, align_phase=False)
        buf = bytearray(MEASUREMENT_STRUCT.size)
        pack_measurement_into(buf, 0, tag, 1, time.time_ns(), 0.0, 0.4, -0.2, 0.0)
        act = bytearray(48)
        tele = bytearray(64)
        stop = [False]

        def feeder():
            # allocation-free too: a preallocated frame sent into the controller's slot
            send, poll, sleep, m, a, t = tf.send, tf.poll_latest_into, time.sleep, Channel.MEAS, Channel.ACT, Channel.TELE
            while not stop[0]:
                send(m, buf)
                poll(a, act)
                poll(t, tele)
                sleep(h * 0.5)

        tf.poll_latest_into(Channel.ACT, act)  # switch ACT/TELE to slot delivery before the loop
        tf.poll_latest_into(Channel.TELE, tele)
        th = threading.Thread(target=feeder, daemon=True)
        th.start()
        res = ctrl.run()
        stop[0] = True
        th.join(timeout=5)
    return {"steps": res.cycles, "status": res.status, "overruns": res.overruns, "gc": res.gc_collections}


def _probe_transport(name: str, cycles: int) -> dict:
    """One send + newest-frame poll per step over a real transport."""
    from bus.ports import free_udp_port, unixsock_endpoint
    from bus.settings import CanSettings, ZenohSettings
    from bus.transport import Channel, open_transport

    tmp = tempfile.mkdtemp(prefix="dstr-a-", dir="/tmp")
    try:
        if name == "zenoh":
            ea, eb = unixsock_endpoint(tmp, "a"), unixsock_endpoint(tmp, "b")
            sa, sb = ZenohSettings(listen=(ea,)), ZenohSettings(listen=(eb,), connect=(ea,))
        else:
            port = free_udp_port()
            sa = sb = CanSettings(port=port)
        with open_transport(sa, "alloc", frozenset({Channel.ACT})) as ta, \
                open_transport(sb, "alloc", frozenset({Channel.MEAS})) as tb:
            buf = bytearray(48)
            out = bytearray(48)
            # warm up: the link is up and delivering
            end = time.monotonic() + 20.0
            while time.monotonic() < end:
                ta.send(Channel.MEAS, buf)
                if tb.poll_latest_into(Channel.MEAS, out):
                    break
                time.sleep(0.01)
            got = 0.0
            mono, send, poll, ch, sleep = time.monotonic, ta.send, tb.poll_latest_into, Channel.MEAS, time.sleep
            i, n = 0.0, float(cycles)  # floats: ints above 256 are heap objects
            while i < n:
                send(ch, buf)
                deadline = mono() + 1.0
                while not poll(ch, out) and mono() < deadline:
                    sleep(0.0)  # a system call: valgrind runs the library's delivery thread meanwhile
                got += 1.0
                i += 1.0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"steps": int(got)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--n1", type=int, default=2000)
    ap.add_argument("--n2", type=int, default=12000)
    ap.add_argument("--transports", default="zenoh,can", help="library rows (comma-separated; '' for none)")
    ap.add_argument("--probe", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cycles", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.probe:
        res = _probe_loop(args.cycles) if args.probe == "loop" else _probe_transport(args.probe.split(":")[1], args.cycles)
        print(json.dumps(res))
        return 0
    if shutil.which("valgrind") is None:
        print("valgrind not found: install it (Debian: apt install valgrind) to count allocations", file=sys.stderr)
        return 2
    loop = per_step(["--probe", "loop"], args.n1, args.n2)
    rows = {}
    for tr in [t for t in args.transports.split(",") if t]:
        rows[tr] = per_step(["--probe", f"transport:{tr}"], args.n1, args.n2)
    out = {"allocs_per_step": loop["allocs_per_step"], "loop": loop,
           "transports": {k: v["allocs_per_step"] for k, v in rows.items()}, "transport_detail": rows,
           "n1": args.n1, "n2": args.n2}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{'path':<22} {'blocks(N1)':>11} {'blocks(N2)':>11} {'steps N1':>9} {'steps N2':>9} {'allocs/step':>12}")
        for name, r in [("controller loop", loop)] + [(f"transport {k}", v) for k, v in rows.items()]:
            print(f"{name:<22} {r['blocks_n1']:>11} {r['blocks_n2']:>11} {r['steps_n1']:>9} {r['steps_n2']:>9} "
                  f"{r['allocs_per_step']:>12.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
