"""`dstr run`: start the plant simulator and the controller as separate processes.

The launcher validates the config (exit 2 before anything starts), picks a
fresh run id and per-run endpoints, starts `dstr record` (unless disabled),
`dstr controller` and `dstr plant` (in lockstep forked by :mod:`dstr.zygote`,
a process that has loaded their kernels and holds no Zenoh session, never by
the launcher, which may; in real time as fresh interpreters with
:mod:`subprocess`), waits for them with timeouts, stops the
survivor when one side fails, reports each exit status and prints the run's
summary. ``transport = "inproc"`` runs both services as threads of this
process instead.

Interrupts. `dstr run` turns SIGINT, SIGTERM and SIGHUP into one orderly
shutdown: stop the plant and the controller (SIGTERM, wait, SIGKILL after a
grace period), then let the recorder finalise the MCAP file (SIGINT, wait),
then report ``interrupted`` (exit 130). Signals are held back while a child
is being spawned, so no child is ever started without being tracked, and
further signals during the shutdown do not cut it short. Children also get
SIGTERM if the launcher itself dies (see :mod:`dstr.processes`).

Runs until stopped. With ``simulation.duration = inf`` a signal is the normal
end of the run: the same shutdown (the plant first, so that the controller
hears its END), then the full summary with status ``stopped``, computed over
the window of samples the processes kept (``metrics_window``), and exit 0, or
3 when the log is incomplete.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from study.metrics import Metrics, closed_loop_metrics
from dstr.output import EXIT_FAIL, EXIT_INTERRUPTED, EXIT_LOG_INCOMPLETE, EXIT_OK, emit
from dstr.config import Config, ConfigError, config_to_dict, load_config, with_overrides
from dstr.endpoints import dump_plan, plan_endpoints
from dstr.processes import OffLoopCpu
from dstr.summary import outcome_json, realtime_report, summary_text
from dstr.zygote import Child, ZygoteError, shared_zygote
from recording.results import load_result
from study.system import build_system, until_stopped, window_samples

__all__ = ["RunOutcome", "RunInterrupted", "new_run_id", "run", "cmd_run", "summarise",
           "install_signal_handlers"]


def new_run_id() -> str:
    """A fresh run id: UTC time plus 32 random bits (unique across concurrent runs)."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + secrets.token_hex(4)


@dataclass
class RunOutcome:
    """Everything a run produced.

    Attributes
    ----------
    status : str
        ``complete``, ``diverged``, ``peer_lost``, ``failed``, ``interrupted`` or (a run
        until stopped, ended by a signal) ``stopped``.
    exits : dict
        Exit status per process role (``None`` for in-process threads).
    x, u, xm, theta, r : ndarray
        Per-sample trajectories (plant state, applied actuation, model state,
        gains before the update, command), length N + 1; for a run until stopped,
        the samples of ``metrics_window`` only.
    metrics_window : list of 2 ints or None
        ``[k_first, k_last]``: the samples the metrics and the arrays cover (every
        sample of a finite run; the retained window of a run until stopped).
    stopped_by : str or None
        The signal that stopped a run until stopped.
    """

    run_id: str
    transport: str
    status: str
    exits: dict
    messages: dict
    metrics: Metrics | None
    steps: int
    steps_per_s: float
    wall_s: float
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    xm: np.ndarray | None = None
    theta: np.ndarray | None = None
    r: np.ndarray | None = None
    counters: dict = field(default_factory=dict)
    log: str | None = None
    plant: dict | None = None
    controller: dict | None = None
    recorder: dict | None = None
    first_failure: str | None = None
    #: True when the log holds every frame the loop sent; None when no log was recorded
    log_complete: bool | None = None
    #: frames the log misses, per channel: ranges [first, last] of sequence numbers
    log_missing: dict = field(default_factory=dict)
    metrics_window: list | None = None
    stopped_by: str | None = None

    @property
    def loop_s(self) -> float:
        """Wall time of the loop [s]: ``steps`` at ``steps_per_s`` (0 when nothing ran)."""
        return self.steps / self.steps_per_s if self.steps_per_s > 0 else 0.0


class RunInterrupted(KeyboardInterrupt):
    """:func:`run` was interrupted; every child was stopped and the log finalised first.

    Attributes
    ----------
    signame : str
        ``SIGINT``, ``SIGTERM`` or ``SIGHUP``.
    exits, messages : dict
        Exit status and last stderr lines per child role.
    log : str or None
        The MCAP log (finalised unless the recorder had to be killed).
    """

    def __init__(self, signame: str, exits: dict, messages: dict, log: str | None,
                 log_finalised: bool = False) -> None:
        super().__init__(signame)
        self.signame = signame
        self.exits = exits
        self.messages = messages
        self.log = log
        self.log_finalised = log_finalised


# Signal deferral: while a child is being spawned (or during the shutdown) a signal is
# noted instead of raising, so the launcher never loses track of a child it started.
_deferral = {"depth": 0, "pending": None}


