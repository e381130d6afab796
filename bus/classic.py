"""The classic-CAN wire profile: every message in 8-byte frames of scaled int16 signals.

``[wire] profile = "classic"`` carries the loop as a deployed classic CAN bus would: each
message is one 8-byte frame (telemetry: two, multiplexed) of scaled integer signals, a
rolling counter and a CRC-8, in the spirit of AUTOSAR E2E profile 1. The factors and ids are
those of ``bus/dstr.dbc`` (a test checks that they agree). Little-endian throughout::

    byte  0-1      2-3          4-5          6                      7
    MEAS  x1 i16   x2 i16       u_applied i16  counter:6 | part:2   CRC-8
    ACT   u i16    step_us u16  meas_seq u16   counter:6 | part:2   CRC-8
    TELE  part 0: r, xm1, xm2 (i16 each); part 1: th1, th2, thr     counter | part, CRC-8
    END   status i16, seq u32 (bytes 2-5)      counter:6 | part:2   CRC-8

Signals.  A value v is sent as n = round(v / q) (half to even), saturated to +-32767 (never
wrapped; each saturation is counted), and received as n q. Every factor q is a power of two,
so n q is exact and equals the sensor and actuator quantiser ``q round(v / q)`` of
:func:`plant_sim.effects.quantise` (with ``==``: the sign of a zero is not on the wire): a
classic run equals the in-process kernel with those quanta, which
:func:`plant_sim.effects.effects_from_config` applies for this profile.

CRC.  CRC-8 SAE J1850 (polynomial 0x1D, initial value and final XOR 0xFF; check value 0x4B)
over the Data ID and bytes 0-6. The Data ID is the message's CAN id and the run tag (each
16-bit, little-endian), so a frame of another kind or of another run fails the check (but for
1 in 256 of them, as on any 8-bit-CRC bus).

Counter.  The low 6 bits of the frame's sequence number. A receiver rebuilds the sequence
number from the last it accepted on that channel: delta = (counter - last) mod 64; 0 is a
repetition (passed on with the same number: the services count duplicates), 1..MAX_DELTA
moves forward (delta - 1 frames lost), anything else is an old frame and is refused
(``bad_counter``). A sender whose sequence jumps by more than :data:`MAX_DELTA` (a loss burst
of 31 samples or more) cannot be told apart from an old frame, so it refuses to send it. A
receiver that itself misses 32 frames or more in a row (a recorder far behind) sees the stream
go on as "old" frames, each the successor of the one refused before: it then stops placing
frames on that channel (``unsynced``: every later frame is refused), so that none is logged
under a wrong number. A loss of exactly a multiple of 64 frames cannot be seen in the counter.

What the profile does not carry: send times, the controller's receive time and the sample
time (rebuilt as seq h; an actuation's, from the low 16 bits of the measurement it answers).
Receivers see ``send_ns = 0`` and ``meas_recv_ns = 0``; the report says that hop latencies
are not on this wire. Without timestamps and with a 6-bit counter the profile runs in lockstep
only (the config says so). This module is pure: bytes in, bytes out.
"""

from __future__ import annotations

import struct

from bus.canids import ACTUATION_ID, END_ID, MEASUREMENT_ID, TELEMETRY_ID
from bus.codec import (
    ACTUATION_STRUCT,
    END_STRUCT,
    MEASUREMENT_STRUCT,
    TELEMETRY_STRUCT,
    VERSION,
    Kind,
)

__all__ = [
    "PROFILES", "FRAME_BYTES", "FACTOR_X", "FACTOR_U", "FACTOR_TH", "INT_MAX",
    "CLASSIC_MEAS_ID", "CLASSIC_ACT_ID", "CLASSIC_TELE_ID", "CLASSIC_END_ID", "CLASSIC_IDS",
    "COUNTER_MOD", "MAX_DELTA", "crc8_j1850", "to_int", "wire_value", "ClassicEncoder",
    "ClassicDecoder", "SendGapError",
]

