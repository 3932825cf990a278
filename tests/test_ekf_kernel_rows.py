"""The compiled measurement rows and the kinematic predict against their definitions, at a
random moving state of a vehicle with every lever arm and mounting at random: each row's
H against finite differences of its h on the error state (q (x) exp(dtheta), the rest
additive), y = z - h(x), its R; the Euler outputs and their sds; the kinematic step's mean
equations and covariance bookkeeping."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ekf.filter import KambaraEKF
from ekf.kernels import censored_depth as depth_gauge
from ekf.kernels import layout as lay
from ekf.kernels import outputs
from ekf.kernels import updates as upd
from ekf.kernels.models import surge_inertia_column
from ekf.quat import euler_from_quat, quat_exp, quat_mult, quat_to_rot, skew
from gateway.contract.config import load_config
from gateway.contract.icd import G
from geometry import random_geometry

H_FD = 1e-6


@pytest.fixture(scope="module")
def ekf():
    rng = np.random.default_rng(31)
    f = KambaraEKF(random_geometry(load_config(), seed=33))
    q = rng.normal(size=4)
    f.initialise(0.0, q / np.linalg.norm(q))
    f.xn[0:6] = rng.normal(0, 0.4, 6)
    f.xn[lay.NOM_GYRO_BIAS:] = rng.normal(0, 0.02, lay.NOM_SIZE - lay.NOM_GYRO_BIAS)
    a = rng.normal(size=(lay.ERR_SIZE, lay.ERR_SIZE))
    f.P = 0.5 * (a @ a.T + (a @ a.T).T) * 1e-3 + np.eye(lay.ERR_SIZE) * 1e-4
    return f


def error_step(xn, k, h):
    """xn (+) h e_k: the nominal state moved by h along error state k."""
    x = xn.copy()
    dx = np.zeros(lay.ERR_SIZE)
    dx[k] = h
    upd.inject(x, dx)
    return x


def _fd_rows(hfun, xn, cols):
    """d h / d(error state) by central differences, the columns ``cols``."""
    out = {}
    for k in cols:
        out[k] = (np.asarray(hfun(error_step(xn, k, H_FD))) - np.asarray(hfun(error_step(xn, k, -H_FD)))) / (2 * H_FD)
    return out


def _rows(ekf, m):
    w = ekf._work
    return (w[lay.WORK_H:lay.WORK_H + m * lay.ERR_SIZE].reshape(m, lay.ERR_SIZE).copy(),
            w[lay.WORK_Y:lay.WORK_Y + m].copy(), w[lay.WORK_R:lay.WORK_R + m].copy())


def test_magnetometer_rows_are_the_vector_model_and_its_jacobian(ekf):
    par, xn = ekf.par, ekf.xn

    def h(x):
        e = x[lay.NOM_SOFT_IRON:lay.NOM_SOFT_IRON + 6]
        E = np.array([[e[0], e[3], e[4]], [e[3], e[1], e[5]], [e[4], e[5], e[2]]])
        b = quat_to_rot(x[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4]).T @ lay.site_field(par)
        return (np.eye(3) + E) @ b + x[lay.NOM_MAG_BIAS:lay.NOM_MAG_BIAS + 3]

    z = h(xn) + np.array([0.3, -0.2, 0.5])
    upd.magnetometer_rows(par, xn, ekf._work, *z)
    H, y, R = _rows(ekf, 3)
    assert np.allclose(y, [0.3, -0.2, 0.5], atol=1e-9) and np.all(R == par[lay.PAR_MAG_VAR])
    for k, col in _fd_rows(h, xn, range(lay.ERR_SIZE)).items():
        assert np.allclose(H[:, k], col, atol=1e-6 * (1 + np.abs(col).max())), k


def test_gravity_rows_are_the_reference_and_its_weight(ekf):
    par, xn = ekf.par, ekf.xn
    g, ra = par[lay.PAR_GRAVITY], ekf.sensors.r_a
    assert np.all(np.abs(ra) >= 0.05) and np.all(np.abs(xn[lay.NOM_RATE:lay.NOM_RATE + 3]) > 0.0)

    def h(x):
        k = quat_to_rot(x[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4])[2]
        w = x[lay.NOM_RATE:lay.NOM_RATE + 3]
        return -g * k + x[lay.NOM_ACCEL_BIAS:lay.NOM_ACCEL_BIAS + 3] + np.cross(w, np.cross(w, ra))

    s = h(xn) + np.array([0.2, -0.1, 0.05])
    upd.gravity_rows(par, xn, ekf._work, *s)
    H, y, R = _rows(ekf, 3)
    assert np.allclose(y, [0.2, -0.1, 0.05], atol=1e-9)
    cols = [*range(lay.ERR_RATE, lay.ERR_RATE + 3), *range(lay.ERR_ATTITUDE, lay.ERR_ATTITUDE + 3),
            *range(lay.ERR_ACCEL_BIAS, lay.ERR_ACCEL_BIAS + 3)]
    for k, col in _fd_rows(h, xn, cols).items():
        assert np.allclose(H[:, k], col, atol=1e-6 * (1 + np.abs(col).max())), k
    others = [k for k in range(lay.ERR_SIZE) if k not in cols]
    assert not H[:, others].any()
    c = par[lay.PAR_GRAVITY_REF_GAIN]
    var = par[lay.PAR_GRAVITY_REF_SD] ** 2 + c * c * ((np.linalg.norm(s) - g) ** 2 + y @ y)
    assert np.allclose(R, var, rtol=1e-12)


def test_euler_outputs_and_their_sds(ekf):
    xn, P = ekf.xn, ekf.P
    out = np.empty(6)
    outputs.euler_and_sd(xn, P, out)
    q = xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4]
    assert np.allclose(out[:3], euler_from_quat(q), atol=1e-14)
    J = np.empty((3, 3))
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = H_FD
        J[:, j] = (euler_from_quat(quat_mult(q, quat_exp(dq))) - euler_from_quat(quat_mult(q, quat_exp(-dq)))) / (2 * H_FD)
    th = slice(lay.ERR_ATTITUDE, lay.ERR_ATTITUDE + 3)
    assert np.allclose(out[3:], np.sqrt(np.diag(J @ P[th, th] @ J.T)), rtol=1e-6)
    roll, pitch, yaw = outputs.euler_deg(xn)
    e = euler_from_quat(q) * lay.DEG_PER_RAD
    assert (roll, pitch) == pytest.approx((e[0], e[1]), abs=1e-12) and 0.0 <= yaw < 360.0
    assert yaw == pytest.approx(e[2] % 360.0, abs=1e-12)
    assert ekf.euler_deg_and_sd()[0][2] == pytest.approx(yaw, abs=1e-12)


def test_the_kinematic_step_is_its_mean_equations(ekf):
    """dv/dt = f - w x (w x r_a) + g k - w x v, dr/dt = R v (trapezoid), q <- q (x) exp(w dt),
    w = gyro - b_g, f = specific force - b_a; the rate rows of P are -b_g's plus one sample's
    gyro noise."""
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, ekf.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4].copy())
    f.xn[:] = ekf.xn
    f.P = ekf.P
    x0 = f.xn.copy()
    gyro, sf, dt = np.array([0.3, -0.5, 0.8]), np.array([0.4, -0.3, -9.5]), 0.01
    f.predict_kinematic(dt, gyro, sf)
    bg, ba = x0[lay.NOM_GYRO_BIAS:lay.NOM_GYRO_BIAS + 3], x0[lay.NOM_ACCEL_BIAS:lay.NOM_ACCEL_BIAS + 3]
    w = gyro - bg
    v0 = x0[0:3]
    R = quat_to_rot(x0[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4])
    ra, g = f.sensors.r_a, f.par[lay.PAR_GRAVITY]
    a = sf - ba - np.cross(w, np.cross(w, ra)) + g * R[2] - np.cross(w, v0)
    v1 = v0 + a * dt
    assert np.allclose(f.xn[0:3], v1, atol=1e-12) and np.allclose(f.xn[3:6], w, atol=1e-15)
    assert np.allclose(f.xn[6:9], x0[6:9] + R @ (0.5 * (v0 + v1)) * dt, atol=1e-12)
    q1 = quat_mult(x0[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4], quat_exp(w * dt))
    assert np.allclose(f.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4], q1 if q1[0] >= 0 else -q1, atol=1e-12)
    P = f.P
    ew, ebg = slice(lay.ERR_RATE, lay.ERR_RATE + 3), slice(lay.ERR_GYRO_BIAS, lay.ERR_GYRO_BIAS + 3)
    rest = [k for k in range(lay.ERR_SIZE) if not lay.ERR_RATE <= k < lay.ERR_RATE + 3]
    assert np.array_equal(P[ew][:, rest], -P[ebg][:, rest])
    assert np.allclose(P[ew, ew], P[ebg, ebg] + np.eye(3) * f.par[lay.PAR_GYRO_SAMPLE_VAR], rtol=1e-12)


def test_a_clipped_gyro_axis_grows_its_angle_variance_with_the_run(ekf):
    """n clipped steps in a row: (2n - 1) (sd dt)^2 on the n-th, n^2 (sd dt)^2 in all; an
    unclipped reading ends the run."""
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    dt, qc = 0.01, f.par[lay.PAR_CLIPPED_RATE_VAR]
    grown = []
    for k in range(1, 4):
        before = f.P[lay.ERR_ATTITUDE + 1, lay.ERR_ATTITUDE + 1]
        base = KambaraEKF(ekf.cfg)
        base.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
        base.xn[:], base.P, base.t = f.xn, f.P, f.t
        base._carry[:] = f._carry
        base.predict_kinematic(f.t + dt, [0.0, 3.0, 0.0], [0.0, 0.0, -9.8])
        f.predict_kinematic(f.t + dt, [0.0, 3.0, 0.0], [0.0, 0.0, -9.8], clipped=(False, True, False))
        grown.append(f.P[lay.ERR_ATTITUDE + 1, lay.ERR_ATTITUDE + 1] - base.P[lay.ERR_ATTITUDE + 1, lay.ERR_ATTITUDE + 1])
        assert f._carry[lay.CARRY_CLIP_RUN + 1] == k and before > 0
    assert np.allclose(grown, [(2 * k - 1) * qc * dt * dt for k in (1, 2, 3)], rtol=1e-9)
    f.predict_kinematic(f.t + dt, [0.0, 3.0, 0.0], [0.0, 0.0, -9.8])
    assert f._carry[lay.CARRY_CLIP_RUN + 1] == 0.0


def test_a_non_finite_rate_row_is_kept_for_the_guard(ekf):
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    f.P[lay.ERR_RATE + 1, 5] = f.P[5, lay.ERR_RATE + 1] = math.inf
    f.predict_kinematic(0.01, [0.0, 0.1, 0.0], [0.0, 0.0, -9.8])
    assert math.isnan(f.P[lay.ERR_RATE, lay.ERR_RATE]) and f.healthy()


def test_the_update_entry_fuses_the_gravity_rows_as_three(ekf):
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    m, nis, thr, ok = upd.update(upd.UPDATE_GRAVITY, f.par, f._mem, 0.1, -0.2, -9.7, 0.0, 0.0, 0.0, 0.0, 0, False)
    assert (m, ok) == (3, True) and f._carry[lay.CARRY_LAST_ROWS] == 3


def test_the_model_jacobian_is_renewed_every_jacobian_every_steps(ekf):
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    f.enter_model_mode()
    every = f.par[lay.PAR_JACOBIAN_EVERY]
    assert f._carry[lay.CARRY_JAC_AGE] == 0.0
    ages = []
    for k in range(int(every) + 1):
        f.predict_model(0.01 * (k + 1), [5.0, 0.0, 0.0, 0.0, 0.0])
        ages.append(f._carry[lay.CARRY_JAC_AGE])
    assert ages == [float(k) for k in range(1, int(every) + 1)] + [1.0]


@pytest.mark.parametrize("yaw_deg", [-170.0, -100.0, -0.5, 0.0, 45.0, 179.5])
def test_the_yaw_in_degrees_is_the_true_heading_0_to_360(ekf, yaw_deg):
    from ekf.quat import quat_from_euler
    xn = ekf.xn.copy()
    xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4] = quat_from_euler(0.1, -0.2, math.radians(yaw_deg))
    assert outputs.euler_deg(xn)[2] == pytest.approx(yaw_deg % 360.0, abs=1e-9)


def _moving_model_filter(seed):
    """A filter in model mode at a random moving state (position included) of a vehicle whose
    masses, drag and lever arms are all drawn at random (no two mass-matrix diagonals alike),
    with random lagged thrust, thrust gains and model errors and a random (SPD) covariance;
    dnu/dt and the model Jacobian at it."""
    from test_models_dynamics import rich_config
    rng = np.random.default_rng(seed)
    f = KambaraEKF(rich_config(load_config(), seed=seed))
    q = rng.normal(size=4)
    f.initialise(0.0, q / np.linalg.norm(q))
    f.xn[0:6] = rng.choice([-1.0, 1.0], 6) * rng.uniform(0.1, 0.6, 6)
    f.xn[lay.NOM_POSITION:lay.NOM_POSITION + 3] = rng.normal(0, 20.0, 3)
    f.xn[lay.NOM_GYRO_BIAS:] = rng.normal(0, 0.02, lay.NOM_SIZE - lay.NOM_GYRO_BIAS)
    f.xn[lay.NOM_SURGE_INERTIA] = 0.15 - 0.1 * (seed % 3)    # its terms in the Jacobians show
    a = rng.normal(size=(lay.ERR_SIZE, lay.ERR_SIZE))
    f.P = 0.5 * (a @ a.T + (a @ a.T).T) * 1e-3 + np.eye(lay.ERR_SIZE) * 1e-4
    f.force_n[:] = rng.uniform(-30, 40, 5)
    f.enter_model_mode()
    f.xn[lay.NOM_ACCEL_ERROR:lay.NOM_ACCEL_ERROR + 3] = rng.normal(0, 0.05, 3)
    f.xn[lay.NOM_ANGULAR_ERROR:lay.NOM_ANGULAR_ERROR + 3] = rng.normal(0, 0.05, 3)
    f.nu_dot[:] = _nu_dot_total(f, f.xn)
    f._carry[lay.CARRY_SURGE_INERTIA_COLUMN:lay.CARRY_SURGE_INERTIA_COLUMN + 6] = _surge_inertia_column(f, f.xn)
    minv_e1 = f.model.M[0, 0] * f.model.M_inv[:, 0]
    for i in range(5):
        f._tg_rows[i] = f.model.nu_dot_input_jacobian[:, i] * f.force_n[i]
        f._tg_rows[i] -= f.xn[lay.NOM_SURGE_INERTIA] * minv_e1 * f._tg_rows[i, 0]
    return f


def _model_accel(f, x):
    """The model at thrust F (1 + g) and the nominal inertia."""
    g = x[lay.NOM_THRUST_GAIN:lay.NOM_THRUST_GAIN + 5]
    return f.model.nu_dot(x[0:6], x[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4], f.force_n * (1.0 + g))


def _surge_inertia_column(f, x):
    c = np.empty(6)
    surge_inertia_column(f.par, x[0:6], _model_accel(f, x)[0], c)
    return c


def _nu_dot_total(f, x):
    """dnu/dt of the model mode: the model, the surge inertia's k_u c, plus [d; d_w]."""
    return _model_accel(f, x) + x[lay.NOM_SURGE_INERTIA] * _surge_inertia_column(f, x) + np.r_[x[lay.NOM_ACCEL_ERROR:lay.NOM_ACCEL_ERROR + 3], x[lay.NOM_ANGULAR_ERROR:lay.NOM_ANGULAR_ERROR + 3]]


