"""The small transport interface every backend implements.

A transport moves opaque frames (see :mod:`bus.codec`) on four channels.
Semantics shared by all backends:

* ``recv`` returns only frames of channels in ``subscribe``, including
  frames this endpoint sent itself on such a channel (Zenoh, udp_multicast
  and the in-process hub behave so; socketcan does not loop a socket's own
  frames back).  The processes of the loop never subscribe to a channel
  they send on, so this never matters to them.
* Frames of one sender arrive in send order, across all channels (an END
  never overtakes the frames sent before it); frames of different senders
  are not ordered with respect to each other.  Nothing is retried above
  the backend: a frame lost by the backend stays lost (Zenoh blocks rather
  than drop; udp_multicast drops only when a receive buffer of ~1 MiB
  overflows).
* ``open`` is idempotent; ``close`` is idempotent and safe before ``open``;
  a closed transport cannot be reopened.

Waiting.  ``wait="block"`` (the default) sleeps in the backend until a frame
or the timeout: the thread is woken by the backend, which on a virtual
machine costs most of a round trip.  ``wait="park"`` sleeps too, but in the
backend's own channel, with no thread of ours on the delivery path (Zenoh: one
thread hand-off per frame instead of two); its timeouts are honoured within
:data:`PARK_SLACK_S`, so it is for waits whose timeouts are coarse (the
lockstep loop's), never for a timed wait inside a period.  A backend without
such a channel (in-process, CAN) blocks.  ``wait="spin"`` busy-polls the backend
without sleeping until a frame or the timeout: no wake-up, at the price of
one CPU kept at 100 % while waiting.  A backend that cannot spin without
starving its own delivery (the in-process hub, whose sender is a thread of
the same interpreter) blocks instead; :attr:`Transport.wait` says which
mode is in effect.
"""

from __future__ import annotations

import abc
import collections
import enum
import importlib
import math
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from bus.classic import PROFILES
from bus.errors import TransportClosed, TransportConfigError
from bus.settings import CanSettings, InprocSettings, ZenohSettings

if TYPE_CHECKING:
    from bus.settings import TransportSettings

__all__ = ["Channel", "Received", "Transport", "open_transport", "check_timeout", "channel_index", "WAITS",
           "PARK_SLACK_S"]

#: Receive wait modes (see the module doc).
WAITS = ("block", "park", "spin")
#: Longest a "park" wait may outlast its timeout [s] (the period of the backend's waker)
PARK_SLACK_S = 0.01


class Channel(enum.Enum):
    """Logical channel of a frame."""

    MEAS = "meas"
    ACT = "act"
    TELE = "tele"
    END = "end"


# Members bound once: ``Channel.MEAS`` on the class allocates on every access (3.11's
# EnumType lookup), and hashing a member (a dict key) allocates an int.
_MEAS, _ACT, _TELE = Channel.MEAS, Channel.ACT, Channel.TELE


def channel_index(channel: Channel) -> int:
    """Index of ``channel`` in ``tuple(Channel)`` (loop-safe: no allocation).

    Transports keep per-channel state in tuples indexed by this, not in dicts
    keyed by the member, so the send and poll paths allocate nothing of ours.
    """
    if channel is _MEAS:
        return 0
    if channel is _ACT:
        return 1
    if channel is _TELE:
        return 2
    return 3


@dataclass(frozen=True, slots=True)
class Received:
    """One received frame.

    Parameters
    ----------
    channel : Channel
        Channel it arrived on.
    data : bytes
        The frame.
    recv_ns : int
        ``time.time_ns()`` at receipt [ns since the epoch].
    """

    channel: Channel
    data: bytes
    recv_ns: int


def check_timeout(timeout: float) -> float:
    """Validate a receive timeout.

    Parameters
    ----------
    timeout : float
        Seconds, finite and >= 0.

    Returns
    -------
    float
        ``timeout`` as a float.
    """
    timeout = float(timeout)
    if not (timeout >= 0.0 and math.isfinite(timeout)):
        raise ValueError(f"timeout must be finite and >= 0 s, got {timeout!r}")
    return timeout


