"""The CAN decoder against ICD section 1, bytes in, values out.

Every frame here is packed by hand from the ICD's table (little-endian int16 channels, seq in
byte 6, status or flags in byte 7) and every expected value is computed here from the ICD's
own numbers (5.0 V / 32768 a count, 25 mV per deg/s, 1.25 V per g, 0.5 V + 10 mV per deg C,
the ratiometric depth formula, the static thrust model), not from gateway.contract.icd. The counts are
asymmetric and of both signs, so a wrong scale, sign, byte order or offset fails; the
timings sit just either side of each limit (group timeout, heartbeat timeout, seq wraps).
"""
from __future__ import annotations

import dataclasses
import math
import struct

import can
import numpy as np
import pytest

from drivers.can_decoder import CanDecoder
from gateway.contract.schema import DepthSample, MotionPakSample, ThrustSample

V = 5.0 / 32768                                  # volts a count
RAD_S = V / 0.025 * math.pi / 180                # rad/s a count: 25 mV per deg/s
M_S2 = V / 1.25 * 9.80665                        # m/s^2 a count: 1.25 V per g
T0 = 1_700_000_000.0
VREF_OK = 16384                                  # 2.5 V


def temp_c(counts: int) -> float:
    return (counts * V - 0.5) / 0.010            # V = 0.5 V + 10 mV per deg C


def msg(t, fid, data: bytes) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=False)


def gyro(t, seq, x, y, z, status=0):
    return msg(t, 0x181, struct.pack("<hhhBB", x, y, z, seq, status))


def accel(t, seq, x, y, z, status=0):
    return msg(t, 0x281, struct.pack("<hhhBB", x, y, z, seq, status))


def aux(t, seq, temperature, vref=VREF_OK, status=0):
    return msg(t, 0x381, struct.pack("<hhhBB", temperature, vref, 0, seq, status))


def depth(t, seq, pressure, excitation, status=0):
    return msg(t, 0x481, struct.pack("<hhhBB", pressure, excitation, 0, seq, status))


def thrust(t, seq, demands, flags):
    return msg(t, 0x210, struct.pack("<5bxBB", *demands, seq, flags))


def heartbeat(t, state):
    return msg(t, 0x701, bytes([state]))


def conversion(t, seq, g=(100, -200, 300), a=(-50, 60, -8192), temperature=7209, vref=VREF_OK, status=0):
    """The three MotionPak frames of one conversion, back to back."""
    return [gyro(t, seq, *g, status=status), accel(t + 0.00025, seq, *a, status=status),
            aux(t + 0.0005, seq, temperature, vref, status=status)]


def feed(dec, msgs, flush=True):
    out = []
    for m in msgs:
        out += dec.feed(m)
    return out + (dec.flush() if flush else [])


def mp(out):
    return [s for s in out if isinstance(s, MotionPakSample)]


def depths(out):
    return [s for s in out if isinstance(s, DepthSample)]


def counts(dec):
    return dict(dec.counters.counts)


# ------------------------------------------------------------------ MotionPak values

def test_the_icd_example_frame_bytes(cfg):
    # 181#2EFB0000FF7F1104: gyro_x 0xFB2E = -1234, gyro_y 0, gyro_z 0x7FFF (full scale), seq 0x11,
    # status 0x04 (first conversion after the node started); alone, a partial conversion.
    (s,) = feed(CanDecoder(cfg), [msg(T0, 0x181, bytes.fromhex("2EFB0000FF7F1104"))])
    assert s.seq == 0x11 and s.partial and s.restart and s.valid
    assert s.rate_body_rad_s == pytest.approx([-1234 * RAD_S, 0.0, 32767 * RAD_S], rel=1e-12)
    assert s.gyro_clipped == [False, False, True] and s.accel_clipped == [False, False, False]
    assert s.specific_force_body_m_s2 is None and s.temperature_c is None and s.vref_v is None


def test_a_conversion_in_si_units(cfg):
    g, a = (4660, -12345, 321), (-2049, 7777, -8192)
    t = T0 + 0.5
    # Received out of order: AUX first but stamped later, GYRO last but stamped earliest.
    frames = [aux(t + 0.0007, 42, 7209, 16500), accel(t + 0.0003, 42, *a), gyro(t + 0.0001, 42, *g)]
    dec = CanDecoder(cfg)
    (s,) = feed(dec, frames, flush=False)      # complete: published without a flush
    assert s.seq == 42 and s.valid and not s.partial and not s.restart
    assert s.rate_body_rad_s == pytest.approx([x * RAD_S for x in g], rel=1e-12)
    assert s.specific_force_body_m_s2 == pytest.approx([x * M_S2 for x in a], rel=1e-12)
    assert s.specific_force_body_m_s2[2] == pytest.approx(-9.80665, rel=1e-12)   # -8192 counts: -1 g
    assert s.temperature_c == pytest.approx(temp_c(7209), rel=1e-12)              # 60.0 deg C
    assert s.vref_v == pytest.approx(16500 * V, rel=1e-12)
    # Sample time: the earliest receive time of the conversion's frames less the latency.
    assert s.t_s == pytest.approx(t + 0.0001 - cfg.sensors.motionpak.latency_s, abs=1e-9)
    assert s.gyro_clipped == [False] * 3 and s.accel_clipped == [False] * 3
    assert counts(dec) == {"frames": 3, "frames_0x381": 1, "frames_0x281": 1, "frames_0x181": 1,
                           "mp_conversions_started": 1, "mp_conversions": 1, "published": 1}


def _calibrated(cfg):
    S = np.array([[1.03, 0.02, -0.01], [-0.015, 0.97, 0.005], [0.01, -0.025, 1.02]])
    k = np.array([2e-4, -3e-4, 1e-4])
    b = np.array([0.011, -0.023, 0.007])
    cal = dataclasses.replace(cfg.calibration, gyro_sensitivity=S, gyro_temp_coeff_rad_s_per_c=k,
                              gyro_bias_rad_s=b, accel_sensitivity=S.T, accel_temp_coeff_m_s2_per_c=-10 * k,
                              accel_bias_m_s2=[0.2, -0.1, 0.05])
    return cfg.replace(calibration=cal), S, k, b


