"""MAVLink bridge pieces without sockets: mapping, scheduling, parameters, signing keys, FTP."""
from __future__ import annotations

import dataclasses
import math
import struct
import tomllib

import numpy as np
import pytest

from gateway.contract.config import ConfigError, load_config
from gateway.services.mavlink import mavlink as mav
from gateway.services.mavlink.commands import CAPABILITIES, Protocol
from gateway.services.mavlink.links import EndpointError, parse_endpoint
from gateway.services.mavlink.params import DEFS, Params, get_key, key_range, with_key
from gateway.services.mavlink.signing import Security, load_key
from gateway.services.mavlink.telemetry import SPECS, Scheduler, Telemetry, ned_to_lat_lon
from gateway.services.mavlink.world import World
from tools.state_source import StateSource, Trajectory


def _cfg(tmp_path, **m):
    cfg = load_config()
    m.setdefault("params_file", str(tmp_path / "p.toml"))
    return cfg.replace(mavlink=dataclasses.replace(cfg.mavlink, **m))


def test_endpoints_parse_and_refuse():
    assert parse_endpoint("udpout:127.0.0.1:14550") == ("udpout", "127.0.0.1", 14550)
    assert parse_endpoint("tcpin:0.0.0.0:5760") == ("tcpin", "0.0.0.0", 5760)
    assert parse_endpoint("serial:/dev/ttyUSB0:115200") == ("serial", "/dev/ttyUSB0", 115200)
    assert parse_endpoint("serial:/dev/ttyUSB0") == ("serial", "/dev/ttyUSB0", 57600)
    for bad in ("udp:1.2.3.4:5", "udpout:1.2.3.4", "udpin:host:0", "udpout:h:99999", "serial:"):
        with pytest.raises(EndpointError):
            parse_endpoint(bad)


def test_ned_offset_to_lat_lon_against_wgs84_radii():
    lat0, lon0 = -35.2809, 149.13
    lat, lon = ned_to_lat_lon(lat0, lon0, 1000.0, 0.0)
    # One arc-minute of latitude is about 1849 m at 35 S: 1 km north is 0.5408'.
    assert (lat - lat0) * 60 == pytest.approx(1000.0 / 1849.1, rel=2e-3)
    lat, lon = ned_to_lat_lon(lat0, lon0, 0.0, 1000.0)
    assert lat == lat0
    assert (lon - lon0) * 60 == pytest.approx(1000.0 / (1855.3 * math.cos(math.radians(lat0))), rel=2e-3)


