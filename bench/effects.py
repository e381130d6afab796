"""What network, sensor and plant effects do to the plain law: the figures of docs/effects.md.

    python bench/effects.py [--json] [--seeds N]

Every figure is from seeded in-process batch lanes (study.effect_studies), so a rerun on any
machine prints the same numbers; only the wall time varies.

* jitter: departure sup|e - e_c| at h = 5 ms, tau = 0 (T = 40 s), and the tau boundary under
  randomness (5 % of the seeds) at h = 10 ms, per jitter bound;
* loss: tracking cost at tau = 0 and the diverged fraction near the tau boundary (h = 10 ms),
  per rate and direction; Gilbert-Elliott bursts against Bernoulli loss at the same 10 %;
* noise: the drift of the final gains under a step command over 2,000 s, per sigma;
* Rohrs: configs/rohrs.toml's command frequency against divergence, and the loop's phase crossover.
"""

from __future__ import annotations

import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from dstr.config import config_from_dict, config_to_dict, load_config  # noqa: E402
from plant_sim.effects import Effects, Loss  # noqa: E402
from study.effect_studies import (command_sweep, jitter_departure, loop_phase_crossover, loss_effect,  # noqa: E402
                                  noise_wander, tau_boundary_vs_jitter, wander_exponent)
from study.system import build_system  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BURSTY = Loss(p_gb=0.02, p_bg=0.18, loss_good=0.0, loss_bad=1.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seeds", type=int, default=40)
    a = ap.parse_args()
    t0 = time.perf_counter()
    S = a.seeds
    sys_ = build_system(load_config(ROOT / "configs" / "default.toml"))
    out: dict = {"seeds": S}
    jit = [0.0, 0.001, 0.002, 0.005, 0.01]
    out["jitter_departure"] = jitter_departure(sys_, 0.005, 0.0, jit, S, 40.0)
    out["jitter_tau_boundary"] = tau_boundary_vs_jitter(sys_, 0.01, [0.0, 0.005, 0.01, 0.02, 0.05], S, 40.0, 1e-3)
    rates = [0.0, 0.05, 0.1, 0.2, 0.3]
    out["loss"] = {f"{d}_tau{tau * 1e3:g}ms": loss_effect(sys_, 0.01, tau, d, [Loss(p=p) for p in rates], S, 40.0)
                   for d in ("meas", "act") for tau in (0.0, 0.255, 0.26)}
    out["bursts"] = {f"{d}_tau{tau * 1e3:g}ms": loss_effect(sys_, 0.01, tau, d, [Loss(p=0.1), BURSTY], S, 40.0)
                     for d in ("meas", "act") for tau in (0.0, 0.25, 0.255)}
    d = config_to_dict(sys_.cfg)
    d["command"].update(kind="step", amplitude=1.0, offset=0.0, t0=0.0)
    step = build_system(config_from_dict(d))
    w = noise_wander(step, 0.01, [0.001, 0.003, 0.01, 0.03], min(S, 8), 2000.0)
    w["exponent"] = wander_exponent(w["rows"])
    out["noise_wander"] = w
    rc = load_config(ROOT / "configs" / "rohrs.toml")
    rsys = build_system(rc)

    def at(omega, actuator=True):
        dd = config_to_dict(rc)
        dd["command"]["sines"] = [[1.0, omega, 0.0]]
        s = build_system(config_from_dict(dd))
        return s if actuator else dataclasses.replace(s, effects=Effects())

    omegas = [2.0, 4.0, 6.0, 7.0, 7.5, 8.0, 10.0, 12.0]
    out["rohrs"] = {"phase_crossover_rad_s": loop_phase_crossover(rsys.theta_star, rc.plant.a0, rc.plant.a1, rc.plant.b,
                                                                   rsys.effects.wa, rsys.effects.za),
                    "with_actuator": command_sweep(at, omegas, 0.001, 60.0),
                    "without_actuator": command_sweep(lambda w: at(w, False), omegas, 0.001, 60.0)}
    out["wall_s"] = time.perf_counter() - t0
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"jitter at h = 5 ms, tau = 0 (T = 40 s, {S} seeds): departure sup|e - e_c| (mean [95 %])")
    for r in out["jitter_departure"]:
        print(f"  J = {r['jitter'] * 1e3:5.1f} ms  {r['mean']:.4e}  [{r['ci95'][0]:.4e}, {r['ci95'][1]:.4e}]"
              if r["ci95"][0] is not None else f"  J = {r['jitter'] * 1e3:5.1f} ms  {r['mean']:.4e}")
    print(f"tau boundary at h = 10 ms, 5 % of {S} seeds diverged:")
    for b in out["jitter_tau_boundary"]:
        print(f"  J = {b['jitter'] * 1e3:5.1f} ms  tau = {b['tau'] * 1e3:.2f} ms  ({b['diverged_fraction_over']:.0%} "
              f"at {b['first_over'] * 1e3:.2f} ms)")
    print(f"loss at h = 10 ms ({S} seeds): diverged fraction, tail RMS of e1 (bounded seeds)")
    for key, rows in out["loss"].items():
        print(f"  {key:<14} " + "  ".join(f"p={r['mean_rate']:.2f}: {r['diverged_fraction']:.0%}, "
                                        + ("-" if r["tail_rms_e1"] is None else f"{r['tail_rms_e1']:.4f}")
                                        for r in rows))
    print("Bernoulli p = 0.1 against Gilbert-Elliott bursts (mean 10 %, bursts of 5.6 frames):")
    for key, (bern, burst) in out["bursts"].items():
        f = lambda r: f"{r['diverged_fraction']:.1%}, " + ("-" if r["tail_rms_e1"] is None else f"{r['tail_rms_e1']:.4f}")
        print(f"  {key:<14} Bernoulli {f(bern):<16} bursts {f(burst)}")
    print(f"noise: |theta_N - theta_N(noise-free)| under a step over 2,000 s (h = 10 ms); exponent "
          f"{w['exponent']:.2f}")
    for r in w["rows"]:
        print(f"  sigma = {r['sigma']:<6g} {r['mean']:.4g}")
    ro = out["rohrs"]
    print(f"Rohrs (configs/rohrs.toml): loop phase crossover {ro['phase_crossover_rad_s']:.2f} rad/s; "
          "r = 0.3 + sin(w t), 60 s, h = 1 ms:")
    for a_, b_ in zip(ro["with_actuator"], ro["without_actuator"]):
        st = f"diverged at {a_['t_diverged']:.1f} s" if a_["diverged"] else "bounded"
        print(f"  w = {a_['omega']:5.1f} rad/s  with the actuator: {st:<20} without: "
              f"{'diverged' if b_['diverged'] else 'bounded'}")
    print(f"({out['wall_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
