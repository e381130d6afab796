"""The CAN path over real Linux SocketCAN (vcan0, vcan1): lockstep bit-identical to every other
transport, a killed peer, bad frames and duplicates, a real-time run, two runs on two interfaces,
the raw round trip, and can-utils (candump captures a run as its log has it; cansend's malformed
frames are counted).

Every test marked ``socketcan`` lives in this file, and skips, saying why, on a host without
vcan0 (this machine's kernel has none). ``.ci/socketcan`` runs them in a small VM whose kernel has
vcan (``../shared/tools/vcan-vm``; docs/bus.md#socketcan-in-a-vm), after the main suite in CI.

The VM's CPU is emulated, about 14 times slower than this machine's, so the runs are short and
every timeout is generous: these tests check function (results, counters, logs), not speed.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import threading

import numpy as np
import pytest

from dstr.config import with_overrides
from dstr.launcher import run
from study.sampled import run_single
from study.system import build_system
from tests.conftest import dstr_main, run_all_at_once

pytestmark = pytest.mark.socketcan

#: Under emulation a process takes tens of seconds to start and a frame milliseconds to cross:
#: room for both, far above what a run on real hardware needs.
VM_PEER_TIMEOUT_S = 20.0
VM_STARTUP_TIMEOUT_S = 240.0


def vcan_cfg(seed_cfg, channel: str = "vcan0", **over):
    """The seed config over SocketCAN on ``channel`` (CAN FD), with the VM's timeouts."""
    run_over = {"peer_timeout_s": VM_PEER_TIMEOUT_S, "startup_timeout_s": VM_STARTUP_TIMEOUT_S}
    run_over.update({k: over.pop(k) for k in list(over) if k in {f.name for f in dataclasses.fields(seed_cfg.run)}})
    cfg = with_overrides(seed_cfg, transport="can", **over)
    can = dataclasses.replace(cfg.transport.can, interface="socketcan", channel=channel)
    return dataclasses.replace(cfg, transport=dataclasses.replace(cfg.transport, can=can),
                               run=dataclasses.replace(cfg.run, **run_over))


def _same(o, ref, what: str) -> None:
    for name in ("x", "u", "theta", "xm"):
        a, b = getattr(o, name), getattr(ref, name)
        assert np.array_equal(a, b), f"{what}: {name} differs"


def test_a_frame_crosses_vcan0():
    """One measurement frame sent on vcan0 arrives unchanged at a second endpoint, whose receive
    buffer is the 1 MiB asked for, past the stock kernel's rmem_max, and the recorder's 256 MiB:
    a recorder behind the loop otherwise lost the last frames of a run here."""
    from bus.settings import CanSettings
    from bus.transport import Channel, open_transport
    from tests.test_bus_transports import _meas, _run_id, _send_until_received

    import socket

    from bus.can_transport import _RCVBUF_BYTES
    from recording.recorder import RECORDER_RCVBUF_BYTES, _widen_receive_buffer

    s = CanSettings(interface="socketcan", channel="vcan0")
    run_id = _run_id()
    with open_transport(s, run_id, frozenset({Channel.MEAS})) as rx, open_transport(s, run_id, frozenset()) as tx:
        frame = _meas(run_id, 3)
        assert _send_until_received(tx, rx, Channel.MEAS, frame).data == frame
        # the kernel reports twice what was set; the tests run as root (SO_RCVBUFFORCE)
        assert rx._bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 2 * _RCVBUF_BYTES
        assert _widen_receive_buffer(rx) >= 2 * RECORDER_RCVBUF_BYTES  # the recorder's backlog


def test_a_socketcan_endpoint_filters_other_ids_in_the_kernel():
    """An endpoint that subscribes to measurements asks the kernel for exactly that id
    (CAN_RAW_FILTER): frames of other ids on vcan0 (another node's traffic on a real bus) never
    reach its socket, and its own id still does."""
    import socket
    import struct

    import can

    from bus.settings import CanSettings
    from bus.transport import Channel, open_transport
    from tests.test_bus_transports import _meas, _run_id

    s = CanSettings(interface="socketcan", channel="vcan0")
    run_id = _run_id()
    other = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    try:
        with open_transport(s, run_id, frozenset({Channel.MEAS})) as rx:
            sock = rx._bus.socket
            raw = sock.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 64)
            # python-can adds the EFF flag to the mask: only standard (11-bit) frames of that id
            assert [struct.unpack("=II", raw[i:i + 8]) for i in range(0, len(raw), 8)] == [
                (0x110, 0x7FF | socket.CAN_EFF_FLAG)]
            for i in (0x123, 0x120, 0x130):  # another node's id, and the loop's others
                other.send(can.Message(arbitration_id=i, data=b"\x01" * 8, is_extended_id=False))
            other.send(can.Message(arbitration_id=0x110, data=_meas(run_id, 3), is_fd=True, is_extended_id=False))
            got = rx._bus.recv(VM_PEER_TIMEOUT_S)
            assert got is not None and got.arbitration_id == 0x110
            assert rx._bus.recv(0.5) is None  # nothing else was let through
    finally:
        other.shutdown()