def test_calibration_is_inverted_with_the_conversions_temperature(cfg):
    # reading = S true + k T + b, so true = S^-1 (reading - k T - b), T of the same conversion.
    ccfg, S, k, b = _calibrated(cfg)
    g, a = np.array([4660, -12345, 321]), np.array([-2049, 7777, -8192])
    kf, bf = -10 * k, np.array([0.2, -0.1, 0.05])
    dec = CanDecoder(ccfg)
    s1, s2 = mp(feed(dec, conversion(T0, 1, g, a, temperature=7209)
                     + conversion(T0 + 0.01, 2, g, a, temperature=5900)))
    for s, tc in ((s1, temp_c(7209)), (s2, temp_c(5900))):
        assert s.valid
        assert s.rate_body_rad_s == pytest.approx(np.linalg.solve(S, g * RAD_S - k * tc - b), rel=1e-12, abs=1e-15)
        assert s.specific_force_body_m_s2 == pytest.approx(np.linalg.solve(S.T, a * M_S2 - kf * tc - bf), rel=1e-12)
    # Without the AUX frame the last temperature seen is used.
    (s3,) = mp(feed(dec, conversion(T0 + 0.02, 3, g, a)[:2]))
    assert s3.partial and s3.valid and s3.temperature_c is None
    assert s3.rate_body_rad_s == pytest.approx(np.linalg.solve(S, g * RAD_S - k * temp_c(5900) - b), rel=1e-12)
    # No temperature ever: the compensation cannot be made, the conversion is invalid.
    (s4,) = mp(feed(CanDecoder(ccfg), conversion(T0, 1, g, a)[:2]))
    assert not s4.valid
    # apply_calibration=False gives the nominal reading.
    (raw,) = mp(feed(CanDecoder(ccfg, apply_calibration=False), conversion(T0, 1, g, a)))
    assert raw.rate_body_rad_s == pytest.approx(g * RAD_S, rel=1e-12)


def test_clipping_per_axis_from_the_counts_and_the_status_bit(cfg):
    dec = CanDecoder(cfg)
    (s,) = mp(feed(dec, conversion(T0, 1, g=(32767, 32766, -32768), a=(-32767, -32766, 5))))
    assert s.gyro_clipped == [True, False, True] and s.accel_clipped == [True, False, False]
    assert s.valid and counts(dec)["mp_gyro_clipped_conversions"] == 1
    assert counts(dec)["mp_accel_clipped_conversions"] == 1
    # Status bit0 without a channel at full scale: the whole frame is taken as clipped, counted.
    frames = conversion(T0 + 0.01, 2)
    frames[1] = accel(T0 + 0.01025, 2, -50, 60, -8192, status=0x01)
    dec = CanDecoder(cfg)
    (s,) = mp(feed(dec, frames))
    assert s.gyro_clipped == [False] * 3 and s.accel_clipped == [True] * 3
    assert counts(dec)["mp_status_clip_inconsistent"] == 1 and "mp_gyro_clipped_conversions" not in counts(dec)
    # Through S^-1 an output axis is clipped when it depends on a clipped channel.
    S = np.eye(3)
    S[2, 0] = 0.05      # z reads some x: true z needs reading x
    ccfg = cfg.replace(calibration=dataclasses.replace(cfg.calibration, gyro_sensitivity=S))
    (s,) = mp(feed(CanDecoder(ccfg), conversion(T0, 1, g=(32767, 5, 5))))
    assert s.gyro_clipped == [True, False, True]


@pytest.mark.parametrize("vref, valid", [(16056, False), (16057, True), (16711, True), (16712, False)])
def test_reference_monitor_bounds(cfg, vref, valid):
    # 2.45-2.55 V: 16056 counts is 2.44995 V, 16057 2.45010 V, 16711 2.54990 V, 16712 2.55005 V.
    dec = CanDecoder(cfg)
    (s,) = mp(feed(dec, conversion(T0, 1, vref=vref)))
    assert s.valid is valid and s.vref_v == pytest.approx(vref * V, rel=1e-12)
    assert counts(dec).get("mp_vref_faults", 0) == (0 if valid else 1)
    assert counts(dec).get("mp_invalid_conversions", 0) == (0 if valid else 1)


@pytest.mark.parametrize("kind", [0, 1, 2])
def test_reference_fault_bit_in_any_frame(cfg, kind):
    frames = conversion(T0, 1)
    m = frames[kind]
    frames[kind] = msg(m.timestamp, m.arbitration_id, bytes(m.data[:7]) + bytes([0x02]))
    dec = CanDecoder(cfg)
    (s,) = mp(feed(dec, frames))
    assert not s.valid and counts(dec)["mp_ref_faults"] == 1 and counts(dec)["mp_invalid_conversions"] == 1


def test_temperature_channel_at_a_rail(cfg):
    dec = CanDecoder(cfg)
    good, railed = mp(feed(dec, conversion(T0, 1, temperature=7000) + conversion(T0 + 0.01, 2, temperature=-32768)))
    assert good.valid and not railed.valid and counts(dec)["mp_temperature_clipped"] == 1
    # Status bit0 on AUX with neither channel at a rail: the temperature is suspect too.
    frames = conversion(T0, 1)
    frames[2] = aux(T0 + 0.0005, 1, 7000, status=0x01)
    dec = CanDecoder(cfg)
    (s,) = mp(feed(dec, frames))
    assert not s.valid and counts(dec)["mp_status_clip_inconsistent"] == 1
    assert counts(dec)["mp_temperature_clipped"] == 1
    # bit0 with the reference monitor at a rail: explained (and a vref fault), not inconsistent.
    frames[2] = aux(T0 + 0.0005, 1, 7000, vref=32767, status=0x01)
    dec = CanDecoder(cfg)
    (s,) = mp(feed(dec, frames))
    assert not s.valid and "mp_status_clip_inconsistent" not in counts(dec)
    assert "mp_temperature_clipped" not in counts(dec) and counts(dec)["mp_vref_faults"] == 1


