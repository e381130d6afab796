"""Transports: inproc, Zenoh (embedded peers) and CAN (udp_multicast), loopback only.

Safety: Zenoh sessions have scouting off and listen only on per-test unix
sockets; CAN uses an interface-local ff11:: group with hop limit 0 on a
fresh port per test.  Peers in other processes are started with
subprocess (never a fork of a process holding a Zenoh session) and killed
at the end of each test.  Every wait has a timeout.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import pytest

from bus import codec
from bus.echo import PeerProcess, run_ping
from bus.errors import ForeignRun, TransportClosed, TransportConfigError, TransportError
from bus.ports import free_udp_port, unixsock_endpoint
from bus.roundtrip import measure_roundtrip
from bus.settings import CanSettings, InprocSettings, ZenohSettings, settings_to_dict
from bus.transport import Channel, Received, open_transport

ROOT = Path(__file__).resolve().parent.parent
BACKENDS = ["inproc", "zenoh", "can"]
ALL = frozenset(Channel)


@pytest.fixture
def sockdir():
    """A short per-test directory for unix sockets (paths are limited to 107 bytes)."""
    d = tempfile.mkdtemp(prefix="dstr-bus-")
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _run_id(tag: str = "t") -> str:
    return f"{tag}-{uuid.uuid4().hex[:8]}"


def _pair(kind: str, sockdir: str, name: str = "x"):
    """Settings of two endpoints that hear each other; open the first one first."""
    if kind == "inproc":
        s = InprocSettings(hub_name=f"hub-{uuid.uuid4().hex[:6]}")
        return s, s
    if kind == "zenoh":
        ea = unixsock_endpoint(sockdir, f"{name}a")
        eb = unixsock_endpoint(sockdir, f"{name}b")
        # b dials a, which already listens: no connect retry delay.
        return ZenohSettings(listen=(ea,)), ZenohSettings(listen=(eb,), connect=(ea,))
    s = CanSettings(port=free_udp_port())
    return s, s


def _meas(run_id: str, seq: int) -> bytes:
    return codec.encode(codec.Measurement(seq, time.time_ns(), codec.run_tag_for(run_id),
                                          seq * 0.01, 1.0, 2.0, 3.0))


def _send_until_received(tx, rx, channel: Channel, data: bytes, timeout: float = 5.0) -> Received:
    """Send until the receiver has the frame (Zenoh routes need a moment)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        tx.send(channel, data)
        got = rx.recv(0.05)
        while got is not None:
            if got.data == data:
                return got
            got = rx.recv(0.0)
    raise AssertionError(f"{channel} frame not received within {timeout} s")


def _drain(tr, seconds: float) -> list[Received]:
    out = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        got = tr.recv(left)
        if got is not None:
            out.append(got)
    return out


# --- all backends, endpoints in this process ----------------------------------------

#: the wait in effect per backend and wait asked for: the hub's sender is a thread of this
#: interpreter, so it never spins; only Zenoh has a channel of its own to park in (module doc)
WAIT_IN_EFFECT = {("inproc", "spin"): "block", ("inproc", "park"): "block", ("can", "park"): "block"}