@pytest.mark.parametrize("seed", [41, 42])
def test_the_model_error_spread_follows_the_forces_per_axis(seed):
    """d's sd^2 = floor^2 + (rel |F_i| / M_ii)^2 per linear axis, with |F_i| the thrust, the
    quadratic drag |u_i| |(D_q nu)_i|, the linear drag |D_lin,i u_i| and the Coriolis and
    centripetal terms |(C_RB(nu) nu + C_A(nu) nu)_i| in magnitude; d_w's likewise from the
    moments, the buoyancy righting moment |(G_k k)_i| included."""
    f = _moving_model_filter(seed)
    f._relinearise()                    # at the state's dnu/dt too (the carry holds it beside the forces)
    m, est = f.model, f.cfg.estimator
    nu, v, w = f.xn[0:6], f.xn[0:3], f.xn[3:6]
    k = quat_to_rot(f.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4])[2]     # R^T e_z
    a1, a2 = m.added_mass[:3] @ nu, m.added_mass[3:] @ nu          # docs/models.md's terms, one by one
    c_rb = np.r_[m.mass_kg * np.cross(w, v), np.cross(w, m.inertia_kg_m2 @ w)]
    c_a = np.r_[np.cross(w, a1), np.cross(v, a1) + np.cross(w, a2)]
    force = (np.abs(m.B_thr @ f.force_n) + np.abs(np.abs(nu) * (m.D_quad @ nu)) + np.abs(m.D_lin * nu)
             + np.abs(c_rb + c_a))
    force[3:] += np.abs(m.G_k[3:] @ k)
    e = est.model_relative_error * force / np.diag(m.M)
    assert len(set(np.diag(m.M).round(6))) == 6
    assert np.allclose(f._sd_d2, est.model_accel_error_sd_m_s2 ** 2 + e[:3] ** 2, rtol=1e-12)
    assert np.allclose(f._sd_dw2, est.model_angular_accel_error_sd_rad_s2 ** 2 + e[3:] ** 2, rtol=1e-12)
    assert np.all(e > 0.0)


