"""A pymavlink ground station against the running bridge: every message and its rate, the
parameter, command, mission, time-sync and FTP protocols, events, endpoints, reconnection."""
from __future__ import annotations

import math
import os
import socket
import threading
import time
import tomllib

import numpy as np
import pytest

from conftest import free_port
from gateway.services.mavlink import mavlink as mav
from gateway.services.mavlink.commands import CAPABILITIES
from tools.ground_station import BridgeHarness, GroundStation
from gateway.contract.service_kinds import GcsLink, ParamChange
from gateway.contract.schema import DriverHealth, VehicleState

UDP = socket.SOCK_DGRAM


@pytest.fixture(scope="module")
def h(tmp_path_factory):
    from gateway.contract.config import load_config
    ports = {"udpin": free_port(UDP), "tcpin": free_port(), "udpout": free_port(UDP)}
    listener = GroundStation(f"udpin:127.0.0.1:{ports['udpout']}")  # the udpout endpoint's GCS
    harness = BridgeHarness(load_config(), endpoints=[f"udpin:127.0.0.1:{ports['udpin']}",
                                                      f"tcpin:127.0.0.1:{ports['tcpin']}",
                                                      f"udpout:127.0.0.1:{ports['udpout']}"],
                            workdir=tmp_path_factory.mktemp("bridge"), zenoh_port=free_port())
    harness.ports = ports
    harness.listener = listener
    yield harness
    listener.close()
    harness.close()


@pytest.fixture(scope="module")
def gcs(h):
    g = GroundStation(f"udpout:127.0.0.1:{h.ports['udpin']}")
    assert g.wait("HEARTBEAT", 5.0) is not None
    yield g
    g.close()


def test_heartbeat_says_submarine_ardupilot_manual(gcs):
    hb = gcs.wait("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)
    assert (hb.type, hb.autopilot, hb.custom_mode) == (mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                      mav.SUB_MODE_MANUAL)
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED          # the source's thrusters are enabled
    assert hb.system_status == mav.MAV_STATE_ACTIVE
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.get_msgbuf()[0] == 0xFD                              # MAVLink 2 framing


def expected_hz(cfg) -> dict[str, float]:
    """What each message's stream group is configured to (ArduSub's defaults in kambara.toml)."""
    m = cfg.mavlink
    return {"HEARTBEAT": m.heartbeat_rate_hz, "ATTITUDE": m.attitude_rate_hz, "ATTITUDE_QUATERNION": m.attitude_rate_hz,
            "VFR_HUD": m.hud_rate_hz, "GLOBAL_POSITION_INT": m.position_rate_hz,
            "LOCAL_POSITION_NED": m.position_rate_hz, "ODOMETRY": m.position_rate_hz,
            "SYS_STATUS": m.extended_status_rate_hz, "SCALED_IMU": m.raw_sensors_rate_hz,
            "SCALED_PRESSURE": m.raw_sensors_rate_hz, "SCALED_PRESSURE2": m.raw_sensors_rate_hz, "SYSTEM_TIME": m.extra3_rate_hz,
            "EKF_STATUS_REPORT": m.extra3_rate_hz, "BATTERY_STATUS": m.extra3_rate_hz}


def test_default_rates_are_ardusubs():
    from gateway.contract.config import load_config
    m = load_config().mavlink
    # ArduSub's SR0_* defaults (libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp)
    assert (m.raw_sensors_rate_hz, m.extended_status_rate_hz, m.position_rate_hz, m.attitude_rate_hz,
            m.hud_rate_hz, m.extra3_rate_hz, m.heartbeat_rate_hz) == (2, 2, 3, 10, 10, 3, 1)


def test_every_message_at_ardusub_default_rates_and_honest_values(h, gcs):
    got = gcs.collect(3.2)
    for name, hz in expected_hz(h.bridge.cfg).items():
        assert GroundStation.rate(got.get(name, [])) == pytest.approx(hz, rel=0.25), name
    assert "HOME_POSITION" not in got                              # only when asked, as ArduPilot
    cfg = h.bridge.cfg
    st = got["SYS_STATUS"][-1][1]
    bits = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav.MAV_SYS_STATUS_AHRS)
    assert st.onboard_control_sensors_present == st.onboard_control_sensors_enabled == bits
    assert st.onboard_control_sensors_health == bits | mav.MAV_SYS_STATUS_GEOFENCE      # no breach
    assert (st.voltage_battery, st.battery_remaining) == (65535, -1)
    ekf = got["EKF_STATUS_REPORT"][-1][1]
    assert ekf.flags & mav.EKF_ATTITUDE and ekf.flags & mav.EKF_POS_VERT_ABS and not ekf.flags & mav.EKF_POS_HORIZ_ABS
    assert (ekf.velocity_variance, ekf.pos_vert_variance, ekf.compass_variance) == pytest.approx((0.1, 0.2, 0.3))
    gp = got["GLOBAL_POSITION_INT"][-1][1]
    assert -3000 <= gp.relative_alt <= -1000                       # the source dives 1..3 m
    assert gp.alt == pytest.approx(cfg.site.altitude_m * 1000 + gp.relative_alt, abs=1)
    assert abs(gp.lat / 1e7 - cfg.site.latitude_deg) < 3e-4 and abs(gp.lon / 1e7 - cfg.site.longitude_deg) < 3e-4
    sp = got["SCALED_PRESSURE"][-1][1]
    depth = sp.press_diff * 100.0 / (cfg.vehicle.water_density_kg_m3 * 9.80665)
    assert 1.0 <= depth <= 3.0
    assert sp.press_abs == pytest.approx((cfg.mavlink.surface_pressure_pa + sp.press_diff * 100) / 100, rel=1e-6)
    imu = got["SCALED_IMU"][-1][1]
    assert imu.zacc == pytest.approx(-1000, abs=30)                # specific force at near rest: -1 g
    assert math.hypot(imu.xmag, imu.ymag, imu.zmag) == pytest.approx(cfg.site.field_ut * 10, rel=0.02)  # mgauss
    hud = got["VFR_HUD"][-1][1]
    assert hud.groundspeed == pytest.approx(0.5, abs=0.01)


