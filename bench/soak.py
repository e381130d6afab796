"""Soak: a real-time run until stopped, for minutes, in bounded memory and descriptors.

Usage::

    python bench/soak.py --minutes M [--transports zenoh,can] [--json] [--warmup S]
                         [--timeout-periods N] [--window-samples W]

For each transport, `dstr run --mode realtime --duration inf` (h = 1 ms, the recorder on) runs
in a session of its own. Every 10 s from the loop's start the script samples the resident size
(VmRSS of ``/proc/PID/status``) of every process of the run: the launcher, the plant, the
controller and the recorder. After a warm-up (``--warmup``, 120 s from the loop's start: a Zenoh
receiver's RSS rises for its first 60-100 s and then holds) it takes the reference sample of
RSS and open descriptors (``/proc/PID/fd``); it takes them again at the end, sends the launcher
SIGTERM after M minutes (the normal end of a run until stopped; M minutes from the loop's
start) and reads the run's JSON summary: status, cycles, overruns, whether the log is complete
and what it misses. The RSS compared is the median of the samples in the first minute after the
warm-up ("start") and in the last minute ("end"); the JSON has the whole series.

It exits 1 when any process's RSS grew by more than max(1 %, 2 MiB) (the absolute floor: the
RSS of a Python process moves by a few hundred KiB on its own: allocator arenas, the first
writes to lazily mapped pages), when any descriptor count grew, or when the log is incomplete or
the run did not end ``stopped``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
sys.path.insert(0, str(Path(_HERE).parent))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__all__ = ["main", "soak", "sample", "rss_kib", "fd_count", "recorder_frames", "RSS_GROWTH_FRACTION",
           "RSS_GROWTH_FLOOR_KIB"]

ROOT = Path(_HERE).parent

#: A process fails the soak when its RSS grew by more than this fraction of its size after the
#: warm-up ...
RSS_GROWTH_FRACTION = 0.01
#: ... and by more than this [KiB] (2 MiB): below it, growth is the noise of a Python process.
RSS_GROWTH_FLOOR_KIB = 2048

ROLES = ("launcher", "plant", "controller", "record")
#: the RSS series (JSON ``rss_series_kib``) has a sample this often [s] from the loop's start
SERIES_S = 10.0
#: default warm-up [s]: a receiving Zenoh process's RSS rises for its first 60-100 s at ~2,000
#: frames/s, and then holds (bench/zenoh_memory.py); the verdict is on what comes after
WARMUP_S = 120.0
#: the verdict compares the median RSS of the first and of the last this long [s] of the samples
VERDICT_WINDOW_S = 60.0


def rss_kib(pid: int) -> int | None:
    """Resident set size of ``pid`` [KiB] (VmRSS), None when it is gone."""
    try:
        for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
            if ln.startswith("VmRSS:"):
                return int(ln.split()[1])
    except OSError:
        return None
    return None


def fd_count(pid: int) -> int | None:
    """Open file descriptors of ``pid``, None when it is gone."""
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def _children(pid: int) -> dict[str, int]:
    """The run's processes: role -> pid (the launcher's children, named by their `dstr ROLE`)."""
    out = {"launcher": pid}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            argv = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) != pid:  # ppid
            continue
        for role in ROLES[1:]:
            if role.encode() in argv and b"dstr" in argv:
                out[role] = int(d)
    return out


def sample(pids: dict[str, int]) -> dict:
    """RSS [KiB] and descriptor count of each role's process, now."""
    return {role: {"rss_kib": rss_kib(pid), "fds": fd_count(pid)} for role, pid in pids.items()}


def recorder_frames(pid: int) -> int | None:
    """Frames the recorder ``pid`` has written so far (its ``<out>.progress`` file), None if unknown.

    Beside its RSS this tells a recorder that falls behind (its backlog waits in its own memory
    over Zenoh, in the kernel's socket buffer over CAN) from one that leaks.
    """
    from recording.recorder import read_progress

    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
        return read_progress(argv[argv.index("--out") + 1])
    except (OSError, ValueError, IndexError):
        return None


