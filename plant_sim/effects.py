"""Network, sensor and actuator effects as per-sample traces (DESIGN, "Network, sensor and plant effects").

Every effect is a function of the sample index k alone, fixed before the run: from a seed, or
from a trace file's column (:mod:`plant_sim.trace_file`). The loop only reads them, so the
in-process lanes and the plant simulator on every transport see the same values.

Seeded draws. ``numpy.random.SeedSequence(seed)`` spawns one child per effect, in the order of
:data:`STREAMS`; each child gives one 64-bit key, and draw i of that effect's stream is the
SplitMix64 output at position i of the key (a counter-based generator: draw i needs no draws
before it). That is why a batch of 10^4 lanes needs no stored traces: each lane computes its
values where it uses them, with the same compiled function as the plant simulator.
:func:`realise` writes them out as arrays (for the log, a CSV trace, and the tests).

- jitter (s): ``j_k = jitter_max U_k``, U_k uniform on [0, 1) (draw k);
- loss, per direction: a Gilbert-Elliott chain that starts good; frame k is lost if
  ``U_2k < loss_state``, then the state moves with ``U_2k+1`` (good -> bad with p_gb,
  bad -> good with p_bg). Bernoulli p is the chain with p_gb = 0 and loss_good = p;
- sensor noise: ``n_k = (sigma1 g1, sigma2 g2)`` with (g1, g2) the Box-Muller pair of
  draws 2k and 2k+1.

Pure: no I/O, clock or logging. The numba functions are loop-safe (no allocation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from controller.jit import loop_safe

__all__ = [
    "STREAMS",
    "Loss",
    "Effects",
    "Trace",
    "Realised",
    "NEC",
    "EC_JMAX",
    "EC_ML",
    "EC_AL",
    "EC_SIGMA",
    "EC_SQ",
    "EC_UQ",
    "EC_UMIN",
    "EC_UMAX",
    "EC_TJ",
    "EC_TML",
    "EC_TAL",
    "EC_TN",
    "EC_SAT",
    "EC_SENSE",
    "effects_from_config",
    "stream_keys",
    "effect_coefficients",
    "uniform",
    "draw_jitter",
    "draw_lost",
    "draw_noise",
    "actuate",
    "sense",
    "realise",
    "jitter_scalar",
    "lost_scalar",
    "noise_scalar",
    "quantise",
    "actuate_scalar",
]

#: The effects' random streams, in the order SeedSequence children are spawned.
STREAMS = ("jitter", "meas_loss", "act_loss", "noise")


@dataclass(frozen=True)
class Loss:
    """Frame loss in one direction (see :class:`dstr.config.LossConfig`)."""

    p: float = 0.0
    p_gb: float = 0.0
    p_bg: float = 0.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    @property
    def on(self) -> bool:
        return self.p > 0.0 or self.p_gb > 0.0

    @property
    def gilbert_elliott(self) -> bool:
        return self.p_gb > 0.0

    def chain(self) -> tuple[float, float, float, float]:
        """(p_gb, p_bg, loss_good, loss_bad) of the chain this loss is (Bernoulli: p_gb = 0)."""
        if self.gilbert_elliott:
            return self.p_gb, self.p_bg, self.loss_good, self.loss_bad
        return 0.0, 0.0, self.p, self.p

    @property
    def mean_rate(self) -> float:
        """Long-run fraction of frames lost (stationary distribution of the chain)."""
        if not self.gilbert_elliott:
            return self.p
        pi_bad = self.p_gb / (self.p_gb + self.p_bg)
        return (1.0 - pi_bad) * self.loss_good + pi_bad * self.loss_bad

    @property
    def mean_burst(self) -> float:
        """Mean length of a bad period (frames); 1 for Bernoulli loss."""
        return 1.0 / self.p_bg if self.gilbert_elliott else 1.0


@dataclass(frozen=True)
class Effects:
    """Every effect of a run, as plain numbers (hashable: lanes key their coefficients on it).

    Attributes
    ----------
    seed : int
        Seed of the random streams.
    jitter_max : float
        Uniform jitter bound (s); 0: none.
    meas_loss, act_loss : Loss
        Measurement and actuation loss.
    noise_sigma, sensor_quantum : tuple of 2 floats
        Sensor noise standard deviation and quantum per state (state units); 0: none.
    u_quantum, u_min, u_max : float
        Actuator quantum and saturation (input units).
    d0, d1, w_d, phase : float
        Input disturbance d(t) = d0 + d1 sin(w_d t + phase) (input units, rad/s, rad).
    wa, za : float
        Actuator dynamics wa^2 / (s^2 + 2 za wa s + wa^2) (rad/s, -); wa = 0: none.
    """

    seed: int = 0
    jitter_max: float = 0.0
    meas_loss: Loss = field(default_factory=Loss)
    act_loss: Loss = field(default_factory=Loss)
    noise_sigma: tuple[float, float] = (0.0, 0.0)
    sensor_quantum: tuple[float, float] = (0.0, 0.0)
    u_quantum: float = 0.0
    u_min: float = -math.inf
    u_max: float = math.inf
    d0: float = 0.0
    d1: float = 0.0
    w_d: float = 0.0
    phase: float = 0.0
    wa: float = 0.0
    za: float = 0.7

    @property
    def network_on(self) -> bool:
        return self.jitter_max > 0.0 or self.meas_loss.on or self.act_loss.on

    @property
    def plant_on(self) -> bool:
        """Disturbance or actuator dynamics: the plant has augmented states."""
        return self.d0 != 0.0 or self.d1 != 0.0 or self.wa > 0.0

    @property
    def io_on(self) -> bool:
        """Sensor or actuator effects."""
        return (any(v > 0.0 for v in self.noise_sigma) or any(v > 0.0 for v in self.sensor_quantum)
                or self.u_quantum > 0.0 or self.u_min > -math.inf or self.u_max < math.inf)

    def any(self) -> bool:
        """Is any effect on (a seed alone is not an effect)?"""
        return self.network_on or self.plant_on or self.io_on


def effects_from_config(cfg) -> Effects:
    """The :class:`Effects` of a config's ``[network]``, ``[sensor]``, ``[actuator]``,
    ``[disturbance]`` and ``[plant.actuator_dynamics]`` (read by attribute; validated), with
    ``wire.profile = "classic"``'s quanta and input range (:mod:`bus.classic`) in place of
    unset ones."""
    nw = cfg.network

    def loss(c) -> Loss:
        return Loss(c.p, c.p_gb, c.p_bg, c.loss_good, c.loss_bad)

    d, a, ad = cfg.disturbance, cfg.actuator, cfg.plant.actuator_dynamics
    sq = tuple(float(v) for v in cfg.sensor.quantum)
    uq, u_min, u_max = float(a.quantum), float(a.u_min), float(a.u_max)
    if cfg.wire.profile == "classic":
        # the classic wire carries states and input in counts of its DBC factors, clamped to
        # +-32767 counts: the same quantiser (and, for the input, saturation) as these effects
        from bus.classic import FACTOR_U, FACTOR_X, INT_MAX

        sq = tuple(q if q > 0.0 else FACTOR_X for q in sq)
        uq = FACTOR_U
        u_min, u_max = max(u_min, -INT_MAX * FACTOR_U), min(u_max, INT_MAX * FACTOR_U)
    return Effects(
        seed=int(nw.seed), jitter_max=float(nw.jitter_max) if nw.jitter == "uniform" else 0.0,
        meas_loss=loss(nw.meas_loss), act_loss=loss(nw.act_loss),
        noise_sigma=tuple(float(v) for v in cfg.sensor.noise_sigma),
        sensor_quantum=sq, u_quantum=uq, u_min=u_min, u_max=u_max,
        d0=float(d.d0), d1=float(d.d1), w_d=float(d.w_d), phase=float(d.phase),
        wa=float(ad.wa), za=float(ad.za),
    )


@dataclass(frozen=True)
class Trace:
    """Per-sample columns read from a trace file; a column that is ``None`` is not in the file.

    Rows are samples k = 0..n - 1. ``meas_lost`` and ``act_lost`` hold 0.0 or 1.0.
    """

    jitter_s: np.ndarray | None = None
    meas_lost: np.ndarray | None = None
    act_lost: np.ndarray | None = None
    noise: np.ndarray | None = None  # (n, 2)
    source: str = ""

    @property
    def rows(self) -> int:
        for a in (self.jitter_s, self.meas_lost, self.act_lost, self.noise):
            if a is not None:
                return int(a.shape[0])
        return 0


def stream_keys(seed: int) -> np.ndarray:
    """The 64-bit key of each stream in :data:`STREAMS`, from ``SeedSequence(seed)``."""
    children = np.random.SeedSequence(int(seed)).spawn(len(STREAMS))
    return np.array([c.generate_state(1, dtype=np.uint64)[0] for c in children], dtype=np.uint64)


# Layout of the effect coefficient vector (float64), filled by effect_coefficients().
EC_JMAX = 0        # jitter bound (s)
EC_ML = 1          # meas loss: on, p_gb, p_bg, loss_good, loss_bad (5 entries)
EC_AL = 6          # act loss: the same 5
EC_SIGMA = 11      # noise sigma x1, x2
EC_SQ = 13         # sensor quantum x1, x2
EC_UQ = 15         # actuator quantum
EC_UMIN = 16
EC_UMAX = 17
EC_TJ = 18         # 1.0: the jitter comes from the trace column
EC_TML = 19        # 1.0: meas loss from the trace
EC_TAL = 20        # 1.0: act loss from the trace
EC_TN = 21         # 1.0: noise from the trace
EC_SAT = 22        # 1.0: the actuator saturates or quantises
EC_SENSE = 23      # 1.0: the sensor adds noise or quantises
NEC = 24


def effect_coefficients(fx: Effects, trace: Trace | None = None) -> np.ndarray:
    """Pack ``fx`` (and which columns a trace gives) into the numba functions' vector.

    A trace column replaces that effect's seeded draw; the config must then leave the
    effect off (the loader checks that), so nothing is given twice.
    """
    ec = np.zeros(NEC)
    ec[EC_JMAX] = fx.jitter_max
    for off, lo in ((EC_ML, fx.meas_loss), (EC_AL, fx.act_loss)):
        ec[off] = 1.0 if lo.on else 0.0
        ec[off + 1: off + 5] = lo.chain()
    ec[EC_SIGMA: EC_SIGMA + 2] = fx.noise_sigma
    ec[EC_SQ: EC_SQ + 2] = fx.sensor_quantum
    ec[EC_UQ] = fx.u_quantum
    ec[EC_UMIN] = fx.u_min
    ec[EC_UMAX] = fx.u_max
    t = trace
    ec[EC_TJ] = 1.0 if t is not None and t.jitter_s is not None else 0.0
    ec[EC_TML] = 1.0 if t is not None and t.meas_lost is not None else 0.0
    ec[EC_TAL] = 1.0 if t is not None and t.act_lost is not None else 0.0
    ec[EC_TN] = 1.0 if t is not None and t.noise is not None else 0.0
    ec[EC_SAT] = 1.0 if (fx.u_quantum > 0.0 or fx.u_min > -math.inf or fx.u_max < math.inf) else 0.0
    ec[EC_SENSE] = 1.0 if (ec[EC_TN] or any(v > 0.0 for v in fx.noise_sigma)
                           or any(v > 0.0 for v in fx.sensor_quantum)) else 0.0
    return ec


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_TWO53 = 1.0 / 9007199254740992.0


@loop_safe
def uniform(key: np.uint64, i: int) -> float:
    """Draw ``i`` (>= 0) of the stream ``key``: SplitMix64's output, as a double in [0, 1)."""
    z = key + np.uint64(i + 1) * _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    z = z ^ (z >> _S31)
    return float(z >> _S11) * _TWO53


