"""The robust adaptive laws: each derivation of docs/robust_laws.md checked on real trajectories,
and the plain law's failure modes (drift, Rohrs, the wrong sign of b) shown with numbers.

Figures quoted in comments are what `python bench/robust_laws.py` prints; the assertions state
bounds derived from the config and the theory, with the margins named.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.kernel import build_coefficients
from dstr.config import ConfigError, config_from_dict, config_to_dict, load_config
from study.continuous import simulate_continuous
from study.robust import drift_config, one_step_remainders, residual_bound, sigma_envelope, window_max_norm
from study.sampled import run_single
from study.system import build_system
from tests.test_effects import SEED_THETA_FINAL

pytestmark = pytest.mark.xdist_group("effects")  # the drift runs compile the effects lane


def _theta(r):
    return np.c_[r.col("th1"), r.col("th2"), r.col("thr")]


@pytest.fixture(scope="module")
def ivp_runs(seed_cfg):
    """The continuous seed loop (ideal: no disturbance), solve_ivp at rtol 1e-10, per law."""
    return {law: (build_system(seed_cfg, law=law),
                  simulate_continuous(build_system(seed_cfg, law=law), "ivp", duration=40.0, dt=0.01))
            for law in ("sigma", "e_mod", "switching_sigma", "projection")}


def test_plain_law_in_the_law_tables_config_is_the_seed_law(seed_cfg):
    """The law tables in configs/default.toml change nothing: law = plain is the seed's kernel."""
    c = build_coefficients(build_system(seed_cfg).design, 0.001)
    assert list(c[19:22]) == [0.0, 0.0, 0.0]
    r = run_single(build_system(seed_cfg))
    # the same numbers, bit for bit, as a config that has no law tables at all
    bare = config_to_dict(seed_cfg)
    bare["adaptation"] = {k: v for k, v in bare["adaptation"].items() if not isinstance(v, dict)}
    assert run_single(build_system(config_from_dict(bare))).metrics == r.metrics
    # and the seed's figures (docs/sampled_data.md); the last bits follow the host's libm
    assert r.metrics.theta_final == pytest.approx(SEED_THETA_FINAL, rel=1e-12)


def test_sigma_stays_inside_its_exponential_envelope(ivp_runs):
    sys_, tr = ivp_runs["sigma"]
    env = sigma_envelope(sys_, sys_.design.law.sigma, tr.V[0], tr.t)
    assert np.all(tr.V <= env * (1.0 + 1e-9) + 1e-12), float(np.max(tr.V / env))
    # and it costs tracking: the gains settle away from theta* (biased toward 0)
    assert np.linalg.norm(tr.theta[-1]) < 0.8 * np.linalg.norm(sys_.theta_star)


def test_e_mod_stays_below_its_residual_bound(ivp_runs):
    sys_, tr = ivp_runs["e_mod"]
    rb = residual_bound(sys_, sys_.design.law, 0.0, tr.V[0])
    assert tr.V.max() <= max(tr.V[0], rb.V_bar) * (1.0 + 1e-9)


@pytest.mark.parametrize("law", ["switching_sigma", "projection"])
def test_switching_sigma_and_projection_keep_the_plain_laws_descent(ivp_runs, law):
    """With m0 (th_max) >= |theta*|, V' <= -e'Qe as for the plain law: V never rises."""
    sys_, tr = ivp_runs[law]
    assert np.linalg.norm(sys_.theta_star) <= 4.0
    assert np.all(np.diff(tr.V) <= 1e-9 * tr.V[0]), float(np.diff(tr.V).max())


@pytest.mark.parametrize("h", [0.001, 0.002, 0.005, 0.01, 0.02, 0.05])
def test_projection_bound_holds_exactly_at_every_sample(h):
    """Rohrs' loop pushes the gains out; projected, |theta_k| <= th_max at every sample, exactly."""
    cfg = load_config("rohrs")
    d = config_to_dict(cfg)
    d["adaptation"]["law"] = "projection"
    d["simulation"].update(h=h, duration=30.0)
    sys_ = build_system(config_from_dict(d))
    r = run_single(sys_)
    n = np.sqrt(np.sum(_theta(r) ** 2, axis=1))
    th_max = sys_.design.law.th_max
    assert not r.metrics.diverged
    assert n.max() <= th_max
    assert n.max() > th_max * (1.0 - 1e-6)  # the projection acted


