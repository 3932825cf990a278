"""The emulators' encoders against the ICD, byte for byte."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from gateway.contract import icd
from tools.emulators import frames
from tools.emulators.frames import AdcConversion, Tcm2Reading


def rest_counts(cfg) -> np.ndarray:
    """Level, at rest, nominal unit: Z reads -1 g; temperature 20 C; vref 2.5 V; depth at surface."""
    c = np.zeros(10, dtype=np.int64)
    c[5] = int(icd.accel_m_s2_to_counts(-icd.G, cfg.icd))
    c[6] = icd.temperature_c_to_counts(20.0, cfg.icd)
    c[7] = int(icd.volts_to_counts(2.5, cfg.icd))
    c[8] = int(icd.volts_to_counts(icd.depth_pressure_volts(0.0, 2.5, cfg.icd), cfg.icd))
    c[9] = int(icd.volts_to_counts(2.5, cfg.icd))
    return c


def test_rest_level_accel_z_is_minus_8192(cfg):
    c = rest_counts(cfg)
    assert c[5] == -8192  # -1 g * 1.25 V/g = -1.25 V = -8192 counts
    msgs = frames.encode_conversion(AdcConversion(10.0, 7, c), latency_s=0.0008)
    assert [m.arbitration_id for m in msgs] == [icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX]
    gyro, accel, aux = (bytes(m.data) for m in msgs)
    assert accel == struct.pack("<hhhBB", 0, 0, -8192, 7, 0)
    assert gyro == struct.pack("<hhhBB", 0, 0, 0, 7, 0)
    assert aux == struct.pack("<hhhBB", c[6], 16384, 0, 7, 0)
    assert c[6] == int(round((0.5 + 0.2) * 32768 / 5))  # 0.7 V at 20 C
    assert all(m.dlc == 8 and not m.is_extended_id for m in msgs)


def test_receive_times_latency_and_spacing(cfg):
    msgs = frames.encode_conversion(AdcConversion(10.0, 0, rest_counts(cfg)), latency_s=0.0008, spacing_s=0.00025)
    assert np.allclose([m.timestamp for m in msgs], [10.0008, 10.00105, 10.0013, 10.00155])


def test_depth_only_on_seq_multiple_of_5(cfg):
    c = rest_counts(cfg)
    with_depth = [s for s in range(256) if icd.DEPTH in
                  [m.arbitration_id for m in frames.encode_conversion(AdcConversion(0.0, s, c), 0.0)]]
    assert with_depth == list(range(0, 256, 5)) and 255 in with_depth and 0 in with_depth
    (d,) = [m for m in frames.encode_conversion(AdcConversion(0.0, 255, c), 0.0) if m.arbitration_id == icd.DEPTH]
    assert bytes(d.data) == struct.pack("<hhhBB", c[8], c[9], 0, 255, 0)
    assert c[8] == 3277  # 0.5 V at zero gauge pressure on a nominal 5 V excitation


def test_status_bits(cfg):
    c = rest_counts(cfg)
    c[2] = 32767        # gyro z at full scale -> bit0 on MP_GYRO only
    c[8] = -32768       # depth pressure at full scale -> bit0 on DEPTH only
    msgs = {m.arbitration_id: bytes(m.data)[7] for m in
            frames.encode_conversion(AdcConversion(0.0, 5, c, first=True, ref_fault=True), 0.0)}
    assert msgs[icd.MP_GYRO] == 0b111 and msgs[icd.DEPTH] == 0b111
    assert msgs[icd.MP_ACCEL] == 0b110 and msgs[icd.MP_AUX] == 0b110
    c[2] = -32767  # -32767 is full scale too
    g = frames.encode_conversion(AdcConversion(0.0, 1, c), 0.0)[0]
    assert bytes(g.data)[7] == icd.STATUS_CLIPPED
    c[2] = 32766
    g = frames.encode_conversion(AdcConversion(0.0, 1, c), 0.0)[0]
    assert bytes(g.data)[7] == 0


def test_seq_range(cfg):
    with pytest.raises(ValueError):
        AdcConversion(0.0, 256, rest_counts(cfg))
    m = frames.encode_conversion(AdcConversion(0.0, 255, rest_counts(cfg)), 0.0)[0]
    assert bytes(m.data)[6] == 255


def test_thrust_cmd_bytes():
    m = frames.encode_thrust(1.0, 300, [10, -20, 100, -100, 0.4], enabled=True, estop=False)
    assert m.arbitration_id == icd.THRUST_CMD and m.timestamp == 1.0
    assert bytes(m.data) == struct.pack("<bbbbbBBB", 10, -20, 100, -100, 0, 0, 300 % 256, 0x01)
    m = frames.encode_thrust(1.0, 1, [0] * 5, enabled=False, estop=True)
    assert bytes(m.data)[7] == 0x02
    with pytest.raises(ValueError):
        frames.encode_thrust(1.0, 1, [101, 0, 0, 0, 0])
    m = frames.encode_thrust(1.0, 1, [120, 0, 0, 0, -128], allow_invalid=True)
    assert struct.unpack("<b", bytes(m.data)[:1])[0] == 120


def test_heartbeat():
    m = frames.encode_heartbeat(2.0, icd.NMT_BOOT_UP)
    assert m.arbitration_id == 0x701 and m.dlc == 1 and bytes(m.data) == b"\x00"
    assert bytes(frames.encode_heartbeat(3.0).data) == b"\x05"


def test_ids_match_dbc():
    db = icd.database()
    assert {m.name: m.frame_id for m in db.messages} == {
        "MP_GYRO": 0x181, "MP_ACCEL": 0x281, "MP_AUX": 0x381, "DEPTH": 0x481,
        "THRUST_CMD": 0x210, "ADC1_HEARTBEAT": 0x701}


def test_tcm2_icd_example_word_and_checksum():
    r = Tcm2Reading(0.0, 328.3, 28.4, -12.4, np.array([55.11, 12.33, -18.43]), 22.3, 0x001)
    line = frames.tcm2_line(r)
    assert line == "$C328.3P28.4R-12.4X55.11Y12.33Z-18.43T22.3E001*29"
    x = 0
    for b in line[1:line.index("*")].encode():
        x ^= b
    assert line.endswith(f"*{x:02X}")
    # (49 + 2) bytes at 9600 baud 8N1
    assert frames.tcm2_end_of_line_s(r, line) == pytest.approx(51 * 10 / 9600)


def test_tcm2_field_enables_and_nmea():
    r = Tcm2Reading(0.0, 359.97, -0.04, 3.25, np.array([1.0, -2.0, 3.004]), 20.0, 0)
    assert frames.tcm2_line(r, fields="CPR").startswith("$C0.0P0.0R3.2*")  # 359.97 wraps; no -0.0
    w = frames.tcm2_line(r, fields="XYZT")
    assert w.startswith("$X1.00Y-2.00Z3.00T20.0*") and "C" not in w and "E" not in w
    n = frames.tcm2_line(Tcm2Reading(0.0, 12.34, 0, 0), sdo="n")
    body = "HCHDM,12.3,M"
    assert n == f"${body}*{icd.tcm2_checksum(body)}"
    with pytest.raises(ValueError):
        frames.tcm2_line(r, sdo="x")
