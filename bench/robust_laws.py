"""The robust laws' failure-mode figures of docs/robust_laws.md, printed.

    python bench/robust_laws.py [--json]

* drift: 2,000 s of a unit step at h = 5 ms with sensor noise (sigma 0.05) and, separately,
  an input disturbance d = 0.5 sin t: max |theta| in the first and last 100 s window, the
  plain law's growth rate over the second half, and each law's derived bound on |theta|
  (:func:`study.robust.residual_bound`; disturbance only);
* rohrs: configs/rohrs.toml under every law: diverged (and when), tail RMS of e1, |theta| at the end;
* wrong sign: the seed told sgn(b) = -1: diverged at which time, fraction of steps where V rose;
* normalised: the mean one-step remainder of V at h = 10 ms against the plain law's.

Every law takes its parameters from the config's tables (configs/default.toml, configs/rohrs.toml).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
sys.path.insert(0, os.path.dirname(_HERE))

import numpy as np  # noqa: E402

from controller.laws import LAWS  # noqa: E402
from dstr.config import load_config, with_overrides  # noqa: E402
from study.robust import drift_config, one_step_remainders, residual_bound, window_max_norm  # noqa: E402
from study.sampled import run_single  # noqa: E402
from study.system import build_system  # noqa: E402


def _theta(r):
    return np.c_[r.col("th1"), r.col("th2"), r.col("thr")]


def drift_rows(cfg) -> list[dict]:
    rows = []
    for kind in ("noise", "disturbance"):
        for law in ("plain", "sigma", "e_mod", "projection", "switching_sigma", "dead_zone"):
            sys_ = build_system(drift_config(cfg, kind, law))
            r = run_single(sys_)
            starts, mx = window_max_norm(r.col("t"), _theta(r))
            h2 = len(mx) // 2
            rb = residual_bound(sys_, sys_.design.law, 0.5, float(r.col("V")[0])) if kind == "disturbance" else None
            rows.append({"kind": kind, "law": law, "first_100s_max": float(mx[0]), "last_100s_max": float(mx[-1]),
                         "rate_per_s": float((mx[-1] - mx[h2]) / (starts[-1] - starts[h2])),
                         "bound": None if rb is None or not np.isfinite(rb.theta_max) else rb.theta_max})
    return rows


def rohrs_rows() -> list[dict]:
    cfg = load_config("rohrs")
    rows = []
    for law in LAWS:
        r = run_single(build_system(cfg, law=law))
        m = r.metrics
        rows.append({"law": law, "diverged": m.diverged, "diverged_at_s": (m.steps - 1) * cfg.simulation.h
                     if m.diverged else None, "tail_rms_e1": m.tail_rms_e1,
                     "theta_final_norm": float(np.linalg.norm(m.theta_final))})
    return rows


def wrong_sign(cfg) -> dict:
    c = dataclasses.replace(cfg, adaptation=dataclasses.replace(cfg.adaptation, sgn_b=-1))
    r = run_single(build_system(c))
    V = r.col("V")
    return {"diverged": r.metrics.diverged, "diverged_at_s": (r.metrics.steps - 1) * cfg.simulation.h,
            "V_rose_fraction": float((np.diff(V) > 0).mean()), "V_ratio_end_to_start": float(V[-1] / V[0])}


def normalised(cfg) -> dict:
    out = {}
    for law in ("plain", "normalised"):
        h = 0.01
        sys_ = build_system(with_overrides(cfg, h=h), law=law)
        R, _ = one_step_remainders(sys_, run_single(sys_))
        out[law] = float(np.abs(R).mean())
    out["ratio"] = out["normalised"] / out["plain"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cfg = load_config("default")
    out = {"drift": drift_rows(cfg), "rohrs": rohrs_rows(), "wrong_sign": wrong_sign(cfg),
           "normalised_remainder_h10ms": normalised(cfg)}
    if a.json:
        print(json.dumps(out))
        return 0
    print("drift, 2,000 s step at h = 5 ms: max |theta| first / last 100 s, rate over the second half, bound")
    for r in out["drift"]:
        b = "-" if r["bound"] is None else f"{r['bound']:.3f}"
        print(f"  {r['kind']:<12}{r['law']:<16}{r['first_100s_max']:>8.3f}{r['last_100s_max']:>9.3f}"
              f"{r['rate_per_s']:>12.2e}{b:>9}")
    print("rohrs (configs/rohrs.toml): diverged at, tail RMS e1, |theta| final")
    for r in out["rohrs"]:
        at = "-" if r["diverged_at_s"] is None else f"{r['diverged_at_s']:.3f} s"
        rms = "-" if r["tail_rms_e1"] is None else f"{r['tail_rms_e1']:.4f}"
        print(f"  {r['law']:<16}{at:>10}{rms:>10}{r['theta_final_norm']:>10.3f}")
    w = out["wrong_sign"]
    print(f"wrong sign of b: diverged {w['diverged']} at {w['diverged_at_s']:.3f} s, V rose in "
          f"{w['V_rose_fraction']:.1%} of steps, V_end / V_0 = {w['V_ratio_end_to_start']:.3g}")
    n = out["normalised_remainder_h10ms"]
    print(f"normalised at h = 10 ms: mean |R_k| {n['normalised']:.3e} vs plain {n['plain']:.3e} "
          f"({n['ratio']:.0f} times)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