@pytest.mark.parametrize("wait", ["block", "park", "spin"])
@pytest.mark.parametrize("kind", BACKENDS)
def test_send_recv_both_directions(kind, wait, sockdir):
    run = _run_id()
    sa, sb = _pair(kind, sockdir)
    with open_transport(sa, run, frozenset({Channel.MEAS}), wait) as a, \
            open_transport(sb, run, frozenset({Channel.ACT, Channel.TELE}), wait) as b:
        assert a.wait == b.wait == WAIT_IN_EFFECT.get((kind, wait), wait)
        before = time.time_ns()
        got = _send_until_received(b, a, Channel.MEAS, _meas(run, 1))
        assert got.channel is Channel.MEAS and isinstance(got.data, bytes)
        assert before <= got.recv_ns <= time.time_ns()
        assert codec.decode(got.data, codec.run_tag_for(run)).seq == 1
        act = bytearray(48)
        codec.pack_actuation_into(act, 0, codec.run_tag_for(run), 1, time.time_ns(), 0.01, 0.5,
                                  got.recv_ns, 10)
        back = _send_until_received(a, b, Channel.ACT, bytes(act))
        assert back.channel is Channel.ACT
        tele = codec.encode(codec.Telemetry(1, 0, 1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
        assert _send_until_received(a, b, Channel.TELE, tele).channel is Channel.TELE


@pytest.mark.parametrize("kind", BACKENDS)
def test_poll_of_one_channel_keeps_the_others_for_the_next_poll(kind, sockdir):
    """The real-time controller polls MEAS every cycle and END only when MEAS is silent: an END
    taken (and set aside) by a MEAS poll must reach the END poll, or a plant that finishes first
    looks lost."""
    run = _run_id()
    tag = codec.run_tag_for(run)
    sa, sb = _pair(kind, sockdir)
    with open_transport(sa, run, frozenset({Channel.MEAS, Channel.END})) as a, \
            open_transport(sb, run, frozenset({Channel.ACT})) as b:
        _send_until_received(b, a, Channel.MEAS, _meas(run, 1))
        end = bytearray(codec.END_STRUCT.size)
        codec.pack_end_into(end, 0, tag, 7, time.time_ns(), 0)
        b.send(Channel.MEAS, _meas(run, 2))
        b.send(Channel.END, end)
        b.send(Channel.MEAS, _meas(run, 3))
        meas, got_end = bytearray(48), bytearray(len(end))
        newest = None
        deadline = time.monotonic() + 5.0
        while newest != 3 and time.monotonic() < deadline:
            if a.poll_latest_into(Channel.MEAS, meas) == 48:
                newest = codec.decode(bytes(meas), tag).seq
            time.sleep(0.01)
        assert newest == 3, f"the MEAS poll never saw the newest measurement (last seq {newest})"
        assert a.poll_latest_into(Channel.END, got_end) == len(end), \
            "the END frame taken by the MEAS poll was lost to the END poll"
        assert got_end == end
        assert a.poll_latest_into(Channel.END, got_end) == 0


@pytest.mark.parametrize("wait", ["block", "spin"])
@pytest.mark.parametrize("kind", BACKENDS)
def test_recv_timeout_returns_none_in_time(kind, wait, sockdir):
    with open_transport(_pair(kind, sockdir)[0], _run_id(), ALL, wait) as tr:
        t0 = time.monotonic()
        assert tr.recv(0.2) is None
        elapsed = time.monotonic() - t0
        # it waited its timeout, and it returned (the upper bound only says "no hang": a busy
        # CPU may keep this thread off it for a while after the timeout)
        assert 0.19 <= elapsed < 0.2 + 10.0, elapsed
        t0 = time.monotonic()
        assert tr.recv(0) is None
        # a zero timeout does not wait: measured against the 0.2 s wait of the same transport
        assert time.monotonic() - t0 < elapsed, (time.monotonic() - t0, elapsed)
        with pytest.raises(ValueError):
            tr.recv(-1.0)


@pytest.mark.parametrize("kind", ["zenoh", "can"])
def test_spinning_reader_gets_every_frame_in_send_order(kind, sockdir):
    """A spinning reader takes frames from the backend's own queue (Zenoh's FIFO, the CAN
    socket): 500 frames on two channels arrive complete and in send order, none twice."""
    run = _run_id()
    tag = codec.run_tag_for(run)
    sa, sb = _pair(kind, sockdir)
    with open_transport(sa, run, frozenset({Channel.MEAS, Channel.END}), "spin") as a, \
            open_transport(sb, run, frozenset({Channel.ACT})) as b:
        assert a.wait == "spin"
        _send_until_received(b, a, Channel.MEAS, _meas(run, 0))
        _drain(a, 0.2)
        end = bytearray(codec.END_STRUCT.size)
        sent = []
        for seq in range(1, 501):
            if seq % 50 == 0:
                codec.pack_end_into(end, 0, tag, seq, time.time_ns(), 0)
                b.send(Channel.END, end)
                sent.append((Channel.END, seq))
            else:
                b.send(Channel.MEAS, _meas(run, seq))
                sent.append((Channel.MEAS, seq))
            if seq % 100 == 0:
                time.sleep(0.01)  # CAN over udp_multicast drops only when its ~1 MiB buffer overflows
        got = []
        deadline = time.monotonic() + 10.0
        while len(got) < len(sent) and time.monotonic() < deadline:
            rx = a.recv(0.5)
            if rx is not None:
                got.append((rx.channel, codec.decode(rx.data, tag).seq))
        assert got == sent


def test_a_parked_zenoh_reader_never_returns_early_and_loses_no_frame_to_its_wake_ups(sockdir):
    """"park" waits in zenoh's own FIFO and is woken at its deadline by a session-local wake-up:
    a timeout is never cut short (a late wake-up of an earlier wait included), and frames that
    arrive among many wake-ups (waits shorter than the waker's period) all arrive, in order."""
    from bus.transport import PARK_SLACK_S

    run = _run_id()
    tag = codec.run_tag_for(run)
    sa, sb = _pair("zenoh", sockdir)
    with open_transport(sa, run, frozenset({Channel.MEAS}), "park") as a, \
            open_transport(sb, run, frozenset({Channel.ACT})) as b:
        assert a.wait == "park"
        _send_until_received(b, a, Channel.MEAS, _meas(run, 0))
        _drain(a, 0.2)
        for timeout in (0.0, 0.5 * PARK_SLACK_S, 0.03, 0.1, 0.03):
            t0 = time.monotonic()
            assert a.recv(timeout) is None
            assert time.monotonic() - t0 >= timeout
        n = 300

        def send() -> None:
            for seq in range(1, n + 1):
                b.send(Channel.MEAS, _meas(run, seq))
                if seq % 10 == 0:
                    time.sleep(0.003)  # frames among the wake-ups, not all in one burst

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        got = []
        deadline = time.monotonic() + 20.0
        while len(got) < n and time.monotonic() < deadline:
            rx = a.recv(0.2 * PARK_SLACK_S)
            if rx is not None:
                got.append(codec.decode(rx.data, tag).seq)
        sender.join(5.0)
        assert got == list(range(1, n + 1))
        assert a.recv(0.05) is None  # nothing else was queued: a wake-up is never a frame


@contextlib.contextmanager
def _zenoh_meas_link(sockdir: str, run: str, name: str = "x", **backend):
    """(a, b): ``a`` receives MEAS (with the Zenoh ``backend`` options), ``b`` sends it; the
    link is up and nothing is pending at ``a``."""
    sa, sb = _pair("zenoh", sockdir, name)
    with open_transport(sa, run, frozenset({Channel.MEAS}), **backend) as a, \
            open_transport(sb, run, frozenset({Channel.ACT})) as b:
        _send_until_received(b, a, Channel.MEAS, _meas(run, 0))
        _drain(a, 0.2)
        yield a, b


@pytest.mark.parametrize("take_period_s", [0.0, 0.005])
def test_zenoh_bounded_receive_queue_drops_and_counts_instead_of_growing(sockdir, take_period_s):
    """A reader that never reads (a starved recorder) holds at most ``queue_frames`` frames: the
    oldest stay, in order, and every later one is counted as dropped, so the log can say so;
    whether each frame is queued as it arrives or taken in batches (the recorder's
    ``take_period_s``)."""
    run = _run_id()
    with _zenoh_meas_link(sockdir, run, queue_frames=10, take_period_s=take_period_s) as (a, b):
        assert a.take_period_s == take_period_s
        for seq in range(1, 51):
            b.send(Channel.MEAS, _meas(run, seq))
        deadline = time.monotonic() + 10.0
        while a.dropped["meas"] < 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert a.dropped == {"meas": 40, "act": 0, "tele": 0, "end": 0}
        got = [codec.decode(rx.data, codec.run_tag_for(run)).seq for rx in _drain(a, 0.3)]
        assert got == list(range(1, 11))
    with pytest.raises(TransportConfigError, match="queue_frames"):
        open_transport(_pair("zenoh", sockdir)[0], run, frozenset({Channel.MEAS}), queue_frames=-1)
    with pytest.raises(TransportConfigError, match="take_period_s"):
        open_transport(_pair("zenoh", sockdir)[0], run, frozenset({Channel.MEAS}), take_period_s=-0.1)


def test_a_discarding_zenoh_subscriber_is_matched_and_never_hands_a_frame_to_python(sockdir):
    """``discard=True`` (the bench's bare subscriber): the session subscribes, so a sender's
    publisher matches it and every frame goes to it, and none reaches :meth:`recv`; the same
    endpoint subscribed for another run is not matched (the control)."""
    for matched in (True, False):
        run = _run_id()
        sa, sb = _pair("zenoh", sockdir, f"d{int(matched)}")
        with open_transport(sa, run if matched else _run_id(), frozenset({Channel.MEAS}), discard=True) as a, \
                open_transport(sb, run, frozenset({Channel.ACT})) as b:  # hears no MEAS itself
            status = b._publishers[Channel.MEAS].matching_status
            deadline = time.monotonic() + 5.0
            while status.matching != matched and time.monotonic() < deadline:
                time.sleep(0.01)
                status = b._publishers[Channel.MEAS].matching_status
            assert status.matching == matched
            for seq in range(2000):
                b.send(Channel.MEAS, _meas(run, seq))
            assert a.recv(0.3) is None and a.recv(0.0) is None


def test_zenoh_backlog_waits_in_preallocated_slots_in_order(sockdir):
    """A reader that falls behind: the first ``ring_frames - 1`` queued frames wait in the
    preallocated ring, the rest (and any frame longer than a slot) as objects of their own.
    Every frame comes out once, in order, byte for byte, across the ring's wrap; and a backlog
    inside the ring takes ~8 bytes of Python memory per frame (the queue's pointer), where a
    frame object took ~200."""
    import tracemalloc

    from bus.zenoh_transport import RING_SLOT

    run = _run_id()
    with _zenoh_meas_link(sockdir, run, ring_frames=8) as (a, b):
        for rnd in range(3):  # three backlogs, each longer than the ring, so slots are reused
            sent = [_meas(run, 1 + rnd * 40 + i) for i in range(30)]
            sent[5] = sent[5] + bytes(RING_SLOT)  # longer than a slot: queued as an object
            for f in sent:
                b.send(Channel.MEAS, f)
            got = [rx.data for rx in _drain(a, 0.5)]
            assert got == sent, rnd
    with pytest.raises(TransportConfigError, match="ring_frames"):
        open_transport(_pair("zenoh", sockdir)[0], run, frozenset({Channel.MEAS}), ring_frames=1)
    run = _run_id()
    with _zenoh_meas_link(sockdir, run, "m", ring_frames=4096) as (a, b):
        n = 3000
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            for seq in range(1, n + 1):
                b.send(Channel.MEAS, _meas(run, seq))
            deadline = time.monotonic() + 10.0
            while len(a._queue) < n and time.monotonic() < deadline:
                time.sleep(0.01)
            assert len(a._queue) == n
            held = tracemalloc.get_traced_memory()[0] - before
        finally:
            tracemalloc.stop()
        print(f"{held / n:.1f} bytes of Python memory per queued frame")
        assert held < 32 * n, f"{held / n:.1f} bytes per queued frame"
        got = [codec.decode(rx.data, codec.run_tag_for(run)).seq for rx in _drain(a, 0.5)]
        assert got == list(range(1, n + 1))


def test_unknown_wait_mode_is_refused(sockdir):
    with pytest.raises(TransportConfigError, match="wait"):
        open_transport(_pair("inproc", sockdir)[0], _run_id(), ALL, "poll")


@pytest.mark.parametrize("kind", BACKENDS)
def test_lifecycle_close_twice_and_use_after_close(kind, sockdir):
    settings = _pair(kind, sockdir)[0]
    never = open_transport(settings, _run_id(), ALL)
    never.close()
    never.close()  # safe if never opened
    with pytest.raises(TransportClosed):
        open_transport(settings, _run_id(), ALL).send(Channel.MEAS, b"x")  # not opened
    tr = open_transport(settings, _run_id(), ALL)
    assert tr.open() is tr and tr.open() is tr and tr.is_open  # idempotent
    tr.close()
    tr.close()
    assert not tr.is_open
    with pytest.raises(TransportClosed):
        tr.send(Channel.MEAS, b"x" * 48)
    with pytest.raises(TransportClosed):
        tr.recv(0.0)
    with pytest.raises(TransportClosed):
        tr.open()
    with open_transport(settings, _run_id(), ALL) as cm:
        assert cm.is_open
    assert not cm.is_open
    cm.close()


@pytest.mark.parametrize("kind", BACKENDS)
def test_unsubscribed_channels_and_own_frames_are_dropped(kind, sockdir):
    run = _run_id()
    with open_transport(_pair(kind, sockdir)[0], run, frozenset({Channel.ACT})) as tr:
        for seq in range(20):
            tr.send(Channel.MEAS, _meas(run, seq))
        assert tr.recv(0.3) is None


def test_sender_hears_itself_on_a_subscribed_channel(sockdir):
    # Documented common semantics (CAN and Zenoh loop back; inproc fans out to all).
    for kind in BACKENDS:
        run = _run_id()
        with open_transport(_pair(kind, sockdir, kind)[0], run, frozenset({Channel.MEAS})) as tr:
            frame = _meas(run, 5)
            assert _send_until_received(tr, tr, Channel.MEAS, frame).data == frame


def test_send_accepts_reused_buffers(sockdir):
    for kind in BACKENDS:
        run = _run_id()
        sa, sb = _pair(kind, sockdir, kind)
        with open_transport(sa, run, frozenset({Channel.MEAS})) as a, \
                open_transport(sb, run, frozenset()) as b:
            buf = bytearray(_meas(run, 1))
            _send_until_received(b, a, Channel.MEAS, bytes(buf))
            _drain(a, 0.1)
            b.send(Channel.MEAS, memoryview(buf))
            buf[4] = 99  # mutate after send: the frame was copied
            got = a.recv(2.0)
            assert got is not None and codec.decode(got.data).seq == 1


def test_inproc_hubs_are_scoped_and_released():
    from bus.inproc import hub_count

    base = hub_count()
    s = InprocSettings(hub_name="scope")
    with open_transport(s, "r1", frozenset({Channel.MEAS})) as a, \
            open_transport(s, "r2", frozenset({Channel.MEAS})) as other_run, \
            open_transport(InprocSettings(hub_name="other"), "r1",
                           frozenset({Channel.MEAS})) as other_hub, \
            open_transport(s, "r1", frozenset()) as b:
        assert hub_count() == base + 3
        b.send(Channel.MEAS, b"m" * 48)
        assert a.recv(1.0).data == b"m" * 48
        assert other_run.recv(0.1) is None and other_hub.recv(0.1) is None
    assert hub_count() == base


def test_inproc_across_threads():
    s = InprocSettings(hub_name="threads")
    run = _run_id()
    got: list[int] = []
    with open_transport(s, run, frozenset({Channel.MEAS})) as rx:
        def produce():
            with open_transport(s, run, frozenset()) as tx:
                for seq in range(100):
                    tx.send(Channel.MEAS, _meas(run, seq))

        th = threading.Thread(target=produce)
        th.start()
        th.join(10.0)
        while (r := rx.recv(0.2)) is not None:
            got.append(codec.decode(r.data).seq)
    assert got == list(range(100))


# --- across processes ------------------------------------------------------------------

def _echo_pair(kind: str, sockdir: str):
    """(main settings, echo settings); main listens, the echo dials it."""
    if kind == "zenoh":
        em = unixsock_endpoint(sockdir, "main")
        ee = unixsock_endpoint(sockdir, "echo")
        return ZenohSettings(listen=(em,)), ZenohSettings(listen=(ee,), connect=(em,))
    s = CanSettings(port=free_udp_port())
    return s, s


@pytest.mark.parametrize("kind", ["zenoh", "can"])
def test_roundtrip_with_echo_in_another_process(kind, sockdir):
    run = _run_id("xproc")
    main_s, echo_s = _echo_pair(kind, sockdir)
    with open_transport(main_s, run, frozenset({Channel.ACT})) as main, \
            PeerProcess("echo", echo_s, run, ["--max-seconds", "20"]) as peer:
        assert peer.proc.pid != os.getpid()
        result = run_ping(main, codec.run_tag_for(run), 30, reply_timeout=2.0, warmup_timeout=10.0)
        assert result["answered"] == 30 and result["lost"] == 0
        summary = peer.result(timeout=10.0)
    assert summary["end"] is True and summary["echoed"] >= 30 and not summary["rejected"]


def test_zenoh_three_process_full_mesh(sockdir):
    """Recorder (here), controller (echo) and plant (ping): each listens on its
    own endpoint and connects to the other two; the recorder hears both."""
    run = _run_id("mesh")
    ep = {r: unixsock_endpoint(sockdir, r) for r in ("rec", "ctl", "plant")}

    def mesh(role):
        return ZenohSettings(listen=(ep[role],), connect=tuple(e for r, e in ep.items() if r != role))

    n = 25
    rec_s = mesh("rec")
    assert all(effective_loopback(mesh(r)) for r in ep)
    seen: dict[Channel, set[int]] = {c: set() for c in Channel}
    with open_transport(rec_s, run, frozenset({Channel.MEAS, Channel.ACT, Channel.END})) as rec, \
            PeerProcess("echo", mesh("ctl"), run, ["--max-seconds", "30"]) as ctl, \
            PeerProcess("ping", mesh("plant"), run, ["--n", str(n)]) as plant:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not seen[Channel.END]:
            got = rec.recv(0.2)
            if got is not None:
                seen[got.channel].add(codec.decode(got.data, codec.run_tag_for(run)).seq)
        # Frames of different senders are not ordered: the plant's END may
        # overtake the controller's last ACT on the way to the recorder.
        for got in _drain(rec, 0.5):
            seen[got.channel].add(codec.decode(got.data, codec.run_tag_for(run)).seq)
        plant_summary = plant.result(timeout=10.0)
        ctl_summary = ctl.result(timeout=10.0)
    assert plant_summary["answered"] == n, plant_summary
    assert ctl_summary["end"] is True
    want = set(range(1, n + 1))
    assert want <= seen[Channel.MEAS], "recorder missed plant frames"
    assert want <= seen[Channel.ACT], "recorder missed controller frames"
    assert seen[Channel.END]


_BURST_SENDER = r"""
import json, sys, time
from bus import codec
from bus.settings import settings_from_dict
from bus.transport import Channel, open_transport

settings, run, n = settings_from_dict(json.loads(sys.argv[1])), sys.argv[2], int(sys.argv[3])
tag = codec.run_tag_for(run)
with open_transport(settings, run, frozenset({Channel.ACT})) as tr:
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:  # probe until the receiver answers
        tr.send(Channel.MEAS, codec.encode(codec.Measurement(0, 0, tag, 0.0, 0.0, 0.0, 0.0)))
        if tr.recv(0.05) is not None:
            break
    for seq in range(1, n + 1):
        tr.send(Channel.TELE, codec.encode(codec.Telemetry(seq, 0, tag, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
        if seq % 10 == 0:
            tr.send(Channel.ACT, codec.encode(codec.Actuation(seq, 0, tag, 0.0, 0.0, 0, 0)))
    tr.send(Channel.END, codec.encode(codec.End(n, 0, tag, 0)))
"""


@pytest.mark.parametrize("kind", ["zenoh", "can"])
def test_one_sender_keeps_order_across_channels(kind, sockdir):
    """A burst of TELE/ACT frames then END from another process arrives in order."""
    run = _run_id("order")
    main_s, peer_s = _echo_pair(kind, sockdir)
    n = 60
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p))
    with open_transport(main_s, run, frozenset({Channel.MEAS, Channel.ACT, Channel.TELE,
                                                Channel.END})) as rx:
        proc = subprocess.Popen([sys.executable, "-c", _BURST_SENDER,
                                 json.dumps(settings_to_dict(peer_s)), run, str(n)], env=env)
        try:
            order = []
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                got = rx.recv(0.2)
                if got is None:
                    continue
                if got.channel is Channel.MEAS:
                    rx.send(Channel.ACT, codec.encode(codec.Actuation(0, 0, 1, 0.0, 0.0, 0, 0)))
                    continue
                msg = codec.decode(got.data)
                if msg.seq == 0:
                    continue  # our own probe answer looping back
                order.append((got.channel, msg.seq))
                if got.channel is Channel.END:
                    break
            proc.wait(10.0)
        finally:
            proc.kill()
            proc.wait(5.0)
    want = []
    for seq in range(1, n + 1):
        want.append((Channel.TELE, seq))
        if seq % 10 == 0:
            want.append((Channel.ACT, seq))
    want.append((Channel.END, n))
    assert order == want


