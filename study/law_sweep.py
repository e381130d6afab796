"""Adaptive laws side by side: the rows of a sweep run once per law on the same grid and seeds.

`dstr sweep --law LIST` builds one :class:`study.system.System` per law
(:func:`study.system.build_system` with ``law=NAME``, the law's parameters from its
``[adaptation.<law>]`` table) and runs the same grid on each: :func:`study.sweep.run_sweep`
for an (h, tau) grid, :func:`study.montecarlo.run_points` for a Monte Carlo one. This module
turns those results into rows that carry the law and the two figures every law is compared
on besides the tail RMS of e1:

- ``diverged_fraction``: the fraction of the seeds that diverged (0 or 1 without seeds);
- ``gain_error``: |theta_N - theta*|_inf, the same norm as the Monte Carlo sweep's (None
  where the run diverged; over the bounded seeds with seeds).

It also gives both kinds of rows one shape (:class:`LawPoint`) for the plots of
:mod:`study.law_plots` and the side-by-side table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from study.sweep import SweepResult, clean_json

if TYPE_CHECKING:  # study.montecarlo imports scipy.stats (~1.5 s), which an (h, tau) sweep does not need
    from study.montecarlo import PointStats

__all__ = ["AXES", "LawPoint", "gain_error", "law_label", "sweep_law_rows", "mc_law_rows", "law_points_of_sweep",
           "law_points_of_mc"]

#: The axes of a grid point, in the order of a Monte Carlo grid (study.montecarlo.EffectPoint).
AXES = ("h", "tau", "jitter", "meas_loss", "act_loss", "noise")


def gain_error(theta_final: Sequence[float] | None, theta_star: np.ndarray) -> float | None:
    """|theta_final - theta*|_inf; None without final gains or where they are not finite."""
    if theta_final is None or any(v is None for v in theta_final):
        return None
    v = float(np.max(np.abs(np.asarray(theta_final, dtype=float) - theta_star)))
    return v if math.isfinite(v) else None


def law_label(law: str, params: dict) -> str:
    """``sigma (sigma = 0.1)``, ``plain``: a law and its parameters, for legends and headers."""
    if not params:
        return law
    return f"{law} (" + ", ".join(f"{k} = {v:g}" for k, v in params.items()) + ")"


def sweep_law_rows(law: str, res: SweepResult, theta_star: np.ndarray) -> list[dict]:
    """The rows of one law's (h, tau) sweep: ``law`` first, then the sweep's row fields, then
    ``diverged_fraction`` (0.0 or 1.0) and ``gain_error`` (None where the run diverged)."""
    out = []
    for r in res.rows:
        d = r.as_dict()
        ge = None if d["diverged"] else gain_error(d["theta_final"], theta_star)
        out.append(clean_json({"law": law, **d, "diverged_fraction": 1.0 if d["diverged"] else 0.0,
                               "gain_error": ge}))
    return out


def mc_law_rows(law: str, stats: Sequence["PointStats"]) -> list[dict]:
    """The rows of one law's Monte Carlo sweep: ``law`` first, then the point's fields."""
    return [clean_json({"law": law, **s.as_dict()}) for s in stats]


@dataclass(frozen=True)
class LawPoint:
    """One law at one grid point, in the one shape the plots and the side-by-side table read.

    ``point`` maps every name of :data:`AXES` to its value (None: the config's setting);
    ``tail_rms_e1`` and ``gain_error`` are (mean, low, high) over the bounded seeds (one run:
    (value, None, None)); ``diverged_ci`` is the Wilson 95 % interval (None without seeds).
    """

    law: str
    point: dict
    seeds: int
    diverged: int
    diverged_fraction: float
    diverged_ci: tuple | None
    tail_rms_e1: tuple
    gain_error: tuple


def law_points_of_sweep(rows: Sequence[dict]) -> list[LawPoint]:
    """:class:`LawPoint` s of :func:`sweep_law_rows` rows (one run per point)."""
    out = []
    for d in rows:
        point = {a: d.get(a) for a in AXES}
        out.append(LawPoint(d["law"], point, 1, int(d["diverged"]), float(d["diverged_fraction"]), None,
                            (d["tail_rms_e1"], None, None), (d["gain_error"], None, None)))
    return out


def law_points_of_mc(law: str, stats: Sequence["PointStats"]) -> list[LawPoint]:
    """:class:`LawPoint` s of one law's Monte Carlo statistics."""
    from study.montecarlo import wilson

    return [LawPoint(law, s.point.as_dict(), s.seeds, s.diverged, s.diverged_fraction,
                     wilson(s.diverged, s.seeds), tuple(s.tail_rms_e1), tuple(s.gain_error)) for s in stats]
