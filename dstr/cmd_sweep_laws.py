"""`dstr sweep --law LIST` (or ``[sweep] laws = [...]``): adaptive laws side by side.

The same grid (h x tau, and the Monte Carlo effect axes and seeds if given) runs once per law,
each law on its own :class:`study.system.System` (``build_system(cfg, law=NAME)``, the law's
parameters from its ``[adaptation.<law>]`` table). Per law and grid point it reports the
diverged fraction (over the seeds; 0 or 1 without seeds), the tail RMS of e1 and the gain error
|theta_N - theta*|_inf, with everything else the sweep's rows hold; the boundaries (unless
``--no-boundaries``) are found per law too. Writes into the output directory ``sweep.csv`` (or
``montecarlo.csv``) with a ``law`` column first, the JSON object (every row has ``"law"``) and
the plots of :mod:`study.law_plots`. The printed table has one block per law, then the laws side
by side.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from contextlib import contextmanager
from typing import Callable, Sequence

from dstr.sweep_table import CSV_COLUMNS, format_extras, format_row, row_values
from dstr.config import ConfigError
from dstr.output import EXIT_OK, emit_result, prepare_out
from study.law_sweep import (AXES, LawPoint, law_label, law_points_of_mc, law_points_of_sweep, mc_law_rows,
                             sweep_law_rows)
from study.sweep import check_grid, clean_json, run_sweep
from study.system import build_system, n_samples

__all__ = ["cmd_sweep_laws", "LAW_CSV_COLUMNS", "law_mc_csv_columns", "format_law_table", "format_law_mc_table",
           "format_side_by_side"]

#: Columns of sweep.csv in a sweep over laws: the law, the sweep's columns, the gain error.
LAW_CSV_COLUMNS = ("law", *CSV_COLUMNS, "gain_error")


def law_mc_csv_columns() -> tuple:
    """Columns of montecarlo.csv in a sweep over laws: the law, then the Monte Carlo columns (a
    function: an (h, tau) sweep does not import the Monte Carlo modules, which load scipy.stats)."""
    from dstr.cmd_montecarlo import MC_CSV_COLUMNS

    return ("law", *MC_CSV_COLUMNS)


def _is_monte_carlo(sw) -> bool:
    return bool(sw.jitter or sw.meas_loss or sw.act_loss or sw.noise or sw.seeds > 1)


@contextmanager
def _progress(total: int, desc: str):
    """A tqdm bar's ``update`` on a terminal, else None."""
    if not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(total=total, unit="sample", unit_scale=True, desc=desc, file=sys.stderr, leave=False)
    try:
        yield bar.update
    finally:
        bar.close()


# --------------------------------------------------------------------------- tables


def format_side_by_side(points: Sequence[LawPoint], laws: Sequence[str], monte_carlo: bool) -> str:
    """Every grid point on one line, one column per law: the tail RMS of e1 and the gain error
    (and, with seeds, the diverged fraction); DIVERGED where every run diverged."""
    by = {(p.law, tuple(p.point[a] for a in AXES)): p for p in points}
    keys = list(dict.fromkeys(tuple(p.point[a] for a in AXES) for p in points))
    w = max(12, *(len(law) + 1 for law in laws))
    show = [a for a in AXES if a in ("h", "tau") or any(k[AXES.index(a)] is not None for k in keys)]
    heads = {"h": "h[ms]", "tau": "tau[ms]", "jitter": "jit[ms]", "meas_loss": "meas", "act_loss": "act",
             "noise": "noise"}
    scale = {"h": 1e3, "tau": 1e3, "jitter": 1e3}

    def key_cells(k) -> str:
        vals = [k[AXES.index(a)] for a in show]
        return " ".join(f"{'cfg' if v is None else format(v * scale.get(a, 1.0), '.4g'):>7}" for a, v in zip(show, vals))

    def cell_value(p: LawPoint, which: str) -> str:
        if which == "diverged":
            return f"{p.diverged_fraction:.1%}"
        v = getattr(p, which)[0]
        if v is None:
            return "DIVERGED" if p.diverged == p.seeds else "-"
        return format(v, ".6g")

    sections = [("tail RMS of e1" + (" (mean over the bounded seeds)" if monte_carlo else ""), "tail_rms_e1"),
                ("gain error |theta_N - theta*|_inf" + (" (mean over the bounded seeds)" if monte_carlo else ""),
                 "gain_error")]
    if monte_carlo:
        sections.insert(0, ("diverged fraction of the seeds", "diverged"))
    head = " ".join(f"{heads[a]:>7}" for a in show) + "".join(f" {law:>{w}}" for law in laws)
    lines = ["laws side by side:"]
    for title, which in sections:
        lines += [f"  {title}:", "  " + head]
        for k in keys:
            cells = "".join(f" {cell_value(by[law, k], which) if (law, k) in by else '-':>{w}}" for law in laws)
            lines.append("  " + key_cells(k) + cells)
    return "\n".join(lines)


