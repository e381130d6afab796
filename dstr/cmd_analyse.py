"""`dstr analyse`: frozen-gain stability boundaries and mean-square stability under loss.

At theta = theta* the sampled loop is linear time-invariant (:mod:`study.frozen`). The command
prints its h boundary (at ``sweep.boundary_h_at_tau``, default tau = 0), its tau boundary (at
``sweep.boundary_tau_at_h``, default h = 10 ms) and the critical i.i.d. loss probability of each
direction at the config's h and tau. Each is printed beside the adaptive loop's measured boundary
where one exists: the h and tau boundaries of :func:`study.sweep.boundary_h` and
:func:`study.sweep.boundary_tau` (the very functions `dstr sweep` reports, over ``sweep.duration``
with ``sweep.boundary_tol``; ``--no-adaptive`` skips them). No adaptive loss boundary exists at a
given (h, tau): `dstr sweep --meas-loss LIST --seeds N` measures diverged fractions instead.
"""

from __future__ import annotations

import argparse
import time

from dstr.config import load_config
from dstr.output import EXIT_OK, emit
from study import frozen
from study.system import build_system

__all__ = ["cmd_analyse", "format_analysis"]


def _timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def _adaptive(sys_, which: str, at: float):
    """The adaptive loop's boundary by the sweep's own function, as a dict with its wall time."""
    from study.sweep import boundary_h, boundary_tau  # the in-process runner: only when asked for

    sw = sys_.cfg.sweep
    fn = boundary_h if which == "h" else boundary_tau
    b, wall = _timed(fn, sys_, at, sw.duration, sw.boundary_tol)
    d = b.as_dict()
    d["wall_s"] = wall
    return d


def _notes(cfg) -> list[str]:
    """What the frozen-gain model leaves out of this config."""
    nw = cfg.network
    notes = []
    if nw.jitter == "uniform" and nw.jitter_max > 0.0:
        notes.append("the config has jitter; the frozen-gain analysis assumes none")
    for name, lo in (("meas_loss", nw.meas_loss), ("act_loss", nw.act_loss)):
        if lo.p_gb > 0.0:
            notes.append(f"network.{name} is a Gilbert-Elliott chain; the critical loss is for i.i.d. Bernoulli loss")
    if nw.trace:
        notes.append("the config has a trace file; the frozen-gain analysis does not read it")
    return notes


def cmd_analyse(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    cfg = load_config(args.config)
    sys_ = build_system(cfg)
    loop = frozen.frozen_loop(sys_)
    sw = cfg.sweep
    h, tau = cfg.simulation.h, cfg.simulation.tau
    tau_at, h_at = sw.boundary_h_at_tau, sw.boundary_tau_at_h

    fh, t_fh = _timed(frozen.boundary_h, loop, tau_at)
    ft, t_ft = _timed(frozen.boundary_tau, loop, h_at)
    lm, t_lm = _timed(frozen.critical_loss, loop, h, tau, "meas")
    la, t_la = _timed(frozen.critical_loss, loop, h, tau, "act")
    adaptive = not args.no_adaptive
    ah = _adaptive(sys_, "h", tau_at) if adaptive else None
    at = _adaptive(sys_, "tau", h_at) if adaptive else None

    def fz(c, wall):
        return dict(c.as_dict(), wall_s=wall)

    obj = {
        "config": args.config,
        "theta_star": [float(v) for v in sys_.theta_star],
        "h": h,
        "tau": tau,
        "h_boundary": {"tau": tau_at, "frozen": fz(fh, t_fh), "adaptive": ah},
        "tau_boundary": {"h": h_at, "frozen": fz(ft, t_ft), "adaptive": at},
        "critical_loss": {"h": h, "tau": tau, "meas": fz(lm, t_lm), "act": fz(la, t_la), "adaptive": None},
        "adaptive_source": (f"study.sweep.boundary_h / boundary_tau (as `dstr sweep`): horizon {sw.duration:g} s, "
                            f"tol {sw.boundary_tol:g} s" if adaptive else "skipped (--no-adaptive)"),
        "notes": _notes(cfg),
    }
    obj["wall_s"] = time.perf_counter() - t_start
    emit(obj, args.json, lambda: format_analysis(obj))
    return EXIT_OK


def _s(v, digits: int = 9) -> str:
    return "none in scan" if v is None else f"{v:.{digits}f} s"


def format_analysis(obj: dict) -> str:
    """The human table of :func:`cmd_analyse`'s object."""
    hb, tb, cl = obj["h_boundary"], obj["tau_boundary"], obj["critical_loss"]
    th = ", ".join(f"{v:.7g}" for v in obj["theta_star"])
    lines = [f"frozen-gain analysis at theta* = [{th}] (r = 0), beside the adaptive loop's measured boundaries",
             f"{'':44}{'frozen (theta*)':>20}{'adaptive':>14}{'time frozen / adaptive':>26}"]

    def adaptive_cell(a):
        if a is None:
            return "-", "-"
        v = a.get("bounded")
        return (_s(v, 6) if a.get("found") else "none found"), f"{a['wall_s']:.2f} s"

    for label, b in ((f"largest stable h at tau = {hb['tau'] * 1e3:g} ms", hb),
                     (f"largest stable tau at h = {tb['h'] * 1e3:g} ms", tb)):
        f = b["frozen"]
        a_val, a_t = adaptive_cell(b["adaptive"])
        lines.append(f"{label:<44}{_s(f['value']):>20}{a_val:>14}{f['wall_s']:>14.3f} s / {a_t}")
    for d in ("meas", "act"):
        f = cl[d]
        v = "none up to 1-1e-6" if f["value"] is None else f"{f['value']:.9f}"
        label = f"critical {d} loss p at h = {cl['h'] * 1e3:g} ms, tau = {cl['tau'] * 1e3:g} ms"
        lines.append(f"{label:<44}{v:>20}{'-':>14}{f['wall_s']:>14.3f} s / -")
    f = cl["meas"]
    if f["value"] is not None:
        lines.append(f"  (mean-square stable below it; at the boundary one actuation in {1.0 / f['q']:.4g} arrives, "
                     f"a mean {f['mean_interval']:.4g} s apart; with frozen gains both directions act alike)")
    for name, b in (("h", hb), ("tau", tb)):
        f = b["frozen"]
        if f["value"] is not None and not f["interval"]:
            lines.append(f"  frozen {name}: the stable set is not an interval (stable again on {f['islands']})")
        ev = f.get("eigenvalue")
        if ev is not None:
            if abs(ev[1]) < 1e-9:
                how = ("-1: the input alternates sign every sample" if ev[0] < 0 else "+1: a slow drift")
                lines.append(f"  frozen {name} boundary: the critical eigenvalue is real, {how}")
            else:
                lines.append(f"  frozen {name} boundary: a complex pair crosses, the loop oscillates at "
                             f"{f['omega']:.4g} rad/s")
    lines.append(f"adaptive: {obj['adaptive_source']}")
    for n in obj["notes"]:
        lines.append(f"note: {n}")
    lines.append(f"total {obj['wall_s']:.2f} s")
    return "\n".join(lines)