# ------------------------------------------------------------------ grouping and seq

def test_partial_conversion_released_after_the_group_timeout(cfg):
    timeout = cfg.sensors.motionpak.group_timeout_s
    dec = CanDecoder(cfg)
    g, a, x = conversion(0.0, 9)                          # at t = 0: t + timeout - t is the timeout exactly
    assert dec.feed(g) == [] and dec.feed(a) == []
    assert dec.tick(timeout - 1e-6) == []
    assert dec.tick(timeout) == []                        # not past the timeout yet
    (s,) = dec.tick(timeout + 1e-6)
    assert s.partial and s.seq == 9 and s.temperature_c is None and s.rate_body_rad_s is not None
    assert counts(dec)["mp_partial_conversions"] == 1 and counts(dec)["mp_frames_missing"] == 1
    assert dec.feed(x) == [] and dec.counters.rejects["late_frame"] == 1   # after its conversion: rejected
    dec.feed(g)
    assert dec.counters.rejects["duplicate_frame"] == 1                      # one it had: a duplicate


def test_samples_leave_in_conversion_order(cfg):
    dec = CanDecoder(cfg)
    c1, c2 = conversion(T0, 1), conversion(T0 + 0.01, 2)
    # Conversion 2 is complete first but waits for conversion 1.
    assert feed(dec, [c1[0]] + c2, flush=False) == []
    out = feed(dec, c1[1:], flush=False)
    assert [s.seq for s in out] == [1, 2] and not any(s.partial for s in out)
    # A frame of an open conversion coming twice is a duplicate, not merged.
    dec = CanDecoder(cfg)
    assert feed(dec, [c1[0], c1[0]], flush=False) == []
    assert dec.counters.rejects["duplicate_frame"] == 1


def test_partial_frames_missing_counted_per_frame(cfg):
    dec = CanDecoder(cfg)
    out = mp(feed(dec, conversion(T0, 1)[:1] + conversion(T0 + 0.01, 2)[1:2] + conversion(T0 + 0.02, 3)))
    assert [(s.seq, s.partial) for s in out] == [(1, True), (2, True), (3, False)]
    assert out[0].specific_force_body_m_s2 is None and out[0].rate_body_rad_s is not None
    assert out[1].rate_body_rad_s is None and out[1].specific_force_body_m_s2 is not None
    assert counts(dec)["mp_frames_missing"] == 4 and counts(dec)["mp_partial_conversions"] == 2
    assert counts(dec)["mp_conversions"] == 3


@pytest.mark.parametrize("seqs, gaps", [((253, 254, 255, 0, 1), 0), ((254, 1), 2), ((10, 11, 15), 3),
                                        ((250, 3, 4, 9), 8 + 4)])
def test_seq_gaps_across_the_wrap(cfg, seqs, gaps):
    dec = CanDecoder(cfg)
    t, msgs = T0, []
    for prev, s in zip((seqs[0],) + seqs, seqs):
        t += 0.01 * ((s - prev) % 256)          # one conversion every 10 ms, lost ones included
        msgs += conversion(t, s)
    out = mp(feed(dec, msgs))
    assert [s.seq for s in out] == list(seqs) and not any(s.partial for s in out)
    assert counts(dec).get("mp_gaps", 0) == gaps


@pytest.mark.parametrize("lost", [255, 256, 257, 300, 511, 512, 700])
def test_an_outage_longer_than_a_wrap_is_counted_from_the_time(cfg, lost):
    # Conversions every 10 ms; after seq 10, `lost` of them never come.
    dec = CanDecoder(cfg)
    s2 = (10 + lost + 1) % 256
    feed(dec, conversion(T0, 10) + conversion(T0 + 0.01 * (lost + 1), s2))
    assert counts(dec)["mp_gaps"] == lost


def test_reordered_conversion_within_the_timeout_is_not_a_gap(cfg):
    dec = CanDecoder(cfg)
    c = [conversion(T0 + 0.01 * k, k) for k in range(5)]
    # Conversion 2's frames arrive after conversion 3's (within the group timeout).
    order = c[0] + c[1] + c[3] + [msg(m.timestamp + 0.012, m.arbitration_id, bytes(m.data)) for m in c[2]] + c[4]
    out = mp(feed(dec, order))
    assert [s.seq for s in out] == [0, 1, 2, 3, 4] and not any(s.partial for s in out)
    assert counts(dec)["mp_conversions_reordered"] == 1 and "mp_gaps" not in counts(dec)
    # Never coming: one gap, counted once the timeout has passed.
    dec = CanDecoder(cfg)
    out = mp(feed(dec, c[0] + c[1] + c[3] + c[4], flush=False))
    assert [s.seq for s in out] == [0, 1] and "mp_gaps" not in counts(dec)
    out = dec.tick(T0 + 0.03 + 0.0151)
    assert [s.seq for s in out] == [3, 4] and counts(dec)["mp_gaps"] == 1


def test_restart_by_status_bit2_and_by_boot_up(cfg):
    dec = CanDecoder(cfg)
    msgs = conversion(T0, 100) + conversion(T0 + 0.01, 101)[:2]
    msgs += conversion(T0 + 0.5, 0, status=0x04) + conversion(T0 + 0.51, 1)
    out = mp(feed(dec, msgs))
    assert [(s.seq, s.partial, s.restart) for s in out] == [(100, False, False), (101, True, False),
                                                             (0, False, True), (1, False, False)]
    assert counts(dec)["adc1_restarts"] == 1 and "mp_gaps" not in counts(dec)
    # A boot-up heartbeat: the next conversion starts afresh whatever its seq.
    dec = CanDecoder(cfg)
    out = mp(feed(dec, conversion(T0, 100) + [heartbeat(T0 + 0.2, 0x00)] + conversion(T0 + 0.3, 7)
                  + conversion(T0 + 0.31, 8)))
    assert [(s.seq, s.restart) for s in out] == [(100, False), (7, True), (8, False)]
    assert counts(dec)["adc1_restarts"] == 1 and "mp_gaps" not in counts(dec) and dec.node_state == "boot_up"
    # bit2 on a frame of an open conversion that did not start with it: the node started again
    # in between; what was open is published, the frame starts the new conversion.
    dec = CanDecoder(cfg)
    out = mp(feed(dec, [gyro(T0, 0, 1, 2, 3), accel(T0 + 0.00025, 0, 4, 5, 6, status=0x04),
                        aux(T0 + 0.0005, 0, 7000, status=0x04)]))
    assert [(s.seq, s.partial, s.restart) for s in out] == [(0, True, False), (0, True, True)]
    assert out[0].rate_body_rad_s is not None and out[0].specific_force_body_m_s2 is None
    assert out[1].rate_body_rad_s is None and out[1].temperature_c is not None
    assert counts(dec)["adc1_restarts"] == 1