@pytest.mark.parametrize("kind", ["inproc", "zenoh", "can"])
def test_measure_roundtrip_small(kind, sockdir):
    if kind == "inproc":
        factory = lambda role: InprocSettings(hub_name="rt")  # noqa: E731
    elif kind == "zenoh":
        ep = {r: unixsock_endpoint(sockdir, r) for r in ("main", "echo")}
        factory = lambda role: ZenohSettings(  # noqa: E731
            listen=(ep[role],), connect=(ep["echo" if role == "main" else "main"],))
    else:
        port = free_udp_port()
        factory = lambda role: CanSettings(port=port)  # noqa: E731
    r = measure_roundtrip(factory, 50, reply_timeout=2.0, warmup_timeout=10.0)
    assert r["n"] == 50 and r["answered"] == 50 and r["lost"] == 0
    assert 0 < r["rtt_p50_s"] <= r["rtt_p99_s"] <= r["rtt_max_s"] < 2.0
    assert r["roundtrips_per_s"] > 0


# --- isolation ----------------------------------------------------------------------

def _isolated(pairs_runs, n: int = 20) -> None:
    """Open every (settings_a, settings_b, run) pair at once, send ``n`` frames
    from each b, assert each a got exactly its own run's frames."""
    opened = []
    try:
        for sa, sb, run in pairs_runs:
            a = open_transport(sa, run, frozenset({Channel.MEAS})).open()
            opened.append(a)
            b = open_transport(sb, run, frozenset()).open()
            opened.append(b)
            _send_until_received(b, a, Channel.MEAS, _meas(run, 0))
        for i in range(0, len(opened), 2):
            _drain(opened[i], 0.1)
        for seq in range(1, n + 1):
            for i, (_, _, run) in enumerate(pairs_runs):
                opened[2 * i + 1].send(Channel.MEAS, _meas(run, seq))
        for i, (_, _, run) in enumerate(pairs_runs):
            frames = _drain(opened[2 * i], 0.5)
            tags = {codec.decode(f.data).run_tag for f in frames}
            assert tags == {codec.run_tag_for(run)}, f"run {run} heard another run"
            assert [codec.decode(f.data).seq for f in frames] == list(range(1, n + 1))
    finally:
        for tr in opened:
            tr.close()


