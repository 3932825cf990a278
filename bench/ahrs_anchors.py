"""The attitude filters BROAD's anchors are (Madgwick, Mahony and the EKF of the ``ahrs``
package, x-io's Fusion), and plain gyro integration with the bias of the opening rest, run on
decoded Kambara samples: what bench/bench_compass.py scores the estimator's heading against.

Each is fed what the drivers publish: the MotionPak's calibrated rate and specific force in
{B} (FRD) at every conversion, and the TCM2's field in {B}, held between its words. The
``ahrs`` filters and Fusion are set up in NED: their accelerometer input is the direction of
gravity in the sensor (ahrs: -f, so a level sensor reads +z; Fusion: in g, as the sensor reads),
their heading is magnetic, so the site's declination is added. Each starts at the true initial
attitude (the anchors get the start the estimator has to find).

    headings = anchor_headings(samples, q0_wxyz, t_rest_end_s, declination_deg)
    # {name: (t_s array, heading_deg array)}
"""
from __future__ import annotations

import math

import numpy as np

from ekf.quat import euler_from_quat, quat_exp, quat_from_euler, quat_mult, quat_to_rot, rot_to_quat
from gateway.contract.schema import MotionPakSample, Tcm2Sample

G = 9.80665
NAMES = {"gyro_restbias": "gyro integration, bias from the opening rest",
         "madgwick": "Madgwick (ahrs, with magnetometer)", "mahony": "Mahony (ahrs, with magnetometer)",
         "ekf": "EKF (ahrs)", "fusion": "Fusion (imufusion, x-io)"}
MAG_AHRS = ("madgwick", "mahony", "ekf", "fusion")


def imu_series(samples) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, rate_body_rad_s, specific_force_body_m_s2, field_body_ut) at each valid conversion,
    the field the last valid TCM2 word's (NaN before the first)."""
    t, w, f, m = [], [], [], []
    field = np.full(3, np.nan)
    for s in sorted(samples, key=lambda s: s.t_s):
        if isinstance(s, Tcm2Sample) and s.field_valid and s.field_body_ut is not None:
            field = np.asarray(s.field_body_ut, dtype=float)
        elif isinstance(s, MotionPakSample) and s.valid and s.rate_body_rad_s is not None \
                and s.specific_force_body_m_s2 is not None:
            t.append(s.t_s)
            w.append(s.rate_body_rad_s)
            f.append(s.specific_force_body_m_s2)
            m.append(field.copy())
    return np.array(t), np.array(w, dtype=float), np.array(f, dtype=float), np.array(m)


def heading_deg(q_wxyz) -> float:
    """The yaw of a {B}-to-NED quaternion, deg in [0, 360)."""
    return math.degrees(euler_from_quat(np.asarray(q_wxyz))[2]) % 360.0


def gyro_restbias(t, w, q0, t_rest_end_s):
    """The gyro integrated from q0, its mean over the opening rest (t < t_rest_end_s) removed."""
    rest = t < t_rest_end_s
    b = w[rest].mean(axis=0) if rest.any() else np.zeros(3)
    q = np.array(q0, dtype=float)
    out = np.empty(len(t))
    out[0] = heading_deg(q)
    for k in range(1, len(t)):
        q = quat_mult(q, quat_exp(0.5 * (w[k] + w[k - 1] - 2 * b) * (t[k] - t[k - 1])))
        q /= np.linalg.norm(q)
        out[k] = heading_deg(q)
    return out


# ahrs's Mahony takes magnetic north on the earth's y axis, z up (ENU), where its Madgwick and
# EKF (frame "NED") take it on x, z down: for Mahony the vectors go to FLU and the attitude to
# ENU, R_ENU_FLU = P R_NED_FRD F. P and F are their own inverses, so the same map goes back.
_F = np.diag([1.0, -1.0, -1.0])                                     # FRD <-> FLU
_P = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])   # NED <-> ENU


