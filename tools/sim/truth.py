"""The truth vehicle: the configuration perturbed by a seeded amount (the world the gateway
does not know exactly), integrated with the process model (ekf.dynamics.VehicleModel,
docs/models.md section 2) by RK4 at >= 500 Hz.

What is perturbed (``Perturbation``, uniform draws, each documented at its field):
- mass properties: mass and displacement by the same factor (+/-20 %), the displacement
  additionally by +/-0.5 % (the vehicle stays slightly positively buoyant: a +/-20 % change
  of the net buoyancy alone would make it sink or fly off); inertia diagonal +/-20 % each;
  centre-of-buoyancy offset +/-20 %;
- added mass and quadratic/linear drag: +/-20 % per degree of freedom (scaled as
  D^1/2 M D^1/2, which keeps them symmetric positive definite);
- thrusters: F_fwd, F_rev +/-20 %, the time constant +/-20 %, and each unit +/-5 % of its own;
- water density +/-0.2 % (temperature, dissolved matter);
- sensor errors about the configuration's calibration (``cfg.calibration`` is the centre),
  across the whole data-sheet envelope of ICD section 5: accelerometer and gyro scale
  +/-2 %, misalignment (off-diagonal S) up to 0.5 deg per axis pair, bias at 21 degC
  (gyro +/-0.3 deg/s, accelerometer +/-30 mg) and its temperature coefficient (+/-0.01
  deg/s and +/-1 mg per degC); magnetometer hard iron +/-1 uT per axis and soft iron +/-1 %
  (symmetric); plus the unit's errors that are not configuration keys (``SensorExtras``):
  the depth transducer's zero offset (+/-2.5 kPa, removed by the surface zero) and span
  (+/-0.3 % of reading), excitation (4.97-5.03 V) and ADC reference (+/-0.04 %), the
  TCM2's inclinometer zero (+/-0.2 deg on pitch and roll), its temperature reading (0.3-1
  degC above the MotionPak's) and its free-running clock (10 Hz +/-50 ppm);
- forces no model holds (tether, currents): a Gauss-Markov generalised force of a few N and
  a few tenths of N m, correlated over seconds (``Disturbance``).
The geometry (lever arms, thruster positions) is taken as measured: not perturbed.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from gateway.contract import icd
from ekf.dynamics import VehicleModel
from ekf.state import IT
from gateway.contract.config import Config

MIN_RATE_HZ = 500.0
REF_TEMP_C = 21.0           # the data sheet's bias temperature


@dataclass(frozen=True)
class Perturbation:
    """Half-widths of the uniform draws (relative unless a unit is given)."""
    mass: float = 0.20
    displacement_extra: float = 0.005
    inertia: float = 0.20
    centre_of_buoyancy: float = 0.20
    added_mass: float = 0.20
    drag: float = 0.20
    thrust: float = 0.20
    thrust_unit: float = 0.05
    time_constant: float = 0.20
    water_density: float = 0.002
    accel_scale: float = 0.02
    accel_misalignment: float = math.radians(0.5)
    accel_temp_coeff_m_s2_per_c: float = 0.001 * icd.G        # 1 mg per degC
    accel_bias_m_s2: float = 0.030 * icd.G                    # 30 mg at 21 degC
    gyro_scale: float = 0.02
    gyro_misalignment: float = math.radians(0.5)
    gyro_temp_coeff_rad_s_per_c: float = math.radians(0.01)
    gyro_bias_rad_s: float = math.radians(0.3)                # at 21 degC
    mag_hard_iron_ut: float = 1.0
    mag_soft_iron: float = 0.01
    depth_zero_offset_pa: float = 2500.0       # the transducer's offset (the surface zero removes it)
    depth_span: float = 0.003                  # the transducer's scale error, relative
    excitation: float = 0.006                  # actual excitation vs nominal 5 V (4.97-5.03 V)
    vref: float = 0.0004                       # actual ADC reference vs 2.5 V
    tcm2_tilt_zero_deg: float = 0.2            # inclinometer zero, pitch and roll (mounting included)
    tcm2_temp_offset_max_c: float = 1.0        # the TCM2 reads 0.3 ... this above the MotionPak
    tcm2_clock_ppm: float = 50.0               # the TCM2's free-running output clock
    disturbance_force_n: float = 3.0           # sd of the unmodelled force per axis ...
    disturbance_moment_n_m: float = 0.3        # ... and moment, Gauss-Markov ...
    disturbance_tau_s: float = 5.0             # ... with this correlation time

    @classmethod
    def none(cls) -> "Perturbation":
        """The truth is the configuration exactly (tests of the error model)."""
        return cls(**{f.name: 0.0 for f in dataclasses.fields(cls)})

    def scaled(self, k: float) -> "Perturbation":
        return Perturbation(**{f.name: getattr(self, f.name) * k for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class SensorExtras:
    """The unit's errors that are not configuration keys (see the module docstring)."""
    depth_zero_offset_pa: float
    excitation_v: float        # actual ch9 reading (half the excitation), V
    vref_v: float              # actual ADC reference monitor, V
    depth_span: float = 0.0    # the transducer reads (1 + this) times the pressure
    tcm2_tilt_zero_rad: tuple = (0.0, 0.0)   # inclinometer zero (pitch, roll)
    tcm2_temp_offset_c: float = 0.0          # TCM2 temperature reading above the MotionPak's
    tcm2_clock_ppm: float = 0.0              # TCM2 output clock error


