"""What the effects do to the plain law, measured: the findings docs/effects.md reports (at the
sizes there, `python bench/effects.py`), asserted here at smaller sizes.

Every run is seeded, so each figure is reproducible exactly; the assertions state the shape of
the result (monotone, a ratio, an exponent) with margins, not the figures themselves.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dstr.config import config_from_dict, config_to_dict, load_config
from plant_sim.effects import Effects, Loss
from study.effect_studies import (command_sweep, jitter_departure, loop_phase_crossover, loss_effect, noise_wander,
                                  tau_boundary_vs_jitter, wander_exponent)
from study.system import build_system
from tests.conftest import ROOT

pytestmark = pytest.mark.xdist_group("effects")

#: a burst model with the same 10 % mean loss as Bernoulli p = 0.1 (bursts of 5.6 frames)
BURSTY = Loss(p_gb=0.02, p_bg=0.18, loss_good=0.0, loss_bad=1.0)


def test_jitter_moves_the_loop_away_from_the_continuous_one_and_the_tau_boundary_down(seed_sys):
    dep = jitter_departure(seed_sys, 0.005, 0.0, [0.0, 0.002, 0.005, 0.01], 8, 40.0)
    means = [d["mean"] for d in dep]
    # measured: 7.33e-3, 9.61e-3, 1.31e-2, 1.86e-2 (20 seeds): about the departure of tau = J / 2
    assert all(b > a for a, b in zip(means, means[1:])), means
    assert means[-1] > 2.0 * means[0]
    b = tau_boundary_vs_jitter(seed_sys, 0.01, [0.0, 0.02, 0.05], 8, 40.0, 1e-3)
    taus = [x["tau"] for x in b]
    # measured (20 seeds): 255.5, 245.0, 233.9 ms
    assert taus[0] > taus[1] > taus[2] and taus[0] - taus[2] > 0.01, taus


def test_loss_raises_the_cost_and_the_diverged_fraction_and_bursts_are_worse(seed_sys):
    rates = [0.0, 0.05, 0.1, 0.2]
    meas = loss_effect(seed_sys, 0.01, 0.0, "meas", [Loss(p=p) for p in rates], 10, 40.0)
    cost = [r["tail_rms_e1"] for r in meas]
    assert all(b > a for a, b in zip(cost, cost[1:])), cost  # measured 0.0654 -> 0.0761 at 20 %
    # near the boundary (255.5 ms at h = 10 ms) a lost actuation holds the old input: more delay
    act = loss_effect(seed_sys, 0.01, 0.255, "act", [Loss(p=p) for p in rates], 10, 40.0)
    frac = [r["diverged_fraction"] for r in act]
    assert frac[0] == 0.0 and frac == sorted(frac) and frac[-1] >= 0.5, frac  # measured 0, 2.5, 82.5, 100 %
    # the same mean rate in bursts: more of the seeds diverge, in both directions
    for direction in ("meas", "act"):
        bern, burst = loss_effect(seed_sys, 0.01, 0.25, direction, [Loss(p=0.1), BURSTY], 20, 40.0)
        assert burst["mean_rate"] == pytest.approx(bern["mean_rate"])
        assert bern["diverged_fraction"] == 0.0 < burst["diverged_fraction"], (direction, bern, burst)


def test_measurement_loss_beyond_the_boundary_stabilises_by_slowing_the_adaptation(seed_sys):
    """Past the loss-free tau boundary, dropping measurements (each one an update not made:
    Gamma is in effect (1 - p) Gamma) brings the seeds back: the fraction falls with the rate."""
    r = loss_effect(seed_sys, 0.01, 0.26, "meas", [Loss(p=p) for p in (0.0, 0.1, 0.3)], 10, 40.0)
    frac = [x["diverged_fraction"] for x in r]
    assert frac[0] == 1.0 and frac[0] > frac[1] > frac[2], frac  # measured 100, 27.5, 0 %


def test_sensor_noise_makes_the_plain_law_s_gains_drift_as_sigma_squared(seed_sys):
    d = config_to_dict(seed_sys.cfg)
    d["command"].update(kind="step", amplitude=1.0, offset=0.0, t0=0.0)  # not exciting: one frequency, zero
    sys_ = build_system(config_from_dict(d))
    w = noise_wander(sys_, 0.01, [0.001, 0.003, 0.01], 3, 2000.0)
    rows = w["rows"]
    assert all(r["diverged"] == 0 for r in rows)
    # measured (8 seeds): 0.0040, 0.036, 0.40 (and 3.6 at sigma = 0.03): noise^2 drives the gradient
    assert 1.8 < wander_exponent(rows) < 2.2, rows
    assert rows[-1]["mean"] > 0.2


def test_the_rohrs_config_diverges_near_the_phase_crossover_and_not_without_the_actuator():
    cfg = load_config(ROOT / "configs" / "rohrs.toml")
    sys_ = build_system(cfg)
    fx = sys_.effects
    w180 = loop_phase_crossover(sys_.theta_star, 1.6, 1.1, 1.4, fx.wa, fx.za)
    assert 9.5 < w180 < 10.5  # 9.99 rad/s

    def at(omega, actuator=True):
        d = config_to_dict(cfg)
        d["command"]["sines"] = [[1.0, omega, 0.0]]
        s = build_system(config_from_dict(d))
        return s if actuator else dataclasses.replace(s, effects=Effects())

    rows = command_sweep(at, [6.0, 8.0], 0.001, 60.0)
    assert not rows[0]["diverged"] and rows[1]["diverged"] and rows[1]["t_diverged"] < 40.0, rows
    (free,) = command_sweep(lambda w: at(w, actuator=False), [8.0], 0.001, 60.0)
    # without the actuator the same command is bounded: the gains head for theta* (within 0.8 at
    # 60 s, within 0.02 at 300 s)
    assert not free["diverged"] and np.max(np.abs(np.subtract(free["theta_final"], sys_.theta_star))) < 1.0, free
