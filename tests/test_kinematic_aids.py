"""The IMU-driven (kinematic) mode's aids: the accelerometer as gravity reference and a clipped
gyro axis used as the bound it is, on the kernels and on BROAD's real data."""
from __future__ import annotations

import dataclasses
import logging
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from ekf.kernels import layout as lay
from ekf.kernels import propagation as prop
from ekf.kernels import updates as upd
from ekf.filter import KambaraEKF
from ekf.quat import quat_from_euler
from gateway.contract.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench import score_broad  # noqa: E402


def _ekf(attitude=(0.1, -0.2, 0.3), **est):
    cfg = load_config()
    cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, **est))
    ekf = KambaraEKF(cfg)
    ekf.initialise(0.0, quat_from_euler(*attitude))
    ekf.enter_kinematic_mode()
    return ekf


def test_a_clipped_run_grows_the_angle_variance_as_its_length_squared():
    """n steps with the x gyro axis clipped add n^2 (sd dt)^2 to that axis's angle variance
    (the rate beyond the bound persists through the run), not n (sd dt)^2."""
    sd, dt = 0.7, 0.01
    ekf = _ekf(clipped_rate_sd_rad_s=sd, gyro_scale_sd=0.0)
    ekf.par[lay.PAR_NOISE_KINEMATIC_MODE:lay.PAR_NOISE_KINEMATIC_MODE + lay.ERR_SIZE] = 0.0   # only the clip's noise
    ekf.P[:] = np.eye(lay.ERR_SIZE) * 1e-12
    ekf.xn[lay.NOM_GYRO_BIAS:lay.NOM_GYRO_BIAS + 3] = 0.0
    e = lay.ERR_ATTITUDE
    for n in range(1, 8):
        prop.predict_kinematic_mem(ekf.par, ekf._mem, dt, 3.49, 0.0, 0.0, 0.0, 0.0, -9.80665, 1, False)
    # rotation about x only: theta_x is not mixed with the other axes by -S(w) dth
    assert ekf.P[e, e] == pytest.approx(49 * (sd * dt) ** 2 + 1e-12, rel=1e-6)
    prop.predict_kinematic_mem(ekf.par, ekf._mem, dt, 0.1, 0.0, 0.0, 0.0, 0.0, -9.80665, 0, False)
    assert ekf._carry[lay.CARRY_CLIP_RUN] == 0.0     # the run ends with an unclipped reading


def test_gravity_reference_pulls_tilt_back_and_weighs_motion_less():
    """A tilt error of 2 deg at rest is corrected by the accelerometer; the same reading under
    a 3 m/s^2 shake moves the tilt less (its sd grows with | |f| - g | and the estimate of the
    non-gravity acceleration)."""
    moved = []
    for shake in (0.0, 3.0):
        ekf = _ekf((0.0, 0.0, 0.0), gravity_reference_sd_m_s2=0.3, gravity_reference_dynamic_gain=3.0)
        true_roll = math.radians(2.0)
        # at rest f = -g k, k = R^T e_z = [0, sin(roll), cos(roll)] for a roll alone
        f = np.array([0.0, -9.80665 * math.sin(true_roll), -9.80665 * math.cos(true_roll)]) + np.array([shake, 0, 0])
        upd.update(upd.UPDATE_GRAVITY, ekf.par, ekf._mem, *f, 0.0, 0.0, 0.0, 0.0, 0, False)
        moved.append(ekf.euler_deg()[0])
    assert 0.2 < moved[0] <= 2.0 and 0.0 < moved[1] < 0.5 * moved[0], moved


def _broad(trial, tmp_path, **over):
    tr = next(t for t in score_broad.trials() if t.name.startswith(trial))
    from tools.replay import replay_files
    cfg = load_config(score_broad.FIXTURE)
    cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, **over))
    out = tmp_path / f"{trial}-{len(over)}.csv"
    logging.disable(logging.WARNING)
    try:
        replay_files(cfg, tr / "can.log", tr / "tcm2.log", out, progress=False)
    finally:
        logging.disable(logging.NOTSET)
    return score_broad.score(*score_broad.load_state_csv(out), tr)


broad = pytest.mark.skipif(not score_broad.trials(), reason="../shared/data/broad not present")


@broad
def test_broad_continuous_rotation_without_rest_holds_tilt(tmp_path):
    """BROAD 01: slow rotation with no rest break and no thrust: with the gravity reference the
    attitude beats the best anchor (ahrs EKF, 2.59 deg total) and the filter without it."""
    on = _broad("01", tmp_path)
    off = _broad("01", tmp_path, gravity_reference_sd_m_s2=0.0)
    assert on["total_rmse_deg"] < 2.59 and on["total_rmse_deg"] < 0.95 * off["total_rmse_deg"], (on, off)
    assert on["inclination_rmse_deg"] < 1.6


@broad
def test_broad_clipped_gyro_as_a_bound(tmp_path):
    """BROAD 36: 14.6 % of conversions clip a gyro axis at the ADC's 200 deg/s: taken as the
    bound they are (the expected excess beyond it added) the tilt error is a third smaller than
    taking the clipped reading as the rate."""
    bound = _broad("36", tmp_path)
    clipped = _broad("36", tmp_path, clipped_rate_excess_rad_s=0.0)
    assert bound["inclination_rmse_deg"] < 0.75 * clipped["inclination_rmse_deg"], (bound, clipped)