def soak(transport: str, minutes: float, warmup_s: float, log_dir: str, config: str | None) -> dict:
    """One run until stopped over ``transport``, stopped by SIGTERM after ``minutes``; its figures."""
    log = Path(log_dir) / f"soak-{transport}.mcap"
    cmd = [sys.executable, "-m", "dstr", "run", "--mode", "realtime", "--transport", transport, "--duration", "inf",
           "--json", "--log", str(log)] + (["--config", config] if config else [])
    t_launch = time.monotonic()
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    row: dict = {"transport": transport}
    try:
        # the loop runs once all three children are up and the log grows past its metadata
        pids: dict = {}
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and p.poll() is None:
            pids = _children(p.pid)
            if len(pids) == 4 and log.exists() and log.stat().st_size > 64 * 1024:
                break
            time.sleep(0.1)
        else:
            raise RuntimeError(f"the run did not start within 120 s (exit {p.poll()})")
        t_loop = time.monotonic()
        row["startup_s"] = round(t_loop - t_launch, 1)
        series: dict = {role: [] for role in pids}  # RSS [KiB] every SERIES_S from the loop's start
        stamps: list = []  # [s from the loop's start] of each sample

        def take() -> dict:
            now = sample(pids)
            stamps.append(time.monotonic() - t_loop)
            for role, v in now.items():
                series[role].append(v["rss_kib"])
            return now

        take()
        t_next = t_loop + SERIES_S
        t_warm = t_loop + warmup_s
        start = None
        t_stop = t_loop + 60.0 * minutes  # M minutes of loop, start-up not counted
        while time.monotonic() < t_stop and p.poll() is None:
            now = time.monotonic()
            if start is None and now >= t_warm:
                start = take()
                t_start, f_start = now, recorder_frames(pids["record"])
            elif now >= t_next:
                take()
                t_next += SERIES_S
            time.sleep(max(0.0, min(1.0, t_stop - time.monotonic())))
        if p.poll() is not None:
            row["ended_by_itself"] = True
        if start is None:
            raise RuntimeError(f"the run ended within its {warmup_s:g} s warm-up (exit {p.poll()})")
        end = take()
        f_end = recorder_frames(pids["record"])
        if f_start is not None and f_end is not None:
            # the loop sends ~3 frames a period: measurement, actuation, telemetry
            row["recorder_frames_per_s"] = round((f_end - f_start) / (time.monotonic() - t_start))
        row["ran_s"] = round(time.monotonic() - t_loop, 1)
        row["sampled_s"] = round(time.monotonic() - t_loop - warmup_s, 1)
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)  # a run until stopped ends here, as a service does
        out, err = p.communicate(timeout=900)
    except BaseException:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=30)
        raise
    row["exit"] = p.returncode
    try:
        s = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        s = {"status": "no summary"}
        row["stderr"] = err[-2000:]
    row.update({"status": s.get("status"), "wall_s": s.get("wall_s"), "cycles": s.get("cycles"),
                "overruns": s.get("overruns"), "skipped_cycles": s.get("skipped_cycles"),
                "log_complete": s.get("log_complete"),
                "missing": {k: sum(b - a + 1 for a, b in v) for k, v in (s.get("log_missing") or {}).items()},
                "messages": s.get("messages"), "window_samples": s.get("window_samples"),
                "metrics_window": s.get("metrics_window")})
    procs = {}
    for role in ROLES:
        a, b = start.get(role), end.get(role)
        if not a or not b:
            procs[role] = {"missing": True}
            continue
        # medians over the first and the last minute (at most a quarter of the sampled time) of
        # the series: a single sample reads the allocator's moment-to-moment swings (±2 MiB in a
        # recorder, as its chunk buffers fill and flush) as growth
        span = min(VERDICT_WINDOW_S, (60.0 * minutes - warmup_s) / 4.0)
        r0 = _median([v for t, v in zip(stamps, series.get(role, [])) if warmup_s <= t <= warmup_s + span])
        r1 = _median([v for t, v in zip(stamps, series.get(role, [])) if t >= stamps[-1] - span])
        r0 = a["rss_kib"] if r0 is None else r0
        r1 = b["rss_kib"] if r1 is None else r1
        grew = None if r0 is None or r1 is None else r1 - r0
        seen = [v for v in series.get(role, []) if v is not None]
        procs[role] = {"rss_start_kib": r0, "rss_end_kib": r1, "rss_growth_kib": grew,
                       "rss_growth_pct": None if grew is None or not r0 else round(100.0 * grew / r0, 2),
                       "rss_first_kib": seen[0] if seen else None, "rss_peak_kib": max(seen) if seen else None,
                       "fds_start": a["fds"], "fds_end": b["fds"]}
    row["processes"] = procs
    row["rss_series_s"] = SERIES_S
    row["rss_series_kib"] = series
    row["failures"] = _failures(row)
    return row


