"""The compiled kernels (ekf/kernels/): the Python model API is the kernels (one
implementation, bit for bit; tests/test_models_*.py check the models and their Jacobians
against finite differences and independent formulas), the covariance shortcuts against the
dense products, and the compiled filter against a numpy reading of the same equations, with
every lever arm and mounting at random (tests/geometry.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg.lapack import dgesv

from gateway.contract.icd import G
from ekf.dynamics import VehicleModel
from ekf.filter import KambaraEKF
from ekf.kernels import censored_depth as depth_gauge
from ekf.kernels import layout as lay
from ekf.kernels import models
from ekf.kernels import propagation as prop
from ekf.kernels import quaternion
from ekf.kernels import updates as upd
from ekf.quat import quat_tangent
from ekf.sensors import SensorModels, wrap_pi
from geometry import random_geometry
from test_models_dynamics import rich_config as rich_vehicle
from test_models_sensors import random_states
from test_models_sensors import rich_config as rich_sensors

N = 40
TOL = 1e-12   # |compiled - reference| <= TOL * (1 + max|reference|): the same formulas


def close(a, b, tol=TOL):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    err = float(np.max(np.abs(a - b), initial=0.0))
    assert err <= tol * (1.0 + float(np.max(np.abs(b), initial=0.0))), err


@pytest.fixture(scope="module", params=["nominal", "rich"])
def refs(request):
    from gateway.contract.config import load_config
    cfg = load_config()
    if request.param == "rich":
        cfg = rich_sensors(rich_vehicle(cfg))
    model, sensors = VehicleModel(cfg), SensorModels(cfg)
    par = np.zeros(lay.PAR_SIZE)
    model.pack(par)
    sensors.pack(par, G)
    return model, sensors, par


@pytest.fixture(scope="module")
def cfg():
    """The nominal vehicle with every lever arm and mounting drawn at random (y included)."""
    from gateway.contract.config import load_config
    return random_geometry(load_config(), seed=21)


def states():
    """(x14, nu_dot, thruster forces) at random, as the sensor tests draw them."""
    return random_states(N, seed=5)


def test_the_python_models_are_the_kernels(refs):
    """One implementation: VehicleModel and SensorModels return the kernels' numbers exactly."""
    model, sm, par = refs
    out, j_nu, j_q = np.empty(6), np.empty((6, 6)), np.empty((6, 4))
    h, Hx, Hn = np.empty(3), np.empty((3, 14)), np.empty((3, 6))
    h2, Hx2, Hn2 = np.empty(2), np.empty((2, 14)), np.empty((2, 6))
    H1 = np.empty((1, 14))
    for x, nd, u in states()[:10]:
        models.nu_dot(par, x[0:6], x[9:13], u, out)
        assert np.array_equal(out, model.nu_dot(x[0:6], x[9:13], u))
        models.nu_dot_jacobian(par, x[0:6], x[9:13], j_nu, j_q)
        for a, b in zip((j_nu, j_q), model.nu_dot_jacobian(x[0:6], x[9:13], u)):
            assert np.array_equal(a, b)
        models.accelerometer_reading(par, x, nd, h, Hx, Hn)
        for a, b in zip((h, Hx, Hn), sm.accelerometer(x, nd)):
            assert np.array_equal(a, b)
        models.inclinometer_reading(par, x, nd, h2, Hx2, Hn2)
        for a, b in zip((h2, Hx2, Hn2), sm.tcm2_inclinometer(x, nd)):
            assert np.array_equal(a, b)
        models.magnetometer_reading(par, x, h, Hx)
        for a, b in zip((h, Hx), sm.magnetometer(x)):
            assert np.array_equal(a, b)
        d = models.depth_reading(par, x, H1)
        rd, rH = sm.depth(x)
        assert d == rd[0] and np.array_equal(H1, rH)


def test_chain_and_error_rows(refs):
    model, sm, par = refs
    out = np.empty((3, 14))
    H = np.zeros((3, lay.ERR_SIZE))
    for x, nd, u in states()[:10]:
        _, Hx, Hn = sm.accelerometer(x, nd)
        j_nu, j_q = model.nu_dot_jacobian(x[0:6], x[9:13], u)
        models.chain_through_model(Hx, Hn, j_nu, j_q, out)
        ref = Hx.copy()
        ref[:, :6] += Hn @ j_nu
        ref[:, 9:13] += Hn @ j_q
        close(out, ref)
        assert np.array_equal(out, SensorModels.chain(Hx, Hn, j_nu, j_q))
        for i in range(3):
            upd.to_error_row(out[i], x[9:13], H, i)
        close(H[:, 0:9], ref[:, 0:9])
        close(H[:, 9:12], ref[:, 9:13] @ quat_tangent(x[9:13]))
        close(H[:, 12], ref[:, 13])


