"""`dstr sweep`: sweep sample period h and latency tau in process.

Prints a table (and the fitted orders and boundaries), writes ``sweep.csv``,
``sweep.json`` and PNG plots into the output directory (``--out``, default
``[sweep].out``), and with ``--json PATH`` the JSON object to PATH ('-' =
stdout, the human text then goes to stderr). A progress bar is shown only
when stderr is a terminal. With effect axes or seeds it is a Monte Carlo sweep
(:mod:`dstr.cmd_montecarlo`); with ``--law LIST`` (``[sweep].laws``) the same
grid runs once per adaptive law (:mod:`dstr.cmd_sweep_laws`).
"""

from __future__ import annotations

import os

# One OpenBLAS thread: the ZOH helper's matrix exponentials are 2x2..4x4, and with
# OpenBLAS's own threads competing with numba's pool on two cores each expm took
# 0.2-1.5 ms instead of ~13 us (the boundary scans: 7.8 s -> 0.5 s). Takes effect
# because `dstr sweep` has not loaded NumPy yet when this module is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from dstr.output import EXIT_OK, emit_result, prepare_out  # noqa: E402
from dstr.config import ConfigError, load_config, with_sweep_overrides  # noqa: E402
from dstr.sweep_table import CSV_COLUMNS, format_table, write_csv  # noqa: E402
from study.sweep import GridError, check_grid, clean_json, run_sweep  # noqa: E402
from study.system import build_system, n_samples  # noqa: E402

__all__ = ["cmd_sweep", "CSV_COLUMNS", "format_table", "write_csv"]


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
                               boundaries=not args.no_boundaries, laws=getattr(args, "law", None), **mc_flags)
    sw = cfg.sweep
    if sw.laws:
        from dstr.cmd_sweep_laws import cmd_sweep_laws

        return cmd_sweep_laws(args, cfg, t_start)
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

