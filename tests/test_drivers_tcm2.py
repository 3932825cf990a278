"""Tcm2Parser (pure): checksum, fields left out, E flags, NMEA, {B} rotation and iron, time."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gateway.contract import icd
from drivers.tcm2 import Tcm2Parser
from tools.emulators.frames import Tcm2Reading, tcm2_line

ICD_EXAMPLE = "$C328.3P28.4R-12.4X55.11Y12.33Z-18.43T22.3E001*29"


def test_icd_example_word(cfg):
    p = Tcm2Parser(cfg)
    s = p.feed(100.0, ICD_EXAMPLE)
    assert s is not None
    # E001: magnetic distortion alarm -> heading not valid; tilt and field stand.
    assert s.flags == ["magnetic_distortion"] and s.error_code == 1
    assert s.heading_mag_rad is None and not s.heading_valid
    # the word's degrees on the bus in radians: 28.4 deg, -12.4 deg
    assert (s.pitch_rad, s.roll_rad) == pytest.approx((0.495673508, -0.216420827), abs=1e-9) and s.tilt_valid
    assert s.field_body_ut == pytest.approx([55.11, 12.33, -18.43]) and s.field_valid
    assert s.temperature_c == 22.3
    # Stamped at end of line - its own wire time at 9600 baud ((len + 2) * 10 / 9600 s).
    assert s.t_s == pytest.approx(100.0 - (len(ICD_EXAMPLE) + 2) * 10 / 9600, abs=1e-12)


def test_checksum_must_match(cfg):
    p = Tcm2Parser(cfg)
    body = ICD_EXAMPLE[1:ICD_EXAMPLE.index("*")]
    assert p.feed(0.0, f"${body}*28") is None
    word = "$C90.1P0.6R0.0X-0.45Y-14.60Z41.16T22.0*5E"
    assert p.feed(0.0, word) is not None
    assert p.feed(0.0, word.replace("*5E", "*5e")) is None  # lower-case hex is not the ICD's
    assert p.feed(0.0, f"${body}") is None
    assert p.counters.rejects["checksum"] == 1 and p.counters.rejects["framing"] == 2


@pytest.mark.parametrize("fields", ["CPRXYZT", "C", "PR", "XYZ", "CPRT", "CXY", "T"])
def test_fields_left_out(cfg, fields):
    r = Tcm2Reading(0.0, 123.4, -5.6, 7.8, np.array([10.0, -20.0, 30.0]), 21.5, 0)
    line = tcm2_line(r, fields=fields)
    s = Tcm2Parser(cfg).feed(1.0, line)
    assert s is not None
    assert s.heading_mag_rad == (math.radians(123.4) if "C" in fields else None)
    assert s.pitch_rad == (math.radians(-5.6) if "P" in fields else None)
    assert s.roll_rad == (math.radians(7.8) if "R" in fields else None)
    assert s.tilt_valid == ("P" in fields and "R" in fields)
    assert s.field_valid == all(k in fields for k in "XYZ")
    assert (s.field_body_ut is not None) == s.field_valid
    assert s.temperature_c == (21.5 if "T" in fields else None)


def test_fields_out_of_order_or_twice_rejected(cfg):
    p = Tcm2Parser(cfg)
    for body in ("P1.0C2.0", "C1.0C2.0", "C1.0Q2.0", "C1.0P", "C1.0E01", "C1.0E0012"):
        assert p.feed(0.0, f"${body}*{icd.tcm2_checksum(body)}") is None
    assert p.counters.rejects["syntax"] == 6


@pytest.mark.parametrize("code,heading,tilt,field", [
    (0x000, True, True, True),
    (0x001, False, True, True),       # magnetic distortion
    (0x002, False, False, True),      # inclinometer out of range: heading and tilt invalid (ICD)
    (0x004, False, True, False),      # magnetometer out of range
    (0x010, True, True, True),        # invalid command: not about the measurement
    (0x040, True, True, True),
    (0x400, False, False, False),     # EEPROM
    (0x800, False, False, False),
    (0x003, False, False, True),
])
def test_error_flags(cfg, code, heading, tilt, field):
    r = Tcm2Reading(0.0, 10.0, 1.0, 2.0, np.array([1.0, 2.0, 3.0]), 20.0, code)
    s = Tcm2Parser(cfg).feed(1.0, tcm2_line(r))
    assert s.error_code == code and s.flags == icd.tcm2_error_flags(code)
    assert (s.heading_valid, s.tilt_valid, s.field_valid) == (heading, tilt, field)
    assert (s.heading_mag_rad is not None, s.pitch_rad is not None, s.field_body_ut is not None) == (heading, tilt, field)


def test_tilt_beyond_range_without_e_bit(cfg):
    r = Tcm2Reading(0.0, 10.0, 55.0, 2.0, np.array([1.0, 2.0, 3.0]), 20.0, 0)
    p = Tcm2Parser(cfg)
    s = p.feed(1.0, tcm2_line(r))
    assert not s.tilt_valid and not s.heading_valid and s.field_valid
    assert p.counters.counts["tcm2_tilt_beyond_range"] == 1
    assert p.feed(1.0, tcm2_line(Tcm2Reading(0.0, 10.0, 95.0, 2.0))) is None  # not an angle a tilt can be


def test_nmea_word(cfg):
    line = icd.tcm2_format_nmea(271.25)
    s = Tcm2Parser(cfg).feed(5.0, line)
    assert math.degrees(s.heading_mag_rad) == pytest.approx(271.2, abs=0.051) and s.heading_valid
    assert s.pitch_rad is None and not s.tilt_valid and not s.field_valid


def test_replies_are_not_words(cfg):
    p = Tcm2Parser(cfg)
    assert p.feed(0.0, ":") is None and p.feed(0.0, ":E010") is None and p.feed(0.0, ":lc=H9V9M0.8") is None
    assert p.counters.counts["replies"] == 3 and not p.counters.rejects and p.last_reply == ":lc=H9V9M0.8"


def test_field_to_body_with_rotation_and_iron(cfg):
    # Module mounted yawed 90 deg: v_B = R_BC v_C; iron B_m = soft B + hard in {B}.
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    soft = np.array([[1.05, 0.02, 0.0], [0.02, 0.97, 0.01], [0.0, 0.01, 1.0]])
    hard = np.array([3.0, -2.0, 1.5])
    ccfg = cfg.replace(sensors=dataclasses.replace(cfg.sensors, tcm2=dataclasses.replace(
        cfg.sensors.tcm2, rotation_body_from_module=R)),
        calibration=dataclasses.replace(cfg.calibration, mag_soft_iron=soft, mag_hard_iron_ut=hard))
    b_true = np.array([20.0, 5.0, -52.0])
    b_module = R.T @ (soft @ b_true + hard)
    r = Tcm2Reading(0.0, 10.0, 1.0, 2.0, b_module, 20.0, 0)
    s = Tcm2Parser(ccfg).feed(1.0, tcm2_line(r))
    assert np.array(s.field_body_ut) == pytest.approx(b_true, abs=0.02)  # 0.01 uT resolution


def test_bad_lines_counted_by_reason(cfg):
    p = Tcm2Parser(cfg)
    for text in ("", "garbage", "$C1.0*", "\x00\xff$C1.0*00", "C1.0*31", "$C400.0*" + icd.tcm2_checksum("C400.0")):
        assert p.feed(0.0, text) is None
    assert dict(p.counters.rejects) == {"empty": 1, "framing": 3, "non_ascii": 1, "out_of_range": 1}


def test_overlong_line_is_one_reject(cfg):
    """A line that lost its LF is cut at _MAX_LINE and counted once; its rest up to the next LF
    is not parsed as another (framing) reject, and the next word comes through."""
    from drivers.base import Counters
    from drivers.runner import _MAX_LINE, _LineReader

    class _Port:
        def __init__(self, chunks):
            self.chunks = list(chunks)

        @property
        def in_waiting(self):
            return len(self.chunks[0]) if self.chunks else 0

        def read(self, n):
            return self.chunks.pop(0) if self.chunks else b""

    word = icd.tcm2_format_word({"C": 12.3, "P": 1.0, "R": -2.0})
    c = Counters("tcm2-test")
    r = _LineReader(_Port([b"$" + b"1" * (_MAX_LINE + 10), b"111*00\r\n" + word.encode() + b"\r\n"]), c)
    r.fresh = False
    lines = [text for _t, text in r.poll() + r.poll()]
    assert lines == [word]
    assert dict(c.rejects) == {"overlong_line": 1}


def test_line_reader_sleeps_through_a_word_and_stamps_its_lf(cfg):
    """Over a pty, a byte at a time at 9600 baud: the reader reads a few times a word, not at
    every byte, and still stamps each LF within a couple of milliseconds of its writing; a word
    much shorter than the ones before it is counted as a late stamp."""
    import os
    import pty
    import threading
    import time

    import serial

    from drivers.base import Counters
    from drivers.runner import _LineReader
    byte_s = 10.0 / 9600
    words = [icd.tcm2_format_word({"C": 100.0 + k, "P": 1.5, "R": -2.5, "X": 20.25, "Y": -3.5, "Z": 40.75})
             for k in range(12)] + ["$C1.0*00"]
    master, slave = pty.openpty()
    ser = serial.Serial(os.ttyname(slave), 9600, timeout=0.1)
    written = []

    def write():
        t = time.time() + 0.05
        for w in words:
            for b in (w + "\r\n").encode():
                t += byte_s
                time.sleep(max(0.0, t - time.time()))
                os.write(master, bytes([b]))
            written.append(time.time())
            t += 0.05
    c = Counters("tcm2-test")
    r = _LineReader(ser, c, byte_s=byte_s)
    r.fresh = False
    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    got, deadline = [], time.time() + 5.0
    while len(got) < len(words) and time.time() < deadline:
        got += r.poll()
    writer.join()
    ser.close()
    os.close(master)
    os.close(slave)
    assert [text for _t, text in got] == words
    lag_ms = 1e3 * (np.array([t for t, _ in got[:-1]]) - np.array(written[:-1]))
    assert np.median(lag_ms) < 2.0 and lag_ms.min() > -0.5, lag_ms
    assert r.reads < len(words) * len(words[0]) / 3, r.reads   # a read a byte: more than len(words[0])
    # the short word; a writer thread that falls behind on a loaded machine and catches up
    # sends a word faster than the baud rate, which can cost another
    assert 1 <= c.counts["late_stamps"] <= 3


def test_emulator_distortion_alarm_off_clears_only_e001(cfg):
    """ed=d: the module leaves the distortion bit out of E; other error bits stay."""
    from tools.emulators.tcm2_device import Tcm2Device
    dev = Tcm2Device(cfg, streaming=False)
    try:
        dev._command("ed=d")
        r = Tcm2Reading(0.0, 10.0, 1.0, 2.0, np.array([20.0, 0.0, 40.0]), 20.0, error_code=0x005)
        word = dev._word(r, None)
        assert word == tcm2_line(dataclasses.replace(r, error_code=0x004))
        assert dev._word(dataclasses.replace(r, error_code=0x001), None) == tcm2_line(
            dataclasses.replace(r, error_code=0))
        assert r.error_code == 0x005   # the reading itself is not changed
    finally:
        dev.stop()
