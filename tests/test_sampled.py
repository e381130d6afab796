"""The in-process sampled-data loop: batch == single, lockstep bit-identity, the one-step
analysis of docs/sampled_data.md, the sampled increase of V, h = 1 ms against the continuous
figures, and divergence as a result.

Every band below is centred on the figure measured on the seed config (quoted in the
assertion or the comment) and wide enough for rounding, not for a change in behaviour.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller.command import command_value
from study.continuous import simulate_continuous
from study.sampled import Lane, _command_table, one_step_remainder, run_batch, run_single
from study.sweep import fit_order
from study.system import n_samples

SEED_FINAL = np.array([-0.96011436, -0.70010735, 1.94714091])
SEED_TAIL_RMS = 0.066983942

# Lanes that exercise every path: fractional and multi-sample delays, Gamma scaling,
# an h that does not divide T, and a lane that diverges (h = 0.5 s).
LANES = [Lane(h, tau, g) for h in (0.001, 0.0037, 0.01) for tau in (0.0, 0.0013, 0.023) for g in (1.0, 2.0)]
LANES += [Lane(0.5, 0.0), Lane(0.01, 0.3)]


@pytest.fixture(scope="module")
def singles(seed_sys):
    return [run_single(seed_sys, ln.h, ln.tau, duration=20.0, gamma_scale=ln.gamma_scale) for ln in LANES]


def test_batch_equals_single_bit_for_bit(seed_sys, singles):
    res = run_batch(seed_sys, LANES, duration=20.0)
    for i, (ln, one) in enumerate(zip(LANES, singles)):
        # Identical lane function and identical r_k doubles -> identical numbers.
        assert res.metrics[i] == one.metrics, (ln, res.metrics[i], one.metrics)
        if not one.metrics.diverged:
            # final = [x, xm, theta] at the last sample, columns 2..8 of the record
            last = one.rec[one.metrics.steps - 1, 2:9]
            np.testing.assert_array_equal(res.final[i], last, err_msg=f"final state, {ln}")
    a = np.array([[m.tail_rms_e1, m.max_dV, m.sum_pos_dV, *m.theta_final] for m in res.metrics if not m.diverged])
    b = np.array([[m.metrics.tail_rms_e1, m.metrics.max_dV, m.metrics.sum_pos_dV, *m.metrics.theta_final]
                  for m in singles if not m.metrics.diverged])
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg="batch vs single metrics")
    assert [m.diverged for m in res.metrics] == [s.metrics.diverged for s in singles]
    assert res.metrics[-2].diverged and res.metrics[-1].diverged


def test_batch_with_reference_equals_single(seed_sys):
    """The departure metric too, with lanes sharing and not sharing a reference."""
    rng = np.random.default_rng(3)
    lanes = [Lane(0.002, 0.0), Lane(0.002, 0.004), Lane(0.005, 0.0), Lane(0.005, 0.0, 1.5)]
    erefs = [rng.normal(scale=0.1, size=(n_samples(4.0, h) + 1, 2)) for h in (0.002, 0.005)]
    idx = [0, 0, 1, -1]
    res = run_batch(seed_sys, lanes, duration=4.0, erefs=erefs, ref_index=idx)
    for ln, j, m in zip(lanes, idx, res.metrics):
        one = run_single(seed_sys, ln.h, ln.tau, 4.0, ln.gamma_scale, None if j < 0 else erefs[j]).metrics
        assert m == one, (ln, m, one)
    assert res.metrics[-1].sup_dep_e is None and res.metrics[0].sup_dep_e > 0.0


def test_command_table_is_the_in_loop_command(seed_sys):
    ck, cp = seed_sys.command.compile()
    for h in (0.001, 0.0037, 0.3):
        N = n_samples(40.0, h)
        tab = np.empty(N + 1)
        _command_table(ck, cp, h, N, tab)
        ref = np.array([command_value(ck, cp, k * h) for k in range(N + 1)])
        np.testing.assert_array_equal(tab, ref, err_msg=f"r_k table, h={h}")


def test_python_lockstep_reproduces_run_single_bit_for_bit(seed_sys):
    """The bus processes' path: DirectSTR.step, ExactPlant.step, command_value(k h), one call each."""
    h, tau, T = 0.01, 0.023, 6.0
    ref = run_single(seed_sys, h, tau, T)
    ctl, plant = seed_sys.controller(h), seed_sys.exact_plant(h, tau)
    ck, cp = seed_sys.command.compile()
    N = n_samples(T, h)
    rows = []
    for k in range(N + 1):
        r = command_value(ck, cp, k * h)
        x1, x2 = float(plant.x[0]), float(plant.x[1])
        xm, th = ctl.xm, ctl.theta
        u = ctl.step(x1, x2, r)
        rows.append([k * h, r, x1, x2, xm[0], xm[1], th[0], th[1], th[2], u])
        if k < N:
            plant.step(u)
    np.testing.assert_array_equal(np.array(rows), ref.rec[:, :10], err_msg="lockstep loop vs run_single")


