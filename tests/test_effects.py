"""Network, sensor and plant effects in process: the seeded draws, the exact augmented plant
against solve_ivp, newest-wins arrivals, the lost-measurement rule, traces, and the config.

Bands on random quantities are derived from the sample sizes (a multiple of the standard
error), not tuned to one draw.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controller.zoh import zoh
from dstr.config import ConfigError, load_config
from plant_sim.augmented import _gamma, augment, build_augmented
from plant_sim.effects import Effects, Loss, Trace, realise
from plant_sim.trace_file import read_trace, write_trace
from study.sampled import REC_COLUMNS, Lane, run_batch, run_single
from tests.conftest import ALL_EFFECTS, ROOT, dstr_main

pytestmark = pytest.mark.xdist_group("effects")  # one worker compiles the effects lanes

COL = {c: i for i, c in enumerate(REC_COLUMNS)}

ALL = ALL_EFFECTS  # every effect at once, on the seed plant


def _with(sys, fx=None, trace=None):
    return dataclasses.replace(sys, effects=fx if fx is not None else sys.effects, trace=trace)


# --- no effects, and a trace of zeros: the plain loop, bit for bit --------------------------------

@pytest.mark.parametrize("tau", [0.0, 0.0025, 0.003])
def test_a_trace_of_zeros_is_the_plain_loop_bit_for_bit(seed_sys, tau):
    assert not seed_sys.effects.any() and seed_sys.trace is None  # the seed config has no effect
    plain = run_single(seed_sys, tau=tau, duration=8.0)
    n = plain.rec.shape[0]
    zeros = Trace(jitter_s=np.zeros(n), meas_lost=np.zeros(n), act_lost=np.zeros(n), noise=np.zeros((n, 2)))
    fx = run_single(_with(seed_sys, trace=zeros), tau=tau, duration=8.0)
    assert np.array_equal(fx.rec, plain.rec, equal_nan=True)
    assert fx.metrics == plain.metrics and fx.counters == {"meas_lost": 0, "act_lost": 0, "stale": 0}
    # the batch through the effects lane, beside lanes with effects: the same numbers
    res = run_batch(_with(seed_sys, trace=zeros), [Lane(0.001, tau), Lane(0.001, tau, effects=ALL)], duration=8.0)
    assert res.metrics[0] == plain.metrics


#: The final gains docs/sampled_data.md gives for h = 1 ms. Bit-identity between code paths is
#: asserted with ``==`` run against run; across hosts the last bits follow the CPU's libm (glibc
#: picks its exp and sin by CPU features), so a figure from the docs is compared at rel 1e-12.
SEED_THETA_FINAL = [-0.9604875642273119, -0.7013328805628418, 1.9483415699785298]


def test_the_seed_config_keeps_its_figures(seed_sys):
    r = run_single(seed_sys)
    # the figures docs/sampled_data.md gives for h = 1 ms (the effects lane is not in this path)
    assert r.metrics.theta_final == pytest.approx(SEED_THETA_FINAL, rel=1e-12)
    assert r.metrics.tail_rms_e1 == pytest.approx(0.066830965, abs=5e-10)


# --- the seeded draws -------------------------------------------------------------------------------

def test_draws_follow_their_distributions_and_the_seed():
    n = 200_000
    fx = Effects(seed=11, jitter_max=0.004, meas_loss=Loss(p=0.1),
                 act_loss=Loss(p_gb=0.01, p_bg=0.1, loss_good=0.01, loss_bad=0.9), noise_sigma=(0.5, 2.0))
    R = realise(fx, n)
    # jitter: U[0, J)
    assert R.jitter_s.min() >= 0.0 and R.jitter_s.max() < 0.004
    assert abs(R.jitter_s.mean() - 0.002) < 5 * 0.004 / math.sqrt(12 * n)
    # Bernoulli: the rate within 5 standard errors
    assert abs(R.meas_lost.mean() - 0.1) < 5 * math.sqrt(0.1 * 0.9 / n)
    # Gilbert-Elliott: the stationary rate (bursts of mean 10 frames: ~n / 20 independent blocks)
    ge = fx.act_loss
    assert ge.mean_rate == pytest.approx((1 - 0.01 / 0.11) * 0.01 + (0.01 / 0.11) * 0.9)
    assert abs(R.act_lost.mean() - ge.mean_rate) < 5 * math.sqrt(ge.mean_rate * (1 - ge.mean_rate) / (n / 20))
    # ... and bursty: a loss follows a loss far more often than the mean rate (Bernoulli: equal)
    a = R.act_lost
    after = a[1:][a[:-1] == 1.0].mean()
    m = R.meas_lost
    after_b = m[1:][m[:-1] == 1.0].mean()
    assert after > 0.6 and abs(after_b - 0.1) < 5 * math.sqrt(0.09 / (0.1 * n)), (after, after_b)
    # noise: Gaussian, per-state sigma, independent components
    assert R.noise.mean(axis=0) == pytest.approx([0.0, 0.0], abs=5 * 2.0 / math.sqrt(n))
    assert R.noise.std(axis=0) == pytest.approx([0.5, 2.0], rel=5 / math.sqrt(2 * n))
    assert abs(np.corrcoef(R.noise.T)[0, 1]) < 5 / math.sqrt(n)
    assert abs(float(np.mean(np.abs(R.noise[:, 0]) < 0.5)) - 0.6827) < 5 * math.sqrt(0.22 / n)  # within 1 sigma
    # the seed decides everything; each effect has its own stream
    again = realise(fx, n)
    assert all(np.array_equal(getattr(R, f), getattr(again, f)) for f in ("jitter_s", "meas_lost", "act_lost", "noise"))
    other = realise(dataclasses.replace(fx, seed=12), n)
    assert not np.array_equal(R.noise, other.noise) and not np.array_equal(R.meas_lost, other.meas_lost)
    alone = realise(Effects(seed=11, noise_sigma=(0.5, 2.0)), n)
    assert np.array_equal(alone.noise, R.noise)  # turning loss and jitter on did not move the noise
    assert not alone.jitter_s.any() and not alone.meas_lost.any() and not alone.act_lost.any()  # off: zero


# --- exactness ---------------------------------------------------------------------------------------

def test_the_gamma_table_matches_the_matrix_exponential(seed_sys):
    ap = augment(seed_sys.plant, ALL, seed_sys.cfg.plant.x0)
    assert ap.n == 7
    for h in (0.001, 0.01, 0.05):
        apc, table = build_augmented(ap, h, 0.013, jitter=True)
        out = np.zeros(7)
        scale = np.abs(zoh(ap.A, ap.B, h)[1]).max()
        for sig in np.random.default_rng(5).uniform(0.0, h, 200):
            _gamma(apc, table, sig, out, 0)
            ref = zoh(ap.A, ap.B, h - sig)[1]
            assert np.abs(out - ref).max() <= 1e-13 * scale, (h, sig, out - ref)


def _reference_plant(sys, fx, rec, R, h, tau, T):
    """The plant driven by the run's actuations, integrated by solve_ivp from the ODE written
    out (d(t) as a function of time, no exosystem), with newest-wins arrivals rebuilt here."""
    p = sys.plant
    sent, u = rec[:, COL["sent"]], rec[:, COL["u"]]
    arrivals = []
    for k in range(rec.shape[0]):
        if sent[k] == 1.0 and R.act_lost[k] == 0.0:
            v = fx.u_quantum * np.rint(u[k] / fx.u_quantum) if fx.u_quantum else u[k]
            arrivals.append((k * h + tau + R.jitter_s[k], k, min(max(v, fx.u_min), fx.u_max)))
    arrivals.sort()
    applied, last_k, stale = [], -1, 0
    for a, k, v in arrivals:
        if k > last_k:
            applied.append((a, v))
            last_k = k
        else:
            stale += 1
    wa, za = fx.wa, fx.za

    def rhs(t, z, v):
        d = fx.d0 + fx.d1 * math.sin(fx.w_d * t + fx.phase)
        return [z[1], -p.a0 * z[0] - p.a1 * z[1] + p.b * (z[2] + d), z[3], wa * wa * (v - z[2]) - 2 * za * wa * z[3]]

    N = rec.shape[0] - 1
    times = sorted({k * h for k in range(N + 1)} | {a for a, _v in applied if a < N * h})
    z = np.array([*sys.cfg.plant.x0, 0.0, 0.0])
    out = {0: z[:2].copy()}
    v, i = 0.0, 0
    for t0, t1 in zip(times[:-1], times[1:]):
        while i < len(applied) and applied[i][0] <= t0 + 1e-15:
            v = applied[i][1]
            i += 1
        z = solve_ivp(rhs, (t0, t1), z, args=(v,), method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
        k = round(t1 / h)
        if abs(t1 - k * h) < 1e-12:
            out[k] = z[:2].copy()
    return np.array([out[k] for k in range(N + 1)]), stale


def test_the_plant_with_every_effect_is_exact_against_solve_ivp(seed_sys):
    h, tau, T = 0.01, 0.013, 4.0
    r = run_single(_with(seed_sys, ALL), h=h, tau=tau, duration=T)
    assert not r.metrics.diverged
    R = realise(ALL, r.rec.shape[0])
    ref, stale = _reference_plant(seed_sys, ALL, r.rec, R, h, tau, T)
    assert np.abs(r.x - ref).max() < 1e-9, np.abs(r.x - ref).max()
    c = r.counters
    # every kind of event happened, and the counts are the realised ones
    assert c["meas_lost"] == int(R.meas_lost.sum()) > 0
    assert c["act_lost"] == int(((R.act_lost == 1.0) & (R.meas_lost == 0.0)).sum()) > 0
    assert c["stale"] == stale > 0
    y = r.rec[:, [COL["y1"], COL["y2"]]]
    sent = r.rec[:, COL["sent"]] == 1.0
    np.testing.assert_array_equal(y[sent], 0.001 * np.rint((r.x + R.noise)[sent] / 0.001))  # noise, then quantum
    assert np.isnan(y[~sent]).all() and (~sent).sum() == c["meas_lost"]


# --- the loop's rules ----------------------------------------------------------------------------------

def test_a_lost_measurement_holds_the_gains_and_the_input_and_advances_the_model(seed_sys):
    n = 4001
    lost = np.zeros(n)
    lost[[5, 6, 100, 2500]] = 1.0
    r = run_single(_with(seed_sys, trace=Trace(meas_lost=lost)), tau=0.0, duration=4.0)
    plain = run_single(seed_sys, tau=0.0, duration=4.0)
    rec = r.rec
    assert r.counters["meas_lost"] == 4 and (rec[:, COL["sent"]] == 0.0).sum() == 4
    np.testing.assert_array_equal(rec[:5], plain.rec[:5])  # the same loop until the first loss
    for k in (5, 6, 100, 2500):
        th = slice(COL["th1"], COL["thr"] + 1)
        np.testing.assert_array_equal(rec[k + 1, th], rec[k, th])  # no gain update
        assert rec[k + 1, COL["ua"]] == rec[k, COL["ua"]]  # no actuation: the plant held its input
    # the model advanced as the controller's ZOH says, with r_k
    Ad, Bd = zoh(seed_sys.design.Am, seed_sys.design.Bm, 0.001)
    xm = rec[5, [COL["xm1"], COL["xm2"]]]
    np.testing.assert_allclose(rec[6, [COL["xm1"], COL["xm2"]]], Ad @ xm + Bd * rec[5, COL["r"]], rtol=0, atol=1e-15)


def test_a_late_actuation_is_stale_and_dropped_newest_wins(seed_sys):
    h = 0.001
    n = 2001
    jit = np.zeros(n)
    jit[10] = 1.5 * h  # u_10 would arrive at t_11.5, after u_11 (t_11)
    jit[20] = 0.5 * h  # u_20 arrives at t_20.5: u_19 acts until then
    r = run_single(_with(seed_sys, trace=Trace(jitter_s=jit)), h=h, tau=0.0, duration=2.0)
    u, ua = r.rec[:, COL["u"]], r.rec[:, COL["ua"]]
    assert r.counters["stale"] == 1
    assert ua[11] == u[9]    # over [t_10, t_11) nothing new arrived
    assert ua[12] == u[11]   # u_11 at t_11 won; u_10 at t_11.5 was dropped
    assert ua[21] == u[20]   # u_20 applied from t_20.5
    plain = run_single(seed_sys, h=h, tau=0.0, duration=2.0)
    np.testing.assert_array_equal(r.rec[:11], plain.rec[:11])


def test_lanes_with_their_own_seeds_equal_their_single_runs(seed_sys):
    fx = dataclasses.replace(ALL, d0=0.0, wa=0.0, jitter_max=0.0025)
    lanes = [Lane(0.002, 0.001, 1.0, dataclasses.replace(fx, seed=s)) for s in range(4)]
    lanes += [Lane(0.005, 0.0), Lane(0.002, 0.0042, 1.5, ALL)]
    res = run_batch(_with(seed_sys, fx), lanes, duration=6.0)
    for i, ln in enumerate(lanes):
        one = run_single(_with(seed_sys, ln.effects if ln.effects is not None else fx), ln.h, ln.tau, 6.0,
                         ln.gamma_scale)
        assert res.metrics[i] == one.metrics, (i, ln)
        assert res.counters[i].tolist() == list(one.counters.values())
    assert len({m.tail_rms_e1 for m in res.metrics[:4]}) == 4  # the seeds differ


# --- traces and the config --------------------------------------------------------------------------

def test_a_trace_file_round_trips_and_replays_the_seeded_run(seed_sys, tmp_path):
    fx = dataclasses.replace(ALL, d0=0.0, d1=0.0, wa=0.0)
    R = realise(fx, 2001)
    write_trace(tmp_path / "t.csv", R)
    tr = read_trace(tmp_path / "t.csv")
    assert np.array_equal(tr.jitter_s, R.jitter_s) and np.array_equal(tr.noise, R.noise)
    seeded = run_single(_with(seed_sys, fx), tau=0.002, duration=2.0)
    # the same run from the file: every random effect off, the io effects kept
    io_only = dataclasses.replace(fx, seed=99, jitter_max=0.0, meas_loss=Loss(), act_loss=Loss(), noise_sigma=(0, 0))
    replayed = run_single(_with(seed_sys, io_only, tr), tau=0.002, duration=2.0)
    assert np.array_equal(replayed.rec, seeded.rec, equal_nan=True) and replayed.counters == seeded.counters


def _toml(tmp_path, extra: str) -> str:
    text = (ROOT / "configs" / "default.toml").read_text() + "\n" + extra
    p = tmp_path / "c.toml"
    p.write_text(text)
    return str(p)


def test_the_config_sections_load_into_the_effects(tmp_path):
    (tmp_path / "tr.csv").write_text("noise_x1\n" + "0.0\n" * 40001)
    cfg = load_config(_toml(tmp_path, f"""
