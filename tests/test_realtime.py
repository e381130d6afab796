"""Real-time mode: the deadline-driven controller loop over Zenoh and CAN, timing in summary and log."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from controller.clock import NOISE_HITS, PROBE_S
from controller.kernel import kernel_step
from controller.laws import LAWS
from controller.realtime import CYCLE_OK, LOG_COLUMNS, address_of, cycle_workspace, rt_cycle_at, rt_stamp_header
from dstr.config import ConfigError, with_overrides
from dstr.launcher import run
from dstr.processes import loop_cpus
from recording.logread import read_log
from study.realtime_summary import realtime_summary
from study.system import build_system
from tests.conftest import REALTIME_FIELDS, ROOT, FeederBus


@pytest.mark.parametrize("law", LAWS)
def test_rt_cycle_is_the_kernel_bit_for_bit(seed_cfg, law):
    """The real-time cycle (the loop's entry, on buffers by address) decodes, steps the same law,
    encodes: u and gains equal kernel_step's, under every adaptive law."""
    sys_ = build_system(seed_cfg, law=law)
    k1 = sys_.controller()
    k2 = sys_.controller()
    ck, cp = sys_.command.compile()
    ws = cycle_workspace(k1.coef, k1.h, 77, 1e6, ck, cp)
    m, a, t = np.zeros(48, dtype=np.uint8), np.zeros(48, dtype=np.uint8), np.zeros(64, dtype=np.uint8)
    LOG = np.full((500, len(LOG_COLUMNS)), np.nan)
    addrs = (address_of(ws), ws.size, address_of(k1.state), address_of(m), address_of(a), address_of(t),
             address_of(LOG), LOG.shape[0])
    rng = np.random.default_rng(1)
    from controller.command import command_value

    for k in range(500):
        x1, x2 = rng.normal(size=2)
        rt_stamp_header(m, m.view(np.uint16), m.view(np.uint32), m.view(np.int64), 1, 77, np.uint32(k), 0)
        m.view(np.float64)[2:5] = (k * k1.h, x1, x2)
        code = rt_cycle_at(*addrs, 48, float(k), 1.0, 0.0, -1.0, 0.0, 0.0)
        assert code == CYCLE_OK
        u = kernel_step(k2.coef, k2.state, x1, x2, command_value(ck, cp, k * k1.h))
        assert a.view(np.float64)[3] == u, k
        assert np.array_equal(k1.state, k2.state), k
        assert a[0] == 2 and t[0] == 3  # actuation and telemetry tags


def test_realtime_over_inproc_is_refused(seed_cfg):
    with pytest.raises(ConfigError, match="needs a bus transport"):
        with_overrides(seed_cfg, transport="inproc", mode="realtime")


@pytest.fixture(scope="module", params=("zenoh", "can"))
def rt_run(request, seed_cfg, tmp_path_factory):
    """A real-time run, and every thread's CPU list read from /proc while its loop ran
    (:func:`_watch_threads`)."""
    # the default phase alignment and CPU isolation; a loss window of 3 s (3,000 periods), not
    # the default 200 ms: a parallel suite on 2 CPUs can stall a process that long, and that
    # would be a lost peer (tests/test_realtime.py -k plant_loss checks the default's detection).
    # The threads are read about 0.6 s after the loop thread moved onto its CPU: 4 s of loop
    # leave a stalled host more than 3 s for that.
    cfg = with_overrides(seed_cfg, transport=request.param, mode="realtime", duration=4.0)
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, timeout_periods=3000))
    log = tmp_path_factory.mktemp("rt") / f"{request.param}.mcap"
    threads = {"pids": {}, "seen": {}}
    loop = loop_cpus(cfg, os.sched_getaffinity(0)) if cfg.run.isolate_cpu and len(os.sched_getaffinity(0)) > 1 else None

    def hook(role, proc):
        threads["pids"][role] = proc.pid
        if role == "plant" and loop is not None:
            threading.Thread(target=_watch_threads, args=(threads["pids"], loop, threads["seen"], request.param, log),
                             daemon=True).start()

    o = run(cfg, record=True, log=str(log), on_spawn=hook)
    return request.param, cfg, o, dict(threads, loop=loop)


