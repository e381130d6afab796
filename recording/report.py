"""`dstr report LOG.mcap`: a run's summary, plots and seed-format CSV, from its log alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from recording.logread import LogArrays, LogData
from study.metrics import closed_loop_metrics
from study.system import build_system

__all__ = ["CLASSIC_LATENCY_NOTE", "CLASSIC_HOPS", "latency_stats", "latency_trace", "report_log", "report_text", "write_csv", "write_plots", "envelope",
           "PLOT_COLUMNS", "END_STATUS_NAMES", "CSV_BLOCK", "hop_series", "match_applied", "sample_times",
           "HOPS_LOCKSTEP", "HOPS_REALTIME"]


#: What the report says of the hop latencies of a classic-profile log (wire.profile = "classic").
CLASSIC_LATENCY_NOTE = ("classic wire: the gains, the model and the input in this log are the wire's quantised values, "
                        "so V and its increases below are those of the quantised gains (the run's own summary has the "
                        "controller's); and the wire carries no timestamps, so the hops are not measured (only the "
                        "controller's step time, in whole us)")
#: The hops of :func:`hop_series` a classic-profile log has: the one timed within one process.
CLASSIC_HOPS = frozenset({"controller_step"})


def latency_stats(ns: np.ndarray) -> dict:
    """p50 / p99 / max of a latency sample (s); empty -> None."""
    v = np.asarray(ns, dtype=float) * 1e-9
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "p50_s": None, "p99_s": None, "max_s": None}
    return {"n": int(v.size), "p50_s": float(np.percentile(v, 50)), "p99_s": float(np.percentile(v, 99)),
            "max_s": float(v.max())}


def _timing(a: LogArrays) -> dict:
    """The per-sample timestamps (ns) of the samples with both a measurement and an actuation (a
    sample whose measurement the simulated network lost has neither): views when every sample
    has both."""
    both = a.has_meas & a.has_act
    sel = slice(None) if both.all() else both
    return {"meas_send": a.meas_send_ns[sel], "recv": a.meas_recv_ns[sel], "act_send": a.act_send_ns[sel],
            "step": a.step_ns[sel], "act_log": a.act_log_ns[sel]}


def sample_times(a: LogArrays, h: float) -> np.ndarray:
    """Each row's time [s]: k h of sample k (lockstep), of controller cycle k (real time)."""
    return a.index * h


#: The hops :func:`hop_series` gives, (label, summary key, drawn in the report's histogram):
#: lockstep (every timestamp is on the wire) and real time (the controller stamps a cycle once,
#: at its wake-up; the plant's due instants and apply times come from ``/dstr/applied``).
HOPS_LOCKSTEP = (("plant -> controller", "plant_to_controller", True),
                 ("controller step", "controller_step", False),
                 ("controller in -> out", "controller_in_to_out", True),
                 ("controller -> recorder", "controller_to_recorder", False),
                 ("sensor -> actuation sent", "sensor_to_actuator_send", True))
HOPS_REALTIME = (("plant sends late", "plant_send_late", True),
                 ("plant -> controller's cycle", "plant_to_controller_cycle", True),
                 ("controller step", "controller_step", False),
                 ("controller's cycle -> plant applies", "controller_to_plant_apply", True),
                 ("controller -> recorder", "controller_to_recorder", False),
                 ("sensor -> actuator (at the plant)", "sensor_to_actuator", True))


