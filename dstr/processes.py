"""Process entry points started by `dstr run`: `dstr plant`, `dstr controller`, `dstr record`.

Each is a thin shell: configure (config, transport, service) -> run -> close,
then it writes its result (``--out``, an ``.npz``) and exits 0 (complete, or
stopped: the normal end of a run until stopped), 1 (peer lost, diverged,
aborted) or 130 (interrupted by SIGINT/SIGTERM).
A child started by the launcher gets SIGTERM if the launcher dies, so no
child outlives it.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from bus.codec import run_tag_for
from bus.transport import Channel, open_transport
from dstr.output import EXIT_FAIL, EXIT_INTERRUPTED, EXIT_OK
from dstr.config import config_to_dict, load_config, load_written_config, lockstep_wait
from dstr.endpoints import load_plan
from recording.results import save_result

__all__ = ["cmd_process", "exit_code_for", "subscriptions", "warm_kernels",
           "ignore_stop_signals", "loop_cpus", "OffLoopCpu"]


def exit_code_for(status: str) -> int:
    """Process exit status for a service status (``stopped``: the normal end of a run until
    stopped, so 0)."""
    if status in ("complete", "stopped"):
        return EXIT_OK
    if status == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_FAIL


_PR_SET_PDEATHSIG = 1
_PR_SET_TIMERSLACK = 29


def _prctl(option: int, arg: int) -> bool:
    """Linux prctl(option, arg), best effort; False where the system has no prctl."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(option, ctypes.c_ulong(arg), 0, 0, 0)
    except (OSError, AttributeError):
        return False
    return True


def _timer_slack(ns: int = 1) -> None:
    """Ask for precise timed waits (Linux PR_SET_TIMERSLACK; SCHED_OTHER's default is 50 µs,
    by which every sleep and every timed bus wait may overshoot)."""
    _prctl(_PR_SET_TIMERSLACK, ns)


#: SCHED_FIFO priority of the controller's loop thread with ``run.sched_fifo`` (below the
#: kernel's own threads at 99). The plant simulator stays SCHED_OTHER: it stands in for
#: physics, and at FIFO it starved its own bus thread here (measured: latency p50 2.1 ms
#: and a lost peer, against 0.9 ms at SCHED_OTHER).
FIFO_PRIORITY = {"controller": 50}


def loop_cpus(cfg, allowed: set[int]) -> set[int]:
    """The CPUs of the controller's loop thread in real-time mode: ``run.cpu_affinity``, or the
    highest CPU of ``allowed`` (the CPUs the run may use)."""
    return set(cfg.run.cpu_affinity) if cfg.run.cpu_affinity else {max(allowed)}


def _isolate_loop_cpu(cfg, role: str) -> set[int] | None:
    """With ``run.isolate_cpu``, every thread of every role except the controller's loop thread
    runs on the CPUs the loop does not use; returns the loop's CPUs (None: leave it where it is).

    Called before the transport starts its threads, so they inherit it; :func:`_realtime_hygiene`
    then moves the loop thread onto its CPUs. A spinning loop that shares its CPU is preempted
    for a scheduler slice (milliseconds) whenever another thread there wakes; this is what
    ``isolcpus`` does at boot, done per run.
    """
    import os

    if not hasattr(os, "sched_getaffinity"):
        if role == "controller" and (cfg.run.isolate_cpu or cfg.run.cpu_affinity):
            print("dstr controller: warning: no CPU affinity on this system; not isolating", file=sys.stderr)
        return None
    allowed = os.sched_getaffinity(0)
    loop = loop_cpus(cfg, allowed)
    if not loop <= allowed:
        if role == "controller":
            print(f"dstr controller: warning: run.cpu_affinity {sorted(loop)} names CPUs this run may not use "
                  f"(allowed: {sorted(allowed)}); the loop stays where the system puts it", file=sys.stderr)
        return None
    if not cfg.run.isolate_cpu:
        return loop if cfg.run.cpu_affinity else None
    others = allowed - loop
    if not others:
        if role == "controller":
            print(f"dstr controller: warning: run.isolate_cpu: no CPU is left for the other threads (allowed "
                  f"{sorted(allowed)}, loop on {sorted(loop)}); not isolating", file=sys.stderr)
        return loop if cfg.run.cpu_affinity else None
    os.sched_setaffinity(0, others)
    return loop


