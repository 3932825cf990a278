"""What QGroundControl does when it connects to an ArduSub vehicle, replayed with pymavlink, and
what its ArduSub support then reads, encoded from its source (it cannot run here: no GUI).

QGC's connect (src/Vehicle/InitialConnectStateMachine.cc): REQUEST_MESSAGE AUTOPILOT_VERSION,
standard modes and component information (REQUEST_MESSAGE, may be unsupported), the parameters
(MAVLink FTP @PARAM/param.pck first for ArduPilot, PARAM_REQUEST_LIST when that fails), the
mission (MISSION_INT), geofence and rally only with their capability bits. Every step must be
answered at once: QGC waits and retries on silence.

Then its setup components (src/AutoPilotPlugins/APM) read parameters as their triggers and
setup-complete tests; a missing one raises "Parameters are missing from firmware", a component
that requires setup and is not complete raises "One or more vehicle components require setup".
"""
from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest

from conftest import free_port
from gateway.contract.config import load_config
from gateway.services.mavlink import mavlink as mav
from tools.ground_station import BridgeHarness, GroundStation

UDP = socket.SOCK_DGRAM
QGC_SYSID, QGC_COMPID = 255, 190

# APMSensorsComponent::setupCompleteChangedTriggerList (and compassSetupNeeded / accelSetupNeeded)
SENSORS_READS = ([f"COMPASS_DEV_ID{n}" for n in ("", "2", "3")] + [f"COMPASS_USE{n}" for n in ("", "2", "3")]
                 + [f"COMPASS_OFS{n}_{a}" for n in ("", "2", "3") for a in "XYZ"]
                 + [f"INS_ACCOFFS_{a}" for a in "XYZ"])
POWER_READS = ["BATT_CAPACITY"]                      # APMPowerComponent::setupComplete and its trigger
# Opened with the setup view's summary: APMPowerComponentSummary.qml, APMSafetyComponentSummarySub.qml
# (the "r." names remapped for ArduSub >= 3.6 by ArduSubFirmwarePlugin's remap table), ...
SUMMARY_READS = ["BATT_MONITOR", "BATT_FS_LOW_ACT", "FS_EKF_ACTION", "FS_GCS_ENABLE", "FS_LEAK_ENABLE",
                 "FS_PILOT_INPUT", "FS_PRESS_ENABLE", "FS_TEMP_ENABLE", "FS_PRESS_MAX", "FS_TEMP_MAX",
                 "FS_PILOT_TIMEOUT", "LEAK1_PIN", "LEAK1_LOGIC", "FS_EKF_THRESH", "BATT_LOW_VOLT",
                 "BATT_LOW_MAH", "ARMING_CHECK",
                 # APMSensorsComponentSummary.qml through APMSensorParams.qml (older and newer QGC)
                 "COMPASS_PRIMARY", "COMPASS_PRIO1_ID", "COMPASS_PRIO2_ID", "COMPASS_PRIO3_ID",
                 # APMSubFrameComponentSummary.qml, APMLightsComponentSummary.qml ("r." remapped >= 3.5)
                 "FRAME_CONFIG", *(f"SERVO{n}_FUNCTION" for n in range(5, 15))]
CONNECT_READS = SENSORS_READS + POWER_READS


def version_at_least(v: tuple[int, int, int], major: int, minor: int, patch: int) -> bool:
    return v >= (major, minor, patch)          # Vehicle::versionCompare(...) >= 0


def compass_setup_needed(p: dict[str, float]) -> bool:
    """APMSensorsComponent::compassSetupNeeded: a compass in use with any offset exactly 0."""
    for n in ("", "2", "3"):
        if int(p[f"COMPASS_DEV_ID{n}"]) != 0 and int(p[f"COMPASS_USE{n}"]) != 0:
            if any(np.float32(p[f"COMPASS_OFS{n}_{a}"]) == 0.0 for a in "XYZ"):
                return True
    return False


def accel_setup_needed(p: dict[str, float]) -> bool:
    """APMSensorsComponent::accelSetupNeeded: all three INS_ACCOFFS exactly 0."""
    return all(np.float32(p[f"INS_ACCOFFS_{a}"]) == 0.0 for a in "XYZ")


def setup_incomplete(p: dict[str, float]) -> list[str]:
    """The components that require setup and are not complete (AutoPilotPlugin::setupComplete)."""
    out = []
    if "FRAME_CLASS" in p and int(p["FRAME_CLASS"]) == 0:        # APMAirframeComponent
        out.append("Frame")
    if compass_setup_needed(p) or accel_setup_needed(p):
        out.append("Sensors")
    if int(p["BATT_CAPACITY"]) == 0:
        out.append("Power")
    return out


def calibrated(cfg):
    """A unit after `kambara calibrate` and a dive that learnt its compass, with a pack given."""
    cal = dataclasses.replace(cfg.calibration, mag_hard_iron_ut=np.array([3.5, -1.25, 0.75]),
                              accel_bias_m_s2=np.array([0.012, -0.004, 0.031]),
                              accel_sensitivity=np.diag([1.01, 0.99, 1.0]))
    return cfg.replace(calibration=cal)