# ------------------------------------------------------------------ heartbeat and frame checks

def test_heartbeat_states_and_loss(cfg):
    dec = CanDecoder(cfg)
    assert dec.node_state == "unknown"
    dec.feed(heartbeat(0.0, 0x05))
    assert dec.node_state == "operational" and not dec.node_lost
    dec.tick(3.0)
    assert not dec.node_lost                      # 3 s without a heartbeat: not yet
    dec.tick(3.001)
    assert dec.node_lost and dec.node_state == "lost" and counts(dec)["adc1_lost"] == 1
    dec.tick(9.0)
    assert counts(dec)["adc1_lost"] == 1
    dec.feed(heartbeat(9.5, 0x7F))
    assert not dec.node_lost and dec.node_state == "pre_operational" and counts(dec)["adc1_recovered"] == 1
    dec.feed(heartbeat(9.6, 0x42))
    assert dec.counters.rejects["heartbeat_bad_state"] == 1 and counts(dec)["heartbeats"] == 3
    assert "published" not in counts(dec)              # nothing was
    # No heartbeat at all: lost 3 s after the first frame; nothing received: not lost.
    dec = CanDecoder(cfg)
    dec.tick(T0)
    assert not dec.node_lost and dec.node_state == "unknown"
    feed(dec, conversion(T0, 1) + conversion(T0 + 2.99, 44), flush=False)
    assert not dec.node_lost
    dec.tick(T0 + 3.0005)
    assert dec.node_lost
    # MotionPak frames alone move the clock too.
    dec = CanDecoder(cfg)
    feed(dec, conversion(T0, 1) + conversion(T0 + 3.5, 95), flush=False)
    assert dec.node_lost and counts(dec)["adc1_lost"] == 1


def test_frames_the_icd_does_not_know_are_rejected_by_reason(cfg):
    dec = CanDecoder(cfg)
    bad = [msg(T0, 0x182, bytes(8)), msg(T0, 0x181, bytes(7)), msg(T0, 0x701, b"\x05\x00"), msg(T0, 0x210, bytes(6)),
           can.Message(timestamp=T0, arbitration_id=0x181, data=bytes(8), is_extended_id=True),
           can.Message(timestamp=T0, arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False),
           can.Message(timestamp=T0, is_error_frame=True),
           can.Message(timestamp=T0, arbitration_id=0x181, data=bytes(8), is_extended_id=False, is_fd=True),
           can.Message(timestamp=math.inf, arbitration_id=0x181, data=bytes(8), is_extended_id=False)]
    assert feed(dec, bad) == []
    assert dict(dec.counters.rejects) == {"unknown_id": 1, "bad_dlc": 3, "extended_id": 1, "remote_frame": 1,
                                          "error_frame": 1, "fd_frame": 1, "bad_timestamp": 1}
    assert counts(dec)["frames"] == len(bad) and "frames_0x181" not in counts(dec)


# ------------------------------------------------------------------ depth

def _depth_cfg(cfg, n_zero=3, latency=0.002, bias=0.0, density=997.0):
    s = cfg.sensors
    return cfg.replace(sensors=dataclasses.replace(s, depth=dataclasses.replace(
        s.depth, surface_zero_samples=n_zero, latency_s=latency)),
        vehicle=dataclasses.replace(cfg.vehicle, water_density_kg_m3=density),
        calibration=dataclasses.replace(cfg.calibration, depth_bias_m=bias))


def gauge_pa(p_counts, e_counts):
    return 5e5 * (p_counts * V * 5.0 / (2 * e_counts * V) - 0.5) / 4.0


def test_depth_in_si_units_after_the_surface_zero(cfg):
    dcfg = _depth_cfg(cfg, bias=0.013, density=1025.0)
    rho_g = 1025.0 * 9.80665
    # Surface readings with the transducer's own offset, on a low excitation (2.47498 V).
    surface = [(3300, 16220), (3310, 16220), (3296, 16250)]
    under = (9830, 16180)
    frames = [depth(T0 + 0.05 * i, 5 * i, p, e) for i, (p, e) in enumerate(surface + [under])]
    dec = CanDecoder(dcfg)
    out = depths(feed(dec, frames))
    raw = [gauge_pa(p, e) / rho_g for p, e in surface + [under]]
    zero = (raw[0] + raw[1] + raw[2]) / 3
    assert [s.seq for s in out] == [0, 5, 10, 15]
    assert [s.valid for s in out] == [False, False, True, True]     # valid once the zero is taken
    assert out[0].depth_m == pytest.approx(raw[0] - raw[0] - 0.013, abs=1e-12)   # the running mean so far
    assert out[1].depth_m == pytest.approx(raw[1] - (raw[0] + raw[1]) / 2 - 0.013, abs=1e-12)
    assert out[3].depth_m == pytest.approx(raw[3] - zero - 0.013, rel=1e-12)
    assert out[3].pressure_pa == pytest.approx(gauge_pa(*under), rel=1e-12)
    assert out[3].excitation_v == pytest.approx(16180 * V, rel=1e-12)
    assert dec.depth_zero_m == pytest.approx(zero, rel=1e-12) and dec.depth_zero_established
    # No MotionPak frames of these conversions: the DEPTH frame's own time less its latency.
    assert out[3].t_s == pytest.approx(T0 + 0.15 - 0.002, abs=1e-9)
    assert counts(dec)["depth_zero_taken"] == 1 and counts(dec)["depth_samples"] == 4
    assert counts(dec)["depth_invalid"] == 2


