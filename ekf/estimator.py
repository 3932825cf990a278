"""The estimator around the filter: sensor-time ordering, modes, pseudo-measurements, the
NaN/PD guard and the bookkeeping that health reports. The same object runs live
(gateway/estimator_service.py) and offline (tools/replay.py).

Timing. Samples are pushed in arrival order; a buffer ordered on sensor time releases them
once the newest sensor time seen is ``reorder_window_s`` ahead (so a TCM2 word, whose sample time
is ~55 ms before its last byte arrives, still goes in before the IMU samples after it). The
filter predicts to each released sample's time; one older than the filter's time (it came
later than the window allows) is counted in ``late_dropped`` and dropped.

Modes. "model" while a fresh THRUST_CMD (not older than ``thrust_stale_s``) says the
thrusters are enabled, else "kinematic" (ekf/filter.py). Depth and TCM2 are reported lost
after ``sensor_lost_s`` of silence; the filter carries on without them.

Kinematic-mode aids (there is no velocity sensor): at rest (gyro and specific-force
magnitude steady over ``rest_window_s``) a zero-velocity and zero-rate update; in motion a
weak bounded-velocity prior every ``velocity_prior_interval_s``.
"""
from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ekf import conversion as cv
from ekf.filter import (_HEALTH, Innovation, _mask3, KambaraEKF, attitude_from_gravity_and_field,
                        tilt_compensated_heading)
from gateway.config import Config, ConfigError
from gateway.schema import (DepthSample, EstimatorHealth, MotionPakSample, Tcm2Sample, ThrustSample,
                            VehicleState)

log = logging.getLogger(__name__)

STATE_COLUMNS = ("t,x,y,z,qw,qx,qy,qz,roll_deg,pitch_deg,yaw_deg,u,v,w,p,q,r,temp_c,"
                 "sd_x,sd_y,sd_z,sd_roll_deg,sd_pitch_deg,sd_yaw_deg,sd_u,sd_v,sd_w").split(",")
SENSORS = ("imu", "depth", "magnetometer", "inclinometer", "euler", "zero_velocity", "zero_rate",
           "velocity_prior")
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO5 = (0.0,) * 5
# Order of simultaneous samples: thrust first (it is an input), then the IMU conversion.
_PRIORITY = {ThrustSample: 0, MotionPakSample: 1, DepthSample: 2, Tcm2Sample: 3}


def _not_finite_or_pd(xn: np.ndarray, dP: np.ndarray) -> bool:
    """The per-row guard: a non-finite state or covariance diagonal (their sum is not
    finite: it also trips if a sum of huge entries overflows), or a diagonal entry <= 0."""
    return not math.isfinite(float(xn.sum()) + float(dP.sum())) or dP.min() <= 0.0


class StateRows:
    """Rows of :data:`STATE_COLUMNS` in a float64 block the estimator fills in compiled code:
    no 27 Python floats and a tuple per conversion (~2 us a row), for a consumer that wants
    the values only (the replay's CSV). ``block[:len(rows)]`` are the rows so far;
    :meth:`clear` starts again in the same memory."""

    def __init__(self, capacity: int = 4096):
        self.block = np.empty((capacity, len(STATE_COLUMNS)))
        self.n = 0

    def __len__(self) -> int:
        return self.n

    def values(self) -> np.ndarray:
        return self.block[:self.n]

    def clear(self) -> None:
        self.n = 0

    def grow(self) -> np.ndarray:
        self.block = np.concatenate([self.block, np.empty_like(self.block)])
        return self.block

    def append(self, row) -> None:
        """One row's values (a producer other than the estimator, which writes in place)."""
        if self.n == len(self.block):
            self.grow()
        self.block[self.n] = row
        self.n += 1


@dataclass
class Counts:
    fused: Counter = field(default_factory=Counter)
    rejected: Counter = field(default_factory=Counter)     # gated per sensor
    skipped: Counter = field(default_factory=Counter)      # flagged invalid by the driver, not offered
    late_dropped: int = 0
    resets: int = 0
    conversions: int = 0
    mode_changes: int = 0
    time_in_mode_s: Counter = field(default_factory=Counter)
    last_reset_reason: str = ""


