"""Lockstep steps per second per transport, beside the raw transport round trip, and where a
step's time goes.

Usage::

    python bench/lockstep.py [--json] [--duration S] [--repeat R] [--transports inproc,zenoh,can]
                             [--waits block,spin] [--effects]

The seed config (h = 1 ms, 40 s: 40,001 lockstep steps) runs with the plant and the
controller as separate processes (inproc: two threads) and no recorder, once per plant
wait mode (``run.lockstep_wait``). The raw round trip is `bus.roundtrip.measure_roundtrip`
against an echo process over the same transport, with this side parking (the best blocking wait,
``bus.transport``) and with this side spinning; the echo parks, as the lockstep controller does.
Medians over ``--repeat`` runs, all in the same invocation. ``--transports socketcan`` runs CAN FD
over vcan0, where there is one (in ``../shared/tools/vcan-vm``, docs/bus.md#socketcan-in-a-vm).

The breakdown splits one step of the median run with the timestamps the services keep
(``time.time_ns``, one clock on one host): measurement on the wire (plant send -> controller
receive), controller (receive -> actuation send: decode, kernel, encode, two sends), actuation
on the wire (controller send -> plant receive) and plant (receive -> next measurement send:
decode, exact step, encode). Everything stays on loopback and every run is bounded by the
services' timeouts.

``--effects`` also runs every configuration with every effect on (:data:`EFFECTS_ON`: jitter,
both losses, sensor noise and quantum, actuator quantum and saturation, a disturbance, actuator
dynamics) in pairs with the plain runs, in turn plain first and effects first, and reports the
median of the pairs' ratios (this VM's speed drifts by more than the effects cost between
minutes; a pair's two runs see the same minute). Steps per second count every sample, lost
measurements included (the plant does not wait for those).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus.ports import free_udp_port, unixsock_endpoint  # noqa: E402
from bus.roundtrip import measure_roundtrip  # noqa: E402
from bus.settings import CanSettings, InprocSettings, ZenohSettings  # noqa: E402
from dstr.config import load_config, with_overrides  # noqa: E402
from dstr.launcher import run  # noqa: E402

__all__ = ["main", "lockstep_rate", "raw_roundtrip", "breakdown"]

ROOT = Path(__file__).resolve().parent.parent
HOPS = ("meas_wire_us", "controller_us", "act_wire_us", "plant_us")

#: every effect at once (the config sections of docs/effects.md)
EFFECTS_ON = {
    "network": {"seed": 5, "jitter": "uniform", "jitter_max": 0.0015, "meas_loss": {"p": 0.05},
                "act_loss": {"p_gb": 0.05, "p_bg": 0.3, "loss_bad": 0.7}},
    "sensor": {"noise_sigma": [0.002, 0.004], "quantum": [0.001, 0.001]},
    "actuator": {"quantum": 0.01, "u_min": -3.0, "u_max": 3.0},
    "disturbance": {"d0": 0.1, "d1": 0.3, "w_d": 2.5, "phase": 0.4},
    "plant": {"actuator_dynamics": {"wa": 15.0, "za": 0.6}},
}


def with_effects(cfg):
    """``cfg`` with :data:`EFFECTS_ON`."""
    from dstr.config import config_from_dict, config_to_dict, validate

    d = config_to_dict(cfg)
    for section, values in EFFECTS_ON.items():
        for k, v in values.items():
            if isinstance(v, dict):
                d[section][k].update(v)
            else:
                d[section][k] = v
    out = config_from_dict(d)
    validate(out)
    return out


def breakdown(plant: dict, controller: dict) -> dict:
    """Median and p99 [µs] of each hop of a lockstep step, from the services' timestamps."""
    ms = np.asarray(plant["meas_send_ns"], dtype=np.int64)
    ar = np.asarray(plant["act_recv_ns"], dtype=np.int64)
    mr = np.asarray(controller["meas_recv_ns"], dtype=np.int64)
    cs = np.asarray(controller["act_send_ns"], dtype=np.int64)
    n = min(len(ms), len(ar), len(mr), len(cs)) - 1
    hops = {
        "meas_wire_us": mr[:n] - ms[:n],
        "controller_us": cs[:n] - mr[:n],
        "act_wire_us": ar[:n] - cs[:n],
        "plant_us": ms[1:n + 1] - ar[:n],
    }
    return {k: {"p50": float(np.median(v)) / 1e3, "p99": float(np.percentile(v, 99)) / 1e3}
            for k, v in hops.items()}


