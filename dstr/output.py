"""Exit codes, the one output helper that every command uses, and the sweeps' output files.

The command modules import these from here, never from :mod:`dstr.cli`, so the
CLI and its commands do not import each other.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

from dstr.config import ConfigError

__all__ = ["EXIT_OK", "EXIT_FAIL", "EXIT_USAGE", "EXIT_LOG_INCOMPLETE", "EXIT_INTERRUPTED", "emit", "prepare_out",
           "emit_result"]

#: Success.
EXIT_OK = 0
#: The run failed: diverged, peer lost, replay mismatch.
EXIT_FAIL = 1
#: Bad input (config, arguments, a file that is not a dstr log), before anything starts.
EXIT_USAGE = 2
#: The control run completed, but its log misses frames (or could not be written): a job
#: that relies on the log must not take this for success.
EXIT_LOG_INCOMPLETE = 3
#: Interrupted by SIGINT or SIGTERM.
EXIT_INTERRUPTED = 130


def emit(obj: dict, as_json: bool, human: Callable[[], str]) -> None:
    """Print one JSON object on stdout (human text to stderr), or the human text on stdout."""
    if as_json:
        text = human()
        if text:
            print(text, file=sys.stderr)
        print(json.dumps(obj, allow_nan=False))
    else:
        print(human())


def prepare_out(args: argparse.Namespace, sw) -> Path:
    """The output directory (``--out``, else ``[sweep].out``), created; ``--json PATH``'s directory checked."""
    out = Path(args.out if args.out is not None else sw.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create output directory {str(out)!r}: {exc.strerror}") from None
    if args.json_path not in (None, "-") and not Path(args.json_path).parent.is_dir():
        raise ConfigError(f"--json {args.json_path!r}: directory {str(Path(args.json_path).parent)!r} does not exist")
    return out


def emit_result(args: argparse.Namespace, obj: dict, csv_path: Path, json_path: Path, table: str, n_plots: int) -> None:
    """Write ``obj`` to ``json_path``, print the table and what was written (to stderr with
    ``--json -``, which prints the object on stdout), and write ``--json PATH``."""
    text = json.dumps(obj, allow_nan=False, indent=1)
    json_path.write_text(text + "\n", encoding="utf-8")
    human = table + f"\nwrote {csv_path}, {json_path}" + (f", {n_plots} plots" if n_plots else "") + \
        f" ({obj['wall_s']:.2f} s)"
    to_stdout = args.json_path == "-"
    print(human, file=sys.stderr if to_stdout else sys.stdout)
    if to_stdout:
        print(json.dumps(obj, allow_nan=False))
    elif args.json_path:
        try:
            Path(args.json_path).write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot write --json {args.json_path!r}: {exc.strerror}") from None