class Estimator:
    """Feed it driver samples (:meth:`push`); it calls ``on_state(row)`` once per MotionPak
    conversion with the values of :data:`STATE_COLUMNS` (a tuple of floats), or, given
    ``rows``, writes them into that :class:`StateRows` instead (then ``row`` and
    :meth:`vehicle_state` stay None: the live service uses ``on_state``)."""

    def __init__(self, cfg: Config, on_state=None, rows: StateRows | None = None):
        self.cfg = cfg
        est = cfg.estimator
        self.ekf = KambaraEKF(cfg)
        self.on_state = on_state
        self.rows = rows
        self.window_s = est.reorder_window_s
        self._counts = Counts()
        # The 100 Hz path's configuration and state, in the arrays its compiled step works on
        # (ekf/conversion.py: the last reading, its clipping, the rest and prior bookkeeping,
        # the row guard's ages, the state kept for a reset, counters to fold into _counts).
        self._ec = cv.config_vector(cfg, self.ekf.rate_hz)
        self._es = cv.state_vector()
        # Samples not yet fused, in release order: sensor time, then _PRIORITY, then arrival
        # (a heap's order on (t, priority, arrival); a sorted list is cheaper, as nearly all
        # arrive in order: an append). A list also keeps retune from replacing it.
        self._buffer: list = []
        self._tail_t = -math.inf
        self._newest = -math.inf
        self.initialised = False
        self.heading_known = False
        self._field: np.ndarray | None = None
        self._thrust: ThrustSample | None = None
        self._last_seen: dict[str, float] = {}
        self._last_depth_m: float | None = None
        self.mode = "kinematic"
        self._depth_rejects = 0
        self._tol = est.fuse_time_tolerance_s
        self._thrust_stale_s = est.thrust_stale_s
        if est.tcm2_fusion not in ("vector", "euler"):
            raise ConfigError(f"estimator.tcm2_fusion = {est.tcm2_fusion!r}: expected 'vector' or 'euler'")
        self.fusion = est.tcm2_fusion
        self.decl = math.radians(cfg.site.declination_deg)
        self.row: tuple | None = None
        self._es[cv.S_SD_AGE] = self._ec[cv.C_SD_EVERY]   # the first row computes the Euler sds
        self._row_buf = np.zeros((1, len(STATE_COLUMNS)))   # the row of on_state, before its tuple

    # ------------------------------------------------------------------ input

    def push(self, sample) -> None:
        """A driver sample in arrival order; fuses whatever the reorder window releases."""
        self.push_many((sample,))

    def push_many(self, samples) -> None:
        """:meth:`push` each of ``samples`` (in arrival order), the buffer's state in locals
        (the replay pushes a chunk at a time)."""
        buf, process, window_s = self._buffer, self._process, self.window_s
        tail_t, newest = self._tail_t, self._newest
        try:
            for sample in samples:
                t = sample.t_s
                priority = _PRIORITY[sample.__class__]   # KeyError: not a kind the estimator takes
                if not buf or t > tail_t:
                    buf.append(sample)
                    tail_t = t
                elif t == tail_t and priority >= _PRIORITY[buf[-1].__class__]:
                    buf.append(sample)
                else:
                    self._insert((t, priority), sample)
                if t > newest:
                    newest = t
                limit = newest - window_s
                while buf and buf[0].t_s <= limit:
                    process(buf.pop(0))
        finally:   # a sample that raises (counted by the service) leaves the buffer consistent
            self._tail_t, self._newest = tail_t, newest

    def flush(self) -> None:
        """Fuse everything still buffered (end of a replay)."""
        buf = self._buffer
        while buf:
            self._process(buf.pop(0))

    def _insert(self, key: tuple, sample) -> None:
        """A sample that arrived out of order: after every buffered one with a key <= its own."""
        buf = self._buffer
        i = len(buf)
        while i and (buf[i - 1].t_s, _PRIORITY[buf[i - 1].__class__]) > key:
            i -= 1
        buf.insert(i, sample)

    # ------------------------------------------------------------------ dispatch

    def _process(self, s) -> None:
        ekf = self.ekf
        if self.initialised and s.t_s < ekf.t - 1e-9:
            self._counts.late_dropped += 1
            return
        kind = type(s)
        if kind is MotionPakSample:
            self._imu(s)
        elif kind is ThrustSample:
            self._thrust = s
            self._last_seen["thrust"] = s.t_s
            self._es[cv.S_FORCE_CMD:cv.S_FORCE_CMD + 5] = self._thrust_force()
        elif not self.initialised:
            if kind is Tcm2Sample and s.field_valid and s.field_body_ut is not None:
                self._field = np.asarray(s.field_body_ut, dtype=float)
            return
        elif kind is DepthSample:
            self._depth(s)
        elif kind is Tcm2Sample:
            self._tcm2(s)

    def _predict_to(self, t: float, tolerance_s: float = 0.0) -> None:
        """Predict to ``t``; a measurement within ``tolerance_s`` of the filter time is fused
        at the filter time (a DEPTH frame follows its conversion by 0.75 ms: predicting the
        covariance over that would double the cost for nothing measurable)."""
        ekf = self.ekf
        if t <= ekf.t + tolerance_s:
            return
        if self.mode == "model":
            ekf.predict_model(t, self._thrust_force())
        else:   # on the last reading, as ekf/conversion.py holds it
            es = self._es
            clip = int(es[cv.S_GCLIP])
            ekf.predict_kinematic(t, es[cv.S_GYRO:cv.S_GYRO + 3].tolist(), es[cv.S_ACCEL:cv.S_ACCEL + 3].tolist(),
                                  (bool(clip & 1), bool(clip & 2), bool(clip & 4)), bool(es[cv.S_ACLIP]))

    def _thrust_force(self):
        th = self._thrust
        if th is None or not th.enabled or th.emergency_stop:
            return _ZERO5
        return th.force_n

    # ------------------------------------------------------------------ MotionPak

    def _imu(self, s: MotionPakSample) -> None:
        """A conversion: the mode, then ekf/conversion.py's compiled step (predict, the IMU
        update, the rest aids, the row and its guard)."""
        t = s.t_s
        self._last_seen["imu"] = t
        if not self.initialised:
            self._counts.conversions += 1
            if not s.valid:
                self._counts.skipped["imu"] += 1
            elif s.rate_body_rad_s is not None and s.specific_force_body_m_s2 is not None:
                self._initialise(s)
            return
        self._update_mode(t)
        flags = cv.F_MODEL if self.mode == "model" else 0
        if s.valid:
            flags |= cv.F_VALID
        g, a, temp = s.rate_body_rad_s, s.specific_force_body_m_s2, s.temperature_c
        if g is None:
            g = _ZERO3
        else:
            flags |= cv.F_GYRO
            gc = s.gyro_clipped
            if True in gc:
                flags |= _mask3(gc) << cv.F_GCLIP_SHIFT
        if a is None:
            a = _ZERO3
        else:
            flags |= cv.F_ACCEL
            ac = s.accel_clipped
            if True in ac:
                flags |= _mask3(ac) << cv.F_ACLIP_SHIFT
        if temp is None:
            temp = 0.0
        else:
            flags |= cv.F_TEMP
        sink = self.rows
        if sink is None:
            block, i = self._row_buf, 0
        else:
            block, i = sink.block, sink.n
            if i == len(block):
                block = sink.grow()
        ekf = self.ekf
        g0, g1, g2 = g
        a0, a1, a2 = a
        status, ekf.t = cv.conversion(ekf.par, ekf._mem, self._ec, self._es, block, i, t, ekf.t, flags,
                                      g0, g1, g2, a0, a1, a2, temp)
        self._emitted(status, t, block, i)

    def _update_mode(self, t: float) -> None:
        th = self._thrust
        fresh = th is not None and t - th.t_s <= self._thrust_stale_s and th.enabled and not th.emergency_stop
        want = "model" if fresh else "kinematic"
        if want != self.mode:
            self._counts.mode_changes += 1
            log.info("estimator mode %s -> %s at t=%.3f", self.mode, want, t)
            self.mode = want
            if want == "model":
                self.ekf.enter_model_mode()   # re-linearises: the first update needs the Jacobian
            else:
                self.ekf.enter_kinematic_mode()

    # ------------------------------------------------------------------ depth, TCM2

    def _depth(self, s: DepthSample) -> None:
        self._last_seen["depth"] = s.t_s
        if not s.valid or s.clipped:
            self._counts.skipped["depth"] += 1
            return
        self._predict_to(s.t_s, self._tol)
        self._last_depth_m = s.depth_m
        ekf = self.ekf
        sd = self.cfg.sensors.depth.noise_m
        if s.depth_m <= 3.0 * sd:
            # At the surface a gauge transducer reads (about) zero however high it is: the
            # reading says "depth <= 0", so it corrects the state only if the state is deeper.
            h, _ = ekf.sensors.depth(ekf.xn[:14])
            if h[0] <= s.depth_m:
                self._counts.skipped["depth_at_surface"] += 1
                return
        inn = ekf.update_depth(s.depth_m)
        if inn.accepted:
            self._depth_rejects = 0
        else:
            # A spike is one sample; a run of rejections means the state has left the
            # transducer (a lock-out): widen the depth variance to the innovation and fuse.
            self._depth_rejects += 1
            if self._depth_rejects >= self.cfg.estimator.depth_gate_recovery_n:
                h, _ = ekf.sensors.depth(ekf.xn[:14])
                ekf.P[8, 8] += (s.depth_m - h[0]) ** 2
                self._counts.fused["depth_gate_recoveries"] += 1
                self._depth_rejects = 0
                inn = ekf.update_depth(s.depth_m)
        self._count(inn)

    def _tcm2(self, s: Tcm2Sample) -> None:
        self._last_seen["tcm2"] = s.t_s
        ekf = self.ekf
        self._predict_to(s.t_s, self._tol)
        field_ok = s.field_valid and s.field_body_ut is not None
        if field_ok:
            self._field = np.asarray(s.field_body_ut, dtype=float)
        if not self.heading_known:
            self._seed_heading(s, field_ok)
            return
        if self.fusion == "euler":
            h = math.radians(s.heading_mag_deg) if s.heading_valid and s.heading_mag_deg is not None else None
            tilt = s.tilt_valid and s.pitch_deg is not None and s.roll_deg is not None
            if h is None and not tilt:
                self._counts.skipped["euler"] += 1
                return
            self._count(ekf.update_euler(h, math.radians(s.pitch_deg) if tilt else None,
                                         math.radians(s.roll_deg) if tilt else None))
            return
        if field_ok:
            self._count(ekf.update_magnetometer(self._field))
        else:
            self._counts.skipped["magnetometer"] += 1
        if self.mode == "model":
            # In kinematic mode the "modelled" specific force is the accelerometer's own, so
            # the compensated inclinometer would say nothing about attitude: skipped there.
            if s.tilt_valid and s.pitch_deg is not None and s.roll_deg is not None:
                self._count(ekf.update_inclinometer(math.radians(s.pitch_deg), math.radians(s.roll_deg)))
            else:
                self._counts.skipped["inclinometer"] += 1

    def _seed_heading(self, s: Tcm2Sample, field_ok: bool) -> None:
        """First heading (start or after a reset): tilt-compensated from the field with the
        filter's own roll and pitch, else the TCM2's heading."""
        ekf = self.ekf
        roll, pitch, _ = np.radians(ekf.euler_deg_and_sd()[0])
        if field_ok:
            yaw = tilt_compensated_heading(self._field, roll, pitch) + self.decl
        elif s.heading_valid and s.heading_mag_deg is not None:
            yaw = math.radians(s.heading_mag_deg) + self.decl
        else:
            return
        ekf.set_heading(yaw, math.radians(self.cfg.estimator.seed_heading_sd_deg))
        self.heading_known = True

    # ------------------------------------------------------------------ start, reset

    def _initialise(self, s: MotionPakSample, reason: str = "") -> None:
        est = self.cfg.estimator
        es = self._es
        a = np.asarray(s.specific_force_body_m_s2, dtype=float)
        q = attitude_from_gravity_and_field(a, None, self.decl)
        good = es[cv.S_GOOD:cv.S_GOOD + len(self.ekf.xn)] if es[cv.S_GOOD_T] > -math.inf else None
        biases = (good[14:17].copy(), good[17:20].copy(), good[23:26].copy()) if good is not None else None
        self.ekf.initialise(s.t_s, q, depth_m=self._last_depth_m or 0.0,
                            temperature_c=s.temperature_c if s.temperature_c is not None else 20.0,
                            biases=biases, sd={"yaw": math.pi})
        if good is not None:
            self.ekf.xn[6:8] = good[6:8]
        es[cv.S_GYRO:cv.S_GYRO + 3] = s.rate_body_rad_s
        es[cv.S_ACCEL:cv.S_ACCEL + 3] = s.specific_force_body_m_s2
        es[cv.S_GCLIP] = es[cv.S_ACLIP] = 0.0
        self.initialised = True
        self.heading_known = False
        self.mode = "kinematic"
        self.ekf.enter_kinematic_mode()
        self._update_mode(s.t_s)
        if self._field is not None and not reason:
            self._seed_heading(Tcm2Sample(t_s=s.t_s, heading_mag_deg=None, pitch_deg=None, roll_deg=None,
                                          field_body_ut=list(self._field), temperature_c=None), True)
        if self._last_depth_m is None:
            self.ekf.P[8, 8] = est.initial_depth_sd_m ** 2
        self._emit(s.t_s)

    def retune(self, cfg: Config) -> list[str]:
        """Take a new configuration live (a MAVLink parameter set), keeping the state,
        covariance and counters: see ekf/retune.py. Returns what changed."""
        from ekf.retune import transfer_derived
        old_cfg = self.cfg
        changed = transfer_derived(self.ekf, KambaraEKF(old_cfg), KambaraEKF(cfg))
        self.ekf._gate = {}  # chi-square thresholds cached per dimension for the old gate
        changed += transfer_derived(self, Estimator(old_cfg), Estimator(cfg),
                                    keep=("ekf", "_counts", "_es", "on_state", "rows"))
        self.cfg = self.ekf.cfg = cfg
        return changed

    def reset(self, reason: str) -> None:
        """The guard: the filter is re-initialised from the next IMU conversion (attitude from
        gravity, heading from the next field, biases and horizontal position kept)."""
        self._counts.resets += 1
        self._counts.last_reset_reason = reason
        log.warning("estimator reset: %s", reason)
        self.initialised = False
        self._es[cv.S_STILL] = 0.0

    # ------------------------------------------------------------------ output

    @property
    def counts(self) -> Counts:
        """The counters, with the compiled step's folded in (ekf/conversion.py K_*)."""
        es, c = self._es, self._counts
        if es[cv.K_CONVERSIONS] or es[cv.K_SKIPPED_IMU]:
            c.conversions += int(es[cv.K_CONVERSIONS])
            if es[cv.K_SKIPPED_IMU]:
                c.skipped["imu"] += int(es[cv.K_SKIPPED_IMU])
            for j, name in enumerate(cv.L_SENSORS):
                for book, k in ((c.fused, cv.K_FUSED + j), (c.rejected, cv.K_REJECTED + j)):
                    if es[k]:
                        book[name] += int(es[k])
            es[cv.K_CONVERSIONS:cv.K_REJECTED + len(cv.L_SENSORS)] = 0.0
        modes = ("model", "kinematic")
        first = int(es[cv.K_TIME_FIRST])
        for j in ((first - 1, 2 - first) if first else ()):
            if es[cv.K_TIME_SEEN + j]:
                c.time_in_mode_s[modes[j]] = float(es[cv.K_TIME_MODEL + j])
        return c

    def _sync_innovations(self) -> None:
        """The compiled step's last outcomes onto the filter's last_innovation."""
        es, last = self._es, self.ekf.last_innovation
        for j, name in enumerate(cv.L_SENSORS):
            if es[cv.L_FRESH + j]:
                last[name] = Innovation(name, float(es[cv.L_NIS + j]), float(es[cv.L_RATIO + j]),
                                        bool(es[cv.L_OK + j]))
                es[cv.L_FRESH + j] = 0.0

    def _count(self, inn) -> None:
        if inn.accepted:
            self._counts.fused[inn.sensor] += 1
        else:
            self._counts.rejected[inn.sensor] += 1

    def _emit(self, t: float) -> None:
        """The row of time t (ekf/conversion.py emit) outside the compiled step: after a start."""
        sink = self.rows
        if sink is None:
            block, i = self._row_buf, 0
        else:
            block, i = sink.block, sink.n
            if i == len(block):
                block = sink.grow()
        self._emitted(cv.emit(self._ec, self._es, self.ekf._mem, block, i, t, False), t, block, i)

    def _emitted(self, status: int, t: float, block: np.ndarray, i: int) -> None:
        """A row written to block[i] with the guard's ``status`` (ekf/conversion.py OK, SUSPECT,
        BAD): out to the sink or ``on_state``, or a reset. The compiled screen flags a row whose
        entries might not sum finite; the numpy sum then decides (and the full check names why)."""
        if status == cv.SUSPECT:
            ekf = self.ekf
            why = (ekf.healthy() or "non-finite state") if _not_finite_or_pd(ekf.xn, ekf.P.diagonal()) else ""
            status = cv.emit(self._ec, self._es, ekf._mem, block, i, t, True) if not why else -1
        elif status >= cv.BAD:
            why = _HEALTH[status - cv.BAD]
        if status:
            self.reset(why)
            self.row = None
            return
        sink = self.rows
        if sink is not None:
            sink.n = i + 1
            return
        row = self.row = tuple(block[0].tolist())   # plain floats (one tolist, not 27 numpy scalars)
        if self.on_state is not None:
            self.on_state(row)

    def vehicle_state(self) -> VehicleState | None:
        """The last emitted row as a VehicleState (None before the first)."""
        r = self.row
        if r is None:
            return None
        xn, d = self.ekf.xn, self.ekf.P.diagonal()
        return VehicleState(
            t_s=r[0], position_ned_m=[r[1], r[2], r[3]], quaternion_wxyz=[r[4], r[5], r[6], r[7]],
            euler_deg=[r[8], r[9], r[10]], velocity_body_m_s=[r[11], r[12], r[13]],
            rate_body_rad_s=[r[14], r[15], r[16]], temperature_c=r[17],
            sd_position_m=[r[18], r[19], r[20]], sd_euler_deg=[r[21], r[22], r[23]],
            sd_velocity_body_m_s=[r[24], r[25], r[26]],
            sd_rate_body_rad_s=[math.sqrt(d[3]), math.sqrt(d[4]), math.sqrt(d[5])], mode=self.mode,
            gyro_bias_rad_s=[float(b) for b in xn[14:17]], accel_bias_m_s2=[float(b) for b in xn[17:20]])

    def sensors_ok(self, t: float) -> dict[str, bool]:
        lost = self.cfg.estimator.sensor_lost_s
        return {k: (k in self._last_seen and t - self._last_seen[k] <= lost) for k in ("imu", "depth", "tcm2")} | \
            {"thrust": self.mode == "model"}

    def health(self, t_s: float) -> EstimatorHealth:
        c = self.counts
        self._sync_innovations()
        now = self.ekf.t if self.ekf.t is not None else t_s
        return EstimatorHealth(
            t_s=t_s, mode=self.mode,
            test_ratios={k: float(v.ratio) for k, v in self.ekf.last_innovation.items() if math.isfinite(v.ratio)},
            fused=dict(c.fused), rejected=dict(c.rejected), late_dropped=c.late_dropped, resets=c.resets,
            sensors_ok=self.sensors_ok(now), last_reset_reason=c.last_reset_reason)

    def summary(self) -> dict:
        c = self.counts
        return {"conversions": c.conversions, "fused": dict(c.fused), "gated": dict(c.rejected),
                "skipped_invalid": dict(c.skipped), "late_dropped": c.late_dropped, "resets": c.resets,
                "last_reset_reason": c.last_reset_reason, "mode_changes": c.mode_changes,
                "time_in_mode_s": {k: round(v, 3) for k, v in c.time_in_mode_s.items()}}