class Transport(abc.ABC):
    """Base class: state handling and context management.

    Subclasses implement :meth:`_open`, :meth:`_close`, :meth:`_send` and
    :meth:`_recv`; the public methods add the state checks.

    Parameters
    ----------
    run_id : str
        Run this endpoint belongs to.
    subscribe : frozenset of Channel
        Channels :meth:`recv` returns.
    wait : {"block", "park", "spin"}
        How :meth:`recv` waits (module doc); fixed for the transport's life.
    """

    #: Whether the backend delivers while its reader busy-polls (no interpreter thread of ours
    #: needed on the delivery path); a backend that cannot blocks in "spin" mode.
    CAN_SPIN = False
    #: Whether the backend has a "park" wait (module doc); one that has not blocks instead.
    CAN_PARK = False

    def __init__(self, run_id: str, subscribe: frozenset[Channel], wait: str = "block") -> None:
        if wait not in WAITS:
            raise TransportConfigError(f"wait: must be one of {', '.join(WAITS)}, got {wait!r}")
        if not isinstance(run_id, str) or not run_id:
            raise TransportConfigError("run_id: must be a non-empty string")
        subscribe = frozenset(subscribe)
        if not all(isinstance(c, Channel) for c in subscribe):
            raise TransportConfigError("subscribe: must contain only Channel members")
        self.run_id = run_id
        self.subscribe = subscribe
        #: the wait mode in effect: "spin" and "park" only where the backend can
        self.wait = wait if (wait == "spin" and self.CAN_SPIN) or (wait == "park" and self.CAN_PARK) else "block"
        self._state = "new"  # new -> open -> closed
        self._lock = threading.Lock()
        # frames of other channels taken by poll_latest_into, for recv
        self._aside: collections.deque = collections.deque()

    @property
    def is_open(self) -> bool:
        """True between a successful :meth:`open` and :meth:`close`."""
        return self._state == "open"

    def open(self) -> "Transport":
        """Open the endpoint (idempotent).

        Returns
        -------
        Transport
            ``self``.

        Raises
        ------
        TransportClosed
            If the transport was closed already.
        TransportError
            If the backend cannot open.
        """
        with self._lock:
            if self._state == "open":
                return self
            if self._state == "closed":
                raise TransportClosed(f"{type(self).__name__} was closed; open a new one")
            try:
                self._open()
            except BaseException:
                # Release whatever was half-built; the transport stays "new".
                self._close()
                raise
            self._state = "open"
        return self

    def close(self) -> None:
        """Close the endpoint; safe to call twice and before :meth:`open`."""
        with self._lock:
            if self._state == "closed":
                return
            was_open = self._state == "open"
            self._state = "closed"
        if was_open:
            self._close()

    def send(self, channel: Channel, data: bytes | bytearray | memoryview) -> None:
        """Send one frame.

        Parameters
        ----------
        channel : Channel
            Destination channel.
        data : bytes, bytearray or memoryview
            The frame (copied before return, so a reused buffer is fine).

        Raises
        ------
        TransportClosed
            If not open.
        """
        if self._state != "open":
            raise TransportClosed(f"send on a {self._state} {type(self).__name__}")
        self._send(channel, data)

    def recv(self, timeout: float) -> Received | None:
        """Receive the next frame of a subscribed channel.

        Parameters
        ----------
        timeout : float
            Longest wait [s], >= 0 (0 polls).

        Returns
        -------
        Received or None
            The frame, or None when ``timeout`` passed without one.

        Raises
        ------
        TransportClosed
            If not open.
        """
        timeout = check_timeout(timeout)
        if self._state != "open":
            raise TransportClosed(f"recv on a {self._state} {type(self).__name__}")
        if self._aside:
            return self._aside.popleft()
        if self.wait == "spin" and timeout > 0.0:
            return self._spin(timeout)
        return self._recv(timeout)

    def _spin(self, timeout: float) -> Received | None:
        """Busy-poll the backend for up to ``timeout`` [s] (loop-safe: no sleep, no wake-up)."""
        deadline = time.monotonic() + timeout
        recv = self._recv
        while True:
            rx = recv(0.0)
            if rx is not None:
                return rx
            if time.monotonic() >= deadline:
                return None

    def poll_latest_into(self, channel: Channel, buf: bytearray) -> int:
        """Non-blocking: take every pending frame and keep the newest of ``channel``.

        The newest frame of ``channel`` is copied into ``buf`` when its length
        equals ``len(buf)`` (a preallocated frame buffer, which may have numpy
        views on it); frames of other subscribed channels stay available to
        :meth:`recv` and to later polls.

        Parameters
        ----------
        channel : Channel
            Channel wanted.
        buf : bytearray
            Destination, sized for that channel's frame.

        Returns
        -------
        int
            Length of the newest frame taken (0: none pending). A length other
            than ``len(buf)`` means a malformed frame that was not copied.
        """
        if self._state != "open":
            raise TransportClosed(f"poll on a {self._state} {type(self).__name__}")
        got = 0
        aside = self._aside
        if aside:
            # frames an earlier poll of another channel set aside come first, in order
            left = len(aside)
            while left:  # a countdown: a range() would allocate on this path
                left -= 1
                rx = aside.popleft()
                if rx.channel is channel:
                    got = len(rx.data)
                    if got == len(buf):
                        buf[:] = rx.data
                else:
                    aside.append(rx)
        while True:
            rx = self._recv(0.0)
            if rx is None:
                return got
            if rx.channel is channel:
                got = len(rx.data)
                if got == len(buf):
                    buf[:] = rx.data
            else:
                self._aside.append(rx)

    def frame_counters(self) -> dict:
        """Frames the wire profile refused or clamped, by reason (the classic profile's
        :class:`bus.classic_transport.ClassicTransport`; none for fd64)."""
        return {}

    def take_rejected(self) -> list:
        """The frames the wire profile refused since the last call, ``(Received, reason)``."""
        return []

    def __enter__(self) -> "Transport":
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @abc.abstractmethod
    def _open(self) -> None:
        """Acquire backend resources (may be followed by :meth:`_close` on failure)."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release backend resources; must tolerate a partial :meth:`_open`."""

    @abc.abstractmethod
    def _send(self, channel: Channel, data: bytes | bytearray | memoryview) -> None:
        """Backend send."""

    @abc.abstractmethod
    def _recv(self, timeout: float) -> Received | None:
        """Backend receive."""


