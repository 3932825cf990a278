"""The two predicts of ekf/filter.py, compiled: the model-mode step on the vehicle dynamics and the
IMU-driven kinematic step, each with its covariance propagation P <- F P F^T + Q dt.
"""
from __future__ import annotations

import math

import numpy as np

from ekf.kernels.layout import (
    CARRY_ACCEL_ERROR_VAR,
    CARRY_ANGULAR_ERROR_VAR,
    CARRY_CLIP_RUN,
    CARRY_FORCE,
    CARRY_JAC_AGE,
    CARRY_JAC_NU,
    CARRY_JAC_Q,
    CARRY_NUDOT,
    CARRY_SURGE_INERTIA_COLUMN,
    CARRY_THRUST_GAIN_ROWS,
    ERR_ACCEL_BIAS,
    ERR_ACCEL_ERROR,
    ERR_ANGULAR_ERROR,
    ERR_ATTITUDE,
    ERR_DYNAMIC,
    ERR_GYRO_BIAS,
    ERR_RATE,
    ERR_SIZE,
    ERR_SURGE_INERTIA,
    ERR_THRUST_GAIN,
    ERR_VELOCITY,
    NOM_ACCEL_BIAS,
    NOM_ACCEL_ERROR,
    NOM_ANGULAR_ERROR,
    NOM_GYRO_BIAS,
    NOM_QUATERNION,
    NOM_SURGE_INERTIA,
    NOM_THRUST_GAIN,
    PAR_ACCEL_ERROR_FLOOR_VAR,
    PAR_ACCEL_ERROR_TAU,
    PAR_ACCEL_LEVER_ARM,
    PAR_ACCEL_NOISE,
    PAR_ACCEL_TURN_VAR,
    PAR_ANGULAR_ERROR_FLOOR_VAR,
    PAR_ANGULAR_ERROR_TAU,
    PAR_CLIPPED_RATE_VAR,
    PAR_DRAG_LINEAR,
    PAR_GRAVITY,
    PAR_GYRO_NOISE,
    PAR_GYRO_SAMPLE_VAR,
    PAR_GYRO_SCALE_VAR,
    PAR_JACOBIAN_EVERY,
    PAR_MASS,
    PAR_MASS_INV_THRUST,
    PAR_MODEL_RELATIVE_ERROR,
    PAR_NOISE_KINEMATIC_MODE,
    PAR_NOISE_MODEL_MODE,
    PAR_RESTORING_MAP,
    PAR_THRUST_MAP,
    PAR_THRUSTER_TAU,
    WORK_FP,
    jit,
    unpack,
)
from ekf.kernels.models import (
    add_surge_inertia_jacobian,
    centripetal,
    coriolis_terms,
    momentum_and_drag,
    nu_dot,
    nu_dot_jacobian,
    surge_inertia_column,
    surge_inertia_nu_jacobian,
    turn_rate_jacobian_into,
)
from ekf.kernels.quaternion import rotation_matrix, skew_into, tangent_row, times_exp_normalised
from ekf.kernels.sparse import sparse_times


@jit
def thrust_lag(par, carry, f0, f1, f2, f3, f4, dt):
    """First-order thruster lag (ICD 1): F <- F + (1 - exp(-dt/tau)) (F_cmd - F)."""
    tau = par[PAR_THRUSTER_TAU]
    a = 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)
    cmd = (f0, f1, f2, f3, f4)
    for i in range(5):
        carry[CARRY_FORCE + i] += a * (cmd[i] - carry[CARRY_FORCE + i])


