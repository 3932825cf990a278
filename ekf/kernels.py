"""Compiled (numba) kernels of the Kambara EKF's 100 Hz path: the process and sensor models
of ekf/dynamics.py and ekf/sensors.py, the two predicts and the measurement updates of
ekf/filter.py, on plain numpy arrays so that other numba code can call them too.

The Python classes VehicleModel and SensorModels stay the reference (the simulator and the
Jacobian tests use them); tests/test_ekf_kernels.py checks every model function here
against them at random states. KambaraEKF (ekf/filter.py) keeps the filter's bookkeeping
(modes, filterpy attributes, Innovation records) and makes one call per predict and one per
update: from Python a call costs ~0.3 us plus ~0.05 us per array argument, so it passes its
arrays as views of one buffer (``mem``, the ``M_*`` layout; the ``*_mem`` entries and
``update`` unpack it).

Arrays (all float64, C order):

- ``par``: the parameters, one vector (the ``P_*`` offsets), filled once from the
  configuration by :func:`pack_model_and_sensors` and KambaraEKF.
- ``xn`` (NN = 43): the nominal state [v, w, r, q, T, b_g, b_a, d, b_m, d_w, g_1..5, z_0, e_si, z_tilt]
  (``X_*`` offsets); ``P`` (NE x NE): the covariance of the error state
  [dv, dw, dr, dtheta, dT, db_g, db_a, dd, db_m, dd_w, dg, dz_0, de_si, dz_tilt] (``E_*`` offsets).
- ``F`` (NE x NE): the step's transition matrix; ``A`` (NE x NE): the mode's continuous error
  dynamics (their constant entries set once by the filter, the rest written here).
- ``ms``: the model-mode state between steps (``MS_*``): thruster forces after the lag, the
  process model's dnu/dt, the thrust-gain rows, the cached model Jacobian and its age, the
  model-error spreads.
- ``work``: scratch and the last update's H, y, R, S, its Cholesky factor and L^-1 H P
  (``W_*``), from which KambaraEKF gives filterpy's y, S, SI and K.

Covariance shortcuts (the same numbers as the dense products, up to the order of summation):
F is the identity but for its first NDYN rows (v, w, r, theta) and a few diagonal entries,
so F P F^T costs ~6k multiply-adds instead of two dense 42x42 products (148k); H P runs over
H's non-zeros; P is kept exactly symmetric (upper triangle computed, then mirrored). No
fastmath: IEEE results, reproducible, and as close to the numpy code as reassociation allows.

Cold start: numba links every callee into each entry compiled and LLVM inlines it at each
call, so the entries are few (fuse has one call site, in ``update``, where its row count is
not a constant) and helpers that get constant int arguments have one explicit signature
(``typed``: numba would compile one per constant). All constants the kernels use
live in this file (numba freezes globals at compile time; its cache is keyed on this file
only); g comes in ``par``.
"""
from __future__ import annotations

import math

import numba
import numpy as np
from numba import types as nt

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)

jit = numba.njit(cache=True)


def typed(sig):
    """jit with one explicit signature: for helpers that kernels call with constant ints,
    which numba would otherwise compile once per constant (Literal[int] types)."""
    return numba.njit(sig, cache=True)


_V, _M, _F, _I = nt.float64[::1], nt.float64[:, ::1], nt.float64, nt.int64

# ---------------------------------------------------------------- state layouts
# Nominal state: the 14 of ekf/state.py, then the filter's additions (ekf/filter.py docstring).
X_V, X_W, X_R, X_Q, X_T = 0, 3, 6, 9, 13
X_BG, X_BA, X_D, X_BM, X_DW, X_TG, X_Z0, X_SI, X_TZ = 14, 17, 20, 23, 26, 29, 34, 35, 41
NN = 43
# Error state: q's four numbers are a rotation vector dtheta in {B} (q = q_hat (x) exp(dtheta)).
E_V, E_W, E_R, E_TH, E_T = 0, 3, 6, 9, 12
E_BG, E_BA, E_D, E_BM, E_DW, E_TG, E_Z0, E_SI, E_TZ = 13, 16, 19, 22, 25, 28, 33, 34, 40
NE = 42
NDYN = 12    # error states whose rows of F are not diagonal (v, w, r, theta)
N_IMU = 7    # gyro (3), accelerometer (3), temperature: the largest measurement


class _Layout:
    """Consecutive offsets in a flat vector (module constants: numba compiles them in)."""

    def __init__(self):
        self.size = 0

    def __call__(self, n: int = 1) -> int:
        i = self.size
        self.size += n
        return i


# ---------------------------------------------------------------- parameter vector
_p = _Layout()
# Vehicle model (VehicleModel, MODELS.md 2), matrices row major.
P_G = _p()               # g, m/s^2
P_M = _p(36)             # M = M_RB + M_A [3.3]
P_MINV = _p(36)          # M^-1
P_MINV_B = _p(30)        # M^-1 B_thr, 6x5
P_B_THR = _p(30)         # B_thr, 6x5: tau_thr = B_thr F (ICD 1)
P_D_QUAD = _p(36)        # D: D(nu) nu = Diag(|nu|) D nu [3.4]
P_D_LIN = _p(6)          # D_lin (diagonal)
P_NET_W = _p()           # m g - rho g V
P_BUOY = _p()            # rho g V
P_R_B = _p(3)            # centre of buoyancy, m
P_G_K = _p(18)           # g(q) = G_k k, k = R^T e_z [3.5, 3.6], 6x3
P_JQ_MAP = _p(96)        # d nu_dot/dq = (JQ_MAP q) as 6x4; JQ_MAP is 24x4
# Sensor models (SensorModels, MODELS.md 3).
P_S_A = _p(9)            # accelerometer sensitivity S_a [4.1]
P_K_A = _p(3)            # accelerometer temperature coefficient k_a
P_B_A = _p(3)            # accelerometer bias b_a
P_R_A = _p(3)            # MotionPak lever arm r_a, m
P_R_D = _p(3)            # depth transducer position r_d, m
P_B_D = _p()             # depth bias b_d, m
P_R_C = _p(3)            # TCM2 position r_c, m
P_R_BC = _p(9)           # R_BC: TCM2 module axes to {B}
P_FIELD = _p(3)          # site field B_I, NED, uT
P_SOFT = _p(9)           # soft iron (3x3)
P_HARD = _p(3)           # hard iron, uT
# Filter (KambaraEKF): noises, time constants, gates.
P_QC_MODEL = _p(NE)      # continuous process-noise diagonal, model mode (per second)
P_QC_KIN = _p(NE)        # the same, kinematic mode
P_Q_GYRO = _p()          # gyro white-noise density^2
P_Q_ACCEL = _p()         # accelerometer white-noise density^2
P_Q_CLIP = _p()          # clipped-rate variance
P_CLIP_EXCESS = _p()     # expected rate beyond a clipped gyro axis's bound, rad/s
P_GYRO_SCALE_VAR = _p()  # gyro scale sd^2 (rate-proportional attitude noise)
P_ACCEL_TURN_VAR = _p()  # (accelerometer scale/misalignment sd g)^2: b_a's rate-proportional walk
P_R_GYRO_SAMPLE = _p()   # kinematic mode: w's white part over one sample
P_TAU_D = _p()           # model acceleration error correlation time, s
P_TAU_DW = _p()          # model angular acceleration error correlation time, s
P_SD_D2 = _p()           # d's floor variance
P_SD_DW2 = _p()          # d_w's floor variance
P_REL_MODEL = _p()       # model relative error (force-scaled spread of d, d_w)
P_JAC_EVERY = _p()       # re-linearise the model every this many steps
P_TAU_THR = _p()         # thruster time constant, s
P_R_IMU = _p(N_IMU)      # R of one conversion (gyro, accelerometer, temperature)
P_R_TEMP = _p()          # temperature reading variance (kinematic mode's scalar update)
P_R_DEPTH = _p()         # depth reading variance
P_R_MAG = _p()           # magnetometer variance per axis
P_R_TILT = _p()          # inclinometer variance per angle
P_IMU_GATE_SCALE = _p()  # the IMU update's gate is this times the chi-square gate
P_GRAVITY_SD = _p()      # kinematic mode: the accelerometer as gravity reference, sd floor m/s^2
P_GRAVITY_DYN = _p()     # ... its sd also grows by this times the estimated non-gravity acceleration
P_GATE = _p(N_IMU)       # chi2.ppf(gate_probability, m), m = 1..7
N_PAR = _p.size

# ---------------------------------------------------------------- model-mode state
_s = _Layout()
MS_FORCE = _s(5)         # thruster forces after the first-order lag, N
MS_NUDOT = _s(6)         # dnu/dt of the process model at the current state
MS_TG = _s(30)           # d nu_dot / d g_i at the current thrust, as 5 rows of 6
MS_JNU = _s(36)          # cached d nu_dot / d nu (6x6)
MS_JQ = _s(24)           # cached d nu_dot / d q (6x4)
MS_SD_D2 = _s(3)         # d's variance per axis (force-scaled)
MS_SD_DW2 = _s(3)        # d_w's variance per axis
MS_AGE = _s()            # steps since the last re-linearisation; inf: none yet
MS_CLIP_RUN = _s(3)      # kinematic steps in a row each gyro axis has been clipped
MS_LAST_M = _s()         # rows of the last update (0: none yet), for filterpy's y, S, K
MS_LAST_FUSED = _s()     # and whether it was fused (0/1)
N_MS = _s.size

