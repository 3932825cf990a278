"""The Kambara error-state EKF: the paper's vehicle model and sensor models (ekf/dynamics.py,
ekf/sensors.py) in an extended Kalman filter built on filterpy's ExtendedKalmanFilter.

Nominal state (what is published): x = [v, w, r, q, T] of MODELS.md 1 (ekf/state.py), plus
these additions (docs/estimator.md says why each pays):

- b_g, gyro bias (rad/s) and b_a, accelerometer bias (m/s^2): the residual after the
  drivers' calibration, random walks with the configured densities. Readings are
  w_m = w + b_g and a_m = f(r_a) + b_a (the drivers already removed S, k T and b).
- b_m, magnetometer bias (uT, {B}): the residual hard iron after calibration, a slow
  random walk; observable whenever the vehicle turns.
- d, the model's linear acceleration error (m/s^2, {B}): dv/dt = model + d, a first-order
  Gauss-Markov process. It is the part of the vehicle's acceleration that the (uncertain)
  parameters get wrong; the accelerometer sees it, so it is estimated, not assumed white.

- d_w, the model's angular acceleration error (rad/s^2, {B}): dw/dt = model + d_w, the same
  Gauss-Markov form with a shorter correlation time (the moments the uncertain parameters
  get wrong - buoyancy righting moment, thrust, drag - change with every roll or thrust
  step). The gyro sees it at once; without it the accelerometer's lever-arm term
  dw/dt x r_a carries the model's error into tilt and, through d, into velocity.

- g_1..g_5, each thruster's relative static-thrust error (F_fwd, F_rev of ICD 1 and the
  unit's own): its force is F_i (1 + g_i), so dnu/dt gains M^-1 B_thr diag(F) g. A thrust
  error is a gain: as d or d_w (additive) it would be wrong after every thrust step, and
  the accelerometer's view of it leaks into velocity (the manoeuvre's roll steps, where
  port and starboard vertical thrusters differ by a few per cent). Constant parameters.

- e_si: the residual soft iron, a symmetric 3x3 E (six numbers: xx, yy, zz, xy, xz, yz),
  B_m = (I + E) R^T B_I + b_m. A few per cent of a 57 uT field is about 1 uT that changes
  with the attitude: as white magnetometer noise it would have to be large (slow heading
  and hard-iron learning), and what it leaves is correlated, so the hard iron converges to
  a wrong value with a confident sd. Constants, observable as the vehicle turns and tilts.
- z_0: the depth reading's zero offset (m), depth_m = h + z_0. Not observable (there is no
  other depth reference): a state so that the depth's sd includes what the depth sensor
  cannot tell, the error of the surface zero, a mean of ``surface_zero_samples`` readings
  (sd noise / sqrt(n)); without it the depth is over-confident (the 3 mm sd of the
  averaged readings against a zero that is itself uncertain by 1 mm). A scale state (water
  density) was tried: the model's heave velocity makes it observable in name only, and it
  absorbs model errors (survey depth RMS 3.5 -> 7 mm).

Covariance: error state [dv, dw, dr, dtheta, dT, db_g, db_a, dd, db_m, dd_w, dg_1..5,
dz_0, de_si] (40 numbers), the
attitude as a rotation vector in {B}, q = q_hat (x) exp(dtheta) (ekf/quat.quat_tangent).
After each update the error is injected into the nominal state and q renormalised.

Two process models (the ``mode``):

- "model": MODELS.md 2, the vehicle dynamics with the five thruster forces as input, Euler
  step [3.1 (4)]; the accelerometer, gyro and temperature are measurements (one 7-vector a
  conversion) through the sensor models, the accelerometer's dnu/dt from the process model.
- "kinematic": no thrust to drive the model (THRUST_CMD silent or thrusters disabled), so
  the IMU drives the kinematics: dq/dt from the gyro less b_g, dv/dt from the specific force
  less b_a plus gravity (strapdown). Velocity then has no reference but depth and the
  rest/bounded-motion pseudo-measurements of the estimator.

Speed: predict and update work on preallocated arrays with the few numpy calls they need;
filterpy's attributes (x, P, F, Q, R, y, S, SI, K) are kept current so that its
``mahalanobis`` and friends work, but its generic ``update`` (deepcopy, scipy inv) is not on
the 100 Hz path. bench/bench_estimator.py compares with a textbook filterpy EKF.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.linalg.lapack import dgesv as _dgesv
from scipy.stats import chi2

from drivers.icd import G
from ekf.dynamics import VehicleModel
from ekf.quat import euler_from_quat, euler_jacobian, quat_from_euler, quat_tangent
from ekf.sensors import SensorModels, wrap_pi
from ekf.state import IQ, IT, NX
from gateway.config import Calibration, Config

# ---------------------------------------------------------------- error-state layout
EV, EW, ER, ETH = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
ET = 12
EBG, EBA, ED, EBM = slice(13, 16), slice(16, 19), slice(19, 22), slice(22, 25)
EDW = slice(25, 28)
ETG = slice(28, 33)
EZ0 = 33
ESI = slice(34, 40)
NE = 40
_ND = 12   # error states whose rows of F are not diagonal (v, w, r, theta): the rest of F is fixed
# Nominal layout: the 14 of ekf/state.py, then b_g, b_a, d, b_m, d_w, g_1..5, z_0, e_si.
NBG, NBA, ND, NBM = slice(14, 17), slice(17, 20), slice(20, 23), slice(23, 26)
NDW = slice(26, 29)
NTG = slice(29, 34)
NZ0 = 34
NSI = slice(35, 41)
NN = 41
MODES = ("model", "kinematic")
_EYES = {m: np.eye(m) for m in range(1, 8)}


def nominal_calibration(cfg: Config) -> Config:
    """The configuration with the unit calibration set to nominal: the drivers publish
    calibrated samples (drivers/motionpak.py, drivers/tcm2.py), so the filter's sensor
    models must not apply S, k, b or the iron terms a second time (ekf/sensors.py)."""
    eye = np.eye(3)
    zero = np.zeros(3)
    cal = Calibration(accel_sensitivity=eye, accel_temp_coeff_m_s2_per_c=zero, accel_bias_m_s2=zero,
                      gyro_sensitivity=eye, gyro_temp_coeff_rad_s_per_c=zero, gyro_bias_rad_s=zero,
                      depth_bias_m=0.0, mag_hard_iron_ut=zero, mag_soft_iron=eye)
    return cfg.replace(calibration=cal)


def _skew_into(M: np.ndarray, r0: int, c0: int, a0: float, a1: float, a2: float, s: float = 1.0) -> None:
    """M[r0:r0+3, c0:c0+3] = s * S(a) (S(a) b = a x b), element by element (cheaper than numpy)."""
    M[r0, c0 + 1] = -s * a2
    M[r0, c0 + 2] = s * a1
    M[r0 + 1, c0] = s * a2
    M[r0 + 1, c0 + 2] = -s * a0
    M[r0 + 2, c0] = -s * a1
    M[r0 + 2, c0 + 1] = s * a0


def _position_attitude_rows(A: np.ndarray, R, v0: float, v1: float, v2: float,
                            w0: float, w1: float, w2: float) -> None:
    """The error rows both modes share: d(dr)/dt = R dv - R S(v) dth and d(dth)/dt = -S(w) dth
    (their bias and model-error columns are constant and set once). Element by element:
    numpy block ops cost more at this size."""
    for i in range(3):
        a, b, c = R[3 * i], R[3 * i + 1], R[3 * i + 2]
        A[6 + i, 0], A[6 + i, 1], A[6 + i, 2] = a, b, c
        # -(R S(v))_i = -[b v2 - c v1, c v0 - a v2, a v1 - b v0]
        A[6 + i, 9], A[6 + i, 10], A[6 + i, 11] = c * v1 - b * v2, a * v2 - c * v0, b * v0 - a * v1
    _skew_into(A, 9, 9, w0, w1, w2, -1.0)


def _qmul_exp(q: np.ndarray, r0: float, r1: float, r2: float) -> None:
    """q <- q (x) exp(r) in place (exp of a rotation vector, ekf.quat.quat_exp), renormalised."""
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


def _rot(q) -> tuple:
    """R(q) as 9 floats, row major ({B} to NED)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@dataclasses.dataclass
