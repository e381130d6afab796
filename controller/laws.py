"""The adaptive laws: their names, parameters and the kernel's encoding of them.

Every law is one branch of the one kernel (:mod:`controller.kernel`). With
``y = Gamma phi s sgn(b)`` (``s = e'PB``, ``phi = [x1, x2, r]``) the continuous laws are
(DESIGN.md, "Adaptive laws"; derivations in docs/robust_laws.md):

==================  ==========================================================================
``plain``           th' = -y (the seed's law)
``normalised``      th' = -y / (1 + phi'phi)
``sigma``           th' = -y - sigma Gamma th
``switching_sigma`` th' = -y - sigma_s Gamma th, sigma_s = sigma * clip(|th| / m0 - 1, 0, 1)
``e_mod``           th' = -y - mu |s| Gamma th
``projection``      th' = Proj(-y): the outward component removed on |th| = th_max
``dead_zone``       th' = -y outside the zone, 0 while |s| <= s0 (or |e| <= e0)
==================  ==========================================================================

The sampled kernel takes the forward-Euler step of each, with the gains of sample k; for
``projection`` the Euler step is then projected onto the ball ``|th| <= th_max``, so the
bound holds exactly at every sample. Everything here is pure and runs at configure time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["LAWS", "LAW_ID", "LAW_PARAMS", "NLAWCOEF", "AdaptiveLaw", "LawError"]

#: The law names, in the order of their kernel ids (0 = plain).
LAWS = ("plain", "normalised", "sigma", "switching_sigma", "e_mod", "projection", "dead_zone")
#: name -> the id the kernel branches on (a float in the coefficient vector).
LAW_ID = {name: i for i, name in enumerate(LAWS)}
#: Coefficients a law occupies: [id, p1, p2] (layout in :meth:`AdaptiveLaw.coefficients`).
NLAWCOEF = 3

#: The parameters each law needs (and may be given); a config table holds them under these names.
LAW_PARAMS = {
    "plain": (),
    "normalised": (),
    "sigma": ("sigma",),
    "switching_sigma": ("sigma", "m0"),
    "e_mod": ("mu",),
    "projection": ("th_max",),
    "dead_zone": ("s0", "e0"),
}


class LawError(ValueError):
    """An adaptive law or one of its parameters is invalid (the message names it)."""


@dataclass(frozen=True)
class AdaptiveLaw:
    """One adaptive law and its parameters.

    Parameters
    ----------
    name : str
        One of :data:`LAWS`.
    sigma : float
        Leakage rate (1/s) of ``sigma`` and ``switching_sigma``, > 0.
    m0 : float
        ``switching_sigma``: the gain norm (-) below which there is no leakage, > 0; the
        leakage ramps to ``sigma`` at ``2 m0``. The law keeps the plain law's ideal-case
        guarantee when ``m0 >= |theta*|``.
    mu : float
        ``e_mod``: leakage per unit of ``|s|`` (1 / (s * unit of s)), > 0.
    th_max : float
        ``projection``: radius (-) of the ball the gains stay in, > 0; the guarantee needs
        ``th_max >= |theta*|``.
    s0, e0 : float
        ``dead_zone``: no update while ``|s| <= s0``, or while ``|e| <= e0`` (exactly one of
        the two, >= 0; the other is NaN).
    """

    name: str = "plain"
    sigma: float = math.nan
    m0: float = math.nan
    mu: float = math.nan
    th_max: float = math.nan
    s0: float = math.nan
    e0: float = math.nan

    def __post_init__(self) -> None:
        if self.name not in LAW_ID:
            raise LawError(f"law must be one of {LAWS}, got {self.name!r}")
        need = LAW_PARAMS[self.name]
        if self.name == "dead_zone":
            given = [k for k in need if not math.isnan(getattr(self, k))]
            if len(given) != 1:
                raise LawError("dead_zone needs exactly one of s0 (zone in |s|) and e0 (zone in |e|), "
                               f"got {given or 'neither'}")
            v = getattr(self, given[0])
            if not (v >= 0.0 and math.isfinite(v)):
                raise LawError(f"{given[0]} must be a finite width >= 0, got {v!r}")
            return
        for k in need:
            v = getattr(self, k)
            if math.isnan(v):
                raise LawError(f"{k} is required for law {self.name!r}")
            if not (v > 0.0 and math.isfinite(v)):
                raise LawError(f"{k} must be finite and > 0 for law = {self.name!r}, got {v!r}")

    @property
    def params(self) -> dict[str, float]:
        """The law's own parameters, {name: value} (those given, for ``dead_zone``)."""
        return {k: getattr(self, k) for k in LAW_PARAMS[self.name] if not math.isnan(getattr(self, k))}

    def coefficients(self) -> tuple[float, float, float]:
        """``(id, p1, p2)`` for the kernel's coefficient vector.

        p1, p2: sigma, m0 (sigma laws); mu, 0 (e_mod); th_max, 0 (projection);
        s0, e0 (dead_zone, -1 for the one not used); 0, 0 otherwise.
        """
        n = self.name
        if n in ("sigma", "switching_sigma"):
            return float(LAW_ID[n]), self.sigma, (self.m0 if n == "switching_sigma" else 0.0)
        if n == "e_mod":
            return float(LAW_ID[n]), self.mu, 0.0
        if n == "projection":
            return float(LAW_ID[n]), self.th_max, 0.0
        if n == "dead_zone":
            s0 = -1.0 if math.isnan(self.s0) else self.s0
            e0 = -1.0 if math.isnan(self.e0) else self.e0
            return float(LAW_ID[n]), s0, e0
        return float(LAW_ID[n]), 0.0, 0.0
