"""PNG plots of a sweep: heatmaps over (h, tau) and log-log departures against h.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg
canvas directly, so nothing here touches pyplot's global state or needs a
display.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, SymLogNorm
from matplotlib.figure import Figure

from study.sweep import SweepResult

__all__ = ["PLOT_FILES", "plot_heatmap", "plot_departure", "plot_max_dV", "write_plots"]

#: File names written by :func:`write_plots`.
PLOT_FILES = ("heatmap_tail_rms_e1.png", "heatmap_max_dV.png", "departure_vs_h.png", "max_dV_vs_h.png")


def _labels(vals, scale: float = 1e3) -> list[str]:
    return [f"{v * scale:g}" for v in vals]


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def plot_heatmap(res: SweepResult, key: str, path: Path, title: str) -> Path:
    """Heatmap of a run field over (tau, h); diverged cells hatched and marked "div".

    ``tail_rms_e1`` uses a log colour scale; ``max_dV`` (which changes sign) a
    symmetric-log scale centred on 0, so that V-decreasing cells read blue.
    """
    A = res.grid(key).T  # rows: tau, columns: h
    div = res.grid("diverged").T > 0.5
    fig = Figure(figsize=(1.2 + 0.55 * len(res.hs), 1.6 + 0.42 * len(res.taus)))
    ax = fig.add_subplot(1, 1, 1)
    finite = A[np.isfinite(A)]
    if key == "max_dV":
        lim = float(np.max(np.abs(finite))) if finite.size else 1.0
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
    for i, j in zip(*np.nonzero(div)):
        ax.add_patch(_cell(j, i))
        ax.text(j, i, "div", ha="center", va="center", fontsize=6, color="0.2")
    ax.set_xticks(range(len(res.hs)), _labels(res.hs), rotation=60, fontsize=7)
    ax.set_yticks(range(len(res.taus)), _labels(res.taus), fontsize=7)
    ax.set_xlabel("sample period h (ms)")
    ax.set_ylabel("latency tau (ms)")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.9)
    fig.tight_layout()
    return _save(fig, path)


def _cell(j: int, i: int):
    from matplotlib.patches import Rectangle

    return Rectangle((j - 0.5, i - 0.5), 1.0, 1.0, facecolor="0.85", edgecolor="0.5", hatch="///", lw=0.5)


def _fit_line(ax, fit: dict | None, style: str, label: str) -> None:
    if not fit:
        return
    hh = np.geomspace(fit["h_min"], fit["h_max"], 20)
    ax.plot(hh, fit["coefficient"] * hh ** fit["order"], style, lw=1.0,
            label=f"{label} fit: slope {fit['order']:.3f} ({fit['h_min'] * 1e3:g}-{fit['h_max'] * 1e3:g} ms)")


def plot_departure(res: SweepResult, path: Path) -> Path:
    """Log-log departure from the continuous trajectory against h, one line per tau.

    Left: sup_k |e_k - e_c(t_k)|; right: |theta_N - theta_c(t_N)|; the tau = 0
    fits of :func:`study.sweep.sweep_orders` drawn with their slopes.
    """
    fig = Figure(figsize=(11, 4.4))
    axes = [fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)]
    for ax, key, name in ((axes[0], "sup_dep_e", "sup_k |e_k - e_c(t_k)|"),
                          (axes[1], "dep_theta", "|theta_N - theta_c(t_N)|")):
        A = res.grid(key)
        for j, tau in enumerate(res.taus):
            y = A[:, j]
            ok = np.isfinite(y) & (y > 0)
            if ok.any():
                ax.loglog(np.array(res.hs)[ok], y[ok], "o-", ms=3, lw=0.8, label=f"tau = {tau * 1e3:g} ms")
        _fit_line(ax, res.orders.get(key) if res.orders else None, "k--", "tau = 0")
        ax.set_xlabel("sample period h (s)")
        ax.set_ylabel(name)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.suptitle("departure of the sampled loop from the continuous theorem", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_max_dV(res: SweepResult, path: Path) -> Path:
    """Log-log max_k (V_k+1 - V_k) against h where it is positive, with the tau = 0 fit."""
    fig = Figure(figsize=(6.5, 4.4))
    ax = fig.add_subplot(1, 1, 1)
    A = res.grid("max_dV")
    for j, tau in enumerate(res.taus):
        y = A[:, j]
        ok = np.isfinite(y) & (y > 0)
        if ok.any():
            ax.loglog(np.array(res.hs)[ok], y[ok], "o-", ms=3, lw=0.8, label=f"tau = {tau * 1e3:g} ms")
    _fit_line(ax, res.orders.get("max_dV") if res.orders else None, "k--", "tau = 0")
    ax.set_xlabel("sample period h (s)")
    ax.set_ylabel("max_k (V_k+1 - V_k)  (positive values)")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return _save(fig, path)


def write_plots(res: SweepResult, out_dir: str | Path) -> list[str]:
    """Write the four PNGs of :data:`PLOT_FILES` into ``out_dir``; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        plot_heatmap(res, "tail_rms_e1", out / PLOT_FILES[0], "tail RMS of e1 (final quarter)"),
        plot_heatmap(res, "max_dV", out / PLOT_FILES[1], "max_k (V_k+1 - V_k)  (blue: V never increases)"),
        plot_departure(res, out / PLOT_FILES[2]),
        plot_max_dV(res, out / PLOT_FILES[3]),
    ]
    return [str(p) for p in paths]
