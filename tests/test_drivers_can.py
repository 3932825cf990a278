"""CanDecoder (pure): ICD bytes -> samples; seq gaps (wrap), reordering, partial conversions,
reference fault, clipping, restart, heartbeat loss, calibration; depth; thrust."""
from __future__ import annotations

import dataclasses
import math

import can
import numpy as np
import pytest

import drivers_synth as syn
from gateway.contract import icd
from drivers.can_decoder import CanDecoder
from gateway.contract.schema import DepthSample, MotionPakSample, ThrustSample
from tools.emulators.frames import AdcConversion, encode_conversion, encode_heartbeat, encode_thrust

LAT = 0.0008


def _frame(fid, hexdata, t=1700000000.123456):
    return can.Message(timestamp=t, arbitration_id=fid, data=bytes.fromhex(hexdata), is_extended_id=False)


def _conv(cfg, k, t0=syn.T0, seq=None, first=False, ref_fault=False, counts=None):
    c = syn.conversion_counts(cfg, k * 0.01) if counts is None else counts
    return encode_conversion(AdcConversion(t0 + k * 0.01, k % 256 if seq is None else seq, c, first, ref_fault), LAT)


def _run(dec, msgs, flush=True):
    out = []
    for m in msgs:
        out += dec.feed(m)
    if flush:
        out += dec.flush()
    return out


def _mp(out):
    return [s for s in out if isinstance(s, MotionPakSample)]


# ---------------------------------------------------------------------------- bytes

def test_icd_example_frame(cfg):
    # ICD section 4's example: 181#2EFB0000FF7F1104 -> gyro_x -1234, gyro_y 0, gyro_z 32767 (full
    # scale), seq 0x11, status 0x04 (first conversion). Alone it is a partial conversion.
    dec = CanDecoder(cfg)
    (s,) = _run(dec, [_frame(0x181, "2EFB0000FF7F1104")])
    assert s.seq == 17 and s.partial and s.restart and s.valid
    assert s.t_s == pytest.approx(1700000000.123456 - cfg.sensors.motionpak.latency_s, abs=1e-9)
    v_per_rad_s = cfg.icd.gyro_v_per_rad_s
    assert s.rate_body_rad_s[0] == pytest.approx(-1234 * 5.0 / 32768 / v_per_rad_s, rel=1e-12)
    assert s.rate_body_rad_s[1] == 0.0
    # 25 mV per deg/s: full scale (4.99985 V) is 199.99 deg/s.
    assert math.degrees(s.rate_body_rad_s[2]) == pytest.approx(32767 * 5.0 / 32768 / 0.025, rel=1e-12)
    assert s.gyro_clipped == [False, False, True]  # from the counts, though bit0 is clear
    assert s.specific_force_body_m_s2 is None and s.temperature_c is None


def test_full_conversion_values(cfg):
    # Hand-made bytes: accel_z -8192 counts = -1.25 V = -1 g; temperature 0.72 V = 22 degC; vref 2.5 V.
    t = 1700000000.0
    msgs = [_frame(0x181, "640000009CFF0500", t), _frame(0x281, "0000000000E00500", t + 0.00025),
            _frame(0x381, f"{int(round(0.72 / 5 * 32768)):04X}"[2:] + f"{int(round(0.72 / 5 * 32768)):04X}"[:2]
                   + "0040" + "0000" + "0500", t + 0.0005)]
    (s,) = _run(CanDecoder(cfg), msgs)
    assert not s.partial and s.valid and s.seq == 5
    assert s.rate_body_rad_s == pytest.approx([100 * 5 / 32768 / cfg.icd.gyro_v_per_rad_s, 0.0,
                                               -100 * 5 / 32768 / cfg.icd.gyro_v_per_rad_s], rel=1e-12)
    assert s.specific_force_body_m_s2 == pytest.approx([0.0, 0.0, -icd.G], rel=1e-9)
    assert s.temperature_c == pytest.approx(22.0, abs=0.02)   # one LSB is 0.015 degC
    assert s.vref_v == 2.5
    assert s.t_s == pytest.approx(t - LAT, abs=1e-9)           # the earliest frame's receive time


