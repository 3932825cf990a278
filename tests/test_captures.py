"""ICD section 4 capture formats: candump -l, serial \\xHH capture, truth CSV."""
from __future__ import annotations

import can
import numpy as np
import pytest

from tools import captures
from tools.captures import CaptureError

ICD_LINE = "(1700000000.123456) can0 181#2EFB0000FF7F1104"


def test_icd_example_line_reads(tmp_path):
    p = tmp_path / "can.log"
    p.write_text(ICD_LINE + "\n")
    (m,) = list(captures.read_can_log(p))
    assert m.arbitration_id == 0x181 and not m.is_extended_id
    assert bytes(m.data) == bytes.fromhex("2EFB0000FF7F1104")
    assert m.timestamp == pytest.approx(1700000000.123456, abs=1e-7)
    # and python-can's own reader agrees with the file we write
    out = tmp_path / "out.log"
    captures.write_can_log(out, [m])
    assert out.read_text() == ICD_LINE + "\n"
    (m2,) = list(can.LogReader(str(out)))
    assert bytes(m2.data) == bytes(m.data) and m2.timestamp == m.timestamp


def test_can_round_trip_many(tmp_path):
    rng = np.random.default_rng(1)
    msgs = [can.Message(timestamp=1700000000 + i * 0.0025, arbitration_id=int(rng.integers(0, 0x800)),
                        is_extended_id=False, data=bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8)))
            for i in range(200)]
    p = tmp_path / "can.log"
    assert captures.write_can_log(p, msgs) == 200
    back = list(captures.read_can_log(p))
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(m.arbitration_id, bytes(m.data)) for m in msgs]
    assert np.allclose([m.timestamp for m in back], [m.timestamp for m in msgs], atol=1e-6, rtol=0)


@pytest.mark.parametrize("bad", [
    "garbage",
    "(1700000000.1) can0 181#2EFB0",            # odd number of hex digits (python-can pads silently)
    "(1700000000.1) can0 181#00112233445566778899",  # more than 8 bytes
    "(abc) can0 181#00",
    "(1700000000.1) can0 18G#00",
    "1700000000.1 can0 181#00",
])
def test_bad_can_line_names_file_and_line(tmp_path, bad):
    p = tmp_path / "bad.log"
    p.write_text(ICD_LINE + "\n\n" + bad + "\n" + ICD_LINE + "\n")
    it = captures.read_can_log(p)
    assert next(it).arbitration_id == 0x181
    with pytest.raises(CaptureError) as e:
        list(it)
    assert e.value.line_no == 3 and str(p) in str(e.value) and ":3:" in str(e.value)


def test_serial_round_trip_exact(tmp_path):
    lines = [(1700000000.05, "$C328.3P28.4R-12.4X55.11Y12.33Z-18.43T22.3E001*29"),
             (1700000000.15, "$C3\x00\xff\x07 \t*ZZ"),
             (1700000000.25, r"back\slash \x41 literal"),
             (1700000000.35, ":"), (1700000000.45, "  leading and trailing  ")]
    p = tmp_path / "tcm2.log"
    captures.write_serial_log(p, lines)
    text = p.read_text()
    assert "\\x00\\xFF\\x07 \\x09" in text and "\\x5C" in text
    assert all(0x20 <= ord(c) <= 0x7E or c == "\n" for c in text)
    back = list(captures.read_serial_log(p))
    assert [t for _, t in back] == [t for _, t in lines]
    assert np.allclose([t for t, _ in back], [t for t, _ in lines], atol=1e-6, rtol=0)
    # bytes are accepted too (one character per byte)
    captures.write_serial_log(p, [(1.0, b"\x80$C1.0*00")])
    assert list(captures.read_serial_log(p)) == [(1.0, "\x80$C1.0*00")]


@pytest.mark.parametrize("bad", ["no timestamp", "(12x) text", "(1.0)text", "(1.0) bad \\escape"])
def test_bad_serial_line(tmp_path, bad):
    p = tmp_path / "tcm2.log"
    p.write_text("(1.0) ok\n" + bad + "\n")
    with pytest.raises(CaptureError) as e:
        list(captures.read_serial_log(p))
    assert e.value.line_no == 2 and f"{p}:2" in str(e.value)


def test_truth_round_trip(tmp_path):
    p = tmp_path / "truth.csv"
    rows = [[1700000000.0 + i * 0.01, 1.0, -2.0, 5.0, 1.0, 0.0, 0.0, 0.0, 0.3, 0.0, 0.01, 0.0, 0.001, -0.002]
            for i in range(10)]
    captures.write_truth(p, rows)
    assert p.read_text().splitlines()[0] == "t,x,y,z,qw,qx,qy,qz,u,v,w,p,q,r"
    tr = captures.read_truth(p)
    assert set(tr) == set(captures.TRUTH_COLUMNS) and len(tr["t"]) == 10
    assert np.allclose(captures.truth_array(tr), rows, atol=1e-6)
    p.write_text("t,x\n1,2\n")
    with pytest.raises(CaptureError):
        captures.read_truth(p)
