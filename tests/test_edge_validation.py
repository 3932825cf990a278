"""Hostile samples at the estimator service's edge: well-formed JSON with the wrong types,
implausible physics, a far-future stamp. Each is refused and counted by reason; none stops
the state, resets the filter or turns a sensor off."""
from __future__ import annotations

import dataclasses
import json
import time

import pytest
import zenoh

from gateway.services import estimator_service
from estimator_thread import on_service_clock, start_service
from gateway.contract.schema import (DelayedVehicleState, DepthSample, MotionPakSample,
                                     SchemaError, Tcm2Sample, ThrustSample, VehicleState)
from gateway.services.validation import Limits, implausible, stale_or_future
from tools.replay import decode_events
from tools.sim.run import simulate


def _raw(bus, kind, d: dict) -> None:
    """A payload as a foreign publisher would put it: any JSON, the kind's encoding."""
    bus.session.put(f"{bus.prefix}/{kind.KEY}", json.dumps(d).encode(), encoding=zenoh.Encoding(kind.encoding()))


def test_schema_checks_types_shapes_and_finite_numbers():
    good = ThrustSample(t_s=1.0, seq=1, demand_pct=[0] * 5, force_n=[0.0] * 5, enabled=True, emergency_stop=False)
    assert ThrustSample.from_bytes(good.to_bytes()) == good
    cases = [({"force_n": None, "enabled": "yes"}, "type"), ({"enabled": "yes"}, "type"),
             ({"force_n": [1.0, 2.0]}, "shape"), ({"seq": 1.5}, "type"), ({"t_s": True}, "type"),
             ({"demand_pct": [0, 0, 0, 0, True]}, "type")]
    for change, reason in cases:
        with pytest.raises(SchemaError) as e:
            ThrustSample.from_bytes(json.dumps(good.to_dict() | change).encode())
        assert e.value.reason == reason, change
    depth = b'{"t_s":1.0,"seq":1,"depth_m":null,"pressure_pa":1.0,"excitation_v":5.0,"valid":true}'
    with pytest.raises(SchemaError, match="depth_m") as e:
        DepthSample.from_bytes(depth)
    assert e.value.reason == "type"
    with pytest.raises(SchemaError) as e:       # 1e999 reads as inf
        DepthSample.from_bytes(depth.replace(b"null", b"1e999"))
    assert e.value.reason == "non_finite"
    with pytest.raises(SchemaError) as e:
        DepthSample.from_bytes(b"[1, 2]")
    assert e.value.reason == "json"


def test_a_peer_of_another_release_is_refused_by_version_not_misread(zenoh_pair):
    """A VehicleState of version 2 (angles in degrees) from an older peer: refused with the
    reason ``version`` and both versions named; nothing reaches the callback, whose fields would
    otherwise read 10 (degrees) as 10 rad."""
    import math
    import threading

    from gateway.services.surface import StatusModel
    sub_bus, pub_bus, _ = zenoh_pair
    old = {"t_s": 1.0, "position_ned_m": [0.0, 0.0, 1.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0],
           "euler_deg": [10.0, -20.0, 250.0], "velocity_body_m_s": [0.0] * 3, "rate_body_rad_s": [0.0] * 3,
           "temperature_c": 20.0, "sd_position_m": [0.1] * 3, "sd_euler_deg": [0.5] * 3,
           "sd_velocity_body_m_s": [0.01] * 3, "sd_rate_body_rad_s": [0.001] * 3}
    got, errors, done = [], [], threading.Event()
    sub_bus.subscribe(VehicleState, got.append, on_error=lambda key, e: (errors.append(e), done.set()))
    status = StatusModel(sub_bus.prefix)
    sub_bus.subscribe_any("state", status.on_sample)
    time.sleep(0.3)
    for _ in range(3):
        pub_bus.session.put(f"{pub_bus.prefix}/state", json.dumps(old).encode(),
                            encoding=zenoh.Encoding("application/json;kambara.VehicleState/2"))
    assert done.wait(5.0)
    time.sleep(0.3)
    assert got == [] and len(errors) == 3
    assert {e.reason for e in errors} == {"version"}
    assert "VehicleState version 2 received, this build reads version 3" in str(errors[0])
    assert "state: 3 x kambara.VehicleState/2 (this build reads kambara.VehicleState/3)" in status.render()
    # the same payload recorded is another matter: read in this version's units (radians)
    st = VehicleState.from_recorded(json.dumps(old).encode(), 2)
    assert st.euler_rad == pytest.approx([math.radians(10.0), math.radians(-20.0), math.radians(-110.0)])
    assert st.sd_euler_rad == pytest.approx([math.radians(0.5)] * 3)
    with pytest.raises(SchemaError, match="version 1 recorded, this build reads version 3 and 2") as e:
        VehicleState.from_recorded(json.dumps(old).encode(), 1)
    assert e.value.reason == "version"


