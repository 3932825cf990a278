"""Physics of the process model: what the nominal Kambara does when simulated.
Expected values are derived in each test from the configuration, not typed in."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from gateway.contract.icd import G
from ekf.dynamics import VehicleModel
from ekf.quat import euler_from_quat, quat_from_euler
from ekf.sensors import SensorModels
from ekf.state import IQ, IV, IW, make_state


def simulate(vm, x, force_n, dt, n, method="rk4"):
    xs = np.empty((n + 1, x.size))
    xs[0] = x
    u = np.asarray(force_n, dtype=float)
    for i in range(n):
        x = vm.step(x, u, dt, method)
        xs[i + 1] = x
    return xs


def quadratic_root(d_quad, d_lin, force):
    """Speed s >= 0 with d_quad s^2 + d_lin s = force."""
    return (-d_lin + math.sqrt(d_lin * d_lin + 4 * d_quad * force)) / (2 * d_quad)


def neutral(cfg, r_b=None):
    """The vehicle made neutrally buoyant (rho V = m), optionally with another r_b."""
    veh = cfg.vehicle
    kw = {"displacement_m3": veh.mass_kg / veh.water_density_kg_m3}
    if r_b is not None:
        kw["centre_of_buoyancy_m"] = np.asarray(r_b, dtype=float)
    return cfg.replace(vehicle=dataclasses.replace(veh, **kw))


def vertical_trim(vm):
    """t3, t4, t5 forces holding the net buoyancy with no roll or pitch moment."""
    A = vm.B_thr[[2, 3, 4]][:, 2:]                      # heave, roll, pitch rows of t3..t5
    return np.linalg.solve(A, [vm.buoyancy_n - vm.weight_n, 0.0, 0.0])


def test_accelerometer_reads_minus_one_g_at_rest(cfg):
    sm = SensorModels(cfg)
    h, _, _ = sm.accelerometer(make_state(), np.zeros(6))
    np.testing.assert_allclose(h, [0.0, 0.0, -G], rtol=0, atol=1e-9)
    # Neutrally buoyant and at rest the model's own nu_dot is zero, so the chain gives -1 g too.
    vm = VehicleModel(neutral(cfg))
    x = make_state(r=[3.0, -2.0, 5.0])
    nd = vm.nu_dot(x[:6], x[IQ], np.zeros(5))
    assert np.max(np.abs(nd)) < 1e-12
    h, _, _ = SensorModels(neutral(cfg)).accelerometer(x, nd)
    np.testing.assert_allclose(h, [0.0, 0.0, -G], rtol=0, atol=1e-9)


def test_buoyant_vehicle_rises_at_terminal_speed(cfg):
    """rho V > m: thrusters off, it rises (dz/dt < 0) and settles where the net buoyancy
    (rho V - m) g equals the heave drag D_33 w^2 + D_lin3 w."""
    vm = VehicleModel(cfg)
    assert vm.buoyancy_n > vm.weight_n
    dt = 0.02
    xs = simulate(vm, make_state(r=[0, 0, 5.0]), np.zeros(5), dt, 2000)   # 40 s
    dz = np.diff(xs[:, 8]) / dt
    assert np.all(dz < 0)
    w_term = quadratic_root(vm.D_quad[2, 2], vm.D_lin[2], vm.buoyancy_n - vm.weight_n)
    assert abs(-dz[-1] - w_term) / w_term < 0.05
    assert abs(-xs[-1, 2] - w_term) / w_term < 1e-6          # measured: settled to 1e-10
    assert np.max(np.abs(xs[:, [0, 1, 3, 4, 5]])) < 1e-12      # pure heave: nothing else moves


def test_roll_rights_itself_with_the_pendulum_period(cfg):
    """30 deg roll, released: period near 2 pi sqrt((I_xx + A_roll) / (rho g V |r_b|))
    (measured 2.59 s vs 2.59 s), each swing smaller than the last."""
    vm = VehicleModel(cfg)
    dt = 0.005
    xs = simulate(vm, make_state(q=quat_from_euler(math.radians(30), 0.0, 0.0)), np.zeros(5), dt, 2400)
    roll = np.array([euler_from_quat(q)[0] for q in xs[:, IQ]])
    t = np.arange(roll.size) * dt
    i = np.nonzero(roll[:-1] * roll[1:] < 0)[0]
    zero_t = t[i] - roll[i] * dt / (roll[i + 1] - roll[i])
    period = float(np.mean(np.diff(zero_t[::2])))
    expected = 2 * math.pi * math.sqrt((vm.inertia_kg_m2[0, 0] + vm.added_mass[3, 3])
                                       / (vm.buoyancy_n * np.linalg.norm(vm.r_b)))
    assert abs(period - expected) / expected < 0.15, (period, expected)
    peaks = [np.max(np.abs(roll[a:b])) for a, b in zip(i[:-1], i[1:])]
    assert len(peaks) >= 4 and all(p2 < p1 for p1, p2 in zip(peaks, peaks[1:]))
    assert peaks[0] < math.radians(30) and abs(roll[-1]) < math.radians(3)


def test_surge_thrust_settles_where_drag_equals_thrust(cfg):
    """Both horizontal thrusters at 20 N (vertical ones trimming the buoyancy): u settles at
    D_11 u^2 + D_lin1 u = 40 N."""
    vm = VehicleModel(cfg)
    u = np.concatenate([[20.0, 20.0], vertical_trim(vm)])
    xs = simulate(vm, make_state(r=[0, 0, 5.0]), u, 0.02, 1500)   # 30 s
    expected = quadratic_root(vm.D_quad[0, 0], vm.D_lin[0], 40.0)
    assert abs(xs[-1, 0] - expected) / expected < 0.02
    assert np.max(np.abs(xs[:, 1:6])) < 1e-9
    assert abs(xs[-1, 8] - 5.0) < 1e-9                           # trimmed: holds depth


def test_differential_pair_yaws_without_sway(cfg):
    """t1 = +10 N, t2 = -10 N from rest: yaw rate settles at D_66 r^2 + D_lin6 r = 1.1 * 10 N m
    and the vehicle does not sway (measured |v| ~ 1e-18 m/s: from rest, w x a1 and m w x v
    vanish because v = 0). Surging while turning it does skid outward (below)."""
    vm = VehicleModel(cfg)
    u = np.concatenate([[10.0, -10.0], vertical_trim(vm)])
    xs = simulate(vm, make_state(r=[0, 0, 5.0]), u, 0.02, 1500)
    moment = float(vm.tau_thrusters(u)[5])
    assert abs(moment - 11.0) < 1e-9
    r_expected = quadratic_root(vm.D_quad[5, 5], vm.D_lin[5], moment)
    assert abs(xs[-1, 5] - r_expected) / r_expected < 0.01
    assert np.max(np.abs(xs[:, IV])) < 1e-3
    assert np.max(np.abs(xs[:, IV])) < 1e-12                       # measured: exactly zero
    # Untrimmed (rising at the same time): still no sway, w and v parallel to z.
    xs = simulate(vm, make_state(r=[0, 0, 5.0]), [10.0, -10.0, 0, 0, 0], 0.02, 500)
    assert np.max(np.abs(xs[:, :2])) < 1e-12


def test_surging_turn_skids_outward(cfg):
    """25 N / 15 N: the centripetal terms (m w x v and w x a1) can only be balanced by sway
    drag, so the vehicle (no lift, cannot sway) skids to port while turning to starboard.
    Measured steady state: u 0.230 m/s, v -0.247 m/s, r 0.477 rad/s. In steady state the sway
    force balance is (m + A_11) u r = -(D_22 |v| v + D_lin2 v)."""
    vm = VehicleModel(cfg)
    u = np.concatenate([[25.0, 15.0], vertical_trim(vm)])
    x = simulate(vm, make_state(r=[0, 0, 5.0]), u, 0.02, 2000)[-1]
    su, sv, sr = x[0], x[1], x[5]
    assert su > 0 and sr > 0 and sv < 0
    lhs = (vm.mass_kg + vm.added_mass[0, 0]) * su * sr
    assert abs(lhs + vm.D_quad[1, 1] * abs(sv) * sv + vm.D_lin[1] * sv) < 1e-6 * lhs
    np.testing.assert_allclose([su, sv, sr], [0.230, -0.247, 0.477], atol=2e-3)


def test_kinetic_energy_never_increases_without_thrust(cfg):
    """g(q) = 0 (neutral, r_b = 0): 0.5 nu^T M nu falls at every RK4 step from random nu."""
    vm = VehicleModel(neutral(cfg, r_b=[0.0, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    worst = -np.inf
    for _ in range(8):
        q = rng.normal(size=4)
        x = make_state(rng.normal(0, 0.8, 3), rng.normal(0, 0.8, 3), [0, 0, 5.0], q / np.linalg.norm(q))
        e0 = vm.kinetic_energy(x[:6])
        xs = simulate(vm, x, np.zeros(5), 0.01, 400)
        e = np.array([vm.kinetic_energy(s[:6]) for s in xs])
        worst = max(worst, float(np.max(np.diff(e)) / e0))
        assert e[-1] < 0.1 * e0        # quadratic drag: slow ~1/t tail (measured 5 % after 4 s)
    assert worst < 0.0, worst


def test_total_energy_never_increases_without_thrust(cfg):
    """Nominal vehicle (buoyant, r_b above the CoM): kinetic plus potential energy (weight,
    buoyancy at r_b) falls at every RK4 step from random states."""
    vm = VehicleModel(cfg)
    rng = np.random.default_rng(1)
    worst = -np.inf
    for _ in range(8):
        q = rng.normal(size=4)
        x = make_state(rng.normal(0, 0.8, 3), rng.normal(0, 0.8, 3), [0, 0, 5.0], q / np.linalg.norm(q))
        xs = simulate(vm, x, np.zeros(5), 0.01, 400)
        e = np.array([vm.kinetic_energy(s[:6]) + vm.potential_energy(s) for s in xs])
        worst = max(worst, float(np.max(np.diff(e))))
    assert worst < 0.0, worst


def test_quaternion_stays_unit_over_1e5_rk4_steps(cfg):
    """Tumbling under roll, pitch and yaw thrust for 10^5 steps of 10 ms."""
    vm = VehicleModel(cfg)
    x = make_state(w=[0.5, -0.4, 0.8], q=quat_from_euler(0.3, 0.2, 0.1))
    u = np.array([30.0, -30.0, 20.0, -20.0, 15.0])
    worst = 0.0
    step = vm.step
    for k in range(100_000):
        x = step(x, u, 0.01)
        if k % 100 == 0:
            worst = max(worst, abs(math.sqrt(float(x[IQ] @ x[IQ])) - 1.0))
    worst = max(worst, abs(np.linalg.norm(x[IQ]) - 1.0))
    assert worst < 1e-14, worst
    assert np.all(np.isfinite(x)) and np.linalg.norm(x[IW]) > 0.1   # still tumbling, not blown up


def _trajectory(vm, dt, method, duration=2.0):
    x = make_state(v=[0.3, 0.1, -0.05], w=[0.2, -0.1, 0.3], q=quat_from_euler(0.35, -0.1, 0.5))
    return simulate(vm, x, [30.0, 10.0, 5.0, -3.0, 8.0], dt, int(round(duration / dt)), method)[-1]


def test_rk4_is_fourth_order_and_euler_first(cfg):
    """Error at t = 2 s vs an RK4 reference at 0.5 ms, halving dt. Measured orders:
    RK4 3.87-3.93 (dt 0.2 .. 0.025 s), Euler 1.01-1.03 (dt 0.02 .. 0.0025 s)."""
    vm = VehicleModel(cfg)
    ref = _trajectory(vm, 0.0005, "rk4")
    orders = {}
    for method, dts in (("rk4", [0.2, 0.1, 0.05, 0.025]), ("euler", [0.02, 0.01, 0.005, 0.0025])):
        e = [float(np.max(np.abs(_trajectory(vm, dt, method) - ref))) for dt in dts]
        orders[method] = [math.log2(a / b) for a, b in zip(e, e[1:])]
    assert all(3.6 < o < 4.4 for o in orders["rk4"]), orders
    assert all(0.9 < o < 1.1 for o in orders["euler"]), orders