def test_the_shipped_socketcan_config_runs_with_its_own_peer_timeout():
    """configs/can-socketcan.toml with its own peer timeout (2 s, not the VM's): every kernel is
    compiled before the services say they are ready, so even the emulated CPU keeps within it.
    Only the start-up gets the VM's room (a first start there imports for half a minute)."""
    from dstr.config import load_config
    from tests.conftest import ROOT

    cfg = with_overrides(load_config(ROOT / "configs" / "can-socketcan.toml"), duration=0.5)
    assert cfg.run.peer_timeout_s == 2.0, cfg.run
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, startup_timeout_s=VM_STARTUP_TIMEOUT_S))
    o = run(cfg, record=False)
    assert o.status == "complete", o.messages
    _same(o, run_single(build_system(cfg)), "the shipped socketcan config")


def test_lockstep_over_vcan_is_bit_identical_to_inproc_zenoh_udp_multicast_and_in_process(seed_cfg, tmp_path):
    """The same 0.3 s of the seed loop over socketcan, inproc, Zenoh and python-can's
    udp_multicast, compared with ``==`` to each other and to the in-process runner; the socketcan
    run's log is complete and replays bit for bit."""
    cfg = vcan_cfg(seed_cfg, duration=0.3, log_dir=str(tmp_path))
    log = tmp_path / "vcan.mcap"
    o = run(cfg, record=True, log=str(log))
    assert o.status == "complete", (o.status, o.messages)
    ref = run_single(build_system(cfg))
    assert o.steps == ref.metrics.steps == 301
    _same(o, ref, "socketcan vs in process")
    for tr in ("inproc", "zenoh", "can"):  # "can" is the default udp_multicast
        other = dataclasses.replace(cfg, transport=dataclasses.replace(seed_cfg.transport, kind=tr))
        p = run(other, record=False)
        assert p.status == "complete", (tr, p.status, p.messages)
        _same(p, o, f"{tr} vs socketcan")
    assert o.log_complete is True, o.log_missing
    rep = dstr_main("replay", str(log), "--json")
    assert rep.returncode == 0, rep.stdout + rep.stderr
    s = json.loads(dstr_main("report", str(log), "--json").stdout)
    assert s["samples"] == 301 and s["complete_file"] is True and not any(s["missing"].values()), s


def test_a_killed_plant_over_vcan_is_detected_and_the_controller_goes_safe(seed_cfg, tmp_path):
    """SIGKILL the plant once the loop runs: the controller names the lost peer and exits 1, the
    recorder closes a readable log."""
    cfg = vcan_cfg(seed_cfg, duration=30.0, log_dir=str(tmp_path), peer_timeout_s=5.0, loss_action="zero")
    log = tmp_path / "kill.mcap"
    box: dict = {}

    def hook(role, proc):
        box[role] = proc
        if role == "plant":
            def kill():
                from tests.test_faults import _wait_for_log

                try:
                    _wait_for_log(log, 20_000, VM_STARTUP_TIMEOUT_S)  # the loop runs
                    box["killed"] = True
                except AssertionError as exc:
                    box["error"] = exc
                finally:
                    proc.send_signal(signal.SIGKILL)
            threading.Thread(target=kill, daemon=True).start()

    o = run(cfg, record=True, log=str(log), on_spawn=hook)
    assert box.get("killed"), ("the loop never ran", box.get("error"), o.status, o.messages)
    assert o.status == "peer_lost", (o.status, o.messages)
    assert o.exits["plant"] == -signal.SIGKILL and o.exits["controller"] == 1 and o.exits["record"] == 0, o.exits
    assert "lost the plant simulator" in o.messages["controller"], o.messages
    s = json.loads(dstr_main("report", str(log), "--json").stdout)
    assert s["samples"] > 0, s


