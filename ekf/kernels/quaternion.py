"""Quaternion and rotation kernels on plain floats (q = [w, x, y, z], {B} to NED, docs/models.md 1):
the single implementation ekf/quat.py's Python functions call.
"""
from __future__ import annotations

import math

from numba import types as nt

from ekf.kernels.layout import jit, typed

_M, _F, _I = nt.float64[:, ::1], nt.float64, nt.int64


@jit
def rotation_matrix(q):
    """R(q) as 9 floats, row major ({B} to NED; ekf.quat.quat_to_rot)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@jit
def times_exp_normalised(q, r0, r1, r2):
    """q <- q (x) exp(r) in place (exp of a rotation vector, ekf.quat.quat_exp), renormalised
    with a non-negative scalar part."""
    a = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if a < 1e-9:
        c, s = 1.0, 0.5
    else:
        c, s = math.cos(0.5 * a), math.sin(0.5 * a) / a
    bw, bx, by, bz = c, s * r0, s * r1, s * r2
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    w = qw * bw - qx * bx - qy * by - qz * bz
    x = qw * bx + qx * bw + qy * bz - qz * by
    y = qw * by - qx * bz + qy * bw + qz * bx
    z = qw * bz + qx * by - qy * bx + qz * bw
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    q[0], q[1], q[2], q[3] = w * n, x * n, y * n, z * n


@jit
def tangent_row(h0, h1, h2, h3, q):
    """[h0 h1 h2 h3] Xi(q), Xi = d(q (x) exp(dtheta))/d dtheta at 0 (ekf.quat.quat_tangent):
    a q-row of a Jacobian as a dtheta-row."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (0.5 * (-h0 * x + h1 * w + h2 * z - h3 * y),
            0.5 * (-h0 * y - h1 * z + h2 * w + h3 * x),
            0.5 * (-h0 * z + h1 * y - h2 * x + h3 * w))


@typed(nt.void(_M, _I, _I, _F, _F, _F, _F))
def skew_into(M, r0, c0, a0, a1, a2, s):
    """M[r0:r0+3, c0:c0+3] = s S(a) off the diagonal (S(a) b = a x b; the diagonal is left)."""
    M[r0, c0 + 1] = -s * a2
    M[r0, c0 + 2] = s * a1
    M[r0 + 1, c0] = s * a2
    M[r0 + 1, c0 + 2] = -s * a0
    M[r0 + 2, c0] = -s * a1
    M[r0 + 2, c0 + 1] = s * a0


@jit
def wrap_pi(a):
    """Angle wrapped to [-pi, pi) (ekf.sensors.wrap_pi; Python's float modulo)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
