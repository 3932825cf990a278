"""Synchronising the arm and the sensor by timestamp, at low frequency.

Both streams go onto one uniform grid over the time they overlap. The arm's poses go
through the differentiator (kinematics.plate_motion); the sensor's readings are linearly
interpolated onto the same grid and go through the *same* low-pass (the comparison rule:
both sides see the same filter, so the filter's attenuation and, for the causal form, its
lag cancel). The comparison samples are then taken at the sparser stream's own times (the
real arm's ~14 Hz reports; the MotionPak's 100 Hz when the arm is at 1.1 kHz), away from
the ends by the filter's settling time.

"Low frequency" here means below the differentiator's cutoff: with poses at ~14 Hz nothing
above a few Hz is truth, so the default cutoff is a seventh of the sparser rate, at most 5 Hz.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tools.calibration.differentiator import Differentiator
from tools.calibration.inputs import ImuStream, InputError, Poses
from tools.calibration.kinematics import PlateMotion, plate_motion, resample_linear

MAX_GRID_HZ = 2000.0


def auto_cutoff_hz(poses: Poses, imu: ImuStream, ceiling_hz: float = 5.0) -> float:
    return float(min(ceiling_hz, poses.rate_hz / 7.0, imu.rate_hz / 7.0))


@dataclass
class Comparison:
    """Arm-derived truth and the sensor's readings, through the same filter, at the same times."""
    t_s: np.ndarray             # M comparison times
    rate_true: np.ndarray       # M x 3, w (rad/s)
    force0_true: np.ndarray     # M x 3, specific force at the plate origin (lever arm 0)
    lever_matrix: np.ndarray    # M x 3 x 3, K with f = f0 + K r
    gravity_body: np.ndarray    # M x 3, -g R^T e_z
    gyro: np.ndarray            # M x 3, smoothed nominal readings
    accel: np.ndarray
    temperature_c: np.ndarray   # M
    motion: PlateMotion         # the whole grid (for drift and plots)
    t0_s: float                 # overlap used, after the settling margins
    t1_s: float
    cutoff_hz: float

    @property
    def duration_s(self) -> float:
        return self.t1_s - self.t0_s

    @property
    def n_effective(self) -> float:
        """Independent samples of a signal band-limited to the cutoff: 2 B T."""
        return 2.0 * self.cutoff_hz * self.duration_s

    def force_true(self, lever_arm_m) -> np.ndarray:
        return self.force0_true + self.lever_matrix @ np.asarray(lever_arm_m, dtype=float)


def _check_gaps(t: np.ndarray, t0: float, t1: float, max_gap_s: float, what: str) -> None:
    inside = t[(t >= t0) & (t <= t1)]
    # The edges count too: a stream that starts late inside the overlap leaves a gap.
    edges = np.concatenate([[t0], inside, [t1]])
    d = np.diff(edges)
    if len(d) and d.max() > max_gap_s:
        i = int(np.argmax(d))
        raise InputError(f"{what}: a gap of {d[i]:.3f} s at {edges[i]:.3f} s (the limit is {max_gap_s} s, "
                         "--max-gap): calibrate on the pieces on either side separately")


def overlap(poses: Poses, imu: ImuStream, min_overlap_s: float) -> tuple[float, float]:
    t0, t1 = max(poses.t_s[0], imu.t_s[0]), min(poses.t_s[-1], imu.t_s[-1])
    if t1 - t0 < min_overlap_s:
        raise InputError(
            f"the truth ({poses.path or 'poses'}: {poses.t_s[0]:.3f} to {poses.t_s[-1]:.3f} s) and the CAN capture "
            f"({imu.path or 'can'}: {imu.t_s[0]:.3f} to {imu.t_s[-1]:.3f} s) overlap for "
            f"{max(t1 - t0, 0.0):.3f} s, less than the {min_overlap_s} s needed: they must share one time base")
    return t0, t1


