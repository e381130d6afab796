"""Transport settings: plain frozen dataclasses, validated on construction.

These types import no backend, so a config loader can build them cheaply;
:func:`bus.transport.open_transport` picks the backend from the type.
Checks that need the run (a chosen CAN port) happen at open.

Safety defaults: Zenoh never scouts and listens nowhere unless told; CAN
over ``udp_multicast`` is limited to interface-local IPv6 groups
(``ff11::/16``) with hop limit 0, so frames are looped back inside the
kernel and never leave the host.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import asdict, dataclass, fields
from typing import Any, Union

from bus.errors import TransportConfigError

__all__ = [
    "InprocSettings",
    "ZenohSettings",
    "CanSettings",
    "TransportSettings",
    "ZENOH_SCHEMES",
    "CAN_INTERFACES",
    "UNIX_PATH_MAX",
    "is_loopback_endpoint",
    "settings_to_dict",
    "settings_from_dict",
]

#: Zenoh link schemes accepted in ``listen`` / ``connect``.
ZENOH_SCHEMES = frozenset(
    ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
)
#: python-can interfaces this package supports.
CAN_INTERFACES = frozenset(("udp_multicast", "socketcan"))
#: Longest usable unix socket path (sun_path is 108 bytes incl. NUL on Linux).
UNIX_PATH_MAX = 107

_ZENOH_MODES = frozenset(("peer", "client"))
# The IP schemes whose address part is host:port.
_IP_SCHEMES = frozenset(("tcp", "udp", "tls", "quic", "ws"))
_RUN_ID_BAD = re.compile(r"[\s*$?#/]")


def _split_endpoint(ep: str) -> tuple[str, str]:
    """Split ``scheme/address[?config][#meta]`` into (scheme, address)."""
    scheme, sep, rest = ep.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    return (scheme, address) if sep else ("", "")


def is_loopback_endpoint(ep: str) -> bool:
    """Tell whether a Zenoh endpoint stays on this host.

    Parameters
    ----------
    ep : str
        Endpoint such as ``tcp/127.0.0.1:7447`` or ``unixsock-stream/<path>``.

    Returns
    -------
    bool
        True for unix sockets/pipes and for IP endpoints on 127.0.0.0/8,
        ``[::1]`` or ``localhost``.
    """
    scheme, address = _split_endpoint(ep)
    if scheme in ("unixsock-stream", "unixpipe"):
        return bool(address)
    if scheme not in _IP_SCHEMES:
        return False
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_endpoint(setting: str, ep: Any) -> None:
    if not isinstance(ep, str) or not ep:
        raise TransportConfigError(f"{setting}: endpoint must be a non-empty string, got {ep!r}")
    scheme, address = _split_endpoint(ep)
    if scheme not in ZENOH_SCHEMES:
        raise TransportConfigError(
            f"{setting}: endpoint {ep!r} has no known scheme "
            f"(expected one of {sorted(ZENOH_SCHEMES)})"
        )
    if not address:
        raise TransportConfigError(f"{setting}: endpoint {ep!r} has no address")
    if scheme == "unixsock-stream" and len(address.encode()) > UNIX_PATH_MAX:
        raise TransportConfigError(
            f"{setting}: unix socket path of {ep!r} is longer than {UNIX_PATH_MAX} bytes"
        )
    if scheme in _IP_SCHEMES:
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise TransportConfigError(f"{setting}: endpoint {ep!r} needs host:port")


@dataclass(frozen=True, slots=True)
class InprocSettings:
    """In-process transport (threads of one process).

    Parameters
    ----------
    hub_name : str
        Name of the hub; endpoints meet on (hub_name, run_id).
    """

    hub_name: str = "default"

    def __post_init__(self) -> None:
        if not isinstance(self.hub_name, str) or not self.hub_name:
            raise TransportConfigError("hub_name: must be a non-empty string")


@dataclass(frozen=True, slots=True)
class ZenohSettings:
    """Embedded Zenoh session.

    Parameters
    ----------
    mode : str
        ``"peer"`` or ``"client"``.
    listen : tuple of str
        Endpoints this session listens on (none by default: an unset list
        would make Zenoh listen on ``tcp/[::]:0``, so it is always set).
    connect : tuple of str
        Endpoints this session connects to (retried in the background).
    multicast_scouting, gossip_scouting : bool
        Zenoh discovery; off by default so only explicit links exist.
    key_prefix : str
        First key chunk; keys are ``{key_prefix}/{run_id}/{channel}``.
    extra_json5 : tuple of (str, str)
        Extra ``(path, json5 value)`` pairs inserted into the config last.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    key_prefix: str = "dstr"
    extra_json5: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if self.mode not in _ZENOH_MODES:
            raise TransportConfigError(f"mode: {self.mode!r} is not one of {sorted(_ZENOH_MODES)}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, (tuple, list)):
                raise TransportConfigError(f"{name}: must be a tuple of endpoint strings")
            # Lists from a config file are frozen into tuples.
            object.__setattr__(self, name, tuple(value))
            for ep in value:
                _check_endpoint(name, ep)
        for name in ("multicast_scouting", "gossip_scouting"):
            if not isinstance(getattr(self, name), bool):
                raise TransportConfigError(f"{name}: must be a bool")
        if (not isinstance(self.key_prefix, str) or not self.key_prefix
                or _RUN_ID_BAD.search(self.key_prefix)):
            raise TransportConfigError(
                f"key_prefix: {self.key_prefix!r} must be one non-empty key chunk "
                "(no '/', '*', '$', '?', '#', whitespace)"
            )
        pairs = tuple(tuple(p) for p in self.extra_json5)
        for p in pairs:
            if len(p) != 2 or not all(isinstance(s, str) and s for s in p):
                raise TransportConfigError(
                    f"extra_json5: entries must be (path, json5 value) string pairs, got {p!r}"
                )
        object.__setattr__(self, "extra_json5", pairs)


@dataclass(frozen=True, slots=True)
class CanSettings:
    """CAN FD through python-can.

    Parameters
    ----------
    interface : str
        ``"udp_multicast"`` (host-local emulation) or ``"socketcan"``.
    channel : str
        udp_multicast: an IPv6 group in ``ff11::/16`` (interface-local);
        socketcan: the interface name, e.g. ``"vcan0"``.
    port : int
        udp_multicast UDP port, 1..65535; 0 means not chosen yet (the
        launcher picks a free one per run) and is refused at open.
    hop_limit : int
        udp_multicast IPv6 hop limit; must be 0 (never forwarded).
    fd : bool
        CAN FD frames (required: frames are up to 64 bytes).
    bitrate, data_bitrate : int
        Nominal/data bit rates [bit/s]; informational (a socketcan link's
        rates are set with ``ip link``, udp_multicast has none).
    """

    interface: str = "udp_multicast"
    channel: str = "ff11::d57"
    port: int = 0
    hop_limit: int = 0
    fd: bool = True
    bitrate: int = 500000
    data_bitrate: int = 2000000

    def __post_init__(self) -> None:
        if self.interface not in CAN_INTERFACES:
            raise TransportConfigError(
                f"interface: {self.interface!r} is not one of {sorted(CAN_INTERFACES)}"
            )
        if self.fd is not True:
            raise TransportConfigError("fd: must be True (frames are up to 64 bytes, CAN FD only)")
        for name in ("port", "hop_limit", "bitrate", "data_bitrate"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TransportConfigError(f"{name}: must be an int, got {v!r}")
        if not 0 <= self.port <= 65535:
            raise TransportConfigError(f"port: {self.port} is outside 0..65535")
        if self.bitrate <= 0 or self.data_bitrate <= 0:
            raise TransportConfigError("bitrate/data_bitrate: must be positive")
        if not isinstance(self.channel, str) or not self.channel:
            raise TransportConfigError("channel: must be a non-empty string")
        if self.interface == "udp_multicast":
            try:
                group = ipaddress.IPv6Address(self.channel)
            except ValueError:
                raise TransportConfigError(
                    f"channel: {self.channel!r} is not an IPv6 address; udp_multicast needs "
                    "an interface-local group in ff11::/16"
                ) from None
            if int(group) >> 112 != 0xFF11:
                raise TransportConfigError(
                    f"channel: {self.channel!r} is not in ff11::/16; only interface-local "
                    "groups are allowed (wider scopes could leave the host)"
                )
            if self.hop_limit != 0:
                raise TransportConfigError(
                    f"hop_limit: must be 0 for udp_multicast, got {self.hop_limit}"
                )
        elif not re.fullmatch(r"[A-Za-z0-9_.\-]{1,15}", self.channel):
            raise TransportConfigError(
                f"channel: {self.channel!r} is not a network interface name (e.g. 'vcan0')"
            )


TransportSettings = Union[InprocSettings, ZenohSettings, CanSettings]

_BY_TYPE: dict[str, type] = {
    "inproc": InprocSettings,
    "zenoh": ZenohSettings,
    "can": CanSettings,
}
_TYPE_OF: dict[type, str] = {cls: name for name, cls in _BY_TYPE.items()}


def settings_to_dict(settings: TransportSettings) -> dict[str, Any]:
    """Serialize settings to a JSON-able dict with a ``"type"`` tag.

    Parameters
    ----------
    settings : InprocSettings, ZenohSettings or CanSettings
        The settings.

    Returns
    -------
    dict
        ``{"type": "inproc"|"zenoh"|"can", <field>: <value>, ...}``.
    """
    name = _TYPE_OF.get(type(settings))
    if name is None:
        raise TransportConfigError(f"settings: unsupported type {type(settings).__name__}")
    return {"type": name, **asdict(settings)}


def settings_from_dict(data: dict[str, Any]) -> TransportSettings:
    """Inverse of :func:`settings_to_dict` (lists become tuples).

    Parameters
    ----------
    data : dict
        Mapping with a ``"type"`` tag and field values.

    Returns
    -------
    InprocSettings, ZenohSettings or CanSettings
        Validated settings.
    """
    data = dict(data)
    cls = _BY_TYPE.get(data.pop("type", None))
    if cls is None:
        raise TransportConfigError(f"type: expected one of {sorted(_BY_TYPE)}")
    names = {f.name for f in fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise TransportConfigError(f"{sorted(unknown)[0]}: unknown setting for {cls.__name__}")
    if "extra_json5" in data:
        data["extra_json5"] = tuple(tuple(p) for p in data["extra_json5"])
    return cls(**data)
