"""`dstr sweep`: sweep sample period h and latency tau in process.

Prints a table (and the fitted orders and boundaries), writes ``sweep.csv``,
``sweep.json`` and PNG plots into the output directory (``--out``, default
``[sweep].out``), and with ``--json PATH`` the JSON object to PATH ('-' =
stdout, the human text then goes to stderr). A progress bar is shown only
when stderr is a terminal.
"""

from __future__ import annotations

import os

# One OpenBLAS thread: the ZOH helper's matrix exponentials are 2x2..4x4, and with
# OpenBLAS's own threads competing with numba's pool on two cores each expm took
# 0.2-1.5 ms instead of ~13 us (the boundary scans: 7.8 s -> 0.5 s). Takes effect
# because `dstr sweep` has not loaded NumPy yet when this module is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from dstr.output import EXIT_OK, emit_result, prepare_out  # noqa: E402
from dstr.config import ConfigError, load_config, with_sweep_overrides  # noqa: E402
from study.sweep import GridError, SweepResult, check_grid, clean_json, run_sweep  # noqa: E402
from study.system import build_system, n_samples  # noqa: E402

__all__ = ["cmd_sweep", "CSV_COLUMNS", "format_table", "write_csv"]

#: Columns of sweep.csv (empty field = not available, e.g. after divergence).
CSV_COLUMNS = ("h", "tau", "diverged", "steps", "tail_rms_e1", "max_dV", "sum_pos_dV", "sup_dep_e", "dep_theta",
               "theta1_final", "theta2_final", "theta_r_final", "V0", "VT")


def _row_values(d: dict) -> list:
    th = d["theta_final"] or [None, None, None]
    vals = [d["h"], d["tau"], int(d["diverged"]), d["steps"], d["tail_rms_e1"], d["max_dV"], d["sum_pos_dV"],
            d["sup_dep_e"], d["dep_theta"], th[0], th[1], th[2], d["V0"], d["VT"]]
    return ["" if v is None else (repr(v) if isinstance(v, float) else v) for v in vals]


def write_csv(path: str | Path, res: SweepResult) -> None:
    """One line per run, full float precision."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in res.rows:
            w.writerow(_row_values(r.as_dict()))


def _g(v, fmt: str, width: int = 0) -> str:
    return format("-", f">{width}") if v is None else format(v, fmt)


def format_table(res: SweepResult) -> str:
    """The human-readable table, orders and boundaries."""
    lines = [f"sweep: {len(res.hs)} h x {len(res.taus)} tau, T = {res.duration:g} s; "
             f"departure vs the continuous loop ({res.reference['method']})",
             f"{'h [ms]':>8} {'tau [ms]':>8} {'status':>8} {'tail_rms_e1':>12} {'max_dV':>11} {'sum_pos_dV':>11} "
             f"{'sup|de|':>10} {'|dtheta|':>10}  theta_final"]
    for r in res.rows:
        d = r.as_dict()
        th = ", ".join(_g(v, ".8g" if d["diverged"] else ".8f") for v in d["theta_final"])
        lines.append(
            f"{r.h * 1e3:8.4g} {r.tau * 1e3:8.4g} {'DIVERGED' if d['diverged'] else 'ok':>8} "
            f"{_g(d['tail_rms_e1'], '12.9f', 12)} {_g(d['max_dV'], '11.3e', 11)} {_g(d['sum_pos_dV'], '11.3e', 11)} "
            f"{_g(d['sup_dep_e'], '10.3e', 10)} {_g(d['dep_theta'], '10.3e', 10)}  [{th}]"
        )
    o = res.orders
    if o:
        lines.append(f"fitted orders at tau = 0 (log-log least squares, h <= {o['h_max'] * 1e3:g} ms):")
        for key in ("sup_dep_e", "dep_theta", "max_dV"):
            f = o.get(key)
            if f:
                lines.append(f"  {key:<10} ~ {f['coefficient']:.4g} h^{f['order']:.3f}  "
                             f"({f['n']} points, h = {f['h_min'] * 1e3:g}..{f['h_max'] * 1e3:g} ms)")
            else:
                lines.append(f"  {key:<10} not enough points to fit")
    for b in res.boundaries.values():
        d = b.as_dict()
        var, fixed = d["variable"], ("tau" if d["variable"] == "h" else "h")
        what = "max dV <= 0" if d["name"] == "h_dV_at_tau" else "bounded"
        if d["found"]:
            lines.append(f"boundary: largest {var} {what} at {fixed} = {d['fixed'] * 1e3:g} ms: "
                         f"{d['bounded'] * 1e3:.4f} ms (fails at {d['fails'] * 1e3:.4f} ms, tol {d['tol'] * 1e3:g} ms, "
                         f"{d['evaluations']} runs{'' if d['monotone_scan'] else ', not monotone above it'})")
        elif d["fails"] is None:
            lines.append(f"boundary: {var} {what} at {fixed} = {d['fixed'] * 1e3:g} ms up to the scan's end "
                         f"{d['scan'][1] * 1e3:g} ms (none found)")
        else:
            lines.append(f"boundary: {var} fails already at the scan's start {d['scan'][0] * 1e3:g} ms "
                         f"({fixed} = {d['fixed'] * 1e3:g} ms)")
    return "\n".join(lines)


def cmd_sweep(args: argparse.Namespace) -> int:
    try:
        return _cmd_sweep(args)
    except GridError as exc:
        raise ConfigError(str(exc)) from None


def _cmd_sweep(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    cfg = load_config(args.config)
    # the flags against the limits of [sweep] (samples, grid size) before anything runs
    mc_flags = {k: getattr(args, k, None) for k in ("jitter", "meas_loss", "act_loss", "noise", "seeds", "dask")}
    cfg = with_sweep_overrides(cfg, h=args.h, tau=args.tau, duration=args.duration,
                               boundaries=not args.no_boundaries, **mc_flags)
    sw = cfg.sweep
    if sw.jitter or sw.meas_loss or sw.act_loss or sw.noise or sw.seeds > 1:
        from dstr.cmd_montecarlo import cmd_monte_carlo

        return cmd_monte_carlo(args, cfg, t_start)
    duration = sw.duration if args.duration is None else args.duration
    hs, taus = check_grid(sw.h if args.h is None else args.h, sw.tau if args.tau is None else args.tau, duration)
    out = prepare_out(args, sw)
    sys_ = build_system(cfg)

    total = sum(n_samples(duration, h) + 1 for h in hs) * len(taus)
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=total, unit="sample", unit_scale=True, desc="sweep", file=sys.stderr, leave=False)
    try:
        res = run_sweep(sys_, hs, taus, duration, tol=sw.boundary_tol, tau_at_h=sw.boundary_tau_at_h,
                        h_at_tau=sw.boundary_h_at_tau, boundaries=not args.no_boundaries,
                        progress=None if bar is None else bar.update)
    finally:
        if bar is not None:
            bar.close()
    write_csv(out / "sweep.csv", res)
    plots = []
    if not args.no_plots:
        from study.plots import write_plots

        plots = write_plots(res, out, config_name=args.config or "default")
    obj = res.to_json()
    obj.update({"config": args.config, "out": str(out), "csv": str(out / "sweep.csv"),
                "json": str(out / "sweep.json"), "plots": plots,
                "wall_s": time.perf_counter() - t_start})
    obj = clean_json(obj)
    emit_result(args, obj, out / "sweep.csv", out / "sweep.json", format_table(res), len(plots))
    return EXIT_OK