def test_depth_time_and_validity_from_the_same_conversion(cfg):
    dcfg = _depth_cfg(cfg, n_zero=1)
    mp_lat = cfg.sensors.motionpak.latency_s
    frames = conversion(T0, 5) + [depth(T0 + 0.0007, 5, 3300, 16384)]
    frames += conversion(T0 + 0.05, 10, status=0x02) + [depth(T0 + 0.0507, 10, 3300, 16384)]
    frames += [depth(T0 + 0.1007, 15, 3300, 16384)]
    out = depths(feed(CanDecoder(dcfg), frames))
    assert out[0].t_s == pytest.approx(T0 - mp_lat, abs=1e-9) and out[0].valid
    assert out[1].t_s == pytest.approx(T0 + 0.05 - mp_lat, abs=1e-9)
    assert not out[1].valid                          # its conversion had a reference fault
    assert out[2].t_s == pytest.approx(T0 + 0.1007 - 0.002, abs=1e-9) and out[2].valid
    # The first conversion (index 0) too.
    (d,) = depths(feed(CanDecoder(dcfg), conversion(T0, 0) + [depth(T0 + 0.0007, 0, 3300, 16384)]))
    assert d.t_s == pytest.approx(T0 - mp_lat, abs=1e-9)
    # A DEPTH frame before its conversion's MotionPak frames are complete: still that conversion's time.
    frames = [gyro(T0, 5, 1, 2, 3), depth(T0 + 0.0007, 5, 3300, 16384)]
    (d,) = depths(feed(CanDecoder(dcfg), frames))
    assert d.t_s == pytest.approx(T0 - mp_lat, abs=1e-9)


def test_depth_span_clipping_excitation_and_status(cfg):
    dcfg = _depth_cfg(cfg, n_zero=1)
    # Output as on a nominal 5 V excitation: 4 p / FS + 0.5 V must be within 0.4-4.6 V.
    # On 2.5 V excitation (16384) the pressure channel reads the output: 4.6 V is 30146.56 counts,
    # 0.4 V 2621.44.
    dec = CanDecoder(dcfg)
    out = depths(feed(dec, [depth(T0, 0, 3300, 16384), depth(T0 + 0.05, 5, 30146, 16384),
                            depth(T0 + 0.1, 10, 30147, 16384), depth(T0 + 0.15, 15, 2622, 16384),
                            depth(T0 + 0.2, 20, 2621, 16384)]))
    assert [s.valid for s in out] == [True, True, False, True, False]
    assert counts(dec)["depth_out_of_span"] == 2 and counts(dec)["depth_invalid"] == 2
    # Excitation at or below 0 V: no value, rejected; a rail or status bit0: clipped, invalid.
    dec = CanDecoder(dcfg)
    out = depths(feed(dec, [depth(T0, 0, 3300, 0), depth(T0 + 0.05, 5, 3300, -5), depth(T0 + 0.1, 10, 3300, 16384),
                            depth(T0 + 0.15, 15, 3300, 32767), depth(T0 + 0.2, 20, -32768, 16384),
                            depth(T0 + 0.25, 25, 3300, 16384, status=0x01),
                            depth(T0 + 0.3, 30, 3300, 16384, status=0x02), depth(T0 + 0.35, 35, 3300, 16384)]))
    assert dec.counters.rejects["bad_excitation"] == 2
    assert [(s.seq, s.valid, s.clipped) for s in out] == [(10, True, False), (15, False, True), (20, False, True),
                                                         (25, False, True), (30, False, False), (35, True, False)]
    assert counts(dec)["depth_clipped"] == 3


def test_depth_gaps_duplicates_and_late_frames(cfg):
    dcfg = _depth_cfg(cfg, n_zero=1)
    dec = CanDecoder(dcfg)
    # (seq, time): 250 and 255 lost before 0 (255 is one conversion before 0), 0 twice, 255
    # after 0 (late), 5 and 10 lost before 15, 17 off the cadence (no DEPTH frame lost before it).
    sent = [(240, 0.0), (245, 0.05), (0, 0.16), (0, 0.16), (255, 0.17), (15, 0.31), (17, 0.33)]
    out = depths(feed(dec, [depth(T0 + t, s, 3300, 16384) for s, t in sent]))
    assert [s.seq for s in out] == [240, 245, 0, 15, 17]
    assert counts(dec)["depth_gaps"] == 4
    assert dec.counters.rejects["duplicate_frame"] == 1 and dec.counters.rejects["late_frame"] == 1
    assert counts(dec)["depth_off_cadence"] == 1
    # Status bit2 (the node started again): DEPTH seq tracking starts afresh, no gap.
    dec = CanDecoder(dcfg)
    depths(feed(dec, [depth(T0, 100, 3300, 16384), depth(T0 + 0.3, 0, 3300, 16384, status=0x04),
                      depth(T0 + 0.35, 5, 3300, 16384)]))
    assert "depth_gaps" not in counts(dec)


def test_depth_zero_from_the_usable_readings_only(cfg):
    dcfg = _depth_cfg(cfg, n_zero=2)
    rho_g = 997.0 * 9.80665
    dec = CanDecoder(dcfg)
    out = depths(feed(dec, [depth(T0, 0, 3300, 16384, status=0x01), depth(T0 + 0.05, 5, 3320, 16384),
                            depth(T0 + 0.1, 10, 3340, 16384)] +
                      [depth(T0 + 0.15 + 0.05 * i, 15 + 5 * i, 3400 + 10 * i, 16384) for i in range(4)]))
    zero = (gauge_pa(3320, 16384) + gauge_pa(3340, 16384)) / 2 / rho_g      # not the clipped one
    assert dec.depth_zero_m == pytest.approx(zero, rel=1e-12)
    assert [s.depth_m for s in out[3:]] == pytest.approx([gauge_pa(3400 + 10 * i, 16384) / rho_g - zero
                                                          for i in range(4)], rel=1e-9)