@pytest.mark.parametrize("accel_clipped", [False, True])
def test_one_kinematic_step_from_a_known_state_adds_q_dt(ekf, accel_clipped):
    """From P = 0 one kinematic step's covariance is Q dt alone: the constant densities, the
    gyro noise rotating v (q_gyro |v|^2), b_a's walk with the turn rate ((s_a g)^2 |w|^2),
    the gyro scale error on theta (s_g^2 |w|^2), 3 q_accel on v when an accelerometer axis
    clipped; the rate rows are -b_g's plus one sample's gyro noise."""
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, ekf.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4].copy())
    f.xn[:] = ekf.xn
    f.P = np.zeros((lay.ERR_SIZE, lay.ERR_SIZE))
    gyro, sf, dt = np.array([0.7, -1.1, 0.4]), np.array([0.4, -0.3, -9.5]), 0.02
    f.predict_kinematic(dt, gyro, sf, accel_clipped=accel_clipped)
    w = gyro - ekf.xn[lay.NOM_GYRO_BIAS:lay.NOM_GYRO_BIAS + 3]
    v = ekf.xn[0:3]
    mp, est = ekf.cfg.sensors.motionpak, ekf.cfg.estimator
    scale = est.process_noise_scale
    q_gyro, q_accel = mp.gyro_noise_density_rad_s_sqrt_hz ** 2 * scale, mp.accel_noise_density_m_s2_sqrt_hz ** 2 * scale
    q_bg = mp.gyro_bias_random_walk_rad_s2_sqrt_hz ** 2 * scale
    Q = ekf.par[lay.PAR_NOISE_KINEMATIC_MODE:lay.PAR_NOISE_KINEMATIC_MODE + lay.ERR_SIZE] * dt
    ev, eth = slice(lay.ERR_VELOCITY, lay.ERR_VELOCITY + 3), slice(lay.ERR_ATTITUDE, lay.ERR_ATTITUDE + 3)
    eba = slice(lay.ERR_ACCEL_BIAS, lay.ERR_ACCEL_BIAS + 3)
    assert np.allclose(Q[ev], q_accel * dt, rtol=1e-12) and np.allclose(Q[eth], q_gyro * dt, rtol=1e-12)
    Q[ev] += q_gyro * (v @ v) * dt + (3.0 * q_accel * dt if accel_clipped else 0.0)
    Q[eba] += (est.accel_scale_sd * G) ** 2 * (w @ w) * dt
    Q[eth] += est.gyro_scale_sd ** 2 * (w @ w) * dt
    P = np.diag(Q)
    ew, ebg = slice(lay.ERR_RATE, lay.ERR_RATE + 3), slice(lay.ERR_GYRO_BIAS, lay.ERR_GYRO_BIAS + 3)
    P[ew, ew] = np.eye(3) * (q_bg * dt + q_gyro * mp.rate_hz)
    P[ew, ebg] = P[ebg, ew] = -np.eye(3) * q_bg * dt
    assert np.allclose(f.P, P, rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("seed", [43, 44])
def test_inclinometer_rows_are_the_compensated_model_and_its_jacobian(seed):
    """The acceleration-compensated inclinometer (model mode) of a vehicle with the TCM2 at a
    random position and mounting: y = z - h - z_tilt wrapped to [-pi, pi), R = tilt sd^2, and
    H against finite differences of h(x) = [pitch, roll] of R_BC^T f(r_c) with dnu/dt from
    the model at x (thrust F (1 + g) plus [d; d_w]), over the whole error state."""
    f = _moving_model_filter(seed)
    par, xn = f.par, f.xn
    xn[lay.NOM_TILT_ZERO:lay.NOM_TILT_ZERO + 2] = [0.01, -0.02]
    r_c, R_bc = f.sensors.r_c, f.sensors.R_BC
    assert np.all(np.abs(r_c) >= 0.05) and not np.allclose(R_bc, np.eye(3))

    def h(x):
        q = x[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4]
        nd = _nu_dot_total(f, x)
        v, w = x[0:3], x[3:6]
        fb = nd[:3] + np.cross(w, v) + np.cross(nd[3:], r_c) + np.cross(w, np.cross(w, r_c)) \
            - par[lay.PAR_GRAVITY] * quat_to_rot(q)[2]
        fx, fy, fz = R_bc.T @ fb
        return np.array([math.atan2(fx, math.hypot(fy, fz)), math.atan2(-fy, -fz)]) \
            + x[lay.NOM_TILT_ZERO:lay.NOM_TILT_ZERO + 2]

    h0 = h(xn)
    z = h0 + np.array([0.03, -0.05])
    z[1] = (z[1] + 2.0 * math.pi) if z[1] < 0.0 else (z[1] - 2.0 * math.pi)   # a whole turn away
    upd.inclinometer_rows(par, xn, f._carry, f._work, z[0], z[1])
    H, y, R = _rows(f, 2)
    assert np.allclose(y, [0.03, -0.05], atol=1e-9)
    assert np.all(R == math.radians(f.cfg.sensors.tcm2.tilt_noise_deg) ** 2)
    for k, col in _fd_rows(h, xn, range(lay.ERR_SIZE)).items():
        assert np.allclose(H[:, k], col, atol=1e-6 * (1 + np.abs(col).max())), k
    assert H[0, lay.ERR_TILT_ZERO] == H[1, lay.ERR_TILT_ZERO + 1] == 1.0


def test_the_health_check_names_the_first_failure(ekf):
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, ekf.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4].copy())
    f.xn[:] = ekf.xn
    f.P = ekf.P
    assert f.healthy() == ""
    q = f.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4]
    codes = []
    for scale in (1.0 + 4e-7, 1.0 - 4e-7, 1.0 + 6e-7, 1.0 - 6e-7):   # |q|^2 off by ~8e-7 and ~1.2e-6
        xn = f.xn.copy()
        xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4] = q * scale
        codes.append(outputs.health(xn, f.P))
    assert codes == [outputs.HEALTH_OK] * 2 + [outputs.HEALTH_QUATERNION] * 2
    P = f.P.copy()
    P[lay.ERR_POSITION + 1, lay.ERR_POSITION + 1] = 0.0
    assert outputs.health(f.xn, P) == outputs.HEALTH_NOT_PD
    P[lay.ERR_RATE, lay.ERR_THRUST_GAIN] = math.nan
    assert outputs.health(f.xn, P) == outputs.HEALTH_COVARIANCE
    xn = f.xn.copy()
    xn[lay.NOM_SIZE - 1] = math.inf
    assert outputs.health(xn, P) == outputs.HEALTH_STATE