def _on_signal(signum, frame) -> None:
    name = signal.Signals(signum).name
    if _deferral["depth"]:
        _deferral["pending"] = _deferral["pending"] or name
        return
    raise KeyboardInterrupt(name)


def install_signal_handlers() -> dict:
    """Route SIGINT, SIGTERM and SIGHUP to the launcher's interrupt path (main thread only).

    Returns the previous handlers (for :func:`signal.signal` to restore).
    """
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        old[sig] = signal.signal(sig, _on_signal)
    return old


@contextlib.contextmanager
def _signals_deferred(raise_after: bool = True):
    if threading.current_thread() is not threading.main_thread():
        yield  # signals are only ever handled on the main thread
        return
    _deferral["depth"] += 1
    try:
        yield
    finally:
        _deferral["depth"] -= 1
        pending = _deferral["pending"]
        if _deferral["depth"] == 0:
            _deferral["pending"] = None
            if pending and raise_after:
                raise KeyboardInterrupt(pending)


def summarise(sys_, plant: dict | None, ctrl: dict | None) -> tuple[Metrics | None, dict]:
    """Metrics of a bus run from the two sides' per-sample records (the one metrics module).

    A run that a side stopped as ``diverged`` keeps the offending sample (its
    state or gains past the bound) as the last row, so the metrics say diverged.
    The records of a run until stopped are windows (row i is sample ``first + i``):
    the metrics are those of the samples both sides still hold, final gains at the
    last, tail RMS over the window's final quarter, max dV over the window; the
    returned arrays hold ``metrics_window`` = [k_first, k_last] too.
    """
    if plant is None or ctrl is None or "u" not in plant:
        return None, {}  # real-time runs are summarised by study.realtime_summary
    n_done = int(min(plant["steps"], ctrl["steps"]))
    p0, c0 = int(plant.get("first", 0)), int(ctrl.get("first", 0))
    k0 = max(p0, c0)  # the first sample both windows hold (0 for a finite run)
    rows_end = min(p0 + len(plant["x"]), c0 + len(ctrl["xm"]))
    n = n_done
    diverged = "diverged" in (plant.get("status"), ctrl.get("status"))
    if diverged and n < rows_end:
        n += 1
    if n <= k0:
        return None, {}
    x = plant["x"][k0 - p0:n - p0]
    xm = ctrl["xm"][k0 - c0:n - c0]
    th = ctrl["theta"][k0 - c0:n - c0]
    lim = sys_.cfg.limits
    th_m = th
    if diverged and n > n_done:
        row = n - 1 - k0
        if np.isfinite(x[row]).all() and np.isfinite(th[row]).all() and np.all(np.abs(x[row]) <= lim.x_bound) \
                and np.all(np.abs(th[row]) <= lim.theta_bound):
            # stopped for an overflow inside the step (u_k not finite), not a bound: the sample
            # counts as the diverged one all the same
            th_m = th.copy()
            th_m[row] = np.nan
    m, _ = closed_loop_metrics(x, xm, th_m, sys_.theta_star, sys_.design.P, sys_.Ginv, sys_.absb,
                               lim.x_bound, lim.theta_bound)
    return m, {"x": x, "u": plant["u"][k0 - p0:n - p0], "xm": xm, "theta": th, "r": ctrl["r"][k0 - c0:n - c0],
               "metrics_window": [k0, n - 1]}


def _child_cmd(role: str, cfg_path: Path, run_id: str, plan_json: str, out: Path, log: str | None,
               effects: Path | None = None) -> list[str]:
    """The ``dstr`` arguments of a role's process (``dstr plant|controller|record ...``)."""
    cmd = [role, "--config", str(cfg_path), "--run-id", run_id, "--endpoints", plan_json, "--out", str(out)]
    if log is not None:
        cmd += ["--log", log]
    if effects is not None:
        cmd += ["--effects", str(effects)]
    return cmd


def write_effects(sys_, path: Path) -> Path | None:
    """Realise a finite run's effects (every sample's jitter, losses and noise, by the draws the
    plant simulator makes) into a trace file for the log; None for a run without effects."""
    if not (sys_.effects.any() or sys_.trace is not None) or sys_.N is None:
        return None
    from plant_sim.effects import realise
    from plant_sim.trace_file import write_trace

    write_trace(path, realise(sys_.effects, sys_.N + 1, sys_.trace))
    return path


