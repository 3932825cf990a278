"""Telemetry: MAVLink messages built from the World, and the stream scheduler.

Streams follow ArduPilot's groups so that REQUEST_DATA_STREAM (what QGroundControl sends to an
ArduPilot vehicle at connect) means what it means to ArduSub, with ArduSub's default rates from
the [mavlink] section (SR0_* parameters):

    RAW_SENSORS      SCALED_IMU, SCALED_PRESSURE(2)              raw_sensors_rate_hz     (2)
    EXTENDED_STATUS  SYS_STATUS                                  extended_status_rate_hz (2)
    POSITION         GLOBAL_POSITION_INT, LOCAL_POSITION_NED,
                     ODOMETRY                                    position_rate_hz        (3)
    EXTRA1           ATTITUDE, ATTITUDE_QUATERNION               attitude_rate_hz        (10)
    EXTRA2           VFR_HUD                                     hud_rate_hz             (10)
    EXTRA3           SYSTEM_TIME, EKF_STATUS_REPORT,
                     BATTERY_STATUS                              extra3_rate_hz          (3)
    (none)           HEARTBEAT heartbeat_rate_hz; HOME_POSITION, EXTENDED_SYS_STATE only when
                     asked (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE), as ArduPilot does.

SET_MESSAGE_INTERVAL overrides one message's rate. Messages made from the state are sent when a
new state arrives and the message is due, so a message carries a state at most one processing
delay old (no resampling, no repeats: above the state rate a message goes at the state rate).
SCALED_IMU follows the MotionPak samples and SCALED_PRESSURE the depth samples the same way.
Their time fields (time_boot_ms; ODOMETRY's time_usec, Unix time) are the sensor time of
the state or sample they carry, on the vehicle's clock, not the time of sending.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from ekf.quat import quat_to_rot
from gateway.contract.config import Config, Mavlink
from gateway.contract.schema import DepthSample, MotionPakSample, Tcm2Sample

from . import mavlink as mav
from .world import World

G0_M_S2 = 9.80665             # standard gravity: MAVLink accelerations are in milli-g
# WGS-84 ellipsoid for the local flat-earth step NED offset -> latitude/longitude.
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3

UINT16_MAX = 65535
INT16_MAX = 32767

# ArduPilot stream groups (MAV_DATA_STREAM ids) and the config key holding each default rate.
GROUPS = {
    mav.MAV_DATA_STREAM_RAW_SENSORS: "raw_sensors_rate_hz",
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: "extended_status_rate_hz",
    mav.MAV_DATA_STREAM_POSITION: "position_rate_hz",
    mav.MAV_DATA_STREAM_EXTRA1: "attitude_rate_hz",
    mav.MAV_DATA_STREAM_EXTRA2: "hud_rate_hz",
    mav.MAV_DATA_STREAM_EXTRA3: "extra3_rate_hz",
}


@dataclass(frozen=True)
class Spec:
    group: int | None       # MAV_DATA_STREAM id, None: own rate (HEARTBEAT) or on request only
    trigger: str            # "state" | "motionpak" | "depth" | "timer"
    build: str              # Telemetry method name


SPECS: dict[int, Spec] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: Spec(None, "timer", "heartbeat"),
    mav.MAVLINK_MSG_ID_SYS_STATUS: Spec(mav.MAV_DATA_STREAM_EXTENDED_STATUS, "timer", "sys_status"),
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: Spec(mav.MAV_DATA_STREAM_EXTRA3, "timer", "system_time"),
    mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT: Spec(mav.MAV_DATA_STREAM_EXTRA3, "timer", "ekf_status_report"),
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: Spec(mav.MAV_DATA_STREAM_EXTRA3, "timer", "battery_status"),
    mav.MAVLINK_MSG_ID_HOME_POSITION: Spec(None, "timer", "home_position"),
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: Spec(None, "timer", "extended_sys_state"),
    mav.MAVLINK_MSG_ID_ATTITUDE: Spec(mav.MAV_DATA_STREAM_EXTRA1, "state", "attitude"),
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: Spec(mav.MAV_DATA_STREAM_EXTRA1, "state", "attitude_quaternion"),
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: Spec(mav.MAV_DATA_STREAM_POSITION, "state", "local_position_ned"),
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: Spec(mav.MAV_DATA_STREAM_POSITION, "state", "global_position_int"),
    mav.MAVLINK_MSG_ID_ODOMETRY: Spec(mav.MAV_DATA_STREAM_POSITION, "state", "odometry"),
    mav.MAVLINK_MSG_ID_VFR_HUD: Spec(mav.MAV_DATA_STREAM_EXTRA2, "state", "vfr_hud"),
    mav.MAVLINK_MSG_ID_SCALED_IMU: Spec(mav.MAV_DATA_STREAM_RAW_SENSORS, "motionpak", "scaled_imu"),
    mav.MAVLINK_MSG_ID_SCALED_PRESSURE: Spec(mav.MAV_DATA_STREAM_RAW_SENSORS, "depth", "scaled_pressure"),
    mav.MAVLINK_MSG_ID_SCALED_PRESSURE2: Spec(mav.MAV_DATA_STREAM_RAW_SENSORS, "depth", "scaled_pressure2"),
}

# The gateway does not fly the vehicle: it reports ArduSub's MANUAL (no stabilisation by the
# autopilot). See docs/mavlink.md "HEARTBEAT".
CUSTOM_MODE = mav.SUB_MODE_MANUAL


def ned_to_lat_lon(lat0_deg: float, lon0_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """Origin plus a small NED offset, on the WGS-84 ellipsoid (flat earth around the origin):
    dlat = north / R_M, dlon = east / (R_N cos lat), with the meridian and prime-vertical radii
    R_M = a (1 - e^2) / (1 - e^2 sin^2 lat)^1.5 and R_N = a / sqrt(1 - e^2 sin^2 lat)."""
    lat = math.radians(lat0_deg)
    w = 1.0 - WGS84_E2 * math.sin(lat) ** 2
    r_m = WGS84_A_M * (1.0 - WGS84_E2) / w ** 1.5
    r_n = WGS84_A_M / math.sqrt(w)
    return (lat0_deg + math.degrees(north_m / r_m),
            lon0_deg + math.degrees(east_m / (r_n * math.cos(lat))))


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _heading_deg(st) -> float:
    """A state's true heading in degrees, 0..360: the unit of GLOBAL_POSITION_INT's hdg and
    VFR_HUD's heading."""
    return math.degrees(st.euler_rad[2]) % 360.0