class OffLoopCpu:
    """The launcher's side of ``run.isolate_cpu``: while the children run, every thread of the
    launcher (which wakes every 20 ms to supervise them) keeps off the loop's CPU; the old
    affinities come back on exit (``dstr.launcher.run`` is also called inside other programs).
    Enter it after the children are started: they must inherit the full set to find the loop's
    CPU. Threads the launcher starts during the run inherit the reduced set and keep it."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self._saved: list = []

    def __enter__(self) -> "OffLoopCpu":
        import os

        cfg = self.cfg
        if cfg.run.mode != "realtime" or not cfg.run.isolate_cpu or not hasattr(os, "sched_setaffinity"):
            return self
        allowed = os.sched_getaffinity(0)
        others = allowed - loop_cpus(cfg, allowed)
        if not others:
            return self
        try:
            tids = [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            tids = [0]
        for tid in tids:
            try:
                before = os.sched_getaffinity(tid)
                os.sched_setaffinity(tid, others & before or others)
                self._saved.append((tid, before))
            except OSError:  # the thread ended meanwhile
                pass
        return self

    def __exit__(self, *exc_info) -> None:
        import os

        saved, self._saved = self._saved, []
        try:
            live = {int(t) for t in os.listdir("/proc/self/task")}
        except OSError:
            live = {tid for tid, _ in saved}
        for tid, before in saved:
            if tid not in live:  # ended during the run: its id may be another thread's by now
                continue
            try:
                os.sched_setaffinity(tid, before)
            except OSError:
                pass


def _realtime_hygiene(cfg, role: str, loop: set[int] | None) -> None:
    """CPU affinity (``loop``, from :func:`_isolate_loop_cpu`) and SCHED_FIFO from config for the
    controller's loop thread, where permitted; warn and go on where not."""
    import os

    if role == "controller" and loop:
        try:
            os.sched_setaffinity(0, loop)
        except (OSError, ValueError) as exc:
            print(f"dstr controller: warning: cannot set CPU affinity {sorted(loop)}: {exc}", file=sys.stderr)
    if cfg.run.sched_fifo and role in FIFO_PRIORITY:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY[role]))
        except (OSError, AttributeError) as exc:
            print(f"dstr {role}: warning: SCHED_FIFO not permitted here ({exc}); running SCHED_OTHER",
                  file=sys.stderr)
            return
        throttle = _rt_runtime_us()
        if role == "controller" and cfg.run.spin_s >= cfg.simulation.h and throttle is not None and throttle >= 0:
            print(f"dstr controller: warning: SCHED_FIFO with run.spin_s >= h busy-waits every period at "
                  f"real-time priority; the kernel's RT throttle (kernel.sched_rt_runtime_us = {throttle}) will "
                  "stall the loop for tens of ms each second. Use run.spin_s < h with SCHED_FIFO.",
                  file=sys.stderr)


def _rt_runtime_us() -> int | None:
    """kernel.sched_rt_runtime_us (-1: no RT throttling), or None where unknown."""
    try:
        return int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
    except (OSError, ValueError):
        return None


