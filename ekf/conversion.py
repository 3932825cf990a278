"""One MotionPak conversion through the estimator, compiled: the 100 Hz path of
ekf/estimator.py in one call (the filter's step, its updates, the rest aids, the row and
its guard), so that no Python runs per conversion beyond reading the sample.

What stays in Python (ekf/estimator.py): the reorder buffer, the mode decision (it logs and
re-linearises), the start and the resets, the depth and TCM2 updates (10-20 Hz), and the
guard's rare second opinion (a row the compiled screen flags: the numpy sum decides, as
tests/test_estimator_rows.py pins).

Two arrays carry the estimator's side (the filter's is ``mem``, ekf/kernels/layout.py MEM):

- ``conf`` (CONF_*): values derived from the configuration, rebuilt by :func:`config_vector`;
- ``held`` (HELD_*, COUNT_*, AID_* and LAST_*): the state between conversions, the counters the kernel adds to (the
  estimator folds them into its Counts, COUNT_*) and the last outcome of each update it runs
  (AID_* and LAST_*, for the health message's test ratios).
"""
from __future__ import annotations

import math

import numba
import numpy as np

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)
from gateway.contract.icd import G
from ekf.kernels import layout as lay
from ekf.kernels.layout import Layout
from ekf.kernels import outputs
from ekf.kernels import propagation as prop
from ekf.kernels import updates as upd

jit = numba.njit(cache=True)

# ---------------------------------------------------------------- configuration (conf)
CONF = Layout("estimator configuration")
CONF_REST_N = CONF.add("rest_n", 1, doc="conversions in a row that make 'at rest'")
CONF_REST_RATE2 = CONF.add("rest_rate2", 1, doc="|gyro|^2 under this, rad^2/s^2")
CONF_REST_FORCE2_LO = CONF.add("rest_force2_lo", 1, doc="|f|^2 over this ((g - tolerance)^2)")
CONF_REST_FORCE2_HI = CONF.add("rest_force2_hi", 1, doc="and under this ((g + tolerance)^2)")
CONF_PRIOR_INTERVAL = CONF.add("prior_interval", 1, doc="kinematic mode: the bounded-velocity prior every this many s")
CONF_PRIOR_SD = CONF.add("prior_sd", 1, doc="its sd, m/s")
CONF_ZERO_VELOCITY_SD = CONF.add("zero_velocity_sd", 1, doc="zero-velocity update sd, m/s")
CONF_ZERO_RATE_SD = CONF.add("zero_rate_sd", 1, doc="zero-rate update sd, rad/s")
CONF_CHECK_EVERY = CONF.add("check_every", 1, doc="the full health check every this many rows")
CONF_SD_EVERY = CONF.add("sd_every", 1, doc="the Euler sds every this many rows")
CONF_WINDOW = CONF.add("window", 1, doc="reorder window, s (ekf/sample_loop.py)")
CONF_TOLERANCE = CONF.add("tolerance", 1, doc="depth/TCM2 this close after the filter time: fused without a predict, s")
CONF_THRUST_STALE = CONF.add("thrust_stale", 1, doc="a THRUST_CMD older than this: kinematic mode, s")
CONF_DEPTH_SURFACE = CONF.add("depth_surface", 1, doc="a depth reading under this (3 sd) may be the surface's zero, m")
CONF_DEPTH_RECOVERY_N = CONF.add("depth_recovery_n", 1, doc="this many depth readings gated in a row: the gate re-opens")
CONF_DEPTH_SCALE_VAR = CONF.add("depth_scale_var", 1, doc="(relative sd of the water density)^2: sd_z's consider term")
CONF_GRAVITY_ON = CONF.add("gravity_on", 1, doc="kinematic mode: the accelerometer as gravity reference (0/1)")
CONF_DRIFT_VAR = CONF.add("drift_var", 1, doc="(sd of a velocity error no sensor sees, m/s)^2: sd_x, sd_y's consider term")
CONF_SIZE = CONF.size

