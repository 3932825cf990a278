"""Integration drift against the arm (paper 5.4-5.6).

- 5.4 velocity and position: the accelerometer's specific force, rotated into {W} with the
  arm's attitude and gravity added back, a_W = R f + g e_z, integrated (trapezoid) from the
  arm's velocity and position of the sensor point at the start of each window. Run once on
  the nominal readings and once on the calibrated ones: the paper found the drift "very
  sensitive to the bias".
- 5.5 attitude: the gyro integrated from the arm's attitude at the start of each window,
  q_{k+1} = q_k (x) exp(w dt / 2) with the mean rate over the step; the error angle against
  the arm at the window's end, as deg/min (the paper: worst 1 deg in 15 s, 4 deg/min).
- 5.6 TCM2: the module's roll, pitch and magnetic heading against the arm's attitude of the
  module (R_WB R_BC) as Z-Y-X angles, heading less the declination; and roll and pitch
  against what an inclinometer reads under acceleration (the direction of the specific
  force at the module: roll = atan2(-f_y, -f_z), pitch = atan2(f_x, hypot(f_y, f_z))).

Windows start every ``step_s`` over the run; each figure is given as median and max over
windows, so a run longer than one window is not judged by one lucky start.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gateway.contract.icd import G
from tools.calibration.kinematics import (E_Z, PlateMotion, attitude_error_rad, continuous_sign, euler_from_quats,
                                          qconj, qmul, resample_linear, rotation, to_world)


def _q_at(motion: PlateMotion, t: np.ndarray) -> np.ndarray:
    q = resample_linear(motion.t_s, continuous_sign(motion.q), t)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def integrate_accel(t_s: np.ndarray, force_body: np.ndarray, q_wb: np.ndarray, v0: np.ndarray, p0: np.ndarray,
                    g: float = G) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and position in {W} of the sensor point from its specific force (trapezoid)."""
    a_w = to_world(q_wb, force_body) + g * E_Z
    dt = np.diff(t_s)[:, None]
    v = np.vstack([v0, v0 + np.cumsum(0.5 * (a_w[1:] + a_w[:-1]) * dt, axis=0)])
    p = np.vstack([p0, p0 + np.cumsum(0.5 * (v[1:] + v[:-1]) * dt, axis=0)])
    return v, p


def _exp_n(rotvec: np.ndarray) -> np.ndarray:
    """Row-wise quaternion exponential of rotation vectors (rad)."""
    ang = np.linalg.norm(rotvec, axis=1)
    half = 0.5 * ang
    k = np.where(ang > 1e-12, np.sin(half) / np.where(ang > 1e-12, ang, 1.0), 0.5)
    return np.column_stack([np.cos(half), rotvec * k[:, None]])


def gyro_increments(t_s: np.ndarray, rate_body: np.ndarray) -> np.ndarray:
    """P_k = dq_0 (x) ... (x) dq_{k-1}, dq = exp(w_mean dt / 2): the gyro's rotation since t_0."""
    dq = _exp_n(0.5 * (rate_body[1:] + rate_body[:-1]) * np.diff(t_s)[:, None])
    P = np.empty((len(t_s), 4))
    P[0] = [1.0, 0.0, 0.0, 0.0]
    for k in range(len(dq)):
        P[k + 1] = qmul(P[k], dq[k])
        if k % 64 == 0:
            P[k + 1] /= np.linalg.norm(P[k + 1])
    return P / np.linalg.norm(P, axis=1, keepdims=True)


