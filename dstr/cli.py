"""The `dstr` command line (names fixed by DESIGN.md).

Exit codes: 0 success, 1 the run failed (diverged, peer lost, replay
mismatch), 2 bad input (config, arguments), 130 interrupted.
"""

from __future__ import annotations

import os

# One OpenBLAS thread: the project's matrices are 2x2 to 4x4, and OpenBLAS's own thread pool
# beside numba's turns each expm from ~13 us into ~1 ms. Set before NumPy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import re
import sys

from dstr.config import ConfigError
from dstr.output import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    """argparse with bad arguments reported in one line (exit 2), ``-1e-3``, ``-inf`` or
    ``-0.5,0`` read as a (negative) value, so that the range check names the key (no option
    of dstr starts with a digit), and no abbreviated options (``dstr continuous --h 1`` was
    ``--help``)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-(\d|\.\d|inf|nan)", re.IGNORECASE)

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _float_list(text: str, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("empty list")
    return vals


def _seconds_list(text: str) -> tuple[float, ...]:
    return _float_list(text, "seconds")


def _number_list(text: str) -> tuple[float, ...]:
    return _float_list(text, "numbers")


def _name_list(text: str) -> tuple[str, ...]:
    """Comma-separated names (``plain,sigma``); whether they name anything is checked later,
    with the key (``--law: sweep.laws ...``)."""
    vals = tuple(v.strip() for v in text.split(",") if v.strip())
    if not vals:
        raise argparse.ArgumentTypeError("empty list")
    return vals


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="dstr", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    c = sub.add_parser("continuous", help="integrate the seed's continuous 7-state closed loop")
    c.add_argument("--config", default=None, help="a TOML file or a shipped config's name (default: default)")
    c.add_argument("--method", choices=("rk4", "ivp"), default="rk4")
    c.add_argument("--csv", default=None, help="write every sample in the seed's CSV format")
    c.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    s = sub.add_parser("sweep", help="sweep sample period h and latency tau in process")
    s.add_argument("--config", default=None, help="a TOML file or a shipped config's name (default: default)")
    s.add_argument("--h", type=_seconds_list, default=None, help="comma-separated sample periods (s)")
    s.add_argument("--tau", type=_seconds_list, default=None, help="comma-separated latencies (s)")
    s.add_argument("--duration", type=float, default=None)
    s.add_argument("--out", default=None, help="output directory (default [sweep].out)")
    s.add_argument("--json", dest="json_path", default=None, help="write the JSON result to this path ('-' = stdout)")
    s.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    s.add_argument("--no-boundaries", action="store_true", help="skip the stability-boundary bisections")
    s.add_argument("--jitter", type=_seconds_list, default=None,
                   help="Monte Carlo: comma-separated uniform jitter bounds (s)")
    s.add_argument("--meas-loss", type=_number_list, default=None,
                   help="Monte Carlo: comma-separated Bernoulli measurement loss rates (0..1)")
    s.add_argument("--act-loss", type=_number_list, default=None,
                   help="Monte Carlo: comma-separated Bernoulli actuation loss rates (0..1)")
    s.add_argument("--noise", type=_number_list, default=None,
                   help="Monte Carlo: comma-separated sensor noise sigmas (state units, both states)")
    s.add_argument("--seeds", type=int, default=None, help="Monte Carlo replications per grid point")
    s.add_argument("--dask", default=None, help="run the lanes on this Dask distributed scheduler (tcp://HOST:PORT)")
    s.add_argument("--law", type=_name_list, default=None, metavar="LIST",
                   help="compare these adaptive laws (comma-separated: plain, normalised, sigma, switching_sigma, "
                        "e_mod, projection, dead_zone) on the same grid and seeds, each with its [adaptation.<law>] "
                        "parameters (default [sweep].laws; empty: the config's own law)")

    r = sub.add_parser("run", help="run the controller and plant as separate processes over a bus")
    r.add_argument("--config", default=None, help="a TOML file or a shipped config's name (default: default)")
    r.add_argument("--transport", choices=("zenoh", "can", "inproc"), default=None)
    r.add_argument("--mode", choices=("lockstep", "realtime"), default=None)
    r.add_argument("--h", type=float, default=None)
    r.add_argument("--tau", type=float, default=None)
    r.add_argument("--duration", type=float, default=None)
    r.add_argument("--log", default=None, help="MCAP log path (default logs/<run_id>.mcap)")
    r.add_argument("--no-log", action="store_true", help="do not record an MCAP log")
    r.add_argument("--json", action="store_true")

    for name, helptext in (("plant", "plant-simulator process"), ("controller", "controller process"),
                           ("record", "MCAP recorder process")):
        q = sub.add_parser(name, help=f"{helptext} (started by `dstr run`)")
        q.add_argument("--config", required=True, help="effective config (JSON written by the launcher)")
        q.add_argument("--run-id", required=True)
        q.add_argument("--endpoints", default=None, help="JSON transport endpoints chosen by the launcher")
        q.add_argument("--out", default=None, help="result JSON path")
        if name != "record":
            q.add_argument("--after", default=None, metavar="READY_FILE",
                           help="load every kernel, then wait for this file (the previous process's "
                                "ready file) before joining the bus")
        if name == "record":
            q.add_argument("--log", required=True)
            q.add_argument("--effects", default=None,
                           help="the run's realised effects (CSV written by the launcher), attached to the log")

    rp = sub.add_parser("report", help="summarise an MCAP log")
    rp.add_argument("log")
    rp.add_argument("--csv", default=None)
    rp.add_argument("--plots", default=None)
    rp.add_argument("--latency-trace", default=None, metavar="OUT.csv",
                    help="write a real-time run's measured sensor-to-actuator latencies as a jitter trace")
    rp.add_argument("--foxglove-layout", default=None, metavar="OUT.json",
                    help="write a Foxglove layout for this log's config (docs/logging.md)")
    rp.add_argument("--json", action="store_true")

    rl = sub.add_parser("replay", help="replay an MCAP log through a fresh controller, bit for bit")
    rl.add_argument("log")
    rl.add_argument("--json", action="store_true")

    an = sub.add_parser("analyse", help="frozen-gain stability boundaries and mean-square stability under loss")
    an.add_argument("--config", default=None, help="a TOML file or a shipped config's name (default: default)")
    an.add_argument("--no-adaptive", action="store_true",
                    help="skip the adaptive loop's measured h and tau boundaries (the sweep's bisections)")
    an.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    cf = sub.add_parser("configs", help="list the shipped configs, or print one (`dstr configs show NAME`)")
    cf.add_argument("action", nargs="?", choices=("show",), help="print a shipped config's TOML")
    cf.add_argument("name", nargs="?", help="the shipped config to print")
    return p


def _cmd_configs(args: argparse.Namespace) -> int:
    from dstr.config import shipped_config_text, shipped_configs

    if args.action is None:
        if args.name is not None:
            raise ConfigError(f"unexpected argument {args.name!r}: use `dstr configs show {args.name}`")
        for name, line in shipped_configs().items():
            print(f"{name:<15} {line}")
        print("\n`dstr configs show NAME > my.toml` copies one; `--config NAME` or `--config my.toml` uses it.")
        return 0
    if args.name is None:
        raise ConfigError("dstr configs show needs a NAME (see `dstr configs`)")
    sys.stdout.write(shipped_config_text(args.name))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "continuous":
            from dstr.cmd_continuous import cmd_continuous

            return cmd_continuous(args)
        if args.command == "sweep":
            from dstr.cmd_sweep import cmd_sweep

            return cmd_sweep(args)
        if args.command == "run":
            from dstr.launcher import cmd_run

            return cmd_run(args)
        if args.command in ("plant", "controller", "record"):
            from dstr.processes import cmd_process

            return cmd_process(args)
        if args.command == "report":
            from dstr.cmd_log import cmd_report

            return cmd_report(args)
        if args.command == "analyse":
            from dstr.cmd_analyse import cmd_analyse

            return cmd_analyse(args)
        if args.command == "configs":
            return _cmd_configs(args)
        if args.command == "replay":
            from dstr.cmd_log import cmd_replay

            return cmd_replay(args)
    except ConfigError as exc:
        print(f"dstr: config error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("dstr: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `dstr configs | head`: the reader left; nothing to report
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    raise AssertionError(args.command)  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