# ---------------------------------------------------------------- state (held)
HELD = Layout("estimator state")
HELD_GYRO = HELD.add("gyro", 3, doc="the last gyro reading (held when its frame is lost), rad/s")
HELD_ACCEL = HELD.add("accel", 3, doc="the last specific force, m/s^2")
HELD_GYRO_CLIPPED = HELD.add("gyro_clipped", 1, doc="the gyro axes counted clipped, a bit mask")
HELD_ACCEL_CLIPPED = HELD.add("accel_clipped", 1, doc="the accelerometer counted clipped, 0/1")
HELD_STILL = HELD.add("still", 1, doc="conversions in a row inside the rest thresholds")
HELD_AT_REST = HELD.add("at_rest", 1, doc="0/1")
HELD_PRIOR_DUE = HELD.add("prior_due", 1, doc="sensor time of the next velocity prior, s")
HELD_CHECK_AGE = HELD.add("check_age", 1, doc="rows since the full health check")
HELD_SD_AGE = HELD.add("sd_age", 1, doc="rows since the Euler sds")
HELD_SD_EULER = HELD.add("sd_euler", 3, "rad", "the Euler sds the rows carry")
HELD_FORCE_CMD = HELD.add("force_cmd", 5, doc="the thrust command the model takes (zero: disabled, stopped), N")
HELD_GOOD_T = HELD.add("good_t", 1, doc="sensor time of the last healthy state kept; -inf: none")
HELD_T_START = HELD.add("t_start", 1, doc="sensor time the horizontal position started from (resets keep it); inf: not yet")
HELD_GOOD = HELD.add("good", lay.NOM_SIZE, doc="that state (a reset keeps its biases)")
# The sample loop's (ekf/sample_loop.py): the reorder buffer's clocks and extent, the last
# THRUST_CMD, when each CAN sensor was last seen, the last depth reading.
HELD_TAIL_T = HELD.add("tail_t", 1, doc="sensor time of the last sample appended in order; -inf: none")
HELD_NEWEST = HELD.add("newest", 1, doc="the newest sensor time pushed; -inf: none")
HELD_HEAD = HELD.add("head", 1, doc="the buffer's first row in rb")
HELD_COUNT = HELD.add("count", 1, doc="rows buffered")
HELD_HAVE_THRUST = HELD.add("have_thrust", 1, doc="a THRUST_CMD was seen (0/1)")
HELD_THRUST_T = HELD.add("thrust_t", 1, doc="its sensor time, s")
HELD_THRUST_ON = HELD.add("thrust_on", 1, doc="enabled and not emergency-stopped (0/1)")
HELD_SEEN_IMU = HELD.add("seen_imu", 1, doc="sensor time each was last seen; -inf: never")
HELD_SEEN_DEPTH = HELD.add("seen_depth", 1)
HELD_HAVE_DEPTH = HELD.add("have_depth", 1, doc="a usable depth reading was seen (0/1)")
HELD_LAST_DEPTH = HELD.add("last_depth", 1, doc="and its value, m")
HELD_DEPTH_REJECTS = HELD.add("depth_rejects", 1, doc="depth readings gated in a row")
HELD_DEPTH_ANCHORED = HELD.add("depth_anchored", 1, doc="a depth reading was fused since the start (0/1)")
HELD_SEEN_TCM2 = HELD.add("seen_tcm2", 1, doc="sensor time of the last TCM2 word the initialised filter took; -inf: never")
HELD_HAVE_FIELD = HELD.add("have_field", 1, doc="a valid field was seen (0/1)")
HELD_FIELD = HELD.add("field", 3, "uT", "and its value, {B}")
HELD_SITE_FIELD = HELD.add("site_field", 4, doc="the compass guard's |B_I| (uT), dip (rad), and their tolerances "
                           "(relative; rad): ekf/compass.py")