def test_realtime_run_completes_with_timing(rt_run):
    tr, cfg, o, _ = rt_run
    assert o.status == "complete", (o.status, o.messages)
    s = realtime_summary(cfg, o.plant, o.controller, compare=False)
    for f in REALTIME_FIELDS:
        assert f in s and s[f] is not None, f
    n = int(round(cfg.simulation.duration / cfg.simulation.h)) + 1
    info = {k: v for k, v in s.items() if not isinstance(v, (list, dict))}
    assert s["cycles"] + s["skipped_cycles"] <= n, info
    assert 0 <= s["overruns_waiting"] <= s["overruns"], info
    # deadlines phase_s after the plant's sample grid, chosen in [phase_fraction, 0.9] h by the probe
    h = cfg.simulation.h
    assert cfg.run.phase_fraction * h - 1e-9 <= s["phase_s"] <= 0.9 * h + 1e-9, info
    probe = s["stall_probe"]
    assert probe is not None and probe["phase_s"] == s["phase_s"], info
    # the chosen phase is hit no more than the nominal one, up to the ties quiet_phase allows
    # (NOISE_HITS hits in the probe count as equal)
    assert probe["hits_per_s"] <= probe["nominal_hits_per_s"] + NOISE_HITS / PROBE_S + 1e-9, probe
    # Bounds from the config, not from this machine's timing (figures: bench/realtime.py).
    # A measurement older than the loss window, or an actuation that took longer, would have
    # stopped the run as peer_lost; a busy CPU may skip cycles, and says so in skipped_cycles.
    window = cfg.run.timeout_periods * h
    assert 0.0 < s["meas_age_p50_s"] < window, info
    assert 0.0 < s["latency_p50_s"] < window, info
    # the loop starts after its probe and runs until the plant's END: how many of the n periods
    # that covers depends on how fast this machine starts processes, so only that it ran
    assert s["cycles"] > 0, info
    assert s["gc_collections_in_loop"] == 0, info
    assert s["step_time_p50_s"] < h, info  # the step fits its period
    assert s["actuations_applied"] > 0.5 * s["cycles"], info
    # bounded (limits.x_bound, limits.theta_bound); how well it tracks depends on the deadlines
    # this machine kept (bench/realtime.py compares it with the exact sampled loop)
    assert not s["diverged"] and np.isfinite(s["tail_rms_e1"]), info


@pytest.mark.parametrize("role, prio", [("controller", 50), ("plant", None)])
def test_sched_fifo_and_affinity_where_permitted(role, prio):
    """run.sched_fifo puts the controller's loop thread at SCHED_FIFO (or warns); affinity pins
    it; the plant simulator keeps SCHED_OTHER and never gets the loop's CPU."""
    code = ("import dataclasses, os; from dstr.config import load_config;"
            "from dstr.processes import _isolate_loop_cpu, _realtime_hygiene;"
            "c = load_config('configs/default.toml');"
            "c = dataclasses.replace(c, run=dataclasses.replace(c.run, sched_fifo=True, cpu_affinity=(0,)));"
            f"_realtime_hygiene(c, {role!r}, _isolate_loop_cpu(c, {role!r}));"
            "print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, sorted(os.sched_getaffinity(0)))")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    policy, got_prio, cpus = p.stdout.split(" ", 2)
    if "SCHED_FIFO not permitted" in p.stderr or prio is None:
        assert int(policy) == os.SCHED_OTHER, p.stdout
    else:
        assert (int(policy), int(got_prio)) == (os.SCHED_FIFO, prio), (p.stdout, p.stderr)
        throttle = int(open("/proc/sys/kernel/sched_rt_runtime_us").read())
        # the default spin_s (1 ms) >= h busy-waits: at SCHED_FIFO the RT throttle would stall it
        assert (role == "controller" and throttle >= 0) == ("RT throttle" in p.stderr), p.stderr
    if role == "controller":
        assert cpus.strip() == "[0]", cpus
    else:
        assert cpus.strip() != "[0]" or os.cpu_count() == 1, "the plant must not take the controller's pinning"


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="CPU isolation needs two CPUs")
@pytest.mark.parametrize("role", ["controller", "plant", "record"])
def test_isolate_cpu_gives_the_loop_thread_a_cpu_of_its_own(role):
    """run.isolate_cpu (default): every thread but the controller's loop thread runs on the
    other CPUs, threads started after it (the bus's) included; the loop thread on the last CPU."""
    code = ("import os, threading; from dstr.config import load_config;"
            "from dstr.processes import _isolate_loop_cpu, _realtime_hygiene;"
            "c = load_config('configs/default.toml'); allowed = os.sched_getaffinity(0);"
            f"loop = _isolate_loop_cpu(c, {role!r});"
            "box = {}; t = threading.Thread(target=lambda: box.update(cpus=os.sched_getaffinity(0))); t.start();"
            f"t.join(); _realtime_hygiene(c, {role!r}, loop);"
            "print(sorted(allowed), sorted(loop), sorted(box['cpus']), sorted(os.sched_getaffinity(0)))")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    allowed, loop, thread, main = (json.loads(x) for x in p.stdout.strip().replace("] [", "]|[").split("|"))
    assert loop == [max(allowed)], p.stdout
    others = sorted(set(allowed) - set(loop))
    assert thread == others, f"a thread started after the isolation must stay off the loop's CPU: {p.stdout}"
    assert main == (loop if role == "controller" else others), p.stdout


