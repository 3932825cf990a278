"""ekf/quat.py: the rotation helpers the models, the simulator and the calibration share,
against their definitions (the Hamilton product, R(q) v = q (x) [0, v] (x) q*), on every
branch of the conversions."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ekf.kernels.quaternion import rotate_inverse_jacobian_into
from ekf.quat import (quat_conj, quat_exp, quat_left, quat_log, quat_mult, quat_right, quat_to_rot, rot_to_quat,
                      rotate_jacobian, skew)

rng = np.random.default_rng(17)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _same_rotation(p, q) -> bool:
    return np.allclose(p, q, atol=1e-12) or np.allclose(p, -q, atol=1e-12)


def test_rotation_matrix_rotates_as_the_product():
    for _ in range(20):
        q, v = _unit(rng.normal(size=4)), rng.normal(size=3)
        rotated = quat_mult(quat_mult(q, np.r_[0.0, v]), quat_conj(q))
        assert np.allclose(quat_to_rot(q) @ v, rotated[1:], atol=1e-12) and abs(rotated[0]) < 1e-12


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0.2, -0.1], [0.1, 1, 0.3], [-0.2, 0.1, 1],
                                  [1, 1, 1]])
@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 120.0, 170.0, 180.0])
def test_rot_to_quat_inverts_quat_to_rot_on_every_branch(axis, angle_deg):
    """Shepperd's four branches: trace > 0 (small angles), then the largest diagonal entry
    (x, y, z: angles near 180 deg about each axis)."""
    n, a = _unit(axis), math.radians(angle_deg)
    q = np.r_[math.cos(a / 2), math.sin(a / 2) * n]
    q = q if q[0] >= 0 else -q
    got = rot_to_quat(quat_to_rot(q))
    assert _same_rotation(got, q), (got, q)
    assert got[0] >= 0.0 and np.allclose(quat_to_rot(got), quat_to_rot(q), atol=1e-12)


@pytest.mark.parametrize("order", [(0, 1, 2), (1, 0, 2), (2, 1, 0), (0, 2, 1), (1, 2, 0), (2, 0, 1)])
def test_rot_to_quat_keeps_its_precision_at_180_deg_about_a_nearly_principal_axis(order):
    """Half turns about an axis with two tiny components (1e-6, 3e-7), or with one tiny and
    two nearly equal (either sign, every order): the branch of the largest diagonal entry
    keeps all the digits, where a tiny component's pivot 4 q_i^2 would be ~1e-12."""
    for signs, comps in itertools.product(((1, 1, 1), (1, -1, 1), (-1, 1, -1)),
                                          ([1.0, 1e-6, 3e-7], [1.0, 1e-6, 1.0 - 1e-7], [1.0, 1e-6, 1.0 + 1e-7])):
        axis = np.empty(3)
        axis[list(order)] = np.array(comps) * signs
        q = np.r_[0.0, _unit(axis)]
        got = rot_to_quat(quat_to_rot(q))
        assert _same_rotation(got, q) and np.allclose(got, q if q @ got >= 0 else -q, rtol=0.0, atol=1e-13), (got, q)


def _rotate_inverse_jacobian(q, v):
    J = np.empty((3, 4))
    rotate_inverse_jacobian_into(q, *v, J)
    return J


def test_rotation_jacobians_are_the_derivatives_in_q():
    """d(R(q) v)/dq (ekf/quat.py) and the magnetometer's d(R(q)^T v)/dq (ekf/kernels/quaternion.py;
    R's formula in q's four components, not only unit q) against central differences."""
    h = 1e-6
    for _ in range(10):
        q, v = rng.normal(size=4), rng.normal(size=3)
        for jac, f in ((rotate_jacobian, lambda p: quat_to_rot(p) @ v), (_rotate_inverse_jacobian, lambda p: quat_to_rot(p).T @ v)):
            fd = np.stack([(f(q + h * e) - f(q - h * e)) / (2 * h) for e in np.eye(4)], axis=1)
            assert np.allclose(jac(q, v), fd, rtol=0.0, atol=1e-8)


def test_rot_to_quat_of_the_identity():
    assert rot_to_quat(np.eye(3)).tolist() == [1.0, 0.0, 0.0, 0.0]


def test_exp_and_log_are_inverse():
    for r in [rng.normal(0, 1.0, 3) for _ in range(20)] + [np.array([3e-13, -1e-13, 2e-13]), np.zeros(3)]:
        if np.linalg.norm(r) >= math.pi:
            continue
        q = quat_exp(r)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        assert np.allclose(quat_log(q), r, atol=1e-12)
    # the shorter way round: a quaternion and its negative are the same rotation
    q = quat_exp(np.array([0.0, 0.0, 2.5]))
    assert np.allclose(quat_log(-q), [0.0, 0.0, 2.5], atol=1e-12)


def test_left_and_right_product_matrices():
    for _ in range(10):
        p, q = rng.normal(size=4), rng.normal(size=4)
        assert np.allclose(quat_left(q) @ p, quat_mult(q, p), atol=1e-12)
        assert np.allclose(quat_right(p) @ q, quat_mult(q, p), atol=1e-12)


def test_skew_is_the_cross_product():
    a, b = rng.normal(size=3), rng.normal(size=3)
    assert np.allclose(skew(a) @ b, np.cross(a, b), atol=1e-12)
