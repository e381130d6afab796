"""Exception tree of the :mod:`bus` package.

Every error the package raises on purpose derives from :class:`BusError`.
Codec errors carry a short ``kind_name`` so that a receiver can count
rejected frames by reason without parsing messages.
"""

from __future__ import annotations

__all__ = [
    "BusError",
    "CodecError",
    "BadLength",
    "UnknownKind",
    "BadVersion",
    "NonFinite",
    "ForeignRun",
    "TransportError",
    "TransportClosed",
    "TransportConfigError",
]


class BusError(Exception):
    """Base class of every error raised by the :mod:`bus` package."""


class CodecError(BusError):
    """A frame could not be encoded or decoded.

    Attributes
    ----------
    kind_name : str
        Short, stable reason label for counting rejects (``"codec"`` for the
        base class, e.g. ``"bad_length"`` for subclasses).
    """

    kind_name: str = "codec"


class BadLength(CodecError):
    """The frame is shorter than a header or has the wrong size for its kind."""

    kind_name = "bad_length"


class UnknownKind(CodecError):
    """The header's kind byte is not a known :class:`bus.codec.Kind`."""

    kind_name = "unknown_kind"


class BadVersion(CodecError):
    """The header's version byte differs from :data:`bus.codec.VERSION`."""

    kind_name = "bad_version"


class NonFinite(CodecError):
    """A floating-point field is NaN or infinite."""

    kind_name = "non_finite"


class ForeignRun(CodecError):
    """The frame's run tag belongs to another run."""

    kind_name = "foreign_run"


class TransportError(BusError):
    """A transport failed to open, send or receive."""


class TransportClosed(TransportError):
    """The transport is not open (never opened, or already closed)."""


class TransportConfigError(TransportError, ValueError):
    """Transport settings are invalid; the message names the setting."""
