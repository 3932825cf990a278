"""One MotionPak conversion through the estimator, compiled: the 100 Hz path of
ekf/estimator.py in one call (the filter's step, its updates, the rest aids, the row and
its guard), so that no Python runs per conversion beyond reading the sample.

What stays in Python (ekf/estimator.py): the reorder buffer, the mode decision (it logs and
re-linearises), the start and the resets, the depth and TCM2 updates (10-20 Hz), and the
guard's rare second opinion (a row the compiled screen flags: the numpy sum decides, as
tests/test_estimator_rows.py pins).

Two arrays carry the estimator's side (the filter's is ``mem``, ekf/kernels.py):

- ``ec`` (C_*): values derived from the configuration, rebuilt by :func:`config_vector`;
- ``es`` (S_*, K_*, L_*): the state between conversions, the counters the kernel adds to (the
  estimator folds them into its Counts, K_*) and the last outcome of each update it runs
  (L_*, for the health message's test ratios).
"""
from __future__ import annotations

import math

import numba
import numpy as np

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)
from gateway.contract.icd import G
from ekf import kernels as kn
from ekf.kernels import _Layout

jit = numba.njit(cache=True)

# ---------------------------------------------------------------- configuration (ec)
_c = _Layout()
C_REST_N = _c()           # conversions in a row that make "at rest"
C_REST_W2 = _c()          # |gyro|^2 under this, rad^2/s^2
C_REST_LO = _c()          # |f|^2 over this ((g - tolerance)^2)
C_REST_HI = _c()          # and under this ((g + tolerance)^2)
C_PRIOR_INTERVAL = _c()   # kinematic mode: the bounded-velocity prior every this many s
C_PRIOR_SD = _c()         # its sd, m/s
C_ZV_SD = _c()            # zero-velocity update sd, m/s
C_ZR_SD = _c()            # zero-rate update sd, rad/s
C_CHECK_EVERY = _c()      # the full health check every this many rows
C_SD_EVERY = _c()         # the Euler sds every this many rows
C_WINDOW = _c()           # reorder window, s (ekf/sample_loop.py)
C_TOL = _c()              # depth/TCM2 this close after the filter time: fused without a predict, s
C_STALE = _c()            # a THRUST_CMD older than this: kinematic mode, s
C_DEPTH_SURFACE = _c()    # a depth reading under this (3 sd) may be the surface's zero, m
C_DEPTH_RECOVERY_N = _c() # this many depth readings gated in a row: the gate re-opens
C_DEPTH_SCALE_VAR = _c()  # (relative sd of the water density)^2: sd_z's consider term
C_GRAVITY_ON = _c()       # kinematic mode: the accelerometer as gravity reference (0/1)
C_DRIFT_VAR = _c()        # (sd of a velocity error no sensor sees, m/s)^2: sd_x, sd_y's consider term
N_EC = _c.size

