"""Monte Carlo sweeps: replications are seeded runs, the statistics, the boundary under randomness,
the CLI's files, and the same numbers on a Dask cluster."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from plant_sim.effects import Effects, Loss
from study.montecarlo import (DIVERGED_LIMIT, EffectPoint, boundary_tau_random, grid_points, mean_ci, point_effects,
                              run_points, wilson)
from study.sampled import run_single
from tests.conftest import dstr_main

pytestmark = pytest.mark.xdist_group("effects")  # one worker compiles the effects lanes


def test_replication_i_is_the_run_with_seed_plus_i(seed_sys):
    base = dataclasses.replace(seed_sys, effects=Effects(seed=40, noise_sigma=(0.01, 0.01)))
    p = EffectPoint(0.005, 0.002, jitter=0.003, meas_loss=0.05, act_loss=None, noise=None)
    (st,) = run_points(base, [p], 5, 4.0)
    runs = [run_single(dataclasses.replace(base, effects=point_effects(base.effects, p, 40 + i)), 0.005, 0.002, 4.0)
            for i in range(5)]
    assert st.seeds == 5 and st.diverged == 0
    tail = [r.metrics.tail_rms_e1 for r in runs]
    m, lo, hi = mean_ci(tail)
    assert st.tail_rms_e1 == (m, lo, hi) and lo < m < hi
    assert st.counters["meas_lost"] == np.mean([r.counters["meas_lost"] for r in runs]) > 0
    fx = point_effects(base.effects, p, 41)
    assert fx.jitter_max == 0.003 and fx.meas_loss == Loss(p=0.05) and fx.noise_sigma == (0.01, 0.01)
    assert fx.seed == 41


def test_the_intervals():
    assert wilson(0, 20)[0] == 0.0 and 0.1 < wilson(0, 20)[1] < 0.2  # 0 of 20: up to ~16 %
    lo, hi = wilson(10, 20)
    assert lo == pytest.approx(0.2993, abs=1e-4) and hi == pytest.approx(0.7007, abs=1e-4)
    assert wilson(20, 20)[1] == 1.0
    m, lo, hi = mean_ci([1.0, 2.0, 3.0])
    assert (m, hi - m) == pytest.approx((2.0, 4.302653 / math.sqrt(3)))  # t(0.975, 2) = 4.3027
    assert mean_ci([]) == (None, None, None) and mean_ci([5.0]) == (5.0, None, None)


def test_a_point_that_always_diverges_has_fraction_one(seed_sys):
    st = run_points(seed_sys, grid_points([0.5, 0.01], [0.0], [0.0, 0.002]), 3, 20.0)
    frac = {(s.point.h, s.point.jitter): s.diverged_fraction for s in st}
    assert frac[0.5, 0.0] == frac[0.5, 0.002] == 1.0 and frac[0.01, 0.0] == frac[0.01, 0.002] == 0.0
    assert all(s.tail_rms_e1 == (None, None, None) for s in st if s.point.h == 0.5)


def test_the_random_boundary_brackets_the_limit(seed_sys):
    p = EffectPoint(0.01, 0.0, jitter=0.004, meas_loss=0.05)
    b = boundary_tau_random(seed_sys, p, 10, 10.0, tau_max=1.0, tol=2e-3, n_scan=16)
    assert b.tau is not None and b.first_over is not None and 0.0 < b.first_over - b.tau <= 2e-3
    at, over = run_points(seed_sys, [dataclasses.replace(p, tau=b.tau), dataclasses.replace(p, tau=b.first_over)],
                          10, 10.0)
    assert at.diverged_fraction <= DIVERGED_LIMIT < over.diverged_fraction
    assert (at.diverged_fraction, over.diverged_fraction) == (b.fraction_at, b.fraction_over)


def test_the_random_h_boundary_brackets_the_limit(seed_sys):
    from study.montecarlo import boundary_h_random

    p = EffectPoint(0.001, 0.0, jitter=0.004, meas_loss=0.05)
    b = boundary_h_random(seed_sys, p, 6, 20.0, 0.001, 0.6, tol=2e-3, n_scan=24)
    assert b.variable == "h" and b.value is not None and 0.0 < b.first_over - b.value <= 2e-3, b
    assert 0.2 < b.value < 0.5  # the deterministic one at tau = 0: 0.4313 s (T = 40 s)
    at, over = run_points(seed_sys, [dataclasses.replace(p, h=b.value), dataclasses.replace(p, h=b.first_over)],
                          6, 20.0)
    assert at.diverged_fraction <= DIVERGED_LIMIT < over.diverged_fraction
    assert b.as_dict()["h"] == b.value and b.as_dict()["tau"] == 0.0


def test_dstr_sweep_with_effect_axes_writes_the_monte_carlo_files(tmp_path):
    r = dstr_main("sweep", "--config", "default", "--h", "0.005,0.01", "--tau", "0", "--jitter", "0,0.004",
                  "--meas-loss", "0,0.1", "--seeds", "4", "--duration", "4", "--out", tmp_path, "--json", "-",
                  "--no-boundaries")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["monte_carlo"] and d["seeds"] == 4 and len(d["points"]) == 8 and d["boundaries"] == []
    row = next(p for p in d["points"] if p["h"] == 0.01 and p["jitter"] == 0.004 and p["meas_loss"] == 0.1)
    assert row["diverged_fraction"] == 0.0 and row["tail_rms_e1"]["ci95"][0] < row["tail_rms_e1"]["mean"]
    assert row["counters_mean"]["meas_lost"] > 0 and row["act_loss"] is None
    assert (tmp_path / "montecarlo.csv").read_text().count("\n") == 9
    assert sorted(p.rsplit("/", 1)[1] for p in d["plots"]) == ["mc_h.png", "mc_heatmap.png", "mc_jitter.png",
                                                              "mc_meas_loss.png"]
    r = dstr_main("sweep", "--h", "0.01", "--tau", "0", "--jitter", "0.004", "--seeds", "2", "--duration", "40",
                  "--out", tmp_path / "b", "--json", "-", "--no-plots")
    assert r.returncode == 0, r.stderr
    kinds = [(b["kind"], b["first_over"] is not None) for b in json.loads(r.stdout)["boundaries"]]
    assert kinds == [("tau_random", True), ("h_random", True)], kinds
    assert "tau boundary at h = 10 ms (jitter 0.004)" in r.stderr and "h boundary at tau = 0 ms" in r.stderr
    bad = dstr_main("sweep", "--meas-loss", "1.5", "--duration", "4", "--out", tmp_path)
    assert bad.returncode == 2 and "--meas-loss: sweep.meas_loss values must be in [0, 1]" in bad.stderr, bad.stderr
    bad = dstr_main("sweep", "--seeds", "0", "--duration", "4", "--out", tmp_path)
    assert bad.returncode == 2 and "sweep.seeds must be in 1..100,000" in bad.stderr, bad.stderr


def test_a_dask_cluster_gives_the_local_numbers_bit_for_bit(seed_sys):
    """Two worker processes, one task per block of lanes."""
    distributed = pytest.importorskip("dask.distributed")
    from study.distributed import dask_runner

    pts = grid_points([0.005, 0.01], [0.0, 0.004], [0.0, 0.003], [0.0, 0.05])
    local = run_points(seed_sys, pts, 6, 4.0, lanes_per_batch=16)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        runner, client = dask_runner(seed_sys, cluster.scheduler_address, 4.0)
        try:
            remote = run_points(seed_sys, pts, 6, 4.0, lanes_per_batch=16, runner=runner)
            workers = len(client.scheduler_info()["workers"])
        finally:
            client.close()
    assert workers == 2
    assert [s.as_dict() for s in remote] == [s.as_dict() for s in local]
