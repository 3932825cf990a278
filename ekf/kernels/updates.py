"""The measurement updates of ekf/filter.py, compiled: each sensor's rows of H, y = z - h(x) and R
from its model (ekf/kernels/models.py), and one Kalman update (fuse) for all of them.
"""
from __future__ import annotations

import math

import numpy as np

from ekf.kernels.layout import (
    CARRY_JAC_AGE,
    CARRY_JAC_NU,
    CARRY_JAC_Q,
    CARRY_LAST_FUSED,
    CARRY_LAST_ROWS,
    CARRY_NUDOT,
    CARRY_SURGE_INERTIA_COLUMN,
    CARRY_THRUST_GAIN_ROWS,
    ERR_ACCEL_BIAS,
    ERR_ACCEL_ERROR,
    ERR_ANGULAR_ERROR,
    ERR_ATTITUDE,
    ERR_DEPTH_ZERO,
    ERR_GYRO_BIAS,
    ERR_MAG_BIAS,
    ERR_RATE,
    ERR_SIZE,
    ERR_SOFT_IRON,
    ERR_TEMPERATURE,
    ERR_SURGE_INERTIA,
    ERR_THRUST_GAIN,
    ERR_TILT_ZERO,
    ERR_VELOCITY,
    IMU_ROWS,
    NOM_ACCEL_BIAS,
    NOM_DEPTH_ZERO,
    NOM_GYRO_BIAS,
    NOM_MAG_BIAS,
    NOM_QUATERNION,
    NOM_RATE,
    NOM_SOFT_IRON,
    NOM_TEMPERATURE,
    NOM_TILT_ZERO,
    NOM_VELOCITY,
    PAR_ACCEL_LEVER_ARM,
    PAR_DEPTH_VAR,
    PAR_GATE,
    PAR_GRAVITY,
    PAR_GRAVITY_REF_GAIN,
    PAR_GRAVITY_REF_SD,
    PAR_IMU_GATE_SCALE,
    PAR_IMU_VAR,
    PAR_MAG_VAR,
    PAR_TEMPERATURE_VAR,
    PAR_TILT_VAR,
    WORK_DX,
    WORK_H,
    WORK_H14,
    WORK_HN,
    WORK_HX,
    WORK_L,
    WORK_PREDICTED,
    WORK_R,
    WORK_S,
    WORK_W,
    WORK_Y,
    WORK_Z,
    inlined,
    jit,
    unpack,
)
from ekf.kernels.models import (
    accelerometer_reading,
    centripetal,
    chain_through_model,
    depth_reading,
    inclinometer_reading,
    magnetometer_reading,
    turn_rate_jacobian_into,
)
from ekf.kernels.quaternion import rotation_matrix, skew_into, tangent_row, times_exp_normalised, wrap_pi
from ekf.kernels.sparse import mirror_upper, sparse_times


UPDATE_IMU, UPDATE_DEPTH, UPDATE_MAGNETOMETER, UPDATE_INCLINOMETER, UPDATE_VELOCITY, UPDATE_ZERO_RATE, UPDATE_FUSE, UPDATE_GRAVITY = range(8)


@inlined
def to_error_row(c, q, H, r):
    """A 14-state Jacobian row c (q in raw components) as row r of the error-state H:
    q's four columns times Xi(q), the rest in place (ekf/filter.py _to_error)."""
    for j in range(9):
        H[r, j] = c[j]
    H[r, ERR_ATTITUDE], H[r, ERR_ATTITUDE + 1], H[r, ERR_ATTITUDE + 2] = tangent_row(c[9], c[10], c[11], c[12], q)
    H[r, ERR_TEMPERATURE] = c[13]