class Innovation:
    """The outcome of one measurement update (what health reports)."""
    sensor: str
    nis: float          # normalised innovation squared, y^T S^-1 y
    ratio: float        # nis / gate threshold: 1 at the gate
    accepted: bool


class KambaraEKF(ExtendedKalmanFilter):
    """Error-state EKF over [v, w, r, q, T] and the additions of the module docstring."""

    def __init__(self, cfg: Config):
        super().__init__(dim_x=NE, dim_z=7)
        self.cfg = cfg
        est, mp = cfg.estimator, cfg.sensors.motionpak
        self.model = VehicleModel(cfg)
        self.sensors = SensorModels(nominal_calibration(cfg))
        self.r_a = np.array(mp.lever_arm_m, dtype=float)
        self.xn = np.zeros(NN)
        self.xn[9] = 1.0
        self.P = np.eye(NE)
        self.F = np.eye(NE)
        self.mode = "kinematic"
        scale = est.process_noise_scale
        # Continuous process-noise densities (squared), MODELS.md 3's sensor noise and the
        # configured model uncertainty. Discretised per step as q dt.
        self.q_gyro = mp.gyro_noise_density_rad_s_sqrt_hz ** 2 * scale
        self.q_accel = mp.accel_noise_density_m_s2_sqrt_hz ** 2 * scale
        self.q_bg = mp.gyro_bias_random_walk_rad_s2_sqrt_hz ** 2 * scale
        self.q_ba = mp.accel_bias_random_walk_m_s3_sqrt_hz ** 2 * scale
        self.q_temp = est.temperature_random_walk_c_sqrt_s ** 2 * scale
        self.q_bm = est.mag_bias_random_walk_ut_sqrt_s ** 2 * scale
        self.q_model_ang = est.model_angular_accel_noise_rad_s2_sqrt_hz ** 2 * scale
        self.q_model_lin_white = est.model_accel_noise_m_s2_sqrt_hz ** 2 * scale
        self.tau_d = est.model_accel_error_tau_s
        self.sd_d = est.model_accel_error_sd_m_s2
        self.tau_dw = est.model_angular_accel_error_tau_s
        self.sd_dw = est.model_angular_accel_error_sd_rad_s2
        self.sd_tg = est.thrust_gain_sd
        self.sd_si = est.mag_soft_iron_sd
        self._minv_b_t = self.model._minv_b.T.copy()
        self._tg_rows = np.zeros((5, 6))   # d nu_dot / d g_i at the current thrust, as rows
        self.q_clip = est.clipped_rate_sd_rad_s ** 2
        self.gyro_scale_sd = est.gyro_scale_sd
        self.rel_model = est.model_relative_error
        self.r_mag = cfg.sensors.tcm2.field_noise_ut ** 2 + est.mag_model_error_ut ** 2
        self._sd_d2 = np.full(3, self.sd_d ** 2)
        self._sd_dw2 = np.full(3, self.sd_dw ** 2)
        self._m_lin = np.diagonal(self.model.M)[0:3].copy()
        self._m_ang = np.diagonal(self.model.M)[3:6].copy()
        self.gate_p = est.gate_probability
        dep = cfg.sensors.depth
        self._depth_zero_var = dep.noise_m ** 2 / max(1, dep.surface_zero_samples)
        self._gate = {}
        self.rate_hz = mp.rate_hz
        self.t = None               # filter (sensor) time of the state
        self.force_n = np.zeros(5)  # thruster forces after the first-order lag
        self.nu_dot = np.zeros(6)   # dnu/dt of the process model at the current state
        self._jac = None            # cached (d nu_dot/d nu, d nu_dot/d q)
        self._jac_age = 0
        self.jacobian_every = max(1, int(est.model_jacobian_every))
        self.last_innovation: dict[str, Innovation] = {}
        self._eye = np.eye(NE)
        # Model-mode A: constant entries once, the rest overwritten per step / relinearisation.
        self._A_model = np.zeros((NE, NE))
        self._A_model[0, 19] = self._A_model[1, 20] = self._A_model[2, 21] = 1.0   # d enters dv/dt
        self._A_model[3, 25] = self._A_model[4, 26] = self._A_model[5, 27] = 1.0   # d_w enters dw/dt
        self._A_model[9, 3] = self._A_model[10, 4] = self._A_model[11, 5] = 1.0    # dth/dt = dw
        # Model mode: the model's white acceleration errors drive v and w.
        self._qc_model = self._constant_noise_diagonal((EV, self.q_model_lin_white), (EW, self.q_model_ang))
        self._A_kin = np.zeros((NE, NE))
        for i in range(3):
            self._A_kin[i, 16 + i] = -1.0     # -db_a
            self._A_kin[9 + i, 13 + i] = -1.0  # -db_g
        # Kinematic mode: the IMU's white noise drives v (accelerometer) and theta (gyro).
        self._qc_kin = self._constant_noise_diagonal((EV, self.q_accel), (ETH, self.q_gyro))
        self._r_gyro_sample = self.q_gyro * self.rate_hz   # kinematic mode: w's white part, one sample
        # IMU measurement: H rows for gyro (w + b_g), accelerometer (filled per update), T.
        H = np.zeros((7, NE))
        for i in range(3):
            H[i, 3 + i] = H[i, 13 + i] = 1.0
            H[3 + i, 16 + i] = 1.0
        H[6, ET] = 1.0
        self._H_imu = H
        # R of one conversion: a white density N (per sqrt Hz) sampled at rate f has variance
        # N^2 f. The accelerometer adds the model's white angular-acceleration error seen at the
        # lever arm (dw/dt x r_a [4.1]), which the process noise puts on w, not on dnu/dt.
        self._R_imu = np.array([self.q_gyro * self.rate_hz] * 3
                               + [self.q_accel * self.rate_hz + self.q_model_ang * self.rate_hz
                                  * float(self.r_a @ self.r_a)] * 3
                               + [mp.temperature_noise_c ** 2])

    def _constant_noise_diagonal(self, *driven: tuple[slice, float]) -> np.ndarray:
        """The constant part of a mode's process noise, continuous densities (per second) on
        the error-state diagonal: the random walks both modes share (T, b_g, b_a, b_m) and the
        mode's ``driven`` (block, density) pairs. Discretised per step as q dt; the state-
        dependent parts (d, d_w, rate-proportional terms) are added in the predicts."""
        q = np.zeros(NE)
        q[ET], q[EBG], q[EBA], q[EBM] = self.q_temp, self.q_bg, self.q_ba, self.q_bm
        for block, density in driven:
            q[block] = density
        return q

    # ------------------------------------------------------------------ state access

    @property
    def q(self) -> np.ndarray:
        return self.xn[9:13]

    def state14(self) -> np.ndarray:
        return self.xn[:NX]

    def gate(self, dof: int) -> float:
        g = self._gate.get(dof)
        if g is None:
            g = self._gate[dof] = float(chi2.ppf(self.gate_p, dof))
        return g

    def initialise(self, t_s: float, q: np.ndarray, *, depth_m: float = 0.0, temperature_c: float = 20.0,
                   sd: dict | None = None, biases: tuple | None = None) -> None:
        """Start from attitude q at rest; ``sd`` overrides the initial standard deviations."""
        est = self.cfg.estimator
        self.xn[:] = 0.0
        self.xn[9:13] = q / np.linalg.norm(q)
        self.xn[8] = depth_m
        self.xn[IT] = temperature_c
        if biases is not None:
            self.xn[NBG], self.xn[NBA], self.xn[NBM] = biases[:3]
            if len(biases) > 3:
                self.xn[NTG], self.xn[NZ0], self.xn[NSI] = biases[3:6]
        s = dict(v=est.initial_velocity_sd_m_s, w=0.05, r=0.0, z=est.initial_depth_sd_m,
                 tilt=math.radians(est.initial_tilt_sd_deg), yaw=math.pi,
                 T=1.0, bg=est.gyro_bias_sd_rad_s, ba=est.accel_bias_sd_m_s2, d=self.sd_d,
                 bm=est.mag_bias_sd_ut, dw=self.sd_dw, tg=self.sd_tg, si=self.sd_si)
        s.update(sd or {})
        P = np.zeros((NE, NE))
        d = np.diagonal(P).copy()
        d[EV], d[EW], d[6:8], d[8] = s["v"] ** 2, s["w"] ** 2, max(s["r"], 1e-3) ** 2, s["z"] ** 2
        d[ET], d[EBG], d[EBA], d[ED] = s["T"] ** 2, s["bg"] ** 2, s["ba"] ** 2, s["d"] ** 2
        d[EBM] = s["bm"] ** 2
        d[EDW] = s["dw"] ** 2
        d[ETG] = s["tg"] ** 2
        d[EZ0] = self._depth_zero_var
        d[ESI] = s["si"] ** 2
        P[np.diag_indices(NE)] = d
        # Attitude: tilt and heading sds given in NED axes, mapped into the {B} rotation vector.
        R = np.array(_rot(self.xn[9:13])).reshape(3, 3)
        P[ETH, ETH] = R.T @ np.diag([s["tilt"] ** 2, s["tilt"] ** 2, s["yaw"] ** 2]) @ R
        self.P = P
        self.t = t_s
        self.force_n[:] = 0.0
        self._jac = None
        self.nu_dot[:] = 0.0

    # ------------------------------------------------------------------ predict

    def predict_kinematic(self, t_s: float, rate_body_rad_s, specific_force_m_s2, clipped=(False,) * 3,
                          accel_clipped=False) -> None:
        """IMU-driven step to ``t_s``: attitude from the gyro less b_g (exact exponential),
        body velocity from the specific force less b_a plus gravity, position from R v.

            dv/dt = f(r_a) - w x (w x r_a) + g R^T e_z - w x v,   dr/dt = R v,
            q <- q (x) exp(w dt)

        The error dynamics (A below) are those of the same equations."""
        dt = t_s - self.t
        if dt <= 0.0:
            return
        xn = self.xn
        bg0, bg1, bg2 = xn[14], xn[15], xn[16]
        w0 = rate_body_rad_s[0] - bg0
        w1 = rate_body_rad_s[1] - bg1
        w2 = rate_body_rad_s[2] - bg2
        ra0, ra1, ra2 = self.r_a[0], self.r_a[1], self.r_a[2]
        # w x (w x r_a): the centripetal part of the lever-arm acceleration (dw/dt x r_a is
        # not known in this mode; its spread is in the velocity noise).
        c0, c1, c2 = w1 * ra2 - w2 * ra1, w2 * ra0 - w0 * ra2, w0 * ra1 - w1 * ra0
        f0 = specific_force_m_s2[0] - xn[17] - (w1 * c2 - w2 * c1)
        f1 = specific_force_m_s2[1] - xn[18] - (w2 * c0 - w0 * c2)
        f2 = specific_force_m_s2[2] - xn[19] - (w0 * c1 - w1 * c0)
        R = _rot(xn[9:13])
        k0, k1, k2 = R[6], R[7], R[8]          # R^T e_z: down in {B}
        v0, v1, v2 = xn[0], xn[1], xn[2]
        a0 = f0 + G * k0 - (w1 * v2 - w2 * v1)
        a1 = f1 + G * k1 - (w2 * v0 - w0 * v2)
        a2 = f2 + G * k2 - (w0 * v1 - w1 * v0)
        n0, n1, n2 = v0 + a0 * dt, v1 + a1 * dt, v2 + a2 * dt
        m0, m1, m2 = 0.5 * (v0 + n0), 0.5 * (v1 + n1), 0.5 * (v2 + n2)
        xn[6] += (R[0] * m0 + R[1] * m1 + R[2] * m2) * dt
        xn[7] += (R[3] * m0 + R[4] * m1 + R[5] * m2) * dt
        xn[8] += (R[6] * m0 + R[7] * m1 + R[8] * m2) * dt
        xn[0], xn[1], xn[2] = n0, n1, n2
        xn[3], xn[4], xn[5] = w0, w1, w2
        _qmul_exp(xn[9:13], w0 * dt, w1 * dt, w2 * dt)
        self.nu_dot[0], self.nu_dot[1], self.nu_dot[2] = a0, a1, a2
        # Error dynamics, F = I + A dt (dw = -db_g in this mode):
        #   d(dv)/dt = -S(w) dv + g S(k) dth - S(v) db_g - db_a
        #   d(dr)/dt = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth - db_g
        A = self._A_kin
        _skew_into(A, 0, 0, w0, w1, w2, -1.0)
        _skew_into(A, 0, 9, k0, k1, k2, G)
        _skew_into(A, 0, 13, v0, v1, v2, -1.0)
        _position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2)
        F = self.F
        np.multiply(A[:_ND], dt, out=F[:_ND])
        F[:_ND] += self._eye[:_ND]
        F[19, 19] = F[20, 20] = F[21, 21] = F[25, 25] = F[26, 26] = F[27, 27] = 1.0   # d, d_w held
        P = F @ self.P @ F.T
        qd = self._qc_kin * dt
        qd[0:3] += self.q_gyro * (v0 * v0 + v1 * v1 + v2 * v2) * dt
        if accel_clipped:
            qd[0:3] += 3.0 * self.q_accel * dt
        if self.gyro_scale_sd > 0.0:
            qd[9:12] += self.gyro_scale_sd ** 2 * (w0 * w0 + w1 * w1 + w2 * w2) * dt
        for i in range(3):
            if clipped[i]:
                qd[9 + i] += self.q_clip * dt * dt
        P.ravel()[::NE + 1] += qd
        # Rate error in this mode is -db_g plus the gyro's white noise over one sample.
        P[3:6, :] = -P[13:16, :]
        P[:, 3:6] = -P[:, 13:16]
        P[3:6, 3:6] = P[13:16, 13:16]
        P[3, 3] += self._r_gyro_sample
        P[4, 4] += self._r_gyro_sample
        P[5, 5] += self._r_gyro_sample
        self.P = P
        self.t = t_s

    def set_thrust(self, force_cmd_n, dt: float) -> None:
        """First-order thruster lag (ICD 1, time constant): the model's input follows the
        static thrust of THRUST_CMD as F <- F + (1 - exp(-dt/tau)) (F_cmd - F)."""
        tau = self.cfg.thrusters.time_constant_s
        a = 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)
        self.force_n += a * (np.asarray(force_cmd_n, dtype=float) - self.force_n)

    def predict_model(self, t_s: float, force_cmd_n) -> None:
        """Vehicle-dynamics step to ``t_s`` (MODELS.md 2, the paper's first-order Euler step):
        nu += dt (nu_dot(nu, q, F (1 + g)) + [d; d_w]), r += dt R v, q <- q (x) exp(w dt),
        d <- exp(-dt/tau_d) d, d_w <- exp(-dt/tau_dw) d_w.  Error dynamics, F = I + A dt:

            d(dnu)/dt = J_nu dnu + J_q Xi(q) dth + [dd; dd_w] + M^-1 B_thr diag(F) dg
                                                                (VehicleModel.nu_dot_jacobian)
            d(dr)/dt  = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth + dw,   dd: Gauss-Markov

        The model Jacobian (and d's force-scaled spread) is re-linearised every
        ``model_jacobian_every`` steps: it changes on the vehicle's time scales, not 10 ms."""
        dt = t_s - self.t
        if dt <= 0.0:
            return
        self.set_thrust(force_cmd_n, dt)
        xn = self.xn
        q = xn[9:13]
        nu = xn[0:6]
        nd = self.model.nu_dot(nu, q, self.force_n)
        # thrust gains: M^-1 B_thr F+ and M^-1 B_thr F- (columns of A and of the chained H)
        f = self.force_n
        rows = self._tg_rows
        np.multiply(self._minv_b_t, f[:, None], out=rows)
        nd += xn[NTG] @ rows
        A = self._A_model
        if self._jac is None or self._jac_age >= self.jacobian_every:
            self._relinearise()
        self._jac_age += 1
        nd[0:3] += xn[20:23]
        nd[3:6] += xn[26:29]
        self.nu_dot[:] = nd
        R = _rot(q)
        A[0:6, ETG] = rows.T
        v0, v1, v2 = xn[0], xn[1], xn[2]
        w0, w1, w2 = xn[3], xn[4], xn[5]
        xn[6] += (R[0] * v0 + R[1] * v1 + R[2] * v2) * dt
        xn[7] += (R[3] * v0 + R[4] * v1 + R[5] * v2) * dt
        xn[8] += (R[6] * v0 + R[7] * v1 + R[8] * v2) * dt
        xn[0:6] += nd * dt
        _qmul_exp(q, w0 * dt, w1 * dt, w2 * dt)
        phi = math.exp(-dt / self.tau_d)
        xn[20:23] *= phi
        phw = math.exp(-dt / self.tau_dw)
        xn[26:29] *= phw
        _position_attitude_rows(A, R, v0, v1, v2, w0, w1, w2)
        F = self.F
        np.multiply(A[:_ND], dt, out=F[:_ND])
        F[:_ND] += self._eye[:_ND]
        F[19, 19] = F[20, 20] = F[21, 21] = phi
        F[25, 25] = F[26, 26] = F[27, 27] = phw
        P = F @ self.P @ F.T   # dense: BLAS at 40x40 (7 us) beats a block form in numpy (8 us)
        qd = self._qc_model * dt
        qd[19:22] = self._sd_d2 * (1.0 - phi * phi)
        qd[25:28] = self._sd_dw2 * (1.0 - phw * phw)
        if self.gyro_scale_sd > 0.0:
            qd[9:12] += self.gyro_scale_sd ** 2 * (w0 * w0 + w1 * w1 + w2 * w2) * dt
        P.ravel()[::NE + 1] += qd
        self.P = P
        self.t = t_s

    def _relinearise(self) -> None:
        """Model Jacobian blocks of A and the model-error spread, at the current state."""
        xn = self.xn
        q, nu = xn[9:13], xn[0:6]
        j_nu, j_q = self.model.nu_dot_jacobian(nu, q, self.force_n)
        self._jac = (j_nu, j_q)
        self._jac_age = 0
        A = self._A_model
        A[0:6, 0:6] = j_nu
        A[0:6, 9:12] = j_q @ quat_tangent(q)
        # The model-error state's spread follows the forces the uncertain parameters
        # scale (thrust, drag): sd^2 = floor^2 + (rel |F| / m)^2 per linear axis.
        m = self.model
        v = nu[0:3]
        f_abs = np.abs(m.tau_thrusters(self.force_n)[0:3]) + np.abs(np.abs(v) * (m.D_quad[0:3] @ nu)) \
            + np.abs(m.D_lin[0:3] * v)
        self._sd_d2 = self.sd_d ** 2 + (self.rel_model * f_abs / self._m_lin) ** 2
        # d_w likewise from the moments: thrust, drag and the buoyancy righting moment.
        w = nu[3:6]
        k = _rot(q)[6:9]
        m_abs = np.abs(m.tau_thrusters(self.force_n)[3:6]) + np.abs(np.abs(w) * (m.D_quad[3:6] @ nu)) \
            + np.abs(m.D_lin[3:6] * w) + np.abs(m.G_k[3:6] @ k)
        self._sd_dw2 = self.sd_dw ** 2 + (self.rel_model * m_abs / self._m_ang) ** 2

    def enter_model_mode(self) -> None:
        """Kinematic -> model: the model-error states start again from zero (its meaning
        changed while the thrust was unknown) and the model is re-linearised at the current
        state: A's model blocks, the cached Jacobian (the first accelerometer update needs
        it) and the model-error spread, all from now, not from the last model-mode stint."""
        for nom, err, sd in ((ND, ED, self.sd_d), (NDW, EDW, self.sd_dw)):
            self.xn[nom] = 0.0
            self.P[err, :] = 0.0
            self.P[:, err] = 0.0
            self.P[err, err] = np.eye(3) * sd ** 2
        self._relinearise()
        self.mode = "model"

    def enter_kinematic_mode(self) -> None:
        self.mode = "kinematic"

    # ------------------------------------------------------------------ update machinery

    def _to_error(self, H14: np.ndarray) -> np.ndarray:
        """A 14-state Jacobian (rows x 14, q in raw components) as rows x NE (error state)."""
        H = np.zeros((H14.shape[0], NE))
        H[:, 0:9] = H14[:, 0:9]
        H[:, ETH] = H14[:, IQ] @ quat_tangent(self.xn[9:13])
        H[:, ET] = H14[:, IT]
        return H

    def fuse(self, sensor: str, y: np.ndarray, H: np.ndarray, Rdiag: np.ndarray, *, gate: bool = True,
             gate_scale: float = 1.0) -> Innovation:
        """Kalman update with innovation y = z - h(x), Jacobian H (error state), diagonal R.

        Chi-square gate: NIS = y^T S^-1 y against chi2.ppf(gate_probability, dim); a rejected
        measurement leaves the state untouched. The covariance update is the short form
        P - K S K^T, symmetrised (cheaper than Joseph; the PD guard in the estimator checks)."""
        P = self.P
        PHt = P @ H.T
        S = H @ PHt
        m = len(y)
        S.ravel()[::m + 1] += Rdiag
        if m == 1:
            s = S[0, 0]
            SI = np.array([[1.0 / s]])
            nis = y[0] * y[0] / s
        else:
            SI = _dgesv(S, _EYES[m])[2]
            nis = float(y @ SI @ y)
        thr = self.gate(len(y)) * gate_scale
        inn = Innovation(sensor, nis, nis / thr, True)
        self.last_innovation[sensor] = inn
        self.y, self.S, self.SI = y, S, SI
        if gate and not nis <= thr:   # also catches a NaN nis
            inn.accepted = False
            return inn
        K = PHt @ SI
        self.K = K
        dx = K @ y
        P -= K @ PHt.T
        P += P.T
        P *= 0.5
        self.inject(dx)
        return inn

    def inject(self, dx: np.ndarray) -> None:
        """Nominal <- nominal (+) error: additive except q <- q (x) exp(dtheta)."""
        xn = self.xn
        xn[0:9] += dx[0:9]
        _qmul_exp(xn[9:13], dx[9], dx[10], dx[11])
        xn[IT] += dx[ET]
        xn[14:41] += dx[13:40]

    # ------------------------------------------------------------------ measurements

    def update_imu(self, rate_body_rad_s, specific_force_m_s2, temperature_c, *, gyro_ok=(True,) * 3,
                   accel_ok=(True,) * 3) -> Innovation:
        """Model mode: gyro, accelerometer and temperature of one conversion as one measurement.

            w_m = w + b_g,   a_m = f(r_a; nu, dnu/dt, q) + b_a,   T_m = T     [4.1, 4.2]

        dnu/dt is the process model's (so the accelerometer's Jacobian is chained through
        d nu_dot/dx, SensorModels.chain, and dh/dd = dh/d(dv/dt)); a clipped or missing axis
        is left out."""
        xn = self.xn
        sm = self.sensors
        if self._jac is None:
            self._relinearise()
        H = self._H_imu
        z = [0.0] * 7
        h = [0.0] * 7
        if rate_body_rad_s is not None:
            for i in range(3):
                z[i] = rate_body_rad_s[i]
                h[i] = xn[3 + i] + xn[14 + i]
        if specific_force_m_s2 is not None:
            h_a, Hx_a, Hn_a = sm.accelerometer(xn[:NX], self.nu_dot)
            j_nu, j_q = self._jac
            Hc = SensorModels.chain(Hx_a, Hn_a, j_nu, j_q)
            H[3:6, 0:9] = Hc[:, 0:9]
            H[3:6, 9:12] = Hc[:, 9:13] @ quat_tangent(xn[9:13])
            H[3:6, 12] = Hc[:, 13]
            H[3:6, 19:22] = Hn_a[:, 0:3]
            H[3:6, 25:28] = Hn_a[:, 3:6]
            H[3:6, ETG] = Hn_a @ self._tg_rows.T
            for i in range(3):
                z[3 + i] = specific_force_m_s2[i]
                h[3 + i] = h_a[i] + xn[17 + i]
        if temperature_c is not None:
            z[6] = temperature_c
            h[6] = xn[IT]
        keep = [i for i, ok in enumerate((*(rate_body_rad_s is not None and g for g in gyro_ok),
                                          *(specific_force_m_s2 is not None and a for a in accel_ok),
                                          temperature_c is not None)) if ok]
        if not keep:
            return Innovation("imu", 0.0, 0.0, True)
        y = np.subtract(z, h)
        if len(keep) == 7:
            return self.fuse("imu", y, H, self._R_imu, gate_scale=self.cfg.estimator.imu_gate_scale)
        return self.fuse("imu", y[keep], H[keep], self._R_imu[keep], gate_scale=self.cfg.estimator.imu_gate_scale)

    def update_temperature(self, temperature_c: float) -> None:
        """Kinematic mode: T is decoupled from the rest, a scalar Kalman update on its own."""
        P = self.P
        r = self.cfg.sensors.motionpak.temperature_noise_c ** 2
        p = P[ET, ET]
        k = p / (p + r)
        self.xn[IT] += k * (temperature_c - self.xn[IT])
        P[ET, :] *= 1.0 - k
        P[:, ET] *= 1.0 - k
        P[ET, ET] = p * r / (p + r)

    def update_depth(self, depth_m: float) -> Innovation:
        """depth_m = r_z + [R(q) r_d]_z + z_0 (ekf/sensors.py depth)."""
        h, H14 = self.sensors.depth(self.xn[:NX])
        H = self._to_error(H14)
        H[0, EZ0] = 1.0
        return self.fuse("depth", np.array([depth_m - h[0] - self.xn[NZ0]]), H,
                         np.array([self.cfg.sensors.depth.noise_m ** 2]))

    def update_magnetometer(self, field_body_ut) -> Innovation:
        """B_m = (I + E) R(q)^T B_I + b_m (site field, declination included), uT: the vector
        form, with the residual soft iron E and hard iron b_m states."""
        xn = self.xn
        b, H14 = self.sensors.magnetometer(xn[:NX])   # nominal calibration: b = R^T B_I
        H = self._to_error(H14)
        exx, eyy, ezz, exy, exz, eyz = xn[35:41]
        S = np.array([[1.0 + exx, exy, exz], [exy, 1.0 + eyy, eyz], [exz, eyz, 1.0 + ezz]])
        H[:, ETH] = S @ H[:, ETH]
        H[0, 22] = H[1, 23] = H[2, 24] = 1.0
        b0, b1, b2 = b[0], b[1], b[2]
        # d(E b)/d(exx, eyy, ezz, exy, exz, eyz)
        H[:, ESI] = ((b0, 0.0, 0.0, b1, b2, 0.0), (0.0, b1, 0.0, b0, 0.0, b2), (0.0, 0.0, b2, 0.0, b0, b1))
        y = np.asarray(field_body_ut, dtype=float) - S @ b - xn[NBM]
        return self.fuse("magnetometer", y, H, np.full(3, self.r_mag))

    def update_inclinometer(self, pitch_rad: float, roll_rad: float) -> Innovation:
        """Acceleration-compensated inclinometer (model mode): roll and pitch as the direction
        of the modelled specific force at r_c (ekf/sensors.py tcm2_inclinometer)."""
        h, Hx, Hn = self.sensors.tcm2_inclinometer(self.xn[:NX], self.nu_dot)
        j_nu, j_q = self._jac
        H = self._to_error(SensorModels.chain(Hx, Hn, j_nu, j_q))
        H[:, ED] = Hn[:, 0:3]
        H[:, EDW] = Hn[:, 3:6]
        H[:, ETG] = Hn @ self._tg_rows.T
        y = wrap_pi(np.array([pitch_rad, roll_rad]) - h)
        sd = math.radians(self.cfg.sensors.tcm2.tilt_noise_deg)
        return self.fuse("inclinometer", y, H, np.full(2, sd * sd))

    def update_euler(self, heading_mag_rad: float | None, pitch_rad: float | None,
                     roll_rad: float | None) -> Innovation:
        """The plain option: the TCM2's own heading (magnetic), pitch and roll as Z-Y-X Euler
        angles of the module (ekf/sensors.py tcm2_euler), accelerations ignored."""
        h, H14 = self.sensors.tcm2_euler(self.xn[:NX])
        H = self._to_error(H14)
        tc = self.cfg.sensors.tcm2
        sh, st = math.radians(tc.heading_noise_deg), math.radians(tc.tilt_noise_deg)
        z, rows, R = [], [], []
        for i, (val, sd) in enumerate(((heading_mag_rad, sh), (pitch_rad, st), (roll_rad, st))):
            if val is not None:
                z.append(val - h[i])
                rows.append(i)
                R.append(sd * sd)
        if not rows:
            return Innovation("euler", 0.0, 0.0, True)
        y = wrap_pi(np.array(z))
        return self.fuse("euler", y, H[rows], np.array(R))

    def update_velocity(self, sensor: str, v_body_m_s, sd_m_s: float, gate: bool = True) -> Innovation:
        """Pseudo-measurement of the body velocity (zero at rest, bounded motion)."""
        H = np.zeros((3, NE))
        H[0, 0] = H[1, 1] = H[2, 2] = 1.0
        y = np.asarray(v_body_m_s, dtype=float) - self.xn[0:3]
        return self.fuse(sensor, y, H, np.full(3, sd_m_s * sd_m_s), gate=gate)

    def update_position(self, sensor: str, r_ned_m, sd_m: float, axes=(0, 1, 2), gate: bool = True) -> Innovation:
        """Pseudo-measurement of the position (bounded motion about a point)."""
        H = np.zeros((len(axes), NE))
        for i, a in enumerate(axes):
            H[i, 6 + a] = 1.0
        y = np.asarray(r_ned_m, dtype=float)[list(axes)] - self.xn[[6 + a for a in axes]]
        return self.fuse(sensor, y, H, np.full(len(axes), sd_m * sd_m), gate=gate)

    def update_zero_rate(self, rate_body_rad_s, sd_rad_s: float) -> Innovation:
        """At rest the true rate is zero: the gyro reading is its bias (w_m = 0 + b_g)."""
        H = np.zeros((3, NE))
        H[0, 13] = H[1, 14] = H[2, 15] = 1.0
        if self.mode == "model":
            H[0, 3] = H[1, 4] = H[2, 5] = 1.0
            h = self.xn[3:6] + self.xn[14:17]
        else:
            h = self.xn[14:17]
        y = np.asarray(rate_body_rad_s, dtype=float) - h
        return self.fuse("zero_rate", y, H, np.full(3, sd_rad_s * sd_rad_s))

    # ------------------------------------------------------------------ heading reset

    def set_heading(self, yaw_rad: float, sd_rad: float) -> None:
        """Replace the yaw (true heading) keeping roll and pitch; used when the heading is
        still unknown (start, reset) and the first magnetometer reading arrives."""
        roll, pitch, _ = euler_from_quat(self.xn[9:13])
        self.xn[9:13] = quat_from_euler(roll, pitch, yaw_rad)
        R = np.array(_rot(self.xn[9:13])).reshape(3, 3)
        Pth = self.P[ETH, ETH]
        # keep the tilt covariance (NED axes), set the heading one, no cross terms
        Pn = R @ Pth @ R.T
        Pn[2, :] = 0.0
        Pn[:, 2] = 0.0
        Pn[2, 2] = sd_rad * sd_rad
        self.P[ETH, :] = 0.0
        self.P[:, ETH] = 0.0
        self.P[ETH, ETH] = R.T @ Pn @ R

    def heading_sd_rad(self) -> float:
        """sd of the rotation about NED down (the heading), from the {B} rotation-vector block."""
        R = np.array(_rot(self.xn[9:13])).reshape(3, 3)
        d = R[2]  # down in {B} is R^T e_z; rotation about down = e_z^T R dth
        return math.sqrt(max(float(d @ self.P[ETH, ETH] @ d), 0.0))

    # ------------------------------------------------------------------ outputs

    def euler_deg_and_sd(self) -> tuple[np.ndarray, np.ndarray]:
        """Z-Y-X Euler angles (deg, yaw true heading 0..360) and their sds from the dtheta block."""
        q = self.xn[9:13]
        e = euler_from_quat(q)
        J = euler_jacobian(q) @ quat_tangent(q)
        C = J @ self.P[ETH, ETH] @ J.T
        sd = np.sqrt(np.maximum(np.diagonal(C), 0.0))
        deg = np.degrees(e)
        deg[2] %= 360.0
        return deg, np.degrees(sd)

    def euler_deg(self) -> tuple[float, float, float]:
        """Z-Y-X Euler angles in degrees (yaw 0..360), without the Jacobian work."""
        w, x, y, z = self.xn[9], self.xn[10], self.xn[11], self.xn[12]
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return math.degrees(roll), math.degrees(pitch), math.degrees(yaw) % 360.0

    def healthy(self) -> str:
        """'' if the state and covariance are finite, the covariance has a positive diagonal
        and q is unit; else the reason (the estimator then resets). Symmetry is not checked
        here: fuse() re-symmetrises P after every update."""
        xn, P = self.xn, self.P
        if not np.isfinite(xn).all():
            return "non-finite state"
        d = np.diagonal(P)
        if not np.isfinite(d).all() or not np.isfinite(P).all():
            return "non-finite covariance"
        if d.min() <= 0.0:
            return "covariance lost positive definiteness"
        if abs(float(xn[9:13] @ xn[9:13]) - 1.0) > 1e-6:
            return "quaternion not unit"
        return ""


def attitude_from_gravity_and_field(specific_force_m_s2, field_body_ut, declination_rad: float,
                                    field_ned_ut=None) -> np.ndarray:
    """q from a specific force at rest (reads -g along down) and, when given, the
    magnetometer (tilt-compensated heading, magnetic + declination = true)."""
    f = np.asarray(specific_force_m_s2, dtype=float)
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    yaw = 0.0
    if field_body_ut is not None:
        yaw = tilt_compensated_heading(field_body_ut, roll, pitch) + declination_rad
    return quat_from_euler(roll, pitch, yaw)


def tilt_compensated_heading(field_body_ut, roll_rad: float, pitch_rad: float) -> float:
    """Magnetic heading from a body-frame field and roll/pitch: level the field, atan2."""
    bx, by, bz = (float(b) for b in field_body_ut)
    cr, sr, cp, sp = math.cos(roll_rad), math.sin(roll_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    # R_y(pitch) R_x(roll) b: the field in the levelled (yaw-only) frame
    xh = cp * bx + sp * sr * by + sp * cr * bz
    yh = cr * by - sr * bz
    return math.atan2(-yh, xh)