def test_realtime_timing_is_in_the_log(rt_run):
    tr, cfg, o, _ = rt_run
    L = read_log(o.log)
    assert L.complete
    assert len(L.messages["timing"]) == o.controller["cycles"]
    assert len(L.messages["applied"]) == len(o.plant["events"])
    assert "dstr.realtime" in L.metadata
    t = L.messages["timing"][10]
    assert set(t) == {"seq", "meas_seq", "wake_late_ns", "meas_age_ns", "step_ns", "cycle_ns"}
    assert all(type(v) is int for v in t.values()) and 0 < t["step_ns"] <= t["cycle_ns"], t


def test_realtime_plant_loss_detected_within_periods(seed_cfg, tmp_path):
    """SIGKILL the plant: the controller notices within timeout_periods periods and outputs u = 0."""
    import signal

    cfg = with_overrides(seed_cfg, transport="can", mode="realtime", duration=20.0)
    # 500 periods (0.5 s), not the default 200: a parallel suite can stall the plant for 0.2 s
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, timeout_periods=500))
    log = tmp_path / "loss.mcap"
    box = {}

    def hook(role, proc):
        if role == "plant":
            def kill():
                # once the controller's loop runs (its actuations are in the log), however long
                # this machine took to start the processes
                end = time.monotonic() + 60
                while time.monotonic() < end and (not log.exists() or log.stat().st_size < 60_000):
                    time.sleep(0.01)
                box["t"] = time.time()
                proc.send_signal(signal.SIGKILL)
            threading.Thread(target=kill, daemon=True).start()

    o = run(cfg, record=True, log=str(log), on_spawn=hook)
    assert o.exits["plant"] == -signal.SIGKILL
    assert o.exits["controller"] == 1
    assert "lost the plant simulator" in o.messages["controller"]
    L = o.controller["log"]
    last_wall = np.nanmax(L[:, LOG_COLUMNS.index("wall_s")])
    # the loop ran no longer than the loss window after the kill (+ slack for a busy CPU)
    assert last_wall - box["t"] < cfg.run.timeout_periods * cfg.simulation.h + 2.0, last_wall - box["t"]


def test_a_frozen_recorder_costs_the_loop_no_period_and_the_log_names_what_it_missed(seed_cfg, tmp_path):
    """SIGSTOP the recorder of a real-time Zenoh run for 1.5 s, with its link queues cut to one
    batch (64 KiB, about 0.3 s of the loop's frames; the default holds 5 s), so that they fill.
    The loop's sends drop the frames for it ("drop" congestion control) instead of waiting up to
    BLOCK_CLOSE_US for room, which cost about a thousand periods. Reference: the loop's cycles in
    the same run's 1.5 s before the freeze. The log misses frames of the freeze only, and its
    record says which."""
    import signal

    from bus.zenoh_transport import BLOCK_CLOSE_US

    # 8 s: the freeze starts 1.6 s after the log first holds frames, and on a loaded machine the
    # recorder's writer (SCHED_IDLE while it keeps up, and it may lag a second before it leaves
    # that class) writes them late; the run must still have a second left after the freeze
    cfg = with_overrides(seed_cfg, transport="zenoh", mode="realtime", duration=8.0)
    z = dataclasses.replace(cfg.transport.zenoh, extra_json5=(("transport/link/tx/queue/size/data", "1"),))
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, timeout_periods=3000),
                              transport=dataclasses.replace(cfg.transport, zenoh=z))
    h, freeze = cfg.simulation.h, 1.5
    log = tmp_path / "frozen.mcap"
    box: dict = {}

    def hook(role, proc):
        box[role] = proc
        if role == "plant":
            def freeze_recorder():
                end = time.monotonic() + 60  # once the loop runs (frames in the log), then 1.6 s more
                while time.monotonic() < end and (not log.exists() or log.stat().st_size < 20_000):
                    time.sleep(0.01)
                time.sleep(1.6)
                rec = box["record"]
                box["stop"] = time.time()
                rec.send_signal(signal.SIGSTOP)
                time.sleep(freeze)
                box["cont"] = time.time()
                rec.send_signal(signal.SIGCONT)
            threading.Thread(target=freeze_recorder, daemon=True).start()

    o = run(cfg, record=True, log=str(log), on_spawn=hook)
    assert o.status == "complete", (o.status, o.messages)
    assert "cont" in box, "the freeze never happened"
    wall = o.controller["log"][:, LOG_COLUMNS.index("wall_s")]
    wall = wall[np.isfinite(wall)]
    span = box["cont"] - box["stop"]
    during = int(np.count_nonzero((wall >= box["stop"]) & (wall < box["cont"])))
    before = int(np.count_nonzero((wall >= box["stop"] - span) & (wall < box["stop"])))
    # a send that waited for room would have held the loop for up to BLOCK_CLOSE_US: half of that
    # in periods is the margin against the same run's own cycles before the freeze
    assert during >= before - 0.5 * BLOCK_CLOSE_US * 1e-6 / h, (during, before, span)
    rec = o.recorder
    assert rec["log_complete"] is False and rec["log_missing_count"]["meas"] > 0, rec
    # what the log misses is the freeze (and what the link queues held before it filled), no more
    for ch in ("meas", "act", "tele"):
        assert rec["log_missing_count"][ch] <= span / h + 100, (ch, rec["log_missing_count"], span)
    # the link survived: the log resumes after the freeze's gap, a second or more before the end
    # (of the nearly 4 s the run has left after a freeze on time); a one-batch queue may drop a few more
    # frames under load
    gaps = rec["log_missing"]["meas"]
    last = rec["log_received"]["meas"] + rec["log_missing_count"]["meas"] - 1
    freeze_gap = max(gaps, key=lambda g: g[1] - g[0])
    assert freeze_gap[1] <= last - 1.0 / h, (gaps, last)
    assert sum(g[1] - g[0] + 1 for g in gaps if g is not freeze_gap) <= 0.1 / h, gaps


