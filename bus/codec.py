"""The one wire codec shared by every transport.

Layout: :mod:`bus.layout` (the one definition; do not change it without bumping
:data:`VERSION`).

``send_ns`` is the sender's :func:`time.time_ns` at send (ns since the
epoch).  Every frame size is a valid CAN FD payload length, so the same
bytes travel unchanged over Zenoh, CAN FD or the in-process hub.

:func:`decode` validates, in this order: length >= 16 (:class:`BadLength`),
version (:class:`BadVersion`), kind (:class:`UnknownKind`), exact length
for the kind (:class:`BadLength`), run tag (:class:`ForeignRun`), finite
floats (:class:`NonFinite`).  It never returns a half-valid message.
"""

from __future__ import annotations

import enum
import math
import struct
import zlib
from dataclasses import dataclass
from typing import Union

from bus import layout
from bus.errors import (
    BadLength,
    BadVersion,
    CodecError,
    ForeignRun,
    NonFinite,
    UnknownKind,
)

__all__ = [
    "VERSION",
    "HEADER",
    "HEADER_SIZE",
    "Kind",
    "MEASUREMENT_STRUCT",
    "ACTUATION_STRUCT",
    "TELEMETRY_STRUCT",
    "END_STRUCT",
    "FRAME_SIZE",
    "CAN_FD_LENGTHS",
    "Measurement",
    "Actuation",
    "Telemetry",
    "End",
    "Message",
    "encode",
    "decode",
    "pack_measurement_into",
    "pack_actuation_into",
    "pack_telemetry_into",
    "pack_end_into",
    "unpack_measurement",
    "unpack_actuation",
    "run_tag_for",
]

#: Wire format version carried in every header.
VERSION = layout.VERSION

#: Header alone: kind, version, run_tag, seq, send_ns.
HEADER = struct.Struct("<" + layout.HEADER_FMT)
#: Header size in bytes.
HEADER_SIZE = HEADER.size


class Kind(enum.IntEnum):
    """Frame kind, the first header byte."""

    MEASUREMENT = layout.KIND_MEAS
    ACTUATION = layout.KIND_ACT
    TELEMETRY = layout.KIND_TELE
    END = layout.KIND_END


# One Struct per kind covering header + payload, so packing is one call.
MEASUREMENT_STRUCT = struct.Struct(layout.frame_format(layout.MEAS_FIELDS))
ACTUATION_STRUCT = struct.Struct(layout.frame_format(layout.ACT_FIELDS))
TELEMETRY_STRUCT = struct.Struct(layout.frame_format(layout.TELE_FIELDS))
END_STRUCT = struct.Struct(layout.frame_format(layout.END_FIELDS))
assert (HEADER.size, MEASUREMENT_STRUCT.size, ACTUATION_STRUCT.size, TELEMETRY_STRUCT.size, END_STRUCT.size) == (
    layout.HEADER_SIZE, layout.MEAS_SIZE, layout.ACT_SIZE, layout.TELE_SIZE, layout.END_SIZE)

_STRUCTS: dict[int, struct.Struct] = {
    Kind.MEASUREMENT: MEASUREMENT_STRUCT,
    Kind.ACTUATION: ACTUATION_STRUCT,
    Kind.TELEMETRY: TELEMETRY_STRUCT,
    Kind.END: END_STRUCT,
}

#: Frame size in bytes for every kind.
FRAME_SIZE: dict[Kind, int] = {Kind(k): s.size for k, s in _STRUCTS.items()}

#: Payload lengths a CAN FD frame can carry.
CAN_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))

# Index of the first float field and number of float fields per kind
# in the unpacked tuple (the header takes indices 0..4).
_FLOAT_SLICE: dict[int, slice] = {
    Kind.MEASUREMENT: slice(5, 9),
    Kind.ACTUATION: slice(5, 7),
    Kind.TELEMETRY: slice(5, 11),
    Kind.END: slice(5, 5),
}

_KIND_MEAS = int(Kind.MEASUREMENT)
_MEAS_SIZE = MEASUREMENT_STRUCT.size
_KIND_ACT = int(Kind.ACTUATION)
_ACT_SIZE = ACTUATION_STRUCT.size
_isfinite = math.isfinite


