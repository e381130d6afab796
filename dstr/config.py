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
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.classic import FACTOR_U, FACTOR_X
from bus.classic import PROFILES as WIRE_PROFILES
from recording.mcaplog import LOG_ENCODINGS

__all__ = [
    "ConfigError",
    "PlantConfig",
    "LogConfig",
    "LOG_COMPRESSIONS",
    "ActuatorDynamicsConfig",
    "LossConfig",
    "NetworkConfig",
    "SensorConfig",
    "ActuatorConfig",
    "DisturbanceConfig",
    "JITTERS",
    "ReferenceModelConfig",
    "AdaptationConfig",
    "SigmaConfig",
    "SwitchingSigmaConfig",
    "EModConfig",
    "ProjectionConfig",
    "DeadZoneConfig",
    "CommandConfig",
    "SimulationConfig",
    "LimitsConfig",
    "ZenohConfig",
    "CanConfig",
    "TransportConfig",
    "WireConfig",
    "WIRE_PROFILES",
    "RunConfig",
    "SweepConfig",
    "Config",
    "load_config",
    "load_written_config",
    "config_from_dict",
    "config_to_dict",
    "with_overrides",
    "with_sweep_overrides",
    "validate",
    "DEFAULT_CONFIG",
    "LOCKSTEP_WAITS",
    "lockstep_wait",
    "shipped_configs",
    "shipped_config_text",
    "resolve_config",
    "TRANSPORTS",
    "MODES",
    "INF_ALLOWED",
    "MAX_SAMPLES",
    "MIN_WINDOW_SAMPLES",
    "MAX_WAIT_S",
    "require_finite_duration",
    "MAX_SWEEP_RUNS",
]

TRANSPORTS = ("zenoh", "can", "inproc")
MODES = ("lockstep", "realtime")

#: Float keys whose meaning needs +inf. Every other float must be finite (NaN and -inf never
#: pass). ``simulation.duration = inf``: `dstr run` runs until it is stopped (SIGINT or
#: SIGTERM), keeping a window of the last ``run.window_samples`` samples, so it is exempt from
#: MAX_SAMPLES; `dstr continuous` refuses it (:func:`require_finite_duration`).
INF_ALLOWED: frozenset[str] = frozenset({"simulation.duration", "actuator.u_max"})
#: Float keys that may be -inf (an actuator without a lower limit).
NEG_INF_ALLOWED: frozenset[str] = frozenset({"actuator.u_min"})

#: values of ``network.jitter``
JITTERS = ("none", "uniform")

#: Most samples N = round(duration / h) one finite run may have. A finite run keeps every
#: sample in memory: about 100-150 B per sample in the controller (r, xm, theta, u, x and four
#: timestamps; 120 B per row of the real-time log), 40 B in the plant, and the launcher loads
#: both result files again, so ~300 B per sample across the processes: 10 million samples
#: (2.8 h at h = 1 ms) keep a run near 3 GB. `dstr continuous` keeps ~100 B per RK4 step, the
#: sweep 16 B per reference sample and 8 B per delay-line slot; the same limit bounds each.
#: A run with ``simulation.duration = inf`` keeps ``run.window_samples`` samples instead.
MAX_SAMPLES = 10_000_000

#: Smallest ``run.window_samples``: the summary's tail RMS and max dV need a window of some
#: length (1000 samples: 1 s at h = 1 ms).
MIN_WINDOW_SAMPLES = 1000

#: values of ``run.lockstep_wait``
LOCKSTEP_WAITS = ("auto", "block", "spin")


def lockstep_wait(cfg: "Config") -> str:
    """The plant simulator's wait mode in lockstep, "block" or "spin" (``run.lockstep_wait``).

    "auto" spins when this process may use at least 2 CPUs: a spinning plant then leaves a
    CPU to the controller, the recorder and the transports' threads; on one CPU it would
    take the CPU the controller needs to answer.
    """
    w = cfg.run.lockstep_wait
    if w == "auto":
        try:
            n = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            n = os.cpu_count() or 1
        return "spin" if n >= 2 else "block"
    return w

#: Longest wait (s) a timeout may name: every wait in this project has a timeout, and a
#: longer one is, for a person watching a run, a hang.
MAX_WAIT_S = 3600.0

#: Most (h, tau) runs in one sweep grid (rows of the result, its CSV and its JSON).
MAX_SWEEP_RUNS = 10_000

#: Most Monte Carlo replications per grid point (``sweep.seeds``).
MAX_SEEDS = 100_000

#: Smallest sweep.boundary_tol (s): a bisection of a bracket of at most 2 s stops after ~31
#: halvings at 1e-9 s; below ~1e-16 s the bracket's ends become adjacent floats and it never stops.
MIN_BOUNDARY_TOL = 1.0e-9

#: The boundary scans of study.sweep: lanes per batch and the smallest h they run, for the
#: delay-line bound (N_SCAN, N_SCAN_DV and the h_min defaults there; a test checks they agree).
_SCAN_LANES = 256
_SCAN_LANES_DV = 64
_SCAN_H_MIN = 1.0e-3
_SCAN_H_MIN_DV = 1.0e-4

#: Highest CPU number run.cpu_affinity may name (Linux's NR_CPUS is at most 8192).
MAX_CPU = 8191

#: The shipped config a run uses when none is given.
DEFAULT_CONFIG = "default"


class ConfigError(ValueError):
    """An invalid configuration; the message names the key."""


@dataclass(frozen=True)
class ActuatorDynamicsConfig:
    """Unmodelled actuator wa^2 / (s^2 + 2 za wa s + wa^2) between u and the plant; wa = 0: none.

    wa: natural frequency (rad/s), za: damping ratio (-).
    """

    wa: float = 0.0
    za: float = 0.7