@jit
def relinearise(par, xn, A, carry):
    """The model Jacobian blocks of A (d(dnu)/dt = J_nu dnu + J_q Xi(q) dth + ...) and the
    model-error spreads at the current state; the Jacobian cached in carry for the updates."""
    j_nu = carry[CARRY_JAC_NU:CARRY_JAC_NU + 36].reshape((6, 6))
    j_q = carry[CARRY_JAC_Q:CARRY_JAC_Q + 24].reshape((6, 4))
    q = xn[NOM_QUATERNION:NOM_QUATERNION + 4]
    nu_dot_jacobian(par, xn[0:6], q, j_nu, j_q)
    ku = xn[NOM_SURGE_INERTIA]          # at the estimated surge inertia (predict_model)
    add_surge_inertia_jacobian(par, ku, j_nu)
    add_surge_inertia_jacobian(par, ku, j_q)
    surge_inertia_nu_jacobian(par, xn[0:6], ku, j_nu)
    for i in range(6):
        for j in range(6):
            A[i, j] = j_nu[i, j]
        A[i, ERR_ATTITUDE], A[i, ERR_ATTITUDE + 1], A[i, ERR_ATTITUDE + 2] = tangent_row(j_q[i, 0], j_q[i, 1], j_q[i, 2], j_q[i, 3], q)
    carry[CARRY_JAC_AGE] = 0.0
    # The model-error state's spread follows the forces the uncertain parameters scale
    # (thrust, drag, and the masses and added masses in the Coriolis and centripetal terms
    # C(nu) nu, which hold a turn's sway and Munk moment): sd^2 = floor^2 + (rel |F| / m)^2
    # per linear axis; d_w likewise from the moments, with the buoyancy righting moment G_k k.
    R = rotation_matrix(q)
    rel = par[PAR_MODEL_RELATIVE_ERROR]
    nu = xn[0:6]
    mom = np.empty(6)
    drag = np.empty(6)
    momentum_and_drag(par, nu, mom, drag)
    coriolis = coriolis_terms(nu, mom)
    for i in range(6):
        tau = 0.0
        for j in range(5):
            tau += par[PAR_THRUST_MAP + 5 * i + j] * carry[CARRY_FORCE + j]
        u = xn[i]
        a = abs(tau) + abs(abs(u) * drag[i]) + abs(par[PAR_DRAG_LINEAR + i] * u) + abs(coriolis[i])
        if i < 3:
            e = rel * a / par[PAR_MASS + 7 * i]
            carry[CARRY_ACCEL_ERROR_VAR + i] = par[PAR_ACCEL_ERROR_FLOOR_VAR] + e * e
        else:
            gk = PAR_RESTORING_MAP + 3 * i
            a += abs(par[gk] * R[6] + par[gk + 1] * R[7] + par[gk + 2] * R[8])
            e = rel * a / par[PAR_MASS + 7 * i]
            carry[CARRY_ANGULAR_ERROR_VAR + i - 3] = par[PAR_ANGULAR_ERROR_FLOOR_VAR] + e * e


@jit
def position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2):
    """The error rows both modes share: d(dr)/dt = R dv - R S(v) dth and d(dth)/dt = -S(w) dth
    (their bias and model-error columns are constant and set once)."""
    for i in range(3):
        a, b, c = R[3 * i], R[3 * i + 1], R[3 * i + 2]
        A[6 + i, 0], A[6 + i, 1], A[6 + i, 2] = a, b, c
        # -(R S(v))_i = -[b v2 - c v1, c v0 - a v2, a v1 - b v0]
        A[6 + i, 9], A[6 + i, 10], A[6 + i, 11] = c * v1 - b * v2, a * v2 - c * v0, b * v0 - a * v1
    skew_into(A, 9, 9, w0, w1, w2, -1.0)