def test_small_helpers():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        from ekf.quat import quat_exp, quat_mult, quat_to_rot
        close(np.reshape(quaternion.rotation_matrix(q), (3, 3)), quat_to_rot(q))
        r = rng.normal(0, 0.3, 3)
        p = q.copy()
        quaternion.times_exp_normalised(p, *r)
        ref = quat_mult(q, quat_exp(r))
        close(p, ref if ref[0] >= 0 else -ref)
        h = rng.normal(size=4)
        close(quaternion.tangent_row(*h, q), h @ quat_tangent(q))
        a = rng.uniform(-20, 20)
        assert quaternion.wrap_pi(a) == pytest.approx(float(wrap_pi(a)), abs=1e-15)
    assert quaternion.wrap_pi(math.pi) == float(wrap_pi(math.pi)) == -math.pi


def test_propagate_covariance_is_the_dense_product():
    """F = I + A dt in the first NDYN rows, diagonal below; P <- F P F^T as the dense product."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(lay.ERR_SIZE, lay.ERR_SIZE))
    P = a @ a.T
    A = np.zeros((lay.ERR_SIZE, lay.ERR_SIZE))
    A[:lay.ERR_DYNAMIC] = np.where(rng.random((lay.ERR_DYNAMIC, lay.ERR_SIZE)) < 0.3, rng.normal(size=(lay.ERR_DYNAMIC, lay.ERR_SIZE)), 0.0)
    dt = 0.01
    F = np.eye(lay.ERR_SIZE)
    F[19, 19] = F[26, 26] = 0.97
    F_ref = F.copy()
    F_ref[:lay.ERR_DYNAMIC] += A[:lay.ERR_DYNAMIC] * dt
    ref = F_ref @ P @ F_ref.T
    prop.propagate_covariance(P, F, A, dt, np.empty((lay.ERR_DYNAMIC, lay.ERR_SIZE)))
    assert np.array_equal(F, F_ref)
    close(P, ref, 1e-13)
    assert np.array_equal(P, P.T)


@pytest.mark.parametrize("m", [1, 2, 3, 7])
def test_fuse_is_the_textbook_update(m):
    """Sparse H P, the Cholesky form and the short-form covariance update against the
    numpy/LAPACK forms, and the gate."""
    rng = np.random.default_rng(m)
    a = rng.normal(size=(lay.ERR_SIZE, lay.ERR_SIZE))
    P0 = a @ a.T / lay.ERR_SIZE + np.eye(lay.ERR_SIZE)
    H = np.where(rng.random((m, lay.ERR_SIZE)) < 0.3, rng.normal(size=(m, lay.ERR_SIZE)), 0.0)
    y = rng.normal(size=m)
    Rd = rng.uniform(0.5, 2.0, m)
    xn = np.zeros(lay.NOM_SIZE)
    xn[9] = 1.0
    par = np.zeros(lay.PAR_SIZE)
    par[lay.PAR_GATE + m - 1] = 1e9
    work = np.zeros(lay.WORK_SIZE)
    work[lay.WORK_H:lay.WORK_H + m * lay.ERR_SIZE] = H.ravel()
    work[lay.WORK_Y:lay.WORK_Y + m] = y
    work[lay.WORK_R:lay.WORK_R + m] = Rd
    P = P0.copy()
    nis, thr, ok = upd.fuse(par, xn, P, work, m, True, 1.0, 0, lay.ERR_SIZE)
    S = H @ P0 @ H.T + np.diag(Rd)
    SI = dgesv(S, np.eye(m))[2]
    K = P0 @ H.T @ SI
    assert ok and thr == 1e9
    close(nis, y @ SI @ y)
    close(work[lay.WORK_S:lay.WORK_S + m * m].reshape(m, m), S)
    close(P, P0 - K @ S @ K.T, 1e-13)
    assert np.array_equal(P, P.T)
    dx = K @ y
    close(xn[0:9], dx[0:9])
    close(xn[14:], dx[13:])
    # the gate: below the NIS, nothing changes
    par[lay.PAR_GATE + m - 1] = 0.5 * nis
    P = P0.copy()
    x2 = np.zeros(lay.NOM_SIZE)
    x2[9] = 1.0
    assert upd.fuse(par, x2, P, work, m, True, 1.0, 0, lay.ERR_SIZE)[2] is False
    assert np.array_equal(P, P0) and x2[0] == 0.0
    # an S that is not positive definite (a broken P) is not fused, gate or no gate
    P = -P0
    nis, _, ok = upd.fuse(par, x2, P, work, m, False, 1.0, 0, lay.ERR_SIZE)
    assert not ok and math.isnan(nis) and np.array_equal(P, -P0)


@pytest.mark.parametrize("lo, hi", [(lay.ERR_MAG_BIAS, lay.ERR_MAG_BIAS + 3), (0, 5), (lay.ERR_SIZE - 4, lay.ERR_SIZE)])
def test_fuse_of_some_states_is_the_schmidt_update(lo, hi):
    """Correcting only the error states lo..hi-1: the general update with K's other rows zero,
    P - K H P - P H^T K^T + K S K^T, the others' estimate and covariance left."""
    rng = np.random.default_rng(lo + 7 * hi)
    n, m = lay.ERR_SIZE, 3
    a = rng.normal(size=(n, n))
    P0 = a @ a.T / n + np.eye(n)
    H = np.where(rng.random((m, n)) < 0.4, rng.normal(size=(m, n)), 0.0)
    y, Rd = rng.normal(size=m), rng.uniform(0.5, 2.0, m)
    xn = np.zeros(lay.NOM_SIZE)
    xn[lay.NOM_QUATERNION] = 1.0
    par = np.zeros(lay.PAR_SIZE)
    par[lay.PAR_GATE + m - 1] = 1e9
    work = np.zeros(lay.WORK_SIZE)
    work[lay.WORK_H:lay.WORK_H + m * n] = H.ravel()
    work[lay.WORK_Y:lay.WORK_Y + m] = y
    work[lay.WORK_R:lay.WORK_R + m] = Rd
    P = P0.copy()
    assert upd.fuse(par, xn, P, work, m, True, 1.0, lo, hi)[2]
    S = H @ P0 @ H.T + np.diag(Rd)
    K = P0 @ H.T @ np.linalg.inv(S)
    K[:lo] = 0.0
    K[hi:] = 0.0
    KHP = K @ H @ P0
    close(P, P0 - KHP - KHP.T + K @ S @ K.T, 1e-12)
    assert np.array_equal(P, P.T)
    keep = np.r_[0:lo, hi:n]
    assert np.array_equal(P[np.ix_(keep, keep)], P0[np.ix_(keep, keep)])
    x_expected = np.zeros(lay.NOM_SIZE)
    x_expected[lay.NOM_QUATERNION] = 1.0
    upd.inject(x_expected, K @ y)             # K's rows outside lo..hi are zero
    close(xn, x_expected, 1e-13)


