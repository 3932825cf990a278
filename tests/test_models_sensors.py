"""Sensor models (docs/models.md 3): analytic Jacobians against central finite differences at random
states, with a calibration that is far from nominal, and the models' meaning at known poses."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gateway.contract.icd import G
from ekf.dynamics import VehicleModel
from ekf.quat import euler_from_quat, quat_from_euler, quat_mult, quat_to_rot, rot_to_quat
from ekf.kernels.censored_depth import gauge_posterior, log_ndtr
from ekf.sensors import SensorModels, wrap_pi
from ekf.state import IQ, IT, IV, IW, make_state, to_error_jacobians
from geometry import random_geometry

N_STATES = 60
H_FD = 1e-6
RTOL = 1e-6   # max|H - H_fd| <= RTOL * (1 + max|H_fd|)


def rich_config(cfg, seed=11):
    """Every calibration term away from nominal, every lever arm and mounting at random
    (tests/geometry.py: y included), the TCM2 mounted rotated in the enclosure."""
    cfg = random_geometry(cfg, seed)
    rng = np.random.default_rng(seed)
    cal = dataclasses.replace(
        cfg.calibration,
        accel_sensitivity=np.eye(3) + rng.normal(0, 0.03, (3, 3)),
        accel_temp_coeff_m_s2_per_c=rng.normal(0, 0.002, 3),
        accel_bias_m_s2=rng.normal(0, 0.1, 3),
        gyro_sensitivity=np.eye(3) + rng.normal(0, 0.03, (3, 3)),
        gyro_temp_coeff_rad_s_per_c=rng.normal(0, 1e-4, 3),
        gyro_bias_rad_s=rng.normal(0, 0.01, 3),
        depth_bias_m=0.07,
        mag_hard_iron_ut=rng.normal(0, 5.0, 3),
        mag_soft_iron=np.eye(3) + rng.normal(0, 0.05, (3, 3)),
    )
    return cfg.replace(calibration=cal)


def random_states(n, seed=1, max_pitch_deg=75.0):
    """Random states away from the Euler singularity (pitch of {B} and of the module)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        if abs(euler_from_quat(q)[1]) > math.radians(max_pitch_deg):
            continue
        x = make_state(rng.normal(0, 0.6, 3), rng.normal(0, 0.6, 3), rng.normal(0, 5, 3), q, rng.uniform(0, 40))
        nu_dot = rng.normal(0, 0.5, 6)
        out.append((x, nu_dot, rng.uniform(-30, 40, 5)))
    return out


def fd_jacobian(fun, x, h=H_FD, wrap_rows=()):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        d = np.asarray(fun(x + e)) - np.asarray(fun(x - e))
        for r in wrap_rows:
            d[r] = wrap_pi(d[r])
        cols.append(d / (2 * h))
    return np.stack(cols, axis=-1)


def rel_err(J, J_fd):
    return float(np.max(np.abs(J - J_fd)) / (1.0 + np.max(np.abs(J_fd))))


@pytest.fixture(params=["nominal", "rich"])
def models(request, cfg):
    c = cfg if request.param == "nominal" else rich_config(cfg)
    return SensorModels(c), VehicleModel(c)


@pytest.mark.parametrize("name", ["gyro", "temperature", "depth", "tcm2_euler", "magnetometer"])
def test_state_only_jacobians_vs_finite_differences(models, name):
    sm, _ = models
    fun = getattr(sm, name)
    wrap = (0,) if name == "tcm2_euler" else ()
    worst = 0.0
    for x, _, _ in random_states(N_STATES):
        h, H = fun(x)
        assert H.shape == (h.size, 14)
        worst = max(worst, rel_err(H, fd_jacobian(lambda xx: fun(xx)[0], x, wrap_rows=wrap)))
    assert worst < RTOL, (name, worst)


