"""Every Jacobian the filter uses, whole: each predict's transition F and each measurement's H,
every row and every column of the error state, against central differences of the same
compiled step or h(x), at random moving states of a vehicle whose masses, drag, lever arms and
mountings are all drawn at random (y included), with nonzero rates, biases and model errors.

Error state: q = q_hat (x) exp(dtheta), the rest additive (ekf/kernels/updates.py inject).
A predict's F = I + A dt is first order in dt while the step is exact, so both are compared as
A by Richardson's extrapolation over dt and dt / 2, which leaves O(dt^2): the kernel's A
exactly, the finite-difference one to ~1e-6 at dt = 1e-3.
"""
from __future__ import annotations

import numpy as np
import pytest

from ekf.kernels import layout as lay
from ekf.kernels import propagation as prop
from ekf.kernels import updates as upd
from ekf.quat import quat_conj, quat_log, quat_mult
from ekf.sensors import wrap_pi
from test_ekf_kernel_rows import _moving_model_filter, _nu_dot_total, error_step

SEEDS = (51, 52, 53)
H_FD = 1e-6
STEP_FD = 1e-5
DT_S = 1e-3
EW = slice(lay.ERR_RATE, lay.ERR_RATE + 3)
EBG = slice(lay.ERR_GYRO_BIAS, lay.ERR_GYRO_BIAS + 3)
ERR_NAMES = lay.ERROR.columns()


def _minus(x1, x0):
    """The error state that takes x0 to x1."""
    d = np.empty(lay.ERR_SIZE)
    d[:9] = x1[:9] - x0[:9]
    q = slice(lay.NOM_QUATERNION, lay.NOM_QUATERNION + 4)
    d[lay.ERR_ATTITUDE:lay.ERR_ATTITUDE + 3] = quat_log(quat_mult(quat_conj(x0[q]), x1[q]))
    d[lay.ERR_TEMPERATURE] = x1[lay.NOM_TEMPERATURE] - x0[lay.NOM_TEMPERATURE]
    d[lay.ERR_GYRO_BIAS:] = x1[lay.NOM_GYRO_BIAS:] - x0[lay.NOM_GYRO_BIAS:]
    return d


def _with_state(mem0, xn):
    mem = mem0.copy()
    lay.unpack(mem)[0][:] = xn
    return mem


def _fd_columns(fun, xn, h):
    """d fun / d(error state), every column, by central differences; fun returns a vector."""
    return np.stack([(fun(error_step(xn, k, h)) - fun(error_step(xn, k, -h))) / (2 * h) for k in range(lay.ERR_SIZE)], axis=1)


def _assert_close(J, J_fd, atol, what, rows=None):
    bad = np.abs(J - J_fd) > atol * (1.0 + np.abs(J_fd))
    if bad.any():
        names = [(rows[i] if rows else i, ERR_NAMES[j], float(J[i, j]), float(J_fd[i, j])) for i, j in zip(*np.nonzero(bad))]
        pytest.fail(f"{what}: {int(bad.sum())} entries differ (row, column, kernel, finite differences): {names[:8]}")


# ---------------------------------------------------------------------------- predicts

def _kinematic_step(par, gyro, sf):
    def step(mem, dt):
        prop.predict_kinematic_mem(par, mem, dt, *gyro, *sf, 0, False)
        xn, P, F, _, _, _, _ = lay.unpack(mem)
        Fe = F.copy()
        # the kinematic mode's rate is w = w_m - b_g: its rows of P are made -b_g's
        Fe[EW] = -F[EBG]
        return xn, P, Fe
    return step


def _model_step(par, force_n):
    def step(mem, dt):
        # re-linearised at this very state, and the lagged thrust held (command = force)
        lay.unpack(mem)[5][lay.CARRY_JAC_AGE] = par[lay.PAR_JACOBIAN_EVERY]
        prop.predict_model_mem(par, mem, dt, *force_n)
        xn, P, F, _, _, _, _ = lay.unpack(mem)
        return xn, P, F.copy()
    return step


def _richardson(A_of_dt):
    return 2.0 * A_of_dt(DT_S / 2) - A_of_dt(DT_S)