def _wait_file(path: Path, proc: Child | subprocess.Popen, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    return False


def _stop(proc: Child | subprocess.Popen, grace: float) -> int:
    """SIGTERM, then SIGKILL after ``grace`` seconds; returns the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode


def _tail(path: Path, n: int = 20) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


def _run_inproc(cfg: Config, run_id: str) -> tuple[dict, dict, dict]:
    from bus.settings import InprocSettings
    from bus.transport import open_transport
    from dstr.processes import make_controller_service, make_plant_service, subscriptions

    s = InprocSettings(hub_name="dstr-inproc")
    results: dict = {}
    stopped: dict = {}
    wire = {"profile": cfg.wire.profile, "h": cfg.simulation.h}
    with open_transport(s, run_id, subscriptions("controller", cfg.run.mode), **wire) as tc, \
            open_transport(s, run_id, subscriptions("plant", cfg.run.mode), **wire) as tp:
        ctrl = make_controller_service(cfg, tc, run_id)
        plant = make_plant_service(cfg, tp, run_id)
        ctrl.warm_up()  # compiled before either thread starts its loop
        plant.warm_up()
        old = {}
        if until_stopped(cfg) and threading.current_thread() is threading.main_thread():
            # a run until stopped ends on a signal: both services stop and hand back their
            # results (the window), instead of an interrupt cutting the plant's loop short
            def on_stop(signum, frame):
                stopped.setdefault("signal", signal.Signals(signum).name)
                plant.request_stop()
                ctrl.request_stop()

            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                old[sig] = signal.signal(sig, on_stop)
        th = threading.Thread(target=lambda: results.__setitem__("controller", ctrl.run()), daemon=True)
        th.start()
        try:
            results["plant"] = plant.run()
        except KeyboardInterrupt:
            plant.request_stop()
            ctrl.request_stop()
            raise
        finally:
            th.join(timeout=cfg.run.peer_timeout_s + 5.0)
            for sig, hnd in old.items():
                signal.signal(sig, hnd)
    import dataclasses

    def conv(r):
        names = [f.name for f in dataclasses.fields(r)] if dataclasses.is_dataclass(r) else r.__slots__
        return {n: getattr(r, n) for n in names}
    return conv(results["plant"]), conv(results["controller"]), stopped


def run(cfg: Config, *, log: str | None = None, record: bool = True, quiet: bool = True,
        keep_dir: bool = False, on_spawn=None, on_plan=None) -> RunOutcome:
    """Run one lockstep experiment over the configured transport.

    Parameters
    ----------
    cfg : Config
        Validated effective config.
    log : str, optional
        MCAP path; default ``<run.log_dir>/<run_id>.mcap`` when recording.
    record : bool
        Start the MCAP recorder process.
    on_spawn : callable, optional
        ``on_spawn(role, popen)`` after each child starts (tests use it to
        inject faults).
    on_plan : callable, optional
        ``on_plan(run_id, plan)`` with the per-run endpoint plan (role ->
        transport settings) before any child starts (tests use it to open a
        transport of their own on the run's bus).

    Raises
    ------
    RunInterrupted
        On SIGINT (or SIGTERM/SIGHUP with :func:`install_signal_handlers`),
        after the children were stopped and the log finalised. A run until
        stopped (``simulation.duration = inf``) is not interrupted by these: it
        returns its outcome, status ``stopped`` (``stopped_by`` names the signal).
    """
    sys_ = build_system(cfg)
    run_id = new_run_id()
    kind = cfg.transport.kind
    t0 = time.perf_counter()
    if kind == "inproc":
        plant, ctrl, stopped = _run_inproc(cfg, run_id)
        exits = {"plant": None, "controller": None}
        msgs = {k: v["message"] for k, v in (("plant", plant), ("controller", ctrl)) if v.get("message")}
        return _outcome(sys_, run_id, kind, plant, ctrl, None, exits, msgs, None, time.perf_counter() - t0,
                        stopped_by=stopped.get("signal"))
    run_dir = Path(tempfile.mkdtemp(prefix="dstr-", dir="/tmp"))
    procs: dict[str, Child | subprocess.Popen] = {}
    files = {}
    log_path = None
    try:
        cfg_path = run_dir / "config.json"
        cfg_path.write_text(json.dumps(config_to_dict(cfg)))
        plan = plan_endpoints(cfg, run_dir, record)
        plan_json = dump_plan(plan)
        if on_plan is not None:
            on_plan(run_id, plan)
        effects_path = None
        if record:
            log_path = check_log_path(log or str(Path(cfg.run.log_dir) / f"{run_id}.mcap"))
            effects_path = write_effects(sys_, run_dir / "effects.csv")
        order = (["record"] if record else []) + ["controller", "plant"]
        zyg = shared_zygote(cfg.run.startup_timeout_s, cfg.run.mode) if cfg.run.mode == "lockstep" else None
        ready = {role: Path(str(run_dir / f"{role}.npz") + ".ready") for role in order}
        for i, role in enumerate(order):
            out = run_dir / f"{role}.npz"
            err = open(run_dir / f"{role}.err", "w")
            files[role] = err
            argv = _child_cmd(role, cfg_path, run_id, plan_json, out, log_path if role == "record" else None,
                              effects_path if role == "record" else None)
            with _signals_deferred():
                if zyg is not None:
                    procs[role] = zyg.spawn(argv, err.name, name=f"dstr {role}")
                else:
                    # real time: a fresh interpreter. Forked from the zygote, the real-time loop
                    # missed 2-4 times as many deadlines here (283 and 437 against 118 and 192
                    # overruns in 20 s, alternating, bench/realtime.py --transports zenoh). All
                    # start at once: each loads its kernels, then waits for the previous one's
                    # ready file before it joins the bus (dstr.processes._warm_then_wait)
                    if i > 0:
                        argv += ["--after", str(ready[order[i - 1]])]
                    procs[role] = subprocess.Popen([sys.executable, "-m", "dstr", *argv], stdout=subprocess.DEVNULL,
                                                   stderr=err, stdin=subprocess.DEVNULL)
            if on_spawn is not None:
                on_spawn(role, procs[role])
            if zyg is not None and role in ("record", "controller") and not _wait_file(
                    ready[role], procs[role], cfg.run.startup_timeout_s):
                # the child failed or hung before opening its transport: stop everything and say why
                for p in procs.values():
                    _stop(p, 2.0)
                break
        if zyg is None:
            # real time: every process is starting; they join the bus in order
            for role in order[:-1]:
                if not _wait_file(ready[role], procs[role], cfg.run.startup_timeout_s):
                    for p in procs.values():
                        _stop(p, 2.0)
                    break
        info: dict = {}
        with OffLoopCpu(cfg):
            exits = _supervise(procs, cfg, on_loop_done=lambda ex: _write_outcome(run_dir, procs, ex), info=info)
        wall = time.perf_counter() - t0
        res = {}
        for role in ("plant", "controller", "record"):
            p = run_dir / f"{role}.npz"
            res[role] = load_result(p) if p.exists() else None
        msgs = _messages(run_dir, procs, files, exits, res)
        o = _outcome(sys_, run_id, kind, res["plant"], res["controller"], res["record"], exits, msgs, log_path, wall)
        o.first_failure = info.get("first_failure")
        return o
    except KeyboardInterrupt as exc:
        signame = str(exc) or "SIGINT"
        service = until_stopped(cfg)  # a signal is how a run until stopped ends
        with _signals_deferred(raise_after=False):  # further signals must not cut the shutdown short
            exits = _shutdown(procs, lambda ex: _write_outcome(run_dir, procs, ex, interrupted=signame,
                                                               stopped=service), plant_first=service)
            res = {r: (load_result(run_dir / f"{r}.npz") if (run_dir / f"{r}.npz").exists() else None)
                   for r in procs}
            msgs = _messages(run_dir, procs, files, exits, res)
            if service:
                o = _outcome(sys_, run_id, kind, res.get("plant"), res.get("controller"), res.get("record"), exits,
                             msgs, log_path, time.perf_counter() - t0, stopped_by=signame)
                return o
        finalised = exits.get("record") == 0 or (res.get("record") or {}).get("status") == "complete"
        raise RunInterrupted(signame, exits, msgs, log_path, finalised) from None
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        for f in files.values():
            f.close()
        if not keep_dir:
            shutil.rmtree(run_dir, ignore_errors=True)


def check_log_path(path: str) -> str:
    """The log path, once its directory exists and takes a file; else :class:`ConfigError`
    naming the path (so a run never starts whose log cannot be written)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"--log / run.log_dir: {path} is a directory, not a log file path")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p.parent, prefix=".dstr-write-test-"):
            pass
    except OSError as exc:
        raise ConfigError(f"--log / run.log_dir: cannot write the log {path}: {exc.strerror or exc}") from None
    return str(p)