def test_values_round_trip_within_one_lsb(cfg):
    dec = CanDecoder(cfg)
    out = _mp(_run(dec, [m for k in range(50) for m in _conv(cfg, k)]))
    assert len(out) == 50 and not any(s.partial for s in out) and all(s.valid for s in out)
    lsb_gyro = 5.0 / 32768 / cfg.icd.gyro_v_per_rad_s
    lsb_acc = 5.0 / 32768 / cfg.icd.accel_v_per_m_s2
    for k, s in enumerate(out):
        tr = syn.truth_at(k * 0.01)
        assert np.abs(np.array(s.rate_body_rad_s) - tr["rate"]).max() <= 0.5 * lsb_gyro + 1e-12
        assert np.abs(np.array(s.specific_force_body_m_s2) - tr["force"]).max() <= 0.5 * lsb_acc + 1e-12
        assert s.t_s == pytest.approx(syn.T0 + k * 0.01, abs=1e-9)


def test_calibration_is_inverted(cfg):
    # reading = S true + k T + b  ->  the decoder returns true.
    S = np.array([[1.02, 0.01, -0.005], [0.003, 0.98, 0.002], [-0.01, 0.004, 1.01]])
    k, b = np.array([1e-4, -2e-4, 5e-5]), np.array([0.003, -0.002, 0.001])
    cal = dataclasses.replace(cfg.calibration, gyro_sensitivity=S, gyro_temp_coeff_rad_s_per_c=k, gyro_bias_rad_s=b,
                              accel_sensitivity=S.T, accel_temp_coeff_m_s2_per_c=10 * k, accel_bias_m_s2=10 * b)
    ccfg = cfg.replace(calibration=cal)
    true_w, true_f, temp = np.array([0.2, -0.1, 0.05]), np.array([0.3, -0.2, -9.7]), 25.0
    counts = syn.conversion_counts(cfg, 0.0)
    counts[0:3] = icd.gyro_rad_s_to_counts(S @ true_w + k * temp + b, cfg.icd)
    counts[3:6] = icd.accel_m_s2_to_counts(S.T @ true_f + 10 * k * temp + 10 * b, cfg.icd)
    counts[6] = icd.temperature_c_to_counts(temp, cfg.icd)
    (s,) = _mp(_run(CanDecoder(ccfg), _conv(cfg, 0, counts=counts)))
    assert np.array(s.rate_body_rad_s) == pytest.approx(true_w, abs=3e-4)
    assert np.array(s.specific_force_body_m_s2) == pytest.approx(true_f, abs=3e-3)
    (raw,) = _mp(_run(CanDecoder(ccfg, apply_calibration=False), _conv(cfg, 0, counts=counts)))
    assert np.array(raw.rate_body_rad_s) == pytest.approx(S @ true_w + k * temp + b, abs=2e-4)


# ---------------------------------------------------------------------------- seq

@pytest.mark.parametrize("start", [0, 200, 250])
def test_gaps_counted_exactly_across_the_wrap(cfg, start):
    lost = {start + d for d in (3, 4, 5, 50, 55, 56, 57)} | {255, 256, 511}
    dec = CanDecoder(cfg)
    msgs = [m for k in range(start, start + 400) if k not in lost for m in _conv(cfg, k)]
    out = _mp(_run(dec, msgs))
    expected_lost = {k for k in lost if start < k < start + 399}
    assert dec.counters.counts["mp_gaps"] == len(expected_lost)
    assert [s.seq for s in out] == [k % 256 for k in range(start, start + 400) if k not in lost]
    # DEPTH: one frame on seq % 5 == 0; the 255 -> 0 step is one conversion.
    assert dec.counters.counts["depth_gaps"] == sum(1 for k in expected_lost if (k % 256) % 5 == 0)


def test_outage_longer_than_a_wrap_is_counted_from_time(cfg):
    dec = CanDecoder(cfg)
    keep = list(range(0, 100)) + list(range(400, 500))   # 300 conversions (3 s) lost: more than 256
    _run(dec, [m for k in keep for m in _conv(cfg, k)])
    assert dec.counters.counts["mp_gaps"] == 300


def test_reordering_is_tolerated(cfg):
    msgs = [m for k in range(300) for m in _conv(cfg, k)]
    # Swap neighbours (inside a conversion and across conversions), keeping receive times in bus order.
    for i in range(0, len(msgs) - 1, 7):
        a, b = msgs[i], msgs[i + 1]
        a.timestamp, b.timestamp = b.timestamp, a.timestamp
        msgs[i], msgs[i + 1] = b, a
    # A whole conversion arriving after the next one.
    j = next(i for i, m in enumerate(msgs) if m.data[6] == 150 and m.arbitration_id == icd.MP_GYRO)
    msgs[j:j + 7] = msgs[j + 3:j + 6] + msgs[j:j + 3] + msgs[j + 6:j + 7]
    dec = CanDecoder(cfg)
    out = _mp(_run(dec, msgs))
    assert len(out) == 300 and not any(s.partial for s in out)
    assert dec.counters.counts["mp_gaps"] == 0 and not dec.counters.rejects
    assert [s.seq for s in out] == [k % 256 for k in range(300)]       # published in conversion order
    assert all(b.t_s > a.t_s for a, b in zip(out, out[1:]))


