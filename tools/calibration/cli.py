"""`kambara calibrate`: bias, sensitivity (and lever arm) of the MotionPak against an arm.

    kambara calibrate --truth poses.csv --can can.log [--tcm2 tcm2.log] [--lever-arm X,Y,Z]
                      [--config FILE] --out DIR

Writes DIR/calibration.toml (a configuration: ``extends`` the one used, plus [calibration]),
DIR/report.json and DIR/*.png. See docs/calibration.md.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from gateway.contract.config import finite_float
from gateway.contract.config import load_config
from tools.calibration import lsq
from tools.calibration.differentiator import METHODS
from tools.calibration.inputs import InputError
from tools.calibration.pipeline import Options, calibrate


def _vec3(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,Z in metres") from None
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected three numbers X,Y,Z")
    if not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"{text!r}: expected finite numbers")
    return v


def _lag(text: str):
    if text == "auto":
        return "auto"
    try:
        return finite_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected seconds or 'auto'") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--truth", required=True, help="arm poses CSV: t,x,y,z,roll_deg,pitch_deg,yaw_deg")
    p.add_argument("--can", required=True, help="CAN capture (candump -l) with the MotionPak frames")
    p.add_argument("--tcm2", help="TCM2 serial capture, compared with the arm (paper 5.6)")
    p.add_argument("--lever-arm", type=_vec3, metavar="X,Y,Z",
                   help="MotionPak offset from the plate origin, plate frame (m); fitted when left out")
    p.add_argument("--config", help="vehicle configuration (default: the nominal kambara)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--form", choices=lsq.FORMS, default="full",
                   help="sensitivity written to calibration.toml: full 3x3 (default) or per axis")
    p.add_argument("--differentiator", choices=METHODS, default="zero_phase",
                   help="zero_phase Butterworth (default), causal Butterworth (the paper's), savgol")
    p.add_argument("--cutoff-hz", type=finite_float, default=None,
                   help="low-pass cutoff of the differentiator and the compared readings "
                        "(default: a seventh of the sparser stream's rate, at most 5 Hz)")
    p.add_argument("--lag", type=_lag, default=0.0,
                   help="seconds added to the sensor times, or 'auto' (rate cross-correlation); default 0")
    p.add_argument("--max-gap", type=finite_float, default=0.5, help="largest gap in either stream, s (default 0.5)")
    p.add_argument("--window", type=finite_float, default=15.0, help="drift window, s (default 15, as the paper)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def run(args: argparse.Namespace) -> int:
    from tools.calibration.output import calibration_toml, write_outputs
    from tools.calibration.plots import write_plots

    cfg = load_config(args.config)
    opt = Options(method=args.differentiator, cutoff_hz=args.cutoff_hz, form=args.form, lever_arm_m=args.lever_arm,
                  lag_s=args.lag, max_gap_s=args.max_gap, window_s=args.window)
    try:
        res = calibrate(args.truth, args.can, cfg, opt, tcm2_path=args.tcm2)
    except InputError as e:
        print(f"kambara calibrate: {e}", file=sys.stderr)
        return 2
    extends = "kambara" if args.config is None else str(Path(args.config).resolve())
    text = calibration_toml(res.fit("accel"), res.fit("gyro"), res.lever_arm_m, res.lever_arm_fitted, extends,
                            note=f"truth {args.truth}, CAN {args.can}")
    write_outputs(args.out, res.report, text)
    if not args.no_plots:
        res.report["plots"] = write_plots(res, args.out)
        write_outputs(args.out, res.report, text)
    print(summary(res.report))
    return 0


def summary(r: dict) -> str:
    d = r["drift"]
    lines = [f"calibration ({r['form']} form), {r['sync']['comparison_samples']} samples, "
             f"cutoff {r['differentiator']['cutoff_hz']:.2f} Hz, lag applied {r['sync']['lag_applied_s'] * 1e3:.1f} ms "
             f"(estimated {r['sync']['lag_estimated_s'] * 1e3:.1f} ms)"]
    for k, unit in (("gyro", "rad/s"), ("accel", "m/s^2")):
        lines.append(f"  {k:5s} residual {r[f'{k}_residual_rms']:.4g} {unit} (nominal transfer "
                     f"{r[f'{k}_nominal_residual_rms']:.4g}); bias {[round(x, 5) for x in r[f'{k}_bias']]}")
    lines.append(f"  lever arm {'fitted' if r['lever_arm_fitted'] else 'given'}: {[round(x, 4) for x in r['lever_arm_m']]} m")
    vp, at = d["velocity_position"], d["attitude"]
    for name in ("nominal", "calibrated"):
        if vp[name].get("windows"):
            lines.append(f"  drift over {vp[name]['window_s']:.0f} s, {name}: velocity "
                         f"{vp[name]['velocity_error_m_s_median']:.3g} m/s, position {vp[name]['position_error_m_median']:.3g} m "
                         f"(median), attitude {at[name]['drift_deg_per_min_max']:.3g} deg/min (worst)")
    for w in r.get("warnings", []):
        lines.append(f"  warning: {w}")
    return "\n".join(lines)
