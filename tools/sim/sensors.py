"""The sensors as the hardware produces them, from the truth state: MotionPak + depth through
ADC1 (counts), and the TCM2 module (its own inclinometer, magnetometer and heading).

Ideal readings come from the sensor models (ekf.sensors.SensorModels, docs/models.md section 3)
built on the *truth* configuration, so S, k, b, soft/hard iron are the truth unit's. On top
of them this module adds what the models leave to a filter's noise:
- white noise from the configured densities: sigma = density * sqrt(rate) per sample;
- slow bias drift per axis: a first-order Gauss-Markov process (sigma = bias instability,
  correlation time ``DRIFT_TAU_S``) plus a random walk (the configured density);
- the ADC: nominal ICD transfer to volts, then 16-bit rounding and clipping at full scale
  (gateway.contract.icd.volts_to_counts), an excitation and a reference that are not exactly nominal;
- depth: the transducer's own offset (the driver's surface zero removes it) and span, gauge
  pressure never below zero (the transducer out of the water reads zero), noise in metres;
- TCM2, as the module does it: tilt from the direction of the specific force it feels at
  r_c (so it is wrong under acceleration) plus the unit's inclinometer zero, clamped at +/-tilt_range with E002 beyond,
  heading from its magnetometer levelled by that tilt (magnetic, 0.1 deg), field in its axes
  (0.01 uT), each with the configured noise.
Faults reach in through the ``mods`` arguments (see tools/faults.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gateway.contract import icd
from ekf.quat import quat_to_rot
from ekf.sensors import SensorModels
from tools.emulators.frames import AdcConversion, Tcm2Reading
from tools.sim.truth import TruthParams

DRIFT_TAU_S = 300.0           # correlation time of the Gauss-Markov part of the bias drift
VREF_NOISE_V = 0.0002         # reference monitor noise
EXCITATION_NOISE_V = 0.0002   # excitation monitor noise


class BiasDrift:
    """b_k = GM_k + RW_k per axis: GM_{k+1} = phi GM_k + sigma sqrt(1 - phi^2) n,
    phi = exp(-dt/tau); RW_{k+1} = RW_k + N_rw sqrt(dt) n. Starts stationary (GM ~ N(0, sigma^2))."""

    def __init__(self, sigma: float, rw_density: float, dt: float, rng: np.random.Generator, n: int = 3):
        self.phi = math.exp(-dt / DRIFT_TAU_S)
        self.gm_sd = sigma * math.sqrt(1.0 - self.phi ** 2)
        self.rw_sd = rw_density * math.sqrt(dt)
        self.rng = rng
        self.gm = rng.normal(0.0, 1.0, n) * sigma
        self.rw = np.zeros(n)

    def step(self) -> np.ndarray:
        n = self.rng.normal(0.0, 1.0, (2, self.gm.size))
        self.gm = self.phi * self.gm + self.gm_sd * n[0]
        self.rw = self.rw + self.rw_sd * n[1]
        return self.gm + self.rw

    @property
    def value(self) -> np.ndarray:
        return self.gm + self.rw


@dataclass
class AdcMods:
    """Fault modifications of one conversion."""
    ref_fault_vref_v: float | None = None       # reference out of range: monitor reads this
    accel_knock_m_s2: np.ndarray | None = None  # a shock added to the felt specific force (clipping)
    depth_spike_m: float = 0.0


class MotionPakAdc:
    """ADC1: gyro, accelerometer, temperature, reference, depth pressure and excitation."""

    def __init__(self, cfg, truth: TruthParams, rng: np.random.Generator):
        self.cfg, self.truth = cfg, truth
        self.models = SensorModels(truth.cfg)
        mp, dp = cfg.sensors.motionpak, cfg.sensors.depth
        self.icd = cfg.icd
        self.dt = 1.0 / mp.rate_hz
        self.rng = rng
        self.gyro_sd = mp.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(mp.rate_hz)
        self.accel_sd = mp.accel_noise_density_m_s2_sqrt_hz * math.sqrt(mp.rate_hz)
        self.temp_sd = mp.temperature_noise_c
        self.depth_sd = dp.noise_m
        self.gyro_drift = BiasDrift(mp.gyro_bias_instability_rad_s, mp.gyro_bias_random_walk_rad_s2_sqrt_hz, self.dt, rng)
        self.accel_drift = BiasDrift(mp.accel_bias_instability_m_s2, mp.accel_bias_random_walk_m_s3_sqrt_hz, self.dt, rng)
        self.rho_g = truth.cfg.vehicle.water_density_kg_m3 * icd.G

    def sample(self, t_s: float, seq: int, x: np.ndarray, nu_dot: np.ndarray, first: bool = False,
               mods: AdcMods | None = None) -> AdcConversion:
        """One conversion at sample time t_s of truth state x (with dnu/dt)."""
        mods = mods or AdcMods()
        rng = self.rng
        n = rng.normal(0.0, 1.0, 9)  # fixed draw count per conversion: determinism independent of faults
        w_m = self.models.gyro(x)[0] + self.gyro_drift.step() + self.gyro_sd * n[0:3]
        a_m = self.models.accelerometer(x, nu_dot)[0] + self.accel_drift.step() + self.accel_sd * n[3:6]
        if mods.accel_knock_m_s2 is not None:
            a_m = a_m + self.truth.cfg.calibration.accel_sensitivity @ mods.accel_knock_m_s2
        temp_c = float(x[13]) + self.temp_sd * n[6]
        vref_v = self.truth.extras.vref_v + VREF_NOISE_V * n[7]
        exc_v = self.truth.extras.excitation_v + EXCITATION_NOISE_V * n[8]
        depth_true = float(self.models.depth(x)[0][0])
        dn = rng.normal(0.0, 1.0)
        depth_m = max(depth_true, 0.0) + self.depth_sd * dn + mods.depth_spike_m
        pressure_pa = (max(self.rho_g * depth_m, 0.0) * (1.0 + self.truth.extras.depth_span)
                       + self.truth.extras.depth_zero_offset_pa)
        volts = np.empty(10)
        volts[0:3] = w_m * self.icd.gyro_v_per_rad_s
        volts[3:6] = a_m * self.icd.accel_v_per_m_s2
        volts[6] = self.icd.temperature_offset_v + temp_c * self.icd.temperature_v_per_c
        volts[7] = vref_v
        volts[8] = icd.depth_pressure_volts(pressure_pa, exc_v, self.icd)
        volts[9] = exc_v
        ref_fault = mods.ref_fault_vref_v is not None
        if ref_fault:
            # The converter measures against its (faulty) reference: every channel is off by
            # nominal/actual; the monitor shows the out-of-range value.
            volts = volts * (self.icd.vref_nominal_v / mods.ref_fault_vref_v)
            volts[7] = mods.ref_fault_vref_v
        counts = icd.volts_to_counts(volts, self.icd)
        return AdcConversion(t_s, seq, counts, first=first, ref_fault=ref_fault)


@dataclass
class Tcm2Mods:
    extra_field_ned_ut: np.ndarray | None = None   # magnetic disturbance, {I}
    distortion_alarm: bool = False
    extra_field_body_ut: np.ndarray | None = None  # a magnet fixed to the vehicle, {B}


class Tcm2Module:
    """The module's own computation of heading, pitch and roll."""

    def __init__(self, cfg, truth: TruthParams, rng: np.random.Generator):
        self.cfg, self.truth, self.rng = cfg, truth, rng
        self.models = SensorModels(truth.cfg)
        t = cfg.sensors.tcm2
        self.R_BC = np.asarray(t.rotation_body_from_module, dtype=float)
        self.r_c = np.asarray(t.position_m, dtype=float)
        self.tilt_sd = math.radians(t.tilt_noise_deg)
        self.heading_sd = t.heading_noise_deg
        self.field_sd = t.field_noise_ut
        self.tilt_max = math.radians(t.tilt_range_deg)
        self.soft = np.asarray(truth.cfg.calibration.mag_soft_iron, dtype=float)

    def sample(self, t_s: float, x: np.ndarray, nu_dot: np.ndarray, mods: Tcm2Mods | None = None) -> Tcm2Reading:
        mods = mods or Tcm2Mods()
        n = self.rng.normal(0.0, 1.0, 6)
        # Inclinometer: direction of the felt specific force in the module's axes.
        f_b = self.models.specific_force(x, nu_dot, self.r_c)[0]
        fx, fy, fz = (self.R_BC.T @ f_b).tolist()
        zero_pitch, zero_roll = self.truth.extras.tcm2_tilt_zero_rad
        pitch = math.atan2(fx, math.hypot(fy, fz)) + zero_pitch + self.tilt_sd * n[0]
        roll = math.atan2(-fy, -fz) + zero_roll + self.tilt_sd * n[1]
        error = 0
        if abs(pitch) > self.tilt_max or abs(roll) > self.tilt_max:
            error |= 0x002  # inclinometer out of range: heading and tilt of the word invalid
        pitch = min(max(pitch, -self.tilt_max), self.tilt_max)
        roll = min(max(roll, -self.tilt_max), self.tilt_max)
        # Magnetometer (truth soft/hard iron in {B}), plus a disturbance, in module axes.
        b_b = self.models.magnetometer(x)[0]
        if mods.extra_field_ned_ut is not None:
            b_b = b_b + self.soft @ (quat_to_rot(x[9:13]).T @ mods.extra_field_ned_ut)
        if mods.extra_field_body_ut is not None:
            b_b = b_b + mods.extra_field_body_ut
        b_c = self.R_BC.T @ b_b
        if mods.distortion_alarm:
            error |= 0x001
        # Tilt compensation with the module's own (measured) tilt:
        # level the field by R_y(pitch) R_x(roll), heading = atan2(-B_hy, B_hx) (magnetic).
        bx, by, bz = b_c.tolist()
        sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
        bhx = bx * cp + (by * sr + bz * cr) * sp
        bhy = by * cr - bz * sr
        heading = math.degrees(math.atan2(-bhy, bhx)) + self.heading_sd * n[2]
        field = b_c + self.field_sd * n[3:6]
        return Tcm2Reading(t_s, heading % 360.0, math.degrees(pitch), math.degrees(roll), field,
                           float(x[13]) + self.truth.extras.tcm2_temp_offset_c, error)