def test_partial_conversions_flagged_and_counted(cfg):
    drop = {(10, icd.MP_ACCEL), (20, icd.MP_AUX), (30, icd.MP_GYRO), (40, icd.MP_ACCEL), (40, icd.MP_AUX)}
    msgs = [m for k in range(60) for m in _conv(cfg, k) if (k, m.arbitration_id) not in drop]
    dec = CanDecoder(cfg)
    out = _mp(_run(dec, msgs))
    assert len(out) == 60
    partial = {s.seq: s for s in out if s.partial}
    assert sorted(partial) == [10, 20, 30, 40]
    assert partial[10].specific_force_body_m_s2 is None and partial[10].rate_body_rad_s is not None
    assert partial[20].temperature_c is None and partial[20].vref_v is None and partial[20].valid
    assert partial[30].rate_body_rad_s is None
    assert partial[40].rate_body_rad_s is not None and partial[40].specific_force_body_m_s2 is None
    assert dec.counters.counts["mp_partial_conversions"] == 4
    assert dec.counters.counts["mp_frames_missing"] == 5
    assert dec.counters.counts["mp_gaps"] == 0


def test_partial_is_published_after_the_group_timeout(cfg):
    dec = CanDecoder(cfg)
    g, a, x = _conv(cfg, 0)[:3]
    assert dec.feed(g) == [] and dec.feed(a) == []
    assert dec.tick(g.timestamp + 0.5 * cfg.sensors.motionpak.group_timeout_s) == []
    (s,) = dec.tick(g.timestamp + 1.01 * cfg.sensors.motionpak.group_timeout_s)
    assert s.partial and s.temperature_c is None
    # The AUX frame coming after that is late: rejected, not merged.
    assert dec.feed(x) == []
    assert dec.counters.rejects["late_frame"] == 1


def test_duplicate_frames_rejected(cfg):
    msgs = _conv(cfg, 0) + _conv(cfg, 1)
    dec = CanDecoder(cfg)
    out = _mp(_run(dec, msgs[:2] + [msgs[1]] + msgs[2:] + [msgs[0]]))
    assert len(out) == 2 and dec.counters.rejects["duplicate_frame"] == 2


def test_reference_fault_invalidates(cfg):
    counts = syn.conversion_counts(cfg, 0.0)
    bad_vref = counts.copy()
    bad_vref[7] = icd.volts_to_counts(2.40, cfg.icd)
    msgs = _conv(cfg, 0) + _conv(cfg, 1, ref_fault=True) + _conv(cfg, 2, counts=bad_vref) + _conv(cfg, 3)
    dec = CanDecoder(cfg)
    out = _mp(_run(dec, msgs))
    assert [s.valid for s in out] == [True, False, False, True]
    assert dec.counters.counts["mp_ref_faults"] == 1 and dec.counters.counts["mp_vref_faults"] == 1
    # A DEPTH frame of a faulted conversion is invalid too.
    depth = [s for s in _run(CanDecoder(cfg), _conv(cfg, 0) + _conv(cfg, 5, ref_fault=True)) if isinstance(s, DepthSample)]
    assert [d.valid for d in depth] == [False, False]  # the first: surface zero not taken yet
    assert depth[1].seq == 5


def test_clipping_flags_the_axes(cfg):
    counts = syn.conversion_counts(cfg, 0.0)
    counts[1] = icd.COUNT_MAX
    counts[3] = icd.COUNT_MIN
    counts[5] = -icd.COUNT_MAX
    dec = CanDecoder(cfg)
    (s,) = _mp(_run(dec, _conv(cfg, 0, counts=counts)))
    assert s.gyro_clipped == [False, True, False] and s.accel_clipped == [True, False, True]
    assert s.valid  # clipping is per axis, not a conversion fault
    # With a cross-coupled sensitivity every output axis depending on a clipped channel is clipped.
    S = np.eye(3)
    S[0, 1] = 0.01
    ccfg = cfg.replace(calibration=dataclasses.replace(cfg.calibration, gyro_sensitivity=S))
    (s2,) = _mp(_run(CanDecoder(ccfg), _conv(cfg, 0, counts=counts)))
    assert s2.gyro_clipped == [True, True, False]