def _install_stop(service) -> None:
    def handler(signum, frame):
        service.request_stop()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def ignore_stop_signals() -> None:
    """Once the service has stopped, a late SIGTERM/SIGINT (the launcher stopping a child that
    already got the terminal's Ctrl-C) must not kill the exit in progress. Python restores the
    default action of signals with Python handlers when it finalises, so the exit would show as
    "killed by SIGTERM"; an ignored signal stays ignored. The launcher's SIGKILL after its grace
    period still bounds a hung exit."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)


def _window(cfg) -> dict:
    """The services' window arguments: every sample for a finite run (W = N + 1, as if there
    were no window), a ring of ``run.window_samples`` for a run until stopped."""
    from study.samples import until_stopped, window_samples

    return {"window": window_samples(cfg), "until_stopped": until_stopped(cfg)}


def make_plant_service(cfg, transport, run_id):
    from plant_sim.service import PlantService
    from study.system import build_system, run_samples  # here: the recorder never loads SciPy or numba

    sys_ = build_system(cfg)
    if cfg.run.mode == "realtime":
        from plant_sim.realtime import RealtimePlant

        return RealtimePlant(sys_.plant, cfg.simulation.h, cfg.simulation.tau, cfg.plant.x0, transport,
                             run_tag_for(run_id), run_samples(cfg), timeout_periods=cfg.run.timeout_periods,
                             startup_timeout_s=cfg.run.startup_timeout_s, loss_action=cfg.run.loss_action,
                             x_bound=cfg.limits.x_bound, effects=sys_.effects, **_window(cfg))
    if sys_.effects.any() or sys_.trace is not None:
        from plant_sim.augmented import EffectPlant

        s = cfg.simulation
        plant = EffectPlant(sys_.plant, sys_.effects, sys_.trace, s.h, s.tau, cfg.plant.x0, run_samples(cfg) + 1)
    else:
        plant = sys_.exact_plant()
    return PlantService(plant, transport, run_tag_for(run_id), run_samples(cfg),
                        peer_timeout_s=cfg.run.peer_timeout_s, startup_timeout_s=cfg.run.startup_timeout_s,
                        retransmit_s=cfg.run.retransmit_s, loss_action=cfg.run.loss_action,
                        x_bound=cfg.limits.x_bound, **_window(cfg))


def make_controller_service(cfg, transport, run_id):
    from controller.kernel import DirectSTR
    from controller.service import ControllerService
    from study.system import command_from_config, design_from_config, run_samples

    # The controller is built from the design alone: reference model, Q, Gamma, sgn(b).
    a = cfg.adaptation
    kernel = DirectSTR(design_from_config(cfg), cfg.simulation.h, a.theta0, a.xm0)
    if cfg.run.mode == "realtime":
        from controller.realtime import RealtimeController

        return RealtimeController(kernel, command_from_config(cfg.command), transport, run_tag_for(run_id),
                                  run_samples(cfg) + 1,
                                  late_fraction=cfg.run.late_fraction, timeout_periods=cfg.run.timeout_periods,
                                  startup_timeout_s=cfg.run.startup_timeout_s, theta_bound=cfg.limits.theta_bound,
                                  spin_s=cfg.run.spin_s, phase=cfg.run.phase_fraction,
                                  align_phase=cfg.run.align_phase, **_window(cfg))
    return ControllerService(kernel, command_from_config(cfg.command), transport, run_tag_for(run_id),
                             run_samples(cfg),
                             peer_timeout_s=cfg.run.peer_timeout_s, startup_timeout_s=cfg.run.startup_timeout_s,
                             x_bound=cfg.limits.x_bound, theta_bound=cfg.limits.theta_bound,
                             accept_gaps=measurements_may_be_lost(cfg), **_window(cfg))


def measurements_may_be_lost(cfg) -> bool:
    """Does the run's ``[network]`` lose measurements (a loss model, or a trace with a
    ``meas_lost`` column)? The controller is told that much, and nothing else of the loss."""
    ml = cfg.network.meas_loss
    if ml.p > 0.0 or ml.p_gb > 0.0:
        return True
    if cfg.network.trace:
        from plant_sim.trace_file import read_trace

        return read_trace(cfg.network.trace).meas_lost is not None
    return False


SUBSCRIPTIONS = {
    "plant": frozenset({Channel.ACT}),
    "controller": frozenset({Channel.MEAS, Channel.END}),
    "record": frozenset({Channel.MEAS, Channel.ACT, Channel.TELE, Channel.END}),
}


def subscriptions(role: str, mode: str = "lockstep") -> frozenset:
    """Channels a role receives. In lockstep the plant also hears the controller's END
    (lost the plant, interrupted, gains diverged), so it stops at once instead of timing out."""
    if role == "plant" and mode == "lockstep":
        return frozenset({Channel.ACT, Channel.END})
    return SUBSCRIPTIONS[role]


class _NoBus:
    """A transport that is never used: the services' constructors only keep it."""


def warm_kernels(modes: tuple[str, ...] = ("lockstep", "realtime")) -> None:
    """Import and compile (or load from numba's cache) every kernel of every service of each run
    mode in ``modes``, on the shipped default config: the zygote (``dstr.zygote``) does this,
    and its children find the kernels loaded. Each service's own ``warm_up`` still runs before
    it is announced ready; with the kernels loaded it costs microseconds."""
    import recording.recorder  # noqa: F401  (the recorder's imports: no SciPy, no numba)
    from dstr.config import load_config, with_overrides

    base = load_config("default")
    for mode in modes:
        cfg = with_overrides(base, mode=mode)
        for make in (make_plant_service, make_controller_service):
            make(cfg, _NoBus(), "20000101T000000Z-00000000").warm_up()


