"""`dstr run --mode realtime`: the controller on its own clock, the plant on the wall clock.

Same launcher and command as lockstep (separate processes, per-run endpoints,
the MCAP recorder, the same interrupt handling), different services. The summary adds the timing figures
(overruns, wake-up lateness, sensor-to-actuator latency, step compute time,
measurement age) and compares the tracking figures with the exact sampled
loop at tau = the measured median latency.

A run until stopped (``simulation.duration = inf``) keeps a window of its last
cycles: the figures are over that window (``metrics_window``, in cycles), and
there is no finite sampled loop to compare with.
"""

from __future__ import annotations

import numpy as np

from typing import TYPE_CHECKING

from study.metrics import closed_loop_metrics
from study.system import build_system, until_stopped

if TYPE_CHECKING:
    from dstr.config import Config

__all__ = ["realtime_summary", "pct"]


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
    service = until_stopped(cfg)
    if service and L.shape[0]:
        rows = np.flatnonzero(ran)
        first = int(ctrl.get("log_first", 0))  # row i of the log is cycle first + i
        out["metrics_window"] = [first + int(rows[0]), first + int(rows[-1])]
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
                    "sum_pos_dV": m.sum_pos_dV, "diverged": m.diverged,
                    # a window's rows are not the run's steps: those are the cycles that ran
                    "steps": int(ctrl["cycles"]) if service else int(L.shape[0])})
        if compare and out["latency_p50_s"] is not None and not service:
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
