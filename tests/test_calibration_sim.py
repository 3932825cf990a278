"""`kambara calibrate` on the simulator's arm rig: the known unit errors are recovered, the
calibration cuts the integration drift as the paper reports, the written calibration.toml
is a configuration the drivers apply, and bad inputs give clear errors.

Tolerances (arm rig, 60 s, seed 1; the largest errors over seeds 0-5 were about half of
these): sensitivity elements 1e-3; gyro bias 4e-3 rad/s at 0 C and 1.5e-3 rad/s at the
run's mid temperature; accelerometer bias 0.05 m/s^2 at 0 C and 0.015 m/s^2 mid-run;
temperature coefficients 2e-3 m/s^2/C and 2e-4 rad/s/C; lever arm 15 mm; every error
within 5 of its reported standard errors.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from gateway.cli import main as kambara
from gateway.contract.config import load_config
from tools.calibration.inputs import InputError, read_motionpak
from tools.calibration.pipeline import Options, calibrate
from tools.calibration.transfer import transfer
from tools.sim import arm_rig

TOL = {"sensitivity": 1e-3, "gyro_bias_0c": 4e-3, "gyro_bias_mid": 1.5e-3, "accel_bias_0c": 0.05,
       "accel_bias_mid": 0.015, "accel_k": 2e-3, "gyro_k": 2e-4, "lever_arm_m": 0.015}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("arm_rig")
    out = arm_rig.simulate(load_config(), seed=1, duration_s=60.0)
    arm_rig.write_outputs(out, d)
    return d, out.summary()


@pytest.fixture(scope="module")
def calibrated(rig, tmp_path_factory):
    d, truth = rig
    out = tmp_path_factory.mktemp("cal")
    rc = kambara(["calibrate", "--truth", str(d / "poses.csv"), "--can", str(d / "can.log"),
                  "--tcm2", str(d / "tcm2.log"), "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "report.json").read_text()), truth


def test_recovers_the_rigs_biases_sensitivities_and_lever_arm(calibrated):
    out, r, t = calibrated
    T_mid = float(np.mean(t["temperature_c"]))
    for kind in ("accel", "gyro"):
        S_err = np.abs(np.array(r[f"{kind}_sensitivity"]) - t[f"{kind}_sensitivity"])
        assert S_err.max() < TOL["sensitivity"], (kind, S_err)
        assert np.all(S_err < 5 * np.array(r[f"{kind}_sensitivity_se"]) + 1e-9)
    kt = {"accel": "accel_temp_coeff_m_s2_per_c", "gyro": "gyro_temp_coeff_rad_s_per_c"}
    kb = {"accel": "accel_bias_m_s2", "gyro": "gyro_bias_rad_s"}
    assert r["temperature_c"]["coefficient_fitted"] and r["bias_at"] == "0 C"
    for kind in ("accel", "gyro"):
        b_err = np.abs(np.array(r[f"{kind}_bias"]) - t[kb[kind]])
        k_err = np.abs(np.array(r[f"{kind}_temp_coeff"]) - t[kt[kind]])
        mid_err = np.abs(np.array(r[f"{kind}_bias"]) + T_mid * np.array(r[f"{kind}_temp_coeff"])
                         - np.array(t[kb[kind]]) - T_mid * np.array(t[kt[kind]]))
        assert b_err.max() < TOL[f"{kind}_bias_0c"], (kind, b_err)
        assert mid_err.max() < TOL[f"{kind}_bias_mid"], (kind, mid_err)
        assert k_err.max() < TOL[f"{kind}_k"], (kind, k_err)
        assert np.all(b_err < 5 * np.array(r[f"{kind}_bias_se"]))
    assert r["lever_arm_fitted"]
    l_err = np.abs(np.array(r["lever_arm_m"]) - t["lever_arm_m"])
    assert l_err.max() < TOL["lever_arm_m"] and np.all(l_err < 5 * np.array(r["lever_arm_se_m"]))
    assert r["warnings"] == []
    # The residual falls to the noise level: a tenth of the nominal transfer's or better.
    assert r["gyro_residual_rms"] < 0.2 * r["gyro_nominal_residual_rms"]
    assert r["accel_residual_rms"] < 0.1 * r["accel_nominal_residual_rms"]


def test_calibration_cuts_the_integration_drift_as_the_paper_reports(calibrated):
    _, r, _ = calibrated
    vp, at = r["drift"]["velocity_position"], r["drift"]["attitude"]
    assert vp["calibrated"]["windows"] >= 30 and vp["calibrated"]["window_s"] == 15.0
    # 5.4: velocity and position drift "very sensitive to the bias": an order of magnitude less.
    assert vp["calibrated"]["velocity_error_m_s_median"] < 0.1 * vp["nominal"]["velocity_error_m_s_median"]
    assert vp["calibrated"]["position_error_m_median"] < 0.1 * vp["nominal"]["position_error_m_median"]
    assert vp["calibrated"]["velocity_error_m_s_max"] < 0.1  # m/s after 15 s
    # 5.5: the paper's worst gyro drift was 4 deg/min (1 deg in 15 s).
    assert at["calibrated"]["drift_deg_per_min_max"] < 4.0
    assert at["calibrated"]["drift_deg_per_min_max"] < 0.2 * at["nominal"]["drift_deg_per_min_max"]


def test_tcm2_against_the_arm_and_the_inclinometer_model(calibrated):
    _, r, _ = calibrated
    tc = r["drift"]["tcm2"]
    assert tc["words"] > 500 and tc["roll_vs_arm"]["n"] > 30
    # The module's tilt is the specific force's direction: matches the accelerometer-aware
    # model to its noise (0.2 deg), and is off the arm's attitude under acceleration.
    assert tc["roll_vs_inclinometer_model"]["rms_deg"] < 0.5
    assert tc["pitch_vs_inclinometer_model"]["rms_deg"] < 0.5
    assert tc["roll_vs_arm"]["rms_deg"] > tc["roll_vs_inclinometer_model"]["rms_deg"]


def test_outputs_are_a_configuration_and_plots(calibrated, rig):
    out, r, _ = calibrated
    text = (out / "calibration.toml").read_text()
    assert 'extends = "kambara"' in text and "[calibration]" in text and "[sensors.motionpak]" in text
    cal = load_config(out / "calibration.toml")
    np.testing.assert_allclose(cal.calibration.gyro_sensitivity, r["gyro_sensitivity"], rtol=1e-8)
    np.testing.assert_allclose(cal.sensors.motionpak.lever_arm_m, r["lever_arm_m"], rtol=1e-8)
    for name in ("fig3_accel.png", "fig3_gyro.png", "fig4_velocity.png", "fig5_position.png",
                 "fig6_attitude.png", "fig7_tcm2.png"):
        assert (out / name).stat().st_size > 10_000, name


def test_drivers_applying_the_written_calibration_reproduce_the_fit(calibrated, rig):
    """The drivers invert reading = S true + k T + b with the written file: their readings
    match the arm as well as the fit said (the convention holds end to end)."""
    out, r, _ = calibrated
    d, _ = rig
    cfg = load_config()
    res = calibrate(d / "poses.csv", d / "can.log", cfg, Options(progress=False))
    tr = transfer(res, out / "calibration.toml", d / "poses.csv", d / "can.log", cfg)
    assert tr["gyro"]["full"] == pytest.approx(r["gyro_residual_rms"], rel=0.05)
    assert tr["accel"]["full"] == pytest.approx(r["accel_residual_rms"], rel=0.05)
    assert tr["gyro"]["cut_pct"] > 85 and tr["accel"]["cut_pct"] > 90


def test_fit_ignores_the_calibration_of_the_given_config(rig, tmp_path):
    """--config with some calibration already in it: the fit is on nominal readings all the same."""
    d, _ = rig
    other = tmp_path / "other.toml"
    other.write_text('extends = "kambara"\n[calibration]\n'
                     'gyro_sensitivity = [[1.1, 0.0, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 1.0]]\n'
                     'gyro_bias_rad_s = [0.1, 0.0, 0.0]\naccel_bias_m_s2 = [0.5, 0.0, 0.0]\n')
    nominal = read_motionpak(d / "can.log", load_config())
    through_other = read_motionpak(d / "can.log", load_config(other))
    np.testing.assert_array_equal(nominal.rate_rad_s, through_other.rate_rad_s)
    np.testing.assert_array_equal(nominal.force_m_s2, through_other.force_m_s2)
    applied = read_motionpak(d / "can.log", load_config(other), apply_config_calibration=True)
    assert np.abs(applied.rate_rad_s - nominal.rate_rad_s).max() > 0.05


# ------------------------------------------------------------------ bad inputs

@pytest.fixture(scope="module")
def small_rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("small_rig")
    arm_rig.write_outputs(arm_rig.simulate(load_config(), seed=2, duration_s=12.0, tcm2=False), d)
    return d


def _run(truth, can, out, *extra):
    return kambara(["calibrate", "--truth", str(truth), "--can", str(can), "--out", str(out), "--no-plots", *extra])


def _poses(d):
    lines = (d / "poses.csv").read_text().splitlines()
    return lines[0], lines[1:]


def test_unsorted_pose_times_are_a_clear_error(small_rig, tmp_path, capsys):
    head, rows = _poses(small_rig)
    rows[500], rows[501] = rows[501], rows[500]
    (tmp_path / "poses.csv").write_text("\n".join([head] + rows) + "\n")
    assert _run(tmp_path / "poses.csv", small_rig / "can.log", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "poses.csv:503" in err and "sorted by time" in err
    assert not (tmp_path / "out" / "calibration.toml").exists()


def test_a_gap_in_the_poses_is_a_clear_error(small_rig, tmp_path, capsys):
    head, rows = _poses(small_rig)
    rows = rows[:4000] + rows[6200:]  # 2 s without poses
    (tmp_path / "poses.csv").write_text("\n".join([head] + rows) + "\n")
    assert _run(tmp_path / "poses.csv", small_rig / "can.log", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "gap of 2.0" in err and "--max-gap" in err


def test_a_gap_in_the_can_capture_is_a_clear_error(small_rig, tmp_path, capsys):
    lines = (small_rig / "can.log").read_text().splitlines()
    t = np.array([float(x[1:x.index(")")]) for x in lines])
    keep = [x for x, ti in zip(lines, t) if not (t[0] + 5.0 < ti < t[0] + 6.5)]
    (tmp_path / "can.log").write_text("\n".join(keep) + "\n")
    assert _run(small_rig / "poses.csv", tmp_path / "can.log", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "MotionPak stream has" in err and "gap of 1.5" in err


def test_truth_that_does_not_overlap_the_capture_is_a_clear_error(small_rig, tmp_path, capsys):
    head, rows = _poses(small_rig)
    shifted = []
    for row in rows:
        t, rest = row.split(",", 1)
        shifted.append(f"{float(t) + 3600.0:.6f},{rest}")
    (tmp_path / "poses.csv").write_text("\n".join([head] + shifted) + "\n")
    assert _run(tmp_path / "poses.csv", small_rig / "can.log", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert "overlap" in err and "one time base" in err


@pytest.mark.parametrize("text,match", [
    ("t,x,y,z,roll,pitch,yaw\n1,0,0,0,0,0,0\n", "header must be"),
    ("t,x,y,z,roll_deg,pitch_deg,yaw_deg\n1,0,0,0,0,0\n", "expected 7 values"),
    ("t,x,y,z,roll_deg,pitch_deg,yaw_deg\n1,0,0,nan,0,0,0\n", "not finite"),
    ("t,x,y,z,roll_deg,pitch_deg,yaw_deg\n1,0,0,abc,0,0,0\n", "not a number"),
])
def test_malformed_truth_files(small_rig, tmp_path, text, match):
    p = tmp_path / "poses.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        calibrate(p, small_rig / "can.log", load_config(), Options(progress=False))


def test_can_capture_out_of_time_order_is_a_clear_error(small_rig, tmp_path):
    lines = (small_rig / "can.log").read_text().splitlines()
    lines[100], lines[300] = lines[300], lines[100]
    (tmp_path / "can.log").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="not in receive-time order"):
        read_motionpak(tmp_path / "can.log", load_config())


def test_kambara_sim_arm_rig_writes_poses_and_the_units_errors(tmp_path, capsys):
    assert kambara(["sim", "--scenario", "arm_rig", "--seed", "4", "--duration", "5", "--out", str(tmp_path)]) == 0
    head = (tmp_path / "poses.csv").read_text().splitlines()
    assert head[0] == "t,x,y,z,roll_deg,pitch_deg,yaw_deg"
    assert len(head) - 1 == 5 * 1100 + 1  # 1.1 kHz
    xyz = np.array([[float(v) for v in row.split(",")[1:4]] for row in head[1:200]])
    ticks = xyz / arm_rig.POSITION_TICK_M
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)  # 0.5 mm quantisation
    info = json.loads((tmp_path / "arm_rig.json").read_text())
    assert np.array(info["accel_sensitivity"]).shape == (3, 3) and len(info["gyro_bias_rad_s"]) == 3
    for name in ("can.log", "tcm2.log", "truth.csv", "faults.json", "truth_params.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    # 100 Hz MotionPak (3 frames a conversion + DEPTH every 5th), 10 Hz TCM2.
    n_can = len((tmp_path / "can.log").read_text().splitlines())
    assert abs(n_can - 5 * 100 * 3.2) < 20
    assert abs(len((tmp_path / "tcm2.log").read_text().splitlines()) - 50) <= 1
