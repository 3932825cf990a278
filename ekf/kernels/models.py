"""The process model (ekf/dynamics.py VehicleModel, docs/models.md 2) and the sensor models
(ekf/sensors.py SensorModels, docs/models.md 3) with their Jacobians, compiled: the single
implementation, which the filter's kernels and the Python classes both call. Parameters come
in ``par`` (ekf/kernels/layout.py PARAMS); x is the paper's 14-number state (or the nominal
state, whose first 14 numbers it is).
"""
from __future__ import annotations

import math

import numpy as np

from ekf.kernels.layout import (
    NOM_POSITION,
    NOM_QUATERNION,
    NOM_RATE,
    NOM_TEMPERATURE,
    PAR_ACCEL_BIAS,
    PAR_ACCEL_LEVER_ARM,
    PAR_ACCEL_SENSITIVITY,
    PAR_ACCEL_TEMP_COEFF,
    PAR_BUOYANCY,
    PAR_BUOYANCY_CENTRE,
    PAR_DEPTH_BIAS,
    PAR_DEPTH_POSITION,
    PAR_DRAG_LINEAR,
    PAR_DRAG_QUADRATIC,
    PAR_GRAVITY,
    PAR_HARD_IRON,
    PAR_MASS,
    PAR_MASS_INV,
    PAR_MASS_INV_THRUST,
    PAR_NET_WEIGHT,
    PAR_NUDOT_Q_MAP,
    PAR_SITE_FIELD,
    PAR_SOFT_IRON,
    PAR_TCM2_POSITION,
    PAR_TCM2_ROTATION,
    VEHICLE_STATE_SIZE,
    inlined,
    jit,
)
from ekf.kernels.quaternion import down_axis, rotate_inverse_jacobian_into

_DEPTH = NOM_POSITION + 2   # r_z, NED down


@jit
def momentum_and_drag(par, nu, p, d):
    """p = M nu (the Kirchhoff momenta) and d = D nu (the quadratic drag's row sums before
    Diag(|nu|)): what nu_dot and its Jacobian both start from."""
    for i in range(6):
        sp = 0.0
        sd = 0.0
        for j in range(6):
            sp += par[PAR_MASS + 6 * i + j] * nu[j]
            sd += par[PAR_DRAG_QUADRATIC + 6 * i + j] * nu[j]
        p[i] = sp
        d[i] = sd


@jit
def coriolis_terms(nu, p):
    """C(nu) nu = [w x p1 ; w x p2 + v x p1] from the momenta p = M nu (Kirchhoff form) [3.3]."""
    v0, v1, v2, w0, w1, w2 = nu[0], nu[1], nu[2], nu[3], nu[4], nu[5]
    return (w1 * p[2] - w2 * p[1], w2 * p[0] - w0 * p[2], w0 * p[1] - w1 * p[0],
            w1 * p[5] - w2 * p[4] + v1 * p[2] - v2 * p[1], w2 * p[3] - w0 * p[5] + v2 * p[0] - v0 * p[2],
            w0 * p[4] - w1 * p[3] + v0 * p[1] - v1 * p[0])


@jit
def nu_dot(par, nu, q, force_n, out):
    """out = dnu/dt = M^-1 (tau_thr(u) - C nu - D nu - D_lin nu + g(q))  [3.3, 3.4]
    (VehicleModel.nu_dot). C nu = [w x p1 ; w x p2 + v x p1] with p = M nu (Kirchhoff form),
    D(nu) nu = Diag(|nu|) D nu, g(q) = [(m g - rho g V) k ; r_b x (-rho g V k)], k = R^T e_z."""
    v0, v1, v2, w0, w1, w2 = nu[0], nu[1], nu[2], nu[3], nu[4], nu[5]
    p = np.empty(6)
    d = np.empty(6)
    momentum_and_drag(par, nu, p, d)
    k0, k1, k2 = down_axis(q)
    wb, bb = par[PAR_NET_WEIGHT], par[PAR_BUOYANCY]
    rb0, rb1, rb2 = par[PAR_BUOYANCY_CENTRE], par[PAR_BUOYANCY_CENTRE + 1], par[PAR_BUOYANCY_CENTRE + 2]
    dl = PAR_DRAG_LINEAR
    c = coriolis_terms(nu, p)
    rf = np.empty(6)
    rf[0] = wb * k0 - c[0] - abs(v0) * d[0] - par[dl] * v0
    rf[1] = wb * k1 - c[1] - abs(v1) * d[1] - par[dl + 1] * v1
    rf[2] = wb * k2 - c[2] - abs(v2) * d[2] - par[dl + 2] * v2
    rf[3] = -bb * (rb1 * k2 - rb2 * k1) - c[3] - abs(w0) * d[3] - par[dl + 3] * w0
    rf[4] = -bb * (rb2 * k0 - rb0 * k2) - c[4] - abs(w1) * d[4] - par[dl + 4] * w1
    rf[5] = -bb * (rb0 * k1 - rb1 * k0) - c[5] - abs(w2) * d[5] - par[dl + 5] * w2
    for i in range(6):
        s = 0.0
        for j in range(6):
            s += par[PAR_MASS_INV + 6 * i + j] * rf[j]
        t = 0.0
        for j in range(5):
            t += par[PAR_MASS_INV_THRUST + 5 * i + j] * force_n[j]
        out[i] = s + t


