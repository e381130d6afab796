"""Sweeps: convergence to the continuous theorem as h -> 0, latency, stability boundaries,
fitted orders, JSON without NaN, and the `dstr sweep` command.

The continuous reference is solve_ivp DOP853 (rtol 1e-10, atol 1e-12) dense output evaluated
on each h's grid (study.sweep.continuous_reference). Bands are centred on the seed-config
figures measured with it (quoted beside each assertion).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dstr.cli import main
from dstr.config import load_config
from tests.conftest import dstr_main
from study.sampled import Lane, run_batch
from study.sweep import (
    boundary_h,
    boundary_h_dV,
    boundary_tau,
    GridError,
    check_grid,
    continuous_reference,
    fit_order,
    run_grid,
    run_sweep,
    sweep_orders,
)

ROOT = Path(__file__).resolve().parent.parent
TOL = 1e-4  # s, the bisection tolerance of [sweep].boundary_tol


@pytest.fixture(scope="module")
def ref(seed_sys):
    return continuous_reference(seed_sys, 40.0)


H_CONV = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016)


@pytest.fixture(scope="module")
def conv_rows(seed_sys, ref):
    return run_grid(seed_sys, H_CONV, [0.0], 40.0, ref)


def test_departure_falls_with_h_at_first_order(conv_rows):
    e = np.array([r.metrics.sup_dep_e for r in conv_rows])
    th = np.array([r.dep_theta for r in conv_rows])
    assert np.all(np.diff(e) > 0) and np.all(np.diff(th) > 0), f"departures not monotone in h: {e}, {th}"
    fe = fit_order(H_CONV, e, "sup_dep_e")
    ft = fit_order(H_CONV, th, "dep_theta")
    # measured: sup|e - e_c| ~ 1.562 h^1.0106, |theta - theta_c| ~ 1.259 h^1.0039 (0.5-16 ms);
    # first order is what forward Euler of the gains with a held regressor predicts.
    assert 1.00 < fe.order < 1.02, fe
    assert 1.00 < ft.order < 1.01, ft
    assert fe.coefficient == pytest.approx(1.562, rel=0.01) and ft.coefficient == pytest.approx(1.259, rel=0.01)
    # The local slopes tend to 1 from above as h -> 0 (measured 1.0019 at 0.5-1 ms).
    assert abs(fe.local[0] - 1.0) < 0.005 and abs(ft.local[0] - 1.0) < 0.005
    # Departure at h = 1 ms: measured 1.4519e-3 (error) and 1.2255e-3 (gains).
    assert e[1] == pytest.approx(1.4519e-3, rel=1e-3) and th[1] == pytest.approx(1.2255e-3, rel=1e-3)


def test_departure_grows_with_latency(seed_sys, ref):
    taus = (0.0, 0.005, 0.01, 0.02, 0.05)
    rows = run_grid(seed_sys, [0.001], taus, 40.0, ref)
    e = np.array([r.metrics.sup_dep_e for r in rows])
    th = np.array([r.dep_theta for r in rows])
    assert np.all(np.diff(e) > 0) and np.all(np.diff(th) > 0), f"h=1ms, tau={taus}: {e}, {th}"
    # measured at h = 1 ms: 1.45e-3, 1.33e-2, 2.55e-2, 5.07e-2, 1.32e-1 -- about 2.5 tau, so
    # latency, not sampling, dominates the departure beyond tau ~ 0.6 ms.
    slope = np.polyfit(taus[:4], e[:4], 1)[0]
    assert 2.4 < slope < 2.65, slope
    # Latency also ends the sampled decrease of V at h = 1 ms: measured max dV -5.3e-9 at
    # tau = 20 ms, +2.5e-9 at 30 ms.
    m = run_batch(seed_sys, [Lane(0.001, 0.02), Lane(0.001, 0.03)], 40.0).metrics
    assert m[0].max_dV < 0.0 < m[1].max_dV, (m[0].max_dV, m[1].max_dV)


def test_tau_boundary_at_h_10ms(seed_sys):
    b = boundary_tau(seed_sys, 0.01, 40.0, TOL)
    assert b.found and b.hi - b.lo <= TOL, b
    # measured: bounded at 0.255821 s, diverges at 0.255852 s (scan 0..2 s, 256 + 255 points,
    # then bisection; the scan saw no recovery above it)
    assert b.lo == pytest.approx(0.25582, abs=2 * TOL) and b.monotone, b
    m = run_batch(seed_sys, [Lane(0.01, b.lo), Lane(0.01, b.hi)], 40.0).metrics
    assert not m[0].diverged and m[1].diverged
    # Below the boundary everything on a fine grid stays bounded.
    fine = np.linspace(0.0, b.lo, 200)
    assert not any(x.diverged for x in run_batch(seed_sys, [Lane(0.01, t) for t in fine], 40.0).metrics)


def test_h_boundary_at_tau_0(seed_sys):
    b = boundary_h(seed_sys, 0.0, 40.0, TOL)
    assert b.found and b.hi - b.lo <= TOL, b
    # measured: bounded at 0.431299 s, diverges at 0.431330 s; bounded islands lie above it
    # (0.443-0.449 s, 0.468-0.470 s), which the scan reports as not monotone.
    assert b.lo == pytest.approx(0.43130, abs=2 * TOL) and not b.monotone, b
    m = run_batch(seed_sys, [Lane(b.lo), Lane(b.hi), Lane(0.446)], 40.0).metrics
    assert not m[0].diverged and m[1].diverged and not m[2].diverged
    fine = np.linspace(0.001, b.lo, 400)
    assert not any(x.diverged for x in run_batch(seed_sys, [Lane(h) for h in fine], 40.0).metrics)


def test_h_boundary_of_the_sampled_V_decrease(seed_sys):
    b = boundary_h_dV(seed_sys, 0.0, 40.0, TOL)
    # measured: max_k dV <= 0 up to h = 3.8693 ms, > 0 from 3.8761 ms
    assert b.found and b.hi - b.lo <= TOL and b.monotone, b
    assert b.lo == pytest.approx(3.8693e-3, abs=TOL), b
    m = run_batch(seed_sys, [Lane(b.lo), Lane(b.hi)], 40.0).metrics
    assert m[0].max_dV <= 0.0 < m[1].max_dV


def test_sweep_orders_and_json_without_nan(seed_sys):
    hs = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.5)
    res = run_sweep(seed_sys, hs, (0.0, 0.01), 20.0, boundaries=False)
    o = res.orders
    # 1-20 ms at tau = 0, T = 20 s: measured orders 1.014 (error) and 1.006 (gains)
    assert 1.0 < o["sup_dep_e"]["order"] < 1.03 and 1.0 < o["dep_theta"]["order"] < 1.02, o
    assert o["max_dV"] is not None and o["max_dV"]["order"] > 1.5, o
    d = res.to_json()
    text = json.dumps(d, allow_nan=False)
    row = json.loads(text)["runs"][-1]  # h = 0.5 s, tau = 0.01: diverged
    assert row["diverged"] is True and row["tail_rms_e1"] is None and row["sup_dep_e"] is None
    for key in ("h", "tau", "diverged", "tail_rms_e1", "max_dV", "sum_pos_dV", "theta_final"):
        assert all(key in r for r in d["runs"]), key
    assert len(d["runs"]) == len(hs) * 2


def test_sweep_orders_without_enough_points():
    assert fit_order([0.01], [0.02]) is None
    assert sweep_orders([], 0.0)["sup_dep_e"] is None


@pytest.mark.parametrize("hs, taus, T, msg", [
    ((), (0.0,), 10.0, "h list must not be empty"),
    ((0.0,), (0.0,), 10.0, "h values must be finite and > 0"),
    ((0.01,), (-0.1,), 10.0, "tau values must be finite and >= 0"),
    ((20.0,), (0.0,), 10.0, "exceeds the duration"),
    ((0.01,), (0.0,), float("nan"), "duration must be a finite number"),
])
def test_bad_grid_is_a_config_error(hs, taus, T, msg):
    with pytest.raises(GridError, match=msg):
        check_grid(hs, taus, T)


@pytest.mark.parametrize("kw, msg", [(dict(tol=0.0), "boundary_tol"), (dict(tau_at_h=0.0), "boundary_tau_at_h"),
                                     (dict(h_at_tau=-1.0), "boundary_h_at_tau")])
def test_bad_boundary_settings_are_config_errors(seed_sys, kw, msg):
    with pytest.raises(GridError, match=msg):
        run_sweep(seed_sys, (0.01,), (0.0,), 1.0, **kw)


def test_sweep_config_file_loads():
    cfg = load_config(ROOT / "configs" / "sweep.toml")
    assert len(cfg.sweep.h) == 16 and len(cfg.sweep.tau) == 16 and min(cfg.sweep.h) >= 1e-3
    assert cfg.sweep.duration == 40.0 and 0.0 in cfg.sweep.tau and cfg.sweep.out == "logs/sweep"


def test_cli_sweep_writes_files_and_json(tmp_path):
    out = tmp_path / "sw"
    p = dstr_main("sweep", "--h", "0.002,0.01,0.5", "--tau", "0,0.3", "--duration", "20", "--out", out,
                  "--json", "-")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)  # stdout is exactly one JSON object; the table went to stderr
    assert "tail_rms_e1" in p.stderr and "\r" not in p.stderr  # no progress bar off a terminal
    assert len(d["runs"]) == 6
    for r in d["runs"]:
        assert {"h", "tau", "diverged", "tail_rms_e1", "max_dV", "sum_pos_dV", "theta_final"} <= set(r)
    div = {(r["h"], r["tau"]) for r in d["runs"] if r["diverged"]}
    assert div == {(0.5, 0.0), (0.5, 0.3), (0.01, 0.3), (0.002, 0.3)}, div  # measured at T = 20 s
    assert all(r["tail_rms_e1"] is None and r["max_dV"] is None for r in d["runs"] if r["diverged"])
    assert {"h_at_tau", "tau_at_h", "h_dV_at_tau"} <= set(d["boundaries"])
    assert d["boundaries"]["tau_at_h"]["found"] and d["boundaries"]["tau_at_h"]["tol"] == 1e-4
    assert d["orders"]["sup_dep_e"]["order"] > 0.9
    for name in ("sweep.csv", "sweep.json", "heatmap_tail_rms_e1.png", "heatmap_max_dV.png",
                 "departure_vs_h.png", "max_dV_vs_h.png"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "sweep.json").read_text())["runs"] == d["runs"]
    lines = (out / "sweep.csv").read_text().splitlines()
    assert lines[0].startswith("h,tau,diverged,steps,tail_rms_e1,max_dV") and len(lines) == 7


def test_cli_sweep_json_to_a_path(tmp_path, capsys):
    path = tmp_path / "r.json"
    rc = main(["sweep", "--h", "0.01,0.02", "--tau", "0", "--duration", "4", "--out", str(tmp_path / "o"),
               "--json", str(path), "--no-plots", "--no-boundaries"])
    assert rc == 0
    assert "h [ms]" in capsys.readouterr().out
    d = json.loads(path.read_text())
    assert [r["h"] for r in d["runs"]] == [0.01, 0.02] and d["boundaries"] == {}


@pytest.mark.parametrize("argv, msg", [
    (["--h", "0,-1"], "h values must be finite and > 0"),
    (["--duration", "nan"], "duration must be a finite number"),
    (["--tau", "-0.5"], "tau values must be finite and >= 0"),
    (["--h", "50"], "exceeds the duration"),
])
def test_cli_sweep_bad_input_exits_2(tmp_path, capsys, argv, msg):
    rc = main(["sweep", "--out", str(tmp_path), "--no-plots", "--no-boundaries", *argv])
    assert rc == 2
    assert msg in capsys.readouterr().err
