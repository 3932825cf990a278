"""What the filter reports, compiled: the Euler angles and their sds, and the health check.
"""
from __future__ import annotations

import math

from ekf.kernels.layout import DEG_PER_RAD, ERR_ATTITUDE, NOM_QUATERNION, jit
from ekf.kernels.quaternion import euler_angles, euler_jacobian_rows, tangent_row

HEALTH_OK, HEALTH_STATE, HEALTH_COVARIANCE, HEALTH_NOT_PD, HEALTH_QUATERNION = range(5)


@jit
def euler_rad(xn):
    """Z-Y-X Euler angles (roll, pitch, yaw) of the state's q, rad, yaw in (-pi, pi]."""
    return euler_angles(xn[NOM_QUATERNION:NOM_QUATERNION + 4])


@jit
def euler_deg(xn):
    """euler_rad in degrees, yaw 0..360 (the replay CSV's units)."""
    roll, pitch, yaw = euler_rad(xn)
    return roll * DEG_PER_RAD, pitch * DEG_PER_RAD, (yaw * DEG_PER_RAD) % 360.0


@jit
def euler_and_sd(xn, P, out):
    """out = [roll, pitch, yaw, their sds], rad: the sds are the diagonal of J P_theta J^T,
    J = d(roll, pitch, yaw)/dq Xi(q) (quaternion.euler_jacobian_rows, tangent_row)."""
    q = xn[NOM_QUATERNION:NOM_QUATERNION + 4]
    out[0], out[1], out[2] = euler_angles(q)
    E = euler_jacobian_rows(q)
    for i in range(3):
        J = tangent_row(E[i][0], E[i][1], E[i][2], E[i][3], q)
        c = 0.0
        for j in range(3):
            for k in range(3):
                c += J[j] * P[ERR_ATTITUDE + j, ERR_ATTITUDE + k] * J[k]
        out[3 + i] = math.sqrt(max(c, 0.0))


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
