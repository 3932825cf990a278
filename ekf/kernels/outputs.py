"""What the filter reports, compiled: the Euler angles and their sds, and the health check.
"""
from __future__ import annotations

import math

from ekf.kernels.layout import ERR_ATTITUDE, NOM_QUATERNION, jit
from ekf.kernels.quaternion import tangent_row

_DEG = 180.0 / math.pi
HEALTH_OK, HEALTH_STATE, HEALTH_COVARIANCE, HEALTH_NOT_PD, HEALTH_QUATERNION = range(5)


@jit
def euler_deg(xn):
    """Z-Y-X Euler angles (roll, pitch, yaw) of q in degrees, yaw 0..360 (ekf.quat.euler_from_quat)."""
    w, x, y, z = xn[NOM_QUATERNION], xn[NOM_QUATERNION + 1], xn[NOM_QUATERNION + 2], xn[NOM_QUATERNION + 3]
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll * _DEG, pitch * _DEG, (yaw * _DEG) % 360.0


@jit
def euler_deg_and_sd(xn, P, out):
    """out = [roll, pitch, yaw (deg, yaw 0..360), their sds (deg)]: the sds are the diagonal of
    J P_theta J^T, J = d(roll, pitch, yaw)/dq Xi(q) (ekf.quat.euler_jacobian, quat_tangent)."""
    out[0], out[1], out[2] = euler_deg(xn)
    w, x, y, z = xn[NOM_QUATERNION], xn[NOM_QUATERNION + 1], xn[NOM_QUATERNION + 2], xn[NOM_QUATERNION + 3]
    a_r, b_r = 2 * (w * x + y * z), 1 - 2 * (x * x + y * y)
    s = 2 * (w * y - z * x)
    a_y, b_y = 2 * (w * z + x * y), 1 - 2 * (y * y + z * z)
    nr, ny = a_r * a_r + b_r * b_r, a_y * a_y + b_y * b_y
    cp = math.sqrt(max(1.0 - s * s, 1e-300))
    # atan2(a, b)' = (b a' - a b') / (a^2 + b^2)
    E = ((2 * b_r * x / nr, (2 * b_r * w + 4 * a_r * x) / nr, (2 * b_r * z + 4 * a_r * y) / nr, 2 * b_r * y / nr),
         (2 * y / cp, -2 * z / cp, 2 * w / cp, -2 * x / cp),
         (2 * b_y * z / ny, 2 * b_y * y / ny, (2 * b_y * x + 4 * a_y * y) / ny, (2 * b_y * w + 4 * a_y * z) / ny))
    for i in range(3):
        J = tangent_row(E[i][0], E[i][1], E[i][2], E[i][3], xn[NOM_QUATERNION:NOM_QUATERNION + 4])
        c = 0.0
        for j in range(3):
            for k in range(3):
                c += J[j] * P[ERR_ATTITUDE + j, ERR_ATTITUDE + k] * J[k]
        out[3 + i] = math.sqrt(max(c, 0.0)) * _DEG


@jit
def health(xn, P):
    """HEALTH_OK if the state and covariance are finite, the covariance's diagonal positive and q
    unit; else the first failure (HEALTH_*)."""
    for i in range(xn.shape[0]):
        if not math.isfinite(xn[i]):
            return HEALTH_STATE
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            if not math.isfinite(P[i, j]):
                return HEALTH_COVARIANCE
    for i in range(n):
        if P[i, i] <= 0.0:
            return HEALTH_NOT_PD
    qq = 0.0
    for i in range(4):
        qq += xn[NOM_QUATERNION + i] * xn[NOM_QUATERNION + i]
    if abs(qq - 1.0) > 1e-6:
        return HEALTH_QUATERNION
    return HEALTH_OK