def hop_series(a: LogArrays, applied: dict | None = None, h: float | None = None, wire: str = "fd64") -> list:
    """Where a sample's time goes, hop by hop: ``[(label, key, drawn, ns)]``, ``ns`` a float
    array of one latency per sample [ns; NaN where the hop did not happen] (docs/logging.md
    and, for real time, docs/realtime.md "Where the latency goes").

    ``applied`` and ``h`` (the real-time plant's applied actuations, the sample time [s]) are
    needed for a real-time log's hops to and at the plant; without them those hops are empty.
    ``wire = "classic"`` (a log of the classic profile, whose frames carry no timestamps): only
    the hops measured within one process, :data:`CLASSIC_HOPS`.
    """
    if wire == "classic":
        return [hop for hop in hop_series(a, applied, h) if hop[1] in CLASSIC_HOPS]
    if a.cycle is None:
        T = _timing(a)
        v = (T["recv"] - T["meas_send"], T["step"], T["act_send"] - T["recv"], T["act_log"] - T["act_send"],
             T["act_send"] - T["meas_send"])
        return [(lab, key, drawn, np.asarray(x, dtype=float)) for (lab, key, drawn), x in zip(HOPS_LOCKSTEP, v)]
    applied = applied or {}
    empty = np.zeros(0)
    late, to_plant = empty, empty
    t_app = applied.get("t_apply", empty)
    if t_app.size and h:
        log_ns = applied["log_ns"]
        # the recorder stamps an applied actuation at t0 + int(t_apply * 1e9): t0 is the plant's
        # time 0 on the common clock, and sample k was due at t0 + k h
        t0 = int(log_ns[0]) - int(t_app[0] * 1e9)
        due = t0 + np.rint(a.meas_seq * (h * 1e9)).astype(np.int64)
        late = np.where(a.has_meas, a.meas_send_ns - due, np.nan)
        i = match_applied(a, applied)
        to_plant = np.where(i >= 0, log_ns[i] - a.act_send_ns, np.nan)
    v = (late, np.where(a.has_meas, a.meas_recv_ns - a.meas_send_ns, np.nan), a.step_ns, to_plant,
         a.act_log_ns - a.act_send_ns, applied.get("latency_s", empty) * 1e9)
    return [(lab, key, drawn, np.asarray(x, dtype=float)) for (lab, key, drawn), x in zip(HOPS_REALTIME, v)]


def _hops(a: LogArrays, applied: dict | None = None, h: float | None = None, wire: str = "fd64") -> dict:
    """p50 / p99 / max of every hop of :func:`hop_series`, by key."""
    return {key: latency_stats(ns) for _, key, _, ns in hop_series(a, applied, h, wire)}


def match_applied(a: LogArrays, applied: dict) -> np.ndarray:
    """A real-time log's rows: the index of each row's actuation among the applied ones
    (``/dstr/applied``, in log order; -1 where the plant applied none: lost on the bus, or stale).

    The plant applies actuations in the order they come, each answering the measurement whose
    plant time ``t_meas`` it carries; a cycle that used a measurement again sends another answer
    to it. Row i is matched to the applied actuation of the same ``t_meas`` and the same rank
    among the rows and among the applied actuations of that ``t_meas``.
    """
    out = np.full(a.n, -1, dtype=np.int64)
    t_e = applied.get("t_meas", np.zeros(0))
    if not a.n or not t_e.size or a.t_meas is None:
        return out
    t_r = a.t_meas
    lo = np.searchsorted(t_e, t_r, side="left")
    hi = np.searchsorted(t_e, t_r, side="right")
    idx = lo + (np.arange(a.n) - np.searchsorted(t_r, t_r, side="left"))
    ok = idx < hi
    out[ok] = idx[ok]
    return out


def latency_trace(L: LogData, applied: dict, cfg) -> dict:
    """A real-time run's timing as trace columns for the lockstep loop (:mod:`plant_sim.trace_file`).

    Row k: ``jitter_s`` = the latency the bus and the operating system added to actuation k
    (its arrival at the plant minus t_k, from ``/dstr/applied``), so that a lockstep run with
    the same ``simulation.tau`` applies u_k at t_k + tau + jitter_s[k], as the real-time plant
    did; ``act_lost`` = 1 where no actuation answering sample k was applied (lost, late or
    skipped), with jitter 0. Rows k = 0..N of the run's config.

    Parameters
    ----------
    L : LogData
        The log's records (:func:`recording.logread.read_arrays`).
    applied : dict
        Its ``/dstr/applied`` actuations as columns ``t_meas``, ``latency_s`` [s], in log order.
    cfg : dstr.config.Config
        The run's config.

    Raises
    ------
    ValueError
        The log is not of a real-time run, or holds no applied actuation.
    """
    if L.run.get("mode") != "realtime":
        raise ValueError(f"the log is of a {L.run.get('mode')!r} run; the latencies come from a real-time run's "
                         "/dstr/applied channel")
    t_meas, lat = applied["t_meas"], applied["latency_s"]
    if not t_meas.size:
        raise ValueError("the log holds no applied actuation (/dstr/applied)")
    h = cfg.simulation.h
    ks = np.rint(t_meas / h).astype(np.int64)
    T = cfg.simulation.duration
    n = int(round(T / h)) + 1 if np.isfinite(T) else int(ks.max()) + 1  # a run until stopped: up to its last sample
    jit = np.zeros(n)
    lost = np.ones(n)
    inside = np.flatnonzero((ks >= 0) & (ks < n))
    k_in, first = np.unique(ks[inside], return_index=True)  # the first actuation applied for sample k
    jit[k_in] = np.maximum(0.0, lat[inside[first]])
    lost[k_in] = 0.0
    return {"jitter_s": jit, "act_lost": lost}


