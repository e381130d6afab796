"""Wire codec: layout, validation order, DBC agreement, fuzzing."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus import codec
from bus.canids import ACTUATION_ID, CAN_ID_BY_KIND, END_ID, MEASUREMENT_ID, TELEMETRY_ID
from bus.codec import Actuation, End, Kind, Measurement, Telemetry
from bus.dbc import load_dbc
from bus.errors import (
    BadLength,
    BadVersion,
    CodecError,
    ForeignRun,
    NonFinite,
    UnknownKind,
)

TAG = codec.run_tag_for("run-1")

SAMPLES = [
    Measurement(seq=7, send_ns=1_700_000_000_123_456_789, run_tag=TAG, t=0.01, x1=1.5, x2=-2.25,
                u_applied=0.125),
    Actuation(seq=2**32 - 1, send_ns=-1, run_tag=TAG, t=1e300, u=-0.0, meas_recv_ns=2**63 - 1,
              step_ns=-(2**63)),
    Telemetry(seq=0, send_ns=0, run_tag=0xFFFF, r=5e-324, xm1=-1.7976931348623157e308,
              xm2=math.pi, th1=-1e-17, th2=2.0**-1074, thr=123456.789),
    End(seq=99, send_ns=42, run_tag=1, status=-3),
]


def _fields(msg):
    return [getattr(msg, f) for f in msg.__slots__]


def _same(a, b) -> bool:
    """Bit-exact equality (distinguishes -0.0 from 0.0)."""
    return type(a) is type(b) and all(
        struct.pack("<d", x) == struct.pack("<d", y) if isinstance(x, float) else x == y
        for x, y in zip(_fields(a), _fields(b))
    )


def _frame(kind=Kind.MEASUREMENT, version=codec.VERSION, tag=TAG, length=None) -> bytearray:
    """A valid frame of ``kind`` with the header patched."""
    sample = next(m for m in SAMPLES if codec._KIND_OF[type(m)] is kind)
    data = bytearray(codec.encode(sample))
    data[0], data[1] = int(kind), version
    data[2:4] = struct.pack("<H", tag)
    if length is not None:
        data = (data + bytes(80))[:length]
    return data


# --- layout ------------------------------------------------------------------

def test_header_and_frame_sizes():
    assert codec.HEADER.format == "<BBHIq" and codec.HEADER_SIZE == 16
    assert codec.FRAME_SIZE == {Kind.MEASUREMENT: 48, Kind.ACTUATION: 48, Kind.TELEMETRY: 64,
                                Kind.END: 24}
    assert [int(k) for k in Kind] == [1, 2, 3, 4]
    for kind, size in codec.FRAME_SIZE.items():
        assert size <= 64 and size in codec.CAN_FD_LENGTHS, kind


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_roundtrip_every_kind(msg):
    data = codec.encode(msg)
    assert len(data) == codec.FRAME_SIZE[codec._KIND_OF[type(msg)]]
    assert _same(codec.decode(data), msg)
    assert _same(codec.decode(data, run_tag=msg.run_tag), msg)
    assert _same(codec.decode(bytearray(data)), msg)
    assert _same(codec.decode(memoryview(data)), msg)


def test_exact_wire_bytes_of_a_measurement():
    m = Measurement(seq=5, send_ns=10, run_tag=0x1234, t=0.5, x1=1.0, x2=2.0, u_applied=3.0)
    assert codec.encode(m) == struct.pack("<BBHIqdddd", 1, 1, 0x1234, 5, 10, 0.5, 1.0, 2.0, 3.0)


def test_pack_into_matches_encode_at_offset():
    buf = bytearray(7 + 64)
    m, a, t, e = SAMPLES
    codec.pack_measurement_into(buf, 7, m.run_tag, m.seq, m.send_ns, m.t, m.x1, m.x2, m.u_applied)
    assert buf[7:55] == codec.encode(m)
    codec.pack_actuation_into(buf, 7, a.run_tag, a.seq, a.send_ns, a.t, a.u, a.meas_recv_ns,
                              a.step_ns)
    assert buf[7:55] == codec.encode(a)
    codec.pack_telemetry_into(buf, 7, t.run_tag, t.seq, t.send_ns, t.r, t.xm1, t.xm2, t.th1,
                              t.th2, t.thr)
    assert buf[7:71] == codec.encode(t)
    codec.pack_end_into(buf, 7, e.run_tag, e.seq, e.send_ns, e.status)
    assert buf[7:31] == codec.encode(e)


def test_pack_and_encode_refuse_bad_values():
    buf = bytearray(64)
    with pytest.raises(NonFinite):
        codec.pack_measurement_into(buf, 0, 1, 0, 0, 0.0, math.nan, 0.0, 0.0)
    with pytest.raises(NonFinite):
        codec.encode(Telemetry(0, 0, 1, 0.0, 0.0, 0.0, 0.0, math.inf, 0.0))
    with pytest.raises(CodecError):
        codec.pack_end_into(buf, 0, 1, 2**32, 0, 0)  # seq is u32
    with pytest.raises(CodecError):
        codec.pack_end_into(bytearray(10), 0, 1, 0, 0, 0)  # buffer too small
    with pytest.raises(CodecError):
        codec.encode("not a message")


def test_messages_are_frozen_slotted():
    m = SAMPLES[0]
    with pytest.raises(AttributeError):
        m.seq = 1
    assert not hasattr(m, "__dict__")


# --- validation ----------------------------------------------------------------

@pytest.mark.parametrize("length", [0, 1, 15])
def test_shorter_than_header_is_bad_length(length):
    with pytest.raises(BadLength):
        codec.decode(bytes(length))


@pytest.mark.parametrize("kind", list(Kind))
@pytest.mark.parametrize("delta", [-1, 1, -8])
def test_wrong_length_for_kind_is_bad_length(kind, delta):
    size = codec.FRAME_SIZE[kind]
    with pytest.raises(BadLength):
        codec.decode(_frame(kind, length=size + delta))


def test_bad_version_and_unknown_kind():
    with pytest.raises(BadVersion):
        codec.decode(_frame(version=2))
    with pytest.raises(BadVersion):
        codec.decode(_frame(version=0))
    for kind in (0, 5, 255):
        data = _frame()
        data[0] = kind
        with pytest.raises(UnknownKind):
            codec.decode(data)


def test_foreign_run():
    with pytest.raises(ForeignRun):
        codec.decode(_frame(tag=TAG ^ 1), run_tag=TAG)
    assert codec.decode(_frame(tag=TAG ^ 1)).run_tag == TAG ^ 1  # no expectation, no check


@pytest.mark.parametrize("kind", [Kind.MEASUREMENT, Kind.ACTUATION, Kind.TELEMETRY])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_every_float_field_is_checked(kind, bad):
    nfloats = {Kind.MEASUREMENT: 4, Kind.ACTUATION: 2, Kind.TELEMETRY: 6}[kind]
    for i in range(nfloats):
        data = _frame(kind)
        struct.pack_into("<d", data, 16 + 8 * i, bad)
        with pytest.raises(NonFinite):
            codec.decode(data)


def test_validation_order():
    # Short beats everything.
    with pytest.raises(BadLength):
        codec.decode(bytes([9, 9]))
    # Version before kind.
    data = _frame(version=7)
    data[0] = 99
    with pytest.raises(BadVersion):
        codec.decode(data)
    # Kind before exact length: 16 bytes with an unknown kind.
    data = _frame(length=16)
    data[0] = 99
    with pytest.raises(UnknownKind):
        codec.decode(data)
    # Exact length before run tag.
    with pytest.raises(BadLength):
        codec.decode(_frame(tag=TAG ^ 1, length=47), run_tag=TAG)
    # Run tag before finiteness.
    data = _frame(tag=TAG ^ 1)
    struct.pack_into("<d", data, 16, math.nan)
    with pytest.raises(ForeignRun):
        codec.decode(data, run_tag=TAG)


def test_kind_names():
    assert [c.kind_name for c in (BadLength, UnknownKind, BadVersion, NonFinite, ForeignRun)] == [
        "bad_length", "unknown_kind", "bad_version", "non_finite", "foreign_run"]
    assert all(issubclass(c, CodecError) for c in (BadLength, UnknownKind, BadVersion, NonFinite,
                                                    ForeignRun))


@pytest.mark.parametrize("unpack, kind, other, fields, bad_at, bad_value", [
    (codec.unpack_measurement, Kind.MEASUREMENT, Kind.ACTUATION, ("seq", "send_ns", "t", "x1", "x2", "u_applied"),
     40, math.inf),
    # a valid measurement has an actuation's length: still not an actuation
    (codec.unpack_actuation, Kind.ACTUATION, Kind.MEASUREMENT, ("seq", "send_ns", "t", "u", "meas_recv_ns", "step_ns"),
     24, math.nan),  # u
])
def test_unpack_fast_path_and_errors(unpack, kind, other, fields, bad_at, bad_value):
    m = next(s for s in SAMPLES if codec._KIND_OF[type(s)] is kind)
    data = codec.encode(m)
    assert unpack(data, TAG) == tuple(getattr(m, f) for f in fields)
    assert unpack(data, None)[0] == m.seq
    with pytest.raises(ForeignRun):
        unpack(data, TAG ^ 1)
    with pytest.raises(BadLength):
        unpack(data[:20], TAG)
    with pytest.raises(BadVersion):
        unpack(_frame(kind, version=3), TAG)
    bad = bytearray(data)
    struct.pack_into("<d", bad, bad_at, bad_value)
    with pytest.raises(NonFinite):
        unpack(bad, TAG)
    # A valid frame of another kind is not this kind.
    with pytest.raises(UnknownKind):
        unpack(_frame(other), TAG)
    with pytest.raises(UnknownKind):
        unpack(_frame(Kind.END), TAG)


def test_run_tag_for_is_stable_and_nonzero():
    assert codec.run_tag_for("run-1") == codec.run_tag_for("run-1")
    for fmt in ("run-{}", "sweep-{:04d}", "r{:06d}"):
        tags = {codec.run_tag_for(fmt.format(i)) for i in range(5000)}
        assert 0 not in tags and all(0 < t <= 0xFFFF for t in tags)
        assert len(tags) == 5000  # numbered runs of a sweep never share a tag
    tags = {codec.run_tag_for(f"2026-01-01T00:00:00-{i}") for i in range(5000)}
    assert len(tags) > 4700  # otherwise about as spread as a random 16-bit hash
    # Pinned value: a change here breaks decoding of recorded runs.
    assert codec.run_tag_for("abc") == 0x41C2


# --- DBC -------------------------------------------------------------------------

def test_can_ids():
    assert (MEASUREMENT_ID, ACTUATION_ID, TELEMETRY_ID, END_ID) == (0x110, 0x120, 0x130, 0x140)
    assert CAN_ID_BY_KIND[Kind.TELEMETRY] == 0x130


def test_dbc_describes_every_frame():
    db = load_dbc()
    for kind, frame_id in CAN_ID_BY_KIND.items():
        msg = db.get_message_by_frame_id(frame_id)
        assert msg.name == kind.name and msg.length == codec.FRAME_SIZE[kind]
        assert msg.is_fd and not msg.is_extended_frame
        cls = codec._CLASSES[kind]
        assert {s.name for s in msg.signals} == {"kind", "version", *cls.__slots__}
        for s in msg.signals:
            assert s.byte_order == "little_endian"
        sig = {s.name: s for s in msg.signals}
        assert (sig["kind"].length, sig["version"].length, sig["run_tag"].length,
                sig["seq"].length) == (8, 8, 16, 32)
        assert not any(sig[n].is_signed for n in ("kind", "version", "run_tag", "seq"))
        assert sig["send_ns"].length == 64 and sig["send_ns"].is_signed
        assert not sig["send_ns"].is_float


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_cantools_decodes_what_codec_encodes(msg):
    db = load_dbc()
    kind = codec._KIND_OF[type(msg)]
    decoded = db.decode_message(CAN_ID_BY_KIND[kind], codec.encode(msg), decode_choices=False,
                                scaling=False)
    assert decoded["kind"] == int(kind) and decoded["version"] == codec.VERSION
    for name in msg.__slots__:
        want, got = getattr(msg, name), decoded[name]
        if isinstance(want, float):
            assert struct.pack("<d", got) == struct.pack("<d", want), name  # bit-exact
        else:
            assert got == want, name
    # Float signals are doubles, int payload fields are not.
    sig = {s.name: s for s in db.get_message_by_frame_id(CAN_ID_BY_KIND[kind]).signals}
    for name in msg.__slots__:
        assert sig[name].is_float == isinstance(getattr(msg, name), float), name


def test_cantools_encode_matches_codec():
    db = load_dbc()
    m = SAMPLES[0]
    values = {"kind": 1, "version": 1, **{n: getattr(m, n) for n in m.__slots__}}
    assert db.encode_message(MEASUREMENT_ID, values, scaling=False) == codec.encode(m)


# --- fuzzing -----------------------------------------------------------------------

def _steer(b: bytes) -> bytes:
    """Turn some random strings into near-valid frames to reach the deep checks.

    First byte >= 128: kind = low 3 bits, version = 1; >= 192 also resizes
    to the kind's exact length (random payload: NaNs, foreign tags, ...).
    """
    if len(b) < 2 or b[0] < 128:
        return b
    kind = b[0] & 7
    out = bytes([kind, codec.VERSION]) + b[2:]
    if b[0] >= 192 and kind in codec.FRAME_SIZE:
        size = codec.FRAME_SIZE[Kind(kind)]
        out = (out * (size // len(out) + 1))[:size]
    return out


@settings(max_examples=3000, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=80).map(_steer))
def test_decode_never_raises_anything_but_codec_errors(data):
    for tag in (None, TAG):
        try:
            msg = codec.decode(data, run_tag=tag)
        except CodecError:
            pass
        else:
            # Whatever decodes re-encodes to the same bytes: no garbage gets through.
            assert codec.encode(msg) == data
        for unpack in (codec.unpack_measurement, codec.unpack_actuation):
            try:
                unpack(data, tag)
            except CodecError:
                pass
