"""Wall time of a 16 x 16 (h, tau) sweep of 40 s with h >= 1 ms (goal: < 10 s).

    python bench/sweep.py [--json] [--repeat R]

Two figures, both on configs/sweep.toml's grid (h = 1 ... 300 ms, tau = 0 ... 400 ms):

* ``in_process``: :func:`study.sweep.run_sweep` -- continuous reference, the 256
  runs with departures, fitted orders and the three boundary bisections --
  plus the four PNG plots, best of R in one warm process;
* ``cli``: ``dstr sweep --config configs/sweep.toml`` end to end in a fresh
  process (interpreter start, imports, numba cache load, CSV, JSON, plots).
"""

from __future__ import annotations

import os
import sys

# `python bench/NAME.py` puts bench/ first on sys.path, where bench/logging.py
# would shadow the standard library's logging (numba imports it).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
# One OpenBLAS thread, as `dstr sweep` sets it (see dstr/cmd_sweep.py): tiny matrices only.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from dstr.config import load_config
from study.sweep import run_sweep
from study.plots import write_plots
from study.system import build_system, n_samples

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "sweep.toml"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    cfg = load_config(CONFIG)
    sw = cfg.sweep
    s = build_system(cfg)
    tmp = Path(tempfile.mkdtemp(prefix="dstr-bench-sweep-"))
    try:
        walls, parts = [], None
        for i in range(a.repeat + 1):  # the first run loads the numba cache; not counted
            t0 = time.perf_counter()
            res = run_sweep(s, sw.h, sw.tau, sw.duration, tol=sw.boundary_tol, tau_at_h=sw.boundary_tau_at_h,
                            h_at_tau=sw.boundary_h_at_tau)
            t1 = time.perf_counter()
            write_plots(res, tmp / "plots")
            t2 = time.perf_counter()
            if i > 0:
                walls.append(t2 - t0)
                if parts is None or t2 - t0 <= min(walls):
                    parts = dict(res.timings, plots=t2 - t1)
        dstr_exe = Path(sys.executable).with_name("dstr")
        cmd = [str(dstr_exe) if dstr_exe.exists() else "dstr", "sweep", "--config", str(CONFIG),
               "--out", str(tmp / "cli")]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
        cli = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    samples = sum(n_samples(sw.duration, h) + 1 for h in sw.h) * len(sw.tau)
    out = {
        "grid": [len(sw.h), len(sw.tau)],
        "h_min": min(sw.h), "h_max": max(sw.h), "tau_max": max(sw.tau), "duration": sw.duration,
        "grid_samples": samples,
        "in_process_wall_s": min(walls),
        "in_process_parts_s": parts,
        "cli_wall_s": cli,
        "loadavg_1min": os.getloadavg()[0],
        "goal_s": 10.0,
    }
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"16 x 16 sweep, T = {sw.duration:g} s, h = {min(sw.h) * 1e3:g}..{max(sw.h) * 1e3:g} ms, "
          f"tau = 0..{max(sw.tau) * 1e3:g} ms ({samples} closed-loop samples in the grid)")
    print(f"{'in process, warm (reference, grid, boundaries, plots)':<58}{out['in_process_wall_s']:>8.2f} s")
    for k, v in parts.items():
        print(f"  {k:<56}{v:>8.2f} s")
    print(f"{'dstr sweep --config configs/sweep.toml, fresh process':<58}{cli:>8.2f} s")
    print(f"load average {out['loadavg_1min']:.2f}; goal < {out['goal_s']:g} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
