"""PNG plots of a sweep over adaptive laws (`dstr sweep --law LIST`): one figure per swept axis.

Each figure has three panels against the axis (h, tau, or a Monte Carlo effect axis): the tail
RMS of e1, the gain error |theta_N - theta*|_inf (both over the bounded runs or seeds) and the
diverged fraction. There is one line per law. Laws are categorical, so each law has its own
colour (the tab10 colour of its place in :data:`controller.laws.LAWS`, the same in every plot)
and its own marker, and a legend names the laws and their parameters. The markers are hollow and
get smaller down the list, so that laws that give the same numbers stay visible on top of each
other. A point where every run diverged has no tail RMS or gain error and is not drawn in those
panels (the title says so); the bottom panel shows it. The other swept axes are held at their first value, which the
title names. Drawn like :mod:`study.plots`: Figure objects on the Agg canvas, units on the axes,
titles that end with the config name and the horizon.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter

from controller.laws import LAWS
from study.law_sweep import AXES, LawPoint
from study.plots import fmt_sig

__all__ = ["AXIS_INFO", "plot_axes", "figure_laws", "write_law_plots", "law_style"]

#: Axis -> (name, unit scale, unit), as study.mc_plots labels them.
AXIS_INFO = {"h": ("sample period h", 1e3, "ms"), "tau": ("latency tau", 1e3, "ms"),
             "jitter": ("jitter bound", 1e3, "ms"), "meas_loss": ("measurement loss rate", 1.0, "-"),
             "act_loss": ("actuation loss rate", 1.0, "-"), "noise": ("sensor noise sigma", 1.0, "state units")}

_MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def law_style(law: str, position: int) -> dict:
    """Line and marker style of ``law``, the ``position``-th law compared (0 = first)."""
    i = LAWS.index(law)
    return dict(color=colormaps["tab10"](i), marker=_MARKERS[i % len(_MARKERS)], mfc="none",
                ms=max(4.0, 10.0 - 1.2 * position), mew=1.3, lw=1.2)


def _values(points: Sequence[LawPoint], axis: str) -> list:
    """The distinct values of ``axis`` (None, the config's setting, first)."""
    vals = {p.point[axis] for p in points}
    return sorted(vals, key=lambda v: (v is not None, v if v is not None else 0.0))


def plot_axes(points: Sequence[LawPoint]) -> list[str]:
    """The axes that get a figure: those with more than one value; ``["h"]`` if none has."""
    axes = [a for a in AXES if len(_values(points, a)) > 1]
    return axes or ["h"]


def _suffix(config_name: str, duration: float, seeds: int) -> str:
    s = f" (config: {config_name}, T = {fmt_sig(duration)} s"
    return s + (f", {seeds} seeds)" if seeds > 1 else ")")


def _fmt_axis_value(axis: str, v) -> str:
    if v is None:
        return "the config's"
    _name, scale, unit = AXIS_INFO[axis]
    return fmt_sig(v * scale) + ("" if unit == "-" else f" {unit}")


def figure_laws(points: Sequence[LawPoint], axis: str, laws: Sequence[str], labels: dict, config_name: str,
                duration: float) -> Figure:
    """Tail RMS of e1, gain error and diverged fraction against ``axis``, one line per law.

    ``points``: every law at every grid point; ``labels``: law -> legend text. The other
    swept axes are held at their first value.
    """
    swept = [a for a in AXES if a != axis and len(_values(points, a)) > 1]
    fixed = {a: _values(points, a)[0] for a in swept}
    sel = [p for p in points if all(p.point[a] == v for a, v in fixed.items())]
    seeds = max(p.seeds for p in sel)
    name, scale, unit = AXIS_INFO[axis]
    xs_all = [0.0 if v is None else v * scale for v in _values(sel, axis)]
    fig = Figure(figsize=(9.4, 8.2), layout="constrained")
    ax_t, ax_g, ax_d = fig.subplots(3, 1, sharex=True)
    any_div = False
    handles = []
    for pos, law in enumerate(laws):
        st = law_style(law, pos)
        pts = sorted((p for p in sel if p.law == law), key=lambda p: p.point[axis] or 0.0)
        if not pts:
            continue
        xs = np.array([(p.point[axis] or 0.0) * scale for p in pts])
        for ax, key in ((ax_t, "tail_rms_e1"), (ax_g, "gain_error")):
            m = np.array([np.nan if getattr(p, key)[0] is None else getattr(p, key)[0] for p in pts])
            lo = np.array([np.nan if getattr(p, key)[1] is None else getattr(p, key)[1] for p in pts])
            hi = np.array([np.nan if getattr(p, key)[2] is None else getattr(p, key)[2] for p in pts])
            if np.isfinite(lo).any():
                yerr = [np.clip(np.nan_to_num(m - lo), 0.0, None), np.clip(np.nan_to_num(hi - m), 0.0, None)]
                ax.errorbar(xs, m, yerr=yerr, capsize=2, **st)
            else:
                ax.plot(xs, m, **st)
            any_div |= bool((~np.isfinite(m) & np.array([p.diverged > 0 for p in pts])).any())
        f = np.array([p.diverged_fraction for p in pts])
        if seeds > 1:
            ci = np.array([p.diverged_ci if p.diverged_ci is not None else (fv, fv) for p, fv in zip(pts, f)])
            yerr = [np.clip(f - ci[:, 0], 0.0, None), np.clip(ci[:, 1] - f, 0.0, None)]
            ax_d.errorbar(xs, f, yerr=yerr, capsize=2, **st)
        else:
            ax_d.plot(xs, f, **st)
        handles.append(Line2D([], [], label=labels.get(law, law), **st))
    for ax in (ax_t, ax_g):
        lo, hi = ax.get_ylim()
        if lo > 0.0 and hi / lo > 10.0:  # a log axis only where the values span decades
            ax.set_yscale("log")
            fmt = FuncFormatter(lambda v, _pos: fmt_sig(v, 2))  # 0.2, 4, 10: not 2 x 10^-1
            ax.yaxis.set_major_formatter(fmt)
            ax.yaxis.set_minor_formatter(fmt)
            ax.tick_params(axis="y", which="minor", labelsize=7)
        ax.grid(True, which="both", alpha=0.4)
    ax_t.set_ylabel("tail RMS of e1\n[state units]")
    ax_g.set_ylabel(r"gain error $\|\theta_N - \theta^*\|_\infty$" + "\n[-]")
    if seeds > 1:
        from study.montecarlo import DIVERGED_LIMIT

        ax_d.axhline(DIVERGED_LIMIT, color="tab:red", ls=":", lw=1)
        handles.append(Line2D([], [], color="tab:red", ls=":", lw=1, label=f"{DIVERGED_LIMIT:.0%}: the boundary's "
                                                                             "limit"))
        ax_d.set_ylabel("diverged fraction\nof the seeds [-]")
    else:
        ax_d.set_ylabel("diverged\n[0 = bounded, 1 = diverged]")
        ax_d.set_yticks([0.0, 1.0])
    ax_d.set_ylim(-0.08, 1.08)
    ax_d.grid(True, alpha=0.4)
    if axis == "h" and xs_all and xs_all[0] > 0.0 and xs_all[-1] / xs_all[0] >= 10.0:
        ax_d.set_xscale("log")
    if len(xs_all) <= 12:
        ax_d.set_xticks(xs_all, [fmt_sig(v) for v in xs_all])
        ax_d.minorticks_off()
        for ax in (ax_t, ax_g):
            ax.tick_params(axis="x", which="minor", bottom=False)
    ax_d.set_xlabel(f"{name} [{unit}]")
    fig.legend(handles=handles, loc="outside lower center", fontsize=8, ncol=min(4, len(handles)),
               title="adaptive law (its [adaptation.<law>] parameters)", title_fontsize=8)
    held = "; ".join(f"{AXIS_INFO[a][0]} = {_fmt_axis_value(a, v)}" for a, v in fixed.items())
    more = f"one line per law, at {held}" if held else "one line per law"
    if seeds > 1:
        more += "; mean and 95 % interval over the bounded seeds, Wilson interval of the fraction"
    if any_div:
        more += "\nwhere every run of a law diverged it has no tail RMS or gain error: not drawn"
    fig.suptitle(f"Adaptive laws compared against the {name}" + _suffix(config_name, duration, seeds)
                 + "\n" + more, fontsize=10)
    return fig


def write_law_plots(points: Sequence[LawPoint], laws: Sequence[str], labels: dict, out: str | Path,
                    config_name: str, duration: float) -> list[str]:
    """Write ``laws_vs_<axis>.png`` for each axis of :func:`plot_axes`; return their paths."""
    out = Path(out)
    files = []
    for axis in plot_axes(points):
        fig = figure_laws(points, axis, laws, labels, config_name, duration)
        FigureCanvasAgg(fig)
        path = out / f"laws_vs_{axis}.png"
        fig.savefig(path, dpi=110)
        files.append(str(path))
    return files