def test_zenoh_runs_with_own_endpoints_are_isolated(sockdir):
    sa1, sb1 = _pair("zenoh", sockdir, "r1")
    sa2, sb2 = _pair("zenoh", sockdir, "r2")
    other = dict(key_prefix="dstr2")
    sa2 = ZenohSettings(listen=sa2.listen, **other)
    sb2 = ZenohSettings(listen=sb2.listen, connect=sb2.connect, **other)
    _isolated([(sa1, sb1, _run_id("zr1")), (sa2, sb2, _run_id("zr2"))])


def test_zenoh_run_ids_separate_keys_on_one_mesh(sockdir):
    hub = unixsock_endpoint(sockdir, "hub")
    listener = ZenohSettings(listen=(hub,))
    dialer = ZenohSettings(connect=(hub,))
    run_a, run_b = _run_id("ka"), _run_id("kb")
    with open_transport(listener, run_a, frozenset({Channel.MEAS})) as rx_a, \
            open_transport(dialer, run_b, frozenset()) as tx_b, \
            open_transport(dialer, run_a, frozenset()) as tx_a:
        _send_until_received(tx_a, rx_a, Channel.MEAS, _meas(run_a, 0))
        for seq in range(20):
            tx_b.send(Channel.MEAS, _meas(run_b, seq))
        assert _drain(rx_a, 0.4) == []


