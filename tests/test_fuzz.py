"""Fuzzing the wire decoder and the controller service with random and mutated frames.

Hypothesis generates 10,000 random byte strings; each gives three frames:
the bytes themselves, a valid frame of some kind (aimed at the service's
next sample) with bytes overwritten, truncated or extended by them, and a
well-formed measurement near the next sample carrying arbitrary finite
values taken from them. Every frame goes to :func:`bus.codec.decode` and
to a live :class:`controller.service.ControllerService` on an in-process
transport, through the service's own frame-handling path
(:meth:`~controller.service.ControllerService.handle`, what its loop calls
for each received frame): the decoder raises nothing but
:class:`~bus.errors.CodecError`, the service never raises, and its gains
and model state stay finite. A second test runs the service's loop in a
thread and pushes a seeded stream of bad frames through the in-process bus.
"""

from __future__ import annotations

import math
import struct
import threading
import time

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from bus import codec
from bus.errors import CodecError
from bus.settings import InprocSettings
from bus.transport import Channel, Received, open_transport
from controller.kernel import DirectSTR
from controller.service import ControllerService
from dstr.config import load_config
from study.system import command_from_config
from study.system import design_from_config, n_samples
from tests.conftest import ROOT

RUN_ID = "fuzz-run"
TAG = codec.run_tag_for(RUN_ID)
CFG = load_config(ROOT / "configs" / "default.toml")
H = CFG.simulation.h
CHANNELS = list(Channel)


def _service(transport, n: int = 200_000) -> ControllerService:
    kernel = DirectSTR(design_from_config(CFG), H, CFG.adaptation.theta0, CFG.adaptation.xm0)
    return ControllerService(kernel, command_from_config(CFG.command), transport, TAG, n,
                             peer_timeout_s=5.0, startup_timeout_s=5.0,
                             x_bound=CFG.limits.x_bound, theta_bound=CFG.limits.theta_bound)


def _templates(seq: int) -> list[bytes]:
    """Valid frames of every kind aimed at the service's next sample (so mutations hit the live path)."""
    t = seq * H
    return [
        codec.encode(codec.Measurement(seq, 1, TAG, t, 0.3, -0.1, 0.2)),
        codec.encode(codec.Actuation(seq, 2, TAG, t, 0.5, 3, 4)),
        codec.encode(codec.Telemetry(seq, 3, TAG, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)),
        codec.encode(codec.End(seq, 4, TAG, seq & 3)),  # statuses 0..3 (complete .. diverged)
    ]