# ---------------------------------------------------------------- work array
_w = _Layout()
W_B = _w(NDYN * NE)      # F_a P, the predict's non-diagonal rows
W_H = _w(N_IMU * NE)     # H (m x NE)
W_Y = _w(N_IMU)          # innovation y
W_R = _w(N_IMU)          # diagonal of R
W_S = _w(N_IMU * N_IMU)  # S = H P H^T + R (m x m)
W_L = _w(N_IMU * N_IMU)  # its Cholesky factor, S = L L^T (lower)
W_Z = _w(N_IMU)          # L^-1 y (nis = |L^-1 y|^2)
W_W = _w(N_IMU * NE)     # H P, then L^-1 H P (m x NE): K = W^T L^-1, K S K^T = W^T W
W_DX = _w(NE)            # the error-state correction K y
W_HX = _w(3 * 14)        # a sensor model's d h / d x (rows x 14)
W_HN = _w(3 * 6)         # its d h / d nu_dot (rows x 6)
W_H14 = _w(3 * 14)       # chained / 14-state Jacobian
W_HM = _w(3)             # the model's predicted reading
N_WORK = _w.size

# ---------------------------------------------------------------- one buffer for Python
# A call from Python costs ~0.05 us per array argument and runs several times a conversion,
# so KambaraEKF keeps its arrays as views of one buffer and calls the *_mem entries.
_b = _Layout()
M_XN = _b(NN)
M_P = _b(NE * NE)
M_F = _b(NE * NE)
M_A_MODEL = _b(NE * NE)
M_A_KIN = _b(NE * NE)
M_MS = _b(N_MS)
M_WORK = _b(N_WORK)
N_MEM = _b.size


def pack_model_and_sensors(par: np.ndarray, model, sensors, g: float) -> None:
    """The model and sensor sections of ``par`` from the Python reference objects
    (ekf.dynamics.VehicleModel, ekf.sensors.SensorModels): the same numbers, flattened."""
    par[P_G] = g
    for off, a in ((P_M, model.M), (P_MINV, model.M_inv), (P_MINV_B, model.nu_dot_input_jacobian), (P_B_THR, model.B_thr),
                   (P_D_QUAD, model.D_quad), (P_D_LIN, model.D_lin), (P_R_B, model.r_b), (P_G_K, model.G_k),
                   (P_JQ_MAP, model.nu_dot_q_map),
                   (P_S_A, sensors.S_a), (P_K_A, sensors.k_a), (P_B_A, sensors.b_a), (P_R_A, sensors.r_a),
                   (P_R_D, sensors.r_d), (P_R_C, sensors.r_c), (P_R_BC, sensors.R_BC),
                   (P_FIELD, sensors.field_ned_ut), (P_SOFT, sensors.soft_iron), (P_HARD, sensors.hard_iron_ut)):
        a = np.asarray(a, dtype=float).ravel()
        par[off:off + a.size] = a
    par[P_NET_W] = model.weight_n - model.buoyancy_n
    par[P_BUOY] = model.buoyancy_n
    par[P_B_D] = sensors.b_d


# ---------------------------------------------------------------- small helpers

@jit
def unpack(mem):
    """(xn, P, F, A_model, A_kin, ms, work): the views of the buffer (M_* layout)."""
    return (mem[M_XN:M_XN + NN], mem[M_P:M_P + NE * NE].reshape((NE, NE)),
            mem[M_F:M_F + NE * NE].reshape((NE, NE)), mem[M_A_MODEL:M_A_MODEL + NE * NE].reshape((NE, NE)),
            mem[M_A_KIN:M_A_KIN + NE * NE].reshape((NE, NE)), mem[M_MS:M_MS + N_MS], mem[M_WORK:M_WORK + N_WORK])