class Telemetry:
    """Message builders. Each returns a pymavlink message, or None when there is nothing
    honest to send (no state yet, a partial sample)."""

    def __init__(self, cfg: Config, world: World, boot_s: float | None = None):
        self.cfg = cfg
        self.world = world
        self.boot_s = time.monotonic() if boot_s is None else boot_s
        self.boot_wall_s = time.time() - (time.monotonic() - self.boot_s)   # boot on the sensors' clock
        self.load_pct = 0.0          # bridge loop busy fraction, set by the bridge
        self.comm_errors = 0         # corrupt packets received, set by the bridge
        self.comm_total = 0
        self._vned: tuple[object, np.ndarray] = (None, np.zeros(3))

    def boot_ms(self, now: float) -> int:
        return int((now - self.boot_s) * 1000.0) & 0xFFFFFFFF

    def sensor_boot_ms(self, t_s: float) -> int:
        """A sensor time (the vehicle's wall clock, s) as time_boot_ms: what a message built
        from a state or a sample carries, so a receiver can tell how old its content is."""
        return int(max(0.0, t_s - self.boot_wall_s) * 1000.0) & 0xFFFFFFFF

    def _state(self, now: float):
        w = self.world
        return w.state if w.state_fresh(now) else None

    # ---------------------------------------------------------------- status

    def heartbeat(self, now: float):
        w = self.world
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if w.armed(now):
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if w.state is None:
            status = mav.MAV_STATE_BOOT
        elif w.any_lost(now) or not w.state_fresh(now):
            status = mav.MAV_STATE_CRITICAL
        elif w.armed(now):
            status = mav.MAV_STATE_ACTIVE
        else:
            status = mav.MAV_STATE_STANDBY
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             base, CUSTOM_MODE, status, 3)

    def sensor_bits(self, now: float) -> tuple[int, int, int]:
        w = self.world
        gyro, accel = w.gyro_accel_status(now)
        pairs = [(mav.MAV_SYS_STATUS_SENSOR_3D_GYRO, gyro), (mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL, accel),
                 (mav.MAV_SYS_STATUS_SENSOR_3D_MAG, w.sensor_status("tcm2", now)),
                 (mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE, w.sensor_status("depth", now)),
                 (mav.MAV_SYS_STATUS_AHRS, w.ahrs_status(now))]
        # No geofence: not present, not enabled, and (as ArduPilot reports it) healthy, i.e.
        # not breached; without the health bit MAVProxy announces "fence breach".
        present = enabled = 0
        health = mav.MAV_SYS_STATUS_GEOFENCE
        for bit, st in pairs:
            present |= bit if st.present else 0
            enabled |= bit if st.enabled else 0
            health |= bit if st.healthy else 0
        return present, enabled, health

    def sys_status(self, now: float):
        present, enabled, health = self.sensor_bits(now)
        drop = int(10000 * self.comm_errors / self.comm_total) if self.comm_total else 0
        # No battery is monitored by the gateway: voltage UINT16_MAX, current and remaining -1.
        return mav.MAVLink_sys_status_message(present, enabled, health, min(1000, int(self.load_pct * 10)),
                                              UINT16_MAX, -1, -1, min(10000, drop),
                                              min(UINT16_MAX, self.comm_errors), 0, 0, 0, 0)

    def system_time(self, now: float):
        return mav.MAVLink_system_time_message(int(time.time() * 1e6), self.boot_ms(now))

    def ekf_flags(self, now: float) -> int:
        """EKF_STATUS_REPORT flags from the estimator's own mode and health:

        - ATTITUDE while the heading is aided: the TCM2 is in use (fresh, the estimator has it
          OK), inside its gate and its field trusted (the compass guard's state "ok", not
          "disturbed" or "relearning" a hard iron); without it the heading is integrated gyro only.
        - VELOCITY_VERT, POS_VERT_ABS while the depth transducer is healthy.
        - "model" mode (thrust known): horizontal velocity from the vehicle model, position
          dead-reckoned from the start point: VELOCITY_HORIZ, POS_HORIZ_REL, PRED_POS_HORIZ_REL.
        - "kinematic" mode (no thrust, IMU-driven): no horizontal velocity aid, the filter holds
          the position with zero-velocity and bounded-velocity updates: CONST_POS_MODE.
        """
        w = self.world
        if not w.state_fresh(now):
            return mav.EKF_UNINITIALIZED
        flags = 0
        if w.sensor_status("tcm2", now).healthy and w.test_ratio("tcm2", now) < 1.0 and w.compass(now) == "ok":
            flags |= mav.EKF_ATTITUDE
        if w.sensor_status("depth", now).healthy:
            flags |= mav.EKF_VELOCITY_VERT | mav.EKF_POS_VERT_ABS
        if w.state.mode == "model":
            flags |= mav.EKF_VELOCITY_HORIZ | mav.EKF_POS_HORIZ_REL | mav.EKF_PRED_POS_HORIZ_REL
        else:
            flags |= mav.EKF_CONST_POS_MODE
        return flags

    def ekf_status_report(self, now: float):
        w = self.world
        # ArduPilot puts normalised innovation test ratios in the "variance" fields (1 = at the
        # gate); so does the bridge, from the estimator's per-sensor test ratios.
        # A distrusted field (the compass guard) reads as at the gate: compass_variance >= 1.
        compass = w.test_ratio("tcm2", now)
        if w.compass(now) != "ok":
            compass = max(compass, 1.0)
        return mav.MAVLink_ekf_status_report_message(
            self.ekf_flags(now), w.test_ratio("motionpak", now), 0.0, w.test_ratio("depth", now),
            compass, 0.0, 0.0)

    def battery_status(self, now: float):
        # Sent so that a GCS expecting ArduPilot's BATTERY_STATUS (QGroundControl restarts its
        # stream requests when it misses one for 10 s) sees it; every field says "not measured".
        return mav.MAVLink_battery_status_message(
            0, mav.MAV_BATTERY_FUNCTION_UNKNOWN, mav.MAV_BATTERY_TYPE_UNKNOWN, INT16_MAX,
            [UINT16_MAX] * 10, -1, -1, -1, -1, 0, mav.MAV_BATTERY_CHARGE_STATE_UNDEFINED,
            [0] * 4, 0, 0)

    def home_position(self, now: float):
        s = self.cfg.site
        # Home = the configured origin at the surface; local NED (0, 0, 0) is the start point.
        return mav.MAVLink_home_position_message(
            int(round(s.latitude_deg * 1e7)), int(round(s.longitude_deg * 1e7)),
            int(round(s.altitude_m * 1000)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(time.time() * 1e6))

    def extended_sys_state(self, now: float):
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, mav.MAV_LANDED_STATE_UNDEFINED)

    # ---------------------------------------------------------------- state

    def attitude(self, now: float):
        st = self._state(now)
        if st is None:
            return None
        r, p, y = st.euler_rad
        return mav.MAVLink_attitude_message(self.sensor_boot_ms(st.t_s), r, p, wrap_pi(y), *st.rate_body_rad_s)

    def attitude_quaternion(self, now: float):
        st = self._state(now)
        if st is None:
            return None
        return mav.MAVLink_attitude_quaternion_message(self.sensor_boot_ms(st.t_s), *st.quaternion_wxyz,
                                                       *st.rate_body_rad_s, [0.0, 0.0, 0.0, 0.0])

    def _velocity_ned(self, st) -> np.ndarray:
        """v_NED = R(q) v_B, once per state (three messages use it)."""
        if self._vned[0] is not st:
            self._vned = (st, quat_to_rot(np.asarray(st.quaternion_wxyz)) @ np.asarray(st.velocity_body_m_s))
        return self._vned[1]

    def local_position_ned(self, now: float):
        st = self._state(now)
        if st is None:
            return None
        v = self._velocity_ned(st)
        return mav.MAVLink_local_position_ned_message(self.sensor_boot_ms(st.t_s), *st.position_ned_m, *v)

    def global_position_int(self, now: float):
        st = self._state(now)
        if st is None:
            return None
        s = self.cfg.site
        n, e, depth = st.position_ned_m
        lat, lon = ned_to_lat_lon(s.latitude_deg, s.longitude_deg, n, e)
        v = self._velocity_ned(st)
        hdg = int(round(_heading_deg(st) * 100.0)) % 36000
        return mav.MAVLink_global_position_int_message(
            self.sensor_boot_ms(st.t_s), int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round((s.altitude_m - depth) * 1000.0)), int(round(-depth * 1000.0)),
            *(int(round(c * 100.0)) for c in v), hdg)

    def odometry(self, now: float):
        st = self._state(now)
        if st is None:
            return None
        pose = _diag_cov([*st.sd_position_m, *st.sd_euler_rad])
        vel = _diag_cov([*st.sd_velocity_body_m_s, *st.sd_rate_body_rad_s])
        e = self.world.estimator
        resets = (e.resets if e is not None else 0) & 0xFF
        # Pose in local NED about the start point, twist in the body frame (FRD).
        return mav.MAVLink_odometry_message(
            int(st.t_s * 1e6), mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, *st.position_ned_m,
            list(st.quaternion_wxyz), *st.velocity_body_m_s, *st.rate_body_rad_s, pose, vel,
            resets, mav.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0)

    def vfr_hud(self, now: float):
        st = self._state(now)
        if st is None:
            return None
        v = self._velocity_ned(st)
        thrust = self.world.thrust
        throttle = 0
        if thrust is not None and self.world.armed(now):
            throttle = int(round(sum(abs(d) for d in thrust.demand_pct) / len(thrust.demand_pct)))
        # "airspeed" is the speed through the water (the model's body velocity), groundspeed its
        # horizontal part over the ground, climb = -down velocity, alt = MSL of the centre of mass.
        return mav.MAVLink_vfr_hud_message(
            float(np.linalg.norm(st.velocity_body_m_s)), float(math.hypot(v[0], v[1])),
            int(round(_heading_deg(st))) % 360, throttle,
            self.cfg.site.altitude_m - st.position_ned_m[2], float(-v[2]))

    # ---------------------------------------------------------------- samples

    def scaled_imu(self, now: float):
        w = self.world
        s = w.samples.get("motionpak")
        if not isinstance(s, MotionPakSample) or s.rate_body_rad_s is None or s.specific_force_body_m_s2 is None:
            return None
        acc = [int(round(f / G0_M_S2 * 1000.0)) for f in s.specific_force_body_m_s2]   # mG
        gyr = [int(round(r * 1000.0)) for r in s.rate_body_rad_s]                      # mrad/s
        mag = [0, 0, 0]
        t = w.samples.get("tcm2")
        if isinstance(t, Tcm2Sample) and t.field_body_ut is not None and t.field_valid \
                and now - w.sample_rx["tcm2"] <= self.cfg.estimator.sensor_lost_s:
            mag = [int(round(b * 10.0)) for b in t.field_body_ut]                      # 1 uT = 10 mgauss
        temp = 0  # MAVLink: 0 = no temperature; a real 0.00 degC is sent as 1
        if s.temperature_c is not None:
            temp = int(round(s.temperature_c * 100.0)) or 1
        return mav.MAVLink_scaled_imu_message(self.sensor_boot_ms(s.t_s), *_i16(acc), *_i16(gyr), *_i16(mag), temp)

    def _depth_pressure_hpa(self) -> tuple[float, float] | None:
        """(absolute, gauge) hPa of the depth transducer's reading: the pressure of its depth
        below the surface zero, bias removed (depth_m), so that depth = gauge / (rho g) is the
        depth the estimator fused. The raw gauge pressure before the surface zero is not a
        depth (it also holds the start-up offset) and stays on Zenoh."""
        s = self.world.samples.get("depth")
        if not isinstance(s, DepthSample):
            return None
        gauge_pa = s.depth_m * self.cfg.vehicle.water_density_kg_m3 * G0_M_S2
        return (self.cfg.mavlink.surface_pressure_pa + gauge_pa) / 100.0, gauge_pa / 100.0

    def _depth_boot_ms(self, now: float) -> int:
        s = self.world.samples.get("depth")
        return self.sensor_boot_ms(s.t_s) if isinstance(s, DepthSample) else self.boot_ms(now)

    def scaled_pressure(self, now: float):
        p = self._depth_pressure_hpa()
        if p is None:
            return None
        # The transducer has no temperature channel: temperature 0 = not available.
        return mav.MAVLink_scaled_pressure_message(self._depth_boot_ms(now), p[0], p[1], 0, 0)

    def scaled_pressure2(self, now: float):
        # ArduSub sends its external depth sensor as SCALED_PRESSURE2 (SCALED_PRESSURE is the
        # enclosure's barometer, which the Kambara lacks): both carry the one transducer.
        p = self._depth_pressure_hpa()
        if p is None:
            return None
        return mav.MAVLink_scaled_pressure2_message(self._depth_boot_ms(now), p[0], p[1], 0, 0)

    def build(self, msgid: int, now: float):
        return getattr(self, SPECS[msgid].build)(now)