TCM2_DONE_MAX = 256
HELD_TCM2_DONE_N = HELD.add("tcm2_done_n", 1, doc="TCM2 words the sample loop took whole since Python last looked")
HELD_TCM2_DONE = HELD.add("tcm2_done", 2 * TCM2_DONE_MAX, doc="their (SAMPLE_REF, sensor time)")
HELD_OUT_STATUS = HELD.add("out_status", 1, doc="a stop's details for Python: the row's guard status,")
HELD_OUT = HELD.add("out", lay.SAMPLE_WIDTH, doc="the sample row (ekf/kernels/layout.py SAMPLE)")
# Counters the kernel adds to; the estimator folds them into Counts and zeroes them.
COUNT_CONVERSIONS = HELD.add("conversions", 1)
COUNT_SKIPPED_IMU = HELD.add("skipped_imu", 1)
COUNT_SKIPPED_DEPTH = HELD.add("skipped_depth", 1)
COUNT_LATE = HELD.add("late", 1)
COUNT_BAD_TIME = HELD.add("bad_time", 1, doc="samples with a non-finite sensor time, dropped")
COUNT_SKIPPED_SURFACE = HELD.add("skipped_surface", 1, doc="depth readings near the surface's zero with the state above them")
COUNT_DEPTH_CENSORED = HELD.add("depth_censored", 1, doc="... with the state below them, fused censored")
AID_SENSORS = ("imu", "zero_velocity", "zero_rate", "velocity_prior", "depth", "gravity", "magnetometer",
               "inclinometer")
(AID_IMU, AID_ZERO_VELOCITY, AID_ZERO_RATE, AID_VELOCITY_PRIOR, AID_DEPTH, AID_GRAVITY, AID_MAGNETOMETER,
 AID_INCLINOMETER) = range(len(AID_SENSORS))
COUNT_FUSED = HELD.add("fused", len(AID_SENSORS), doc="per AID_SENSORS")
COUNT_REJECTED = HELD.add("rejected", len(AID_SENSORS))
# Totals (never zeroed): time in each mode, and which mode was counted first (1 model, 2 kinematic).
COUNT_TIME_MODEL = HELD.add("time_model", 1)
COUNT_TIME_KINEMATIC = HELD.add("time_kinematic", 1)
COUNT_TIME_FIRST = HELD.add("time_first", 1)
COUNT_TIME_SEEN = HELD.add("time_seen", 2)
# The last outcome of each update the kernel runs: nis, nis / threshold, accepted, fresh (not
# yet on the filter's last_innovation).
LAST_NIS = HELD.add("nis", len(AID_SENSORS))
LAST_RATIO = HELD.add("ratio", len(AID_SENSORS))
LAST_OK = HELD.add("ok", len(AID_SENSORS))
LAST_FRESH = HELD.add("fresh", len(AID_SENSORS))
HELD_SIZE = HELD.size

# ---------------------------------------------------------------- flags of a conversion
CONV_VALID = 1               # no reference fault
CONV_GYRO = 2                # the MP_GYRO frame came
CONV_ACCEL = 4               # the MP_ACCEL frame came
CONV_TEMP = 8                # the MP_AUX frame came (temperature)
CONV_MODEL = 16              # model mode (else kinematic)
CONV_GYRO_CLIP_SHIFT = 5         # gyro clipped axes, 3 bits from here
CONV_ACCEL_CLIP_SHIFT = 8         # accelerometer clipped axes, 3 bits from here

# Outcome of conversion / emit: the row is out (EMIT_OK); the screen flagged it (EMIT_SUSPECT: the
# caller decides, then calls emit again with screened=True); the full check failed (EMIT_BAD + the
# outputs.HEALTH_* code).
EMIT_OK, EMIT_SUSPECT, EMIT_BAD = 0, 1, 2