# ---------------------------------------------------------------- state (es)
_e = _Layout()
S_GYRO = _e(3)            # the last gyro reading (held when its frame is lost), rad/s
S_ACCEL = _e(3)           # the last specific force, m/s^2
S_GCLIP = _e()            # the gyro axes counted clipped, a bit mask
S_ACLIP = _e()            # the accelerometer counted clipped, 0/1
S_STILL = _e()            # conversions in a row inside the rest thresholds
S_AT_REST = _e()          # 0/1
S_PRIOR_DUE = _e()        # sensor time of the next velocity prior, s
S_CHECK_AGE = _e()        # rows since the full health check
S_SD_AGE = _e()           # rows since the Euler sds
S_SD_EULER = _e(3)        # the Euler sds the rows carry, deg
S_FORCE_CMD = _e(5)       # the thrust command the model takes (zero: disabled, stopped), N
S_GOOD_T = _e()           # sensor time of the last healthy state kept; -inf: none
S_T_START = _e()          # sensor time the horizontal position started from (resets keep it); inf: not yet
S_GOOD = _e(kn.NN)        # that state (a reset keeps its biases)
# The sample loop's (ekf/sample_loop.py): the reorder buffer's clocks and extent, the last
# THRUST_CMD, when each CAN sensor was last seen, the last depth reading.
S_TAIL_T = _e()           # sensor time of the last sample appended in order; -inf: none
S_NEWEST = _e()           # the newest sensor time pushed; -inf: none
S_HEAD = _e()             # the buffer's first row in rb
S_COUNT = _e()            # rows buffered
S_HAVE_TH = _e()          # a THRUST_CMD was seen (0/1)
S_TH_T = _e()             # its sensor time, s
S_TH_ON = _e()            # enabled and not emergency-stopped (0/1)
S_SEEN_IMU = _e()         # sensor time each was last seen; -inf: never
S_SEEN_DEPTH = _e()
S_HAVE_DEPTH = _e()       # a usable depth reading was seen (0/1)
S_LAST_DEPTH = _e()       # and its value, m
S_DEPTH_REJECTS = _e()    # depth readings gated in a row
S_DEPTH_ANCHORED = _e()   # a depth reading was fused since the start (0/1)
S_OUT_STATUS = _e()       # a stop's details for Python: the row's guard status,
S_OUT = _e(11)            # the sample row (ekf/sample_loop.py R_*)
# Counters the kernel adds to; the estimator folds them into Counts and zeroes them.
K_CONVERSIONS = _e()
K_SKIPPED_IMU = _e()
K_SKIPPED_DEPTH = _e()
K_LATE = _e()
K_BAD_TIME = _e()         # samples with a non-finite sensor time, dropped
K_SKIPPED_SURFACE = _e()  # depth readings near the surface's zero with the state above them
K_DEPTH_CENSORED = _e()   # ... with the state below them, fused censored
L_SENSORS = ("imu", "zero_velocity", "zero_rate", "velocity_prior", "depth", "gravity")
L_IMU, L_ZV, L_ZR, L_VP, L_DEPTH, L_GRAVITY = range(6)
K_FUSED = _e(6)           # per L_SENSORS
K_REJECTED = _e(6)
# Totals (never zeroed): time in each mode, and which mode was counted first (1 model, 2 kinematic).
K_TIME_MODEL = _e()
K_TIME_KIN = _e()
K_TIME_FIRST = _e()
K_TIME_SEEN = _e(2)
# The last outcome of each update the kernel runs: nis, nis / threshold, accepted, fresh (not
# yet on the filter's last_innovation).
L_NIS = _e(6)
L_RATIO = _e(6)
L_OK = _e(6)
L_FRESH = _e(6)
N_ES = _e.size

# ---------------------------------------------------------------- flags of a conversion
F_VALID = 1               # no reference fault
F_GYRO = 2                # the MP_GYRO frame came
F_ACCEL = 4               # the MP_ACCEL frame came
F_TEMP = 8                # the MP_AUX frame came (temperature)
F_MODEL = 16              # model mode (else kinematic)
F_GCLIP_SHIFT = 5         # gyro clipped axes, 3 bits from here
F_ACLIP_SHIFT = 8         # accelerometer clipped axes, 3 bits from here

# Outcome of conversion / emit: the row is out (OK); the screen flagged it (SUSPECT: the
# caller decides, then calls emit again with screened=True); the full check failed (BAD + the
# kernels.H_* code).
OK, SUSPECT, BAD = 0, 1, 2


def config_vector(cfg, rate_hz: float) -> np.ndarray:
    """``ec`` from the configuration (estimator section, MotionPak noise)."""
    est = cfg.estimator
    ec = np.zeros(N_EC)
    ec[C_REST_N] = max(2, int(round(est.rest_window_s * cfg.sensors.motionpak.rate_hz)))
    ec[C_REST_W2] = est.rest_rate_rad_s ** 2
    ec[C_REST_LO], ec[C_REST_HI] = (G - est.rest_accel_m_s2) ** 2, (G + est.rest_accel_m_s2) ** 2
    ec[C_PRIOR_INTERVAL] = est.velocity_prior_interval_s
    ec[C_PRIOR_SD] = est.velocity_prior_sd_m_s
    ec[C_ZV_SD] = est.zero_velocity_sd_m_s
    ec[C_ZR_SD] = cfg.sensors.motionpak.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(rate_hz)
    ec[C_CHECK_EVERY] = 10
    ec[C_SD_EVERY] = max(1, int(est.euler_sd_every))
    ec[C_WINDOW] = est.reorder_window_s
    ec[C_TOL] = est.fuse_time_tolerance_s
    ec[C_STALE] = est.thrust_stale_s
    ec[C_DEPTH_SURFACE] = 3.0 * cfg.sensors.depth.noise_m
    ec[C_DEPTH_RECOVERY_N] = est.depth_gate_recovery_n
    ec[C_DEPTH_SCALE_VAR] = est.depth_scale_sd ** 2
    ec[C_GRAVITY_ON] = 1.0 if est.gravity_reference_sd_m_s2 > 0.0 else 0.0
    ec[C_DRIFT_VAR] = est.velocity_drift_sd_m_s ** 2
    return ec


