"""`dstr report LOG.mcap` and `dstr replay LOG.mcap`: the commands around :mod:`recording`.

A path that is not a dstr log (missing, empty, not MCAP, no ``dstr.config``
record, or a logged config that no longer validates) is bad input: one line that
names the file and the problem, exit 2.
"""

from __future__ import annotations

import argparse
import sys

from dstr.config import ConfigError, config_from_dict, validate
from dstr.output import EXIT_FAIL, EXIT_OK, EXIT_USAGE, emit

__all__ = ["cmd_report", "cmd_replay", "load_log", "LogInputError"]


class LogInputError(ValueError):
    """A file given as a log that cannot be read as one (the message names file and problem)."""


def load_log(path: str):
    """Read a dstr MCAP log in one pass, with its validated config: ``(LogData, LogArrays,
    applied, Config)`` (:func:`recording.logread.read_arrays`).

    Raises
    ------
    LogInputError
        The file is missing, empty, not MCAP, or has no usable ``dstr.config`` record.
    """
    from pathlib import Path

    from recording.logread import LogFormatError, read_arrays

    p = Path(path)
    if not p.is_file():
        raise LogInputError(f"{path}: log not found")
    if p.stat().st_size == 0:
        raise LogInputError(f"{path}: empty file, not an MCAP log")
    try:  # the reader checks the MCAP magic first
        L, a, applied = read_arrays(p)
    except LogFormatError as exc:
        raise LogInputError(f"{path}: {exc}") from None
    try:
        d = L.config
    except ValueError as exc:
        raise LogInputError(f"{path}: its dstr.config record is not valid JSON ({exc})") from None
    if d is None:
        why = f" (the file ends early: {L.error})" if L.error else ""
        raise LogInputError(f"{path}: no dstr.config metadata record, so not a dstr log{why}")
    try:
        cfg = config_from_dict(d)
        validate(cfg)
    except ConfigError as exc:
        raise LogInputError(f"{path}: its logged config is not valid: {exc}") from None
    return L, a, applied, cfg


def _load_or_say(command: str, path: str):
    """:func:`load_log`, or None after one line on stderr naming the file and the problem."""
    try:
        return load_log(path)
    except LogInputError as exc:
        print(f"dstr {command}: {exc}", file=sys.stderr)
        return None


def cmd_report(args: argparse.Namespace) -> int:
    from recording.report import report_log, report_text, write_csv, write_plots

    loaded = _load_or_say("report", args.log)
    if loaded is None:
        return EXIT_USAGE
    L, a, applied, cfg = loaded
    summary, sys_, V = report_log(L, a, cfg, args.log, applied)
    name = summary["run"].get("run_id") or args.log  # what the plots and the layout name the run
    if args.csv and a.n:
        write_csv(args.csv, sys_, a, V)
        summary["csv"] = args.csv
    if getattr(args, "latency_trace", None):
        from recording.report import latency_trace
        from plant_sim.trace_file import write_trace

        try:
            cols = latency_trace(L, applied, cfg)
        except ValueError as exc:
            raise ConfigError(f"--latency-trace: {exc}") from None
        try:
            write_trace(args.latency_trace, cols)
        except OSError as exc:
            raise ConfigError(f"--latency-trace: cannot write {args.latency_trace!r}: {exc.strerror}") from None
        summary["latency_trace"] = {"path": args.latency_trace, "samples": len(cols["jitter_s"]),
                                    "act_lost": int(sum(cols["act_lost"]))}
    if getattr(args, "foxglove_layout", None):
        from recording.foxglove import layout_json

        try:
            with open(args.foxglove_layout, "w") as f:
                f.write(layout_json(sys_, name))
        except OSError as exc:
            raise ConfigError(f"--foxglove-layout: cannot write {args.foxglove_layout!r}: {exc.strerror}") from None
        summary["foxglove_layout"] = args.foxglove_layout
    if args.plots and a.n:
        summary["plots"] = write_plots(args.plots, sys_, a, V, summary.get("latency"), name, applied)
    emit(summary, args.json, lambda: report_text(summary))
    return EXIT_OK if a.n else EXIT_FAIL


def cmd_replay(args: argparse.Namespace) -> int:
    from recording.replay import replay_log, replay_text

    loaded = _load_or_say("replay", args.log)
    if loaded is None:
        return EXIT_USAGE
    L, a, _, cfg = loaded
    res = replay_log(L, a, cfg)
    res["log"] = args.log
    emit(res, args.json, lambda: replay_text(res))
    return EXIT_OK if res["ok"] else EXIT_FAIL