def test_rates_change_with_request_data_stream_and_set_message_interval(h, gcs):
    gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_EXTRA1, 20, 1)
    assert GroundStation.rate(gcs.collect(1.5).get("ATTITUDE", [])) == pytest.approx(20, rel=0.2)
    ack = gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 200_000)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    ack = gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HOME_POSITION, 500_000)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    got = gcs.collect(2.2)
    assert GroundStation.rate(got["ATTITUDE"]) == pytest.approx(5, rel=0.2)
    assert GroundStation.rate(got["ATTITUDE_QUATERNION"]) == pytest.approx(20, rel=0.2)  # still the group's
    assert GroundStation.rate(got["HOME_POSITION"]) == pytest.approx(2, rel=0.25)
    ack = gcs.command(mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert gcs.wait("MESSAGE_INTERVAL").interval_us == 200_000
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    assert "ATTITUDE" not in gcs.collect(0.6)
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000).result == mav.MAV_RESULT_UNSUPPORTED
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -5).result == \
        mav.MAV_RESULT_DENIED
    # back to the defaults for the other tests
    for mid in (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_HOME_POSITION):
        assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 0).result == mav.MAV_RESULT_ACCEPTED
    gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_EXTRA1, 10, 1)
    assert GroundStation.rate(gcs.collect(1.5).get("ATTITUDE", [])) == pytest.approx(10, rel=0.25)


