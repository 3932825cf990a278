"""DIR/calibration.toml (a configuration file the drivers and the estimator load as is) and
DIR/report.json.

calibration.toml extends the configuration the run used ("kambara" by default) and
overrides the six MotionPak keys of [calibration], plus [sensors.motionpak] lever_arm_m
when the lever arm was fitted. Convention (docs/models.md section 3): reading = S true + k T + b;
the drivers invert it (true = S^-1 (reading - k T - b)).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path

import numpy as np

from gateway.contract.config import Config, ConfigError, load_config, toml_array
from tools.calibration.lsq import TriadFit


def calibration_toml(accel: TriadFit, gyro: TriadFit, lever_arm_m, lever_fitted: bool, extends: str,
                     note: str = "") -> str:
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"# Written by `kambara calibrate` ({when}). {note}".rstrip(),
        "# MotionPak calibration, docs/models.md section 3: reading = S true + k T + b (T in deg C);",
        "# the drivers invert it. Fitted on nominal-transfer readings against the arm's truth.",
        f"extends = {json.dumps(extends)}",
        "",
        "[calibration]",
        f"accel_sensitivity = {toml_array(accel.sensitivity)}",
        f"accel_temp_coeff_m_s2_per_c = {toml_array(accel.temp_coeff)}",
        f"accel_bias_m_s2 = {toml_array(accel.bias)}" + ("   # at 0 C" if accel.temp_fitted else ""),
        f"gyro_sensitivity = {toml_array(gyro.sensitivity)}",
        f"gyro_temp_coeff_rad_s_per_c = {toml_array(gyro.temp_coeff)}",
        f"gyro_bias_rad_s = {toml_array(gyro.bias)}" + ("   # at 0 C" if gyro.temp_fitted else ""),
    ]
    if lever_fitted:
        lines += [
            "",
            "[sensors.motionpak]",
            "# Fitted on the rig: the MotionPak from the plate origin, plate frame. It is the vehicle's",
            "# r_a only if the plate origin was the centre of mass; otherwise drop this table.",
            f"lever_arm_m = {toml_array(lever_arm_m)}",
        ]
    return "\n".join(lines) + "\n"


def write_outputs(out_dir, report: dict, toml_text: str) -> Config:
    """Write both files; the TOML is loaded back through the configuration loader to prove it."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = out / "calibration.toml"
    p.write_text(toml_text)
    try:
        cfg = load_config(p)
    except ConfigError as e:
        report.setdefault("warnings", []).append(f"calibration.toml does not load as a configuration: {e}")
        (out / "report.json").write_text(json.dumps(report, indent=1, allow_nan=True) + "\n")
        raise
    (out / "report.json").write_text(json.dumps(_clean(report), indent=1) + "\n")
    return cfg


def _clean(x):
    """JSON without NaN (as null) and with numpy scalars as Python numbers."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