def test_can_runs_on_distinct_ports_are_isolated():
    s1, s2 = CanSettings(port=free_udp_port()), CanSettings(port=free_udp_port())
    assert s1.port != s2.port
    _isolated([(s1, s1, _run_id("c1")), (s2, s2, _run_id("c2"))])


def test_can_same_port_other_group_leaks_but_run_tag_rejects():
    # Documented quirk: buses bound to one port hear every group joined on it.
    port = free_udp_port()
    run_a, run_b = _run_id("ga"), _run_id("gb")
    with open_transport(CanSettings(channel="ff11::d57", port=port), run_a,
                        frozenset({Channel.MEAS})) as rx_a, \
            open_transport(CanSettings(channel="ff11::d58", port=port), run_b, frozenset()) as tx_b:
        tx_b.send(Channel.MEAS, _meas(run_b, 1))
        got = rx_a.recv(1.0)
        if got is not None:
            with pytest.raises(ForeignRun):
                codec.decode(got.data, codec.run_tag_for(run_a))


# --- exposure -------------------------------------------------------------------------

def effective_loopback(settings: ZenohSettings) -> bool:
    from bus.zenoh_transport import effective_settings

    eff = effective_settings(settings)
    return (eff["multicast_scouting"] is False and eff["gossip_scouting"] is False
            and eff["loopback_only"] is True)