@inlined
def model_error_columns(Hn, tg, c_ku, H, row0):
    """The columns of the model's additions for readings of dnu/dt: dh/dd = dh/d(dv/dt),
    dh/dd_w = dh/d(dw/dt), dh/dg_i = dh/dnu_dot (d nu_dot / d g_i), and
    dh/dk_u = dh/dnu_dot c (the surge inertia's column, ekf/kernels/models.py)."""
    for i in range(Hn.shape[0]):
        s = 0.0
        for k in range(6):
            s += Hn[i, k] * c_ku[k]
        H[row0 + i, ERR_SURGE_INERTIA] = s
        r = row0 + i
        for j in range(3):
            H[r, ERR_ACCEL_ERROR + j] = Hn[i, j]
            H[r, ERR_ANGULAR_ERROR + j] = Hn[i, 3 + j]
        for g in range(5):
            s = 0.0
            for k in range(6):
                s += Hn[i, k] * tg[g, k]
            H[r, ERR_THRUST_GAIN + g] = s


@jit
def inject(xn, dx):
    """Nominal <- nominal (+) error: additive except q <- q (x) exp(dtheta)."""
    for i in range(9):
        xn[i] += dx[i]
    times_exp_normalised(xn[NOM_QUATERNION:NOM_QUATERNION + 4], dx[ERR_ATTITUDE], dx[ERR_ATTITUDE + 1], dx[ERR_ATTITUDE + 2])
    xn[NOM_TEMPERATURE] += dx[ERR_TEMPERATURE]
    for i in range(ERR_GYRO_BIAS, ERR_SIZE):
        xn[i + 1] += dx[i]


@jit
def fuse(par, xn, P, work, m, gate, gate_scale, lo, hi):
    """Kalman update with the m rows of H, y = z - h(x) and diagonal R in ``work`` (WORK_H, WORK_Y,
    WORK_R), through the Cholesky factor of the innovation covariance:

        S = H P H^T + R = L L^T,   W = L^-1 H P,   z = L^-1 y,   NIS = y^T S^-1 y = |z|^2,
        K = P H^T S^-1 = W^T L^-1,   dx = K y = W^T z,   P <- P - K S K^T = P - W^T W.

    Only the error states lo..hi-1 (a) are corrected; the rest (c) are consider states (the
    Schmidt-Kalman update, K_c = 0): their estimate and P_cc stay, P_aa -= (W^T W)_aa and the
    cross terms P_ac -= (W^T W)_ac, which is P - K H P - P H^T K^T + K S K^T with K_c = 0.
    (0, n): the ordinary update.

    Chi-square gate: NIS against par's chi2.ppf(gate_probability, m) times ``gate_scale``; a
    rejected measurement, or an S that is not positive definite (a broken P: NIS NaN), leaves
    the state untouched. The short-form covariance update (the estimator's PD guard checks)
    runs on P's upper triangle, mirrored: P stays exactly symmetric (the kernels keep it so;
    H P uses P's rows). Returns (nis, threshold, accepted); S, L, W and z stay in work."""
    n = P.shape[0]
    H = work[WORK_H:WORK_H + m * n].reshape((m, n))
    y = work[WORK_Y:WORK_Y + m]
    Rd = work[WORK_R:WORK_R + m]
    S = work[WORK_S:WORK_S + m * m].reshape((m, m))
    L = work[WORK_L:WORK_L + m * m].reshape((m, m))
    z = work[WORK_Z:WORK_Z + m]
    W = work[WORK_W:WORK_W + m * n].reshape((m, n))
    dx = work[WORK_DX:WORK_DX + n]
    thr = par[PAR_GATE + m - 1] * gate_scale
    # H P over H's non-zeros (P symmetric: H P = (P H^T)^T); S = H P H^T + R
    nz = np.empty((m, n), np.int64)
    nnz = np.zeros(m, np.int64)
    for r in range(m):
        for k in range(n):
            if H[r, k] != 0.0:
                nz[r, nnz[r]] = k
                nnz[r] += 1
    sparse_times(H, nz, nnz, P, W)
    for r in range(m):
        for c in range(m):
            s = 0.0
            for t in range(nnz[r]):
                k = nz[r, t]
                s += H[r, k] * W[c, k]
            S[r, c] = s
        S[r, r] += Rd[r]
    # L, z = L^-1 y, W = L^-1 H P (row by row, forward substitution)
    nis = 0.0
    for i in range(m):
        for j in range(i + 1):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:   # not positive definite (or NaN)
                    return math.nan, thr, False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        zi = y[i]
        for k in range(i):
            zi -= L[i, k] * z[k]
        z[i] = zi / L[i, i]
        nis += z[i] * z[i]
    if gate and not nis <= thr:   # also catches a NaN nis
        return nis, thr, False
    for i in range(m):
        wi = W[i]
        for k in range(i):
            e = L[i, k]
            wk = W[k]
            for j in range(n):
                wi[j] -= e * wk[j]
        e = 1.0 / L[i, i]
        for j in range(n):
            wi[j] *= e
    # dx = W^T z; P <- P - W^T W, upper triangle then mirrored
    for j in range(n):
        dx[j] = 0.0
    for r in range(m):
        zr = z[r]
        wr = W[r]
        for j in range(lo, hi):
            dx[j] += wr[j] * zr
    for i in range(hi):
        Pi = P[i]
        j0, j1 = (i, n) if i >= lo else (lo, hi)   # the upper triangle's entries with i or j in a
        for r in range(m):
            e = W[r, i]
            wr = W[r]
            for t in range(j1 - j0):   # j = j0 + t: a loop from 0 vectorises, range(j0, j1) does not
                Pi[j0 + t] -= e * wr[j0 + t]
    mirror_upper(P)
    inject(xn, dx)
    return nis, thr, True