@dataclass(frozen=True)
class TruthParams:
    cfg: Config                       # the truth configuration (vehicle, thrusters, calibration)
    thrust_gain: np.ndarray           # per-unit factor on the static thrust model
    extras: SensorExtras
    disturbance: tuple = (0.0, 0.0, 1.0)   # unmodelled force sd N, moment sd N m, tau s

    def summary(self) -> dict:
        """JSON-able record of the truth (written as truth_params.json)."""
        v, th, cal = self.cfg.vehicle, self.cfg.thrusters, self.cfg.calibration

        def a(x):
            return np.round(np.asarray(x, dtype=float), 9).tolist()
        return {
            "vehicle": {"mass_kg": a(v.mass_kg), "displacement_m3": a(v.displacement_m3),
                        "inertia_kg_m2": a(v.inertia_kg_m2), "centre_of_buoyancy_m": a(v.centre_of_buoyancy_m),
                        "water_density_kg_m3": a(v.water_density_kg_m3), "added_mass": a(v.added_mass),
                        "drag_quadratic": a(v.drag_quadratic), "drag_linear": a(v.drag_linear)},
            "thrusters": {"forward_thrust_n": a(th.forward_thrust_n), "reverse_thrust_n": a(th.reverse_thrust_n),
                          "time_constant_s": a(th.time_constant_s), "unit_gain": a(self.thrust_gain)},
            "calibration": {f.name: a(getattr(cal, f.name)) for f in dataclasses.fields(cal)},
            "extras": {k: a(val) for k, val in dataclasses.asdict(self.extras).items()},
        }


def transducer_depth_m(truth_rows, r_d) -> np.ndarray:
    """The depth transducer's depth below the surface for truth rows (the ICD's truth columns
    t,x,y,z,qw,qx,qy,qz,...) and its position r_d in {B}: z + [R(q) r_d]_z, a row at a time
    vectorised (the model of ekf/sensors.py depth, less the surface zero's offset)."""
    T = np.asarray(truth_rows, dtype=float)
    w, x, y, z = T[:, 4], T[:, 5], T[:, 6], T[:, 7]
    k = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)   # R^T e_z
    return T[:, 3] + k @ np.asarray(r_d, dtype=float)


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _sym_scale(M: np.ndarray, f: np.ndarray) -> np.ndarray:
    s = np.sqrt(f)
    return s[:, None] * M * s[None, :]