@jit
def nu_dot_jacobian(par, nu, q, j_nu, j_q):
    """j_nu = d nu_dot/d nu (6x6), j_q = d nu_dot/d q (6x4) (VehicleModel.nu_dot_jacobian):
    d(C nu)/d nu = [[S(w), 0], [S(v), S(w)]] M + [[0, -S(p1)], [-S(p1), -S(p2)]],
    d(Diag(|nu|) D nu)/d nu = Diag(sign(nu) D nu) + Diag(|nu|) D, plus D_lin;
    d nu_dot/dq = M^-1 G_k dk/dq, linear in q (the 24x4 map)."""
    v0, v1, v2, w0, w1, w2 = nu[0], nu[1], nu[2], nu[3], nu[4], nu[5]
    p = np.empty(6)
    g = np.empty(6)
    momentum_and_drag(par, nu, p, g)
    for i in range(6):
        g[i] = np.sign(nu[i]) * g[i] + par[PAR_DRAG_LINEAR + i]
    K = np.zeros((6, 6))
    K[0, 1], K[0, 2] = -w2, w1
    K[1, 0], K[1, 2] = w2, -w0
    K[2, 0], K[2, 1] = -w1, w0
    K[3, 1], K[3, 2], K[3, 4], K[3, 5] = -v2, v1, -w2, w1
    K[4, 0], K[4, 2], K[4, 3], K[4, 5] = v2, -v0, w2, -w0
    K[5, 0], K[5, 1], K[5, 3], K[5, 4] = -v1, v0, -w1, w0
    Pm = np.zeros((6, 6))
    for i in range(6):
        Pm[i, i] = g[i]
    Pm[0, 4], Pm[0, 5] = p[2], -p[1]
    Pm[1, 3], Pm[1, 5] = -p[2], p[0]
    Pm[2, 3], Pm[2, 4] = p[1], -p[0]
    Pm[3, 1], Pm[3, 2], Pm[3, 4], Pm[3, 5] = p[2], -p[1], p[5], -p[4]
    Pm[4, 0], Pm[4, 2], Pm[4, 3], Pm[4, 5] = -p[2], p[0], -p[5], p[3]
    Pm[5, 0], Pm[5, 1], Pm[5, 3], Pm[5, 4] = p[1], -p[0], p[4], -p[3]
    J = np.empty((6, 6))
    for i in range(6):
        an = abs(nu[i])
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += K[i, k] * par[PAR_MASS + 6 * k + j]
            J[i, j] = s + Pm[i, j] + an * par[PAR_DRAG_QUADRATIC + 6 * i + j]
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += par[PAR_MASS_INV + 6 * i + k] * J[k, j]
            j_nu[i, j] = -s
    for r in range(6):
        for c in range(4):
            row = PAR_NUDOT_Q_MAP + 4 * (4 * r + c)
            j_q[r, c] = par[row] * q[0] + par[row + 1] * q[1] + par[row + 2] * q[2] + par[row + 3] * q[3]


@jit
def centripetal(w0, w1, w2, r0, r1, r2):
    """w x (w x r) as 3 floats: the centripetal acceleration of the point r of a body turning
    at w [4.1]."""
    c0, c1, c2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0   # w x r
    return w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0


@inlined
def turn_rate_jacobian_into(M, row, col, v0, v1, v2, w0, w1, w2, r0, r1, r2):
    """M[row:row+3, col:col+3] = d(w x v + w x (w x r))/dw = -S(v) + (w.r) I + w r^T - 2 r w^T:
    how the specific force at r [4.1] moves with the rate w (v = 0: the centripetal term
    alone). Every entry is written."""
    wdr = w0 * r0 + w1 * r1 + w2 * r2
    M[row, col], M[row, col + 1], M[row, col + 2] = wdr - r0 * w0, v2 + w0 * r1 - 2 * r0 * w1, -v1 + w0 * r2 - 2 * r0 * w2
    M[row + 1, col], M[row + 1, col + 1], M[row + 1, col + 2] = -v2 + w1 * r0 - 2 * r1 * w0, wdr - r1 * w1, v0 + w1 * r2 - 2 * r1 * w2
    M[row + 2, col], M[row + 2, col + 1], M[row + 2, col + 2] = v1 + w2 * r0 - 2 * r2 * w0, -v0 + w2 * r1 - 2 * r2 * w1, wdr - r2 * w2