@inlined
def _clear_rows(work, m):
    for i in range(WORK_H, WORK_H + m * ERR_SIZE):
        work[i] = 0.0


@jit
def imu_rows(par, xn, carry, work, m0, m1, m2, s0, s1, s2, temp, mask):
    """Model mode: gyro m0..m2, accelerometer s0..s2 and temperature of one conversion as one
    measurement [4.1, 4.2]:

        w_m = w + b_g,   a_m = f(r_a; nu, dnu/dt, q) + b_a,   T_m = T

    dnu/dt is the process model's (so the accelerometer's Jacobian is chained through
    d nu_dot/dx, and dh/dd = dh/d(dv/dt)). ``mask`` bit i keeps row i (gyro 0-2,
    accelerometer 3-5, temperature 6): a clipped or missing axis is left out. Returns the
    rows kept. Needs the cached model Jacobian (CARRY_JAC_AGE finite: relinearise first after an
    initialisation)."""
    H = work[WORK_H:WORK_H + IMU_ROWS * ERR_SIZE].reshape((IMU_ROWS, ERR_SIZE))
    y = work[WORK_Y:WORK_Y + IMU_ROWS]
    Rd = work[WORK_R:WORK_R + IMU_ROWS]
    _clear_rows(work, IMU_ROWS)
    gyro = (m0, m1, m2)
    accel = (s0, s1, s2)
    for i in range(3):
        H[i, ERR_RATE + i] = 1.0
        H[i, ERR_GYRO_BIAS + i] = 1.0
        y[i] = gyro[i] - (xn[NOM_RATE + i] + xn[NOM_GYRO_BIAS + i])
    if mask & 0b111000:
        nd = carry[CARRY_NUDOT:CARRY_NUDOT + 6]
        h = work[WORK_PREDICTED:WORK_PREDICTED + 3]
        Hx = work[WORK_HX:WORK_HX + 42].reshape((3, 14))
        Hn = work[WORK_HN:WORK_HN + 18].reshape((3, 6))
        Hc = work[WORK_H14:WORK_H14 + 42].reshape((3, 14))
        accelerometer_reading(par, xn, nd, h, Hx, Hn)
        chain_through_model(Hx, Hn, carry[CARRY_JAC_NU:CARRY_JAC_NU + 36].reshape((6, 6)), carry[CARRY_JAC_Q:CARRY_JAC_Q + 24].reshape((6, 4)), Hc)
        for i in range(3):
            to_error_row(Hc[i], xn[NOM_QUATERNION:NOM_QUATERNION + 4], H, 3 + i)
        model_error_columns(Hn, carry[CARRY_THRUST_GAIN_ROWS:CARRY_THRUST_GAIN_ROWS + 30].reshape((5, 6)), carry[CARRY_SURGE_INERTIA_COLUMN:CARRY_SURGE_INERTIA_COLUMN + 6], H, 3)
        for i in range(3):
            H[3 + i, ERR_ACCEL_BIAS + i] = 1.0
            y[3 + i] = accel[i] - (h[i] + xn[NOM_ACCEL_BIAS + i])
    H[6, ERR_TEMPERATURE] = 1.0
    y[6] = temp - xn[NOM_TEMPERATURE]
    m = 0
    for i in range(IMU_ROWS):
        if mask & (1 << i):
            if m != i:
                for j in range(ERR_SIZE):
                    H[m, j] = H[i, j]
                y[m] = y[i]
            Rd[m] = par[PAR_IMU_VAR + i]
            m += 1
    return m