def test_zenoh_effective_settings_are_loopback_only(sockdir):
    from bus.zenoh_transport import effective_settings, zenoh_config

    s = ZenohSettings(listen=(unixsock_endpoint(sockdir, "e"), "tcp/127.0.0.1:7999"),
                      connect=("tcp/[::1]:7998",))
    eff = effective_settings(s)
    assert eff == {
        "mode": "peer",
        "listen": list(s.listen),
        "connect": ["tcp/[::1]:7998"],
        "multicast_scouting": False,
        "gossip_scouting": False,
        "loopback_only": True,
    }
    # Nothing set: still no listener (an unset list would mean tcp/[::]:0).
    eff = effective_settings(ZenohSettings())
    assert eff["listen"] == [] and eff["connect"] == [] and eff["loopback_only"]
    assert json.loads(zenoh_config(ZenohSettings()).get_json("listen/endpoints")) == []
    # Overrides show up, so a test like this one catches them.
    loud = ZenohSettings(extra_json5=(("scouting/multicast/enabled", "true"),))
    assert effective_settings(loud)["multicast_scouting"] is True
    assert not effective_settings(ZenohSettings(listen=("tcp/0.0.0.0:7447",)))["loopback_only"]
    with open_transport(s, _run_id(), frozenset()) as tr:
        assert tr.effective_settings() == effective_settings(s)


_SOCKETS_PROBE = r"""
import ipaddress, json, os, sys, time
from bus.settings import settings_from_dict
from bus.transport import Channel, open_transport

def addr(h):
    raw = bytes.fromhex(h)
    # /proc/net stores each 32-bit word in host (little-endian) order.
    raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(raw))

with open_transport(settings_from_dict(json.loads(sys.argv[1])), "probe", frozenset(Channel)):
    time.sleep(0.5)
    mine = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            mine.add(link[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/net/{proto}") as f:
            for line in f.readlines()[1:]:
                p = line.split()
                if p[9] in mine:
                    host, port = p[1].split(":")
                    found.append([proto, addr(host), int(port, 16), p[3]])
    print(json.dumps(found))
"""