@jit
def surge_inertia_column(par, nu, surge_accel, c):
    """c = d nu_dot / d k_u, the surge inertia M_11 = m + X_udot at (1 + k_u) times the
    model's: M gains k_u M_11 e_1 e_1^T and the momentum p = M nu gains k_u M_11 u e_1, so
    C(nu) nu gains k_u M_11 u s, s = (0, r, -q, 0, w, -v) [3.3]. To first order in k_u

        nu_dot + k_u c,   c = -M_11 M^-1 (u_dot e_1 + u s),

    with u_dot (``surge_accel``) the model's at the nominal inertia."""
    u = nu[0]
    e = (surge_accel, u * nu[5], -u * nu[4], 0.0, u * nu[2], -u * nu[1])
    for r in range(6):
        s = 0.0
        for k in range(6):
            s += par[PAR_MASS_INV + 6 * r + k] * e[k]
        c[r] = -par[PAR_MASS] * s


@jit
def add_surge_inertia_jacobian(par, ku, rows):
    """``rows`` (6 x n: d nu_dot / d y at the nominal inertia, for n quantities y) <- those of
    nu_dot + k_u c: k_u dc/dy = -k_u M_11 M^-1 e_1 d u_dot/dy, d u_dot/dy being row 0 (updated
    last, so the others read it unchanged). The u s part of c depends on nu alone:
    surge_inertia_nu_jacobian adds it."""
    for r in range(5, -1, -1):
        f = ku * par[PAR_MASS] * par[PAR_MASS_INV + 6 * r]
        for j in range(rows.shape[1]):
            rows[r, j] -= f * rows[0, j]


@jit
def surge_inertia_nu_jacobian(par, nu, ku, j_nu):
    """j_nu += k_u d(-M_11 M^-1 u s)/d nu, s = (0, r, -q, 0, w, -v) (surge_inertia_column)."""
    u, v, w, q, r = nu[0], nu[1], nu[2], nu[4], nu[5]
    for i in range(6):
        f = ku * par[PAR_MASS]
        m1, m2 = f * par[PAR_MASS_INV + 6 * i + 1], f * par[PAR_MASS_INV + 6 * i + 2]
        m4, m5 = f * par[PAR_MASS_INV + 6 * i + 4], f * par[PAR_MASS_INV + 6 * i + 5]
        j_nu[i, 0] -= m1 * r - m2 * q + m4 * w - m5 * v
        j_nu[i, 1] += m5 * u
        j_nu[i, 2] -= m4 * u
        j_nu[i, 4] += m2 * u
        j_nu[i, 5] -= m1 * u


@jit
def specific_force(g, x, nu_dot_, r0, r1, r2, f, dfx):
    """Specific force at r of the body, in {B} [4.1] (SensorModels.specific_force):
    f = (dv/dt + w x v) + dw/dt x r + w x (w x r) - g R(q)^T e_z; dfx = df/dx (3x14)."""
    v0, v1, v2, w0, w1, w2 = x[0], x[1], x[2], x[3], x[4], x[5]
    iq = NOM_QUATERNION
    qw, qx, qy, qz = x[iq], x[iq + 1], x[iq + 2], x[iq + 3]
    a0, a1, a2, b0, b1, b2 = nu_dot_[0], nu_dot_[1], nu_dot_[2], nu_dot_[3], nu_dot_[4], nu_dot_[5]
    cp0, cp1, cp2 = centripetal(w0, w1, w2, r0, r1, r2)
    f[0] = a0 + (w1 * v2 - w2 * v1) + (b1 * r2 - b2 * r1) + cp0 - g * 2.0 * (qx * qz - qw * qy)
    f[1] = a1 + (w2 * v0 - w0 * v2) + (b2 * r0 - b0 * r2) + cp1 - g * 2.0 * (qy * qz + qw * qx)
    f[2] = a2 + (w0 * v1 - w1 * v0) + (b0 * r1 - b1 * r0) + cp2 - g * (1.0 - 2.0 * (qx * qx + qy * qy))
    # d(w x v)/dv = S(w); the rate columns turn_rate_jacobian_into's; d(-g R^T e_z)/dq = -g dk/dq.
    g2, g4 = 2.0 * g, 4.0 * g
    for i in range(3):
        for j in range(VEHICLE_STATE_SIZE):
            dfx[i, j] = 0.0
    # columns: v 0-2, w 3-5, q 9-12 (NOMINAL)
    dfx[0, 1], dfx[0, 2] = -w2, w1
    dfx[1, 0], dfx[1, 2] = w2, -w0
    dfx[2, 0], dfx[2, 1] = -w1, w0
    turn_rate_jacobian_into(dfx, 0, NOM_RATE, v0, v1, v2, w0, w1, w2, r0, r1, r2)
    dfx[0, 9], dfx[0, 10], dfx[0, 11], dfx[0, 12] = g2 * qy, -g2 * qz, g2 * qw, -g2 * qx
    dfx[1, 9], dfx[1, 10], dfx[1, 11], dfx[1, 12] = -g2 * qx, -g2 * qw, -g2 * qz, -g2 * qy
    dfx[2, 10], dfx[2, 11] = g4 * qx, g4 * qy


