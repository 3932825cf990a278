"""The truth vehicle: the configuration perturbed by a seeded amount (the world the gateway
does not know exactly), integrated with H1's process model (ekf.dynamics.VehicleModel,
MODELS.md section 2) by RK4 at >= 500 Hz.

What is perturbed (``Perturbation``, uniform draws, each documented at its field):
- mass properties: mass and displacement by the same factor (+/-20 %), the displacement
  additionally by +/-0.5 % (the vehicle stays slightly positively buoyant: a +/-20 % change
  of the net buoyancy alone would make it sink or fly off); inertia diagonal +/-20 % each;
  centre-of-buoyancy offset +/-20 %;
- added mass and quadratic/linear drag: +/-20 % per degree of freedom (scaled as
  D^1/2 M D^1/2, which keeps them symmetric positive definite);
- thrusters: F_fwd, F_rev +/-20 %, the time constant +/-20 %, and each unit +/-5 % of its own;
- water density +/-0.2 % (temperature, dissolved matter);
- sensor errors about the configuration's calibration (``cfg.calibration`` is the centre):
  accelerometer and gyro scale +/-1 %, misalignment (off-diagonal S) +/-0.5 %, temperature
  coefficient, bias; magnetometer hard iron +/-2 uT and soft iron +/-2 %; plus the unit's
  depth-transducer zero offset, excitation and ADC reference errors (``SensorExtras``),
  which are not configuration keys because the drivers remove them (surface zero,
  ratiometric excitation, reference monitor).
The geometry (lever arms, thruster positions) is taken as measured: not perturbed.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from drivers import icd
from ekf.dynamics import VehicleModel
from ekf.state import IT
from gateway.config import Config

MIN_RATE_HZ = 500.0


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
    accel_scale: float = 0.01
    accel_misalignment: float = 0.005
    accel_temp_coeff_m_s2_per_c: float = 0.002
    accel_bias_m_s2: float = 0.05
    gyro_scale: float = 0.01
    gyro_misalignment: float = 0.005
    gyro_temp_coeff_rad_s_per_c: float = 5e-5
    gyro_bias_rad_s: float = 0.005
    mag_hard_iron_ut: float = 2.0
    mag_soft_iron: float = 0.02
    depth_zero_offset_pa: float = 1000.0       # the transducer's offset (the surface zero removes it)
    excitation: float = 0.01                   # actual excitation vs nominal 5 V
    vref: float = 0.002                        # actual ADC reference vs 2.5 V (stays within 2.45-2.55)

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


@dataclass(frozen=True)
class TruthParams:
    cfg: Config                       # the truth configuration (vehicle, thrusters, calibration)
    thrust_gain: np.ndarray           # per-unit factor on the static thrust model
    extras: SensorExtras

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
    soft[0, 1] += off[0]; soft[1, 0] += off[0]
    soft[0, 2] += off[1]; soft[2, 0] += off[1]
    soft[1, 2] += off[2]; soft[2, 1] += off[2]
    calibration = dataclasses.replace(
        cal,
        accel_sensitivity=sens(cal.accel_sensitivity, p.accel_scale, p.accel_misalignment),
        accel_temp_coeff_m_s2_per_c=_ro(np.asarray(cal.accel_temp_coeff_m_s2_per_c) + u(p.accel_temp_coeff_m_s2_per_c, 3)),
        accel_bias_m_s2=_ro(np.asarray(cal.accel_bias_m_s2) + u(p.accel_bias_m_s2, 3)),
        gyro_sensitivity=sens(cal.gyro_sensitivity, p.gyro_scale, p.gyro_misalignment),
        gyro_temp_coeff_rad_s_per_c=_ro(np.asarray(cal.gyro_temp_coeff_rad_s_per_c) + u(p.gyro_temp_coeff_rad_s_per_c, 3)),
        gyro_bias_rad_s=_ro(np.asarray(cal.gyro_bias_rad_s) + u(p.gyro_bias_rad_s, 3)),
        mag_hard_iron_ut=_ro(np.asarray(cal.mag_hard_iron_ut) + u(p.mag_hard_iron_ut, 3)),
        mag_soft_iron=_ro(soft),
    )
    extras = SensorExtras(
        depth_zero_offset_pa=float(u(p.depth_zero_offset_pa)),
        excitation_v=float(icd_cfg.vref_nominal_v * (1.0 + u(p.excitation))),
        vref_v=float(icd_cfg.vref_nominal_v * (1.0 + u(p.vref))),
    )
    truth_cfg = cfg.replace(vehicle=vehicle, thrusters=thrusters, calibration=calibration)
    return TruthParams(truth_cfg, thrust_gain, extras)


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


class TruthVehicle:
    """Integrates the truth: thrust from the THRUST_CMD demands through the (truth) static
    thrust model and first-order lag, then VehicleModel.step (RK4, zero-order hold)."""

    def __init__(self, params: TruthParams, x0: np.ndarray, rate_hz: float = MIN_RATE_HZ, method: str = "rk4"):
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
        return self.model.nu_dot(self.x[:6], self.x[9:13], self.force_n)

    def set_temperature(self, temperature_c: float) -> None:
        # dT/dt = 0 in the model: the truth temperature is imposed (read only by the sensors).
        self.x[IT] = temperature_c

    def step(self) -> np.ndarray:
        """One step with the force held (zero-order hold), then the lag moves the force on."""
        self.x = self.model.step(self.x, self.force_n, self.dt, self.method)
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