def test_depth_zero_refused_when_deep_and_taken_again_on_command(cfg):
    dcfg = _depth_cfg(cfg, n_zero=2)
    rho_g = 997.0 * 9.80665
    deep = (9830, 16384)   # ~ 12 m: deeper than surface_zero_max_m
    dec = CanDecoder(dcfg)
    out = depths(feed(dec, [depth(T0, 0, *deep), depth(T0 + 0.05, 5, *deep), depth(T0 + 0.1, 10, *deep)]))
    assert counts(dec)["depth_zero_refused"] == 1 and dec.depth_zero_m == 0.0
    assert out[2].depth_m == pytest.approx(gauge_pa(*deep) / rho_g, rel=1e-12) and out[2].valid
    dec.zero_depth()
    assert not dec.depth_zero_established
    out = depths(feed(dec, [depth(T0 + 0.15, 15, 3300, 16384), depth(T0 + 0.2, 20, 3340, 16384),
                            depth(T0 + 0.25, 25, *deep)]))
    zero = (gauge_pa(3300, 16384) + gauge_pa(3340, 16384)) / 2 / rho_g
    assert dec.depth_zero_m == pytest.approx(zero, rel=1e-12) and counts(dec)["depth_zero_taken"] == 1
    assert out[2].depth_m == pytest.approx(gauge_pa(*deep) / rho_g - zero, rel=1e-12)


# ------------------------------------------------------------------ thrust

def test_thrust_forces_from_the_static_model(cfg):
    dec = CanDecoder(cfg)
    d = (37, -64, 100, -100, 5)
    (s,) = dec.feed(thrust(T0, 7, d, 0x01))
    assert isinstance(s, ThrustSample) and s.seq == 7 and s.enabled and not s.emergency_stop
    assert s.demand_pct == list(d) and s.t_s == T0
    # F = 40 N c|c| forward, 30 N c|c| reverse, c = demand / 100.
    assert s.force_n == pytest.approx([40 * 0.37 ** 2, -30 * 0.64 ** 2, 40.0, -30.0, 40 * 0.05 ** 2], rel=1e-12)
    (s,) = dec.feed(thrust(T0 + 0.05, 8, d, 0x03))     # emergency stop
    assert s.force_n == [0.0] * 5 and s.emergency_stop and s.enabled
    (s,) = dec.feed(thrust(T0 + 0.1, 9, d, 0x00))      # disabled
    assert s.force_n == [0.0] * 5 and not s.enabled and s.demand_pct == list(d)
    (s,) = dec.feed(thrust(T0 + 0.15, 10, d, 0x81))    # an unknown flag bit: counted, the rest holds
    assert s.enabled and s.force_n[2] == 40.0 and counts(dec)["thrust_unknown_flag_bits"] == 1
    assert "thrust_gaps" not in counts(dec) and counts(dec)["thrust_samples"] == 4


def test_thrust_out_of_range_and_gaps(cfg):
    dec = CanDecoder(cfg)
    assert dec.feed(thrust(T0, 1, (101, 0, 0, 0, 0), 1)) == []
    assert dec.feed(thrust(T0, 2, (0, 0, 0, 0, -101), 1)) == []
    assert dec.counters.rejects["thrust_out_of_range"] == 2
    # 5 lost; 7..132 lost (127 on: a step forward); 133 -> 5 and 5 -> 250 are 128 and 245 on
    # (half a wrap or more: taken as older, not counted); 250 -> 2: 251..255, 0, 1 lost.
    seqs = [3, 4, 6, 133, 5, 250, 2]
    for i, s in enumerate(seqs):
        (x,) = dec.feed(thrust(T0 + 0.05 * i, s, (100, -100, 0, 1, -1), 1))
        assert x.seq == s
    assert counts(dec)["thrust_gaps"] == 1 + 126 + 7


# ------------------------------------------------------------------ what a reject or a note says

def test_rejects_name_the_frame(cfg):
    dec = CanDecoder(_depth_cfg(cfg, n_zero=1))
    said = []
    for m in [msg(T0, 0x1A5, bytes(8)), msg(T0, 0x281, bytes(5)), heartbeat(T0, 0x42),
              depth(T0, 35, 3300, -7), depth(T0 + 0.05, 40, 3300, 16384), depth(T0 + 0.05, 40, 3300, 16384),
              depth(T0 + 0.06, 38 - 3, 3300, 16384), thrust(T0, 9, (3, -101, 7, 8, -9), 1),
              can.Message(timestamp=T0, arbitration_id=0x12345, data=bytes(8), is_extended_id=True),
              can.Message(timestamp=T0, arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False),
              can.Message(timestamp=T0, arbitration_id=0x181, data=bytes(8), is_extended_id=False, is_fd=True),
              can.Message(timestamp=-math.inf, arbitration_id=0x181, data=bytes(8), is_extended_id=False)]:
        dec.feed(m)
        said.append(dec.counters.last_error)
    assert said == ["unknown_id: 0x1A5", "bad_dlc: 0x281 with 5 bytes (DBC: 8)",
                    "heartbeat_bad_state: NMT state 0x42", "bad_excitation: DEPTH seq 35: excitation -0.0011 V",
                    "bad_excitation: DEPTH seq 35: excitation -0.0011 V",     # (the next one is fine)
                    "duplicate_frame: DEPTH seq 40 twice", "late_frame: DEPTH seq 35 after seq 40",
                    "thrust_out_of_range: THRUST_CMD seq 9 demands [3, -101, 7, 8, -9]", "extended_id: 0x00012345",
                    "remote_frame: 0x181", "fd_frame: 0x181", "bad_timestamp: -inf"]
    dec = CanDecoder(cfg)
    g = conversion(T0, 77)[0]
    feed(dec, [g, g], flush=False)
    assert dec.counters.last_error == "duplicate_frame: 0x181 seq 77 twice"
    dec.tick(T0 + 0.02)
    dec.feed(conversion(T0, 77)[1])
    assert dec.counters.last_error == "late_frame: 0x281 seq 77 after its conversion was published"


