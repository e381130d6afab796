"""`dstr run --mode realtime`: the controller on its own clock, the plant on the wall clock.

Same launcher and command as lockstep (separate processes, per-run endpoints,
the MCAP recorder, the same interrupt handling), different services. The summary adds the timing figures
(overruns, wake-up lateness, sensor-to-actuator latency, step compute time,
measurement age) and compares the tracking figures with the exact sampled
loop at tau = the measured median latency.
"""

from __future__ import annotations

import numpy as np

from typing import TYPE_CHECKING

from study.metrics import closed_loop_metrics
from study.system import build_system

if TYPE_CHECKING:
    from dstr.config import Config

__all__ = ["realtime_summary", "realtime_report", "pct"]


def pct(v, q) -> float | None:
    """Percentile of the finite values, None if there are none."""
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if v.size else None


def realtime_summary(cfg: "Config", plant: dict | None, ctrl: dict | None, compare: bool = True) -> dict:
    """Timing and tracking figures of a real-time run (the DESIGN's field names plus timing)."""
    from controller.realtime import LOG_COLUMNS

    sys_ = build_system(cfg)
    out: dict = {"mode": "realtime"}
    if ctrl is None or plant is None:
        return out
    log = np.asarray(ctrl["log"])
    ran = np.isfinite(log[:, 0])
    L = log[ran]
    col = {n: i for i, n in enumerate(LOG_COLUMNS)}
    ev = np.asarray(plant["events"]).reshape(-1, 4)
    lat = ev[:, 3] if ev.size else np.zeros(0)
    out.update({
        "cycles": int(ctrl["cycles"]),
        "overruns": int(ctrl["overruns"]),
        "overruns_waiting": int(ctrl.get("overruns_waiting", 0)),
        "phase_s": ctrl.get("phase_s"),
        "stall_probe": ctrl.get("probe"),
        "skipped_cycles": int(ctrl["skipped"]),
        "reused_measurements": int(ctrl["reused"]),
        "bad_frames": int(ctrl["bad_frames"]),
        "gc_collections_in_loop": int(ctrl["gc_collections"]),
        "wake_late_p50_s": pct(L[:, col["wake_late_s"]], 50),
        "wake_late_p99_s": pct(L[:, col["wake_late_s"]], 99),
        "wake_late_max_s": pct(L[:, col["wake_late_s"]], 100),
        "latency_p50_s": pct(lat, 50),
        "latency_p99_s": pct(lat, 99),
        "latency_max_s": pct(lat, 100),
        "step_time_p50_s": pct(L[:, col["step_s"]], 50),
        "step_time_p99_s": pct(L[:, col["step_s"]], 99),
        "cycle_time_p50_s": pct(L[:, col["cycle_s"]], 50),
        "cycle_time_p99_s": pct(L[:, col["cycle_s"]], 99),
        "cycle_time_max_s": pct(L[:, col["cycle_s"]], 100),
        "meas_age_p50_s": pct(L[:, col["meas_age_s"]], 50),
        "meas_age_p99_s": pct(L[:, col["meas_age_s"]], 99),
        "actuations_applied": int(ev.shape[0]),
        "injected_tau_s": cfg.simulation.tau,
    })
    if L.shape[0] >= 2:
        x = L[:, [col["x1"], col["x2"]]]
        xm = L[:, [col["xm1"], col["xm2"]]]
        th = L[:, [col["th1"], col["th2"], col["thr"]]]
        lim = cfg.limits
        m, _ = closed_loop_metrics(x, xm, th, sys_.theta_star, sys_.design.P, sys_.Ginv, sys_.absb,
                                   lim.x_bound, lim.theta_bound)
        out.update({"theta_final": m.theta_final, "tail_rms_e1": m.tail_rms_e1, "max_dV": m.max_dV,
                    "sum_pos_dV": m.sum_pos_dV, "diverged": m.diverged, "steps": int(L.shape[0])})
        if compare and out["latency_p50_s"] is not None:
            from study.sampled import run_single

            tau_eq = cfg.simulation.tau + 0.0  # injected latency is inside the measured one already
            tau_eq = max(out["latency_p50_s"], tau_eq)
            ref = run_single(sys_, tau=tau_eq)
            rm = ref.metrics
            out["lockstep_at_measured_latency"] = {
                "tau": tau_eq, "theta_final": rm.theta_final, "tail_rms_e1": rm.tail_rms_e1, "max_dV": rm.max_dV,
                "diverged": rm.diverged,
            }
    return out


def realtime_report(cfg: Config, o, out: dict):
    """Add the real-time figures to a run's JSON summary ``out``; return its human text function.

    A run whose tracking passed the divergence bounds is marked ``diverged``.
    """
    rt = realtime_summary(cfg, o.plant, o.controller)
    out.update(rt)
    if "theta_final" in rt:
        o.status = "diverged" if rt.get("diverged") and o.status == "complete" else o.status
    out["status"] = o.status

    def us(v):
        return "n/a" if v is None else f"{v * 1e6:.1f} us"

    def human() -> str:
        lines = [f"realtime run {o.run_id} over {o.transport}: {o.status}"]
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
            lines.append("Final adaptive gains: " + ", ".join("n/a" if v is None else f"{v:.8f}" for v in rt["theta_final"]))
            lines.append("Tail RMS of e1: " + ("n/a" if rt["tail_rms_e1"] is None else f"{rt['tail_rms_e1']:.9f}"))
            ref = rt.get("lockstep_at_measured_latency")
            if ref:
                lines.append(f"Exact sampled loop at tau = {ref['tau'] * 1e6:.1f} us: tail RMS "
                             f"{ref['tail_rms_e1']:.9f}, gains " + ", ".join(f"{v:.8f}" for v in ref["theta_final"]))
        if o.log:
            lines.append(f"Log: {o.log}")
        return "\n".join(lines)

    return human
