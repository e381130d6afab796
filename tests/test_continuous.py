"""The continuous theorem reproduced (seed sections 6, 7, 9)."""

import dataclasses

import numpy as np
import pytest

from dstr.config import CommandConfig
from study.continuous import CSV_HEADER, simulate_continuous
from study.system import build_system
from tests.conftest import replace_sim

SEED_FINAL = np.array([-0.96011436, -0.70010735, 1.94714091])
SEED_TAIL_RMS = 0.066983942
SEED_THETA_STAR = np.array([-1.7142857, -1.5, 2.8571429])


@pytest.fixture(scope="module")
def rk4(seed_sys):
    return simulate_continuous(seed_sys, "rk4")


@pytest.fixture(scope="module")
def ivp(seed_sys):
    return simulate_continuous(seed_sys, "ivp", with_energy=True)


def test_theta_star(seed_sys):
    np.testing.assert_allclose(seed_sys.theta_star, SEED_THETA_STAR, atol=5e-8, err_msg="theta*")


def test_rk4_reproduces_seed_figures(rk4):
    m = rk4.metrics
    # The seed prints 8 decimals; our values round to them (|diff| <= 5e-9 < 1e-8).
    np.testing.assert_allclose(m.theta_final, SEED_FINAL, rtol=0, atol=1e-8, err_msg="final gains")
    assert abs(m.tail_rms_e1 - SEED_TAIL_RMS) < 1e-8, m.tail_rms_e1
    assert m.max_dV <= 0.0, m.max_dV
    assert m.steps == 40001


def test_ivp_agrees_with_rk4_everywhere(rk4, ivp):
    a = np.column_stack([rk4.x, rk4.xm, rk4.theta])
    b = np.column_stack([ivp.x, ivp.xm, ivp.theta])
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-6, err_msg="solve_ivp vs RK4, states at samples")
    assert np.abs(a - b).max() < 1e-8  # measured 5.4e-10


def test_energy_balance(ivp, seed_sys):
    """V(0) - V(T) = int_0^T e'Qe dt (seed section 6, step 2)."""
    lhs = ivp.V[0] - ivp.V[-1]
    rhs = ivp.extra["int_eQe"][-1]
    assert abs(lhs - rhs) / rhs < 1e-6, (lhs, rhs)
    # and along the way, at every sample
    np.testing.assert_allclose(ivp.V[0] - ivp.V, ivp.extra["int_eQe"], rtol=0, atol=1e-8, err_msg="energy")


@pytest.fixture(scope="module")
def long_multisine(seed_cfg):
    sys_ = build_system(replace_sim(seed_cfg, duration=400.0))
    return sys_, simulate_continuous(sys_, "rk4")


def _window_rms(tr, t_end, width=20.0, dt=0.001):
    k1 = int(round(t_end / dt))
    k0 = int(round((t_end - width) / dt))
    return float(np.sqrt(np.mean(tr.e[k0 : k1 + 1, 0] ** 2)))


def test_barbalat_tail_rms_keeps_falling(long_multisine):
    _, tr = long_multisine
    rms = [_window_rms(tr, T) for T in (40, 100, 200, 300, 400)]
    # measured: 0.0876, 0.0314, 0.0139, 0.0072, 0.0041
    assert all(b < a for a, b in zip(rms, rms[1:])), rms
    assert rms[-1] < 0.006 and rms[0] / rms[-1] > 15, rms


def test_persistent_excitation_gains_converge(long_multisine):
    sys_, tr = long_multisine
    err = [float(np.linalg.norm(tr.theta[int(round(T / 0.001))] - sys_.theta_star)) for T in (40, 100, 200, 400)]
    # measured: 1.427, 0.832, 0.425, 0.146
    assert all(b < a for a, b in zip(err, err[1:])), err
    assert err[-1] < 0.2 and err[0] > 1.2, err


def test_step_command_tracks_but_gains_do_not_converge(seed_cfg):
    cfg = dataclasses.replace(replace_sim(seed_cfg, duration=200.0), command=CommandConfig(kind="step", amplitude=1.0))
    sys_ = build_system(cfg)
    tr = simulate_continuous(sys_, "rk4")
    tail = np.abs(tr.e[-20000:]).max()
    gain_err = float(np.linalg.norm(tr.theta[-1] - sys_.theta_star))
    # measured: max |e| over the last 20 s 1.4e-13; ||theta - theta*|| = 2.991
    assert tail < 1e-9, tail
    assert gain_err > 2.5, gain_err


def test_csv_header_is_the_seeds(tmp_path, seed_sys, rk4):
    from study.continuous import write_seed_csv

    p = tmp_path / "c.csv"
    write_seed_csv(p, rk4)
    lines = p.read_text().splitlines()
    assert lines[0] == "t,r,x1,x2,xm1,xm2,e1,e2,theta1_hat,theta2_hat,theta_r_hat,u,V,Vdot_theory"
    assert len(lines) == 40002
    row = np.array(lines[-1].split(","), dtype=float)
    np.testing.assert_allclose(row[8:11], SEED_FINAL, atol=1e-8, err_msg="last CSV row gains")
    assert CSV_HEADER == lines[0]


def test_command_generators_are_bounded():
    from controller.command import Command

    t = np.linspace(0, 100, 20001)
    for c in (Command(), Command(kind="step", amplitude=2.0, t0=1.0), Command(kind="square", amplitude=0.5, period=4.0),
              Command(kind="sines", sines=((1.0, 0.3, 0.1), (0.2, 5.0, 0.0)))):
        r = np.array([c(tt) for tt in t[::50]])
        assert np.all(np.abs(r) <= c.bound() + 1e-12), (c.kind, np.abs(r).max(), c.bound())
    assert Command(kind="step", amplitude=2.0, t0=1.0)(0.5) == 0.0
    assert Command(kind="step", amplitude=2.0, t0=1.0)(1.0) == 2.0
    assert Command(kind="square", amplitude=0.5, period=4.0)(1.0) == 0.5
    assert Command(kind="square", amplitude=0.5, period=4.0)(3.0) == -0.5
    assert Command()(1.0) == 0.8 * np.sin(0.5) + 0.5 * np.sin(1.3) + 0.3 * np.sin(2.1)
