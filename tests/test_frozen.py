"""The frozen-gain analysis (study.frozen) against independent simulations of the project's plants.

The simulations step the project's exact plant (:class:`plant_sim.exact.ExactPlant`) and, with
loss, its effects plant (:mod:`plant_sim.augmented`: arrivals, newest wins, the plant holds) with
the loss draws of :mod:`plant_sim.effects`, under the frozen law u_k = theta*_x' x_k (r = 0).
The analysis only shares the ZOH helper with them.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from plant_sim.augmented import NZ_MAX, advance, augment, build_augmented, ring_slots, schedule
from plant_sim.effects import Effects, Loss, effect_coefficients, realise
from plant_sim.exact import ExactPlant, build_plant_coefficients, plant_step, split_delay
from study import frozen as fz
from tests.conftest import ROOT, dstr_main


@pytest.fixture(scope="module")
def loop(seed_sys):
    return fz.frozen_loop(seed_sys)


@pytest.fixture(scope="module")
def h_bound(loop):
    return fz.boundary_h(loop, 0.0)


@pytest.fixture(scope="module")
def tau_bound(loop):
    return fz.boundary_tau(loop, 0.01)


def _norms_exact(seed_sys, loop, h, tau, N):
    """|x_k|, k = 0..N, of the frozen loop on the project's exact plant."""
    p = ExactPlant(seed_sys.plant, h, tau, seed_sys.cfg.plant.x0)
    k1, k2 = (float(v) for v in loop.K)
    out = np.empty(N + 1)
    out[0] = math.hypot(*p.x)
    for k in range(N):
        p.step(k1 * p.x[0] + k2 * p.x[1])
        out[k + 1] = math.hypot(*p.x)
    return out


def _lossy_runs(seed_sys, loop, h, tau, p_meas, p_act, seeds, N):
    """x_k (seeds, N + 1, 2) of the frozen loop on the project's effects plant with seeded loss:
    a lost measurement sends nothing, a lost actuation is never scheduled (DESIGN's rule)."""
    fx0 = Effects(meas_loss=Loss(p=p_meas), act_loss=Loss(p=p_act))
    ap = augment(seed_sys.plant, fx0, seed_sys.cfg.plant.x0)
    apc, table = build_augmented(ap, h, tau, False)
    m_lo, m_hi, W = ring_slots(h, tau, 0.0)
    ec = effect_coefficients(fx0)
    k1, k2 = (float(v) for v in loop.K)
    out = np.empty((len(seeds), N + 1, 2))
    for i, seed in enumerate(seeds):
        lost = realise(Effects(seed=seed, meas_loss=Loss(p=p_meas), act_loss=Loss(p=p_act)), N + 1)
        ml, al = lost.meas_lost.tolist(), lost.act_lost.tolist()
        ring = np.zeros((W, 4))
        ring[:, 3] = -1.0
        aps = np.array([0.0, -1.0, 0.0])
        ev, tmp = np.zeros((W, 2)), np.zeros(3 * NZ_MAX)
        z = ap.z0.copy()
        out[i, 0] = z[:2]
        for k in range(N):
            if ml[k] == 0.0:
                u = k1 * z[0] + k2 * z[1]
                if al[k] == 0.0:
                    schedule(apc, ec, ring, k, u, 0.0)
            advance(apc, table, z, ring, aps, k, m_lo, m_hi, ev, tmp)
            out[i, k + 1] = z[:2]
    return out


def _z0(seed_sys, h, tau):
    m, _ = split_delay(tau, h)
    z = np.zeros(3 + m)
    z[:2] = seed_sys.cfg.plant.x0
    return z


# --------------------------------------------------------------------------- the lifted matrix


@pytest.mark.parametrize("h, tau", [(0.01, 0.0037), (0.01, 0.0537), (0.02, 0.06), (0.01, 0.255)],
                         ids=["fractional", "5.37-samples", "3-samples", "25.5-samples"])
