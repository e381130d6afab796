"""Real-time mode at 1 kHz: overruns, wake-up lateness, latency, step time, tracking.

Usage::

    python bench/realtime.py [--json] [--duration 60] [--transports zenoh,can] [--timeout-periods N]
                             [--sched-fifo] [--cpu N] [--spin S] [--phase F] [--no-align] [--no-isolate]
                             [--floor-duration S] [--without-recorder]

Each transport runs the seed config in real-time mode (controller on its own
monotonic clock with absolute deadlines, plant on the wall clock) for
``--duration`` seconds at h = 1 ms, with the MCAP recorder, and prints the
run summary's timing figures beside the exact sampled loop at tau = the
measured median sensor-to-actuator latency, and that latency hop by hop from the run's log
(``--without-recorder``: each transport again without the recorder). Before the runs it measures the
floor: the overruns of a bare deadline loop (no bus, no kernel, no recorder)
on the same CPU, with the other CPUs idle and busy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
import sys
import tempfile
from pathlib import Path

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
sys.path.insert(0, str(Path(_HERE).parent))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from dstr.config import load_config, with_overrides  # noqa: E402
from dstr.launcher import run  # noqa: E402
from study.realtime_summary import realtime_summary  # noqa: E402

__all__ = ["main"]

ROOT = Path(_HERE).parent


def hot_step_times(n: int = 200_000) -> dict:
    """Per-call time of the kernel step and of the whole real-time cycle, hot in cache (s)."""
    import numpy as np

    from controller.kernel import kernel_step
    from controller.realtime import LOG_COLUMNS, address_of, cycle_workspace, rt_cycle_at, rt_stamp_header
    from study.system import build_system

    sys_ = build_system(load_config(ROOT / "configs" / "default.toml"))
    k = sys_.controller()
    ck, cp = sys_.command.compile()
    ws = cycle_workspace(k.coef, k.h, 77, 1e6, ck, cp)
    m, a, t = bytearray(48), bytearray(48), bytearray(64)
    mu = np.frombuffer(m, dtype=np.uint8)
    rt_stamp_header(mu, mu.view(np.uint16), mu.view(np.uint32), mu.view(np.int64), 1, 77, np.uint32(0), 0)
    log = np.zeros((n + 1, len(LOG_COLUMNS)))
    args = (address_of(ws), ws.size, address_of(k.state), address_of(m), address_of(a), address_of(t),
            address_of(log), n + 1)
    rt_cycle_at(*args, 48, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0)
    kernel_step(k.coef, k.state, 0.1, 0.2, 0.3)
    out = {}
    for name in ("kernel_step", "rt_cycle"):
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            if name == "kernel_step":
                c, st = k.coef, k.state
                for _ in range(n):
                    kernel_step(c, st, 0.1, 0.2, 0.3)
            else:
                kf = 0.0
                for _ in range(n):
                    rt_cycle_at(*args, 48, kf, 1.0, 0.0, -1.0, 0.0, 0.0)
                    kf += 1.0
            best = min(best, (time.perf_counter() - t0) / n)
        out[name + "_hot_s"] = best
    # the distribution, one call at a time (each sample includes one perf_counter_ns pair, ~0.1 us)
    clock = time.perf_counter_ns
    per = np.empty(n // 4)
    c, st = k.coef, k.state
    for i in range(per.size):
        t0 = clock()
        kernel_step(c, st, 0.1, 0.2, 0.3)
        per[i] = clock() - t0
    out["kernel_step_p50_s"] = float(np.median(per)) * 1e-9
    out["kernel_step_p99_s"] = float(np.percentile(per, 99)) * 1e-9
    t0 = clock()
    t1 = clock()
    out["clock_pair_s"] = (t1 - t0) * 1e-9
    return out


def sleep_overshoot(n: int = 10_000, h: float = 1e-3, sleep_for: float = 8e-4) -> dict:
    """How late ``time.sleep`` wakes at 1 kHz on this host (s): the reason ``run.spin_s``
    defaults to a whole period. Sleeps ``sleep_for`` at the start of each of ``n`` periods."""
    import numpy as np

    mono, sleep = time.monotonic, time.sleep
    over = np.empty(n)
    t0 = mono() + 0.01
    k = 0
    while k < n:
        start = t0 + k * h
        while mono() < start:
            pass
        sleep(sleep_for)
        over[k] = mono() - start - sleep_for
        k += 1
    return {"sleep_overshoot_p50_s": float(np.median(over)), "sleep_overshoot_p99_s": float(np.percentile(over, 99)),
            "sleep_overshoot_max_s": float(over.max()), "sleeps": n}


def platform_floor(cfg, duration: float, busy_others: bool) -> dict:
    """Overruns of a loop that does nothing but wait for its deadlines: the controller's loop
    of ``cfg`` with the bus, the kernel and the recorder taken out. Same CPU as the real loop
    (:func:`dstr.processes.loop_cpus`), same h, phase choice and overrun limit, the same busy-wait;
    ``busy_others`` keeps the other CPUs busy with a spinning process, as the plant, the
    recorder and the bus threads keep them in a run. Whatever this loop misses, the platform
    took: the floor under the real loop's figure."""
    import subprocess

    import numpy as np

    from controller.clock import choose_phase, grid_start, spin_until
    from dstr.processes import loop_cpus

    h, phase, align = cfg.simulation.h, cfg.run.phase_fraction, cfg.run.align_phase
    keep = os.sched_getaffinity(0)
    cpu = min(loop_cpus(cfg, keep))
    others = sorted(keep - {cpu})
    load = []
    if busy_others:
        spin = "import os, time\nend = time.monotonic() + %f\nwhile time.monotonic() < end: pass" % (duration + 5)
        load = [subprocess.Popen([sys.executable, "-c", f"import os; os.sched_setaffinity(0, {{{c}}})\n" + spin])
                for c in others]
    try:
        os.sched_setaffinity(0, {cpu})
        time.sleep(0.2)
        choice = choose_phase(h, phase)
        phase_s = choice.phase_s if align else phase * h
        steps = int(duration / h)
        late = np.empty(steps)
        spin_until(0.0)
        t0 = grid_start(time.monotonic(), h, 0.01) + phase_s
        for k in range(steps):
            d = t0 + k * h
            late[k] = spin_until(d) - d
    finally:
        os.sched_setaffinity(0, keep)
        for p in load:
            p.kill()
            p.wait(10)
    # the real loop skips whole missed periods; count a stall once, as it does
    over = late > cfg.run.late_fraction * h
    starts = over & ~np.concatenate([[False], late[:-1] > h])
    return {"cycles": steps, "overruns": int(starts.sum()), "late_over_h": int((late > h).sum()),
            "wake_late_p99_s": float(np.percentile(late, 99)), "wake_late_max_s": float(late.max()),
            "phase_s": phase_s, "probe_hits_per_s": choice.hits_per_s,
            "probe_nominal_hits_per_s": choice.nominal_hits_per_s, "cpu": cpu, "other_cpus_busy": busy_others}


