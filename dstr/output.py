"""Exit codes and the one output helper that every command uses.

The command modules import these from here, never from :mod:`dstr.cli`, so the
CLI and its commands do not import each other.
"""

from __future__ import annotations

import json
import sys
from typing import Callable

__all__ = ["EXIT_OK", "EXIT_FAIL", "EXIT_USAGE", "EXIT_LOG_INCOMPLETE", "EXIT_INTERRUPTED", "emit"]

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