#: values of ``[wire] profile``
PROFILES = ("fd64", "classic")
#: data bytes of every classic frame
FRAME_BYTES = 8

#: DBC factors [signal units per count]: states, command and reference model; input; gains
FACTOR_X = 2.0 ** -11
FACTOR_U = 2.0 ** -9
FACTOR_TH = 2.0 ** -10
#: largest count magnitude (the range is symmetric: -32768 is never sent)
INT_MAX = 32767

#: classic CAN ids (11-bit), one per message; telemetry's two parts share one (multiplexed)
CLASSIC_MEAS_ID = MEASUREMENT_ID + 0x100
CLASSIC_ACT_ID = ACTUATION_ID + 0x100
CLASSIC_TELE_ID = TELEMETRY_ID + 0x100
CLASSIC_END_ID = END_ID + 0x100
#: in the order of :class:`bus.transport.Channel` (meas, act, tele, end)
CLASSIC_IDS = (CLASSIC_MEAS_ID, CLASSIC_ACT_ID, CLASSIC_TELE_ID, CLASSIC_END_ID)

#: the rolling counter's modulus (6 bits) and the largest forward step a receiver accepts
COUNTER_MOD = 64
MAX_DELTA = 31

_I3 = struct.Struct("<hhhBB")    # three int16 signals, counter|part, CRC
_ACT = struct.Struct("<hHHBB")   # u, step_us, meas_seq, counter|part, CRC
_END = struct.Struct("<hIBB")    # status, seq, counter|part, CRC
_KM, _KA, _KT, _KE = int(Kind.MEASUREMENT), int(Kind.ACTUATION), int(Kind.TELEMETRY), int(Kind.END)


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


# Table-driven by hand: the registry's CRC package computes the same values (a test checks)
# at ~18 us a frame here, a fifth of a lockstep step; this takes ~1 us.
_CRC_T = _crc_table()


def crc8_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8 SAE J1850 of ``data`` (pass ``crc`` to continue one; loop-safe)."""
    t = _CRC_T
    for b in data:
        crc = t[crc ^ b]
    return crc ^ 0xFF


def _data_id(can_id: int, run_tag: int) -> bytes:
    return bytes((can_id & 0xFF, can_id >> 8, run_tag & 0xFF, run_tag >> 8))


def _crc_starts(run_tag: int) -> tuple[int, ...]:
    """The CRC register after each channel's Data ID (before the final XOR)."""
    return tuple(crc8_j1850(_data_id(i, run_tag)) ^ 0xFF for i in CLASSIC_IDS)


def to_int(v: float, q: float) -> tuple[int, bool]:
    """(count of ``v`` at factor ``q``, saturated?): round half to even, clamped to +-INT_MAX
    (infinities and values past the float range included); NaN is a ValueError."""
    x = v / q
    if x >= INT_MAX:
        return INT_MAX, x > INT_MAX
    if x <= -INT_MAX:
        return -INT_MAX, x < -INT_MAX
    if x != x:
        raise ValueError(f"classic wire: a value that is not a number ({v!r}) has no count")
    return round(x), False


def wire_value(v: float, q: float) -> float:
    """What a receiver reads for ``v`` sent at factor ``q`` (the replay compares these)."""
    return to_int(v, q)[0] * q


class SendGapError(ValueError):
    """A sequence jump the rolling counter cannot carry."""


