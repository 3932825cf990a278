"""Cost per call of the process and sensor models (ekf/dynamics.py, ekf/sensors.py).

    .venv/bin/python bench/bench_models.py

Prints microseconds per call, the ratio against a textbook numpy version of the same model
(np.cross, quat_to_rot, docs/models.md term by term) and how a 100 Hz filter cycle compares with
the 500x replay budget (20 us per 10 ms sample). Figures vary with machine load.
"""
from __future__ import annotations

import timeit

import numpy as np

from gateway.contract.icd import G
from ekf.dynamics import VehicleModel
from ekf.quat import quat_mult, quat_to_rot
from ekf.sensors import SensorModels
from ekf.state import IQ, IV, IW, make_state
from gateway.contract.config import load_config


def textbook_nu_dot(vm, nu, q, u):
    v, w = nu[:3], nu[3:]
    a1, a2 = vm.added_mass[:3] @ nu, vm.added_mass[3:] @ nu
    c = np.concatenate([vm.mass_kg * np.cross(w, v) + np.cross(w, a1),
                        np.cross(w, vm.inertia_kg_m2 @ w) + np.cross(v, a1) + np.cross(w, a2)])
    k = quat_to_rot(q).T @ np.array([0.0, 0.0, 1.0])
    f_b = -vm.buoyancy_n * k
    g = np.concatenate([vm.weight_n * k + f_b, np.cross(vm.r_b, f_b)])
    tau = vm.B_thr @ u - c - np.abs(nu) * (vm.D_quad @ nu) - vm.D_lin * nu + g
    return np.linalg.solve(vm.M, tau)


def textbook_f(vm, x, u):
    out = np.zeros(14)
    out[:6] = textbook_nu_dot(vm, x[:6], x[IQ], u)
    out[6:9] = quat_to_rot(x[IQ]) @ x[IV]
    out[IQ] = 0.5 * quat_mult(x[IQ], np.concatenate([[0.0], x[IW]]))
    return out


def textbook_rk4(vm, x, u, dt):
    k1 = textbook_f(vm, x, u)
    k2 = textbook_f(vm, x + dt / 2 * k1, u)
    k3 = textbook_f(vm, x + dt / 2 * k2, u)
    k4 = textbook_f(vm, x + dt * k3, u)
    y = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    y[IQ] /= np.linalg.norm(y[IQ])
    return y


def textbook_accel(sm, x, nd):
    v, w = x[IV], x[IW]
    f = nd[:3] + np.cross(w, v) + np.cross(nd[3:], sm.r_a) + np.cross(w, np.cross(w, sm.r_a)) \
        - G * quat_to_rot(x[IQ]).T @ np.array([0.0, 0.0, 1.0])
    return sm.S_a @ f + sm.k_a * x[13] + sm.b_a


def us(fn, n=3000):
    fn()
    return min(timeit.repeat(fn, number=n, repeat=3)) / n * 1e6


def main() -> None:
    cfg = load_config()
    vm, sm = VehicleModel(cfg), SensorModels(cfg)
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    x = make_state(rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3), [1.0, 2.0, 3.0], q / np.linalg.norm(q), 20.0)
    u = rng.uniform(0, 20, 5)
    nd = rng.normal(size=6)
    rows = [
        ("nu_dot", lambda: vm.nu_dot(x[:6], x[IQ], u), lambda: textbook_nu_dot(vm, x[:6], x[IQ], u)),
        ("nu_dot_jacobian", lambda: vm.nu_dot_jacobian(x[:6], x[IQ], u), None),
        ("f", lambda: vm.f(x, u), lambda: textbook_f(vm, x, u)),
        ("jacobian (A, 14x14)", lambda: vm.jacobian(x, u), None),
        ("step rk4", lambda: vm.step(x, u, 0.01), lambda: textbook_rk4(vm, x, u, 0.01)),
        ("step euler", lambda: vm.step(x, u, 0.01, "euler"), None),
        ("step_jacobian rk4", lambda: vm.step_jacobian(x, u, 0.01), None),
        ("step_jacobian euler", lambda: vm.step_jacobian(x, u, 0.01, "euler"), None),
        ("accelerometer", lambda: sm.accelerometer(x, nd), lambda: textbook_accel(sm, x, nd)),
        ("gyro", lambda: sm.gyro(x), None),
        ("temperature", lambda: sm.temperature(x), None),
        ("depth", lambda: sm.depth(x), None),
        ("tcm2_euler", lambda: sm.tcm2_euler(x), None),
        ("tcm2_inclinometer", lambda: sm.tcm2_inclinometer(x, nd), None),
        ("magnetometer", lambda: sm.magnetometer(x), None),
    ]
    print(f"{'call':24s} {'us/call':>9s} {'textbook us':>12s} {'speed-up':>9s}")
    cost = {}
    for name, fn, base in rows:
        t = us(fn)
        cost[name] = t
        if base is None:
            print(f"{name:24s} {t:9.2f}")
        else:
            b = us(base)
            print(f"{name:24s} {t:9.2f} {b:12.2f} {b / t:8.1f}x")
    cycle = cost["step rk4"] + cost["step_jacobian rk4"] + cost["accelerometer"] + cost["gyro"] + cost["nu_dot_jacobian"]
    print(f"\nmodel share of one 100 Hz cycle (RK4 step + F + IMU models + nu_dot Jacobian): {cycle:.1f} us "
          f"= {10_000 / cycle:.0f}x real time for the models alone (500x needs <= 20 us per sample)")


if __name__ == "__main__":
    main()