def test_notes_say_what_was_lost(cfg, caplog):
    caplog.set_level("WARNING", logger="drivers")
    # (a decoder's notes of one kind are rate-limited: one decoder a note)
    feed(CanDecoder(cfg), conversion(T0, 10) + conversion(T0 + 0.03, 13))
    assert "conversion 11 lost" in caplog.text                 # within the window: each one, by seq
    caplog.clear()
    feed(CanDecoder(cfg), conversion(T0, 10) + conversion(T0 + 0.13, 23))
    assert "9+ conversions lost before seq 23" in caplog.text  # beyond it (3 conversions): the count
    caplog.clear()
    dec = CanDecoder(cfg)
    feed(dec, [heartbeat(10.0, 0x05)], flush=False)
    dec.tick(13.25)
    assert "ADC1 lost: no heartbeat for 3.2 s" in caplog.text
    dec.feed(heartbeat(4.0, 0x00))
    assert "ADC1 restart (heartbeat boot-up): seq tracking resynchronised" in caplog.text
    caplog.clear()
    dec = CanDecoder(_depth_cfg(cfg, n_zero=1))
    dec.feed(depth(T0, 0, 9830, 16384))
    deep_m = gauge_pa(9830, 16384) / (997.0 * 9.80665)      # 12.784 m
    assert f"surface zero refused: the reading is {deep_m:.3f} m deep (> 1.0 m); keeping zero 0.000 m" in caplog.text


def test_an_absurd_time_jump_counts_a_bounded_number_of_gaps(cfg):
    # 10^18 s later: the wraps are taken as 10^15 (beyond any capture), not an int64 overflow.
    dec = CanDecoder(cfg)
    mp(feed(dec, conversion(0.0, 10) + conversion(1e18, 12)))
    assert counts(dec)["mp_gaps"] == 256 * 10 ** 15 + 2 - 1


def test_many_conversions_open_at_once(cfg):
    # 100 complete conversions, then GYRO frames of 300 more, no time passing: none of these
    # completes or times out, so they all stay open (the decoder's tables grow) until the
    # flush publishes them, partial.
    dec = CanDecoder(cfg)
    done = mp(feed(dec, [m for k in range(100) for m in conversion(99.0 + 0.01 * k, k)], flush=False))
    assert len(done) == 100
    out = mp(feed(dec, [gyro(100.0, (7 * k) % 256, k, -k, 3) for k in range(300)], flush=False))
    assert out == [] and counts(dec)["mp_conversions_started"] == 400
    out = mp(dec.flush())
    assert len(out) == 300 and all(s.partial for s in out)
    assert counts(dec)["mp_partial_conversions"] == 300 and counts(dec)["mp_frames_missing"] == 600
    assert sorted(round(s.rate_body_rad_s[0] / RAD_S) for s in out) == list(range(300))


def test_a_temperature_needed_by_the_accelerometer_alone(cfg):
    S = np.diag([1.01, 0.99, 1.0])
    cal = dataclasses.replace(cfg.calibration, gyro_sensitivity=S, accel_temp_coeff_m_s2_per_c=[0.0, 1e-3, 0.0])
    dec = CanDecoder(cfg.replace(calibration=cal))
    (s,) = mp(feed(dec, conversion(T0, 1)[:2]))       # no AUX frame: no temperature
    assert not s.valid
    (s,) = mp(feed(CanDecoder(cfg.replace(calibration=dataclasses.replace(cal, accel_temp_coeff_m_s2_per_c=[0.0] * 3))),
                   conversion(T0, 1)[:2]))
    assert s.valid                                    # nothing needs one
    # The gyro needs one, its frame is lost: the accelerometer alone needs none.
    gcal = dataclasses.replace(cfg.calibration, gyro_temp_coeff_rad_s_per_c=[0.0, 0.0, 2e-4])
    (s,) = mp(feed(CanDecoder(cfg.replace(calibration=gcal)), conversion(T0, 1)[1:2]))
    assert s.valid and s.rate_body_rad_s is None


def test_depth_frames_lost_over_more_than_a_wrap(cfg):
    # DEPTH of seq 0, then of seq 5 one wrap later (261 conversions): the 52 DEPTH frames of
    # a whole wrap were lost (seq 5, 10, ..., 255, 0), none of the 4 conversions after.
    dec = CanDecoder(_depth_cfg(cfg, n_zero=1))
    depths(feed(dec, [depth(T0, 0, 3300, 16384), depth(T0 + 2.61, 5, 3300, 16384)]))
    assert counts(dec)["depth_gaps"] == 52


def test_the_batch_path_unpacks_the_same_bytes(cfg):
    # CanDecoder.feed_frames (the replay's: the DBC layout applied to a whole array of frames)
    # on hand-packed frames, odd ones among them: the values the ICD gives, as feed gives them.
    frames = conversion(T0, 42, g=(4660, -12345, 321), a=(-2049, 7777, -8192), temperature=7209, vref=16500)
    frames += [msg(T0 + 0.001, 0x481, struct.pack("<hhhBB", -1234, 16180, -1, 42, 0)[:7]),   # DLC 7: bad
               depth(T0 + 0.002, 40, 9830, 16180), thrust(T0 + 0.003, 3, (37, -64, 100, -100, 5), 1),
               heartbeat(T0 + 0.004, 0x7F), msg(T0 + 0.005, 0x182, bytes(8)), msg(T0 + 0.006, 0x701, bytes(8))]
    n = len(frames)
    data = np.zeros((n, 8), np.uint8)
    for i, m in enumerate(frames):
        data[i, :len(m.data)] = np.frombuffer(bytes(m.data), np.uint8)
    dec = CanDecoder(cfg)
    out, at = dec.feed_frames(np.array([m.timestamp for m in frames]), np.array([m.arbitration_id for m in frames]),
                              np.zeros(n, np.int64), np.array([len(m.data) for m in frames]), data)
    live = CanDecoder(cfg)
    assert [repr(s) for s in out] == [repr(s) for s in feed(live, frames, flush=False)]
    s, d, th = out
    assert s.rate_body_rad_s == pytest.approx([4660 * RAD_S, -12345 * RAD_S, 321 * RAD_S], rel=1e-12)
    assert s.specific_force_body_m_s2 == pytest.approx([-2049 * M_S2, 7777 * M_S2, -8192 * M_S2], rel=1e-12)
    assert s.temperature_c == pytest.approx(temp_c(7209), rel=1e-12) and s.vref_v == pytest.approx(16500 * V)
    assert d.pressure_pa == pytest.approx(gauge_pa(9830, 16180), rel=1e-12) and d.seq == 40
    assert th.demand_pct == [37, -64, 100, -100, 5] and th.seq == 3
    assert at.tolist() == [2, 4, 5]                     # the frame that released each
    assert dict(dec.counters.rejects) == {"bad_dlc": 2, "unknown_id": 1} == dict(live.counters.rejects)
    assert dec.node_state == "pre_operational"


