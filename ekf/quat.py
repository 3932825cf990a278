"""Quaternion and rotation helpers. Convention (docs/models.md): q = [w, x, y, z] scalar first,
unit norm, rotating {B} vectors into {I} (NED): v_I = R(q) v_B. Euler angles are Z-Y-X
(yaw psi about Z, then pitch theta about Y, then roll phi about X).
"""
from __future__ import annotations

import numpy as np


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
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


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
    rotvec = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return np.array([1.0, *(0.5 * rotvec)]) / np.sqrt(1.0 + 0.25 * angle * angle)
    axis = rotvec / angle
    return np.array([np.cos(angle / 2), *(np.sin(angle / 2) * axis)])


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
    w, x, y, z = q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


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
    """d(q (x) exp(dtheta)) / d dtheta at 0, 4x3 (= 1/2 L(q)[:, 1:], right perturbation in {B})."""
    w, x, y, z = q
    return 0.5 * np.array([[-x, -y, -z], [w, -z, y], [z, w, -x], [-y, x, w]])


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


def rotate_inverse_jacobian(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """d(R(q)^T v)/dq, 3x4. R(q)^T v = v - 2w (u x v) + 2 u x (u x v)."""
    J = rotate_jacobian(q, v)
    # R^T(q) = R(q*): the u-part keeps its sign in the quadratic term and flips in the w u x v term.
    w = q[0]
    a, b, c = v
    J[:, 0] = -J[:, 0]
    J[:, 1:] += 4 * w * np.array([[0.0, -c, b], [c, 0.0, -a], [-b, a, 0.0]])
    return J


def euler_jacobian(q: np.ndarray) -> np.ndarray:
    """d[roll, pitch, yaw]/dq, 3x4, of euler_from_quat (pitch away from +/-90 deg)."""
    w, x, y, z = q
    a_r, b_r = 2 * (w * x + y * z), 1 - 2 * (x * x + y * y)
    s = 2 * (w * y - z * x)
    a_y, b_y = 2 * (w * z + x * y), 1 - 2 * (y * y + z * z)
    nr, ny = a_r * a_r + b_r * b_r, a_y * a_y + b_y * b_y
    cp = np.sqrt(max(1.0 - s * s, 1e-300))
    # atan2(a, b)' = (b a' - a b') / (a^2 + b^2)
    return np.array([
        [2 * b_r * x / nr, (2 * b_r * w + 4 * a_r * x) / nr, (2 * b_r * z + 4 * a_r * y) / nr, 2 * b_r * y / nr],
        [2 * y / cp, -2 * z / cp, 2 * w / cp, -2 * x / cp],
        [2 * b_y * z / ny, 2 * b_y * y / ny, (2 * b_y * x + 4 * a_y * y) / ny, (2 * b_y * w + 4 * a_y * z) / ny],
    ])


def quat_exp_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """d quat_exp(phi) / d phi, 4x3 (smooth through phi = 0)."""
    phi = np.asarray(rotvec, dtype=float)
    a2 = float(phi @ phi)
    a = np.sqrt(a2)
    if a < 1e-4:  # series: cos(a/2) ~ 1 - a^2/8, sin(a/2)/a ~ 1/2 - a^2/48
        s, ds = 0.5 - a2 / 48.0, -1.0 / 24.0 + a2 / 960.0   # ds = (d s/da) / a
    else:
        s = np.sin(a / 2) / a
        ds = (0.5 * np.cos(a / 2) / a - np.sin(a / 2) / a2) / a
    J = np.empty((4, 3))
    J[0] = -0.5 * s * phi            # d cos(a/2) = -sin(a/2)/2 * phi/a
    J[1:] = s * np.eye(3) + ds * np.outer(phi, phi)
    return J