@jit
def depth_rows(par, xn, work, depth_m):
    """depth_m = r_z + [R(q) r_d]_z + z_0 (the depth model plus the zero-offset state)."""
    _clear_rows(work, 1)
    H = work[WORK_H:WORK_H + ERR_SIZE].reshape((1, ERR_SIZE))
    H14 = work[WORK_H14:WORK_H14 + 14].reshape((1, 14))
    h = depth_reading(par, xn, H14)
    to_error_row(H14[0], xn[NOM_QUATERNION:NOM_QUATERNION + 4], H, 0)
    H[0, ERR_DEPTH_ZERO] = 1.0
    work[WORK_Y] = depth_m - h - xn[NOM_DEPTH_ZERO]
    work[WORK_R] = par[PAR_DEPTH_VAR]


@jit
def magnetometer_rows(par, xn, work, b0, b1, b2):
    """B_m = (I + E) R(q)^T B_I + b_m (site field, declination included), uT: the vector
    form, with the residual soft iron E (symmetric: xx, yy, zz, xy, xz, yz) and hard iron
    b_m states."""
    _clear_rows(work, 3)
    H = work[WORK_H:WORK_H + 3 * ERR_SIZE].reshape((3, ERR_SIZE))
    H14 = work[WORK_H14:WORK_H14 + 42].reshape((3, 14))
    b = work[WORK_PREDICTED:WORK_PREDICTED + 3]   # nominal calibration: b = R^T B_I
    magnetometer_reading(par, xn, b, H14)
    for i in range(3):
        to_error_row(H14[i], xn[NOM_QUATERNION:NOM_QUATERNION + 4], H, i)
    exx, eyy, ezz, exy, exz, eyz = xn[NOM_SOFT_IRON], xn[NOM_SOFT_IRON + 1], xn[NOM_SOFT_IRON + 2], xn[NOM_SOFT_IRON + 3], xn[NOM_SOFT_IRON + 4], xn[NOM_SOFT_IRON + 5]
    S = ((1.0 + exx, exy, exz), (exy, 1.0 + eyy, eyz), (exz, eyz, 1.0 + ezz))
    th = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            th[i, j] = H[i, ERR_ATTITUDE + j]
    z = (b0, b1, b2)
    for i in range(3):
        for j in range(3):
            H[i, ERR_ATTITUDE + j] = S[i][0] * th[0, j] + S[i][1] * th[1, j] + S[i][2] * th[2, j]
        H[i, ERR_MAG_BIAS + i] = 1.0
        work[WORK_Y + i] = z[i] - (S[i][0] * b[0] + S[i][1] * b[1] + S[i][2] * b[2]) - xn[NOM_MAG_BIAS + i]
        work[WORK_R + i] = par[PAR_MAG_VAR]
    # d(E b)/d(exx, eyy, ezz, exy, exz, eyz)
    H[0, ERR_SOFT_IRON], H[0, ERR_SOFT_IRON + 3], H[0, ERR_SOFT_IRON + 4] = b[0], b[1], b[2]
    H[1, ERR_SOFT_IRON + 1], H[1, ERR_SOFT_IRON + 3], H[1, ERR_SOFT_IRON + 5] = b[1], b[0], b[2]
    H[2, ERR_SOFT_IRON + 2], H[2, ERR_SOFT_IRON + 4], H[2, ERR_SOFT_IRON + 5] = b[2], b[0], b[1]