def test_a_model_step_decays_d_and_d_w_and_keeps_the_rest():
    """nu += dt dnu/dt (the model at the lagged thrust F (1 + g), plus [d; d_w]), r += dt R v,
    q <- q (x) exp(w dt), d and d_w decay by exp(-dt / tau); every other state stays."""
    f = _moving_model_filter(45)
    x0, f0 = f.xn.copy(), f.force_n.copy()
    cmd, dt = np.array([12.0, -8.0, 3.0, 5.0, -2.0]), 0.02
    f.predict_model(dt, cmd)
    f1 = f0 + (1.0 - math.exp(-dt / f.cfg.thrusters.time_constant_s)) * (cmd - f0)
    assert np.allclose(f.force_n, f1, rtol=1e-12)
    x = x0.copy()
    f.force_n[:] = f1
    x[0:6] += dt * _nu_dot_total(f, x0)
    x[6:9] += dt * quat_to_rot(x0[9:13]) @ x0[0:3]
    qn = quat_mult(x0[9:13], quat_exp(x0[3:6] * dt))
    x[9:13] = qn if qn[0] >= 0 else -qn
    est = f.cfg.estimator
    x[lay.NOM_ACCEL_ERROR:lay.NOM_ACCEL_ERROR + 3] *= math.exp(-dt / est.model_accel_error_tau_s)
    x[lay.NOM_ANGULAR_ERROR:lay.NOM_ANGULAR_ERROR + 3] *= math.exp(-dt / est.model_angular_accel_error_tau_s)
    assert np.allclose(f.xn[:13], x[:13], rtol=1e-12, atol=1e-14)
    assert np.array_equal(f.xn[13:lay.NOM_ACCEL_ERROR], x0[13:lay.NOM_ACCEL_ERROR])
    assert np.allclose(f.xn[lay.NOM_ACCEL_ERROR:], x[lay.NOM_ACCEL_ERROR:], rtol=1e-15, atol=0.0)