#: Most mallocs the loop makes per gap it records (the skip path's float objects and the gaps
#: array's growth; measured: 926 mallocs for 146 gaps, 6.3 each, `bench/alloc.py --counter native`)
GAP_MALLOCS = 8


@pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None, reason="no C compiler for bench/malloc_count.c")
def test_the_loop_thread_allocates_nothing_per_step():
    """bench/alloc.py with the native counter: the controller loop's thread makes no heap
    allocation per step, under every adaptive law (DHAT in the bench is the proof; this counts
    the same at native speed)."""
    from controller.laws import LAWS

    # counted from the loop's entry (start-up excluded); the loop's only heap use is the record of
    # a gap (cycles skipped while the CPU was taken from it): a few mallocs each. A stalled VM can
    # make hundreds of gaps in a run; such a run says nothing about the step, so a law whose runs
    # had that many is measured again (the gaps are counted, not guessed), up to three times.
    # h = 4 ms, not the seed's 1 ms: the step's code path does not depend on h, and a gap needs a
    # stall of a whole period, so a loaded machine makes almost none (measured with one core
    # spinning: 0-1 gaps in 240 steps per law, against 7-15 at 1 ms). 160 counted steps read one
    # allocation per step as >= 1 all the same.
    todo, results = list(LAWS), {}
    for attempt in range(3):
        p = subprocess.run([sys.executable, "bench/alloc.py", "--counter", "native", "--json", "--h", "0.004",
                            "--n1", "40", "--n2", "200", "--laws", ",".join(todo)],
                           cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        for law, out in json.loads(p.stdout)["laws"].items():
            results[law] = out
        todo = [law for law in todo if GAP_MALLOCS * sum(results[law]["gaps"]) >= 0.25 * _steps(results[law])]
        if not todo:
            break
    assert set(results) == set(LAWS)
    for law, out in results.items():
        assert out["status"] == ["complete", "complete"], (law, out)
        steps = _steps(out)
        assert steps >= 120, (law, out)
        # One allocation per step reads as >= 1; the gap records add at most GAP_MALLOCS each.
        allowed = 0.5 + GAP_MALLOCS * sum(out["gaps"]) / steps
        assert out["allocs_per_step"] is not None and abs(out["allocs_per_step"]) < allowed, (law, out, allowed)


def _steps(out: dict) -> int:
    return out["steps_n2"] - out["steps_n1"]


@pytest.mark.parametrize("align", [False, True])
def test_deadline_phase_nominal_or_probed(seed_sys, align):
    """Without alignment the deadlines sit at phase_fraction h after the grid; with it, at the
    probe's quiet phase inside [phase_fraction, 0.9] h."""
    from controller.realtime import RealtimeController

    ctrl = RealtimeController(seed_sys.controller(), seed_sys.command, transport=None, run_tag=1, n_cycles=10,
                              phase=0.3, align_phase=align)
    phase_s, probe = ctrl._choose_phase()
    h = seed_sys.h
    if not align:
        assert phase_s == pytest.approx(0.3 * h) and probe is None
    else:
        assert 0.3 * h - 1e-9 <= phase_s <= 0.9 * h + 1e-9 and probe.phase_s == phase_s, probe
        # the pick is among the least-hit phases (within NOISE_HITS stalls of the probe) and clear
        # of the phases hit more, so it may be hit NOISE_HITS times more than a nominal phase that
        # sits next to a stalled one
        assert probe.hits_per_s <= probe.nominal_hits_per_s + NOISE_HITS / PROBE_S + 1e-9, probe


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="CPU isolation needs two CPUs")
def test_launcher_keeps_off_the_loop_cpu_while_supervising(seed_cfg):
    """The launcher wakes every 20 ms; with run.isolate_cpu it stays off the loop's CPU while the
    children run, and gets its own affinity back afterwards (run() is called inside pytest too)."""

    from dstr.processes import OffLoopCpu, loop_cpus

    cfg = with_overrides(seed_cfg, transport="can", mode="realtime")
    before = os.sched_getaffinity(0)
    loop = loop_cpus(cfg, before)
    box = {}
    ev, done = threading.Event(), threading.Event()

    def worker():
        ev.wait(10)
        box["during"] = os.sched_getaffinity(0)
        done.set()

    th = threading.Thread(target=worker)
    th.start()
    with OffLoopCpu(cfg):
        during = os.sched_getaffinity(0)
        ev.set()
        done.wait(10)
    th.join(10)
    assert during == before - loop, (before, during, loop)
    assert box["during"] == before - loop, "a thread of the launcher stayed on the loop's CPU"
    assert os.sched_getaffinity(0) == before
    with OffLoopCpu(with_overrides(seed_cfg, transport="can")):  # lockstep: nothing moves
        assert os.sched_getaffinity(0) == before


