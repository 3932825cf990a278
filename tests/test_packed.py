"""The packed payload of the high-rate kinds (gateway/contract/packed.py): bytes against the
declared layout, a round trip of every packed kind through the bus, and a payload that does
not fit refused with its reason and counted by the estimator."""
from __future__ import annotations

import json
import math
import struct
import time

import pytest
import zenoh

from gateway.contract.schema import (KINDS, DelayedVehicleState, DepthSample, MotionPakSample, SchemaError,
                                     ThrustSample, VehicleState)


def _mp(**over) -> MotionPakSample:
    d = dict(t_s=1734567890.123456, seq=201, rate_body_rad_s=[0.01, -0.25, 3.5],
             specific_force_body_m_s2=None, temperature_c=-3.25, vref_v=2.5,
             gyro_clipped=[False, True, False], accel_clipped=[True, False, True], valid=True, partial=True)
    d.update(over)
    return MotionPakSample(**d)


def _state(cls=VehicleState, **over):
    d = dict(t_s=12.5, position_ned_m=[1.0, -2.0, 30.5], quaternion_wxyz=[0.5, -0.5, 0.5, 0.5],
             euler_rad=[0.1, -0.2, -3.0], velocity_body_m_s=[0.7, 0.0, -0.01], rate_body_rad_s=[1e-3, 2e-3, -3e-3],
             temperature_c=19.0, sd_position_m=[0.5, 0.6, 0.01], sd_euler_rad=[0.01, 0.02, 0.05],
             sd_velocity_body_m_s=[0.03] * 3, sd_rate_body_rad_s=[1e-4] * 3, mode="kinematic",
             gyro_bias_rad_s=[1e-5, -2e-5, 3e-5], accel_bias_m_s2=[0.01, 0.02, -0.03], valid=False,
             invalid_reason="depth 1e+03 m outside the transducer's range °")
    d.update(over)
    return cls(**d)


def test_motionpak_bytes_are_the_declared_layout():
    m = _mp()
    # t_s, seq, p q r, fx fy fz (absent: zeros), temperature, vref; then the flags:
    # bit 0 rates present, 1 force present (no), 2 temperature, 3 vref, 4-6 gyro clipped,
    # 7-9 accel clipped, 10 valid, 11 partial, 12 restart
    flags = 0b0_1_1_101_010_1_1_0_1
    want = struct.pack("<dq3d3dddI", 1734567890.123456, 201, 0.01, -0.25, 3.5, 0.0, 0.0, 0.0, -3.25, 2.5, flags)
    assert m.to_wire() == want and len(want) == 84
    assert MotionPakSample.wire_encoding() == "application/octet-stream;kambara.MotionPakSample/1"
    assert MotionPakSample.from_bytes(want, MotionPakSample.wire_encoding()) == m


def test_state_bytes_are_the_declared_layout_texts_last():
    s = _state(valid=True, invalid_reason="", mode="model")
    numbers = [s.t_s, *s.position_ned_m, *s.quaternion_wxyz, *s.euler_rad, *s.velocity_body_m_s,
               *s.rate_body_rad_s, s.temperature_c, *s.sd_position_m, *s.sd_euler_rad, *s.sd_velocity_body_m_s,
               *s.sd_rate_body_rad_s, *s.gyro_bias_rad_s, *s.accel_bias_m_s2]
    want = struct.pack("<36dI", *numbers, 1) + struct.pack("<H", 5) + b"model" + struct.pack("<H", 0)
    assert s.to_wire() == want and len(want) == 36 * 8 + 4 + 2 + 5 + 2


@pytest.mark.parametrize("msg", [
    _mp(), _mp(rate_body_rad_s=None, specific_force_body_m_s2=[9.81, -1e-300, 1e300], temperature_c=None,
               vref_v=None, valid=False, partial=False, restart=True, seq=0),
    DepthSample(t_s=3.0, seq=19, depth_m=-0.125, pressure_pa=101325.0, excitation_v=10.0, valid=True, clipped=True),
    ThrustSample(t_s=4.0, seq=2**40, demand_pct=[-100, -1, 0, 1, 100], force_n=[-12.5, 0.0, 0.0, 1e-9, 49.0],
                 enabled=False, emergency_stop=True),
    _state(), _state(DelayedVehicleState, mode="model", invalid_reason="", valid=True)],
    ids=lambda m: type(m).__name__)
