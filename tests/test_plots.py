"""Plots worth putting in a report: files written, tau lines read off a colorbar, rounded ticks,
diverged cells marked, titles naming the config. Synthetic data (no sweep is run): fast."""

from __future__ import annotations

import numpy as np
import pytest

from recording.logread import LogArrays
from recording.report import write_plots as write_report_plots
from study.metrics import Metrics
from study.plots import PLOT_FILES, figure_departure, figure_heatmap, figure_max_dV, fmt_sig, write_plots
from study.sweep import SweepResult, SweepRow

HS = (0.002, 1 / 150, 0.0933333, 0.5)  # ticks "2", "6.67", "93.3", "500"
TAUS = (0.0, 1 / 15, 0.3)  # ticks "0", "66.7", "300"


@pytest.fixture(scope="module")
def res() -> SweepResult:
    rows = []
    for h in HS:
        for tau in TAUS:
            div = h == 0.5 or (tau == 0.3 and h > 0.05)
            dep = None if div else (1.5 * h + tau) * (1 + tau)
            m = Metrics(tail_rms_e1=None if div else 0.1 + h + tau, max_dV=None if div else (tau - 0.01) * h,
                        sum_pos_dV=None, theta_final=[0.0, 0.0, 0.0], diverged=div, steps=10, V0=1.0, VT=0.5,
                        sup_dep_e=dep)
            rows.append(SweepRow(h, tau, m, dep_theta=dep))
    fit = {"order": 1.0, "coefficient": 1.5, "h_min": 0.002, "h_max": 0.0933333, "n": 3}
    return SweepResult(HS, TAUS, 10.0, rows, {"sup_dep_e": fit, "dep_theta": fit, "max_dV": None}, {}, {}, {})


def _texts(items) -> list[str]:
    return [t.get_text() for t in items]


def test_fmt_sig_rounds_to_three_figures_without_exponents():
    assert [fmt_sig(v) for v in (93.3333, 6.66667, 0.0, 0.5, 1000.0, 1234.5, 0.0123456, 2.5)] == \
        ["93.3", "6.67", "0", "0.5", "1000", "1234", "0.0123", "2.5"]


