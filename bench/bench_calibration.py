"""Real-data cross-validation of `kambara calibrate` and its run time.

Two runs of a real MEMS IMU on an industrial robot (../shared/data/arm, see its README):
fit on one run with `kambara calibrate`, apply the written calibration.toml to the other
run through the drivers' decoder, and compare the residual against the robot-derived truth
(at low frequency: both through the same ~2 Hz low-pass, sampled at the robot's report
times) with the nominal transfer's and the per-axis form's. Both directions.

Targets: the residual cut by >= 55 % for the gyro and >= 35 % for the accelerometer.

    .venv/bin/python bench/bench_calibration.py [--plots]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gateway.cli import main as kambara  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from tools.calibration.pipeline import Options, calibrate  # noqa: E402
from tools.calibration.transfer import transfer  # noqa: E402

ARM = REPO.parent / "shared" / "data" / "arm"
RUNS = {"S1": "eV50p_S1_LSM9DS0", "S3": "eV50p_S3_LSM9DS0"}
TARGET = {"gyro": 55.0, "accel": 35.0}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plots", action="store_true", help="also write the PNGs (into the temp dir)")
    ap.add_argument("--out", help="keep the outputs here instead of a temp dir")
    args = ap.parse_args()
    if not ARM.is_dir():
        print(f"no real data at {ARM}: nothing to bench")
        return 0
    cfg = load_config()
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.out or tmp)
        for a, b in (("S1", "S3"), ("S3", "S1")):
            da, db = ARM / RUNS[a], ARM / RUNS[b]
            out = base / f"fit_{a}"
            t0 = time.perf_counter()
            rc = kambara(["calibrate", "--truth", str(da / "poses.csv"), "--can", str(da / "can.log"),
                          "--lever-arm", "0,0,0", "--out", str(out)] + ([] if args.plots else ["--no-plots"]))
            t_cli = time.perf_counter() - t0
            if rc != 0:
                print(f"kambara calibrate failed on {a}: exit {rc}")
                return 1
            res = calibrate(da / "poses.csv", da / "can.log", cfg, Options(lever_arm_m=(0.0, 0.0, 0.0), progress=False))
            tr = transfer(res, out / "calibration.toml", db / "poses.csv", db / "can.log", cfg)
            print(f"\nfit on {a} ({RUNS[a]}), applied to {b}: residual RMS vs robot-derived truth "
                  f"(low-passed at {res.report['differentiator']['cutoff_hz']:.2f} Hz, at the report times); "
                  f"calibrate took {t_cli:.1f} s for {res.imu.t_s[-1] - res.imu.t_s[0]:.0f} s of data "
                  f"({(res.imu.t_s[-1] - res.imu.t_s[0]) / t_cli:.0f}x real time{'' if args.plots else ', no plots'})")
            print(f"  {'':6s} {'nominal':>10s} {'per-axis':>10s} {'full 3x3':>10s} {'cut':>7s} {'per-axis cut':>13s} target")
            for kind, unit in (("gyro", "rad/s"), ("accel", "m/s2")):
                r = tr[kind]
                met = r["cut_pct"] >= TARGET[kind]
                ok &= met
                print(f"  {kind:6s} {r['nominal']:10.4f} {r['per_axis']:10.4f} {r['full']:10.4f} {r['cut_pct']:6.1f}% "
                      f"{r['per_axis_cut_pct']:12.1f}%  >= {TARGET[kind]:.0f}% {'ok' if met else 'MISSED'}   ({unit})")
            d = res.report["drift"]
            for name in ("nominal", "bias_only", "calibrated"):
                vp, at = d["velocity_position"][name], d["attitude"][name]
                print(f"  drift on {a}, {name:10s}: over {vp['window_s']:.0f} s velocity {vp['velocity_error_m_s_median']:.3f} m/s, "
                      f"position {vp['position_error_m_median']:.3f} m (median of {vp['windows']} windows); attitude "
                      f"{at['drift_deg_per_min_median']:.2f} deg/min median, {at['drift_deg_per_min_max']:.2f} worst")
    print("\nall targets met" if ok else "\nSOME TARGETS MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
