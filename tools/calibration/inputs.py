"""The calibration's inputs: arm poses, the MotionPak from a CAN capture, the TCM2 from a
serial capture. Bad input raises :class:`InputError` with the file and what is wrong.

The MotionPak is decoded by the drivers' own decoder (drivers.can_decoder) with the
calibration part of the configuration set to identity and zeros: the least squares fits
the nominal-transfer readings, so whatever calibration the given configuration holds does
not leak into the result.
"""
from __future__ import annotations

import csv
import dataclasses
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gateway.contract.config import Config
from tools.calibration.kinematics import quats_from_euler

POSE_COLUMNS = ("t", "x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg")


class InputError(ValueError):
    """An input file is unusable for calibration (names the file and the reason)."""


# ------------------------------------------------------------------ poses

@dataclass
class Poses:
    t_s: np.ndarray
    position_w_m: np.ndarray    # N x 3, arm world frame (Z down)
    euler_rad: np.ndarray       # N x 3 [roll, pitch, yaw], Z-Y-X
    q: np.ndarray               # N x 4, {B} -> {W}, sign-continuous is not promised here
    path: str = ""

    @property
    def rate_hz(self) -> float:
        return 1.0 / float(np.median(np.diff(self.t_s)))


def read_poses(path) -> Poses:
    """poses.csv: header t,x,y,z,roll_deg,pitch_deg,yaw_deg; times strictly increasing."""
    path = Path(path)
    try:
        f = open(path, newline="", encoding="ascii")
    except OSError as e:
        raise InputError(f"{path}: cannot read the truth file ({e.strerror})") from None
    rows = []
    with f:
        reader = csv.reader(f)
        try:
            header = next(reader, None)
            if header is None or tuple(h.strip() for h in header) != POSE_COLUMNS:
                raise InputError(f"{path}:1: the header must be {','.join(POSE_COLUMNS)}, got {','.join(header or [])!r}")
            for row in reader:
                if not row or not "".join(row).strip():
                    continue
                if len(row) != len(POSE_COLUMNS):
                    raise InputError(f"{path}:{reader.line_num}: expected {len(POSE_COLUMNS)} values, got {len(row)}")
                try:
                    vals = [float(v) for v in row]
                except ValueError:
                    raise InputError(f"{path}:{reader.line_num}: not a number in {','.join(row)!r}") from None
                if not all(math.isfinite(v) for v in vals):
                    raise InputError(f"{path}:{reader.line_num}: a value is not finite in {','.join(row)!r}")
                if rows and vals[0] <= rows[-1][0]:
                    raise InputError(f"{path}:{reader.line_num}: time {vals[0]:.6f} s is not after the previous "
                                     f"{rows[-1][0]:.6f} s: the poses must be sorted by time, without repeats")
                rows.append(vals)
        except UnicodeDecodeError:
            raise InputError(f"{path}: not ASCII text") from None
        except csv.Error as e:   # a line beyond the csv module's field limit (128 kB), a NUL
            raise InputError(f"{path}:{reader.line_num}: not a CSV line ({e})") from None
    if len(rows) < 10:
        raise InputError(f"{path}: {len(rows)} poses, too few to calibrate")
    a = np.array(rows)
    euler = np.radians(a[:, 4:7])
    return Poses(t_s=a[:, 0], position_w_m=a[:, 1:4], euler_rad=euler, q=quats_from_euler(euler), path=str(path))


# ------------------------------------------------------------------ MotionPak

@dataclass
class ImuStream:
    t_s: np.ndarray             # sensor time (receive time less latency, from the decoder)
    rate_rad_s: np.ndarray      # N x 3, nominal transfer
    force_m_s2: np.ndarray      # N x 3, nominal transfer
    temperature_c: np.ndarray   # N
    conversions: int            # MotionPak samples the decoder gave
    rejected: dict              # reason -> count (partial, invalid, clipped)
    decoder_counters: dict
    path: str = ""

    @property
    def rate_hz(self) -> float:
        return 1.0 / float(np.median(np.diff(self.t_s)))

    def shifted(self, lag_s: float) -> "ImuStream":
        return dataclasses.replace(self, t_s=self.t_s + lag_s)


def nominal_calibration(cfg: Config) -> Config:
    """The configuration with the MotionPak calibration at identity and zeros."""
    cal = dataclasses.replace(
        cfg.calibration, accel_sensitivity=np.eye(3), accel_temp_coeff_m_s2_per_c=np.zeros(3),
        accel_bias_m_s2=np.zeros(3), gyro_sensitivity=np.eye(3), gyro_temp_coeff_rad_s_per_c=np.zeros(3),
        gyro_bias_rad_s=np.zeros(3))
    return cfg.replace(calibration=cal)


def _progress(total: int | None, desc: str, show: bool | None):
    from tqdm import tqdm
    if show is None:
        show = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit=" frames", disable=not show, leave=False)


