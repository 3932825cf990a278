"""The capture reader (tools/captures.py on drivers/capture_kernel.py): candump ``-l`` text to
frame arrays, exactly as ``float(text)`` and the ICD's line form say (ICD section 4), the odd
lines left to the regex reader (and a bad one named), and the receive-time merge with the
serial capture."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivers import can_kernel as ck
from drivers import capture_kernel as kk
from tools import captures
from tools.replay import merged_records

REPO = Path(__file__).resolve().parents[1]


def _parse(lines: list[str]):
    """parse_candump on the lines: (n, t, id, dlc, data, slow) per line."""
    buf = np.frombuffer(("\n".join(lines) + "\n").encode("latin-1"), dtype=np.uint8)
    n = len(lines)
    FT, FID, FDLC = np.zeros(n), np.zeros(n, np.int64), np.zeros(n, np.int64)
    DATA = np.full((n, 8), 0xEE, np.uint8)
    SLOW, LS, LE = (np.zeros(n, np.int64) for _ in range(3))
    assert kk.parse_candump(buf, kk.POW10, FT, FID, FDLC, DATA, SLOW, LS, LE) == n
    return [(float(FT[i]), int(FID[i]), int(FDLC[i]), bytes(DATA[i, :FDLC[i]]), int(SLOW[i])) if not SLOW[i]
            else (None, None, None, None, 1) for i in range(n)], LS, LE


def test_candump_lines_parse_to_the_icd_fields():
    lines = ["(1700000000.123456) can0 181#2EFB0000FF7F1104",
             "(1700000000.000001) vcan12 481#0aFf7F8A",          # lower and upper case hex
             "(12) can0 701#05",                                 # no fraction
             "(0.5) can0 7FF#",                                  # no data
             "(170000.9999999) can0 210#0102030405060708\r",       # CR; seven decimals
             "(3.25) can0 181#0102 R",
             "(3.5) can0 181#0102 T",
             "(987654321.123456) a 000#AB",
             "(2.5) !can~0 181#00", "(2.75) can0 1aF#e0", "(3) can0 Fa9#",
             "(00000000000000001.5) can0 181#00",                 # 18 digits, the most it reads
             "(000000000000000002) can0 181#00"]                               # an interface name: '!' to '~'
    out, LS, LE = _parse(lines)
    assert out == [(1700000000.123456, 0x181, 8, bytes.fromhex("2EFB0000FF7F1104"), 0),
                   (1700000000.000001, 0x481, 4, bytes([0x0A, 0xFF, 0x7F, 0x8A]), 0),
                   (12.0, 0x701, 1, b"\x05", 0), (0.5, 0x7FF, 0, b"", 0),
                   (170000.9999999, 0x210, 8, bytes(range(1, 9)), 0),
                   (3.25, 0x181, 2, b"\x01\x02", 0), (3.5, 0x181, 2, b"\x01\x02", 0),
                   (987654321.123456, 0x000, 1, b"\xab", 0), (2.5, 0x181, 1, b"\x00", 0),
                   (2.75, 0x1AF, 1, b"\xe0", 0), (3.0, 0xFA9, 0, b"", 0),
                   (1.5, 0x181, 1, b"\x00", 0), (2.0, 0x181, 1, b"\x00", 0)]
    ends = np.cumsum([len(ln) + 1 for ln in lines])
    assert LS.tolist() == [0] + ends[:-1].tolist() and LE.tolist() == (ends - 1).tolist()


@pytest.mark.parametrize("line", [
    "", " (1.0) can0 181#00", "(1.0)  can0 181#00", "(1.0) can0  181#00", "(1.0) can0 181 #00",
    "[1.0] can0 181#00", "(1.0 can0 181#00", "(.5) can0 181#00", "(1.) can0 181#00", "(1.0)can0 181#00",
    "(1.0) can0 18#00", "(1.0) can0 1811#00", "(1.0) can0 18G#00", "(1.0) can0 181#0", "(1.0) can0 181#0G",
    "(1.0) can0 181#000102030405060708", "(1.0) can0 181#00 X", "(1.0) can0 181#00 RR", "(1.0) can0 181",
    "(1.0) can0 12345678#00", "(1234567890123456789) can0 181#00", "(9007199254740.993) can0 181#00",
    "(1.0) can0 181#00\rx", "(1.0) c\x01n 181#00", "(1.0) c\x7fn 181#00", "(1.0)  181#00", "(1:5) can0 181#00", "(1.5:) can0 181#00",
    "(1.0) can0 181#0:", "(1.0) ", "(1.0)"])
def test_lines_not_in_the_common_form_go_to_the_regex_reader(line):
    (rec,), _, _ = _parse([line])
    assert rec[4] == 1


def test_a_last_line_without_its_end_is_read_to_its_end_only():
    for last, slow in (("(1.0) can0 181#0", 1), ("(1.0) can0 181#", 0), ("(1.0) can0 181#00", 0),
                       ("(1.0) can0", 1), ("(123", 1), ("(1.25", 1)):
        buf = np.frombuffer(("(0.5) can0 181#01\n" + last).encode(), dtype=np.uint8)
        FT, FID, FDLC = np.zeros(2), np.zeros(2, np.int64), np.zeros(2, np.int64)
        DATA = np.zeros((2, 8), np.uint8)
        SLOW, LS, LE = (np.zeros(2, np.int64) for _ in range(3))
        assert kk.parse_candump(buf, kk.POW10, FT, FID, FDLC, DATA, SLOW, LS, LE) == 2
        assert SLOW.tolist() == [0, slow] and LE[1] == len(buf)


def test_timestamps_are_pythons_float_of_the_text():
    rng = np.random.default_rng(8)
    texts = [f"{rng.integers(0, 2 * 10 ** 9)}.{rng.integers(0, 10 ** 6):06d}" for _ in range(300)]
    texts += ["0.0", "9007199254740.991", "1.000000000000001", "123456789012345.6", "0.1", "0.3"]
    out, _, _ = _parse([f"({x}) can0 181#00" for x in texts])
    assert [r[0] for r in out] == [float(x) for x in texts]


def test_merge_positions_puts_a_line_after_the_frames_received_before_or_with_it():
    can_t = np.array([1.0, 2.0, 2.0, 3.0, 5.0])
    tcm_t = np.array([0.5, 2.0, 2.5, 2.5, 4.0, 6.0, 7.0])
    pos = np.full(len(tcm_t), -1, np.int64)
    # line j before the first frame received after it (a tie: the frame first)
    assert kk.merge_positions(can_t, tcm_t, 0, pos) == 5
    assert pos[:5].tolist() == [0, 3, 3, 3, 4]
    pos[:] = -1
    assert kk.merge_positions(can_t, tcm_t, 2, pos) == 5 and pos[:3].tolist() == [3, 3, 4]
    assert kk.merge_positions(can_t[:0], tcm_t, 0, pos) == 0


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
            kind = ck.KIND_DATA if math.isfinite(t) else ck.KIND_BAD_TS
            out.append((repr(t), fid, kind, len(data), data))
        else:
            kind = (ck.KIND_BAD_TS if not math.isfinite(t) else ck.KIND_ERROR if msg.is_error_frame
                    else ck.KIND_EXTENDED)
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


