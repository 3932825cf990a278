"""What the bridge knows about the vehicle: the latest state, samples and health from Zenoh.

Everything here is judged on the bridge's monotonic clock at receipt (``now``), so a stalled
estimator or driver shows up as stale whatever its own time stamps say. The state is also
judged by its own sensor time against the wall clock: one that arrives on time but is old
(an estimator catching up after a hang, a flood, a clock fault) is not sent as current, nor
is one the estimator flagged invalid. The World turns the
inputs into the honest flags the MAVLink side reports (SYS_STATUS bits, EKF_STATUS_REPORT
flags, HEARTBEAT system status) and into events (STATUSTEXT): sensor lost or back, filter
reset, estimator mode change, thrusters enabled/disabled/emergency stop.

Sensor names are the bus's: motionpak (gyro and accelerometer), depth (the pressure
transducer), tcm2 (compass, inclinometer, magnetometer). The estimator's per-sensor dictionaries
(test_ratios, sensors_ok) are matched by name fragments (ALIASES): the estimator's "imu" counts
for the MotionPak, "magnetometer", "inclinometer" and "euler" for the TCM2.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

from gateway.contract.config import Config
from gateway.contract.schema import (DepthSample, DriverHealth, EstimatorHealth, MotionPakSample, Tcm2Sample,
                            ThrustSample, VehicleState)

from . import mavlink as mav

SENSORS = ("motionpak", "depth", "tcm2")
# Name fragments that tie an estimator/driver key to a bus sensor.
ALIASES = {
    "motionpak": ("motionpak", "imu", "gyro", "accel"),
    "depth": ("depth", "pressure"),
    "tcm2": ("tcm2", "compass", "heading", "mag", "tilt", "inclin", "euler"),
}
# DriverHealth is published at 1 Hz (gateway.contract.schema): three missed reports mean the driver is gone.
HEALTH_PERIOD_S = 1.0
HEALTH_STALE_S = 3 * HEALTH_PERIOD_S
# A state stamped further ahead of the wall clock than this is a clock fault, not news.
STATE_FUTURE_S = 1.0


@dataclass
class SensorStatus:
    present: bool
    enabled: bool
    healthy: bool


def matches(key: str, sensor: str) -> bool:
    k = key.lower()
    return any(a in k for a in ALIASES[sensor])


class World:
    def __init__(self, cfg: Config, wall_clock=time.time):
        self.cfg = cfg
        self.wall_clock = wall_clock
        self.state: VehicleState | None = None
        self.state_rx = -math.inf
        self.states = 0
        self.estimator: EstimatorHealth | None = None
        self.estimator_rx = -math.inf
        self.drivers: dict[str, tuple[DriverHealth, float]] = {}
        self.samples: dict[str, object] = {}
        self.sample_rx = {s: -math.inf for s in SENSORS}
        self.valid_rx = {s: -math.inf for s in SENSORS}
        self.thrust: ThrustSample | None = None
        self.thrust_rx = -math.inf
        self.events: deque[tuple[int, str]] = deque(maxlen=64)
        self._lost = {s: False for s in SENSORS}
        self._state_lost = False
        self._state_invalid = ""
        self._quarantined: list[str] = []
        self._started = ""
        self._mode: str | None = None
        self._resets: int | None = None
        self._thrusters: str | None = None
        self._drivers_up: dict[str, bool] = {}

    # ------------------------------------------------------------------ inputs

    def on_state(self, msg: VehicleState, now: float) -> None:
        if not msg.valid:
            if not self._state_invalid:
                self.events.append((mav.MAV_SEVERITY_CRITICAL, f"Estimator state invalid: {msg.invalid_reason}"))
            self._state_invalid = msg.invalid_reason or "invalid"
            self.state = None   # the last valid one is stale by now: nothing to navigate on
            return
        if self._state_invalid:
            self._state_invalid = ""
            self.events.append((mav.MAV_SEVERITY_INFO, "Estimator state valid again"))
        self.state, self.state_rx = msg, now
        self.states += 1
        if self._mode is not None and msg.mode != self._mode:
            self.events.append((mav.MAV_SEVERITY_NOTICE, f"Estimator mode: {self._mode} -> {msg.mode}"))
        self._mode = msg.mode
        if self._state_lost and self.state_fresh(now):
            self._state_lost = False
            self.events.append((mav.MAV_SEVERITY_INFO, "Estimator state back"))

    def on_estimator(self, msg: EstimatorHealth, now: float) -> None:
        if self._resets is not None and msg.resets > self._resets:
            why = f": {msg.last_reset_reason}" if msg.last_reset_reason else ""
            self.events.append((mav.MAV_SEVERITY_WARNING, f"Estimator reset{why}"))
        self._resets = msg.resets
        for name in sorted(set(msg.quarantined) ^ set(self._quarantined)):
            self.events.append((mav.MAV_SEVERITY_CRITICAL, f"Estimator quarantined {name} input") if name in
                               msg.quarantined else (mav.MAV_SEVERITY_NOTICE, f"Estimator takes {name} again"))
        self._quarantined = list(msg.quarantined)
        if msg.started and msg.started != self._started:
            self.events.append((mav.MAV_SEVERITY_NOTICE if msg.started.startswith("resumed") else
                                mav.MAV_SEVERITY_WARNING, f"Estimator {msg.started}"[:50]))
        self._started = msg.started
        self.estimator, self.estimator_rx = msg, now

    def on_driver(self, msg: DriverHealth, now: float) -> None:
        was = self._drivers_up.get(msg.driver)
        if was is not None and was != msg.connected:
            self.events.append((mav.MAV_SEVERITY_INFO if msg.connected else mav.MAV_SEVERITY_WARNING,
                                f"Driver {msg.driver} {'connected' if msg.connected else 'disconnected'}"))
        self._drivers_up[msg.driver] = msg.connected
        self.drivers[msg.driver] = (msg, now)

    def on_sample(self, msg, now: float) -> None:
        if isinstance(msg, ThrustSample):
            self.thrust, self.thrust_rx = msg, now
            self._thruster_event()
            return
        name = {MotionPakSample: "motionpak", DepthSample: "depth", Tcm2Sample: "tcm2"}[type(msg)]
        self.samples[name] = msg
        self.sample_rx[name] = now
        if _sample_valid(name, msg):
            self.valid_rx[name] = now
            if self._lost[name]:
                self._lost[name] = False
                self.events.append((mav.MAV_SEVERITY_INFO, f"Sensor back: {name}"))

    # ------------------------------------------------------------------ judgements

    def state_fresh(self, now: float) -> bool:
        """A valid state received within state_timeout_s whose sensor time is as recent."""
        if self.state is None or now - self.state_rx > self.cfg.mavlink.state_timeout_s:
            return False
        age = self.wall_clock() - self.state.t_s
        return -STATE_FUTURE_S <= age <= self.cfg.mavlink.state_timeout_s

    def sensor_fresh(self, name: str, now: float) -> bool:
        return now - self.valid_rx[name] <= self.cfg.estimator.sensor_lost_s

    def check(self, now: float) -> None:
        """Turn silences into events: sensor lost, estimator state lost."""
        for s in SENSORS:
            if not self._lost[s] and self.valid_rx[s] > -math.inf and not self.sensor_fresh(s, now):
                self._lost[s] = True
                self.events.append((mav.MAV_SEVERITY_WARNING, f"Sensor lost: {s}"))
        if self.state is not None and not self._state_lost and not self.state_fresh(now):
            self._state_lost = True
            self.events.append((mav.MAV_SEVERITY_CRITICAL, "Estimator state lost"))
        if self.thrust is not None:
            self._thruster_event(now)

    def _driver_up(self, sensor: str, now: float) -> bool | None:
        """True/False from a fresh DriverHealth serving this sensor, None when there is none.

        The TCM2 has its own driver; the MotionPak and depth transducer share the CAN driver,
        so a driver whose name matches no sensor is taken to serve both.
        """
        verdicts = []
        for name, (h, rx) in self.drivers.items():
            if name == "mavlink" or now - rx > HEALTH_STALE_S:
                continue
            serves = matches(name, sensor) or (sensor != "tcm2" and not matches(name, "tcm2"))
            if serves:
                verdicts.append(h.connected)
        return any(verdicts) if verdicts else None

    def _estimator_says_ok(self, sensor: str, now: float) -> bool:
        e = self.estimator
        if e is None or now - self.estimator_rx > HEALTH_STALE_S:
            return True  # no opinion
        ok = [v for k, v in e.sensors_ok.items() if matches(k, sensor)]
        return all(ok) if ok else True

    def sensor_status(self, sensor: str, now: float) -> SensorStatus:
        """Every Kambara sensor is fitted (present); enabled = its driver is up (or, without
        driver reports, samples arrive); healthy = valid samples within sensor_lost_s and the
        estimator does not call it bad."""
        up = self._driver_up(sensor, now)
        fresh = self.sensor_fresh(sensor, now)
        enabled = up if up is not None else now - self.sample_rx[sensor] <= self.cfg.estimator.sensor_lost_s
        return SensorStatus(True, bool(enabled), bool(enabled and fresh and self._estimator_says_ok(sensor, now)))

    def gyro_accel_status(self, now: float) -> tuple[SensorStatus, SensorStatus]:
        base = self.sensor_status("motionpak", now)
        s = self.samples.get("motionpak")
        gyro_ok = accel_ok = base.healthy
        if isinstance(s, MotionPakSample):
            gyro_ok = gyro_ok and s.rate_body_rad_s is not None and not any(s.gyro_clipped)
            accel_ok = accel_ok and s.specific_force_body_m_s2 is not None and not any(s.accel_clipped)
        return (SensorStatus(True, base.enabled, gyro_ok), SensorStatus(True, base.enabled, accel_ok))

    def ahrs_status(self, now: float) -> SensorStatus:
        # Healthy: a fresh state whose sensor innovations are inside their gates (the
        # estimator's pseudo-measurements, zero velocity and the like, do not count).
        fresh = self.state_fresh(now)
        ratios_ok = all(self.test_ratio(s, now) < 1.0 for s in SENSORS)
        return SensorStatus(True, fresh, fresh and ratios_ok)

    def test_ratio(self, sensor: str, now: float) -> float:
        e = self.estimator
        if e is None or now - self.estimator_rx > HEALTH_STALE_S:
            return 0.0
        vals = [v for k, v in e.test_ratios.items() if matches(k, sensor)]
        return max(vals) if vals else 0.0

    def compass(self, now: float) -> str:
        """The estimator's compass guard state (ekf/compass.py): ok, disturbed or relearning."""
        e = self.estimator
        if e is None or now - self.estimator_rx > HEALTH_STALE_S:
            return "ok"
        return e.compass

    def armed(self, now: float) -> bool:
        t = self.thrust
        return (t is not None and now - self.thrust_rx <= self.cfg.estimator.thrust_stale_s
                and t.enabled and not t.emergency_stop)

    def any_lost(self, now: float) -> bool:
        return any(self._lost.values()) or self._state_lost or (
            self.thrust is not None and self.thrust.emergency_stop)

    def _thruster_event(self, now: float | None = None) -> None:
        t = self.thrust
        stale = now is not None and now - self.thrust_rx > self.cfg.estimator.thrust_stale_s
        what = "silent" if stale else ("emergency stop" if t.emergency_stop else
                                       "enabled" if t.enabled else "disabled")
        if what != self._thrusters:
            if self._thrusters is not None or what == "emergency stop":
                sev = {"emergency stop": mav.MAV_SEVERITY_CRITICAL, "silent": mav.MAV_SEVERITY_WARNING,
                       "enabled": mav.MAV_SEVERITY_NOTICE, "disabled": mav.MAV_SEVERITY_NOTICE}[what]
                self.events.append((sev, f"Thrusters {what}"))
            self._thrusters = what


def _sample_valid(name: str, msg) -> bool:
    if name == "motionpak":
        return msg.valid and msg.rate_body_rad_s is not None and msg.specific_force_body_m_s2 is not None
    if name == "depth":
        return msg.valid and not msg.clipped
    return msg.heading_valid and msg.heading_mag_rad is not None