def test_bad_frames_and_duplicates_over_vcan_are_rejected_and_counted(seed_cfg, tmp_path):
    """Bad frames of every kind and replays of genuine ones, sent on vcan0 from this process
    while a run goes on: the run's numbers are untouched, and every injected frame is counted by
    its receivers as the other transports count it (tests/test_faults.py's injector).

    One difference is the bus's own: a CAN FD payload has one of 16 lengths (0-8, 12, 16, 20,
    24, 32, 48, 64 bytes), and a frame of another length goes out padded with zeros to the next
    one. The injector's measurement cut to 40 bytes arrives as 48, a measurement's length, so it
    is not a bad length there: it decodes, names an old sample and is counted stale."""
    from can.util import dlc2len, len2dlc

    from bus import codec
    from bus.transport import Channel
    from tests.test_faults import CODEC_KINDS, _bad_round, _Injector

    cfg = vcan_cfg(seed_cfg, duration=4.0, log_dir=str(tmp_path))
    sys_ = build_system(cfg)
    box: dict = {}

    def on_plan(run_id, plan):
        box["inj"] = _Injector("can", run_id, plan, sys_.N, cfg.simulation.h, str(tmp_path))
        box["inj"].start()

    def on_spawn(role, proc):
        box["inj"].pids[role] = proc.pid

    o = run(cfg, record=True, log=str(tmp_path / "inject.mcap"), on_plan=on_plan, on_spawn=on_spawn)
    inj = box["inj"]
    inj.done.wait(VM_PEER_TIMEOUT_S)
    assert inj.error is None, repr(inj.error)
    assert inj.rounds >= 1, "no injection round before the run ended"
    assert o.status == "complete", (o.status, o.messages)
    _same(o, run_single(sys_), "a bad frame reached the plant or the controller")
    # the bad-length frames of a round that the padding gives a genuine frame's length
    size = {Channel.MEAS: codec.MEASUREMENT_STRUCT.size, Channel.ACT: codec.ACTUATION_STRUCT.size}
    one = _bad_round(inj.tag, sys_.N, cfg.simulation.h, {"meas": b"", "act": b""})
    padded = {side: sum(1 for ch, data, k in one if k == "bad_length" and ch is chan
                        and dlc2len(len2dlc(len(data))) == size[chan])
              for side, chan in (("controller", Channel.MEAS), ("plant", Channel.ACT))}
    assert padded == {"controller": 1, "plant": 0}, padded
    for side in ("controller", "plant"):
        c = o.counters[side]
        for k in CODEC_KINDS + ("out_of_order", "wrong_channel"):
            want = inj.sent.get((side, k), 0) - (inj.rounds * padded[side] if k == "bad_length" else 0)
            assert want > 0 and c.get(k, 0) == want, (side, k, c, want)
        stale = inj.sent.get((side, "stale"), 0) + inj.rounds * padded[side]
        assert c.get("duplicate", 0) + c.get("stale", 0) >= stale, (side, c)


def test_a_realtime_run_over_vcan_completes_and_logs_every_cycle(seed_cfg, tmp_path):
    """Real time at h = 20 ms (a period the emulated CPU can hold) for 2 s: the run completes,
    its log holds every cycle's timing and the loop's frames, and replays. Under emulation the
    cycles that ran are a function check, not a figure: at most the 100 of 2 s, and most of them."""
    cfg = vcan_cfg(seed_cfg, mode="realtime", h=0.02, duration=2.0, log_dir=str(tmp_path))
    log = tmp_path / "rt.mcap"
    o = run(cfg, record=True, log=str(log))
    assert o.status == "complete", (o.status, o.messages)
    cycles = o.controller["cycles"]
    assert 50 <= cycles <= 101, cycles
    from recording.logread import read_log

    L = read_log(log)
    assert L.complete and len(L.messages["timing"]) == cycles
    assert len(L.messages["act"]) >= cycles - o.controller["skipped"] - 2
    rep = dstr_main("replay", str(log), "--json")
    assert rep.returncode == 0, rep.stdout + rep.stderr


def test_runs_on_vcan0_and_vcan1_at_once_do_not_hear_each_other(seed_cfg):
    """One run on each interface, at the same time: each equals its own in-process result, and
    neither counted a frame of the other."""
    cfgs = [vcan_cfg(seed_cfg, ch, duration=0.5, h=h) for ch, h in (("vcan0", 0.002), ("vcan1", 0.003))]
    outs = run_all_at_once(cfgs, timeout=2 * VM_STARTUP_TIMEOUT_S)
    for i, cfg in enumerate(cfgs):
        o = outs[i]
        assert o.status == "complete", (o.status, o.messages)
        _same(o, run_single(build_system(cfg)), f"run {i}")
        for side in o.counters.values():
            assert "foreign_run" not in side, side