def test_h1ms_against_the_continuous_figures(seed_sys):
    """The sampled loop at h = 1 ms beside `dstr continuous` (RK4, dt = 1 ms) and the seed's print."""
    m = run_single(seed_sys, 0.001, 0.0).metrics
    c = simulate_continuous(seed_sys, "rk4").metrics
    d_seed = np.array(m.theta_final) - SEED_FINAL
    d_cont = np.array(m.theta_final) - np.array(c.theta_final)
    # measured: theta_final - seed = [-3.732e-4, -1.2255e-3, +1.2006e-3]
    np.testing.assert_allclose(d_seed, [-3.732e-4, -1.2255e-3, 1.2006e-3], rtol=0, atol=2e-7,
                               err_msg=f"h=1ms final gains minus the seed's: {d_seed}")
    np.testing.assert_allclose(d_cont, d_seed, rtol=0, atol=1e-8, err_msg="dstr continuous reproduces the seed")
    # measured: tail RMS 0.0668310 vs 0.0669839 (-1.529e-4, -0.23 %)
    assert m.tail_rms_e1 - SEED_TAIL_RMS == pytest.approx(-1.529e-4, abs=2e-7), m.tail_rms_e1
    assert abs(c.tail_rms_e1 - SEED_TAIL_RMS) < 1e-8
    # Both first order in h: the gap is ~1.27 h in theta (the fitted dep_theta coefficient).
    assert 1.1e-3 < np.abs(d_seed).max() < 1.4e-3
    # The sampled V does not increase at h = 1 ms (the theorem's V' <= 0): measured -2.71e-8.
    assert m.max_dV == pytest.approx(-2.7108e-8, rel=1e-3) and c.max_dV < 0.0


def test_diverged_run_is_a_result_not_nan(seed_sys):
    m = run_single(seed_sys, 0.5, 0.0).metrics
    assert m.diverged and m.steps == 32  # measured: |x| passes 1e6 at sample 32 (t = 16 s)
    assert m.tail_rms_e1 is None and m.max_dV is None and m.sum_pos_dV is None and m.VT is None
    json.dumps(m.as_dict(), allow_nan=False)  # no NaN anywhere
    res = run_batch(seed_sys, [Lane(0.5, 0.0), Lane(0.001, 0.0)], duration=40.0)
    assert res.metrics[0] == m and not res.metrics[1].diverged
    json.dumps([x.as_dict() for x in res.metrics], allow_nan=False)


@pytest.mark.parametrize("bad, msg", [(Lane(0.0), "h must be > 0"), (Lane(0.01, -1e-3), "tau must be >= 0"),
                                      (Lane(0.01, 0.0, 0.0), "gamma_scale must be > 0"),
                                      (Lane(float("nan")), "finite")])
def test_bad_lane_is_rejected(seed_sys, bad, msg):
    with pytest.raises(ValueError, match=msg):
        run_batch(seed_sys, [bad], duration=1.0)


# ----------------------------------------------------------------- V and the one-step analysis

ONE_STEP_H = (0.0005, 0.001, 0.01, 0.05, 0.1)
# measured (40 s): max|R_k|/beta_k = 0.704, 0.705, 0.713, 0.760, 0.783; max|R_k|/h^2 = 0.641 ... 0.892