def _messages(run_dir: Path, procs: dict, files: dict, exits: dict, res: dict) -> dict:
    """Last stderr lines of every child that failed or said something; names a killed one."""
    msgs = {}
    for role in procs:
        if role in files:
            files[role].close()
        text = _tail(run_dir / f"{role}.err")
        code = exits.get(role)
        if code not in (0, None) or (res.get(role) or {}).get("message"):
            msgs[role] = text or (res.get(role) or {}).get("message", "")
        if isinstance(code, int) and code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            note = f"{role} process killed by {name}"
            msgs[role] = f"{msgs[role]}\n{note}" if msgs.get(role) else note
    return msgs


def _write_outcome(run_dir: Path, procs: dict, exits: dict, interrupted: str | None = None,
                   stopped: bool = False) -> None:
    """Hand the loop's statuses and counters to the recorder, which stores them in the log
    (metadata ``dstr.outcome``) when it finalises: the report then shows them.
    ``interrupted`` names the signal; ``stopped``: it ended a run until stopped."""
    if "record" not in procs:
        return
    out: dict = {"exits": {r: exits.get(r) for r in ("plant", "controller") if r in exits},
                 "status": {}, "messages": {}, "counters": {}}
    sent: dict = {}
    if interrupted:
        out["stopped_by" if stopped else "interrupted_by"] = interrupted
    for role in ("plant", "controller"):
        p = run_dir / f"{role}.npz"
        if not p.exists():
            out["status"][role] = "no result (process died)"
            continue
        try:
            d = load_result(p)
        except Exception as exc:  # a torn file must not stop the recorder from finalising
            out["status"][role] = f"unreadable result: {exc}"
            continue
        out["status"][role] = d.get("status")
        if d.get("message"):
            out["messages"][role] = d["message"]
        out["counters"][role] = d.get("counters") or {}
        if d.get("effects"):
            out.setdefault("effects", {})[role] = d["effects"]
        sent.update(sent_frames(role, d))
    if sent:
        out["expected"] = sent
    target = run_dir / "record.npz.outcome.json"
    tmp = run_dir / "record.npz.outcome.json.tmp"
    try:
        tmp.write_text(json.dumps(out))
        tmp.replace(target)
    except OSError:
        pass