def host_steal_s() -> float | None:
    """Time the hypervisor ran something else on this VM's virtual CPUs, summed over CPUs
    (``steal`` in /proc/stat) [s]; None where unknown."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def log_hops(path, cfg) -> dict:
    """A real-time run's latency, hop by hop, from its MCAP log (what `dstr report` prints)."""
    from recording.logread import read_arrays
    from recording.report import hop_series, latency_stats

    _, a, applied = read_arrays(path)
    return {key: latency_stats(ns) for _, key, _, ns in hop_series(a, applied, cfg.simulation.h)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--transports", default="zenoh,can")
    ap.add_argument("--timeout-periods", type=int, default=None, help="run.timeout_periods (default: the config's)")
    ap.add_argument("--floor-duration", type=float, default=None,
                    help="length of each bare-loop floor run (s; default --duration, 0: none)")
    ap.add_argument("--sched-fifo", action="store_true", help="run.sched_fifo = true (the controller at SCHED_FIFO 50)")
    ap.add_argument("--cpu", type=int, default=None, help="run.cpu_affinity = [CPU] for the controller")
    ap.add_argument("--spin", type=float, default=None, help="run.spin_s (s; >= h: busy-wait every period)")
    ap.add_argument("--phase", type=float, default=None, help="run.phase_fraction")
    ap.add_argument("--no-align", action="store_true", help="run.align_phase = false (deadlines at the nominal phase)")
    ap.add_argument("--no-isolate", action="store_true", help="run.isolate_cpu = false (the loop shares its CPU)")
    ap.add_argument("--without-recorder", action="store_true",
                    help="also run each transport without the recorder (no log, so no hops), after the run with it")
    args = ap.parse_args(argv)
    rows = {}
    hot = hot_step_times()
    hot.update(sleep_overshoot())
    base = load_config(ROOT / "configs" / "default.toml")
    base = dataclasses.replace(base, run=dataclasses.replace(
        base.run, sched_fifo=args.sched_fifo,
        timeout_periods=base.run.timeout_periods if args.timeout_periods is None else args.timeout_periods,
        cpu_affinity=() if args.cpu is None else (args.cpu,),
        spin_s=base.run.spin_s if args.spin is None else args.spin,
        phase_fraction=base.run.phase_fraction if args.phase is None else args.phase,
        align_phase=not args.no_align, isolate_cpu=not args.no_isolate))
    floor_s = args.duration if args.floor_duration is None else args.floor_duration
    floor = {}
    if floor_s > 0 and len(os.sched_getaffinity(0)) > 1:
        floor = {"other CPUs idle": platform_floor(base, floor_s, False),
                 "other CPUs busy": platform_floor(base, floor_s, True)}
    with tempfile.TemporaryDirectory(prefix="dstr-brt-") as tmp:
        for tr in args.transports.split(","):
            cfg = with_overrides(base, transport=tr, mode="realtime", duration=args.duration, log_dir=tmp)
            steal0 = host_steal_s()
            o = run(cfg, record=True)
            steal1 = host_steal_s()
            s = realtime_summary(cfg, o.plant, o.controller)
            s["host_steal_s"] = None if steal0 is None else steal1 - steal0
            s["status"] = o.status
            s["messages"] = o.messages
            s["hops"] = log_hops(o.log, cfg) if o.log else {}
            rows[tr] = s
            if args.without_recorder:
                o = run(cfg, record=False)
                s = realtime_summary(cfg, o.plant, o.controller, compare=False)
                s["status"], s["messages"] = o.status, o.messages
                rows[f"{tr}, no recorder"] = s
    if args.json:
        print(json.dumps({"realtime": rows, "hot": hot, "floor": floor}))
        return 0
    us = lambda v: "n/a" if v is None else f"{v * 1e6:.1f}"
    print(f"{'transport':<8} {'status':<9} {'cycles':>6} {'overruns':>8} {'waiting':>7} {'skipped':>7} {'late p50':>9} "
          f"{'late p99':>9} {'late max':>9} {'lat p50':>8} {'lat p99':>8} {'step p50':>8} {'step p99':>8}   (us)  "
          "phase (us)  host steal")
    for tr, s in rows.items():
        print(f"{tr:<8} {s['status']:<9} {s.get('cycles', 0):>6} {s.get('overruns', 0):>8} "
              f"{s.get('overruns_waiting', 0):>7} {s.get('skipped_cycles', 0):>7} "
              f"{us(s.get('wake_late_p50_s')):>9} {us(s.get('wake_late_p99_s')):>9} {us(s.get('wake_late_max_s')):>9} "
              f"{us(s.get('latency_p50_s')):>8} {us(s.get('latency_p99_s')):>8} {us(s.get('step_time_p50_s')):>8} "
              f"{us(s.get('step_time_p99_s')):>8}        {us(s.get('phase_s')):>10}  "
              f"{'n/a' if s.get('host_steal_s') is None else '%.2f s' % s['host_steal_s']}")
    for tr, s in rows.items():
        if s.get("hops"):
            print(f"{tr}: where the sensor-to-actuator latency goes (from the log), p50 / p99 / max [us]:")
            for key, st in s["hops"].items():
                print(f"  {key:<27} {us(st['p50_s']):>9} {us(st['p99_s']):>9} {us(st['max_s']):>9}")
    for name, f in floor.items():
        print(f"bare deadline loop on CPU {f['cpu']}, {name}: {f['cycles']} cycles, overruns {f['overruns']} "
              f"(late > h: {f['late_over_h']}), late p99 {us(f['wake_late_p99_s'])} us, max "
              f"{us(f['wake_late_max_s'])} us, phase {us(f['phase_s'])} us (probe: {f['probe_hits_per_s']:.1f} "
              f"stalls/s there, {f['probe_nominal_hits_per_s']:.1f}/s at the nominal phase)")
    print()
    print(f"hot in cache, per call: kernel_step {hot['kernel_step_hot_s'] * 1e6:.2f} us, whole cycle (decode, "
          f"step, encode) {hot['rt_cycle_hot_s'] * 1e6:.2f} us")
    print(f"kernel_step timed one call at a time: p50 {hot['kernel_step_p50_s'] * 1e6:.2f} us, "
          f"p99 {hot['kernel_step_p99_s'] * 1e6:.2f} us (with the clock reads)")
    print(f"time.sleep at 1 kHz wakes late by p50 {hot['sleep_overshoot_p50_s'] * 1e6:.1f} us, p99 "
          f"{hot['sleep_overshoot_p99_s'] * 1e6:.1f} us, max {hot['sleep_overshoot_max_s'] * 1e6:.1f} us "
          f"({hot['sleeps']} sleeps)")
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
