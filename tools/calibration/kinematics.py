"""Arm poses to what the sensors should read (paper 5.2, docs/models.md sections 2-3).

The arm reports the plate's position in its world frame {W} (Z down, gravity along +Z) and
Z-Y-X Euler angles of the plate {B} in {W}. Steps:

1. Euler angles to quaternions first (paper 5.2): a quaternion has no wrap at +/-180 deg and
   no singularity at pitch +/-90 deg, where the Euler angles of a real arm jump. The sign
   is made continuous (q and -q are the same attitude) so that the components can be
   filtered and differentiated.
2. Poses on uneven time steps (a real arm's reports, 10 ms ticks, gaps) are resampled to a
   uniform grid (slerp for attitude, linear for position) and only then differentiated:
   the differentiator's low-pass removes what the interpolation adds above its cutoff.
3. Kinematics [3.1, 3.2]: dq/dt = 1/2 q (x) [0, w], hence w = 2 vec(q* (x) dq/dt) and
   dw/dt = 2 vec(q* (x) d2q/dt2) (the scalar part of q* (x) dq/dt is zero for a unit q, so
   the product rule leaves only this term's vector part).
4. Specific force at the sensor, at lever arm r from the plate origin (docs/models.md section 3):
       f = R^T (a_W - g e_z) + dw/dt x r + w x (w x r)
   with a_W the plate origin's acceleration in {W}. It is linear in r: f = f0 + K r with
   K = S(dw/dt) + S(w) S(w), which lets the least squares fit r with the biases.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from gateway.contract.icd import G
from ekf.quat import quat_from_euler
from tools.calibration.differentiator import Differentiator

E_Z = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------ quaternion arrays (N x 4, wxyz)

def quats_from_euler(euler_rad: np.ndarray) -> np.ndarray:
    """N x 4 quaternions (wxyz, {B} -> {W}) from N x 3 [roll, pitch, yaw] (rad), Z-Y-X."""
    e = np.asarray(euler_rad, dtype=float)
    return np.asarray(quat_from_euler(e[:, 0], e[:, 1], e[:, 2])).T


def continuous_sign(q: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions are on the same hemisphere (q ~ -q)."""
    q = np.array(q, dtype=float)
    flips = np.sign(np.einsum("ij,ij->i", q[1:], q[:-1]))
    flips[flips == 0] = 1.0
    q[1:] *= np.cumprod(flips)[:, None]
    return q