@pytest.fixture(scope="module")
def one_steps(seed_sys):
    return {h: one_step_remainder(seed_sys, run_single(seed_sys, h, 0.0)) for h in ONE_STEP_H}


def test_one_step_identity_is_exact(one_steps):
    """(R) of docs/sampled_data.md equals V_k+1 - V_k + h e'Qe at every sample (measured <= 1.7e-15)."""
    for h, o in one_steps.items():
        err = np.abs(o.R - o.R_identity).max()
        assert err < 1e-13, f"h={h}: identity error {err:.3g}"


def test_one_step_remainder_inside_the_derived_bound(one_steps):
    ratios = {}
    for h, o in one_steps.items():
        assert np.all(np.abs(o.R) <= o.bound), f"h={h}: bound (B) violated at {np.argmax(np.abs(o.R) - o.bound)}"
        assert np.all(o.bound <= o.majorant * (1 + 1e-12)), f"h={h}: (B) above the O(h^2) majorant (C)"
        ratios[h] = o.ratio
    r = np.array([ratios[h] for h in ONE_STEP_H])
    # A real bound, and not a vacuous one: attained to within ~1.4x at its tightest sample.
    np.testing.assert_allclose(r, [0.704, 0.705, 0.713, 0.760, 0.783], rtol=0, atol=0.01,
                               err_msg=f"max|R|/beta per h: {r}")


def test_one_step_remainder_is_second_order(one_steps):
    peak = np.array([np.abs(one_steps[h].R).max() / h**2 for h in ONE_STEP_H])
    np.testing.assert_allclose(peak, [0.641, 0.643, 0.665, 0.766, 0.892], rtol=0.01,
                               err_msg=f"max|R_k|/h^2: {peak}")
    f = fit_order(ONE_STEP_H[:3], [np.abs(one_steps[h].R).max() for h in ONE_STEP_H[:3]])
    assert 1.98 < f.order < 2.03, f  # measured 2.008 over 0.5-10 ms
    # The leading term (L): R_k - h^2 rho_k = O(h^3), measured max 0.620 h^3 for h <= 10 ms.
    for h in ONE_STEP_H[:3]:
        o = one_steps[h]
        c3 = np.abs(o.R - o.leading).max() / h**3
        assert 0.60 < c3 < 0.64, f"h={h}: |R - h^2 rho| / h^3 = {c3:.4f}"


def test_one_step_rejects_what_it_does_not_cover(seed_sys):
    with pytest.raises(ValueError, match="tau = 0"):
        one_step_remainder(seed_sys, run_single(seed_sys, 0.01, 0.005, 2.0))
    with pytest.raises(ValueError, match="diverge"):
        one_step_remainder(seed_sys, run_single(seed_sys, 0.5, 0.0))


def test_max_dV_nonpositive_for_small_h_and_growing_where_positive(seed_sys):
    small = (0.0005, 0.001, 0.002, 0.003)
    # From twice the sign change (h_V = 3.869 ms, tests/test_sweep.py) to 100 ms, the
    # window `dstr sweep` fits over on configs/sweep.toml's grid.
    large = (0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1)
    res = run_batch(seed_sys, [Lane(h) for h in small + large], duration=40.0)
    dv = np.array([m.max_dV for m in res.metrics])
    assert np.all(dv[: len(small)] <= 0.0), f"max dV at h={small}: {dv[:len(small)]}"  # measured -1.6e-8 .. -3.5e-8
    pos = dv[len(small):]
    assert np.all(pos > 0.0) and np.all(np.diff(pos) > 0.0), f"max dV at h={large}: {pos}"
    f = fit_order(large, pos, "max_dV")
    # measured 2.187 (local slopes 2.43, 2.22, 2.08, 2.09, 1.94, 3.07); the O(h^2) remainder
    # predicts 2 once the -h e'Qe term is negligible.
    assert 2.12 < f.order < 2.26, f
    assert math.isclose(pos[0], 5.7009e-7, rel_tol=1e-3), pos[0]  # h = 10 ms
