"""Real robot-arm data (../shared/data/arm): a calibration fitted by `kambara calibrate` on one
run, applied through the drivers to the other run, cuts the residual against the robot-derived
truth (low frequency: both through the same ~2 Hz low-pass, at the robot's report times) by
>= 55 % for the gyro and >= 35 % for the accelerometer, in both directions.
(Measured: S1->S3 77 % / 51 %, S3->S1 71 % / 42 %.) Skipped when the data is absent."""
from __future__ import annotations

import json

import pytest

from gateway.cli import main as kambara
from gateway.contract.config import load_config
from tools.calibration.pipeline import Options, calibrate
from tools.calibration.transfer import transfer

from conftest import SHARED

ARM = SHARED / "data" / "arm"
RUNS = {"S1": "eV50p_S1_LSM9DS0", "S3": "eV50p_S3_LSM9DS0"}

pytestmark = pytest.mark.skipif(not all((ARM / r / "can.log").is_file() for r in RUNS.values()),
                                reason=f"real arm data not found at {ARM}")


@pytest.mark.parametrize("fit_on,apply_to", [("S1", "S3"), ("S3", "S1")])
def test_cross_run_residual_cut(fit_on, apply_to, tmp_path):
    a, b = ARM / RUNS[fit_on], ARM / RUNS[apply_to]
    rc = kambara(["calibrate", "--truth", str(a / "poses.csv"), "--can", str(a / "can.log"), "--lever-arm", "0,0,0",
                  "--out", str(tmp_path), "--no-plots"])
    assert rc == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["differentiator"]["cutoff_hz"] == pytest.approx(2.04, abs=0.05)
    assert abs(report["sync"]["lag_estimated_s"]) < 0.02  # meta.json: residual lag about 0
    cfg = load_config()
    res = calibrate(a / "poses.csv", a / "can.log", cfg, Options(lever_arm_m=(0.0, 0.0, 0.0), progress=False))
    tr = transfer(res, tmp_path / "calibration.toml", b / "poses.csv", b / "can.log", cfg)
    g, f = tr["gyro"], tr["accel"]
    assert g["cut_pct"] >= 55.0, g
    assert f["cut_pct"] >= 35.0, f
    # The full 3x3 form beats the per-axis form, which beats the nominal transfer.
    assert g["full"] < g["per_axis"] < g["nominal"]
    assert f["full"] < f["per_axis"] < f["nominal"]