def state_vector() -> np.ndarray:
    """A fresh ``es``: nothing held, no prior due yet, no healthy state kept."""
    es = np.zeros(N_ES)
    es[S_ACCEL + 2] = -G
    for k in (S_PRIOR_DUE, S_GOOD_T, S_TAIL_T, S_NEWEST, S_TH_T, S_SEEN_IMU, S_SEEN_DEPTH):
        es[k] = -math.inf
    es[S_T_START] = math.inf
    return es


@jit
def outcome(es, l, nis, thr, ok):
    """Update l's (L_*) last outcome, kept for the health message's test ratios."""
    es[L_NIS + l] = nis
    es[L_RATIO + l] = nis / thr
    es[L_OK + l] = 1.0 if ok else 0.0
    es[L_FRESH + l] = 1.0


@jit
def record(es, l, m, nis, thr, ok):
    """An update's result (kernels.update's) on record: counted, and its outcome kept."""
    if ok:
        es[K_FUSED + l] += 1.0
    else:
        es[K_REJECTED + l] += 1.0
    if m > 0:
        outcome(es, l, nis, thr, ok)


@jit
def row_values(ec, block, i, t, es, xn, P):
    """A row of ekf/estimator.py STATE_COLUMNS into ``block[i]``: t, the position, q, the
    Euler angles (KambaraEKF.euler_deg's kernel), nu, T, their sds and the Euler sds kept in
    es. sd_z adds the water density's error as a consider term: depth is pressure over the
    configured density, so a density off by a fraction s puts s times the depth on every
    reading alike, which no update can see (sd_z^2 = P_zz + C_DEPTH_SCALE_VAR depth^2, the
    last reading's depth); sd_x and sd_y a velocity error no sensor sees, accumulated since
    the start. True when the state might fail the guard (an entry non-finite or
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
    row[0] = t
    for k in range(3):                                   # x y z, the position (NED)
        row[1 + k] = xn[kn.X_R + k]
    # Dead reckoning also carries a velocity error no sensor sees (currents, the model's slowly
    # varying errors): sd_x^2 = P_xx + C_DRIFT_VAR (t - start)^2, likewise y.
    run = t - es[S_T_START] if t > es[S_T_START] else 0.0
    drift = ec[C_DRIFT_VAR] * run * run
    row[18] = math.sqrt(P[kn.E_R, kn.E_R] + drift)
    row[19] = math.sqrt(P[kn.E_R + 1, kn.E_R + 1] + drift)
    d = max(es[S_LAST_DEPTH], 0.0)
    row[20] = math.sqrt(P[kn.E_R + 2, kn.E_R + 2] + ec[C_DEPTH_SCALE_VAR] * d * d)
    for k in range(4):                                   # qw qx qy qz
        row[4 + k] = xn[kn.X_Q + k]
    row[8], row[9], row[10] = kn.euler_deg(xn)
    for k in range(6):                                   # u v w p q r, nu
        row[11 + k] = xn[kn.X_V + k]
    row[17] = xn[kn.X_T]
    for k in range(3):
        row[21 + k] = es[S_SD_EULER + k]
        row[24 + k] = math.sqrt(P[kn.E_V + k, kn.E_V + k])   # sd_u sd_v sd_w
    return suspect


@jit
def emit(ec, es, mem, block, i, t, screened):
    """The row of time t into block[i], through the guard: the full check (kernels.health)
    every C_CHECK_EVERY rows, the screen of :func:`row_values` on the others. A healthy row
    then keeps the state for a reset (once a second) and refreshes the Euler sds every
    C_SD_EVERY rows. ``screened``: the row is written and judged healthy already (the caller's
    answer to SUSPECT). Returns OK, SUSPECT or BAD + the health code."""
    xn, P, _, _, _, _, _ = kn.unpack(mem)
    if not screened:
        suspect = row_values(ec, block, i, t, es, xn, P)
        es[S_CHECK_AGE] += 1.0
        if es[S_CHECK_AGE] >= ec[C_CHECK_EVERY]:
            es[S_CHECK_AGE] = 0.0
            h = kn.health(xn, P)
            if h != kn.H_OK:
                return BAD + h
        elif suspect:
            return SUSPECT
    if t - es[S_GOOD_T] >= 1.0:
        es[S_GOOD:S_GOOD + kn.NN] = xn
        es[S_GOOD_T] = t
    es[S_SD_AGE] += 1.0
    if es[S_SD_AGE] >= ec[C_SD_EVERY]:
        out = np.empty(6)
        kn.euler_deg_and_sd(xn, P, out)
        for k in range(3):
            es[S_SD_EULER + k] = out[3 + k]
            block[i, 21 + k] = out[3 + k]
        es[S_SD_AGE] = 0.0
    return OK


@jit
def thrust_fresh(ec, es, t):
    """Model mode at sensor time t: a THRUST_CMD not older than C_STALE says the thrusters are
    enabled and not emergency-stopped (else kinematic mode)."""
    return es[S_HAVE_TH] != 0.0 and t - es[S_TH_T] <= ec[C_STALE] and es[S_TH_ON] != 0.0


@jit
def predict_to(par, mem, es, t, tf, tol, model):
    """Predict to t unless it is within ``tol`` after the filter time tf (the depth frame
    follows its conversion by 0.75 ms): model mode on the thrust command, kinematic mode on the
    last reading. Returns the filter time."""
    if t <= tf + tol:
        return tf
    dt = t - tf
    if dt <= 0.0:
        return tf
    if model:
        f = es[S_FORCE_CMD:S_FORCE_CMD + 5]
        kn.predict_model_mem(par, mem, dt, f[0], f[1], f[2], f[3], f[4])
    else:
        kn.predict_kinematic_mem(par, mem, dt, es[S_GYRO], es[S_GYRO + 1], es[S_GYRO + 2],
                                 es[S_ACCEL], es[S_ACCEL + 1], es[S_ACCEL + 2],
                                 int(es[S_GCLIP]), es[S_ACLIP] != 0.0)
    return t


@jit
def conversion(par, mem, ec, es, block, i, t, tf, flags, g0, g1, g2, a0, a1, a2, temp):
    """One conversion at sensor time t (filter time tf) with the reading's F_* ``flags``:

    1. a lost frame holds the last reading and counts its axes clipped (the noise widens);
    2. kinematic mode: predict with the trapezoid of the last and this reading, then the
       temperature on its own and the accelerometer as a gravity reference (unless clipped); model mode: predict on the thrust command (S_FORCE_CMD), then
       gyro, accelerometer and temperature as one measurement, clipped or lost axes left out;
    3. at rest (|w| and | |f| - g | under their thresholds for C_REST_N conversions) a
       zero-velocity and a zero-rate update; kinematic mode in motion: the bounded-velocity
       prior every C_PRIOR_INTERVAL s;
    4. the row (:func:`emit`).

    Returns (OK / SUSPECT / BAD + code, the filter time after the step)."""
    es[K_CONVERSIONS] += 1.0
    valid = (flags & F_VALID) != 0
    has_g = valid and (flags & F_GYRO) != 0
    has_a = valid and (flags & F_ACCEL) != 0
    if not valid:
        es[K_SKIPPED_IMU] += 1.0
    p0, p1, p2 = es[S_GYRO], es[S_GYRO + 1], es[S_GYRO + 2]
    q0, q1, q2 = es[S_ACCEL], es[S_ACCEL + 1], es[S_ACCEL + 2]
    if has_g:
        clip = (flags >> F_GCLIP_SHIFT) & 7
        es[S_GCLIP] = clip
        if clip:   # a clipped axis reads its bound: the true rate is beyond it, by this expected
            ex = par[kn.P_CLIP_EXCESS]
            if clip & 1:
                g0 += ex if g0 > 0.0 else -ex
            if clip & 2:
                g1 += ex if g1 > 0.0 else -ex
            if clip & 4:
                g2 += ex if g2 > 0.0 else -ex
    else:
        es[S_GCLIP] = 7
        g0, g1, g2 = p0, p1, p2
    if has_a:
        es[S_ACLIP] = 1.0 if (flags >> F_ACLIP_SHIFT) & 7 else 0.0
    else:
        es[S_ACLIP] = 1.0
        a0, a1, a2 = q0, q1, q2
    es[S_GYRO], es[S_GYRO + 1], es[S_GYRO + 2] = g0, g1, g2
    es[S_ACCEL], es[S_ACCEL + 1], es[S_ACCEL + 2] = a0, a1, a2
    model = (flags & F_MODEL) != 0
    dt = t - tf
    if not model:
        if not t <= tf:
            kn.predict_kinematic_mem(par, mem, dt, 0.5 * (p0 + g0), 0.5 * (p1 + g1), 0.5 * (p2 + g2),
                                     0.5 * (q0 + a0), 0.5 * (q1 + a1), 0.5 * (q2 + a2),
                                     int(es[S_GCLIP]), es[S_ACLIP] != 0.0)
            tf = t
        if valid and (flags & F_TEMP) != 0:
            kn.update_temperature_mem(par, mem, temp)
        if has_a and es[S_ACLIP] == 0.0 and ec[C_GRAVITY_ON] != 0.0:
            m, nis, thr, ok = kn.update(kn.U_GRAVITY, par, mem, a0, a1, a2, 0.0, 0.0, 0.0, 0.0, 0, False)
            record(es, L_GRAVITY, m, nis, thr, ok)
    else:
        tf = predict_to(par, mem, es, t, tf, 0.0, True)
        mask = 0
        if has_g:
            mask = 7 & ~(flags >> F_GCLIP_SHIFT)
        if has_a:
            mask |= (7 & ~(flags >> F_ACLIP_SHIFT)) << 3
        if valid and (flags & F_TEMP) != 0:
            mask |= 64
        m, nis, thr, ok = kn.update(kn.U_IMU, par, mem, g0, g1, g2, a0, a1, a2, temp, mask, False)
        if m < 0:   # no model Jacobian since the initialisation
            kn.relinearise_mem(par, mem)
            m, nis, thr, ok = kn.update(kn.U_IMU, par, mem, g0, g1, g2, a0, a1, a2, temp, mask, False)
        record(es, L_IMU, m, nis, thr, ok)
    k = 0 if model else 1
    if es[K_TIME_SEEN + k] == 0.0:
        es[K_TIME_SEEN + k] = 1.0
        if es[K_TIME_FIRST] == 0.0:
            es[K_TIME_FIRST] = 1.0 + k
    es[K_TIME_MODEL + k] += 0.0 if 0.0 > dt else dt   # max(dt, 0.0), NaN kept
    if has_g and has_a:
        if g0 * g0 + g1 * g1 + g2 * g2 < ec[C_REST_W2] and \
                ec[C_REST_LO] < a0 * a0 + a1 * a1 + a2 * a2 < ec[C_REST_HI]:
            es[S_STILL] += 1.0
        else:
            es[S_STILL] = 0.0
        es[S_AT_REST] = 1.0 if es[S_STILL] >= ec[C_REST_N] else 0.0
        if es[S_AT_REST] != 0.0:
            m, nis, thr, ok = kn.update(kn.U_VELOCITY, par, mem, 0.0, 0.0, 0.0, ec[C_ZV_SD], 0.0, 0.0, 0.0,
                                        0, True)
            record(es, L_ZV, m, nis, thr, ok)
            m, nis, thr, ok = kn.update(kn.U_ZERO_RATE, par, mem, g0, g1, g2, ec[C_ZR_SD], 0.0, 0.0, 0.0,
                                        0, model)
            record(es, L_ZR, m, nis, thr, ok)
    if not model and t >= es[S_PRIOR_DUE] and es[S_AT_REST] == 0.0:
        es[S_PRIOR_DUE] = t + ec[C_PRIOR_INTERVAL]
        m, nis, thr, ok = kn.update(kn.U_VELOCITY, par, mem, 0.0, 0.0, 0.0, ec[C_PRIOR_SD], 0.0, 0.0, 0.0,
                                    0, False)
        record(es, L_VP, m, nis, thr, ok)
    return emit(ec, es, mem, block, i, t, False), tf