def config_vector(cfg, rate_hz: float) -> np.ndarray:
    """``conf`` from the configuration (estimator section, MotionPak noise)."""
    est = cfg.estimator
    conf = np.zeros(CONF_SIZE)
    conf[CONF_REST_N] = max(2, int(round(est.rest_window_s * cfg.sensors.motionpak.rate_hz)))
    conf[CONF_REST_RATE2] = est.rest_rate_rad_s ** 2
    conf[CONF_REST_FORCE2_LO], conf[CONF_REST_FORCE2_HI] = (G - est.rest_accel_m_s2) ** 2, (G + est.rest_accel_m_s2) ** 2
    conf[CONF_PRIOR_INTERVAL] = est.velocity_prior_interval_s
    conf[CONF_PRIOR_SD] = est.velocity_prior_sd_m_s
    conf[CONF_ZERO_VELOCITY_SD] = est.zero_velocity_sd_m_s
    conf[CONF_ZERO_RATE_SD] = cfg.sensors.motionpak.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(rate_hz)
    conf[CONF_CHECK_EVERY] = 10
    conf[CONF_SD_EVERY] = max(1, int(est.euler_sd_every))
    conf[CONF_WINDOW] = est.reorder_window_s
    conf[CONF_TOLERANCE] = est.fuse_time_tolerance_s
    conf[CONF_THRUST_STALE] = est.thrust_stale_s
    conf[CONF_DEPTH_SURFACE] = 3.0 * cfg.sensors.depth.noise_m
    conf[CONF_DEPTH_RECOVERY_N] = est.depth_gate_recovery_n
    conf[CONF_DEPTH_SCALE_VAR] = est.depth_scale_sd ** 2
    conf[CONF_GRAVITY_ON] = 1.0 if est.gravity_reference_sd_m_s2 > 0.0 else 0.0
    conf[CONF_DRIFT_VAR] = est.velocity_drift_sd_m_s ** 2
    return conf


def state_vector() -> np.ndarray:
    """A fresh ``held``: nothing held, no prior due yet, no healthy state kept."""
    held = np.zeros(HELD_SIZE)
    held[HELD_ACCEL + 2] = -G
    for k in (HELD_PRIOR_DUE, HELD_GOOD_T, HELD_TAIL_T, HELD_NEWEST, HELD_THRUST_T, HELD_SEEN_IMU, HELD_SEEN_DEPTH,
              HELD_SEEN_TCM2):
        held[k] = -math.inf
    held[HELD_T_START] = math.inf
    return held


@jit
def outcome(held, l, nis, thr, ok):
    """Update l's (AID_* and LAST_*) last outcome, kept for the health message's test ratios."""
    held[LAST_NIS + l] = nis
    held[LAST_RATIO + l] = nis / thr
    held[LAST_OK + l] = 1.0 if ok else 0.0
    held[LAST_FRESH + l] = 1.0


@jit
def record(held, l, m, nis, thr, ok):
    """An update's result (kernels.update's) on record: counted, and its outcome kept."""
    if ok:
        held[COUNT_FUSED + l] += 1.0
    else:
        held[COUNT_REJECTED + l] += 1.0
    if m > 0:
        outcome(held, l, nis, thr, ok)


@jit
def horizontal_drift_var(conf, held, t):
    """Consider term of sd_x and sd_y: dead reckoning also carries a velocity error no sensor
    sees (currents, the model's slowly varying errors), CONF_DRIFT_VAR (t - start)^2 m^2."""
    run = t - held[HELD_T_START] if t > held[HELD_T_START] else 0.0
    return conf[CONF_DRIFT_VAR] * run * run


@jit
def depth_scale_var(conf, held):
    """Consider term of sd_z: depth is pressure over the configured water density, so a density
    off by a fraction s puts s times the depth on every reading alike, which no update can
    see: CONF_DEPTH_SCALE_VAR depth^2 m^2 at the last reading's depth."""
    d = max(held[HELD_LAST_DEPTH], 0.0)
    return conf[CONF_DEPTH_SCALE_VAR] * d * d


