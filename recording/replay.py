"""`dstr replay LOG.mcap`: feed the logged measurements through a fresh controller, bit for bit.

The controller kernel is rebuilt from the logged config (design quantities
only), r_k is re-evaluated at t_k = k h, and every logged gain, model state
and actuation must equal the replayed one exactly (float64 ==). A sample whose
measurement the simulated network lost (the log's realised effects) gets the
controller's no-measurement rule. The first mismatch is printed and the exit
status is 1.
"""

from __future__ import annotations

import numpy as np

from controller.command import command_value
from controller.kernel import DirectSTR, kernel_hold, kernel_step
from recording.logread import LogArrays, LogData
from study.system import build_system, command_from_config, design_from_config

__all__ = ["replay_log", "replay_text"]


#: Samples compared per block: the block's logged values become Python floats at once (the
#: comparison is per sample), and memory stays that of the log's arrays.
_BLOCK = 1 << 16


def replay_log(L: LogData, a: LogArrays, cfg) -> dict:
    """Replay a read log through a fresh kernel; returns ``{"ok", "samples", "mismatch", ...}``.

    Parameters
    ----------
    L, a : LogData, LogArrays
        From :func:`recording.logread.read_arrays`.
    cfg : dstr.config.Config
        The run's config, rebuilt from the log's ``dstr.config`` record and validated.
    """
    h = cfg.simulation.h
    k_ = DirectSTR(design_from_config(cfg), h, cfg.adaptation.theta0, cfg.adaptation.xm0)
    ck, cp = command_from_config(cfg.command).compile()
    st = k_.state
    names = ("xm1", "xm2", "theta1", "theta2", "theta_r")
    # the classic wire logs r, the model, the gains and u as its int16 counts read back: the
    # replayed values are compared after the same rounding (bus.classic.wire_value)
    classic = cfg.wire.profile == "classic"
    if classic:
        from bus.classic import FACTOR_TH, FACTOR_U, FACTOR_X, wire_value

        qs = (FACTOR_X, FACTOR_X, FACTOR_X, FACTOR_TH, FACTOR_TH, FACTOR_TH, FACTOR_U)
    # a real-time row is a controller cycle: r is the command at the cycle's time, and the kernel
    # steps once per cycle that stepped (a skipped cycle advances nothing)
    ks = a.index
    for k0 in range(0, a.n, _BLOCK):
        k1 = min(a.n, k0 + _BLOCK)
        # the logged values as Python floats, row by row: tele (r, xm1, xm2, theta1, theta2, theta_r)
        tele = np.column_stack([a.r[k0:k1], a.xm[k0:k1], a.theta[k0:k1]]).tolist()
        x = a.x[k0:k1].tolist()
        u_log = a.u[k0:k1].tolist()
        has = a.has_meas[k0:k1].tolist()
        kk = ks[k0:k1].tolist()
        for j in range(k1 - k0):
            k = kk[j]
            row = tele[j]
            r = command_value(ck, cp, k * h)
            if row[0] != (wire_value(r, qs[0]) if classic else r):
                return {"ok": False, "samples": k0 + j, "mismatch": {"seq": k, "field": "r", "logged": row[0], "replayed": r}}
            for i, nm in enumerate(names):
                if row[i + 1] != (wire_value(st[i], qs[i + 1]) if classic else st[i]):
                    return {"ok": False, "samples": k0 + j,
                            "mismatch": {"seq": k, "field": nm, "logged": row[i + 1], "replayed": float(st[i])}}
            if not has[j]:
                # the simulated network lost measurement k (the log's realised effects say so): no
                # update and no actuation, the model advances
                kernel_hold(k_.coef, st, r)
                continue
            u = kernel_step(k_.coef, st, x[j][0], x[j][1], r)
            if u_log[j] != (wire_value(u, qs[6]) if classic else u):
                return {"ok": False, "samples": k0 + j, "mismatch": {"seq": k, "field": "u", "logged": u_log[j], "replayed": u}}
    N = build_system(cfg).N  # None: a run until stopped has no expected length
    return {"ok": a.n > 0, "samples": a.n, "mismatch": None, "log_complete": L.complete,
            "expected_samples": None if N is None else N + 1}


def replay_text(res: dict) -> str:
    """The human verdict of :func:`replay_log`'s dict."""
    if res["ok"]:
        return f"replay OK: {res['samples']} samples, every actuation and gain identical bit for bit"
    m = res["mismatch"]
    if m is None:
        return "replay FAILED: the log holds no complete sample"
    return (f"replay MISMATCH at sample {m['seq']}, field {m['field']}: logged {m['logged']!r}, "
            f"replayed {m['replayed']!r}")