def perturb(cfg: Config, rng: np.random.Generator, p: Perturbation = Perturbation()) -> TruthParams:
    """Draw the truth parameters. The draw order is fixed (determinism for a seed)."""
    def u(half, size=None):
        return rng.uniform(-1.0, 1.0, size) * half

    v, th, cal, icd_cfg = cfg.vehicle, cfg.thrusters, cfg.calibration, cfg.icd
    fm = 1.0 + u(p.mass)
    vehicle = dataclasses.replace(
        v,
        mass_kg=float(v.mass_kg * fm),
        displacement_m3=float(v.displacement_m3 * fm * (1.0 + u(p.displacement_extra))),
        inertia_kg_m2=_ro(_sym_scale(np.asarray(v.inertia_kg_m2), 1.0 + u(p.inertia, 3))),
        centre_of_buoyancy_m=_ro(np.asarray(v.centre_of_buoyancy_m) * (1.0 + u(p.centre_of_buoyancy))),
        added_mass=_ro(_sym_scale(np.asarray(v.added_mass), 1.0 + u(p.added_mass, 6))),
        drag_quadratic=_ro(_sym_scale(np.asarray(v.drag_quadratic), 1.0 + u(p.drag, 6))),
        drag_linear=_ro(np.asarray(v.drag_linear) * (1.0 + u(p.drag, 6))),
        water_density_kg_m3=float(v.water_density_kg_m3 * (1.0 + u(p.water_density))),
    )
    thrusters = dataclasses.replace(
        th,
        forward_thrust_n=float(th.forward_thrust_n * (1.0 + u(p.thrust))),
        reverse_thrust_n=float(th.reverse_thrust_n * (1.0 + u(p.thrust))),
        time_constant_s=float(th.time_constant_s * (1.0 + u(p.time_constant))),
    )
    thrust_gain = _ro(1.0 + u(p.thrust_unit, len(th.unit)))

    def sens(S0, scale, mis):
        S = np.array(S0, dtype=float)
        S = S + np.diag(u(scale, 3)) + (1.0 - np.eye(3)) * u(mis, (3, 3))
        return _ro(S)

    soft = np.array(cal.mag_soft_iron, dtype=float) + np.diag(u(p.mag_soft_iron, 3))
    off = u(p.mag_soft_iron / 2, 3)
    for (i, j), o in zip(((0, 1), (0, 2), (1, 2)), off, strict=True):  # symmetric off-diagonal
        soft[i, j] += o
        soft[j, i] += o
    # The data sheet gives the bias at 21 degC; the sensor model's b is at 0 degC (b + k T).
    ka = u(p.accel_temp_coeff_m_s2_per_c, 3)
    kg = u(p.gyro_temp_coeff_rad_s_per_c, 3)
    calibration = dataclasses.replace(
        cal,
        accel_sensitivity=sens(cal.accel_sensitivity, p.accel_scale, p.accel_misalignment),
        accel_temp_coeff_m_s2_per_c=_ro(np.asarray(cal.accel_temp_coeff_m_s2_per_c) + ka),
        accel_bias_m_s2=_ro(np.asarray(cal.accel_bias_m_s2) + u(p.accel_bias_m_s2, 3) - REF_TEMP_C * ka),
        gyro_sensitivity=sens(cal.gyro_sensitivity, p.gyro_scale, p.gyro_misalignment),
        gyro_temp_coeff_rad_s_per_c=_ro(np.asarray(cal.gyro_temp_coeff_rad_s_per_c) + kg),
        gyro_bias_rad_s=_ro(np.asarray(cal.gyro_bias_rad_s) + u(p.gyro_bias_rad_s, 3) - REF_TEMP_C * kg),
        mag_hard_iron_ut=_ro(np.asarray(cal.mag_hard_iron_ut) + u(p.mag_hard_iron_ut, 3)),
        mag_soft_iron=_ro(soft),
    )
    extras = SensorExtras(
        depth_zero_offset_pa=float(u(p.depth_zero_offset_pa)),
        excitation_v=float(icd_cfg.vref_nominal_v * (1.0 + u(p.excitation))),
        vref_v=float(icd_cfg.vref_nominal_v * (1.0 + u(p.vref))),
        depth_span=float(u(p.depth_span)),
        tcm2_tilt_zero_rad=tuple(math.radians(a) for a in u(p.tcm2_tilt_zero_deg, 2)),
        tcm2_temp_offset_c=float(rng.uniform(0.3, 1.0) * p.tcm2_temp_offset_max_c),
        tcm2_clock_ppm=float(u(p.tcm2_clock_ppm)),
    )
    truth_cfg = cfg.replace(vehicle=vehicle, thrusters=thrusters, calibration=calibration)
    disturbance = (p.disturbance_force_n, p.disturbance_moment_n_m, p.disturbance_tau_s)
    return TruthParams(truth_cfg, thrust_gain, extras, disturbance)


class TemperatureProfile:
    """Sensor-package temperature: warm electronics settling toward the water, plus a slow
    wander. T(t) = T_w + (T_0 - T_w) exp(-t/tau) + A sin(2 pi t / P + phi)."""

    def __init__(self, rng: np.random.Generator):
        self.t0_c = 22.0 + rng.uniform(-2.0, 2.0)
        self.water_c = 16.0 + rng.uniform(-2.0, 2.0)
        self.tau_s = 900.0
        self.amp_c = 0.3
        self.period_s = 240.0
        self.phase = rng.uniform(0.0, 2 * math.pi)

    def __call__(self, t_s: float) -> float:
        return (self.water_c + (self.t0_c - self.water_c) * math.exp(-t_s / self.tau_s)
                + self.amp_c * math.sin(2 * math.pi * t_s / self.period_s + self.phase))