def test_last_update_attributes(cfg):
    """y, S, SI, K and mahalanobis of the last update (filterpy's names)."""
    ekf = KambaraEKF(cfg)
    ekf.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    P0 = ekf.P.copy()
    inn = ekf.update_velocity("v", (0.1, -0.2, 0.05), 0.3)
    H = np.zeros((3, lay.ERR_SIZE))
    H[0, 0] = H[1, 1] = H[2, 2] = 1.0
    S = H @ P0 @ H.T + np.eye(3) * 0.09
    close(ekf.y, [0.1, -0.2, 0.05])
    close(ekf.S, S)
    close(ekf.SI, np.linalg.inv(S))
    close(ekf.K, P0 @ H.T @ np.linalg.inv(S))
    assert inn.accepted and ekf.mahalanobis == pytest.approx(math.sqrt(inn.nis), rel=1e-12)


def _moving_filter(cfg, seed=3):
    """A filter in model mode at a random moving state with a random (SPD) covariance."""
    rng = np.random.default_rng(seed)
    ekf = KambaraEKF(cfg)
    q = rng.normal(size=4)
    ekf.initialise(0.0, q / np.linalg.norm(q))
    x = ekf.xn
    x[0:6] = rng.normal(0, 0.3, 6)
    x[lay.NOM_GYRO_BIAS:lay.NOM_SIZE] = rng.normal(0, 0.01, lay.NOM_SIZE - lay.NOM_GYRO_BIAS)
    x[lay.NOM_SURGE_INERTIA] = rng.uniform(-0.15, 0.15)   # far enough from 0 that (1 - k_u) shows
    a = rng.normal(size=(lay.ERR_SIZE, lay.ERR_SIZE))
    ekf.P = a @ a.T * 1e-3 + np.eye(lay.ERR_SIZE) * 1e-4
    ekf.P = 0.5 * (ekf.P + ekf.P.T)
    ekf.force_n[:] = rng.uniform(-20, 30, 5)
    ekf.enter_model_mode()
    return ekf


