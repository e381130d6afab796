"""PNG plots of a sweep: heatmaps over (h, tau) and log-log departures against h.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg
canvas directly, so nothing here touches pyplot's global state or needs a
display. The ``figure_*`` functions build a figure (tests inspect it), the
``plot_*`` functions build and save one.

Conventions: h and tau are shown in ms with at most 3 significant figures
(``93.3``, ``6.67``); a plot with one line per swept tau colours the lines with
a sequential colormap (viridis, one band per swept value) and carries a
colorbar labelled ``tau [ms]`` instead of a legend; every title ends with the
sweep's config name and horizon, e.g. ``(config: sweep, T = 10 s)``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import BoundaryNorm, ListedColormap, LogNorm, SymLogNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import FuncFormatter

from study.sweep import SweepResult

__all__ = ["PLOT_FILES", "figure_heatmap", "figure_departure", "figure_max_dV", "fmt_sig", "plot_heatmap",
           "plot_departure", "plot_max_dV", "write_plots"]

#: File names written by :func:`write_plots`.
PLOT_FILES = ("heatmap_tail_rms_e1.png", "heatmap_max_dV.png", "departure_vs_h.png", "max_dV_vs_h.png")

_DIV_HATCH = dict(facecolor="0.85", edgecolor="0.45", hatch="///", lw=0.5)
_DIV_NOTE = "diverged (|x| or |theta| past [limits]): no value"
_FIT_COLOUR = "tab:red"


# --------------------------------------------------------------------------- labels


def fmt_sig(v: float, sig: int = 3) -> str:
    """``v`` to ``sig`` significant figures in plain notation, trailing zeros dropped.

    Integer digits are never dropped (``1234.5`` -> ``"1234"``): 93.3333 -> ``"93.3"``,
    6.66667 -> ``"6.67"``, 0.5 -> ``"0.5"``, 0 -> ``"0"``.
    """
    v = float(v)
    if v == 0.0 or not math.isfinite(v):
        return "0" if v == 0.0 else f"{v}"
    digits = max(0, sig - 1 - math.floor(math.log10(abs(v))))
    s = f"{v:.{digits}f}"
    if "." in s:
        s = s.rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _ms_labels(vals, sig: int = 3) -> list[str]:
    """Labels of values in s, in ms; more figures if two distinct values would read alike."""
    ms = [v * 1e3 for v in vals]
    for n in range(sig, sig + 6):
        labels = [fmt_sig(v, n) for v in ms]
        if len(set(labels)) == len(set(ms)):
            return labels
    return labels


def _suffix(config_name: str | None, duration: float | None = None) -> str:
    """`` (config: NAME, T = 10 s)``; '' without a config name."""
    if not config_name:
        return ""
    return f" (config: {config_name}" + ("" if duration is None else f", T = {fmt_sig(duration)} s") + ")"


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


# --------------------------------------------------------------------------- swept-parameter colours


def _swept_colours(n: int):
    """(cmap, norm) giving each of ``n`` swept values its own band of viridis, by index.

    Equal bands in index (not in value) keep neighbouring values apart even when the
    sweep is uneven (0, 5, 10, ... 400 ms). The light top of viridis is left out so
    the last line stays visible on white.
    """
    cmap = ListedColormap(colormaps["viridis"](np.linspace(0.0, 0.9, max(n, 1))))
    norm = BoundaryNorm(np.arange(n + 1) - 0.5, cmap.N)
    return cmap, norm


def _swept_colorbar(fig: Figure, axes, vals, cmap, norm, label: str):
    """A colorbar of the swept values (ticks: the values, in ms), beside ``axes``."""
    n = len(vals)
    sm = ScalarMappable(norm=norm, cmap=cmap)
    step = max(1, math.ceil(n / 20))
    ticks = list(range(0, n, step))
    cb = fig.colorbar(sm, ax=axes, ticks=ticks, fraction=0.04, pad=0.02, aspect=30)
    labels = _ms_labels(vals)
    cb.ax.set_yticklabels([labels[i] for i in ticks], fontsize=8)
    cb.ax.minorticks_off()
    cb.set_label(label)
    return cb


def _lines_per_tau(ax, res: SweepResult, A: np.ndarray, cmap, norm) -> bool:
    """One log-log line per tau of column data ``A[:, j]`` (h in ms); True if any point was dropped
    because its run diverged."""
    hs_ms = np.array(res.hs) * 1e3
    div = res.grid("diverged") > 0.5
    for j in range(len(res.taus)):
        y = A[:, j]
        ok = np.isfinite(y) & (y > 0)
        if ok.any():
            ax.loglog(hs_ms[ok], y[ok], "o-", ms=3, lw=0.9, color=cmap(norm(j)))
    return bool(div.any())


def _fit_line(ax, fit: dict | None) -> Line2D | None:
    """The tau = 0 fit (h in ms on the axis), labelled with its slope and range."""
    if not fit:
        return None
    hh = np.geomspace(fit["h_min"], fit["h_max"], 20)
    (ln,) = ax.plot(hh * 1e3, fit["coefficient"] * hh ** fit["order"], "--", color=_FIT_COLOUR, lw=1.4,
                    label=f"tau = 0 fit: slope {fit['order']:.3f}\n"
                          f"(h = {fmt_sig(fit['h_min'] * 1e3)}-{fmt_sig(fit['h_max'] * 1e3)} ms)")
    return ln


def _legend(ax, fit: Line2D | None, diverged: bool, loc: str) -> None:
    handles = [fit] if fit is not None else []
    if diverged:
        handles.append(Line2D([], [], ls="none", marker="x", color="0.4", label="diverged runs: not drawn"))
    if handles:
        ax.legend(handles=handles, fontsize=7, loc=loc, handlelength=2.2, framealpha=0.9)


# --------------------------------------------------------------------------- heatmaps


_HEAT = {
    "tail_rms_e1": ("Tail RMS of tracking error e1 (final quarter of the run)", "tail RMS of e1", None),
    "max_dV": ("Largest sampled increase of V: " + r"max$_k\,(V_{k+1} - V_k)$",
               r"max$_k\,(V_{k+1} - V_k)$", "blue: V never increases"),
}


def figure_heatmap(res: SweepResult, key: str, title: str | None = None, config_name: str | None = None) -> Figure:
    """Heatmap of a run field over (h, tau); diverged cells hatched, marked "div" and noted in a legend.

    ``tail_rms_e1`` uses a log colour scale; ``max_dV`` (which changes sign) a
    symmetric-log scale centred on 0, so that V-decreasing cells read blue.
    """
    head, cb_label, note = _HEAT.get(key, (key, key, None))
    title = title or head
    A = res.grid(key).T  # rows: tau, columns: h
    div = res.grid("diverged").T > 0.5
    nh, nt = len(res.hs), len(res.taus)
    fig = Figure(figsize=(max(6.0, 2.6 + 0.5 * nh), max(4.2, 2.3 + 0.36 * nt)), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    finite = A[np.isfinite(A)]
    if key == "max_dV":
        lim = float(np.max(np.abs(finite))) if finite.size else 1.0
        lim = lim if lim > 0 else 1.0
        pos = np.abs(finite[finite != 0.0])
        lin = float(pos.min()) if pos.size else 1e-12
        norm = SymLogNorm(linthresh=max(lin, lim * 1e-9), vmin=-lim, vmax=lim, base=10)
        cmap = "RdBu_r"
    else:
        pos = finite[finite > 0]
        norm = LogNorm(vmin=float(pos.min()), vmax=float(pos.max())) if pos.size else None
        cmap = "viridis"
    M = np.ma.masked_invalid(A)
    im = ax.imshow(M, origin="lower", aspect="auto", cmap=cmap, norm=norm, interpolation="nearest")
    small = 6 if max(nh, nt) > 12 else 7
    for i, j in zip(*np.nonzero(div)):
        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1.0, 1.0, **_DIV_HATCH))
        ax.text(j, i, "div", ha="center", va="center", fontsize=small, color="0.15")
    na = ~np.isfinite(A) & ~div
    for i, j in zip(*np.nonzero(na)):
        ax.text(j, i, "n/a", ha="center", va="center", fontsize=small, color="0.35")
    ax.set_xticks(range(nh), _ms_labels(res.hs), rotation=45 if nh > 8 else 0, fontsize=8)
    ax.set_yticks(range(nt), _ms_labels(res.taus), fontsize=8)
    ax.set_xlabel("sample period h [ms]")
    ax.set_ylabel("latency tau [ms]")
    sub = _suffix(config_name, res.duration).strip()[1:-1]  # "config: sweep, T = 10 s" or ""
    second = "; ".join(p for p in (note, sub) if p)
    ax.set_title(title + ("\n" + second if second else ""), fontsize=10)
    cb = fig.colorbar(im, ax=ax, shrink=0.9, pad=0.02)
    cb.set_label(cb_label)
    if isinstance(norm, LogNorm):  # plain numbers (0.2, 0.3), not 2 x 10^-1
        fmt = FuncFormatter(lambda v, _pos: fmt_sig(v, 2))
        cb.ax.yaxis.set_major_formatter(fmt)
        cb.ax.yaxis.set_minor_formatter(fmt)
        cb.ax.tick_params(which="both", labelsize=8)
    elif isinstance(norm, SymLogNorm):  # decades, thinned, none crowding 0 at the linear band's edge
        cb.set_ticks(_symlog_ticks(norm.linthresh, norm.vmax))
        cb.ax.minorticks_off()
        cb.ax.tick_params(labelsize=8)
    handles = []
    if div.any():
        handles.append(Patch(label=_DIV_NOTE, **_DIV_HATCH))
    if na.any():
        handles.append(Patch(facecolor="white", edgecolor="0.5", lw=0.5, label="n/a: no value"))
    if handles:
        fig.legend(handles=handles, loc="outside lower center", fontsize=7, ncol=len(handles), frameon=False)
    return fig


def _symlog_ticks(lin: float, lim: float, per_side: int = 6) -> list[float]:
    """0 and +-10^d for decades d in the log part of a symmetric-log bar, at most ``per_side``
    a side (always the top one), none within half a decade of the linear threshold."""
    lo = math.ceil(math.log10(lin) + 0.5)
    hi = math.floor(math.log10(lim) + 1e-9)
    if lo > hi:
        return [-lim, 0.0, lim]
    decades = list(range(hi, lo - 1, -1))
    picked = decades[:: max(1, math.ceil(len(decades) / per_side))]
    return sorted([-(10.0 ** d) for d in picked] + [0.0] + [10.0 ** d for d in picked])


def plot_heatmap(res: SweepResult, key: str, path: Path, title: str | None = None,
                 config_name: str | None = None) -> Path:
    """:func:`figure_heatmap`, saved to ``path``."""
    return _save(figure_heatmap(res, key, title, config_name), Path(path))


# --------------------------------------------------------------------------- lines against h


def figure_departure(res: SweepResult, config_name: str | None = None) -> Figure:
    """Log-log departure from the continuous trajectory against h, one line per tau.

    Left: sup_k |e_k - e_c(t_k)|; right: |theta_N - theta_c(t_N)|; the tau = 0
    fits of :func:`study.sweep.sweep_orders` drawn with their slopes. Lines are
    coloured by tau (viridis), read off the colorbar.
    """
    fig = Figure(figsize=(11.5, 4.6), layout="constrained")
    axes = [fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)]
    cmap, norm = _swept_colours(len(res.taus))
    for ax, key, name, sub in (
            (axes[0], "sup_dep_e", r"sup$_k\, \|e_k - e_c(t_k)\|_\infty$", "tracking error e"),
            (axes[1], "dep_theta", r"$\|\theta_N - \theta_c(t_N)\|_\infty$", "final gains theta")):
        diverged = _lines_per_tau(ax, res, res.grid(key), cmap, norm)
        fit = _fit_line(ax, res.orders.get(key) if res.orders else None)
        ax.set_xlabel("sample period h [ms]")
        ax.set_ylabel(name)
        ax.set_title(f"{sub}: sampled minus continuous", fontsize=9)
        ax.grid(True, which="both", lw=0.3)
        _legend(ax, fit, diverged, loc="lower right")
    _swept_colorbar(fig, axes, res.taus, cmap, norm, "latency tau [ms]")
    fig.suptitle("Departure from the continuous loop vs h" + _suffix(config_name, res.duration), fontsize=10)
    return fig


def plot_departure(res: SweepResult, path: Path, config_name: str | None = None) -> Path:
    """:func:`figure_departure`, saved to ``path``."""
    return _save(figure_departure(res, config_name), Path(path))


def figure_max_dV(res: SweepResult, config_name: str | None = None) -> Figure:
    """Log-log max_k (V_k+1 - V_k) against h where it is positive, one line per tau, with the tau = 0 fit."""
    fig = Figure(figsize=(7.2, 4.6), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    cmap, norm = _swept_colours(len(res.taus))
    diverged = _lines_per_tau(ax, res, res.grid("max_dV"), cmap, norm)
    fit = _fit_line(ax, res.orders.get("max_dV") if res.orders else None)
    ax.set_xlabel("sample period h [ms]")
    ax.set_ylabel(r"max$_k\,(V_{k+1} - V_k)$")
    ax.grid(True, which="both", lw=0.3)
    _legend(ax, fit, diverged, loc="best")
    _swept_colorbar(fig, ax, res.taus, cmap, norm, "latency tau [ms]")
    ax.set_title("Largest sampled increase of V vs h" + _suffix(config_name, res.duration)
                 + "\npositive values only: runs where V never increases are not drawn", fontsize=9)
    return fig


def plot_max_dV(res: SweepResult, path: Path, config_name: str | None = None) -> Path:
    """:func:`figure_max_dV`, saved to ``path``."""
    return _save(figure_max_dV(res, config_name), Path(path))


def write_plots(res: SweepResult, out_dir: str | Path, config_name: str | None = None) -> list[str]:
    """Write the four PNGs of :data:`PLOT_FILES` into ``out_dir``; return their paths.

    ``config_name`` (the sweep's config, e.g. ``"sweep"``) is named, with the horizon,
    at the end of every title; None: no such suffix.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        plot_heatmap(res, "tail_rms_e1", out / PLOT_FILES[0], config_name=config_name),
        plot_heatmap(res, "max_dV", out / PLOT_FILES[1], config_name=config_name),
        plot_departure(res, out / PLOT_FILES[2], config_name),
        plot_max_dV(res, out / PLOT_FILES[3], config_name),
    ]
    return [str(p) for p in paths]