class _SlowPollBus(FeederBus):
    """A fresh measurement at every poll, every 50th poll busy for 2.5 ms (a cycle that runs
    long), and a stop request at poll ``stop_after``."""

    def __init__(self, tag: int, stop_after: int = 500) -> None:
        super().__init__(tag, stop_after)
        self.sent = 0

    def before_pack(self) -> None:
        if self.polls % 50 == 0:
            end = time.monotonic() + 2.5e-3
            while time.monotonic() < end:
                pass

    def send(self, channel, buf) -> None:
        self.sent += 1


def test_overruns_of_a_long_cycle_are_the_loops_own_and_its_time_is_logged(seed_sys):
    """A cycle that runs 2.5 ms makes the next one late: counted as an overrun that is not the
    platform's (the loop reached its wait after the deadline), with the missed periods skipped;
    the long cycle's own row carries its cycle time, though the rows after it were skipped."""
    from controller.realtime import RealtimeController

    bus = _SlowPollBus(tag=9, stop_after=525)  # ten slow polls, each with whole cycles after it
    ctrl = RealtimeController(seed_sys.controller(), seed_sys.command, bus, run_tag=9, n_cycles=10 ** 6,
                              timeout_periods=10 ** 6, spin_s=1e-3, align_phase=False)
    bus.ctrl = ctrl
    res = ctrl.run()
    assert res.status in ("interrupted", "stopped"), res.message
    slow = bus.polls // 50
    assert slow == 10, bus.polls
    own = res.overruns - res.overruns_waiting
    assert own >= slow, (res.overruns, res.overruns_waiting, slow)
    assert res.skipped >= slow, (res.skipped, slow)  # 1.5 ms late: one period skipped, the next 0.5 ms late
    L = res.log[np.isfinite(res.log[:, 0])]
    cyc, step = L[:, LOG_COLUMNS.index("cycle_s")], L[:, LOG_COLUMNS.index("step_s")]
    assert np.all(np.isfinite(cyc)) and np.all(np.isfinite(step)), "a stepped cycle lost its timing"
    assert np.all(cyc >= step), "a whole cycle shorter than its step"
    assert (cyc >= 2.4e-3).sum() >= slow, f"the long cycles' times: {np.sort(cyc)[-slow:]}"
    assert bus.sent == 2 * res.cycles  # actuation and telemetry each cycle