def test_the_kinematic_step_after_model_steps_is_its_error_dynamics():
    """After a model-mode stint (whose F decays d and d_w), one kinematic step: F = I + A dt
    in its rows of v, r and theta with

        d(dv)/dt = -S(w) dv + g S(k) dth + (C - S(v)) db_g - db_a,
        d(dr)/dt = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth - db_g,

    C = d(w x (w x r_a))/dw = (w.r_a) I + w r_a^T - 2 r_a w^T (w = gyro - b_g), d and d_w held (F = 1), and P = F P0 F^T + Q dt with the rate rows then -b_g's plus one
    sample's gyro noise; dv/dt kept as the carried dnu/dt, the lagged thrust untouched."""
    f = _moving_model_filter(46)
    f.predict_model(0.01, [5.0, 5.0, 0.0, 0.0, 1.0])
    f.enter_kinematic_mode()
    x0, P0, force = f.xn.copy(), f.P.copy(), f.force_n.copy()
    gyro, sf, dt = np.array([0.6, -0.9, 0.5]), np.array([0.3, -0.4, -9.6]), 0.01
    f.predict_kinematic(f.t + dt, gyro, sf)
    w, v = gyro - x0[lay.NOM_GYRO_BIAS:lay.NOM_GYRO_BIAS + 3], x0[0:3]
    R = quat_to_rot(x0[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4])
    ra = f.sensors.r_a
    a = sf - x0[lay.NOM_ACCEL_BIAS:lay.NOM_ACCEL_BIAS + 3] - np.cross(w, np.cross(w, ra)) + G * R[2] - np.cross(w, v)
    assert np.allclose(f.nu_dot[:3], a, rtol=1e-12) and np.array_equal(f.force_n, force)
    ev, ew, er, eth = (slice(o, o + 3) for o in (lay.ERR_VELOCITY, lay.ERR_RATE, lay.ERR_POSITION, lay.ERR_ATTITUDE))
    ebg, eba = slice(lay.ERR_GYRO_BIAS, lay.ERR_GYRO_BIAS + 3), slice(lay.ERR_ACCEL_BIAS, lay.ERR_ACCEL_BIAS + 3)
    A = np.zeros((lay.ERR_SIZE, lay.ERR_SIZE))
    C = (w @ ra) * np.eye(3) + np.outer(w, ra) - 2.0 * np.outer(ra, w)
    A[ev, ev], A[ev, eth], A[ev, ebg], A[ev, eba] = -skew(w), G * skew(R[2]), C - skew(v), -np.eye(3)
    A[er, ev], A[er, eth] = R, -R @ skew(v)
    A[eth, eth], A[eth, ebg] = -skew(w), -np.eye(3)
    F = np.eye(lay.ERR_SIZE) + A * dt
    rows = [*range(lay.ERR_VELOCITY, lay.ERR_VELOCITY + 3), *range(lay.ERR_POSITION, lay.ERR_ATTITUDE + 3)]
    assert np.allclose(f.F[rows], F[rows], rtol=1e-12, atol=1e-15)
    assert np.array_equal(np.diag(f.F)[lay.ERR_DYNAMIC:], np.ones(lay.ERR_SIZE - lay.ERR_DYNAMIC))
    F[ew] = f.F[ew]                      # the rate rows: replaced below
    est, mp = f.cfg.estimator, f.cfg.sensors.motionpak
    Q = f.par[lay.PAR_NOISE_KINEMATIC_MODE:lay.PAR_NOISE_KINEMATIC_MODE + lay.ERR_SIZE] * dt
    Q[ev] += f.q_gyro * (v @ v) * dt
    Q[eba] += (est.accel_scale_sd * G) ** 2 * (w @ w) * dt
    Q[eth] += est.gyro_scale_sd ** 2 * (w @ w) * dt
    P = F @ P0 @ F.T + np.diag(Q)
    P[ew, :], P[:, ew] = -P[ebg, :], -P[:, ebg]
    P[ew, ew] = P[ebg, ebg] + np.eye(3) * f.q_gyro * mp.rate_hz
    assert np.allclose(f.P, P, rtol=1e-11, atol=1e-15)