class ClassicEncoder:
    """fd64 frames in, classic frames out, for one sending endpoint.

    Parameters
    ----------
    run_tag : int
        The run's 16-bit tag (the CRC's Data ID).
    h : float
        Sample period [s]: an actuation's measurement is sample ``round(t / h)``.

    Attributes
    ----------
    saturated : int
        Signals clamped to +-INT_MAX so far.
    """

    def __init__(self, run_tag: int, h: float) -> None:
        self.saturated = 0
        self._h = float(h)
        self._crc0 = _crc_starts(run_tag)
        self._last = [-1, -1, -1]  # newest seq sent on meas, act, tele

    def _seal(self, ch: int, body: bytes) -> bytes:
        return body + bytes((crc8_j1850(body, self._crc0[ch]),))

    def _counter(self, ch: int, seq: int) -> int:
        last = self._last[ch]
        if seq > last:
            if seq - last > MAX_DELTA:
                name = ("meas", "act", "tele")[ch]
                raise SendGapError(
                    f"classic wire: {name} seq {seq} follows {last}, a jump of {seq - last}; the 6-bit "
                    f"rolling counter tells at most {MAX_DELTA} apart, so a receiver would take it for an "
                    f"old frame (a loss burst of {MAX_DELTA} samples or more). Use [wire] profile = \"fd64\".")
            self._last[ch] = seq
        return seq % COUNTER_MOD

    def _count(self, v: float, q: float) -> int:
        n, sat = to_int(v, q)
        if sat:
            self.saturated += 1
        return n

    def encode(self, ch: int, data: bytes | bytearray) -> tuple[bytes, ...]:
        """The classic frames of the fd64 frame ``data`` on channel index ``ch`` (0 meas, 1 act,
        2 tele, 3 end). ``data`` is one this process packed (valid by construction)."""
        c = self._count
        if ch == 0:
            _, _, _, seq, _, _t, x1, x2, ua = MEASUREMENT_STRUCT.unpack(data)
            body = _I3.pack(c(x1, FACTOR_X), c(x2, FACTOR_X), c(ua, FACTOR_U), self._counter(0, seq), 0)
            return (self._seal(0, body[:7]),)
        if ch == 1:
            _, _, _, seq, _, t, u, _recv, step_ns = ACTUATION_STRUCT.unpack(data)
            step_us = min(max(step_ns, 0) // 1000, 0xFFFF)
            meas = round(t / self._h) & 0xFFFF  # the measurement answered (its time is t = k h)
            body = _ACT.pack(c(u, FACTOR_U), step_us, meas, self._counter(1, seq), 0)
            return (self._seal(1, body[:7]),)
        if ch == 2:
            _, _, _, seq, _, r, xm1, xm2, th1, th2, thr = TELEMETRY_STRUCT.unpack(data)
            cnt = self._counter(2, seq)
            a = _I3.pack(c(r, FACTOR_X), c(xm1, FACTOR_X), c(xm2, FACTOR_X), cnt, 0)
            b = _I3.pack(c(th1, FACTOR_TH), c(th2, FACTOR_TH), c(thr, FACTOR_TH), cnt | 0x40, 0)
            return self._seal(2, a[:7]), self._seal(2, b[:7])
        _, _, _, seq, _, status = END_STRUCT.unpack(data)
        status = min(max(status, -INT_MAX), INT_MAX)
        return (self._seal(3, _END.pack(status, seq, seq % COUNTER_MOD, 0)[:7]),)


class ClassicDecoder:
    """Classic frames in, fd64 frames out, for one receiving endpoint (module doc: the counter).

    Parameters
    ----------
    run_tag : int
        The run's 16-bit tag (the CRC's Data ID, and the tag of the fd64 frames made).
    h : float
        Sample period [s]: the sample time of frame k is ``k * h``, as its sender computes it.

    Attributes
    ----------
    rejected : dict
        Frames refused, by reason: ``bad_length``, ``bad_crc``, ``bad_counter``, ``unsynced``
        (after this receiver lost count on that channel), ``bad_part``, ``tele_incomplete`` (a
        telemetry part without its other half).
    evicted : list of bytes
        Telemetry parts 0 refused because the next part 0 came before their part 1; the
        caller takes them (they are counted in ``rejected`` already).
    """

    def __init__(self, run_tag: int, h: float) -> None:
        self.rejected: dict = {}
        self.evicted: list = []
        self._tag = run_tag
        self._h = h
        self._crc0 = _crc_starts(run_tag)
        self._last = [-1, -1, -1]
        self._refused = [-1, -1, -1]  # counter of the last frame refused as old, per channel
        self._unsynced = [False, False, False]
        self._pending = None  # (seq, r, xm1, xm2, bytes) of a telemetry part 0 awaiting its part 1

    def _reject(self, reason: str) -> tuple[None, str]:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return None, reason

    def _seq(self, ch: int, counter: int) -> int:
        """The sequence number of ``counter`` on ``ch``; -1: an old frame, -2: unsynced."""
        if self._unsynced[ch]:
            return -2
        last = self._last[ch]
        d = (counter - last) % COUNTER_MOD
        if d == 0 and last >= 0:
            return last  # a repetition: the service above counts it
        if 0 < d <= MAX_DELTA:
            self._last[ch] = last + d
            self._refused[ch] = -1
            return last + d
        # an old frame; but one that follows the frame refused before it is the stream going
        # on after a gap this receiver cannot measure: stop placing frames rather than misplace
        if self._refused[ch] >= 0 and counter == (self._refused[ch] + 1) % COUNTER_MOD:
            self._unsynced[ch] = True
            return -2
        self._refused[ch] = counter
        return -1

    def decode(self, ch: int, data: bytes) -> tuple[bytes | None, str | None]:
        """(fd64 frame or None, rejection reason or None) of the classic frame ``data`` received
        on channel index ``ch``; (None, None): a telemetry part 0, held for its part 1."""
        if len(data) != FRAME_BYTES:
            return self._reject("bad_length")
        if crc8_j1850(data[:7], self._crc0[ch]) != data[7]:
            return self._reject("bad_crc")
        cp = data[6]
        counter, part = cp & 0x3F, cp >> 6
        if part != 0 and not (ch == 2 and part == 1):
            return self._reject("bad_part")
        tag, h = self._tag, self._h
        if ch == 3:
            status, seq, _, _ = _END.unpack(data)
            return END_STRUCT.pack(_KE, VERSION, tag, seq, 0, status), None
        if ch == 2 and part == 1:
            p, self._pending = self._pending, None
            if p is None or p[0] % COUNTER_MOD != counter:
                if p is not None:
                    self._reject("tele_incomplete")
                    self.evicted.append(p[4])
                return self._reject("unsynced" if self._unsynced[2] else "tele_incomplete")
            n1, n2, n3, _, _ = _I3.unpack(data)
            return TELEMETRY_STRUCT.pack(_KT, VERSION, tag, p[0], 0, p[1], p[2], p[3], n1 * FACTOR_TH, n2 * FACTOR_TH,
                                         n3 * FACTOR_TH), None
        seq = self._seq(ch, counter)
        if seq < 0:
            return self._reject("bad_counter" if seq == -1 else "unsynced")
        if ch == 0:
            n1, n2, n3, _, _ = _I3.unpack(data)
            return MEASUREMENT_STRUCT.pack(_KM, VERSION, tag, seq, 0, seq * h, n1 * FACTOR_X, n2 * FACTOR_X,
                                           n3 * FACTOR_U), None
        if ch == 1:
            n, step_us, m16, _, _ = _ACT.unpack(data)
            # the measurement answered: the one of those low 16 bits nearest this frame's number
            # (in lockstep the very same number)
            meas = seq + ((m16 - seq + 0x8000) & 0xFFFF) - 0x8000
            return ACTUATION_STRUCT.pack(_KA, VERSION, tag, seq, 0, meas * h, n * FACTOR_U, 0, step_us * 1000), None
        n1, n2, n3, _, _ = _I3.unpack(data)
        if self._pending is not None:
            self._reject("tele_incomplete")  # the part 0 before lost its part 1
            self.evicted.append(self._pending[4])
        self._pending = (seq, n1 * FACTOR_X, n2 * FACTOR_X, n3 * FACTOR_X, bytes(data))
        return None, None
