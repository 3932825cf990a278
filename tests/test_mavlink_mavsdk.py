"""A real ground station, MAVSDK (its C++ core, through the mavsdk package), as it comes (system
id 245) against the bridge with the vehicle file's settings: it detects the vehicle, downloads
every parameter, sets one and sees it applied and persisted, downloads the (empty) mission,
geofence and rally points, and receives attitude that matches the state on Zenoh."""
from __future__ import annotations

import math
import socket
import threading
import time
import tomllib

import pytest

mavsdk = pytest.importorskip("mavsdk")

from conftest import free_port  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from gateway.services.mavlink.bridge import Bridge  # noqa: E402
from tools.ground_station import BridgeHarness  # noqa: E402
from gateway.contract.service_kinds import ParamChange  # noqa: E402
from gateway.contract.schema import VehicleState  # noqa: E402

MAVSDK_SYSID = 245   # MAVSDK's default ground-station system id


def test_mavsdk_detects_downloads_sets_and_sees_attitude(tmp_path):
    from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle
    from mavsdk.plugins.info.info import Info
    from mavsdk.plugins.mission.mission import Mission
    from mavsdk.plugins.mission_raw.mission_raw import MissionRaw
    from mavsdk.plugins.param.param import Param
    from mavsdk.plugins.telemetry.telemetry import Telemetry

    port = free_port(socket.SOCK_DGRAM)
    cfg = load_config()
    assert MAVSDK_SYSID in cfg.mavlink.gcs_system_ids           # out of the box, no configuration
    with BridgeHarness(cfg, endpoints=[f"udpout:127.0.0.1:{port}"], workdir=tmp_path,
                       zenoh_port=free_port()) as h:
        conf = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        assert conf.system_id == MAVSDK_SYSID
        m = Mavsdk(conf)
        try:
            assert m.add_any_connection(f"udpin://127.0.0.1:{port}").value == 0   # SUCCESS
            system = m.first_autopilot(10.0)
            assert system is not None
            assert system.autopilot_type() == Autopilot.ARDUPILOT and system.vehicle_type() == Vehicle.SUBMARINE
            version = Info(system).get_version()
            assert (version.flight_sw_major, version.flight_sw_minor) == (4, 1)   # ArduSub 4.1
            raw = MissionRaw(system)
            assert raw.download_mission() == [] and raw.download_geofence() == [] \
                and raw.download_rallypoints() == []
            assert Mission(system).download_mission().mission_items == []

            param = Param(system)
            allp = param.get_all_params()
            got = {p.name: p.value for p in allp.int_params} | {p.name: p.value for p in allp.float_params}
            table = h.bridge.params
            assert set(got) == {d.name for d in table.defs}
            for d in table.defs:
                assert got[d.name] == pytest.approx(table.value(d), rel=1e-6), d.name

            changes = []
            sub = h.bus.subscribe(ParamChange, changes.append)
            param.set_param_float("KMB_EST_GATE_P", 0.995)
            assert param.get_param_float("KMB_EST_GATE_P") == pytest.approx(0.995)
            param.set_param_int("SR0_EXTRA1", 20)
            assert param.get_param_int("SR0_EXTRA1") == 20
            deadline = time.monotonic() + 2.0
            while len(changes) < 2 and time.monotonic() < deadline:
                time.sleep(0.02)
            sub.undeclare()
            assert [(c.key, c.value) for c in changes] == [("estimator.gate_probability", 0.995),
                                                           ("mavlink.attitude_rate_hz", 20.0)]
            assert h.bridge.cfg.estimator.gate_probability == 0.995                 # applied live
            assert h.bridge.sched.interval_s(30) == pytest.approx(0.05)             # ATTITUDE at 20 Hz

            states, att = [], []
            zsub = h.bus.subscribe(VehicleState, states.append)
            tel = Telemetry(system)
            lock = threading.Lock()

            def on_att(e, _ud):
                with lock:
                    att.append(e)
            handle = tel.subscribe_attitude_euler(on_att)
            time.sleep(1.5)
            tel.unsubscribe_attitude_euler(handle)
            zsub.undeclare()
            with lock:
                samples = [a for a in att if a.timestamp_us or not math.isnan(a.roll_deg)][5:]
            assert len(samples) >= 10
            for a in samples:
                err = min(max(abs(math.degrees(s.euler_rad[0]) - a.roll_deg),
                              abs(math.degrees(s.euler_rad[1]) - a.pitch_deg),
                              abs(math.remainder(math.degrees(s.euler_rad[2]) - a.yaw_deg, 360.0))) for s in states)
                assert err < 1e-3        # degrees: the very state published on Zenoh
        finally:
            m.destroy()
        overlay = h.bridge.params.overlay
    raw = tomllib.loads(overlay.read_text())
    assert raw["estimator"]["gate_probability"] == 0.995 and raw["mavlink"]["attitude_rate_hz"] == 20.0
    # persisted: a bridge started again on the same overlay has the values
    again = Bridge(h.cfg, None)
    try:
        assert again.cfg.estimator.gate_probability == 0.995 and again.cfg.mavlink.attitude_rate_hz == 20.0
    finally:
        again.close()