def test_restart_resynchronises_without_a_gap(cfg):
    # 0..99, node restarts: boot-up heartbeat, seq starts again at 0 with bit2.
    msgs = [m for k in range(100) for m in _conv(cfg, k)]
    t_r = syn.T0 + 1.3
    msgs.append(encode_heartbeat(t_r - 0.01, icd.NMT_BOOT_UP))
    msgs += [m for k in range(50) for m in _conv(cfg, k, t0=t_r, first=(k == 0))]
    dec = CanDecoder(cfg)
    out = _mp(_run(dec, msgs))
    assert len(out) == 150 and dec.counters.counts["mp_gaps"] == 0
    assert [s.seq for s in out if s.restart] == [0]
    assert dec.counters.counts["adc1_restarts"] == 1
    # bit2 alone (boot-up heartbeat lost) also resynchronises, counted once.
    dec2 = CanDecoder(cfg)
    out2 = _mp(_run(dec2, [m for m in msgs if m.arbitration_id != icd.ADC1_HEARTBEAT]))
    assert len(out2) == 150 and dec2.counters.counts["mp_gaps"] == 0
    assert dec2.counters.counts["adc1_restarts"] == 1
    # The boot-up heartbeat alone (first conversion lost) too: seq 1 follows 99 without a gap.
    dec3 = CanDecoder(cfg)
    out3 = _mp(_run(dec3, [m for m in msgs if not (len(m.data) == 8 and m.data[7] & icd.STATUS_FIRST)]))
    assert len(out3) == 149 and dec3.counters.counts["mp_gaps"] == 0 and out3[100].restart


def test_heartbeat_loss_on_message_time(cfg):
    dec = CanDecoder(cfg)
    dec.feed(encode_heartbeat(100.0, icd.NMT_OPERATIONAL))
    assert dec.node_state == "operational" and not dec.node_lost
    dec.tick(102.9)
    assert not dec.node_lost
    dec.tick(103.01)
    assert dec.node_lost and dec.counters.counts["adc1_lost"] == 1
    dec.tick(110.0)
    assert dec.counters.counts["adc1_lost"] == 1           # reported once
    dec.feed(encode_heartbeat(110.5, icd.NMT_PRE_OPERATIONAL))
    assert not dec.node_lost and dec.node_state == "pre_operational"
    # Frames without any heartbeat: lost 3 s after the first frame (replay works the same way).
    dec2 = CanDecoder(cfg)
    _run(dec2, [m for k in range(400) for m in _conv(cfg, k)])
    assert dec2.node_lost and dec2.counters.counts["adc1_lost"] == 1


# ---------------------------------------------------------------------------- depth

def test_depth_surface_zero_and_density(cfg):
    n0 = cfg.sensors.depth.surface_zero_samples
    offset_pa = 800.0  # the transducer's own offset at the surface
    rho = cfg.vehicle.water_density_kg_m3

    depth_k = [k for k in range(2000) if k % 256 % icd.DEPTH_EVERY_SEQ == 0]  # conversions with a DEPTH frame

    def depth_frame(i, depth_m):
        counts = syn.conversion_counts(cfg, 0.0)
        p = depth_m * rho * icd.G + offset_pa
        counts[8] = icd.volts_to_counts(icd.depth_pressure_volts(p, 2.5, cfg.icd), cfg.icd)
        return [m for m in _conv(cfg, depth_k[i], counts=counts) if m.arbitration_id == icd.DEPTH]

    msgs = [m for i in range(n0) for m in depth_frame(i, 0.0)] + [m for i in range(n0, n0 + 10) for m in depth_frame(i, 3.0)]
    dec = CanDecoder(cfg)
    out = [s for s in _run(dec, msgs) if isinstance(s, DepthSample)]
    assert [s.valid for s in out] == [False] * (n0 - 1) + [True] * 11
    lsb_m = 5.0 / 32768 * 5.0 / 2.5 / 4.0 / 2 * cfg.icd.depth_full_scale_pa / 4.0 / (rho * icd.G)
    assert out[-1].depth_m == pytest.approx(3.0, abs=lsb_m * 2)
    assert out[n0 - 1].depth_m == pytest.approx(0.0, abs=lsb_m)
    assert out[-1].pressure_pa == pytest.approx(3.0 * rho * icd.G + offset_pa, abs=40.0)
    # Sea water: the same pressure is less depth.
    sea = cfg.replace(vehicle=dataclasses.replace(cfg.vehicle, water_density_kg_m3=1025.0))
    out_sea = [s for s in _run(CanDecoder(sea), msgs) if isinstance(s, DepthSample)]
    assert out_sea[-1].depth_m == pytest.approx(3.0 * rho / 1025.0, abs=lsb_m * 2)
    # On command the zero is taken again (here at 3 m: deeper than surface_zero_max_m: refused).
    dec.zero_depth()
    more = [s for s in _run(dec, [m for i in range(n0 + 10, 2 * n0 + 10) for m in depth_frame(i, 0.5)])
            if isinstance(s, DepthSample)]
    assert not any(s.valid for s in more[:-1]) and more[-1].valid
    assert more[-1].depth_m == pytest.approx(0.0, abs=lsb_m * 2)  # 0.5 m < 1 m: accepted as the new zero
    dec.zero_depth()
    more = [s for s in _run(dec, [m for i in range(2 * n0 + 10, 3 * n0 + 10) for m in depth_frame(i, 3.0)])
            if isinstance(s, DepthSample)]
    assert dec.counters.counts["depth_zero_refused"] == 1
    assert more[-1].depth_m == pytest.approx(2.5, abs=lsb_m * 2)  # zero kept


