"""Kambara sensor models, MODELS.md section 3 (the paper's [4]), with analytic Jacobians.

Every model returns ``(h, H)``: the predicted reading and dh/dx (rows x 14, state order of
ekf/state.py). The two that depend on the acceleration (accelerometer, compensated
inclinometer) return ``(h, H_x, H_nudot)``, H_nudot = dh/d[dv/dt, dw/dt] (rows x 6); the
filter chains it through the process model, H = H_x + H_nudot [d nu_dot/dx] (see
``SensorModels.chain``). Jacobians in q are of the formulas in the raw four components (as
tests differentiate them); map them to a rotation-vector error with ekf.state.to_error_jacobians.

Units: SI and radians (the drivers convert the TCM2's degrees), magnetic field in uT.
Calibration (S, k, b, iron) comes from ``cfg.calibration``: a filter fed already-calibrated
samples builds its SensorModels from a configuration whose calibration is nominal.
"""
from __future__ import annotations

import math

import numpy as np

from gateway.contract.icd import G
from ekf.quat import quat_right, rot_to_quat, skew
from ekf.state import IQ, IT, IW, NX
from gateway.contract.config import Config

TWO_PI = 2.0 * math.pi


def wrap_pi(angle_rad):
    """Angle(s) wrapped to [-pi, pi): use it on heading innovations."""
    return (np.asarray(angle_rad) + math.pi) % TWO_PI - math.pi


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
        self._rd = self.r_d.tolist()
        self.r_c = np.array(sen.tcm2.position_m, dtype=float)
        self.R_BC = np.array(sen.tcm2.rotation_body_from_module, dtype=float)
        self.q_BC = rot_to_quat(self.R_BC)
        self._qr_BC = quat_right(self.q_BC)          # q_IC = q (x) q_BC = Rt(q_BC) q
        self.soft_iron = np.array(cal.mag_soft_iron, dtype=float)
        self.hard_iron_ut = np.array(cal.mag_hard_iron_ut, dtype=float)
        self.field_ned_ut = np.array(cfg.site.field_ned_ut, dtype=float)
        self.declination_rad = math.radians(cfg.site.declination_deg)
        self._bi = self.field_ned_ut.tolist()
        # Constant Jacobian blocks.
        self._h_gyro = np.zeros((3, NX))
        self._h_gyro[:, IW] = self.S_w
        self._h_gyro[:, IT] = self.k_w
        self._h_temp = np.zeros((1, NX))
        self._h_temp[0, IT] = 1.0
        self._ra, self._rc = self.r_a.tolist(), self.r_c.tolist()
        nd_a = np.hstack([np.eye(3), -skew(self.r_a)])       # d f(r) / d nu_dot = [I, -S(r)]
        self._h_acc_nd = self.S_a @ nd_a
        self._dfn_c = np.hstack([np.eye(3), -skew(self.r_c)])
        self._rbc_identity = bool(np.array_equal(self.R_BC, np.eye(3)))
        self._soft_identity = bool(np.array_equal(self.soft_iron, np.eye(3)))

    # ------------------------------------------------------------------ MotionPak

    def specific_force(self, x, nu_dot, lever_arm_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Specific force at a point r of the body, in {B} [4.1]:
        f = (dv/dt + w x v) + dw/dt x r + w x (w x r) - g R(q)^T e_z.
        Returns (f, df/dx 3x14, df/dnu_dot 3x6)."""
        r = np.asarray(lever_arm_m, dtype=float)
        f, dfx = self._specific_force(x, nu_dot, r.tolist())
        dfn = np.zeros((3, 6))
        dfn[:, :3] = np.eye(3)
        dfn[:, 3:] = -skew(r)                        # d(dw/dt x r)/d(dw/dt) = -S(r)
        return f, dfx, dfn

    @staticmethod
    def _specific_force(x, nu_dot, r) -> tuple[np.ndarray, np.ndarray]:
        v0, v1, v2, w0, w1, w2 = x[:6].tolist()
        qw, qx, qy, qz = x[IQ].tolist()
        a0, a1, a2, b0, b1, b2 = nu_dot.tolist() if isinstance(nu_dot, np.ndarray) else nu_dot
        r0, r1, r2 = r
        wr0, wr1, wr2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0   # w x r
        f = np.array([
            a0 + (w1 * v2 - w2 * v1) + (b1 * r2 - b2 * r1) + (w1 * wr2 - w2 * wr1) - G * 2.0 * (qx * qz - qw * qy),
            a1 + (w2 * v0 - w0 * v2) + (b2 * r0 - b0 * r2) + (w2 * wr0 - w0 * wr2) - G * 2.0 * (qy * qz + qw * qx),
            a2 + (w0 * v1 - w1 * v0) + (b0 * r1 - b1 * r0) + (w0 * wr1 - w1 * wr0) - G * (1.0 - 2.0 * (qx * qx + qy * qy)),
        ])
        # d(w x v)/dv = S(w); d(w x v)/dw = -S(v); d(w x (w x r))/dw = (w.r) I + w r^T - 2 r w^T;
        # d(-g R^T e_z)/dq = -g dk/dq.
        wdr = w0 * r0 + w1 * r1 + w2 * r2
        g2, g4 = 2.0 * G, 4.0 * G
        dfx = np.array([
            [0.0, -w2, w1, wdr - r0 * w0, v2 + w0 * r1 - 2 * r0 * w1, -v1 + w0 * r2 - 2 * r0 * w2, 0.0, 0.0, 0.0,
             g2 * qy, -g2 * qz, g2 * qw, -g2 * qx, 0.0],
            [w2, 0.0, -w0, -v2 + w1 * r0 - 2 * r1 * w0, wdr - r1 * w1, v0 + w1 * r2 - 2 * r1 * w2, 0.0, 0.0, 0.0,
             -g2 * qx, -g2 * qw, -g2 * qz, -g2 * qy, 0.0],
            [-w1, w0, 0.0, v1 + w2 * r0 - 2 * r2 * w0, -v0 + w2 * r1 - 2 * r2 * w1, wdr - r2 * w2, 0.0, 0.0, 0.0,
             0.0, g4 * qx, g4 * qy, 0.0, 0.0],
        ])
        return f, dfx

    def accelerometer(self, x, nu_dot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """a_m = S_a f(r_a) + k_a T + b_a [4.1], m/s^2, MotionPak axes = {B}.
        Returns (h, H_x 3x14, H_nudot 3x6)."""
        x = np.asarray(x, dtype=float)
        f, dfx = self._specific_force(x, nu_dot, self._ra)
        h = self.S_a @ f + self.k_a * float(x[IT]) + self.b_a
        H = self.S_a @ dfx
        H[:, IT] = self.k_a
        return h, H, self._h_acc_nd.copy()

    def gyro(self, x) -> tuple[np.ndarray, np.ndarray]:
        """w_m = S_w w + k_w T + b_w [4.2], rad/s."""
        x = np.asarray(x, dtype=float)
        return self.S_w @ x[IW] + self.k_w * float(x[IT]) + self.b_w, self._h_gyro.copy()

    def temperature(self, x) -> tuple[np.ndarray, np.ndarray]:
        """T_m = T (MotionPak ch6), deg C, shape (1,)."""
        return np.array([float(x[IT])]), self._h_temp.copy()

    # ------------------------------------------------------------------ depth

    def depth(self, x) -> tuple[np.ndarray, np.ndarray]:
        """depth_m = r_z + [R(q) r_d]_z + b_d (transducer below the surface zero), shape (1,)."""
        x = np.asarray(x, dtype=float)
        w, qx, qy, qz = x[IQ].tolist()
        d0, d1, d2 = self._rd
        # [R r_d]_z = e_z^T R r_d = k . r_d, k = R^T e_z = [2(xz - wy), 2(yz + wx), 1 - 2(x^2 + y^2)]
        kd = 2 * (qx * qz - w * qy) * d0 + 2 * (qy * qz + w * qx) * d1 + (1 - 2 * (qx * qx + qy * qy)) * d2
        H = np.zeros((1, NX))
        H[0, 8] = 1.0
        H[0, IQ] = [2 * (qx * d1 - qy * d0), 2 * (qz * d0 + w * d1 - 2 * qx * d2),
                    2 * (qz * d1 - w * d0 - 2 * qy * d2), 2 * (qx * d0 + qy * d1)]
        return np.array([float(x[8]) + kd + self.b_d]), H

    # ------------------------------------------------------------------ TCM2

    def tcm2_euler(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Plain (unaccelerated) TCM2 attitude: h = [heading_mag, pitch, roll] rad, word order C P R.

        The angles are the Z-Y-X Euler angles of the module, q_IC = q (x) q_BC
        (rotation_body_from_module; the identity nominally). heading_mag = yaw - declination
        (ICD 3: true = magnetic + declination), wrapped to [0, 2 pi) like the module's
        0-359.9 deg: wrap the innovation with wrap_pi. Pitch positive bow up, roll positive
        starboard down. No +/-50 deg clamp here: the driver flags out-of-range tilt."""
        x = np.asarray(x, dtype=float)
        q = x[IQ]
        w, qx, qy, qz = (q if self._rbc_identity else self._qr_BC @ q).tolist()   # q_IC
        a_r, b_r = 2 * (w * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy)
        sp = 2 * (w * qy - qz * qx)
        a_y, b_y = 2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)
        nr, ny = a_r * a_r + b_r * b_r, a_y * a_y + b_y * b_y
        cp = math.sqrt(max(1.0 - sp * sp, 1e-300))
        # euler_jacobian (ekf/quat.py) inlined, rows heading(yaw), pitch, roll
        J = np.array([
            [2 * b_y * qz / ny, 2 * b_y * qy / ny, (2 * b_y * qx + 4 * a_y * qy) / ny, (2 * b_y * w + 4 * a_y * qz) / ny],
            [2 * qy / cp, -2 * qz / cp, 2 * w / cp, -2 * qx / cp],
            [2 * b_r * qx / nr, (2 * b_r * w + 4 * a_r * qx) / nr, (2 * b_r * qz + 4 * a_r * qy) / nr, 2 * b_r * qy / nr],
        ])
        H = np.zeros((3, NX))
        H[:, IQ] = J if self._rbc_identity else J @ self._qr_BC
        heading = (math.atan2(a_y, b_y) - self.declination_rad) % TWO_PI
        pitch = math.asin(min(1.0, max(-1.0, sp)))
        return np.array([heading, pitch, math.atan2(a_r, b_r)]), H

    def tcm2_inclinometer(self, x, nu_dot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Acceleration-compensated inclinometer (MODELS.md 3, after Smith et al. 1999):
        h = [pitch, roll] rad (the order of tcm2_euler's h[1:]) as the module computes them
        from the specific force it feels at r_c, in its own axes f_C = R_BC^T f_B:
        pitch = atan2(fx, hypot(fy, fz)), roll = atan2(-fy, -fz) (the formulas of the data's
        meta.json "tcm2"). At rest these equal the Euler pitch and roll of the module.
        Returns (h, H_x 2x14, H_nudot 2x6)."""
        x = np.asarray(x, dtype=float)
        f, dfx = self._specific_force(x, nu_dot, self._rc)
        if self._rbc_identity:
            fx, fy, fz = f.tolist()
        else:
            fx, fy, fz = (self.R_BC.T @ f).tolist()
        rho2 = fy * fy + fz * fz
        rho = math.sqrt(rho2)
        n2 = rho2 + fx * fx
        # d atan2(fx, rho) = (rho, -fx fy / rho, -fx fz / rho) / |f|^2;
        # d atan2(-fy, -fz) = (0, fz, -fy) / rho^2
        dh = np.array([[rho / n2, -fx * fy / (rho * n2), -fx * fz / (rho * n2)], [0.0, fz / rho2, -fy / rho2]])
        if not self._rbc_identity:
            dh = dh @ self.R_BC.T
        h = np.array([math.atan2(fx, rho), math.atan2(-fy, -fz)])
        return h, dh @ dfx, dh @ self._dfn_c

    def magnetometer(self, x) -> tuple[np.ndarray, np.ndarray]:
        """B_m = soft (R(q)^T B_I) + hard, uT, in {B} (as the drivers publish it: module axes
        rotated by rotation_body_from_module; soft/hard iron are expressed in {B}).
        The module's own axes read R_BC^T B_m."""
        x = np.asarray(x, dtype=float)
        w, qx, qy, qz = x[IQ].tolist()
        a, b, c = self._bi
        # R^T B = B - 2w (u x B) + 2 u x (u x B); its q-derivative as rotate_inverse_jacobian
        cx, cy, cz = qy * c - qz * b, qz * a - qx * c, qx * b - qy * a
        dx, dy, dz = qy * cz - qz * cy, qz * cx - qx * cz, qx * cy - qy * cx
        d = qx * a + qy * b + qz * c
        b_body = np.array([a - 2 * w * cx + 2 * dx, b - 2 * w * cy + 2 * dy, c - 2 * w * cz + 2 * dz])
        J = np.array([
            [-2 * cx, 2 * (qx * a + d - 2 * a * qx), 2 * (-w * c + qx * b - 2 * a * qy), 2 * (w * b + qx * c - 2 * a * qz)],
            [-2 * cy, 2 * (w * c + qy * a - 2 * b * qx), 2 * (qy * b + d - 2 * b * qy), 2 * (-w * a + qy * c - 2 * b * qz)],
            [-2 * cz, 2 * (-w * b + qz * a - 2 * c * qx), 2 * (w * a + qz * b - 2 * c * qy), 2 * (qz * c + d - 2 * c * qz)],
        ])
        H = np.zeros((3, NX))
        if self._soft_identity:
            H[:, IQ] = J
            return b_body + self.hard_iron_ut, H
        H[:, IQ] = self.soft_iron @ J
        return self.soft_iron @ b_body + self.hard_iron_ut, H

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def chain(H_x: np.ndarray, H_nudot: np.ndarray, nu_dot_jac_nu: np.ndarray,
              nu_dot_jac_q: np.ndarray) -> np.ndarray:
        """Total dh/dx when nu_dot comes from the process model (VehicleModel.nu_dot_jacobian):
        H = H_x + H_nudot [d nu_dot/d nu, 0, d nu_dot/d q, 0]."""
        H = H_x.copy()
        H[:, :6] += H_nudot @ nu_dot_jac_nu
        H[:, IQ] += H_nudot @ nu_dot_jac_q
        return H