def read_motionpak(path, cfg: Config, *, apply_config_calibration: bool = False,
                   progress: bool | None = None) -> ImuStream:
    """MotionPak samples of a candump capture, through the drivers' decoder.

    apply_config_calibration=False (the calibration's use) decodes the nominal transfer;
    True decodes with the configuration's calibration as the drivers would (to check one).
    """
    from drivers.can_decoder import CanDecoder
    from tools.captures import CaptureError, read_can_log
    from gateway.contract.schema import MotionPakSample

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: CAN capture not found")
    with open(path, "rb") as f:
        n_lines = sum(1 for _ in f)
    dec = CanDecoder(cfg if apply_config_calibration else nominal_calibration(cfg))
    samples = []
    last_t = -math.inf
    bar = _progress(n_lines, f"decoding {path.name}", progress)
    # The decoder logs each gap and restart as a live driver would; here they are counted in
    # the report (decoder_counters), so only errors are let through unless -v.
    drivers_log = logging.getLogger("drivers")
    level = drivers_log.level
    if not logging.getLogger().isEnabledFor(logging.DEBUG):
        drivers_log.setLevel(logging.ERROR)
    try:
        for i, msg in enumerate(read_can_log(path)):
            if msg.timestamp < last_t:
                raise InputError(f"{path}: frame {i + 1} at {msg.timestamp:.6f} s is before the previous frame at "
                                 f"{last_t:.6f} s: the capture is not in receive-time order")
            last_t = msg.timestamp
            samples.extend(s for s in dec.feed(msg) if isinstance(s, MotionPakSample))
            bar.update(1)
        samples.extend(s for s in dec.flush() if isinstance(s, MotionPakSample))
    except CaptureError as e:
        raise InputError(str(e)) from None
    finally:
        bar.close()
        drivers_log.setLevel(level)
    rejected = {"partial": 0, "invalid": 0, "clipped": 0}
    keep = []
    for s in samples:
        if s.rate_body_rad_s is None or s.specific_force_body_m_s2 is None or s.temperature_c is None:
            rejected["partial"] += 1
        elif not s.valid:
            rejected["invalid"] += 1
        elif any(s.gyro_clipped) or any(s.accel_clipped):
            rejected["clipped"] += 1  # a clipped reading is not the sensor's: keep it out of the fit
        else:
            keep.append(s)
    if len(keep) < 10:
        raise InputError(f"{path}: {len(keep)} complete MotionPak conversions, too few to calibrate "
                         f"(decoded {len(samples)}, rejected {rejected})")
    keep.sort(key=lambda s: s.t_s)
    t = np.array([s.t_s for s in keep])
    dup = np.flatnonzero(np.diff(t) <= 0)
    if len(dup):
        raise InputError(f"{path}: two MotionPak conversions at the same time {t[dup[0]]:.6f} s")
    counters = dec.counters.as_dict() if hasattr(dec.counters, "as_dict") else dict(dec.counters)
    return ImuStream(t_s=t, rate_rad_s=np.array([s.rate_body_rad_s for s in keep], float),
                     force_m_s2=np.array([s.specific_force_body_m_s2 for s in keep], float),
                     temperature_c=np.array([s.temperature_c for s in keep], float), conversions=len(samples),
                     rejected=rejected, decoder_counters=counters,
                     path=str(path))


# ------------------------------------------------------------------ TCM2

@dataclass
class Tcm2Stream:
    t_s: np.ndarray
    heading_mag_rad: np.ndarray     # NaN where invalid
    pitch_rad: np.ndarray
    roll_rad: np.ndarray
    words: int
    rejected: int
    path: str = ""


def read_tcm2(path, cfg: Config) -> Tcm2Stream:
    """TCM2 words of a serial capture, through the drivers' parser."""
    from drivers.tcm2 import Tcm2Parser
    from tools.captures import CaptureError, read_serial_log

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: TCM2 capture not found")
    parser = Tcm2Parser(cfg)
    rows, rejected, last_t = [], 0, -math.inf
    try:
        for t, text in read_serial_log(path):
            if t < last_t:
                raise InputError(f"{path}: a line at {t:.6f} s is before the previous one at {last_t:.6f} s: "
                                 "the capture is not in time order")
            last_t = t
            s = parser.feed(t, text)
            if s is None:
                rejected += 1
                continue
            nan = float("nan")
            h = s.heading_mag_rad if (s.heading_mag_rad is not None and s.heading_valid) else nan
            p = s.pitch_rad if (s.pitch_rad is not None and s.tilt_valid) else nan
            r = s.roll_rad if (s.roll_rad is not None and s.tilt_valid) else nan
            rows.append((s.t_s, h, p, r))
    except CaptureError as e:
        raise InputError(str(e)) from None
    if not rows:
        raise InputError(f"{path}: no TCM2 output word in the capture ({rejected} lines rejected)")
    a = np.array(rows, float)
    return Tcm2Stream(t_s=a[:, 0], heading_mag_rad=a[:, 1], pitch_rad=a[:, 2], roll_rad=a[:, 3],
                      words=len(rows), rejected=rejected, path=str(path))
