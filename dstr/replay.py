"""`dstr replay LOG.mcap`: feed the logged measurements through a fresh controller, bit for bit.

The controller kernel is rebuilt from the logged config (design quantities
only), r_k is re-evaluated at t_k = k h, and every logged gain, model state
and actuation must equal the replayed one exactly (float64 ==). The first
mismatch is printed and the exit status is 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from controller.command import command_value
from controller.kernel import DirectSTR, kernel_step
from dstr.cli import EXIT_FAIL, EXIT_OK, EXIT_USAGE, emit
from dstr.config import command_from_config, config_from_dict, validate
from dstr.mcaplog import log_arrays, read_log
from dstr.system import design_from_config

__all__ = ["cmd_replay", "replay_log"]


def replay_log(path) -> dict:
    """Replay a log; returns ``{"ok", "samples", "mismatch"}``."""
    L = read_log(path)
    if L.config is None:
        raise ValueError(f"{path}: no dstr.config metadata record")
    cfg = config_from_dict(L.config)
    validate(cfg)
    a = log_arrays(L)
    h = cfg.simulation.h
    k_ = DirectSTR(design_from_config(cfg), h, cfg.adaptation.theta0, cfg.adaptation.xm0)
    ck, cp = command_from_config(cfg.command).compile()
    st = k_.state
    names = ("xm1", "xm2", "theta1", "theta2", "theta_r")
    for k in range(a.n):
        meas, act, tele = a.meas[k], a.act[k], a.tele[k]
        r = command_value(ck, cp, k * h)
        if tele["r"] != r:
            return {"ok": False, "samples": k, "mismatch": {"seq": k, "field": "r", "logged": tele["r"], "replayed": r}}
        for i, nm in enumerate(names):
            if tele[nm] != st[i]:
                return {"ok": False, "samples": k,
                        "mismatch": {"seq": k, "field": nm, "logged": tele[nm], "replayed": float(st[i])}}
        u = kernel_step(k_.coef, st, meas["x1"], meas["x2"], r)
        if act["u"] != u:
            return {"ok": False, "samples": k, "mismatch": {"seq": k, "field": "u", "logged": act["u"], "replayed": u}}
    return {"ok": a.n > 0, "samples": a.n, "mismatch": None, "log_complete": L.complete,
            "expected_samples": int(round(cfg.simulation.duration / h)) + 1}


def cmd_replay(args: argparse.Namespace) -> int:
    if not Path(args.log).is_file():
        print(f"dstr replay: log not found: {args.log}", file=sys.stderr)
        return EXIT_USAGE
    res = replay_log(args.log)
    res["log"] = args.log

    def human() -> str:
        if res["ok"]:
            return f"replay OK: {res['samples']} samples, every actuation and gain identical bit for bit"
        m = res["mismatch"]
        if m is None:
            return "replay FAILED: the log holds no complete sample"
        return (f"replay MISMATCH at sample {m['seq']}, field {m['field']}: logged {m['logged']!r}, "
                f"replayed {m['replayed']!r}")

    emit(res, args.json, human)
    return EXIT_OK if res["ok"] else EXIT_FAIL
