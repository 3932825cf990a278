"""Process model (docs/models.md 2): the Coriolis form against docs/models.md's terms, every analytic
Jacobian against central finite differences at random states, the two discretisations."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gateway.contract.config import load_config
from gateway.contract.icd import G
from ekf.dynamics import VehicleModel
from ekf.kernels import model_step
from ekf.kernels.models import surge_inertia_column
from ekf.quat import quat_conj, quat_exp, quat_mult
from ekf.state import IQ, IR, IT, IV, IW, NX, make_state
from geometry import random_geometry

N_STATES = 60
H_FD = 1e-6
RTOL = 1e-6   # |J - J_fd| <= RTOL * (1 + max|J|), elementwise max


def rich_config(cfg, seed=7):
    """The nominal vehicle with full (non-diagonal) added mass and drag, no two linear drags
    alike and an off-axis r_b, so that every coupling term of the model is exercised; every
    thruster's position and direction at random (tests/geometry.py)."""
    cfg = random_geometry(cfg, seed)
    rng = np.random.default_rng(seed)
    a = rng.normal(0, 8.0, (6, 6))
    ma = np.array(cfg.vehicle.added_mass) + (a + a.T) / 2 * 0.5
    ma = ma + np.eye(6) * max(0.0, 1.0 - np.linalg.eigvalsh(ma).min())
    d = rng.normal(0, 20.0, (6, 6))
    dq = np.array(cfg.vehicle.drag_quadratic) + (d + d.T) / 2 * 0.3
    dl = np.array(cfg.vehicle.drag_linear) * rng.uniform(0.5, 1.5, 6) + rng.uniform(0.5, 2.0, 6)
    veh = dataclasses.replace(cfg.vehicle, added_mass=ma, drag_quadratic=dq, drag_linear=dl,
                              inertia_kg_m2=np.array([[14.0, 0.5, -0.3], [0.5, 12.0, 0.2], [-0.3, 0.2, 16.0]]))
    return cfg.replace(vehicle=veh)


def random_states(n, seed=1):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x = make_state(rng.normal(0, 0.6, 3), rng.normal(0, 0.6, 3), rng.normal(0, 5, 3), q, rng.uniform(0, 40))
        u = rng.uniform(-30, 40, 5)
        out.append((x, u))
    return out