def qmul(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Row-wise Hamilton product of N x 4 arrays (or one of them 4)."""
    pw, px, py, pz = np.moveaxis(np.asarray(p), -1, 0)
    rw, rx, ry, rz = np.moveaxis(np.asarray(r), -1, 0)
    return np.stack([pw * rw - px * rx - py * ry - pz * rz,
                     pw * rx + px * rw + py * rz - pz * ry,
                     pw * ry - px * rz + py * rw + pz * rx,
                     pw * rz + px * ry - py * rx + pz * rw], axis=-1)


def qconj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q) * np.array([1.0, -1.0, -1.0, -1.0])


def rotation(q: np.ndarray) -> Rotation:
    """scipy Rotation (scalar last) of wxyz quaternions."""
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])


def to_body(q: np.ndarray, v_w: np.ndarray) -> np.ndarray:
    """R(q)^T v: world vectors into the body."""
    return rotation(q).inv().apply(v_w)


def to_world(q: np.ndarray, v_b: np.ndarray) -> np.ndarray:
    return rotation(q).apply(v_b)


def euler_from_quats(q: np.ndarray) -> np.ndarray:
    """N x 3 [roll, pitch, yaw] (rad), Z-Y-X, yaw in (-pi, pi]."""
    q = np.asarray(q)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def skew_n(a: np.ndarray) -> np.ndarray:
    """N x 3 x 3 skew matrices, S(a) b = a x b."""
    a = np.asarray(a)
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], -1),
                     np.stack([a[:, 2], z, -a[:, 0]], -1),
                     np.stack([-a[:, 1], a[:, 0], z], -1)], axis=1)


def attitude_error_rad(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Angle of the rotation between two attitude histories (rad, 0..pi)."""
    d = qmul(qconj(q_ref), q_est)
    return 2.0 * np.arctan2(np.linalg.norm(d[:, 1:], axis=1), np.abs(d[:, 0]))


# ------------------------------------------------------------------ resampling

def resample_attitude(t_s: np.ndarray, q: np.ndarray, grid_s: np.ndarray) -> np.ndarray:
    """Slerp between the poses onto the grid (inside [t0, t1]); sign-continuous output."""
    out = Slerp(t_s, rotation(q))(grid_s).as_quat()[:, [3, 0, 1, 2]]
    return continuous_sign(out)


def resample_linear(t_s: np.ndarray, x: np.ndarray, grid_s: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        return np.interp(grid_s, t_s, x)
    return np.column_stack([np.interp(grid_s, t_s, x[:, i]) for i in range(x.shape[1])])


# ------------------------------------------------------------------ plate motion

@dataclass
class PlateMotion:
    """The plate's motion on a uniform grid, everything through the same differentiator."""
    t_s: np.ndarray             # N
    fs_hz: float
    q: np.ndarray               # N x 4, {B} -> {W}, unit
    position_w_m: np.ndarray    # N x 3, plate origin
    velocity_w_m_s: np.ndarray
    accel_w_m_s2: np.ndarray
    rate_body_rad_s: np.ndarray       # w
    rate_dot_body_rad_s2: np.ndarray  # dw/dt

    def specific_force_body(self, lever_arm_m=(0.0, 0.0, 0.0), g: float = G) -> np.ndarray:
        """f = R^T (a_W - g e_z) + dw/dt x r + w x (w x r) at the sensor (lever arm r)."""
        f0 = to_body(self.q, self.accel_w_m_s2 - g * E_Z)
        return f0 + self.lever_arm_matrix() @ np.asarray(lever_arm_m, dtype=float)

    def lever_arm_matrix(self) -> np.ndarray:
        """K (N x 3 x 3) with f = f0 + K r: K = S(dw/dt) + S(w) S(w)."""
        sw = skew_n(self.rate_body_rad_s)
        return skew_n(self.rate_dot_body_rad_s2) + sw @ sw

    def gravity_body(self, g: float = G) -> np.ndarray:
        """-g R^T e_z: the specific force of the plate at rest in this attitude."""
        return to_body(self.q, np.tile(-g * E_Z, (len(self.q), 1)))

    def sensor_position_w(self, lever_arm_m) -> np.ndarray:
        return self.position_w_m + to_world(self.q, np.tile(np.asarray(lever_arm_m, float), (len(self.q), 1)))

    def sensor_velocity_w(self, lever_arm_m) -> np.ndarray:
        r = np.tile(np.asarray(lever_arm_m, float), (len(self.q), 1))
        return self.velocity_w_m_s + to_world(self.q, np.cross(self.rate_body_rad_s, r))


def plate_motion(t_s: np.ndarray, q: np.ndarray, position_w_m: np.ndarray, grid_s: np.ndarray,
                 diff: Differentiator) -> PlateMotion:
    """Resample poses onto the uniform grid and differentiate (quaternions and positions)."""
    grid_s = np.asarray(grid_s, dtype=float)
    fs = 1.0 / float(np.median(np.diff(grid_s)))
    qg = resample_attitude(t_s, continuous_sign(q), grid_s)
    pg = resample_linear(t_s, position_w_m, grid_s)
    q0, q1, q2 = diff.derivatives(qg, fs, 2)
    n2 = np.einsum("ij,ij->i", q0, q0)[:, None]
    # w = 2 vec(q* (x) dq/dt) / |q|^2 (the filtered q is not exactly unit; this is its rate).
    w = 2.0 * qmul(qconj(q0), q1)[:, 1:] / n2
    dw = 2.0 * qmul(qconj(q0), q2)[:, 1:] / n2
    p0, p1, p2 = diff.derivatives(pg, fs, 2)
    return PlateMotion(t_s=grid_s, fs_hz=fs, q=q0 / np.sqrt(n2), position_w_m=p0, velocity_w_m_s=p1,
                       accel_w_m_s2=p2, rate_body_rad_s=w, rate_dot_body_rad_s2=dw)
