"""The classic-CAN wire profile (``[wire] profile = "classic"``, bus/classic.py).

The codec: CRC-8 SAE J1850 as a library computes it, the DBC's factors and ids, exact
quantisation (the wire's n q is the effects' q round(v / q)), saturation that never wraps, the
rolling counter, and every reason a frame is refused. The loop: with every effect on, inproc ==
Zenoh == CAN == the in-process run with the wire's quanta, compared with ``==``; its log is
complete, replays bit for bit, and says that hop latencies are not on this wire. Frames with a
bad CRC injected into a run are refused, counted and logged, and change no number.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time

import numpy as np
import pytest

from bus import codec
from bus.classic import (
    CLASSIC_IDS,
    COUNTER_MOD,
    FACTOR_TH,
    FACTOR_U,
    FACTOR_X,
    INT_MAX,
    MAX_DELTA,
    ClassicDecoder,
    ClassicEncoder,
    SendGapError,
    crc8_j1850,
    to_int,
    wire_value,
)
from dstr.config import ConfigError, WireConfig, validate, with_overrides
from dstr.launcher import run
from plant_sim.effects import effects_from_config, quantise
from study.sampled import run_single
from study.system import build_system
from tests.conftest import TRANSPORTS, dstr_main

TAG = 0x5A17
H = 0.001


def classic(cfg):
    return dataclasses.replace(cfg, wire=WireConfig(profile="classic"))


def _meas(seq, x1=0.3, x2=-1.7, u=2.25, tag=TAG):
    return codec.MEASUREMENT_STRUCT.pack(1, codec.VERSION, tag, seq, 123, seq * H, x1, x2, u)


def _tele(seq, vals=(0.5, 0.25, -0.125, 3.0, -2.0, 1.5)):
    return codec.TELEMETRY_STRUCT.pack(3, codec.VERSION, TAG, seq, 123, *vals)


# --- the codec --------------------------------------------------------------------------------

def test_the_crc_is_sae_j1850_as_the_crc_package_computes_it():
    assert crc8_j1850(b"123456789") == 0x4B  # the catalogued check value of CRC-8/SAE-J1850
    crc = pytest.importorskip("crc", reason="the registry's crc package (the test extra) is not installed")
    calc = crc.Calculator(crc.Crc8.SAEJ1850)
    rng = np.random.default_rng(1)
    for n in range(0, 24):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc8_j1850(data) == calc.checksum(data), data.hex()


def test_the_dbc_describes_the_classic_frames_and_cantools_decodes_them():
    """Ids, lengths, factors and the telemetry multiplexer as bus/classic.py has them; a frame
    the encoder made decodes through cantools to the values the decoder gives."""
    from bus.dbc import load_dbc

    db = load_dbc()
    msgs = [db.get_message_by_frame_id(i) for i in CLASSIC_IDS]
    assert [m.length for m in msgs] == [8] * 4 and not any(m.is_fd for m in msgs)
    factors = {s.name: s.scale for m in msgs for s in m.signals}
    assert {k: factors[k] for k in ("x1", "x2", "r", "xm1", "xm2")} == dict.fromkeys(("x1", "x2", "r", "xm1", "xm2"),
                                                                                 FACTOR_X)
    assert factors["u"] == factors["u_applied"] == FACTOR_U
    assert factors["th1"] == factors["th2"] == factors["thr"] == FACTOR_TH
    assert msgs[2].is_multiplexed()
    enc, dec = ClassicEncoder(TAG, H), ClassicDecoder(TAG, H)
    (f,) = enc.encode(0, _meas(5))
    sig = db.decode_message(CLASSIC_IDS[0], f)
    m = codec.decode(dec.decode(0, f)[0])
    assert (sig["x1"], sig["x2"], sig["u_applied"], sig["counter"]) == (m.x1, m.x2, m.u_applied, 5)
    a, b = enc.encode(2, _tele(5))
    dec.decode(2, a)
    t = codec.decode(dec.decode(2, b)[0])
    sa, sb = db.decode_message(CLASSIC_IDS[2], a), db.decode_message(CLASSIC_IDS[2], b)
    assert (sa["part"], sb["part"]) == (0, 1)
    assert (sa["r"], sa["xm1"], sa["xm2"], sb["th1"], sb["th2"], sb["thr"]) == (t.r, t.xm1, t.xm2, t.th1, t.th2,
                                                                               t.thr)
    end = codec.END_STRUCT.pack(4, codec.VERSION, TAG, 40_001, 0, 2)
    assert db.decode_message(CLASSIC_IDS[3], enc.encode(3, end)[0])["seq"] == 40_001


def test_the_wire_value_is_the_effects_quantiser_bit_for_bit():
    """n q with a power-of-two q is exact, so what a receiver reads is q round(v / q), the
    sensor and actuator quantum of plant_sim.effects: the in-process kernel with these quanta
    and the classic wire give the same numbers."""
    rng = np.random.default_rng(3)
    for q in (FACTOR_X, FACTOR_U, FACTOR_TH):
        v = np.concatenate([rng.uniform(-INT_MAX * q, INT_MAX * q, 20_000),
                            (np.arange(-50, 50) + 0.5) * q])  # ties: half to even, in both
        got = np.array([wire_value(x, q) for x in v])
        want = np.array([quantise(x, q) for x in v])
        assert np.array_equal(got, want), q


def test_out_of_range_values_saturate_and_are_counted_never_wrap():
    enc, dec = ClassicEncoder(TAG, H), ClassicDecoder(TAG, H)
    big = 40.0  # 81,920 counts at FACTOR_X: an int16 would wrap it to a negative value
    (f,) = enc.encode(0, _meas(0, x1=big, x2=-big, u=1e6))
    m = codec.decode(dec.decode(0, f)[0])
    assert (m.x1, m.x2, m.u_applied) == (INT_MAX * FACTOR_X, -INT_MAX * FACTOR_X, INT_MAX * FACTOR_U)
    assert enc.saturated == 3
    assert to_int(INT_MAX * FACTOR_X, FACTOR_X) == (INT_MAX, False)


def test_the_counter_rebuilds_sequence_numbers_and_refuses_old_frames():
    enc, dec = ClassicEncoder(TAG, H), ClassicDecoder(TAG, H)
    ks = (0, 1, 1, 2, 2 + MAX_DELTA, 2 + 2 * MAX_DELTA, 3 + 2 * MAX_DELTA)
    frames = {k: enc.encode(0, _meas(k))[0] for k in ks}
    seqs = []
    for k in ks:
        frame, reason = dec.decode(0, frames[k])
        assert reason is None, (k, reason)
        m = codec.decode(frame, TAG)
        assert m.t == k * H and m.send_ns == 0
        seqs.append(m.seq)
    assert seqs == list(ks)  # across the counter's wrap; a repetition keeps its number
    # an older frame (MAX_DELTA + 1 behind the newest) is refused
    assert dec.decode(0, frames[2 + MAX_DELTA]) == (None, "bad_counter")
    assert dec.rejected == {"bad_counter": 1}
    # the sender refuses a jump the counter cannot carry, and says why
    with pytest.raises(SendGapError, match="rolling counter"):
        enc.encode(0, _meas(ks[-1] + MAX_DELTA + 1))
    assert COUNTER_MOD == 64 and 0 < MAX_DELTA < COUNTER_MOD // 2 + 1


def test_a_receiver_that_loses_count_refuses_every_later_frame_rather_than_misplace_it():
    """A recorder that misses 40 frames in a row sees the stream go on with counter steps of
    41, 42, ...: the first looks like an old frame (refused), the second follows it, so the
    receiver knows it lost count and refuses everything after on that channel. An isolated old
    frame (a stale copy) is refused alone and the stream goes on."""
    enc, dec = ClassicEncoder(TAG, H), ClassicDecoder(TAG, H)
    frames = [enc.encode(0, _meas(k))[0] for k in range(200)]
    for k in range(10):
        assert codec.decode(dec.decode(0, frames[k])[0]).seq == k
    assert dec.decode(0, frames[5]) == (None, "bad_counter")  # a stale copy of 5, alone
    assert codec.decode(dec.decode(0, frames[10])[0]).seq == 10
    # frames 11..50 never reach this receiver
    assert dec.decode(0, frames[51]) == (None, "bad_counter")
    assert dec.decode(0, frames[52]) == (None, "unsynced")
    assert all(dec.decode(0, f) == (None, "unsynced") for f in frames[53:200])  # never placed again
    assert dec.rejected == {"bad_counter": 2, "unsynced": 148}
    # an actuation's sample time is that of the measurement it answers (its low 16 bits are sent)
    act = codec.ACTUATION_STRUCT.pack(2, codec.VERSION, TAG, 0, 0, 0.0, 0.5, 0, 2_345_678)
    a = codec.decode(dec.decode(1, enc.encode(1, act)[0])[0])
    assert (a.seq, a.t, a.u, a.step_ns) == (0, 0.0, 0.5, 2_345_000)


def test_every_refused_frame_is_counted_by_reason():
    enc, dec = ClassicEncoder(TAG, H), ClassicDecoder(TAG, H)
    (f,) = enc.encode(0, _meas(0))
    flipped = f[:3] + bytes((f[3] ^ 0x10,)) + f[4:]
    (foreign,) = ClassicEncoder(TAG ^ 1, H).encode(0, _meas(0))  # another run's frame: its Data ID differs
    a, b = enc.encode(2, _tele(0))
    cases = [(0, f[:7], "bad_length"), (0, f + b"\0", "bad_length"), (0, flipped, "bad_crc"),
             (0, foreign, "bad_crc"), (1, f, "bad_crc"),  # a measurement on the actuation channel
             (2, b, "tele_incomplete")]
    for ch, data, reason in cases:
        assert dec.decode(ch, data) == (None, reason), reason
    # part 1 on a measurement: the CRC holds (made by a careless sender), the part does not
    body = bytes(f[:6]) + bytes((f[6] | 0x40,))
    bad_part = body + bytes((crc8_j1850(body, crc8_j1850(bytes((0x10, 0x02, TAG & 0xFF, TAG >> 8))) ^ 0xFF),))
    assert dec.decode(0, bad_part) == (None, "bad_part")
    # a part 0 whose part 1 never came is counted when the next part 0 arrives
    a2, b2 = enc.encode(2, _tele(1))
    assert dec.decode(2, a) == (None, None) and dec.decode(2, a2) == (None, None)
    assert dec.decode(2, b2)[0] is not None
    assert dec.rejected == {"bad_length": 2, "bad_crc": 3, "tele_incomplete": 2, "bad_part": 1}


# --- the config -------------------------------------------------------------------------------

def test_the_classic_profile_sets_the_runs_quanta(seed_cfg):
    fx = effects_from_config(classic(seed_cfg))
    assert fx.sensor_quantum == (FACTOR_X, FACTOR_X) and fx.u_quantum == FACTOR_U
    assert (fx.u_min, fx.u_max) == (-INT_MAX * FACTOR_U, INT_MAX * FACTOR_U)
    coarse = dataclasses.replace(seed_cfg.sensor, quantum=(8 * FACTOR_X, 0.0))
    fx = effects_from_config(dataclasses.replace(classic(seed_cfg), sensor=coarse))
    assert fx.sensor_quantum == (8 * FACTOR_X, FACTOR_X)  # a coarser sensor keeps its own
    assert effects_from_config(seed_cfg).sensor_quantum == (0.0, 0.0)  # fd64: nothing changes


@pytest.mark.parametrize("edit, says", [
    (lambda c: dataclasses.replace(c, wire=WireConfig("can20")), "wire.profile must be one of"),
    (lambda c: dataclasses.replace(classic(c), sensor=dataclasses.replace(c.sensor, quantum=(0.001, 0.0))),
     "sensor.quantum[0] = 0.001 with wire.profile = 'classic'"),
    (lambda c: dataclasses.replace(classic(c), actuator=dataclasses.replace(c.actuator, quantum=0.01)),
     "would round twice"),
    (lambda c: dataclasses.replace(classic(c), actuator=dataclasses.replace(c.actuator, u_max=3.3)),
     "actuator.u_max = 3.3 with wire.profile = 'classic' must be a multiple"),
    (lambda c: classic(with_overrides(c, transport="zenoh", mode="realtime")), "runs in lockstep"),
])
def test_a_bad_classic_config_names_the_key(seed_cfg, edit, says):
    with pytest.raises(ConfigError) as exc:
        validate(edit(seed_cfg))
    assert says in str(exc.value)


# --- the loop ---------------------------------------------------------------------------------

def classic_effects_cfg(seed_cfg, transport: str):
    """Every effect on (tests/test_lockstep.py's config), with the quanta the classic wire
    brings (its own) and input limits on its grid: 2 s, tau = 1.3 ms."""
    from tests.test_lockstep import effects_cfg

    c = effects_cfg(seed_cfg, transport=transport)
    c = dataclasses.replace(c, sensor=dataclasses.replace(c.sensor, quantum=(0.0, 4 * FACTOR_X)),
                            actuator=dataclasses.replace(c.actuator, quantum=0.0, u_min=-3.0, u_max=3.0))
    c = classic(c)
    validate(c)
    return c


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_every_effect_on_over_the_classic_wire_is_the_in_process_run_bit_for_bit(seed_cfg, transport, tmp_path):
    """inproc, Zenoh and CAN carry the classic frames; each run equals the in-process kernel with
    the wire's quanta at every sample (the input as the wire carries it), and over a bus its
    log is complete, replays bit for bit, and the report says what this wire does not carry."""
    cfg = classic_effects_cfg(seed_cfg, transport)
    ref = run_single(build_system(cfg))
    bus = transport != "inproc"
    log = tmp_path / "classic.mcap"
    o = run(cfg, record=bus, log=str(log) if bus else None)
    assert o.status == "complete", f"{o.status}: {o.messages}"
    assert o.steps == ref.metrics.steps == 2001
    u_wire = np.array([wire_value(v, FACTOR_U) if math.isfinite(v) else v for v in ref.u])
    assert not np.array_equal(u_wire, ref.u, equal_nan=True)  # the wire did quantise u
    for name, a, b in (("x", o.x, ref.x), ("u", o.u, u_wire), ("theta", o.theta, ref.theta), ("xm", o.xm, ref.xm)):
        assert np.array_equal(a, b, equal_nan=True), (name, np.argwhere(a != b)[:3])
    assert o.plant["effects"] == ref.counters and min(ref.counters.values()) > 0
    for side in o.counters.values():
        assert set(side) <= {"duplicate"}, o.counters  # nothing refused, nothing saturated
    if not bus:
        return
    assert o.log_complete and not o.log_missing, (o.log_missing, o.messages)
    rp = dstr_main("replay", log)
    assert rp.returncode == 0 and "replay OK: 2001 samples" in rp.stdout, rp.stdout + rp.stderr
    rep = dstr_main("report", log, "--json")
    s = json.loads(rep.stdout)
    assert s["samples"] == 2001 and not any(s["missing"].values())
    assert set(s["latency"]) == {"controller_step"} and "no timestamps" in s["latency_note"]
    from recording.logread import read_log

    L = read_log(log)
    gains = np.array([[m["theta1"], m["theta2"], m["theta_r"]] for m in L.messages["tele"]])
    x = np.array([[m["x1"], m["x2"]] for m in L.messages["meas"]])
    # logged as the wire carries them: on its grids
    assert np.array_equal(gains, np.round(gains / FACTOR_TH) * FACTOR_TH)
    assert np.array_equal(x, np.round(x / FACTOR_X) * FACTOR_X) and not np.array_equal(x, np.round(x / 8 / FACTOR_X) * 8 * FACTOR_X)
    assert np.array_equal(x[:, 1], np.round(x[:, 1] / 4 / FACTOR_X) * 4 * FACTOR_X)  # x2's coarser sensor


def test_a_state_beyond_the_wires_range_saturates_and_the_run_says_so(seed_cfg):
    """x1(0) = 20 is past the +-16 of the wire's int16 at 2^-11: the plant's frames clamp it and
    count each clamp; the summary names it."""
    from dstr.summary import summary_text

    cfg = classic(with_overrides(seed_cfg, transport="inproc", duration=0.2))
    cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, x0=(20.0, 0.0)))
    o = run(cfg, record=False)
    assert o.counters["plant"].get("saturated", 0) > 0, o.counters
    assert float(np.max(o.controller["x"][:, 0])) == INT_MAX * FACTOR_X
    assert "saturated" in summary_text(o, build_system(cfg))


def test_classic_frames_travel_as_classic_can_frames_on_the_classic_ids():
    """Over python-can the profile sends 8-byte frames without FD or bit-rate switch on
    0x210..0x240 (telemetry: two frames on 0x230), as a listener of its own sees them."""
    import can

    from bus.can_transport import bus_kwargs
    from bus.ports import free_udp_port
    from bus.settings import CanSettings
    from bus.transport import Channel, open_transport

    s = CanSettings(port=free_udp_port())
    listener = can.Bus(**bus_kwargs(s))
    try:
        with open_transport(s, "classic-wire", frozenset(), profile="classic", h=H) as tx:
            tag = codec.run_tag_for("classic-wire")
            tx.send(Channel.MEAS, codec.MEASUREMENT_STRUCT.pack(1, codec.VERSION, tag, 0, 0, 0.0, 0.1, 0.2, 0.0))
            tx.send(Channel.TELE, codec.TELEMETRY_STRUCT.pack(3, codec.VERSION, tag, 0, 0, *(0.5,) * 6))
            tx.send(Channel.END, codec.END_STRUCT.pack(4, codec.VERSION, tag, 1, 0, 0))
            got = []
            end = time.monotonic() + 10.0
            while len(got) < 4 and time.monotonic() < end:
                m = listener.recv(0.5)
                if m is not None:
                    got.append(m)
    finally:
        listener.shutdown()
    assert [m.arbitration_id for m in got] == [CLASSIC_IDS[0], CLASSIC_IDS[2], CLASSIC_IDS[2], CLASSIC_IDS[3]]
    assert all(len(m.data) == 8 and not m.is_fd and not m.bitrate_switch and not m.is_extended_id for m in got)


def test_frames_with_a_bad_crc_injected_into_a_run_are_refused_counted_and_logged(seed_cfg, tmp_path):
    """Over CAN (udp_multicast): a frame with one bit flipped, one of another run (its Data ID
    differs) and a 7-byte one, on the measurement and on the actuation id, while the loop runs.
    Each is refused by its receiver with its reason and logged on /dstr/rejected; the run's
    numbers are the in-process run's. (An old counter with a good CRC is the codec test's: in a
    live run whether a counter is old depends on when it arrives.)"""
    from bus.transport import Channel, open_transport
    from recording.logread import read_log
    cfg = classic(with_overrides(seed_cfg, transport="can", duration=5.0, log_dir=str(tmp_path)))
    log = tmp_path / "inject.mcap"
    box: dict = {"sent": []}

    def bad_frames(tag: int) -> list:
        enc = ClassicEncoder(tag, H)
        (m,) = enc.encode(0, codec.MEASUREMENT_STRUCT.pack(1, codec.VERSION, tag, 3, 0, 3 * H, 0.1, 0.2, 0.0))
        (a,) = enc.encode(1, codec.ACTUATION_STRUCT.pack(2, codec.VERSION, tag, 3, 0, 3 * H, 0.5, 0, 0))
        (f,) = ClassicEncoder(tag ^ 0x0F0F, H).encode(0, codec.MEASUREMENT_STRUCT.pack(1, codec.VERSION, tag ^ 0x0F0F,
                                                                                   3, 0, 3 * H, 0.1, 0.2, 0.0))
        flip = lambda b: b[:2] + bytes((b[2] ^ 0x01,)) + b[3:]  # noqa: E731
        return [(Channel.MEAS, flip(m), "controller", "bad_crc"), (Channel.MEAS, f, "controller", "bad_crc"),
                (Channel.MEAS, m[:7], "controller", "bad_length"), (Channel.ACT, flip(a), "plant", "bad_crc"),
                (Channel.ACT, a[:7], "plant", "bad_length")]

    def on_plan(run_id, plan):
        def inject():
            try:
                tag = codec.run_tag_for(run_id)
                # the raw backend sends these bytes as they are; a classic endpoint of our own
                # hears the loop's measurements, so the frames go out while the loop runs
                with open_transport(plan["plant"], run_id, frozenset(), classic=True) as tr, \
                        open_transport(plan["plant"], run_id, frozenset({Channel.MEAS}), profile="classic",
                                       h=H) as ear:
                    end = time.monotonic() + 60.0
                    while time.monotonic() < end:
                        rx = ear.recv(0.1)
                        if rx is not None and codec.decode(rx.data, tag).seq >= 50:
                            break
                    for ch, data, side, reason in bad_frames(tag):
                        tr.send(ch, data)
                        box["sent"].append((side, reason))
                    box["at"] = time.monotonic()
            except Exception as exc:  # noqa: BLE001 - reported by the test
                box["error"] = exc

        box["t"] = threading.Thread(target=inject, daemon=True)
        box["t"].start()

    o = run(cfg, record=True, log=str(log), on_plan=on_plan)
    box["end"] = time.monotonic()
    box["t"].join(30.0)
    assert "error" not in box, repr(box.get("error"))
    assert len(box["sent"]) == 5 and box["at"] < box["end"], box
    assert o.status == "complete" and o.log_complete, (o.status, o.messages, o.log_missing)
    ref = run_single(build_system(cfg))
    assert np.array_equal(o.x, ref.x) and np.array_equal(o.theta, ref.theta)
    for side in ("controller", "plant"):
        want: dict = {}
        for s_, reason in box["sent"]:
            if s_ == side:
                want[reason] = want.get(reason, 0) + 1
        got = {k: v for k, v in o.counters.get(side, {}).items() if k != "duplicate"}
        assert got == want, (side, o.counters, want, o.recorder)
    L = read_log(log)
    reasons = sorted(r["reason"] for r in L.messages.get("rejected", []))
    assert reasons == sorted(r for _, r in box["sent"]), reasons
    assert all(len(bytes.fromhex(r["hex"])) in (7, 8) for r in L.messages["rejected"])


def test_the_shipped_classic_config_is_the_seed_with_the_wires_quanta(seed_cfg):
    """configs/can-classic.toml is configs/can.toml with [wire] profile = "classic": over
    udp_multicast it gives the in-process run of the seed with the sensor and actuator quanta
    2^-11 and 2^-9 set by hand, bit for bit."""
    from dstr.config import load_config
    from tests.conftest import ROOT

    cfg = with_overrides(load_config(ROOT / "configs" / "can-classic.toml"), duration=1.0)
    assert cfg.wire.profile == "classic" and cfg.transport.kind == "can"
    by_hand = with_overrides(seed_cfg, transport="inproc", duration=1.0)
    by_hand = dataclasses.replace(by_hand, sensor=dataclasses.replace(by_hand.sensor, quantum=(FACTOR_X, FACTOR_X)),
                                  actuator=dataclasses.replace(by_hand.actuator, quantum=FACTOR_U))
    ref = run_single(build_system(by_hand))
    o = run(cfg, record=False)
    assert o.status == "complete", o.messages
    assert np.array_equal(o.x, ref.x) and np.array_equal(o.theta, ref.theta) and np.array_equal(o.xm, ref.xm)
    plain = run_single(build_system(with_overrides(seed_cfg, duration=1.0)))
    assert not np.array_equal(o.theta, plain.theta)  # the quanta act


def test_the_decoder_refuses_or_decodes_any_bytes_and_never_raises():
    """Random bytes of any length on any channel: each is refused with a reason, held (a
    telemetry part 0), or decoded to a frame the fd64 codec accepts, with finite values on the
    wire's grid; whatever is refused is counted once."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    dec = ClassicDecoder(TAG, H)
    seen = {"n": 0}

    @settings(max_examples=3000, deadline=None, derandomize=True)
    @given(st.integers(0, 3), st.binary(min_size=0, max_size=12), st.booleans())
    def check(ch, data, good_crc):
        if good_crc and len(data) == 8:  # give it a valid CRC: past the check, the rest must hold
            body = data[:7]
            data = body + bytes((crc8_j1850(body, crc8_j1850(bytes((CLASSIC_IDS[ch] & 0xFF, CLASSIC_IDS[ch] >> 8,
                                                                     TAG & 0xFF, TAG >> 8))) ^ 0xFF),))
        before = sum(dec.rejected.values())
        frame, reason = dec.decode(ch, data)
        seen["n"] += 1
        if reason is not None:
            assert frame is None and sum(dec.rejected.values()) >= before + 1
            return
        if frame is None:
            assert ch == 2  # a part 0 held for its part 1
            return
        m = codec.decode(frame, TAG)
        vals = [getattr(m, f) for f in ("x1", "x2", "u_applied", "u", "r", "xm1", "xm2", "th1", "th2", "thr")
                if hasattr(m, f)]
        assert all(math.isfinite(v) and abs(v) <= INT_MAX * max(FACTOR_U, FACTOR_TH) for v in vals), m

    check()
    assert seen["n"] == 3000 and dec.rejected.get("bad_crc", 0) > 0


