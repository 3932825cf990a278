"""The 14-number state of docs/models.md section 1 [3.1] and its index constants.

x = [v(0:3) body m/s, w(3:6) body rad/s, r(6:9) NED m, q(9:13) wxyz {B}->{I}, T(13) degC].

An error-state filter may carry a 13-number error instead, with the attitude as a rotation
vector dtheta in {B} (q = q_hat (x) exp(dtheta)): ``to_error_jacobians`` gives the maps.
"""
from __future__ import annotations

import numpy as np

from ekf.kernels.layout import ERR_TEMPERATURE, ERROR, NOM_TEMPERATURE, NOMINAL, VEHICLE_STATE_SIZE
from ekf.quat import quat_tangent

NX = VEHICLE_STATE_SIZE                 # 14 (ekf/kernels/layout.py NOMINAL's first fields)
IV = NOMINAL.slice("velocity")         # velocity of the centre of mass in {B}, m/s
IW = NOMINAL.slice("rate")             # angular velocity in {B}, rad/s
INU = slice(IV.start, IW.stop)         # nu = [v, w]
IR = NOMINAL.slice("position")         # position of the centre of mass in {I} (NED), m
IQ = NOMINAL.slice("quaternion")       # attitude quaternion, scalar first
IT = NOM_TEMPERATURE                   # sensor package temperature, deg C

# Error state of the 14: [dv, dw, dr, dtheta(3), dT] (the filter's ERROR layout begins so).
VEHICLE_ERROR_SIZE = ERR_TEMPERATURE + 1   # 13
ITH = ERROR.slice("attitude")
IT_E = ERR_TEMPERATURE


def make_state(v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0), r=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0),
               temperature_c: float = 20.0) -> np.ndarray:
    x = np.empty(NX)
    x[IV], x[IW], x[IR], x[IQ], x[IT] = v, w, r, q, temperature_c
    return x


def to_error_jacobians(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G 14x13, G_pinv 13x14, VEHICLE_ERROR_SIZE = 13) at unit q: dx = G de, de = G_pinv dx (first order).

    A 14-state Jacobian J maps to the error state as J G (measurement) and
    G_pinv(q_next) F G(q) (step). G_pinv's attitude block is 2 Xi(q)^T, the left inverse of
    quat_tangent(q) for unit q; it drops the (meaningless) radial component of dq.
    """
    t = quat_tangent(q)
    G = np.zeros((NX, VEHICLE_ERROR_SIZE))
    G[:9, :9] = np.eye(9)
    G[IQ, ITH] = t
    G[IT, IT_E] = 1.0
    Gp = np.zeros((VEHICLE_ERROR_SIZE, NX))
    Gp[:9, :9] = np.eye(9)
    Gp[ITH, IQ] = 4.0 * t.T   # (1/2 Xi)^+ = 2 Xi^T = 4 t^T
    Gp[IT_E, IT] = 1.0
    return G, Gp