def test_the_raw_round_trip_over_vcan():
    """500 round trips of a 48-byte frame to an echo process over vcan0: every one answered."""
    from bus.roundtrip import measure_roundtrip
    from bus.settings import CanSettings

    r = measure_roundtrip(lambda role: CanSettings(interface="socketcan", channel="vcan0"), 500,
                          reply_timeout=VM_PEER_TIMEOUT_S, warmup_timeout=VM_STARTUP_TIMEOUT_S)
    assert r["n"] == 500 and r["lost"] == 0 and 0 < r["rtt_p50_s"] <= r["rtt_p99_s"], r
    print(f"vcan0 round trip: p50 {r['rtt_p50_s'] * 1e6:.0f} us, p99 {r['rtt_p99_s'] * 1e6:.0f} us, "
          f"{r['roundtrips_per_s']:.0f}/s")


def _can_utils() -> tuple[str, str]:
    """The paths of candump and cansend (Debian's can-utils), or a skip that says how to get them."""
    import shutil

    exes = shutil.which("candump"), shutil.which("cansend")
    if None in exes:
        pytest.skip("can-utils is not installed (apt-get install can-utils): candump and cansend")
    return exes


class _Candump:
    """``candump -L vcan0`` writing to a file, started and known to capture before a run begins:
    a marker frame sent with cansend must appear in the capture first."""

    MARKER = "7FF#C0FFEE"

    def __init__(self, path, channel: str = "vcan0") -> None:
        import subprocess
        import time

        self.path = path
        candump, self.cansend = _can_utils()
        self._f = open(path, "wb")
        # stdbuf: candump's stdout is a file, so without it the lines wait in stdio's buffer
        self.proc = subprocess.Popen(["stdbuf", "-oL", candump, "-L", channel], stdout=self._f)
        end = time.monotonic() + VM_STARTUP_TIMEOUT_S / 4
        while self.MARKER.encode() not in path.read_bytes():
            assert time.monotonic() < end, "candump captured nothing"
            assert self.proc.poll() is None, f"candump exited with {self.proc.returncode}"
            subprocess.run([self.cansend, channel, self.MARKER], check=True, timeout=VM_PEER_TIMEOUT_S)
            time.sleep(0.2)

    def stop(self) -> list:
        """Stop candump (SIGINT, as a user's Ctrl-C) and return the captured frames after the
        markers, as python-can messages read by its own candump-log reader."""
        import can

        self.proc.send_signal(signal.SIGINT)
        assert self.proc.wait(timeout=VM_PEER_TIMEOUT_S) == 0, self.proc.returncode
        self._f.close()
        with can.CanutilsLogReader(self.path) as reader:
            return [m for m in reader if m.arbitration_id != 0x7FF]


def test_candump_captures_a_run_frame_for_frame_as_its_log_has_it(seed_cfg, tmp_path):
    """``candump -L vcan0`` records a lockstep run; cantools decodes the capture with
    ``bus/dstr.dbc``, and every frame of every kind equals, field for field and with ``==``, the
    message the run's MCAP log holds for it: same samples, same values, no frame more or less."""
    from bus.dbc import load_dbc
    from recording.logread import read_log

    dump = _Candump(tmp_path / "vcan0.candump")
    cfg = vcan_cfg(seed_cfg, duration=0.3, log_dir=str(tmp_path))
    log = tmp_path / "run.mcap"
    o = run(cfg, record=True, log=str(log))
    frames = dump.stop()
    assert o.status == "complete" and o.log_complete is True, (o.status, o.messages, o.log_missing)
    db = load_dbc()
    wire = {"MEASUREMENT": "meas", "ACTUATION": "act", "TELEMETRY": "tele", "END": "end"}
    rename = {"th1": "theta1", "th2": "theta2", "thr": "theta_r"}
    captured: dict = {key: {} for key in wire.values()}
    for m in frames:
        assert m.is_fd and m.channel == "vcan0", m
        msg = db.get_message_by_frame_id(m.arbitration_id)
        sig = db.decode_message(m.arbitration_id, m.data, decode_choices=False)
        key = wire[msg.name]
        values = {rename.get(k, k): v for k, v in sig.items() if k not in ("kind", "version", "run_tag")}
        # a retransmission repeats its frame byte for byte
        assert captured[key].setdefault(values["seq"], values) == values, (key, values)
    L = read_log(log)
    for key, by_seq in captured.items():
        logged = {m["seq"]: m for m in L.messages[key]}
        assert sorted(by_seq) == sorted(logged), f"{key}: captured and logged samples differ"
        for seq, values in by_seq.items():
            want = {k: v for k, v in logged[seq].items() if k in values}
            assert values == want, (key, seq, values, logged[seq])
    assert len(captured["meas"]) == len(captured["act"]) == len(captured["tele"]) == o.steps == 301
    assert len(captured["end"]) == 1