@jit
def rot(q):
    """R(q) as 9 floats, row major ({B} to NED; ekf.quat.quat_to_rot)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@jit
def qmul_exp(q, r0, r1, r2):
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


# ---------------------------------------------------------------- process model (VehicleModel)

@jit
def _momentum_and_drag(par, nu, p, d):
    """p = M nu (the Kirchhoff momenta) and d = D nu (the quadratic drag's row sums before
    Diag(|nu|)): what nu_dot and its Jacobian both start from."""
    for i in range(6):
        sp = 0.0
        sd = 0.0
        for j in range(6):
            sp += par[P_M + 6 * i + j] * nu[j]
            sd += par[P_D_QUAD + 6 * i + j] * nu[j]
        p[i] = sp
        d[i] = sd


@jit
def nu_dot(par, nu, q, force_n, out):
    """out = dnu/dt = M^-1 (tau_thr(u) - C nu - D nu - D_lin nu + g(q))  [3.3, 3.4]
    (VehicleModel.nu_dot). C nu = [w x p1 ; w x p2 + v x p1] with p = M nu (Kirchhoff form),
    D(nu) nu = Diag(|nu|) D nu, g(q) = [(m g - rho g V) k ; r_b x (-rho g V k)], k = R^T e_z."""
    v0, v1, v2, w0, w1, w2 = nu[0], nu[1], nu[2], nu[3], nu[4], nu[5]
    p = np.empty(6)
    d = np.empty(6)
    _momentum_and_drag(par, nu, p, d)
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    k0, k1, k2 = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    wb, bb = par[P_NET_W], par[P_BUOY]
    rb0, rb1, rb2 = par[P_R_B], par[P_R_B + 1], par[P_R_B + 2]
    dl = P_D_LIN
    rf = np.empty(6)
    rf[0] = wb * k0 - (w1 * p[2] - w2 * p[1]) - abs(v0) * d[0] - par[dl] * v0
    rf[1] = wb * k1 - (w2 * p[0] - w0 * p[2]) - abs(v1) * d[1] - par[dl + 1] * v1
    rf[2] = wb * k2 - (w0 * p[1] - w1 * p[0]) - abs(v2) * d[2] - par[dl + 2] * v2
    rf[3] = (-bb * (rb1 * k2 - rb2 * k1) - (w1 * p[5] - w2 * p[4] + v1 * p[2] - v2 * p[1])
             - abs(w0) * d[3] - par[dl + 3] * w0)
    rf[4] = (-bb * (rb2 * k0 - rb0 * k2) - (w2 * p[3] - w0 * p[5] + v2 * p[0] - v0 * p[2])
             - abs(w1) * d[4] - par[dl + 4] * w1)
    rf[5] = (-bb * (rb0 * k1 - rb1 * k0) - (w0 * p[4] - w1 * p[3] + v0 * p[1] - v1 * p[0])
             - abs(w2) * d[5] - par[dl + 5] * w2)
    for i in range(6):
        s = 0.0
        for j in range(6):
            s += par[P_MINV + 6 * i + j] * rf[j]
        t = 0.0
        for j in range(5):
            t += par[P_MINV_B + 5 * i + j] * force_n[j]
        out[i] = s + t


@jit
def nu_dot_jacobian(par, nu, q, j_nu, j_q):
    """j_nu = d nu_dot/d nu (6x6), j_q = d nu_dot/d q (6x4) (VehicleModel.nu_dot_jacobian):
    d(C nu)/d nu = [[S(w), 0], [S(v), S(w)]] M + [[0, -S(p1)], [-S(p1), -S(p2)]],
    d(Diag(|nu|) D nu)/d nu = Diag(sign(nu) D nu) + Diag(|nu|) D, plus D_lin;
    d nu_dot/dq = M^-1 G_k dk/dq, linear in q (the 24x4 map)."""
    v0, v1, v2, w0, w1, w2 = nu[0], nu[1], nu[2], nu[3], nu[4], nu[5]
    p = np.empty(6)
    g = np.empty(6)
    _momentum_and_drag(par, nu, p, g)
    for i in range(6):
        g[i] = np.sign(nu[i]) * g[i] + par[P_D_LIN + i]
    K = np.zeros((6, 6))
    K[0, 1], K[0, 2] = -w2, w1
    K[1, 0], K[1, 2] = w2, -w0
    K[2, 0], K[2, 1] = -w1, w0
    K[3, 1], K[3, 2], K[3, 4], K[3, 5] = -v2, v1, -w2, w1
    K[4, 0], K[4, 2], K[4, 3], K[4, 5] = v2, -v0, w2, -w0
    K[5, 0], K[5, 1], K[5, 3], K[5, 4] = -v1, v0, -w1, w0
    Pm = np.zeros((6, 6))
    for i in range(6):
        Pm[i, i] = g[i]
    Pm[0, 4], Pm[0, 5] = p[2], -p[1]
    Pm[1, 3], Pm[1, 5] = -p[2], p[0]
    Pm[2, 3], Pm[2, 4] = p[1], -p[0]
    Pm[3, 1], Pm[3, 2], Pm[3, 4], Pm[3, 5] = p[2], -p[1], p[5], -p[4]
    Pm[4, 0], Pm[4, 2], Pm[4, 3], Pm[4, 5] = -p[2], p[0], -p[5], p[3]
    Pm[5, 0], Pm[5, 1], Pm[5, 3], Pm[5, 4] = p[1], -p[0], p[4], -p[3]
    J = np.empty((6, 6))
    for i in range(6):
        an = abs(nu[i])
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += K[i, k] * par[P_M + 6 * k + j]
            J[i, j] = s + Pm[i, j] + an * par[P_D_QUAD + 6 * i + j]
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += par[P_MINV + 6 * i + k] * J[k, j]
            j_nu[i, j] = -s
    for r in range(6):
        for c in range(4):
            row = P_JQ_MAP + 4 * (4 * r + c)
            j_q[r, c] = par[row] * q[0] + par[row + 1] * q[1] + par[row + 2] * q[2] + par[row + 3] * q[3]


# ---------------------------------------------------------------- sensor models (SensorModels)

@jit
def specific_force(g, x, nu_dot_, r0, r1, r2, f, dfx):
    """Specific force at r of the body, in {B} [4.1] (SensorModels._specific_force):
    f = (dv/dt + w x v) + dw/dt x r + w x (w x r) - g R(q)^T e_z; dfx = df/dx (3x14)."""
    v0, v1, v2, w0, w1, w2 = x[0], x[1], x[2], x[3], x[4], x[5]
    qw, qx, qy, qz = x[9], x[10], x[11], x[12]
    a0, a1, a2, b0, b1, b2 = nu_dot_[0], nu_dot_[1], nu_dot_[2], nu_dot_[3], nu_dot_[4], nu_dot_[5]
    wr0, wr1, wr2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0   # w x r
    f[0] = a0 + (w1 * v2 - w2 * v1) + (b1 * r2 - b2 * r1) + (w1 * wr2 - w2 * wr1) - g * 2.0 * (qx * qz - qw * qy)
    f[1] = a1 + (w2 * v0 - w0 * v2) + (b2 * r0 - b0 * r2) + (w2 * wr0 - w0 * wr2) - g * 2.0 * (qy * qz + qw * qx)
    f[2] = a2 + (w0 * v1 - w1 * v0) + (b0 * r1 - b1 * r0) + (w0 * wr1 - w1 * wr0) - g * (1.0 - 2.0 * (qx * qx + qy * qy))
    # d(w x v)/dv = S(w); d(w x v)/dw = -S(v); d(w x (w x r))/dw = (w.r) I + w r^T - 2 r w^T;
    # d(-g R^T e_z)/dq = -g dk/dq.
    wdr = w0 * r0 + w1 * r1 + w2 * r2
    g2, g4 = 2.0 * g, 4.0 * g
    for i in range(3):
        for j in range(14):
            dfx[i, j] = 0.0
    dfx[0, 1], dfx[0, 2] = -w2, w1
    dfx[0, 3], dfx[0, 4], dfx[0, 5] = wdr - r0 * w0, v2 + w0 * r1 - 2 * r0 * w1, -v1 + w0 * r2 - 2 * r0 * w2
    dfx[0, 9], dfx[0, 10], dfx[0, 11], dfx[0, 12] = g2 * qy, -g2 * qz, g2 * qw, -g2 * qx
    dfx[1, 0], dfx[1, 2] = w2, -w0
    dfx[1, 3], dfx[1, 4], dfx[1, 5] = -v2 + w1 * r0 - 2 * r1 * w0, wdr - r1 * w1, v0 + w1 * r2 - 2 * r1 * w2
    dfx[1, 9], dfx[1, 10], dfx[1, 11], dfx[1, 12] = -g2 * qx, -g2 * qw, -g2 * qz, -g2 * qy
    dfx[2, 0], dfx[2, 1] = -w1, w0
    dfx[2, 3], dfx[2, 4], dfx[2, 5] = v1 + w2 * r0 - 2 * r2 * w0, -v0 + w2 * r1 - 2 * r2 * w1, wdr - r2 * w2
    dfx[2, 10], dfx[2, 11] = g4 * qx, g4 * qy


@jit
def accelerometer(par, x, nu_dot_, h, Hx, Hn):
    """a_m = S_a f(r_a) + k_a T + b_a [4.1] (SensorModels.accelerometer): h (3), H_x (3x14),
    H_nudot (3x6) = S_a [I, -S(r_a)]."""
    f = np.empty(3)
    dfx = np.empty((3, 14))
    ra = P_R_A
    r0, r1, r2 = par[ra], par[ra + 1], par[ra + 2]
    specific_force(par[P_G], x, nu_dot_, r0, r1, r2, f, dfx)
    T = x[X_T]
    for i in range(3):
        s0, s1, s2 = par[P_S_A + 3 * i], par[P_S_A + 3 * i + 1], par[P_S_A + 3 * i + 2]
        h[i] = s0 * f[0] + s1 * f[1] + s2 * f[2] + par[P_K_A + i] * T + par[P_B_A + i]
        for j in range(14):
            Hx[i, j] = s0 * dfx[0, j] + s1 * dfx[1, j] + s2 * dfx[2, j]
        Hx[i, X_T] = par[P_K_A + i]
        # d f / d nu_dot = [I, -S(r_a)]
        Hn[i, 0], Hn[i, 1], Hn[i, 2] = s0, s1, s2
        Hn[i, 3] = s2 * r1 - s1 * r2
        Hn[i, 4] = s0 * r2 - s2 * r0
        Hn[i, 5] = s1 * r0 - s0 * r1


@jit
def depth(par, x, H):
    """depth_m = r_z + [R(q) r_d]_z + b_d (SensorModels.depth); H (1x14). Returns h."""
    w, qx, qy, qz = x[9], x[10], x[11], x[12]
    d0, d1, d2 = par[P_R_D], par[P_R_D + 1], par[P_R_D + 2]
    # [R r_d]_z = k . r_d, k = R^T e_z = [2(xz - wy), 2(yz + wx), 1 - 2(x^2 + y^2)]
    kd = 2 * (qx * qz - w * qy) * d0 + 2 * (qy * qz + w * qx) * d1 + (1 - 2 * (qx * qx + qy * qy)) * d2
    for j in range(14):
        H[0, j] = 0.0
    H[0, 8] = 1.0
    H[0, 9] = 2 * (qx * d1 - qy * d0)
    H[0, 10] = 2 * (qz * d0 + w * d1 - 2 * qx * d2)
    H[0, 11] = 2 * (qz * d1 - w * d0 - 2 * qy * d2)
    H[0, 12] = 2 * (qx * d0 + qy * d1)
    return x[8] + kd + par[P_B_D]


@jit
def magnetometer(par, x, h, H):
    """B_m = soft (R(q)^T B_I) + hard, uT, {B} (SensorModels.magnetometer); H (3x14)."""
    w, qx, qy, qz = x[9], x[10], x[11], x[12]
    a, b, c = par[P_FIELD], par[P_FIELD + 1], par[P_FIELD + 2]
    # R^T B = B - 2w (u x B) + 2 u x (u x B); its q-derivative as ekf.quat.rotate_inverse_jacobian
    cx, cy, cz = qy * c - qz * b, qz * a - qx * c, qx * b - qy * a
    dx, dy, dz = qy * cz - qz * cy, qz * cx - qx * cz, qx * cy - qy * cx
    d = qx * a + qy * b + qz * c
    bb = (a - 2 * w * cx + 2 * dx, b - 2 * w * cy + 2 * dy, c - 2 * w * cz + 2 * dz)
    J = np.empty((3, 4))
    J[0, 0], J[0, 1] = -2 * cx, 2 * (qx * a + d - 2 * a * qx)
    J[0, 2], J[0, 3] = 2 * (-w * c + qx * b - 2 * a * qy), 2 * (w * b + qx * c - 2 * a * qz)
    J[1, 0], J[1, 1] = -2 * cy, 2 * (w * c + qy * a - 2 * b * qx)
    J[1, 2], J[1, 3] = 2 * (qy * b + d - 2 * b * qy), 2 * (-w * a + qy * c - 2 * b * qz)
    J[2, 0], J[2, 1] = -2 * cz, 2 * (-w * b + qz * a - 2 * c * qx)
    J[2, 2], J[2, 3] = 2 * (w * a + qz * b - 2 * c * qy), 2 * (qz * c + d - 2 * c * qz)
    for i in range(3):
        for j in range(14):
            H[i, j] = 0.0
    for i in range(3):
        s0, s1, s2 = par[P_SOFT + 3 * i], par[P_SOFT + 3 * i + 1], par[P_SOFT + 3 * i + 2]
        h[i] = s0 * bb[0] + s1 * bb[1] + s2 * bb[2] + par[P_HARD + i]
        for j in range(4):
            H[i, 9 + j] = s0 * J[0, j] + s1 * J[1, j] + s2 * J[2, j]


@jit
def tcm2_inclinometer(par, x, nu_dot_, h, Hx, Hn):
    """Acceleration-compensated inclinometer (SensorModels.tcm2_inclinometer): h = [pitch,
    roll] of the specific force at r_c in the module's axes f_C = R_BC^T f_B,
    pitch = atan2(fx, hypot(fy, fz)), roll = atan2(-fy, -fz); H_x (2x14), H_nudot (2x6)."""
    fb = np.empty(3)
    dfx = np.empty((3, 14))
    rc = P_R_C
    r0, r1, r2 = par[rc], par[rc + 1], par[rc + 2]
    specific_force(par[P_G], x, nu_dot_, r0, r1, r2, fb, dfx)
    rbc = P_R_BC   # f_C[i] = sum_j R_BC[j, i] f_B[j]
    fx = par[rbc] * fb[0] + par[rbc + 3] * fb[1] + par[rbc + 6] * fb[2]
    fy = par[rbc + 1] * fb[0] + par[rbc + 4] * fb[1] + par[rbc + 7] * fb[2]
    fz = par[rbc + 2] * fb[0] + par[rbc + 5] * fb[1] + par[rbc + 8] * fb[2]
    rho2 = fy * fy + fz * fz
    rho = math.sqrt(rho2)
    n2 = rho2 + fx * fx
    # d atan2(fx, rho) = (rho, -fx fy / rho, -fx fz / rho) / |f|^2;
    # d atan2(-fy, -fz) = (0, fz, -fy) / rho^2; then d f_C / d f_B = R_BC^T
    dc = ((rho / n2, -fx * fy / (rho * n2), -fx * fz / (rho * n2)), (0.0, fz / rho2, -fy / rho2))
    dh = np.empty((2, 3))
    for i in range(2):
        for j in range(3):
            dh[i, j] = dc[i][0] * par[rbc + 3 * j] + dc[i][1] * par[rbc + 3 * j + 1] + dc[i][2] * par[rbc + 3 * j + 2]
    h[0] = math.atan2(fx, rho)
    h[1] = math.atan2(-fy, -fz)
    for i in range(2):
        d0, d1, d2 = dh[i, 0], dh[i, 1], dh[i, 2]
        for j in range(14):
            Hx[i, j] = d0 * dfx[0, j] + d1 * dfx[1, j] + d2 * dfx[2, j]
        # d f / d nu_dot = [I, -S(r_c)]
        Hn[i, 0], Hn[i, 1], Hn[i, 2] = d0, d1, d2
        Hn[i, 3] = d2 * r1 - d1 * r2
        Hn[i, 4] = d0 * r2 - d2 * r0
        Hn[i, 5] = d1 * r0 - d0 * r1


@jit
def chain(Hx, Hn, j_nu, j_q, out):
    """Total dh/dx when nu_dot comes from the process model (SensorModels.chain):
    out = H_x + H_nudot [d nu_dot/d nu, 0, d nu_dot/d q, 0] (rows x 14)."""
    for i in range(Hx.shape[0]):
        for j in range(14):
            out[i, j] = Hx[i, j]
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += Hn[i, k] * j_nu[k, j]
            out[i, j] += s
        for j in range(4):
            s = 0.0
            for k in range(6):
                s += Hn[i, k] * j_q[k, j]
            out[i, 9 + j] += s


@typed(nt.void(_V, _V, _M, _I))
def to_error_row(c, q, H, r):
    """A 14-state Jacobian row c (q in raw components) as row r of the error-state H:
    q's four columns times Xi(q), the rest in place (ekf/filter.py _to_error)."""
    for j in range(9):
        H[r, j] = c[j]
    H[r, E_TH], H[r, E_TH + 1], H[r, E_TH + 2] = tangent_row(c[9], c[10], c[11], c[12], q)
    H[r, E_T] = c[13]