@dataclass(frozen=True)
class PlantConfig:
    """Plant coefficients (known only to the plant simulator and the analysis)."""

    a0: float = 1.6
    a1: float = 1.1
    b: float = 1.4
    x0: tuple[float, ...] = (0.4, -0.2)
    actuator_dynamics: ActuatorDynamicsConfig = field(default_factory=ActuatorDynamicsConfig)


@dataclass(frozen=True)
class LossConfig:
    """Frame loss in one direction: Bernoulli ``p``, or Gilbert-Elliott when ``p_gb > 0``.

    Gilbert-Elliott: a good and a bad state; a frame is lost with probability ``loss_good``
    in the good state and ``loss_bad`` in the bad one; after each frame the chain moves
    good -> bad with probability ``p_gb`` and bad -> good with ``p_bg``. It starts good.
    """

    p: float = 0.0
    p_gb: float = 0.0
    p_bg: float = 0.0
    loss_good: float = 0.0
    loss_bad: float = 1.0


@dataclass(frozen=True)
class NetworkConfig:
    """Simulated network effects (lockstep and in process): seeded jitter and loss, or a trace.

    ``jitter = "uniform"``: actuation k arrives ``j_k`` ~ U[0, jitter_max] (s) after
    ``t_k + tau``. ``trace``: a CSV file (path relative to the working directory) whose
    columns replace the seeded draws. Off by default.
    """

    seed: int = 0
    jitter: str = "none"
    jitter_max: float = 0.0
    meas_loss: LossConfig = field(default_factory=LossConfig)
    act_loss: LossConfig = field(default_factory=LossConfig)
    trace: str = ""


@dataclass(frozen=True)
class SensorConfig:
    """Measurement noise (Gaussian, standard deviation per state) and quantum per state; 0: none."""

    noise_sigma: tuple[float, ...] = (0.0, 0.0)
    quantum: tuple[float, ...] = (0.0, 0.0)


@dataclass(frozen=True)
class ActuatorConfig:
    """The applied input: u quantised to ``quantum`` (0: none), then saturated to [u_min, u_max]."""

    quantum: float = 0.0
    u_min: float = -math.inf
    u_max: float = math.inf


@dataclass(frozen=True)
class DisturbanceConfig:
    """Input disturbance d(t) = d0 + d1 sin(w_d t + phase): x2' = ... + b (u + d)."""

    d0: float = 0.0
    d1: float = 0.0
    w_d: float = 0.0
    phase: float = 0.0


@dataclass(frozen=True)
class ReferenceModelConfig:
    """Reference model: natural frequency wn (rad/s), damping ratio zeta."""

    wn: float = 2.0
    zeta: float = 0.8


@dataclass(frozen=True)
class SigmaConfig:
    """``law = "sigma"``: leakage rate sigma (1/s), > 0."""

    sigma: float = 0.0


@dataclass(frozen=True)
class SwitchingSigmaConfig:
    """``law = "switching_sigma"``: leakage sigma (1/s) above the gain norm m0 (-), ramped to 2 m0."""

    sigma: float = 0.0
    m0: float = 0.0


@dataclass(frozen=True)
class EModConfig:
    """``law = "e_mod"``: leakage mu per unit |s| (mu |s| Gamma th), > 0."""

    mu: float = 0.0


@dataclass(frozen=True)
class ProjectionConfig:
    """``law = "projection"``: the gains stay in the ball |th| <= th_max (-)."""

    th_max: float = 0.0


@dataclass(frozen=True)
class DeadZoneConfig:
    """``law = "dead_zone"``: no update while |s| <= width (``on = "s"``) or |e| <= width (``on = "e"``)."""

    on: str = "s"
    width: float = 0.0