def test_a_complete_conversion_leaves_with_the_frame_that_completes_it(cfg):
    dec = CanDecoder(cfg)
    c = [conversion(T0 + 0.001 * k, k) for k in (1, 2, 3)]
    for k in range(3):
        assert dec.feed(c[k][0]) == []          # three conversions open (GYRO frames)
    assert dec.feed(c[0][1]) == []
    assert [s.seq for s in dec.feed(c[0][2])] == [1]
    assert dec.feed(c[1][1]) == []
    assert [s.seq for s in dec.feed(c[1][2])] == [2]   # the oldest open one, wherever it is kept
    assert dec.feed(c[2][1]) == []
    assert [s.seq for s in dec.feed(c[2][2])] == [3]


def test_a_missing_conversion_is_a_gap_only_past_the_timeout(cfg):
    # group_timeout_s 0.25 and times that are exact in binary: the boundary itself is tested.
    s = cfg.sensors
    tcfg = cfg.replace(sensors=dataclasses.replace(s, motionpak=dataclasses.replace(s.motionpak, group_timeout_s=0.25)))
    dec = CanDecoder(tcfg)
    assert [x.seq for x in mp(feed(dec, conversion(0.0, 0), flush=False))] == [0]
    assert mp(feed(dec, conversion(0.5, 2), flush=False)) == []     # waits behind the missing seq 1
    assert dec.tick(0.75) == [] and "mp_gaps" not in counts(dec)    # found missing at 0.5: 0.25 ago
    assert [x.seq for x in dec.tick(0.7500001)] == [2] and counts(dec)["mp_gaps"] == 1


# ------------------------------------------------------------------ table and output room

@pytest.mark.parametrize("op", ["flush", "tick"])
def test_a_flush_or_tick_after_a_seq_jump_publishes_everything_open(cfg, op):
    # GYRO frames of seq 0, 1, 2, then of seq 10 (no time passing): the jump opens seq 7..9
    # as missing (the reorder window; 3..6 are gaps at once), so the flush or tick that
    # follows finds more open than the decoder's fresh tables hold, and must make room
    # before it publishes the four partial conversions and counts the seven gaps.
    dec = CanDecoder(cfg)
    assert feed(dec, [gyro(T0, s, 10 * s, -s, 3) for s in (0, 1, 2, 10)], flush=False) == []
    assert counts(dec)["mp_gaps"] == 4
    out = mp(dec.flush() if op == "flush" else dec.tick(T0 + 1.0))
    assert [(s.seq, s.partial) for s in out] == [(0, True), (1, True), (2, True), (10, True)]
    assert [round(s.rate_body_rad_s[0] / RAD_S) for s in out] == [0, 10, 20, 100]
    assert counts(dec)["mp_gaps"] == 7 and counts(dec)["mp_partial_conversions"] == 4


@pytest.mark.parametrize("trigger", ["frame", "tick"])
def test_one_step_releases_more_conversions_than_the_output_table_holds(cfg, trigger):
    # Conversion 0 lacks its ACCEL and AUX frames while n complete ones queue behind it; once
    # its group timeout has passed, the next frame (or a tick) releases all n + 1 in order,
    # whatever n is against the output table's size (16 rows fresh).
    timeout = cfg.sensors.motionpak.group_timeout_s
    for n in range(1, 40):
        dec = CanDecoder(cfg)
        queued = [m for k in range(1, n + 1) for m in conversion(T0 + 0.0001 * k, k, g=(k, 2 * k, -k))]
        assert feed(dec, [gyro(T0, 0, 5, 6, 7)] + queued, flush=False) == []
        later = T0 + timeout + 0.001
        out = mp(dec.feed(gyro(later, n + 1, 1, 1, 1)) if trigger == "frame" else dec.tick(later))
        assert [(s.seq, s.partial) for s in out] == [(0, True)] + [(k, False) for k in range(1, n + 1)], n
        assert [round(s.rate_body_rad_s[1] / RAD_S) for s in out] == [6] + [2 * k for k in range(1, n + 1)]


def test_the_tables_stay_their_size_over_a_long_steady_stream(cfg):
    # 400 conversions one frame at a time, with a partial one, a reordered one and a lost one
    # every 50: nothing is ever open for long, so the decoder's conversion table (8 rows), its
    # output (16) and its event rows (32) never grow (no memory grows with the dive's length).
    dec = CanDecoder(cfg)
    msgs = []
    for k in range(400):
        c = conversion(T0 + 0.01 * k, k % 256)
        if k % 50 == 10:
            c = c[:2]                                            # AUX lost: partial
        elif k % 50 == 20:
            c = [msg(m.timestamp + 0.012, m.arbitration_id, bytes(m.data)) for m in c]   # late, within timeout
        elif k % 50 == 30:
            c = []                                               # lost: a gap
        msgs += c
    msgs.sort(key=lambda m: m.timestamp)
    out = mp(feed(dec, msgs))
    assert len(out) == 400 - 8 and [s.seq for s in out] == [k % 256 for k in range(400) if k % 50 != 30]
    assert counts(dec)["mp_gaps"] == 8 and counts(dec)["mp_partial_conversions"] == 8
    assert counts(dec)["mp_conversions_reordered"] == 8
    conv, out_rows, events = dec._B[4], dec._B[8], dec._B[10]
    assert (conv.shape[0], out_rows.shape[0], events.shape[0]) == (8, 16, 32)
