"""Kambara sensor models, docs/models.md section 3 (the paper's [4]), with analytic Jacobians.

Every model returns ``(h, H)``: the predicted reading and dh/dx (rows x 14, state order of
ekf/state.py). The two that depend on the acceleration (accelerometer, compensated
inclinometer) return ``(h, H_x, H_nudot)``, H_nudot = dh/d[dv/dt, dw/dt] (rows x 6); the
filter chains it through the process model, H = H_x + H_nudot [d nu_dot/dx] (see
``SensorModels.chain``). Jacobians in q are of the formulas in the raw four components (as
tests differentiate them); map them to a rotation-vector error with ekf.state.to_error_jacobians.

One implementation: the models and their Jacobians are ekf/kernels/models.py's compiled
functions, which the filter's kernels call too; these methods pack the configuration into
the same parameter vector once and call them (numba dispatchers run from Python).

Units: SI and radians (the drivers convert the TCM2's degrees), magnetic field in uT.
Calibration (S, k, b, iron) comes from ``cfg.calibration``: a filter fed already-calibrated
samples builds its SensorModels from a configuration whose calibration is nominal.
"""
from __future__ import annotations

import math

import numpy as np

from gateway.contract.icd import G
from ekf.kernels import models
from ekf.kernels import quaternion as kq
from ekf.kernels.layout import (PAR_ACCEL_BIAS, PAR_ACCEL_LEVER_ARM, PAR_ACCEL_SENSITIVITY, PAR_ACCEL_TEMP_COEFF,
                                PAR_DEPTH_BIAS, PAR_DEPTH_POSITION, PAR_GRAVITY, PAR_HARD_IRON, PAR_SITE_FIELD,
                                PAR_SIZE, PAR_SOFT_IRON, PAR_TCM2_POSITION, PAR_TCM2_ROTATION)
from ekf.quat import quat_right, rot_to_quat
from ekf.state import IQ, IT, IW, NX
from gateway.contract.config import Config

TWO_PI = 2.0 * math.pi


def wrap_pi(angle_rad):
    """Angle(s) wrapped to [-pi, pi): use it on heading innovations."""
    return (np.asarray(angle_rad) + math.pi) % TWO_PI - math.pi


def _vector(v) -> np.ndarray:
    """A state or reading as the kernels take it: float64, C-contiguous (no copy if it is)."""
    return np.ascontiguousarray(v, dtype=float)


