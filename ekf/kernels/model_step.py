"""The process model's RK4 step (ekf/dynamics.py VehicleModel.step, method "rk4"), compiled:
the simulator's truth takes 500 of them a simulated second, and from Python each step was
four nu_dot, four rotation and three exponential calls plus lists of floats (~60 us).

The operations are VehicleModel's, in its order (no fastmath: the same IEEE results as the
Python it replaces, so `kambara sim` writes the same bytes): classical RK4 on (nu, r) with the
attitude increment theta in {B}, q = q_k (x) exp(theta), dtheta/dt = dexp^-1_theta(w) = w +
1/2 theta x w + 1/12 theta x (theta x w) (docs/models.md 2, ekf/dynamics.py's docstring).
"""
from __future__ import annotations

import math

import numpy as np

from ekf.kernels import models
from ekf.kernels import quaternion as kq
from ekf.kernels.layout import jit


@jit
def rk4_stage(par, nu, q0, theta, first, bu, no_force, q, k):
    """One stage at (nu, q0 (x) exp(theta)): k = [dnu/dt + bu, dr/dt = R(q) v, dtheta/dt]
    (12); ``first``: theta = 0 (q = q0, dtheta/dt = w). ``q`` receives the stage's attitude."""
    w0, w1, w2 = nu[3], nu[4], nu[5]
    if first:
        for i in range(4):
            q[i] = q0[i]
        k[9], k[10], k[11] = w0, w1, w2
    else:
        q[0], q[1], q[2], q[3] = kq.times_exp(q0, theta[0], theta[1], theta[2])
        t0, t1, t2 = theta[0], theta[1], theta[2]
        a0, a1, a2 = t1 * w2 - t2 * w1, t2 * w0 - t0 * w2, t0 * w1 - t1 * w0          # theta x w
        b0, b1, b2 = t1 * a2 - t2 * a1, t2 * a0 - t0 * a2, t0 * a1 - t1 * a0          # theta x (theta x w)
        k[9], k[10], k[11] = w0 + 0.5 * a0 + b0 / 12.0, w1 + 0.5 * a1 + b1 / 12.0, w2 + 0.5 * a2 + b2 / 12.0
    nd = np.empty(6)
    models.nu_dot(par, nu, q, no_force, nd)
    for i in range(6):
        k[i] = nd[i] + bu[i]
    r = kq.rotation_matrix(q)
    a, b, c = nu[0], nu[1], nu[2]
    k[6] = r[0] * a + r[1] * b + r[2] * c
    k[7] = r[3] * a + r[4] * b + r[5] * c
    k[8] = r[6] * a + r[7] * b + r[8] * c


@jit
def rk4_step(par, n0, r0, q0, bu, dt, out):
    """out[:13] = [nu, r, q] after one RK4 step of dt from nu n0 (6), position r0 (3) and the unit
    attitude q0 (4), with bu = M^-1 (B_thr u + tau_ext) (6) held over the step."""
    h2, s6 = 0.5 * dt, dt / 6.0
    no_force = np.zeros(5)
    ks = np.empty((4, 12))
    nu, th, q = np.empty(6), np.zeros(3), np.empty(4)
    for s in range(4):
        h = 0.0 if s == 0 else (dt if s == 3 else h2)
        if s > 0:
            for i in range(6):
                nu[i] = n0[i] + h * ks[s - 1, i]
            for i in range(3):
                th[i] = h * ks[s - 1, 9 + i]
        else:
            for i in range(6):
                nu[i] = n0[i]
        rk4_stage(par, nu, q0, th, s == 0, bu, no_force, q, ks[s])
    for i in range(6):
        out[i] = n0[i] + s6 * (ks[0, i] + 2.0 * (ks[1, i] + ks[2, i]) + ks[3, i])
    for i in range(3):
        out[6 + i] = r0[i] + s6 * (ks[0, 6 + i] + 2.0 * (ks[1, 6 + i] + ks[2, 6 + i]) + ks[3, 6 + i])
        th[i] = s6 * (ks[0, 9 + i] + 2.0 * (ks[1, 9 + i] + ks[2, 9 + i]) + ks[3, 9 + i])
    qw, qx, qy, qz = kq.times_exp(q0, th[0], th[1], th[2])
    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    out[9], out[10], out[11], out[12] = qw / nq, qx / nq, qy / nq, qz / nq