def test_write_plots_writes_the_four_files(res, tmp_path):
    paths = write_plots(res, tmp_path / "p", config_name="sweep")
    assert paths == [str(tmp_path / "p" / f) for f in PLOT_FILES]
    for p in paths:
        with open(p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n", p


def test_departure_lines_are_read_off_a_tau_colorbar(res):
    fig = figure_departure(res, config_name="sweep")
    assert len(fig.axes) == 3  # two panels and the colorbar
    cbar = fig.axes[2]
    assert cbar.get_ylabel() == "latency tau [ms]"
    assert _texts(cbar.get_yticklabels()) == ["0", "66.7", "300"]
    assert "(config: sweep, T = 10 s)" in fig._suptitle.get_text()
    for ax in fig.axes[:2]:
        assert ax.get_xlabel() == "sample period h [ms]" and ax.get_ylabel()
        legend = _texts(ax.get_legend().get_texts())
        assert not any("tau = 66.7" in t for t in legend)  # no legend entry per tau
        assert any("diverged" in t for t in legend)
        colours = {tuple(ln.get_color()) for ln in ax.get_lines() if ln.get_linestyle() == "-"}
        assert len(colours) == 3  # one colour per tau


def test_max_dV_plot_has_a_tau_colorbar(res):
    fig = figure_max_dV(res, config_name=None)
    assert len(fig.axes) == 2 and fig.axes[1].get_ylabel() == "latency tau [ms]"
    assert "config:" not in fig.axes[0].get_title()


@pytest.mark.parametrize("key", ("tail_rms_e1", "max_dV"))
def test_heatmap_ticks_units_and_diverged_cells(res, key):
    fig = figure_heatmap(res, key, config_name="sweep")
    ax = fig.axes[0]
    assert _texts(ax.get_xticklabels()) == ["2", "6.67", "93.3", "500"]
    assert _texts(ax.get_yticklabels()) == ["0", "66.7", "300"]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("sample period h [ms]", "latency tau [ms]")
    assert "config: sweep, T = 10 s" in ax.get_title()
    n_div = sum(r.metrics.diverged for r in res.rows)
    assert sum(t.get_text() == "div" for t in ax.texts) == n_div == 4
    assert sum(p.get_hatch() == "///" for p in ax.patches) == n_div
    assert any("diverged" in t for lg in fig.legends for t in _texts(lg.get_texts()))
    assert fig.axes[1].get_ylabel()  # the colorbar says what it measures


def test_report_plots_are_written(seed_sys, tmp_path):
    n = 200
    t = np.arange(n) * seed_sys.h
    x = np.c_[np.sin(t), np.cos(t)]
    send = 1_000_000 * np.arange(n)
    yes = np.ones(n, dtype=bool)
    a = LogArrays(n, x, np.zeros(n), np.zeros(n), 0.9 * x, np.zeros((n, 3)) + t[:, None], yes, yes,
                  meas_send_ns=send, meas_recv_ns=send + 150_000, act_send_ns=send + 300_000 + 1000 * (np.arange(n) % 7),
                  act_log_ns=send, step_ns=np.zeros(n, dtype=np.int64))
    files = write_report_plots(tmp_path, seed_sys, a, np.exp(-t), None, config_name="run-1")
    assert [f.rsplit("/", 1)[-1] for f in files] == ["states.png", "tracking_error.png", "gains.png",
                                                     "lyapunov.png", "latency.png"]


def test_envelope_keeps_every_columns_min_and_max_in_time_order():
    from recording.report import envelope

    rng = np.random.default_rng(3)
    n, cols = 123_457, 100
    t = np.arange(n) * 1e-3
    y = rng.normal(size=n)
    y[4321], y[99_000] = 40.0, -35.0  # single-sample peaks
    y[50_000:52_000] = np.nan  # no samples: a gap
    te, ye = envelope(t, y, cols)
    assert te.shape == ye.shape == (2 * cols,) and np.all(np.diff(te) >= 0)
    edges = np.linspace(0, n, cols + 1).astype(int)
    for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
        got = ye[2 * k:2 * k + 2]
        if np.all(np.isnan(y[a:b])):
            assert np.all(np.isnan(got)), k
        else:
            assert sorted(got) == [np.nanmin(y[a:b]), np.nanmax(y[a:b])], k
            assert set(te[2 * k:2 * k + 2]) <= set(t[a:b]), k  # at the samples' own times
    assert np.nanmax(ye) == 40.0 and np.nanmin(ye) == -35.0
    short = np.arange(2 * cols, dtype=float)
    assert envelope(short, short, cols)[1] is not None and np.array_equal(envelope(short, short, cols)[1], short)


def test_report_plots_of_a_long_run_draw_envelopes_and_say_so(seed_sys, tmp_path, monkeypatch):
    """100 s at 1 kHz: each time series is drawn in 2 x PLOT_COLUMNS points that keep its peaks,
    and the title says how many samples each point stands for."""
    import matplotlib.pyplot as plt

    from recording import report

    n = 100_001
    t = np.arange(n) * seed_sys.h
    x = np.c_[np.sin(0.01 * t), np.cos(0.01 * t)]
    x[12_345, 0] = 9.0
    yes, ns = np.ones(n, dtype=bool), np.zeros(n, dtype=np.int64)
    a = LogArrays(n, x, np.zeros(n), np.zeros(n), 0.9 * x, np.zeros((n, 3)), yes, yes, meas_send_ns=ns,
                  meas_recv_ns=ns + 150_000, act_send_ns=ns + 300_000, act_log_ns=ns, step_ns=ns)
    drawn = []
    real_savefig = plt.Figure.savefig

    def keep(fig, *args, **kw):
        drawn.append([(ln.get_xdata(), ln.get_ydata(), ax.get_title() or fig.get_suptitle())
                      for ax in fig.axes for ln in ax.get_lines() if len(ln.get_xdata()) > 2])
        return real_savefig(fig, *args, **kw)

    monkeypatch.setattr(plt.Figure, "savefig", keep)
    report.write_plots(tmp_path, seed_sys, a, np.exp(-t), None, config_name="hour")
    states, err, gains, lyap = drawn[:4]
    for fig_lines in (states, err, gains, lyap):
        for xd, yd, title in fig_lines:
            assert len(xd) == 2 * report.PLOT_COLUMNS, len(xd)
            assert f"{n:,} samples drawn as the min and max of each of {report.PLOT_COLUMNS:,} runs" in title, title
    assert max(yd.max() for _, yd, _ in states) == 9.0  # the one-sample peak is on the plot
