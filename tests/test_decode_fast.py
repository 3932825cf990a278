"""The CAN decoder's two paths and the TCM2 parser's two entries give the same samples.

The CAN decoder's state machine is drivers/can_kernel.py (numba) behind CanDecoder, fed a
frame at a time by the live driver (``feed``) and a whole capture at a time by the replay
(tools.captures.read_capture + drivers.can_decoder.decode_capture, ``feed_frames``); TCM2
words go through Tcm2Parser.feed or feed_many. What the decoded values must be is
tests/test_can_decoder_icd.py's (the ICD, bytes in, values out); here:

- golden records of the three fixtures and two BROAD trials (tests/decode_golden.py: the
  samples, the CAN and TCM2 counters and rejects, the last error, the ADC1 node state, the
  depth zero): the live path and the batch path (two chunk sizes) must give them, and a
  difference is reported by its first sample and its fields;
- random, mutated frame streams (lost, duplicated, swapped, truncated and bit-flipped frames,
  restarts, heartbeats, time jumps both ways, rails, reference faults, bad excitation,
  thrust out of range, odd frames, bad timestamps, ticks and depth-zero commands) on nominal,
  calibrated, uncalibrated and re-timed configurations: a frame at a time (struct and
  cantools frame decode) == whole segments;
- random, corrupted TCM2 lines: feed == feed_many.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import struct

import can
import numpy as np
import pytest

import decode_golden
import drivers_synth as syn
from drivers import can_kernel as ck
from gateway.contract import icd
from drivers.can_decoder import CanDecoder, decode_capture
from drivers.tcm2 import Tcm2Parser
from gateway.contract.config import load_config
from tools import captures
from tools.emulators.frames import AdcConversion, Tcm2Reading, encode_conversion, encode_heartbeat, tcm2_line



def _dataset(name):
    ds = decode_golden.dataset(name)
    if ds is None:
        pytest.skip(f"BROAD data not present for {name}")
    return ds


@pytest.fixture(autouse=True)
def _quiet():
    logging.getLogger("drivers").setLevel(logging.ERROR)
    yield
    logging.getLogger("drivers").setLevel(logging.NOTSET)


# ------------------------------------------------------------------ captures: the golden records

@pytest.mark.parametrize("name", decode_golden.DATASETS)
def test_live_path_gives_the_golden_samples(name):
    out, can, tcm = decode_golden.decode_live(*_dataset(name))
    decode_golden.check(name, out, can, tcm)


@pytest.mark.parametrize("chunk_bytes", [captures._FRAME_CHUNK_BYTES, 1 << 16])
@pytest.mark.parametrize("name", decode_golden.DATASETS)
def test_batch_path_gives_the_golden_samples(name, chunk_bytes):
    cfg, d = _dataset(name)
    can, tcm = CanDecoder(cfg), Tcm2Parser(cfg)
    out = []
    for chunk in captures.read_capture(d / "can.log", d / "tcm2.log", chunk_bytes=chunk_bytes):
        out += decode_capture(can, tcm, chunk)
    out += can.flush()
    decode_golden.check(name, out, can, tcm)


def test_a_difference_is_reported_by_sample_and_field():
    out, can, tcm = decode_golden.decode_live(*_dataset("survey_15s"))
    i = next(k for k, x in enumerate(out) if type(x).__name__ == "MotionPakSample" and k > 700)
    out[i] = dataclasses.replace(out[i], vref_v=out[i].vref_v + 1e-9)
    can.counters.counts["mp_gaps"] += 2
    with pytest.raises(AssertionError) as e:
        decode_golden.check("survey_15s", out, can, tcm)
    text = str(e.value)
    assert f"first differing sample: #{i}, MotionPakSample" in text
    assert "fields that differ in samples 512..767: MotionPakSample.vref_v" in text
    assert "can counts (decoded, golden): {'mp_gaps': (" in text


# ------------------------------------------------------------------ random streams, both paths

def _configs():
    cfg = load_config()
    S = np.array([[1.02, 0.01, 0.0], [-0.005, 0.98, 0.0], [0.0, 0.02, 1.01]])
    cal = dataclasses.replace(
        cfg.calibration, gyro_sensitivity=S.tolist(), gyro_temp_coeff_rad_s_per_c=[1e-4, -2e-4, 5e-5],
        gyro_bias_rad_s=[0.01, -0.02, 0.003], accel_sensitivity=S.T.tolist(),
        accel_temp_coeff_m_s2_per_c=[1e-3, 0.0, -2e-3], accel_bias_m_s2=[0.1, -0.05, 0.2], depth_bias_m=0.05)
    calibrated = cfg.replace(calibration=cal)
    s = cfg.sensors
    retimed = cfg.replace(sensors=dataclasses.replace(
        s, motionpak=dataclasses.replace(s.motionpak, group_timeout_s=0.035, latency_s=0.0),
        depth=dataclasses.replace(s.depth, surface_zero_samples=3, surface_zero_max_m=0.01)))
    return {"nominal": (cfg, True), "calibrated": (calibrated, True), "uncalibrated": (calibrated, False),
            "retimed": (retimed, True)}


CONFIGS = _configs()


def _thrust(t, seq, rng):
    d = rng.integers(-100, 101, 5)
    if rng.random() < 0.15:
        d[rng.integers(0, 5)] = rng.choice([101, -101, 127, -128])
    flags = int(rng.choice([1, 0, 3, 2, 1, 1, 0x81]))
    data = struct.pack("<5bxBB", *map(int, d), seq & 255, flags)
    return can.Message(timestamp=t, arbitration_id=icd.THRUST_CMD, data=data, is_extended_id=False)


def _stream(rng, cfg):
    """A random receive-ordered-ish frame stream with faults: ("msg", m) / ("tick", t) / ("zero",)."""
    lat = cfg.sensors.motionpak.latency_s
    t = syn.T0 + float(rng.uniform(0, 5))
    seq, tseq = int(rng.integers(0, 256)), int(rng.integers(0, 256))
    msgs = []
    if rng.random() < 0.5:
        msgs.append(encode_heartbeat(t - 0.05, icd.NMT_BOOT_UP))
    for k in range(int(rng.integers(3, 90))):
        counts = syn.conversion_counts(cfg, 1.0 + k * 0.01).copy()
        r = rng.random()
        if r < 0.08:
            counts[rng.integers(0, 10)] = rng.choice([32767, -32768, -32767, 32766])
        elif r < 0.11:
            counts[7] = rng.integers(-32768, 32768)        # reference monitor anywhere
        elif r < 0.14:
            counts[9] = rng.integers(-32768, 50)           # excitation at or below 0 V
        elif r < 0.17:
            counts[8] = rng.integers(-32768, 32768)        # pressure beyond the span
        elif r < 0.19:
            counts[6] = rng.choice([32767, -32768])        # temperature at a rail
        conv = AdcConversion(t, seq, counts, first=bool(rng.random() < 0.04), ref_fault=bool(rng.random() < 0.04))
        frames = encode_conversion(conv, lat)
        if rng.random() < 0.03:  # status bit0 without a channel at a rail
            f = frames[int(rng.integers(0, len(frames)))]
            f.data = bytearray(f.data)
            f.data[7] |= icd.STATUS_CLIPPED
        msgs += frames
        if rng.random() < 0.2:
            msgs.append(_thrust(t + 0.002, tseq, rng))
            tseq += int(rng.choice([1, 1, 1, 2, 5, 200]))
        if rng.random() < 0.08:
            msgs.append(encode_heartbeat(t + 0.003, int(rng.choice([5, 5, 0x7F, 0, 0x42]))))
        t += float(rng.choice([0.01] * 30 + [0.0, 0.005, 0.02, 0.05, 0.3, 2.0, 2.6, 3.5, 8.0, -0.02, -1.0]))
        seq = (seq + int(rng.choice([1] * 30 + [0, 2, 3, 4, 6, 128, 255, int(rng.integers(0, 256))]))) % 256
    for _ in range(int(rng.integers(0, 12))):  # mutations
        if not msgs:
            break
        i = int(rng.integers(0, len(msgs)))
        m = msgs[i]
        op = rng.choice(["drop", "dup", "swap", "truncate", "flip", "retime", "odd", "bad_t", "unknown"])
        if op == "drop":
            msgs.pop(i)
        elif op == "dup":
            msgs.insert(i, can.Message(timestamp=m.timestamp + float(rng.choice([0.0, 0.001, 1.5])),
                                       arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False))
        elif op == "swap" and i + 1 < len(msgs):
            msgs[i], msgs[i + 1] = msgs[i + 1], msgs[i]
        elif op == "truncate":
            m.data = bytearray(bytes(m.data)[:int(rng.integers(0, len(m.data) + 1))])
            m.dlc = len(m.data)
        elif op == "flip" and len(m.data):
            m.data = bytearray(m.data)
            m.data[int(rng.integers(0, len(m.data)))] ^= 1 << int(rng.integers(0, 8))
        elif op == "retime":
            m.timestamp += float(rng.normal(0, 0.02))
        elif op == "odd":
            kw = {"is_extended_id": False, str(rng.choice(["is_error_frame", "is_remote_frame", "is_extended_id",
                                                          "is_fd"])): True}
            msgs.insert(i, can.Message(timestamp=m.timestamp, arbitration_id=int(rng.integers(0, 1 << 11)),
                                       data=b"\x01\x02", **kw))
        elif op == "bad_t":
            msgs.insert(i, can.Message(timestamp=float(rng.choice([math.nan, math.inf, -math.inf])),
                                       arbitration_id=icd.MP_GYRO, data=bytes(8), is_extended_id=False))
        elif op == "unknown":
            msgs.insert(i, can.Message(timestamp=m.timestamp, arbitration_id=0x123, data=b"\x00", is_extended_id=False))
    ops = []
    for m in msgs:
        ops.append(("msg", m))
        if rng.random() < 0.03 and math.isfinite(m.timestamp):
            ops.append(("tick", m.timestamp + float(rng.choice([0.001, 0.01, 0.02, 3.5]))))
        if rng.random() < 0.005:
            ops.append(("zero",))
    return ops


def _kind(m) -> int:
    if not math.isfinite(m.timestamp):
        return ck.KIND_BAD_TS
    for kind, attr in ((ck.KIND_ERROR, "is_error_frame"), (ck.KIND_REMOTE, "is_remote_frame"),
                       (ck.KIND_EXTENDED, "is_extended_id"), (ck.KIND_FD, "is_fd")):
        if getattr(m, attr):
            return kind
    return ck.KIND_DATA


def _run_batch(dec: CanDecoder, ops):
    """The same ops, runs of frames between ticks and zero commands fed as arrays."""
    out, run = [], []

    def feed_run():
        if run:
            data = np.zeros((len(run), 8), dtype=np.uint8)
            for i, m in enumerate(run):
                b = bytes(m.data)[:8] if _kind(m) == ck.KIND_DATA else b""
                data[i, :len(b)] = np.frombuffer(b, dtype=np.uint8)
            out.extend(dec.feed_frames(np.array([m.timestamp for m in run], dtype=float),
                                       np.array([m.arbitration_id for m in run]), np.array([_kind(m) for m in run]),
                                       np.array([len(m.data) if _kind(m) == ck.KIND_DATA else 0 for m in run]),
                                       data)[0])
            run.clear()
    for op in ops:
        if op[0] == "msg":
            run.append(op[1])
            continue
        feed_run()
        out += dec.tick(op[1]) if op[0] == "tick" else dec.zero_depth() or []
    feed_run()
    return out + dec.flush()


def _run_live(dec, ops):
    out = []
    for op in ops:
        if op[0] == "msg":
            out += dec.feed(op[1])
        elif op[0] == "tick":
            out += dec.tick(op[1])
        else:
            dec.zero_depth()
    return out + dec.flush()


def _decoded(dec, ops, runner=None):
    """(samples, counters, node, zero) of a decoder after the ops."""
    return _state(dec, (runner or _run_live)(dec, ops))


def _state(dec, out):
    zero = (dec.depth_zero_m, dec.depth_zero_established)
    c = dec.counters
    return ([repr(s) for s in out], list(c.counts.items()), list(c.rejects.items()), c.last_error,
            dec.node_state, dec.node_lost, zero)


@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_live_and_batch_paths_agree_on_mutated_streams(config):
    cfg, apply = CONFIGS[config]
    rng = np.random.default_rng(list(CONFIGS).index(config))
    kinds = {}
    for j in range(60):
        ops = _stream(rng, cfg)
        live = _decoded(CanDecoder(cfg, apply_calibration=apply), ops)
        if j % 6 == 0:   # cantools' own frame decode: the same raw signals as the DBC's struct layout
            assert _decoded(CanDecoder(cfg, apply_calibration=apply, frame_decoder="cantools"), ops) == live
        batch = _decoded(CanDecoder(cfg, apply_calibration=apply), ops, _run_batch)
        assert batch == live
        for k, v in live[1] + live[2]:
            kinds[k] = kinds.get(k, 0) + v
    # The streams reach the decoder's corners (not just clean conversions).
    for key in ("mp_gaps", "mp_partial_conversions", "mp_conversions_reordered", "adc1_restarts", "adc1_lost",
                "mp_ref_faults", "mp_vref_faults", "mp_gyro_clipped_conversions", "depth_gaps", "thrust_gaps",
                "duplicate_frame", "late_frame", "bad_dlc", "unknown_id", "bad_timestamp", "thrust_out_of_range",
                "bad_excitation", "heartbeat_bad_state", "extended_id", "remote_frame", "error_frame", "fd_frame"):
        assert kinds.get(key, 0) > 0, key


def test_int_timestamps_and_the_cantools_decode(cfg):
    msgs = [_thrust(10, 7, np.random.default_rng(1)),
            can.Message(timestamp=11, arbitration_id=icd.THRUST_CMD, data=bytes([5, 0, 0, 0, 0, 0, 8, 1]),
                        is_extended_id=False),
            encode_heartbeat(12, icd.NMT_OPERATIONAL)]
    msgs += encode_conversion(AdcConversion(13.0, 9, syn.conversion_counts(cfg, 0.0)), 0.0008)
    ops = [("msg", m) for m in msgs]
    fast = _decoded(CanDecoder(cfg), ops)
    assert _decoded(CanDecoder(cfg, frame_decoder="cantools"), ops) == fast
    assert len(fast[0]) == 3 and fast[4] == "operational"   # two thrust samples and a conversion
    (s,) = _run_live(CanDecoder(cfg), ops[1:2])
    assert type(s.t_s) is int and s.t_s == 11 and s.demand_pct == [5, 0, 0, 0, 0] and s.seq == 8


def test_tables_grow_when_time_stands_still(cfg):
    """Conversions that never complete nor time out (no time passes) pile up: the kernel's
    tables and outputs grow (beyond their first sizes), and the flush publishes them all."""
    ops = []
    for k in range(300):
        m = encode_conversion(AdcConversion(100.0, (7 * k) % 256, syn.conversion_counts(cfg, 0.0)), 0.0, 0.0)[0]
        ops.append(("msg", m))
    live = _decoded(CanDecoder(cfg), ops)
    assert _decoded(CanDecoder(cfg), ops, _run_batch) == live
    counts = dict(live[1])
    assert counts["mp_conversions_started"] == 300 and counts["mp_partial_conversions"] == 300
    assert len(live[0]) == 300 and counts["published"] == 300


# ------------------------------------------------------------------ TCM2

def _tcm2_lines(rng, n):
    out = []
    for _ in range(n):
        r = Tcm2Reading(0.0, float(rng.uniform(0, 360)), float(rng.uniform(-95, 95)), float(rng.uniform(-60, 60)),
                        rng.uniform(-99, 99, 3), float(rng.uniform(-20, 60)),
                        int(rng.choice([0, 0, 0, 0x001, 0x002, 0x004, 0x010, 0x040, 0x400, 0x800, 0x100, 0xFFF])))
        fields = "".join(k for k in icd.TCM2_FIELDS if rng.random() < 0.9) or "C"
        line = tcm2_line(r, fields=fields, sdo="n" if rng.random() < 0.05 else "t")
        x = rng.random()
        if x < 0.05:
            i = int(rng.integers(0, len(line)))
            line = line[:i] + chr(int(rng.integers(32, 127))) + line[i + 1:]
        elif x < 0.08:
            line = line[:int(rng.integers(0, len(line)))]
        elif x < 0.10:
            line = line[:5] + "\x07\xe9" + line[5:]
        elif x < 0.12:
            line = rng.choice([":", ":E010", "", "\r\n", "$*00", "$C1000.0*00"])
        elif x < 0.14:
            line = (line + "\r\n").encode("latin-1")
        t = float(rng.choice([1.0, 2.5, 7.25])) if rng.random() > 0.02 else float(rng.choice([math.nan, math.inf]))
        out.append((t, line))
    return out


def test_tcm2_feed_many_equals_feed(cfg):
    s = cfg.sensors
    rot = cfg.replace(sensors=dataclasses.replace(s, tcm2=dataclasses.replace(
        s.tcm2, rotation_body_from_module=[[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])),
        calibration=dataclasses.replace(cfg.calibration, mag_hard_iron_ut=[1.5, -2.0, 0.5],
                                        mag_soft_iron=[[1.05, 0.02, 0.0], [0.02, 0.97, 0.01], [0.0, 0.01, 1.0]]))
    rng = np.random.default_rng(5)
    for c in (cfg, rot):
        lines = _tcm2_lines(rng, 1500)
        one, many = Tcm2Parser(c), Tcm2Parser(c)
        a = [repr(one.feed(t, x)) for t, x in lines]
        assert [repr(s) for s in many.feed_many([t for t, _ in lines], [x for _, x in lines])] == a
        assert list(many.counters.counts.items()) == list(one.counters.counts.items())
        assert list(many.counters.rejects.items()) == list(one.counters.rejects.items())
        assert many.counters.last_error == one.counters.last_error and many.last_reply == one.last_reply
        assert sum(x != "None" for x in a) > 1000 and len(one.counters.rejects) >= 6


def test_batch_path_with_the_cantools_frame_decode():
    cfg, d = _dataset("faults_20s")
    can, tcm = CanDecoder(cfg, frame_decoder="cantools"), Tcm2Parser(cfg)
    out = []
    for chunk in captures.read_capture(d / "can.log", d / "tcm2.log"):
        out += decode_capture(can, tcm, chunk)
    out += can.flush()
    decode_golden.check("faults_20s", out, can, tcm)