def report_log(L: LogData, a: LogArrays, cfg, path, applied: dict | None = None) -> tuple[dict, object, np.ndarray]:
    """Analyse a read log: (summary dict, system, V).

    Parameters
    ----------
    L, a : LogData, LogArrays
        From :func:`recording.logread.read_arrays`.
    cfg : dstr.config.Config
        The run's config, rebuilt from the log's ``dstr.config`` record and validated.
    path : str or Path
        The log's path (named in the summary).
    applied : dict, optional
        The real-time plant's applied actuations (the third value of ``read_arrays``): a
        real-time log's hops to the plant need them.
    """
    sys_ = build_system(cfg)
    summary = {
        "log": str(path),
        "complete_file": L.complete,
        "read_error": L.error or None,
        "run": L.run,
        "messages": dict(L.counts),
        "duplicates": {k: len(v) for k, v in a.duplicates.items()},
        "missing": {k: len(v) for k, v in a.missing.items()},
        "missing_first": {k: v[:10] for k, v in a.missing.items() if v},
        "rejected": _count(r["reason"] for r in L.messages.get("rejected", [])),
        "samples": a.n,
        "expected_samples": None if sys_.N is None else sys_.N + 1,  # None: a run until stopped
        "theta_star": [float(v) for v in sys_.theta_star],
    }
    V = np.zeros(0)
    fx = L.effects
    if fx is not None:
        ml = np.asarray(fx.get("meas_lost", []), dtype=float)
        al = np.asarray(fx.get("act_lost", []), dtype=float)
        if ml.size and al.size:
            al = al * (ml == 0.0)  # an actuation is lost only if it was sent: its measurement arrived
        # the realised effects the log carries: losses the injector made (stale arrivals are the
        # plant's count, in the outcome)
        summary["effects"] = {"meas_lost": int(ml.sum()), "act_lost": int(al.sum()),
                              "samples": len(next(iter(fx.values())))}
    if a.n:
        lim = cfg.limits
        keep = ~a.lost if a.lost is not None and a.lost.any() else slice(None)
        # a sample without a measurement has no x: the figures are over the measured samples (and
        # with sensor effects the log's x is the measurement, not the plant's state)
        m, Vk = closed_loop_metrics(a.x[keep], a.xm[keep], a.theta[keep], sys_.theta_star, sys_.design.P, sys_.Ginv,
                                    sys_.absb, lim.x_bound, lim.theta_bound)
        V = np.full(a.n, np.nan)
        V[np.arange(a.n)[keep][: Vk.shape[0]]] = Vk
        summary.update({"theta_final": m.theta_final, "tail_rms_e1": m.tail_rms_e1, "max_dV": m.max_dV,
                        "sum_pos_dV": m.sum_pos_dV, "diverged": m.diverged, "steps": m.steps,
                        "latency": _hops(a, applied, cfg.simulation.h, cfg.wire.profile)})
        if cfg.wire.profile == "classic":
            summary["latency_note"] = CLASSIC_LATENCY_NOTE
        if a.cycle is not None:
            summary["cycles_not_stepped"] = len(a.not_stepped)
        if sys_.N is not None and a.n < sys_.N + 1:
            summary["note"] = (f"log holds samples 0..{a.n - 1} of 0..{sys_.N}; metrics (tail window "
                               f"included) are over the samples present")
    ends = L.messages.get("end", [])
    summary["end_status"] = ends[0]["status"] if ends else None
    summary["end_status_name"] = END_STATUS_NAMES.get(summary["end_status"]) if ends else None
    if summary["end_status_name"] == "diverged" and "diverged" in summary:
        # the offending sample itself is never on the wire (it may not even be finite): END says it
        summary["diverged"] = True
        summary["note"] = (summary.get("note", "") + "; " if summary.get("note") else "") + (
            f"the run stopped as diverged (END status 3) after sample {a.n - 1}")
    outcome = _metadata_json(L.metadata.get("dstr.outcome"))
    summary["outcome"] = outcome or None
    summary["counters"] = (outcome or {}).get("counters", {})
    return summary, sys_, V