# The draws, with scalar arguments only: the batch lane calls these in its loop (a call that
# passes arrays costs ~70 ns in reference counting when it is not inlined), and the array-taking
# functions below, which the plant simulator and realise() use, are built on them: one
# definition of each value.

@loop_safe
def jitter_scalar(key: np.uint64, k: int, jmax: float) -> float:
    """j_k = jmax U_k (s)."""
    return jmax * uniform(key, k) if jmax > 0.0 else 0.0


@loop_safe
def lost_scalar(key: np.uint64, k: int, bad: bool, p_gb: float, p_bg: float, loss_good: float,
                loss_bad: float) -> tuple[bool, bool]:
    """(frame k lost?, the chain's next state: bad?) of a Gilbert-Elliott chain in state ``bad``."""
    lost = uniform(key, 2 * k) < (loss_bad if bad else loss_good)
    v = uniform(key, 2 * k + 1)
    nxt = (not v < p_bg) if bad else (v < p_gb)
    return lost, nxt


@loop_safe
def noise_scalar(key: np.uint64, k: int, s1: float, s2: float) -> tuple[float, float]:
    """(n1, n2) of sample k: the Box-Muller pair of draws 2k, 2k + 1, scaled by sigma."""
    if s1 == 0.0 and s2 == 0.0:
        return 0.0, 0.0
    u1 = uniform(key, 2 * k)
    u2 = uniform(key, 2 * k + 1)
    rad = math.sqrt(-2.0 * math.log(1.0 - u1))
    a = 2.0 * math.pi * u2
    return s1 * (rad * math.cos(a)), s2 * (rad * math.sin(a))


