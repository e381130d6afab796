"""The summary of a `dstr run`: the JSON object (DESIGN's field names) and the human text.

Lockstep and real-time runs share the fields and the log's completeness lines;
a real-time run adds its timing figures (:func:`study.realtime_summary.realtime_summary`).
A run until stopped (``simulation.duration = inf``, JSON ``"duration": null``) adds
``metrics_window`` ([k_first, k_last], the samples its figures cover) and ``stopped_by``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from study.realtime_summary import realtime_summary

if TYPE_CHECKING:
    from dstr.config import Config
    from dstr.launcher import RunOutcome

__all__ = ["outcome_json", "effects_counts", "summary_text", "log_status_lines", "realtime_report", "window_line"]


def window_line(window: list | None, cfg, logged: bool = True) -> list[str]:
    """The human line that says which samples a run until stopped's figures cover (none for a
    finite run: they cover every sample); ``logged``: the run has a log, which holds them all."""
    if window is None or not math.isinf(cfg.simulation.duration):
        return []
    return [f"Metrics over the retained window: samples {window[0]}..{window[1]} "
            f"(the last run.window_samples = {cfg.run.window_samples:,}"
            + ("; the log holds every sample)" if logged else ")")]


def outcome_json(o: RunOutcome, sys_) -> dict:
    """The DESIGN's summary fields for `dstr run --json` (``duration`` null: until stopped)."""
    m = o.metrics
    service = math.isinf(sys_.cfg.simulation.duration)
    extra = {"metrics_window": o.metrics_window, "stopped_by": o.stopped_by,
             "window_samples": sys_.cfg.run.window_samples} if service else {}
    return {
        "run_id": o.run_id,
        "transport": o.transport,
        "status": o.status,
        "theta_star": [float(v) for v in sys_.theta_star],
        "theta_final": m.theta_final if m else None,
        "tail_rms_e1": m.tail_rms_e1 if m else None,
        "max_dV": m.max_dV if m else None,
        "sum_pos_dV": m.sum_pos_dV if m else None,
        "diverged": bool(m.diverged) if m else False,
        "steps": o.steps,
        "steps_per_s": round(o.steps_per_s, 1),
        "wall_s": round(o.wall_s, 3),
        "loop_s": round(o.loop_s, 3),
        "exits": o.exits,
        "first_failure": o.first_failure,
        "messages": o.messages,
        "counters": o.counters,
        "effects": effects_counts(o),
        "log": o.log,
        "log_complete": o.log_complete,
        "log_missing": o.log_missing,
        "h": sys_.cfg.simulation.h,
        "tau": sys_.cfg.simulation.tau,
        "duration": None if service else sys_.cfg.simulation.duration,  # JSON has no inf
        **extra,
    }


def effects_counts(o: RunOutcome) -> dict:
    """What the simulated effects did in a lockstep run: the plant's counts (measurements and
    actuations lost, stale arrivals dropped) and the samples the controller held; {} without
    effects."""
    fx = (o.plant or {}).get("effects") or {}
    if not fx:
        return {}
    return {**fx, "held": int((o.controller or {}).get("held", 0))}


def summary_text(o: RunOutcome, sys_) -> str:
    """The human summary of `dstr run` (lockstep)."""
    m = o.metrics
    lines = [f"run {o.run_id} over {o.transport}: {o.status}" + (f" (by {o.stopped_by})" if o.stopped_by else "")]
    for role, code in o.exits.items():
        lines.append(f"  {role:<10} exit {code if code is not None else '- (thread)'}")
    if o.first_failure:
        lines.append(f"  first to fail: {o.first_failure}")
    for role, msg in o.messages.items():
        for ln in msg.splitlines()[-3:]:
            lines.append(f"  {role}: {ln}")
    if m:
        lines += window_line(o.metrics_window, sys_.cfg, o.log is not None)
        lines += [
            "Ideal gains (validation only): " + ", ".join(f"{v:.8f}" for v in sys_.theta_star),
            "Final adaptive gains: " + ", ".join("n/a" if v is None else f"{v:.8f}" for v in m.theta_final),
            "Tail RMS of e1 (final quarter): " + ("n/a" if m.tail_rms_e1 is None else f"{m.tail_rms_e1:.9f}"),
            "Max sampled increase of V: " + ("n/a" if m.max_dV is None else f"{m.max_dV:.6e}"),
        ]
    lines.append(f"Steps: {o.steps} in {o.loop_s:.2f} s of loop ({o.steps_per_s:,.0f} lockstep steps/s); "
                 f"whole run {o.wall_s:.2f} s wall, with start-up and the log's close")
    if o.counters:
        lines.append("Frames rejected/ignored, by kind (none reached the controller state or the plant input):")
        for role, c in o.counters.items():
            lines.append(f"  {role:<10} " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    else:
        lines.append("Frames rejected/ignored: none")
    fx = effects_counts(o)
    if any(fx.values()):
        lines.append(f"Simulated effects: measurements lost {fx['meas_lost']} (the controller held "
                     f"{fx['held']} samples without an update), actuations lost {fx['act_lost']}, stale "
                     f"arrivals dropped {fx['stale']}")
    if o.recorder and o.recorder.get("rejected"):
        lines.append("Recorder: rejected frames logged to /dstr/rejected: "
                     + ", ".join(f"{k} {v}" for k, v in sorted(o.recorder["rejected"].items())))
    lines += log_status_lines(o)
    return "\n".join(lines)


def log_status_lines(o: RunOutcome) -> list[str]:
    """The log's path and whether it holds every frame the loop sent (what it misses, if not)."""
    if not o.log:
        return []
    if o.log_complete:
        return [f"Log: {o.log} (complete)"]
    lines = [f"Log: {o.log} (INCOMPLETE)"]
    if o.log_missing:
        for ch, rs in o.log_missing.items():
            n = sum(b - a + 1 for a, b in rs)
            shown = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in rs[:8]) + (", ..." if len(rs) > 8 else "")
            lines.append(f"  missing {n} {ch} frame(s): seq {shown}")
    elif o.recorder and not o.recorder.get("log_expected_known"):
        lines.append("  the loop's frame counts did not reach the recorder: completeness unknown")
    return lines