def test_every_packed_kind_round_trips_through_the_bus_bit_for_bit(zenoh_pair, msg):
    sub_bus, pub_bus, _ = zenoh_pair
    kind = type(msg)
    got, encodings = [], []
    sub_bus.subscribe(kind, got.append)
    sub_bus.subscribe_any(kind.KEY, lambda key, m, sample: encodings.append(str(sample.encoding)))
    time.sleep(0.3)
    pub_bus.publish(msg)
    deadline = time.monotonic() + 5
    while (not got or not encodings) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert got == [msg] and encodings == [kind.packed_encoding()]
    # the same values as the JSON form, to the bit (the recorder's transcoding relies on it)
    assert got[0].to_bytes() == msg.to_bytes()
    assert kind.from_bytes(msg.to_bytes(), kind.encoding()) == msg


def test_the_packed_kinds_are_the_high_rate_ones():
    assert {k.__name__ for k in KINDS.values() if k.PACKED} == {
        "MotionPakSample", "DepthSample", "ThrustSample", "VehicleState", "DelayedVehicleState"}


def test_a_payload_that_does_not_fit_is_refused_with_its_reason():
    enc = MotionPakSample.packed_encoding()
    good = _mp().to_wire()
    nan = bytearray(good)
    struct.pack_into("<d", nan, 16, math.nan)            # rate p
    inf_t = bytearray(good)
    struct.pack_into("<d", inf_t, 0, math.inf)            # t_s
    high_bit = bytearray(good)
    struct.pack_into("<I", high_bit, 80, 1 << 13)         # a flag beyond the layout's 13
    for payload, reason, text in [(good[:-1], "binary", "83 bytes"), (good + b"\0", "binary", "after the last field"),
                                  (bytes(nan), "non_finite", "rate_body_rad_s"), (bytes(inf_t), "non_finite", "t_s"),
                                  (bytes(high_bit), "binary", "flag bits"), (b"", "binary", "0 bytes")]:
        with pytest.raises(SchemaError, match=text) as e:
            MotionPakSample.from_bytes(payload, enc)
        assert e.value.reason == reason
    s = _state().to_wire()
    for payload, text in [(s[:-3], "cut short"), (s[:292], "ends before field mode"),
                          (s[:294] + b"\xff" + s[295:], "not UTF-8")]:
        with pytest.raises(SchemaError, match=text) as e:
            VehicleState.from_bytes(payload, VehicleState.packed_encoding())
        assert e.value.reason == "binary"
    # another version's packed encoding: refused by version, not misread
    with pytest.raises(SchemaError, match="version 2 received") as e:
        MotionPakSample.from_bytes(good, "application/octet-stream;kambara.MotionPakSample/2")
    assert e.value.reason == "version"


def test_a_message_that_cannot_be_packed_is_not_sent():
    with pytest.raises(ValueError, match=r"non-finite value in a message \(MotionPakSample.vref_v\)"):
        _mp(vref_v=math.inf).to_wire()
    with pytest.raises(ValueError, match="2 values, the layout has 3"):
        _mp(rate_body_rad_s=[0.0, 0.0]).to_wire()
    with pytest.raises(ValueError, match="not a number"):
        _mp(temperature_c="warm").to_wire()


def test_the_estimator_counts_a_bad_packed_payload_and_takes_the_good(cfg, zenoh_pair):
    from gateway.services.estimator_service import EstimatorService
    sub_bus, pub_bus, _ = zenoh_pair
    svc = EstimatorService(cfg, sub_bus)
    svc.subscribe()
    time.sleep(0.3)
    key, enc = f"{pub_bus.prefix}/{MotionPakSample.KEY}", zenoh.Encoding(MotionPakSample.packed_encoding())
    good = _mp(t_s=time.time(), specific_force_body_m_s2=[0.0, 0.0, -9.8], partial=False)
    for _ in range(4):
        pub_bus.session.put(key, good.to_wire()[:40], encoding=enc)
    pub_bus.session.put(key, json.dumps(good.to_dict()).encode(), encoding=zenoh.Encoding(MotionPakSample.encoding()))
    pub_bus.publish(good)
    deadline = time.monotonic() + 5
    while svc.inbox.qsize() < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert svc.rejections.counts == {"motionpak/binary": 4}
    assert [svc.inbox.get_nowait(), svc.inbox.get_nowait()] == [good, good]   # JSON and packed alike
