"""One frozen, typed configuration from one TOML file.

:func:`load_config` reads TOML (or the JSON the launcher hands its children),
rejects unknown keys and wrong types with a message naming the key, and
:func:`validate` checks every value before anything runs. Overrides are
explicit (:func:`with_overrides`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "PlantConfig",
    "ReferenceModelConfig",
    "AdaptationConfig",
    "CommandConfig",
    "SimulationConfig",
    "LimitsConfig",
    "ZenohConfig",
    "CanConfig",
    "TransportConfig",
    "RunConfig",
    "SweepConfig",
    "Config",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "with_overrides",
    "validate",
    "DEFAULT_CONFIG",
    "shipped_configs",
    "shipped_config_text",
    "resolve_config",
    "TRANSPORTS",
    "MODES",
]

TRANSPORTS = ("zenoh", "can", "inproc")
MODES = ("lockstep", "realtime")

#: The shipped config a run uses when none is given.
DEFAULT_CONFIG = "default"


class ConfigError(ValueError):
    """An invalid configuration; the message names the key."""


@dataclass(frozen=True)
class PlantConfig:
    """Plant coefficients (known only to the plant simulator and the analysis)."""

    a0: float = 1.6
    a1: float = 1.1
    b: float = 1.4
    x0: tuple[float, ...] = (0.4, -0.2)


@dataclass(frozen=True)
class ReferenceModelConfig:
    """Reference model: natural frequency wn (rad/s), damping ratio zeta."""

    wn: float = 2.0
    zeta: float = 0.8


@dataclass(frozen=True)
class AdaptationConfig:
    """Lyapunov weight Q, adaptation gain Gamma, sgn(b), initial conditions."""

    Q: tuple[tuple[float, ...], ...] = ((1.0, 0.0), (0.0, 1.0))
    Gamma: tuple[tuple[float, ...], ...] = ((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 5.0))
    theta0: tuple[float, ...] = (0.0, 0.0, 0.0)
    xm0: tuple[float, ...] = (0.0, 0.0)
    normalise: bool = False


@dataclass(frozen=True)
class CommandConfig:
    """Command r(t); see :class:`controller.command.Command`."""

    kind: str = "multisine"
    amplitude: float = 1.0
    offset: float = 0.0
    t0: float = 0.0
    period: float = 10.0
    sines: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True)
class SimulationConfig:
    """Horizon T (s), continuous integration step dt (s), sample period h (s), latency tau (s)."""

    duration: float = 40.0
    dt: float = 0.001
    h: float = 0.001
    tau: float = 0.0


@dataclass(frozen=True)
class LimitsConfig:
    """Divergence bounds on |x| and |theta|."""

    x_bound: float = 1.0e6
    theta_bound: float = 1.0e6


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session settings; empty listen/connect lets the launcher pick loopback endpoints."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    key_prefix: str = "dstr"
    endpoint: str = "unixsock"
    extra_json5: tuple[tuple[str, ...], ...] = ()  # (zenoh config path, JSON5 value) pairs, applied last


@dataclass(frozen=True)
class CanConfig:
    """python-can settings; port 0 lets the launcher pick a free port per run."""

    interface: str = "udp_multicast"
    channel: str = "ff11::d57"
    port: int = 0
    hop_limit: int = 0
    fd: bool = True
    bitrate: int = 500000
    data_bitrate: int = 2000000


@dataclass(frozen=True)
class TransportConfig:
    """Which transport carries the loop, and each backend's settings."""

    kind: str = "zenoh"
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    can: CanConfig = field(default_factory=CanConfig)


@dataclass(frozen=True)
class RunConfig:
    """Process-level settings of `dstr run`."""

    mode: str = "lockstep"
    log_dir: str = "logs"
    record: bool = True
    peer_timeout_s: float = 2.0
    startup_timeout_s: float = 60.0
    retransmit_s: float = 0.05
    timeout_periods: int = 200
    loss_action: str = "hold"
    late_fraction: float = 0.1
    cpu_affinity: tuple[int, ...] = ()
    sched_fifo: bool = False
    spin_s: float = 1.0e-3
    phase_fraction: float = 0.5
    align_phase: bool = True
    isolate_cpu: bool = True