def _cpus_allowed(pid: int, tid: int) -> set[int]:
    text = open(f"/proc/{pid}/task/{tid}/status").read()
    spec = next(ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("Cpus_allowed_list"))
    out: set[int] = set()
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        out.update(range(int(lo), int(hi or lo) + 1))
    return out


def _watch_threads(pids: dict, loop: set, seen: dict, transport: str, log) -> None:
    """Once the loop runs (its frames reach the log: every process has opened its transport and
    set its CPUs before that) and the controller's main thread is on the loop's CPU, read every
    thread of every process into ``seen`` ({role: {tid: CPUs}}). Zenoh's Rust runtime has
    threads of its own: over Zenoh, wait for them too. A cold start (numba compiling) takes
    seconds."""
    end = time.monotonic() + 30.0
    need = 3 if transport == "zenoh" else 1
    first = None  # the log's size once it exists (its header and metadata)
    while time.monotonic() < end:
        try:
            size = log.stat().st_size
            first = size if first is None else first
            if (size >= first + 4096 and _cpus_allowed(pids["controller"], pids["controller"]) == loop
                    and set(pids) >= {"record", "plant"}
                    and all(len(os.listdir(f"/proc/{pid}/task")) >= need for pid in pids.values())):
                break
        except (OSError, StopIteration, KeyError):
            pass
        time.sleep(0.1)
    time.sleep(0.5)
    for role, pid in pids.items():
        try:
            seen[role] = {int(t): _cpus_allowed(pid, int(t)) for t in os.listdir(f"/proc/{pid}/task")}
        except (OSError, StopIteration) as exc:
            seen[role] = repr(exc)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="CPU isolation needs two CPUs")
def test_live_run_every_thread_but_the_loop_is_off_the_loop_cpu(rt_run):
    """During the real-time run, from /proc: the controller's main (loop) thread alone is on the
    loop's CPU; every other thread of the controller, the plant and the recorder (over Zenoh, the
    Rust runtime's too) is on the other CPUs."""
    tr, cfg, o, threads = rt_run
    pids, seen, loop = threads["pids"], threads["seen"], threads["loop"]
    allowed = os.sched_getaffinity(0)
    assert o.status == "complete", (o.status, o.messages)
    assert set(seen) == {"record", "controller", "plant"} and all(isinstance(v, dict) for v in seen.values()), seen
    ctrl = seen["controller"]
    if tr == "zenoh":
        assert len(ctrl) > 2, f"expected the bus's threads too: {ctrl}"
    assert ctrl[pids["controller"]] == loop, f"the loop thread is not on its CPU: {ctrl}"
    for role, tasks in seen.items():
        for tid, cpus in tasks.items():
            if role == "controller" and tid == pids["controller"]:
                continue
            assert cpus == allowed - loop, f"{role} thread {tid} may run on {sorted(cpus)}: {tasks}"


def test_realtime_applies_the_sensor_actuator_and_plant_effects_and_its_timing_replays_in_lockstep(
        seed_cfg, tmp_path):
    """Real time: noise and quantum on what is published, quantum and saturation on what is
    applied, the actuator dynamics in the plant; `dstr report --latency-trace` then gives the
    lockstep loop the timing the real bus had."""
    import json

    from dstr.config import config_from_dict, config_to_dict, validate
    from recording.logread import read_log
    from tests.conftest import dstr_main

    d = config_to_dict(with_overrides(seed_cfg, transport="zenoh", mode="realtime", duration=2.0))
    d["run"]["timeout_periods"] = 3000  # a busy suite must not make this a lost peer
    d["sensor"].update(noise_sigma=[0.002, 0.002], quantum=[0.001, 0.001])
    d["actuator"].update(quantum=0.01, u_min=-0.1, u_max=0.1)
    d["plant"]["actuator_dynamics"].update(wa=30.0, za=0.7)
    d["disturbance"].update(d0=0.05)
    # the controller asks for more than the actuator's limit however few cycles a loaded host
    # runs: from gains at 0 the request grows only with the adaptation, and a short loop can end
    # below 0.1; with a feedforward gain of 5 it is 5 r(t), and r(t) >= 0.17 for t in [0.1, 2] s
    d["adaptation"]["theta0"] = [0.0, 0.0, 5.0]
    cfg = config_from_dict(d)
    validate(cfg)
    log = tmp_path / "rt-fx.mcap"
    o = run(cfg, record=True, log=str(log))
    assert o.status == "complete", (o.status, o.messages)
    L = read_log(log)
    y = np.array([[m["x1"], m["x2"]] for m in L.messages["meas"]])
    assert y.shape[0] > 100 and np.abs(y / 0.001 - np.rint(y / 0.001)).max() < 1e-6  # on the sensor's grid
    ev = np.asarray(o.plant["events"])
    # each applied input is the actuation it answers (matched by its measurement time), quantised
    # to 0.01, then saturated to [-0.1, 0.1]; the controller asked for more than that
    # (a measurement the controller reused is answered more than once: any of those answers)
    raw: dict = {}
    for a in L.messages["act"]:
        raw.setdefault(a["t"], []).append(a["u"])
    for u_applied, tm in ev[:, 1:3]:
        assert u_applied in [float(np.clip(0.01 * np.rint(u / 0.01), -0.1, 0.1)) for u in raw[tm]], (u_applied, tm)
    assert max(abs(u) for us in raw.values() for u in us) > 0.1
    x = np.asarray(o.plant["x"])[: y.shape[0]]
    assert not np.array_equal(x, y)  # the plant's own state is not what it published
    trace = tmp_path / "latency.csv"
    r = dstr_main("report", log, "--latency-trace", trace, "--json")
    # exit 1 if the loop's first cycles ran after the plant's first samples (a slow start): the
    # report then has no gap-free prefix from sample 0; the trace is written either way
    assert r.returncode in (0, 1) and trace.exists(), r.stderr
    info = json.loads(r.stdout)["latency_trace"]
    assert info["samples"] == 2001
    lock = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, mode="lockstep"),
                               network=dataclasses.replace(cfg.network, trace=str(trace)),
                               transport=dataclasses.replace(cfg.transport, kind="inproc"))
    validate(lock)
    o2 = run(lock, record=False)
    assert o2.status == "complete", o2.messages
    assert o2.plant["effects"]["act_lost"] == info["act_lost"]


