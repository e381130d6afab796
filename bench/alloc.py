"""Heap allocations per control step, counted exactly with valgrind DHAT.

Usage::

    python bench/alloc.py [--json] [--n1 2000] [--n2 12000] [--transports zenoh,can] [--laws LIST]
    python bench/alloc.py --counter native [--json] [--n1 500] [--n2 4500] [--h 0.001] [--laws LIST]

Every adaptive law's loop is counted (``--laws``, default all of :data:`controller.laws.LAWS`,
with the parameters of configs/default.toml's tables).

With ``--counter native`` the loop row is counted at native speed instead:
``bench/malloc_count.c``, compiled on the spot and preloaded, counts every
malloc/calloc/realloc of the loop's own thread across ``RealtimeController.run``
(``PYTHONMALLOC=malloc``, so CPython's object allocations are counted too). It
takes seconds, where DHAT takes minutes, and it still reads one allocation per
step as 1; the test suite uses it, and DHAT stays the proof.

Each figure is ``(blocks(N2) - blocks(N1)) / (N2 - N1)``: the difference of
two runs of the same program with ``PYTHONMALLOC=malloc`` (so every CPython
object allocation is a malloc that DHAT sees) under ``valgrind --tool=dhat``,
which cancels start-up and tear-down. Rows:

* ``loop, law L``: the real-time controller loop (:class:`controller.realtime.RealtimeController`)
  running law L over the in-process transport, fed by an allocation-free feeder thread;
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

from controller.laws import LAWS  # noqa: E402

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


def build_malloc_count(out_dir: str) -> str:
    """Compile bench/malloc_count.c into ``out_dir``; returns the shared library's path."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler (gcc or cc) to build bench/malloc_count.c")
    lib = str(Path(out_dir) / "libmcount.so")
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", lib, str(ROOT / "bench" / "malloc_count.c")],
                   check=True, capture_output=True, timeout=120)
    return lib


def native_per_step(n1: int, n2: int, h: float = 0.001, laws: tuple[str, ...] = ("plain",),
                    timeout: float = 300.0) -> dict:
    """Mallocs per step of the loop's own thread, counted at native speed: in one probe process, for
    each law, a run of N1 and one of N2 cycles (the warm-up before each loop is not counted)."""
    with tempfile.TemporaryDirectory(prefix="dstr-mcount-") as tmp:
        lib = build_malloc_count(tmp)
        env = dict(os.environ, PYTHONMALLOC="malloc", LD_PRELOAD=lib, OPENBLAS_NUM_THREADS="1")
        p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--probe", "loops", "--laws", ",".join(laws),
                            "--n1", str(n1), "--n2", str(n2), "--h", repr(h)], cwd=ROOT, capture_output=True,
                           text=True, env=env, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"probe failed ({p.returncode}): {p.stderr[-2000:]}")
    runs = json.loads(p.stdout.strip().splitlines()[-1])
    out = {"h": h, "laws": {}}
    for law, (o1, o2) in runs.items():
        if o1["mallocs"] is None:
            raise RuntimeError("the preloaded counter was not found in the probe (LD_PRELOAD ignored?)")
        ds = o2["steps"] - o1["steps"]
        out["laws"][law] = {
            "mallocs_n1": o1["mallocs"], "mallocs_n2": o2["mallocs"], "steps_n1": o1["steps"], "steps_n2": o2["steps"],
            "status": [o1["status"], o2["status"]],
            "allocs_per_step": (o2["mallocs"] - o1["mallocs"]) / ds if ds else None,
            # a cycle the loop skipped (the CPU was taken from it) is recorded as a gap, which may
            # allocate a few times: the count that tells a stalled run from an allocating step
            "gaps": [o1.get("gaps"), o2.get("gaps")], "skipped": [o1.get("skipped"), o2.get("skipped")]}
    return out


# ---- probes (run under valgrind, or with the native counter) ---------------------------------------------------------------


def _thread_mallocs():
    """The calling thread's malloc count when bench/malloc_count.c is preloaded, else None."""
    import ctypes

    try:
        get = ctypes.CDLL(None).dstr_mallocs
    except AttributeError:
        return None
    get.restype = ctypes.c_long
    return get