@pytest.mark.parametrize("name", ["accelerometer", "tcm2_inclinometer"])
def test_acceleration_models_jacobians_vs_finite_differences(models, name):
    """Wrt x with nu_dot held, wrt nu_dot, and the chained total with nu_dot from the model."""
    sm, vm = models
    fun = getattr(sm, name)
    worst = 0.0
    for x, nd, u in random_states(N_STATES, seed=2):
        h, Hx, Hn = fun(x, nd)
        assert Hx.shape == (h.size, 14) and Hn.shape == (h.size, 6)
        worst = max(worst, rel_err(Hx, fd_jacobian(lambda xx: fun(xx, nd)[0], x)),
                    rel_err(Hn, fd_jacobian(lambda nn: fun(x, nn)[0], nd)))
        # total derivative through the process model's nu_dot(x, u)
        nd_m = vm.nu_dot(x[:6], x[IQ], u)
        _, Hx, Hn = fun(x, nd_m)
        j_nu, j_q = vm.nu_dot_jacobian(x[:6], x[IQ], u)
        H = sm.chain(Hx, Hn, j_nu, j_q)
        worst = max(worst, rel_err(H, fd_jacobian(lambda xx: fun(xx, vm.nu_dot(xx[:6], xx[IQ], u))[0], x)))
    assert worst < RTOL, (name, worst)


def test_error_state_maps(models):
    """H G is the derivative wrt a rotation vector dtheta in {B}: q = q_hat (x) exp(dtheta)."""
    sm, _ = models
    from ekf.quat import quat_exp
    worst = 0.0
    for x, _, _ in random_states(20, seed=3):
        G_, Gp = to_error_jacobians(x[IQ])
        np.testing.assert_allclose(Gp @ G_, np.eye(13), atol=1e-12)
        _, H = sm.magnetometer(x)

        def at(dth):
            xx = x.copy()
            xx[IQ] = quat_mult(x[IQ], quat_exp(dth))
            return sm.magnetometer(xx)[0]
        worst = max(worst, rel_err((H @ G_)[:, 9:12], fd_jacobian(at, np.zeros(3))))
    assert worst < RTOL


def test_accelerometer_terms_at_known_motion(cfg):
    """Level, yawed, spinning about Z at 1 rad/s with no other motion: the MotionPak at
    r_a = [0.2, 0, -0.3] feels the centripetal -|w|^2 r_a(xy) plus -g on Z."""
    sm = SensorModels(cfg)
    x = make_state(w=[0.0, 0.0, 1.0], q=quat_from_euler(0.0, 0.0, 1.0))
    h, _, _ = sm.accelerometer(x, np.zeros(6))
    np.testing.assert_allclose(h, [-0.2, 0.0, -G], atol=1e-12)
    # surging at 1 m/s and yawing at 0.5 rad/s: w x v = [0, 0.5, 0] (the centripetal term)
    x = make_state(v=[1.0, 0.0, 0.0], w=[0.0, 0.0, 0.5])
    h, _, _ = sm.accelerometer(x, np.zeros(6))
    np.testing.assert_allclose(h, [-0.05, 0.5, -G], atol=1e-12)
    # angular acceleration 2 rad/s^2 in pitch: dw/dt x r_a = [0,2,0] x [0.2,0,-0.3] = [-0.6, 0, -0.4]
    h, _, _ = sm.accelerometer(make_state(), np.array([0, 0, 0, 0, 2.0, 0]))
    np.testing.assert_allclose(h, [-0.6, 0.0, -0.4 - G], atol=1e-12)


def test_accelerometer_and_inclinometer_at_random_geometry(cfg):
    """Both readings of the specific force, at a MotionPak and a TCM2 placed and mounted at
    random (every component off zero), against docs/models.md's formulas written out:
    f(r) = dv/dt + w x v + dw/dt x r + w x (w x r) - g R^T e_z, a_m = S_a f(r_a) + k_a T + b_a,
    f_C = R_BC^T f(r_c), [pitch, roll] = [atan2(fx, hypot(fy, fz)), atan2(-fy, -fz)]."""
    sm = SensorModels(rich_config(cfg, seed=12))
    assert np.all(np.abs(sm.r_a) >= 0.05) and np.all(np.abs(sm.r_c) >= 0.05)

    def f(x, nd, r):
        v, w = x[IV], x[IW]
        return nd[:3] + np.cross(w, v) + np.cross(nd[3:], r) + np.cross(w, np.cross(w, r)) - G * quat_to_rot(x[IQ])[2]

    for x, nd, _ in random_states(10, seed=13):
        a, _, _ = sm.accelerometer(x, nd)
        np.testing.assert_allclose(a, sm.S_a @ f(x, nd, sm.r_a) + sm.k_a * x[IT] + sm.b_a, rtol=0, atol=1e-12)
        fx, fy, fz = sm.R_BC.T @ f(x, nd, sm.r_c)
        inc, _, _ = sm.tcm2_inclinometer(x, nd)
        np.testing.assert_allclose(inc, [math.atan2(fx, math.hypot(fy, fz)), math.atan2(-fy, -fz)], rtol=0, atol=1e-12)