def test_frames_sent_with_cansend_are_rejected_and_counted_like_any_other(seed_cfg, tmp_path):
    """Malformed frames typed with cansend during a run (a classic 8-byte frame and short FD
    frames on the loop's ids, a frame of an unknown kind, one of another wire version): the
    run's numbers are untouched, its receivers count each frame by reason, and the log records
    each one as rejected, with its bytes."""
    import subprocess
    import time

    from bus import codec
    from recording.logread import read_log
    from tests.test_faults import _raw_act, _raw_meas, _wait_for_log

    _, cansend = _can_utils()
    cfg = vcan_cfg(seed_cfg, duration=3.0, log_dir=str(tmp_path))
    log = tmp_path / "cansend.mcap"
    box: dict = {"sent": []}

    def frames(tag: int) -> list[tuple[str, str, str]]:
        """(cansend frame, receiver, reason): ids 110 (measurement) and 120 (actuation)."""
        h = cfg.simulation.h
        return [
            ("110#0102030405060708", "controller", "bad_length"),
            ("110##1" + "00" * 12, "controller", "bad_length"),
            ("110##1" + _raw_meas(tag, 2, 2 * h, 0.1, 0.2, kind=9).hex(), "controller", "unknown_kind"),
            ("110##1" + _raw_meas(tag, 2, 2 * h, 0.1, 0.2, version=7).hex(), "controller", "bad_version"),
            ("120#01", "plant", "bad_length"),
            ("120##1" + _raw_act(tag, 2, 2 * h, 0.5, version=7).hex(), "plant", "bad_version"),
        ]

    def on_plan(run_id, plan):
        box["tag"] = codec.run_tag_for(run_id)

    def on_spawn(role, proc):
        if role != "plant":
            return

        def inject():
            try:
                _wait_for_log(log, 20_000, VM_STARTUP_TIMEOUT_S)  # the loop runs once its log grows
                for frame, side, reason in frames(box["tag"]):
                    subprocess.run([cansend, "vcan0", frame], check=True, timeout=VM_PEER_TIMEOUT_S)
                    box["sent"].append((frame, side, reason))
            except Exception as exc:  # noqa: BLE001 - reported by the test's thread
                box["error"] = exc
            box["done_ns"] = time.monotonic_ns()
        box["t"] = threading.Thread(target=inject, daemon=True)
        box["t"].start()

    o = run(cfg, record=True, log=str(log), on_plan=on_plan, on_spawn=on_spawn)
    end_ns = time.monotonic_ns()
    box["t"].join(VM_PEER_TIMEOUT_S)
    assert "error" not in box, repr(box.get("error"))
    assert len(box["sent"]) == len(frames(0)) and box["done_ns"] < end_ns, box
    assert o.status == "complete" and o.log_complete is True, (o.status, o.messages, o.log_missing)
    _same(o, run_single(build_system(cfg)), "a cansend frame reached the plant or the controller")
    want: dict = {}
    for _, side, reason in box["sent"]:
        want.setdefault(side, {}).setdefault(reason, 0)
        want[side][reason] += 1
    for side, counts in want.items():
        got = {k: o.counters[side].get(k, 0) for k in counts}
        assert got == counts, (side, o.counters[side], counts)
    rejected = read_log(log).messages["rejected"]
    logged = {r["hex"] for r in rejected}
    for frame, _, _ in box["sent"]:  # the recorder hears both ids
        assert frame.split("#", 1)[1].removeprefix("#1").lower() in logged, (frame, rejected)