def _diag_cov(sd: list[float]) -> list[float]:
    """Upper-triangular row-major 6x6 covariance (MAVLink ODOMETRY) with only the diagonal."""
    out = [0.0] * 21
    for i, (k, s) in enumerate(zip((0, 6, 11, 15, 18, 20), sd)):
        out[k] = float(s) ** 2
    return out


def _i16(v: list[int]) -> list[int]:
    return [max(-32768, min(32767, x)) for x in v]


class Scheduler:
    """Which message is due when: group rates (REQUEST_DATA_STREAM, SR0_*) and per-message
    interval overrides (SET_MESSAGE_INTERVAL)."""

    def __init__(self, cfg: Config):
        m = cfg.mavlink
        self.group_hz = {g: float(getattr(m, key)) for g, key in GROUPS.items()}
        # A GCS's REQUEST_DATA_STREAM / SET_MESSAGE_INTERVAL is held to the rate range the
        # configuration allows for the same group (SR0_*): a 1 us interval would otherwise
        # turn the bridge loop into a busy loop flooding the link.
        ranges = {f.name: f.metadata.get("range", (0.0, math.inf)) for f in dataclasses.fields(Mavlink)}
        self.max_group_hz = {g: ranges[key][1] for g, key in GROUPS.items()}
        self.max_own_hz = ranges["heartbeat_rate_hz"][1]   # messages without a group
        self.heartbeat_hz = m.heartbeat_rate_hz
        self.override_s: dict[int, float | None] = {}   # msgid -> interval s, None = disabled
        self.next_due: dict[int, float] = {}

    def interval_s(self, msgid: int) -> float | None:
        """Current interval in seconds, None when the message is not streamed."""
        if msgid in self.override_s:
            return self.override_s[msgid]
        spec = SPECS.get(msgid)
        if spec is None:
            return None
        if msgid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return 1.0 / self.heartbeat_hz
        hz = self.group_hz.get(spec.group, 0.0) if spec.group is not None else 0.0
        return 1.0 / hz if hz > 0 else None

    def set_group_rate(self, group: int, hz: float) -> None:
        groups = list(GROUPS) if group == mav.MAV_DATA_STREAM_ALL else [group]
        for g in groups:
            if g in self.group_hz:
                self.group_hz[g] = min(self.max_group_hz[g], max(0.0, float(hz)))
                for msgid, spec in SPECS.items():
                    if spec.group == g:
                        self.next_due.pop(msgid, None)

    def set_interval(self, msgid: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 disable, 0 back to the default, >0 interval."""
        if msgid not in SPECS:
            return False
        if interval_us == 0:
            self.override_s.pop(msgid, None)
        elif interval_us < 0:
            self.override_s[msgid] = None
        else:
            group = SPECS[msgid].group
            max_hz = self.max_own_hz if group is None else self.max_group_hz[group]
            self.override_s[msgid] = max(interval_us / 1e6, 1.0 / max_hz)
        self.next_due.pop(msgid, None)
        return True

    def due(self, msgid: int, now: float) -> bool:
        """True when the message should go now; advances its schedule. The schedule keeps the
        average rate (next += interval) and resynchronises after a gap longer than one interval."""
        iv = self.interval_s(msgid)
        if iv is None:
            return False
        nxt = self.next_due.get(msgid)
        if nxt is None or now - nxt > iv:
            self.next_due[msgid] = now + iv
            return True
        if now >= nxt:
            self.next_due[msgid] = nxt + iv
            return True
        return False

    def next_deadline(self, trigger: str = "timer") -> float:
        times = [self.next_due.get(m, 0.0) for m, s in SPECS.items()
                 if s.trigger == trigger and self.interval_s(m) is not None]
        return min(times) if times else math.inf

    def messages(self, trigger: str) -> list[int]:
        return [m for m, s in SPECS.items() if s.trigger == trigger]