@typed(nt.void(_M, _M, _M, _I))
def model_error_columns(Hn, tg, H, row0):
    """The columns of the model's additions for readings of dnu/dt: dh/dd = dh/d(dv/dt),
    dh/dd_w = dh/d(dw/dt), dh/dg_i = dh/dnu_dot (d nu_dot / d g_i)."""
    for i in range(Hn.shape[0]):
        r = row0 + i
        for j in range(3):
            H[r, E_D + j] = Hn[i, j]
            H[r, E_DW + j] = Hn[i, 3 + j]
        for g in range(5):
            s = 0.0
            for k in range(6):
                s += Hn[i, k] * tg[g, k]
            H[r, E_TG + g] = s


# ---------------------------------------------------------------- predict

@jit
def thrust_lag(par, ms, f0, f1, f2, f3, f4, dt):
    """First-order thruster lag (ICD 1): F <- F + (1 - exp(-dt/tau)) (F_cmd - F)."""
    tau = par[P_TAU_THR]
    a = 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)
    cmd = (f0, f1, f2, f3, f4)
    for i in range(5):
        ms[MS_FORCE + i] += a * (cmd[i] - ms[MS_FORCE + i])


@jit
def relinearise(par, xn, A, ms):
    """The model Jacobian blocks of A (d(dnu)/dt = J_nu dnu + J_q Xi(q) dth + ...) and the
    model-error spreads at the current state; the Jacobian cached in ms for the updates."""
    j_nu = ms[MS_JNU:MS_JNU + 36].reshape((6, 6))
    j_q = ms[MS_JQ:MS_JQ + 24].reshape((6, 4))
    q = xn[X_Q:X_Q + 4]
    nu_dot_jacobian(par, xn[0:6], q, j_nu, j_q)
    for i in range(6):
        for j in range(6):
            A[i, j] = j_nu[i, j]
        A[i, E_TH], A[i, E_TH + 1], A[i, E_TH + 2] = tangent_row(j_q[i, 0], j_q[i, 1], j_q[i, 2], j_q[i, 3], q)
    ms[MS_AGE] = 0.0
    # The model-error state's spread follows the forces the uncertain parameters scale
    # (thrust, drag): sd^2 = floor^2 + (rel |F| / m)^2 per linear axis; d_w likewise from the
    # moments: thrust, drag and the buoyancy righting moment G_k k.
    R = rot(q)
    rel = par[P_REL_MODEL]
    for i in range(6):
        tau = 0.0
        for j in range(5):
            tau += par[P_B_THR + 5 * i + j] * ms[MS_FORCE + j]
        dn = 0.0
        for j in range(6):
            dn += par[P_D_QUAD + 6 * i + j] * xn[j]
        u = xn[i]
        a = abs(tau) + abs(abs(u) * dn) + abs(par[P_D_LIN + i] * u)
        if i < 3:
            e = rel * a / par[P_M + 7 * i]
            ms[MS_SD_D2 + i] = par[P_SD_D2] + e * e
        else:
            gk = P_G_K + 3 * i
            a += abs(par[gk] * R[6] + par[gk + 1] * R[7] + par[gk + 2] * R[8])
            e = rel * a / par[P_M + 7 * i]
            ms[MS_SD_DW2 + i - 3] = par[P_SD_DW2] + e * e


@jit
def position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2):
    """The error rows both modes share: d(dr)/dt = R dv - R S(v) dth and d(dth)/dt = -S(w) dth
    (their bias and model-error columns are constant and set once)."""
    for i in range(3):
        a, b, c = R[3 * i], R[3 * i + 1], R[3 * i + 2]
        A[6 + i, 0], A[6 + i, 1], A[6 + i, 2] = a, b, c
        # -(R S(v))_i = -[b v2 - c v1, c v0 - a v2, a v1 - b v0]
        A[6 + i, 9], A[6 + i, 10], A[6 + i, 11] = c * v1 - b * v2, a * v2 - c * v0, b * v0 - a * v1
    skew_into(A, 9, 9, w0, w1, w2, -1.0)


@jit
def mirror_upper(P):
    """P's lower triangle from its upper one."""
    n = P.shape[0]
    for i in range(n):
        for t in range(n - i - 1):
            P[i + 1 + t, i] = P[i, i + 1 + t]


@jit
def sparse_times(M, nz, nnz, P, out):
    """out[r] = M[r] P over M's non-zeros in row r, nz[r, :nnz[r]]: rows of P scaled and
    summed, two per pass (half the loop overhead of one at a time)."""
    n = P.shape[1]
    for r in range(out.shape[0]):
        o = out[r]
        c = nnz[r]
        if c == 0:
            for j in range(n):
                o[j] = 0.0
            continue
        k = nz[r, 0]
        e = M[r, k]
        Pk = P[k]
        for j in range(n):
            o[j] = e * Pk[j]
        t = 1
        while t + 1 < c:
            k1, k2 = nz[r, t], nz[r, t + 1]
            e1, e2 = M[r, k1], M[r, k2]
            P1, P2 = P[k1], P[k2]
            for j in range(n):
                o[j] += e1 * P1[j] + e2 * P2[j]
            t += 2
        if t < c:
            k = nz[r, t]
            e = M[r, k]
            Pk = P[k]
            for j in range(n):
                o[j] += e * Pk[j]