def test_the_classic_profile_over_vcan_is_classic_can_as_candump_and_cantools_see_it(seed_cfg, tmp_path):
    """``[wire] profile = "classic"`` on vcan0: candump captures 8-byte classic frames (no FD) on
    0x210..0x240 only; cantools decodes each with ``bus/dstr.dbc`` to the values the run's log
    holds for that sample (the counter is the sample number's low 6 bits); the run equals the
    in-process run with the wire's quanta with ``==`` (as the profile over udp_multicast, Zenoh and
    inproc does: tests/test_classic.py); and a frame typed with cansend whose CRC is wrong is
    refused, counted and logged."""
    import subprocess
    import time

    from bus import codec
    from bus.classic import CLASSIC_IDS, COUNTER_MOD, ClassicEncoder
    from bus.dbc import load_dbc
    from dstr.config import WireConfig
    from recording.logread import read_log
    from tests.test_faults import _wait_for_log

    _, cansend = _can_utils()
    dump = _Candump(tmp_path / "classic.candump")
    cfg = dataclasses.replace(vcan_cfg(seed_cfg, duration=1.0, log_dir=str(tmp_path)), wire=WireConfig("classic"))
    log = tmp_path / "classic.mcap"
    box: dict = {}

    def on_plan(run_id, plan):
        tag = codec.run_tag_for(run_id)
        (m,) = ClassicEncoder(tag, cfg.simulation.h).encode(0, codec.MEASUREMENT_STRUCT.pack(1, codec.VERSION, tag, 3, 0, 0.003,
                                                                           0.1, 0.2, 0.0))
        box["bad"] = m[:7] + bytes((m[7] ^ 0xFF,))

    def on_spawn(role, proc):
        if role != "plant":
            return

        def inject():
            try:
                _wait_for_log(log, 20_000, VM_STARTUP_TIMEOUT_S)
                subprocess.run([cansend, "vcan0", f"{CLASSIC_IDS[0]:03X}#{box['bad'].hex()}"], check=True,
                               timeout=VM_PEER_TIMEOUT_S)
                box["done"] = time.monotonic()
            except Exception as exc:  # noqa: BLE001 - reported by the test's thread
                box["error"] = exc
        box["t"] = threading.Thread(target=inject, daemon=True)
        box["t"].start()

    o = run(cfg, record=True, log=str(log), on_plan=on_plan, on_spawn=on_spawn)
    box["t"].join(VM_PEER_TIMEOUT_S)
    frames = dump.stop()
    assert "error" not in box, repr(box.get("error"))
    assert o.status == "complete" and o.log_complete is True, (o.status, o.messages, o.log_missing)
    ref = run_single(build_system(cfg))
    for name in ("x", "theta", "xm"):
        assert np.array_equal(getattr(o, name), getattr(ref, name)), name
    assert o.counters["controller"].get("bad_crc") == 1, o.counters
    assert [r["reason"] for r in read_log(log).messages["rejected"]] == ["bad_crc"]
    assert {m.arbitration_id for m in frames} == set(CLASSIC_IDS)
    assert all(not m.is_fd and len(m.data) == 8 for m in frames)
    db = load_dbc()
    L = read_log(log)
    meas = {m["seq"]: m for m in L.messages["meas"]}
    tele = {m["seq"]: m for m in L.messages["tele"]}
    seen = {CLASSIC_IDS[0]: {}, CLASSIC_IDS[2]: {}}  # sample -> decoded signals
    last = {CLASSIC_IDS[0]: -1, CLASSIC_IDS[2]: -1}
    for m in frames:
        if m.data == box["bad"] or m.arbitration_id not in seen:
            continue  # cansend's frame (refused above), actuations, END
        sig = db.decode_message(m.arbitration_id, m.data)
        if m.arbitration_id == CLASSIC_IDS[2] and sig["part"] == 0:
            continue
        i = m.arbitration_id
        # the counter's step from the last frame: 0 is a retransmission of it, byte for byte
        k = last[i] + ((sig["counter"] - last[i]) % COUNTER_MOD or (COUNTER_MOD if last[i] < 0 else 0))
        last[i] = k
        assert seen[i].setdefault(k, sig) == sig, (k, sig)
    assert sorted(seen[CLASSIC_IDS[0]]) == sorted(meas) == list(range(1001)) == sorted(seen[CLASSIC_IDS[2]])
    for k, sig in seen[CLASSIC_IDS[0]].items():
        assert (sig["x1"], sig["x2"], sig["u_applied"]) == (meas[k]["x1"], meas[k]["x2"], meas[k]["u_applied"]), k
    for k, sig in seen[CLASSIC_IDS[2]].items():
        assert (sig["th1"], sig["th2"], sig["thr"]) == (tele[k]["theta1"], tele[k]["theta2"], tele[k]["theta_r"]), k
    assert o.steps == 1001