@jit
def propagate_covariance(P, F, A, dt, B):
    """F's non-diagonal rows F_a = I + A_a dt [3.1 step (4)] (a = the first ERR_DYNAMIC states; the
    rest of F is diagonal, set by the caller), then P <- F P F^T:

        F P F^T = [[F_a P F_a^T, (F_a P)_b diag(f_b)], [sym, diag(f_b) P_bb diag(f_b)]]

    with B = F_a P (ERR_DYNAMIC x ERR_SIZE, F's sparse rows times P's rows), and P_bb scaled only in the rows
    and columns whose f_b is not 1 (d and d_w in model mode): ~6k multiply-adds where the two
    dense products cost 128k. P (symmetric) stays exactly symmetric."""
    n = P.shape[0]
    nz = np.empty((ERR_DYNAMIC, n), np.int64)
    nnz = np.zeros(ERR_DYNAMIC, np.int64)
    for a in range(ERR_DYNAMIC):
        Fa = F[a]
        for k in range(n):
            fak = A[a, k] * dt
            if k == a:
                fak += 1.0
            Fa[k] = fak
            if fak != 0.0:
                nz[a, nnz[a]] = k
                nnz[a] += 1
    sparse_times(F, nz, nnz, P, B)
    # diag(f_b) P_bb diag(f_b): row then column b scaled by f_b, so that (b, c) and (c, b)
    # both become (P f_b) f_c in the same order (exactly symmetric)
    for b in range(ERR_DYNAMIC, n):
        fb = F[b, b]
        if fb != 1.0:
            for t in range(n - ERR_DYNAMIC):
                P[b, ERR_DYNAMIC + t] *= fb
            for t in range(n - ERR_DYNAMIC):
                P[ERR_DYNAMIC + t, b] *= fb
    for a in range(ERR_DYNAMIC):
        Pa = P[a]
        Ba = B[a]
        for t in range(n - ERR_DYNAMIC):
            b = ERR_DYNAMIC + t
            Pa[b] = Ba[b] * F[b, b]
        for a2 in range(a, ERR_DYNAMIC):
            s = 0.0
            for t in range(nnz[a2]):
                k = nz[a2, t]
                s += Ba[k] * F[a2, k]
            Pa[a2] = s
    for a in range(ERR_DYNAMIC):
        for b in range(a + 1, n):
            P[b, a] = P[a, b]