FIELD_FITS, FIELD_NORM, FIELD_DIP = 0, 1, 2   # field_check's answers


@jit
def field_norm_and_dip(b0, b1, b2, k0, k1, k2):
    """|b| (uT) and the dip asin(b . k / |b|) (rad, 0 for b = 0) of a field b in {B} (a
    reading less the hard iron), k the down axis in {B}: what ekf/compass.py checks a
    reading by."""
    n = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    if n > 0.0:
        return n, math.asin(max(-1.0, min(1.0, (b0 * k0 + b1 * k1 + b2 * k2) / n)))
    return n, 0.0


@jit
def field_check(b0, b1, b2, k0, k1, k2, norm_ut, dip_rad, norm_tol, dip_tol_rad):
    """The compass guard's check of a field b (:func:`field_norm_and_dip`) against the site
    field's norm and dip (ekf/compass.py CompassGuard.check): FIELD_FITS, or the first check
    it fails (FIELD_NORM, FIELD_DIP)."""
    n, dip = field_norm_and_dip(b0, b1, b2, k0, k1, k2)
    if not abs(n / norm_ut - 1.0) <= norm_tol:
        return FIELD_NORM
    if not abs(dip - dip_rad) <= dip_tol_rad:
        return FIELD_DIP
    return FIELD_FITS


@jit
def inclinometer_rows(par, xn, carry, work, pitch_rad, roll_rad):
    """Acceleration-compensated inclinometer (model mode): pitch and roll as the direction of
    the modelled specific force at r_c plus the module's zero z_tilt, chained through the
    process model like the accelerometer (needs the cached model Jacobian, as imu_rows); y
    wrapped to [-pi, pi)."""
    _clear_rows(work, 2)
    H = work[WORK_H:WORK_H + 2 * ERR_SIZE].reshape((2, ERR_SIZE))
    h = work[WORK_PREDICTED:WORK_PREDICTED + 2]
    Hx = work[WORK_HX:WORK_HX + 28].reshape((2, 14))
    Hn = work[WORK_HN:WORK_HN + 12].reshape((2, 6))
    Hc = work[WORK_H14:WORK_H14 + 28].reshape((2, 14))
    inclinometer_reading(par, xn, carry[CARRY_NUDOT:CARRY_NUDOT + 6], h, Hx, Hn)
    chain_through_model(Hx, Hn, carry[CARRY_JAC_NU:CARRY_JAC_NU + 36].reshape((6, 6)), carry[CARRY_JAC_Q:CARRY_JAC_Q + 24].reshape((6, 4)), Hc)
    for i in range(2):
        to_error_row(Hc[i], xn[NOM_QUATERNION:NOM_QUATERNION + 4], H, i)
    model_error_columns(Hn, carry[CARRY_THRUST_GAIN_ROWS:CARRY_THRUST_GAIN_ROWS + 30].reshape((5, 6)), carry[CARRY_SURGE_INERTIA_COLUMN:CARRY_SURGE_INERTIA_COLUMN + 6], H, 0)
    # The module's own zero (mounting included): a constant the data sheet bounds, z_tilt.
    H[0, ERR_TILT_ZERO] = 1.0
    H[1, ERR_TILT_ZERO + 1] = 1.0
    work[WORK_Y] = wrap_pi(pitch_rad - h[0] - xn[NOM_TILT_ZERO])
    work[WORK_Y + 1] = wrap_pi(roll_rad - h[1] - xn[NOM_TILT_ZERO + 1])
    work[WORK_R] = work[WORK_R + 1] = par[PAR_TILT_VAR]


@jit
def velocity_rows(xn, work, v0, v1, v2, sd):
    """Pseudo-measurement of the body velocity (zero at rest, bounded motion), sd m/s."""
    _clear_rows(work, 3)
    v = (v0, v1, v2)
    for i in range(3):
        work[WORK_H + i * ERR_SIZE + ERR_VELOCITY + i] = 1.0
        work[WORK_Y + i] = v[i] - xn[NOM_VELOCITY + i]
        work[WORK_R + i] = sd * sd