@pytest.mark.parametrize("on,width", [("s", 0.01), ("e", 0.05)])
def test_dead_zone_moves_no_gain_inside_the_zone(seed_cfg, on, width):
    d = config_to_dict(seed_cfg)
    d["adaptation"]["law"] = "dead_zone"
    d["adaptation"]["dead_zone"] = {"on": on, "width": width}
    sys_ = build_system(config_from_dict(d))
    r = run_single(sys_)
    e1, e2 = r.col("y1") - r.col("xm1"), r.col("y2") - r.col("xm2")
    PB = sys_.design.PB
    inside = (np.abs(e1 * PB[0] + e2 * PB[1]) <= width) if on == "s" else (e1 * e1 + e2 * e2 <= width * width)
    th = _theta(r)
    moved = np.any(th[1:] != th[:-1], axis=1)
    assert inside[:-1].sum() > 1000 and (~inside[:-1]).sum() > 1000  # both cases occur
    assert not np.any(moved & inside[:-1])
    assert np.all(moved[~inside[:-1]])


def test_normalised_law_rises_by_its_continuous_cross_term_not_by_the_sampled_remainder(seed_cfg):
    """Under V the normalised law is no descent law even in continuous time:
    V' = -e'Qe + 2 b s th~'phi phi'phi / (1 + phi'phi). Its one-step remainder R_k = dV_k + h e'Qe
    is therefore O(h) (halves with h), the plain law's O(h^2) (quarters with h); less h times the
    cross term, what is left is O(h^2) again. Measured: mean |R| 6.6e-4 vs plain 6.4e-6 at h = 10 ms."""
    from dstr.config import with_overrides

    def remainders(h, law):
        sys_ = build_system(with_overrides(seed_cfg, h=h), law=law)
        R, cross = one_step_remainders(sys_, run_single(sys_))
        return np.abs(R).mean(), np.abs(R - cross).mean()

    p10, _ = remainders(0.01, "plain")
    p5, _ = remainders(0.005, "plain")
    n10, c10 = remainders(0.01, "normalised")
    n5, c5 = remainders(0.005, "normalised")
    assert 3.5 < p10 / p5 < 4.5          # O(h^2)
    assert 1.8 < n10 / n5 < 2.2          # O(h)
    assert 3.5 < c10 / c5 < 4.5          # the cross term removed: O(h^2)
    assert n10 > 50.0 * p10 and c10 < 3.0 * p10


@pytest.fixture(scope="module")
def drift(seed_cfg):
    """2,000 s of a step command at h = 5 ms with sensor noise and with an input disturbance."""
    out = {}
    for kind in ("noise", "disturbance"):
        for law in ("plain", "sigma", "e_mod", "projection", "switching_sigma"):
            cfg = drift_config(seed_cfg, kind, law)
            sys_ = build_system(cfg)
            r = run_single(sys_)
            out[kind, law] = (sys_, r, window_max_norm(r.col("t"), _theta(r)))
    return out


