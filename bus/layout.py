"""The wire layout: the one definition of every frame's kind, version, size and field offsets.

Plain integers and format strings, so that the Python codec (:mod:`bus.codec`)
builds its ``struct`` formats from them and the compiled real-time cycle
(:mod:`controller.realtime`) takes them as compile-time constants.

Every frame is a 16-byte header followed by 8-byte fields, little-endian::

    header  16 B  <BBHIq   kind u8, version u8, run_tag u16, seq u32, send_ns i64
    MEASUREMENT  48 B  header + <dddd    t [s], x1, x2, u_applied
    ACTUATION    48 B  header + <ddqq    t [s], u, meas_recv_ns [ns], step_ns [ns]
    TELEMETRY    64 B  header + <dddddd  r, xm1, xm2, th1, th2, thr
    END          24 B  header + <q       status (0 complete, nonzero abort code)

Because every field is 8 bytes and the header is two 8-byte words, a field's
offset is ``8 * word``; the ``*_W_*`` constants are those word indices (for a
float64 or int64 view of the frame). The header's own fields sit at byte 0
(kind), byte 1 (version), 16-bit word 1 (run tag), 32-bit word 1 (seq) and
64-bit word 1 (send_ns).
"""

from __future__ import annotations

__all__ = [
    "VERSION", "HEADER_FMT", "HEADER_SIZE",
    "KIND_MEAS", "KIND_ACT", "KIND_TELE", "KIND_END",
    "MEAS_FIELDS", "ACT_FIELDS", "TELE_FIELDS", "END_FIELDS",
    "MEAS_SIZE", "ACT_SIZE", "TELE_SIZE", "END_SIZE",
    "MEAS_W_T", "MEAS_W_X1", "MEAS_W_X2", "MEAS_W_U",
    "ACT_W_T", "ACT_W_U", "ACT_W_RECV_NS", "ACT_W_STEP_NS",
    "TELE_W_R", "TELE_W_XM1", "TELE_W_XM2", "TELE_W_TH1", "TELE_W_TH2", "TELE_W_THR",
    "END_W_STATUS", "HDR_W_SEND_NS", "HDR_U16_TAG", "HDR_U32_SEQ",
    "frame_format", "SEQ_MAX",
]

#: Wire format version carried in every header.
VERSION = 1
#: Header: kind u8, version u8, run_tag u16, seq u32, send_ns i64.
HEADER_FMT = "BBHIq"
#: Header size [bytes].
HEADER_SIZE = 16
#: Index of send_ns in an int64 view, of the run tag in a uint16 view, of seq in a uint32 view.
HDR_W_SEND_NS = 1
HDR_U16_TAG = 1
HDR_U32_SEQ = 1
#: Largest sequence number a header carries (u32): bounds the samples of any one run.
SEQ_MAX = 0xFFFFFFFF

KIND_MEAS = 1
KIND_ACT = 2
KIND_TELE = 3
KIND_END = 4

#: (name, struct code) of each kind's fields after the header; every code is 8 bytes.
MEAS_FIELDS = (("t", "d"), ("x1", "d"), ("x2", "d"), ("u_applied", "d"))
ACT_FIELDS = (("t", "d"), ("u", "d"), ("meas_recv_ns", "q"), ("step_ns", "q"))
TELE_FIELDS = (("r", "d"), ("xm1", "d"), ("xm2", "d"), ("th1", "d"), ("th2", "d"), ("thr", "d"))
END_FIELDS = (("status", "q"),)

MEAS_SIZE = HEADER_SIZE + 8 * len(MEAS_FIELDS)
ACT_SIZE = HEADER_SIZE + 8 * len(ACT_FIELDS)
TELE_SIZE = HEADER_SIZE + 8 * len(TELE_FIELDS)
END_SIZE = HEADER_SIZE + 8 * len(END_FIELDS)

_W0 = HEADER_SIZE // 8  # the first field's 8-byte word
MEAS_W_T, MEAS_W_X1, MEAS_W_X2, MEAS_W_U = range(_W0, _W0 + 4)
ACT_W_T, ACT_W_U, ACT_W_RECV_NS, ACT_W_STEP_NS = range(_W0, _W0 + 4)
TELE_W_R, TELE_W_XM1, TELE_W_XM2, TELE_W_TH1, TELE_W_TH2, TELE_W_THR = range(_W0, _W0 + 6)
END_W_STATUS = _W0


def frame_format(fields: tuple) -> str:
    """The little-endian ``struct`` format of a frame: header plus ``fields``."""
    return "<" + HEADER_FMT + "".join(code for _, code in fields)
