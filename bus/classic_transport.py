"""A transport that carries the classic-CAN profile over any backend.

The processes of the loop pack and read fd64 frames (:mod:`bus.codec`) whatever the profile;
this wrapper turns each one into classic frames on send and back on receive
(:mod:`bus.classic`), so the profile is a property of the wire alone. Over CAN the frames
are classic CAN frames (no FD, no bit-rate switch) on the classic ids; over Zenoh and the
in-process hub they are the same 8 bytes on the channel's key.

Frames the wrapper refuses (a bad CRC, an old counter, half a telemetry) are counted by
reason (:meth:`ClassicTransport.frame_counters`) and kept, with their bytes, for the recorder
(:meth:`ClassicTransport.take_rejected`), which logs them on ``/dstr/rejected``.
"""

from __future__ import annotations

import collections
import time

from bus.classic import ClassicDecoder, ClassicEncoder, SendGapError
from bus.codec import run_tag_for
from bus.errors import TransportError
from bus.transport import Received, Transport, channel_index

__all__ = ["ClassicTransport", "REJECTED_KEPT"]

#: Rejected frames kept for :meth:`ClassicTransport.take_rejected` (the oldest go first).
REJECTED_KEPT = 4096


class ClassicTransport(Transport):
    """The classic profile over ``inner``.

    Parameters
    ----------
    inner : Transport
        The backend endpoint (new, not yet open); its subscriptions and wait mode are this one's.
    h : float
        Sample period [s]: receivers rebuild a frame's sample time as ``seq * h``.
    """

    CAN_SPIN = True
    CAN_PARK = True

    def __init__(self, inner: Transport, h: float) -> None:
        super().__init__(inner.run_id, inner.subscribe, inner.wait)
        self.inner = inner
        tag = run_tag_for(inner.run_id)
        self._enc = ClassicEncoder(tag, float(h))
        self._dec = ClassicDecoder(tag, float(h))
        self._rejected: collections.deque = collections.deque(maxlen=REJECTED_KEPT)

    def _open(self) -> None:
        self.inner.open()

    def _close(self) -> None:
        self.inner.close()

    def _send(self, channel, data) -> None:
        try:
            frames = self._enc.encode(channel_index(channel), data)
        except SendGapError as exc:
            raise TransportError(str(exc)) from None
        for f in frames:
            self.inner.send(channel, f)

    def _recv(self, timeout: float) -> Received | None:
        deadline = time.monotonic() + timeout
        remaining = timeout
        inner, dec = self.inner, self._dec
        while True:
            rx = inner.recv(remaining)
            if rx is None:
                return None
            frame, reason = dec.decode(channel_index(rx.channel), rx.data)
            if dec.evicted:  # telemetry parts 0 whose part 1 never came
                for data in dec.evicted:
                    self._rejected.append((Received(rx.channel, data, rx.recv_ns), "tele_incomplete"))
                dec.evicted.clear()
            if frame is not None:
                return Received(rx.channel, frame, rx.recv_ns)
            if reason is not None:
                self._rejected.append((rx, reason))
            # a telemetry part 0 (held for its part 1) or a refused frame: read on
            remaining = max(0.0, deadline - time.monotonic())

    def frame_counters(self) -> dict:
        """Frames this endpoint refused, by reason, and ``saturated``: the signals it sent
        clamped to the int16 range."""
        out = dict(self._dec.rejected)
        if self._enc.saturated:
            out["saturated"] = self._enc.saturated
        return out

    def take_rejected(self) -> list:
        """The refused frames since the last call: ``(Received, reason)`` pairs, oldest first."""
        out = list(self._rejected)
        self._rejected.clear()
        return out

    @property
    def dropped(self) -> dict:
        """The backend's frames dropped for a full receive queue (Zenoh's recorder queue), by
        channel; empty where the backend keeps no such count."""
        return getattr(self.inner, "dropped", {})

    def widen_receive_buffer(self, nbytes: int) -> int | None:
        """The backend's :meth:`bus.can_transport.CanTransport.widen_receive_buffer`, where it has one."""
        widen = getattr(self.inner, "widen_receive_buffer", None)
        return widen(nbytes) if widen is not None else None