def test_the_report_of_a_realtime_log_pairs_each_cycle_with_the_measurement_it_used(rt_run):
    """In real time the controller's seq is its cycle, not the plant's sample. `dstr report`
    pairs each cycle with the measurement its actuation answers, so the log's tracking figures
    are the run's own, bit for bit; `dstr replay` reproduces every cycle; and the hops to and
    at the plant add up to the latency the plant measured."""
    from recording.logread import read_arrays
    from recording.replay import replay_log
    from recording.report import hop_series, match_applied, report_log

    tr, cfg, o, _ = rt_run
    L, a, applied = read_arrays(o.log)
    s = realtime_summary(cfg, o.plant, o.controller, compare=False)
    summary, _, _ = report_log(L, a, cfg, o.log, applied)
    info = {"log_complete": o.log_complete, "n": a.n, "cycles": o.controller["cycles"], "missing": summary["missing"],
            "counts": L.counts, "status": o.status}
    for f in ("theta_final", "tail_rms_e1", "max_dV", "sum_pos_dV", "diverged", "steps"):
        assert summary[f] == s[f], (f, summary[f], s[f], info)
    # one row per cycle that stepped, using the measurement the controller's record names
    log = np.asarray(o.controller["log"])
    ran = log[np.isfinite(log[:, 0])]
    assert a.n == ran.shape[0] == o.controller["cycles"]
    assert np.array_equal(a.meas_seq, ran[:, LOG_COLUMNS.index("meas_seq")].astype(np.int64))
    assert np.array_equal(a.x, ran[:, [LOG_COLUMNS.index("x1"), LOG_COLUMNS.index("x2")]])
    # a cycle that did not step (skipped, or no measurement yet) is not a frame the log lost
    idle = np.flatnonzero(~np.isfinite(log[: int(a.cycle[-1]) + 1, 0]))
    assert a.not_stepped == idle.tolist() and summary["cycles_not_stepped"] == idle.size
    assert summary["missing"] == {"meas": 0, "act": 0, "tele": 0}
    assert replay_log(L, a, cfg)["ok"]
    # every applied actuation is matched to the cycle that sent it, in order, once
    i = match_applied(a, applied)
    got = i[i >= 0]
    assert got.size == len(o.plant["events"]) and np.array_equal(got, np.arange(got.size))
    np.testing.assert_array_equal(applied["t_meas"][got], a.t_meas[i >= 0])
    # due -> sent -> used by the cycle -> applied: the hops of a row sum to its measured latency,
    # to the nanosecond the log's timestamps are rounded to
    hops = {key: ns for _, key, _, ns in hop_series(a, applied, cfg.simulation.h)}
    total = hops["plant_send_late"] + hops["plant_to_controller_cycle"] + hops["controller_to_plant_apply"]
    lat_ns = applied["latency_s"][got] * 1e9
    assert np.all(np.abs(total[i >= 0] - lat_ns) <= 2.0), float(np.max(np.abs(total[i >= 0] - lat_ns)))
    assert np.all(hops["plant_to_controller_cycle"][a.has_meas] >= 0)