#: The SocketCAN interface of ``--transports socketcan`` (vcan0 of ../shared/tools/vcan-vm)
SOCKETCAN_CHANNEL = "vcan0"


def lockstep_rate(transport: str, duration: float, record: bool = False, log_dir: str | None = None,
                  wait: str | None = None, effects: bool = False, compression: str | None = None,
                  encoding: str | None = None) -> dict:
    """One lockstep run of the seed config (``effects``: with :data:`EFFECTS_ON`; ``compression``
    and ``encoding``: the log's, ``log.compression`` and ``log.encoding``); returns steps, steps/s,
    the log and the breakdown."""
    import dataclasses

    kind = "can" if transport == "socketcan" else transport
    cfg = with_overrides(load_config(ROOT / "configs" / "default.toml"), transport=kind, duration=duration,
                         log_dir=log_dir, lockstep_wait=wait)
    if transport == "socketcan":  # vcan0, in ../shared/tools/vcan-vm: an emulated CPU starts slowly
        can = dataclasses.replace(cfg.transport.can, interface="socketcan", channel=SOCKETCAN_CHANNEL)
        cfg = dataclasses.replace(cfg, transport=dataclasses.replace(cfg.transport, can=can),
                                  run=dataclasses.replace(cfg.run, startup_timeout_s=240.0, peer_timeout_s=20.0))
    if compression is not None:
        cfg = dataclasses.replace(cfg, log=dataclasses.replace(cfg.log, compression=compression))
    if encoding is not None:
        cfg = dataclasses.replace(cfg, log=dataclasses.replace(cfg.log, encoding=encoding))
    if effects:
        cfg = with_effects(cfg)
    o = run(cfg, record=record)
    if o.status != "complete":
        raise RuntimeError(f"{transport} run failed: {o.status} {o.messages}")
    return {"steps": o.steps, "steps_per_s": o.steps_per_s, "log": o.log, "wall_s": o.wall_s,
            "breakdown": breakdown(o.plant, o.controller)}