@jit
def nu_dot_row(d0, d1, d2, r0, r1, r2, Hn, i):
    """Row i of Hn = d [I, -S(r)]: a row d of d h / d f times d f(r) / d nu_dot, the specific
    force at r's dependence on [dv/dt, dw/dt] (dw/dt x r = -S(r) dw/dt)."""
    Hn[i, 0], Hn[i, 1], Hn[i, 2] = d0, d1, d2
    Hn[i, 3] = d2 * r1 - d1 * r2
    Hn[i, 4] = d0 * r2 - d2 * r0
    Hn[i, 5] = d1 * r0 - d0 * r1


@jit
def specific_force_nu_dot_jacobian(r0, r1, r2, dfn):
    """dfn = d f(r) / d nu_dot = [I, -S(r)] (3x6)."""
    nu_dot_row(1.0, 0.0, 0.0, r0, r1, r2, dfn, 0)
    nu_dot_row(0.0, 1.0, 0.0, r0, r1, r2, dfn, 1)
    nu_dot_row(0.0, 0.0, 1.0, r0, r1, r2, dfn, 2)


@jit
def accelerometer_reading(par, x, nu_dot_, h, Hx, Hn):
    """a_m = S_a f(r_a) + k_a T + b_a [4.1] (SensorModels.accelerometer): h (3), H_x (3x14),
    H_nudot (3x6) = S_a [I, -S(r_a)]."""
    f = np.empty(3)
    dfx = np.empty((3, VEHICLE_STATE_SIZE))
    ra = PAR_ACCEL_LEVER_ARM
    r0, r1, r2 = par[ra], par[ra + 1], par[ra + 2]
    specific_force(par[PAR_GRAVITY], x, nu_dot_, r0, r1, r2, f, dfx)
    T = x[NOM_TEMPERATURE]
    for i in range(3):
        sa = PAR_ACCEL_SENSITIVITY + 3 * i
        s0, s1, s2 = par[sa], par[sa + 1], par[sa + 2]
        h[i] = s0 * f[0] + s1 * f[1] + s2 * f[2] + par[PAR_ACCEL_TEMP_COEFF + i] * T + par[PAR_ACCEL_BIAS + i]
        for j in range(VEHICLE_STATE_SIZE):
            Hx[i, j] = s0 * dfx[0, j] + s1 * dfx[1, j] + s2 * dfx[2, j]
        Hx[i, NOM_TEMPERATURE] = par[PAR_ACCEL_TEMP_COEFF + i]
        nu_dot_row(s0, s1, s2, r0, r1, r2, Hn, i)


@jit
def depth_reading(par, x, H):
    """depth_m = r_z + [R(q) r_d]_z + b_d (SensorModels.depth); H (1x14). Returns h."""
    iq = NOM_QUATERNION
    w, qx, qy, qz = x[iq], x[iq + 1], x[iq + 2], x[iq + 3]
    d0, d1, d2 = par[PAR_DEPTH_POSITION], par[PAR_DEPTH_POSITION + 1], par[PAR_DEPTH_POSITION + 2]
    # [R r_d]_z = k . r_d, k = R^T e_z
    k0, k1, k2 = down_axis(x[iq:iq + 4])
    kd = k0 * d0 + k1 * d1 + k2 * d2
    for j in range(VEHICLE_STATE_SIZE):
        H[0, j] = 0.0
    H[0, _DEPTH] = 1.0
    H[0, iq] = 2 * (qx * d1 - qy * d0)
    H[0, iq + 1] = 2 * (qz * d0 + w * d1 - 2 * qx * d2)
    H[0, iq + 2] = 2 * (qz * d1 - w * d0 - 2 * qy * d2)
    H[0, iq + 3] = 2 * (qx * d0 + qy * d1)
    return x[_DEPTH] + kd + par[PAR_DEPTH_BIAS]