@jit
def predict_model(par, xn, P, F, A, carry, work, dt, f0, f1, f2, f3, f4):
    """Vehicle-dynamics step over dt (docs/models.md 2, the paper's first-order Euler step) with
    the thrust command f0..f4 (N) through the thruster lag:

        nu += dt (nu_dot(nu, q, F (1 + g)) + k_u c + [d; d_w]),  r += dt R v,  q <- q (x) exp(w dt),
        d <- exp(-dt/tau_d) d,  d_w <- exp(-dt/tau_dw) d_w

    and P <- F P F^T + Q dt, F = I + A dt with the error dynamics

        d(dnu)/dt = J_nu dnu + J_q Xi(q) dth + [dd; dd_w] + M^-1 B_thr diag(F) dg + c dk_u
        d(dr)/dt  = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth + dw,   dd: Gauss-Markov.

    The model Jacobian (and the model errors' force-scaled spread) is re-linearised every
    PAR_JACOBIAN_EVERY steps: it changes on the vehicle's time scales, not 10 ms. k_u is the
    surge inertia's relative error (c: ekf/kernels/models.py surge_inertia_column); J_nu, J_q
    and the thrust-gain columns are those of the sum, k_u's first-order terms included."""
    thrust_lag(par, carry, f0, f1, f2, f3, f4, dt)
    force = carry[CARRY_FORCE:CARRY_FORCE + 5]
    nd = carry[CARRY_NUDOT:CARRY_NUDOT + 6]
    nu_dot(par, xn[0:6], xn[NOM_QUATERNION:NOM_QUATERNION + 4], force, nd)
    # thrust gains: the force F_i (1 + g_i) adds M^-1 B_thr diag(F) g (columns of A and of the
    # chained H)
    tg = carry[CARRY_THRUST_GAIN_ROWS:CARRY_THRUST_GAIN_ROWS + 30].reshape((5, 6))
    for i in range(5):
        for r in range(6):
            tg[i, r] = par[PAR_MASS_INV_THRUST + 5 * r + i] * force[i]
    for r in range(6):
        s = 0.0
        for i in range(5):
            s += xn[NOM_THRUST_GAIN + i] * tg[i, r]
        nd[r] += s
    # the surge inertia m + X_udot, known to +/-20 % only: without it a thrust step's
    # acceleration pins g_1, and a turn's sway force the surge speed, as if it were exact
    ku = xn[NOM_SURGE_INERTIA]
    c_ku = carry[CARRY_SURGE_INERTIA_COLUMN:CARRY_SURGE_INERTIA_COLUMN + 6]
    surge_inertia_column(par, xn[0:6], nd[0], c_ku)
    for r in range(6):
        nd[r] += ku * c_ku[r]
    add_surge_inertia_jacobian(par, ku, tg.T)
    if carry[CARRY_JAC_AGE] >= par[PAR_JACOBIAN_EVERY]:
        relinearise(par, xn, A, carry)
    carry[CARRY_JAC_AGE] += 1.0
    for i in range(3):
        nd[i] += xn[NOM_ACCEL_ERROR + i]
        nd[3 + i] += xn[NOM_ANGULAR_ERROR + i]
        for g in range(5):
            A[i, ERR_THRUST_GAIN + g] = tg[g, i]
            A[3 + i, ERR_THRUST_GAIN + g] = tg[g, 3 + i]
    for i in range(6):
        A[i, ERR_SURGE_INERTIA] = c_ku[i]
    R = rotation_matrix(xn[NOM_QUATERNION:NOM_QUATERNION + 4])
    v0, v1, v2 = xn[0], xn[1], xn[2]
    w0, w1, w2 = xn[3], xn[4], xn[5]
    xn[6] += (R[0] * v0 + R[1] * v1 + R[2] * v2) * dt
    xn[7] += (R[3] * v0 + R[4] * v1 + R[5] * v2) * dt
    xn[8] += (R[6] * v0 + R[7] * v1 + R[8] * v2) * dt
    for i in range(6):
        xn[i] += nd[i] * dt
    times_exp_normalised(xn[NOM_QUATERNION:NOM_QUATERNION + 4], w0 * dt, w1 * dt, w2 * dt)
    phi = math.exp(-dt / par[PAR_ACCEL_ERROR_TAU])
    phw = math.exp(-dt / par[PAR_ANGULAR_ERROR_TAU])
    for i in range(3):
        xn[NOM_ACCEL_ERROR + i] *= phi
        xn[NOM_ANGULAR_ERROR + i] *= phw
    position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2)
    for i in range(3):
        F[ERR_ACCEL_ERROR + i, ERR_ACCEL_ERROR + i] = phi
        F[ERR_ANGULAR_ERROR + i, ERR_ANGULAR_ERROR + i] = phw
    propagate_covariance(P, F, A, dt, work[WORK_FP:WORK_FP + ERR_DYNAMIC * ERR_SIZE].reshape((ERR_DYNAMIC, ERR_SIZE)))
    # Q dt: the constant densities; d and d_w's Gauss-Markov increments sd^2 (1 - phi^2) in
    # place of theirs; the gyro scale error's rate-proportional attitude noise; and b_a's: the
    # accelerometer's scale and misalignment put delta_S g k on its reading, which b_a holds
    # only while k = R^T e_z stays put in {B} (|dk/dt| <= |w|).
    wsq = w0 * w0 + w1 * w1 + w2 * w2
    for i in range(ERR_SIZE):
        qd = par[PAR_NOISE_MODEL_MODE + i] * dt
        if ERR_ACCEL_ERROR <= i < ERR_ACCEL_ERROR + 3:
            qd = carry[CARRY_ACCEL_ERROR_VAR + i - ERR_ACCEL_ERROR] * (1.0 - phi * phi)
        elif ERR_ANGULAR_ERROR <= i < ERR_ANGULAR_ERROR + 3:
            qd = carry[CARRY_ANGULAR_ERROR_VAR + i - ERR_ANGULAR_ERROR] * (1.0 - phw * phw)
        elif ERR_ATTITUDE <= i < ERR_ATTITUDE + 3 and par[PAR_GYRO_SCALE_VAR] > 0.0:
            qd += par[PAR_GYRO_SCALE_VAR] * wsq * dt
        elif ERR_ACCEL_BIAS <= i < ERR_ACCEL_BIAS + 3:
            qd += par[PAR_ACCEL_TURN_VAR] * wsq * dt
        P[i, i] += qd


