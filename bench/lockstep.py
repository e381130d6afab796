"""Lockstep steps per second per transport, beside the raw transport round trip.

Usage::

    python bench/lockstep.py [--json] [--duration S] [--repeat R]

The seed config (h = 1 ms, 40 s: 40,001 lockstep steps) runs with the plant
and the controller as separate processes (inproc: two threads) and no
recorder; the round trip is `bus.roundtrip.measure_roundtrip` against an echo
process over the same transport. Medians over ``--repeat`` runs. Everything
stays on loopback and every run is bounded by the services' timeouts.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus.ports import free_udp_port, unixsock_endpoint  # noqa: E402
from bus.roundtrip import measure_roundtrip  # noqa: E402
from bus.settings import CanSettings, InprocSettings, ZenohSettings  # noqa: E402
from dstr.config import load_config, with_overrides  # noqa: E402
from dstr.launcher import run  # noqa: E402

__all__ = ["main", "lockstep_rate", "raw_roundtrip"]

ROOT = Path(__file__).resolve().parent.parent


def lockstep_rate(transport: str, duration: float, record: bool = False, log_dir: str | None = None) -> dict:
    """One lockstep run of the seed config; returns steps, steps/s and status."""
    cfg = with_overrides(load_config(ROOT / "configs" / "default.toml"), transport=transport, duration=duration,
                         log_dir=log_dir)
    o = run(cfg, record=record)
    if o.status != "complete":
        raise RuntimeError(f"{transport} run failed: {o.status} {o.messages}")
    return {"steps": o.steps, "steps_per_s": o.steps_per_s, "log": o.log}


def raw_roundtrip(transport: str, n: int) -> dict:
    """Raw 48-byte frame round trip against an echo peer on ``transport``."""
    if transport == "inproc":
        return measure_roundtrip(lambda role: InprocSettings(hub_name="bench-lockstep"), n)
    if transport == "can":
        port = free_udp_port()
        return measure_roundtrip(lambda role: CanSettings(port=port), n)
    with tempfile.TemporaryDirectory(prefix="dstr-b-", dir="/tmp") as tmp:
        ep = {r: unixsock_endpoint(tmp, r) for r in ("main", "echo")}
        other = {"main": "echo", "echo": "main"}
        return measure_roundtrip(lambda role: ZenohSettings(listen=(ep[role],), connect=(ep[other[role]],)), n)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--transports", default="inproc,zenoh,can")
    args = ap.parse_args(argv)
    rows = {}
    for tr in args.transports.split(","):
        rates = [lockstep_rate(tr, args.duration)["steps_per_s"] for _ in range(args.repeat)]
        rt = raw_roundtrip(tr, 5000)
        steps = int(round(args.duration / 0.001)) + 1
        rows[tr] = {
            "steps": steps,
            "lockstep_steps_per_s": statistics.median(rates),
            "lockstep_runs": [round(r, 1) for r in rates],
            "lockstep_step_us": 1e6 / statistics.median(rates),
            "raw_rtt_p50_us": rt["rtt_p50_s"] * 1e6,
            "raw_rtt_p99_us": rt["rtt_p99_s"] * 1e6,
            "raw_roundtrips_per_s": rt["roundtrips_per_s"],
            "overhead_us": 1e6 / statistics.median(rates) - rt["rtt_p50_s"] * 1e6,
        }
    if args.json:
        print(json.dumps({"lockstep": rows}))
    else:
        print(f"{'transport':<10} {'steps':>6} {'lockstep steps/s':>17} {'us/step':>8} {'raw RTT p50 us':>15} "
              f"{'raw RTT p99 us':>15} {'our overhead us':>16}")
        for tr, r in rows.items():
            print(f"{tr:<10} {r['steps']:>6} {r['lockstep_steps_per_s']:>17,.0f} {r['lockstep_step_us']:>8.1f} "
                  f"{r['raw_rtt_p50_us']:>15.1f} {r['raw_rtt_p99_us']:>15.1f} {r['overhead_us']:>16.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
