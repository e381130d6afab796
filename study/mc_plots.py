"""PNG plots of a Monte Carlo sweep: diverged fraction and tracking cost against each effect axis,
and a heatmap of the diverged fraction over the first two swept axes.

Drawn like :mod:`study.plots` (Figure objects on the Agg canvas, no pyplot state): lines for the
(h, tau) pairs are coloured by tau with a sequential colormap and a colorbar; every title ends
with the config name, the horizon and the seeds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from study.montecarlo import DIVERGED_LIMIT, PointStats
from study.plots import fmt_sig

__all__ = ["AXES", "swept_axes", "figure_axis", "figure_fraction_heatmap", "write_mc_plots"]

#: The axes of a Monte Carlo grid: (attribute, label, unit scale, unit).
AXES = {"h": ("sample period h", 1e3, "ms"), "tau": ("latency tau", 1e3, "ms"),
        "jitter": ("jitter bound", 1e3, "ms"), "meas_loss": ("measurement loss rate", 1.0, "-"),
        "act_loss": ("actuation loss rate", 1.0, "-"), "noise": ("sensor noise sigma", 1.0, "state units")}


def swept_axes(stats: list[PointStats]) -> list[str]:
    """The axes with more than one value, in :data:`AXES` order."""
    return [a for a in AXES if len({getattr(s.point, a) for s in stats}) > 1]


def _suffix(config_name: str, duration: float, seeds: int) -> str:
    return f" (config: {config_name}, T = {fmt_sig(duration)} s, {seeds} seeds)"


def _label(axis: str) -> str:
    name, _scale, unit = AXES[axis]
    return f"{name} [{unit}]"


def figure_axis(stats: list[PointStats], axis: str, config_name: str, duration: float) -> Figure:
    """Diverged fraction (Wilson 95 % bars) and tail RMS of e1 (t 95 % bars) against ``axis``,
    one line per (h, tau), the other effect axes at their first value."""
    from study.montecarlo import wilson

    others = [a for a in ("jitter", "meas_loss", "act_loss", "noise") if a != axis]
    first = {a: getattr(stats[0].point, a) for a in others}
    sel = [s for s in stats if all(getattr(s.point, a) == first[a] for a in others)]
    keys = {"h": ("tau",), "tau": ("h",)}.get(axis, ("h", "tau"))  # one line per value of these
    groups = sorted({tuple(getattr(s.point, k) for k in keys) for s in sel})
    by = "h" if axis == "tau" else "tau"  # the colour
    vals = sorted({getattr(s.point, by) for s in sel})
    norm = Normalize(vals[0] * 1e3, max(vals[-1] * 1e3, vals[0] * 1e3 + 1e-9))
    cmap = colormaps["viridis"]
    fig = Figure(figsize=(8.6, 6.4), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    _name, scale, _unit = AXES[axis]
    seeds = stats[0].seeds
    for g in groups:
        pts = [s for s in sel if tuple(getattr(s.point, k) for k in keys) == g]
        pts.sort(key=lambda s: getattr(s.point, axis) or 0.0)
        xs = np.array([(getattr(s.point, axis) or 0.0) * scale for s in pts])
        colour = cmap(norm(getattr(pts[0].point, by) * 1e3))
        f = np.array([s.diverged_fraction for s in pts])
        ci = np.array([wilson(s.diverged, s.seeds) for s in pts])
        # clipped: the Wilson bounds can miss 0 or 1 by an ulp, and matplotlib refuses a negative error
        yerr = [np.clip(f - ci[:, 0], 0.0, None), np.clip(ci[:, 1] - f, 0.0, None)]
        ax1.errorbar(xs, f, yerr=yerr, color=colour, marker="o", ms=3, capsize=2, lw=1)
        m = np.array([np.nan if s.tail_rms_e1[0] is None else s.tail_rms_e1[0] for s in pts])
        lo = np.array([np.nan if s.tail_rms_e1[1] is None else s.tail_rms_e1[1] for s in pts])
        hi = np.array([np.nan if s.tail_rms_e1[2] is None else s.tail_rms_e1[2] for s in pts])
        ax2.errorbar(xs, m, yerr=[np.nan_to_num(m - lo), np.nan_to_num(hi - m)], color=colour, marker="o", ms=3,
                     capsize=2, lw=1)
    ax1.axhline(DIVERGED_LIMIT, color="tab:red", ls=":", lw=1, label=f"{DIVERGED_LIMIT:.0%}: the boundary's limit")
    ax1.set_ylabel("diverged fraction [-]")
    ax1.set_ylim(-0.03, 1.03)
    ax1.legend(loc="upper left", fontsize=8)
    ax1.grid(True, alpha=0.4)
    ax2.set_ylabel("tail RMS of e1, bounded seeds")
    lo, hi = ax2.get_ylim()
    if lo > 0.0 and hi / lo > 10.0:  # a log axis only where the cost spans decades
        ax2.set_yscale("log")
    ax2.grid(True, which="both", alpha=0.4)
    ax2.set_xlabel(_label(axis))
    fig.colorbar(ScalarMappable(norm, cmap), ax=[ax1, ax2], label=f"{by} [ms]")
    fig.suptitle(f"Divergence and tracking cost against the {AXES[axis][0]}"
                 + _suffix(config_name, duration, seeds), fontsize=10)
    return fig


def figure_fraction_heatmap(stats: list[PointStats], ax_x: str, ax_y: str, config_name: str,
                            duration: float) -> Figure:
    """The diverged fraction over two axes (the others at their first value)."""
    others = [a for a in AXES if a not in (ax_x, ax_y)]
    first = {a: getattr(stats[0].point, a) for a in others}
    sel = [s for s in stats if all(getattr(s.point, a) == first[a] for a in others)]
    xs = sorted({getattr(s.point, ax_x) or 0.0 for s in sel})
    ys = sorted({getattr(s.point, ax_y) or 0.0 for s in sel})
    Z = np.full((len(ys), len(xs)), np.nan)
    for s in sel:
        Z[ys.index(getattr(s.point, ax_y) or 0.0), xs.index(getattr(s.point, ax_x) or 0.0)] = s.diverged_fraction
    fig = Figure(figsize=(7.6, 5.4), layout="constrained")
    ax = fig.subplots()
    im = ax.imshow(Z, origin="lower", aspect="auto", cmap="magma_r", vmin=0.0, vmax=1.0)
    sx, sy = AXES[ax_x][1], AXES[ax_y][1]
    ax.set_xticks(range(len(xs)), [fmt_sig(v * sx) for v in xs])
    ax.set_yticks(range(len(ys)), [fmt_sig(v * sy) for v in ys])
    ax.set_xlabel(_label(ax_x))
    ax.set_ylabel(_label(ax_y))
    for i in range(len(ys)):
        for j in range(len(xs)):
            if np.isfinite(Z[i, j]):
                ax.text(j, i, f"{Z[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if Z[i, j] > 0.5 else "black")
    fig.colorbar(im, ax=ax, label="diverged fraction of the seeds [-]")
    ax.set_title("Diverged fraction (Jitterbug's J = inf)" + _suffix(config_name, duration, sel[0].seeds), fontsize=10)
    return fig


def write_mc_plots(stats: list[PointStats], out: Path, config_name: str, duration: float) -> list[str]:
    """Write ``mc_<axis>.png`` for each swept axis and ``mc_heatmap.png`` for the first two."""
    out = Path(out)
    files = []
    axes = swept_axes(stats)
    figs = [(f"mc_{a}.png", figure_axis(stats, a, config_name, duration)) for a in axes]
    if len(axes) >= 2:
        figs.append(("mc_heatmap.png", figure_fraction_heatmap(stats, axes[0], axes[1], config_name, duration)))
    for name, fig in figs:
        FigureCanvasAgg(fig)
        fig.savefig(out / name, dpi=110)
        files.append(str(out / name))
    return files