def _median(values: list) -> int | None:
    vals = sorted(v for v in values if v is not None)
    return vals[len(vals) // 2] if vals else None


def _failures(row: dict) -> list[str]:
    bad = []
    if row.get("status") != "stopped":
        bad.append(f"status {row.get('status')} (exit {row.get('exit')}), not stopped")
    if row.get("log_complete") is not True:
        bad.append(f"log incomplete: missing {row.get('missing')}")
    for role, pr in row["processes"].items():
        if pr.get("missing") or None in (pr["rss_start_kib"], pr["rss_end_kib"], pr["fds_start"], pr["fds_end"]):
            bad.append(f"{role}: not sampled (the process was gone)")
            continue
        g = pr["rss_growth_kib"]
        if g is not None and g > max(RSS_GROWTH_FRACTION * pr["rss_start_kib"], RSS_GROWTH_FLOOR_KIB):
            bad.append(f"{role}: RSS grew {g} KiB ({pr['rss_growth_pct']} %)")
        if pr["fds_start"] is not None and pr["fds_end"] is not None and pr["fds_end"] > pr["fds_start"]:
            bad.append(f"{role}: descriptors grew {pr['fds_start']} -> {pr['fds_end']}")
    return bad


def _v(v) -> str:
    """A figure for the table; '-' where a process was gone when it was sampled."""
    return "-" if v is None else str(v)


def _text(rows: dict, minutes: float, opts: str) -> str:
    lines = [f"soak: real time at 1 kHz, simulation.duration = inf, recorder on, {minutes:g} min per transport, "
             f"stopped by SIGTERM{opts}",
             f"limits: RSS growth after the warm-up <= max({RSS_GROWTH_FRACTION:.0%}, "
             f"{RSS_GROWTH_FLOOR_KIB // 1024} MiB) per process (the absolute floor applies below "
             f"{RSS_GROWTH_FLOOR_KIB / 1024 / RSS_GROWTH_FRACTION:.0f} MiB), descriptors must not grow, the log "
             "must be complete"]
    for tr, r in rows.items():
        lines.append("")
        lines.append(f"{tr}: {r.get('status')} (exit {r.get('exit')}), ran {r.get('ran_s')} s (launcher wall "
                     f"{r.get('wall_s')} s), sampled over "
                     f"{r.get('sampled_s')} s after a {r.get('warmup_s')} s warm-up; cycles {r.get('cycles')}, "
                     f"overruns {r.get('overruns')}, skipped {r.get('skipped_cycles')}; log_complete "
                     f"{r.get('log_complete')}, missing {r.get('missing') or 0}; metrics window "
                     f"{r.get('metrics_window')} of run.window_samples = {r.get('window_samples')}")
        lines.append(f"  {'process':<11}{'RSS at 0 s':>12}{'RSS start':>12}{'RSS end':>12}{'peak':>12}{'growth':>11}"
                     f"{'growth %':>10}{'fds start':>11}{'fds end':>9}")
        for role, pr in r["processes"].items():
            if pr.get("missing"):
                lines.append(f"  {role:<11} (not sampled)")
                continue
            lines.append(f"  {role:<11}{_v(pr.get('rss_first_kib')):>8} KiB{_v(pr['rss_start_kib']):>8} KiB"
                         f"{_v(pr['rss_end_kib']):>8} KiB{_v(pr.get('rss_peak_kib')):>8} KiB"
                         f"{_v(pr['rss_growth_kib']):>7} KiB{_v(pr['rss_growth_pct']):>9} %{_v(pr['fds_start']):>11}"
                         f"{_v(pr['fds_end']):>9}")
        if r.get("recorder_frames_per_s") is not None:
            lines.append(f"  the recorder wrote {r['recorder_frames_per_s']:,} frames/s between the samples (the loop "
                         "sends ~3,000/s at 1 kHz; less means it fell behind and its backlog, not a leak, grew)")
        if r.get("messages"):
            lines.append(f"  messages: {r['messages']}")
        lines.append("  " + ("PASS" if not r["failures"] else "FAIL: " + "; ".join(r["failures"])))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, required=True, help="length of each run (min)")
    ap.add_argument("--transports", default="zenoh,can")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ap.add_argument("--warmup", type=float, default=WARMUP_S,
                    help="seconds after the loop starts before the reference sample")
    ap.add_argument("--timeout-periods", type=int, default=2000,
                    help="run.timeout_periods (default 2000: 2 s; a soak measures memory over a long run, which a "
                         "stall of a loaded host must not end; overruns are still counted)")
    ap.add_argument("--window-samples", type=int, default=None,
                    help="run.window_samples (default: the config's, 131072)")
    args = ap.parse_args(argv)
    if 60.0 * args.minutes <= args.warmup + 5.0:
        ap.error(f"--minutes {args.minutes:g} leaves nothing after the {args.warmup:g} s warm-up")
    rows = {}
    with tempfile.TemporaryDirectory(prefix="dstr-soak-") as tmp:
        cfg = Path(tmp) / "soak.toml"
        run_keys = [f"timeout_periods = {args.timeout_periods}"]
        if args.window_samples is not None:
            run_keys.append(f"window_samples = {args.window_samples}")
        cfg.write_text("[run]\n" + "\n".join(run_keys) + "\n")
        for tr in args.transports.split(","):
            rows[tr] = soak(tr, args.minutes, args.warmup, tmp, str(cfg))
            rows[tr]["warmup_s"] = args.warmup
    ok = all(not r["failures"] for r in rows.values())
    opts = f" (run.timeout_periods = {args.timeout_periods}" + (
        f", run.window_samples = {args.window_samples})" if args.window_samples else ")")
    if args.json:
        print(json.dumps({"minutes": args.minutes, "ok": ok, "rss_growth_fraction": RSS_GROWTH_FRACTION,
                          "rss_growth_floor_kib": RSS_GROWTH_FLOOR_KIB, "timeout_periods": args.timeout_periods,
                          "transports": rows}))
    else:
        print(_text(rows, args.minutes, opts))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