def test_lifted_one_step_equals_exact_plant_step(seed_sys, loop, h, tau):
    pc, m = build_plant_coefficients(seed_sys.plant, h, tau)
    A = fz.lifted_matrix(loop, h, tau)
    assert A.shape == (3 + m, 3 + m)
    rng = np.random.default_rng(7)
    L = m + 2
    for _ in range(5):
        z = rng.standard_normal(3 + m)
        k = 40  # past the start, so every slot of the delay line is a real input
        line = np.zeros(L)
        for j in range(1, m + 2):  # z holds v_{k-1} .. v_{k-m-1}
            line[(k - j) % L] = z[1 + j]
        x = z[:2].copy()
        u = float(loop.K @ x)
        plant_step(pc, x, line, k, m, u)
        z1 = A @ z
        np.testing.assert_allclose(z1[:2], x, rtol=0, atol=1e-12 * (1 + np.abs(z).max()))
        assert z1[2] == pytest.approx(line[k % L], abs=1e-12)  # v_k = u_k
        for j in range(1, m + 1):  # the line shifted
            assert z1[2 + j] == line[(k - j) % L]


@pytest.mark.parametrize("h, tau, p_meas, p_act", [(0.2, 0.3, 0.3, 0.2), (0.01, 0.0537, 0.4, 0.0),
                                                   (0.05, 0.0, 0.0, 0.5)])
def test_modes_follow_the_effects_plant_under_loss(seed_sys, loop, h, tau, p_meas, p_act):
    # tau >= h: a lost actuation k leaves the plant on v_{k-1}, the newest delivered one
    N = 60
    x = _lossy_runs(seed_sys, loop, h, tau, p_meas, p_act, [3], N)[0]
    lost = realise(Effects(seed=3, meas_loss=Loss(p=p_meas), act_loss=Loss(p=p_act)), N + 1)
    As, Ah = fz.lifted_matrices(loop, h, tau)
    z = _z0(seed_sys, h, tau)
    held = 0
    for k in range(N):
        delivered = lost.meas_lost[k] == 0.0 and lost.act_lost[k] == 0.0
        held += not delivered
        z = (As if delivered else Ah) @ z
        np.testing.assert_allclose(z[:2], x[k + 1], rtol=0, atol=1e-12 * (1 + np.abs(x[: k + 2]).max()))
    assert 5 < held < N - 5


def test_spectral_radius_is_the_closed_loop_at_tau_zero(loop):
    from controller.zoh import zoh

    for h in (0.001, 0.1, 0.5, 1.0):
        Phi, G = zoh(loop.A, loop.Bb, h)
        assert fz.spectral_radius(loop, h) == pytest.approx(max(abs(np.linalg.eigvals(Phi + np.outer(G, loop.K)))),
                                                            rel=1e-13)


# --------------------------------------------------------------------------- boundaries


def test_h_boundary_is_a_root_and_an_interval(loop, h_bound):
    b = h_bound
    assert b.value is not None and 0.5 < b.value < 1.5
    assert b.interval and b.rho_at_value == pytest.approx(1.0, abs=1e-12)
    assert fz.spectral_radius(loop, b.value - 1e-9) < 1.0 < fz.spectral_radius(loop, b.value + 1e-9)
    # the critical eigenvalue is real, -1: the frozen loop over-corrects, alternating every sample
    assert b.extra["eigenvalue"] == pytest.approx([-1.0, 0.0], abs=1e-9)
    assert b.extra["omega"] == pytest.approx(math.pi / b.value)
    assert all(fz.spectral_radius(loop, h) < 1.0 for h in np.linspace(1e-3, b.value - 1e-6, 40))


def test_tau_boundary_is_a_root_and_an_interval(loop, tau_bound):
    b = tau_bound
    assert b.value is not None and b.value > 0.01  # several samples of delay: the lifting is exercised
    assert b.interval and b.rho_at_value == pytest.approx(1.0, abs=1e-12)
    assert abs(b.extra["eigenvalue"][1]) > 1e-3  # a complex pair: a growing oscillation
    assert fz.spectral_radius(loop, 0.01, b.value - 1e-9) < 1.0 < fz.spectral_radius(loop, 0.01, b.value + 1e-9)