def answered(gcs: GroundStation, send, mtype: str, cond=None, within_s: float = 1.0):
    send()
    t0 = time.monotonic()
    m = gcs.wait(mtype, within_s, cond=cond)
    assert m is not None, f"no {mtype} within {within_s} s"
    return m, time.monotonic() - t0


def test_qgc_connect_sequence_is_answered_and_its_ardusub_pages_find_their_parameters(tmp_path):
    port = free_port(UDP)
    with BridgeHarness(calibrated(load_config()), endpoints=[f"udpin:127.0.0.1:{port}"], workdir=tmp_path,
                       zenoh_port=free_port(), battery_capacity_mah=18000.0) as h:
        gcs = GroundStation(f"udpout:127.0.0.1:{port}", sysid=QGC_SYSID, compid=QGC_COMPID)
        try:
            hb = gcs.wait("HEARTBEAT", 5.0, cond=lambda m: m.get_srcSystem() == 1)
            assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA)
            req = mav.MAV_CMD_REQUEST_MESSAGE
            gcs.command(req, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            av = gcs.wait("AUTOPILOT_VERSION", 1.0)
            v = tuple((av.flight_sw_version >> s) & 0xFF for s in (24, 16, 8))
            vtype = av.flight_sw_version & 0xFF
            caps = av.capabilities
            for msgid in (435, 397, 395):          # AVAILABLE_MODES, COMPONENT_METADATA, COMPONENT_INFORMATION
                ack = gcs.command(req, msgid, timeout=1.0)
                assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED
            payload = bytes([1, 0, 0, 4, 16, 0, 0, 0, 0, 0, 0, 0]) + b"@PARAM/param.pck"
            nak, _ = answered(gcs, lambda: gcs.mav.file_transfer_protocol_send(
                0, 1, 1, list(payload + bytes(251 - len(payload)))), "FILE_TRANSFER_PROTOCOL")
            assert bytes(nak.payload)[3] == 129                              # NAK: fall back at once
            params = {k: val for k, (val, _t, _i) in gcs.params(5.0).items()}
            assert len(params) == h.bridge.params.count
            assert caps & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            types = [mav.MAV_MISSION_TYPE_MISSION]
            types += [mav.MAV_MISSION_TYPE_FENCE] if caps & mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE else []
            types += [mav.MAV_MISSION_TYPE_RALLY] if caps & mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY else []
            for t in types:
                mc, _ = answered(gcs, lambda: gcs.mav.mission_request_list_send(1, 1, t), "MISSION_COUNT")
                assert (mc.count, mc.mission_type) == (0, t)
            texts = [m for m in gcs.collect(0.3).get("STATUSTEXT", [])]
            assert texts == []                      # nothing in QGC's connect is worth a message
        finally:
            gcs.close()
        cfg = h.bridge.cfg
    # the version selects QGC's current ArduSub pages
    assert version_at_least(v, 3, 5, 0)            # no Flight Modes page, the Frame page shown
    assert version_at_least(v, 3, 5, 3)            # the Motors page
    assert version_at_least(v, 3, 6, 0)            # the 3.6 parameter names (BATT_*, not FS_BATT_*)
    # FirmwarePlugin::_versionFileDownloadFinished warns "not running latest stable firmware" for
    # an OFFICIAL version older than ArduSub's latest release: the bridge's is no release
    assert vtype != mav.FIRMWARE_VERSION_TYPE_OFFICIAL
    missing = [n for n in CONNECT_READS + SUMMARY_READS if n not in params]
    assert missing == []
    assert "FRAME_CLASS" not in params              # an ArduSub has none: no airframe setup demanded
    assert setup_incomplete(params) == []           # no "components require setup"
    # with their meaning: the TCM2, its hard iron as ArduPilot's offset, the accelerometer's calibration
    assert params["COMPASS_DEV_ID"] == 6 | 1 << 3 and params["COMPASS_USE"] == 1 and params["COMPASS_DEV_ID2"] == 0
    assert [params[f"COMPASS_OFS_{a}"] for a in "XYZ"] == pytest.approx([-35.0, 12.5, -7.5])   # mGauss
    assert [params[f"INS_ACCOFFS_{a}"] for a in "XYZ"] == pytest.approx([0.012, -0.004, 0.031])
    assert [params[f"INS_ACCSCAL_{a}"] for a in "XYZ"] == pytest.approx([1 / 1.01, 1 / 0.99, 1.0])
    assert params["BATT_CAPACITY"] == 18000 and params["BATT_MONITOR"] == 0 and params["ARMING_CHECK"] == 1
    assert cfg.mavlink.battery_capacity_mah == 18000.0


def test_an_uncalibrated_unit_is_reported_as_one():
    """The nominal file's calibration is all zero: QGC's Sensors page then asks for calibration,
    which is the truth; no battery given, its Power page asks for the pack."""
    from gateway.services.mavlink.params import Params
    cfg = load_config()
    cfg = cfg.replace(mavlink=dataclasses.replace(cfg.mavlink, params_file=""))
    p = Params(cfg)
    values = {d.name: p.value(d) for d in p.defs}
    assert setup_incomplete(values) == ["Sensors", "Power"]
    assert compass_setup_needed(values) and accel_setup_needed(values)