@jit
def row_values(conf, block, i, t, held, xn, P):
    """A row (ekf/kernels/layout.py ROW) into ``block[i]``: t, the position, q, the Euler
    angles (outputs.euler_rad), nu, T, their sds and the Euler sds kept in held;
    sd_x, sd_y and sd_z with their consider terms (:func:`horizontal_drift_var`,
    :func:`depth_scale_var`). True when the state might fail the guard (an entry non-finite or
    over 1e300, which a sum can overflow from, or a diagonal entry <= 0): the caller's numpy
    check then decides."""
    suspect = False
    for k in range(xn.shape[0]):
        if not abs(xn[k]) <= 1e300:
            suspect = True
    for k in range(P.shape[0]):
        if not 0.0 < P[k, k] <= 1e300:
            suspect = True
    row = block[i]
    row[lay.ROW_T] = t
    for k in range(3):
        row[lay.ROW_POSITION + k] = xn[lay.NOM_POSITION + k]
    drift = horizontal_drift_var(conf, held, t)
    ep = lay.ERR_POSITION
    row[lay.ROW_SD_POSITION] = math.sqrt(P[ep, ep] + drift)
    row[lay.ROW_SD_POSITION + 1] = math.sqrt(P[ep + 1, ep + 1] + drift)
    row[lay.ROW_SD_POSITION + 2] = math.sqrt(P[ep + 2, ep + 2] + depth_scale_var(conf, held))
    for k in range(4):
        row[lay.ROW_QUATERNION + k] = xn[lay.NOM_QUATERNION + k]
    row[lay.ROW_EULER], row[lay.ROW_EULER + 1], row[lay.ROW_EULER + 2] = outputs.euler_rad(xn)
    for k in range(3):
        row[lay.ROW_VELOCITY + k] = xn[lay.NOM_VELOCITY + k]
        row[lay.ROW_RATE + k] = xn[lay.NOM_RATE + k]
    row[lay.ROW_TEMPERATURE] = xn[lay.NOM_TEMPERATURE]
    for k in range(3):
        row[lay.ROW_SD_EULER + k] = held[HELD_SD_EULER + k]
        row[lay.ROW_SD_VELOCITY + k] = math.sqrt(P[lay.ERR_VELOCITY + k, lay.ERR_VELOCITY + k])
    return suspect


@jit
def emit(conf, held, mem, block, i, t, screened):
    """The row of time t into block[i], through the guard: the full check (kernels.health)
    every CONF_CHECK_EVERY rows, the screen of :func:`row_values` on the others. A healthy row
    then keeps the state for a reset (once a second) and refreshes the Euler sds every
    CONF_SD_EVERY rows. ``screened``: the row is written and judged healthy already (the caller's
    answer to EMIT_SUSPECT). Returns EMIT_OK, EMIT_SUSPECT or EMIT_BAD + the health code."""
    xn, P, _, _, _, _, _ = lay.unpack(mem)
    if not screened:
        suspect = row_values(conf, block, i, t, held, xn, P)
        held[HELD_CHECK_AGE] += 1.0
        if held[HELD_CHECK_AGE] >= conf[CONF_CHECK_EVERY]:
            held[HELD_CHECK_AGE] = 0.0
            h = outputs.health(xn, P)
            if h != outputs.HEALTH_OK:
                return EMIT_BAD + h
        elif suspect:
            return EMIT_SUSPECT
    if t - held[HELD_GOOD_T] >= 1.0:
        held[HELD_GOOD:HELD_GOOD + lay.NOM_SIZE] = xn
        held[HELD_GOOD_T] = t
    held[HELD_SD_AGE] += 1.0
    if held[HELD_SD_AGE] >= conf[CONF_SD_EVERY]:
        out = np.empty(6)
        outputs.euler_and_sd(xn, P, out)
        for k in range(3):
            held[HELD_SD_EULER + k] = out[3 + k]
            block[i, lay.ROW_SD_EULER + k] = out[3 + k]
        held[HELD_SD_AGE] = 0.0
    return EMIT_OK


@jit
def thrust_fresh(conf, held, t):
    """Model mode at sensor time t: a THRUST_CMD not older than CONF_THRUST_STALE says the thrusters are
    enabled and not emergency-stopped (else kinematic mode)."""
    return held[HELD_HAVE_THRUST] != 0.0 and t - held[HELD_THRUST_T] <= conf[CONF_THRUST_STALE] and held[HELD_THRUST_ON] != 0.0