def fd_jacobian(fun, x, h=H_FD):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.asarray(fun(x + e)) - np.asarray(fun(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def rel_err(J, J_fd):
    return float(np.max(np.abs(J - J_fd)) / (1.0 + np.max(np.abs(J_fd))))


@pytest.fixture(params=["nominal", "rich"])
def model(request, cfg):
    return VehicleModel(cfg if request.param == "nominal" else rich_config(cfg))


def test_coriolis_and_forces_match_models_md(model):
    """M nu_dot equals docs/models.md's right-hand side written term by term."""
    m, ib, ma, r_b = model.mass_kg, model.inertia_kg_m2, model.added_mass, model.r_b
    for x, u in random_states(20, seed=3):
        v, w, q = x[IV], x[IW], x[IQ]
        nu = x[:6]
        a1 = ma[:3] @ nu
        a2 = ma[3:] @ nu
        c_rb = np.concatenate([m * np.cross(w, v), np.cross(w, ib @ w)])
        c_a = np.concatenate([np.cross(w, a1), np.cross(v, a1) + np.cross(w, a2)])
        drag = np.abs(nu) * (model.D_quad @ nu) + model.D_lin * nu
        from ekf.quat import quat_to_rot
        k = quat_to_rot(q).T @ np.array([0.0, 0.0, 1.0])
        f_b = -model.buoyancy_n * k
        grav = np.concatenate([m * G * k + f_b, np.cross(r_b, f_b)])
        tau = model.tau_thrusters(u)
        rhs = tau - c_rb - c_a - drag + grav
        np.testing.assert_allclose(model.M @ model.nu_dot(nu, q, u), rhs, rtol=1e-12, atol=1e-9)


def test_energy_changes_only_by_the_drag_power(model, cfg):
    """Without thrust the Coriolis terms do no work and g(q) is -grad U, so along the model
    d(T + U)/dt = -nu^T (Diag(|nu|) D nu + D_lin nu); and T of a pure surge is
    (m + A_11) u^2 / 2."""
    for x, _ in random_states(10, seed=5):
        nu = x[:6]
        xdot = model.f(x, np.zeros(5))
        h = 1e-6
        energy = [model.kinetic_energy((x + s * h * xdot)[:6]) + model.potential_energy(x + s * h * xdot) for s in (1, -1)]
        power = -nu @ (np.abs(nu) * (model.D_quad @ nu) + model.D_lin * nu)
        assert (energy[0] - energy[1]) / (2 * h) == pytest.approx(power, rel=1e-6, abs=1e-6)
    surge = VehicleModel(cfg)
    mass = cfg.vehicle.mass_kg + np.asarray(cfg.vehicle.added_mass)[0, 0]
    assert surge.kinetic_energy([0.7, 0, 0, 0, 0, 0]) == pytest.approx(0.5 * mass * 0.49, rel=1e-12)


def test_thruster_geometry_nominal(cfg):
    """Equal horizontal pair: pure surge; differential pair: pure yaw of 2 * 0.55 F."""
    vm = VehicleModel(cfg)
    np.testing.assert_allclose(vm.tau_thrusters([10, 10, 0, 0, 0]), [20, 0, 0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(vm.tau_thrusters([10, -10, 0, 0, 0]), [0, 0, 0, 0, 0, 11.0], atol=1e-12)
    # Vertical trim 0.4 (t3 + t4) = 0.5 t5: no pitch moment.
    np.testing.assert_allclose(vm.tau_thrusters([0, 0, 5, 5, 8]), [0, 0, 18, 0, 0, 0], atol=1e-12)


def test_nu_dot_jacobian_vs_finite_differences(model):
    worst = 0.0
    for x, u in random_states(N_STATES):
        nu, q = x[:6], x[IQ]
        j_nu, j_q = model.nu_dot_jacobian(nu, q, u)
        worst = max(worst, rel_err(j_nu, fd_jacobian(lambda n: model.nu_dot(n, q, u), nu)),
                    rel_err(j_q, fd_jacobian(lambda qq: model.nu_dot(nu, qq, u), q)))
        fd_u = fd_jacobian(lambda uu: model.nu_dot(nu, q, uu), u)
        worst = max(worst, rel_err(model.nu_dot_input_jacobian, fd_u))
    assert worst < RTOL, worst


@pytest.mark.parametrize("seed", [3, 8])
def test_the_surge_inertia_column_is_the_models_derivative_in_m11(seed):
    """surge_inertia_column = d nu_dot / d k_u for M_11 = m + X_udot at (1 + k_u) times:
    central differences of the model built with that surge added mass, for a vehicle with
    full added mass and drag at random states, so the Coriolis and centripetal terms'
    share (the turn's sway force and moments) is checked with the rest."""
    cfg = rich_config(load_config(), seed)
    base = VehicleModel(cfg)

    def with_surge_inertia(k):
        ma = np.array(cfg.vehicle.added_mass)
        ma[0, 0] += k * base.M[0, 0]
        return VehicleModel(cfg.replace(vehicle=dataclasses.replace(cfg.vehicle, added_mass=ma)))

    h = 1e-6
    up, down = with_surge_inertia(h), with_surge_inertia(-h)
    worst, inertia_only = 0.0, math.inf
    for x, u in random_states(12, seed):
        nu, q = x[:6], x[IQ]
        c = np.empty(6)
        u_dot = base.nu_dot(nu, q, u)[0]
        surge_inertia_column(base.par, nu, u_dot, c)
        fd = (up.nu_dot(nu, q, u) - down.nu_dot(nu, q, u)) / (2 * h)
        worst = max(worst, rel_err(c, fd))
        inertia_only = min(inertia_only, rel_err(-base.M[0, 0] * base.M_inv[:, 0] * u_dot, fd))
    assert worst < RTOL, worst
    assert inertia_only > 0.01   # without C(nu) nu's share it would fail: that share is checked


def test_continuous_jacobian_vs_finite_differences(model):
    worst = 0.0
    for x, u in random_states(N_STATES, seed=2):
        worst = max(worst, rel_err(model.jacobian(x, u), fd_jacobian(lambda xx: model.f(xx, u), x)))
    assert worst < RTOL, worst


def test_euler_step_jacobian_is_exact(model):
    """The Euler step's Jacobian (with both normalisations) vs FD of the step itself."""
    worst = 0.0
    for x, u in random_states(N_STATES, seed=4):
        for dt in (0.01, 0.1):
            F = model.step_jacobian(x, u, dt, "euler")
            worst = max(worst, rel_err(F, fd_jacobian(lambda xx: model.step(xx, u, dt, "euler"), x)))
    assert worst < RTOL, worst


def test_step_jacobians_of_a_quaternion_off_unit_length(model):
    """The steps normalise q first: their Jacobians at |q| = 2 (exactly) and 1.3 carry the
    1/|q| of that normalisation (Euler: exact against finite differences)."""
    for x, u in random_states(4, seed=14):
        for q in (np.array([1.0, 1.0, 1.0, 1.0]), 1.3 * x[IQ]):
            xq = x.copy()
            xq[IQ] = q
            F = model.step_jacobian(xq, u, 0.01, "euler")
            assert rel_err(F, fd_jacobian(lambda xx: model.step(xx, u, 0.01, "euler"), xq)) < RTOL


def test_rk4_step_jacobian_taylor_accuracy(model):
    """F = I + A dt + (A dt)^2/2 + (A dt)^3/6 vs FD of the actual RK4 step: max|F - F_fd| over
    max|F_fd - I|. Measured at 10 ms: 4.4e-3 (nominal), 5.7e-3 (rich; up to 1.5e-2 with other
    seeds, where a rate crosses zero inside the step and the off-diagonal drag's derivative
    jumps); at 2 ms: 1.5e-4. The Euler step's Jacobian is exact (above)."""
    errs = {}
    for dt in (0.01, 0.002):
        worst = 0.0
        for x, u in random_states(N_STATES, seed=5):
            F = model.step_jacobian(x, u, dt, "rk4")
            Ffd = fd_jacobian(lambda xx: model.step(xx, u, dt, "rk4"), x)
            worst = max(worst, float(np.max(np.abs(F - Ffd)) / np.max(np.abs(Ffd - np.eye(NX)))))
        errs[dt] = worst
    assert errs[0.01] < 1e-2, errs
    assert errs[0.002] < 5e-4, errs


def test_rk4_step_jacobian_is_the_third_order_series_of_exp_a_dt(model):
    """The documented RK4 Jacobian: F = I + A dt + (A dt)^2/2 + (A dt)^3/6 with A the continuous
    Jacobian at x_k, then the two normalisations of q (input at q_k, output at q_k exp(w dt))."""
    for x, u in random_states(5, seed=15):
        dt = 0.05
        Ah = model.jacobian(x, u) * dt
        F = np.eye(NX) + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6
        q0 = x[IQ]
        F[:, IQ] = F[:, IQ] @ (np.eye(4) - np.outer(q0, q0))
        n = quat_mult(q0, quat_exp(x[IW] * dt))
        F[IQ, :] = (np.eye(4) - np.outer(n, n)) @ F[IQ, :] / np.linalg.norm(n)
        np.testing.assert_allclose(model.step_jacobian(x, u, dt, "rk4"), F, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_step_keeps_unit_quaternion_and_temperature(model, method):
    for x, u in random_states(20, seed=6):
        x = x.copy()
        x[IQ] *= 1.3       # a non-unit input is normalised first
        y = model.step(x, u, 0.05, method)
        assert abs(np.linalg.norm(y[IQ]) - 1.0) < 1e-14
        assert y[IT] == x[IT]


def test_rk4_constant_rate_is_the_quaternion_exponential(cfg):
    """Torque-free spin about a principal axis (no drag, no buoyancy moment, neutral): w stays
    constant and the RK4 attitude is exactly q_k (x) exp(w dt / 2) (quat_exp of w dt)."""
    veh = dataclasses.replace(cfg.vehicle, drag_quadratic=np.zeros((6, 6)), drag_linear=np.zeros(6),
                              centre_of_buoyancy_m=np.zeros(3),
                              displacement_m3=cfg.vehicle.mass_kg / cfg.vehicle.water_density_kg_m3)
    vm = VehicleModel(cfg.replace(vehicle=veh))
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    w = np.array([0.0, 0.0, 1.7])
    x = make_state(w=w, q=q)
    dt = 0.05
    for _ in range(100):
        y = vm.step(x, np.zeros(5), dt)
        np.testing.assert_allclose(y[IW], w, atol=1e-12)
        np.testing.assert_allclose(y[IQ], quat_mult(x[IQ], quat_exp(w * dt)), atol=1e-14)
        x = y


def test_rk4_attitude_is_fourth_order_while_the_rate_turns(cfg):
    """One RK4 step against a tight reference integration of the continuous model (dq/dt =
    1/2 q (x) [0, w], w from the model's dw/dt) at states whose rate turns within the step
    (w x dw/dt != 0, no component of nu near zero, where drag's |nu| kinks): the attitude's
    local error shrinks as dt^5 between 10 and 5 ms. Only the dexp^-1 series to its
    1/12 theta x (theta x w) term gives that; a term less leaves an O(dt^4) local error."""
    from scipy.integrate import solve_ivp
    model = VehicleModel(rich_config(cfg))
    rng = np.random.default_rng(12)
    orders = []
    for _ in range(10):
        q = rng.normal(size=4)
        x = make_state(rng.choice([-1, 1], 3) * rng.uniform(0.3, 1.0, 3), rng.choice([-1, 1], 3) * rng.uniform(1.0, 3.0, 3),
                       rng.normal(0, 5, 3), q / np.linalg.norm(q), 20.0)
        u = rng.uniform(-30, 40, 5)
        err = []
        for dt in (0.01, 0.005):
            ref = solve_ivp(lambda t, y: model.f(y, u), (0.0, dt), x, method="DOP853", rtol=1e-13, atol=1e-15).y[:, -1]
            d = quat_mult(quat_conj(ref[IQ] / np.linalg.norm(ref[IQ])), model.step(x, u, dt, "rk4")[IQ])
            err.append(2.0 * np.linalg.norm(d[1:]))
        orders.append(np.log2(err[0] / err[1]))
    assert min(orders) > 4.85, orders


def test_rk4_attitude_increment_rate_is_dexp_inverse(cfg):
    """The RK4 stage's d(theta)/dt for q = q_k (x) exp(theta) is the one along which the
    attitude turns at the body rate w: q_k exp(theta + e theta_dot) = q_k exp(theta) exp(e w)
    to first order in e (central differences), up to the series' next term, |theta|^4 |w| / 720."""
    model = VehicleModel(rich_config(cfg))
    rng = np.random.default_rng(13)
    for _ in range(20):
        x, u = random_states(1, seed=int(rng.integers(1 << 30)))[0]
        theta = rng.normal(size=3)
        theta *= rng.uniform(0.05, 0.3) / np.linalg.norm(theta)
        w = x[IW]
        k, q = np.empty(12), np.empty(4)
        model_step.rk4_stage(model.par, x[:6].copy(), x[IQ].copy(), theta, False, np.zeros(6), np.zeros(5), q, k)
        theta_dot = k[9:12]
        e = 1e-6
        dq = quat_mult(quat_conj(quat_exp(theta - e * np.asarray(theta_dot))), quat_exp(theta + e * np.asarray(theta_dot)))
        rate = 2.0 * dq[1:] / (2 * e)     # the body rate of exp(theta(t)) (the difference spans 2 e)
        bound = np.linalg.norm(theta) ** 4 * np.linalg.norm(w) / 720 * 2 + 1e-8
        assert np.linalg.norm(rate - w) < bound, (np.linalg.norm(rate - w), bound)


def test_unknown_method_is_a_clear_error(cfg):
    vm = VehicleModel(cfg)
    with pytest.raises(ValueError, match="unknown integration method"):
        vm.step(make_state(), np.zeros(5), 0.01, "midpoint")
    with pytest.raises(ValueError, match="unknown integration method"):
        vm.step_jacobian(make_state(), np.zeros(5), 0.01, "midpoint")


def test_degenerate_quaternion_is_a_clear_error(cfg):
    vm = VehicleModel(cfg)
    # (1e-6 and 1e6 are the bounds of a norm taken as an attitude, themselves outside)
    for q in ([0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0], [1e-6, 0.0, 0.0, 0.0], [1e6, 0.0, 0.0, 0.0]):
        with pytest.raises(ValueError, match="not an attitude"):
            vm.step(make_state(q=q), np.zeros(5), 0.01)
        with pytest.raises(ValueError, match="not an attitude"):
            vm.step_jacobian(make_state(q=q), np.zeros(5), 0.01)


def test_f_layout(cfg):
    """dr/dt = R(q) v and dq/dt = 1/2 q (x) [0, w] in the right slots."""
    vm = VehicleModel(cfg)
    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])   # yaw 0.6 rad
    x = make_state(v=[1.0, 0.0, 0.0], w=[0.0, 0.0, 0.2], q=q)
    d = vm.f(x, np.zeros(5))
    np.testing.assert_allclose(d[IR], [np.cos(0.6), np.sin(0.6), 0.0], atol=1e-12)
    np.testing.assert_allclose(d[IQ], 0.5 * quat_mult(q, np.array([0.0, 0.0, 0.0, 0.2])), atol=1e-15)
    assert d[IT] == 0.0


def test_an_external_force_adds_m_inverse_tau(model):
    """The simulator's tau_ext: M (nu_dot(tau) - nu_dot(0)) = tau."""
    rng = np.random.default_rng(8)
    for x, u in random_states(5, seed=9):
        tau = rng.normal(0, 20.0, 6)
        d = model.nu_dot(x[0:6], x[9:13], u, tau) - model.nu_dot(x[0:6], x[9:13], u)
        assert np.allclose(model.M @ d, tau, rtol=1e-10, atol=1e-9)