class SensorModels:
    def __init__(self, cfg: Config):
        cal, sen = cfg.calibration, cfg.sensors
        self.S_a = np.array(cal.accel_sensitivity, dtype=float)
        self.k_a = np.array(cal.accel_temp_coeff_m_s2_per_c, dtype=float)
        self.b_a = np.array(cal.accel_bias_m_s2, dtype=float)
        self.r_a = np.array(sen.motionpak.lever_arm_m, dtype=float)
        self.S_w = np.array(cal.gyro_sensitivity, dtype=float)
        self.k_w = np.array(cal.gyro_temp_coeff_rad_s_per_c, dtype=float)
        self.b_w = np.array(cal.gyro_bias_rad_s, dtype=float)
        self.r_d = np.array(sen.depth.position_m, dtype=float)
        self.b_d = float(cal.depth_bias_m)
        self.r_c = np.array(sen.tcm2.position_m, dtype=float)
        self.R_BC = np.array(sen.tcm2.rotation_body_from_module, dtype=float)
        self.q_BC = rot_to_quat(self.R_BC)
        self._qr_BC = quat_right(self.q_BC)          # q_IC = q (x) q_BC = Rt(q_BC) q
        self.soft_iron = np.array(cal.mag_soft_iron, dtype=float)
        self.hard_iron_ut = np.array(cal.mag_hard_iron_ut, dtype=float)
        self.field_ned_ut = np.array(cfg.site.field_ned_ut, dtype=float)
        self.declination_rad = math.radians(cfg.site.declination_deg)
        self.par = np.zeros(PAR_SIZE)                 # the kernels' parameters (sensor section)
        self.pack(self.par)
        # Constant Jacobian blocks.
        self._h_gyro = np.zeros((3, NX))
        self._h_gyro[:, IW] = self.S_w
        self._h_gyro[:, IT] = self.k_w
        self._h_temp = np.zeros((1, NX))
        self._h_temp[0, IT] = 1.0
        self._rbc_identity = bool(np.array_equal(self.R_BC, np.eye(3)))

    def pack(self, par: np.ndarray, g: float = G) -> None:
        """The sensor section of the kernels' parameter vector (ekf/kernels/layout.py PARAMS),
        and g (the specific force's gravity)."""
        par[PAR_GRAVITY] = g
        for off, a in ((PAR_ACCEL_SENSITIVITY, self.S_a), (PAR_ACCEL_TEMP_COEFF, self.k_a), (PAR_ACCEL_BIAS, self.b_a),
                       (PAR_ACCEL_LEVER_ARM, self.r_a), (PAR_DEPTH_POSITION, self.r_d), (PAR_TCM2_POSITION, self.r_c),
                       (PAR_TCM2_ROTATION, self.R_BC), (PAR_SITE_FIELD, self.field_ned_ut),
                       (PAR_SOFT_IRON, self.soft_iron), (PAR_HARD_IRON, self.hard_iron_ut)):
            a = a.ravel()
            par[off:off + a.size] = a
        par[PAR_DEPTH_BIAS] = self.b_d

    # ------------------------------------------------------------------ MotionPak

    def specific_force(self, x, nu_dot, lever_arm_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Specific force at a point r of the body, in {B} [4.1]:
        f = (dv/dt + w x v) + dw/dt x r + w x (w x r) - g R(q)^T e_z.
        Returns (f, df/dx 3x14, df/dnu_dot 3x6) (ekf/kernels/models.py specific_force)."""
        r0, r1, r2 = (float(c) for c in lever_arm_m)
        f, dfx, dfn = np.empty(3), np.empty((3, NX)), np.empty((3, 6))
        models.specific_force(self.par[PAR_GRAVITY], _vector(x), _vector(nu_dot), r0, r1, r2, f, dfx)
        models.specific_force_nu_dot_jacobian(r0, r1, r2, dfn)
        return f, dfx, dfn

    def accelerometer(self, x, nu_dot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """a_m = S_a f(r_a) + k_a T + b_a [4.1], m/s^2, MotionPak axes = {B}.
        Returns (h, H_x 3x14, H_nudot 3x6) (ekf/kernels/models.py accelerometer_reading)."""
        h, Hx, Hn = np.empty(3), np.empty((3, NX)), np.empty((3, 6))
        models.accelerometer_reading(self.par, _vector(x), _vector(nu_dot), h, Hx, Hn)
        return h, Hx, Hn

    def gyro(self, x) -> tuple[np.ndarray, np.ndarray]:
        """w_m = S_w w + k_w T + b_w [4.2], rad/s."""
        x = np.asarray(x, dtype=float)
        return self.S_w @ x[IW] + self.k_w * float(x[IT]) + self.b_w, self._h_gyro.copy()

    def temperature(self, x) -> tuple[np.ndarray, np.ndarray]:
        """T_m = T (MotionPak ch6), deg C, shape (1,)."""
        return np.array([float(x[IT])]), self._h_temp.copy()

    # ------------------------------------------------------------------ depth

    def depth(self, x) -> tuple[np.ndarray, np.ndarray]:
        """depth_m = r_z + [R(q) r_d]_z + b_d (transducer below the surface zero), shape (1,)
        (ekf/kernels/models.py depth_reading)."""
        H = np.empty((1, NX))
        return np.array([models.depth_reading(self.par, _vector(x), H)]), H

    # ------------------------------------------------------------------ TCM2

    def tcm2_euler(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Plain (unaccelerated) TCM2 attitude: h = [heading_mag, pitch, roll] rad, word order C P R.

        The angles are the Z-Y-X Euler angles of the module, q_IC = q (x) q_BC
        (rotation_body_from_module; the identity nominally). heading_mag = yaw - declination
        (ICD 3: true = magnetic + declination), wrapped to [0, 2 pi) like the module's
        0-359.9 deg: wrap the innovation with wrap_pi. Pitch positive bow up, roll positive
        starboard down. No +/-50 deg clamp here: the driver flags out-of-range tilt."""
        q = np.asarray(x, dtype=float)[IQ]
        q_ic = q if self._rbc_identity else self._qr_BC @ q
        roll, pitch, yaw = kq.euler_angles(q_ic)
        J = np.array(kq.euler_jacobian_rows(q_ic))[::-1]    # rows heading (yaw), pitch, roll
        H = np.zeros((3, NX))
        H[:, IQ] = J if self._rbc_identity else J @ self._qr_BC
        return np.array([(yaw - self.declination_rad) % TWO_PI, pitch, roll]), H

    def tcm2_inclinometer(self, x, nu_dot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Acceleration-compensated inclinometer (docs/models.md 3, after Smith et al. 1999):
        h = [pitch, roll] rad (the order of tcm2_euler's h[1:]) as the module computes them
        from the specific force it feels at r_c, in its own axes f_C = R_BC^T f_B:
        pitch = atan2(fx, hypot(fy, fz)), roll = atan2(-fy, -fz) (the formulas of the data's
        meta.json "tcm2"). At rest these equal the Euler pitch and roll of the module.
        Returns (h, H_x 2x14, H_nudot 2x6) (ekf/kernels/models.py inclinometer_reading)."""
        h, Hx, Hn = np.empty(2), np.empty((2, NX)), np.empty((2, 6))
        models.inclinometer_reading(self.par, _vector(x), _vector(nu_dot), h, Hx, Hn)
        return h, Hx, Hn

    def magnetometer(self, x) -> tuple[np.ndarray, np.ndarray]:
        """B_m = soft (R(q)^T B_I) + hard, uT, in {B} (as the drivers publish it: module axes
        rotated by rotation_body_from_module; soft/hard iron are expressed in {B}).
        The module's own axes read R_BC^T B_m (ekf/kernels/models.py magnetometer_reading)."""
        h, H = np.empty(3), np.empty((3, NX))
        models.magnetometer_reading(self.par, _vector(x), h, H)
        return h, H

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def chain(H_x: np.ndarray, H_nudot: np.ndarray, nu_dot_jac_nu: np.ndarray,
              nu_dot_jac_q: np.ndarray) -> np.ndarray:
        """Total dh/dx when nu_dot comes from the process model (VehicleModel.nu_dot_jacobian):
        H = H_x + H_nudot [d nu_dot/d nu, 0, d nu_dot/d q, 0] (ekf/kernels/models.py
        chain_through_model)."""
        out = np.empty((len(H_x), NX))
        models.chain_through_model(_vector(H_x), _vector(H_nudot), _vector(nu_dot_jac_nu), _vector(nu_dot_jac_q), out)
        return out