#: END status codes (controller.service / plant_sim.service).
END_STATUS_NAMES = {0: "complete", 1: "peer_lost", 2: "interrupted", 3: "diverged"}


def _metadata_json(md: dict | None) -> dict:
    out: dict = {}
    for k, v in (md or {}).items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def _count(items) -> dict:
    out: dict = {}
    for i in items:
        out[i] = out.get(i, 0) + 1
    return out


#: Rows of the CSV formatted at once (memory: that many rows, whatever the log's length).
CSV_BLOCK = 1 << 16


def write_csv(path, sys_, a: LogArrays, V: np.ndarray) -> None:
    """The seed's CSV format from a log, every sample, written :data:`CSV_BLOCK` rows at a time."""
    from study.continuous import CSV_HEADER

    with open(path, "w") as f:
        f.write(CSV_HEADER + "\n")
        ts = sample_times(a, sys_.h)
        for k0 in range(0, a.n, CSV_BLOCK):
            sl = slice(k0, min(a.n, k0 + CSV_BLOCK))
            t = ts[sl]
            e = a.x[sl] - a.xm[sl]
            vdot = -np.einsum("ni,ij,nj->n", e, sys_.design.Q, e)
            cols = np.column_stack([t, a.r[sl], a.x[sl], a.xm[sl], e, a.theta[sl], a.u[sl], V[sl], vdot])
            np.savetxt(f, cols, delimiter=",", fmt="%.17g")


#: Columns a time-series plot of the report draws at most: above this many samples per series,
#: each column shows the minimum and the maximum of its samples (:func:`envelope`), which is what
#: the plot's ~900 pixel columns can show of them at all.
PLOT_COLUMNS = 1000


def envelope(t: np.ndarray, y: np.ndarray, columns: int = PLOT_COLUMNS) -> tuple[np.ndarray, np.ndarray]:
    """A long series cut into ``columns`` equal runs of samples, each kept as its minimum and its
    maximum, in the order they occur: a line through these points covers every value the series
    takes in each column, so no peak is lost on the screen, in 2 ``columns`` points.

    Parameters
    ----------
    t : (n,) ndarray
        Sample times (s), increasing.
    y : (n,) ndarray
        Values; NaN (no sample) is skipped, and a column of NaN only stays NaN (a gap).
    columns : int
        Number of columns (>= 1).

    Returns
    -------
    (t, y) : ndarrays
        The series itself when ``n <= 2 columns``; else 2 ``columns`` times and values.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(t)
    if n <= 2 * columns:
        return t, y
    edges = np.linspace(0, n, columns + 1).astype(np.int64)
    nan = np.isnan(y)
    lo_v = np.where(nan, np.inf, y)
    hi_v = np.where(nan, -np.inf, y)
    i_lo = _arg_reduceat(lo_v, edges, np.minimum.reduceat(lo_v, edges[:-1]))
    i_hi = _arg_reduceat(hi_v, edges, np.maximum.reduceat(hi_v, edges[:-1]))
    first = i_lo <= i_hi
    idx = np.stack([np.where(first, i_lo, i_hi), np.where(first, i_hi, i_lo)], axis=1).reshape(-1)
    return t[idx], y[idx]


def _arg_reduceat(v: np.ndarray, edges: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Index of the first element of each run ``edges[i]:edges[i+1]`` of ``v`` that equals
    ``target[i]`` (its reduced value)."""
    run = np.repeat(np.arange(len(edges) - 1), np.diff(edges))
    hit = np.flatnonzero(v == target[run])
    first = np.full(len(edges) - 1, -1, dtype=np.int64)
    first[run[hit[::-1]]] = hit[::-1]  # the last write wins: the first hit of each run
    return np.where(first >= 0, first, edges[:-1])


