"""`dstr continuous`: the seed's continuous-time result reproduced."""

from __future__ import annotations

import argparse

from dstr.output import EXIT_FAIL, EXIT_OK, emit
from dstr.config import load_config, require_finite_duration
from study.continuous import simulate_continuous, write_seed_csv
from study.system import build_system

__all__ = ["cmd_continuous"]


def cmd_continuous(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    require_finite_duration(cfg, "dstr continuous")  # simulation.duration = inf is for `dstr run`
    sys_ = build_system(cfg)
    tr = simulate_continuous(sys_, args.method)
    m = tr.metrics
    if args.csv:
        write_seed_csv(args.csv, tr)
    out = {
        "method": args.method,
        "theta_star": [float(v) for v in sys_.theta_star],
        "theta_final": m.theta_final,
        "tail_rms_e1": m.tail_rms_e1,
        "max_dV": m.max_dV,
        "sum_pos_dV": m.sum_pos_dV,
        "V0": m.V0,
        "VT": m.VT,
        "diverged": m.diverged,
        "steps": m.steps,
        "dt": cfg.simulation.dt,
        "duration": cfg.simulation.duration,
        "csv": args.csv,
    }

    def human() -> str:
        f = lambda v: "n/a" if v is None else f"{v:.8f}"
        lines = [
            f"continuous closed loop ({args.method}, dt={cfg.simulation.dt:g} s, T={cfg.simulation.duration:g} s)",
            "Ideal gains (validation only): " + ", ".join(f"{v:.8f}" for v in sys_.theta_star),
            "Final adaptive gains: " + ", ".join(f(v) for v in m.theta_final),
            "RMS position tracking error over final quarter: "
            + ("n/a" if m.tail_rms_e1 is None else f"{m.tail_rms_e1:.9f}"),
            "Maximum sampled increase in V: " + ("n/a" if m.max_dV is None else f"{m.max_dV:.8e}"),
        ]
        if m.diverged:
            lines.append(f"DIVERGED after {m.steps} samples")
        if args.csv:
            lines.append(f"CSV written to {args.csv}")
        return "\n".join(lines)

    emit(out, args.json, human)
    return EXIT_FAIL if m.diverged else EXIT_OK
