"""Access to the packaged CAN FD database ``bus/dstr.dbc``."""

from __future__ import annotations

from importlib import resources

__all__ = ["DBC_RESOURCE", "dbc_text", "load_dbc"]

#: File name of the database inside the :mod:`bus` package.
DBC_RESOURCE = "dstr.dbc"


def dbc_text() -> str:
    """Return the DBC source text.

    Returns
    -------
    str
        Contents of ``bus/dstr.dbc`` (read through importlib.resources so it
        also works from a wheel or zip).
    """
    return resources.files("bus").joinpath(DBC_RESOURCE).read_text(encoding="utf-8")


def load_dbc():
    """Load the wire frames as a cantools database.

    Returns
    -------
    cantools.database.can.Database
        A fresh database with MEASUREMENT (0x110), ACTUATION (0x120),
        TELEMETRY (0x130) and END (0x140).
    """
    import cantools  # only callers that want the DBC pay for cantools

    return cantools.database.load_string(dbc_text(), database_format="dbc", strict=True)
