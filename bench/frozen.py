"""Wall time of each frozen-gain boundary of `dstr analyse` (goal: each < 1 s).

    python bench/frozen.py [--json] [--repeat R]

On the seed config (configs/default.toml), median of R runs (default 5) in one warm process, of
:mod:`study.frozen`'s

* ``h_boundary``: the smallest h with spectral radius 1 at tau = 0 (256-point scan, brentq);
* ``tau_boundary``: the smallest tau with spectral radius 1 at h = 10 ms (scan at steps of h up to
  1.25 x the crossing, brentq; eigenproblems up to 82 x 82);
* ``meas_loss``, ``act_loss``: the critical i.i.d. loss probability at the config's h and tau
  (161-point scan of the mean-square margin, brentq);
* ``loss_26_states``: the critical measurement loss at h = 10 ms, tau = 250 ms, where the lifted
  state has 28 entries, 26 of them delayed inputs: the second-moment operator would be 784 x 784,
  the margin needs one 28 x 28 Lyapunov equation per point.
"""

from __future__ import annotations

import os
import sys

# `python bench/NAME.py` puts bench/ first on sys.path, where bench/logging.py
# would shadow the standard library's logging (numba imports it).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
# One OpenBLAS thread, as `dstr` sets it (see dstr/cli.py): tiny matrices only.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from dstr.config import load_config  # noqa: E402
from study import frozen  # noqa: E402
from study.system import build_system  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "default.toml"
GOAL_S = 1.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    cfg = load_config(CONFIG)
    loop = frozen.frozen_loop(build_system(cfg))
    h, tau = cfg.simulation.h, cfg.simulation.tau
    cases = {
        "h_boundary": (f"h boundary at tau = {cfg.sweep.boundary_h_at_tau * 1e3:g} ms",
                       lambda: frozen.boundary_h(loop, cfg.sweep.boundary_h_at_tau)),
        "tau_boundary": (f"tau boundary at h = {cfg.sweep.boundary_tau_at_h * 1e3:g} ms",
                         lambda: frozen.boundary_tau(loop, cfg.sweep.boundary_tau_at_h)),
        "meas_loss": (f"critical meas loss at h = {h * 1e3:g} ms, tau = {tau * 1e3:g} ms",
                      lambda: frozen.critical_loss(loop, h, tau, "meas")),
        "act_loss": (f"critical act loss at h = {h * 1e3:g} ms, tau = {tau * 1e3:g} ms",
                     lambda: frozen.critical_loss(loop, h, tau, "act")),
        "loss_26_states": ("critical meas loss at h = 10 ms, tau = 250 ms",
                           lambda: frozen.critical_loss(loop, 0.01, 0.25, "meas")),
    }
    out: dict = {"repeat": a.repeat, "goal_s": GOAL_S, "cases": {}}
    ok = True
    for key, (label, fn) in cases.items():
        fn()  # warm: SciPy's first calls, page faults
        walls = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            res = fn()
            walls.append(time.perf_counter() - t0)
        med = statistics.median(walls)
        ok &= med < GOAL_S
        out["cases"][key] = {"label": label, "median_s": med, "min_s": min(walls), "max_s": max(walls),
                             "value": res.value, "evaluations": res.evaluations, "under_goal": med < GOAL_S}
    out["all_under_goal"] = ok
    out["loadavg_1min"] = os.getloadavg()[0]
    if a.json:
        print(json.dumps(out))
        return 0 if ok else 1
    print(f"frozen-gain boundaries, seed config, median of {a.repeat} (goal < {GOAL_S:g} s each)")
    for c in out["cases"].values():
        v = "none" if c["value"] is None else f"{c['value']:.9g}"
        print(f"{c['label']:<50}{c['median_s'] * 1e3:>9.1f} ms  ({c['evaluations']} evaluations, value {v}) "
              f"{'ok' if c['under_goal'] else 'OVER'}")
    print(f"load average {out['loadavg_1min']:.2f}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
