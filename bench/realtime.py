"""Real-time mode at 1 kHz: overruns, wake-up lateness, latency, step time, tracking.

Usage::

    python bench/realtime.py [--json] [--duration 60] [--transports zenoh,can] [--timeout-periods 3]

Each transport runs the seed config in real-time mode (controller on its own
monotonic clock with absolute deadlines, plant on the wall clock) for
``--duration`` seconds at h = 1 ms, with the MCAP recorder, and prints the
run summary's timing figures beside the exact sampled loop at tau = the
measured median sensor-to-actuator latency.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
sys.path.insert(0, str(Path(_HERE).parent))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from dstr.config import load_config, with_overrides  # noqa: E402
from dstr.launcher import run  # noqa: E402
from dstr.realtime import realtime_summary  # noqa: E402

__all__ = ["main"]

ROOT = Path(_HERE).parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--transports", default="zenoh,can")
    ap.add_argument("--timeout-periods", type=int, default=3)
    args = ap.parse_args(argv)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="dstr-brt-") as tmp:
        for tr in args.transports.split(","):
            cfg = with_overrides(load_config(ROOT / "configs" / "default.toml"), transport=tr, mode="realtime",
                                 duration=args.duration, log_dir=tmp)
            cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, timeout_periods=args.timeout_periods))
            o = run(cfg, record=True)
            s = realtime_summary(cfg, o.plant, o.controller)
            s["status"] = o.status
            s["messages"] = o.messages
            rows[tr] = s
    if args.json:
        print(json.dumps({"realtime": rows}))
        return 0
    us = lambda v: "n/a" if v is None else f"{v * 1e6:.1f}"
    print(f"{'transport':<8} {'status':<9} {'cycles':>6} {'overruns':>8} {'skipped':>7} {'late p50':>9} {'late p99':>9} "
          f"{'late max':>9} {'lat p50':>8} {'lat p99':>8} {'step p50':>8} {'step p99':>8}   (us)")
    for tr, s in rows.items():
        print(f"{tr:<8} {s['status']:<9} {s.get('cycles', 0):>6} {s.get('overruns', 0):>8} {s.get('skipped_cycles', 0):>7} "
              f"{us(s.get('wake_late_p50_s')):>9} {us(s.get('wake_late_p99_s')):>9} {us(s.get('wake_late_max_s')):>9} "
              f"{us(s.get('latency_p50_s')):>8} {us(s.get('latency_p99_s')):>8} {us(s.get('step_time_p50_s')):>8} "
              f"{us(s.get('step_time_p99_s')):>8}")
    print()
    for tr, s in rows.items():
        ref = s.get("lockstep_at_measured_latency")
        if "tail_rms_e1" in s:
            print(f"{tr}: realtime tail RMS e1 {s['tail_rms_e1']:.6f}, gains {[round(v, 6) for v in s['theta_final']]}")
        if ref:
            print(f"{tr}: exact sampled loop at tau = {ref['tau'] * 1e6:.1f} us: tail RMS e1 {ref['tail_rms_e1']:.6f}, "
                  f"gains {[round(v, 6) for v in ref['theta_final']]}")
        if s.get("messages"):
            print(f"{tr}: {s['messages']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