def test_depth_bad_excitation_and_clipping(cfg):
    counts = syn.conversion_counts(cfg, 0.0)
    counts[9] = 0
    dec = CanDecoder(cfg)
    assert not [s for s in _run(dec, _conv(cfg, 0, counts=counts)) if isinstance(s, DepthSample)]
    assert dec.counters.rejects["bad_excitation"] == 1
    counts = syn.conversion_counts(cfg, 0.0)
    counts[8] = icd.COUNT_MAX
    (d,) = [s for s in _run(CanDecoder(cfg), _conv(cfg, 0, counts=counts)) if isinstance(s, DepthSample)]
    assert d.clipped and not d.valid


# ---------------------------------------------------------------------------- thrust

def test_thrust_model_and_flags(cfg):
    dec = CanDecoder(cfg)
    th = cfg.thrusters
    (s,) = dec.feed(encode_thrust(10.0, 7, [100, -100, 50, -50, 0], enabled=True))
    assert isinstance(s, ThrustSample) and s.enabled and not s.emergency_stop and s.seq == 7
    assert s.force_n == pytest.approx([th.forward_thrust_n, -th.reverse_thrust_n, 0.25 * th.forward_thrust_n,
                                       -0.25 * th.reverse_thrust_n, 0.0])
    assert s.t_s == 10.0 and s.demand_pct == [100, -100, 50, -50, 0]
    (s,) = dec.feed(encode_thrust(10.05, 8, [100, 100, 100, 100, 100], enabled=False))
    assert s.force_n == [0.0] * 5 and not s.enabled and s.demand_pct == [100] * 5
    (s,) = dec.feed(encode_thrust(10.1, 9, [100, 100, 100, 100, 100], enabled=True, estop=True))
    assert s.force_n == [0.0] * 5 and s.emergency_stop
    # Outside -100..100: rejected whole and counted (the raw bytes of the ICD: int8 percent).
    assert dec.feed(_frame(icd.THRUST_CMD, "65000000000A0101", 10.15)) == []   # t1 = 101
    assert dec.feed(_frame(icd.THRUST_CMD, "0000009B000A0B01", 10.2)) == []    # t4 = -101
    assert dec.counters.rejects["thrust_out_of_range"] == 2
    (s,) = dec.feed(_frame(icd.THRUST_CMD, "9C64000000000C01", 10.25))        # -100, 100: fine
    assert s.demand_pct == [-100, 100, 0, 0, 0]
    assert dec.counters.counts["thrust_gaps"] == 2   # seq 10 and 11 never arrived valid


# ---------------------------------------------------------------------------- frame hygiene

def test_bad_frames_rejected_by_reason(cfg):
    dec = CanDecoder(cfg)
    bad = [
        can.Message(timestamp=1.0, arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False),
        can.Message(timestamp=1.0, arbitration_id=0x181, data=b"\x00" * 7, is_extended_id=False),
        can.Message(timestamp=1.0, arbitration_id=0x701, data=b"\x05\x00", is_extended_id=False),
        can.Message(timestamp=1.0, arbitration_id=0x181, data=b"\x00" * 8, is_extended_id=True),
        can.Message(timestamp=1.0, arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(timestamp=1.0, is_error_frame=True),
        can.Message(timestamp=float("nan"), arbitration_id=0x181, data=b"\x00" * 8, is_extended_id=False),
        can.Message(timestamp=1.0, arbitration_id=0x701, data=b"\x42", is_extended_id=False),
    ]
    assert _run(dec, bad) == []
    assert dict(dec.counters.rejects) == {"unknown_id": 1, "bad_dlc": 2, "extended_id": 1, "remote_frame": 1,
                                          "error_frame": 1, "bad_timestamp": 1, "heartbeat_bad_state": 1}