@loop_safe
def quantise(v: float, q: float) -> float:
    """q round(v / q) (round half to even); q = 0: v."""
    return q * np.rint(v / q) if q > 0.0 else v


@loop_safe
def actuate_scalar(u: float, on: bool, q: float, u_min: float, u_max: float) -> float:
    """The applied input of an actuation u: quantised, then saturated (``on`` False: u)."""
    if not on:
        return u
    return min(max(quantise(u, q), u_min), u_max)


@loop_safe
def draw_jitter(ec: np.ndarray, keys: np.ndarray, tj: np.ndarray, k: int) -> float:
    """Jitter j_k >= 0 (s) of actuation k."""
    if ec[EC_TJ] != 0.0:
        return tj[k]
    return jitter_scalar(keys[0], k, ec[EC_JMAX])


@loop_safe
def draw_lost(ec: np.ndarray, off: int, tix: int, key: np.uint64, tl: np.ndarray, k: int, gst: np.ndarray,
              g: int) -> bool:
    """Is frame k lost? ``off``, ``tix``: EC_ML, EC_TML (measurements) or EC_AL, EC_TAL
    (actuations); ``gst[g]`` is the chain's state (0 good, 1 bad), advanced here: call it
    once for every k = 0, 1, 2, ... in order."""
    if ec[tix] != 0.0:
        return tl[k] != 0.0
    if ec[off] == 0.0:
        return False
    lost, bad = lost_scalar(key, k, gst[g] != 0.0, ec[off + 1], ec[off + 2], ec[off + 3], ec[off + 4])
    gst[g] = 1.0 if bad else 0.0
    return lost