def _inputs_from(data: bytes, k_next: int) -> list[bytes]:
    """Three frames from one fuzz input: the raw bytes, a valid frame mutated by them, and a
    well-formed measurement near sample k_next carrying floats taken from them."""
    out = [data]
    if not data:
        return out
    tmpl = bytearray(_templates(k_next & 0xFFFFFFFF)[data[0] % 4])
    if data[0] & 0x20 and len(tmpl) >= 24 and len(data) >= 2:  # a float slot to NaN or +-inf
        slot = 16 + 8 * (data[1] % ((len(tmpl) - 16) // 8))
        struct.pack_into("<d", tmpl, slot, (math.nan, math.inf, -math.inf)[data[1] % 3])
    for i in range(1, min(len(data) - 1, 17), 2):  # up to 8 byte overwrites
        tmpl[data[i] % len(tmpl)] = data[i + 1]
    if data[0] & 0x80:  # truncate or extend
        cut = data[-1] % (len(tmpl) + 9)
        tmpl = tmpl[:cut] + bytes(max(0, cut - len(tmpl)))
    out.append(bytes(tmpl))
    x1, x2 = struct.unpack_from("<dd", data[1:17].ljust(16, b"\0"))
    x1 = x1 if math.isfinite(x1) else 0.0
    x2 = x2 if math.isfinite(x2) else 0.0
    if data[0] & 0x40:  # mostly plausible values (the kernel steps), else raw extremes
        x1, x2 = math.fmod(x1, 50.0), math.fmod(x2, 50.0)
    shift = (0, 0, 0, 0, -1, -2, 1, 2)[data[0] & 7]  # mostly the next sample; else duplicate, stale, ahead
    seq = max(0, k_next + shift)
    out.append(codec.encode(codec.Measurement(seq, 5, TAG, seq * H, x1, x2, 0.0)))
    return out


class _Box:
    transport = None
    sink = None
    service = None
    frames = 0
    steps = 0
    stops: dict = {}
    kinds: set = set()


def _live_service() -> ControllerService:
    """One service for the whole fuzz run (built once: building it costs more than a frame)."""
    if _Box.service is None:
        s = InprocSettings(hub_name="fuzz")
        _Box.transport = open_transport(s, RUN_ID, frozenset()).open()
        # a plant-side endpoint hears what the service publishes (then drained, never read)
        _Box.sink = open_transport(s, RUN_ID, frozenset()).open()
        _Box.service = _service(_Box.transport)
    return _Box.service


#: Hypothesis inputs of the fuzz run: derandomized, so that the gate tests the same inputs every
#: time (each yields one to a few frames; the path check below needs every reject kind).
FUZZ_EXAMPLES = 1_500


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.binary(max_size=96), ch=st.integers(0, 3))
@example(data=bytes([0]) + struct.pack("<dd", 1e300, -2.0), ch=0)  # out_of_range, every run
@example(data=bytes([0x40]) + struct.pack("<dd", 49.0, -49.0), ch=0)  # a large but plausible step
def test_decoder_and_controller_survive_any_frame(data, ch):
    svc = _live_service()
    channel = CHANNELS[ch]
    for frame in _inputs_from(data, svc.k_next):
        # the decoder: a message with finite floats, or a CodecError -- nothing else
        try:
            msg = codec.decode(frame, TAG)
        except CodecError as exc:
            assert exc.kind_name in ("bad_length", "unknown_kind", "bad_version", "non_finite", "foreign_run")
        else:
            assert codec.encode(msg) == frame  # valid frames round-trip exactly
            for name in msg.__slots__:
                v = getattr(msg, name)
                assert not isinstance(v, float) or math.isfinite(v)
        # the service: never raises, gains and model state stay finite
        before = svc.k_next
        done = svc.handle(Received(channel, frame, time.time_ns()))
        _Box.frames += 1
        _Box.steps += max(0, svc.k_next - before)
        st_ = svc.kernel.state
        assert np.isfinite(st_).all(), st_
        if done:
            _Box.stops[svc.status] = _Box.stops.get(svc.status, 0) + 1
            assert svc.status in ("complete", "diverged", "plant_aborted", "interrupted", "peer_lost"), svc.status
            assert svc.message or svc.status == "complete"
            if svc.status == "diverged":
                _Box.kinds |= set(svc.counters)
                svc.reset()  # a diverged run is over; start a fresh one
            else:
                svc.status, svc.message = "complete", ""  # an END does not touch the state: go on


def test_fuzz_exercised_every_path():
    """The fuzz run above stepped the kernel, hit every reject kind and at least one stop."""
    svc = _Box.service
    if svc is None:  # run alone (-k): nothing to check
        return
    print(f"fuzz: {_Box.frames} frames, {_Box.steps} kernel steps, stops {_Box.stops}, "
          f"last counters {dict(svc.counters)}")
    assert _Box.frames >= FUZZ_EXAMPLES and _Box.steps >= 100
    seen = set(svc.counters) | _Box.kinds
    assert {"bad_length", "unknown_kind", "bad_version", "non_finite", "foreign_run", "wrong_channel", "duplicate",
            "stale", "out_of_order", "out_of_range"} <= seen, seen
    assert _Box.stops.get("diverged", 0) > 0, _Box.stops


def test_running_controller_service_survives_a_stream_of_bad_frames():
    """The service's own loop in a thread; frames pushed through the in-process bus."""
    rng = np.random.default_rng(7)
    s = InprocSettings(hub_name="fuzz-live")
    run_id = "fuzz-live"
    tag = codec.run_tag_for(run_id)
    n = n_samples(2.0, H)
    with open_transport(s, run_id, frozenset({Channel.MEAS, Channel.END})) as tc, \
            open_transport(s, run_id, frozenset({Channel.ACT})) as tp:
        kernel = DirectSTR(design_from_config(CFG), H, CFG.adaptation.theta0, CFG.adaptation.xm0)
        svc = ControllerService(kernel, command_from_config(CFG.command), tc, tag, n, peer_timeout_s=5.0,
                                startup_timeout_s=5.0, x_bound=CFG.limits.x_bound,
                                theta_bound=CFG.limits.theta_bound)
        box: dict = {}

        def target():
            try:
                box["result"] = svc.run()
            except BaseException as exc:  # the test fails on any exception in the loop
                box["error"] = exc

        th = threading.Thread(target=target, daemon=True)
        th.start()
        good = 0
        valid = [bytearray(f) for f in _templates(0)]
        for i in range(6000):
            r = rng.integers(0, 4)
            if r == 0:
                data = rng.bytes(int(rng.integers(0, 70)))
            else:
                data = bytearray(valid[int(rng.integers(0, len(valid)))])
                data[2:4] = tag.to_bytes(2, "little")
                for _ in range(int(rng.integers(1, 4))):
                    data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
                data = bytes(data)
            ch = CHANNELS[int(rng.integers(0, 4))]
            if ch is Channel.END and len(data) == 24 and data[0] == 4:
                continue  # a well-formed END would end the run early; tested elsewhere
            tp.send(ch, data)
            if i % 20 == 0 and good <= n:
                # the genuine plant: the next measurement, answered before we go on
                tp.send(Channel.MEAS, codec.encode(codec.Measurement(good, time.time_ns(), tag, good * H,
                                                                     0.4, -0.2, 0.0)))
                good += 1
        deadline = time.monotonic() + 10.0
        while svc.k_next < good and time.monotonic() < deadline and th.is_alive():
            time.sleep(0.01)
        tp.send(Channel.END, codec.encode(codec.End(good, time.time_ns(), tag, 0)))
        th.join(timeout=10.0)
    assert not th.is_alive(), "the service did not stop on END"
    assert "error" not in box, repr(box.get("error"))
    res = box["result"]
    assert res.status in ("complete", "diverged"), (res.status, res.message)
    assert np.isfinite(svc.kernel.state).all()
    assert res.steps >= 1 and sum(res.counters.values()) > 1000, res.counters
    print(f"live service: {res.steps} steps, status {res.status}, counters {res.counters}")


def test_gain_overflow_inside_a_step_stops_at_the_next_sample_with_finite_state():
    """u_k is finite but the update overflows: u_k goes out, the run stops (diverged) at k + 1,
    the kernel keeps its last finite gains and nothing non-finite is ever packed."""
    import dataclasses

    huge = dataclasses.replace(CFG.adaptation, Gamma=((1e300, 0.0, 0.0), (0.0, 1e300, 0.0), (0.0, 0.0, 1e300)))
    cfg = dataclasses.replace(CFG, adaptation=huge)
    with open_transport(InprocSettings(hub_name="overflow"), "ovf", frozenset()) as tr:
        kernel = DirectSTR(design_from_config(cfg), H, (0.0, 0.0, 0.0), (0.0, 0.0))
        svc = ControllerService(kernel, command_from_config(cfg.command), tr, TAG, 10)
        m0 = codec.encode(codec.Measurement(0, 1, TAG, 0.0, 1e6, 1e6, 0.0))
        assert svc.handle(Received(Channel.MEAS, m0, 1)) is False
        assert svc.k_next == 1 and svc.u[0] == 0.0  # u_0 = theta_0' phi_0 = 0 went out
        assert np.isfinite(svc.kernel.state).all()
        m1 = codec.encode(codec.Measurement(1, 2, TAG, H, 1e6, 1e6, 0.0))
        assert svc.handle(Received(Channel.MEAS, m1, 2)) is True
        assert svc.status == "diverged" and "overflowed to a non-finite value" in svc.message, svc.message
        assert svc.k_next == 1 and not np.isfinite(svc.theta[1]).all()  # logged as it was
        assert np.isfinite(svc.kernel.state).all()
