"""Lockstep and real-time runs while background processes keep the CPUs busy.

Usage::

    python bench/stress.py [--json] [--spinners 0,1,2] [--nice 0] [--duration 20]
                           [--rt-duration 20] [--transports zenoh,can] [--modes lockstep,realtime]

For each load level (number of spinning processes, each a busy loop at the
given niceness; ``stress-ng --cpu N`` instead where it is installed and
``--stress-ng`` is given) and each transport it runs the seed config with the
recorder on and reports: status, exit code, whether the log is complete (and
what it misses), lockstep steps/s, and for real time the overruns beside the
bare deadline loop's floor measured under the same load (:func:`platform_floor`
of ``bench/realtime.py``, with the same spinners running).

Lockstep runs must complete with complete logs under any load (slower, but
nothing lost). Real-time runs may miss deadlines under load and must say so in
their counters, never through a lost log or a crash.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
sys.path.insert(0, str(Path(_HERE).parent))
sys.path.insert(0, _HERE)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(_HERE).parent

__all__ = ["main", "background_load"]

_SPIN = "import os, sys\nos.nice(int(sys.argv[1]))\nwhile True: pass\n"


@contextlib.contextmanager
def background_load(n: int, nice: int = 0, stress_ng: bool = False):
    """``n`` CPU-bound background processes for the duration of the block (killed after)."""
    procs = []
    try:
        if n > 0 and stress_ng and shutil.which("stress-ng"):
            procs.append(subprocess.Popen(["nice", "-n", str(nice), "stress-ng", "--cpu", str(n), "--quiet"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        else:
            for _ in range(n):
                procs.append(subprocess.Popen([sys.executable, "-c", _SPIN, str(nice)]))
        time.sleep(0.3)
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait(10)


def one_run(transport: str, mode: str, duration: float, log_dir: str) -> dict:
    """`dstr run --json` in a fresh process (as a user runs it); returns the figures."""
    cmd = [sys.executable, "-m", "dstr", "run", "--transport", transport, "--mode", mode, "--duration",
           repr(duration), "--json", "--log", str(Path(log_dir) / f"{transport}-{mode}.mcap")]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=max(600.0, 20 * duration))
    wall = time.perf_counter() - t0
    try:
        out = json.loads(p.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"transport": transport, "mode": mode, "exit": p.returncode, "status": "no summary",
                "stderr": p.stderr[-800:], "wall_s": wall}
    row = {"transport": transport, "mode": mode, "exit": p.returncode, "status": out.get("status"),
           "log_complete": out.get("log_complete"),
           "log_missing": {k: sum(b - a + 1 for a, b in v) for k, v in (out.get("log_missing") or {}).items()},
           "steps": out.get("steps"), "steps_per_s": out.get("steps_per_s"), "wall_s": round(wall, 2),
           "traceback": "Traceback" in p.stderr}
    if mode == "realtime":
        row.update({k: out.get(k) for k in ("cycles", "overruns", "overruns_waiting", "skipped_cycles",
                                             "latency_p50_s", "latency_p99_s")})
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--spinners", default="0,1,2", help="load levels: spinning processes (comma-separated)")
    ap.add_argument("--nice", type=int, default=0, help="niceness of the spinners")
    ap.add_argument("--stress-ng", action="store_true", help="use stress-ng --cpu N where installed")
    ap.add_argument("--duration", type=float, default=20.0, help="lockstep run length (simulated s)")
    ap.add_argument("--rt-duration", type=float, default=20.0, help="real-time run length (s)")
    ap.add_argument("--transports", default="zenoh,can")
    ap.add_argument("--modes", default="lockstep,realtime")
    args = ap.parse_args(argv)
    from realtime import platform_floor  # bench/realtime.py

    from dstr.config import load_config, with_overrides

    levels = [int(v) for v in args.spinners.split(",") if v.strip()]
    transports = [t for t in args.transports.split(",") if t]
    modes = [m for m in args.modes.split(",") if m]
    rows = []
    with tempfile.TemporaryDirectory(prefix="dstr-stress-") as logs:
        for n in levels:
            with background_load(n, args.nice, args.stress_ng):
                floor = None
                if "realtime" in modes:
                    cfg = with_overrides(load_config("default"), mode="realtime")
                    floor = platform_floor(cfg, min(args.rt_duration, 20.0), busy_others=False)
                for mode in modes:
                    for tr in transports:
                        row = one_run(tr, mode, args.duration if mode == "lockstep" else args.rt_duration, logs)
                        row.update({"spinners": n, "nice": args.nice})
                        if mode == "realtime" and floor is not None:
                            row["floor_overruns"] = floor["overruns"]
                            row["floor_cycles"] = floor["cycles"]
                        rows.append(row)
                        if not args.json:
                            print(_fmt(row), flush=True)
    ok = all(r["status"] == "complete" and r["log_complete"] and not r["traceback"]
             for r in rows if r["mode"] == "lockstep")
    ok = ok and all(not r["traceback"] and r["log_complete"] is not None for r in rows)
    if args.json:
        print(json.dumps({"rows": rows, "lockstep_complete_logs": ok}))
    else:
        print("lockstep runs complete with complete logs, no tracebacks:", "yes" if ok else "NO")
    return 0 if ok else 1


def _fmt(r: dict) -> str:
    s = (f"load {r['spinners']} spinner(s) at nice {r['nice']}: {r['mode']:<8} {r['transport']:<6} "
         f"{r['status']} (exit {r['exit']}), log {'complete' if r.get('log_complete') else 'INCOMPLETE'}"
         f"{'' if not r.get('log_missing') else ' missing ' + str(r['log_missing'])}, "
         f"{r.get('steps')} steps, {r.get('steps_per_s')} steps/s")
    if r["mode"] == "realtime":
        s += (f", overruns {r.get('overruns')} (waiting {r.get('overruns_waiting')}), skipped "
              f"{r.get('skipped_cycles')}, floor {r.get('floor_overruns')} in {r.get('floor_cycles')} cycles")
    return s


if __name__ == "__main__":
    sys.exit(main())