@dataclass(frozen=True)
class AdaptationConfig:
    """Lyapunov weight Q, adaptation gain Gamma, sgn(b), initial conditions, the law.

    ``law`` names the gain update (:mod:`controller.laws`); each law's parameters sit in its
    own table (``[adaptation.sigma]`` and so on), so one file can hold several and a sweep
    can compare them. ``normalise = true`` is ``law = "normalised"``. ``sgn_b`` is the sign
    of b the controller is told: 0 takes the plant's (the theorem's assumption); +1 or -1
    overrides it, e.g. to show the wrong sign's failure.
    """

    Q: tuple[tuple[float, ...], ...] = ((1.0, 0.0), (0.0, 1.0))
    Gamma: tuple[tuple[float, ...], ...] = ((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 5.0))
    theta0: tuple[float, ...] = (0.0, 0.0, 0.0)
    xm0: tuple[float, ...] = (0.0, 0.0)
    normalise: bool = False
    law: str = "plain"
    sgn_b: int = 0
    sigma: SigmaConfig = field(default_factory=SigmaConfig)
    switching_sigma: SwitchingSigmaConfig = field(default_factory=SwitchingSigmaConfig)
    e_mod: EModConfig = field(default_factory=EModConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    dead_zone: DeadZoneConfig = field(default_factory=DeadZoneConfig)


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
class WireConfig:
    """What a frame carries: ``"fd64"`` (one CAN FD frame of float64 values and timestamps per
    message) or ``"classic"`` (8-byte classic CAN frames of scaled int16 signals, a rolling
    counter and a CRC-8; :mod:`bus.classic`). The classic profile quantises the measured states
    and the input at its DBC factors: they are the run's sensor and actuator quanta."""

    profile: str = "fd64"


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
    #: how the plant simulator waits for actuation k in lockstep: "block" sleeps in the
    #: transport; "spin" busy-polls (one CPU at 100 %, no wake-up); "auto" spins when the
    #: process may use at least 2 CPUs. The controller and the recorder always block.
    lockstep_wait: str = "block"
    late_fraction: float = 0.1
    cpu_affinity: tuple[int, ...] = ()
    sched_fifo: bool = False
    spin_s: float = 1.0e-3
    phase_fraction: float = 0.5
    align_phase: bool = True
    isolate_cpu: bool = True
    #: samples each process keeps of a run with ``simulation.duration = inf`` (a ring of the
    #: last W; a finite run keeps all N + 1): 131072 is 131 s at h = 1 ms, ~17 MB in the
    #: controller and ~5 MB in the plant
    window_samples: int = 131072


#: values of ``log.compression`` (MCAP chunk compression)
LOG_COMPRESSIONS = ("zstd", "lz4", "none")
#: bounds of ``log.chunk_kib`` [KiB]
LOG_CHUNK_KIB = (1, 65536)


@dataclass(frozen=True)
class LogConfig:
    """The MCAP log's chunks: compression (``"zstd"``, ``"lz4"`` or ``"none"``), the size a
    chunk is closed at [KiB of records before compression], and the message encoding
    (``"ros1"`` or ``"json"``). The recorder also closes a chunk
    every 50 ms, so at 1 kHz a chunk holds about 30 KiB whatever the size; what a SIGKILL loses
    is bounded by that flush."""

    compression: str = "zstd"
    chunk_kib: int = 32
    #: message bodies: "ros1" (packed fields, ros1msg schemas) or "json" (jsonschema)
    encoding: str = "ros1"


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
    #: Monte Carlo axes (empty: not swept): jitter bounds (s), Bernoulli loss rates (-), noise sigma
    jitter: tuple[float, ...] = ()
    meas_loss: tuple[float, ...] = ()
    act_loss: tuple[float, ...] = ()
    noise: tuple[float, ...] = ()
    #: replications per grid point (seeds network.seed + i); > 1 or any axis above: a Monte Carlo sweep
    seeds: int = 1
    #: a Dask distributed scheduler ("tcp://host:8786") to run the lanes on; "": this machine
    dask: str = ""
    #: adaptive laws to compare on the same grid and seeds (``--law``), each with its parameters
    #: from its ``[adaptation.<law>]`` table; empty: the config's own law only
    laws: tuple[str, ...] = ()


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
    wire: WireConfig = field(default_factory=WireConfig)
    run: RunConfig = field(default_factory=RunConfig)
    log: LogConfig = field(default_factory=LogConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _base_key(key: str) -> str:
    """``sweep.h[2]`` -> ``sweep.h``: the key a list entry belongs to."""
    return key.split("[", 1)[0]


#: Why a key that reads like a horizon refuses inf (appended to the message).
_INF_WHY = {"sweep.duration": " (a sweep needs a finite horizon; only `dstr run` takes simulation.duration = inf)"}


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
        inf_ok = (v > 0.0 and _base_key(key) in INF_ALLOWED) or (v < 0.0 and _base_key(key) in NEG_INF_ALLOWED)
        if math.isnan(v) or (math.isinf(v) and not inf_ok):
            why = _INF_WHY.get(_base_key(key), "") if math.isinf(v) else ""
            raise ConfigError(f"{key} must be a finite number, got {value!r}{why}")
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


def load_written_config(path: str | Path) -> Config:
    """Load the JSON config the launcher wrote for its children, from a :class:`Config` it had
    validated: every key and type is checked again, the model checks of :func:`validate`
    (the regulator design, the plant) are not, because they need SciPy and numba, which the
    recorder never loads.

    Raises
    ------
    ConfigError
        Missing or unreadable file, or a key or type that is not a config's.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read the launcher's config {path}: {exc}") from None
    return config_from_dict(data)


#: The flags of `dstr run` that override [simulation] keys: (flag, key).
_RUN_FLAGS = {"h": ("--h", "simulation.h"), "tau": ("--tau", "simulation.tau"),
              "duration": ("--duration", "simulation.duration")}

#: The flags of `dstr sweep` that override [sweep] keys: (flag, key).
_SWEEP_FLAGS = {"h": ("--h", "sweep.h"), "tau": ("--tau", "sweep.tau"), "duration": ("--duration", "sweep.duration"),
                "jitter": ("--jitter", "sweep.jitter"), "meas_loss": ("--meas-loss", "sweep.meas_loss"),
                "act_loss": ("--act-loss", "sweep.act_loss"), "noise": ("--noise", "sweep.noise"),
                "seeds": ("--seeds", "sweep.seeds"), "dask": ("--dask", "sweep.dask"),
                "laws": ("--law", "sweep.laws")}
_SWEEP_TYPES = {"duration": float, "seeds": int, "dask": str, "laws": tuple[str, ...]}


def _naming_flags(exc: ConfigError, flags: dict, over: dict) -> ConfigError:
    """``exc`` with the overriding flags its message names put in front (``--h: simulation.h ...``)."""
    msg = str(exc)
    named = sorted((msg.index(key), flag) for name, (flag, key) in flags.items()
                   if over.get(name) is not None and key in msg)
    named = [flag for _pos, flag in named]  # in the order the message names their keys
    return ConfigError(f"{', '.join(named)}: {msg}") if named else exc


def with_overrides(cfg: Config, **over: Any) -> Config:
    """Return a copy with explicit overrides applied and validated.

    Keys: ``h``, ``tau``, ``duration`` (simulation), ``transport`` (kind),
    ``mode`` (run mode), ``log_dir``, ``lockstep_wait`` (run). ``None`` values are ignored. An error that
    an override caused names the flag and the key (``--tau: simulation.tau ...``).
    """
    try:
        sim = cfg.simulation
        for name, (_flag, key) in _RUN_FLAGS.items():
            if over.get(name) is not None:
                sim = dataclasses.replace(sim, **{name: _coerce(over[name], float, key)})
        tr = cfg.transport
        if over.get("transport") is not None:
            tr = dataclasses.replace(tr, kind=over["transport"])
        run = cfg.run
        if over.get("mode") is not None:
            run = dataclasses.replace(run, mode=over["mode"])
        if over.get("log_dir") is not None:
            run = dataclasses.replace(run, log_dir=str(over["log_dir"]))
        if over.get("lockstep_wait") is not None:
            run = dataclasses.replace(run, lockstep_wait=over["lockstep_wait"])
        out = dataclasses.replace(cfg, simulation=sim, transport=tr, run=run)
        validate(out)
    except ConfigError as exc:
        raise _naming_flags(exc, _RUN_FLAGS, over) from None
    return out


def with_sweep_overrides(cfg: Config, h: Any = None, tau: Any = None, duration: Any = None,
                         boundaries: bool = True, **more: Any) -> Config:
    """Return a copy with the flags of `dstr sweep` applied to ``[sweep]`` and validated.

    ``h``, ``tau``: sequences of seconds; ``duration``: seconds; in ``more``, the Monte Carlo
    flags ``jitter``, ``meas_loss``, ``act_loss``, ``noise`` (sequences), ``seeds`` (int),
    ``dask`` (address) and ``laws`` (law names, ``--law``). ``None`` keeps the config's value. ``boundaries=False``
    (``--no-boundaries``) skips the checks of the ``sweep.boundary_*`` keys, which such a sweep
    does not use. An error that a flag caused names the flag and the key (``--h: sweep.h ...``).
    """
    unknown = sorted(set(more) - set(_SWEEP_FLAGS))
    if unknown:
        raise TypeError(f"with_sweep_overrides: unknown override {unknown[0]!r}")
    over = {"h": h, "tau": tau, "duration": duration, **more}
    try:
        sw = cfg.sweep
        for name, (_flag, key) in _SWEEP_FLAGS.items():
            if over.get(name) is not None:
                tp = _SWEEP_TYPES.get(name, tuple[float, ...])
                sw = dataclasses.replace(sw, **{name: _coerce(over[name], tp, key)})
        _validate_sweep(sw, boundaries)
        _validate_sweep_laws(cfg.adaptation, sw.laws)
        from plant_sim.plant import Plant

        _check_sampled_plant(Plant(cfg.plant.a0, cfg.plant.a1, cfg.plant.b), [("sweep.h", v) for v in sw.h])
    except ConfigError as exc:
        raise _naming_flags(exc, _SWEEP_FLAGS, over) from None
    return dataclasses.replace(cfg, sweep=sw)


def _matrix(name: str, rows: tuple[tuple[float, ...], ...], n: int):
    import numpy as np

    if len(rows) != n or any(len(r) != n for r in rows):
        raise ConfigError(f"{name} must be a {n}x{n} array of numbers, got {[list(r) for r in rows]}")
    return np.array(rows, dtype=float)


def _samples(num_key: str, duration: float, den_key: str, h: float, why: str) -> None:
    """``duration / h`` (the samples of a run) must not exceed :data:`MAX_SAMPLES`."""
    n = duration / h  # a float: 1e308 / 1e-308 is inf here, not an OverflowError in round()
    if not n <= MAX_SAMPLES:
        raise ConfigError(f"{num_key} / {den_key} = {duration:g} s / {h:g} s = {n:.3g} samples exceeds the limit of "
                          f"{MAX_SAMPLES:,} ({why})")


def _wait(key: str, v: float) -> None:
    """A timeout or interval (s) in (0, MAX_WAIT_S]."""
    if not v > 0.0:
        raise ConfigError(f"{key} must be > 0 s, got {v!r}")
    if not v <= MAX_WAIT_S:
        raise ConfigError(f"{key} = {v:g} s exceeds the limit of {MAX_WAIT_S:g} s (every wait has a timeout; "
                          "a longer one is a hang)")


_RUN_SAMPLES = ("a finite run keeps every sample in memory, ~300 B per sample across its processes; "
                "simulation.duration = inf runs until stopped and keeps the last run.window_samples")


def validate(cfg: Config) -> None:
    """Check every value; raise :class:`ConfigError` naming the key and the limit.

    Types and finiteness of every value first (so a Config built in code, e.g. by
    ``dataclasses.replace``, is held to what a TOML file is), then each key's range
    and the limits that keep a run's memory and waits bounded (:data:`MAX_SAMPLES`,
    :data:`MAX_WAIT_S`, :data:`MAX_SWEEP_RUNS`). Builds the regulator design and the
    plant, so a non-Hurwitz reference model, ``b = 0``, or a Q or Gamma that is not
    symmetric positive definite is rejected here, before any process starts.
    """
    import warnings

    import numpy as np

    from controller.design import DesignError, STRDesign
    from plant_sim.plant import Plant, PlantError
    from controller.laws import LawError
    from study.system import command_from_config, law_from_config

    config_from_dict(config_to_dict(cfg))  # every type, every float finite, every key named

    s = cfg.simulation
    for key, v in (("simulation.h", s.h), ("simulation.dt", s.dt), ("simulation.duration", s.duration)):
        if not v > 0.0:
            raise ConfigError(f"{key} must be > 0 s, got {v!r}")
    if not s.tau >= 0.0:
        raise ConfigError(f"simulation.tau must be >= 0 s, got {s.tau!r}")
    if s.h > s.duration:
        raise ConfigError(f"simulation.h ({s.h:g} s) must not exceed simulation.duration ({s.duration:g} s)")
    if s.dt > s.duration:
        raise ConfigError(f"simulation.dt ({s.dt:g} s) must not exceed simulation.duration ({s.duration:g} s)")
    if not math.isinf(s.duration):
        # inf: a run until stopped keeps run.window_samples samples (checked below), not N + 1
        _samples("simulation.duration", s.duration, "simulation.h", s.h, _RUN_SAMPLES)
        _samples("simulation.duration", s.duration, "simulation.dt", s.dt,
                 "`dstr continuous` keeps every RK4 step in memory")
    if s.tau > s.duration:
        # also bounds the delay line (tau / h slots) by the run's samples
        raise ConfigError(f"simulation.tau ({s.tau:g} s) must not exceed simulation.duration ({s.duration:g} s): "
                          "no actuation would reach the plant before the run ends")
    # the delay line's own bound (implied by the two above for a finite duration, not for inf)
    _samples("simulation.tau", s.tau, "simulation.h", s.h, "the plant's delay line holds tau / h samples")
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
        plant = Plant(cfg.plant.a0, cfg.plant.a1, cfg.plant.b)
    except PlantError as exc:
        raise ConfigError(str(exc)) from None
    Q = _matrix("adaptation.Q", cfg.adaptation.Q, 2)
    G = _matrix("adaptation.Gamma", cfg.adaptation.Gamma, 3)
    if cfg.adaptation.sgn_b not in (-1, 0, 1) or isinstance(cfg.adaptation.sgn_b, bool):
        raise ConfigError(f"adaptation.sgn_b must be 0 (the plant's sign), 1 or -1, got {cfg.adaptation.sgn_b!r}")
    try:
        law = law_from_config(cfg.adaptation)
    except LawError as exc:
        raise ConfigError(str(exc)) from None
    rm = cfg.reference_model
    try:
        with warnings.catch_warnings():
            # SciPy warns (on stderr) when the Lyapunov equation is near-singular; P is judged below
            warnings.simplefilter("ignore", RuntimeWarning)
            design = STRDesign(rm.wn, rm.zeta, Q, G, 1, law)
    except DesignError as exc:
        msg = str(exc)
        if msg.startswith("Q ") or msg.startswith("Gamma "):
            msg = "adaptation." + msg
        elif "reference model" in msg:
            msg = "reference_model: " + msg
        raise ConfigError(msg) from None
    except (np.linalg.LinAlgError, ValueError, FloatingPointError, OverflowError) as exc:
        raise ConfigError(f"reference_model: wn = {rm.wn:g}, zeta = {rm.zeta:g} with adaptation.Q: the Lyapunov "
                          f"equation Am'P + P Am = -Q cannot be solved ({exc})") from None
    P = design.P
    if not (np.isfinite(P).all() and np.linalg.eigvalsh(P).min() > 0.0):
        raise ConfigError(f"reference_model: wn = {rm.wn:g}, zeta = {rm.zeta:g} with adaptation.Q give a Lyapunov "
                          "solution P that is not positive definite in floating point (wn or zeta too far from 1)")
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
    _wait("run.peer_timeout_s", r.peer_timeout_s)
    _wait("run.startup_timeout_s", r.startup_timeout_s)
    _wait("run.retransmit_s", r.retransmit_s)
    if not r.late_fraction > 0.0:
        raise ConfigError(f"run.late_fraction must be > 0, got {r.late_fraction!r}")
    if not MIN_WINDOW_SAMPLES <= r.window_samples <= MAX_SAMPLES:
        raise ConfigError(f"run.window_samples must be in {MIN_WINDOW_SAMPLES:,}..{MAX_SAMPLES:,} (samples a run "
                          f"with simulation.duration = inf keeps), got {r.window_samples!r}")
    lg = cfg.log
    if lg.compression not in LOG_COMPRESSIONS:
        raise ConfigError(f"log.compression must be one of {', '.join(repr(c) for c in LOG_COMPRESSIONS)}, "
                          f"got {lg.compression!r}")
    if lg.encoding not in LOG_ENCODINGS:
        raise ConfigError(f"log.encoding must be one of {', '.join(repr(c) for c in LOG_ENCODINGS)}, "
                          f"got {lg.encoding!r}")
    if not LOG_CHUNK_KIB[0] <= lg.chunk_kib <= LOG_CHUNK_KIB[1]:
        raise ConfigError(f"log.chunk_kib must be in {LOG_CHUNK_KIB[0]}..{LOG_CHUNK_KIB[1]} (KiB), got {lg.chunk_kib!r}")
    if not 1 <= r.timeout_periods <= MAX_SAMPLES:
        raise ConfigError(f"run.timeout_periods must be in 1..{MAX_SAMPLES:,} (periods), got {r.timeout_periods!r}")
    if r.mode == "realtime" and not r.timeout_periods * s.h <= MAX_WAIT_S:
        raise ConfigError(f"run.timeout_periods x simulation.h = {r.timeout_periods} x {s.h:g} s = "
                          f"{r.timeout_periods * s.h:g} s exceeds the limit of {MAX_WAIT_S:g} s (every wait has a "
                          "timeout; a longer one is a hang)")
    if not (r.spin_s >= 0.0 and r.spin_s <= MAX_WAIT_S):
        raise ConfigError(f"run.spin_s must be a finite time >= 0 s and <= {MAX_WAIT_S:g} s (>= h: never sleep), "
                          f"got {r.spin_s!r}")
    if not 0.0 <= r.phase_fraction < 1.0:
        raise ConfigError(f"run.phase_fraction must be in [0, 1), got {r.phase_fraction!r}")
    for i, cpu in enumerate(r.cpu_affinity):
        if not 0 <= cpu <= MAX_CPU:
            raise ConfigError(f"run.cpu_affinity[{i}] must be a CPU number in 0..{MAX_CPU}, got {cpu!r}")
    if r.lockstep_wait not in LOCKSTEP_WAITS:
        raise ConfigError(f"run.lockstep_wait must be one of {', '.join(repr(w) for w in LOCKSTEP_WAITS)}, "
                          f"got {r.lockstep_wait!r}")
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
    _validate_sweep(cfg.sweep, boundaries=True)
    _validate_sweep_laws(cfg.adaptation, cfg.sweep.laws)
    _check_sampled_plant(plant, [("simulation.h", s.h)] + [("sweep.h", v) for v in cfg.sweep.h])
    _validate_effects(cfg)


def _validate_trace(cfg: Config) -> None:
    """``network.trace``: readable, long enough for the run, and not giving an effect twice."""
    from plant_sim.trace_file import TraceError, read_trace

    nw, s = cfg.network, cfg.simulation
    if math.isinf(s.duration):
        raise ConfigError("network.trace needs a finite simulation.duration (a trace has one row per sample k = 0..N)")
    try:
        tr = read_trace(nw.trace)
    except TraceError as exc:
        raise ConfigError(f"network.trace: {exc}") from None
    need = round(s.duration / s.h) + 1
    if tr.rows < need:
        raise ConfigError(f"network.trace: the trace {nw.trace} has {tr.rows} rows, the run needs {need} (one per "
                          f"sample k = 0..N, N = simulation.duration / simulation.h = {need - 1})")
    twice = []
    if tr.jitter_s is not None and nw.jitter != "none":
        twice.append("jitter_s and network.jitter")
    if tr.meas_lost is not None and (nw.meas_loss.p > 0.0 or nw.meas_loss.p_gb > 0.0):
        twice.append("meas_lost and [network.meas_loss]")
    if tr.act_lost is not None and (nw.act_loss.p > 0.0 or nw.act_loss.p_gb > 0.0):
        twice.append("act_lost and [network.act_loss]")
    if tr.noise is not None and any(v > 0.0 for v in cfg.sensor.noise_sigma):
        twice.append("noise_x1/noise_x2 and sensor.noise_sigma")
    if twice:
        raise ConfigError(f"network.trace: the trace {nw.trace} and the config both give an effect ({'; '.join(twice)}): "
                          "a trace column replaces the seeded draw, so leave that effect off in the config")
    if tr.jitter_s is not None:
        _samples("simulation.tau + max(trace jitter_s)", s.tau + float(tr.jitter_s.max()), "simulation.h", s.h,
                 "the plant's delay line holds (tau + jitter) / h samples")


def _probability(key: str, v: float) -> None:
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{key} must be a probability in [0, 1], got {v!r}")


def _validate_loss(key: str, lo: LossConfig) -> None:
    for name in ("p", "p_gb", "p_bg", "loss_good", "loss_bad"):
        _probability(f"{key}.{name}", getattr(lo, name))
    if lo.p > 0.0 and lo.p_gb > 0.0:
        raise ConfigError(f"{key}: give either p (Bernoulli loss) or p_gb, p_bg, loss_good, loss_bad "
                          f"(Gilbert-Elliott), not both (p = {lo.p:g}, p_gb = {lo.p_gb:g})")
    if lo.p_gb > 0.0 and not lo.p_bg > 0.0:
        raise ConfigError(f"{key}.p_bg must be > 0 with p_gb = {lo.p_gb:g} (Gilbert-Elliott): with p_bg = 0 the "
                          "first burst never ends")


def _validate_effects(cfg: Config) -> None:
    """The checks of ``[network]``, ``[sensor]``, ``[actuator]``, ``[disturbance]`` and
    ``[plant.actuator_dynamics]`` (each off by default)."""
    nw, s = cfg.network, cfg.simulation
    if not 0 <= nw.seed < 2**63:
        raise ConfigError(f"network.seed must be an integer in 0..2**63 - 1, got {nw.seed!r}")
    if nw.jitter not in JITTERS:
        raise ConfigError(f"network.jitter must be one of {', '.join(repr(j) for j in JITTERS)}, got {nw.jitter!r}")
    if nw.jitter == "uniform" and not nw.jitter_max > 0.0:
        raise ConfigError(f"network.jitter_max must be > 0 s with network.jitter = 'uniform', got {nw.jitter_max!r}")
    if nw.jitter == "none" and nw.jitter_max != 0.0:
        raise ConfigError(f"network.jitter_max = {nw.jitter_max:g} s has no effect with network.jitter = 'none' "
                          "(set network.jitter = 'uniform')")
    _samples("simulation.tau + network.jitter_max", s.tau + nw.jitter_max, "simulation.h", s.h,
             "the plant's delay line holds (tau + jitter_max) / h samples")
    _validate_loss("network.meas_loss", nw.meas_loss)
    _validate_loss("network.act_loss", nw.act_loss)
    sn = cfg.sensor
    for key, vals in (("sensor.noise_sigma", sn.noise_sigma), ("sensor.quantum", sn.quantum)):
        if len(vals) != 2:
            raise ConfigError(f"{key} must have 2 entries (x1, x2), got {list(vals)}")
        for i, v in enumerate(vals):
            if not v >= 0.0:
                raise ConfigError(f"{key}[{i}] must be >= 0 (0: none), got {v!r}")
    a = cfg.actuator
    if not a.quantum >= 0.0:
        raise ConfigError(f"actuator.quantum must be >= 0 (0: none), got {a.quantum!r}")
    if not a.u_min < a.u_max:
        raise ConfigError(f"actuator.u_min ({a.u_min:g}) must be < actuator.u_max ({a.u_max:g})")
    if not a.u_min <= 0.0 <= a.u_max:
        raise ConfigError(f"actuator: [u_min, u_max] = [{a.u_min:g}, {a.u_max:g}] must contain 0 (the input before "
                          "the first actuation, and the safe input)")
    if not cfg.disturbance.w_d >= 0.0:
        raise ConfigError(f"disturbance.w_d must be >= 0 rad/s, got {cfg.disturbance.w_d!r}")
    ad = cfg.plant.actuator_dynamics
    if not ad.wa >= 0.0:
        raise ConfigError(f"plant.actuator_dynamics.wa must be >= 0 rad/s (0: none), got {ad.wa!r}")
    if ad.wa > 0.0 and not ad.za > 0.0:
        raise ConfigError(f"plant.actuator_dynamics.za must be > 0 (a stable actuator), got {ad.za!r}")
    if nw.trace:
        _validate_trace(cfg)
    network_on = (nw.jitter != "none" or nw.trace != "" or nw.meas_loss.p > 0.0 or nw.meas_loss.p_gb > 0.0
                  or nw.act_loss.p > 0.0 or nw.act_loss.p_gb > 0.0)
    loses = (nw.meas_loss.p > 0.0 or nw.meas_loss.p_gb > 0.0 or nw.act_loss.p > 0.0 or nw.act_loss.p_gb > 0.0)
    if loses and math.isinf(s.duration):
        raise ConfigError("[network] loss needs a finite simulation.duration: the log accounts for every lost "
                          "frame (its realised effects, one row per sample), which a run until stopped has no end for")
    _validate_wire(cfg)
    if cfg.run.mode == "realtime" and network_on:
        raise ConfigError("run.mode = 'realtime' runs on the real bus, whose jitter and loss are the real ones: "
                          "[network] jitter, loss and trace are for lockstep and in-process runs (remove them, "
                          "or use run.mode = 'lockstep')")


def _multiple(v: float, q: float) -> bool:
    """Is ``v`` an integer multiple of ``q`` (exactly, in floating point)?"""
    return math.isfinite(v) and v == q * round(v / q)


def _validate_wire(cfg: Config) -> None:
    """``[wire]``: the classic profile's quanta are its DBC factors (module doc of bus.classic),
    so the sensor and actuator quanta a config gives must agree with them."""
    w = cfg.wire
    if w.profile not in WIRE_PROFILES:
        raise ConfigError(f"wire.profile must be one of {', '.join(repr(p) for p in WIRE_PROFILES)}, got {w.profile!r}")
    if w.profile != "classic":
        return
    if cfg.run.mode == "realtime":
        raise ConfigError("wire.profile = 'classic' runs in lockstep (and in process): its frames carry no "
                          "timestamps and a 6-bit counter, so a real-time stall of 32 periods or more, or a "
                          "recorder that falls 32 frames behind, could not be placed in time (use wire.profile = "
                          "'fd64' for run.mode = 'realtime')")
    for i, q in enumerate(cfg.sensor.quantum):
        if q != 0.0 and not (q >= FACTOR_X and _multiple(q, FACTOR_X)):
            raise ConfigError(f"sensor.quantum[{i}] = {q!r} with wire.profile = 'classic' must be 0 (the wire's "
                              f"factor, {FACTOR_X!r}, applies) or an integer multiple of that factor")
    a = cfg.actuator
    if a.quantum not in (0.0, FACTOR_U):
        raise ConfigError(f"actuator.quantum = {a.quantum!r} with wire.profile = 'classic' must be 0 or the wire's "
                          f"factor {FACTOR_U!r}: the input is quantised on the wire first, and a coarser quantum "
                          "after it would round twice")
    for key, v in (("actuator.u_min", a.u_min), ("actuator.u_max", a.u_max)):
        if math.isfinite(v) and not _multiple(v, FACTOR_U):
            raise ConfigError(f"{key} = {v!r} with wire.profile = 'classic' must be a multiple of the wire's factor "
                              f"{FACTOR_U!r} (the applied input travels on the wire in counts of it), or infinite")


def require_finite_duration(cfg: Config, command: str) -> None:
    """Raise :class:`ConfigError` unless ``simulation.duration`` is finite.

    ``command`` (``"dstr continuous"``, ...) names what needs a finite horizon in the
    message; only `dstr run` runs until it is stopped.
    """
    if math.isinf(cfg.simulation.duration):
        raise ConfigError(f"simulation.duration must be a finite number for `{command}`, got inf (it integrates a "
                          "finite horizon; only `dstr run` runs until stopped)")


def _check_sampled_plant(plant, hs: list[tuple[str, float]]) -> None:
    """The sampled plant at every (key, h) must have finite coefficients: a0 = 1e308 gives NaN
    ones, and every sample of the run would be NaN, silently."""
    import numpy as np

    from plant_sim.exact import build_plant_coefficients

    for key, hv in hs:
        with np.errstate(all="ignore"):
            pc, _m = build_plant_coefficients(plant, hv, 0.0)
        if not np.isfinite(pc).all():
            raise ConfigError(f"plant: a0 = {plant.a0:g}, a1 = {plant.a1:g}, b = {plant.b:g} give non-finite sampled "
                              f"coefficients at {key} = {hv:g} s (the plant's matrix exponential overflows)")


def _validate_sweep_laws(a: AdaptationConfig, laws: tuple[str, ...]) -> None:
    """Every name in ``sweep.laws`` is a law, and its ``[adaptation.<law>]`` table gives it valid
    parameters (the message of :func:`study.system.law_from_config`, which names the key)."""
    if not laws:
        return
    from controller.laws import LAWS, LawError
    from study.system import law_from_config

    for name in laws:
        if name not in LAWS:
            raise ConfigError(f"sweep.laws: unknown law {name!r}; the laws are {', '.join(LAWS)}")
    for name in laws:
        try:
            law_from_config(a, name)
        except LawError as exc:
            raise ConfigError(f"sweep.laws: law {name!r}: {exc}") from None


def _validate_sweep(sw: SweepConfig, boundaries: bool) -> None:
    """The ``[sweep]`` checks of :func:`validate` (``boundaries``: also the ``sweep.boundary_*`` keys)."""
    for key, vals in (("sweep.h", sw.h), ("sweep.tau", sw.tau)):
        if not vals:
            raise ConfigError(f"{key} must not be empty")
    T = sw.duration
    if not T > 0.0:
        raise ConfigError(f"sweep.duration must be > 0 s, got {T!r}")
    if not all(math.isfinite(v) and v > 0.0 for v in sw.h):
        raise ConfigError(f"sweep.h values must be finite and > 0 s, got {list(sw.h)}")
    if not all(math.isfinite(v) and v >= 0.0 for v in sw.tau):
        raise ConfigError(f"sweep.tau values must be finite and >= 0 s, got {list(sw.tau)}")
    for v in sw.h:
        if v > T:
            raise ConfigError(f"sweep.h value {v:g} s exceeds the duration sweep.duration = {T:g} s")
    for v in sw.tau:
        if v > T:
            raise ConfigError(f"sweep.tau value {v:g} s exceeds the duration sweep.duration = {T:g} s: no actuation "
                              "would reach the plant before the run ends")
    hs, taus = set(sw.h), set(sw.tau)
    h_min = min(hs)
    _samples("sweep.duration", T, "min(sweep.h)", h_min, "each run of the grid keeps its reference trajectory")
    n_ref = len(hs) * (T / h_min)
    if not n_ref <= MAX_SAMPLES:
        raise ConfigError(f"len(sweep.h) x sweep.duration / min(sweep.h) = {len(hs)} x {T / h_min:.3g} = {n_ref:.3g} "
                          f"reference samples exceeds the limit of {MAX_SAMPLES:,} (the sweep holds the continuous "
                          "reference on every h's grid, padded to the finest)")
    for key, vals, hi in (("sweep.jitter", sw.jitter, math.inf), ("sweep.meas_loss", sw.meas_loss, 1.0),
                          ("sweep.act_loss", sw.act_loss, 1.0), ("sweep.noise", sw.noise, math.inf)):
        for v in vals:
            if not 0.0 <= v <= hi:
                raise ConfigError(f"{key} values must be in [0, {hi:g}], got {list(vals)}")
    if not 1 <= sw.seeds <= MAX_SEEDS:
        raise ConfigError(f"sweep.seeds must be in 1..{MAX_SEEDS:,} (replications per grid point), got {sw.seeds!r}")
    if sw.jitter and max(taus) + max(sw.jitter) > 0:
        line = len(hs) * len(taus) * len(sw.jitter) * ((max(taus) + max(sw.jitter)) / h_min + 3.0)
        if not line <= MAX_SAMPLES * 4:
            raise ConfigError(f"the sweep's arrival rings, (max(sweep.tau) + max(sweep.jitter)) / min(sweep.h) slots "
                              f"per run, hold {line:.3g} samples in all, over the limit of {4 * MAX_SAMPLES:,}")
    runs = len(hs) * len(taus)
    if runs > MAX_SWEEP_RUNS:
        raise ConfigError(f"the sweep grid len(sweep.h) x len(sweep.tau) = {len(hs)} x {len(taus)} = {runs:,} runs "
                          f"exceeds the limit of {MAX_SWEEP_RUNS:,}")
    line = runs * (max(taus) / h_min + 2.0)
    if not line <= MAX_SAMPLES:
        raise ConfigError(f"the sweep's delay lines, {runs} runs x (max(sweep.tau) / min(sweep.h) + 2) = {line:.3g} "
                          f"samples, exceed the limit of {MAX_SAMPLES:,} (lower max(sweep.tau) or raise min(sweep.h))")
    if not boundaries:
        return
    if not MIN_BOUNDARY_TOL <= sw.boundary_tol:
        raise ConfigError(f"sweep.boundary_tol must be >= {MIN_BOUNDARY_TOL:g} s (a smaller bisection tolerance "
                          f"never ends in floating point), got {sw.boundary_tol!r}")
    hb = sw.boundary_tau_at_h
    if not 0.0 < hb <= T:
        raise ConfigError(f"sweep.boundary_tau_at_h must be in (0, sweep.duration], got {hb!r}")
    _samples("sweep.duration", T, "sweep.boundary_tau_at_h", hb, "the tau-boundary scan runs at this h: a run's limit")
    line = _SCAN_LANES * (min(2.0, T / 8.0) / hb + 2.0)
    if not line <= MAX_SAMPLES:
        raise ConfigError(f"sweep.boundary_tau_at_h = {hb:g} s: the tau-boundary scan's delay lines, {_SCAN_LANES} "
                          f"runs x (min(2 s, sweep.duration / 8) / h + 2) = {line:.3g} samples, exceed the limit of "
                          f"{MAX_SAMPLES:,}")
    tb = sw.boundary_h_at_tau
    if not tb >= 0.0:
        raise ConfigError(f"sweep.boundary_h_at_tau must be >= 0 s, got {tb!r}")
    if tb > T:
        raise ConfigError(f"sweep.boundary_h_at_tau ({tb:g} s) must not exceed sweep.duration ({T:g} s): no actuation "
                          "would reach the plant before the run ends")
    line = max(_SCAN_LANES * (tb / _SCAN_H_MIN + 2.0), _SCAN_LANES_DV * (tb / _SCAN_H_MIN_DV + 2.0))
    if not line <= MAX_SAMPLES:
        raise ConfigError(f"sweep.boundary_h_at_tau = {tb:g} s: the h-boundary scans' delay lines (down to h = "
                          f"{_SCAN_H_MIN_DV:g} s) hold {line:.3g} samples, more than the limit of {MAX_SAMPLES:,}")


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