@jit
def propagate_covariance(P, F, A, dt, B):
    """F's non-diagonal rows F_a = I + A_a dt [3.1 step (4)] (a = the first NDYN states; the
    rest of F is diagonal, set by the caller), then P <- F P F^T:

        F P F^T = [[F_a P F_a^T, (F_a P)_b diag(f_b)], [sym, diag(f_b) P_bb diag(f_b)]]

    with B = F_a P (NDYN x NE, F's sparse rows times P's rows), and P_bb scaled only in the rows
    and columns whose f_b is not 1 (d and d_w in model mode): ~6k multiply-adds where the two
    dense products cost 128k. P (symmetric) stays exactly symmetric."""
    n = P.shape[0]
    nz = np.empty((NDYN, n), np.int64)
    nnz = np.zeros(NDYN, np.int64)
    for a in range(NDYN):
        Fa = F[a]
        for k in range(n):
            fak = A[a, k] * dt
            if k == a:
                fak += 1.0
            Fa[k] = fak
            if fak != 0.0:
                nz[a, nnz[a]] = k
                nnz[a] += 1
    sparse_times(F, nz, nnz, P, B)
    # diag(f_b) P_bb diag(f_b): row then column b scaled by f_b, so that (b, c) and (c, b)
    # both become (P f_b) f_c in the same order (exactly symmetric)
    for b in range(NDYN, n):
        fb = F[b, b]
        if fb != 1.0:
            for t in range(n - NDYN):
                P[b, NDYN + t] *= fb
            for t in range(n - NDYN):
                P[NDYN + t, b] *= fb
    for a in range(NDYN):
        Pa = P[a]
        Ba = B[a]
        for t in range(n - NDYN):
            b = NDYN + t
            Pa[b] = Ba[b] * F[b, b]
        for a2 in range(a, NDYN):
            s = 0.0
            for t in range(nnz[a2]):
                k = nz[a2, t]
                s += Ba[k] * F[a2, k]
            Pa[a2] = s
    for a in range(NDYN):
        for b in range(a + 1, n):
            P[b, a] = P[a, b]


@jit
def predict_model(par, xn, P, F, A, ms, work, dt, f0, f1, f2, f3, f4):
    """Vehicle-dynamics step over dt (MODELS.md 2, the paper's first-order Euler step) with
    the thrust command f0..f4 (N) through the thruster lag:

        nu += dt (nu_dot(nu, q, F (1 + g)) + [d; d_w]),  r += dt R v,  q <- q (x) exp(w dt),
        d <- exp(-dt/tau_d) d,  d_w <- exp(-dt/tau_dw) d_w

    and P <- F P F^T + Q dt, F = I + A dt with the error dynamics

        d(dnu)/dt = J_nu dnu + J_q Xi(q) dth + [dd; dd_w] + M^-1 B_thr diag(F) dg
        d(dr)/dt  = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth + dw,   dd: Gauss-Markov.

    The model Jacobian (and the model errors' force-scaled spread) is re-linearised every
    P_JAC_EVERY steps: it changes on the vehicle's time scales, not 10 ms."""
    thrust_lag(par, ms, f0, f1, f2, f3, f4, dt)
    force = ms[MS_FORCE:MS_FORCE + 5]
    nd = ms[MS_NUDOT:MS_NUDOT + 6]
    nu_dot(par, xn[0:6], xn[X_Q:X_Q + 4], force, nd)
    # thrust gains: the force F_i (1 + g_i) adds M^-1 B_thr diag(F) g (columns of A and of the
    # chained H)
    tg = ms[MS_TG:MS_TG + 30].reshape((5, 6))
    for i in range(5):
        for r in range(6):
            tg[i, r] = par[P_MINV_B + 5 * r + i] * force[i]
    for r in range(6):
        s = 0.0
        for i in range(5):
            s += xn[X_TG + i] * tg[i, r]
        nd[r] += s
    if ms[MS_AGE] >= par[P_JAC_EVERY]:
        relinearise(par, xn, A, ms)
    ms[MS_AGE] += 1.0
    for i in range(3):
        nd[i] += xn[X_D + i]
        nd[3 + i] += xn[X_DW + i]
        for g in range(5):
            A[i, E_TG + g] = tg[g, i]
            A[3 + i, E_TG + g] = tg[g, 3 + i]
    R = rot(xn[X_Q:X_Q + 4])
    v0, v1, v2 = xn[0], xn[1], xn[2]
    w0, w1, w2 = xn[3], xn[4], xn[5]
    xn[6] += (R[0] * v0 + R[1] * v1 + R[2] * v2) * dt
    xn[7] += (R[3] * v0 + R[4] * v1 + R[5] * v2) * dt
    xn[8] += (R[6] * v0 + R[7] * v1 + R[8] * v2) * dt
    for i in range(6):
        xn[i] += nd[i] * dt
    qmul_exp(xn[X_Q:X_Q + 4], w0 * dt, w1 * dt, w2 * dt)
    phi = math.exp(-dt / par[P_TAU_D])
    phw = math.exp(-dt / par[P_TAU_DW])
    for i in range(3):
        xn[X_D + i] *= phi
        xn[X_DW + i] *= phw
    position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2)
    for i in range(3):
        F[E_D + i, E_D + i] = phi
        F[E_DW + i, E_DW + i] = phw
    propagate_covariance(P, F, A, dt, work[W_B:W_B + NDYN * NE].reshape((NDYN, NE)))
    # Q dt: the constant densities; d and d_w's Gauss-Markov increments sd^2 (1 - phi^2) in
    # place of theirs; the gyro scale error's rate-proportional attitude noise; and b_a's: the
    # accelerometer's scale and misalignment put delta_S g k on its reading, which b_a holds
    # only while k = R^T e_z stays put in {B} (|dk/dt| <= |w|).
    wsq = w0 * w0 + w1 * w1 + w2 * w2
    for i in range(NE):
        qd = par[P_QC_MODEL + i] * dt
        if E_D <= i < E_D + 3:
            qd = ms[MS_SD_D2 + i - E_D] * (1.0 - phi * phi)
        elif E_DW <= i < E_DW + 3:
            qd = ms[MS_SD_DW2 + i - E_DW] * (1.0 - phw * phw)
        elif E_TH <= i < E_TH + 3 and par[P_GYRO_SCALE_VAR] > 0.0:
            qd += par[P_GYRO_SCALE_VAR] * wsq * dt
        elif E_BA <= i < E_BA + 3:
            qd += par[P_ACCEL_TURN_VAR] * wsq * dt
        P[i, i] += qd


@jit
def predict_kinematic(par, xn, P, F, A, ms, work, dt, m0, m1, m2, s0, s1, s2, clipped, accel_clipped):
    """IMU-driven step over dt: attitude from the gyro m0..m2 less b_g (exact exponential),
    body velocity from the specific force s0..s2 less b_a plus gravity, position from R v:

        dv/dt = f(r_a) - w x (w x r_a) + g R^T e_z - w x v,   dr/dt = R v,
        q <- q (x) exp(w dt)

    and the error dynamics of the same equations, F = I + A dt (dw = -db_g in this mode):

        d(dv)/dt = -S(w) dv + g S(k) dth - S(v) db_g - db_a
        d(dr)/dt = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth - db_g

    ``clipped``: bit i set when gyro axis i clipped; ``accel_clipped``: an accelerometer axis did."""
    g = par[P_G]
    w0 = m0 - xn[X_BG]
    w1 = m1 - xn[X_BG + 1]
    w2 = m2 - xn[X_BG + 2]
    ra0, ra1, ra2 = par[P_R_A], par[P_R_A + 1], par[P_R_A + 2]
    # w x (w x r_a): the centripetal part of the lever-arm acceleration (dw/dt x r_a is not
    # known in this mode; its spread is in the velocity noise).
    c0, c1, c2 = w1 * ra2 - w2 * ra1, w2 * ra0 - w0 * ra2, w0 * ra1 - w1 * ra0
    f0 = s0 - xn[X_BA] - (w1 * c2 - w2 * c1)
    f1 = s1 - xn[X_BA + 1] - (w2 * c0 - w0 * c2)
    f2 = s2 - xn[X_BA + 2] - (w0 * c1 - w1 * c0)
    R = rot(xn[X_Q:X_Q + 4])
    k0, k1, k2 = R[6], R[7], R[8]          # R^T e_z: down in {B}
    v0, v1, v2 = xn[0], xn[1], xn[2]
    a0 = f0 + g * k0 - (w1 * v2 - w2 * v1)
    a1 = f1 + g * k1 - (w2 * v0 - w0 * v2)
    a2 = f2 + g * k2 - (w0 * v1 - w1 * v0)
    n0, n1, n2 = v0 + a0 * dt, v1 + a1 * dt, v2 + a2 * dt
    h0, h1, h2 = 0.5 * (v0 + n0), 0.5 * (v1 + n1), 0.5 * (v2 + n2)
    xn[6] += (R[0] * h0 + R[1] * h1 + R[2] * h2) * dt
    xn[7] += (R[3] * h0 + R[4] * h1 + R[5] * h2) * dt
    xn[8] += (R[6] * h0 + R[7] * h1 + R[8] * h2) * dt
    xn[0], xn[1], xn[2] = n0, n1, n2
    xn[3], xn[4], xn[5] = w0, w1, w2
    qmul_exp(xn[X_Q:X_Q + 4], w0 * dt, w1 * dt, w2 * dt)
    ms[MS_NUDOT], ms[MS_NUDOT + 1], ms[MS_NUDOT + 2] = a0, a1, a2
    skew_into(A, 0, 0, w0, w1, w2, -1.0)
    skew_into(A, 0, 9, k0, k1, k2, g)
    skew_into(A, 0, 13, v0, v1, v2, -1.0)
    position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2)
    for i in range(3):
        F[E_D + i, E_D + i] = 1.0    # d, d_w held
        F[E_DW + i, E_DW + i] = 1.0
    propagate_covariance(P, F, A, dt, work[W_B:W_B + NDYN * NE].reshape((NDYN, NE)))
    # Q dt: the constant densities; the gyro's noise rotating v (w x v) and a clipped
    # accelerometer axis on v; the gyro scale error and clipped gyro axes on theta.
    vsq = v0 * v0 + v1 * v1 + v2 * v2
    wsq = w0 * w0 + w1 * w1 + w2 * w2
    for i in range(NE):
        qd = par[P_QC_KIN + i] * dt
        if i < 3:
            qd += par[P_Q_GYRO] * vsq * dt
            if accel_clipped:
                qd += 3.0 * par[P_Q_ACCEL] * dt
        elif E_BA <= i < E_BA + 3:
            qd += par[P_ACCEL_TURN_VAR] * wsq * dt
        elif E_TH <= i < E_TH + 3:
            if par[P_GYRO_SCALE_VAR] > 0.0:
                qd += par[P_GYRO_SCALE_VAR] * wsq * dt
            # The rate beyond the bound stays much the same through a clipped run, so its
            # angle error grows as the run's length n, not sqrt(n): (2n - 1) (sd dt)^2 on the
            # n-th step makes the variance n^2 (sd dt)^2 after n steps.
            a = i - E_TH
            if clipped & (1 << a):
                ms[MS_CLIP_RUN + a] += 1.0
                qd += par[P_Q_CLIP] * dt * dt * (2.0 * ms[MS_CLIP_RUN + a] - 1.0)
            else:
                ms[MS_CLIP_RUN + a] = 0.0
        P[i, i] += qd
    # The rate error in this mode is -db_g plus the gyro's white noise over one sample. A
    # non-finite entry in the rows replaced must not vanish with them (the dense product
    # spread it over all of P): it is kept on their diagonal for the estimator's guard.
    n = P.shape[0]
    lost = False
    for i in range(3):
        for j in range(n):
            if not math.isfinite(P[E_W + i, j]):
                lost = True
            P[E_W + i, j] = -P[E_BG + i, j]
    for j in range(n):
        for i in range(3):
            P[j, E_W + i] = -P[j, E_BG + i]
    for i in range(3):
        for j in range(3):
            P[E_W + i, E_W + j] = P[E_BG + i, E_BG + j]
        P[E_W + i, E_W + i] += par[P_R_GYRO_SAMPLE]
    if lost:
        P[E_W, E_W] = math.nan