# Settings type -> (module, class); the module is imported only when chosen.
_BACKENDS = (
    (InprocSettings, "bus.inproc", "InprocTransport"),
    (ZenohSettings, "bus.zenoh_transport", "ZenohTransport"),
    (CanSettings, "bus.can_transport", "CanTransport"),
)


# The classic profile's wrapper (bus.classic_transport), imported only when chosen.
_CLASSIC = ("bus.classic_transport", "ClassicTransport")


def open_transport(
    settings: "TransportSettings", run_id: str, subscribe: frozenset[Channel], wait: str = "block",
    *, profile: str = "fd64", h: float | None = None, **backend: object,
) -> Transport:
    """Build (but do not open) the transport chosen by the settings type.

    Parameters
    ----------
    settings : InprocSettings, ZenohSettings or CanSettings
        Backend settings.
    run_id : str
        Run identifier (part of keys / hub name; frames also carry its tag).
    subscribe : frozenset of Channel
        Channels to receive.
    wait : {"block", "park", "spin"}
        How :meth:`Transport.recv` waits (module doc).
    profile : {"fd64", "classic"}
        The wire profile (``[wire] profile``): "classic" wraps the backend in
        :class:`bus.classic_transport.ClassicTransport` (CAN: classic frames on the classic ids).
    h : float, optional
        Sample period [s]; required by "classic" (receivers rebuild sample times from it).
    **backend
        Options of the chosen backend only (e.g. Zenoh's ``queue_frames``).

    Returns
    -------
    Transport
        A transport in the "new" state; use it as a context manager or call
        :meth:`Transport.open`.
    """
    if profile not in PROFILES:
        raise TransportConfigError(f"profile: must be one of {', '.join(PROFILES)}, got {profile!r}")
    classic = profile == "classic"
    if classic:
        if h is None or not (h > 0.0 and math.isfinite(h)):
            raise TransportConfigError(f"h: the classic profile needs the sample period (> 0 s), got {h!r}")
        if isinstance(settings, CanSettings):
            backend = {**backend, "classic": True}
    for settings_type, module_name, class_name in _BACKENDS:
        if isinstance(settings, settings_type):
            module = importlib.import_module(module_name)
            tr = getattr(module, class_name)(settings, run_id, subscribe, wait, **backend)
            if classic:  # imported like a backend: only when chosen
                return getattr(importlib.import_module(_CLASSIC[0]), _CLASSIC[1])(tr, h)
            return tr
    raise TransportConfigError(f"settings: unsupported type {type(settings).__name__}")