def _probe_loop(cycles: int, h: float = 0.004, law: str = "plain") -> dict:
    """The real-time controller loop over the in-process transport (``h`` slow enough for valgrind),
    running the adaptive law ``law`` with the parameters of configs/default.toml's tables."""
    from bus.codec import MEASUREMENT_STRUCT, pack_measurement_into
    from bus.settings import InprocSettings
    from bus.transport import Channel, open_transport
    from controller.realtime import RealtimeController
    from dstr.config import load_config
    from study.system import build_system, design_from_config
    from controller.kernel import DirectSTR

    cfg = load_config(ROOT / "configs" / "default.toml")
    sys_ = build_system(cfg)
    kernel = DirectSTR(design_from_config(cfg, law=law), h, cfg.adaptation.theta0, cfg.adaptation.xm0)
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
        count = _thread_mallocs()
        m0 = [count() if count else 0]
        if count:
            # count from the loop's entry: the start-up before it (warm-up, waiting for the first
            # frame) allocates a number of times that varies with the load, not with the cycles
            loop = ctrl._loop

            def counted(*a, _loop=loop):
                m0[0] = count()
                return _loop(*a)

            ctrl._loop = counted
        res = ctrl.run()  # the loop runs in this thread
        m1 = count() if count else 0
        m0 = m0[0]
        stop[0] = True
        th.join(timeout=5)
    return {"steps": res.cycles, "status": res.status, "overruns": res.overruns, "gc": res.gc_collections,
            "mallocs": (m1 - m0) if count else None, "skipped": res.skipped, "gaps": len(ctrl.gaps) // 2}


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
    ap.add_argument("--counter", choices=("dhat", "native"), default="dhat",
                    help="dhat: valgrind DHAT, every thread (the proof); native: bench/malloc_count.c, the loop's thread")
    ap.add_argument("--laws", default=",".join(LAWS), help="adaptive laws whose loop is counted (comma-separated; "
                    "default every law)")
    ap.add_argument("--h", type=float, default=None, help="sample period of the loop (s); default 4 ms under DHAT, "
                    "1 ms with the native counter")
    ap.add_argument("--probe", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cycles", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    laws = tuple(x for x in args.laws.split(",") if x)
    bad = [x for x in laws if x not in LAWS]
    if bad or not laws:
        print(f"--laws: unknown law {bad[0]!r} (laws: {', '.join(LAWS)})" if bad else "--laws: none given",
              file=sys.stderr)
        return 2
    if args.probe:
        if args.probe.startswith("loop:"):
            res = _probe_loop(args.cycles, 0.004 if args.h is None else args.h, args.probe.split(":")[1])
        elif args.probe == "loops":
            h = 0.001 if args.h is None else args.h
            res = {law: [_probe_loop(n, h, law) for n in (args.n1, args.n2)] for law in laws}
        else:
            res = _probe_transport(args.probe.split(":")[1], args.cycles)
        print(json.dumps(res))
        return 0
    if args.counter == "native":
        n1 = 500 if args.n1 == 2000 else args.n1  # native runs at h = 1 ms: fewer steps give seconds
        n2 = 4500 if args.n2 == 12000 else args.n2
        out = native_per_step(n1, n2, 0.001 if args.h is None else args.h, laws)
        if args.json:
            print(json.dumps(out))
        else:
            for law, r in out["laws"].items():
                print(f"controller loop thread, law {law}, native counter: {r['mallocs_n1']} mallocs in "
                      f"{r['steps_n1']} steps, {r['mallocs_n2']} in {r['steps_n2']}: {r['allocs_per_step']:.4f} per step")
        return 0
    if shutil.which("valgrind") is None:
        print("valgrind not found: install it (Debian: apt install valgrind) to count allocations", file=sys.stderr)
        return 2
    loops = {law: per_step(["--probe", f"loop:{law}"], args.n1, args.n2) for law in laws}
    rows = {}
    for tr in [t for t in args.transports.split(",") if t]:
        rows[tr] = per_step(["--probe", f"transport:{tr}"], args.n1, args.n2)
    first = loops[laws[0]]
    out = {"allocs_per_step": first["allocs_per_step"], "loop": first,
           "laws": {k: v["allocs_per_step"] for k, v in loops.items()}, "law_detail": loops,
           "transports": {k: v["allocs_per_step"] for k, v in rows.items()}, "transport_detail": rows,
           "n1": args.n1, "n2": args.n2}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{'path':<22} {'blocks(N1)':>11} {'blocks(N2)':>11} {'steps N1':>9} {'steps N2':>9} {'allocs/step':>12}")
        for name, r in [(f"loop, law {k}", v) for k, v in loops.items()] + [(f"transport {k}", v) for k, v in rows.items()]:
            print(f"{name:<22} {r['blocks_n1']:>11} {r['blocks_n2']:>11} {r['steps_n1']:>9} {r['steps_n2']:>9} "
                  f"{r['allocs_per_step']:>12.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