@dataclass(frozen=True)
class SweepConfig:
    """Sample periods and latencies (s) of `dstr sweep`."""

    h: tuple[float, ...] = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05)
    tau: tuple[float, ...] = (0.0, 0.005, 0.01, 0.02)
    duration: float = 40.0
    out: str = "logs/sweep"
    boundary_tol: float = 1.0e-4
    boundary_tau_at_h: float = 0.01
    boundary_h_at_tau: float = 0.0


@dataclass(frozen=True)
class Config:
    """The whole run configuration."""

    plant: PlantConfig = field(default_factory=PlantConfig)
    reference_model: ReferenceModelConfig = field(default_factory=ReferenceModelConfig)
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)
    command: CommandConfig = field(default_factory=CommandConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    run: RunConfig = field(default_factory=RunConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return the typed value."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a table, got {type(value).__name__}")
        return _build(tp, value, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be an array, got {type(value).__name__} {value!r}")
        (inner, _ellipsis) = typing.get_args(tp)
        return tuple(_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be a boolean, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {type(value).__name__} {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ConfigError(f"{key} must be finite, got {value!r}")
        return v
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {type(value).__name__} {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {_type_name(tp)}")  # pragma: no cover


def _build(cls: type, data: dict, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"[{prefix}]" if prefix else "top level"
        raise ConfigError(
            f"unknown key {prefix + '.' if prefix else ''}{unknown[0]} in {where}; known keys: {sorted(names)}"
        )
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _coerce(value, hints[name], key)
    return cls(**kwargs)


def config_from_dict(data: dict) -> Config:
    """Build a :class:`Config` from a nested dict (TOML or JSON shape)."""
    return _build(Config, data, "")


def config_to_dict(cfg: Config) -> dict:
    """The config as plain nested dicts and lists (JSON-serialisable)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v

    return conv(cfg)


def shipped_configs() -> dict[str, str]:
    """The configs installed with dstr (``configs/*.toml``): {name: first comment line}."""
    from importlib.resources import files

    out = {}
    for f in sorted(files("dstr.configs").iterdir(), key=lambda f: f.name):
        if f.name.endswith(".toml"):
            first = next((ln for ln in f.read_text(encoding="utf-8").splitlines() if ln.strip()), "")
            out[f.name[:-5]] = first.lstrip("# ").strip()
    return out


def shipped_config_text(name: str) -> str:
    """The TOML text of the shipped config ``name``.

    Raises
    ------
    ConfigError
        No shipped config has that name.
    """
    from importlib.resources import files

    f = files("dstr.configs") / f"{name}.toml"
    if not f.is_file():
        raise ConfigError(f"no shipped config named {name!r} (shipped: {', '.join(shipped_configs())})")
    return f.read_text(encoding="utf-8")


def resolve_config(path: str | Path | None) -> tuple[str, str]:
    """The text of the config ``path`` names, and how to call it in messages.

    ``path`` is a file, or the name of a shipped config (``default``, ``can``, ...; see
    ``dstr configs``); a file of that name in the current directory wins. ``None`` is
    :data:`DEFAULT_CONFIG`.
    """
    if path is None:
        path = DEFAULT_CONFIG
    p = Path(path)
    if p.is_file():
        return p.read_text(encoding="utf-8"), str(p)
    name = str(path)
    if "/" not in name and not name.endswith((".toml", ".json")) and name in shipped_configs():
        return shipped_config_text(name), f"{name} (shipped)"
    raise ConfigError(f"config file not found: {p} (or give a shipped config's name: {', '.join(shipped_configs())})")


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a config (TOML, or JSON as written by the launcher).

    Parameters
    ----------
    path : str or Path, optional
        A file, or a shipped config's name (:func:`resolve_config`); ``None`` means the
        shipped ``default`` (the seed's worked example over Zenoh).

    Raises
    ------
    ConfigError
        Missing file, unknown name, syntax error, unknown key, wrong type, or invalid value.
    """
    text, label = resolve_config(path)
    try:
        data = json.loads(text) if label.endswith(".json") else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot parse config {label}: {exc}") from None
    cfg = config_from_dict(data)
    validate(cfg)
    return cfg


def with_overrides(cfg: Config, **over: Any) -> Config:
    """Return a copy with explicit overrides applied and validated.

    Keys: ``h``, ``tau``, ``duration`` (simulation), ``transport`` (kind),
    ``mode`` (run mode), ``log_dir``. ``None`` values are ignored.
    """
    sim = cfg.simulation
    if over.get("h") is not None:
        sim = dataclasses.replace(sim, h=_coerce(over["h"], float, "--h"))
    if over.get("tau") is not None:
        sim = dataclasses.replace(sim, tau=_coerce(over["tau"], float, "--tau"))
    if over.get("duration") is not None:
        sim = dataclasses.replace(sim, duration=_coerce(over["duration"], float, "--duration"))
    tr = cfg.transport
    if over.get("transport") is not None:
        tr = dataclasses.replace(tr, kind=over["transport"])
    run = cfg.run
    if over.get("mode") is not None:
        run = dataclasses.replace(run, mode=over["mode"])
    if over.get("log_dir") is not None:
        run = dataclasses.replace(run, log_dir=str(over["log_dir"]))
    out = dataclasses.replace(cfg, simulation=sim, transport=tr, run=run)
    validate(out)
    return out


def _matrix(name: str, rows: tuple[tuple[float, ...], ...], n: int):
    import numpy as np

    if len(rows) != n or any(len(r) != n for r in rows):
        raise ConfigError(f"{name} must be a {n}x{n} array of numbers, got {[list(r) for r in rows]}")
    return np.array(rows, dtype=float)


def validate(cfg: Config) -> None:
    """Check every value; raise :class:`ConfigError` naming the key.

    Builds the regulator design and the plant, so a non-Hurwitz reference
    model, ``b = 0``, or a Q or Gamma that is not symmetric positive definite
    is rejected here, before any process starts.
    """
    from controller.design import DesignError, STRDesign
    from plant_sim.plant import Plant, PlantError
    from study.system import command_from_config

    s = cfg.simulation
    for key, v in (("simulation.h", s.h), ("simulation.dt", s.dt), ("simulation.duration", s.duration)):
        if not v > 0.0:
            raise ConfigError(f"{key} must be > 0, got {v!r}")
    if s.tau < 0.0:
        raise ConfigError(f"simulation.tau must be >= 0, got {s.tau!r}")
    if s.h > s.duration:
        raise ConfigError(f"simulation.h ({s.h}) must not exceed simulation.duration ({s.duration})")
    if len(cfg.plant.x0) != 2:
        raise ConfigError(f"plant.x0 must have 2 entries, got {list(cfg.plant.x0)}")
    if len(cfg.adaptation.theta0) != 3:
        raise ConfigError(f"adaptation.theta0 must have 3 entries, got {list(cfg.adaptation.theta0)}")
    if len(cfg.adaptation.xm0) != 2:
        raise ConfigError(f"adaptation.xm0 must have 2 entries, got {list(cfg.adaptation.xm0)}")
    for key, v in (("limits.x_bound", cfg.limits.x_bound), ("limits.theta_bound", cfg.limits.theta_bound)):
        if not v > 0.0:
            raise ConfigError(f"{key} must be > 0, got {v!r}")
    try:
        Plant(cfg.plant.a0, cfg.plant.a1, cfg.plant.b)
    except PlantError as exc:
        raise ConfigError(str(exc)) from None
    Q = _matrix("adaptation.Q", cfg.adaptation.Q, 2)
    G = _matrix("adaptation.Gamma", cfg.adaptation.Gamma, 3)
    try:
        STRDesign(cfg.reference_model.wn, cfg.reference_model.zeta, Q, G, 1, cfg.adaptation.normalise)
    except DesignError as exc:
        msg = str(exc)
        if msg.startswith("Q ") or msg.startswith("Gamma "):
            msg = "adaptation." + msg
        elif "reference model" in msg:
            msg = "reference_model: " + msg
        raise ConfigError(msg) from None
    try:
        command_from_config(cfg.command)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if cfg.transport.kind not in TRANSPORTS:
        raise ConfigError(f"transport.kind must be one of {TRANSPORTS}, got {cfg.transport.kind!r}")
    if cfg.run.mode not in MODES:
        raise ConfigError(f"run.mode must be one of {MODES}, got {cfg.run.mode!r}")
    if cfg.run.mode == "realtime" and cfg.transport.kind == "inproc":
        raise ConfigError(
            "run.mode = 'realtime' needs a bus transport (transport.kind = 'zenoh' or 'can'): in one process the "
            "plant and controller threads share the interpreter lock, so the timing would be the interpreter's"
        )
    r = cfg.run
    for key, v in (
        ("run.peer_timeout_s", r.peer_timeout_s),
        ("run.startup_timeout_s", r.startup_timeout_s),
        ("run.retransmit_s", r.retransmit_s),
        ("run.late_fraction", r.late_fraction),
    ):
        if not v > 0.0:
            raise ConfigError(f"{key} must be > 0, got {v!r}")
    if r.timeout_periods < 1:
        raise ConfigError(f"run.timeout_periods must be >= 1, got {r.timeout_periods!r}")
    if not (math.isfinite(r.spin_s) and r.spin_s >= 0.0):
        raise ConfigError(f"run.spin_s must be a finite time >= 0 s (>= h: never sleep), got {r.spin_s!r}")
    if not 0.0 <= r.phase_fraction < 1.0:
        raise ConfigError(f"run.phase_fraction must be in [0, 1), got {r.phase_fraction!r}")
    if r.loss_action not in ("hold", "zero"):
        raise ConfigError(f"run.loss_action must be 'hold' or 'zero', got {r.loss_action!r}")
    z = cfg.transport.zenoh
    if z.endpoint not in ("unixsock", "tcp"):
        raise ConfigError(f"transport.zenoh.endpoint must be 'unixsock' or 'tcp', got {z.endpoint!r}")
    # The bus validates its own settings (mode, endpoints, key prefix; interface, the ff11:: group,
    # hop limit 0, port, CAN FD): build them here, so a bad value stops `dstr run` before anything
    # starts, with the key named.
    from bus.errors import TransportConfigError

    try:
        zenoh_settings(z)
    except TransportConfigError as exc:
        raise ConfigError(f"transport.zenoh.{exc}") from None
    try:
        can_settings(cfg.transport.can)
    except TransportConfigError as exc:
        raise ConfigError(f"transport.can.{exc}") from None
    sw = cfg.sweep
    for key, vals in (("sweep.h", sw.h), ("sweep.tau", sw.tau)):
        if not vals:
            raise ConfigError(f"{key} must not be empty")
    if any(v <= 0.0 for v in sw.h):
        raise ConfigError(f"sweep.h values must be > 0, got {list(sw.h)}")
    if any(v < 0.0 for v in sw.tau):
        raise ConfigError(f"sweep.tau values must be >= 0, got {list(sw.tau)}")
    if not sw.duration > 0.0:
        raise ConfigError(f"sweep.duration must be > 0, got {sw.duration!r}")
    if any(v > sw.duration for v in sw.h):
        raise ConfigError(f"sweep.h values must not exceed sweep.duration ({sw.duration}), got {list(sw.h)}")
    if not 0.0 < sw.boundary_tau_at_h <= sw.duration:
        raise ConfigError(f"sweep.boundary_tau_at_h must be in (0, sweep.duration], got {sw.boundary_tau_at_h!r}")
    if not sw.boundary_h_at_tau >= 0.0:
        raise ConfigError(f"sweep.boundary_h_at_tau must be >= 0, got {sw.boundary_h_at_tau!r}")
    if not sw.boundary_tol > 0.0:
        raise ConfigError(f"sweep.boundary_tol must be > 0, got {sw.boundary_tol!r}")


def zenoh_settings(z: ZenohConfig, listen: tuple | None = None, connect: tuple | None = None):
    """The :class:`bus.settings.ZenohSettings` a ``[transport.zenoh]`` table describes (validated by the bus).

    ``listen`` / ``connect`` replace the table's endpoints (the launcher's per-run plan).
    """
    from bus.settings import ZenohSettings

    return ZenohSettings(mode=z.mode, listen=tuple(z.listen) if listen is None else listen,
                         connect=tuple(z.connect) if connect is None else connect,
                         multicast_scouting=z.multicast_scouting, gossip_scouting=z.gossip_scouting,
                         key_prefix=z.key_prefix, extra_json5=tuple(tuple(p) for p in z.extra_json5))


def can_settings(c: CanConfig, port: int | None = None):
    """The :class:`bus.settings.CanSettings` a ``[transport.can]`` table describes; ``port`` replaces its port."""
    from bus.settings import CanSettings

    return CanSettings(interface=c.interface, channel=c.channel, port=c.port if port is None else port,
                       hop_limit=c.hop_limit, fd=c.fd, bitrate=c.bitrate, data_bitrate=c.data_bitrate)