def test_parameter_protocol(h, gcs):
    changes = []
    sub = h.bus.subscribe(ParamChange, changes.append)
    cfg = h.bridge.cfg
    noise0 = cfg.sensors.depth.noise_m
    noise1 = float(np.float32(2 * noise0))
    params = gcs.params()
    n = h.bridge.params.count
    assert len(params) == n
    assert params["SR0_EXTRA1"][1] == mav.MAV_PARAM_TYPE_INT16 and params["SR0_EXTRA1"][0] == round(cfg.mavlink.attitude_rate_hz)
    assert params["KMB_EST_GATE_P"][1] == mav.MAV_PARAM_TYPE_REAL32
    assert params["COMPASS_DEC"][0] == pytest.approx(math.radians(cfg.site.declination_deg))
    assert sorted(v[2] for v in params.values()) == list(range(n))
    assert gcs.read_param("KMB_DPT_NSE").param_value == pytest.approx(noise0)
    assert gcs.read_param(index=params["KMB_DPT_NSE"][2]).param_id == "KMB_DPT_NSE"
    R = mav.MAV_PARAM_TYPE_REAL32

    def refused(g, name, value, ptype=R):
        """A refused set: PARAM_VALUE at once with the unchanged value, and the reason in words."""
        t0 = time.monotonic()
        g.conn.mav.param_set_send(1, 1, name.encode(), value, ptype)
        text, answer = None, None
        while time.monotonic() - t0 < 2.0 and (text is None or answer is None):
            m = g.recv(0.05)
            if m is not None and m.get_type() == "STATUSTEXT" and m.text.startswith(name):
                text = m
            elif m is not None and m.get_type() == "PARAM_VALUE" and m.param_id == name:
                answer = m
        assert text is not None and text.severity == mav.MAV_SEVERITY_WARNING, name
        return text.text, answer
    # refused sets answer with the current value, change nothing and say why
    text, pv = refused(gcs, "KMB_DPT_NSE", float("nan"))
    assert (text, pv.param_value) == ("KMB_DPT_NSE: not finite", pytest.approx(noise0))
    text, pv = refused(gcs, "KMB_DPT_NSE", 50.0)
    assert (text, pv.param_value) == ("KMB_DPT_NSE: out of range [0, 10]", pytest.approx(noise0))
    text, pv = refused(gcs, "SR0_EXTRA1", 2.5)
    assert (text, pv.param_value) == ("SR0_EXTRA1: not an integer", cfg.mavlink.attitude_rate_hz)
    text, pv = refused(gcs, "SYSID_THISMAV", 7.0)
    assert (text, pv.param_value) == ("SYSID_THISMAV: read-only", 1.0)
    text, pv = refused(gcs, "NOT_A_PARAM", 1.0)
    assert (text, pv) == ("NOT_A_PARAM: unknown parameter", None)
    intruder = GroundStation(f"udpout:127.0.0.1:{h.ports['udpin']}", sysid=42)
    try:
        text, pv = refused(intruder, "KMB_DPT_NSE", noise1)
        assert (text, pv.param_value) == ("KMB_DPT_NSE: sysid 42 not in gcs_system_ids", pytest.approx(noise0))
        ack_text = None
        intruder.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 0, 0, 0, 0, 0, 0)
        assert intruder.wait("COMMAND_ACK").result == mav.MAV_RESULT_DENIED
        ack_text = intruder.wait("STATUSTEXT")
        assert ack_text.text == "DO_SET_MODE denied: sysid 42 not in gcs_system_ids"
    finally:
        intruder.close()
    assert h.bridge.cfg.sensors.depth.noise_m == noise0 and not changes
    # an accepted set: the new value to every GCS, live in the bridge, on Zenoh, in the overlay
    tcp = GroundStation(f"tcp:127.0.0.1:{h.ports['tcpin']}")
    try:
        assert tcp.wait("HEARTBEAT") is not None
        assert gcs.set_param("KMB_DPT_NSE", noise1, R).param_value == pytest.approx(noise1)
        assert tcp.wait("PARAM_VALUE", cond=lambda m: m.param_id == "KMB_DPT_NSE").param_value == pytest.approx(noise1)
    finally:
        tcp.close()
    assert h.bridge.cfg.sensors.depth.noise_m == pytest.approx(noise1)
    deadline = time.monotonic() + 2.0
    while not changes and time.monotonic() < deadline:
        time.sleep(0.02)
    sub.undeclare()
    assert [(c.name, c.key, c.value, c.previous, c.persisted) for c in changes] == \
        [("KMB_DPT_NSE", "sensors.depth.noise_m", pytest.approx(noise1), pytest.approx(noise0), True)]
    raw = tomllib.loads(h.bridge.params.overlay.read_text())
    assert raw["sensors"]["depth"]["noise_m"] == pytest.approx(noise1)
    assert h.bridge.params.rejects["not finite"] == 1 and h.bridge.security.refused["not_gcs"] >= 2
    # MAVProxy's way: every PARAM_SET as REAL32, an integer parameter cast to its type
    pv = gcs.set_param("SR0_EXTRA2", 5.0, R)
    assert (pv.param_value, pv.param_type) == (5.0, mav.MAV_PARAM_TYPE_INT16)
    assert h.bridge.cfg.mavlink.hud_rate_hz == 5.0
    assert gcs.set_param("SR0_EXTRA2", cfg.mavlink.hud_rate_hz, mav.MAV_PARAM_TYPE_INT32).param_value == \
        cfg.mavlink.hud_rate_hz