def test_tcm2_euler_angles_and_declination(cfg):
    sm = SensorModels(cfg)
    roll, pitch, yaw = math.radians(10), math.radians(-20), math.radians(5)
    h, _ = sm.tcm2_euler(make_state(q=quat_from_euler(roll, pitch, yaw)))
    # magnetic heading = true - declination (12 deg east), wrapped: 5 - 12 = -7 -> 353 deg
    np.testing.assert_allclose(np.degrees(h), [353.0, -20.0, 10.0], atol=1e-9)
    assert 0.0 <= h[0] < 2 * math.pi


def test_tcm2_euler_uses_the_module_rotation(cfg):
    """Module yawed 90 deg in the enclosure: it reports the module's Euler angles."""
    r_bc = quat_to_rot(quat_from_euler(0.0, 0.0, math.pi / 2))
    tcm2 = dataclasses.replace(cfg.sensors.tcm2, rotation_body_from_module=r_bc)
    sm = SensorModels(cfg.replace(sensors=dataclasses.replace(cfg.sensors, tcm2=tcm2)))
    h, _ = sm.tcm2_euler(make_state(q=quat_from_euler(0.0, 0.0, math.radians(30))))
    np.testing.assert_allclose(np.degrees(h), [30 + 90 - 12, 0.0, 0.0], atol=1e-9)


def test_inclinometer_at_rest_equals_euler_tilt(models):
    """No motion: the compensated inclinometer reads the module's Euler pitch and roll."""
    sm, _ = models
    for x, _, _ in random_states(50, seed=4, max_pitch_deg=60):
        x[:6] = 0.0
        inc, _, _ = sm.tcm2_inclinometer(x, np.zeros(6))
        eul, _ = sm.tcm2_euler(x)
        if abs(eul[1]) > math.radians(60):   # the module's own pitch (rich: rotated mount)
            continue
        np.testing.assert_allclose(inc, eul[1:], atol=1e-12)