#: The launcher waits for the recorder while its progress file grows; a recorder that writes
#: nothing new for this long is hung, not slow [s], and is killed (its log keeps what it flushed).
RECORDER_STALL_S = 30.0
#: A pause of the launcher's own polling loop longer than this [s] (a stalled or starved host:
#: whatever kept the launcher off the CPU kept the recorder off it too) does not count towards
#: the recorder's stall.
LAUNCHER_GAP_S = 1.0
#: How long [s] a stalled recorder is given to write its stacks before it is killed.
RECORDER_STALL_STACKS_S = 0.5
#: A recorder that has written its result (its log is final) is killed when it has not exited
#: this long [s] after: twice a Zenoh session's bounded close (bus.zenoh_transport.CLOSE_WAIT_S).
RECORDER_CLOSE_S = 10.0
#: Whatever the progress, a finalising recorder is killed after this long [s].
RECORDER_MAX_S = 1800.0


def _finalise_recorder(rec: Child | subprocess.Popen, result: Path | None = None, stall_s: float = RECORDER_STALL_S,
                       max_s: float = RECORDER_MAX_S) -> int:
    """SIGINT the recorder and wait for it while it makes progress on its backlog.

    Progress is the frame count in ``<result>.progress`` (written at every chunk
    flush) or the appearance of its result file. No progress for ``stall_s`` (not counting
    pauses of this loop itself, :data:`LAUNCHER_GAP_S`), or ``max_s`` in all, and it is killed; once it has written its result (the log is
    finalised then) only its bus close is left, and it gets :data:`RECORDER_CLOSE_S` for that.
    """
    from recording.recorder import STACKS_SIGNAL, read_progress

    if rec.poll() is None:
        _out_of_idle(rec.pid)
        rec.send_signal(signal.SIGINT)  # drain, then finalise the MCAP file
        start = last_change = time.monotonic()
        last = read_progress(result) if result is not None else None
        done_at = None
        why = None
        prev = start
        while rec.poll() is None:
            now = time.monotonic()
            gap, prev = now - prev, now
            if gap > LAUNCHER_GAP_S:  # the recorder could not have run meanwhile either
                last_change += gap
                if done_at is not None:
                    done_at += gap
            if result is not None:
                cur = read_progress(result)
                if cur != last:
                    last, last_change = cur, now
                if done_at is None and result.exists():
                    done_at = now
            if now - start >= max_s:
                why = f"was still finalising {max_s:g} s after its stop"
            elif done_at is None and now - last_change > stall_s:
                why = f"wrote nothing for {stall_s:g} s after its stop"
            elif done_at is not None and now - done_at > RECORDER_CLOSE_S:
                why = f"had not closed its bus {RECORDER_CLOSE_S:g} s after finalising its log"
            if why is not None:
                # its stacks first (the recorder dumps them from C, whatever its main thread is
                # doing), so that the message can say where it was
                try:
                    rec.send_signal(STACKS_SIGNAL)
                    time.sleep(RECORDER_STALL_STACKS_S)
                except (OSError, ProcessLookupError):
                    pass
                rec.kill()
                break
            time.sleep(0.02)
        rec.wait(timeout=10)
        if why is not None and result is not None:  # the run's messages show the recorder's stderr
            err = result.with_name("record.err")
            try:
                site = stall_site(err.read_text(errors="replace"))
            except OSError:
                site = ""
            try:
                with open(err, "a") as f:
                    f.write(f"dstr run: the recorder {why}: killed (its log keeps what it flushed)"
                            + (f"; its main thread was at {site}" if site else "") + "\n")
            except OSError:
                pass
    return rec.returncode