def test_telemetry_is_the_state(tmp_path):
    cfg = _cfg(tmp_path)
    w = World(cfg)
    tel = Telemetry(cfg, w, boot_s=0.0)
    src = StateSource(cfg, bus=None, trajectory=Trajectory())
    st = src.state(37.0)
    w.wall_clock = lambda: st.t_s               # the state is current by its sensor time
    assert tel.attitude(1.0) is None            # nothing before a state
    w.on_state(st, now=1.0)
    a = tel.attitude(1.0)
    assert [a.roll, a.pitch] == pytest.approx(st.euler_rad[:2])
    assert math.remainder(a.yaw - st.euler_rad[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-7)
    assert [a.rollspeed, a.pitchspeed, a.yawspeed] == pytest.approx(st.rate_body_rad_s)
    q = tel.attitude_quaternion(1.0)
    assert [q.q1, q.q2, q.q3, q.q4] == pytest.approx(st.quaternion_wxyz)
    g = tel.global_position_int(1.0)
    depth = st.position_ned_m[2]
    assert g.relative_alt == round(-depth * 1000)
    assert g.alt == round((cfg.site.altitude_m - depth) * 1000)
    lat, lon = ned_to_lat_lon(cfg.site.latitude_deg, cfg.site.longitude_deg, *st.position_ned_m[:2])
    assert (g.lat, g.lon) == (round(lat * 1e7), round(lon * 1e7))
    lp = tel.local_position_ned(1.0)
    k = Trajectory().at(37.0)
    assert [lp.x, lp.y, lp.z] == pytest.approx(st.position_ned_m)
    assert [lp.vx, lp.vy, lp.vz] == pytest.approx(k["v_ned"].tolist(), abs=1e-9)
    hud = tel.vfr_hud(1.0)
    assert hud.climb == pytest.approx(-k["v_ned"][2])
    assert hud.heading == round(math.degrees(st.euler_rad[2]) % 360) % 360
    od = tel.odometry(1.0)
    assert od.pose_covariance[0] == pytest.approx(st.sd_position_m[0] ** 2)
    assert od.pose_covariance[20] == pytest.approx(st.sd_euler_rad[2] ** 2)
    assert od.velocity_covariance[6] == pytest.approx(st.sd_velocity_body_m_s[1] ** 2)
    assert od.frame_id == mav.MAV_FRAME_LOCAL_NED and od.child_frame_id == mav.MAV_FRAME_BODY_FRD
    # stale state: not forwarded
    assert tel.attitude(1.0 + cfg.mavlink.state_timeout_s + 0.01) is None


def _on_the_wire(msg):
    """A message as a ground station reads it: packed (float32 fields) and decoded."""
    msg.pack(mav.MAVLink(None, 1, 1))
    return mav.MAVLink(None).decode(bytearray(msg.get_msgbuf()))


def test_angles_on_the_wire_pinned_to_a_state_in_si(tmp_path):
    """The estimator's row (SI) through the VehicleState message on the bus to MAVLink, against
    numbers worked by hand: roll 10 deg, pitch -20 deg, true heading 250 deg (yaw -110 deg),
    their sds 0.5, 0.25, 2 deg. A degree/radian slip anywhere on the way is off by 57x."""
    from ekf.estimator import state_message
    from ekf.kernels import layout as lay
    from ekf.quat import quat_from_euler
    from gateway.contract.schema import VehicleState
    cfg = _cfg(tmp_path)
    w = World(cfg)
    tel = Telemetry(cfg, w, boot_s=0.0)
    roll, pitch, yaw = math.radians(10.0), math.radians(-20.0), math.radians(-110.0)
    row = np.zeros(lay.ROW_SIZE)
    row[lay.ROW_T] = 1234.5
    row[lay.ROW["position"].slice] = [3.0, -4.0, 12.5]
    row[lay.ROW["quaternion"].slice] = quat_from_euler(roll, pitch, yaw)
    row[lay.ROW["euler"].slice] = [roll, pitch, yaw]
    row[lay.ROW["velocity"].slice] = [0.6, 0.1, -0.05]
    row[lay.ROW["rate"].slice] = [0.05, -0.02, 0.1]
    row[lay.ROW_TEMPERATURE] = 18.0
    row[lay.ROW["sd_position"].slice] = [0.3, 0.4, 0.02]
    row[lay.ROW["sd_euler"].slice] = [math.radians(0.5), math.radians(0.25), math.radians(2.0)]
    row[lay.ROW["sd_velocity"].slice] = [0.05, 0.06, 0.01]
    sent = state_message(row, [0.001, 0.002, 0.003], "model", [0.0] * 3, [0.0] * 3)
    st = VehicleState.from_bytes(sent.to_wire(), VehicleState.wire_encoding())   # as the bus carries it
    assert st.euler_rad == pytest.approx([0.17453292520, -0.34906585040, -1.91986217719], abs=1e-10)
    w.wall_clock = lambda: st.t_s
    w.on_state(st, now=1.0)
    a = _on_the_wire(tel.attitude(1.0))
    assert (a.roll, a.pitch, a.yaw) == pytest.approx((0.17453292, -0.34906585, -1.91986218), abs=1e-7)
    assert (a.rollspeed, a.pitchspeed, a.yawspeed) == pytest.approx((0.05, -0.02, 0.1), abs=1e-7)
    od = _on_the_wire(tel.odometry(1.0))
    # pose covariance: the upper triangle of 6x6 row by row, the diagonal at 0, 6, 11, 15, 18, 20
    assert [od.pose_covariance[k] for k in (0, 6, 11)] == pytest.approx([0.09, 0.16, 0.0004], rel=1e-6)
    assert [od.pose_covariance[k] for k in (15, 18, 20)] == \
        pytest.approx([7.615435e-05, 1.903859e-05, 1.218470e-03], rel=1e-6)   # (0.5 deg)^2, (0.25 deg)^2, (2 deg)^2
    assert [od.q[0], od.q[1], od.q[2], od.q[3]] == pytest.approx(quat_from_euler(roll, pitch, yaw), abs=1e-7)
    assert [od.rollspeed, od.pitchspeed, od.yawspeed] == pytest.approx([0.05, -0.02, 0.1], abs=1e-7)
    assert _on_the_wire(tel.global_position_int(1.0)).hdg == 25000   # centidegrees 0..35999
    assert _on_the_wire(tel.vfr_hud(1.0)).heading == 250             # degrees 0..359


def test_time_fields_are_the_state_sensor_time_not_the_sending_time(tmp_path):
    """time_boot_ms of the state's messages is its sensor time on the vehicle's clock (less the
    bridge's boot), ODOMETRY's time_usec the sensor time in Unix us: sent 0.3 s later, they
    still say when the state was."""
    import time as _time
    cfg = _cfg(tmp_path)
    w = World(cfg)
    boot = _time.monotonic() - 50.0       # the bridge booted 50 s ago
    tel = Telemetry(cfg, w, boot_s=boot)
    st = StateSource(cfg, bus=None, trajectory=Trajectory()).state(37.0)
    st = dataclasses.replace(st, t_s=_time.time() - 0.3)   # a state 0.3 s old
    w.wall_clock = lambda: st.t_s
    w.on_state(st, now=_time.monotonic())
    now = _time.monotonic()
    sensor_ms = (st.t_s - tel.boot_wall_s) * 1000.0
    assert abs(sensor_ms - (50.0 - 0.3) * 1000.0) < 20.0
    for m in (tel.attitude(now), tel.attitude_quaternion(now), tel.local_position_ned(now),
              tel.global_position_int(now)):
        assert abs(m.time_boot_ms - sensor_ms) <= 1.0, m.get_type()
        assert tel.boot_ms(now) - m.time_boot_ms >= 290       # not the time of sending
    assert tel.odometry(now).time_usec == int(st.t_s * 1e6)


def test_sys_status_bits_follow_samples_and_silence(tmp_path):
    cfg = _cfg(tmp_path)
    w = World(cfg)
    tel = Telemetry(cfg, w, boot_s=0.0)
    b = mav
    gyro, accel, mag, press, ahrs = (b.MAV_SYS_STATUS_SENSOR_3D_GYRO, b.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                                     b.MAV_SYS_STATUS_SENSOR_3D_MAG, b.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
                                     b.MAV_SYS_STATUS_AHRS)
    allbits = gyro | accel | mag | press | ahrs
    fence = b.MAV_SYS_STATUS_GEOFENCE      # no fence, never breached: healthy as ArduPilot says it
    present, enabled, health = tel.sensor_bits(0.0)
    assert present == allbits and enabled == 0 and health == fence
    bus = _Recorder()
    src = StateSource(cfg, bus)
    src.publish_at(0.0)
    for m in bus.msgs:
        (w.on_state if m.KIND == "state" else w.on_estimator if m.KIND == "estimator_health"
         else w.on_driver if m.KIND == "driver_health" else w.on_sample)(m, 0.0)
    present, enabled, health = tel.sensor_bits(0.1)
    assert (present, enabled, health) == (allbits, allbits, allbits | fence)
    # the depth transducer goes silent: lost after sensor_lost_s, a STATUSTEXT-worthy event
    later = cfg.estimator.sensor_lost_s + 0.5
    for m in bus.msgs:
        if m.KIND in ("motionpak", "tcm2", "state"):
            (w.on_state if m.KIND == "state" else w.on_sample)(m, later)
    w.check(later)
    _, enabled, health = tel.sensor_bits(later)
    assert health & press == 0 and health & gyro and health & mag
    assert any("Sensor lost: depth" in t for _, t in w.events)
    w.on_sample(next(m for m in bus.msgs if m.KIND == "depth"), later + 0.1)
    assert any("Sensor back: depth" in t for _, t in w.events)
    assert tel.sensor_bits(later + 0.1)[2] & press


class _Recorder:
    def __init__(self):
        self.msgs = []

    def publish(self, msg, **names):
        self.msgs.append(msg)


def test_scheduler_rates_groups_and_overrides(tmp_path):
    cfg = _cfg(tmp_path)
    s = Scheduler(cfg)
    att = mav.MAVLINK_MSG_ID_ATTITUDE
    assert s.interval_s(att) == pytest.approx(1 / cfg.mavlink.attitude_rate_hz)
    assert s.interval_s(mav.MAVLINK_MSG_ID_HOME_POSITION) is None       # only when asked
    # states at 100 Hz with jitter: ATTITUDE keeps its 10 Hz average
    rng = np.random.default_rng(1)
    t, sent = 0.0, 0
    for _ in range(1000):
        t += 0.01 + rng.uniform(-0.002, 0.002)
        sent += s.due(att, t)
    assert sent / t == pytest.approx(10.0, rel=0.02)
    s.set_group_rate(mav.MAV_DATA_STREAM_EXTRA1, 20)
    assert s.interval_s(att) == pytest.approx(0.05)
    assert s.interval_s(mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION) == pytest.approx(0.05)
    assert s.set_interval(att, 250_000) and s.interval_s(att) == pytest.approx(0.25)
    assert s.set_interval(att, -1) and s.interval_s(att) is None
    assert s.set_interval(att, 0) and s.interval_s(att) == pytest.approx(0.05)
    assert not s.set_interval(9999, 1000)
    s.set_group_rate(mav.MAV_DATA_STREAM_ALL, 0)
    assert all(s.interval_s(m) is None for m, sp in SPECS.items() if sp.group is not None)


def test_a_gcs_cannot_ask_for_more_than_the_configured_rate_range(tmp_path):
    # SET_MESSAGE_INTERVAL 1 us or REQUEST_DATA_STREAM 65535 Hz: held to the SR0_* range
    # (mavlink.attitude_rate_hz <= 200 Hz), not a busy loop flooding the radio.
    cfg = _cfg(tmp_path)
    s = Scheduler(cfg)
    att, hb = mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_HEARTBEAT
    hi = key_range("mavlink.attitude_rate_hz")[1]
    assert s.set_interval(att, 1) and s.interval_s(att) == pytest.approx(1 / hi)
    assert s.set_interval(hb, 1) and s.interval_s(hb) == pytest.approx(1 / key_range("mavlink.heartbeat_rate_hz")[1])
    s.set_interval(att, 0)
    s.set_group_rate(mav.MAV_DATA_STREAM_EXTRA1, 65535)
    assert s.interval_s(att) == pytest.approx(1 / hi)
    sent = sum(s.due(att, k * 1e-4) for k in range(10_000))     # a loop pass every 0.1 ms for 1 s
    assert sent == pytest.approx(hi, abs=1)


def test_params_validate_apply_persist_and_restore(tmp_path):
    cfg = _cfg(tmp_path)
    changes = []
    p = Params(cfg, publish=changes.append)
    assert len({d.name for d in DEFS}) == p.count and all(len(d.name) <= 16 for d in DEFS)
    i = p.lookup("KMB_EST_GATE_P")
    R = mav.MAV_PARAM_TYPE_REAL32
    assert p.set("KMB_EST_GATE_P", float("nan"), R, source="t") == (i, "not finite")
    assert p.set("KMB_EST_GATE_P", 0.2, R, source="t")[1].startswith("out of range")
    assert p.set("NO_SUCH_PARAM", 1.0, R, source="t") == (None, "unknown")
    assert p.set("SYSID_THISMAV", 7, mav.MAV_PARAM_TYPE_INT16, source="t")[1] == "read-only"
    assert p.set("COMPASS_OFS_X", 7, R, source="t")[1] == "read-only"
    assert p.set("SR0_EXTRA1", 2.5, R, source="t")[1] == "not an integer"
    assert p.set("SR0_EXTRA1", 40000, mav.MAV_PARAM_TYPE_INT32, source="t")[1] == "out of range [0, 200]"
    assert p.set("KMB_EST_GATE_P", 0.999, R, source="t", authorized="not_gcs") == (i, "not_gcs")
    assert p.cfg.estimator.gate_probability == cfg.estimator.gate_probability and not changes
    assert p.rejects == {"not finite": 1, "out of range [0.5, 1]": 1, "unknown": 1, "read-only": 2,
                         "not an integer": 1, "out of range [0, 200]": 1, "not_gcs": 1}
    # any param_type is cast to the stored type, as ArduPilot (MAVProxy sends REAL32 for all)
    assert p.set("SR0_EXTRA1", 5.0, R, source="t") == (p.lookup("SR0_EXTRA1"), "")
    assert p.cfg.mavlink.attitude_rate_hz == 5.0
    assert p.set("KMB_EST_GATE_P", 0.99, mav.MAV_PARAM_TYPE_INT32, source="t") == (i, "")
    assert p.cfg.estimator.gate_probability == 0.99
    changes.clear()
    # accepted: applied, announced, persisted as the float32's shortest decimal
    assert p.set("KMB_EST_GATE_P", np.float32(0.999).item(), R, source="t") == (i, "")
    assert p.cfg.estimator.gate_probability == 0.999
    assert changes[-1].key == "estimator.gate_probability" and changes[-1].value == 0.999 and changes[-1].persisted
    assert p.set("COMPASS_DEC", math.radians(10.0), R, source="t")[1] == ""
    assert p.cfg.site.declination_deg == pytest.approx(10.0, abs=1e-5)
    assert p.set("SR0_EXTRA1", 20, mav.MAV_PARAM_TYPE_INT16, source="t")[1] == ""
    raw = tomllib.loads((tmp_path / "p.toml").read_text())
    assert raw["estimator"]["gate_probability"] == 0.999 and raw["mavlink"]["attitude_rate_hz"] == 20.0
    assert raw["extends"].endswith("kambara.toml")
    # the overlay is a configuration file in its own right, and a new table restores from it
    full = load_config(tmp_path / "p.toml")
    assert full.estimator.gate_probability == 0.999 and full.mavlink.attitude_rate_hz == 20.0
    p2 = Params(cfg, publish=changes.append)
    assert p2.cfg.estimator.gate_probability == 0.999
    assert p2.value(DEFS[p2.lookup("COMPASS_DEC")]) == pytest.approx(math.radians(10.0), rel=1e-6)
    m = p2.param_value(p2.lookup("SR0_EXTRA1"))
    assert (m.param_value, m.param_type, m.param_count) == (20.0, mav.MAV_PARAM_TYPE_INT16, p2.count)


def test_every_param_round_trips_its_own_value(tmp_path):
    cfg = _cfg(tmp_path)
    p = Params(cfg)
    for d in DEFS:
        if d.readonly:
            continue
        v = np.float32(p.value(d)).item() if d.ptype == mav.MAV_PARAM_TYPE_REAL32 else p.value(d)
        idx, why = p.set(d.name, v, d.ptype, source="t")
        assert why == "", (d.name, why)
        lo, hi, _ = key_range(d.key)
        assert lo <= get_key(p.cfg, d.key) <= hi
        assert get_key(p.cfg, d.key) == pytest.approx(get_key(cfg, d.key), rel=1e-6, abs=1e-9)


def test_no_gcs_configured_is_a_read_only_bridge(tmp_path):
    cfg = _cfg(tmp_path, gcs_system_ids=())
    p = Params(cfg)
    assert p.param_value(p.lookup("SYSID_MYGCS")).param_value == 0.0
    assert len([p.param_value(i) for i in range(p.count)]) == p.count


def test_with_key_runs_the_configuration_checks(tmp_path):
    cfg = _cfg(tmp_path)
    assert with_key(cfg, "estimator.gate_probability", 0.95).estimator.gate_probability == 0.95
    with pytest.raises(ConfigError):
        with_key(cfg, "estimator.gate_probability", 2.0)


def test_signing_key_file_formats(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "k.bin").write_bytes(raw)
    (tmp_path / "k.hex").write_text(raw.hex() + "\n")
    (tmp_path / "k.bad").write_text("short")
    assert load_key(tmp_path / "k.bin") == raw == load_key(tmp_path / "k.hex")
    with pytest.raises(ConfigError):
        load_key(tmp_path / "k.bad")
    with pytest.raises(ConfigError):
        load_key(tmp_path / "missing")
    cfg = _cfg(tmp_path, signing_key_file=str(tmp_path / "k.hex"))
    assert Security(cfg.mavlink).signing
    with pytest.raises(ConfigError):
        Security(_cfg(tmp_path, gcs_system_ids=(0,)).mavlink)


def test_ftp_open_is_nak_file_not_found_and_reset_is_ack(tmp_path):
    cfg = _cfg(tmp_path)
    w = World(cfg)
    tel = Telemetry(cfg, w)
    proto = Protocol(cfg, tel, Scheduler(cfg), Params(cfg), Security(cfg.mavlink), broadcast=lambda m: None)
    enc = mav.MAVLink(None, 255, 190)
    out = []

    def ask(opcode: int, seq: int):
        hdr = struct.pack("<HBBBBBBI", seq, 0, opcode, 16, 0, 0, 0, 0) + b"@PARAM/param.pck"
        req = mav.MAVLink_file_transfer_protocol_message(0, 1, 1, list(hdr + bytes(251 - len(hdr))))
        req.pack(enc)
        msg = mav.MAVLink(None).decode(bytearray(req.get_msgbuf()))
        proto.handle(msg, out.append, "test")
        r = bytes(out[-1].payload)
        return struct.unpack_from("<HBBBBBBI", r), r[12]

    (seq, _, op, size, req_op, _, _, _), err = ask(4, 41)          # OpenFileRO
    assert (seq, op, size, req_op, err) == (42, 129, 1, 4, 10)     # NAK, FileNotFound
    assert out[-1].target_system == 255 and out[-1].target_component == 190
    (seq, _, op, size, req_op, *_), _ = ask(2, 7)                   # ResetSessions
    assert (seq, op, size, req_op) == (8, 128, 0, 2)
    assert CAPABILITIES & mav.MAV_PROTOCOL_CAPABILITY_FTP == 0
    assert CAPABILITIES & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT


def test_a_non_finite_number_on_the_bus_is_refused_at_decode():
    # Python's json reads NaN/Infinity; a NaN state must not reach the bridge's builders.
    from gateway.contract.schema import SchemaError, VehicleState
    st = StateSource(load_config(), bus=None, trajectory=Trajectory()).state(1.0)
    good = st.to_bytes()
    assert VehicleState.from_bytes(good).euler_rad == pytest.approx(st.euler_rad)
    for bad in (b"NaN", b"Infinity", b"-Infinity"):
        payload = good.replace(b'"temperature_c":', b'"temperature_c":' + bad + b',"x":', 1)
        with pytest.raises(SchemaError, match="non-finite"):
            VehicleState.from_bytes(payload)


def test_a_malformed_state_is_counted_and_the_bridge_keeps_serving(tmp_path):
    # The schema refuses a 2-element euler_rad on the bus; one made in-process (a bug
    # upstream) must still not raise out of the bridge's loop (a crash per state).
    import json

    from gateway.services.mavlink.bridge import Bridge
    from gateway.contract.schema import SchemaError, VehicleState
    cfg = _cfg(tmp_path, endpoints=(), tlog_file="")
    d = StateSource(cfg, bus=None, trajectory=Trajectory()).state(1.0).to_dict()
    d["euler_rad"] = [0.0, 0.0]
    with pytest.raises(SchemaError, match="euler_rad"):
        VehicleState.from_bytes(json.dumps(d).encode())
    bad = VehicleState(**d)
    b = Bridge(cfg)
    b.inbox.append((b.clock(), bad))
    b.step(0.0)
    assert b.counts["build_error"] >= 1
    assert b.health().rejects["build_error"] == b.counts["build_error"]
    assert b.counts["tx"] >= 1                  # HEARTBEAT and the rest still go out
    b.close()


def test_an_input_with_fields_of_the_wrong_type_is_counted_not_fatal(tmp_path):
    from gateway.services.mavlink.bridge import Bridge
    from gateway.contract.service_kinds import ServiceEvent
    cfg = _cfg(tmp_path, endpoints=(), tlog_file="")
    b = Bridge(cfg)
    sent = []
    b.statustext = lambda severity, text, now: sent.append((severity, text))
    b.inbox.append((b.clock(), ServiceEvent(0.0, "loud", "x", "started", "bad severity")))
    b.inbox.append((b.clock(), ServiceEvent(0.0, 4, "x", "started", "good one")))
    assert b.health().extra["inbox_depth"] == 2
    b.step(0.0)
    assert b.health().extra["inbox_depth"] == 0
    assert b.counts["input_error"] == 1
    assert b.health().rejects["input_error"] == 1
    assert sent == [(4, "good one")]            # the next input is still served
    b.close()


def test_depth_is_the_same_in_every_message_within_the_transducer_lever_arm(tmp_path):
    # The transducer sits r_d from the centre of mass; it started 0.6 m under water, so its raw
    # gauge pressure holds 0.6 m the surface zero removed. SCALED_PRESSURE and SCALED_PRESSURE2
    # must give the transducer's depth as fused (depth_m), GLOBAL_POSITION_INT and VFR_HUD the
    # centre of mass's: the two differ by exactly (R r_d)_z.
    from ekf.quat import quat_to_rot
    from gateway.contract.schema import DepthSample
    cfg = _cfg(tmp_path)
    w = World(cfg)
    tel = Telemetry(cfg, w, boot_s=0.0)
    st = StateSource(cfg, None, trajectory=Trajectory()).state(7.0)
    w.wall_clock = lambda: st.t_s               # the state is current by its sensor time
    w.on_state(st, 0.0)
    lever_z = float((quat_to_rot(np.asarray(st.quaternion_wxyz)) @ np.asarray(cfg.sensors.depth.position_m))[2])
    transducer_m = st.position_ned_m[2] + lever_z
    rho_g = cfg.vehicle.water_density_kg_m3 * 9.80665
    w.on_sample(DepthSample(st.t_s, 1, transducer_m, (transducer_m + 0.6) * rho_g, 5.0, True), 0.0)
    com_m = -tel.global_position_int(0.0).relative_alt / 1000.0
    assert com_m == pytest.approx(st.position_ned_m[2], abs=1e-3)
    assert cfg.site.altitude_m - tel.vfr_hud(0.0).alt == pytest.approx(com_m, abs=1e-3)
    for sp in (tel.scaled_pressure(0.0), tel.scaled_pressure2(0.0)):
        depth = sp.press_diff * 100.0 / rho_g
        assert depth == pytest.approx(transducer_m, abs=1e-4)
        assert (sp.press_abs - sp.press_diff) * 100.0 == pytest.approx(cfg.mavlink.surface_pressure_pa)
        assert depth - com_m == pytest.approx(lever_z, abs=2e-3)
    assert abs(lever_z) <= float(np.linalg.norm(cfg.sensors.depth.position_m))


def test_ekf_flags_follow_the_estimators_mode_and_compass(tmp_path):
    cfg = _cfg(tmp_path)
    w = World(cfg)
    tel = Telemetry(cfg, w, boot_s=0.0)
    assert tel.ekf_flags(0.0) == mav.EKF_UNINITIALIZED
    bus = _Recorder()
    src = StateSource(cfg, bus)
    src.publish_at(0.0)

    def feed(now):
        for m in bus.msgs:
            (w.on_state if m.KIND == "state" else w.on_estimator if m.KIND == "estimator_health"
             else w.on_driver if m.KIND == "driver_health" else w.on_sample)(m, now)
        bus.msgs.clear()
    feed(0.0)
    vert = mav.EKF_VELOCITY_VERT | mav.EKF_POS_VERT_ABS
    horiz = mav.EKF_VELOCITY_HORIZ | mav.EKF_POS_HORIZ_REL | mav.EKF_PRED_POS_HORIZ_REL
    assert tel.ekf_flags(0.1) == mav.EKF_ATTITUDE | vert | horiz                 # model mode, TCM2 in use
    src.mode = "kinematic"                                                       # no thrust: IMU-driven
    src._n = 100                                                                 # a step with health
    src.publish_at(0.01)
    feed(0.2)
    assert tel.ekf_flags(0.2) == mav.EKF_ATTITUDE | vert | mav.EKF_CONST_POS_MODE
    assert tel.ekf_status_report(0.2).compass_variance < 1.0
    src.compass = "disturbed"                                                    # the field is not the site's
    src._n = 300
    src.publish_at(0.5)
    feed(0.25)
    assert tel.ekf_flags(0.25) == vert | mav.EKF_CONST_POS_MODE
    assert tel.ekf_status_report(0.25).compass_variance >= 1.0
    src.compass = "ok"
    src.silent.add("tcm2")                                                       # the estimator distrusts it
    src._n = 400
    src.publish_at(1.0)
    feed(0.3)
    assert tel.ekf_flags(0.3) == vert | mav.EKF_CONST_POS_MODE


def test_a_state_is_judged_by_its_sensor_time_not_its_arrival(tmp_path):
    """After an estimator hang its backlog arrives promptly but old: not sent as current."""
    cfg = _cfg(tmp_path)
    src = StateSource(cfg, bus=None, trajectory=Trajectory())
    st = src.state(1.0)
    wall = [st.t_s + 0.05]
    w = World(cfg, wall_clock=lambda: wall[0])
    tel = Telemetry(cfg, w, boot_s=0.0)
    w.on_state(st, now=1.0)
    assert tel.attitude(1.0) is not None
    wall[0] = st.t_s + 10.0                       # the same state, now 10 s old, arriving on time
    w.on_state(st, now=1.1)
    assert tel.attitude(1.1) is None and tel.global_position_int(1.1) is None
    w.check(1.1)
    assert any("Estimator state lost" in t for _, t in w.events)
    wall[0] = st.t_s - 5.0                        # stamped 5 s ahead of the clock: a clock fault
    w.on_state(st, now=1.2)
    assert tel.attitude(1.2) is None