def _ned_enu(q):
    """A {B}-to-NED (FRD) attitude as ENU (FLU), or back."""
    return rot_to_quat(_P @ quat_to_rot(q) @ _F)


def _ahrs(kind: str, t, w, f, m, q0, dip_deg):
    from ahrs.filters import EKF, Madgwick, Mahony
    dt = float(np.median(np.diff(t)))
    q = np.array(q0, dtype=float)
    if kind == "mahony":
        w, f, m, q = w @ _F, f @ _F, m @ _F, _ned_enu(q)
    if kind == "madgwick":
        filt, step = Madgwick(frequency=1.0 / dt), "updateMARG"
    elif kind == "mahony":
        filt, step = Mahony(frequency=1.0 / dt), "updateMARG"
    else:
        filt, step = EKF(frequency=1.0 / dt, frame="NED", magnetic_ref=dip_deg), "update"
    update = getattr(filt, step)
    out = np.empty(len(t))
    for k in range(len(t)):
        if k:
            a = f[k] if kind == "mahony" else -f[k]   # level reads +z: up (FLU) or down (NED)
            have_field = bool(np.isfinite(m[k]).all())
            if kind == "ekf":    # its measurement model reads whether a field is fused from .mag
                filt.mag = m if have_field else None
            if have_field:
                q = update(q, gyr=w[k], acc=a, mag=m[k], dt=t[k] - t[k - 1])
            elif kind == "ekf":
                q = update(q, gyr=w[k], acc=a, dt=t[k] - t[k - 1])
            else:
                q = filt.updateIMU(q, gyr=w[k], acc=a, dt=t[k] - t[k - 1])
        out[k] = heading_deg(_ned_enu(q) if kind == "mahony" else q)
    return out


def _fusion(t, w, f, m, q0):
    """x-io's Fusion with the settings of its own example (gain 0.5, rejections 10 deg, recovery
    after 5 s); gyroscope range the MotionPak's clipping is not told to it."""
    import imufusion
    dt = float(np.median(np.diff(t)))
    ahrs = imufusion.Ahrs()
    s = imufusion.AhrsSettings()
    s.convention, s.gain, s.gyroscope_range = imufusion.CONVENTION_NED, 0.5, 2000.0
    s.acceleration_rejection, s.magnetic_rejection, s.rejection_timeout = 10.0, 10.0, int(5.0 / dt)
    s.sample_rate = 1.0 / dt
    ahrs.set_settings(s)
    ahrs.set_sample_period(dt)
    ahrs.set_quaternion(np.asarray(q0, dtype=float))
    ahrs.skip_startup()   # from the given attitude, without its start-up's high gain
    out = np.empty(len(t))
    for k in range(len(t)):
        if k:
            gyr_deg_s, acc_g = np.degrees(w[k]), f[k] / G
            if np.isfinite(m[k]).all():
                ahrs.update(gyr_deg_s, acc_g, m[k])
            else:
                ahrs.update_no_magnetometer(gyr_deg_s, acc_g)
        out[k] = heading_deg(ahrs.get_quaternion())
    return out


def anchor_headings(samples, q0_wxyz, t_rest_end_s: float, declination_deg: float, dip_deg: float) -> dict:
    """{name: (t_s, true heading deg)} of every anchor on these samples; q0 the true initial
    attitude ({B} to NED, true north)."""
    t, w, f, m = imu_series(samples)
    out = {"gyro_restbias": (t, gyro_restbias(t, w, q0_wxyz, t_rest_end_s))}
    # the magnetometer filters work from magnetic north: start them there
    q0_mag = quat_mult(quat_from_euler(0.0, 0.0, -math.radians(declination_deg)), np.asarray(q0_wxyz, dtype=float))
    for kind in ("madgwick", "mahony", "ekf"):
        out[kind] = (t, (_ahrs(kind, t, w, f, m, q0_mag, dip_deg) + declination_deg) % 360.0)
    out["fusion"] = (t, (_fusion(t, w, f, m, q0_mag) + declination_deg) % 360.0)
    return out