def _inet_sockets_of_a_process_with(settings) -> list:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p))
    out = subprocess.run([sys.executable, "-c", _SOCKETS_PROBE, json.dumps(settings_to_dict(settings))],
                         capture_output=True, text=True, timeout=30, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_zenoh_process_opens_no_network_listener(sockdir):
    # Unix socket only: no inet socket at all.
    assert _inet_sockets_of_a_process_with(ZenohSettings(listen=(unixsock_endpoint(sockdir, "p"),))) == []
    assert _inet_sockets_of_a_process_with(ZenohSettings()) == []
    # tcp on loopback: the only listener is that one.
    from bus.ports import free_tcp_port

    port = free_tcp_port()
    socks = _inet_sockets_of_a_process_with(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    listeners = [s for s in socks if s[0].startswith("tcp") and s[3] == "0A"]
    assert listeners == [["tcp", "127.0.0.1", port, "0A"]]
    assert not [s for s in socks if s[0].startswith("udp")]


def test_zenoh_settings_validation():
    ok = ZenohSettings(listen=["unixsock-stream//tmp/x.sock"], connect=["tcp/127.0.0.1:1"])
    assert ok.listen == ("unixsock-stream//tmp/x.sock",)  # lists become tuples
    for kwargs, setting in [
        (dict(mode="router"), "mode"),
        (dict(listen=("127.0.0.1:7447",)), "listen"),
        (dict(listen=("http/127.0.0.1:80",)), "listen"),
        (dict(connect=("tcp/127.0.0.1",)), "connect"),
        (dict(listen="tcp/127.0.0.1:1"), "listen"),
        (dict(listen=("unixsock-stream/" + "/x" * 60,)), "listen"),
        (dict(key_prefix="a/b"), "key_prefix"),
        (dict(multicast_scouting="no"), "multicast_scouting"),
        (dict(extra_json5=(("only-path",),)), "extra_json5"),
    ]:
        with pytest.raises(TransportConfigError, match=setting):
            ZenohSettings(**kwargs)
    with pytest.raises(TransportConfigError, match="run_id"):
        open_transport(ZenohSettings(), "a/b", ALL)
    with pytest.raises(TransportConfigError, match="extra_json5"):
        from bus.zenoh_transport import zenoh_config

        zenoh_config(ZenohSettings(extra_json5=(("scouting/multicast/enabled", "{{{"),)))


def test_can_settings_refuse_wide_groups_and_hops():
    for kwargs, setting in [
        (dict(channel="ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"), "channel"),  # python-can default
        (dict(channel="ff02::1"), "channel"),
        (dict(channel="ff05::d57"), "channel"),
        (dict(channel="239.74.163.2"), "channel"),
        (dict(channel="not-an-address"), "channel"),
        (dict(hop_limit=1), "hop_limit"),
        (dict(hop_limit=255), "hop_limit"),
        (dict(port=70000), "port"),
        (dict(interface="virtual"), "interface"),
        (dict(fd=False), "fd"),
        (dict(interface="socketcan"), "channel"),  # the ff11 default is no interface name
    ]:
        with pytest.raises(TransportConfigError, match=setting):
            CanSettings(**kwargs)
    assert CanSettings().channel.startswith("ff11:") and CanSettings().hop_limit == 0
    # port 0 = not chosen: refused when opening, not when configuring.
    tr = open_transport(CanSettings(), _run_id(), ALL)
    with pytest.raises(TransportConfigError, match="port"):
        tr.open()
    tr.close()


def _nic_tx_packets() -> int:
    total = 0
    for dev in Path("/sys/class/net").iterdir():
        if dev.name != "lo":
            try:
                total += int((dev / "statistics" / "tx_packets").read_text())
            except OSError:
                pass
    return total


@pytest.mark.skipif(not Path("/sys/class/net").is_dir(), reason="no /sys/class/net")
def test_a_can_endpoint_receive_buffer_holds_a_backlog():
    """The udp_multicast endpoint's receive buffer is the 1 MiB asked for (the kernel reports
    twice what was set), not the ~170 frames of the default, and the recorder's is widened to
    256 MiB (tests/test_socketcan.py checks both on socketcan)."""
    import socket

    from bus.can_transport import _RCVBUF_BYTES

    from recording.recorder import RECORDER_RCVBUF_BYTES, _widen_receive_buffer

    with open_transport(CanSettings(port=free_udp_port()), _run_id(), frozenset({Channel.MEAS})) as tr:
        with socket.fromfd(tr._bus.fileno(), socket.AF_INET6, socket.SOCK_DGRAM) as dup:
            assert dup.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 2 * _RCVBUF_BYTES
        # the recorder's: all it asked for as root (SO_RCVBUFFORCE), else what rmem_max allows
        cap = RECORDER_RCVBUF_BYTES if os.geteuid() == 0 else int(Path("/proc/sys/net/core/rmem_max").read_text())
        assert _widen_receive_buffer(tr) >= 2 * min(RECORDER_RCVBUF_BYTES, cap)


def test_can_udp_multicast_frames_never_reach_a_nic():
    run = _run_id()
    n = 300
    with open_transport(CanSettings(port=free_udp_port()), run, frozenset({Channel.MEAS})) as tr:
        before = _nic_tx_packets()
        for seq in range(n):
            tr.send(Channel.MEAS, _meas(run, seq))
        after = _nic_tx_packets()
        heard = len(_drain(tr, 0.3))
    assert heard == n  # looped back inside the kernel ...
    assert after - before < n // 3  # ... and not sent out (slack for unrelated traffic)


def test_bus_imports_no_backend_and_no_sibling_package():
    code = ("import sys, bus, bus.transport, bus.settings, bus.codec, bus.echo, bus.roundtrip, "
            "bus.ports, bus.dbc; print(json.dumps([m for m in ('zenoh', 'can', 'cantools') "
            "if m in sys.modules]))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p))
    out = subprocess.run([sys.executable, "-c", "import json; " + code], capture_output=True,
                         text=True, timeout=30, env=env, check=True)
    assert json.loads(out.stdout) == []
    for path in (ROOT / "bus").glob("*.py"):
        text = path.read_text()
        for sibling in ("controller", "plant_sim", "dstr"):
            assert f"import {sibling}" not in text and f"from {sibling}" not in text, path


def test_a_udp_multicast_endpoint_drops_other_ids_in_the_kernel():
    """An endpoint subscribed to actuations gets, at its socket, only the actuation id: its
    socket filter drops the other ids (its own frames, looped back, among them) before python-can
    reads them. A datagram of another layout than python-can's (here an integer timestamp) is
    kept, and filtered by id in Python as before; the recorder, which takes every id, has none."""
    import socket

    import can
    from can.interfaces.udp_multicast.utils import pack_message

    from bus.can_transport import _UDP_ID_OFFSET

    s = CanSettings(port=free_udp_port())
    with open_transport(s, _run_id(), frozenset({Channel.ACT})) as rx, open_transport(s, _run_id(), frozenset()) as tx:
        for ch in (Channel.MEAS, Channel.TELE, Channel.END, Channel.ACT):
            tx.send(ch, bytearray(48))
        odd = can.Message(arbitration_id=0x110, data=bytes(7), timestamp=7, is_extended_id=False)
        datagram = pack_message(odd)
        assert datagram[_UDP_ID_OFFSET - 9] != 0xCD  # not the layout the filter reads
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)
            raw.sendto(datagram, (s.channel, s.port))
        got = []
        end = time.monotonic() + 5.0
        while time.monotonic() < end and len(got) < 2:
            m = rx._bus.recv(0.2)  # python-can's own receive: what reached the socket
            if m is not None:
                got.append((m.arbitration_id, len(m.data)))
        assert rx._bus.recv(0.3) is None
    assert got == [(0x120, 48), (0x110, 7)], got
    with open_transport(s, _run_id(), frozenset(Channel)) as everything, open_transport(s, _run_id(), frozenset()) as tx:
        for ch in Channel:
            tx.send(ch, bytearray(48))
        ids = []
        end = time.monotonic() + 5.0
        while time.monotonic() < end and len(ids) < 4:
            m = everything._bus.recv(0.2)
            if m is not None:
                ids.append(m.arbitration_id)
    assert ids == [0x110, 0x120, 0x130, 0x140], ids  # every id reaches a recorder


def _send_raw(s: CanSettings, datagram: bytes, n: int = 1) -> None:
    """Send ``datagram`` ``n`` times to the run's group, as another program on the host might."""
    import socket

    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as raw:
        raw.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)
        for _ in range(n):
            raw.sendto(datagram, (s.channel, s.port))


def test_a_udp_multicast_endpoint_reads_frames_itself_and_names_a_datagram_that_is_not_one():
    """Endpoints read their socket and unpack python-can's map themselves: the frame, its channel
    and a receive time come through as python-can would give them; a datagram on the group that is
    not a python-can message stops the receive with a TransportError that says what it was."""
    s = CanSettings(port=free_udp_port())
    with open_transport(s, _run_id(), frozenset(Channel)) as rx, open_transport(s, _run_id(), frozenset()) as tx:
        frame = bytes(range(48))
        t0 = time.time_ns()
        tx.send(Channel.TELE, frame)
        got = rx.recv(5.0)
        assert got is not None and got.channel is Channel.TELE and got.data == frame
        assert t0 <= got.recv_ns <= time.time_ns()
        import msgpack

        for bad in (b"\x00not msgpack of a message",
                    msgpack.packb({"arbitration_id": [0x130], "is_extended_id": False, "data": b""}),
                    msgpack.packb({"arbitration_id": 0x130, "is_extended_id": False, "data": None})):
            _send_raw(s, bad)
            with pytest.raises(TransportError, match="not a python-can message"):
                rx.recv(5.0)
        assert rx.recv(0.0) is None  # nothing else was queued; a poll returns at once


def test_a_udp_multicast_wait_ends_on_time_while_frames_of_other_ids_stream_in():
    """An endpoint that takes every channel has no socket filter, so frames of a foreign id reach
    it and are skipped in Python; a stream of them must not hold a wait long past its timeout (at
    the deadline the socket is drained of what it holds, and None then means nothing of ours is
    queued), and a poll (timeout 0) drains them and returns None. The bound is the wait's own
    timeout plus the time a drain of the stream takes, measured here."""
    import can
    from can.interfaces.udp_multicast.utils import pack_message

    s = CanSettings(port=free_udp_port())
    foreign = pack_message(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))
    stop = threading.Event()

    def stream() -> None:
        while not stop.is_set():
            _send_raw(s, foreign, 50)
            time.sleep(0.001)

    with open_transport(s, _run_id(), frozenset(Channel)) as rx:
        sender = threading.Thread(target=stream, daemon=True)
        sender.start()
        try:
            time.sleep(0.1)
            t0 = time.monotonic()
            assert rx.recv(0.0) is None  # a poll drains what is queued: all of it foreign
            drain_s = time.monotonic() - t0
            timeout = 0.3
            t0 = time.monotonic()
            assert rx.recv(timeout) is None
            waited = time.monotonic() - t0
        finally:
            stop.set()
            sender.join(5.0)
    assert timeout <= waited <= timeout + drain_s + 1.0, (waited, drain_s)