def test_a_telemetry_part_left_alone_is_logged_as_refused_with_its_bytes():
    """A part 0 whose part 1 never comes is refused when the next part 0 arrives, and the
    wrapper hands its bytes to the recorder like any other refused frame."""
    from bus.settings import InprocSettings
    from bus.transport import Channel, open_transport

    s = InprocSettings(hub_name="classic-tele")
    tag = codec.run_tag_for("tele-run")
    enc = ClassicEncoder(tag, H)
    with open_transport(s, "tele-run", frozenset({Channel.TELE}), profile="classic", h=H) as rx, \
            open_transport(s, "tele-run", frozenset()) as raw:
        a0, _ = enc.encode(2, codec.TELEMETRY_STRUCT.pack(3, codec.VERSION, tag, 0, 0, *(0.5,) * 6))
        a1, b1 = enc.encode(2, codec.TELEMETRY_STRUCT.pack(3, codec.VERSION, tag, 1, 0, *(0.25,) * 6))
        for f in (a0, a1, b1):  # part 1 of sample 0 lost
            raw.send(Channel.TELE, f)
        got = rx.recv(5.0)
        assert got is not None and codec.decode(got.data, tag).seq == 1
        assert [(r.data, why) for r, why in rx.take_rejected()] == [(a0, "tele_incomplete")]
        assert rx.frame_counters() == {"tele_incomplete": 1}


def test_values_past_the_float_range_saturate_and_nan_is_an_error():
    assert to_int(math.inf, FACTOR_X) == (INT_MAX, True) and to_int(-1e308, FACTOR_X) == (-INT_MAX, True)
    with pytest.raises(ValueError, match="not a number"):
        to_int(math.nan, FACTOR_U)
