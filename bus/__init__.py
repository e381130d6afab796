"""Wire codec and transports between the dstr controller and plant simulator.

Importing :mod:`bus` loads no backend: Zenoh and python-can are imported
only when :func:`open_transport` builds a transport of that kind.
"""

from __future__ import annotations

from bus.codec import (
    Actuation,
    End,
    Kind,
    Measurement,
    Telemetry,
    decode,
    encode,
    run_tag_for,
    unpack_measurement,
)
from bus.errors import (
    BadLength,
    BadVersion,
    BusError,
    CodecError,
    ForeignRun,
    NonFinite,
    TransportClosed,
    TransportConfigError,
    TransportError,
    UnknownKind,
)
from bus.settings import CanSettings, InprocSettings, TransportSettings, ZenohSettings
from bus.transport import Channel, Received, Transport, open_transport

__all__ = [
    "Actuation",
    "End",
    "Kind",
    "Measurement",
    "Telemetry",
    "decode",
    "encode",
    "run_tag_for",
    "unpack_measurement",
    "BadLength",
    "BadVersion",
    "BusError",
    "CodecError",
    "ForeignRun",
    "NonFinite",
    "TransportClosed",
    "TransportConfigError",
    "TransportError",
    "UnknownKind",
    "CanSettings",
    "InprocSettings",
    "TransportSettings",
    "ZenohSettings",
    "Channel",
    "Received",
    "Transport",
    "open_transport",
]
