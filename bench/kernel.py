"""Closed-loop steps per second: single in-process run, batched lanes, and the seed's way.

    python bench/kernel.py [--json] [--lanes N] [--batch-duration S] [--repeat R] [--law-duration S]

* ``single``: :func:`study.sampled.run_single`, seed config, h = 1 ms, T = 40 s
  (40,001 closed-loop samples, every one recorded), best of R.
* ``batch``: :func:`study.sampled.run_batch` over N lanes (default 10^4: 100
  latencies 0..10 ms x 100 Gamma scales 0.5..2 at h = 1 ms), T = 10 s; the
  figure is config-steps per second of the whole call (setup included).
* ``batch_effects``: the same lanes with every effect on (:data:`EFFECTS`), each lane its
  own seed, measured in the same run.
* ``monte_carlo``: 1,000 seeds x 40 s at h = 1 ms, every effect on, wall time of the call.
* ``effect_costs``: each effect of :data:`EFFECTS` alone (:data:`EFFECT_PARTS`), then all of them,
  on a tenth of the batch lanes, interleaved with plain runs of the same lanes: config-steps per
  second, and the nanoseconds each effect adds to a config-step on one core (the batch's two
  threads count as two cores).
* ``laws``: every adaptive law (:data:`controller.laws.LAWS`, parameters from
  configs/default.toml) against the plain law, single runs of ``--law-duration`` s and batches of
  a fifth of the lanes, interleaved law by law; the goal is a ratio of at least 0.85.
* ``baseline``: the seed's Chapter13_Lesson3.py loop body -- a NumPy 7-vector,
  RK4 at dt = 1 ms, new arrays every step, V and the CSV quantities computed
  each sample -- measured in this same process.

The machine's load average is printed too: other jobs on the two cores move
these figures by up to 2x.
"""

from __future__ import annotations

import os
import sys

# `python bench/NAME.py` puts bench/ first on sys.path, where bench/logging.py
# would shadow the standard library's logging (numba imports it).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
# One OpenBLAS thread, as `dstr sweep` sets it (see dstr/cmd_sweep.py): tiny matrices only.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import statistics
import time
from pathlib import Path

import numba
import numpy as np

from controller.laws import LAWS
from dstr.config import load_config
from plant_sim.effects import Effects, Loss
from study.sampled import Lane, run_batch, run_single
from study.system import build_system

ROOT = Path(__file__).resolve().parent.parent

#: every effect at once: jitter, both losses (one bursty), sensor noise and quantum, actuator
#: quantum and saturation, a constant and a sinusoidal disturbance, actuator dynamics
EFFECTS = Effects(jitter_max=0.002, meas_loss=Loss(p=0.05), act_loss=Loss(p_gb=0.05, p_bg=0.3, loss_bad=0.7),
                  noise_sigma=(0.002, 0.004), sensor_quantum=(0.001, 0.001), u_quantum=0.01, u_min=-5.0, u_max=5.0,
                  d0=0.05, d1=0.1, w_d=2.5, phase=0.4, wa=30.0, za=0.7)


#: :data:`EFFECTS` one effect at a time, for ``effect_costs``
EFFECT_PARTS = {
    "jitter": Effects(jitter_max=EFFECTS.jitter_max),
    "meas_loss": Effects(meas_loss=EFFECTS.meas_loss),
    "act_loss": Effects(act_loss=EFFECTS.act_loss),
    "sensor_noise": Effects(noise_sigma=EFFECTS.noise_sigma),
    "sensor_quantum": Effects(sensor_quantum=EFFECTS.sensor_quantum),
    "actuator": Effects(u_quantum=EFFECTS.u_quantum, u_min=EFFECTS.u_min, u_max=EFFECTS.u_max),
    "disturbance": Effects(d0=EFFECTS.d0, d1=EFFECTS.d1, w_d=EFFECTS.w_d, phase=EFFECTS.phase),
    "actuator_dynamics": Effects(wa=EFFECTS.wa, za=EFFECTS.za),
    "all": EFFECTS,
}


