"""The table and the CSV of an (h, tau) sweep: ``sweep.csv``'s columns and rows, the printed
table's rows, fitted orders and boundaries (used by `dstr sweep` and by `dstr sweep --law`)."""

from __future__ import annotations

import csv
from pathlib import Path

from study.sweep import SweepResult

__all__ = ["CSV_COLUMNS", "format_table", "format_row", "format_extras", "row_values", "write_csv"]

#: Columns of sweep.csv (empty field = not available, e.g. after divergence).
CSV_COLUMNS = ("h", "tau", "diverged", "steps", "tail_rms_e1", "max_dV", "sum_pos_dV", "sup_dep_e", "dep_theta",
               "theta1_final", "theta2_final", "theta_r_final", "V0", "VT")


def _row_values(d: dict) -> list:
    th = d["theta_final"] or [None, None, None]
    vals = [d["h"], d["tau"], int(d["diverged"]), d["steps"], d["tail_rms_e1"], d["max_dV"], d["sum_pos_dV"],
            d["sup_dep_e"], d["dep_theta"], th[0], th[1], th[2], d["V0"], d["VT"]]
    return ["" if v is None else (repr(v) if isinstance(v, float) else v) for v in vals]


def row_values(d: dict) -> list:
    """One row of sweep.csv (the columns of :data:`CSV_COLUMNS`) from a row dict."""
    return _row_values(d)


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
    lines += [format_row(r.as_dict()) for r in res.rows]
    lines += format_extras(res)
    return "\n".join(lines)


def format_row(d: dict, gain_error: bool = False) -> str:
    """One row of the table (``gain_error``: with the row's ``gain_error`` after the tail RMS)."""
    th = ", ".join(_g(v, ".8g" if d["diverged"] else ".8f") for v in d["theta_final"])
    ge = f" {_g(d['gain_error'], '10.6f', 10)}" if gain_error else ""
    return (f"{d['h'] * 1e3:8.4g} {d['tau'] * 1e3:8.4g} {'DIVERGED' if d['diverged'] else 'ok':>8} "
            f"{_g(d['tail_rms_e1'], '12.9f', 12)}{ge} {_g(d['max_dV'], '11.3e', 11)} "
            f"{_g(d['sum_pos_dV'], '11.3e', 11)} {_g(d['sup_dep_e'], '10.3e', 10)} {_g(d['dep_theta'], '10.3e', 10)}"
            f"  [{th}]")


def format_extras(res: SweepResult) -> list[str]:
    """The lines after the rows: fitted orders and boundaries."""
    lines: list[str] = []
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
    return lines