def format_law_table(results: dict, rows: dict, labels: dict, laws: Sequence[str], points: Sequence[LawPoint]) -> str:
    """One block per law (its rows with the gain error, its orders and boundaries), then (with
    more than one law) the laws side by side."""
    lines = []
    for law in laws:
        res = results[law]
        lines += [f"law {labels[law]}: {len(res.hs)} h x {len(res.taus)} tau, T = {res.duration:g} s; "
                  f"departure vs the law's continuous loop ({res.reference['method']})",
                  f"{'h [ms]':>8} {'tau [ms]':>8} {'status':>8} {'tail_rms_e1':>12} {'gain_error':>10} "
                  f"{'max_dV':>11} {'sum_pos_dV':>11} {'sup|de|':>10} {'|dtheta|':>10}  theta_final"]
        lines += [format_row(d, gain_error=True) for d in rows[law]]
        lines += format_extras(res)
        lines.append("")
    if len(laws) > 1:
        lines.append(format_side_by_side(points, laws, monte_carlo=False))
    return "\n".join(lines).rstrip("\n")


def format_law_mc_table(rows: dict, boundaries: dict, labels: dict, laws: Sequence[str], points: Sequence[LawPoint],
                        seeds: int, duration: float) -> str:
    """One Monte Carlo block per law, then (with more than one law) the laws side by side."""
    from dstr.cmd_montecarlo import format_mc_table

    lines = []
    for law in laws:
        lines += [f"law {labels[law]}:", format_mc_table(rows[law], boundaries[law], seeds, duration), ""]
    if len(laws) > 1:
        lines.append(format_side_by_side(points, laws, monte_carlo=True))
    return "\n".join(lines).rstrip("\n")


# --------------------------------------------------------------------------- the command


def cmd_sweep_laws(args: argparse.Namespace, cfg, t_start: float) -> int:
    """Run the sweep once per law of ``cfg.sweep.laws`` (``cfg`` has the flags applied and validated)."""
    sw = cfg.sweep
    laws = tuple(dict.fromkeys(sw.laws))  # in the order given, each once
    systems = {law: build_system(cfg, law=law) for law in laws}
    params = {law: systems[law].design.law.params for law in laws}
    labels = {law: law_label(law, params[law]) for law in laws}
    theta_star = systems[laws[0]].theta_star
    if _is_monte_carlo(sw):
        return _monte_carlo(args, cfg, t_start, laws, systems, params, labels, theta_star)
    duration = sw.duration
    hs, taus = check_grid(sw.h, sw.tau, duration)
    out = prepare_out(args, sw)
    total = sum(n_samples(duration, h) + 1 for h in hs) * len(taus) * len(laws)
    results = {}
    with _progress(total, "sweep") as update:
        for law in laws:
            results[law] = run_sweep(systems[law], hs, taus, duration, tol=sw.boundary_tol,
                                     tau_at_h=sw.boundary_tau_at_h, h_at_tau=sw.boundary_h_at_tau,
                                     boundaries=not args.no_boundaries, progress=update)
    rows = {law: sweep_law_rows(law, results[law], theta_star) for law in laws}
    csv_path = out / "sweep.csv"
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(LAW_CSV_COLUMNS)
        for law in laws:
            for d in rows[law]:
                ge = d["gain_error"]
                w.writerow([law, *row_values(d), "" if ge is None else repr(ge)])
    points = [p for law in laws for p in law_points_of_sweep(rows[law])]
    plots = _plots(args, points, laws, labels, out, duration)
    by_law = {}
    for law in laws:
        j = results[law].to_json()
        by_law[law] = {"params": params[law], "boundaries": j["boundaries"], "orders": j["orders"],
                       "reference": j["reference"], "timings_s": j["timings_s"]}
    obj = clean_json({"laws": list(laws), "law_params": params, "theta_star": list(theta_star),
                      "runs": [d for law in laws for d in rows[law]], "by_law": by_law, "h": list(hs),
                      "tau": list(taus), "duration": float(duration), "config": args.config, "out": str(out),
                      "csv": str(csv_path), "json": str(out / "sweep.json"), "plots": plots,
                      "wall_s": time.perf_counter() - t_start})
    emit_result(args, obj, csv_path, out / "sweep.json", format_law_table(results, rows, labels, laws, points),
                len(plots))
    return EXIT_OK