def surge_inertia_terms(m, x, a_model):
    """k_u, c = d nu_dot/d k_u = -M_11 M^-1 (u_dot e_1 + u s), s = (0, r, -q, 0, w, -v), the
    u s part's d/d nu, and M_11 M^-1 e_1 (the chain of u_dot's own derivatives), in numpy."""
    u, v, w, q, r = x[0], x[1], x[2], x[4], x[5]
    m11, minv = m.M[0, 0], m.M_inv
    E = np.zeros((6, 6))                          # d(u s)/d nu
    E[1, 0], E[1, 5] = r, u
    E[2, 0], E[2, 4] = -q, -u
    E[4, 0], E[4, 2] = w, u
    E[5, 0], E[5, 1] = -v, -u
    c = -m11 * minv @ (a_model[0] * np.eye(6)[0] + u * np.array([0.0, r, -q, 0.0, w, -v]))
    return x[lay.NOM_SURGE_INERTIA], c, -m11 * minv @ E, m11 * minv[:, 0]


def test_predict_model_is_the_python_models_step(cfg):
    """One compiled model-mode step against the step written with VehicleModel in numpy."""
    ekf = _moving_filter(cfg)
    x0, P0, f_prev = ekf.xn.copy(), ekf.P.copy(), ekf.force_n.copy()
    cmd, dt = np.array([10.0, 12.0, -3.0, 3.0, 1.0]), 0.01
    ekf.predict_model(dt, cmd)
    m = ekf.model
    tau = cfg.thrusters.time_constant_s
    f = f_prev + (1.0 - math.exp(-dt / tau)) * (cmd - f_prev)
    close(ekf.force_n, f)
    q0 = x0[9:13]
    g = x0[lay.NOM_THRUST_GAIN:lay.NOM_THRUST_GAIN + 5]
    a_model = m.nu_dot(x0[0:6], q0, f * (1.0 + g))
    ku, c_ku, dc_dnu, minv_e1 = surge_inertia_terms(m, x0, a_model)
    nd = a_model + ku * c_ku + np.r_[x0[lay.NOM_ACCEL_ERROR:lay.NOM_ACCEL_ERROR + 3], x0[lay.NOM_ANGULAR_ERROR:lay.NOM_ANGULAR_ERROR + 3]]
    close(ekf.nu_dot, nd)
    close(ekf.xn[0:6], x0[0:6] + dt * nd)
    from ekf.quat import quat_exp, quat_mult, quat_to_rot
    R = quat_to_rot(q0)
    close(ekf.xn[6:9], x0[6:9] + dt * R @ x0[0:3])
    qn = quat_mult(q0, quat_exp(x0[3:6] * dt))
    close(ekf.xn[9:13], qn if qn[0] >= 0 else -qn)
    phi, phw = math.exp(-dt / ekf.tau_d), math.exp(-dt / ekf.tau_dw)
    close(ekf.xn[lay.NOM_ACCEL_ERROR:lay.NOM_ACCEL_ERROR + 3], x0[lay.NOM_ACCEL_ERROR:lay.NOM_ACCEL_ERROR + 3] * phi)
    close(ekf.xn[lay.NOM_ANGULAR_ERROR:lay.NOM_ANGULAR_ERROR + 3], x0[lay.NOM_ANGULAR_ERROR:lay.NOM_ANGULAR_ERROR + 3] * phw)
    # F = I + A dt: the model's Jacobian blocks at the state before the step
    j_nu, j_q = m.nu_dot_jacobian(x0[0:6], q0, f)
    tg = m.nu_dot_input_jacobian * f
    A = np.zeros((lay.ERR_SIZE, lay.ERR_SIZE))
    A[0:6, 0:6] = j_nu - ku * minv_e1[:, None] * j_nu[0] + ku * dc_dnu
    A[0:6, 9:12] = (j_q - ku * minv_e1[:, None] * j_q[0]) @ quat_tangent(q0)
    A[0:6, 28:33] = tg - ku * minv_e1[:, None] * tg[0]
    A[0:6, lay.ERR_SURGE_INERTIA] = c_ku
    A[0:3, 19:22] = A[3:6, 25:28] = np.eye(3)
    A[6:9, 0:3] = R
    from ekf.quat import skew
    A[6:9, 9:12] = -R @ skew(x0[0:3])
    A[9:12, 3:6] = np.eye(3)
    A[9:12, 9:12] = -skew(x0[3:6])
    F = np.eye(lay.ERR_SIZE) + A * dt
    F[19:22, 19:22] = np.eye(3) * phi
    F[25:28, 25:28] = np.eye(3) * phw
    close(ekf.F, F)
    Q = ekf.par[lay.PAR_NOISE_MODEL_MODE:lay.PAR_NOISE_MODEL_MODE + lay.ERR_SIZE] * dt
    Q[19:22] = ekf._sd_d2 * (1 - phi * phi)
    Q[25:28] = ekf._sd_dw2 * (1 - phw * phw)
    Q[9:12] += ekf.gyro_scale_sd ** 2 * float(x0[3:6] @ x0[3:6]) * dt
    Q[16:19] += (cfg.estimator.accel_scale_sd * G) ** 2 * float(x0[3:6] @ x0[3:6]) * dt
    close(ekf.P, F @ P0 @ F.T + np.diag(Q), 1e-13)
    assert np.array_equal(ekf.P, ekf.P.T)


