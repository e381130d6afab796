"""Lockstep throughput with and without the MCAP recorder.

Usage::

    python bench/logging_overhead.py [--json] [--duration S] [--repeat R]

Runs the seed config over each bus transport with and without the recorder
process (alternating, medians over ``--repeat``) and prints the cost of
logging as a fraction of lockstep throughput, plus the recorder's message
counts (no drops expected).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.lockstep import lockstep_rate  # noqa: E402
from recording.mcaplog import log_arrays, read_log  # noqa: E402

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--transports", default="zenoh,can")
    args = ap.parse_args(argv)
    rows = {}
    with tempfile.TemporaryDirectory(prefix="dstr-blog-") as tmp:
        for tr in args.transports.split(","):
            off, on, missing = [], [], []
            for _ in range(args.repeat):
                off.append(lockstep_rate(tr, args.duration)["steps_per_s"])
                r = lockstep_rate(tr, args.duration, record=True, log_dir=tmp)
                on.append(r["steps_per_s"])
                a = log_arrays(read_log(r["log"]))
                missing.append(sum(len(v) for v in a.missing.values()) + (r["steps"] - a.n) * 3)
                Path(r["log"]).unlink()
            m_off, m_on = statistics.median(off), statistics.median(on)
            rows[tr] = {"without_recorder_steps_per_s": m_off, "with_recorder_steps_per_s": m_on,
                        "cost_fraction": 1.0 - m_on / m_off, "runs_without": [round(v) for v in off],
                        "runs_with": [round(v) for v in on], "messages_missing_in_log": missing}
    if args.json:
        print(json.dumps({"logging": rows}))
    else:
        print(f"{'transport':<10} {'no recorder steps/s':>20} {'recorder steps/s':>17} {'cost':>7} {'missing msgs':>13}")
        for tr, r in rows.items():
            print(f"{tr:<10} {r['without_recorder_steps_per_s']:>20,.0f} {r['with_recorder_steps_per_s']:>17,.0f} "
                  f"{100 * r['cost_fraction']:>6.1f}% {str(r['messages_missing_in_log']):>13}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
