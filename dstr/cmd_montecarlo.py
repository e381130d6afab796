"""`dstr sweep` with effect axes or seeds: a Monte Carlo sweep in process (or on a Dask cluster).

The grid is h x tau x jitter x meas loss x act loss x noise (an axis not given keeps the
config's setting), with ``sweep.seeds`` replications per point. Writes ``montecarlo.csv``
(one row per point), ``montecarlo.json`` and the plots of :mod:`study.mc_plots` into the
output directory, and prints a table, then the tau boundaries under randomness (diverged
fraction crossing 5 %) at ``sweep.boundary_tau_at_h`` for each combination of effect levels.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from itertools import product

from dstr.config import ConfigError
from dstr.output import EXIT_OK, emit_result, prepare_out
from study.montecarlo import (DIVERGED_LIMIT, EffectPoint, boundary_h_random, boundary_tau_random, grid_points,
                              run_points)
from study.sweep import check_grid, clean_json
from study.system import build_system, n_samples

__all__ = ["cmd_monte_carlo", "MC_CSV_COLUMNS", "MAX_BOUNDARY_COMBOS", "format_mc_table", "effect_axes",
           "mc_boundaries", "mc_row_values"]

#: Columns of montecarlo.csv (empty field: not available).
MC_CSV_COLUMNS = ("h", "tau", "jitter", "meas_loss", "act_loss", "noise", "seeds", "diverged", "diverged_fraction",
                  "diverged_lo95", "diverged_hi95", "tail_rms_e1_mean", "tail_rms_e1_lo95", "tail_rms_e1_hi95",
                  "max_dV_mean", "max_dV_lo95", "max_dV_hi95", "gain_error_mean", "gain_error_lo95",
                  "gain_error_hi95", "meas_lost_mean", "act_lost_mean", "stale_mean")

#: Most effect-level combinations that get boundaries (each is two scans and two bisections).
MAX_BOUNDARY_COMBOS = 16
#: The h scan of the h boundary starts here [s] (the sweep's boundary scans start at 1 ms too).
H_SCAN_MIN = 1.0e-3


def _row(d: dict) -> list:
    vals = [d["h"], d["tau"], d["jitter"], d["meas_loss"], d["act_loss"], d["noise"], d["seeds"], d["diverged"],
            d["diverged_fraction"], *d["diverged_fraction_ci95"]]
    for k in ("tail_rms_e1", "max_dV", "gain_error"):
        vals += [d[k]["mean"], *d[k]["ci95"]]
    c = d["counters_mean"]
    vals += [c["meas_lost"], c["act_lost"], c["stale"]]
    return ["" if v is None else (repr(v) if isinstance(v, float) else v) for v in vals]


def _g(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_mc_table(points: list[dict], boundaries: list[dict], seeds: int, duration: float) -> str:
    """The human table: one line per point, then the boundaries."""
    lines = [f"Monte Carlo sweep: {len(points)} points x {seeds} seeds, T = {duration:g} s "
             "(mean and 95 % interval over the bounded seeds)",
             f"{'h[ms]':>6} {'tau[ms]':>7} {'jit[ms]':>7} {'meas':>5} {'act':>5} {'noise':>7} {'diverged':>9} "
             f"{'tail_rms_e1':>24} {'gain error':>24}"]
    for d in points:
        def opt(v, scale=1.0, fmt=".3g"):
            return "cfg" if v is None else format(v * scale, fmt)

        t, ge = d["tail_rms_e1"], d["gain_error"]
        lines.append(
            f"{d['h'] * 1e3:6.3g} {d['tau'] * 1e3:7.3g} {opt(d['jitter'], 1e3):>7} {opt(d['meas_loss']):>5} "
            f"{opt(d['act_loss']):>5} {opt(d['noise']):>7} {d['diverged_fraction']:9.1%} "
            f"{_g(t['mean'], '.4g'):>9} [{_g(t['ci95'][0], '.3g')}, {_g(t['ci95'][1], '.3g')}] "
            f"{_g(ge['mean'], '.4g'):>9} [{_g(ge['ci95'][0], '.3g')}, {_g(ge['ci95'][1], '.3g')}]")
    for b in boundaries:
        levels = ", ".join(f"{k} {v:g}" for k, v in b.items() if k in ("jitter", "meas_loss", "act_loss", "noise")
                           and v is not None) or "the config's effects"
        var = b["variable"]
        fixed = "h" if var == "tau" else "tau"
        at = f"{var} boundary at {fixed} = {b[fixed] * 1e3:g} ms ({levels})"
        if b[var] is None:
            lines.append(f"{at}: over {DIVERGED_LIMIT:.0%} diverged already at the scan's start, "
                         f"{var} = {b['first_over'] * 1e3:g} ms")
        elif b["first_over"] is None:
            lines.append(f"{at}: at most {DIVERGED_LIMIT:.0%} diverged up to the scan's end, {var} = {b[var] * 1e3:g} ms")
        else:
            lines.append(f"{at}: largest {var} with at most {DIVERGED_LIMIT:.0%} of {b['seeds']} seeds diverged "
                         f"{b[var] * 1e3:.4f} ms ({b['diverged_fraction_over']:.0%} at {b['first_over'] * 1e3:.4f} ms; "
                         f"{b['probes']} probes)")
    return "\n".join(lines)


def effect_axes(sw) -> list[tuple]:
    """The effect axes of ``[sweep]`` (jitter, meas loss, act loss, noise): sorted values, or
    ``(None,)`` (the config's setting) for an axis not swept."""
    return [tuple(sorted(set(v))) or (None,) for v in (sw.jitter, sw.meas_loss, sw.act_loss, sw.noise)]


def mc_boundaries(sys_, sw, axes: list[tuple], duration: float) -> list[dict]:
    """The tau and h boundaries under randomness for each combination of effect levels (at most
    :data:`MAX_BOUNDARY_COMBOS`), as dicts."""
    boundaries = []
    combos = list(product(*axes))[:MAX_BOUNDARY_COMBOS]
    tau_max = min(2.0, duration / 8.0)
    h_max = min(1.0, duration / 8.0)
    for j, ml, al, n in combos:
        p = EffectPoint(sw.boundary_tau_at_h, 0.0, j, ml, al, n)
        boundaries.append(boundary_tau_random(sys_, p, sw.seeds, duration, tau_max, sw.boundary_tol).as_dict())
        p = EffectPoint(H_SCAN_MIN, sw.boundary_h_at_tau, j, ml, al, n)
        boundaries.append(boundary_h_random(sys_, p, sw.seeds, duration, H_SCAN_MIN, h_max,
                                            sw.boundary_tol).as_dict())
    return boundaries


def mc_row_values(d: dict) -> list:
    """One row of montecarlo.csv (the columns of :data:`MC_CSV_COLUMNS`)."""
    return _row(d)


def cmd_monte_carlo(args: argparse.Namespace, cfg, t_start: float) -> int:
    """Run a Monte Carlo sweep (``cfg`` has the flags applied and validated)."""
    sw = cfg.sweep
    duration = sw.duration
    hs, taus = check_grid(sw.h, sw.tau, duration)
    out = prepare_out(args, sw)
    sys_ = build_system(cfg)
    axes = effect_axes(sw)
    points = grid_points(hs, taus, *axes)
    runner = None
    client = None
    if sw.dask:
        from study.distributed import dask_runner

        try:
            runner, client = dask_runner(sys_, sw.dask, duration)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        total = sum(n_samples(duration, p.h) + 1 for p in points) * sw.seeds
        bar = tqdm(total=total, unit="sample", unit_scale=True, desc="monte carlo", file=sys.stderr, leave=False)
    try:
        stats = run_points(sys_, points, sw.seeds, duration, progress=None if bar is None else bar.update,
                           runner=runner)
        boundaries = [] if args.no_boundaries else mc_boundaries(sys_, sw, axes, duration)
    finally:
        if bar is not None:
            bar.close()
        if client is not None:
            client.close()
    rows = [s.as_dict() for s in stats]
    with open(out / "montecarlo.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(MC_CSV_COLUMNS)
        for d in rows:
            w.writerow(_row(d))
    plots = []
    if not args.no_plots:
        from study.mc_plots import write_mc_plots

        plots = write_mc_plots(stats, out, args.config or "default", duration)
    obj = clean_json({"monte_carlo": True, "seeds": sw.seeds, "seed0": sys_.effects.seed, "duration": duration,
                      "diverged_limit": DIVERGED_LIMIT, "points": rows, "boundaries": boundaries,
                      "config": args.config, "out": str(out), "csv": str(out / "montecarlo.csv"),
                      "json": str(out / "montecarlo.json"), "plots": plots, "dask": sw.dask or None,
                      "wall_s": time.perf_counter() - t_start})
    emit_result(args, obj, out / "montecarlo.csv", out / "montecarlo.json",
                format_mc_table(rows, boundaries, sw.seeds, duration), len(plots))
    return EXIT_OK