# ---------------------------------------------------------------- update

@jit
def inject(xn, dx):
    """Nominal <- nominal (+) error: additive except q <- q (x) exp(dtheta)."""
    for i in range(9):
        xn[i] += dx[i]
    qmul_exp(xn[X_Q:X_Q + 4], dx[E_TH], dx[E_TH + 1], dx[E_TH + 2])
    xn[X_T] += dx[E_T]
    for i in range(E_BG, NE):
        xn[i + 1] += dx[i]


@jit
def fuse(par, xn, P, work, m, gate, gate_scale):
    """Kalman update with the m rows of H, y = z - h(x) and diagonal R in ``work`` (W_H, W_Y,
    W_R), through the Cholesky factor of the innovation covariance:

        S = H P H^T + R = L L^T,   W = L^-1 H P,   z = L^-1 y,   NIS = y^T S^-1 y = |z|^2,
        K = P H^T S^-1 = W^T L^-1,   dx = K y = W^T z,   P <- P - K S K^T = P - W^T W.

    Chi-square gate: NIS against par's chi2.ppf(gate_probability, m) times ``gate_scale``; a
    rejected measurement, or an S that is not positive definite (a broken P: NIS NaN), leaves
    the state untouched. The short-form covariance update (the estimator's PD guard checks)
    runs on P's upper triangle, mirrored: P stays exactly symmetric (the kernels keep it so;
    H P uses P's rows). Returns (nis, threshold, accepted); S, L, W and z stay in work."""
    n = P.shape[0]
    H = work[W_H:W_H + m * n].reshape((m, n))
    y = work[W_Y:W_Y + m]
    Rd = work[W_R:W_R + m]
    S = work[W_S:W_S + m * m].reshape((m, m))
    L = work[W_L:W_L + m * m].reshape((m, m))
    z = work[W_Z:W_Z + m]
    W = work[W_W:W_W + m * n].reshape((m, n))
    dx = work[W_DX:W_DX + n]
    thr = par[P_GATE + m - 1] * gate_scale
    # H P over H's non-zeros (P symmetric: H P = (P H^T)^T); S = H P H^T + R
    nz = np.empty((m, n), np.int64)
    nnz = np.zeros(m, np.int64)
    for r in range(m):
        for k in range(n):
            if H[r, k] != 0.0:
                nz[r, nnz[r]] = k
                nnz[r] += 1
    sparse_times(H, nz, nnz, P, W)
    for r in range(m):
        for c in range(m):
            s = 0.0
            for t in range(nnz[r]):
                k = nz[r, t]
                s += H[r, k] * W[c, k]
            S[r, c] = s
        S[r, r] += Rd[r]
    # L, z = L^-1 y, W = L^-1 H P (row by row, forward substitution)
    nis = 0.0
    for i in range(m):
        for j in range(i + 1):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:   # not positive definite (or NaN)
                    return math.nan, thr, False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        zi = y[i]
        for k in range(i):
            zi -= L[i, k] * z[k]
        z[i] = zi / L[i, i]
        nis += z[i] * z[i]
    if gate and not nis <= thr:   # also catches a NaN nis
        return nis, thr, False
    for i in range(m):
        wi = W[i]
        for k in range(i):
            e = L[i, k]
            wk = W[k]
            for j in range(n):
                wi[j] -= e * wk[j]
        e = 1.0 / L[i, i]
        for j in range(n):
            wi[j] *= e
    # dx = W^T z; P <- P - W^T W, upper triangle then mirrored
    for j in range(n):
        dx[j] = 0.0
    for r in range(m):
        zr = z[r]
        wr = W[r]
        for j in range(n):
            dx[j] += wr[j] * zr
    for i in range(n):
        Pi = P[i]
        for r in range(m):
            e = W[r, i]
            wr = W[r]
            for t in range(n - i):   # j = i + t: a loop from 0 vectorises, range(i, n) does not
                Pi[i + t] -= e * wr[i + t]
    mirror_upper(P)
    inject(xn, dx)
    return nis, thr, True


@typed(nt.void(_V, _I))
def _clear_rows(work, m):
    for i in range(W_H, W_H + m * NE):
        work[i] = 0.0


# Measurement models: each fills the rows of H, y = z - h(x) and R in work for fuse.

@jit
def imu_rows(par, xn, ms, work, m0, m1, m2, s0, s1, s2, temp, mask):
    """Model mode: gyro m0..m2, accelerometer s0..s2 and temperature of one conversion as one
    measurement [4.1, 4.2]:

        w_m = w + b_g,   a_m = f(r_a; nu, dnu/dt, q) + b_a,   T_m = T

    dnu/dt is the process model's (so the accelerometer's Jacobian is chained through
    d nu_dot/dx, and dh/dd = dh/d(dv/dt)). ``mask`` bit i keeps row i (gyro 0-2,
    accelerometer 3-5, temperature 6): a clipped or missing axis is left out. Returns the
    rows kept. Needs the cached model Jacobian (MS_AGE finite: relinearise first after an
    initialisation)."""
    H = work[W_H:W_H + N_IMU * NE].reshape((N_IMU, NE))
    y = work[W_Y:W_Y + N_IMU]
    Rd = work[W_R:W_R + N_IMU]
    _clear_rows(work, N_IMU)
    gyro = (m0, m1, m2)
    accel = (s0, s1, s2)
    for i in range(3):
        H[i, E_W + i] = 1.0
        H[i, E_BG + i] = 1.0
        y[i] = gyro[i] - (xn[X_W + i] + xn[X_BG + i])
    if mask & 0b111000:
        nd = ms[MS_NUDOT:MS_NUDOT + 6]
        h = work[W_HM:W_HM + 3]
        Hx = work[W_HX:W_HX + 42].reshape((3, 14))
        Hn = work[W_HN:W_HN + 18].reshape((3, 6))
        Hc = work[W_H14:W_H14 + 42].reshape((3, 14))
        accelerometer(par, xn, nd, h, Hx, Hn)
        chain(Hx, Hn, ms[MS_JNU:MS_JNU + 36].reshape((6, 6)), ms[MS_JQ:MS_JQ + 24].reshape((6, 4)), Hc)
        for i in range(3):
            to_error_row(Hc[i], xn[X_Q:X_Q + 4], H, 3 + i)
        model_error_columns(Hn, ms[MS_TG:MS_TG + 30].reshape((5, 6)), H, 3)
        for i in range(3):
            H[3 + i, E_BA + i] = 1.0
            y[3 + i] = accel[i] - (h[i] + xn[X_BA + i])
    H[6, E_T] = 1.0
    y[6] = temp - xn[X_T]
    m = 0
    for i in range(N_IMU):
        if mask & (1 << i):
            if m != i:
                for j in range(NE):
                    H[m, j] = H[i, j]
                y[m] = y[i]
            Rd[m] = par[P_R_IMU + i]
            m += 1
    return m


@jit
def depth_rows(par, xn, work, depth_m):
    """depth_m = r_z + [R(q) r_d]_z + z_0 (the depth model plus the zero-offset state)."""
    _clear_rows(work, 1)
    H = work[W_H:W_H + NE].reshape((1, NE))
    H14 = work[W_H14:W_H14 + 14].reshape((1, 14))
    h = depth(par, xn, H14)
    to_error_row(H14[0], xn[X_Q:X_Q + 4], H, 0)
    H[0, E_Z0] = 1.0
    work[W_Y] = depth_m - h - xn[X_Z0]
    work[W_R] = par[P_R_DEPTH]