def raw_roundtrip(transport: str, n: int, wait: str = "block") -> dict:
    """Raw 48-byte frame round trip against a blocking echo peer on ``transport``; ``wait`` is
    how this side waits for the echo. Both blocking sides park (``bus.transport``), as the
    lockstep processes do: "block" here is the best blocking path of the transport."""
    wait = "park" if wait == "block" else wait
    if transport == "inproc":
        return measure_roundtrip(lambda role: InprocSettings(hub_name="bench-lockstep"), n, wait=wait,
                                 echo_wait="park")
    if transport == "can":
        port = free_udp_port()
        return measure_roundtrip(lambda role: CanSettings(port=port), n, wait=wait, echo_wait="park")
    if transport == "socketcan":
        return measure_roundtrip(lambda role: CanSettings(interface="socketcan", channel=SOCKETCAN_CHANNEL), n,
                                 wait=wait, echo_wait="park", reply_timeout=20.0, warmup_timeout=240.0)
    with tempfile.TemporaryDirectory(prefix="dstr-b-", dir="/tmp") as tmp:
        ep = {r: unixsock_endpoint(tmp, r) for r in ("main", "echo")}
        other = {"main": "echo", "echo": "main"}
        return measure_roundtrip(lambda role: ZenohSettings(listen=(ep[role],), connect=(ep[other[role]],)), n,
                                 wait=wait, echo_wait="park")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--transports", default="inproc,zenoh,can")
    ap.add_argument("--waits", default="block,spin", help="plant wait modes to run (run.lockstep_wait)")
    ap.add_argument("--roundtrips", type=int, default=5000)
    ap.add_argument("--effects", action="store_true", help="also run with every effect on, interleaved")
    args = ap.parse_args(argv)
    waits = [w for w in args.waits.split(",") if w]
    rows = {}
    for tr in args.transports.split(","):
        row: dict = {"steps": int(round(args.duration / 0.001)) + 1}
        for wait in ("block", "spin"):
            # interleaved with the lockstep runs below is not needed: one raw figure per wait
            rts = [raw_roundtrip(tr, args.roundtrips, wait) for _ in range(args.repeat)]
            row[f"raw_{wait}_roundtrips_per_s"] = statistics.median(r["roundtrips_per_s"] for r in rts)
            row[f"raw_{wait}_rtt_p50_us"] = statistics.median(r["rtt_p50_s"] for r in rts) * 1e6
            row[f"raw_{wait}_rtt_p99_us"] = statistics.median(r["rtt_p99_s"] for r in rts) * 1e6
        for wait in waits:
            runs, fx_runs = [], []
            for i in range(args.repeat):
                if args.effects and i % 2:  # pairs in turn A B, B A: a drift falls on both alike
                    fx_runs.append(lockstep_rate(tr, args.duration, wait=wait, effects=True))
                runs.append(lockstep_rate(tr, args.duration, wait=wait))
                if args.effects and not i % 2:
                    fx_runs.append(lockstep_rate(tr, args.duration, wait=wait, effects=True))
            if fx_runs:
                fx_rates = [r["steps_per_s"] for r in fx_runs]
                pairs = [f["steps_per_s"] / p["steps_per_s"] for p, f in zip(runs, fx_runs)]
                row[f"lockstep_{wait}_effects_steps_per_s"] = statistics.median(fx_rates)
                row[f"lockstep_{wait}_effects_runs"] = [round(r, 1) for r in fx_rates]
                row[f"ratio_{wait}_effects_to_plain_pairs"] = [round(r, 3) for r in pairs]
                row[f"ratio_{wait}_effects_to_plain"] = statistics.median(pairs)
            rates = [r["steps_per_s"] for r in runs]
            med = sorted(runs, key=lambda r: r["steps_per_s"])[len(runs) // 2]
            row[f"lockstep_{wait}_steps_per_s"] = statistics.median(rates)
            row[f"lockstep_{wait}_runs"] = [round(r, 1) for r in rates]
            row[f"breakdown_{wait}"] = med["breakdown"]
        best = max((row[f"lockstep_{w}_steps_per_s"] for w in waits), default=float("nan"))
        row["ratio_to_raw_spin"] = best / row["raw_spin_roundtrips_per_s"]
        rows[tr] = row
    if args.json:
        print(json.dumps({"lockstep": rows}))
        return 0
    print(f"{'transport':<9} {'raw block rt/s':>14} {'raw spin rt/s':>13} "
          + " ".join(f"{'lockstep ' + w + ' steps/s':>22}" for w in waits) + f" {'best/raw spin':>13}")
    for tr, r in rows.items():
        print(f"{tr:<9} {r['raw_block_roundtrips_per_s']:>14,.0f} {r['raw_spin_roundtrips_per_s']:>13,.0f} "
              + " ".join(f"{r[f'lockstep_{w}_steps_per_s']:>22,.0f}" for w in waits)
              + f" {r['ratio_to_raw_spin']:>13.2f}")
    if args.effects:
        print("\nevery effect on, paired with the runs above (median steps/s, median of the pairs' ratios)")
        for tr, r in rows.items():
            print(f"{tr:<9} " + "  ".join(f"{w}: {r[f'lockstep_{w}_effects_steps_per_s']:,.0f} "
                                          f"({r[f'ratio_{w}_effects_to_plain']:.3f})" for w in waits))
    print("\nwhere a step goes (median run), p50 / p99 [us]")
    print(f"{'transport':<9} {'wait':<6} " + " ".join(f"{h[:-3]:>16}" for h in HOPS))
    for tr, r in rows.items():
        for w in waits:
            b = r[f"breakdown_{w}"]
            print(f"{tr:<9} {w:<6} " + " ".join(f"{b[h]['p50']:>7.1f} / {b[h]['p99']:>6.0f}" for h in HOPS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