def test_limits_follow_the_configuration(cfg):
    lim = Limits.from_config(cfg)
    # thrusters: 40 N forward, 30 N reverse; transducer 5 bar in fresh water (51 m);
    # MotionPak +/-5 V at 25 mV/(deg/s) (3.49 rad/s) and 1.25 V/g (39.2 m/s^2); margin 1.25
    assert (lim.thrust_min_n, lim.thrust_max_n) == (-37.5, 50.0)
    assert 63 < lim.depth_max_m < 65 and -3 < lim.depth_min_m < -2
    assert lim.rate_max_rad_s == pytest.approx(1.25 * 5.0 / 1.4323944878270580)
    assert lim.specific_force_max_m_s2 == pytest.approx(1.25 * 4 * 9.80665)
    thrust = ThrustSample(t_s=0.0, seq=0, demand_pct=[100, 0, 0, 0, -100], force_n=[40.0, 0, 0, 0, -30.0],
                          enabled=True, emergency_stop=False)
    assert implausible(thrust, lim) is None
    assert implausible(dataclasses.replace(thrust, force_n=[1e9, 0, 0, 0, 0]), lim) == "thrust_range"
    assert implausible(dataclasses.replace(thrust, force_n=[1000.0, 0, 0, 0, 0]), lim) == "thrust_range"
    depth = DepthSample(t_s=0.0, seq=0, depth_m=51.0, pressure_pa=5e5, excitation_v=5.0, valid=True)
    assert implausible(depth, lim) is None
    assert implausible(dataclasses.replace(depth, depth_m=1e6), lim) == "depth_range"
    assert implausible(dataclasses.replace(depth, depth_m=-1e6), lim) == "depth_range"
    mp = MotionPakSample(t_s=0.0, seq=0, rate_body_rad_s=[3.4, 0, 0], specific_force_body_m_s2=[0, 0, -39.0],
                         temperature_c=20.0, vref_v=2.5, gyro_clipped=[False] * 3, accel_clipped=[False] * 3,
                         valid=True, partial=False)
    assert implausible(mp, lim) is None
    assert implausible(dataclasses.replace(mp, rate_body_rad_s=[0, 50.0, 0]), lim) == "rate_range"
    assert implausible(dataclasses.replace(mp, specific_force_body_m_s2=[0, 0, -1e3]), lim) == "specific_force_range"
    tcm2 = Tcm2Sample(t_s=0.0, heading_mag_rad=6.2, pitch_rad=-0.8, roll_rad=0.8, field_body_ut=[20.0, 0.0, 40.0],
                      temperature_c=20.0)
    assert implausible(tcm2, lim) is None
    assert implausible(dataclasses.replace(tcm2, heading_mag_rad=359.0), lim) == "heading_range"   # degrees
    assert implausible(dataclasses.replace(tcm2, pitch_rad=45.0), lim) == "tilt_range"
    assert implausible(dataclasses.replace(tcm2, roll_rad=-3.2), lim) == "tilt_range"
    assert stale_or_future(100.0, 100.0, lim) is None
    assert stale_or_future(100.0 + 1e6, 100.0, lim) == "time_future"
    assert stale_or_future(100.0 - 1e6, 100.0, lim) == "time_past"