_LOG_2PI = math.log(2.0 * math.pi)


@jit
def log_ndtr(x):
    """log Phi(x) of the standard normal: through erfc, and its asymptotic series far in the
    lower tail, where erfc underflows (Phi(x) ~ phi(x) / -x (1 - 1/x^2 + 3/x^4))."""
    if x > -20.0:
        return math.log(0.5 * math.erfc(-x / math.sqrt(2.0)))
    x2 = x * x
    return -0.5 * x2 - math.log(-x) - 0.5 * _LOG_2PI + math.log1p(-1.0 / x2 + 3.0 / (x2 * x2))


@jit
def gauge_posterior(mu, s2, r, R):
    """Mean and variance of a depth h with prior N(mu, s2) after a gauge reading r near the
    surface (the censored, Tobit, likelihood). A gauge reads r = max(h, 0) + n, n ~ N(0, R):
    out of the water it reads zero however high it is, so

        p(r | h) = N(r; 0, R)  for h <= 0,     N(r; h, R)  for h > 0,

    and the posterior is two truncated Gaussians: A, the prior cut to h <= 0 (weight
    N(r; 0, R) Phi(-mu/s)); B, the usual update N(m_B, v_B) cut to h > 0 (weight
    N(r; mu, s2 + R) Phi(m_B / sqrt(v_B))). Far below the surface this is the ordinary update;
    far above it is no update; in between (a vehicle crossing the surface with a wide depth
    sd) it moves the state by the prior's own spread instead of pinning it to zero."""
    s = math.sqrt(s2)
    v_b = s2 * R / (s2 + R)
    m_b = mu + s2 / (s2 + R) * (r - mu)
    sb = math.sqrt(v_b)
    log_a = -0.5 * r * r / R - 0.5 * math.log(R) + log_ndtr(-mu / s)
    log_b = -0.5 * (r - mu) ** 2 / (s2 + R) - 0.5 * math.log(s2 + R) + log_ndtr(m_b / sb)
    top = max(log_a, log_b)
    w_a, w_b = math.exp(log_a - top), math.exp(log_b - top)
    p_a = w_a / (w_a + w_b)
    mean = var = 0.0
    for part in range(2):
        # X ~ N(m, sd^2) cut to X <= 0 (sign -1, part A) or X > 0 (+1, B), a = sign m / sd:
        # E = m + sign sd lam, Var = sd^2 (1 - a lam - lam^2), lam = phi(a) / Phi(a)
        m, sd, sign, p = (mu, s, -1.0, p_a) if part == 0 else (m_b, sb, 1.0, 1.0 - p_a)
        a = sign * m / sd
        lam = math.exp(-0.5 * a * a - 0.5 * _LOG_2PI - log_ndtr(a))
        e = m + sign * sd * lam
        mean += p * e
        var += p * (sd * sd * max(1.0 - a * lam - lam * lam, 0.0) + e * e)
    return mean, max(var - mean * mean, 0.0)


@jit
def depth_prediction(par, xn, P, work, depth_m):
    """The depth model's predicted reading mu (m), its variance s2 = H P H^T and the
    reading's variance R; H, y and R left in work (depth_rows)."""
    depth_rows(par, xn, work, depth_m)
    H = work[W_H:W_H + NE]
    s2 = 0.0
    for i in range(NE):
        if H[i] != 0.0:
            for j in range(NE):
                if H[j] != 0.0:
                    s2 += H[i] * P[i, j] * H[j]
    return depth_m - work[W_Y], s2, work[W_R]


@jit
def depth_surface_rows(work, mu, s2, depth_m, r_var):
    """A reading near the surface's zero as the one pseudo-measurement that gives the state
    gauge_posterior's mean m and variance v along H (fused by update's U_FUSE, 1 row, not
    gated):

        R* = s2 v / (s2 - v),   y* = (m - mu) (s2 + R*) / s2

    (prior mu, s2 = H P H^T and R from depth_prediction, whose H stays in work; v kept under
    s2: the posterior is never wider)."""
    m, v = gauge_posterior(mu, s2, depth_m, r_var)
    v = min(v, 0.999 * s2)
    r_star = s2 * v / (s2 - v)
    work[W_Y] = (m - mu) * (s2 + r_star) / s2
    work[W_R] = r_star


@jit
def magnetometer_rows(par, xn, work, b0, b1, b2):
    """B_m = (I + E) R(q)^T B_I + b_m (site field, declination included), uT: the vector
    form, with the residual soft iron E (symmetric: xx, yy, zz, xy, xz, yz) and hard iron
    b_m states."""
    _clear_rows(work, 3)
    H = work[W_H:W_H + 3 * NE].reshape((3, NE))
    H14 = work[W_H14:W_H14 + 42].reshape((3, 14))
    b = work[W_HM:W_HM + 3]   # nominal calibration: b = R^T B_I
    magnetometer(par, xn, b, H14)
    for i in range(3):
        to_error_row(H14[i], xn[X_Q:X_Q + 4], H, i)
    exx, eyy, ezz, exy, exz, eyz = xn[X_SI], xn[X_SI + 1], xn[X_SI + 2], xn[X_SI + 3], xn[X_SI + 4], xn[X_SI + 5]
    S = ((1.0 + exx, exy, exz), (exy, 1.0 + eyy, eyz), (exz, eyz, 1.0 + ezz))
    th = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            th[i, j] = H[i, E_TH + j]
    z = (b0, b1, b2)
    for i in range(3):
        for j in range(3):
            H[i, E_TH + j] = S[i][0] * th[0, j] + S[i][1] * th[1, j] + S[i][2] * th[2, j]
        H[i, E_BM + i] = 1.0
        work[W_Y + i] = z[i] - (S[i][0] * b[0] + S[i][1] * b[1] + S[i][2] * b[2]) - xn[X_BM + i]
        work[W_R + i] = par[P_R_MAG]
    # d(E b)/d(exx, eyy, ezz, exy, exz, eyz)
    H[0, E_SI], H[0, E_SI + 3], H[0, E_SI + 4] = b[0], b[1], b[2]
    H[1, E_SI + 1], H[1, E_SI + 3], H[1, E_SI + 5] = b[1], b[0], b[2]
    H[2, E_SI + 2], H[2, E_SI + 4], H[2, E_SI + 5] = b[2], b[0], b[1]


@jit
def inclinometer_rows(par, xn, ms, work, pitch_rad, roll_rad):
    """Acceleration-compensated inclinometer (model mode): pitch and roll as the direction of
    the modelled specific force at r_c plus the module's zero z_tilt, chained through the
    process model like the accelerometer (needs the cached model Jacobian, as imu_rows); y
    wrapped to [-pi, pi)."""
    _clear_rows(work, 2)
    H = work[W_H:W_H + 2 * NE].reshape((2, NE))
    h = work[W_HM:W_HM + 2]
    Hx = work[W_HX:W_HX + 28].reshape((2, 14))
    Hn = work[W_HN:W_HN + 12].reshape((2, 6))
    Hc = work[W_H14:W_H14 + 28].reshape((2, 14))
    tcm2_inclinometer(par, xn, ms[MS_NUDOT:MS_NUDOT + 6], h, Hx, Hn)
    chain(Hx, Hn, ms[MS_JNU:MS_JNU + 36].reshape((6, 6)), ms[MS_JQ:MS_JQ + 24].reshape((6, 4)), Hc)
    for i in range(2):
        to_error_row(Hc[i], xn[X_Q:X_Q + 4], H, i)
    model_error_columns(Hn, ms[MS_TG:MS_TG + 30].reshape((5, 6)), H, 0)
    # The module's own zero (mounting included): a constant the data sheet bounds, z_tilt.
    H[0, E_TZ] = 1.0
    H[1, E_TZ + 1] = 1.0
    work[W_Y] = wrap_pi(pitch_rad - h[0] - xn[X_TZ])
    work[W_Y + 1] = wrap_pi(roll_rad - h[1] - xn[X_TZ + 1])
    work[W_R] = work[W_R + 1] = par[P_R_TILT]


@jit
def velocity_rows(xn, work, v0, v1, v2, sd):
    """Pseudo-measurement of the body velocity (zero at rest, bounded motion), sd m/s."""
    _clear_rows(work, 3)
    v = (v0, v1, v2)
    for i in range(3):
        work[W_H + i * NE + E_V + i] = 1.0
        work[W_Y + i] = v[i] - xn[X_V + i]
        work[W_R + i] = sd * sd


@jit
def zero_rate_rows(xn, work, model_mode, m0, m1, m2, sd):
    """At rest the true rate is zero: the gyro reading m is its bias (w_m = 0 + b_g); in
    model mode w is a state, so the reading is w + b_g with w observed to be zero."""
    _clear_rows(work, 3)
    m = (m0, m1, m2)
    for i in range(3):
        work[W_H + i * NE + E_BG + i] = 1.0
        h = xn[X_BG + i]
        if model_mode:
            work[W_H + i * NE + E_W + i] = 1.0
            h = xn[X_W + i] + xn[X_BG + i]
        work[W_Y + i] = m[i] - h
        work[W_R + i] = sd * sd


