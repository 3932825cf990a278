"""Plausibility of the samples a receiver takes in: what the schema cannot say.

The schema (gateway/contract/schema.py) refuses a payload of the wrong types, shapes or non-finite
numbers. A well-formed sample can still be physically impossible for this vehicle: here are
the limits the configuration implies, and the window of the receiver's clock a sensor time
must lie in (a far-future stamp would otherwise move the estimator's reorder horizon and make
every later sample late; a far-past one is not news).

    limits = Limits.from_config(cfg)
    reason = implausible(sample, limits)          # None, or "thrust_range", "depth_range", ...
    reason = stale_or_future(sample.t_s, now, limits)

Margins: the full scales below are the sensors' own; the drivers' calibration can move a
reading past them by the inverse sensitivity, bias and temperature terms, which the limits
include, and :data:`MARGIN` leaves room on top so a good reading is never refused.
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from gateway.contract.config import Config
from gateway.contract.schema import DepthSample, MotionPakSample, Tcm2Sample, ThrustSample

MARGIN = 1.25
# A reading of the compensated field beyond this is no magnetometer's (the earth's is < 70 uT).
FIELD_MAX_UT = 2000.0
TEMPERATURE_RANGE_C = (-60.0, 150.0)   # the MotionPak's and the TCM2's channels can say no more


@dataclass(frozen=True)
class Limits:
    thrust_min_n: float
    thrust_max_n: float
    depth_min_m: float
    depth_max_m: float
    rate_max_rad_s: float
    specific_force_max_m_s2: float
    future_s: float
    past_s: float

    @classmethod
    def from_config(cls, cfg: Config) -> "Limits":
        icd, cal, th = cfg.icd, cfg.calibration, cfg.thrusters
        hot = max(abs(t) for t in TEMPERATURE_RANGE_C)

        def channel_max(v_per_unit: float, sens: np.ndarray, bias: np.ndarray, k: np.ndarray) -> float:
            full = icd.adc_full_scale_v / v_per_unit
            inv = float(np.abs(np.linalg.inv(sens)).sum(axis=1).max())
            return MARGIN * inv * (full + float(np.abs(bias).max()) + hot * float(np.abs(k).max()))

        g = 9.80665
        full_depth_m = icd.depth_full_scale_pa / (cfg.vehicle.water_density_kg_m3 * g)
        return cls(
            thrust_min_n=-MARGIN * th.reverse_thrust_n, thrust_max_n=MARGIN * th.forward_thrust_n,
            depth_min_m=-(cfg.sensors.depth.surface_zero_max_m + abs(cal.depth_bias_m)) * MARGIN - 1.0,
            depth_max_m=(full_depth_m + abs(cal.depth_bias_m)) * MARGIN,
            rate_max_rad_s=channel_max(icd.gyro_v_per_rad_s, cal.gyro_sensitivity, cal.gyro_bias_rad_s,
                                       cal.gyro_temp_coeff_rad_s_per_c),
            specific_force_max_m_s2=channel_max(icd.accel_v_per_m_s2, cal.accel_sensitivity, cal.accel_bias_m_s2,
                                                cal.accel_temp_coeff_m_s2_per_c),
            future_s=cfg.validation.sample_future_s, past_s=cfg.validation.sample_past_s)


def _beyond(values, bound: float) -> bool:
    return values is not None and any(abs(v) > bound for v in values)


def _temperature_bad(t) -> bool:
    return t is not None and not TEMPERATURE_RANGE_C[0] <= t <= TEMPERATURE_RANGE_C[1]


def implausible(s, lim: Limits) -> str | None:
    """Why a schema-valid sample cannot be a reading of this vehicle, or None."""
    kind = type(s)
    if kind is MotionPakSample:
        if _beyond(s.rate_body_rad_s, lim.rate_max_rad_s):
            return "rate_range"
        if _beyond(s.specific_force_body_m_s2, lim.specific_force_max_m_s2):
            return "specific_force_range"
        if _temperature_bad(s.temperature_c):
            return "temperature_range"
    elif kind is ThrustSample:
        if any(not lim.thrust_min_n <= f <= lim.thrust_max_n for f in s.force_n):
            return "thrust_range"
        if any(abs(d) > 100 for d in s.demand_pct):
            return "demand_range"
    elif kind is DepthSample:
        if not lim.depth_min_m <= s.depth_m <= lim.depth_max_m:
            return "depth_range"
    elif kind is Tcm2Sample:
        if s.heading_mag_rad is not None and not -2.0 * math.pi <= s.heading_mag_rad <= 2.0 * math.pi:
            return "heading_range"
        if any(a is not None and abs(a) > math.pi for a in (s.pitch_rad, s.roll_rad)):
            return "tilt_range"
        if _beyond(s.field_body_ut, FIELD_MAX_UT):
            return "field_range"
        if _temperature_bad(s.temperature_c):
            return "temperature_range"
    return None


def stale_or_future(t_s: float, now: float, lim: Limits) -> str | None:
    """Why sensor time ``t_s`` lies outside the receiver's clock window at ``now``, or None."""
    if t_s > now + lim.future_s:
        return "time_future"
    if t_s < now - lim.past_s:
        return "time_past"
    return None


class Rejections:
    """Samples refused, counted per ``"<what>/<reason>"`` and logged at most once per
    ``log_every_s`` (with the count since the last line), so a flood of bad samples costs a
    counter increment each, not a log line each."""

    def __init__(self, logger: logging.Logger, what: str, log_every_s: float = 5.0):
        self.counts: Counter = Counter()
        self.log, self.what, self.every = logger, what, log_every_s
        self._last_log = -math.inf
        self._unlogged = 0

    def add(self, key: str, reason: str, detail: str = "") -> None:
        self.counts[f"{key}/{reason}"] += 1
        self._unlogged += 1
        now = time.monotonic()
        if now - self._last_log >= self.every:
            self.log.warning("%s: sample refused (%s/%s)%s; %d refused since the last report, %d in all",
                             self.what, key, reason, f": {detail}" if detail else "", self._unlogged,
                             sum(self.counts.values()))
            self._last_log, self._unlogged = now, 0

    def total(self) -> int:
        return sum(self.counts.values())
