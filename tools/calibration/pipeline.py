"""The calibration run end to end: inputs -> synchronised comparison -> fits -> drift -> report.

Used by the command (cli.py), the tests and the bench. :func:`calibrate` returns the report
(a JSON-ready dict) and the pieces the plots need; it writes nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.contract.config import Config
from tools.calibration import align, drift, lsq
from tools.calibration.differentiator import Differentiator
from tools.calibration.inputs import ImuStream, InputError, Poses, Tcm2Stream, read_motionpak, read_poses, read_tcm2


@dataclass
class Options:
    method: str = "zero_phase"          # differentiator
    cutoff_hz: float | None = None      # None: align.auto_cutoff_hz
    form: str = "full"                  # what calibration.toml gets: "full" (3x3) or "per_axis"
    lever_arm_m: tuple | None = None    # None: fitted with the accelerometer
    lag_s: float | str = 0.0            # added to the sensor times; "auto": cross-correlation
    max_gap_s: float = 0.5
    min_temp_span_c: float = 2.0        # fit k only when the run spans this much temperature
    window_s: float = 15.0              # drift windows (the paper's figure 6: 15 s)
    step_s: float = 1.0
    gyro_min_excitation_rad_s: float = 0.05
    accel_min_excitation_m_s2: float = 1.0
    max_se_sensitivity: float = 0.01
    max_se_lever_arm_m: float = 0.01
    progress: bool | None = None        # None: a progress bar when stderr is a terminal


@dataclass
class Result:
    report: dict
    comparison: align.Comparison
    fits: dict                          # (kind, form) -> TriadFit
    lever_arm_m: np.ndarray
    lever_arm_fitted: bool
    imu: ImuStream
    poses: Poses
    tcm2: Tcm2Stream | None
    traces: dict = field(default_factory=dict)

    def fit(self, kind: str, form: str | None = None) -> lsq.TriadFit:
        return self.fits[(kind, form or self.report["form"])]


def rms_total(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(err) ** 2, axis=1))))


def _fit_dict(f: lsq.TriadFit, nominal_rms: float) -> dict:
    unit = "m_s2" if f.kind == "accel" else "rad_s"
    d = {
        f"{f.kind}_bias_{unit}": f.bias.tolist(),
        f"{f.kind}_bias_se_{unit}": f.se_bias.tolist(),
        f"{f.kind}_sensitivity": f.sensitivity.tolist(),
        f"{f.kind}_sensitivity_se": f.se_sensitivity.tolist(),
        "residual_rms_per_axis": f.residual_rms.tolist(),
        "residual_rms": f.residual_rms_total,
        "nominal_residual_rms": nominal_rms,
        "residual_cut_pct": 100.0 * (1.0 - f.residual_rms_total / nominal_rms) if nominal_rms > 0 else None,
        "samples": f.n_samples,
        "effective_samples": f.n_effective,
    }
    if f.temp_fitted:
        tu = "m_s2_per_c" if f.kind == "accel" else "rad_s_per_c"
        d[f"{f.kind}_temp_coeff_{tu}"] = f.temp_coeff.tolist()
        d[f"{f.kind}_temp_coeff_se_{tu}"] = f.se_temp_coeff.tolist()
        d["bias_at"] = "0 C"
    if f.lever_arm_m is not None:
        d["lever_arm_m"] = f.lever_arm_m.tolist()
        d["lever_arm_se_m"] = f.se_lever_arm_m.tolist()
    if f.warnings:
        d["warnings"] = list(f.warnings)
    return d


def fit_all(C: align.Comparison, opt: Options, cfg: Config) -> tuple[dict, np.ndarray, bool]:
    """Gyro and accelerometer in both forms; the lever arm with the accelerometer if not given."""
    span = float(np.ptp(C.temperature_c))
    fit_t = span >= opt.min_temp_span_c
    cal = cfg.calibration
    common = dict(temperature_c=C.temperature_c, fit_temperature=fit_t, n_effective=C.n_effective,
                  max_se_sensitivity=opt.max_se_sensitivity, max_se_lever_arm_m=opt.max_se_lever_arm_m)
    fits = {}
    lever_fitted = opt.lever_arm_m is None
    for form in lsq.FORMS:
        fits[("gyro", form)] = lsq.fit_triad("gyro", C.rate_true, C.gyro, form=form,
                                             fixed_temp_coeff=cal.gyro_temp_coeff_rad_s_per_c,
                                             min_excitation=opt.gyro_min_excitation_rad_s, **common)
        if lever_fitted:
            fits[("accel", form)] = lsq.fit_triad("accel", C.force0_true, C.accel, form=form,
                                                  lever_matrix=C.lever_matrix,
                                                  fixed_temp_coeff=cal.accel_temp_coeff_m_s2_per_c,
                                                  min_excitation=opt.accel_min_excitation_m_s2, **common)
        else:
            fits[("accel", form)] = lsq.fit_triad("accel", C.force_true(opt.lever_arm_m), C.accel, form=form,
                                                  fixed_temp_coeff=cal.accel_temp_coeff_m_s2_per_c,
                                                  min_excitation=opt.accel_min_excitation_m_s2, **common)
    lever = fits[("accel", opt.form)].lever_arm_m if lever_fitted else np.asarray(opt.lever_arm_m, float)
    return fits, np.asarray(lever, float), lever_fitted


def calibrate(truth_path, can_path, cfg: Config, opt: Options | None = None, tcm2_path=None) -> Result:
    opt = opt or Options()
    if opt.form not in lsq.FORMS:
        raise InputError(f"--form {opt.form!r}: expected one of {', '.join(lsq.FORMS)}")
    poses = read_poses(truth_path)
    imu = read_motionpak(can_path, cfg, progress=opt.progress)
    tcm2 = read_tcm2(tcm2_path, cfg) if tcm2_path else None
    cutoff = opt.cutoff_hz or align.auto_cutoff_hz(poses, imu)
    sparse_hz = min(poses.rate_hz, imu.rate_hz)
    if cutoff >= 0.5 * sparse_hz:
        raise InputError(f"--cutoff-hz {cutoff:g} is not below half the sparser stream's rate ({sparse_hz:.1f} Hz): "
                         "above it there is no truth to compare with")
    try:
        diff = Differentiator(opt.method, cutoff)
        return _calibrate(poses, imu, tcm2, diff, cfg, opt, truth_path, can_path, tcm2_path)
    except (ValueError, np.linalg.LinAlgError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"calibration failed: {e}") from e


def _calibrate(poses, imu, tcm2, diff, cfg, opt, truth_path, can_path, tcm2_path) -> Result:
    # Lag: the rate magnitudes first (calibration-blind), then, after a first fit, the
    # calibrated rate vectors (sharper, free of the scale and bias errors).
    lag_est, lag_corr = align.estimate_lag_s(poses, imu, diff)
    lag = lag_est if opt.lag_s == "auto" else float(opt.lag_s)
    C = align.build(poses, imu.shifted(lag), diff, max_gap_s=opt.max_gap_s)
    fits, lever, lever_fitted = fit_all(C, opt, cfg)
    fg0 = fits[("gyro", opt.form)]
    d2, lag_corr2 = align.estimate_lag_s(poses, imu.shifted(lag), diff, correct=lambda g: fg0.correct(g))
    lag_est2 = lag + d2
    if opt.lag_s == "auto":
        lag = lag_est2
        C = align.build(poses, imu.shifted(lag), diff, max_gap_s=opt.max_gap_s)
        fits, lever, lever_fitted = fit_all(C, opt, cfg)
    imu = imu.shifted(lag)

    # Residuals of the nominal transfer at the same samples (what the calibration improves on).
    nominal = {"gyro": rms_total(C.rate_true - C.gyro), "accel": rms_total(C.force_true(lever) - C.accel)}

    # Drift (5.4, 5.5) on the full-rate readings: nominal, bias only, calibrated.
    fa, fg = fits[("accel", opt.form)], fits[("gyro", opt.form)]
    T = imu.temperature_c
    variants = {
        "nominal": (imu.force_m_s2, imu.rate_rad_s),
        "bias_only": (imu.force_m_s2 - fa.bias - np.outer(T, fa.temp_coeff),
                      imu.rate_rad_s - fg.bias - np.outer(T, fg.temp_coeff)),
        "calibrated": (fa.correct(imu.force_m_s2, T), fg.correct(imu.rate_rad_s, T)),
    }
    drift_rep, traces = {"velocity_position": {}, "attitude": {}}, {"velocity_position": {}, "attitude": {}}
    for name, (f, w) in variants.items():
        vp = drift.velocity_position_drift(C.motion, imu.t_s, f, lever, opt.window_s, opt.step_s, diff.settle_s())
        at = drift.attitude_drift(C.motion, imu.t_s, w, opt.window_s, opt.step_s, diff.settle_s())
        traces["velocity_position"][name], traces["attitude"][name] = vp.get("_traces"), at.get("_trace")
        drift_rep["velocity_position"][name], drift_rep["attitude"][name] = drift.public(vp), drift.public(at)
    if tcm2 is not None:
        mp, tc = cfg.sensors.motionpak, cfg.sensors.tcm2
        # The module's place on the plate: the MotionPak's, plus their offset on the vehicle.
        module_arm = lever + (np.asarray(tc.position_m) - np.asarray(mp.lever_arm_m))
        tr = drift.tcm2_comparison(C.motion, tcm2, tc.rotation_body_from_module, module_arm,
                                   cfg.site.declination_deg, diff.settle_s())
        traces["tcm2"] = tr.get("_trace")
        drift_rep["tcm2"] = drift.public(tr)

    warnings = [w for f in (fa, fg) for w in f.warnings]
    report = {
        "convention": "reading = S true + k T + b (docs/models.md section 3); SI units; {B} = the plate frame",
        "form": opt.form,
        "accel_bias": fa.bias.tolist(), "accel_bias_se": fa.se_bias.tolist(),
        "accel_sensitivity": fa.sensitivity.tolist(), "accel_sensitivity_se": fa.se_sensitivity.tolist(),
        "gyro_bias": fg.bias.tolist(), "gyro_bias_se": fg.se_bias.tolist(),
        "gyro_sensitivity": fg.sensitivity.tolist(), "gyro_sensitivity_se": fg.se_sensitivity.tolist(),
        "accel_residual_rms": fa.residual_rms_total, "gyro_residual_rms": fg.residual_rms_total,
        "accel_residual_rms_per_axis": fa.residual_rms.tolist(), "gyro_residual_rms_per_axis": fg.residual_rms.tolist(),
        "accel_nominal_residual_rms": nominal["accel"], "gyro_nominal_residual_rms": nominal["gyro"],
        "units": {"accel_bias": "m/s^2", "gyro_bias": "rad/s", "accel_residual_rms": "m/s^2",
                  "gyro_residual_rms": "rad/s", "lever_arm_m": "m, MotionPak from the plate origin, plate frame"},
        "lever_arm_m": lever.tolist(), "lever_arm_fitted": lever_fitted,
        "temperature_c": {"min": float(np.min(C.temperature_c)), "max": float(np.max(C.temperature_c)),
                          "coefficient_fitted": fa.temp_fitted},
        "forms": {f"{k}_{form}": _fit_dict(f, nominal[k]) for (k, form), f in fits.items()},
        "drift": drift_rep,
        "sync": {"lag_estimated_s": lag_est2, "lag_correlation": lag_corr2,
                 "lag_estimated_from_magnitudes_s": lag_est, "lag_correlation_magnitudes": lag_corr, "lag_applied_s": lag,
                 "overlap_s": [C.t0_s, C.t1_s], "comparison_samples": int(len(C.t_s)),
                 "grid_hz": C.motion.fs_hz},
        "differentiator": {"method": diff.method, "cutoff_hz": diff.cutoff_hz, "order": diff.order,
                           "settle_s": diff.settle_s()},
        "inputs": {"truth": str(truth_path), "poses": int(len(poses.t_s)), "pose_rate_hz": poses.rate_hz,
                   "can": str(can_path), "motionpak_conversions": imu.conversions,
                   "motionpak_used": int(len(imu.t_s)), "motionpak_rejected": imu.rejected,
                   "motionpak_rate_hz": imu.rate_hz, "decoder_counters": imu.decoder_counters,
                   "tcm2": str(tcm2_path) if tcm2_path else None,
                   "tcm2_words": tcm2.words if tcm2 is not None else 0},
        "warnings": warnings,
    }
    if fa.lever_arm_m is not None:
        report["lever_arm_se_m"] = fa.se_lever_arm_m.tolist()
    if fa.temp_fitted:
        report["accel_temp_coeff"] = fa.temp_coeff.tolist()
        report["accel_temp_coeff_se"] = fa.se_temp_coeff.tolist()
        report["gyro_temp_coeff"] = fg.temp_coeff.tolist()
        report["gyro_temp_coeff_se"] = fg.se_temp_coeff.tolist()
        report["bias_at"] = "0 C"
    else:
        report["bias_at"] = f"the run's temperature, {float(np.mean(C.temperature_c)):.1f} C (k not fitted)"
    return Result(report=report, comparison=C, fits=fits, lever_arm_m=lever, lever_arm_fitted=lever_fitted,
                  imu=imu, poses=poses, tcm2=tcm2, traces=traces)


def residuals_with(C: align.Comparison, lever_arm_m, gyro_correct=None, accel_correct=None) -> dict:
    """Residual RMS of readings against the arm at the comparison samples, after a correction."""
    g = C.gyro if gyro_correct is None else gyro_correct(C.gyro, C.temperature_c)
    a = C.accel if accel_correct is None else accel_correct(C.accel, C.temperature_c)
    return {"gyro": rms_total(C.rate_true - g), "accel": rms_total(C.force_true(lever_arm_m) - a)}