@jit
def magnetometer_reading(par, x, h, H):
    """B_m = soft (R(q)^T B_I) + hard, uT, {B} (SensorModels.magnetometer); H (3x14)."""
    a, b, c = par[PAR_SITE_FIELD], par[PAR_SITE_FIELD + 1], par[PAR_SITE_FIELD + 2]
    J = np.empty((3, 4))
    bb = rotate_inverse_jacobian_into(x[NOM_QUATERNION:NOM_QUATERNION + 4], a, b, c, J)
    for i in range(3):
        for j in range(VEHICLE_STATE_SIZE):
            H[i, j] = 0.0
    for i in range(3):
        s0, s1, s2 = par[PAR_SOFT_IRON + 3 * i], par[PAR_SOFT_IRON + 3 * i + 1], par[PAR_SOFT_IRON + 3 * i + 2]
        h[i] = s0 * bb[0] + s1 * bb[1] + s2 * bb[2] + par[PAR_HARD_IRON + i]
        for j in range(4):
            H[i, NOM_QUATERNION + j] = s0 * J[0, j] + s1 * J[1, j] + s2 * J[2, j]


@jit
def inclinometer_reading(par, x, nu_dot_, h, Hx, Hn):
    """Acceleration-compensated inclinometer (SensorModels.tcm2_inclinometer): h = [pitch,
    roll] of the specific force at r_c in the module's axes f_C = R_BC^T f_B,
    pitch = atan2(fx, hypot(fy, fz)), roll = atan2(-fy, -fz); H_x (2x14), H_nudot (2x6)."""
    fb = np.empty(3)
    dfx = np.empty((3, VEHICLE_STATE_SIZE))
    rc = PAR_TCM2_POSITION
    r0, r1, r2 = par[rc], par[rc + 1], par[rc + 2]
    specific_force(par[PAR_GRAVITY], x, nu_dot_, r0, r1, r2, fb, dfx)
    rbc = PAR_TCM2_ROTATION   # f_C[i] = sum_j R_BC[j, i] f_B[j]
    fx = par[rbc] * fb[0] + par[rbc + 3] * fb[1] + par[rbc + 6] * fb[2]
    fy = par[rbc + 1] * fb[0] + par[rbc + 4] * fb[1] + par[rbc + 7] * fb[2]
    fz = par[rbc + 2] * fb[0] + par[rbc + 5] * fb[1] + par[rbc + 8] * fb[2]
    rho2 = fy * fy + fz * fz
    rho = math.sqrt(rho2)
    n2 = rho2 + fx * fx
    # d atan2(fx, rho) = (rho, -fx fy / rho, -fx fz / rho) / |f|^2;
    # d atan2(-fy, -fz) = (0, fz, -fy) / rho^2; then d f_C / d f_B = R_BC^T
    dc = ((rho / n2, -fx * fy / (rho * n2), -fx * fz / (rho * n2)), (0.0, fz / rho2, -fy / rho2))
    dh = np.empty((2, 3))
    for i in range(2):
        for j in range(3):
            dh[i, j] = dc[i][0] * par[rbc + 3 * j] + dc[i][1] * par[rbc + 3 * j + 1] + dc[i][2] * par[rbc + 3 * j + 2]
    h[0] = math.atan2(fx, rho)
    h[1] = math.atan2(-fy, -fz)
    for i in range(2):
        d0, d1, d2 = dh[i, 0], dh[i, 1], dh[i, 2]
        for j in range(VEHICLE_STATE_SIZE):
            Hx[i, j] = d0 * dfx[0, j] + d1 * dfx[1, j] + d2 * dfx[2, j]
        nu_dot_row(d0, d1, d2, r0, r1, r2, Hn, i)


@jit
def chain_through_model(Hx, Hn, j_nu, j_q, out):
    """Total dh/dx when nu_dot comes from the process model (SensorModels.chain):
    out = H_x + H_nudot [d nu_dot/d nu, 0, d nu_dot/d q, 0] (rows x 14)."""
    for i in range(Hx.shape[0]):
        for j in range(VEHICLE_STATE_SIZE):
            out[i, j] = Hx[i, j]
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += Hn[i, k] * j_nu[k, j]
            out[i, j] += s
        for j in range(4):
            s = 0.0
            for k in range(6):
                s += Hn[i, k] * j_q[k, j]
            out[i, NOM_QUATERNION + j] += s