def test_update_imu_is_the_python_models_update(cfg):
    """One compiled IMU update against H from SensorModels.accelerometer/chain and the dense
    Kalman update."""
    ekf = _moving_filter(cfg, seed=4)
    c_ku = ekf._carry[lay.CARRY_SURGE_INERTIA_COLUMN:lay.CARRY_SURGE_INERTIA_COLUMN + 6]
    c_ku[:] = [0.2, -0.05, 0.01, 0.0, 0.02, -0.03]     # as a model step leaves it
    x0, P0 = ekf.xn.copy(), ekf.P.copy()
    sm, m = ekf.sensors, ekf.model
    j_nu, j_q = m.nu_dot_jacobian(x0[0:6], x0[9:13], ekf.force_n)
    ku, _, dc_dnu, minv_e1 = surge_inertia_terms(m, x0, np.zeros(6))
    j_nu += ku * dc_dnu - ku * minv_e1[:, None] * j_nu[0]     # the cached Jacobian's k_u terms
    j_q -= ku * minv_e1[:, None] * j_q[0]
    h_a, Hx, Hn = sm.accelerometer(x0[:14], ekf.nu_dot)
    Hc = SensorModels.chain(Hx, Hn, j_nu, j_q)
    H = np.zeros((7, lay.ERR_SIZE))
    for i in range(3):
        H[i, 3 + i] = H[i, 13 + i] = 1.0
        H[3 + i, 16 + i] = 1.0
    H[3:6, 0:9] = Hc[:, 0:9]
    H[3:6, 9:12] = Hc[:, 9:13] @ quat_tangent(x0[9:13])
    H[3:6, 12] = Hc[:, 13]
    H[3:6, 19:22] = Hn[:, 0:3]
    H[3:6, 25:28] = Hn[:, 3:6]
    H[3:6, 28:33] = Hn @ ekf._tg_rows.T
    H[3:6, lay.ERR_SURGE_INERTIA] = Hn @ c_ku
    H[6, 12] = 1.0
    h = np.r_[x0[3:6] + x0[14:17], h_a + x0[17:20], x0[13]]
    z = h + np.array([0.001, -0.002, 0.001, 0.02, -0.01, 0.03, 0.05])   # readings within the gate
    gyro, accel, temp = z[0:3].tolist(), z[3:6].tolist(), float(z[6])
    y = z - h
    Rd = ekf.par[lay.PAR_IMU_VAR:lay.PAR_IMU_VAR + 7]
    S = H @ P0 @ H.T + np.diag(Rd)
    K = P0 @ H.T @ np.linalg.inv(S)
    inn = ekf.update_imu(gyro, accel, temp)
    assert inn.accepted
    close(inn.nis, y @ np.linalg.solve(S, y))
    close(ekf.P, P0 - K @ S @ K.T, 1e-12)
    dx = K @ y
    close(ekf.xn[14:], x0[14:] + dx[13:])
    # a clipped accelerometer axis is left out: the rows 0-3, 5, 6
    ekf2 = _moving_filter(cfg, seed=4)
    ekf2._carry[lay.CARRY_SURGE_INERTIA_COLUMN:lay.CARRY_SURGE_INERTIA_COLUMN + 6] = c_ku
    keep = [0, 1, 2, 3, 5, 6]
    Hk = H[keep]
    Sk = Hk @ P0 @ Hk.T + np.diag(Rd[keep])
    inn = ekf2.update_imu(gyro, accel, temp, accel_ok=(True, False, True))
    close(inn.nis, y[keep] @ np.linalg.solve(Sk, y[keep]))
    Kk = P0 @ Hk.T @ np.linalg.inv(Sk)
    close(ekf2.P, P0 - Kk @ Sk @ Kk.T, 1e-12)


