"""The studies of docs/effects.md: what jitter, loss, noise and unmodelled dynamics do to the plain law.

Each function runs seeded batch lanes in process and returns plain numbers; ``bench/effects.py``
prints them at the sizes the doc quotes, and tests/test_effect_findings.py asserts their shape
at smaller sizes. Validation side: the functions know the plant (theta*, the actuator).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from plant_sim.effects import Loss
from study.montecarlo import EffectPoint, boundary_tau_random, mean_ci
from study.sampled import Lane, run_batch
from study.sweep import continuous_reference
from study.system import System, n_samples

__all__ = ["jitter_departure", "tau_boundary_vs_jitter", "loss_effect", "noise_wander", "wander_exponent",
           "command_sweep", "loop_phase_crossover"]


def jitter_departure(sys: System, h: float, tau: float, jitters, seeds: int, T: float) -> list[dict]:
    """sup_k |e_k - e_c(t_k)| (the departure from the continuous loop) against the jitter bound.

    Returns one dict per jitter bound: ``jitter``, ``mean``, ``ci95`` over the seeds.
    """
    ref = continuous_reference(sys, T)
    er = ref.error_on_grid(h, n_samples(T, h))
    out = []
    for J in jitters:
        lanes = [Lane(h, tau, 1.0, dataclasses.replace(sys.effects, seed=s, jitter_max=float(J))) for s in range(seeds)]
        r = run_batch(sys, lanes, T, [er], [0] * seeds)
        m, lo, hi = mean_ci([x.sup_dep_e for x in r.metrics if not x.diverged])
        out.append({"jitter": float(J), "mean": m, "ci95": [lo, hi]})
    return out


def tau_boundary_vs_jitter(sys: System, h: float, jitters, seeds: int, T: float, tol: float,
                           tau_max: float = 1.0) -> list[dict]:
    """The tau boundary under randomness (5 % of the seeds) at sample period h, per jitter bound."""
    return [boundary_tau_random(sys, EffectPoint(h, 0.0, jitter=float(J)), seeds, T, tau_max, tol).as_dict()
            for J in jitters]


def loss_effect(sys: System, h: float, tau: float, direction: str, losses: list[Loss], seeds: int,
                T: float) -> list[dict]:
    """Diverged fraction and tracking cost for each loss model in one direction ("meas" or "act")."""
    out = []
    for lo in losses:
        fx = [dataclasses.replace(sys.effects, seed=s, **{f"{direction}_loss": lo}) for s in range(seeds)]
        r = run_batch(sys, [Lane(h, tau, 1.0, f) for f in fx], T)
        ok = [m for m in r.metrics if not m.diverged]
        m, a, b = mean_ci([x.tail_rms_e1 for x in ok])
        out.append({"loss": dataclasses.asdict(lo), "mean_rate": lo.mean_rate, "mean_burst": lo.mean_burst,
                    "diverged_fraction": 1.0 - len(ok) / seeds, "tail_rms_e1": m, "tail_rms_e1_ci95": [a, b]})
    return out


def noise_wander(sys: System, h: float, sigmas, seeds: int, T: float) -> dict:
    """How far sensor noise moves the final gains from the noise-free run's: |theta_N - theta_N(0)|_inf.

    Returns ``{"theta_noise_free": [...], "rows": [{"sigma", "mean", "ci95", "diverged"}]}``.
    """
    clean = run_batch(sys, [Lane(h, 0.0, 1.0, dataclasses.replace(sys.effects, noise_sigma=(0.0, 0.0)))], T)
    th0 = np.asarray(clean.metrics[0].theta_final)
    rows = []
    for sg in sigmas:
        lanes = [Lane(h, 0.0, 1.0, dataclasses.replace(sys.effects, seed=s, noise_sigma=(float(sg), float(sg))))
                 for s in range(seeds)]
        r = run_batch(sys, lanes, T)
        d = [float(np.max(np.abs(np.asarray(m.theta_final) - th0))) for m in r.metrics if not m.diverged]
        m, a, b = mean_ci(d)
        rows.append({"sigma": float(sg), "mean": m, "ci95": [a, b], "diverged": sum(m.diverged for m in r.metrics)})
    return {"theta_noise_free": th0.tolist(), "rows": rows}


def wander_exponent(rows: list[dict]) -> float:
    """The log-log slope of the mean wander against sigma (2: the drift grows as sigma^2)."""
    s = np.log([r["sigma"] for r in rows])
    w = np.log([r["mean"] for r in rows])
    return float(np.polyfit(s, w, 1)[0])


def command_sweep(make_system, omegas, h: float, T: float) -> list[dict]:
    """Run the plain law for each command frequency; ``make_system(omega)`` builds the system."""
    out = []
    for w in omegas:
        s = make_system(float(w))
        r = run_batch(s, [Lane(h, 0.0)], T)
        m = r.metrics[0]
        out.append({"omega": float(w), "diverged": bool(m.diverged), "t_diverged": (m.steps - 1) * h if m.diverged
                    else None, "theta_final": m.theta_final})
    return out


def loop_phase_crossover(theta_star, a0: float, a1: float, b: float, wa: float, za: float) -> float:
    """The frequency (rad/s) where the loop -theta*'[1, s] b / (s^2 + a1 s + a0) through the actuator
    crosses -180 degrees: the frequency a Rohrs-type command aims near."""
    w = np.linspace(1e-3, 50.0 * max(wa, 1.0), 400_001)
    s = 1j * w
    L = -(theta_star[0] + theta_star[1] * s) * b / (s * s + a1 * s + a0) * wa * wa / (s * s + 2 * za * wa * s + wa * wa)
    ph = np.unwrap(np.angle(L))
    below = ph <= -math.pi
    return float(w[int(np.argmax(below))]) if below.any() else math.nan
