"""The replay's fast paths give what the reference paths give (bench/bench_replay.py times them):

- the DBC layout as a struct format (drivers.can_decoder.struct_layout) decodes random
  frames to cantools' raw values, for every frame of the DBC;
- tools.captures.read_can_log makes python-can's CanutilsLogReader messages (odd lines too),
  read_can_records the same fields without can.Message;
- CanDecoder with the struct decode equals CanDecoder(frame_decoder="cantools"), samples and
  counters, fed python-can messages, and gives the golden records (tests/decode_golden.py;
  a difference is reported by its first sample and its fields);
- ``replay_files`` (records, feed_frame, hand merge) writes the CSV and summary the
  can.Message / heapq.merge / cantools path gives through the same estimator.
"""
from __future__ import annotations

import heapq
import logging
from pathlib import Path

import numpy as np
import pytest
from can.io.canutils import CanutilsLogReader

import decode_golden
from gateway.contract import icd
from drivers.can_decoder import CanDecoder, struct_layout
from drivers.tcm2 import Tcm2Parser
from gateway.contract.config import load_config
from ekf.kernels.layout import row_in_degrees
from tools import captures, replay

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def test_struct_layout_matches_cantools_on_random_frames():
    rng = np.random.default_rng(4)
    db = icd.database()
    for m in db.messages:
        layout = struct_layout(m)
        assert layout is not None, f"{m.name}: the ICD's frames are byte-aligned little-endian integers"
        st, names = layout
        assert st.size == m.length and sorted(names) == sorted(s.name for s in m.signals)
        for _ in range(300):
            data = bytes(rng.integers(0, 256, m.length, dtype=np.uint8))
            ref = m.decode(data, decode_choices=False, scaling=False)
            assert dict(zip(names, st.unpack(data))) == {k: int(v) for k, v in ref.items()}


def test_struct_layout_refuses_what_it_cannot_express():
    import cantools
    dbc = ('VERSION ""\nBU_: A\nBO_ 100 ODD: 8 A\n SG_ a : 4|12@1+ (1,0) [0|4095] "" A\n'
           'BO_ 101 BIG: 8 A\n SG_ b : 7|16@0+ (1,0) [0|65535] "" A\n')
    db = cantools.database.load_string(dbc, "dbc")
    assert struct_layout(db.get_message_by_name("ODD")) is None
    assert struct_layout(db.get_message_by_name("BIG")) is None


def test_read_can_log_equals_python_can(tmp_path):
    lines = ["(1700000000.000100) can0 181#2EFB0000FF7F1104",
             "",
             "  (1700000000.000200) vcan1 281#0011  ",
             "(1700000000.000300) 0 381# R",
             "(1700000000.000400) can0 12345678#DEADBEEF T",
             "(1700000000.000500) can0 200000FF#0000000000000000",   # error frame (CAN_ERR_FLAG)
             "(1700000000.000600) can0 7FF#0102030405060708\r",
             "(1700000000) can0 000#"]
    p = tmp_path / "odd.log"
    p.write_text("\n".join(lines) + "\n", newline="")
    ours = list(captures.read_can_log(p))
    with open(p) as f:
        ref = list(CanutilsLogReader(f))
    assert len(ours) == len(ref) == 7
    for a, b in zip(ours, ref):
        assert a.equals(b, timestamp_delta=0) and a.channel == b.channel and a.is_rx == b.is_rx
    recs = list(captures.read_can_records(p))
    assert [(r[0], r[1], r[2]) for r in recs if r[3] is None] == \
        [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in ours if not m.is_extended_id and not m.is_error_frame]
    assert [r[3].is_error_frame or r[3].is_extended_id for r in recs if r[3] is not None] == [True, True]


def test_read_can_log_fixture_equals_python_can_and_bad_line_in_a_big_chunk(tmp_path):
    src = FIXTURES / "faults_20s" / "can.log"
    ours = list(captures.read_can_log(src))
    with open(src) as f:
        ref = list(CanutilsLogReader(f))
    assert len(ours) == len(ref) > 1000
    assert all(a.equals(b, timestamp_delta=0) for a, b in zip(ours, ref))
    text = src.read_text().splitlines()
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(text[:5000] + ["(1700000000.1) can0 181#2EFB0"] + text[5000:6000]) + "\n")
    it = captures.read_can_log(bad)
    got = []
    with pytest.raises(captures.CaptureError) as e:
        for m in it:
            got.append(m)
    assert e.value.line_no == 5001 and len(got) == 5000
    bad.write_bytes(b"\n".join(t.encode() for t in text[:10]) + b"\n(1.0) can0 181#\xff\n")
    with pytest.raises(captures.CaptureError) as e:
        list(captures.read_can_log(bad))
    assert e.value.line_no == 11 and "ASCII" in str(e.value)