def test_inclinometer_under_acceleration(cfg):
    """Level, surging with dv/dt = 1 m/s^2: the module's pitch reads atan2(1, g) bow up."""
    sm = SensorModels(cfg)
    inc, _, _ = sm.tcm2_inclinometer(make_state(), np.array([1.0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(inc, [math.atan2(1.0, G), 0.0], atol=1e-12)


def test_magnetometer_and_heading_agree(cfg):
    """At yaw = declination the field has no {B} y component (magnetic north ahead)."""
    sm = SensorModels(cfg)
    B_I = cfg.site.field_ned_ut
    assert abs(np.linalg.norm(B_I) - 57.0) < 1e-9 and B_I[2] < 0   # inclination -66: up
    x = make_state(q=quat_from_euler(0.0, 0.0, math.radians(cfg.site.declination_deg)))
    b, _ = sm.magnetometer(x)
    np.testing.assert_allclose(b, [57 * math.cos(math.radians(-66)), 0.0, 57 * math.sin(math.radians(-66))],
                               atol=1e-9)
    assert abs(wrap_pi(sm.tcm2_euler(x)[0][0])) < 1e-12


def test_magnetometer_iron(cfg):
    cal = dataclasses.replace(cfg.calibration, mag_hard_iron_ut=np.array([1.0, -2.0, 3.0]),
                              mag_soft_iron=np.diag([1.1, 0.9, 1.0]))
    sm = SensorModels(cfg.replace(calibration=cal))
    q = quat_from_euler(0.3, -0.2, 2.0)
    b, _ = sm.magnetometer(make_state(q=q))
    np.testing.assert_allclose(b, np.diag([1.1, 0.9, 1.0]) @ quat_to_rot(q).T @ cfg.site.field_ned_ut
                               + [1.0, -2.0, 3.0], atol=1e-12)


def test_depth_lever_arm(cfg):
    sm = SensorModels(cfg)
    h, _ = sm.depth(make_state(r=[0, 0, 5.0]))
    assert abs(h[0] - 5.35) < 1e-12             # r_d = [-0.40, 0, 0.35]: transducer below the CoM
    h, _ = sm.depth(make_state(r=[0, 0, 5.0], q=quat_from_euler(0.0, math.radians(30), 0.0)))
    # bow up 30 deg: the aft transducer goes down by 0.40 sin 30 and 0.35 cos 30
    assert abs(h[0] - (5.0 + 0.4 * 0.5 + 0.35 * math.cos(math.radians(30)))) < 1e-12


def test_gyro_and_temperature(cfg):
    rng = np.random.default_rng(0)
    cal = dataclasses.replace(cfg.calibration, gyro_sensitivity=np.eye(3) * 1.01,
                              gyro_temp_coeff_rad_s_per_c=np.array([1e-4, 0, -1e-4]),
                              gyro_bias_rad_s=np.array([0.01, 0.02, 0.03]))
    sm = SensorModels(cfg.replace(calibration=cal))
    w = rng.normal(size=3)
    x = make_state(w=w, temperature_c=25.0)
    np.testing.assert_allclose(sm.gyro(x)[0], 1.01 * w + [0.0125, 0.02, 0.0275], atol=1e-12)
    assert sm.temperature(x)[0].tolist() == [25.0]
    assert sm.temperature(x)[1][0, IT] == 1.0


def test_q_bc_round_trip(cfg):
    sm = SensorModels(rich_config(cfg))
    np.testing.assert_allclose(quat_to_rot(sm.q_BC), sm.R_BC, atol=1e-12)
    np.testing.assert_allclose(rot_to_quat(sm.R_BC), sm.q_BC)


@pytest.mark.parametrize("mu, sd, r", [
    (0.009, 0.286, 0.003),    # crossing the surface with a wide sd (a vehicle coming back in)
    (-0.5, 0.1, 0.0),         # well above the surface: the reading says nothing
    (0.05, 0.003, 0.02),      # just under, narrow: close to the ordinary update
    (0.0, 0.003, -0.01),      # at the surface, a negative reading
    (0.2, 0.2, 0.03),
])
def test_gauge_posterior_is_the_censored_likelihood_times_the_prior(mu, sd, r):
    """ekf/kernels/censored_depth.py gauge_posterior against the posterior integrated on a grid:
    prior N(mu, sd^2) times p(r | h) = N(r; max(h, 0), R)."""
    R = 0.013 ** 2
    h = np.linspace(mu - 12 * sd, mu + 12 * sd, 400001)
    w = np.exp(-0.5 * ((h - mu) / sd) ** 2 - 0.5 * (r - np.maximum(h, 0.0)) ** 2 / R)
    w /= w.sum()
    mean = float((w * h).sum())
    var = float((w * (h - mean) ** 2).sum())
    m, v = gauge_posterior(mu, sd * sd, r, R)
    assert m == pytest.approx(mean, abs=1e-6 + 1e-4 * sd)
    assert v == pytest.approx(var, rel=1e-3)
    assert v <= sd * sd


def test_gauge_posterior_far_below_is_the_ordinary_update():
    mu, s2, r, R = 2.0, 1e-4, 0.01, 0.013 ** 2
    m, v = gauge_posterior(mu, s2, r, R)
    assert m == pytest.approx(mu + s2 / (s2 + R) * (r - mu), rel=1e-12)
    assert v == pytest.approx(s2 * R / (s2 + R), rel=1e-9)


def test_log_ndtr_matches_scipy_into_the_far_tail():
    from scipy.special import log_ndtr as ref
    for x in (-60.0, -38.0, -25.0, -20.5, -19.5, -8.0, -1.0, 0.0, 0.7, 5.0, 12.0):
        assert log_ndtr(x) == pytest.approx(float(ref(x)), rel=1e-9, abs=1e-15), x


def test_specific_force_shapes_and_the_accelerometer_at_nominal_calibration(cfg):
    """specific_force returns f (3), df/dx (3x14), df/dnu_dot (3x6); with a nominal calibration
    the accelerometer reads f at r_a."""
    from ekf.filter import nominal_calibration
    sm = SensorModels(nominal_calibration(random_geometry(cfg, 4)))
    for x, nd, _ in random_states(5, seed=6):
        f, dfx, dfn = sm.specific_force(x, nd, sm.r_a)
        assert f.shape == (3,) and dfx.shape == (3, 14) and dfn.shape == (3, 6)
        h, Hx, Hn = sm.accelerometer(x, nd)
        assert np.array_equal(h, f) and np.array_equal(Hn, dfn)
