"""The estimator around the filter: sensor-time ordering, modes, pseudo-measurements, the
NaN/PD guard and the bookkeeping that health reports. The same object runs live
(gateway/services/estimator_service.py) and offline (tools/replay.py).

Its per-sample work is compiled (ekf/sample_loop.py: the reorder buffer, THRUST_CMD, depth,
the TCM2 words while the heading logic has nothing to decide; ekf/conversion.py: a MotionPak
conversion); this class drives that loop and does what it stops for: the other TCM2 words,
the start and resets, mode changes, the guard's second opinion.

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
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from gateway.contract.icd import G
from ekf import conversion as cv
from ekf.kernels import layout as lay
from ekf import sample_loop as sl
from ekf.compass import OK, RELEARNING, CompassGuard
from ekf.filter import (_DEPTH_ERR, _HEALTH, EW, NBA, NBG, NBM, Innovation, _mask3, KambaraEKF,
                        attitude_from_gravity_and_field,
                        tilt_compensated_heading)
from gateway.contract.config import Config, ConfigError
from gateway.contract.schema import (DepthSample, EstimatorHealth, MotionPakSample, StateFields, Tcm2Sample,
                            ThrustSample, VehicleState)

log = logging.getLogger(__name__)
_HORIZONTAL = slice(lay.NOM_POSITION, lay.NOM_POSITION + 2)   # x, y of r

# The replay CSV's header: the row's columns (ekf/kernels/layout.py ROW) with the angles in
# degrees (lay.row_in_degrees); the rows themselves are SI.
STATE_COLUMNS = lay.row_columns_in_degrees()
SENSORS = ("imu", "depth", "magnetometer", "inclinometer", "euler", "zero_velocity", "zero_rate",
           "velocity_prior", "gravity")
_NO_ROWS = np.zeros((0, lay.SAMPLE_WIDTH))
# Estimator._tcm2_row builds its row as a tuple in the layout's order.
assert (lay.SAMPLE_T, lay.SAMPLE_KIND, lay.SAMPLE_FLAGS, lay.SAMPLE_REF, lay.SAMPLE_FIELD, lay.SAMPLE_PITCH,
        lay.SAMPLE_ROLL) == (0, 1, 2, 3, 4, 7, 8)
_TCM2_PAD = (0.0,) * (lay.SAMPLE_WIDTH - 9)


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


def state_message(row, sd_rate_body_rad_s: list, mode: str, gyro_bias_rad_s: list,
                  accel_bias_m_s2: list, kind: type[StateFields] = VehicleState) -> StateFields:
    """A state row (ekf/kernels/layout.py ROW, SI) as a ``kind`` message (VehicleState, or
    DelayedVehicleState), whose units are the row's."""
    si = np.asarray(row, dtype=float)
    col = {f.name: si[f.slice].tolist() for f in lay.ROW.fields.values()}
    return kind(
        t_s=col["t"][0], position_ned_m=col["position"], quaternion_wxyz=col["quaternion"],
        euler_rad=col["euler"], velocity_body_m_s=col["velocity"], rate_body_rad_s=col["rate"],
        temperature_c=col["temperature"][0], sd_position_m=col["sd_position"], sd_euler_rad=col["sd_euler"],
        sd_velocity_body_m_s=col["sd_velocity"], sd_rate_body_rad_s=sd_rate_body_rad_s, mode=mode,
        gyro_bias_rad_s=gyro_bias_rad_s, accel_bias_m_s2=accel_bias_m_s2)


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
        self._counts = Counts()
        # The compiled sample loop's configuration and state (ekf/conversion.py CONF_* and HELD_*:
        # the reorder buffer's clocks, the last reading and THRUST_CMD, the rest and prior
        # bookkeeping, the row guard's ages, the state kept for a reset, counters to fold into
        # _counts) and its reorder buffer: rows of ekf/kernels/layout.py SAMPLE, in release order.
        self._conf = cv.config_vector(cfg, self.ekf.rate_hz)
        self._held = cv.state_vector()
        self._rb = np.zeros((256, lay.SAMPLE_WIDTH))
        self._objects: dict[int, Tcm2Sample] = {}   # the TCM2 samples buffered, by their rows' SAMPLE_REF
        self._next_ref = 0
        self.initialised = False
        self.heading_known = False
        self.compass = CompassGuard(est, lay.site_field(self.ekf.par))
        self.mode = "kinematic"
        if est.tcm2_fusion not in ("vector", "euler"):
            raise ConfigError(f"estimator.tcm2_fusion = {est.tcm2_fusion!r}: expected 'vector' or 'euler'")
        self.fusion = est.tcm2_fusion
        self.decl = math.radians(cfg.site.declination_deg)
        self.row: tuple | None = None
        self._held[cv.HELD_SD_AGE] = self._conf[cv.CONF_SD_EVERY]   # the first row computes the Euler sds
        self._row_buf = np.zeros((1, len(STATE_COLUMNS)))   # the row of on_state, before its tuple
        self._reset_logged_at, self._reset_logged_n = -math.inf, 0

    # ------------------------------------------------------------------ input

    def push(self, sample) -> None:
        """A driver sample in arrival order; fuses whatever the reorder window releases."""
        self._run(self._row_of(sample)[None, :])

    def push_many(self, samples) -> None:
        """:meth:`push` each of ``samples`` (in arrival order) in one pass."""
        if samples:
            self._run(np.array([self._row_of(s) for s in samples]))

    def push_decoded(self, can_rows: np.ndarray, tcm2_samples=(), before=()) -> None:
        """:meth:`push_many` of a replay chunk as the decoders left it: ``can_rows`` the CAN
        samples as rows (ekf/sample_loop.py rows_from_decoder), TCM2 sample k arriving before
        CAN row ``before[k]``. No sample objects for the 95 % of samples that are CAN."""
        if len(tcm2_samples):
            extra = np.array([self._tcm2_row(s) for s in tcm2_samples])
            can_rows = np.insert(can_rows, np.asarray(before, dtype=np.int64), extra, axis=0)
        if len(can_rows):
            self._run(can_rows)

    def flush(self) -> None:
        """Fuse everything still buffered (end of a replay)."""
        self._run(_NO_ROWS, flush=True)

    def _row_of(self, s) -> np.ndarray:
        """A sample as a row of ekf/kernels/layout.py SAMPLE (a TCM2 sample is kept aside, by SAMPLE_REF)."""
        kind = type(s)
        row = np.zeros(lay.SAMPLE_WIDTH)
        row[lay.SAMPLE_T] = s.t_s
        if kind is MotionPakSample:
            flags = cv.CONV_VALID if s.valid else 0
            g, a, temp = s.rate_body_rad_s, s.specific_force_body_m_s2, s.temperature_c
            if g is not None:
                flags |= cv.CONV_GYRO | _mask3(s.gyro_clipped) << cv.CONV_GYRO_CLIP_SHIFT
                row[lay.IMU_SAMPLE.slice("gyro")] = g
            if a is not None:
                flags |= cv.CONV_ACCEL | _mask3(s.accel_clipped) << cv.CONV_ACCEL_CLIP_SHIFT
                row[lay.IMU_SAMPLE.slice("specific_force")] = a
            if temp is not None:
                flags |= cv.CONV_TEMP
                row[lay.SAMPLE_TEMPERATURE] = temp
            row[lay.SAMPLE_KIND], row[lay.SAMPLE_FLAGS] = lay.KIND_IMU, flags
        elif kind is DepthSample:
            row[lay.SAMPLE_KIND] = lay.KIND_DEPTH
            row[lay.SAMPLE_FLAGS] = (lay.DEPTH_VALID if s.valid else 0) | (lay.DEPTH_CLIPPED if s.clipped else 0)
            row[lay.SAMPLE_DEPTH] = s.depth_m
        elif kind is ThrustSample:
            row[lay.SAMPLE_KIND] = lay.KIND_THRUST
            row[lay.SAMPLE_FLAGS] = lay.THRUST_ON if s.enabled and not s.emergency_stop else 0
            row[lay.THRUST_SAMPLE.slice("force")] = s.force_n
        elif kind is Tcm2Sample:
            row[:] = self._tcm2_row(s)
        else:
            raise KeyError(kind)   # not a kind the estimator takes
        return row

    def _tcm2_row(self, s: Tcm2Sample) -> tuple:
        """A TCM2 sample's row (ekf/kernels/layout.py SAMPLE, TCM2_SAMPLE) as a tuple (a chunk's
        words make one array at once); the sample kept aside by its SAMPLE_REF."""
        flags, (f0, f1, f2), pitch, roll, ref = 0, (0.0, 0.0, 0.0), 0.0, 0.0, 0.0
        if s.field_valid and s.field_body_ut is not None:
            flags, (f0, f1, f2) = lay.TCM2_FIELD, s.field_body_ut
        if s.tilt_valid and s.pitch_rad is not None and s.roll_rad is not None:
            flags, pitch, roll = flags | lay.TCM2_TILT, s.pitch_rad, s.roll_rad
        if math.isfinite(s.t_s):   # else the loop drops the row (counted): nothing to keep
            ref = self._next_ref
            self._next_ref += 1
            self._objects[ref] = s
        return (s.t_s, lay.KIND_TCM2, flags, ref, f0, f1, f2, pitch, roll) + _TCM2_PAD

    def _run(self, rows: np.ndarray, flush: bool = False) -> None:
        """ekf/sample_loop.py run over ``rows``, handling its stops, until done."""
        ekf, held, sink = self.ekf, self._held, self.rows
        j = 0
        while True:
            if sink is None:
                block, n = self._row_buf, 0
            else:
                need = sink.n + len(rows) - j + int(held[cv.HELD_COUNT]) + 2
                while len(sink.block) < need:
                    sink.grow()
                block, n = sink.block, sink.n
            flags = ((sl.RUN_INITIALISED if self.initialised else 0) | (sl.RUN_MODEL if self.mode == "model" else 0)
                     | (sl.RUN_LIVE if sink is None else 0) | (sl.RUN_FLUSH if flush else 0))
            if self._tcm2_in_loop():
                flags |= sl.RUN_TCM2
                held[cv.HELD_SITE_FIELD:cv.HELD_SITE_FIELD + 4] = self.compass.site()
            tf = ekf.t if ekf.t is not None else -math.inf
            code, j, n, tf = sl.run(ekf.par, ekf._mem, self._conf, held, self._rb, rows, j, block, n, tf, flags)
            if self.initialised:
                ekf.t = tf
            if sink is not None:
                sink.n = n
            if held[cv.HELD_TCM2_DONE_N]:
                self._tcm2_taken()
            if code == sl.DONE:
                return
            self._stop(code, block, n)

    def _tcm2_in_loop(self) -> bool:
        """The sample loop may take a TCM2 word whole (ekf/sample_loop.py RUN_TCM2): the heading
        logic (seeding, the Euler option, the compass guard's disturbance and learning) has
        nothing to decide until a word fails a check."""
        guard = self.compass
        return (self.initialised and self.heading_known and self.fusion == "vector" and guard.state == OK
                and not guard.learning_site_field)

    def _tcm2_taken(self) -> None:
        """The words the sample loop took whole (HELD_TCM2_DONE), in order: each a passed
        reading in the compass guard's window, its sample object let go."""
        held = self._held
        k = int(held[cv.HELD_TCM2_DONE_N])
        done = held[cv.HELD_TCM2_DONE:cv.HELD_TCM2_DONE + 2 * k].tolist()
        objects, passed = self._objects, self.compass.passed
        for i in range(0, 2 * k, 2):
            del objects[int(done[i])]
            passed(done[i + 1])
        held[cv.HELD_TCM2_DONE_N] = 0.0

    @property
    def _field(self) -> np.ndarray | None:
        """The last valid field seen, uT in {B} (None before one); kept in ``held``, where the
        sample loop writes it too."""
        held = self._held
        return held[cv.HELD_FIELD:cv.HELD_FIELD + 3].copy() if held[cv.HELD_HAVE_FIELD] else None

    @_field.setter
    def _field(self, field_body_ut) -> None:
        self._held[cv.HELD_FIELD:cv.HELD_FIELD + 3] = field_body_ut
        self._held[cv.HELD_HAVE_FIELD] = 1.0

    def _stop(self, code: int, block: np.ndarray, n: int) -> None:
        """What the compiled loop left to Python (ekf/sample_loop.py STOP_*)."""
        held = self._held
        out = held[cv.HELD_OUT:cv.HELD_OUT + lay.SAMPLE_WIDTH]
        t = float(out[lay.SAMPLE_T])
        if code == sl.STOP_ROW:
            self._emitted(cv.EMIT_OK, t, block, 0)
        elif code == sl.STOP_STATUS:
            self._emitted(int(held[cv.HELD_OUT_STATUS]), t, block, n)
        elif code == sl.STOP_TCM2:
            s = self._objects.pop(int(out[lay.SAMPLE_REF]))
            if self.initialised:
                self._tcm2(s)
            elif s.field_valid and s.field_body_ut is not None:
                self._field = np.asarray(s.field_body_ut, dtype=float)
        elif code == sl.STOP_MODE:
            self._update_mode(t)
        elif code == sl.STOP_IMU:
            self._imu_start(t, out)
        elif code == sl.STOP_DEPTH_RECOVER:
            self._depth_recover(float(out[lay.SAMPLE_DEPTH]))
        elif code == sl.STOP_TCM2_GATED:
            s = self._objects.pop(int(out[lay.SAMPLE_REF]))
            self._sync_innovations()
            self._guard_outcome(t, "innovation")
            self._inclinometer(s)
        elif code == sl.STOP_TCM2_DONE:
            pass   # HELD_TCM2_DONE taken in _run: the word goes on in the loop
        elif code == sl.STOP_TCM2_LATE:
            del self._objects[int(out[lay.SAMPLE_REF])]
        elif code == sl.STOP_FULL:
            self._rb = np.concatenate([self._rb, np.zeros_like(self._rb)])
        else:
            raise RuntimeError(f"sample loop: unknown stop {code}")

    # ------------------------------------------------------------------ MotionPak

    def _imu_start(self, t: float, row: np.ndarray) -> None:
        """A conversion (its sample row) while not initialised: the start from it when it is
        complete."""
        self._held[cv.HELD_SEEN_IMU] = t
        self._counts.conversions += 1
        flags = int(row[lay.SAMPLE_FLAGS])
        if not flags & cv.CONV_VALID:
            self._counts.skipped["imu"] += 1
        elif flags & cv.CONV_GYRO and flags & cv.CONV_ACCEL:
            imu = lay.IMU_SAMPLE
            self._initialise(t, row[imu.slice("gyro")].tolist(), row[imu.slice("specific_force")].tolist(),
                             float(row[lay.SAMPLE_TEMPERATURE]) if flags & cv.CONV_TEMP else None)

    def _update_mode(self, t: float) -> None:
        want = "model" if cv.thrust_fresh(self._conf, self._held, t) else "kinematic"
        if want != self.mode:
            self._counts.mode_changes += 1
            log.info("estimator mode %s -> %s at t=%.3f", self.mode, want, t)
            self.mode = want
            if want == "model":
                self.ekf.enter_model_mode()   # re-linearises: the first update needs the Jacobian
            else:
                self.ekf.enter_kinematic_mode()

    # ------------------------------------------------------------------ depth, TCM2

    def _depth_recover(self, depth_m: float) -> None:
        """A spike is one sample; a run of rejections means the state has left the transducer
        (a lock-out): widen the depth variance to the innovation and fuse."""
        ekf = self.ekf
        self._sync_innovations()
        h, _ = ekf.sensors.depth(ekf.xn[:lay.VEHICLE_STATE_SIZE])
        ekf.P[_DEPTH_ERR, _DEPTH_ERR] += (depth_m - h[0]) ** 2
        self._counts.fused["depth_gate_recoveries"] += 1
        self._held[cv.HELD_DEPTH_REJECTS] = 0.0
        self._held[cv.HELD_DEPTH_ANCHORED] = 1.0
        self._count(ekf.update_depth(depth_m))

    def _tcm2(self, s: Tcm2Sample) -> None:
        """A TCM2 word the sample loop left to Python once it had predicted to it and kept its
        field (ekf/sample_loop.py release_tcm2, which takes the others whole)."""
        self._sync_innovations()   # the loop's outcomes first: this word's are newer
        ekf = self.ekf
        field_ok = s.field_valid and s.field_body_ut is not None
        if not self.heading_known:
            self._seed_heading(s, field_ok)
            return
        if self.fusion == "euler":
            h = s.heading_mag_rad if s.heading_valid else None
            tilt = s.tilt_valid and s.pitch_rad is not None and s.roll_rad is not None
            if h is None and not tilt:
                self._counts.skipped["euler"] += 1
                return
            self._count(ekf.update_euler(h, s.pitch_rad if tilt else None, s.roll_rad if tilt else None))
            return
        if field_ok:
            self._magnetometer(s.t_s, self._field)
        else:
            self._counts.skipped["magnetometer"] += 1
        self._inclinometer(s)

    def _inclinometer(self, s: Tcm2Sample) -> None:
        """Model mode: the word's pitch and roll after its field."""
        if self.mode == "model":
            # In kinematic mode the "modelled" specific force is the accelerometer's own, so
            # the compensated inclinometer would say nothing about attitude: skipped there.
            if s.tilt_valid and s.pitch_rad is not None and s.roll_rad is not None:
                self._count(self.ekf.update_inclinometer(s.pitch_rad, s.roll_rad))
            else:
                self._counts.skipped["inclinometer"] += 1

    def _magnetometer(self, t: float, field: np.ndarray) -> None:
        """The field through the compass guard (ekf/compass.py): fused when it looks like the
        site field, else held out and, when the disturbance lasts, learned as a new hard iron."""
        ekf, guard = self.ekf, self.compass
        b_m = ekf.xn[lay.NOM_MAG_BIAS:lay.NOM_MAG_BIAS + 3]
        down = ekf.down_body()
        learned = guard.learn_start(t, field, b_m, down)
        if learned is not None:
            ekf.set_site_field(learned)
            log.info("site field from the first readings: %.2f uT, dip %.2f deg", guard.norm_ut,
                     math.degrees(guard.dip_rad))
        if guard.state == RELEARNING:
            inn = ekf.update_magnetometer(field, hard_iron_only=guard.hold_heading)
            self._count(inn)
            if guard.hold_heading and not inn.accepted:   # not the hard iron learned so far
                guard.counts["relearn_restarts"] += 1
                guard.restart_relearning()
                ekf.reopen_hard_iron(guard.relearn_sd_ut)
            elif guard.relearned(ekf.hard_iron_sd_ut(), ekf.euler_rad()[2] if guard.hold_heading else 0.0):
                log.info("compass: hard iron re-learned, b_m = %s uT", np.round(b_m, 2).tolist())
            return
        failed = guard.check(field, b_m, down)
        if not failed:
            inn = ekf.update_magnetometer(field)
            self._count(inn)
            failed = "" if inn.accepted else "innovation"
        else:
            self._counts.rejected["magnetometer"] += 1
        self._guard_outcome(t, failed)

    def _guard_outcome(self, t: float, failed: str) -> None:
        """A checked reading's outcome (``failed``: '' or why) through the compass guard: a
        lasting disturbance re-opens the hard iron."""
        ekf, guard = self.ekf, self.compass
        was = guard.state
        if guard.outcome(t, failed):
            ekf.reopen_hard_iron(guard.relearn_sd_ut)
            log.warning("compass: the field has not matched the site's for %.0f s: re-learning the hard iron",
                        guard.relearn_after_s)
        elif failed and was == OK:
            log.info("compass disturbed (%s): heading on the gyro", failed)

    def _seed_heading(self, s: Tcm2Sample, field_ok: bool) -> None:
        """First heading (start or after a reset): tilt-compensated from the field with the
        filter's own roll and pitch, else the TCM2's heading."""
        ekf, est = self.ekf, self.cfg.estimator
        roll, pitch, _ = ekf.euler_rad()
        sd = math.radians(est.seed_heading_sd_deg)
        if field_ok:
            b_m = ekf.xn[lay.NOM_MAG_BIAS:lay.NOM_MAG_BIAS + 3]
            yaw = tilt_compensated_heading(self._field - b_m, roll, pitch) + self.decl
            failed = self.compass.check(self._field, b_m, ekf.down_body())
            if failed:
                # A start beside a magnet: the field's heading is off by as much as the unknown
                # hard iron turns it, so the seed is wide and the hard iron is learned at once.
                sd = max(sd, math.radians(est.disturbed_seed_heading_sd_deg))
                self.compass.start_relearning(failed)
                ekf.reopen_hard_iron(self.compass.relearn_sd_ut)
                log.warning("compass: the first field is not the site's (%s): heading seeded +/-%.0f deg, "
                            "learning the hard iron", failed, math.degrees(sd))
        elif s.heading_valid and s.heading_mag_rad is not None:
            yaw = s.heading_mag_rad + self.decl
        else:
            return
        ekf.set_heading(yaw, sd)
        self.heading_known = True

    # ------------------------------------------------------------------ start, reset

    def _initialise(self, t: float, rate_body_rad_s, specific_force_body_m_s2, temperature_c) -> None:
        """Start (or restart after a reset) from a complete conversion at sensor time t:
        attitude from gravity, heading from the last field, biases and the horizontal
        position from the last healthy state when there is one."""
        est = self.cfg.estimator
        held = self._held
        a = np.asarray(specific_force_body_m_s2, dtype=float)
        q = attitude_from_gravity_and_field(a, None, self.decl)
        good = held[cv.HELD_GOOD:cv.HELD_GOOD + len(self.ekf.xn)] if held[cv.HELD_GOOD_T] > -math.inf else None
        biases = (good[NBG].copy(), good[NBA].copy(), good[NBM].copy()) if good is not None else None
        depth_m = float(held[cv.HELD_LAST_DEPTH]) if held[cv.HELD_HAVE_DEPTH] else 0.0
        self.ekf.initialise(t, q, depth_m=depth_m, temperature_c=temperature_c if temperature_c is not None else 20.0,
                            biases=biases, sd={"yaw": math.pi})
        if good is not None:
            self.ekf.xn[_HORIZONTAL] = good[_HORIZONTAL]
        held[cv.HELD_T_START] = min(held[cv.HELD_T_START], t)
        held[cv.HELD_GYRO:cv.HELD_GYRO + 3] = rate_body_rad_s
        held[cv.HELD_ACCEL:cv.HELD_ACCEL + 3] = specific_force_body_m_s2
        held[cv.HELD_GYRO_CLIPPED] = held[cv.HELD_ACCEL_CLIPPED] = 0.0
        self.initialised = True
        self.heading_known = False
        self.mode = "kinematic"
        self.ekf.enter_kinematic_mode()
        self._update_mode(t)
        if self._field is not None:
            self._seed_heading(Tcm2Sample(t_s=t, heading_mag_rad=None, pitch_rad=None, roll_rad=None,
                                          field_body_ut=list(self._field), temperature_c=None), True)
        if not held[cv.HELD_HAVE_DEPTH]:
            self.ekf.P[_DEPTH_ERR, _DEPTH_ERR] = est.initial_depth_sd_m ** 2
        held[cv.HELD_DEPTH_ANCHORED] = 0.0
        self._emit(t)

    def retune(self, cfg: Config) -> list[str]:
        """Take a new configuration live (a MAVLink parameter set), keeping the state,
        covariance and counters: see ekf/retune.py. Returns what changed."""
        from ekf.retune import transfer_derived
        old_cfg = self.cfg
        changed = transfer_derived(self.ekf, KambaraEKF(old_cfg), KambaraEKF(cfg))
        self.ekf._gate = {}  # chi-square thresholds cached per dimension for the old gate
        changed += transfer_derived(self, Estimator(old_cfg), Estimator(cfg),
                                    keep=("ekf", "_counts", "_es", "_rb", "_objects", "on_state", "rows", "compass"))
        # the compass guard holds state (its disturbance, counts, a site field it learned): only
        # its tolerances follow the configuration
        f = self.compass.field_ned_ut
        changed += [f"compass.{n}" for n in transfer_derived(
            self.compass, CompassGuard(old_cfg.estimator, f), CompassGuard(cfg.estimator, f),
            keep=("state", "counts", "_recent", "_start", "_t_first", "field_ned_ut", "norm_ut", "dip_rad"))]
        self.cfg = self.ekf.cfg = cfg
        return changed

    def reset(self, reason: str) -> None:
        """The guard: the filter is re-initialised from the next IMU conversion (attitude from
        gravity, heading from the next field, biases and horizontal position kept)."""
        self._counts.resets += 1
        self._counts.last_reset_reason = reason
        # at most a line a second: a bad input can reset it at the IMU rate until it is set aside
        now = time.monotonic()
        if now - self._reset_logged_at >= 1.0:
            more = self._counts.resets - self._reset_logged_n - 1
            log.warning("estimator reset: %s%s", reason, f" ({more} more since the last report)" if more else "")
            self._reset_logged_at, self._reset_logged_n = now, self._counts.resets
        self.initialised = False
        self._held[cv.HELD_STILL] = 0.0
        self.compass.reset()

    # ------------------------------------------------------------------ output

    @property
    def counts(self) -> Counts:
        """The counters, with the compiled loop's folded in (ekf/conversion.py COUNT_*)."""
        held, c = self._held, self._counts
        c.conversions += int(held[cv.COUNT_CONVERSIONS])
        c.late_dropped += int(held[cv.COUNT_LATE])
        for book, name, k in ((c.skipped, "imu", cv.COUNT_SKIPPED_IMU), (c.skipped, "depth", cv.COUNT_SKIPPED_DEPTH),
                              (c.skipped, "bad_time", cv.COUNT_BAD_TIME), (c.skipped, "depth_at_surface", cv.COUNT_SKIPPED_SURFACE),
                              (c.fused, "depth_censored", cv.COUNT_DEPTH_CENSORED)):
            if held[k]:
                book[name] += int(held[k])
        for j, name in enumerate(cv.AID_SENSORS):
            for book, k in ((c.fused, cv.COUNT_FUSED + j), (c.rejected, cv.COUNT_REJECTED + j)):
                if held[k]:
                    book[name] += int(held[k])
        held[cv.COUNT_CONVERSIONS:cv.COUNT_REJECTED + len(cv.AID_SENSORS)] = 0.0
        modes = ("model", "kinematic")
        first = int(held[cv.COUNT_TIME_FIRST])
        for j in ((first - 1, 2 - first) if first else ()):
            if held[cv.COUNT_TIME_SEEN + j]:
                c.time_in_mode_s[modes[j]] = float(held[cv.COUNT_TIME_MODEL + j])
        return c

    def _sync_innovations(self) -> None:
        """The compiled step's last outcomes onto the filter's last_innovation."""
        held, last = self._held, self.ekf.last_innovation
        for j, name in enumerate(cv.AID_SENSORS):
            if held[cv.LAST_FRESH + j]:
                last[name] = Innovation(name, float(held[cv.LAST_NIS + j]), float(held[cv.LAST_RATIO + j]),
                                        bool(held[cv.LAST_OK + j]))
                held[cv.LAST_FRESH + j] = 0.0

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
        self._emitted(cv.emit(self._conf, self._held, self.ekf._mem, block, i, t, False), t, block, i)

    def _emitted(self, status: int, t: float, block: np.ndarray, i: int) -> None:
        """A row written to block[i] with the guard's ``status`` (ekf/conversion.py OK, SUSPECT,
        BAD): out to the sink or ``on_state``, or a reset. The compiled screen flags a row whose
        entries might not sum finite; the numpy sum then decides (and the full check names why)."""
        if status == cv.EMIT_SUSPECT:
            ekf = self.ekf
            why = (ekf.healthy() or "non-finite state") if _not_finite_or_pd(ekf.xn, ekf.P.diagonal()) else ""
            status = cv.emit(self._conf, self._held, ekf._mem, block, i, t, True) if not why else -1
        elif status >= cv.EMIT_BAD:
            why = _HEALTH[status - cv.EMIT_BAD]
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

    def vehicle_state(self, kind: type[StateFields] = VehicleState) -> StateFields | None:
        """The last emitted row as a ``kind`` message (None before the first)."""
        r = self.row
        if r is None:
            return None
        xn, d = self.ekf.xn, self.ekf.P.diagonal()
        return state_message(r, [math.sqrt(v) for v in d[EW].tolist()], self.mode,
                             xn[NBG].tolist(), xn[NBA].tolist(), kind)

    def sensors_ok(self, t: float) -> dict[str, bool]:
        lost = self.cfg.estimator.sensor_lost_s
        held = self._held
        seen = {"imu": held[cv.HELD_SEEN_IMU], "depth": held[cv.HELD_SEEN_DEPTH], "tcm2": held[cv.HELD_SEEN_TCM2]}
        return {k: bool(t - seen[k] <= lost) for k in ("imu", "depth", "tcm2")} | {"thrust": self.mode == "model"}

    def health(self, t_s: float) -> EstimatorHealth:
        c = self.counts
        self._sync_innovations()
        now = self.ekf.t if self.ekf.t is not None else t_s
        return EstimatorHealth(
            t_s=t_s, mode=self.mode,
            test_ratios={k: float(v.ratio) for k, v in self.ekf.last_innovation.items() if math.isfinite(v.ratio)},
            fused=dict(c.fused), rejected=dict(c.rejected), late_dropped=c.late_dropped, resets=c.resets,
            sensors_ok=self.sensors_ok(now), last_reset_reason=c.last_reset_reason,
            compass=self.compass.state, compass_events=dict(self.compass.counts),
            queue_depth={"reorder": int(self._held[cv.HELD_COUNT])})

    def summary(self) -> dict:
        c = self.counts
        return {"conversions": c.conversions, "fused": dict(c.fused), "gated": dict(c.rejected),
                "skipped_invalid": dict(c.skipped), "late_dropped": c.late_dropped, "resets": c.resets,
                "last_reset_reason": c.last_reset_reason, "mode_changes": c.mode_changes,
                "compass": {"state": self.compass.state, **self.compass.counts},
                "time_in_mode_s": {k: round(v, 3) for k, v in c.time_in_mode_s.items()}}


