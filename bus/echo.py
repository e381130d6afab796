"""Loopback test peers: an echo (controller stand-in) and a ping (plant stand-in).

Run as a separate OS process so a test or benchmark crosses processes::

    python -m bus.echo echo --settings '<json>' --run-id RUN [--max-seconds S] [--wait spin]
    python -m bus.echo ping --settings '<json>' --run-id RUN --n N [--wait spin]

``--settings`` is :func:`bus.settings.settings_to_dict` as JSON.  Both
print ``READY`` once their transport is open and one JSON summary line at
exit.  ``echo`` answers every valid MEASUREMENT of the run with an
ACTUATION of the same seq until an END arrives; ``ping`` probes until the
echo answers, sends ``N`` measurements one at a time (each waits for its
answer), then an END.  Both stop by themselves: at END, after
``--max-seconds``, or when their parent process goes away.

:class:`PeerProcess` starts one with :mod:`subprocess` (never a fork of a
process holding a Zenoh session) and kills it on exit.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bus import codec
from bus.errors import BusError, CodecError, TransportError
from bus.settings import TransportSettings, settings_from_dict, settings_to_dict
from bus.transport import WAITS, Channel, Transport, open_transport

__all__ = ["serve_echo", "run_ping", "PeerProcess", "main"]

READY = "READY"
# Idle poll period [s]: how often a peer checks its deadline and parent.
_POLL_S = 0.1


def serve_echo(transport: Transport, run_tag: int, max_seconds: float,
               stop: threading.Event | None = None) -> dict[str, Any]:
    """Answer MEASUREMENT frames with ACTUATION frames until END.

    Parameters
    ----------
    transport : Transport
        Open transport subscribed to MEAS and END.
    run_tag : int
        Run tag frames must carry; others are counted and dropped.
    max_seconds : float
        Give up after this long [s].
    stop : threading.Event, optional
        Set to stop early (thread use).

    Returns
    -------
    dict
        ``{"echoed": int, "rejected": {kind_name: count}, "end": bool}``.
    """
    buf = bytearray(codec.ACTUATION_STRUCT.size)
    rejected: dict[str, int] = {}
    echoed = 0
    got_end = False
    parent = os.getppid()
    deadline = time.monotonic() + max_seconds
    while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
        rx = transport.recv(_POLL_S)
        if rx is None:
            if os.getppid() != parent:  # orphaned: the launcher died
                break
            continue
        if rx.channel is Channel.END:
            try:
                codec.decode(rx.data, run_tag)
            except CodecError as exc:
                rejected[exc.kind_name] = rejected.get(exc.kind_name, 0) + 1
                continue
            got_end = True
            break
        t0 = time.perf_counter_ns()
        try:
            seq, _send_ns, t, x1, _x2, _u = codec.unpack_measurement(rx.data, run_tag)
        except CodecError as exc:
            rejected[exc.kind_name] = rejected.get(exc.kind_name, 0) + 1
            continue
        step_ns = time.perf_counter_ns() - t0
        codec.pack_actuation_into(buf, 0, run_tag, seq, time.time_ns(), t, -x1,
                                  rx.recv_ns, step_ns)
        transport.send(Channel.ACT, buf)
        echoed += 1
    return {"echoed": echoed, "rejected": rejected, "end": got_end}


def run_ping(transport: Transport, run_tag: int, n: int, reply_timeout: float = 2.0,
             warmup_timeout: float = 10.0) -> dict[str, Any]:
    """Send ``n`` measurements one at a time, each waiting for its echo.

    Parameters
    ----------
    transport : Transport
        Open transport subscribed to ACT.
    run_tag : int
        Run tag of the frames.
    n : int
        Measurements to send after the warm-up (seq 1..n).
    reply_timeout : float
        Longest wait for one echo [s]; a miss counts as lost.
    warmup_timeout : float
        Longest wait for the first echo of the probe (seq 0) [s].

    Returns
    -------
    dict
        ``{"sent": n, "answered": int, "lost": int, "elapsed_s": float,
        "rtt_ns": list of int}``; ``elapsed_s`` [s] covers the n round trips
        (not the warm-up), ``rtt_ns`` [ns] is by ``time.perf_counter_ns``.

    Raises
    ------
    TransportError
        If the echo never answers the probe.
    """
    buf = bytearray(codec.MEASUREMENT_STRUCT.size)
    _await_echo(transport, run_tag, buf, warmup_timeout)
    rtts: list[int] = []
    lost = 0
    start = time.perf_counter()
    for seq in range(1, n + 1):
        t0 = time.perf_counter_ns()
        codec.pack_measurement_into(buf, 0, run_tag, seq, time.time_ns(), seq * 1e-3,
                                    float(seq), 0.0, 0.0)
        transport.send(Channel.MEAS, buf)
        if _wait_act(transport, run_tag, seq, reply_timeout):
            rtts.append(time.perf_counter_ns() - t0)
        else:
            lost += 1
    elapsed = time.perf_counter() - start
    end = bytearray(codec.END_STRUCT.size)
    codec.pack_end_into(end, 0, run_tag, n, time.time_ns(), 0)
    transport.send(Channel.END, end)
    return {"sent": n, "answered": len(rtts), "lost": lost, "elapsed_s": elapsed,
            "rtt_ns": rtts}


def _wait_act(transport: Transport, run_tag: int, seq: int, timeout: float) -> bool:
    """Wait for the ACTUATION answering ``seq``; stale answers are skipped."""
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return False
        rx = transport.recv(remaining)
        if rx is None:
            return False
        if rx.channel is not Channel.ACT:
            continue
        try:
            msg = codec.decode(rx.data, run_tag)
        except CodecError:
            continue
        if msg.seq == seq:
            return True


def _await_echo(transport: Transport, run_tag: int, buf: bytearray, timeout: float) -> None:
    """Probe with seq 0 until the echo answers (links and routes are up)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        codec.pack_measurement_into(buf, 0, run_tag, 0, time.time_ns(), 0.0, 0.0, 0.0, 0.0)
        transport.send(Channel.MEAS, buf)
        if _wait_act(transport, run_tag, 0, 0.05):
            # Drop answers to earlier probes so seq 1 starts clean.
            while transport.recv(0.02) is not None:
                pass
            return
    raise TransportError(f"no echo within {timeout} s")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bus.echo", description=__doc__.split("\n")[0])
    p.add_argument("role", choices=("echo", "ping"))
    p.add_argument("--settings", required=True, help="settings_to_dict() as JSON")
    p.add_argument("--run-id", required=True)
    p.add_argument("--n", type=int, default=100, help="ping: measurements to send")
    p.add_argument("--reply-timeout", type=float, default=2.0, help="ping: per echo [s]")
    p.add_argument("--warmup-timeout", type=float, default=10.0, help="ping: first echo [s]")
    p.add_argument("--max-seconds", type=float, default=60.0, help="echo: lifetime bound [s]")
    p.add_argument("--wait", choices=WAITS, default="block", help="how the peer waits for a frame")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m bus.echo``; returns the exit status."""
    args = _parse(argv)
    settings = settings_from_dict(json.loads(args.settings))
    run_tag = codec.run_tag_for(args.run_id)
    subscribe = {"echo": {Channel.MEAS, Channel.END}, "ping": {Channel.ACT}}[args.role]
    try:
        with open_transport(settings, args.run_id, frozenset(subscribe), args.wait) as tr:
            print(READY, flush=True)
            if args.role == "echo":
                result = serve_echo(tr, run_tag, args.max_seconds)
            else:
                result = run_ping(tr, run_tag, args.n, args.reply_timeout, args.warmup_timeout)
                result.pop("rtt_ns")
    except BusError as exc:
        print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}), flush=True)
        return 2
    print(json.dumps(result), flush=True)
    return 0


class PeerProcess:
    """A ``python -m bus.echo`` child process, killed on exit.

    Parameters
    ----------
    role : {"echo", "ping"}
        Which peer to run.
    settings : InprocSettings, ZenohSettings or CanSettings
        The child's transport settings (not inproc: that cannot cross processes).
    run_id : str
        Run identifier.
    extra_args : sequence of str
        More command-line options (e.g. ``["--n", "50"]``).
    """

    def __init__(self, role: str, settings: TransportSettings, run_id: str,
                 extra_args: tuple[str, ...] | list[str] = ()) -> None:
        self.cmd = [
            # -P: no cwd on sys.path, so stray files there cannot shadow modules.
            sys.executable, "-P", "-m", "bus.echo", role,
            "--settings", json.dumps(settings_to_dict(settings)),
            "--run-id", run_id, *extra_args,
        ]
        self.proc: subprocess.Popen | None = None
        self._stderr = None
        self._buf = b""
        self.lines: list[str] = []

    def start(self, ready_timeout: float = 15.0) -> "PeerProcess":
        """Start the child and wait for its ``READY`` line.

        Parameters
        ----------
        ready_timeout : float
            Longest wait for READY [s].

        Returns
        -------
        PeerProcess
            ``self``.

        Raises
        ------
        TransportError
            If the child exits or stays silent.
        """
        env = dict(os.environ)
        # The child must import this very bus package, installed or not.
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        # stderr to a file: a pipe nobody drains could block a chatty child.
        self._stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            self.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=self._stderr, env=env,
        )
        deadline = time.monotonic() + ready_timeout
        while READY not in self.lines:
            if not self._read_line(deadline - time.monotonic()):
                err = self._stderr_tail()
                self.kill()
                raise TransportError(f"peer {self.cmd[4]} not ready: {err}")
        return self

    def _read_line(self, timeout: float) -> bool:
        """Read one more stdout line within ``timeout`` [s]; False if none."""
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + max(0.0, timeout)
        while b"\n" not in self._buf:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            ready, _, _ = select.select([fd], [], [], remaining)
            if not ready:
                return False
            chunk = os.read(fd, 65536)
            if not chunk:
                return False
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        self.lines.append(line.decode(errors="replace").strip())
        return True

    def _stderr_tail(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        tail = self._stderr.read().decode(errors="replace")[-2000:]
        state = "running" if self.proc.poll() is None else f"exit {self.proc.returncode}"
        return f"({state}) {tail or 'no output'}"

    def result(self, timeout: float = 10.0) -> dict[str, Any]:
        """Wait for the child's JSON summary line and exit.

        Parameters
        ----------
        timeout : float
            Longest wait [s].

        Returns
        -------
        dict
            The summary (``{"error": ...}`` if the child failed).

        Raises
        ------
        TransportError
            If no summary arrives in time.
        """
        deadline = time.monotonic() + timeout
        while self._read_line(deadline - time.monotonic()):
            if self.lines[-1].startswith("{"):
                summary = json.loads(self.lines[-1])
                try:
                    self.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
                return summary
        raise TransportError(f"peer {self.cmd[4]} gave no summary: {self._stderr_tail()}")

    def kill(self) -> None:
        """Kill the child if still running and reap it (idempotent)."""
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        for stream in (proc.stdout, self._stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> "PeerProcess":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.kill()


if __name__ == "__main__":
    sys.exit(main())