def test_hostile_samples_are_refused_and_the_state_keeps_flowing(cfg, zenoh_pair):
    """The three ways in which a well-formed sample could stop or poison the state: a null
    thrust and depth (NaN: 100 resets a second, for good), implausible thrust and depth
    (fused, published as valid), one MotionPak sample far in the future (every TCM2 word
    after it late)."""
    svc_bus, drv_bus, _ = zenoh_pair
    samples = decode_events(cfg, simulate("survey", seed=8, duration_s=6.0).events)
    states, health, stop, th = start_service(cfg, svc_bus, drv_bus)
    # paced at real time, not test_ekf_service's 2x: the reorder window's 0.1 s is then 0.1 s of
    # wall clock too, so a stall of the loaded test machine does not make the TCM2 words late
    samples = on_service_clock(samples, speedup=1.0)
    wall0, t0 = time.monotonic(), samples[0].t_s
    thrust = next(s for s in samples if isinstance(s, ThrustSample))
    depth = next(s for s in samples if isinstance(s, DepthSample))
    mp = next(s for s in samples if isinstance(s, MotionPakSample))
    injected = False
    t_future = None
    for s in samples:
        lag = (s.t_s - t0) - (time.monotonic() - wall0)
        if lag > 0:
            time.sleep(lag)
        drv_bus.publish(s)
        if not injected and s.t_s > t0 + 2.0:
            injected = True
            _raw(drv_bus, ThrustSample, thrust.to_dict() | {"t_s": s.t_s, "force_n": None, "enabled": "yes"})
            _raw(drv_bus, DepthSample, depth.to_dict() | {"t_s": s.t_s, "depth_m": None})
            for k in range(200):
                drv_bus.publish(dataclasses.replace(thrust, t_s=s.t_s, force_n=[1e9] * 5))
            for k in range(20):
                drv_bus.publish(dataclasses.replace(thrust, t_s=s.t_s, force_n=[1000.0, 0.0, 0.0, 0.0, 0.0]))
            drv_bus.publish(dataclasses.replace(depth, t_s=s.t_s, depth_m=1e6))
            drv_bus.publish(dataclasses.replace(depth, t_s=s.t_s, depth_m=-1e6))
            drv_bus.publish(dataclasses.replace(mp, t_s=time.time() + 1e6))
            t_future = s.t_s
    n_imu = sum(isinstance(s, MotionPakSample) for s in samples)
    n_tcm2_after = sum(isinstance(s, Tcm2Sample) and s.t_s > t_future + 0.2 for s in samples)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and len(states) < n_imu - 20:
        time.sleep(0.1)
    time.sleep(1.2)     # one more health report, with every count
    stop.set()
    th.join(timeout=5.0)
    h = health[-1]
    assert h.resets == 0 and h.invalid_states == 0 and h.quarantined == []
    assert n_imu - 20 <= len(states) <= n_imu and all(st.valid for st in states)
    assert states[-1].t_s > samples[-1].t_s - 0.3     # the state reached the end of the run
    assert max(abs(v) for st in states for v in st.velocity_body_m_s) < 3.0
    # the TCM2 kept being fused after the far-future sample (not dropped as late)
    svc_tcm2 = h.fused.get("magnetometer", 0)
    assert h.late_dropped <= 3 and svc_tcm2 >= n_tcm2_after
    assert h.input_rejected == {"thrust/type": 1, "depth/type": 1, "thrust/thrust_range": 220,
                                "depth/depth_range": 2, "motionpak/time_future": 1}


class _Bus:
    def __init__(self):
        self.msgs = []

    def publish(self, msg, **names):
        self.msgs.append(msg)


def _service(cfg, duration_s=3.0):
    """A service on a recording bus, its clock the samples' time, fed a run at rest."""
    samples = decode_events(cfg, simulate("survey", seed=8, duration_s=duration_s).events)
    clock = [samples[0].t_s]
    svc = estimator_service.EstimatorService(cfg, _Bus(), clock=lambda: clock[0])
    for s in samples:
        clock[0] = max(clock[0], s.t_s)
        svc.receive(s)
        while not svc.inbox.empty():
            svc.handle(svc.inbox.get())
    return svc, samples, clock