[network]
seed = 3
jitter = "uniform"
jitter_max = 0.002
trace = "{tmp_path / 'tr.csv'}"
[network.meas_loss]
p = 0.02
[network.act_loss]
p_gb = 0.01
p_bg = 0.2
loss_bad = 0.5
[sensor]
quantum = [0.001, 0.0]
[actuator]
u_max = 4.0
u_min = -inf
[disturbance]
d1 = 0.2
w_d = 1.0
[plant.actuator_dynamics]
wa = 12.0
za = 0.5
"""))
    from study.system import build_system

    s = build_system(cfg)
    fx = s.effects
    assert fx.seed == 3 and fx.jitter_max == 0.002 and fx.meas_loss == Loss(p=0.02)
    assert fx.act_loss.mean_rate == pytest.approx((0.01 / 0.21) * 0.5)
    assert fx.sensor_quantum == (0.001, 0.0) and fx.u_max == 4.0 and fx.u_min == -math.inf
    assert (fx.d1, fx.w_d, fx.wa, fx.za) == (0.2, 1.0, 12.0, 0.5)
    assert s.trace.noise.shape == (40001, 2) and s.trace.jitter_s is None


@pytest.mark.parametrize("extra, says", [
    ("[network]\nseeds = 3", "unknown key network.seeds"),
    ("[network.meas_loss]\np = 1.5", "network.meas_loss.p must be a probability in [0, 1]"),
    ("[network.act_loss]\np = 0.1\np_gb = 0.1\np_bg = 0.5", "not both"),
    ("[network.act_loss]\np_gb = 0.1", "network.act_loss.p_bg must be > 0"),
    ("[network]\njitter_max = 0.002", "has no effect with network.jitter = 'none'"),
    ("[network]\njitter = 'gauss'", "network.jitter must be one of"),
    ("[network]\njitter = 'uniform'", "network.jitter_max must be > 0"),
    ("[sensor]\nnoise_sigma = [0.1]", "sensor.noise_sigma must have 2 entries"),
    ("[sensor]\nquantum = [-0.1, 0.0]", "sensor.quantum[0] must be >= 0"),
    ("[actuator]\nu_min = 1.0", "must contain 0"),
    ("[actuator]\nu_max = nan", "actuator.u_max must be a finite number"),
    ("[plant.actuator_dynamics]\nwa = 10.0\nza = 0.0", "za must be > 0"),
    ("[run]\nmode = 'realtime'\n[network.meas_loss]\np = 0.1", "the real ones"),
])
def test_bad_effects_config_names_the_key(tmp_path, extra, says):
    with pytest.raises(ConfigError) as ei:
        load_config(_toml(tmp_path, extra))
    assert says in str(ei.value), str(ei.value)


@pytest.mark.parametrize("body, says", [
    ("jitter_s,delay\n0.0,0.0\n", "unknown column 'delay'"),
    ("jitter_s\n" + "0.0\n" * 10 + "nan\n", "column jitter_s, row k = 10: 'nan' is not finite"),
    ("jitter_s\n-0.001\n", "is negative"),
    ("meas_lost\n0\n2\n", "column meas_lost, row k = 1: 2.0 is not 0 or 1"),
    ("act_lost\n" + "0\n" * 100, "has 100 rows, the run needs 40001"),
    ("", "is empty"),
    ("noise_x1,noise_x1\n0,0\n", "names a column twice"),
])
def test_a_bad_trace_exits_2_and_names_the_problem(tmp_path, body, says):
    (tmp_path / "bad.csv").write_text(body)
    path = _toml(tmp_path, f'[network]\ntrace = "{tmp_path / "bad.csv"}"')
    r = dstr_main("run", "--config", path, "--transport", "inproc", "--no-log")
    assert r.returncode == 2 and says in r.stderr, r.stderr


def test_a_late_copy_of_the_last_actuation_is_a_duplicate_even_after_a_lost_measurement():
    """The plant calls a late copy of the last actuation it took a duplicate (the answer to a
    retransmitted measurement), also when the sample before the current one was lost to the
    injector, so that the last actuation is k - 2, not k - 1; an older one is stale."""
    from bus.codec import pack_actuation_into
    from bus.transport import Channel, Received
    from plant_sim.service import PlantService

    svc = PlantService.__new__(PlantService)  # the classification alone: no plant, no bus
    svc.run_tag, svc.h, svc.counters, svc._last_act = 7, 0.001, {}, 5  # took actuation 5; 6 was lost

    def act(seq):
        buf = bytearray(48)
        pack_actuation_into(buf, 0, 7, seq, 0, seq * 0.001, 0.5, 0, 0)
        return Received(Channel.ACT, bytes(buf), 0)

    assert svc._classify(act(5), 7) == (None, None)  # now at sample 7
    assert svc._classify(act(4), 7) == (None, None)
    assert svc._classify(act(7), 7) == (0.5, None)
    assert svc.counters == {"duplicate": 1, "stale": 1}
