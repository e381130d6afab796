"""CAN FD transport through python-can (``udp_multicast`` or ``socketcan``).

Each channel maps to a fixed standard id (:mod:`bus.canids`); the frame is
the codec bytes unchanged (24, 48 or 64 B, all CAN FD lengths).

udp_multicast on this host.  The stock python-can bus works with an
interface-local group (``ff11::/16``) and ``hop_limit=0`` without changes:
it joins the group with interface index 0, so the kernel picks the device
of the ``ff00::/8`` multicast route (``lo`` has no multicast route, so it
cannot be pinned there -- sends fail with ENETUNREACH).  Linux then loops
each datagram back to local members of the group and drops the outgoing
copy, twice over: hop limit 0, and interface-local scope is never put on a
non-loopback wire.  No MLD report is sent for scopes below link-local.
Verified here: 2000 frames, 2000 received, 0 packets on the NIC
(``Ip6OutDiscards`` +2000).

Quirks.  A udp_multicast bus hears its own frames, and every bus bound to
the same UDP port hears every group joined on that port, so runs must use
distinct ports (:func:`bus.ports.free_udp_port`) and receivers filter by
CAN id (in the kernel, by a socket filter: see :meth:`CanTransport._attach_id_filter`) and by
run tag in the codec.  python-can's udp_multicast needs
``msgpack`` (the ``python-can[multicast]`` extra).  python-can binds the
socket to ``[::]:<port>``, so unicast UDP sent to that port from the
network would reach it too; it only ever sends to the group, and every
frame is still checked by CAN id here and by length, version and run tag
in the codec.  The receive buffer is raised to 1 MiB on both interfaces,
past ``net.core.rmem_max`` where the process may (the default held ~170
frames: a recorder that fell behind the loop lost the last frames of a run,
over udp_multicast on a busy host and over socketcan in the vcan VM).
socketcan is opened with ``receive_own_messages=False``, so there an
endpoint does not hear itself, and with a kernel filter (CAN_RAW_FILTER) for the ids it
subscribes to, so that the other traffic of a real bus never reaches it.
"""

from __future__ import annotations

import math
import select
import socket
import time

import can

from bus.canids import ACTUATION_ID, END_ID, MEASUREMENT_ID, TELEMETRY_ID
from bus.classic import CLASSIC_IDS
from bus.errors import TransportConfigError, TransportError
from bus.settings import CanSettings
from bus.transport import Channel, Received, Transport, channel_index

__all__ = ["CanTransport", "CAN_ID_BY_CHANNEL", "CHANNEL_BY_CAN_ID", "bus_kwargs"]

#: Channel -> CAN id.
CAN_ID_BY_CHANNEL: dict[Channel, int] = {
    Channel.MEAS: MEASUREMENT_ID,
    Channel.ACT: ACTUATION_ID,
    Channel.TELE: TELEMETRY_ID,
    Channel.END: END_ID,
}
#: CAN id -> channel.
CHANNEL_BY_CAN_ID: dict[int, Channel] = {v: k for k, v in CAN_ID_BY_CHANNEL.items()}
# The send path's lookup: by channel_index, as in the other transports (hashing a member allocates).
_CAN_ID_BY_INDEX = tuple(CAN_ID_BY_CHANNEL[c] for c in Channel)

# Bound on one blocking send [s]; a local socket send never needs more.
_SEND_TIMEOUT_S = 1.0
# Receive buffer asked for [bytes]: the 208 KiB default holds only ~170 udp_multicast
# frames, so a reader that stalls briefly (a recorder) lost frames; socketcan likewise.
_RCVBUF_BYTES = 1 << 20


def bus_kwargs(settings: CanSettings) -> dict:
    """Keyword arguments for :func:`can.Bus` (after the open-time checks).

    Parameters
    ----------
    settings : CanSettings
        The settings.

    Returns
    -------
    dict
        ``interface``, ``channel`` and the interface's own options.

    Raises
    ------
    TransportConfigError
        If udp_multicast has no port chosen (``port == 0``).
    """
    if settings.interface == "udp_multicast":
        if settings.port == 0:
            raise TransportConfigError(
                "port: 0 means 'not chosen'; pick one per run (bus.ports.free_udp_port)"
            )
        return {
            "interface": "udp_multicast",
            "channel": settings.channel,
            "port": settings.port,
            "hop_limit": settings.hop_limit,
            "fd": True,
            "receive_own_messages": False,
        }
    return {
        "interface": "socketcan",
        "channel": settings.channel,
        "fd": True,
        "receive_own_messages": False,
    }


