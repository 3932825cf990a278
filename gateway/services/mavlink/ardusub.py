"""The ArduSub parameters QGroundControl and MAVProxy read at connect, with the gateway's meaning.

QGroundControl's ArduSub support decides from a few ArduPilot parameters whether a setup page
"requires setup" and warns on every connect when one does or when one is missing
(src/AutoPilotPlugins/APM: APMSensorsComponent, APMPowerComponent, their summaries, the Sub
safety summary); MAVProxy warns "Arming checks disabled" without ARMING_CHECK. Each is served
here, read-only, with what it means on the Kambara:

- compass: COMPASS_DEV_ID is the TCM2 (an ArduPilot device id: bus type SERIAL, bus = the
  serial port's number), COMPASS_USE 1 (the estimator fuses it); COMPASS_OFS_* is the
  configured hard iron as ArduPilot's offset, the value *added* to a reading, in milligauss
  (-10 x ``calibration.mag_hard_iron_ut``). No second or third compass (DEV_ID2/3 = 0).
- accelerometer: INS_ACCOFFS_* is ``calibration.accel_bias_m_s2`` (ArduPilot subtracts it from
  a reading), INS_ACCSCAL_* the diagonal of the inverse sensitivity (ArduPilot multiplies by
  it); cross-axis and temperature terms have no ArduPilot parameter.
  An uncalibrated unit (all zero) is reported as such: QGC then asks for calibration, which is
  what ``kambara calibrate`` gives.
- battery: no battery is monitored (BATT_MONITOR 0 = disabled); BATT_CAPACITY is the pack the
  vehicle file names (``mavlink.battery_capacity_mah``, 0 = not given: QGC asks for its setup).
- failsafes: the gateway takes no failsafe action; every FS_* enable is 0 (disabled) and the
  thresholds have no function. ARMING_CHECK 1: the gateway arms nothing and skips no check (what
  HEARTBEAT calls armed is the thruster controller's enable).
- frame: FRAME_CONFIG 7 (custom: the Kambara's five thrusters are no ArduSub frame).
- compass summary: COMPASS_PRIMARY 0 and COMPASS_PRIO1_ID the TCM2, COMPASS_EXTERNAL 1 (a module
  of its own), COMPASS_ORIENT 0 (the driver already rotates it into the body frame).
- outputs: SERVO5..14_FUNCTION 0 (disabled: the gateway drives no lights or servos).
They are read-only: a set is refused with a STATUSTEXT saying so. Tuning (ATC_*, PSC_*) is not
served: the gateway controls nothing, and its own tunables are the KMB_* parameters.
"""
from __future__ import annotations

import re

import numpy as np

from gateway.contract.config import Config

from . import mavlink as mav
from .paramdef import INT32, REAL32, ParamDef

INT8, INT16 = mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_INT16
BUS_TYPE_SERIAL = 6           # ArduPilot AP_HAL::Device::BusType
FRAME_CUSTOM = 7              # ArduSub FRAME_CONFIG
UT_TO_MGAUSS = 10.0


def tcm2_device_id(cfg: Config) -> float:
    """ArduPilot's device id layout: bus type in bits 0-2, bus in bits 3-7 (the serial port's
    number, /dev/ttyS1 -> 1), address and device type 0 (ArduPilot has no TCM2 driver)."""
    m = re.search(r"(\d+)$", cfg.sensors.tcm2.port)
    bus = int(m.group(1)) % 32 if m else 0
    return float(BUS_TYPE_SERIAL | bus << 3)


def _const(value: float):
    return lambda cfg: value


def _hard_iron(i: int):
    return lambda cfg: -UT_TO_MGAUSS * float(cfg.calibration.mag_hard_iron_ut[i])


def _accel_offset(i: int):
    return lambda cfg: float(cfg.calibration.accel_bias_m_s2[i])


def _accel_scale(i: int):
    return lambda cfg: float(np.linalg.inv(np.asarray(cfg.calibration.accel_sensitivity))[i, i])


def _ro(name: str, ptype: int, fn, doc: str) -> ParamDef:
    return ParamDef(name, "", ptype, readonly=True, doc=doc, fn=fn)


ARDUSUB_DEFS: tuple[ParamDef, ...] = (
    _ro("COMPASS_DEV_ID", INT32, tcm2_device_id, "TCM2: ArduPilot device id, bus type serial"),
    _ro("COMPASS_DEV_ID2", INT32, _const(0.0), "no second compass"),
    _ro("COMPASS_DEV_ID3", INT32, _const(0.0), "no third compass"),
    _ro("COMPASS_USE", INT8, _const(1.0), "the estimator fuses the TCM2"),
    _ro("COMPASS_PRIMARY", INT8, _const(0.0), "the first compass, the TCM2"),
    _ro("COMPASS_PRIO1_ID", INT32, tcm2_device_id, "the TCM2 first"),
    _ro("COMPASS_PRIO2_ID", INT32, _const(0.0), "no second compass"),
    _ro("COMPASS_PRIO3_ID", INT32, _const(0.0), "no third compass"),
    _ro("COMPASS_EXTERNAL", INT8, _const(1.0), "a module of its own, not on a flight board"),
    _ro("COMPASS_ORIENT", INT8, _const(0.0), "none: the driver rotates the module into the body"),
    _ro("COMPASS_USE2", INT8, _const(0.0), "no second compass"),
    _ro("COMPASS_USE3", INT8, _const(0.0), "no third compass"),
    *(_ro(f"COMPASS_OFS_{a}", REAL32, _hard_iron(i), "hard iron as ArduPilot's offset, mGauss")
      for i, a in enumerate("XYZ")),
    *(_ro(f"COMPASS_OFS{n}_{a}", REAL32, _const(0.0), "no such compass")
      for n in (2, 3) for a in "XYZ"),
    *(_ro(f"INS_ACCOFFS_{a}", REAL32, _accel_offset(i), "accelerometer bias, m/s^2")
      for i, a in enumerate("XYZ")),
    *(_ro(f"INS_ACCSCAL_{a}", REAL32, _accel_scale(i), "inverse sensitivity, diagonal")
      for i, a in enumerate("XYZ")),
    _ro("BATT_MONITOR", INT8, _const(0.0), "no battery monitor"),
    _ro("BATT_CAPACITY", INT32, lambda cfg: float(round(cfg.mavlink.battery_capacity_mah)),
        "the pack fitted (mavlink.battery_capacity_mah), mAh"),
    _ro("ARMING_CHECK", INT32, _const(1.0), "the gateway arms nothing and skips no check"),
    *(_ro(name, INT8, _const(0.0), "no failsafe action: disabled")
      for name in ("FS_GCS_ENABLE", "FS_LEAK_ENABLE", "FS_PILOT_INPUT", "FS_PRESS_ENABLE",
                   "FS_TEMP_ENABLE", "FS_EKF_ACTION", "BATT_FS_LOW_ACT")),
    *(_ro(name, REAL32, _const(0.0), "no function: its failsafe is disabled")
      for name in ("FS_PRESS_MAX", "FS_TEMP_MAX", "FS_PILOT_TIMEOUT", "FS_EKF_THRESH",
                   "BATT_LOW_VOLT", "BATT_LOW_MAH", "LEAK1_LOGIC")),
    _ro("LEAK1_PIN", INT8, _const(-1.0), "no leak detector: disabled"),
    _ro("FRAME_CONFIG", INT8, _const(float(FRAME_CUSTOM)), "custom: five thrusters, no ArduSub frame"),
    *(_ro(f"SERVO{n}_FUNCTION", INT16, _const(0.0), "disabled: the gateway drives no output")
      for n in range(5, 15)),
)
