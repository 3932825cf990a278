"""The compiled decoders give what the pure-Python decoders gave, value for value.

The CAN decoder's state machine is drivers/can_kernel.py (numba) behind CanDecoder, fed a
frame at a time by the live driver (``feed``) and a whole capture at a time by the replay
(tools.captures.read_capture + drivers.can_decoder.decode_capture, ``feed_frames``); TCM2
words go through Tcm2Parser.feed_many. The oracle is tests/reference_decoders (drivers/ as
it was before the kernel):

- golden digests recorded with the oracle on the three fixtures and both BROAD trials
  (samples as JSON, the CAN and TCM2 counters and rejects with their key order, the last
  error, the ADC1 node state, the depth zero): the live path and the batch path (two chunk
  sizes) must give them exactly;
- random, mutated frame streams (lost, duplicated, swapped, truncated and bit-flipped frames,
  restarts, heartbeats, time jumps both ways, rails, reference faults, bad excitation,
  thrust out of range, odd frames, bad timestamps, ticks and depth-zero commands) on nominal,
  calibrated, uncalibrated and re-timed configurations: oracle == kernel a frame at a time
  == kernel on whole segments;
- random, corrupted TCM2 lines: oracle == feed == feed_many;
- the array reader gives read_can_records' frames (odd lines, chunk boundaries, bad lines
  named), and read_capture's order is merged_records'.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import struct
from pathlib import Path

import can
import numpy as np
import pytest

import drivers_synth as syn
from conftest import SHARED
from drivers import can_kernel as ck
from gateway.contract import icd
from drivers.can_decoder import CanDecoder, decode_capture
from drivers.tcm2 import Tcm2Parser
from gateway.contract.config import load_config
from reference_decoders.can_decoder import CanDecoder as RefCanDecoder
from reference_decoders.tcm2 import Tcm2Parser as RefTcm2Parser
from tools import captures
from tools.emulators.frames import AdcConversion, Tcm2Reading, encode_conversion, encode_heartbeat, tcm2_line
from tools.replay import merged_records

REPO = Path(__file__).resolve().parents[1]
BROAD = SHARED / "data" / "broad"
# sha256 of _blob() and the number of samples, from tests/reference_decoders (the pure-Python
# decoders) fed merged_records frame by frame.
GOLDEN = {
    "survey_15s": ("35f61bd6dabfb591b3046c906005a1fbc75ec01dec68ecccb87d241fa8190dcd", 2256),
    "faults_20s": ("5481d64351fd18c448458e9a1a046c4816e15b4f8f042680d147a0fbf13c2564", 2942),
    "manoeuvre_20s": ("d63e6084e4aa7bd17f28bd2da5661027b64d730cc99cd477ebff7567da1efb60", 3007),
    "broad_05": ("14baa34dd9adae0b8381d0396faf39703fcc19dc08cd24e45d7df3607fbed28e", 27006),
    "broad_14": ("18e20ce99e69c86f769aad77ed68db2de5a51217c987cc03e16a9007564396e0", 25270),
}


def _dataset(name):
    if name.startswith("broad_"):
        dirs = sorted(BROAD.glob(name[6:] + "_*")) if BROAD.is_dir() else []
        if not dirs:
            pytest.skip(f"BROAD data not present under {BROAD}")
        return load_config(REPO / "fixtures" / "broad-rig.toml"), dirs[0]
    return load_config(), REPO / "fixtures" / name


def _blob(samples, can_counters, node, zero, tcm_counters) -> str:
    return json.dumps({
        "samples": [(type(s).__name__, s.to_dict()) for s in samples],
        "can": [list(can_counters.counts.items()), list(can_counters.rejects.items()), can_counters.last_error,
                *node, *zero],
        "tcm2": [list(tcm_counters.counts.items()), list(tcm_counters.rejects.items()), tcm_counters.last_error]})


def _digest(samples, can: CanDecoder, tcm: Tcm2Parser):
    b = _blob(samples, can.counters, (can.node_state, can.node_lost),
              (can.depth_zero_m, can.depth_zero_established), tcm.counters)
    return hashlib.sha256(b.encode()).hexdigest(), len(samples)


@pytest.fixture(autouse=True)
def _quiet():
    logging.getLogger("drivers").setLevel(logging.ERROR)
    yield
    logging.getLogger("drivers").setLevel(logging.NOTSET)


# ------------------------------------------------------------------ captures: the golden digests

@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_live_path_gives_the_python_decoders_samples(name):
    cfg, d = _dataset(name)
    can, tcm = CanDecoder(cfg), Tcm2Parser(cfg)
    out = []
    for t, fid, data, msg in merged_records(d / "can.log", d / "tcm2.log"):
        if fid is not None:
            out += can.feed_frame(t, fid, data)
        elif msg is not None:
            out += can.feed(msg)
        else:
            s = tcm.feed(t, data)
            if s is not None:
                out.append(s)
    out += can.flush()
    assert _digest(out, can, tcm) == GOLDEN[name]


@pytest.mark.parametrize("chunk_bytes", [captures._FRAME_CHUNK_BYTES, 1 << 16])
@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_batch_path_gives_the_python_decoders_samples(name, chunk_bytes):
    cfg, d = _dataset(name)
    can, tcm = CanDecoder(cfg), Tcm2Parser(cfg)
    out = []
    for chunk in captures.read_capture(d / "can.log", d / "tcm2.log", chunk_bytes=chunk_bytes):
        out += decode_capture(can, tcm, chunk)
    out += can.flush()
    assert _digest(out, can, tcm) == GOLDEN[name]


# ------------------------------------------------------------------ random streams vs the oracle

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
        return ck.K_BAD_TS
    for kind, attr in ((ck.K_ERROR, "is_error_frame"), (ck.K_REMOTE, "is_remote_frame"),
                       (ck.K_EXTENDED, "is_extended_id"), (ck.K_FD, "is_fd")):
        if getattr(m, attr):
            return kind
    return ck.K_DATA


def _run_batch(dec: CanDecoder, ops):
    """The same ops, runs of frames between ticks and zero commands fed as arrays."""
    out, run = [], []

    def feed_run():
        if run:
            data = np.zeros((len(run), 8), dtype=np.uint8)
            for i, m in enumerate(run):
                b = bytes(m.data)[:8] if _kind(m) == ck.K_DATA else b""
                data[i, :len(b)] = np.frombuffer(b, dtype=np.uint8)
            out.extend(dec.feed_frames(np.array([m.timestamp for m in run], dtype=float),
                                       np.array([m.arbitration_id for m in run]), np.array([_kind(m) for m in run]),
                                       np.array([len(m.data) if _kind(m) == ck.K_DATA else 0 for m in run]),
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
    zero = (dec.depth.zero_m, dec.depth.zero_established) if isinstance(dec, RefCanDecoder) else \
        (dec.depth_zero_m, dec.depth_zero_established)
    c = dec.counters
    return ([repr(s) for s in out], list(c.counts.items()), list(c.rejects.items()), c.last_error,
            dec.node_state, dec.node_lost, zero)


@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_kernel_equals_the_python_decoder_on_mutated_streams(config):
    cfg, apply = CONFIGS[config]
    rng = np.random.default_rng(list(CONFIGS).index(config))
    kinds = {}
    for _ in range(60):
        ops = _stream(rng, cfg)
        ref = _decoded(RefCanDecoder(cfg, apply_calibration=apply), ops)
        live = _decoded(CanDecoder(cfg, apply_calibration=apply), ops)
        assert live == ref
        batch = _decoded(CanDecoder(cfg, apply_calibration=apply), ops, _run_batch)
        assert batch == ref
        for k, v in ref[1] + ref[2]:
            kinds[k] = kinds.get(k, 0) + v
    # The streams reach the decoder's corners (not just clean conversions).
    for key in ("mp_gaps", "mp_partial_conversions", "mp_conversions_reordered", "adc1_restarts", "adc1_lost",
                "mp_ref_faults", "mp_vref_faults", "mp_gyro_clipped_conversions", "depth_gaps", "thrust_gaps",
                "duplicate_frame", "late_frame", "bad_dlc", "unknown_id", "bad_timestamp", "thrust_out_of_range",
                "bad_excitation", "heartbeat_bad_state", "extended_id", "remote_frame", "error_frame", "fd_frame"):
        assert kinds.get(key, 0) > 0, key


def test_int_timestamps_and_cantools_decode_equal_the_python_decoder(cfg):
    msgs = [_thrust(10, 7, np.random.default_rng(1)),
            can.Message(timestamp=11, arbitration_id=icd.THRUST_CMD, data=bytes([5, 0, 0, 0, 0, 0, 8, 1]),
                        is_extended_id=False),
            encode_heartbeat(12, icd.NMT_OPERATIONAL)]
    msgs += encode_conversion(AdcConversion(13.0, 9, syn.conversion_counts(cfg, 0.0)), 0.0008)
    for kw in ({}, {"frame_decoder": "cantools"}):
        ops = [("msg", m) for m in msgs]
        assert _decoded(CanDecoder(cfg, **kw), ops) == _decoded(RefCanDecoder(cfg, **kw), ops)
    assert type(_run_live(CanDecoder(cfg), ops[1:2])[0].t_s) is int


def test_tables_grow_when_time_stands_still(cfg):
    """Conversions that never complete nor time out (no time passes) pile up: the kernel's
    tables and outputs grow, as the Python dicts did."""
    ops = []
    for k in range(300):
        m = encode_conversion(AdcConversion(100.0, (7 * k) % 256, syn.conversion_counts(cfg, 0.0)), 0.0, 0.0)[0]
        ops.append(("msg", m))
    ref = _decoded(RefCanDecoder(cfg), ops)
    assert _decoded(CanDecoder(cfg), ops) == ref
    assert _decoded(CanDecoder(cfg), ops, _run_batch) == ref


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


def test_tcm2_feed_many_equals_the_python_parser(cfg):
    s = cfg.sensors
    rot = cfg.replace(sensors=dataclasses.replace(s, tcm2=dataclasses.replace(
        s.tcm2, rotation_body_from_module=[[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])),
        calibration=dataclasses.replace(cfg.calibration, mag_hard_iron_ut=[1.5, -2.0, 0.5],
                                        mag_soft_iron=[[1.05, 0.02, 0.0], [0.02, 0.97, 0.01], [0.0, 0.01, 1.0]]))
    rng = np.random.default_rng(5)
    for c in (cfg, rot):
        lines = _tcm2_lines(rng, 1500)
        ref, one, many = RefTcm2Parser(c), Tcm2Parser(c), Tcm2Parser(c)
        a = [repr(ref.feed(t, x)) for t, x in lines]
        assert [repr(one.feed(t, x)) for t, x in lines] == a
        assert [repr(s) for s in many.feed_many([t for t, _ in lines], [x for _, x in lines])] == a
        for p in (one, many):
            assert list(p.counters.counts.items()) == list(ref.counters.counts.items())
            assert list(p.counters.rejects.items()) == list(ref.counters.rejects.items())
            assert p.counters.last_error == ref.counters.last_error and p.last_reply == ref.last_reply
        assert sum(x is not None for x in a) > 1000 and len(ref.counters.rejects) >= 6


# ------------------------------------------------------------------ the readers

ODD_LINES = [
    "(1700000000.000100) can0 181#2EFB0000FF7F1104",
    "",
    "  (1700000000.000200) vcan1 281#0011  ",
    "(1700000000.000300) 0 381# R",
    "(1700000000.000400) can0 12345678#DEADBEEF T",
    "(1700000000.000500) can0 200000FF#0000000000000000",
    "(1700000000.000600) can0 7FF#0102030405060708\r",
    "(1700000000) can0 000#",
    "(1700000000.0001234567) can0 181#abcdef0123456789",       # more digits than a double holds
    "(17000000000000000.5) can0 181#00",                         # beyond 2^53
    "(" + "9" * 400 + ") can0 181#00",                           # inf: a bad timestamp
    "(0.000001) can-x_1.2 481#0102030405060708",
    "(5.5) can0 181#01 R",
    "\t(6.25) can0 210#0000000000000101",
    "(7) c\x01n 181#00",                                         # a control character in the name
]


def _records_as_frames(path):
    out = []
    for t, fid, data, msg in captures.read_can_records(path):
        if fid is not None:
            kind = ck.K_DATA if math.isfinite(t) else ck.K_BAD_TS
            out.append((repr(t), fid, kind, len(data), data))
        else:
            kind = ck.K_BAD_TS if not math.isfinite(t) else ck.K_ERROR if msg.is_error_frame else ck.K_EXTENDED
            out.append((repr(t), msg.arbitration_id, kind, len(msg.data), bytes(msg.data)))
    return out


def _frames(path, chunk_bytes):
    out = []
    for fr in captures.read_can_frames(path, chunk_bytes=chunk_bytes):
        for t, fid, kind, dlc, data in zip(fr.t.tolist(), fr.fid.tolist(), fr.kind.tolist(), fr.dlc.tolist(),
                                           fr.data):
            out.append((repr(t), fid, kind, dlc, bytes(data[:dlc])))
    return out


@pytest.mark.parametrize("chunk_bytes", [1 << 20, 64, 1])
def test_read_can_frames_equals_read_can_records(tmp_path, chunk_bytes):
    p = tmp_path / "odd.log"
    text = "\n".join(ODD_LINES * 3)  # the last line without its LF
    p.write_bytes(text.encode("latin-1"))
    ref = _records_as_frames(p)
    assert len(ref) == 3 * (len(ODD_LINES) - 1)
    assert _frames(p, chunk_bytes) == ref
    fixture = REPO / "fixtures" / "faults_20s" / "can.log"
    assert _frames(fixture, 1 << 14) == _records_as_frames(fixture)


def test_read_can_frames_names_a_bad_line(tmp_path):
    good = ODD_LINES[0]
    for bad, reason in (("(1700000000.1) can0 181#2EFB0", "not a candump"), ("(1.0) can0 181#\xff", "ASCII"),
                        ("(1.0) can0 1811#00", "not a candump"), ("(1.) can0 181#00", "not a candump"),
                        ("(1.0) can0 181#000102030405060708", "not a candump")):
        p = tmp_path / "bad.log"
        p.write_bytes(("\n".join([good] * 5000 + [bad] + [good] * 10) + "\n").encode("latin-1"))
        with pytest.raises(captures.CaptureError) as e:
            for _ in captures.read_can_frames(p, chunk_bytes=1 << 12):
                pass
        assert e.value.line_no == 5001 and reason in str(e.value)


def _flatten_chunks(chunks):
    out = []
    for ch in chunks:
        fr, pos = ch.frames, ch.tcm2_pos.tolist()
        j = 0
        for i, t in enumerate(fr.t.tolist()):
            while j < len(pos) and pos[j] == i:
                out.append(("tcm2", ch.tcm2_t[j], ch.tcm2_text[j]))
                j += 1
            out.append(("can", t))
        out += [("tcm2", ch.tcm2_t[k], ch.tcm2_text[k]) for k in range(j, len(pos))]
    return out


@pytest.mark.parametrize("chunk_bytes", [1 << 20, 200])
def test_read_capture_merges_as_merged_records(tmp_path, chunk_bytes):
    rng = np.random.default_rng(3)
    t_can = np.round(np.cumsum(rng.choice([0.0, 0.001, 0.002, 0.0025], 400)) + 1000.0, 6)
    t_can[rng.integers(0, 400, 12)] -= 0.01  # receive times that step back
    t_tcm = np.round(np.sort(rng.choice(t_can, 40)) + rng.choice([0.0, 0.0, -0.0005, 0.0005], 40), 6)
    t_tcm[5], t_tcm[6] = t_tcm[6], t_tcm[5]
    (tmp_path / "can.log").write_text("".join(f"({t:.6f}) can0 181#00\n" for t in t_can))
    (tmp_path / "tcm2.log").write_text("".join(f"({t:.6f}) $C1.0*00\n" for t in t_tcm)
                                       + f"({t_can.max() + 1:.6f}) after\n")
    for can_p, tcm_p in ((tmp_path / "can.log", tmp_path / "tcm2.log"), (tmp_path / "can.log", None),
                         (None, tmp_path / "tcm2.log")):
        ref = [("can", r[0]) if r[1] is not None else ("tcm2", r[0], r[2]) for r in merged_records(can_p, tcm_p)]
        chunks = list(captures.read_capture(can_p, tcm_p, chunk_bytes=chunk_bytes))
        assert _flatten_chunks(chunks) == ref and len(ref) > 0
        flat = [_flatten_chunks([c]) for c in chunks]
        assert [(c.first_t, c.last_t) for c in chunks] == [(f[0][1], f[-1][1]) for f in flat]


def test_batch_path_with_the_cantools_frame_decode():
    cfg, d = _dataset("faults_20s")
    can, tcm = CanDecoder(cfg, frame_decoder="cantools"), Tcm2Parser(cfg)
    out = []
    for chunk in captures.read_capture(d / "can.log", d / "tcm2.log"):
        out += decode_capture(can, tcm, chunk)
    out += can.flush()
    assert _digest(out, can, tcm) == GOLDEN["faults_20s"]