@dataclass(frozen=True, slots=True)
class Measurement:
    """Plant state sample, plant -> controller.

    Parameters
    ----------
    seq : int
        Sample number (u32).
    send_ns : int
        Sender's ``time.time_ns()`` at send [ns since the epoch].
    run_tag : int
        16-bit tag of the run (see :func:`run_tag_for`).
    t : float
        Simulation time of the sample [s].
    x1, x2 : float
        Plant state.
    u_applied : float
        Input acting on the plant at ``t``.
    """

    seq: int
    send_ns: int
    run_tag: int
    t: float
    x1: float
    x2: float
    u_applied: float


@dataclass(frozen=True, slots=True)
class Actuation:
    """Control input, controller -> plant.

    Parameters
    ----------
    seq : int
        Sequence number of the measurement this answers (u32).
    send_ns : int
        Sender's ``time.time_ns()`` at send [ns since the epoch].
    run_tag : int
        16-bit run tag.
    t : float
        Simulation time of the measurement answered [s].
    u : float
        New control input.
    meas_recv_ns : int
        Controller's receive time of measurement ``seq`` [ns since the epoch].
    step_ns : int
        Controller kernel compute time [ns].
    """

    seq: int
    send_ns: int
    run_tag: int
    t: float
    u: float
    meas_recv_ns: int
    step_ns: int


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Controller internals at sample ``seq``, controller -> anyone.

    Parameters
    ----------
    seq : int
        Sample number (u32).
    send_ns : int
        Sender's ``time.time_ns()`` at send [ns since the epoch].
    run_tag : int
        16-bit run tag.
    r : float
        Reference input.
    xm1, xm2 : float
        Reference-model state.
    th1, th2, thr : float
        Adaptive gains before this sample's update.
    """

    seq: int
    send_ns: int
    run_tag: int
    r: float
    xm1: float
    xm2: float
    th1: float
    th2: float
    thr: float


@dataclass(frozen=True, slots=True)
class End:
    """Run finished or aborted, plant -> controller.

    Parameters
    ----------
    seq : int
        Last sample number sent (u32).
    send_ns : int
        Sender's ``time.time_ns()`` at send [ns since the epoch].
    run_tag : int
        16-bit run tag.
    status : int
        0 when the run completed, a nonzero abort code otherwise.
    """

    seq: int
    send_ns: int
    run_tag: int
    status: int


Message = Union[Measurement, Actuation, Telemetry, End]

_CLASSES: dict[int, type] = {
    Kind.MEASUREMENT: Measurement,
    Kind.ACTUATION: Actuation,
    Kind.TELEMETRY: Telemetry,
    Kind.END: End,
}
_KIND_OF: dict[type, Kind] = {cls: Kind(k) for k, cls in _CLASSES.items()}


def _check_finite(values: tuple) -> None:
    for v in values:
        if not _isfinite(v):
            raise NonFinite(f"non-finite float field: {v!r}")


def _pack_into(st: struct.Struct, buf, offset: int, values: tuple, floats: slice) -> None:
    _check_finite(values[floats])
    try:
        st.pack_into(buf, offset, *values)
    except struct.error as exc:
        raise CodecError(f"cannot pack frame: {exc}") from exc


def pack_measurement_into(
    buf, offset: int, run_tag: int, seq: int, send_ns: int,
    t: float, x1: float, x2: float, u_applied: float,
) -> None:
    """Pack a MEASUREMENT frame (48 B) into ``buf`` at ``offset``.

    Parameters
    ----------
    buf : bytearray or writable memoryview
        Destination, at least ``offset + 48`` bytes.
    offset : int
        Byte offset in ``buf``.
    run_tag, seq, send_ns : int
        Header fields (u16, u32, i64 [ns since the epoch]).
    t : float
        Sample time [s].
    x1, x2, u_applied : float
        Plant state and the input acting at ``t``.

    Raises
    ------
    NonFinite
        If a float is NaN or infinite.
    CodecError
        If an integer is out of range or ``buf`` is too small.
    """
    _pack_into(MEASUREMENT_STRUCT, buf, offset,
               (_KIND_MEAS, VERSION, run_tag, seq, send_ns, t, x1, x2, u_applied),
               _FLOAT_SLICE[Kind.MEASUREMENT])


def pack_actuation_into(
    buf, offset: int, run_tag: int, seq: int, send_ns: int,
    t: float, u: float, meas_recv_ns: int, step_ns: int,
) -> None:
    """Pack an ACTUATION frame (48 B) into ``buf`` at ``offset``.

    Parameters
    ----------
    buf : bytearray or writable memoryview
        Destination, at least ``offset + 48`` bytes.
    offset : int
        Byte offset in ``buf``.
    run_tag, seq, send_ns : int
        Header fields (u16, u32, i64 [ns since the epoch]).
    t : float
        Time of the measurement answered [s].
    u : float
        Control input.
    meas_recv_ns : int
        Receive time of measurement ``seq`` [ns since the epoch].
    step_ns : int
        Kernel compute time [ns].

    Raises
    ------
    NonFinite, CodecError
        As for :func:`pack_measurement_into`.
    """
    _pack_into(ACTUATION_STRUCT, buf, offset,
               (int(Kind.ACTUATION), VERSION, run_tag, seq, send_ns, t, u,
                meas_recv_ns, step_ns),
               _FLOAT_SLICE[Kind.ACTUATION])


def pack_telemetry_into(
    buf, offset: int, run_tag: int, seq: int, send_ns: int,
    r: float, xm1: float, xm2: float, th1: float, th2: float, thr: float,
) -> None:
    """Pack a TELEMETRY frame (64 B) into ``buf`` at ``offset``.

    Parameters
    ----------
    buf : bytearray or writable memoryview
        Destination, at least ``offset + 64`` bytes.
    offset : int
        Byte offset in ``buf``.
    run_tag, seq, send_ns : int
        Header fields (u16, u32, i64 [ns since the epoch]).
    r, xm1, xm2, th1, th2, thr : float
        Reference, reference-model state, gains before the update.

    Raises
    ------
    NonFinite, CodecError
        As for :func:`pack_measurement_into`.
    """
    _pack_into(TELEMETRY_STRUCT, buf, offset,
               (int(Kind.TELEMETRY), VERSION, run_tag, seq, send_ns,
                r, xm1, xm2, th1, th2, thr),
               _FLOAT_SLICE[Kind.TELEMETRY])


def pack_end_into(buf, offset: int, run_tag: int, seq: int, send_ns: int, status: int) -> None:
    """Pack an END frame (24 B) into ``buf`` at ``offset``.

    Parameters
    ----------
    buf : bytearray or writable memoryview
        Destination, at least ``offset + 24`` bytes.
    offset : int
        Byte offset in ``buf``.
    run_tag, seq, send_ns : int
        Header fields (u16, u32, i64 [ns since the epoch]).
    status : int
        0 = complete, nonzero = abort code (i64).

    Raises
    ------
    CodecError
        If an integer is out of range or ``buf`` is too small.
    """
    _pack_into(END_STRUCT, buf, offset,
               (int(Kind.END), VERSION, run_tag, seq, send_ns, status),
               _FLOAT_SLICE[Kind.END])


def encode(msg: Message) -> bytes:
    """Encode a message to its wire frame.

    Parameters
    ----------
    msg : Measurement, Actuation, Telemetry or End
        The message.

    Returns
    -------
    bytes
        The frame (24, 48 or 64 bytes).

    Raises
    ------
    NonFinite
        If a float field is NaN or infinite.
    CodecError
        If ``msg`` is not a message or an integer field is out of range.
    """
    kind = _KIND_OF.get(type(msg))
    if kind is None:
        raise CodecError(f"not a bus message: {type(msg).__name__}")
    st = _STRUCTS[kind]
    buf = bytearray(st.size)
    # Field order of the dataclasses is header-first, payload in wire order.
    fields = [getattr(msg, name) for name in msg.__slots__]
    seq, send_ns, run_tag = fields[0], fields[1], fields[2]
    _pack_into(st, buf, 0, (int(kind), VERSION, run_tag, seq, send_ns, *fields[3:]),
               _FLOAT_SLICE[kind])
    return bytes(buf)


def _validate(data, run_tag: int | None) -> tuple:
    """Validate ``data`` fully and return its unpacked tuple."""
    n = len(data)
    if n < HEADER_SIZE:
        raise BadLength(f"frame of {n} B is shorter than the {HEADER_SIZE} B header")
    kind, version, tag = data[0], data[1], data[2] | (data[3] << 8)
    if version != VERSION:
        raise BadVersion(f"wire version {version}, expected {VERSION}")
    st = _STRUCTS.get(kind)
    if st is None:
        raise UnknownKind(f"unknown frame kind {kind}")
    if n != st.size:
        raise BadLength(f"{Kind(kind).name} frame of {n} B, expected {st.size} B")
    if run_tag is not None and tag != run_tag:
        raise ForeignRun(f"run tag {tag:#06x}, expected {run_tag:#06x}")
    values = st.unpack(data)
    _check_finite(values[_FLOAT_SLICE[kind]])
    return values


def decode(data, run_tag: int | None = None) -> Message:
    """Decode and validate one wire frame.

    Parameters
    ----------
    data : bytes, bytearray or memoryview
        The frame.
    run_tag : int, optional
        Expected run tag; ``None`` accepts any.

    Returns
    -------
    Measurement, Actuation, Telemetry or End
        The message.

    Raises
    ------
    BadLength, BadVersion, UnknownKind, ForeignRun, NonFinite
        Checked in that order (length >= 16 first, exact length after kind).
    """
    values = _validate(data, run_tag)
    # values: kind, version, run_tag, seq, send_ns, payload...
    return _CLASSES[values[0]](values[3], values[4], values[2], *values[5:])


def unpack_measurement(data, run_tag: int | None) -> tuple[int, int, float, float, float, float]:
    """Decode a MEASUREMENT frame to a plain tuple, for hot loops.

    Parameters
    ----------
    data : bytes, bytearray or memoryview
        The frame.
    run_tag : int or None
        Expected run tag; ``None`` accepts any.

    Returns
    -------
    tuple
        ``(seq, send_ns, t, x1, x2, u_applied)``; ``send_ns`` in ns since the
        epoch, ``t`` in s.

    Raises
    ------
    CodecError
        Same checks and order as :func:`decode`; a valid frame of another
        kind raises :class:`UnknownKind` (not a kind this function handles).
    """
    if len(data) == _MEAS_SIZE:
        kind, version, tag, seq, send_ns, t, x1, x2, u = MEASUREMENT_STRUCT.unpack(data)
        if (kind == _KIND_MEAS and version == VERSION
                and (run_tag is None or tag == run_tag)
                and _isfinite(t) and _isfinite(x1) and _isfinite(x2) and _isfinite(u)):
            return seq, send_ns, t, x1, x2, u
    # Slow path: let the full validator raise the precise error.
    values = _validate(data, run_tag)
    raise UnknownKind(f"expected a MEASUREMENT frame, got {Kind(values[0]).name}")


def unpack_actuation(data, run_tag: int | None) -> tuple[int, int, float, float, int, int]:
    """Decode an ACTUATION frame to a plain tuple, for hot loops (:func:`unpack_measurement`'s
    twin).

    Returns
    -------
    tuple
        ``(seq, send_ns, t, u, meas_recv_ns, step_ns)``; times in ns (``t`` in s).

    Raises
    ------
    CodecError
        Same checks and order as :func:`decode`; a valid frame of another
        kind raises :class:`UnknownKind`.
    """
    if len(data) == _ACT_SIZE:
        kind, version, tag, seq, send_ns, t, u, meas_recv_ns, step_ns = ACTUATION_STRUCT.unpack(data)
        if (kind == _KIND_ACT and version == VERSION
                and (run_tag is None or tag == run_tag)
                and _isfinite(t) and _isfinite(u)):
            return seq, send_ns, t, u, meas_recv_ns, step_ns
    values = _validate(data, run_tag)
    raise UnknownKind(f"expected an ACTUATION frame, got {Kind(values[0]).name}")


def run_tag_for(run_id: str) -> int:
    """Stable 16-bit tag of a run id.

    Parameters
    ----------
    run_id : str
        The run identifier.

    Returns
    -------
    int
        Low 16 bits of the CRC-32 of the UTF-8 run id, in 1..65535 (0 maps
        to 0xFFFF, so 0 never matches a real run).  Numbered ids such as
        ``sweep-0000`` .. ``sweep-4999`` all get distinct tags (checked in
        the tests); unrelated ids collide with the usual 1/65536 chance.
    """
    return (zlib.crc32(run_id.encode("utf-8")) & 0xFFFF) or 0xFFFF
