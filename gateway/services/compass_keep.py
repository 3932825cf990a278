"""The compass's residual hard and soft iron, learned by the filter in one dive, carried into
the next as a configuration overlay (``kambara replay ... --compass-out compass.toml``).

Why: heading comes from the magnetometer, and a constant residual hard iron b_m (uT, {B})
cannot be told from a heading error until the vehicle turns (or rolls and pitches enough):
at Canberra's 23 uT horizontal field, 1 uT of b_m across the field is 2.5 deg of heading.
The filter estimates b_m and the residual soft iron E (ekf/filter.py), and a dive with turns
(a survey's legs, the manoeuvre's compass swing) pins them to a few hundredths of a uT; a
dive that starts without turning (a survey's first 90 s leg) is then right from its first
second if it starts from what the previous dive learned, as a compass calibration is carried
on any vehicle.

Conventions. The drivers publish B = S^-1 (v - h) (drivers/tcm2.py, S = mag_soft_iron,
h = mag_hard_iron_ut of [calibration]); the filter models B = (I + E) R^T B_I + b_m. So the
module's reading is v = S (I + E) R^T B_I + S b_m + h, and the calibration that leaves no
residual is

    h' = h + S b_m,    S' = S (I + E)    (symmetrised: E is symmetric and S near I)

The overlay also narrows the filter's priors on what is left (estimator.mag_bias_sd_ut and
mag_soft_iron_sd) to the learned standard deviations, the largest axis of each (the config
keys are one number; the vertical axis of a level dive is the least known), with floors so
a later dive can still correct a drifting vehicle field.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gateway.contract.config import Config, _merge, toml_array, toml_number, write_text_atomic

# Floors on the carried priors: the hard iron of a vehicle drifts (battery currents,
# magnetised tools); 0.05 uT is 0.12 deg of heading here.
MIN_HARD_IRON_SD_UT = 0.05
MIN_SOFT_IRON_SD = 0.001
# The learned horizontal hard iron must be known this much better than the prior it started
# from, else the dive did not turn enough to calibrate anything.
REQUIRED_IMPROVEMENT = 0.5


class CompassCalError(ValueError):
    """The dive cannot calibrate the compass (too few turns, or no magnetometer data)."""


@dataclass
class CompassFit:
    hard_iron_ut: np.ndarray        # h', {B}
    soft_iron: np.ndarray           # S', {B}
    residual_hard_ut: np.ndarray    # b_m the filter ended with
    residual_soft: np.ndarray       # E (xx, yy, zz, xy, xz, yz)
    sd_hard_ut: np.ndarray          # its sd per axis
    sd_soft: np.ndarray             # E's sd per element
    prior_hard_sd_ut: float
    prior_soft_sd: float
    horizontal_field_ut: float      # the site's, for the heading equivalent in the comments

    @property
    def hard_sd_ut(self) -> float:
        return max(float(self.sd_hard_ut.max()), MIN_HARD_IRON_SD_UT)

    @property
    def soft_sd(self) -> float:
        return max(float(self.sd_soft.max()), MIN_SOFT_IRON_SD)


def fit_from_filter(cfg: Config, ekf) -> CompassFit:
    """The calibration that absorbs the residuals of a KambaraEKF at the end of a dive."""
    from ekf.filter import EBM, ESI, NBM, NSI
    b_m = np.array(ekf.xn[NBM], dtype=float)
    exx, eyy, ezz, exy, exz, eyz = (float(v) for v in ekf.xn[NSI])
    E = np.array([[exx, exy, exz], [exy, eyy, eyz], [exz, eyz, ezz]])
    S = np.asarray(cfg.calibration.mag_soft_iron, dtype=float)
    h = np.asarray(cfg.calibration.mag_hard_iron_ut, dtype=float)
    S_new = S @ (np.eye(3) + E)
    S_new = 0.5 * (S_new + S_new.T)
    P = ekf.P
    return CompassFit(hard_iron_ut=h + S @ b_m, soft_iron=S_new, residual_hard_ut=b_m,
                      residual_soft=np.array(ekf.xn[NSI], dtype=float),
                      sd_hard_ut=np.sqrt(np.maximum(np.diagonal(P[EBM, EBM]), 0.0)),
                      sd_soft=np.sqrt(np.maximum(np.diagonal(P[ESI, ESI]), 0.0)),
                      prior_hard_sd_ut=cfg.estimator.mag_bias_sd_ut, prior_soft_sd=cfg.estimator.mag_soft_iron_sd,
                      horizontal_field_ut=cfg.site.field_ut * math.cos(math.radians(cfg.site.inclination_deg)))


def check(fit: CompassFit, fused_magnetometer: int) -> None:
    """Refuse a calibration the dive could not have learned."""
    if fused_magnetometer == 0:
        raise CompassCalError("no magnetometer reading was fused: nothing to calibrate the compass from")
    if not (np.isfinite(fit.hard_iron_ut).all() and np.isfinite(fit.soft_iron).all()):
        raise CompassCalError("the learned compass calibration is not finite")
    horizontal = float(fit.sd_hard_ut[:2].max())
    if horizontal > REQUIRED_IMPROVEMENT * fit.prior_hard_sd_ut:
        raise CompassCalError(
            f"the horizontal hard iron is still uncertain to {horizontal:.2f} uT (sd) against a prior of "
            f"{fit.prior_hard_sd_ut:.2f} uT: the dive did not turn enough to calibrate the compass")


def compass_toml(fit: CompassFit, extends: str, by: str = "`kambara replay --compass-out`") -> str:
    """The overlay: [calibration] mag_hard_iron_ut / mag_soft_iron, [estimator] priors."""
    when = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    heading_deg = math.degrees(fit.hard_sd_ut / fit.horizontal_field_ut)
    return "\n".join([
        f"# Written by {by} ({when}): the residual hard and soft iron the",
        "# filter learned in that dive, folded into the calibration (gateway/services/compass_keep.py).",
        f"# Learned residual b_m = {toml_array(fit.residual_hard_ut)} uT, sd {toml_array(fit.sd_hard_ut)} uT;",
        f"# soft iron E = {toml_array(fit.residual_soft)}, sd {toml_array(fit.sd_soft)}.",
        f"extends = {json.dumps(extends)}",
        "",
        "[calibration]",
        f"mag_hard_iron_ut = {toml_array(fit.hard_iron_ut)}",
        f"mag_soft_iron = {toml_array(fit.soft_iron)}",
        "",
        "[estimator]",
        f"mag_bias_sd_ut = {toml_number(fit.hard_sd_ut)}      # was {toml_number(fit.prior_hard_sd_ut)}; "
        f"about {heading_deg:.2f} deg of heading at {fit.horizontal_field_ut:.0f} uT horizontal",
        f"mag_soft_iron_sd = {toml_number(fit.soft_sd)}   # was {toml_number(fit.prior_soft_sd)}",
        "",
    ])


# What a compass overlay may set when the live gateway applies it (apply_kept): nothing else.
KEPT_KEYS = {"calibration": ("mag_hard_iron_ut", "mag_soft_iron"),
             "estimator": ("mag_bias_sd_ut", "mag_soft_iron_sd")}


def learned(cfg: Config, ekf, fused_magnetometer: int) -> CompassFit:
    """What a dive that ran with ``cfg`` calibrated, or CompassCalError saying why it did not."""
    fit = fit_from_filter(cfg, ekf)
    check(fit, fused_magnetometer)
    return fit


def write(fit: CompassFit, path, extends: str, by: str = "`kambara replay --compass-out`") -> None:
    """The overlay to ``path``, whole or not at all (a new file renamed over the old one)."""
    path = Path(os.path.expanduser(str(path)))
    if extends != "kambara":
        extends = str(Path(extends).resolve())
    write_text_atomic(path, compass_toml(fit, extends, by))


def apply_kept(tables: dict, path) -> dict:
    """``tables`` (gateway.contract.config load_raw) with the calibration a compass overlay at ``path``
    keeps (KEPT_KEYS only: its ``extends`` and anything else are not read). ValueError if the
    file is not such an overlay; the caller validates the result (gateway.contract.config from_dict)."""
    with open(os.path.expanduser(str(path)), "rb") as f:
        data = tomllib.load(f)
    for section, keys in KEPT_KEYS.items():
        for key in keys:
            if key not in data.get(section, {}):
                raise ValueError(f"{path}: no {section}.{key}: not a compass calibration overlay")
    return _merge(tables, {s: {k: data[s][k] for k in keys} for s, keys in KEPT_KEYS.items()})