def _out_of_idle(pid: int) -> None:
    """Move the recorder's main thread out of SCHED_IDLE (where a real-time recorder writes while
    its log keeps up, ``recording.recorder._WriterPriority``) before it is told to stop.

    That thread handles the stop signal and writes the log's end. Left in SCHED_IDLE on a host
    whose CPUs other work keeps busy, it would get almost no CPU: it could not even see the signal,
    and would be killed as hung. Its thread id is its process id. Linux; best effort: where this
    is not permitted, the recorder could not have entered SCHED_IDLE either."""
    if not hasattr(os, "SCHED_IDLE"):
        return
    try:
        if os.sched_getscheduler(pid) == os.SCHED_IDLE:
            os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass


def stall_site(err: str) -> str:
    """Where the recorder's main thread was, from the last faulthandler dump in its stderr:
    ``"recorder.py:210 in run_recorder <- ..."``, innermost frames first (the three innermost
    and the innermost of dstr's own); '' without a dump."""
    import re

    # faulthandler heads each thread "Thread 0x..." and the one it runs on "Current thread 0x..."
    # (a dump on a signal runs on the main thread)
    blocks = re.split(r"(?:Current thread|Thread) 0x", err)
    for b in reversed(blocks[1:]):
        frames = [ln.strip() for ln in b.splitlines()[1:] if ln.strip().startswith("File ")]
        if not any("recorder.py" in f for f in frames):
            continue

        def short(f: str) -> str:
            # 'File "/x/recording/recorder.py", line 210 in run_recorder' -> 'recorder.py:210 in run_recorder'
            try:
                path, rest = f[len('File "'):].split('", line ', 1)
                line, _, func = rest.partition(" in ")
                return f"{path.rsplit('/', 1)[-1]}:{line} in {func}"
            except ValueError:
                return f
        sites = [short(f) for f in frames[:3]]
        own = next((short(f) for f in frames if "/site-packages/" not in f and "/lib/python" not in f), None)
        if own and own not in sites:
            sites.append(f"... {own}")
        return " <- ".join(sites)
    return ""


def _log_completeness(plant: dict | None, ctrl: dict | None, rec: dict | None, msgs: dict) -> tuple[bool, dict]:
    """Whether the log holds every frame the loop sent, and the ranges it misses per channel.

    The recorder's own verdict when it had the loop's counts; after a disk failure,
    everything from the first sample not on disk; a recorder that left no result
    (killed) has a readable prefix whose extent only `dstr report` can tell.
    """
    from recording.seqranges import missing_ranges

    sent = {}
    for role, res in (("plant", plant), ("controller", ctrl)):
        if res:
            sent.update(sent_frames(role, res))
    if rec is None:
        msgs.setdefault("record", "the recorder left no result: the log is a readable prefix "
                                  "(`dstr report` shows how far it goes)")
        return False, {}
    if rec.get("status") == "disk_error":
        msgs["record"] = rec.get("message", "log write failed")
        # per channel, everything after the newest frame a written chunk held
        on_disk = rec.get("disk_on_disk") or {}
        out = {}
        for ch, r in sent.items():
            last = int(on_disk.get(ch, -1))
            if m := missing_ranges(r, [[0, last]] if last >= 0 else []):
                out[ch] = m
        return False, out
    missing = {k: v for k, v in (rec.get("log_missing") or {}).items() if v}
    if rec.get("queue_dropped"):
        msgs["record"] = ("the recorder fell so far behind that its receive queue was full; dropped, not "
                          "logged: " + ", ".join(f"{k} {v}" for k, v in rec["queue_dropped"].items()))
    return bool(rec.get("log_complete")), missing


def sent_frames(role: str, res: dict) -> dict:
    """The sequence numbers a loop process sent, per channel, as ranges ``[[lo, hi], ...]``.

    From the counters and ranges the services report (``meas_sent``; the lockstep
    controller's ``steps``; the real-time controller's ``ran``), so they are exact
    however long the run, when the per-sample arrays are only a window of it.
    """
    from recording.seqranges import ranges_of

    def upto(n: int) -> list:
        return [[0, int(n) - 1]] if int(n) > 0 else []

    if role == "plant":
        if (res.get("effects") or {}).get("meas_lost"):
            # the injector lost some: not sent (a run that loses measurements is finite, so the
            # arrays hold every sample)
            return {"meas": ranges_of(np.flatnonzero(np.asarray(res["meas_send_ns"]) != 0))}
        if "meas_sent" in res:  # measurements 0..meas_sent - 1, in order
            return {"meas": upto(res["meas_sent"])}
        if "meas_send_ns" in res:
            return {"meas": ranges_of(np.flatnonzero(np.asarray(res["meas_send_ns"]) != 0))}
    if role == "controller":
        if "act_send_ns" in res:  # lockstep: actuation and telemetry k for k = 0..steps - 1
            r = upto(res["steps"]) if "first" in res else ranges_of(np.flatnonzero(np.asarray(res["act_send_ns"]) != 0))
            if res.get("held"):
                # no actuation for a sample whose measurement was lost; its telemetry goes out
                return {"act": ranges_of(np.flatnonzero(np.asarray(res["act_send_ns"]) != 0)), "tele": r}
            return {"act": r, "tele": r}
        if "ran" in res:  # real time: one of each per cycle that ran (seq = cycle)
            r = [[int(a), int(b)] for a, b in res["ran"]]
            return {"act": r, "tele": r}
        if "log" in res:
            r = ranges_of(np.flatnonzero(np.isfinite(np.asarray(res["log"])[:, 0])))
            return {"act": r, "tele": r}
    return {}