@loop_safe
def draw_noise(ec: np.ndarray, keys: np.ndarray, tn: np.ndarray, k: int) -> tuple[float, float]:
    """Sensor noise (n1, n2) of sample k (state units)."""
    if ec[EC_TN] != 0.0:
        return tn[k, 0], tn[k, 1]
    return noise_scalar(keys[3], k, ec[EC_SIGMA], ec[EC_SIGMA + 1])


@loop_safe
def sense(ec: np.ndarray, keys: np.ndarray, tn: np.ndarray, k: int, x1: float, x2: float) -> tuple[float, float]:
    """The measurement the plant publishes at sample k: x_k + n_k, then quantised per state."""
    if ec[EC_SENSE] == 0.0:
        return x1, x2
    n1, n2 = draw_noise(ec, keys, tn, k)
    return quantise(x1 + n1, ec[EC_SQ]), quantise(x2 + n2, ec[EC_SQ + 1])


@loop_safe
def actuate(ec: np.ndarray, u: float) -> float:
    """The input the plant applies for an actuation u: quantised, then saturated."""
    return actuate_scalar(u, ec[EC_SAT] != 0.0, ec[EC_UQ], ec[EC_UMIN], ec[EC_UMAX])


@njit(cache=True, nogil=True)
def _realise(ec, keys, tj, tml, tal, tn, n, jit, ml, al, noise):
    gst = np.zeros(2)
    for k in range(n):
        jit[k] = draw_jitter(ec, keys, tj, k)
        ml[k] = 1.0 if draw_lost(ec, EC_ML, EC_TML, keys[1], tml, k, gst, 0) else 0.0
        al[k] = 1.0 if draw_lost(ec, EC_AL, EC_TAL, keys[2], tal, k, gst, 1) else 0.0
        a, b = draw_noise(ec, keys, tn, k)
        noise[k, 0] = a
        noise[k, 1] = b


@dataclass(frozen=True)
class Realised:
    """Every per-sample effect of samples k = 0..n - 1, as the loop sees it.

    ``jitter_s`` (s), ``meas_lost`` and ``act_lost`` (0.0 / 1.0), ``noise`` (n, 2) (state units).
    """

    jitter_s: np.ndarray
    meas_lost: np.ndarray
    act_lost: np.ndarray
    noise: np.ndarray


def trace_arrays(trace: Trace | None, n: int):
    """The four column arrays the numba functions take (a 1-row dummy where a column is absent)."""
    def col(a, shape):
        if a is None:
            return np.zeros(shape)
        if a.shape[0] < n:
            raise ValueError(f"the trace has {a.shape[0]} rows, the run needs {n} (samples k = 0..{n - 1})")
        return np.ascontiguousarray(a, dtype=np.float64)

    t = trace if trace is not None else Trace()
    return col(t.jitter_s, 1), col(t.meas_lost, 1), col(t.act_lost, 1), col(t.noise, (1, 2))


__all__ += ["trace_arrays"]


def realise(fx: Effects, n: int, trace: Trace | None = None) -> Realised:
    """The effects of samples k = 0..n - 1, by the very functions the loops call.

    Parameters
    ----------
    fx : Effects
    n : int
        Samples (N + 1 for a run of N intervals).
    trace : Trace, optional
        Columns that replace the seeded draws (at least ``n`` rows each).
    """
    ec = effect_coefficients(fx, trace)
    tj, tml, tal, tn = trace_arrays(trace, n)
    jit, ml, al, noise = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros((n, 2))
    _realise(ec, stream_keys(fx.seed), tj, tml, tal, tn, n, jit, ml, al, noise)
    return Realised(jit, ml, al, noise)
