"""Per-run loopback addresses: free ports and unix socket endpoints.

A port from :func:`free_udp_port` / :func:`free_tcp_port` is free at the
moment of the call only (the probe socket is closed before returning);
use it promptly.
"""

from __future__ import annotations

import os
import socket

from bus.errors import TransportConfigError
from bus.settings import UNIX_PATH_MAX

__all__ = ["free_udp_port", "free_tcp_port", "unixsock_endpoint"]


def free_udp_port() -> int:
    """Pick a free UDP port on ``::1``.

    Returns
    -------
    int
        Port number, 1..65535.
    """
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """Pick a free TCP port on ``127.0.0.1``.

    Returns
    -------
    int
        Port number, 1..65535.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unixsock_endpoint(directory: str | os.PathLike, name: str) -> str:
    """Zenoh endpoint for a unix socket ``<directory>/<name>.sock``.

    Parameters
    ----------
    directory : str or path-like
        Per-run directory (created if missing), e.g. a temporary directory.
    name : str
        Socket name, e.g. the process role.

    Returns
    -------
    str
        ``"unixsock-stream/<abs path>"``.

    Raises
    ------
    TransportConfigError
        If the path exceeds the unix socket limit (107 bytes).
    """
    directory = os.path.abspath(os.fspath(directory))
    os.makedirs(directory, exist_ok=True)
    path = os.path.join(directory, f"{name}.sock")
    if len(path.encode()) > UNIX_PATH_MAX:
        raise TransportConfigError(
            f"listen: unix socket path {path!r} is longer than {UNIX_PATH_MAX} bytes"
        )
    return f"unixsock-stream/{path}"
