"""Trace files: per-sample effects as CSV (``network.trace``).

A trace is CSV with a header and one row per sample k = 0..N. Its columns are any of
:data:`TRACE_COLUMNS`: ``jitter_s`` (s, >= 0), ``meas_lost`` and ``act_lost`` (0 or 1),
``noise_x1`` and ``noise_x2`` (state units). A column replaces that effect's seeded draw.
`dstr report LOG.mcap --latency-trace OUT.csv` writes one from a real-time run.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from plant_sim.effects import Realised, Trace

__all__ = ["TRACE_COLUMNS", "TraceError", "read_trace", "write_trace"]

TRACE_COLUMNS = ("jitter_s", "meas_lost", "act_lost", "noise_x1", "noise_x2")


class TraceError(ValueError):
    """A trace file that cannot be used; the message names the file, the column and the row."""


def read_trace(path: str | Path) -> Trace:
    """Read and check a trace file.

    Raises
    ------
    TraceError
        Missing or unreadable file, no header, an unknown or repeated column, a row of the
        wrong length, a value that is not a finite number, a negative jitter, or a loss
        flag that is not 0 or 1.
    """
    p = Path(path)
    try:
        with p.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise TraceError(f"cannot read the trace {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise TraceError(f"the trace {p} is not UTF-8 text: {exc}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise TraceError(f"the trace {p} is empty (it needs a header naming its columns: {', '.join(TRACE_COLUMNS)})")
    head = [c.strip() for c in rows[0]]
    for c in head:
        if c not in TRACE_COLUMNS:
            raise TraceError(f"the trace {p} has an unknown column {c!r} (known: {', '.join(TRACE_COLUMNS)})")
    if len(set(head)) != len(head):
        raise TraceError(f"the trace {p} names a column twice: {head}")
    body = rows[1:]
    if not body:
        raise TraceError(f"the trace {p} has a header and no rows (one row per sample k = 0..N)")
    vals = np.empty((len(body), len(head)))
    for i, r in enumerate(body):
        if len(r) != len(head):
            raise TraceError(f"the trace {p}, row k = {i}: {len(r)} values for {len(head)} columns")
        for j, c in enumerate(r):
            try:
                v = float(c)
            except ValueError:
                raise TraceError(f"the trace {p}, column {head[j]}, row k = {i}: {c.strip()!r} is not a number") from None
            if not math.isfinite(v):
                raise TraceError(f"the trace {p}, column {head[j]}, row k = {i}: {c.strip()!r} is not finite")
            vals[i, j] = v
    col = {c: vals[:, j].copy() for j, c in enumerate(head)}
    if "jitter_s" in col and (col["jitter_s"] < 0.0).any():
        i = int(np.argmax(col["jitter_s"] < 0.0))
        raise TraceError(f"the trace {p}, column jitter_s, row k = {i}: {float(col['jitter_s'][i]):g} s is negative "
                         "(an actuation cannot arrive before t_k + tau)")
    for c in ("meas_lost", "act_lost"):
        if c in col:
            bad = (col[c] != 0.0) & (col[c] != 1.0)
            if bad.any():
                i = int(np.argmax(bad))
                raise TraceError(f"the trace {p}, column {c}, row k = {i}: {float(col[c][i])!r} is not 0 or 1")
    noise = None
    if "noise_x1" in col or "noise_x2" in col:
        noise = np.zeros((len(body), 2))
        noise[:, 0] = col.get("noise_x1", 0.0)
        noise[:, 1] = col.get("noise_x2", 0.0)
    return Trace(col.get("jitter_s"), col.get("meas_lost"), col.get("act_lost"), noise, str(p))


def write_trace(path: str | Path, columns: dict[str, np.ndarray] | Realised) -> None:
    """Write a trace file; ``columns`` maps names of :data:`TRACE_COLUMNS` to per-sample arrays
    (a :class:`Realised` writes all five). Values are written with ``repr`` (round-trip exact)."""
    if isinstance(columns, Realised):
        columns = {"jitter_s": columns.jitter_s, "meas_lost": columns.meas_lost, "act_lost": columns.act_lost,
                   "noise_x1": columns.noise[:, 0], "noise_x2": columns.noise[:, 1]}
    names = [c for c in TRACE_COLUMNS if c in columns]
    unknown = sorted(set(columns) - set(TRACE_COLUMNS))
    if unknown:
        raise TraceError(f"unknown trace column {unknown[0]!r} (known: {', '.join(TRACE_COLUMNS)})")
    arrs = [np.asarray(columns[c], dtype=float) for c in names]
    n = {a.shape[0] for a in arrs}
    if len(n) != 1:
        raise TraceError(f"trace columns of different lengths: {dict(zip(names, (a.shape[0] for a in arrs)))}")
    with Path(path).open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*arrs):
            w.writerow([repr(float(v)) for v in row])