def warm_up(cfg: Config) -> None:
    """Load every kernel the estimator calls into this process before it serves data.

    numba loads a cached kernel on its first call and holds the GIL meanwhile (a fraction of
    a second for the sample loop): in a live process, samples that arrive then queue on
    several Zenoh threads and come out of order by more than the reorder window (late drops
    at start-up). A throwaway estimator through two seconds of a vehicle at rest, thrusters
    on, that surfaces (start, model mode, every update kind, the rest aids, the surface's depth
    reading), takes that pause instead."""
    est = Estimator(cfg, on_state=lambda row: None)
    samples = [ThrustSample(t_s=0.0, seq=0, demand_pct=[10, 0, 0, 0, 0], force_n=[5.0, 0.0, 0.0, 0.0, 0.0],
                            enabled=True, emergency_stop=False)]
    for k in range(200):
        t = 0.01 * (k + 1)
        samples.append(MotionPakSample(t_s=t, seq=k % 256, rate_body_rad_s=[0.0, 0.0, 0.0],
                                       specific_force_body_m_s2=[0.0, 0.0, -G], temperature_c=20.0, vref_v=2.5,
                                       gyro_clipped=[False] * 3, accel_clipped=[False] * 3, valid=True,
                                       partial=False))
        if k % 5 == 0:
            samples.append(DepthSample(t_s=t + 0.0005, seq=k, depth_m=1.0 if k < 100 else 0.0,   # then the surface's
                                       pressure_pa=1e4, excitation_v=5.0, valid=True))
        if k % 10 == 5:
            samples.append(Tcm2Sample(t_s=t - 0.055, heading_mag_rad=0.0, pitch_rad=0.0, roll_rad=0.0,
                                      field_body_ut=[20.0, 0.0, 40.0], temperature_c=20.0))
        if k % 50 == 49:
            samples.append(ThrustSample(t_s=t, seq=k, demand_pct=[10, 0, 0, 0, 0], force_n=[5.0, 0.0, 0.0, 0.0, 0.0],
                                        enabled=True, emergency_stop=False))
    quiet, log.disabled = log.disabled, True   # its mode change is not the service's
    try:
        for s in samples:
            est.push(s)
        est.flush()
        est.health(0.0)
    finally:
        log.disabled = quiet