def write_plots(out_dir, sys_, a: LogArrays, V: np.ndarray, hops: dict | None,
                config_name: str | None = None, applied: dict | None = None) -> list[str]:
    """PNG plots: states, tracking error, gains with theta*, V, latency histogram.

    ``config_name`` names the run in every title, with its h and tau (`dstr report`
    passes the run id, or the log's file name); None: no such suffix. ``applied``: a real-time
    log's applied actuations, for its hops to the plant (:func:`hop_series`).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    def g(v: float) -> str:  # 3 significant figures, plain notation
        return f"{float(f'{v:.3g}'):g}" if v else "0"

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = sample_times(a, sys_.h)
    files = []
    suffix = (f"\nrun: {config_name}, h = {g(sys_.h * 1e3)} ms, tau = {g(sys_.tau * 1e3)} ms"
              if config_name else "")  # a title's second line
    drawn = suffix  # the time series' titles: a long run also says how it is drawn (the CSV has every sample)
    if a.n > 2 * PLOT_COLUMNS:
        drawn += (f"\n{a.n:,} samples drawn as the min and max of each of {PLOT_COLUMNS:,} runs of "
                  f"{a.n / PLOT_COLUMNS:.3g} samples")

    def curve(ax, y, *args, **kw):
        return ax.plot(*envelope(t, y), *args, **kw)

    def fig_ax(*shape, size, **kw):
        return plt.subplots(*shape, figsize=size, layout="constrained", **kw)

    def save(fig, name):
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(str(p))

    fig, ax = fig_ax(2, 1, size=(8, 5.2), sharex=True)
    for i in range(2):
        curve(ax[i], a.x[:, i], label=f"plant x{i + 1}")
        curve(ax[i], a.xm[:, i], "--", label=f"reference model xm{i + 1}")
        ax[i].set_ylabel(f"x{i + 1}, xm{i + 1}")
        ax[i].legend(loc="upper right", fontsize=8)
        ax[i].grid(True)
    ax[1].set_xlabel("t [s]")
    fig.suptitle("Plant states x and reference-model states xm" + drawn, fontsize=10)
    save(fig, "states.png")

    fig, ax = fig_ax(size=(8, 3.6))
    e = a.x - a.xm
    curve(ax, e[:, 0], label="e1 = x1 - xm1")
    curve(ax, e[:, 1], label="e2 = x2 - xm2")
    ax.axhline(0.0, color="0.3", lw=0.6)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tracking error e1, e2")
    ax.set_title("Tracking error e = x - xm" + drawn, fontsize=10)
    ax.grid(True)
    ax.legend(loc="upper right", fontsize=8)
    save(fig, "tracking_error.png")

    fig, ax = fig_ax(size=(8.8, 4))
    names = (r"$\hat\theta_1$", r"$\hat\theta_2$", r"$\hat\theta_r$")
    stars = (r"$\theta_1^*$", r"$\theta_2^*$", r"$\theta_r^*$")
    handles = []
    for i in range(3):
        (ln,) = curve(ax, a.theta[:, i], label=names[i])
        ts = float(sys_.theta_star[i])
        ax.axhline(ts, color=ln.get_color(), ls=":", lw=1.3)
        handles += [ln, Line2D([], [], color=ln.get_color(), ls=":", lw=1.3, label=f"{stars[i]} = {ts:.4g}")]
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"gain $\theta$")
    ax.set_title("Adaptive gains (solid) and ideal gains theta* (dotted)" + drawn, fontsize=10)
    ax.grid(True)
    fig.legend(handles=handles, loc="outside right center", fontsize=9)
    save(fig, "gains.png")

    fig, ax = fig_ax(size=(8, 3.6))
    curve(ax, V)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("V")
    ax.set_title(r"Lyapunov function $V = e^T P e + |b|\,\tilde\theta{}^T \Gamma^{-1} \tilde\theta$,"
                 r" $\tilde\theta = \hat\theta - \theta^*$" + drawn, fontsize=10)
    ax.grid(True)
    save(fig, "lyapunov.png")

    series = [(lab, key, (v * 1e-3)[np.isfinite(v)]) for lab, key, drawn, v in hop_series(a, applied, sys_.h)
              if drawn and (hops is None or key in hops)]  # the summary's hops: a classic log has fewer
    hi_us = max((float(np.percentile(us, 99.5)) * 1.2 for _, _, us in series if us.size), default=1.0) + 1.0
    unit, scale = ("ms", 1e-3) if hi_us > 5000.0 else ("µs", 1.0)
    bins = np.linspace(0.0, hi_us * scale, 121)
    fig, ax = fig_ax(size=(8.4, 3.8))
    beyond = []
    for lab, key, us in series:
        if not us.size:
            continue
        st = (hops or {}).get(key) or {}
        if st.get("p50_s") is not None:
            lab += f"  (p50 {g(st['p50_s'] * 1e6 * scale)}, p99 {g(st['p99_s'] * 1e6 * scale)} {unit})"
        ax.hist(us * scale, bins=bins, histtype="step", label=lab)
        n_out = int(np.count_nonzero(us > hi_us))
        if n_out:
            mx = float(us.max())
            beyond.append(f"{n_out} {lab.split('  ')[0]} (max {g(mx * 1e-3)} ms)" if mx > 1e4 else
                          f"{n_out} {lab.split('  ')[0]} (max {g(mx * scale)} {unit})")
    ax.set_yscale("log")
    ax.set_xlim(0.0, bins[-1])
    ax.set_xlabel(f"latency [{unit}]")
    ax.set_ylabel("samples per bin")
    ax.set_title("Latency per sample, by hop" + suffix, fontsize=10)
    if beyond:
        ax.text(0.99, 0.60, "samples beyond the axis (1.2 x the largest p99.5):\n" + "\n".join(beyond), transform=ax.transAxes,
                ha="right", va="top", fontsize=7, color="0.25")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, which="major")
    save(fig, "latency.png")
    return files


def report_text(s: dict) -> str:
    """The human summary of :func:`report_log`'s dict."""
    lines = [f"log {s['log']} ({'complete' if s['complete_file'] else 'recovered: no footer'})",
             (f"  run {s['run'].get('run_id')} over {s['run'].get('transport')}, samples {s['samples']} of "
              f"{s['expected_samples'] if s['expected_samples'] is not None else '(a run until stopped)'}"
              if "cycles_not_stepped" not in s else
              f"  real-time run {s['run'].get('run_id')} over {s['run'].get('transport')}: {s['samples']} controller "
              f"cycles stepped, {s['cycles_not_stepped']} did not, of {s['expected_samples'] or 'a run until stopped'} "
              "plant samples; each cycle is paired with the measurement it used"),
             f"  messages {s['messages']}", f"  duplicates {s['duplicates']}  missing {s['missing']}"]
    lines.append("  rejected frames in the log, by reason: "
                 + (", ".join(f"{k} {v}" for k, v in sorted(s["rejected"].items())) or "none"))
    if s["end_status"] is not None:
        lines.append(f"  END status {s['end_status']} ({s['end_status_name'] or 'abort'})")
    out = s["outcome"]
    if out:
        st = ", ".join(f"{r} {v}" for r, v in out.get("status", {}).items())
        ex = ", ".join(f"{r} {v}" for r, v in out.get("exits", {}).items())
        lines.append(f"  run outcome: {st} (exits: {ex})"
                     + (f", interrupted by {out['interrupted_by']}" if out.get("interrupted_by") else ""))
        for role, msg in out.get("messages", {}).items():
            lines.append(f"    {role}: {msg}")
        for role, c in s["counters"].items():
            lines.append(f"  frames rejected/ignored by the {role}: "
                         + (", ".join(f"{k} {v}" for k, v in sorted(c.items())) or "none"))
    if s.get("effects"):
        fx = s["effects"]
        stale = ((out or {}).get("effects") or {}).get("plant", {}).get("stale")
        lines.append(f"  simulated effects (realised, in the log): measurements lost {fx['meas_lost']}, actuations "
                     f"lost {fx['act_lost']}" + (f", stale arrivals dropped {stale}" if stale is not None else "")
                     + "; the figures below are over the measured samples, of the measured state")
    if s.get("latency_note"):
        lines.append(f"  {s['latency_note']}")
    if "theta_final" in s:
        lines += ["  Final adaptive gains: " + ", ".join("n/a" if v is None else f"{v:.8f}" for v in s["theta_final"]),
                  "  Tail RMS of e1: " + ("n/a" if s["tail_rms_e1"] is None else f"{s['tail_rms_e1']:.9f}"),
                  "  Max sampled increase of V: " + ("n/a" if s["max_dV"] is None else f"{s['max_dV']:.6e}")]
        for hop, st in s["latency"].items():
            if st["n"]:
                lines.append(f"  latency {hop:<24} p50 {st['p50_s'] * 1e6:8.1f} us  p99 {st['p99_s'] * 1e6:8.1f} us"
                             f"  max {st['max_s'] * 1e6:8.1f} us")
    return "\n".join(lines)
