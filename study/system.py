"""The system a study runs: the regulator, the plant and the analysis quantities, from a config.

This module (and the studies that use it) holds both sides of the loop, as
validation does; the controller itself is built from the design quantities
alone. The config is :class:`dstr.config.Config`; it is read by attribute, so
nothing here imports the composition root.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from typing import TYPE_CHECKING

from controller.command import SEED_MULTISINE, Command
from controller.design import STRDesign
from controller.kernel import DirectSTR
from controller.laws import LAW_PARAMS, LAWS, AdaptiveLaw, LawError
from study.metrics import theta_star
from plant_sim.effects import Effects, Trace, effects_from_config
from plant_sim.exact import ExactPlant
from plant_sim.plant import Plant
from study.samples import UNTIL_STOPPED_N, n_samples, run_samples, until_stopped, window_samples

if TYPE_CHECKING:
    from dstr.config import AdaptationConfig, Config

__all__ = ["System", "build_system", "design_from_config", "command_from_config", "n_samples", "until_stopped",
           "run_samples", "window_samples", "UNTIL_STOPPED_N", "law_from_config"]

@dataclass(frozen=True)
class System:
    """Everything a run needs, derived once from a :class:`Config`.

    Attributes
    ----------
    design : STRDesign
        The controller's design (no plant coefficients inside).
    plant : Plant
        The plant (simulator side only).
    command : Command
        r(t).
    theta_star : ndarray
        Validation-only ideal gains.
    Ginv : ndarray
        Gamma^-1 (for V).
    """

    cfg: "Config"
    design: STRDesign
    plant: Plant
    command: Command
    theta_star: np.ndarray
    Ginv: np.ndarray
    #: the network, sensor, actuator and plant effects (simulator side only)
    effects: Effects = field(default_factory=Effects)
    #: the ``network.trace`` file's columns, or None
    trace: Trace | None = None

    @property
    def absb(self) -> float:
        return abs(self.plant.b)

    @property
    def h(self) -> float:
        return self.cfg.simulation.h

    @property
    def tau(self) -> float:
        return self.cfg.simulation.tau

    @property
    def N(self) -> int | None:
        """N = round(T / h); None for a run until stopped (``simulation.duration = inf``)."""
        if until_stopped(self.cfg):
            return None
        return n_samples(self.cfg.simulation.duration, self.cfg.simulation.h)

    def controller(self, h: float | None = None) -> DirectSTR:
        """A fresh fixed-step regulator at sample period ``h`` (default: config)."""
        a = self.cfg.adaptation
        return DirectSTR(self.design, self.h if h is None else h, a.theta0, a.xm0)

    def exact_plant(self, h: float | None = None, tau: float | None = None) -> ExactPlant:
        """A fresh exact sampled plant."""
        return ExactPlant(self.plant, self.h if h is None else h, self.tau if tau is None else tau, self.cfg.plant.x0)


def law_from_config(a: AdaptationConfig, name: str | None = None) -> AdaptiveLaw:
    """The adaptive law ``[adaptation]`` configures (or the law ``name``, with its table's
    parameters: how a sweep over laws reads them).

    Raises
    ------
    LawError
        Unknown law, a law and ``normalise = true`` that disagree, or a bad parameter; the
        message names the key.
    """
    law = a.law if name is None else name
    if law not in LAWS:
        key = "adaptation.law" if name is None else "--law"
        raise LawError(f"{key} must be one of {', '.join(LAWS)}, got {law!r}")
    if a.normalise and name is None:
        if law not in ("plain", "normalised"):
            raise LawError(f"adaptation.normalise = true is law = \"normalised\", but adaptation.law = {law!r}: "
                           "give one of them")
        law = "normalised"
    kw: dict[str, float] = {}
    if law == "dead_zone":
        dz = a.dead_zone
        if dz.on not in ("s", "e"):
            raise LawError(f"adaptation.dead_zone.on must be \"s\" (zone in |e'PB|) or \"e\" (zone in |e|), "
                           f"got {dz.on!r}")
        if not (dz.width >= 0.0 and math.isfinite(dz.width)):
            raise LawError(f"adaptation.dead_zone.width must be a finite width >= 0, got {dz.width!r}")
        kw = {"s0" if dz.on == "s" else "e0": dz.width}
    elif LAW_PARAMS[law]:
        table = getattr(a, law)  # [adaptation.<law>], its keys the law's parameter names
        kw = {k: getattr(table, k) for k in LAW_PARAMS[law]}
    try:
        out = AdaptiveLaw(law, **kw)
    except LawError as exc:  # the law names the parameter; the key is its table's
        raise LawError(f"adaptation.{law}.{exc}") from None
    if law == "projection":
        n0 = math.sqrt(sum(float(t) ** 2 for t in a.theta0))
        if not n0 <= out.th_max:
            raise LawError(f"adaptation.projection.th_max = {out.th_max!r} is below |adaptation.theta0| = "
                           f"{n0:.6g}: the initial gains would start outside the ball they are projected onto")
    return out


def design_from_config(cfg: Config, gamma_scale: float = 1.0, law: str | None = None) -> STRDesign:
    """The regulator design: reference model, Q, Gamma, sgn(b) and the law only (``law``: another
    law than the config's, with its parameters from the config's table)."""
    a = cfg.adaptation
    if a.sgn_b != 0:
        sgn_b = a.sgn_b  # told explicitly (the wrong sign is a study of its own)
    else:
        sgn_b = int(math.copysign(1.0, cfg.plant.b)) if cfg.plant.b != 0 else 0
    return STRDesign(
        cfg.reference_model.wn,
        cfg.reference_model.zeta,
        np.array(a.Q, dtype=float),
        gamma_scale * np.array(a.Gamma, dtype=float),
        sgn_b,
        law_from_config(a, law),
    )


def build_system(cfg: Config, gamma_scale: float = 1.0, law: str | None = None) -> System:
    """Build a :class:`System` (the config is assumed validated; ``law``: see
    :func:`design_from_config`)."""
    design = design_from_config(cfg, gamma_scale, law)
    plant = Plant(cfg.plant.a0, cfg.plant.a1, cfg.plant.b)
    ts = theta_star(plant.a0, plant.a1, plant.b, cfg.reference_model.wn, cfg.reference_model.zeta)
    trace = None
    if cfg.network.trace:
        from plant_sim.trace_file import read_trace

        trace = read_trace(cfg.network.trace)
    return System(cfg, design, plant, command_from_config(cfg.command), ts, np.linalg.inv(design.Gamma),
                  effects_from_config(cfg), trace)


def command_from_config(c) -> Command:
    """The :class:`controller.command.Command` a ``[command]`` table describes."""

    sines = tuple(tuple(float(v) for v in t) for t in c.sines)
    if c.kind == "sines" and not sines:
        raise ValueError("command.sines must list [amplitude, omega, phase] terms when command.kind = 'sines'")
    return Command(
        kind=c.kind,
        amplitude=c.amplitude,
        offset=c.offset,
        t0=c.t0,
        period=c.period,
        sines=sines if sines else SEED_MULTISINE,
    )
