"""Raw transport round-trip measurement (48-byte MEAS out, ACT back).

The echo runs in a separate OS process (``python -m bus.echo echo``) for
Zenoh and CAN, and in a thread for the in-process hub (which cannot cross
processes).  Frames go one at a time; each waits for its echo.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any, Callable

from bus import codec
from bus.echo import PeerProcess, run_ping, serve_echo
from bus.settings import InprocSettings, TransportSettings
from bus.transport import Channel, open_transport

__all__ = ["measure_roundtrip", "percentile"]


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile.

    Parameters
    ----------
    sorted_values : list of float
        Ascending values, non-empty.
    q : float
        Percentile in 0..100.

    Returns
    -------
    float
        The smallest value with at least ``q`` % of values at or below it.
    """
    k = max(0, min(len(sorted_values) - 1, int(-(-q * len(sorted_values) // 100)) - 1))
    return sorted_values[k]


def measure_roundtrip(
    settings_factory: Callable[[str], TransportSettings],
    n: int,
    *,
    reply_timeout: float = 2.0,
    warmup_timeout: float = 10.0,
    run_id: str | None = None,
    wait: str = "block",
    echo_wait: str = "block",
) -> dict[str, Any]:
    """Measure the transport round trip against an echo peer.

    Parameters
    ----------
    settings_factory : callable
        ``settings_factory(role)`` gives the settings of ``role`` "main" (this
        process) or "echo" (the peer); e.g. for Zenoh each listens on its
        own endpoint and connects to the other's.
    n : int
        Round trips to time (after a warm-up probe).
    reply_timeout : float
        Longest wait for one echo [s]; a miss counts as lost.
    warmup_timeout : float
        Longest wait for the echo to come up [s].
    run_id : str, optional
        Run id; a unique one by default.
    wait, echo_wait : {"block", "park", "spin"}
        How this side and the echo wait for a frame (:mod:`bus.transport`).

    Returns
    -------
    dict
        ``n``, ``answered``, ``lost``, ``rtt_p50_s``, ``rtt_p99_s``,
        ``rtt_max_s`` [s] and ``roundtrips_per_s`` [1/s].
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    run_id = run_id or f"rt-{os.getpid()}-{time.time_ns()}"
    run_tag = codec.run_tag_for(run_id)
    main_settings = settings_factory("main")
    echo_settings = settings_factory("echo")
    peer: PeerProcess | None = None
    thread: threading.Thread | None = None
    stop = threading.Event()
    with open_transport(main_settings, run_id, frozenset({Channel.ACT}), wait) as main:
        try:
            if isinstance(echo_settings, InprocSettings):
                echo = open_transport(echo_settings, run_id,
                                      frozenset({Channel.MEAS, Channel.END})).open()

                def _serve() -> None:
                    with echo:
                        serve_echo(echo, run_tag, warmup_timeout + n * reply_timeout, stop)

                thread = threading.Thread(target=_serve, name="bus-echo", daemon=True)
                thread.start()
            else:
                bound = warmup_timeout + n * reply_timeout + 5.0
                peer = PeerProcess("echo", echo_settings, run_id,
                                   ["--max-seconds", str(bound), "--wait", echo_wait]).start()
            ping = run_ping(main, run_tag, n, reply_timeout, warmup_timeout)
        finally:
            stop.set()
            if thread is not None:
                thread.join(5.0)
            if peer is not None:
                try:
                    peer.result(timeout=3.0)  # it stops at END
                except Exception:  # a slow or failed echo is killed below anyway
                    pass
                peer.kill()
    rtts = sorted(x * 1e-9 for x in ping["rtt_ns"])
    nan = float("nan")
    return {
        "n": n,
        "answered": ping["answered"],
        "lost": ping["lost"],
        "rtt_p50_s": percentile(rtts, 50) if rtts else nan,
        "rtt_p99_s": percentile(rtts, 99) if rtts else nan,
        "rtt_max_s": rtts[-1] if rtts else nan,
        "roundtrips_per_s": ping["answered"] / ping["elapsed_s"] if ping["elapsed_s"] > 0 else nan,
    }