def _decode(cfg, d: Path, **kw):
    logging.getLogger("drivers").setLevel(logging.ERROR)
    can, tcm = CanDecoder(cfg, **kw), Tcm2Parser(cfg)
    samples = []
    for ev in replay.merged_captures(d / "can.log", d / "tcm2.log"):
        if ev[0] == "can":
            samples += can.feed(ev[2])
        else:
            s = tcm.feed(ev[1], ev[3])
            if s is not None:
                samples.append(s)
    samples += can.flush()
    return samples, can, tcm


@pytest.mark.parametrize("name", ["survey_15s", "faults_20s", "manoeuvre_20s"])
def test_decoders_equal_cantools_and_the_golden(name):
    cfg = load_config()
    d = FIXTURES / name
    fast, can, tcm = _decode(cfg, d)
    ref, can_ref, _ = _decode(cfg, d, frame_decoder="cantools")
    assert fast == ref and can.counters.counts == can_ref.counters.counts
    assert can.counters.rejects == can_ref.counters.rejects
    decode_golden.check(name, fast, can, tcm)


def test_replay_files_equals_the_reference_path(tmp_path):
    cfg = load_config()
    d = FIXTURES / "faults_20s"
    out = tmp_path / "state.csv"
    s = replay.replay_files(cfg, d / "can.log", d / "tcm2.log", out, progress=False)
    rows = []
    ref = replay.Replay(cfg, on_row=rows.append)
    ref.can = CanDecoder(cfg, frame_decoder="cantools")
    with open(d / "can.log") as f:
        ref.run_events(heapq.merge((("can", m.timestamp, m) for m in CanutilsLogReader(f)),
                                   (("tcm2", t, None, x) for t, x in captures.read_serial_log(d / "tcm2.log")),
                                   key=lambda e: e[1]))
    fmt = replay.ROW_FORMAT + "\n"   # the rows are SI, the CSV in degrees (row_in_degrees)
    assert out.read_text() == ",".join(replay.STATE_COLUMNS) + "\n" + "".join(
        fmt % tuple(row_in_degrees(r).tolist()) for r in rows)
    s_ref = ref.summary()
    assert {k: s[k] for k in s_ref} == s_ref and s["rows_written"] == len(rows) > 1000


@pytest.mark.parametrize("slice_rows", [7, 64, 100_000])
def test_a_chunk_pushed_in_slices_gives_the_same_csv(slice_rows, monkeypatch, tmp_path):
    """replay_files hands a chunk's rows over replay._PUSH_ROWS at a time, each TCM2 word with
    the slice of the CAN row it arrived before, the CSV written between: the same bytes as the
    whole chunk at once (slices of 7 rows put words on every boundary)."""
    fx = FIXTURES / "faults_20s"
    cfg = load_config()
    whole = tmp_path / "whole.csv"
    logging.disable(logging.WARNING)
    try:
        with monkeypatch.context() as m:
            m.setattr(replay, "_PUSH_ROWS", 10 ** 9)
            s_whole = replay.replay_files(cfg, fx / "can.log", fx / "tcm2.log", whole, progress=False)
        flushes = []
        sliced = tmp_path / "sliced.csv"
        monkeypatch.setattr(replay, "_PUSH_ROWS", slice_rows)
        orig = replay.StateCsv.flush
        monkeypatch.setattr(replay.StateCsv, "flush", lambda self: (flushes.append(len(self.sink)), orig(self)))
        s_sliced = replay.replay_files(cfg, fx / "can.log", fx / "tcm2.log", sliced, progress=False)
    finally:
        logging.disable(logging.NOTSET)
    assert sliced.read_bytes() == whole.read_bytes() and s_sliced["rows_written"] == s_whole["rows_written"] > 1000
    for k in ("estimator", "samples", "tcm2"):
        assert s_sliced[k] == s_whole[k]
    if slice_rows < 1000:   # the sink held a slice's rows and what the reorder window kept, no more
        assert max(flushes) <= slice_rows + 40 and len(flushes) >= s_whole["rows_written"] / slice_rows