@pytest.mark.parametrize("predictor", [False, True])
def test_an_implausible_state_is_published_invalid_and_the_filter_restarts(cfg, predictor):
    from gateway.services.mavlink.world import World
    cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, output_predictor=predictor))
    svc, samples, clock = _service(cfg)
    assert svc.published > 200 and svc.est.counts.resets == 0
    mp = [s for s in samples if isinstance(s, MotionPakSample)]
    svc.est.ekf.xn[0] = 1e9           # what 1e9 N of thrust did: a surge of 1e9 m/s
    n = len(svc.bus.msgs)
    for k in range(1, 100):
        s = dataclasses.replace(mp[-1], t_s=mp[-1].t_s + 0.01 * k, seq=(mp[-1].seq + k) % 256)
        clock[0] = s.t_s
        svc.receive(s)
        svc.handle(svc.inbox.get())
    out = [m for m in svc.bus.msgs[n:] if isinstance(m, VehicleState)]
    if predictor:   # predictions from before the corrupt state was fused come first
        out = out[next(k for k, m in enumerate(out) if not m.valid):]
        assert any(isinstance(m, DelayedVehicleState) and not m.valid for m in svc.bus.msgs[n:])
    assert not out[0].valid and "speed" in out[0].invalid_reason
    assert svc.est.counts.resets == 1 and svc.invalid_states == 1
    assert len(out) >= 80 and all(m.valid for m in out[1:])    # restarted from the next conversion
    assert max(abs(v) for m in out[1:] for v in m.velocity_body_m_s) < 1.0
    # the bridge: the invalid state is not navigated on, and the GCS is told
    w = World(cfg, wall_clock=lambda: out[0].t_s)
    w.on_state(out[0], now=1.0)
    assert not w.state_fresh(1.0) and any("state invalid: speed" in t for _, t in w.events)
    w.wall_clock = lambda: out[1].t_s
    w.on_state(out[1], now=1.1)
    assert w.state_fresh(1.1) and any("valid again" in t for _, t in w.events)


def test_a_reset_storm_quarantines_the_aiding_inputs_one_at_a_time(cfg):
    svc, samples, clock = _service(cfg, duration_s=1.0)
    v = cfg.validation
    for _ in range(v.reset_storm_n):
        svc.est.reset("test storm")
        svc._check_resets()
    assert list(svc.quarantine) == [ThrustSample]
    thrust = next(s for s in samples if isinstance(s, ThrustSample))
    svc.receive(dataclasses.replace(thrust, t_s=clock[0]))
    assert svc.inbox.empty() and svc.rejections.counts["thrust/quarantined"] == 1
    for _ in range(v.reset_storm_n):
        svc.est.reset("test storm")
        svc._check_resets()
    assert list(svc.quarantine) == [ThrustSample, DepthSample]
    svc.publish_health()
    h = svc.bus.msgs[-1]
    assert h.quarantined == ["depth", "thrust"] and h.resets == 2 * v.reset_storm_n
    # resets spread wider than the window are no storm
    for _ in range(v.reset_storm_n):
        clock[0] += v.reset_storm_window_s
        svc.est.reset("now and then")
        svc._check_resets()
    assert Tcm2Sample not in svc.quarantine
    clock[0] += v.quarantine_s
    svc._check_resets()
    assert svc.quarantine == {}
    svc.receive(dataclasses.replace(thrust, t_s=clock[0]))
    assert not svc.inbox.empty()


def test_reset_and_rejection_warnings_are_rate_limited(cfg, caplog):
    """A reset or a refusal at the IMU rate is a counter each, not a log line each."""
    import logging

    from ekf.estimator import Estimator
    svc, samples, clock = _service(cfg, duration_s=0.5)
    caplog.set_level(logging.WARNING)
    caplog.clear()
    est = Estimator(cfg, on_state=lambda row: None)
    for _ in range(300):
        est.reset("test")
        svc.receive(dataclasses.replace(samples[-1], t_s=clock[0] + 1e6))
    time.sleep(1.05)
    est.reset("test")
    assert est.counts.resets == 301 and svc.rejections.total() == 300
    texts = [r.getMessage() for r in caplog.records]
    assert len(texts) == 3, texts      # the first reset, the first refusal, the reset a second on
    assert texts.count("estimator reset: test") == 1
    assert "estimator reset: test (299 more since the last report)" in texts
    assert sum("time_future" in t for t in texts) == 1