@pytest.mark.parametrize("model_mode", [False, True])
def test_zero_rate_rows_are_the_bias_and_in_model_mode_the_rate(ekf, model_mode):
    """At rest w_m = b_g (kinematic mode) or w + b_g (model mode, w a state): H has a 1 at
    each b_g (and w), y = m - h, R = sd^2."""
    m, sd = np.array([0.011, -0.023, 0.007]), 0.004
    w = np.full(lay.WORK_SIZE, 5.0)                     # stale rows: cleared, or written
    upd.zero_rate_rows(ekf.xn, w, model_mode, *m, sd)
    H = w[lay.WORK_H:lay.WORK_H + 3 * lay.ERR_SIZE].reshape(3, lay.ERR_SIZE)
    expect = np.zeros((3, lay.ERR_SIZE))
    expect[:, lay.ERR_GYRO_BIAS:lay.ERR_GYRO_BIAS + 3] = np.eye(3)
    h = ekf.xn[lay.NOM_GYRO_BIAS:lay.NOM_GYRO_BIAS + 3].copy()
    if model_mode:
        expect[:, lay.ERR_RATE:lay.ERR_RATE + 3] = np.eye(3)
        h += ekf.xn[lay.NOM_RATE:lay.NOM_RATE + 3]
    assert np.array_equal(H, expect)
    assert np.allclose(w[lay.WORK_Y:lay.WORK_Y + 3], m - h, rtol=1e-14, atol=0.0)
    assert np.all(w[lay.WORK_R:lay.WORK_R + 3] == sd * sd)


def test_the_temperature_update_is_the_scalar_kalman_update(ekf):
    """H = e_T: k = p / (p + r), T += k (z - T), P's T row and column scaled by 1 - k, and
    P_TT = p r / (p + r)."""
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, ekf.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4].copy())
    f.xn[:], f.P = ekf.xn, ekf.P
    x0, P0 = f.xn.copy(), f.P.copy()
    z = x0[lay.NOM_TEMPERATURE] + 0.4
    f.update_temperature(z)
    H = np.zeros((1, lay.ERR_SIZE))
    H[0, lay.ERR_TEMPERATURE] = 1.0
    r = ekf.cfg.sensors.motionpak.temperature_noise_c ** 2
    K = P0 @ H.T / (H @ P0 @ H.T + r)
    assert f.xn[lay.NOM_TEMPERATURE] == pytest.approx(x0[lay.NOM_TEMPERATURE] + K[lay.ERR_TEMPERATURE, 0] * 0.4, rel=1e-14)
    rest = [k for k in range(lay.NOM_SIZE) if k != lay.NOM_TEMPERATURE]
    assert np.array_equal(f.xn[rest], x0[rest])
    # the T row and column as the textbook's (I - K H) P, whose other entries the scalar form leaves
    P = P0 - K @ H @ P0
    T = lay.ERR_TEMPERATURE
    assert np.allclose(f.P[T], P[T], rtol=1e-12, atol=1e-18) and np.allclose(f.P[:, T], P[T], rtol=1e-12, atol=1e-18)
    others = [k for k in range(lay.ERR_SIZE) if k != T]
    assert np.array_equal(f.P[np.ix_(others, others)], P0[np.ix_(others, others)])


def _textbook(f, H, y, Rd):
    """The dense Kalman update of f's state by rows H, y, R: (x, P, nis)."""
    P0 = f.P
    S = H @ P0 @ H.T + np.diag(Rd)
    K = P0 @ H.T @ np.linalg.inv(S)
    x = f.xn.copy()
    upd.inject(x, K @ y)
    return x, P0 - K @ S @ K.T, float(y @ np.linalg.solve(S, y))


def test_each_update_entry_fuses_its_own_rows_one_after_another():
    """Depth, magnetometer, inclinometer, zero-rate and velocity updates through the compiled
    entry, one after another on one filter: each fuses exactly its model's rows (as the rows
    functions give them) as the dense textbook update of the state it found."""
    f = _moving_model_filter(47)
    par = f.par

    def rows_of(fill, m, offset):
        w = f._work.copy()
        fill(w, np.zeros(m))
        z = -w[lay.WORK_Y:lay.WORK_Y + m] + offset      # a reading near the prediction
        w = f._work.copy()
        fill(w, z)
        return z, (w[lay.WORK_H:lay.WORK_H + m * lay.ERR_SIZE].reshape(m, lay.ERR_SIZE).copy(),
                   w[lay.WORK_Y:lay.WORK_Y + m].copy(), w[lay.WORK_R:lay.WORK_R + m].copy())

    cases = [
        (lambda w, z: upd.depth_rows(par, f.xn, w, z[0]), 1, [0.01], lambda z: f.update_depth(z[0])),
        (lambda w, z: upd.magnetometer_rows(par, f.xn, w, *z), 3, [0.4, -0.3, 0.2],
         lambda z: f.update_magnetometer(z)),
        (lambda w, z: upd.inclinometer_rows(par, f.xn, f._carry, w, *z), 2, [0.003, -0.002],
         lambda z: f.update_inclinometer(*z)),
        (lambda w, z: upd.zero_rate_rows(f.xn, w, True, *z, 0.01), 3, [0.01, -0.005, 0.002],
         lambda z: f.update_zero_rate(z, 0.01)),
        (lambda w, z: upd.velocity_rows(f.xn, w, *z, 0.05), 3, [0.02, -0.01, 0.03],
         lambda z: f.update_velocity("v", z, 0.05)),
    ]
    for fill, m, offset, update in cases:
        z, (H, y, Rd) = rows_of(fill, m, np.array(offset))
        x, P, nis = _textbook(f, H, y, Rd)
        inn = update(z)
        assert inn.accepted and f._carry[lay.CARRY_LAST_ROWS] == m
        assert inn.nis == pytest.approx(nis, rel=1e-9)
        assert np.allclose(f.P, P, rtol=1e-9, atol=1e-15)
        assert np.allclose(f.xn, x, rtol=1e-9, atol=1e-13)