def test_retune_reaches_the_kernels(cfg):
    """A retune replaces the parameter vector and keeps the state buffer (ekf/retune.py): the
    kernels then run with the new values on the same arrays."""
    import dataclasses
    from ekf.retune import transfer_derived
    ekf = _moving_filter(cfg)
    x, P = ekf.xn.copy(), ekf.P.copy()
    new = cfg.replace(sensors=dataclasses.replace(cfg.sensors, motionpak=dataclasses.replace(
        cfg.sensors.motionpak, gyro_noise_density_rad_s_sqrt_hz=0.002)))
    changed = transfer_derived(ekf, KambaraEKF(cfg), KambaraEKF(new))
    assert "par" in changed and "_mem" not in changed and "xn" not in changed
    assert np.array_equal(ekf.par, KambaraEKF(new).par)
    assert np.array_equal(ekf.xn, x) and np.array_equal(ekf.P, P)
    assert np.shares_memory(ekf.xn, ekf._mem) and np.shares_memory(ekf.P, ekf._mem)
    assert ekf.par[lay.PAR_GYRO_NOISE] == pytest.approx(0.002 ** 2 * cfg.estimator.process_noise_scale)


def test_the_censored_depth_update_gives_the_state_the_gauge_posterior(cfg):
    """KambaraEKF.update_depth_at_surface (kernels.depth_surface_rows): one linear update whose
    predicted reading then has gauge_posterior's mean and variance, exactly (the depth model is
    linear in the error state, and a moving filter's P correlates it with the attitude)."""
    ekf = _moving_filter(cfg)
    ekf.xn[8] = 0.0
    mu0, s2_0, r_var = depth_gauge.depth_prediction(ekf.par, ekf.xn, ekf._P, ekf._work, 0.0)
    ekf.xn[8] += 0.009 - mu0                      # the state 9 mm under, P's spread ~0.2 m
    mu0, s2_0, r_var = depth_gauge.depth_prediction(ekf.par, ekf.xn, ekf._P, ekf._work, 0.003)
    H = ekf._work[lay.WORK_H:lay.WORK_H + lay.ERR_SIZE].copy()
    m, v = depth_gauge.gauge_posterior(mu0, s2_0, 0.003, r_var)
    P0 = ekf.P.copy()
    inn = ekf.update_depth_at_surface(0.003)
    assert inn.accepted and inn.nis == pytest.approx((0.003 - mu0) ** 2 / (s2_0 + r_var))
    assert float(H @ ekf.P @ H) == pytest.approx(v, rel=1e-9)
    # The mean moved along P H^T by (m - mu0): the linear update's change of H dx
    dx_along = (m - mu0)
    mu1, _, _ = depth_gauge.depth_prediction(ekf.par, ekf.xn, ekf._P, ekf._work, 0.003)
    assert mu1 - mu0 == pytest.approx(dx_along, rel=2e-3)
    assert v < s2_0 and m < mu0 and np.allclose(ekf.P, ekf.P.T) and np.all(np.diag(ekf.P) <= np.diag(P0) + 1e-15)