def effect_costs(s, lanes, duration: float, repeat: int) -> dict:
    """Config-steps/s of ``lanes`` with each of :data:`EFFECT_PARTS` (each lane its own seed),
    best of ``repeat``, each run beside a plain run of the same lanes; and the ns each adds per
    config-step per core against the best of the plain runs beside it ("none": the best plain run
    of all). Lanes must be enough for every thread (``study.sampled.SERIAL_MAX_SAMPLES``), or the
    batch runs on one."""
    import dataclasses

    from study.sampled import SERIAL_MAX_SAMPLES
    from study.system import n_samples

    cores = numba.get_num_threads() if len(lanes) * (n_samples(duration, lanes[0].h) + 1) >= SERIAL_MAX_SAMPLES else 1
    variants = {name: [dataclasses.replace(ln, effects=dataclasses.replace(fx, seed=i)) for i, ln in enumerate(lanes)]
                for name, fx in EFFECT_PARTS.items()}
    run_batch(s, list(lanes)[:8], duration=0.5)  # compile / load each lane kind
    for ls in variants.values():
        run_batch(s, ls[:8], duration=0.5)
    best = {k: 0.0 for k in variants}
    beside = {k: 0.0 for k in variants}  # the best plain run beside each effect's runs
    for _ in range(repeat):
        for name, ls in variants.items():
            beside[name] = max(beside[name], _rate(s, lanes, duration))
            best[name] = max(best[name], _rate(s, ls, duration))
    ns = lambda v: cores / v * 1e9  # noqa: E731 - per config-step, per core
    plain = max(beside.values())
    out = {"none": {"config_steps_per_s": plain, "ns_per_config_step_core": ns(plain), "added_ns": 0.0}}
    for name, v in best.items():
        out[name] = {"config_steps_per_s": v, "ns_per_config_step_core": ns(v), "added_ns": ns(v) - ns(beside[name])}
    return out


def _rate(s, lanes, duration: float) -> float:
    t0 = time.perf_counter()
    res = run_batch(s, lanes, duration=duration)
    return int(res.steps.sum()) / (time.perf_counter() - t0)


