"""In-process transport: a fan-out hub between threads of one process.

Hubs live in a module-level registry keyed by ``(hub_name, run_id)``; each
channel fans out to the :class:`queue.SimpleQueue` of every open endpoint
subscribed to it.  A hub disappears with its last endpoint.
"""

from __future__ import annotations

import queue
import threading
import time

from bus.settings import InprocSettings
from bus.transport import Channel, Received, Transport

__all__ = ["InprocTransport", "hub_count"]

_registry_lock = threading.Lock()


class _Hub:
    """Subscriber lists of one (hub_name, run_id)."""

    __slots__ = ("members", "by_channel")

    def __init__(self) -> None:
        self.members = 0
        # Lists are replaced, never mutated, so senders can iterate a snapshot.
        self.by_channel: dict[Channel, tuple[queue.SimpleQueue, ...]] = {c: () for c in Channel}


_hubs: dict[tuple[str, str], _Hub] = {}


def hub_count() -> int:
    """Number of live hubs (for tests and leak checks).

    Returns
    -------
    int
        Hubs with at least one open endpoint.
    """
    with _registry_lock:
        return len(_hubs)


class InprocTransport(Transport):
    """Endpoint on an in-process hub.

    Parameters
    ----------
    settings : InprocSettings
        Hub name.
    run_id : str
        Run id; only endpoints of the same run share a hub.
    subscribe : frozenset of Channel
        Channels to receive.
    """

    def __init__(self, settings: InprocSettings, run_id: str,
                 subscribe: frozenset[Channel]) -> None:
        super().__init__(run_id, subscribe)
        self.settings = settings
        self._key = (settings.hub_name, run_id)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._hub: _Hub | None = None

    def _open(self) -> None:
        with _registry_lock:
            hub = _hubs.get(self._key)
            if hub is None:
                hub = _hubs[self._key] = _Hub()
            hub.members += 1
            for ch in self.subscribe:
                hub.by_channel[ch] = hub.by_channel[ch] + (self._queue,)
            self._hub = hub

    def _close(self) -> None:
        with _registry_lock:
            hub, self._hub = self._hub, None
            if hub is None:
                return
            for ch in self.subscribe:
                # Identity removal: queues have no value equality.
                hub.by_channel[ch] = tuple(q for q in hub.by_channel[ch] if q is not self._queue)
            hub.members -= 1
            if hub.members == 0:
                _hubs.pop(self._key, None)

    def _send(self, channel: Channel, data) -> None:
        hub = self._hub
        if hub is None:
            return
        frame = bytes(data)
        for q in hub.by_channel[channel]:
            q.put((channel, frame))

    def _recv(self, timeout: float) -> Received | None:
        try:
            if timeout <= 0.0:
                channel, frame = self._queue.get_nowait()
            else:
                channel, frame = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        # Receipt is when the consumer takes the frame, as with a socket.
        return Received(channel, frame, time.time_ns())