@jit
def predict_to(par, mem, held, t, tf, tol, model):
    """Predict to t unless it is within ``tol`` after the filter time tf (the depth frame
    follows its conversion by 0.75 ms): model mode on the thrust command, kinematic mode on the
    last reading. Returns the filter time."""
    if t <= tf + tol:
        return tf
    dt = t - tf
    if dt <= 0.0:
        return tf
    if model:
        f = held[HELD_FORCE_CMD:HELD_FORCE_CMD + 5]
        prop.predict_model_mem(par, mem, dt, f[0], f[1], f[2], f[3], f[4])
    else:
        prop.predict_kinematic_mem(par, mem, dt, held[HELD_GYRO], held[HELD_GYRO + 1], held[HELD_GYRO + 2],
                                 held[HELD_ACCEL], held[HELD_ACCEL + 1], held[HELD_ACCEL + 2],
                                 int(held[HELD_GYRO_CLIPPED]), held[HELD_ACCEL_CLIPPED] != 0.0)
    return t


@jit
def conversion(par, mem, conf, held, block, i, t, tf, flags, g0, g1, g2, a0, a1, a2, temp):
    """One conversion at sensor time t (filter time tf) with the reading's CONV_* ``flags``:

    1. a lost frame holds the last reading and counts its axes clipped (the noise widens);
    2. kinematic mode: predict with the trapezoid of the last and this reading, then the
       temperature on its own and the accelerometer as a gravity reference (unless clipped); model mode: predict on the thrust command (HELD_FORCE_CMD), then
       gyro, accelerometer and temperature as one measurement, clipped or lost axes left out;
    3. at rest (|w| and | |f| - g | under their thresholds for CONF_REST_N conversions) a
       zero-velocity and a zero-rate update; kinematic mode in motion: the bounded-velocity
       prior every CONF_PRIOR_INTERVAL s;
    4. the row (:func:`emit`).

    Returns (EMIT_OK / EMIT_SUSPECT / EMIT_BAD + code, the filter time after the step)."""
    held[COUNT_CONVERSIONS] += 1.0
    valid = (flags & CONV_VALID) != 0
    has_g = valid and (flags & CONV_GYRO) != 0
    has_a = valid and (flags & CONV_ACCEL) != 0
    if not valid:
        held[COUNT_SKIPPED_IMU] += 1.0
    p0, p1, p2 = held[HELD_GYRO], held[HELD_GYRO + 1], held[HELD_GYRO + 2]
    q0, q1, q2 = held[HELD_ACCEL], held[HELD_ACCEL + 1], held[HELD_ACCEL + 2]
    if has_g:
        clip = (flags >> CONV_GYRO_CLIP_SHIFT) & 7
        held[HELD_GYRO_CLIPPED] = clip
        if clip:   # a clipped axis reads its bound: the true rate is beyond it, by this expected
            ex = par[lay.PAR_CLIPPED_RATE_EXCESS]
            if clip & 1:
                g0 += ex if g0 > 0.0 else -ex
            if clip & 2:
                g1 += ex if g1 > 0.0 else -ex
            if clip & 4:
                g2 += ex if g2 > 0.0 else -ex
    else:
        held[HELD_GYRO_CLIPPED] = 7
        g0, g1, g2 = p0, p1, p2
    if has_a:
        held[HELD_ACCEL_CLIPPED] = 1.0 if (flags >> CONV_ACCEL_CLIP_SHIFT) & 7 else 0.0
    else:
        held[HELD_ACCEL_CLIPPED] = 1.0
        a0, a1, a2 = q0, q1, q2
    held[HELD_GYRO], held[HELD_GYRO + 1], held[HELD_GYRO + 2] = g0, g1, g2
    held[HELD_ACCEL], held[HELD_ACCEL + 1], held[HELD_ACCEL + 2] = a0, a1, a2
    model = (flags & CONV_MODEL) != 0
    dt = t - tf
    if not model:
        if not t <= tf:
            prop.predict_kinematic_mem(par, mem, dt, 0.5 * (p0 + g0), 0.5 * (p1 + g1), 0.5 * (p2 + g2),
                                     0.5 * (q0 + a0), 0.5 * (q1 + a1), 0.5 * (q2 + a2),
                                     int(held[HELD_GYRO_CLIPPED]), held[HELD_ACCEL_CLIPPED] != 0.0)
            tf = t
        if valid and (flags & CONV_TEMP) != 0:
            upd.update_temperature_mem(par, mem, temp)
        if has_a and held[HELD_ACCEL_CLIPPED] == 0.0 and conf[CONF_GRAVITY_ON] != 0.0:
            m, nis, thr, ok = upd.update(upd.UPDATE_GRAVITY, par, mem, a0, a1, a2, 0.0, 0.0, 0.0, 0.0, 0, False)
            record(held, AID_GRAVITY, m, nis, thr, ok)
    else:
        tf = predict_to(par, mem, held, t, tf, 0.0, True)
        mask = 0
        if has_g:
            mask = 7 & ~(flags >> CONV_GYRO_CLIP_SHIFT)
        if has_a:
            mask |= (7 & ~(flags >> CONV_ACCEL_CLIP_SHIFT)) << 3
        if valid and (flags & CONV_TEMP) != 0:
            mask |= 64
        m, nis, thr, ok = upd.update(upd.UPDATE_IMU, par, mem, g0, g1, g2, a0, a1, a2, temp, mask, False)
        if m < 0:   # no model Jacobian since the initialisation
            prop.relinearise_mem(par, mem)
            m, nis, thr, ok = upd.update(upd.UPDATE_IMU, par, mem, g0, g1, g2, a0, a1, a2, temp, mask, False)
        record(held, AID_IMU, m, nis, thr, ok)
    k = 0 if model else 1
    if held[COUNT_TIME_SEEN + k] == 0.0:
        held[COUNT_TIME_SEEN + k] = 1.0
        if held[COUNT_TIME_FIRST] == 0.0:
            held[COUNT_TIME_FIRST] = 1.0 + k
    held[COUNT_TIME_MODEL + k] += 0.0 if 0.0 > dt else dt   # max(dt, 0.0), NaN kept
    if has_g and has_a:
        if g0 * g0 + g1 * g1 + g2 * g2 < conf[CONF_REST_RATE2] and \
                conf[CONF_REST_FORCE2_LO] < a0 * a0 + a1 * a1 + a2 * a2 < conf[CONF_REST_FORCE2_HI]:
            held[HELD_STILL] += 1.0
        else:
            held[HELD_STILL] = 0.0
        held[HELD_AT_REST] = 1.0 if held[HELD_STILL] >= conf[CONF_REST_N] else 0.0
        if held[HELD_AT_REST] != 0.0:
            m, nis, thr, ok = upd.update(upd.UPDATE_VELOCITY, par, mem, 0.0, 0.0, 0.0, conf[CONF_ZERO_VELOCITY_SD], 0.0, 0.0, 0.0,
                                        0, True)
            record(held, AID_ZERO_VELOCITY, m, nis, thr, ok)
            m, nis, thr, ok = upd.update(upd.UPDATE_ZERO_RATE, par, mem, g0, g1, g2, conf[CONF_ZERO_RATE_SD], 0.0, 0.0, 0.0,
                                        0, model)
            record(held, AID_ZERO_RATE, m, nis, thr, ok)
    if not model and t >= held[HELD_PRIOR_DUE] and held[HELD_AT_REST] == 0.0:
        held[HELD_PRIOR_DUE] = t + conf[CONF_PRIOR_INTERVAL]
        m, nis, thr, ok = upd.update(upd.UPDATE_VELOCITY, par, mem, 0.0, 0.0, 0.0, conf[CONF_PRIOR_SD], 0.0, 0.0, 0.0,
                                    0, False)
        record(held, AID_VELOCITY_PRIOR, m, nis, thr, ok)
    return emit(conf, held, mem, block, i, t, False), tf