def seed_baseline(sys_, n_steps: int) -> float:
    """The seed program's main loop, written the seed's way; returns steps per second."""
    p = sys_.plant
    wn, zeta = sys_.cfg.reference_model.wn, sys_.cfg.reference_model.zeta
    P = sys_.design.P
    B = np.array([0.0, 1.0])
    Q = np.eye(2)
    GAMMA = sys_.design.Gamma
    dt = 0.001

    def reference(t):
        return 0.8 * np.sin(0.5 * t) + 0.5 * np.sin(1.3 * t) + 0.3 * np.sin(2.1 * t)

    def dynamics(t, z):
        x = z[0:2]
        xm = z[2:4]
        theta_hat = z[4:7]
        r = reference(t)
        phi = np.array([x[0], x[1], r], dtype=float)
        u = float(theta_hat @ phi)
        x_dot = np.array([x[1], -p.a0 * x[0] - p.a1 * x[1] + p.b * u], dtype=float)
        xm_dot = np.array([xm[1], -(wn**2) * xm[0] - 2.0 * zeta * wn * xm[1] + (wn**2) * r], dtype=float)
        e = x - xm
        scalar_error = float(e @ P @ B)
        theta_hat_dot = -GAMMA @ phi * scalar_error * np.sign(p.b)
        return np.concatenate((x_dot, xm_dot, theta_hat_dot))

    def rk4_step(t, z):
        k1 = dynamics(t, z)
        k2 = dynamics(t + 0.5 * dt, z + 0.5 * dt * k1)
        k3 = dynamics(t + 0.5 * dt, z + 0.5 * dt * k2)
        k4 = dynamics(t + dt, z + dt * k3)
        return z + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    n = n_steps + 1
    t = np.linspace(0.0, n_steps * dt, n)
    z = np.zeros((n, 7))
    z[0, 0:2] = [0.4, -0.2]
    theta_star = sys_.theta_star
    gamma_inv = np.linalg.inv(GAMMA)
    lyapunov = np.zeros(n)
    vdot = np.zeros(n)
    control = np.zeros(n)
    command = np.zeros(n)
    t0 = time.perf_counter()
    for k in range(n):
        x = z[k, 0:2]
        xm = z[k, 2:4]
        theta_hat = z[k, 4:7]
        e = x - xm
        theta_tilde = theta_hat - theta_star
        command[k] = reference(t[k])
        phi = np.array([x[0], x[1], command[k]])
        control[k] = float(theta_hat @ phi)
        lyapunov[k] = float(e @ P @ e + abs(p.b) * theta_tilde @ gamma_inv @ theta_tilde)
        vdot[k] = -float(e @ Q @ e)
        if k + 1 < n:
            z[k + 1] = rk4_step(t[k], z[k])
    return n_steps / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--lanes", type=int, default=10_000)
    ap.add_argument("--batch-duration", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--baseline-steps", type=int, default=4000)
    ap.add_argument("--mc-seeds", type=int, default=1000, help="seeds of the Monte Carlo figure (40 s each)")
    ap.add_argument("--law-duration", type=float, default=200.0, help="horizon (s) of each law's single runs")
    a = ap.parse_args()
    cfg = load_config(ROOT / "configs" / "default.toml")
    s = build_system(cfg)

    run_single(s)  # compile / load the numba cache
    ts = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        r = run_single(s)
        ts.append(time.perf_counter() - t0)
    single_steps = r.metrics.steps
    single = [single_steps / t for t in ts]

    base = [seed_baseline(s, a.baseline_steps) for _ in range(3)]

    side = max(1, int(round(a.lanes ** 0.5)))
    taus = np.linspace(0.0, 0.01, side)
    gs = np.linspace(0.5, 2.0, max(1, a.lanes // side))
    lanes = [Lane(0.001, float(t), float(g)) for t in taus for g in gs][: a.lanes]
    run_batch(s, lanes[:8], duration=0.5)  # compile / load the cache, start the thread pool
    bt, steps, div = [], 0, 0
    for _ in range(max(1, a.repeat // 2 + 1)):
        t0 = time.perf_counter()
        res = run_batch(s, lanes, duration=a.batch_duration)
        bt.append(time.perf_counter() - t0)
        steps = int(res.steps.sum())
        div = sum(m.diverged for m in res.metrics)
    batch = [steps / t for t in bt]

    import dataclasses

    fx_lanes = [dataclasses.replace(ln, effects=dataclasses.replace(EFFECTS, seed=i)) for i, ln in enumerate(lanes)]
    run_batch(s, fx_lanes[:8], duration=0.5)  # compile / load the effects lanes
    ft, fsteps, fdiv = [], 0, 0
    for _ in range(max(1, a.repeat // 2 + 1)):
        t0 = time.perf_counter()
        res = run_batch(s, fx_lanes, duration=a.batch_duration)
        ft.append(time.perf_counter() - t0)
        fsteps = int(res.steps.sum())
        fdiv = sum(m.diverged for m in res.metrics)
    batch_fx = [fsteps / t for t in ft]
    # every adaptive law against the plain law, measured here, interleaved (law after law, then
    # again), so that a change in the machine's speed falls on every law alike; single runs of
    # --law-duration s, long enough that the law's step, not the call, is timed
    law_lanes = lanes[: max(1, len(lanes) // 5)]
    systems = {law: build_system(cfg, law=law) for law in LAWS}
    for law, sl in systems.items():
        run_single(sl, duration=1.0)
        run_batch(sl, law_lanes[:8], duration=0.5)
    laws = {law: {"single_steps_per_s": 0.0, "batch_config_steps_per_s": 0.0} for law in LAWS}
    for _ in range(a.repeat):
        for law, sl in systems.items():
            t0 = time.perf_counter()
            rl = run_single(sl, duration=a.law_duration)
            v = rl.metrics.steps / (time.perf_counter() - t0)
            laws[law]["single_steps_per_s"] = max(laws[law]["single_steps_per_s"], v)
    for _ in range(max(1, a.repeat // 2 + 1)):
        for law, sl in systems.items():
            t0 = time.perf_counter()
            bl = run_batch(sl, law_lanes, duration=a.batch_duration)
            v = int(bl.steps.sum()) / (time.perf_counter() - t0)
            laws[law]["batch_config_steps_per_s"] = max(laws[law]["batch_config_steps_per_s"], v)
    for law in LAWS:
        laws[law]["single_ratio_to_plain"] = laws[law]["single_steps_per_s"] / laws["plain"]["single_steps_per_s"]
        laws[law]["batch_ratio_to_plain"] = (laws[law]["batch_config_steps_per_s"]
                                             / laws["plain"]["batch_config_steps_per_s"])
    mc_lanes = [Lane(0.001, 0.0, 1.0, dataclasses.replace(EFFECTS, seed=i)) for i in range(a.mc_seeds)]
    mt = []
    for _ in range(2):
        t0 = time.perf_counter()
        mres = run_batch(s, mc_lanes, duration=40.0)
        mt.append(time.perf_counter() - t0)

    costs = effect_costs(s, lanes[:: 10], a.batch_duration, max(1, a.repeat // 2 + 1))

    out = {
        "single_steps_per_s": max(single),
        "single_steps_per_s_median": statistics.median(single),
        "single_steps": single_steps,
        "baseline_steps_per_s": max(base),
        "baseline_steps_per_s_median": statistics.median(base),
        "ratio_single_to_baseline": max(single) / max(base),
        "batch_lanes": len(lanes),
        "batch_config_steps": steps,
        "batch_diverged_lanes": div,
        "batch_config_steps_per_s": max(batch),
        "batch_config_steps_per_s_median": statistics.median(batch),
        "batch_wall_s": min(bt),
        "batch_effects_config_steps_per_s": max(batch_fx),
        "batch_effects_config_steps_per_s_median": statistics.median(batch_fx),
        "batch_effects_diverged_lanes": fdiv,
        "ratio_batch_effects_to_plain": max(batch_fx) / max(batch),
        "monte_carlo_seeds": a.mc_seeds,
        "monte_carlo_wall_s": min(mt),
        "monte_carlo_diverged": sum(m.diverged for m in mres.metrics),
        "laws": laws,
        "law_batch_lanes": len(law_lanes),
        "effect_costs": costs,
        "effect_cost_lanes": len(lanes[:: 10]),
        "threads": numba.get_num_threads(),
        "loadavg_1min": os.getloadavg()[0],
        "goals": {"single_steps_per_s": 5e5, "batch_config_steps_per_s": 5e7,
                  "batch_effects_config_steps_per_s": 3e7, "monte_carlo_wall_s": 10.0,
                  "law_ratio_to_plain": 0.85},
    }
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"{'figure':<44}{'best':>14}{'median':>14}")
    print(f"{'single run, h = 1 ms, 40 s (steps/s)':<44}{out['single_steps_per_s']:>14.4g}"
          f"{out['single_steps_per_s_median']:>14.4g}")
    print(f"{'seed-style NumPy RK4 baseline (steps/s)':<44}{out['baseline_steps_per_s']:>14.4g}"
          f"{out['baseline_steps_per_s_median']:>14.4g}")
    print(f"{'ratio single / baseline':<44}{out['ratio_single_to_baseline']:>14.1f}")
    print(f"{f'batch, {len(lanes)} lanes x {a.batch_duration:g} s (config-steps/s)':<44}"
          f"{out['batch_config_steps_per_s']:>14.4g}{out['batch_config_steps_per_s_median']:>14.4g}")
    print(f"{f'batch, every effect on, same lanes (config-steps/s)':<44}"
          f"{out['batch_effects_config_steps_per_s']:>14.4g}{out['batch_effects_config_steps_per_s_median']:>14.4g}")
    print(f"{f'Monte Carlo, {a.mc_seeds} seeds x 40 s, h = 1 ms (wall s)':<44}{out['monte_carlo_wall_s']:>14.3g}")
    for law, v in laws.items():
        print(f"{f'law {law}: single (steps/s), ratio':<44}{v['single_steps_per_s']:>14.4g}"
              f"{v['single_ratio_to_plain']:>14.3f}")
        print(f"{f'law {law}: batch {len(law_lanes)} lanes, ratio':<44}{v['batch_config_steps_per_s']:>14.4g}"
              f"{v['batch_ratio_to_plain']:>14.3f}")
    print(f"each effect alone, {len(lanes[:: 10])} lanes x {a.batch_duration:g} s: config-steps/s, ns per "
          "config-step per core, ns it adds")
    for name, v in costs.items():
        print(f"  {name:<42}{v['config_steps_per_s']:>14.4g}{v['ns_per_config_step_core']:>10.0f}"
              f"{v['added_ns']:>10.0f}")
    print(f"threads {out['threads']} (Python threads over nogil lanes), load average {out['loadavg_1min']:.2f}, "
          f"{steps} config-steps, {div} lanes diverged")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