@pytest.mark.parametrize("f", [0.98, 1.02])
def test_exact_plant_decays_below_and_grows_above_h_boundary(seed_sys, loop, h_bound, f):
    h = f * h_bound.value
    N = 600
    n = _norms_exact(seed_sys, loop, h, 0.0, N)
    # per-sample growth over the second half, from window maxima (the critical pair is complex)
    w = 50
    rate = math.exp((math.log(n[-w:].max()) - math.log(n[N // 2 - w: N // 2].max())) / (N - N // 2))
    rho = fz.spectral_radius(loop, h)
    assert rate == pytest.approx(rho, abs=2e-3)
    assert (n[-w:].max() < 1e-3 * n[0]) if f < 1 else (n[-w:].max() > 1e3 * n[0])


@pytest.mark.parametrize("f", [0.98, 1.02])
def test_exact_plant_decays_below_and_grows_above_tau_boundary(seed_sys, loop, tau_bound, f):
    tau = f * tau_bound.value
    N = 6000
    n = _norms_exact(seed_sys, loop, 0.01, tau, N)
    w = 500
    rate = math.exp((math.log(n[-w:].max()) - math.log(n[N // 2 - w: N // 2].max())) / (N - N // 2))
    rho = fz.spectral_radius(loop, 0.01, tau)
    assert rate == pytest.approx(rho, abs=2e-5)
    assert (rate < 1.0 and n[-w:].max() < 0.5 * n[0]) if f < 1 else (rate > 1.0 and n[-w:].max() > 1.5 * n[0])


def test_boundary_h_reports_a_stable_set_that_is_not_an_interval(loop):
    # frozen at theta_x = (-1, -3) the loop loses stability near 0.47 s and regains it for large h
    # (there the loop's DC gain K (-A^-1 B b) = -0.875 has modulus < 1); the first crossing is reported
    gains = loop.with_gains([-1.0, -3.0])
    b = fz.boundary_h(gains, 0.0)
    assert b.value is not None and 0.4 < b.value < 0.6
    assert b.stable_at_start and b.islands and not b.interval
    lo, hi = b.islands[0]
    assert lo > b.value and all(fz.spectral_radius(gains, h) < 1.0 for h in np.linspace(lo, hi, 5))
    assert fz.spectral_radius(gains, 0.5 * (b.value + lo)) > 1.0


# --------------------------------------------------------------------------- mean-square stability


@pytest.mark.parametrize("h, tau, p", [(0.01, 0.0, 0.3), (0.01, 0.025, 0.5), (0.05, 0.12, 0.2), (0.2, 0.3, 0.6),
                                       (0.5, 0.0, 0.9)])
def test_ms_spectral_radius_equals_the_kronecker_sum(loop, h, tau, p):
    T = fz.ms_operator(loop, h, tau, p, 0.0)
    dense = max(abs(np.linalg.eigvals(T)))
    assert fz.ms_spectral_radius(loop, h, tau, p, 0.0) == pytest.approx(dense, rel=1e-10)
    assert (fz.ms_margin(loop, h, tau, p, 0.0) < 1.0) == (dense < 1.0)


def test_ms_limits(loop):
    # no loss: the deterministic radius squared; every frame lost: the held input, rho = 1
    for h, tau in ((0.01, 0.0), (0.2, 0.3)):
        assert fz.ms_spectral_radius(loop, h, tau) == pytest.approx(fz.spectral_radius(loop, h, tau) ** 2, rel=1e-12)
        assert max(abs(np.linalg.eigvals(fz.ms_operator(loop, h, tau, 1.0, 0.0)))) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="probability"):
        fz.ms_spectral_radius(loop, 0.01, 0.0, 1.5, 0.0)


def test_ms_second_moment_matches_monte_carlo(seed_sys, loop):
    # h = 0.2 s, tau = 0.3 s: 1.5 samples of delay, so the held input is not the one acting at t_k
    h, tau, pm, pa, N, S = 0.2, 0.3, 0.3, 0.2, 25, 600
    x = _lossy_runs(seed_sys, loop, h, tau, pm, pa, range(100, 100 + S), N)
    z0 = _z0(seed_sys, h, tau)
    X = fz.ms_second_moment(loop, h, tau, pm, pa, np.outer(z0, z0), N)
    pred = X[:, 0, 0] + X[:, 1, 1]
    sq = (x ** 2).sum(axis=2)
    for k in (5, 10, 15, 25):
        se = sq[:, k].std(ddof=1) / math.sqrt(S)
        assert abs(sq[:, k].mean() - pred[k]) < 5.0 * se + 1e-12, (k, sq[:, k].mean(), pred[k], se)
    # and the recursion is the Kronecker form
    T = fz.ms_operator(loop, h, tau, pm, pa)
    np.testing.assert_allclose((T @ X[3].ravel()).reshape(X[3].shape), X[4], rtol=1e-12, atol=1e-15)


def test_critical_loss_separates_decay_from_growth(seed_sys, loop):
    h, tau = 0.2, 0.3
    c = fz.critical_loss(loop, h, tau, "meas")
    ca = fz.critical_loss(loop, h, tau, "act")
    assert c.value is not None and 0.3 < c.value < 0.9 and c.interval
    assert ca.value == c.value  # frozen gains: only the delivery probability matters
    assert max(abs(np.linalg.eigvals(fz.ms_operator(loop, h, tau, c.value, 0.0)))) == pytest.approx(1.0, abs=1e-9)
    # with the other direction at 0.1, the critical p keeps the same delivery probability
    c2 = fz.critical_loss(loop, h, tau, "act", other=0.1)
    assert (1 - c2.value) * 0.9 == pytest.approx(1 - c.value, abs=1e-9)
    # the second moment itself, just either side (the recursion, over 3000 samples)
    z0 = _z0(seed_sys, h, tau)
    lo = fz.ms_second_moment(loop, h, tau, c.value - 0.005, 0.0, np.outer(z0, z0), 3000)
    hi = fz.ms_second_moment(loop, h, tau, c.value + 0.005, 0.0, np.outer(z0, z0), 3000)
    assert np.trace(lo[-1]) < 1e-3 * np.trace(lo[0]) and np.trace(hi[-1]) > 1e3 * np.trace(hi[0])
    # and the Monte Carlo of the effects plant, well either side
    # (predicted over 60 samples: x 1/1000 at c - 0.2, x 12 at c + 0.2)
    N, S = 60, 300
    for p, grows in ((c.value - 0.2, False), (c.value + 0.2, True)):
        sq = (_lossy_runs(seed_sys, loop, h, tau, p, 0.0, range(S), N) ** 2).sum(axis=2).mean(axis=0)
        late, early = sq[-5:].mean(), sq[:5].mean()
        assert (late > 3 * early) if grows else (late < early / 30), (p, early, late)


def test_critical_loss_at_a_fast_sample_lies_near_one(loop):
    c = fz.critical_loss(loop, 0.001, 0.0, "meas")
    assert 0.99 < c.value < 1.0
    assert c.rho_at_value == pytest.approx(1.0, abs=1e-9)
    assert c.extra["mean_interval"] == pytest.approx(0.001 / (1 - c.value))
    with pytest.raises(ValueError, match="direction"):
        fz.critical_loss(loop, 0.001, 0.0, "both")


# --------------------------------------------------------------------------- the command


def test_cli_analyse_json(loop, h_bound, tau_bound):
    r = dstr_main("analyse", "--config", ROOT / "configs" / "default.toml", "--json", "--no-adaptive")
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert obj["h_boundary"]["frozen"]["value"] == pytest.approx(h_bound.value, abs=1e-9)
    assert obj["tau_boundary"]["frozen"]["value"] == pytest.approx(tau_bound.value, abs=1e-9)
    assert obj["tau_boundary"]["h"] == 0.01 and obj["h_boundary"]["tau"] == 0.0
    cl = obj["critical_loss"]
    assert cl["meas"]["value"] == cl["act"]["value"] == pytest.approx(fz.critical_loss(loop, 0.001, 0.0).value)
    assert obj["h_boundary"]["adaptive"] is None and "--no-adaptive" in obj["adaptive_source"]
    for key in ("h_boundary", "tau_boundary"):
        assert obj[key]["frozen"]["wall_s"] >= 0.0
    # the human table goes to stderr with --json (and is all `dstr analyse` prints without it)
    assert "largest stable h" in r.stderr and f"{h_bound.value:.9f}" in r.stderr and "critical meas loss" in r.stderr


def test_cli_analyse_bad_config_exits_2(tmp_path):
    r = dstr_main("analyse", "--config", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "config error" in r.stderr and r.stdout == ""
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nb = 0.0\n")
    r = dstr_main("analyse", "--config", str(bad), "--json")
    assert r.returncode == 2 and "plant.b" in r.stderr