def test_the_recorder_lowers_only_its_writing_thread():
    """The recorder's writing thread runs at nice RECORDER_NICE; in lockstep its bus threads, started
    before, keep the loop's priority, and in real time they run at nice RECORDER_BUS_NICE, never in
    SCHED_IDLE (starved, they would fill the link to the recorder and lose frames). In real time
    the writing thread is in SCHED_IDLE while the log keeps up, leaves it at nice RECORDER_NICE
    when the newest frame written is older than IDLE_LEAVE_LAG_S, comes back under
    IDLE_ENTER_LAG_S, and drains at RECORDER_NICE."""
    code = ("import os, threading, json; from recording.recorder import RECORDER_NICE, _WriterPriority, "
            "IDLE_LEAVE_LAG_S as L, IDLE_ENTER_LAG_S as E, RECORDER_BUS_NICE as B;"
            "ev = threading.Event(); bus = threading.Thread(target=ev.wait); bus.start();"
            "pol = lambda: os.sched_getscheduler(0); nice = lambda: os.getpriority(os.PRIO_PROCESS, 0);"
            "before = nice(); out = {'before': before, 'nice': RECORDER_NICE};"
            "lock = _WriterPriority(realtime=False); out['lockstep'] = [pol(), nice(), lock.may_idle];"
            "out['bus_lockstep'] = [os.sched_getscheduler(bus.native_id), os.getpriority(os.PRIO_PROCESS, bus.native_id)];"
            "out['bus_nice'] = B;"
            "rt = _WriterPriority(realtime=True); out['may_idle'] = rt.may_idle; out['rt'] = [pol()];"
            "rt.update(0.5 * (L + E), False); out['rt'].append(pol());"
            "rt.update(2 * L, False); out['rt'].append(pol()); out['nice_out'] = nice();"
            "rt.update(0.5 * (L + E), False); out['rt'].append(pol());"
            "rt.update(0.5 * E, False); out['rt'].append(pol());"
            "rt.update(0.0, True); out['rt'].append(pol()); out['left'] = rt.left_idle;"
            "out['bus'] = [os.sched_getscheduler(bus.native_id), os.getpriority(os.PRIO_PROCESS, bus.native_id)];"
            "ev.set(); print(json.dumps(out))")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    before, nice = out["before"], out["nice"]
    # the lockstep writer: nice RECORDER_NICE, never SCHED_IDLE; the second one adds to the first
    assert out["lockstep"] == [os.SCHED_OTHER, min(before + nice, 19), False], out
    assert out["bus_lockstep"] == [os.SCHED_OTHER, before], out
    assert out["bus"] == [os.SCHED_OTHER, min(before + out["bus_nice"], 19)], out  # real time: lowered, not idle
    if os.geteuid() == 0:  # root may leave SCHED_IDLE again, so the real-time writer uses it
        assert out["may_idle"] is True, out
    if out["may_idle"]:
        idle, other = os.SCHED_IDLE, os.SCHED_OTHER
        # idle; stays between the thresholds; leaves past L (its niceness kept); hysteresis; back
        # under E; drains outside SCHED_IDLE
        assert out["rt"] == [idle, idle, other, other, idle, other], out
        assert out["nice_out"] == min(before + 2 * nice, 19) and out["left"] == 1, out
    else:
        assert out["rt"] == [os.SCHED_OTHER] * 6, out


def test_a_realtime_process_waits_for_the_one_before_it_and_gives_up_naming_its_file(seed_cfg, tmp_path):
    """`dstr run` starts a real-time run's processes together: each loads its kernels, then waits
    for the previous one's ready file before it joins the bus; one that never appears ends the
    wait after run.startup_timeout_s, with the file named."""
    import time

    from dstr.processes import _warm_then_wait

    cfg = with_overrides(seed_cfg, transport="zenoh", mode="realtime")
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, startup_timeout_s=0.3))
    ready = tmp_path / "controller.npz.ready"
    t0 = time.monotonic()
    with pytest.raises(SystemExit, match="controller.npz.ready did not appear within run.startup_timeout_s = 0.3"):
        _warm_then_wait(cfg, "plant", "20000101T000000Z-00000000", ready)
    assert time.monotonic() - t0 >= 0.3
    ready.write_text("ready")
    _warm_then_wait(cfg, "controller", "20000101T000000Z-00000000", ready)  # there: returns at once