#: SO_RCVBUFFORCE, which the socket module does not name (Linux): SO_RCVBUF past
#: ``net.core.rmem_max``, for a process with CAP_NET_ADMIN.
_SO_RCVBUFFORCE = 33
#: SO_ATTACH_FILTER (Linux), which the socket module does not name: a classic BPF program.
_SO_ATTACH_FILTER = 26
#: Where a udp_multicast datagram holds the CAN id, as a socket filter sees it: the 8-byte UDP
#: header, then python-can's msgpack map (``pack_message``): its map byte, "timestamp" and a
#: float64, "arbitration_id", the uint16 marker 0xcd, then the id (ids 256-65535, as ours).
_UDP_ID_OFFSET = 8 + 1 + 10 + 9 + 15 + 1
#: Largest udp_multicast datagram read [bytes]: python-can's own receive buffer (a CAN FD frame's
#: msgpack map is under 200 bytes).
_DGRAM_MAX = 4096


class CanTransport(Transport):
    """Endpoint on a python-can bus.

    Parameters
    ----------
    settings : CanSettings
        Interface settings.
    run_id : str
        Run identifier (not on the wire: runs are separated by port, and by
        the run tag inside each frame).
    subscribe : frozenset of Channel
        Channels to receive; frames with other ids (own sends!) are dropped.
    wait : {"block", "park", "spin"}
        "spin" polls the socket with a zero timeout; "park" is "block" (the reader already
        sleeps in the socket itself: no thread of ours on the delivery path).
    classic : bool
        Classic CAN frames (8 bytes, no FD, no bit-rate switch) on the classic ids
        (:data:`bus.classic.CLASSIC_IDS`): the transport under the classic profile's wrapper.
    """

    CAN_SPIN = True

    def __init__(self, settings: CanSettings, run_id: str,
                 subscribe: frozenset[Channel], wait: str = "block", classic: bool = False) -> None:
        super().__init__(run_id, subscribe, wait)
        self.settings = settings
        self.classic = bool(classic)
        self._id_of = CLASSIC_IDS if self.classic else _CAN_ID_BY_INDEX
        self._channel_of = {i: c for i, c in zip(self._id_of, Channel)}
        self._ids = frozenset(self._id_of[channel_index(c)] for c in self.subscribe)
        self._fd = not self.classic
        self._bus: can.BusABC | None = None
        self._sock: socket.socket | None = None  # udp_multicast: the bus's socket, read directly
        self._poll = None
        self._unpack = None

    def _open(self) -> None:
        kwargs = bus_kwargs(self.settings)
        if self.settings.interface == "socketcan" and self._ids:
            # in the kernel (CAN_RAW_FILTER): a frame of another id on a busy real bus never
            # wakes this process (udp_multicast: a socket filter, _attach_id_filter)
            kwargs["can_filters"] = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._ids)]
        try:
            self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            raise TransportError(
                f"cannot open CAN bus {kwargs['interface']}:{kwargs['channel']}: {exc}"
            ) from exc
        self.widen_receive_buffer(_RCVBUF_BYTES)
        if self.settings.interface == "udp_multicast" and self._ids:
            # Receive by reading the socket and unpacking python-can's msgpack map here: its
            # recv selects, reads the kernel's timestamp, builds and validates a can.Message and
            # logs, for every frame (most of a recorder's receive). A duplicate of the descriptor
            # (the same socket; python-can keeps owning its own), read with MSG_DONTWAIT, so
            # python-can's blocking sends are unchanged.
            import msgpack

            self._unpack = msgpack.unpackb
            self._sock = socket.fromfd(self._bus.fileno(), socket.AF_INET6, socket.SOCK_DGRAM)
            self._poll = select.poll()
            self._poll.register(self._sock, select.POLLIN)
            if self._ids != frozenset(self._id_of):
                self._attach_id_filter()

    def _attach_id_filter(self) -> None:
        """udp_multicast's counterpart of socketcan's CAN_RAW_FILTER: a classic BPF socket filter
        that drops, in the kernel, the datagrams of CAN ids this endpoint does not subscribe to
        (its own frames, looped back, among them), so that a loop process wakes once a period
        instead of once a frame. It reads the id where python-can's msgpack layout puts it
        (:data:`_UDP_ID_OFFSET`, checked by its uint16 marker); a datagram of another layout is
        kept, and _recv filters it as before."""
        import ctypes
        import struct

        ids = sorted(self._ids)
        n = len(ids)
        prog = [(0x30, 0, 0, _UDP_ID_OFFSET - 1),  # ldb: msgpack's uint16 marker before the id
                (0x15, 0, n + 2, 0xCD),            # not it: another layout, to the accept
                (0x28, 0, 0, _UDP_ID_OFFSET)]      # ldh: the id (big-endian, as msgpack has it)
        prog += [(0x15, n - j, 0, i) for j, i in enumerate(ids)]  # one of ours: to the accept
        prog += [(0x06, 0, 0, 0), (0x06, 0, 0, 0xFFFFFFFF)]      # drop; accept (whole datagram)
        code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in prog))
        try:  # on the endpoint's duplicate of the socket (a filter belongs to the socket)
            self._sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER,
                                  struct.pack("HP", len(prog), ctypes.addressof(code)))  # sock_fprog
        except OSError:
            pass  # no socket filters here: _recv drops those frames in Python, as without it

    def widen_receive_buffer(self, nbytes: int) -> int | None:
        """Ask for a receive buffer of ``nbytes`` on the open socket (best effort).

        SO_RCVBUFFORCE where the process may pass ``net.core.rmem_max`` (CAP_NET_ADMIN), else
        SO_RCVBUF, which the kernel caps at it (212,992 bytes on a stock kernel: a few hundred
        frames).

        Returns
        -------
        int or None
            The size the kernel reports (twice what it granted: its bookkeeping), or None
            when the bus has no socket.
        """
        try:
            fd = self._bus.fileno()
        except Exception:  # noqa: BLE001 - a bus without a socket has no buffer to widen
            return None
        if fd is None or fd < 0:
            return None
        if self.settings.interface == "udp_multicast":
            family, kind = socket.AF_INET6, socket.SOCK_DGRAM
        else:
            family, kind = socket.AF_CAN, socket.SOCK_RAW
        # fromfd duplicates the descriptor: python-can keeps owning its socket.
        with socket.fromfd(fd, family, kind) as dup:
            for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
                try:
                    dup.setsockopt(socket.SOL_SOCKET, opt, nbytes)
                    break
                except OSError:
                    continue
            return dup.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def _close(self) -> None:
        sock, self._sock, self._poll = self._sock, None, None
        if sock is not None:
            sock.close()
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def _send(self, channel: Channel, data) -> None:
        fd = self._fd
        msg = can.Message(
            arbitration_id=self._id_of[channel_index(channel)], data=bytes(data),
            is_fd=fd, bitrate_switch=fd, is_extended_id=False,
        )
        try:
            self._bus.send(msg, timeout=_SEND_TIMEOUT_S)
        except can.CanError as exc:
            raise TransportError(f"CAN send on {channel.value} failed: {exc}") from exc

    def _recv(self, timeout: float) -> Received | None:
        if self._sock is not None:
            return self._recv_datagram(timeout)
        bus, ids, channel_of = self._bus, self._ids, self._channel_of
        deadline = time.monotonic() + timeout
        remaining = timeout
        while True:
            try:
                msg = bus.recv(remaining)
            except can.CanError as exc:
                raise TransportError(f"CAN receive failed: {exc}") from exc
            if msg is None:
                return None
            recv_ns = time.time_ns()
            if msg.arbitration_id in ids and not msg.is_extended_id:
                return Received(channel_of[msg.arbitration_id], bytes(msg.data), recv_ns)
            # Not ours (e.g. our own frame): keep reading within the budget;
            # at 0 s left this still drains frames already queued.
            remaining = max(0.0, deadline - time.monotonic())

    def _recv_datagram(self, timeout: float) -> Received | None:
        """udp_multicast: the next frame of ours from the socket, waiting up to ``timeout`` [s].

        A datagram is python-can's msgpack map of a message (``pack_message``); one that is not,
        or whose id or data are not a CAN id and bytes, raises TransportError, as python-can's own
        receive does. A frame of another id or an extended id is skipped, as :meth:`_recv` skips
        it. None means nothing of ours is queued: past the deadline the socket is still drained
        of what it holds, as python-can's receive loop drained it.
        """
        sock, ids, channel_of, unpack = self._sock, self._ids, self._channel_of, self._unpack
        deadline = time.monotonic() + timeout
        while True:
            try:
                data = sock.recv(_DGRAM_MAX, socket.MSG_DONTWAIT)
            except BlockingIOError:
                # nothing queued: wait for the socket within the budget (at 0 s, return)
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return None
                try:
                    self._poll.poll(math.ceil(left * 1e3))  # ms; poll, not select: any descriptor number
                except OSError as exc:
                    raise TransportError(f"CAN receive failed: waiting for the socket: {exc}") from exc
                continue
            except OSError as exc:
                raise TransportError(f"CAN receive failed: {exc}") from exc
            recv_ns = time.time_ns()
            try:
                m = unpack(data, raw=False)
                # python-can's defaults for a key its map leaves out
                cid, ext = m["arbitration_id"], m.get("is_extended_id", True)
                if type(cid) is not int:
                    raise TypeError(f"arbitration_id {cid!r}")
                if cid in ids and not ext:
                    payload = m["data"]
                    if type(payload) is not bytes:  # msgpack's bin type, as python-can packs data
                        raise TypeError(f"data of type {type(payload).__name__}")
                    return Received(channel_of[cid], payload, recv_ns)
            except Exception as exc:  # noqa: BLE001 - msgpack's errors, a non-map, a missing key, bad types
                raise TransportError(f"CAN receive failed: a datagram of {len(data)} B on the group is not a "
                                     f"python-can message ({type(exc).__name__}: {exc})") from exc