@jit
def gravity_rows(par, xn, work, s0, s1, s2):
    """Kinematic mode: the accelerometer as a gravity reference, as an AHRS uses it. The
    specific force is s = a - g k + b_a + w x (w x r_a), k = R^T e_z; with the non-gravity
    acceleration a taken as noise:

        h = -g k + b_a + w x (w x r_a),   dh/dtheta = -g S(k),   dh/db_a = I

    (k = k_hat + S(k_hat) dtheta for q = q_hat (x) exp(dtheta)). Its sd per axis grows with
    what says a is not zero: sigma^2 = sd0^2 + c^2 (| |s| - g |^2 + |y|^2), y = s - h the
    estimate of a itself, so a turn or a shake weighs less, as the AHRS gains of Madgwick's and
    Fusion's acceleration rejection do, and the update stays bounded (NIS <= 3 / c^2) rather
    than being gated."""
    _clear_rows(work, 3)
    g = par[P_G]
    R = rot(xn[X_Q:X_Q + 4])
    k0, k1, k2 = R[6], R[7], R[8]
    w0, w1, w2 = xn[X_W], xn[X_W + 1], xn[X_W + 2]
    ra0, ra1, ra2 = par[P_R_A], par[P_R_A + 1], par[P_R_A + 2]
    c0, c1, c2 = w1 * ra2 - w2 * ra1, w2 * ra0 - w0 * ra2, w0 * ra1 - w1 * ra0
    h0 = -g * k0 + xn[X_BA] + (w1 * c2 - w2 * c1)
    h1 = -g * k1 + xn[X_BA + 1] + (w2 * c0 - w0 * c2)
    h2 = -g * k2 + xn[X_BA + 2] + (w0 * c1 - w1 * c0)
    y0, y1, y2 = s0 - h0, s1 - h1, s2 - h2
    H = work[W_H:W_H + 3 * NE].reshape((3, NE))
    skew_into(H, 0, E_TH, k0, k1, k2, -g)
    for i in range(3):
        H[i, E_BA + i] = 1.0
    work[W_Y], work[W_Y + 1], work[W_Y + 2] = y0, y1, y2
    df = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) - g
    c = par[P_GRAVITY_DYN]
    var = par[P_GRAVITY_SD] ** 2 + c * c * (df * df + y0 * y0 + y1 * y1 + y2 * y2)
    for i in range(3):
        work[W_R + i] = var


@jit
def update_temperature(par, xn, P, temp):
    """Kinematic mode: T is decoupled from the rest, a scalar Kalman update on its own."""
    r = par[P_R_TEMP]
    p = P[E_T, E_T]
    k = p / (p + r)
    xn[X_T] += k * (temp - xn[X_T])
    n = P.shape[0]
    for j in range(n):
        P[E_T, j] *= 1.0 - k
    for j in range(n):
        P[j, E_T] *= 1.0 - k
    P[E_T, E_T] = p * r / (p + r)


U_IMU, U_DEPTH, U_MAGNETOMETER, U_INCLINOMETER, U_VELOCITY, U_ZERO_RATE, U_FUSE, U_GRAVITY = range(8)


@jit
def update(kind, par, mem, z0, z1, z2, z3, z4, z5, z6, mask, flag):
    """The measurement update ``kind`` (U_*): its model's rows, then fuse. Readings z0..
    (unused ones ignored):

    - U_IMU: gyro z0..z2, accelerometer z3..z5, temperature z6, row ``mask`` (imu_rows),
      gated at P_IMU_GATE_SCALE times the chi-square gate;
    - U_DEPTH: depth z0; U_MAGNETOMETER: field z0..z2; U_INCLINOMETER: pitch z0, roll z1;
    - U_VELOCITY: velocity z0..z2, sd z3, gated if ``flag``;
    - U_ZERO_RATE: gyro z0..z2, sd z3, ``flag``: model mode;
    - U_FUSE: the ``mask`` rows of H, y, R already in work, gated if ``flag``, gate scale z0;
    - U_GRAVITY: specific force z0..z2 as a gravity reference (kinematic mode), not gated.

    Returns (rows, nis, threshold, accepted); no rows: (0, 0, 0, True), nothing fused; the
    IMU and inclinometer without a model Jacobian (MS_AGE inf, just initialised): rows -1,
    nothing done (relinearise, then update again).
    One fuse call site: numba links each callee into the entry and LLVM inlines it at every
    call, so a fuse per sensor would compile (and cost the cold start) once per sensor.
    ``mem``: the filter's arrays in one buffer (unpack)."""
    xn, P, _, _, _, ms, work = unpack(mem)
    if (kind == U_IMU or kind == U_INCLINOMETER) and ms[MS_AGE] == math.inf:
        return -1, 0.0, 0.0, False
    gate, scale = True, 1.0
    if kind == U_IMU:
        m = imu_rows(par, xn, ms, work, z0, z1, z2, z3, z4, z5, z6, mask)
        scale = par[P_IMU_GATE_SCALE]
        if m == 0:
            return 0, 0.0, 0.0, True
    elif kind == U_DEPTH:
        depth_rows(par, xn, work, z0)
        m = 1
    elif kind == U_MAGNETOMETER:
        magnetometer_rows(par, xn, work, z0, z1, z2)
        m = 3
    elif kind == U_INCLINOMETER:
        inclinometer_rows(par, xn, ms, work, z0, z1)
        m = 2
    elif kind == U_VELOCITY:
        velocity_rows(xn, work, z0, z1, z2, z3)
        m, gate = 3, flag
    elif kind == U_ZERO_RATE:
        zero_rate_rows(xn, work, flag, z0, z1, z2, z3)
        m = 3
    elif kind == U_GRAVITY:
        gravity_rows(par, xn, work, z0, z1, z2)
        m, gate = 3, False
    else:
        m, gate, scale = mask, flag, z0
    nis, thr, ok = fuse(par, xn, P, work, m, gate, scale)
    ms[MS_LAST_M] = m
    ms[MS_LAST_FUSED] = 1.0 if ok else 0.0
    return m, nis, thr, ok


# ---------------------------------------------------------------- outputs

_DEG = 180.0 / math.pi


@jit
def euler_deg(xn):
    """Z-Y-X Euler angles (roll, pitch, yaw) of q in degrees, yaw 0..360 (ekf.quat.euler_from_quat)."""
    w, x, y, z = xn[X_Q], xn[X_Q + 1], xn[X_Q + 2], xn[X_Q + 3]
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll * _DEG, pitch * _DEG, (yaw * _DEG) % 360.0


@jit
def euler_deg_and_sd(xn, P, out):
    """out = [roll, pitch, yaw (deg, yaw 0..360), their sds (deg)]: the sds are the diagonal of
    J P_theta J^T, J = d(roll, pitch, yaw)/dq Xi(q) (ekf.quat.euler_jacobian, quat_tangent)."""
    out[0], out[1], out[2] = euler_deg(xn)
    w, x, y, z = xn[X_Q], xn[X_Q + 1], xn[X_Q + 2], xn[X_Q + 3]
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
        J = tangent_row(E[i][0], E[i][1], E[i][2], E[i][3], xn[X_Q:X_Q + 4])
        c = 0.0
        for j in range(3):
            for k in range(3):
                c += J[j] * P[E_TH + j, E_TH + k] * J[k]
        out[3 + i] = math.sqrt(max(c, 0.0)) * _DEG


H_OK, H_STATE, H_COVARIANCE, H_NOT_PD, H_QUATERNION = range(5)


@jit
def health(xn, P):
    """H_OK if the state and covariance are finite, the covariance's diagonal positive and q
    unit; else the first failure (H_*)."""
    for i in range(xn.shape[0]):
        if not math.isfinite(xn[i]):
            return H_STATE
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            if not math.isfinite(P[i, j]):
                return H_COVARIANCE
    for i in range(n):
        if P[i, i] <= 0.0:
            return H_NOT_PD
    qq = 0.0
    for i in range(4):
        qq += xn[X_Q + i] * xn[X_Q + i]
    if abs(qq - 1.0) > 1e-6:
        return H_QUATERNION
    return H_OK


# ---------------------------------------------------------------- entries on the buffer

@jit
def predict_model_mem(par, mem, dt, f0, f1, f2, f3, f4):
    """predict_model on the buffer's arrays (A: the model mode's)."""
    xn, P, F, A, _, ms, work = unpack(mem)
    predict_model(par, xn, P, F, A, ms, work, dt, f0, f1, f2, f3, f4)


@jit
def predict_kinematic_mem(par, mem, dt, m0, m1, m2, s0, s1, s2, clipped, accel_clipped):
    """predict_kinematic on the buffer's arrays (A: the kinematic mode's)."""
    xn, P, F, _, A, ms, work = unpack(mem)
    predict_kinematic(par, xn, P, F, A, ms, work, dt, m0, m1, m2, s0, s1, s2, clipped, accel_clipped)


@jit
def relinearise_mem(par, mem):
    xn, _, _, A, _, ms, _ = unpack(mem)
    relinearise(par, xn, A, ms)


@jit
def update_temperature_mem(par, mem, temp):
    xn, P, _, _, _, _, _ = unpack(mem)
    update_temperature(par, xn, P, temp)