class Disturbance:
    """The forces no model holds (tether, currents, skin friction): a first-order Gauss-Markov
    generalised force [F; M] in {B}, stationary from the start, updated every ``HOLD_S`` and
    held in between (it is correlated over seconds)."""
    HOLD_S = 0.02

    def __init__(self, force_sd_n: float, moment_sd_n_m: float, tau_s: float, rng: np.random.Generator):
        self.sd = np.array([force_sd_n] * 3 + [moment_sd_n_m] * 3)
        self.phi = math.exp(-self.HOLD_S / tau_s) if tau_s > 0 else 0.0
        self.rng = rng
        self.value = self.sd * rng.normal(0.0, 1.0, 6)
        self.age_s = 0.0
        self.active = bool(self.sd.any())   # asked at every truth step

    def step(self, dt: float):
        if not self.active:
            return None
        self.age_s += dt
        if self.age_s >= self.HOLD_S - 1e-12:
            self.age_s = 0.0
            self.value = self.phi * self.value + self.sd * math.sqrt(1.0 - self.phi ** 2) * self.rng.normal(0.0, 1.0, 6)
        return self.value


class TruthVehicle:
    """Integrates the truth: thrust from the THRUST_CMD demands through the (truth) static
    thrust model and first-order lag, then VehicleModel.step (RK4, zero-order hold)."""

    def __init__(self, params: TruthParams, x0: np.ndarray, rate_hz: float = MIN_RATE_HZ, method: str = "rk4",
                 rng: np.random.Generator | None = None):
        if rate_hz < MIN_RATE_HZ:
            raise ValueError(f"truth rate must be >= {MIN_RATE_HZ} Hz, got {rate_hz}")
        self.params = params
        self.model = VehicleModel(params.cfg)
        self.dt = 1.0 / rate_hz
        self.method = method
        self.x = np.array(x0, dtype=float)
        self.force_n = np.zeros(len(params.thrust_gain))
        self.target_n = np.zeros_like(self.force_n)
        # First-order lag, exact for a demand held over a step: F_{j+1} = F* + (F_j - F*) phi,
        # phi = exp(-dt/tau); precomputed over 0.1 s (commands come every 50 ms).
        tau = params.cfg.thrusters.time_constant_s
        phi = math.exp(-self.dt / tau) if tau > 0 else 0.0
        self._decay = phi ** np.arange(int(round(0.1 / self.dt)) + 1)
        self.command_hold()
        self.disturbance = Disturbance(*params.disturbance, rng) if rng is not None else None
        self.tau_ext = None

    def command(self, demand_pct: np.ndarray, enabled: bool, estop: bool = False) -> None:
        """A THRUST_CMD took effect: F* from the static model (zero when disabled)."""
        if not enabled or estop:
            target = np.zeros_like(self.force_n)
        else:
            c = np.clip(np.asarray(demand_pct, dtype=float), -100.0, 100.0) / 100.0
            target = icd.thrust_from_demand(c, self.params.cfg.thrusters) * self.params.thrust_gain
        self.target_n = target
        # The lag's path toward F* for the next steps at once: F_j = F* + (F_0 - F*) phi^j.
        self._path = target + np.outer(self._decay, self.force_n - target)
        self._j = 0

    def nu_dot(self) -> np.ndarray:
        """dnu/dt now (for the accelerometer and inclinometer)."""
        return self.model.nu_dot(self.x[:6], self.x[9:13], self.force_n, self.tau_ext)

    def set_temperature(self, temperature_c: float) -> None:
        # dT/dt = 0 in the model: the truth temperature is imposed (read only by the sensors).
        self.x[IT] = temperature_c

    def step(self) -> np.ndarray:
        """One step with the force held (zero-order hold), then the lag moves the force on."""
        if self.disturbance is not None:
            self.tau_ext = self.disturbance.step(self.dt)
        self.x = self.model.step(self.x, self.force_n, self.dt, self.method, self.tau_ext)
        j = self._j + 1
        if j < len(self._decay):
            self.force_n = self._path[j]
            self._j = j
        else:  # a long time without a command: keep decaying from the last row
            self.command_hold()
        return self.x

    def command_hold(self) -> None:
        self._path = self.target_n + np.outer(self._decay, self.force_n - self.target_n)
        self._j = 0