def _check_predict(mem0, step):
    """The step's F (as the kernel applies it to P) against finite differences of its mean."""
    xn0 = lay.unpack(mem0)[0].copy()
    eye = np.eye(lay.ERR_SIZE)

    def a_kernel(dt):
        return (step(mem0.copy(), dt)[2] - eye) / dt

    def a_fd(dt):
        ref = step(mem0.copy(), dt)[0].copy()
        F = _fd_columns(lambda x: _minus(step(_with_state(mem0, x), dt)[0], ref), xn0, STEP_FD)
        return (F - eye) / dt

    _assert_close(_richardson(a_kernel), _richardson(a_fd), 2e-5, "A", ERR_NAMES)
    # and that F is what the covariance goes through: P' = F P F^T + Q, Q from P = 0
    mem_p, mem_0 = mem0.copy(), mem0.copy()
    lay.unpack(mem_0)[1][:] = 0.0
    _, P1, F = step(mem_p, DT_S)
    _, Q, _ = step(mem_0, DT_S)
    P0 = lay.unpack(mem0)[1]
    assert np.allclose(P1 - Q, F @ P0 @ F.T, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_kinematic_transition_is_the_derivative_of_its_step(seed):
    """The IMU-driven step's F, the lever arm's centripetal term w x (w x r_a) with w = w_m - b_g
    included (its b_g columns), against finite differences of the step."""
    f = _moving_model_filter(seed)
    f.enter_kinematic_mode()
    rng = np.random.default_rng(seed)
    gyro = rng.choice([-1.0, 1.0], 3) * rng.uniform(0.4, 1.2, 3)
    sf = rng.normal(0.0, 0.5, 3) + np.array([0.0, 0.0, -9.7])
    assert np.all(np.abs(f.sensors.r_a) >= 0.05)
    _check_predict(f._mem.copy(), _kinematic_step(f.par, gyro, sf))


@pytest.mark.parametrize("seed", SEEDS)
def test_the_model_transition_is_the_derivative_of_its_step(seed):
    """The vehicle-dynamics step's F (the model Jacobian, the thrust gains, d and d_w and their
    decay) against finite differences of the step."""
    f = _moving_model_filter(seed)
    _check_predict(f._mem.copy(), _model_step(f.par, f.force_n.copy()))


# ---------------------------------------------------------------------------- measurements

def _rows_of(mem, m):
    work = lay.unpack(mem)[6]
    return (work[lay.WORK_H:lay.WORK_H + m * lay.ERR_SIZE].reshape(m, lay.ERR_SIZE).copy(),
            work[lay.WORK_Y:lay.WORK_Y + m].copy())


def _imu(f):
    def rows(mem, z):
        xn, _, _, _, _, carry, work = lay.unpack(mem)
        carry[lay.CARRY_NUDOT:lay.CARRY_NUDOT + 6] = _nu_dot_total(f, xn)
        upd.imu_rows(f.par, xn, carry, work, *z, 0b1111111)
    return rows, 7


def _inclinometer(f):
    def rows(mem, z):
        xn, _, _, _, _, carry, work = lay.unpack(mem)
        carry[lay.CARRY_NUDOT:lay.CARRY_NUDOT + 6] = _nu_dot_total(f, xn)
        upd.inclinometer_rows(f.par, xn, carry, work, *z)
    return rows, 2


def _simple(fun, m):
    def rows(mem, z):
        xn, _, _, _, _, carry, work = lay.unpack(mem)
        fun(xn, work, z)
    return rows, m


MEASUREMENTS = {
    "imu": _imu,
    "inclinometer": _inclinometer,
    "depth": lambda f: _simple(lambda xn, work, z: upd.depth_rows(f.par, xn, work, *z), 1),
    "magnetometer": lambda f: _simple(lambda xn, work, z: upd.magnetometer_rows(f.par, xn, work, *z), 3),
    "gravity": lambda f: _simple(lambda xn, work, z: upd.gravity_rows(f.par, xn, work, *z), 3),
    "velocity": lambda f: _simple(lambda xn, work, z: upd.velocity_rows(xn, work, *z, 0.1), 3),
    "zero_rate_kinematic": lambda f: _simple(lambda xn, work, z: upd.zero_rate_rows(xn, work, False, *z, 0.01), 3),
    "zero_rate_model": lambda f: _simple(lambda xn, work, z: upd.zero_rate_rows(xn, work, True, *z, 0.01), 3),
}


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", sorted(MEASUREMENTS))
def test_each_measurement_jacobian_is_the_derivative_of_its_h(name, seed):
    """H of every row against finite differences of h(x) = z - y(x), y the kernel's own
    innovation: the whole error state, so a column left out fails as surely as a wrong one."""
    f = _moving_model_filter(seed)
    f._relinearise()
    rows, m = MEASUREMENTS[name](f)
    mem0 = f._mem.copy()
    xn0 = lay.unpack(mem0)[0].copy()
    z0 = np.zeros(m)
    mem = mem0.copy()
    rows(mem, z0)
    z = -_rows_of(mem, m)[1]               # the prediction at xn0: y = 0 there, no wrap in play

    def h(x):
        mem = _with_state(mem0, x)
        rows(mem, z)
        return z - _rows_of(mem, m)[1]

    mem = mem0.copy()
    rows(mem, z)
    H, y = _rows_of(mem, m)
    assert np.allclose(y, 0.0, atol=1e-9)
    _assert_close(H, _fd_columns(h, xn0, H_FD), 1e-6, name)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_euler_jacobian_is_the_derivative_of_its_h(seed):
    """The update whose rows Python builds: the TCM2's own Euler angles (ekf/sensors.py)."""
    f = _moving_model_filter(seed)
    xn0 = f.xn.copy()
    e0, H14 = f.sensors.tcm2_euler(xn0[:lay.VEHICLE_STATE_SIZE])

    def h(x):   # unwrapped about e0
        return e0 + wrap_pi(f.sensors.tcm2_euler(x[:lay.VEHICLE_STATE_SIZE])[0] - e0)

    _assert_close(f._to_error(H14), _fd_columns(h, xn0, H_FD), 1e-6, "euler")
