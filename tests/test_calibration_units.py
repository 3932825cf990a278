"""Calibration building blocks: differentiator, kinematics (pitch +/-90 deg, wraps, uneven
steps), least squares (recovery, standard errors, excitation warning)."""
from __future__ import annotations

import numpy as np
import pytest

from tools.calibration.differentiator import Differentiator
from tools.calibration.kinematics import continuous_sign, plate_motion, quats_from_euler, euler_from_quats
from tools.calibration.lsq import fit_triad
from tools.sim.arm_rig import make_motion

FS = 200.0


def _sine(t, f=0.5, a=2.0):
    w = 2 * np.pi * f
    return a * np.sin(w * t), a * w * np.cos(w * t), -a * w * w * np.sin(w * t)


@pytest.mark.parametrize("method", ["zero_phase", "savgol"])
def test_zero_lag_differentiators_track_a_sine(method):
    t = np.arange(0, 20, 1 / FS)
    x, dx, ddx = _sine(t)
    d = Differentiator(method, cutoff_hz=3.0)
    x0, x1, x2 = d.derivatives(x, FS, 2)
    m = slice(int(2 * FS), -int(2 * FS))  # away from the ends (settling)
    assert np.max(np.abs(x1[m] - dx[m])) < 0.01 * np.max(np.abs(dx))
    assert np.max(np.abs(x2[m] - ddx[m])) < 0.02 * np.max(np.abs(ddx))


def test_causal_differentiator_lags_by_its_group_delay_and_smooth_matches():
    t = np.arange(0, 30, 1 / FS)
    f = 0.3
    x, dx, _ = _sine(t, f)
    d = Differentiator("causal", cutoff_hz=3.0)
    _, x1, _ = d.derivatives(x, FS, 2)
    # The causal filter only delays (and barely attenuates) a tone well inside its band.
    m = slice(int(5 * FS), None)
    lags = np.arange(0, 60)
    err = [np.sqrt(np.mean((x1[m] - np.roll(dx, k)[m]) ** 2)) for k in lags]
    k = int(np.argmin(err))
    assert 0.05 < k / FS < 0.2  # a 4th-order 3 Hz Butterworth: about 0.1 s at low frequency
    assert err[k] < 0.02 * np.max(np.abs(dx))
    # smooth() is the same low-pass as in derivatives(): what the sensor stream gets.
    np.testing.assert_allclose(d.smooth(x, FS), d.derivatives(x, FS, 0)[0])


def test_cutoff_above_nyquist_is_refused():
    with pytest.raises(ValueError, match="Nyquist"):
        Differentiator("zero_phase", 60.0).smooth(np.zeros(1000), 100.0)


def test_euler_to_quaternion_continuous_through_wraps():
    e = np.radians([[179.0, 10.0, 179.5], [-179.0, 10.0, -179.5]])
    q = continuous_sign(quats_from_euler(e))
    assert np.dot(q[0], q[1]) > 0.999  # two close attitudes, however the angles wrap
    np.testing.assert_allclose(euler_from_quats(q), e, atol=1e-12)


