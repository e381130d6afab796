"""Fixed CAN FD identifiers (11-bit standard ids) of the wire frames.

The same ids are declared in ``bus/dstr.dbc``.
"""

from __future__ import annotations

from bus.codec import Kind

__all__ = [
    "MEASUREMENT_ID",
    "ACTUATION_ID",
    "TELEMETRY_ID",
    "END_ID",
    "CAN_ID_BY_KIND",
    "KIND_BY_CAN_ID",
]

MEASUREMENT_ID = 0x110
ACTUATION_ID = 0x120
TELEMETRY_ID = 0x130
END_ID = 0x140

#: Frame kind -> CAN id.
CAN_ID_BY_KIND: dict[Kind, int] = {
    Kind.MEASUREMENT: MEASUREMENT_ID,
    Kind.ACTUATION: ACTUATION_ID,
    Kind.TELEMETRY: TELEMETRY_ID,
    Kind.END: END_ID,
}

#: CAN id -> frame kind.
KIND_BY_CAN_ID: dict[int, Kind] = {v: k for k, v in CAN_ID_BY_KIND.items()}
