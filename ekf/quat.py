"""Quaternion and rotation helpers. Convention (docs/models.md): q = [w, x, y, z] scalar first,
unit norm, rotating {B} vectors into {I} (NED): v_I = R(q) v_B. Euler angles are Z-Y-X
(yaw psi about Z, then pitch theta about Y, then roll phi about X).

Where the compiled kernels need a function too (R(q), q (x) exp(r), Xi(q), the Euler angles
and their Jacobian), its one implementation is ekf/kernels/quaternion.py's and
the function here wraps it; the rest are plain numpy, used from Python only.
"""
from __future__ import annotations

import numpy as np

from ekf.kernels import quaternion as kq


def _q(q) -> np.ndarray:
    return np.ascontiguousarray(q, dtype=float)


_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_UNIT_ROWS = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def skew(a: np.ndarray) -> np.ndarray:
    """S(a) with S(a) b = a x b."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def quat_mult(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p (x) q."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ])


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit norm, with the scalar part kept non-negative (one of the two equal quaternions)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """R(q): rotates {B} vectors into {I}."""
    return np.array(kq.rotation_matrix(_q(q))).reshape(3, 3)


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Inverse of quat_to_rot (Shepperd's method, numerically safe for every rotation)."""
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """exp of a rotation vector phi (rad): [cos(|phi|/2), sin(|phi|/2) phi/|phi|]."""
    r0, r1, r2 = (float(c) for c in rotvec)
    return np.array(kq.times_exp(_IDENTITY, r0, r1, r2))


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion, the shorter way round."""
    q = quat_normalize(q)
    v = q[1:]
    s = np.linalg.norm(v)
    if s < 1e-12:
        return 2.0 * v
    return 2.0 * np.arctan2(s, q[0]) * v / s


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """q for Z-Y-X Euler angles (rad): q = q_z(yaw) (x) q_y(pitch) (x) q_x(roll)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    ])


def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] (rad) of q, Z-Y-X; yaw in (-pi, pi]."""
    return np.array(kq.euler_angles(_q(q)))


# ---------------------------------------------------------------- derivative helpers
# Jacobians with respect to the four raw quaternion components, of the formulas as written
# (quat_to_rot, euler_from_quat): tests compare them with finite differences of those
# functions. For a 3-parameter attitude error q = q_hat (x) exp(dtheta) use
# quat_tangent(q_hat) (dq/ddtheta) to map them.

def quat_left(q: np.ndarray) -> np.ndarray:
    """L(q), 4x4: q (x) p = L(q) p."""
    w, x, y, z = q
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def quat_right(p: np.ndarray) -> np.ndarray:
    """Rt(p), 4x4: q (x) p = Rt(p) q."""
    w, x, y, z = p
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def quat_tangent(q: np.ndarray) -> np.ndarray:
    """d(q (x) exp(dtheta)) / d dtheta at 0, 4x3 (= 1/2 L(q)[:, 1:], right perturbation in {B}):
    its rows are kq.tangent_row of the unit rows."""
    q = _q(q)
    return np.array([kq.tangent_row(*e, q) for e in _UNIT_ROWS])


def rotate_jacobian(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """d(R(q) v)/dq, 3x4. R(q) v = v + 2w (u x v) + 2 u x (u x v), u = q[1:]."""
    w, x, y, z = q
    a, b, c = v
    cx, cy, cz = y * c - z * b, z * a - x * c, x * b - y * a    # u x v
    d = x * a + y * b + z * c                                     # u . v
    # d/du [2w u x v] = -2w S(v);  d/du [2 u x (u x v)] = 2 (u v^T + (u.v) I - 2 v u^T)
    return np.array([
        [2 * cx, 2 * (x * a + d - 2 * a * x), 2 * (w * c + x * b - 2 * a * y), 2 * (-w * b + x * c - 2 * a * z)],
        [2 * cy, 2 * (-w * c + y * a - 2 * b * x), 2 * (y * b + d - 2 * b * y), 2 * (w * a + y * c - 2 * b * z)],
        [2 * cz, 2 * (w * b + z * a - 2 * c * x), 2 * (-w * a + z * b - 2 * c * y), 2 * (z * c + d - 2 * c * z)],
    ])


def euler_jacobian(q: np.ndarray) -> np.ndarray:
    """d[roll, pitch, yaw]/dq, 3x4, of euler_from_quat (pitch away from +/-90 deg)."""
    return np.array(kq.euler_jacobian_rows(_q(q)))