@jit
def predict_kinematic(par, xn, P, F, A, carry, work, dt, m0, m1, m2, s0, s1, s2, clipped, accel_clipped):
    """IMU-driven step over dt: attitude from the gyro m0..m2 less b_g (exact exponential),
    body velocity from the specific force s0..s2 less b_a plus gravity, position from R v:

        dv/dt = f(r_a) - w x (w x r_a) + g R^T e_z - w x v,   dr/dt = R v,
        q <- q (x) exp(w dt)

    and the error dynamics of the same equations, F = I + A dt (dw = -db_g in this mode):

        d(dv)/dt = -S(w) dv + g S(k) dth + (C(w, r_a) - S(v)) db_g - db_a,
                   C(w, r) = d(w x (w x r))/dw = (w.r) I + w r^T - 2 r w^T
        d(dr)/dt = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth - db_g

    ``clipped``: bit i set when gyro axis i clipped; ``accel_clipped``: an accelerometer axis did."""
    g = par[PAR_GRAVITY]
    w0 = m0 - xn[NOM_GYRO_BIAS]
    w1 = m1 - xn[NOM_GYRO_BIAS + 1]
    w2 = m2 - xn[NOM_GYRO_BIAS + 2]
    ra0, ra1, ra2 = par[PAR_ACCEL_LEVER_ARM], par[PAR_ACCEL_LEVER_ARM + 1], par[PAR_ACCEL_LEVER_ARM + 2]
    # w x (w x r_a): the centripetal part of the lever-arm acceleration (dw/dt x r_a is not
    # known in this mode; its spread is in the velocity noise).
    c0, c1, c2 = centripetal(w0, w1, w2, ra0, ra1, ra2)
    f0 = s0 - xn[NOM_ACCEL_BIAS] - c0
    f1 = s1 - xn[NOM_ACCEL_BIAS + 1] - c1
    f2 = s2 - xn[NOM_ACCEL_BIAS + 2] - c2
    R = rotation_matrix(xn[NOM_QUATERNION:NOM_QUATERNION + 4])
    k0, k1, k2 = R[6], R[7], R[8]          # R^T e_z: down in {B}
    v0, v1, v2 = xn[0], xn[1], xn[2]
    a0 = f0 + g * k0 - (w1 * v2 - w2 * v1)
    a1 = f1 + g * k1 - (w2 * v0 - w0 * v2)
    a2 = f2 + g * k2 - (w0 * v1 - w1 * v0)
    n0, n1, n2 = v0 + a0 * dt, v1 + a1 * dt, v2 + a2 * dt
    h0, h1, h2 = 0.5 * (v0 + n0), 0.5 * (v1 + n1), 0.5 * (v2 + n2)
    xn[6] += (R[0] * h0 + R[1] * h1 + R[2] * h2) * dt
    xn[7] += (R[3] * h0 + R[4] * h1 + R[5] * h2) * dt
    xn[8] += (R[6] * h0 + R[7] * h1 + R[8] * h2) * dt
    xn[0], xn[1], xn[2] = n0, n1, n2
    xn[3], xn[4], xn[5] = w0, w1, w2
    times_exp_normalised(xn[NOM_QUATERNION:NOM_QUATERNION + 4], w0 * dt, w1 * dt, w2 * dt)
    carry[CARRY_NUDOT], carry[CARRY_NUDOT + 1], carry[CARRY_NUDOT + 2] = a0, a1, a2
    skew_into(A, 0, 0, w0, w1, w2, -1.0)
    skew_into(A, 0, 9, k0, k1, k2, g)
    # w = w_m - b_g: d(dv/dt)/db_g = d(w x v + w x (w x r_a))/dw
    turn_rate_jacobian_into(A, ERR_VELOCITY, ERR_GYRO_BIAS, v0, v1, v2, w0, w1, w2, ra0, ra1, ra2)
    position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2)
    for i in range(3):
        F[ERR_ACCEL_ERROR + i, ERR_ACCEL_ERROR + i] = 1.0    # d, d_w held
        F[ERR_ANGULAR_ERROR + i, ERR_ANGULAR_ERROR + i] = 1.0
    propagate_covariance(P, F, A, dt, work[WORK_FP:WORK_FP + ERR_DYNAMIC * ERR_SIZE].reshape((ERR_DYNAMIC, ERR_SIZE)))
    # Q dt: the constant densities; the gyro's noise rotating v (w x v) and a clipped
    # accelerometer axis on v; the gyro scale error and clipped gyro axes on theta.
    vsq = v0 * v0 + v1 * v1 + v2 * v2
    wsq = w0 * w0 + w1 * w1 + w2 * w2
    for i in range(ERR_SIZE):
        qd = par[PAR_NOISE_KINEMATIC_MODE + i] * dt
        if i < 3:
            qd += par[PAR_GYRO_NOISE] * vsq * dt
            if accel_clipped:
                qd += 3.0 * par[PAR_ACCEL_NOISE] * dt
        elif ERR_ACCEL_BIAS <= i < ERR_ACCEL_BIAS + 3:
            qd += par[PAR_ACCEL_TURN_VAR] * wsq * dt
        elif ERR_ATTITUDE <= i < ERR_ATTITUDE + 3:
            if par[PAR_GYRO_SCALE_VAR] > 0.0:
                qd += par[PAR_GYRO_SCALE_VAR] * wsq * dt
            # The rate beyond the bound stays much the same through a clipped run, so its
            # angle error grows as the run's length n, not sqrt(n): (2n - 1) (sd dt)^2 on the
            # n-th step makes the variance n^2 (sd dt)^2 after n steps.
            a = i - ERR_ATTITUDE
            if clipped & (1 << a):
                carry[CARRY_CLIP_RUN + a] += 1.0
                qd += par[PAR_CLIPPED_RATE_VAR] * dt * dt * (2.0 * carry[CARRY_CLIP_RUN + a] - 1.0)
            else:
                carry[CARRY_CLIP_RUN + a] = 0.0
        P[i, i] += qd
    # The rate error in this mode is -db_g plus the gyro's white noise over one sample. A
    # non-finite entry in the rows replaced must not vanish with them (the dense product
    # spread it over all of P): it is kept on their diagonal for the estimator's guard.
    n = P.shape[0]
    lost = False
    for i in range(3):
        for j in range(n):
            if not math.isfinite(P[ERR_RATE + i, j]):
                lost = True
            P[ERR_RATE + i, j] = -P[ERR_GYRO_BIAS + i, j]
    for j in range(n):
        for i in range(3):
            P[j, ERR_RATE + i] = -P[j, ERR_GYRO_BIAS + i]
    for i in range(3):
        for j in range(3):
            P[ERR_RATE + i, ERR_RATE + j] = P[ERR_GYRO_BIAS + i, ERR_GYRO_BIAS + j]
        P[ERR_RATE + i, ERR_RATE + i] += par[PAR_GYRO_SAMPLE_VAR]
    if lost:
        P[ERR_RATE, ERR_RATE] = math.nan


@jit
def predict_model_mem(par, mem, dt, f0, f1, f2, f3, f4):
    """predict_model on the buffer's arrays (A: the model mode's)."""
    xn, P, F, A, _, carry, work = unpack(mem)
    predict_model(par, xn, P, F, A, carry, work, dt, f0, f1, f2, f3, f4)


@jit
def predict_kinematic_mem(par, mem, dt, m0, m1, m2, s0, s1, s2, clipped, accel_clipped):
    """predict_kinematic on the buffer's arrays (A: the kinematic mode's)."""
    xn, P, F, _, A, carry, work = unpack(mem)
    predict_kinematic(par, xn, P, F, A, carry, work, dt, m0, m1, m2, s0, s1, s2, clipped, accel_clipped)


@jit
def relinearise_mem(par, mem):
    xn, _, _, A, _, carry, _ = unpack(mem)
    relinearise(par, xn, A, carry)