#: A run until stopped stops its plant first and gives it this long [s] before the controller
#: gets its SIGTERM: the controller then hears the plant's END (status 2) and ends ``stopped``,
#: instead of the plant timing the stopped controller out as lost.
PLANT_FIRST_S = 1.0


def _shutdown(procs: dict, on_loop_done=None, grace: float = 5.0, plant_first: bool = False) -> dict:
    """Interrupt path: stop plant and controller (together, or the plant first), then finalise
    the recorder."""
    loop_roles = [r for r in ("plant", "controller") if r in procs]
    if plant_first and "plant" in procs and procs["plant"].poll() is None:
        try:
            procs["plant"].send_signal(signal.SIGTERM)
            procs["plant"].wait(timeout=PLANT_FIRST_S)
        except (OSError, subprocess.TimeoutExpired):
            pass
    for r in loop_roles:
        if procs[r].poll() is None:
            try:
                procs[r].send_signal(signal.SIGTERM)
            except OSError:
                pass
    end = time.monotonic() + grace
    for r in loop_roles:
        try:
            procs[r].wait(timeout=max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            procs[r].kill()
            procs[r].wait(timeout=10)
    return _end_of_loop(procs, {r: procs[r].returncode for r in loop_roles}, on_loop_done)


def _end_of_loop(procs: dict, exits: dict, on_loop_done) -> dict:
    """Plant and controller have ended: hand over their exits, then finalise the recorder."""
    if on_loop_done is not None:
        try:
            on_loop_done(exits)
        except Exception:
            pass
    if "record" in procs:
        exits["record"] = _finalise_recorder(procs["record"], _record_result(procs["record"]))
    return exits


def _record_result(rec: Child | subprocess.Popen) -> Path | None:
    """The recorder's ``--out`` path, from its command line."""
    args = rec.args if isinstance(rec.args, list) else []
    return Path(args[args.index("--out") + 1]) if "--out" in args else None


def _supervise(procs: dict, cfg: Config, on_loop_done=None, info: dict | None = None) -> dict:
    """Wait for plant and controller; stop the survivor if one fails; then stop the recorder.

    ``on_loop_done(exits)`` runs after the loop processes ended, before the
    recorder is stopped; ``info["first_failure"]`` names the role whose
    failure was seen first.
    """
    loop_roles = [r for r in ("plant", "controller") if r in procs]
    grace = cfg.run.peer_timeout_s + 5.0
    failed_at = None
    info = {} if info is None else info
    while True:
        codes = {r: procs[r].poll() for r in loop_roles}
        if all(c is not None for c in codes.values()):
            break
        if failed_at is None and any(c not in (None, 0) for c in codes.values()):
            failed_at = time.monotonic()
            info["first_failure"] = next(r for r, c in codes.items() if c not in (None, 0))
        if failed_at is not None and time.monotonic() - failed_at > grace:
            for r in loop_roles:
                _stop(procs[r], 2.0)
            break
        if "record" in procs and procs["record"].poll() not in (None, 0) and failed_at is None:
            failed_at = time.monotonic()  # the recorder died: let the loop finish, report it
        time.sleep(0.02)
    exits = {r: procs[r].returncode for r in loop_roles}
    if failed_at is None and any(c not in (None, 0) for c in exits.values()):
        info["first_failure"] = next(r for r in loop_roles if exits[r] not in (None, 0))
    return _end_of_loop(procs, exits, on_loop_done)


def _outcome(sys_, run_id, kind, plant, ctrl, rec, exits, msgs, log_path, wall,
             stopped_by: str | None = None) -> RunOutcome:
    """The run's :class:`RunOutcome` from the processes' results. ``stopped_by``: the signal
    that ended a run until stopped (its normal end: status ``stopped``)."""
    metrics, arrays = summarise(sys_, plant, ctrl)
    statuses = [d.get("status") for d in (plant, ctrl) if d]
    loop_exits = [exits.get(r) for r in ("plant", "controller")]
    service = until_stopped(sys_.cfg)
    # a run until stopped ends "stopped" (or, at the wire's last seq, "complete")
    ok = ("complete", "stopped") if service else ("complete",)
    if "interrupted" in statuses:
        status = "interrupted"
    elif "diverged" in statuses:
        status = "diverged"
    elif "peer_lost" in statuses:
        status = "peer_lost"  # the survivor's verdict (the lost side may have left no result)
    elif plant is None or ctrl is None:
        # stopped before a side was up (a side the stop signal itself ended before it had its
        # handler counts): nothing failed; a side killed after its grace did
        early = (0, None, EXIT_INTERRUPTED, -signal.SIGTERM, -signal.SIGINT, -signal.SIGHUP)
        status = ("stopped" if service and stopped_by and all(s in ok for s in statuses)
                  and all(c in early for c in loop_exits) else "failed")
    elif any(s not in ok for s in statuses) or any(c not in (0, None) for c in loop_exits):
        status = "failed"
    elif metrics is not None and metrics.diverged:
        status = "diverged"
    elif service and (stopped_by or "stopped" in statuses):
        status = "stopped"
    else:
        status = "complete"
    if "record" in exits and exits["record"] not in (0, None) and status in ("complete", "stopped"):
        if rec and rec.get("status") == "disk_error":
            pass  # reported as an incomplete log (below), with the sample where the disk failed
        elif rec and rec.get("status") == "complete":
            msgs.setdefault("record", "")
            msgs["record"] += (f"\nrecorder exited with {exits['record']} after it had finalised the log "
                               "(its bus close hung)")
        else:
            status = "failed"
            msgs.setdefault("record", f"recorder exited with {exits['record']}")
    steps = int(plant["steps"]) if plant else 0
    pw = float(plant["wall_s"]) if plant else 0.0
    if ctrl and "cycles" in ctrl:
        steps = int(ctrl["cycles"])
    counters = {}
    for name, d in (("plant", plant), ("controller", ctrl)):
        if d and d.get("counters"):
            counters[name] = d["counters"]
    log_complete, log_missing = None, {}
    if log_path is not None:
        log_complete, log_missing = _log_completeness(plant, ctrl, rec, msgs)
    return RunOutcome(run_id, kind, status, exits, msgs, metrics, steps, steps / pw if pw > 0 else 0.0, wall,
                      counters=counters, log=log_path, plant=plant, controller=ctrl, recorder=rec, **arrays,
                      log_complete=log_complete, log_missing=log_missing,
                      stopped_by=stopped_by if service else None)


def cmd_run(args: argparse.Namespace) -> int:
    on_main = threading.current_thread() is threading.main_thread()
    old = install_signal_handlers() if on_main else {}
    try:
        return _cmd_run(args)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _cmd_run(args: argparse.Namespace) -> int:
    cfg = with_overrides(load_config(args.config), h=args.h, tau=args.tau, duration=args.duration,
                         transport=args.transport, mode=args.mode)
    sys_ = build_system(cfg)
    record = cfg.run.record and not args.no_log and cfg.transport.kind != "inproc"
    if not args.json:
        horizon = (f"until stopped (SIGINT or SIGTERM; keeping the last {window_samples(cfg):,} samples)"
                   if until_stopped(cfg) else f"T={cfg.simulation.duration:g} s")
        print(f"dstr run: {cfg.run.mode} over {cfg.transport.kind}, h={cfg.simulation.h:g} s, "
              f"tau={cfg.simulation.tau:g} s, {horizon} ...", file=sys.stderr)
    try:
        o = run(cfg, log=args.log, record=record)
    except RunInterrupted as exc:
        exits = ", ".join(f"{r} exit {c}" for r, c in exc.exits.items())
        log_note = ""
        if exc.log:
            ok = exc.log_finalised
            log_note = f"; log {'finalised' if ok else 'NOT finalised (recorder exit %s)' % exc.exits.get('record')}: {exc.log}"
        print(f"dstr run: interrupted by {exc.signame}; children stopped ({exits}){log_note}", file=sys.stderr)
        if exc.log and not exc.log_finalised and exc.messages.get("record"):
            # say why: the recorder's last words (a hung close dumps its stack there)
            print("dstr run: recorder said:\n  " + exc.messages["record"].replace("\n", "\n  "), file=sys.stderr)
        if args.json:
            print(json.dumps({"status": "interrupted", "signal": exc.signame, "exits": exc.exits,
                              "messages": exc.messages, "log": exc.log}))
        return EXIT_INTERRUPTED
    except KeyboardInterrupt as exc:  # before any child started, or an in-process (inproc) run
        print(f"dstr run: interrupted by {exc or 'SIGINT'}; stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ZygoteError as exc:  # nothing ran: the processes could not be started
        print(f"dstr run: cannot start the run's processes: {exc}", file=sys.stderr)
        return EXIT_FAIL
    out = outcome_json(o, sys_)
    if cfg.run.mode == "realtime":
        human = realtime_report(cfg, o, out)
    else:
        human = lambda: summary_text(o, sys_)  # noqa: E731
    emit(out, args.json, human)
    if o.status in ("complete", "stopped"):  # stopped: the normal end of a run until stopped
        return EXIT_OK if o.log_complete in (True, None) else EXIT_LOG_INCOMPLETE
    if o.status == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_FAIL