@pytest.mark.parametrize("kind", ["noise", "disturbance"])
def test_the_plain_laws_gains_drift_and_the_robust_laws_stay_bounded(drift, kind):
    _, r, (starts, mx) = drift[kind, "plain"]
    assert not r.metrics.diverged
    # measured: |theta| 1.4 -> 11.1 (noise), 3.2 -> 11.5 (disturbance) over 2,000 s, still rising
    rate = (mx[-1] - mx[len(mx) // 2]) / (starts[-1] - starts[len(mx) // 2])
    assert mx[-1] > 2.5 * np.linalg.norm(drift[kind, "plain"][0].theta_star) and rate > 1e-3, (mx, rate)
    for law in ("sigma", "e_mod", "projection", "switching_sigma"):
        sys_, r, (starts, mx) = drift[kind, law]
        assert not r.metrics.diverged, law
        assert mx[-1] <= 1.01 * mx[len(mx) // 2], (law, mx)  # no growth over the second half
        if law == "projection":
            assert mx.max() <= sys_.design.law.th_max
        if kind == "disturbance":
            rb = residual_bound(sys_, sys_.design.law, 0.5, float(r.col("V")[0]))
            assert mx.max() <= rb.theta_max, (law, mx.max(), rb)


def test_rohrs_example_diverges_under_the_plain_law_and_robust_laws_stay_bounded():
    cfg = load_config("rohrs")
    res = {law: run_single(build_system(cfg, law=law)) for law in ("plain", "sigma", "e_mod", "projection",
                                                                    "switching_sigma")}
    assert res["plain"].metrics.diverged and res["plain"].metrics.steps < 25_000  # at t = 21.7 s
    bounded = [law for law, r in res.items() if law != "plain" and not r.metrics.diverged]
    assert len(bounded) >= 2, bounded
    # the cost: tracking; projection and switching sigma keep the gains near theta*, sigma and
    # e-mod pull them to ~0 and track worse (measured tail RMS 0.085, 0.17 vs 0.23, 0.18)
    rms = {law: res[law].metrics.tail_rms_e1 for law in bounded}
    assert rms["projection"] < rms["sigma"], rms


def test_the_wrong_sign_of_b_makes_v_rise_and_the_loop_diverge(seed_cfg):
    """Seed problem 4: told sgn(b) = -1, the update adds the cross term instead of cancelling it
    (V' = -e'Qe + 4 b s th~'phi): a structural failure, not a tuning one."""
    d = config_to_dict(seed_cfg)
    d["adaptation"]["sgn_b"] = -1
    r = run_single(build_system(config_from_dict(d)))
    V = r.col("V")
    assert r.metrics.diverged
    assert (np.diff(V) > 0).mean() > 0.5 and V[-1] > 1e6 * V[0]
    # the same loop told the right sign is the seed's
    assert not run_single(build_system(seed_cfg)).metrics.diverged


@pytest.mark.parametrize("table,msg", [
    (dict(law="sigma", sigma={"sigma": 0.0}), "adaptation.sigma.sigma must be finite and > 0"),
    (dict(law="sigma", sigma={"sigma": -1.0}), "adaptation.sigma.sigma must be finite and > 0"),
    (dict(law="switching_sigma", switching_sigma={"sigma": 0.5, "m0": 0.0}),
     "adaptation.switching_sigma.m0 must be finite and > 0"),
    (dict(law="e_mod", e_mod={"mu": float("inf")}), "adaptation.e_mod.mu must be a finite number"),
    (dict(law="e_mod", e_mod={"mu": 0.0}), "adaptation.e_mod.mu must be finite and > 0"),
    (dict(law="projection", projection={"th_max": 0.5}, theta0=[1.0, 0.0, 0.0]),
     "adaptation.projection.th_max = 0.5 is below |adaptation.theta0| = 1"),
    (dict(law="dead_zone", dead_zone={"on": "s", "width": -0.1}), "adaptation.dead_zone.width must be"),
    (dict(law="dead_zone", dead_zone={"on": "x", "width": 0.1}), "adaptation.dead_zone.on must be"),
    (dict(law="leaky"), "adaptation.law must be one of plain, normalised"),
    (dict(law="sigma", normalise=True), "adaptation.normalise = true is law = \"normalised\""),
    (dict(sgn_b=2), "adaptation.sgn_b must be 0"),
])
def test_bad_law_parameters_name_the_key(seed_cfg, table, msg):
    from dstr.config import validate

    d = config_to_dict(seed_cfg)
    d["adaptation"].update(table)
    with pytest.raises(ConfigError, match=msg.replace("(", r"\(").replace("|", r"\|")):
        validate(config_from_dict(d))


def test_normalise_true_is_law_normalised(seed_cfg):
    d = config_to_dict(seed_cfg)
    d["adaptation"]["normalise"] = True
    a = build_system(config_from_dict(d))
    b = build_system(dataclasses.replace(seed_cfg, adaptation=dataclasses.replace(seed_cfg.adaptation,
                                                                                  law="normalised")))
    assert a.design.law == b.design.law and a.design.law.name == "normalised"
    assert run_single(a).metrics.theta_final == run_single(b).metrics.theta_final