@jit
def zero_rate_rows(xn, work, model_mode, m0, m1, m2, sd):
    """At rest the true rate is zero: the gyro reading m is its bias (w_m = 0 + b_g); in
    model mode w is a state, so the reading is w + b_g with w observed to be zero."""
    _clear_rows(work, 3)
    m = (m0, m1, m2)
    for i in range(3):
        work[WORK_H + i * ERR_SIZE + ERR_GYRO_BIAS + i] = 1.0
        h = xn[NOM_GYRO_BIAS + i]
        if model_mode:
            work[WORK_H + i * ERR_SIZE + ERR_RATE + i] = 1.0
            h = xn[NOM_RATE + i] + xn[NOM_GYRO_BIAS + i]
        work[WORK_Y + i] = m[i] - h
        work[WORK_R + i] = sd * sd


@jit
def gravity_rows(par, xn, work, s0, s1, s2):
    """Kinematic mode: the accelerometer as a gravity reference, as an AHRS uses it. The
    specific force is s = a - g k + b_a + w x (w x r_a), k = R^T e_z; with the non-gravity
    acceleration a taken as noise:

        h = -g k + b_a + w x (w x r_a),   dh/dtheta = -g S(k),   dh/db_a = I,
        dh/dw = (w.r_a) I + w r_a^T - 2 r_a w^T

    (k = k_hat + S(k_hat) dtheta for q = q_hat (x) exp(dtheta)). Its sd per axis grows with
    what says a is not zero: sigma^2 = sd0^2 + c^2 (| |s| - g |^2 + |y|^2), y = s - h the
    estimate of a itself, so a turn or a shake weighs less, as the AHRS gains of Madgwick's and
    Fusion's acceleration rejection do, and the update stays bounded (NIS <= 3 / c^2) rather
    than being gated."""
    _clear_rows(work, 3)
    g = par[PAR_GRAVITY]
    R = rotation_matrix(xn[NOM_QUATERNION:NOM_QUATERNION + 4])
    k0, k1, k2 = R[6], R[7], R[8]
    w0, w1, w2 = xn[NOM_RATE], xn[NOM_RATE + 1], xn[NOM_RATE + 2]
    ra0, ra1, ra2 = par[PAR_ACCEL_LEVER_ARM], par[PAR_ACCEL_LEVER_ARM + 1], par[PAR_ACCEL_LEVER_ARM + 2]
    c0, c1, c2 = centripetal(w0, w1, w2, ra0, ra1, ra2)
    h0 = -g * k0 + xn[NOM_ACCEL_BIAS] + c0
    h1 = -g * k1 + xn[NOM_ACCEL_BIAS + 1] + c1
    h2 = -g * k2 + xn[NOM_ACCEL_BIAS + 2] + c2
    y0, y1, y2 = s0 - h0, s1 - h1, s2 - h2
    H = work[WORK_H:WORK_H + 3 * ERR_SIZE].reshape((3, ERR_SIZE))
    skew_into(H, 0, ERR_ATTITUDE, k0, k1, k2, -g)
    turn_rate_jacobian_into(H, 0, ERR_RATE, 0.0, 0.0, 0.0, w0, w1, w2, ra0, ra1, ra2)
    for i in range(3):
        H[i, ERR_ACCEL_BIAS + i] = 1.0
    work[WORK_Y], work[WORK_Y + 1], work[WORK_Y + 2] = y0, y1, y2
    df = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) - g
    c = par[PAR_GRAVITY_REF_GAIN]
    var = par[PAR_GRAVITY_REF_SD] ** 2 + c * c * (df * df + y0 * y0 + y1 * y1 + y2 * y2)
    for i in range(3):
        work[WORK_R + i] = var