def test_a_surface_reading_while_predicted_well_above_it_is_almost_no_update(ekf):
    """The gauge reads 0 while the state puts it 6 sd above the surface: out of the water it
    would read 0 however high, so the posterior is the prior cut at the surface, the prior to
    s lambda(6) ~ 6e-9 s (gauge_posterior); the pseudo-measurement shrinks the depth's
    variance by the 0.1 % floor only, and the state stays."""
    f = KambaraEKF(ekf.cfg)
    f.initialise(0.0, ekf.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4].copy())
    f.xn[:], f.P = ekf.xn, ekf.P
    mu, s2, _ = depth_gauge.depth_prediction(f.par, f.xn, f.P, f._work.copy(), 0.0)
    f.xn[lay.NOM_POSITION + 2] += -6.0 * math.sqrt(s2) - mu
    x0 = f.xn.copy()
    f.update_depth_at_surface(0.0)
    H = f._work[lay.WORK_H:lay.WORK_H + lay.ERR_SIZE]
    assert H @ f.P @ H == pytest.approx(0.999 * s2, rel=1e-9)
    q0, q1 = x0[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4], f.xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4]
    assert np.allclose(q1, q0 if q0[0] >= 0 else -q0, rtol=0.0, atol=1e-7)     # (q and -q: one attitude)
    rest = [k for k in range(lay.NOM_SIZE) if not lay.NOM_QUATERNION <= k < lay.NOM_QUATERNION + 4]
    assert np.allclose(f.xn[rest], x0[rest], rtol=0.0, atol=1e-7)


def test_a_reading_just_past_its_gate_is_refused():
    """A depth reading whose NIS is 2 % over the chi-square gate (1 dof, the configured
    probability) is refused and changes nothing; 2 % under, it is fused."""
    f = _moving_model_filter(48)
    w = f._work.copy()
    upd.depth_rows(f.par, f.xn, w, 0.0)
    h = -w[lay.WORK_Y]
    H = w[lay.WORK_H:lay.WORK_H + lay.ERR_SIZE]
    S = H @ f.P @ H + w[lay.WORK_R]
    from scipy.stats import chi2
    gate = chi2.ppf(f.cfg.estimator.gate_probability, 1)
    x0, P0 = f.xn.copy(), f.P.copy()
    inn = f.update_depth(h + math.sqrt(1.02 * gate * S))
    assert not inn.accepted and inn.nis == pytest.approx(1.02 * gate, rel=1e-9)
    assert np.array_equal(f.xn, x0) and np.array_equal(f.P, P0)
    assert np.allclose(f.K[:, 0], P0 @ H / S, rtol=1e-9, atol=1e-15)     # filterpy's K, of the refused update
    inn = f.update_depth(h - math.sqrt(0.98 * gate * S))
    assert inn.accepted and inn.nis == pytest.approx(0.98 * gate, rel=1e-9)


def test_an_imu_update_without_rows_fuses_nothing():
    f = _moving_model_filter(49)
    x0, P0 = f.xn.copy(), f.P.copy()
    assert upd.update(upd.UPDATE_IMU, f.par, f._mem, 0.1, 0.2, 0.3, 0.0, 0.0, -9.8, 20.0, 0, False) == (0, 0.0, 0.0, True)
    assert np.array_equal(f.xn, x0) and np.array_equal(f.P, P0)


def test_an_imu_update_of_the_temperature_alone_fuses_that_row():
    f = _moving_model_filter(50)
    H = np.zeros((1, lay.ERR_SIZE))
    H[0, lay.ERR_TEMPERATURE] = 1.0
    y = np.array([0.3])
    x, P, nis = _textbook(f, H, y, f.par[lay.PAR_IMU_VAR + 6:lay.PAR_IMU_VAR + 7])
    inn = f.update_imu(None, None, f.xn[lay.NOM_TEMPERATURE] + 0.3)
    assert inn.accepted and f._carry[lay.CARRY_LAST_ROWS] == 1 and inn.nis == pytest.approx(nis, rel=1e-9)
    assert np.allclose(f.P, P, rtol=1e-9, atol=1e-15) and np.allclose(f.xn, x, rtol=1e-9, atol=1e-13)


def test_without_a_thruster_lag_the_force_is_the_command():
    """time_constant_s = 0: F = F_cmd at once; otherwise F moves 1 - exp(-dt / tau) of the way."""
    import dataclasses
    cfg = load_config()
    for tau in (0.0, 0.2):
        f = KambaraEKF(cfg.replace(thrusters=dataclasses.replace(cfg.thrusters, time_constant_s=tau)))
        f.force_n[:] = [1.0, -2.0, 3.0, 0.5, 0.0]
        with np.errstate(divide="raise", invalid="raise"):      # no dt / 0 on the way
            f.set_thrust([10.0, 20.0, -5.0, 0.0, 7.0], 0.05)
        a = 1.0 if tau == 0.0 else 1.0 - math.exp(-0.05 / tau)
        expect = np.array([1.0, -2.0, 3.0, 0.5, 0.0]) + a * (np.array([10.0, 20.0, -5.0, 0.0, 7.0]) - [1.0, -2.0, 3.0, 0.5, 0.0])
        assert np.allclose(f.force_n, expect, rtol=1e-14), tau