def realtime_report(cfg: Config, o, out: dict):
    """Add the real-time figures to a run's JSON summary ``out``; return its human text function.

    A run whose tracking passed the divergence bounds is marked ``diverged``.
    """
    rt = realtime_summary(cfg, o.plant, o.controller)
    out.update(rt)
    if "theta_final" in rt:
        o.status = "diverged" if rt.get("diverged") and o.status in ("complete", "stopped") else o.status
    out["status"] = o.status
    if "metrics_window" in rt:
        o.metrics_window = rt["metrics_window"]

    def us(v):
        return "n/a" if v is None else f"{v * 1e6:.1f} us"

    def human() -> str:
        lines = [f"realtime run {o.run_id} over {o.transport}: {o.status}"
                 + (f" (by {o.stopped_by})" if o.stopped_by else "")]
        for role, code in o.exits.items():
            lines.append(f"  {role:<10} exit {code if code is not None else '- (thread)'}")
        for role, msg in o.messages.items():
            for ln in msg.splitlines()[-3:]:
                lines.append(f"  {role}: {ln}")
        if "cycles" in rt:
            lines += [
                f"Cycles {rt['cycles']}, overruns {rt['overruns']} ({rt['overruns_waiting']} while waiting: "
                f"the platform's), skipped {rt['skipped_cycles']}, GC collections in loop "
                f"{rt['gc_collections_in_loop']}",
                f"Deadline phase {us(rt['phase_s'])} after the plant's samples" + (
                    "" if not rt["stall_probe"] else
                    f" (stall probe: {rt['stall_probe']['stalls_per_s']:.0f} stalls/s, "
                    f"{rt['stall_probe']['hits_per_s']:.1f}/s at this phase vs "
                    f"{rt['stall_probe']['nominal_hits_per_s']:.1f}/s at the nominal one)"),
                f"Wake-up lateness p50 {us(rt['wake_late_p50_s'])}, p99 {us(rt['wake_late_p99_s'])}, "
                f"max {us(rt['wake_late_max_s'])}",
                f"Sensor-to-actuator latency p50 {us(rt['latency_p50_s'])}, p99 {us(rt['latency_p99_s'])}",
                f"Kernel step p50 {us(rt['step_time_p50_s'])}, p99 {us(rt['step_time_p99_s'])}; whole cycle (poll, "
                f"step, sends) p50 {us(rt['cycle_time_p50_s'])}, p99 {us(rt['cycle_time_p99_s'])}, max "
                f"{us(rt['cycle_time_max_s'])}; "
                f"measurement age p50 {us(rt['meas_age_p50_s'])}",
            ]
        if "theta_final" in rt:
            lines += window_line(rt.get("metrics_window"), cfg, o.log is not None)
            lines.append("Final adaptive gains: " + ", ".join("n/a" if v is None else f"{v:.8f}" for v in rt["theta_final"]))
            lines.append("Tail RMS of e1: " + ("n/a" if rt["tail_rms_e1"] is None else f"{rt['tail_rms_e1']:.9f}"))
            ref = rt.get("lockstep_at_measured_latency")
            if ref:
                lines.append(f"Exact sampled loop at tau = {ref['tau'] * 1e6:.1f} us: tail RMS "
                             f"{ref['tail_rms_e1']:.9f}, gains " + ", ".join(f"{v:.8f}" for v in ref["theta_final"]))
        lines += log_status_lines(o)
        return "\n".join(lines)

    return human
