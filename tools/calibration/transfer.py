"""Cross-validation: a calibration fitted on one run, applied to another run.

The calibrated readings of the other run come through the drivers' decoder with the
written calibration.toml (so the convention and its inversion are checked end to end);
the nominal readings through the same decoder with the calibration at identity. Both are
compared with that run's arm-derived truth through the same differentiator and low-pass
(align.build), at the sparser stream's times. The per-axis form is applied with the
tool's own correction to the nominal readings (the same affine map the drivers apply).
"""
from __future__ import annotations

import numpy as np

from gateway.contract.config import Config, load_config
from tools.calibration import align
from tools.calibration.differentiator import Differentiator
from tools.calibration.inputs import read_motionpak, read_poses
from tools.calibration.pipeline import Result, rms_total


def transfer(result: Result, calibration_toml, truth_path, can_path, cfg: Config, progress: bool | None = False) -> dict:
    """Residual RMS on the other run: nominal transfer, per-axis form, the written calibration."""
    rep = result.report
    diff = Differentiator(rep["differentiator"]["method"], rep["differentiator"]["cutoff_hz"])
    poses = read_poses(truth_path)
    lag = rep["sync"]["lag_applied_s"]
    nom = read_motionpak(can_path, cfg, progress=progress).shifted(lag)
    cal_cfg = load_config(calibration_toml)
    cal = read_motionpak(can_path, cal_cfg, apply_config_calibration=True, progress=progress).shifted(lag)
    Cn = align.build(poses, nom, diff)
    Cc = align.build(poses, cal, diff)
    lever = np.asarray(cal_cfg.sensors.motionpak.lever_arm_m if result.lever_arm_fitted else result.lever_arm_m)
    out = {}
    for kind in ("gyro", "accel"):
        truth_n = Cn.rate_true if kind == "gyro" else Cn.force_true(lever)
        truth_c = Cc.rate_true if kind == "gyro" else Cc.force_true(lever)
        raw = Cn.gyro if kind == "gyro" else Cn.accel
        calib = Cc.gyro if kind == "gyro" else Cc.accel
        nominal = rms_total(truth_n - raw)
        per_axis = rms_total(truth_n - result.fit(kind, "per_axis").correct(raw, Cn.temperature_c))
        written = rms_total(truth_c - calib)
        out[kind] = {"nominal": nominal, "per_axis": per_axis, rep["form"]: written,
                     "cut_pct": 100.0 * (1.0 - written / nominal),
                     "per_axis_cut_pct": 100.0 * (1.0 - per_axis / nominal),
                     "samples": int(min(len(Cn.t_s), len(Cc.t_s)))}
    return out