def integrate_gyro(t_s: np.ndarray, rate_body: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Attitude from the gyro: q_{k+1} = q_k (x) exp(w_mean dt / 2) (exact for a constant rate)."""
    return qmul(np.asarray(q0, float) / np.linalg.norm(q0), gyro_increments(t_s, rate_body))


def _windows(t: np.ndarray, window_s: float, step_s: float) -> list[tuple[int, int]]:
    out = []
    start = t[0]
    while start + window_s <= t[-1] + 1e-9:
        i0 = int(np.searchsorted(t, start))
        i1 = int(np.searchsorted(t, start + window_s, side="right")) - 1
        if i1 - i0 >= 2:
            out.append((i0, i1))
        start += step_s
    return out


def _inside(motion: PlateMotion, t: np.ndarray, margin_s: float) -> np.ndarray:
    return (t >= motion.t_s[0] + margin_s) & (t <= motion.t_s[-1] - margin_s)


@dataclass
class Trace:
    """One window for the plots: time from the window start and the two curves."""
    t_s: np.ndarray
    estimate: np.ndarray
    truth: np.ndarray


def velocity_position_drift(motion: PlateMotion, t_s: np.ndarray, force_body: np.ndarray, lever_arm_m,
                            window_s: float = 15.0, step_s: float = 1.0, margin_s: float = 1.0) -> dict:
    """Velocity and position errors at the end of each window (paper 5.4)."""
    m = _inside(motion, t_s, margin_s)
    t, f = t_s[m], force_body[m]
    if len(t) < 3 or t[-1] - t[0] < window_s:
        window_s = max(float(t[-1] - t[0]) if len(t) else 0.0, 0.0)
    q = _q_at(motion, t)
    v_true = resample_linear(motion.t_s, motion.sensor_velocity_w(lever_arm_m), t)
    p_true = resample_linear(motion.t_s, motion.sensor_position_w(lever_arm_m), t)
    ev, ep, first = [], [], None
    for i0, i1 in _windows(t, window_s, step_s):
        v, p = integrate_accel(t[i0:i1 + 1], f[i0:i1 + 1], q[i0:i1 + 1], v_true[i0], p_true[i0])
        ev.append(float(np.linalg.norm(v[-1] - v_true[i1])))
        ep.append(float(np.linalg.norm(p[-1] - p_true[i1])))
        if first is None:
            tt = t[i0:i1 + 1] - t[i0]
            first = (Trace(tt, v, v_true[i0:i1 + 1]), Trace(tt, p, p_true[i0:i1 + 1]))
    if not ev:
        return {"window_s": window_s, "windows": 0}
    return {"window_s": float(window_s), "windows": len(ev),
            "velocity_error_m_s_median": float(np.median(ev)), "velocity_error_m_s_max": float(np.max(ev)),
            "position_error_m_median": float(np.median(ep)), "position_error_m_max": float(np.max(ep)),
            "_traces": first}


def attitude_drift(motion: PlateMotion, t_s: np.ndarray, rate_body: np.ndarray, window_s: float = 15.0,
                   step_s: float = 1.0, margin_s: float = 1.0) -> dict:
    """Gyro-integrated attitude against the arm (paper 5.5): error at each window's end."""
    m = _inside(motion, t_s, margin_s)
    t, w = t_s[m], rate_body[m]
    if len(t) < 3 or t[-1] - t[0] < window_s:
        window_s = max(float(t[-1] - t[0]) if len(t) else 0.0, 0.0)
    q_true = _q_at(motion, t)
    P = gyro_increments(t, w)  # shared by all windows: q(t_i1) = q_true(t_i0) (x) P_i0^-1 (x) P_i1
    errs, first = [], None
    for i0, i1 in _windows(t, window_s, step_s):
        q_end = qmul(qmul(q_true[i0], qconj(P[i0])), P[i1])
        errs.append(float(np.degrees(attitude_error_rad(q_end[None], q_true[i1:i1 + 1]))[0]))
        if first is None:
            q = qmul(qmul(q_true[i0], qconj(P[i0]))[None], P[i0:i1 + 1])
            first = Trace(t[i0:i1 + 1] - t[i0], np.degrees(np.unwrap(euler_from_quats(q), axis=0)),
                          np.degrees(np.unwrap(euler_from_quats(q_true[i0:i1 + 1]), axis=0)))
    if not errs:
        return {"window_s": window_s, "windows": 0}
    rate = np.array(errs) / window_s * 60.0
    return {"window_s": float(window_s), "windows": len(errs),
            "error_deg_median": float(np.median(errs)), "error_deg_max": float(np.max(errs)),
            "drift_deg_per_min_median": float(np.median(rate)), "drift_deg_per_min_max": float(np.max(rate)),
            "_trace": first}


def _wrap180(d):
    return (np.asarray(d) + 180.0) % 360.0 - 180.0


def _stats(err: np.ndarray) -> dict:
    e = err[np.isfinite(err)]
    if not len(e):
        return {"n": 0}
    return {"n": int(len(e)), "mean_deg": float(np.mean(e)), "rms_deg": float(np.sqrt(np.mean(e ** 2))),
            "max_abs_deg": float(np.max(np.abs(e)))}


def tcm2_comparison(motion: PlateMotion, tcm2, rotation_body_from_module: np.ndarray, module_lever_arm_m,
                    declination_deg: float, margin_s: float = 1.0, g: float = G) -> dict:
    """TCM2 roll, pitch, heading against the arm mapped to the module's conventions (paper 5.6)."""
    m = _inside(motion, tcm2.t_s, margin_s)
    t = tcm2.t_s[m]
    if len(t) < 2:
        return {"words": 0}
    q_wb = _q_at(motion, t)
    R_bc = np.asarray(rotation_body_from_module, float)
    # Module attitude: R_WC = R_WB R_BC, as Z-Y-X angles.
    R_wc = rotation(q_wb) * Rotation.from_matrix(R_bc)
    eul = np.degrees(R_wc.as_euler("ZYX")[:, ::-1])  # [roll, pitch, yaw]
    heading_true = eul[:, 2] % 360.0
    heading_mag = (heading_true - declination_deg) % 360.0
    # Inclinometer under acceleration: direction of the specific force at the module.
    f_b = resample_linear(motion.t_s, motion.specific_force_body(module_lever_arm_m, g), t)
    f_c = f_b @ R_bc  # R_BC^T f_B, row-wise
    roll_inc = np.degrees(np.arctan2(-f_c[:, 1], -f_c[:, 2]))
    pitch_inc = np.degrees(np.arctan2(f_c[:, 0], np.hypot(f_c[:, 1], f_c[:, 2])))
    # the report speaks degrees, as the arm's poses do
    roll, pitch, head = (np.degrees(a[m]) for a in (tcm2.roll_rad, tcm2.pitch_rad, tcm2.heading_mag_rad))
    e_head = _wrap180(head - heading_mag)
    mean_off = float(np.nanmean(e_head)) if np.any(np.isfinite(e_head)) else float("nan")
    out = {
        "words": int(len(t)),
        "roll_vs_arm": _stats(_wrap180(roll - eul[:, 0])),
        "pitch_vs_arm": _stats(pitch - eul[:, 1]),
        "heading_vs_arm": _stats(e_head),
        "heading_vs_arm_offset_removed": _stats(_wrap180(e_head - mean_off)),
        "roll_vs_inclinometer_model": _stats(_wrap180(roll - roll_inc)),
        "pitch_vs_inclinometer_model": _stats(pitch - pitch_inc),
        "_trace": {"t_s": t - t[0], "roll": roll, "roll_arm": eul[:, 0], "roll_model": roll_inc,
                   "pitch": pitch, "pitch_arm": eul[:, 1], "pitch_model": pitch_inc,
                   "heading": head, "heading_arm": heading_mag},
    }
    return out


def public(d: dict) -> dict:
    """The figures of a drift result without the plot traces (for report.json)."""
    return {k: (public(v) if isinstance(v, dict) else v) for k, v in d.items() if not k.startswith("_")}