def _warm_then_wait(cfg, role: str, run_id: str, ready: Path) -> None:
    """Load this role's kernels with no bus (the imports and numba's cache: most of a fresh
    interpreter's start-up), then wait for ``ready``, the previous process's ready file.

    `dstr run` starts a real-time run's fresh interpreters together, so their start-ups overlap
    instead of adding up, while each still joins the bus only after the one before it listens.
    This runs before the CPU isolation (:func:`_isolate_loop_cpu`), so that the start-ups may use
    every CPU. A wait longer than ``run.startup_timeout_s`` exits 1 naming the file; the launcher,
    which gives up on the previous process first, stops this one sooner.
    """
    import time

    make = make_plant_service if role == "plant" else make_controller_service
    make(cfg, _NoBus(), run_id).warm_up()
    end = time.monotonic() + cfg.run.startup_timeout_s
    while not ready.exists():
        if time.monotonic() > end:
            raise SystemExit(f"dstr {role}: {ready} did not appear within run.startup_timeout_s = "
                             f"{cfg.run.startup_timeout_s:g} s")
        time.sleep(0.005)


def _die_with_parent() -> None:
    """SIGTERM this child when the launcher dies (even by SIGKILL): it stops cleanly, the
    recorder finalises its log. Linux prctl(PR_SET_PDEATHSIG); best effort elsewhere."""
    import os

    parent = os.getppid()
    if not _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM)):
        return
    if os.getppid() != parent:  # the launcher died before the prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def _send_backend(cfg, settings) -> dict:
    """Backend options for a loop process's sends: in real time over Zenoh, "drop" congestion
    control, so that a peer that stops reading (a frozen recorder) costs the loop no period and
    the other peers no frame; lockstep keeps zenoh's "block" (no frame is ever lost). CAN and
    inproc sends never wait on a reader. ``DSTR_BENCH_CONGESTION`` (``bench/frozen_recorder.py``)
    forces one or the other, to compare them."""
    from bus.settings import ZenohSettings

    if not isinstance(settings, ZenohSettings):
        return {}
    forced = os.environ.get("DSTR_BENCH_CONGESTION")
    if forced:
        return {"congestion": forced}
    return {"congestion": "drop"} if cfg.run.mode == "realtime" else {}


def cmd_process(args: argparse.Namespace) -> int:
    role = args.command
    # the recorder loads neither SciPy nor numba: it takes the validated config as written
    cfg = (load_written_config(args.config) if role == "record" and str(args.config).endswith(".json")
           else load_config(args.config))
    plan = load_plan(args.endpoints) if args.endpoints else None
    if plan is None:
        raise SystemExit(f"dstr {role}: --endpoints is required (the launcher provides it)")
    _die_with_parent()
    after = getattr(args, "after", None)
    if after:
        _warm_then_wait(cfg, role, args.run_id, Path(after))
    loop = _isolate_loop_cpu(cfg, role) if cfg.run.mode == "realtime" else None
    if role == "record":
        from recording.recorder import run_recorder

        return run_recorder(cfg, config_to_dict(cfg), plan["record"], args.run_id, args.log, args.out,
                            on_loop_end=ignore_stop_signals, effects=getattr(args, "effects", None))
    # only the lockstep plant spins: one busy-polling side removes the round trip's wake-up,
    # two would starve the transports' threads on a 2-CPU host. A blocking lockstep process
    # parks (its timeouts are coarse: the peer timeout, the retransmission); a real-time one
    # blocks, because it waits for instants inside a period.
    if cfg.run.mode != "lockstep":
        wait = "block"
    elif role == "plant" and lockstep_wait(cfg) == "spin":
        wait = "spin"
    else:
        wait = "park"
    with open_transport(plan[role], args.run_id, subscriptions(role, cfg.run.mode), wait,
                        profile=cfg.wire.profile, h=cfg.simulation.h, **_send_backend(cfg, plan[role])) as tr:
        make = make_plant_service if role == "plant" else make_controller_service
        service = make(cfg, tr, args.run_id)
        _install_stop(service)
        if cfg.run.mode == "realtime":
            _timer_slack()
            _realtime_hygiene(cfg, role, loop)
        service.warm_up()  # every kernel compiled before the run is announced ready
        if args.out:
            Path(str(args.out) + ".ready").write_text("ready")
        result = service.run()
        ignore_stop_signals()
    if args.out:
        save_result(args.out, result)
    if result.message:
        print(f"dstr {role}: {result.message}", file=sys.stderr)
    return exit_code_for(result.status)