def _plots(args, points, laws, labels, out, duration) -> list[str]:
    if args.no_plots:
        return []
    from study.law_plots import write_law_plots

    return write_law_plots(points, laws, labels, out, args.config or "default", duration)


def _runner_for(sys_, sw, duration: float) -> tuple[Callable | None, object]:
    if not sw.dask:
        return None, None
    from study.distributed import dask_runner

    try:
        return dask_runner(sys_, sw.dask, duration)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _monte_carlo(args, cfg, t_start, laws, systems, params, labels, theta_star) -> int:
    from dstr.cmd_montecarlo import effect_axes, mc_boundaries, mc_row_values
    from study.montecarlo import DIVERGED_LIMIT, grid_points, run_points

    sw = cfg.sweep
    duration = sw.duration
    hs, taus = check_grid(sw.h, sw.tau, duration)
    out = prepare_out(args, sw)
    axes = effect_axes(sw)
    grid = grid_points(hs, taus, *axes)
    total = sum(n_samples(duration, p.h) + 1 for p in grid) * sw.seeds * len(laws)
    stats, boundaries = {}, {}
    with _progress(total, "monte carlo") as update:
        for law in laws:
            runner, client = _runner_for(systems[law], sw, duration)
            try:
                stats[law] = run_points(systems[law], grid, sw.seeds, duration, progress=update, runner=runner)
                bnd = [] if args.no_boundaries else mc_boundaries(systems[law], sw, axes, duration)
            finally:
                if client is not None:
                    client.close()
            boundaries[law] = [clean_json({"law": law, **b}) for b in bnd]
    rows = {law: mc_law_rows(law, stats[law]) for law in laws}
    csv_path = out / "montecarlo.csv"
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(law_mc_csv_columns())
        for law in laws:
            for d in rows[law]:
                w.writerow([law, *mc_row_values(d)])
    points = [p for law in laws for p in law_points_of_mc(law, stats[law])]
    plots = _plots(args, points, laws, labels, out, duration)
    obj = clean_json({"monte_carlo": True, "laws": list(laws), "law_params": params, "theta_star": list(theta_star),
                      "seeds": sw.seeds, "seed0": systems[laws[0]].effects.seed, "duration": duration,
                      "diverged_limit": DIVERGED_LIMIT, "points": [d for law in laws for d in rows[law]],
                      "boundaries": [b for law in laws for b in boundaries[law]], "config": args.config,
                      "out": str(out), "csv": str(csv_path), "json": str(out / "montecarlo.json"), "plots": plots,
                      "dask": sw.dask or None, "wall_s": time.perf_counter() - t_start})
    emit_result(args, obj, csv_path, out / "montecarlo.json",
                format_law_mc_table(rows, boundaries, labels, laws, points, sw.seeds, duration), len(plots))
    return EXIT_OK