@pytest.mark.parametrize("rate_hz,jitter", [(1100.0, 0.0), (14.0, 0.4)])
def test_plate_rate_from_poses_through_pitch_90(rate_hz, jitter):
    """Body rate and specific force from Euler-angle poses (pitch passes +/-90 deg, yaw and roll
    wrap), at the arm rig's 1.1 kHz and at a real robot's ~14 Hz with uneven steps."""
    rng = np.random.default_rng(3)
    motion = make_motion(rng, 40.0)
    tp = np.arange(0, 40, 1 / rate_hz)  # pitch passes 90 deg within 25 s (arm_rig.make_motion)
    tp = tp + rng.uniform(-jitter, jitter, len(tp)) / rate_hz
    tp = np.unique(tp)
    eul = euler_from_quats(motion.quat(tp))  # what an arm reports: wrapped angles
    assert np.max(np.abs(np.degrees(eul[:, 1]))) > 85.0
    q = quats_from_euler(eul)
    grid = np.arange(2, 38, 0.01)
    cutoff = min(5.0, rate_hz / 7)
    pm = plate_motion(tp, q, motion.position(tp), grid, Differentiator("zero_phase", cutoff))
    m = slice(200, -200)
    w_true = motion.rate_body(grid)
    # The same low-pass on the truth's own rate: the comparison the calibration makes.
    w_ref = Differentiator("zero_phase", cutoff).smooth(w_true, 100.0)
    err = np.abs(pm.rate_body_rad_s[m] - w_ref[m]).max()
    tol = 0.003 if rate_hz > 100 else 0.03
    assert err < tol * max(1.0, np.abs(w_true).max())
    f = pm.specific_force_body((0.1, -0.05, 0.08))
    assert np.all(np.abs(np.linalg.norm(f[m], axis=1) - 9.80665) < 1.0)


def _synthetic(rng, n=3000, excite=(1.0, 1.0, 1.0)):
    true = rng.normal(size=(n, 3)) * np.array(excite) * 5.0
    S = np.array([[1.02, 0.01, -0.005], [0.004, 0.97, 0.012], [-0.008, 0.006, 1.01]])
    b = np.array([0.1, -0.2, 0.05])
    k = np.array([0.003, -0.002, 0.001])
    T = np.linspace(15.0, 30.0, n)
    reading = true @ S.T + np.outer(T, k) + b + rng.normal(size=(n, 3)) * 0.01
    return true, reading, T, S, b, k


def test_lsq_recovers_full_matrix_temperature_and_lever_arm():
    rng = np.random.default_rng(0)
    true, reading, T, S, b, k = _synthetic(rng)
    K = rng.normal(size=(len(true), 3, 3))
    r = np.array([0.1, -0.2, 0.3])
    f0 = true - K @ r  # the arm-derived value at the plate origin
    fit = fit_triad("accel", f0, reading, form="full", temperature_c=T, fit_temperature=True, lever_matrix=K)
    np.testing.assert_allclose(fit.sensitivity, S, atol=1e-3)
    np.testing.assert_allclose(fit.bias, b, atol=5e-3)
    np.testing.assert_allclose(fit.temp_coeff, k, atol=3e-4)
    np.testing.assert_allclose(fit.lever_arm_m, r, atol=1e-3)
    # Errors within a few standard errors (the formal ones, independent samples here).
    assert np.all(np.abs(fit.sensitivity - S) < 5 * fit.se_sensitivity + 1e-12)
    assert np.all(np.abs(fit.bias - b) < 5 * fit.se_bias)
    assert np.all(np.abs(fit.lever_arm_m - r) < 5 * fit.se_lever_arm_m)
    # correct() inverts the model: the calibrated readings are the truth to the noise level.
    assert np.sqrt(np.mean((fit.correct(reading, T) - true) ** 2)) < 0.02
    assert not fit.warnings


def test_lsq_per_axis_form_keeps_the_matrix_diagonal():
    rng = np.random.default_rng(1)
    true, reading, T, S, b, k = _synthetic(rng)
    fit = fit_triad("gyro", true, reading, form="per_axis", temperature_c=T, fit_temperature=True)
    assert np.count_nonzero(fit.sensitivity - np.diag(np.diag(fit.sensitivity))) == 0
    np.testing.assert_allclose(np.diag(fit.sensitivity), np.diag(S), atol=0.02)


def test_lsq_warns_when_an_axis_is_not_excited():
    rng = np.random.default_rng(2)
    true, reading, T, S, b, k = _synthetic(rng, excite=(1.0, 1.0, 0.0005))
    fit = fit_triad("gyro", true, reading, form="full", min_excitation=0.05)
    assert any("axis Z" in w and "not excited" in w for w in fit.warnings)
    assert not any("axis X" in w for w in fit.warnings)