def test_commands_missions_timesync_ftp(h, gcs):
    ack = gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mav.MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == (255, 190)
    av = gcs.wait("AUTOPILOT_VERSION")
    assert av.capabilities == CAPABILITIES and av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av.flight_sw_version >> 8 == 0x040100 and av.middleware_sw_version >> 16 == 1  # ArduSub 4.1.0, gateway 0.1
    assert gcs.command(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES).result == mav.MAV_RESULT_ACCEPTED
    assert gcs.wait("AUTOPILOT_VERSION") is not None
    ack = gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION, use_int=True)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    home = gcs.wait("HOME_POSITION")
    assert (home.latitude, home.longitude) == (round(h.bridge.cfg.site.latitude_deg * 1e7),
                                               round(h.bridge.cfg.site.longitude_deg * 1e7))
    assert gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, 9999).result == mav.MAV_RESULT_UNSUPPORTED
    for cmd in (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN):
        assert gcs.command(cmd, 1).result == mav.MAV_RESULT_UNSUPPORTED
        said = gcs.wait("STATUSTEXT", cond=lambda m: "unsupported" in m.text)
        assert said.text == f"{mav.enums['MAV_CMD'][cmd].name[8:]} unsupported: no control"
    gcs.conn.mav.command_long_send(7, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert gcs.wait("COMMAND_ACK", 0.5) is None                      # not addressed to us: no ACK
    for mission_type in (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY):
        gcs.mav.mission_request_list_send(1, 1, mission_type)
        mc = gcs.wait("MISSION_COUNT")
        assert (mc.count, mc.mission_type, mc.target_system) == (0, mission_type, 255)
    gcs.mav.mission_count_send(1, 1, 3, mav.MAV_MISSION_TYPE_MISSION)
    assert gcs.wait("MISSION_ACK").type == mav.MAV_MISSION_UNSUPPORTED
    gcs.mav.timesync_send(0, 123456789)
    ts = gcs.wait("TIMESYNC", cond=lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 > 0
    payload = bytes([5, 0, 0, 4, 16, 0, 0, 0, 0, 0, 0, 0]) + b"@PARAM/param.pck"
    gcs.mav.file_transfer_protocol_send(0, 1, 1, list(payload + bytes(251 - len(payload))))
    nak = gcs.wait("FILE_TRANSFER_PROTOCOL")
    p = bytes(nak.payload)
    assert (p[0] | p[1] << 8, p[3], p[4], p[5], p[12]) == (6, 129, 1, 4, 10)  # seq+1, NAK, FileNotFound


def test_statustext_on_sensor_loss_mode_change_and_reset(h, gcs):
    R = mav.MAV_PARAM_TYPE_REAL32
    assert gcs.set_param("KMB_EST_LOST_S", 0.3, R).param_value == pytest.approx(0.3)  # applied live
    texts = []

    def until(text, timeout=3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = gcs.recv(0.05)
            if m is not None and m.get_type() == "STATUSTEXT":
                texts.append((m.severity, m.text))
                if text in m.text:
                    return m
        return None
    try:
        h.source.silent.add("depth")
        lost = until("Sensor lost: depth")
        assert lost is not None and lost.severity == mav.MAV_SEVERITY_WARNING
        hb = gcs.wait("HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)
        assert hb.system_status == mav.MAV_STATE_CRITICAL
        st = gcs.wait("SYS_STATUS")
        assert not st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        h.source.silent.discard("depth")
        assert until("Sensor back: depth") is not None
        h.source.mode = "kinematic"
        assert until("Estimator mode: model -> kinematic") is not None
        h.source.last_reset_reason = "innovation divergence"
        h.source.resets += 1
        assert until("Estimator reset: innovation divergence", 2.5) is not None
        from gateway.contract.service_kinds import ServiceEvent
        h.bus.publish(ServiceEvent(time.time(), mav.MAV_SEVERITY_ERROR, "tcm2", "exited", "tcm2 exited (1), restart 1"))
        ev = until("tcm2 exited (1), restart 1", 2.0)                 # supervisor events forwarded
        assert ev is not None and ev.severity == mav.MAV_SEVERITY_ERROR
    finally:
        h.source.silent.clear()
        h.source.mode = "model"
        gcs.set_param("KMB_EST_LOST_S", 2.0, R)


def test_several_endpoints_at_once_and_health_on_zenoh(h, gcs):
    assert h.listener.wait("ATTITUDE", 3.0) is not None             # udpout endpoint
    tcp = GroundStation(f"tcp:127.0.0.1:{h.ports['tcpin']}")        # tcpin endpoint
    try:
        assert tcp.wait("ATTITUDE", 3.0) is not None
        assert len(tcp.params()) == h.bridge.params.count
    finally:
        tcp.close()
    health = []
    sub = h.bus.subscribe(DriverHealth, health.append, name="mavlink")
    deadline = time.monotonic() + 2.5
    while not health and time.monotonic() < deadline:
        gcs.recv(0.05)
    sub.undeclare()
    assert health and health[-1].driver == "mavlink" and health[-1].connected
    assert set(health[-1].extra["links"]) == set(f"{k}:127.0.0.1:{v}" for k, v in h.ports.items())


def test_attitude_matches_the_state_on_zenoh(h, gcs):
    states = []
    sub = h.bus.subscribe(VehicleState, states.append)
    gcs.collect(0.2)                     # drop what was sent before the subscription
    got = gcs.collect(1.0)["ATTITUDE"]
    sub.undeclare()
    assert len(got) >= 8
    for _, a in got:
        best = min(states, key=lambda s: abs(s.euler_rad[0] - a.roll) + abs(s.euler_rad[1] - a.pitch)
                   + abs(math.remainder(s.euler_rad[2] - a.yaw, 2 * math.pi)))
        assert best.euler_rad[0] == pytest.approx(a.roll, abs=1e-6)
        assert best.euler_rad[1] == pytest.approx(a.pitch, abs=1e-6)
        assert math.remainder(best.euler_rad[2] - a.yaw, 2 * math.pi) == pytest.approx(0, abs=1e-6)


# ----------------------------------------------------------------------------- own harnesses

def test_gcs_that_goes_away_and_comes_back_is_served_again(tmp_path):
    from gateway.contract.config import load_config
    port_in, port_out, port_tcp = free_port(UDP), free_port(UDP), free_port()
    tcp_gcs = GroundStation(f"tcpin:127.0.0.1:{port_tcp}")
    with BridgeHarness(load_config(), endpoints=[f"udpin:127.0.0.1:{port_in}", f"udpout:127.0.0.1:{port_out}",
                                                 f"tcp:127.0.0.1:{port_tcp}"],
                       workdir=tmp_path, zenoh_port=free_port(), link_timeout_s=1.0) as h:
        events = []
        sub = h.bus.subscribe(GcsLink, events.append)
        # The bridge's "connected" is published once, so the subscription must reach the
        # bridge's session before A appears (declarations are asynchronous). One declared after
        # it on the same session, the bridge's 1 Hz health, proves it has: wait for one.
        health = threading.Event()
        sub_health = h.bus.subscribe(DriverHealth, lambda m: health.set(), name="mavlink")
        assert health.wait(10.0)
        sub_health.undeclare()
        a = GroundStation(f"udpout:127.0.0.1:{port_in}")
        assert a.wait("ATTITUDE", 5.0) is not None
        a.close()                                                   # GCS A vanishes
        deadline = time.monotonic() + 8.0                           # 1 s timeout; slack for a loaded host
        while len(events) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [(e.event, e.connected, e.system_id) for e in events[:2]] == [("connected", True, 255),
                                                                             ("lost", False, 255)]
        b = GroundStation(f"udpout:127.0.0.1:{port_in}")            # comes back from another port
        assert b.wait("ATTITUDE", 5.0) is not None and b.command(mav.MAV_CMD_REQUEST_MESSAGE, 148).result == 0
        b.close()
        sub.undeclare()
        # udpout: the GCS listening on the fixed port restarts
        lst = GroundStation(f"udpin:127.0.0.1:{port_out}")
        assert lst.wait("HEARTBEAT", 5.0) is not None
        lst.close()
        lst = GroundStation(f"udpin:127.0.0.1:{port_out}")
        assert lst.wait("HEARTBEAT", 5.0) is not None
        lst.close()
        # tcp client endpoint: the GCS's server goes away and comes back
        assert tcp_gcs.wait("HEARTBEAT", 5.0) is not None
        tcp_gcs.close()
        time.sleep(0.3)
        tcp_gcs = GroundStation(f"tcpin:127.0.0.1:{port_tcp}")
        assert tcp_gcs.wait("HEARTBEAT", 6.0) is not None
        tcp_gcs.close()


def test_serial_endpoint_over_a_pty(tmp_path):
    from gateway.contract.config import load_config
    master, slave = os.openpty()
    name = os.ttyname(slave)
    with BridgeHarness(load_config(), endpoints=[f"serial:{name}:115200"], workdir=tmp_path,
                       zenoh_port=free_port()) as h:
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        seen = set()
        os.set_blocking(master, False)
        end = time.monotonic() + 3.0
        enc = mav.MAVLink(None, 255, 190)
        asked = False
        while time.monotonic() < end and not {"ATTITUDE", "AUTOPILOT_VERSION"} <= seen:
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                time.sleep(0.01)
                continue
            for m in parser.parse_buffer(data) or []:
                seen.add(m.get_type())
            if "HEARTBEAT" in seen and not asked:
                req = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
                os.write(master, req.pack(enc))
                asked = True
        assert {"HEARTBEAT", "ATTITUDE", "AUTOPILOT_VERSION"} <= seen
        assert h.bridge.links[0].stats.tx_bytes > 0
    os.close(master)
    os.close(slave)


def test_tlog_of_the_gcs_link(tmp_path):
    from gateway.contract.config import load_config
    from pymavlink import mavutil
    port = free_port(UDP)
    tlog = tmp_path / "gcs.tlog"
    with BridgeHarness(load_config(), endpoints=[f"udpin:127.0.0.1:{port}"], workdir=tmp_path,
                       zenoh_port=free_port(), tlog=tlog):
        g = GroundStation(f"udpout:127.0.0.1:{port}")
        assert g.wait("ATTITUDE", 3.0) is not None
        assert g.command(mav.MAV_CMD_REQUEST_MESSAGE, 148).result == 0
        g.close()
    log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    seen, stamps = set(), []
    while (m := log.recv_match()) is not None:
        seen.add((m.get_type(), m.get_srcSystem()))
        stamps.append(m._timestamp)
    assert {("HEARTBEAT", 1), ("HEARTBEAT", 255), ("COMMAND_LONG", 255), ("COMMAND_ACK", 1),
            ("ATTITUDE", 1)} <= seen
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] < 30