@jit
def update_temperature(par, xn, P, temp):
    """Kinematic mode: T is decoupled from the rest, a scalar Kalman update on its own."""
    r = par[PAR_TEMPERATURE_VAR]
    p = P[ERR_TEMPERATURE, ERR_TEMPERATURE]
    k = p / (p + r)
    xn[NOM_TEMPERATURE] += k * (temp - xn[NOM_TEMPERATURE])
    n = P.shape[0]
    for j in range(n):
        P[ERR_TEMPERATURE, j] *= 1.0 - k
    for j in range(n):
        P[j, ERR_TEMPERATURE] *= 1.0 - k
    P[ERR_TEMPERATURE, ERR_TEMPERATURE] = p * r / (p + r)


@jit
def update_temperature_mem(par, mem, temp):
    xn, P, _, _, _, _, _ = unpack(mem)
    update_temperature(par, xn, P, temp)


@jit
def update(kind, par, mem, z0, z1, z2, z3, z4, z5, z6, mask, flag):
    """The measurement update ``kind`` (UPDATE_*): its model's rows, then fuse. Readings z0..
    (unused ones ignored):

    - UPDATE_IMU: gyro z0..z2, accelerometer z3..z5, temperature z6, row ``mask`` (imu_rows),
      gated at PAR_IMU_GATE_SCALE times the chi-square gate;
    - UPDATE_DEPTH: depth z0; UPDATE_INCLINOMETER: pitch z0, roll z1;
    - UPDATE_MAGNETOMETER: field z0..z2; ``flag``: correct the hard iron b_m only (fuse's lo, hi);
    - UPDATE_VELOCITY: velocity z0..z2, sd z3, gated if ``flag``;
    - UPDATE_ZERO_RATE: gyro z0..z2, sd z3, ``flag``: model mode;
    - UPDATE_FUSE: the ``mask`` rows of H, y, R already in work, gated if ``flag``, gate scale z0;
    - UPDATE_GRAVITY: specific force z0..z2 as a gravity reference (kinematic mode), not gated.

    Returns (rows, nis, threshold, accepted); no rows: (0, 0, 0, True), nothing fused; the
    IMU and inclinometer without a model Jacobian (CARRY_JAC_AGE inf, just initialised): rows -1,
    nothing done (relinearise, then update again).
    One fuse call site: numba links each callee into the entry and LLVM inlines it at every
    call, so a fuse per sensor would compile (and cost the cold start) once per sensor.
    ``mem``: the filter's arrays in one buffer (unpack)."""
    xn, P, _, _, _, carry, work = unpack(mem)
    if (kind == UPDATE_IMU or kind == UPDATE_INCLINOMETER) and carry[CARRY_JAC_AGE] == math.inf:
        return -1, 0.0, 0.0, False
    gate, scale = True, 1.0
    lo, hi = 0, P.shape[0]
    if kind == UPDATE_IMU:
        m = imu_rows(par, xn, carry, work, z0, z1, z2, z3, z4, z5, z6, mask)
        scale = par[PAR_IMU_GATE_SCALE]
        if m == 0:
            return 0, 0.0, 0.0, True
    elif kind == UPDATE_DEPTH:
        depth_rows(par, xn, work, z0)
        m = 1
    elif kind == UPDATE_MAGNETOMETER:
        magnetometer_rows(par, xn, work, z0, z1, z2)
        m = 3
        if flag:   # the hard iron alone, against the attitude as it is (Schmidt)
            lo, hi = ERR_MAG_BIAS, ERR_MAG_BIAS + 3
    elif kind == UPDATE_INCLINOMETER:
        inclinometer_rows(par, xn, carry, work, z0, z1)
        m = 2
    elif kind == UPDATE_VELOCITY:
        velocity_rows(xn, work, z0, z1, z2, z3)
        m, gate = 3, flag
    elif kind == UPDATE_ZERO_RATE:
        zero_rate_rows(xn, work, flag, z0, z1, z2, z3)
        m = 3
    elif kind == UPDATE_GRAVITY:
        gravity_rows(par, xn, work, z0, z1, z2)
        m, gate = 3, False
    else:
        m, gate, scale = mask, flag, z0
    nis, thr, ok = fuse(par, xn, P, work, m, gate, scale, lo, hi)
    carry[CARRY_LAST_ROWS] = m
    carry[CARRY_LAST_FUSED] = 1.0 if ok else 0.0
    return m, nis, thr, ok