def build(poses: Poses, imu: ImuStream, diff: Differentiator, *, max_gap_s: float = 0.5,
          grid_hz: float | None = None, min_overlap_s: float | None = None) -> Comparison:
    settle = diff.settle_s()
    need = 4.0 * settle if min_overlap_s is None else min_overlap_s
    t0, t1 = overlap(poses, imu, need)
    _check_gaps(poses.t_s, t0, t1, max_gap_s, f"{poses.path or 'poses'}: the arm's poses have")
    _check_gaps(imu.t_s, t0, t1, max_gap_s, f"{imu.path or 'can'}: the MotionPak stream has")
    fs = grid_hz or min(MAX_GRID_HZ, max(poses.rate_hz, imu.rate_hz))
    grid = t0 + np.arange(int(np.floor((t1 - t0) * fs)) + 1) / fs
    motion = plate_motion(poses.t_s, poses.q, poses.position_w_m, grid, diff)
    gyro = diff.smooth(resample_linear(imu.t_s, imu.rate_rad_s, grid), fs)
    accel = diff.smooth(resample_linear(imu.t_s, imu.force_m_s2, grid), fs)
    temp = diff.smooth(resample_linear(imu.t_s, imu.temperature_c, grid), fs)

    a0, a1 = t0 + settle, t1 - settle
    sparse = poses.t_s if poses.rate_hz <= imu.rate_hz else imu.t_s
    tc = sparse[(sparse >= a0) & (sparse <= a1)]
    if len(tc) < 20:
        raise InputError(f"only {len(tc)} comparison samples in the overlap {t0:.3f}-{t1:.3f} s after "
                         f"the filter's settling time of {settle:.2f} s at each end")

    def at(x):
        x2 = x.reshape(len(grid), -1)
        return resample_linear(grid, x2, tc).reshape((len(tc),) + x.shape[1:])

    K = motion.lever_arm_matrix()
    return Comparison(t_s=tc, rate_true=at(motion.rate_body_rad_s), force0_true=at(motion.specific_force_body()),
                      lever_matrix=at(K), gravity_body=at(motion.gravity_body()), gyro=at(gyro), accel=at(accel),
                      temperature_c=at(temp), motion=motion, t0_s=a0, t1_s=a1, cutoff_hz=diff.cutoff_hz)


def estimate_lag_s(poses: Poses, imu: ImuStream, diff: Differentiator, max_lag_s: float = 0.2,
                   correct=None) -> tuple[float, float]:
    """Time shift to add to the sensor times that best matches the gyro to the arm's rate.

    Without ``correct``: cross-correlation of the rate magnitudes |w| (independent of the
    axis mapping and of the calibration, but biased a little by scale and bias errors).
    With ``correct`` (readings -> calibrated rates), of the rate vectors, axis by axis.
    The peak is refined between grid steps by a parabola. Returns (lag_s, correlation).
    """
    t0, t1 = overlap(poses, imu, 4.0 * diff.settle_s())
    fs = min(MAX_GRID_HZ, max(poses.rate_hz, imu.rate_hz))
    grid = t0 + np.arange(int(np.floor((t1 - t0) * fs)) + 1) / fs
    motion = plate_motion(poses.t_s, poses.q, poses.position_w_m, grid, diff)
    gyro = diff.smooth(resample_linear(imu.t_s, imu.rate_rad_s, grid), fs)
    if correct is None:
        a = np.linalg.norm(motion.rate_body_rad_s, axis=1)[:, None]
        b = np.linalg.norm(gyro, axis=1)[:, None]
    else:
        a, b = motion.rate_body_rad_s, correct(gyro)
    m = int(diff.settle_s() * fs)
    a, b = a[m:-m] - a[m:-m].mean(axis=0), b[m:-m] - b[m:-m].mean(axis=0)
    n = min(int(max_lag_s * fs), len(a) // 4)
    cs = np.empty(2 * n + 1)
    for j, k in enumerate(range(-n, n + 1)):
        # k > 0: the sensor's sample at t matches the arm at t + k: its true time is later.
        x, y = (a[k:], b[:len(b) - k]) if k >= 0 else (a[:k], b[-k:])
        cs[j] = float(np.sum(x * y) / (np.linalg.norm(x) * np.linalg.norm(y) + 1e-300))
    j = int(np.argmax(cs))
    frac = 0.0
    if 0 < j < len(cs) - 1:
        den = cs[j - 1] - 2 * cs[j] + cs[j + 1]
        frac = 0.5 * (cs[j - 1] - cs[j + 1]) / den if den < 0 else 0.0
    return (j - n + frac) / fs, float(cs[j])