def test_velocity_rows_are_the_body_velocity():
    rng = np.random.default_rng(51)
    xn = np.zeros(lay.NOM_SIZE)
    xn[0:3] = rng.normal(0, 0.5, 3)
    z, sd = rng.normal(0, 0.5, 3), 0.07
    w = np.zeros(lay.WORK_SIZE)
    w[lay.WORK_H:lay.WORK_H + 3 * lay.ERR_SIZE] = 5.0          # stale rows: cleared
    upd.velocity_rows(xn, w, *z, sd)
    expect = np.zeros((3, lay.ERR_SIZE))
    expect[:, lay.ERR_VELOCITY:lay.ERR_VELOCITY + 3] = np.eye(3)
    assert np.array_equal(w[lay.WORK_H:lay.WORK_H + 3 * lay.ERR_SIZE].reshape(3, lay.ERR_SIZE), expect)
    assert np.allclose(w[lay.WORK_Y:lay.WORK_Y + 3], z - xn[0:3], rtol=1e-15, atol=0.0)
    assert np.all(w[lay.WORK_R:lay.WORK_R + 3] == sd * sd)


def test_the_gate_scales_with_its_factor():
    """fuse's threshold is the m-row gate times the scale (the IMU's imu_gate_scale)."""
    par = np.zeros(lay.PAR_SIZE)
    par[lay.PAR_GATE + 1] = 6.0
    work = np.zeros(lay.WORK_SIZE)
    work[lay.WORK_H + lay.ERR_VELOCITY] = work[lay.WORK_H + lay.ERR_SIZE + lay.ERR_RATE] = 1.0
    work[lay.WORK_Y:lay.WORK_Y + 2] = [3.0, 1.0]
    work[lay.WORK_R:lay.WORK_R + 2] = 1.0
    for scale, fused in ((2.5, True), (0.4, False)):
        xn = np.zeros(lay.NOM_SIZE)
        xn[lay.NOM_QUATERNION] = 1.0
        nis, thr, ok = upd.fuse(par, xn, np.eye(lay.ERR_SIZE), work.copy(), 2, True, scale, 0, lay.ERR_SIZE)
        assert thr == pytest.approx(6.0 * scale, rel=1e-15) and nis == pytest.approx(5.0, rel=1e-12)
        assert ok is fused


def test_sparse_rows_times_p_is_the_dense_product_an_empty_row_included():
    from ekf.kernels.sparse import sparse_times
    rng = np.random.default_rng(52)
    M = np.where(rng.random((5, 9)) < 0.4, rng.normal(size=(5, 9)), 0.0)
    M[2] = 0.0
    M[4, :] = 0.0
    M[4, 7] = 1.5                       # one non-zero: the odd tail only
    nz = np.zeros((5, 9), np.int64)
    nnz = np.zeros(5, np.int64)
    for r in range(5):
        k = np.flatnonzero(M[r])
        nz[r, :k.size], nnz[r] = k, k.size
    P = rng.normal(size=(9, 9))
    out = np.full((5, 9), 7.0)          # stale values: every row written afresh
    sparse_times(M, nz, nnz, P, out)
    assert np.allclose(out, M @ P, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("kind", [upd.UPDATE_IMU, upd.UPDATE_INCLINOMETER])
def test_updates_chained_through_the_model_wait_for_its_jacobian(kind):
    """Just initialised (no model Jacobian yet), the IMU and inclinometer updates do nothing
    and answer rows -1 (KambaraEKF then re-linearises); the others need none."""
    f = KambaraEKF(load_config())
    f.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    x0, P0 = f.xn.copy(), f.P.copy()
    r = upd.update(kind, f.par, f._mem, 0.01, 0.02, 0.0, 0.1, 0.0, -9.8, 20.0, 127, False)
    assert r == (-1, 0.0, 0.0, False) and np.array_equal(f.xn, x0) and np.array_equal(f.P, P0)
    assert upd.update(upd.UPDATE_DEPTH, f.par, f._mem, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False)[0] == 1


def test_a_singular_innovation_covariance_is_not_fused():
    """S exactly 0 (no prior spread along H, no reading noise): not positive definite, so not
    fused, gate or no gate, and nothing changes."""
    work = np.zeros(lay.WORK_SIZE)
    work[lay.WORK_H + lay.ERR_DEPTH_ZERO] = 1.0
    work[lay.WORK_Y] = 0.2
    for gate in (False, True):
        xn, P = np.zeros(lay.NOM_SIZE), np.zeros((lay.ERR_SIZE, lay.ERR_SIZE))
        xn[lay.NOM_QUATERNION] = 1.0
        par = np.zeros(lay.PAR_SIZE)
        par[lay.PAR_GATE] = 10.0
        nis, _, ok = upd.fuse(par, xn, P, work.copy(), 1, gate, 1.0, 0, lay.ERR_SIZE)
        assert not ok and math.isnan(nis) and not P.any() and xn[lay.NOM_DEPTH_ZERO] == 0.0


def test_the_gravity_reference_is_never_gated():
    """With a small dynamic gain the gravity rows' NIS can pass any gate: still fused (the
    AHRS-style reference weighs a bad reading down through R, not out)."""
    import dataclasses
    cfg = load_config()
    cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, gravity_reference_dynamic_gain=1e-3))
    f = KambaraEKF(cfg)
    f.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    m, nis, thr, ok = upd.update(upd.UPDATE_GRAVITY, f.par, f._mem, 3.0, -2.0, -6.0, 0.0, 0.0, 0.0, 0.0, 0, False)
    assert (m, ok) == (3, True) and nis > 5.0 * f.gate(3)
