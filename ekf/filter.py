"""The Kambara error-state EKF: the paper's vehicle model and sensor models (ekf/dynamics.py,
ekf/sensors.py) in an error-state extended Kalman filter.

Nominal state (what is published): x = [v, w, r, q, T] of docs/models.md 1 (ekf/state.py), plus
these additions (docs/estimator.md says why each pays):

- b_g, gyro bias (rad/s) and b_a, accelerometer bias (m/s^2): the residual after the
  drivers' calibration, random walks with the configured densities. Readings are
  w_m = w + b_g and a_m = f(r_a) + b_a (the drivers already removed S, k T and b).
- b_m, magnetometer bias (uT, {B}): the residual hard iron after calibration, a slow
  random walk; observable whenever the vehicle turns.
- d, the model's linear acceleration error (m/s^2, {B}): dv/dt = model + d, a first-order
  Gauss-Markov process. It is the part of the vehicle's acceleration that the (uncertain)
  parameters get wrong; the accelerometer sees it, so it is estimated, not assumed white.

- d_w, the model's angular acceleration error (rad/s^2, {B}): dw/dt = model + d_w, the same
  Gauss-Markov form with a shorter correlation time (the moments the uncertain parameters
  get wrong - buoyancy righting moment, thrust, drag - change with every roll or thrust
  step). The gyro sees it at once; without it the accelerometer's lever-arm term
  dw/dt x r_a carries the model's error into tilt and, through d, into velocity.

- g_1..g_5, each thruster's relative static-thrust error (F_fwd, F_rev of ICD 1 and the
  unit's own): its force is F_i (1 + g_i), so dnu/dt gains M^-1 B_thr diag(F) g. A thrust
  error is a gain: as d or d_w (additive) it would be wrong after every thrust step, and
  the accelerometer's view of it leaks into velocity (the manoeuvre's roll steps, where
  port and starboard vertical thrusters differ by a few per cent). Constant parameters.

- e_si: the residual soft iron, a symmetric 3x3 E (six numbers: xx, yy, zz, xy, xz, yz),
  B_m = (I + E) R^T B_I + b_m. A few per cent of a 57 uT field is about 1 uT that changes
  with the attitude: as white magnetometer noise it would have to be large (slow heading
  and hard-iron learning), and what it leaves is correlated, so the hard iron converges to
  a wrong value with a confident sd. Constants, observable as the vehicle turns and tilts.
- z_tilt: the TCM2 inclinometer's zero (pitch, roll; rad), its readings = the modelled angles
  + z_tilt. The data sheet bounds it (+/-0.2 deg, mounting included); as constants with that
  prior the roll and pitch sds keep what the inclinometer cannot tell about its own zero,
  and the accelerometer's view of tilt (with b_a) is weighed against it rather than ruled by it.
- z_0: the depth reading's zero offset (m), depth_m = h + z_0. Not observable (there is no
  other depth reference): a state so that the depth's sd includes what the depth sensor
  cannot tell, the error of the surface zero, a mean of ``surface_zero_samples`` readings
  (sd noise / sqrt(n)); without it the depth is over-confident (the 3 mm sd of the
  averaged readings against a zero that is itself uncertain by 1 mm). No water-density scale
  state: the model's heave velocity makes it observable in name only, and it absorbs model
  errors (the depth scale is a consider term on sd_z instead, ekf/conversion.py).

Covariance: error state [dv, dw, dr, dtheta, dT, db_g, db_a, dd, db_m, dd_w, dg_1..5,
dz_0, de_si, dz_tilt] (42 numbers), the
attitude as a rotation vector in {B}, q = q_hat (x) exp(dtheta) (ekf/quat.quat_tangent).
After each update the error is injected into the nominal state and q renormalised.

Two process models (the ``mode``):

- "model": docs/models.md 2, the vehicle dynamics with the five thruster forces as input, Euler
  step [3.1 (4)]; the accelerometer, gyro and temperature are measurements (one 7-vector a
  conversion) through the sensor models, the accelerometer's dnu/dt from the process model.
- "kinematic": no thrust to drive the model (THRUST_CMD silent or thrusters disabled), so
  the IMU drives the kinematics: dq/dt from the gyro less b_g, dv/dt from the specific force
  less b_a plus gravity (strapdown). Velocity then has no reference but depth and the
  rest/bounded-motion pseudo-measurements of the estimator.

Speed: the 100 Hz path is compiled (ekf/kernels/, numba): one kernel call per predict and
one per update, on the nominal state ``xn``, ``P``, ``F``, the mode's ``A``, the model-mode
state ``_carry`` and a work array (all views of one buffer ``_mem``) and a parameter vector
``par`` packed once from the configuration. The last update's y, S, SI, K and
``mahalanobis`` keep filterpy's names (y and S are views of the work array, SI and K computed
from it when read), so a reader of filterpy finds them; the filter is not a filterpy subclass:
none of filterpy's predict/update would run on this state. bench/bench_replay.py times the
filter stage of the replay, bench/bench_estimator.py compares with a textbook filterpy EKF.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from gateway.contract.icd import G
from ekf.kernels import censored_depth as depth_gauge
from ekf.kernels import layout as lay
from ekf.kernels import outputs
from ekf.kernels import propagation as prop
from ekf.kernels import updates as upd
from ekf.dynamics import VehicleModel
from ekf.quat import euler_from_quat, quat_from_euler, quat_tangent, quat_to_rot
from ekf.sensors import SensorModels, wrap_pi
from ekf.state import IQ, IT, NX
from gateway.contract.config import Calibration, Config

# ---------------------------------------------------------------- layouts (ekf/kernels/layout.py)
_err, _nom = lay.ERROR.slice, lay.NOMINAL.slice
EV, EW, ER, ETH = _err("velocity"), _err("rate"), _err("position"), _err("attitude")
ET = lay.ERR_TEMPERATURE
EBG, EBA, ED, EBM, EDW = (_err(n) for n in ("gyro_bias", "accel_bias", "model_accel_error", "mag_bias",
                                           "model_angular_error"))
ETG, EZ0, ESI, ETZ = _err("thrust_gain"), lay.ERR_DEPTH_ZERO, _err("soft_iron"), _err("tilt_zero")
EKU = lay.ERR_SURGE_INERTIA
NE = lay.ERR_SIZE
NQ, NBG, NBA, ND, NBM, NDW = (_nom(n) for n in ("quaternion", "gyro_bias", "accel_bias", "model_accel_error",
                                               "mag_bias", "model_angular_error"))
NTG, NZ0, NSI, NTZ = _nom("thrust_gain"), lay.NOM_DEPTH_ZERO, _nom("soft_iron"), _nom("tilt_zero")
NN = lay.NOM_SIZE
_DEPTH_NOM, _DEPTH_ERR = lay.NOM_POSITION + 2, lay.ERR_POSITION + 2   # z (NED down) of r
MODES = ("model", "kinematic")
def nominal_calibration(cfg: Config) -> Config:
    """The configuration with the unit calibration set to nominal: the drivers publish
    calibrated samples (drivers/motionpak.py, drivers/tcm2.py), so the filter's sensor
    models must not apply S, k, b or the iron terms a second time (ekf/sensors.py)."""
    eye = np.eye(3)
    zero = np.zeros(3)
    cal = Calibration(accel_sensitivity=eye, accel_temp_coeff_m_s2_per_c=zero, accel_bias_m_s2=zero,
                      gyro_sensitivity=eye, gyro_temp_coeff_rad_s_per_c=zero, gyro_bias_rad_s=zero,
                      depth_bias_m=0.0, mag_hard_iron_ut=zero, mag_soft_iron=eye)
    return cfg.replace(calibration=cal)


@dataclasses.dataclass(slots=True)
class Innovation:
    """The outcome of one measurement update (what health reports)."""
    sensor: str
    nis: float          # normalised innovation squared, y^T S^-1 y
    ratio: float        # nis / gate threshold: 1 at the gate
    accepted: bool


_ALL3 = (True, True, True)
# Row masks of (ok, ok, ok) flags, by value (a dict lookup is cheaper than the bits).
_MASK3 = {(a, b, c): (1 if a else 0) | (2 if b else 0) | (4 if c else 0)
          for a in (False, True) for b in (False, True) for c in (False, True)}
_HEALTH = {outputs.HEALTH_OK: "", outputs.HEALTH_STATE: "non-finite state", outputs.HEALTH_COVARIANCE: "non-finite covariance",
           outputs.HEALTH_NOT_PD: "covariance lost positive definiteness", outputs.HEALTH_QUATERNION: "quaternion not unit"}


def _mask3(ok) -> int:
    m = _MASK3.get(ok) if isinstance(ok, tuple) else None
    return m if m is not None else (1 if ok[0] else 0) | (2 if ok[1] else 0) | (4 if ok[2] else 0)


def _symmetric(B: np.ndarray) -> np.ndarray:
    """(B + B^T) / 2: a covariance block set from numpy products, exactly symmetric as the
    kernels keep P (their H P reads P's rows for its columns)."""
    return 0.5 * (B + B.T)


# chi2.ppf(p, k) for k = 1..7 at the gate probabilities the configurations use: the values of
# scipy.special.chdtri(k, 1 - p) (tests/test_ekf_gate_table.py checks them), since importing
# scipy.special costs ~0.3 s of a replay's start-up. Another probability asks scipy.
_CHI2_PPF = {
    0.9999: (15.136705226623606, 18.420680743952584, 21.107513466160444, 23.512742444991076,
             25.74483195905612, 27.85634123601417, 29.87750390922517),
    0.999: (10.827566170662733, 13.815510557964274, 16.26623619623813, 18.46682695290317,
            20.515005652432873, 22.457744484825323, 24.321886347856854),
}


def chi2_ppf(p: float, dof: int) -> float:
    """The chi-square quantile chi2.ppf(p, dof) = chdtri(dof, 1 - p) (scipy.stats costs 1 s to import)."""
    row = _CHI2_PPF.get(p)
    if row is not None and 1 <= dof <= len(row):
        return row[dof - 1]
    from scipy.special import chdtri
    return float(chdtri(dof, 1.0 - p))


def _floats(v):
    """A reading as Python floats: numpy scalars cost more to unpack and to pass to numba."""
    return v.tolist() if type(v) is np.ndarray else v


def _record(ekf: KambaraEKF, sensor: str, m: int, nis: float, thr: float, accepted: bool) -> Innovation:
    """A kernel's update on last_innovation (its rows and outcome, for filterpy's y, S, SI and
    K, the kernel keeps: CARRY_LAST_ROWS). A function, not a method: it runs after every update."""
    inn = Innovation(sensor, nis, nis / thr, accepted)
    ekf.last_innovation[sensor] = inn
    return inn


class KambaraEKF:
    """Error-state EKF over [v, w, r, q, T] and the additions of the module docstring."""

    def __init__(self, cfg: Config):
        # y, S, SI, K before the first update (filterpy's initial values for dim_z = 7)
        self._y0, self._S0, self._SI0 = np.zeros((7, 1)), np.zeros((7, 7)), np.zeros((7, 7))
        self._K0 = np.zeros((NE, 7))
        self.cfg = cfg
        est, mp = cfg.estimator, cfg.sensors.motionpak
        self.model = VehicleModel(cfg)
        self.sensors = SensorModels(nominal_calibration(cfg))
        self.r_a = np.array(mp.lever_arm_m, dtype=float)
        # The arrays the kernels work on, views of one buffer (ekf/kernels/layout.py MEM: one array
        # argument per call instead of seven); update them in place.
        self._mem = np.zeros(lay.MEM_SIZE)
        self.xn, self._P, self.F, self._A_model, self._A_kin, self._carry, self._work = lay.unpack(self._mem)
        self.xn[lay.NOM_QUATERNION] = 1.0
        self.P = np.eye(NE)
        self.F[...] = np.eye(NE)
        self.mode = "kinematic"
        scale = est.process_noise_scale
        # Continuous process-noise densities (squared), docs/models.md 3's sensor noise and the
        # configured model uncertainty. Discretised per step as q dt.
        self.q_gyro = mp.gyro_noise_density_rad_s_sqrt_hz ** 2 * scale
        self.q_accel = mp.accel_noise_density_m_s2_sqrt_hz ** 2 * scale
        self.q_bg = mp.gyro_bias_random_walk_rad_s2_sqrt_hz ** 2 * scale
        self.q_ba = mp.accel_bias_random_walk_m_s3_sqrt_hz ** 2 * scale
        self.q_temp = est.temperature_random_walk_c_sqrt_s ** 2 * scale
        self.q_bm = est.mag_bias_random_walk_ut_sqrt_s ** 2 * scale
        self.q_model_ang = est.model_angular_accel_noise_rad_s2_sqrt_hz ** 2 * scale
        self.q_model_lin_white = est.model_accel_noise_m_s2_sqrt_hz ** 2 * scale
        self.tau_d = est.model_accel_error_tau_s
        self.sd_d = est.model_accel_error_sd_m_s2
        self.tau_dw = est.model_angular_accel_error_tau_s
        self.sd_dw = est.model_angular_accel_error_sd_rad_s2
        self.sd_tg = est.thrust_gain_sd
        self.sd_si = est.mag_soft_iron_sd
        self.q_clip = est.clipped_rate_sd_rad_s ** 2
        self.gyro_scale_sd = est.gyro_scale_sd
        self.rel_model = est.model_relative_error
        self.r_mag = cfg.sensors.tcm2.field_noise_ut ** 2 + est.mag_model_error_ut ** 2
        self.gate_p = est.gate_probability
        dep = cfg.sensors.depth
        self._depth_zero_var = dep.noise_m ** 2 / max(1, dep.surface_zero_samples)
        self._gate = {}
        self.rate_hz = mp.rate_hz
        self.t = None               # filter (sensor) time of the state
        self.jacobian_every = max(1, int(est.model_jacobian_every))
        self.last_innovation: dict[str, Innovation] = {}
        # Between model-mode steps (ekf/kernels/layout.py CARRY): the thruster forces after the
        # first-order lag, dnu/dt of the process model at the current state, d nu_dot / d g_i
        # as rows, the cached model Jacobian (age inf: none yet) and the model errors' spread.
        self._carry[lay.CARRY_JAC_AGE] = math.inf
        self.force_n = self._carry[lay.CARRY_FORCE:lay.CARRY_FORCE + 5]
        self.nu_dot = self._carry[lay.CARRY_NUDOT:lay.CARRY_NUDOT + 6]
        self._tg_rows = self._carry[lay.CARRY_THRUST_GAIN_ROWS:lay.CARRY_THRUST_GAIN_ROWS + 30].reshape(5, 6)
        self._sd_d2 = self._carry[lay.CARRY_ACCEL_ERROR_VAR:lay.CARRY_ACCEL_ERROR_VAR + 3]
        self._sd_dw2 = self._carry[lay.CARRY_ANGULAR_ERROR_VAR:lay.CARRY_ANGULAR_ERROR_VAR + 3]
        self._fuse_views: dict[int, tuple] = {}   # filled on first use (empty when fresh: see ekf/retune.py)
        # Model-mode A: constant entries once, the rest written per step / relinearisation.
        for i in range(3):
            self._A_model[lay.ERR_VELOCITY + i, lay.ERR_ACCEL_ERROR + i] = 1.0    # d enters dv/dt
            self._A_model[lay.ERR_RATE + i, lay.ERR_ANGULAR_ERROR + i] = 1.0      # d_w enters dw/dt
            self._A_model[lay.ERR_ATTITUDE + i, lay.ERR_RATE + i] = 1.0           # dth/dt = dw
            self._A_kin[lay.ERR_VELOCITY + i, lay.ERR_ACCEL_BIAS + i] = -1.0      # -db_a
            self._A_kin[lay.ERR_ATTITUDE + i, lay.ERR_GYRO_BIAS + i] = -1.0       # -db_g
        self.par = self._parameters()

    def _parameters(self) -> np.ndarray:
        """The compiled code's parameter vector (ekf/kernels/layout.py PARAMS), from the configuration."""
        cfg, est, mp = self.cfg, self.cfg.estimator, self.cfg.sensors.motionpak
        par = np.zeros(lay.PAR_SIZE)
        self.model.pack(par)
        self.sensors.pack(par, G)
        # Model mode: the model's white acceleration errors drive v and w. Kinematic mode: the
        # IMU's white noise drives v (accelerometer) and theta (gyro).
        par[lay.PAR_NOISE_MODEL_MODE:lay.PAR_NOISE_MODEL_MODE + NE] = self._constant_noise_diagonal(
            (EV, self.q_model_lin_white), (EW, self.q_model_ang))
        par[lay.PAR_NOISE_KINEMATIC_MODE:lay.PAR_NOISE_KINEMATIC_MODE + NE] = self._constant_noise_diagonal((EV, self.q_accel), (ETH, self.q_gyro))
        par[lay.PAR_GYRO_NOISE], par[lay.PAR_ACCEL_NOISE], par[lay.PAR_CLIPPED_RATE_VAR] = self.q_gyro, self.q_accel, self.q_clip
        par[lay.PAR_CLIPPED_RATE_EXCESS] = est.clipped_rate_excess_rad_s
        par[lay.PAR_GYRO_SCALE_VAR] = self.gyro_scale_sd ** 2
        par[lay.PAR_ACCEL_TURN_VAR] = (self.cfg.estimator.accel_scale_sd * G) ** 2
        par[lay.PAR_GYRO_SAMPLE_VAR] = self.q_gyro * self.rate_hz   # kinematic mode: w's white part, one sample
        par[lay.PAR_ACCEL_ERROR_TAU], par[lay.PAR_ANGULAR_ERROR_TAU] = self.tau_d, self.tau_dw
        par[lay.PAR_ACCEL_ERROR_FLOOR_VAR], par[lay.PAR_ANGULAR_ERROR_FLOOR_VAR] = self.sd_d ** 2, self.sd_dw ** 2
        par[lay.PAR_MODEL_RELATIVE_ERROR] = self.rel_model
        par[lay.PAR_JACOBIAN_EVERY] = self.jacobian_every
        par[lay.PAR_THRUSTER_TAU] = cfg.thrusters.time_constant_s
        # R of one conversion: a white density N (per sqrt Hz) sampled at rate f has variance
        # N^2 f. The accelerometer adds the model's white angular-acceleration error seen at the
        # lever arm (dw/dt x r_a [4.1]), which the process noise puts on w, not on dnu/dt.
        par[lay.PAR_IMU_VAR:lay.PAR_IMU_VAR + 7] = ([self.q_gyro * self.rate_hz] * 3
                                          + [self.q_accel * self.rate_hz + self.q_model_ang * self.rate_hz
                                             * float(self.r_a @ self.r_a)] * 3
                                          + [mp.temperature_noise_c ** 2])
        par[lay.PAR_TEMPERATURE_VAR] = mp.temperature_noise_c ** 2
        par[lay.PAR_DEPTH_VAR] = cfg.sensors.depth.noise_m ** 2
        par[lay.PAR_MAG_VAR] = self.r_mag
        sd = math.radians(cfg.sensors.tcm2.tilt_noise_deg)
        par[lay.PAR_TILT_VAR] = sd * sd
        par[lay.PAR_IMU_GATE_SCALE] = est.imu_gate_scale
        par[lay.PAR_GRAVITY_REF_SD] = est.gravity_reference_sd_m_s2
        par[lay.PAR_GRAVITY_REF_GAIN] = est.gravity_reference_dynamic_gain
        par[lay.PAR_GATE:lay.PAR_GATE + lay.IMU_ROWS] = [self.gate(m) for m in range(1, lay.IMU_ROWS + 1)]
        return par

    def _constant_noise_diagonal(self, *driven: tuple[slice, float]) -> np.ndarray:
        """The constant part of a mode's process noise, continuous densities (per second) on
        the error-state diagonal: the random walks both modes share (T, b_g, b_a, b_m) and the
        mode's ``driven`` (block, density) pairs. Discretised per step as q dt; the state-
        dependent parts (d, d_w, rate-proportional terms) are added in the predicts."""
        q = np.zeros(NE)
        q[ET], q[EBG], q[EBA], q[EBM] = self.q_temp, self.q_bg, self.q_ba, self.q_bm
        for block, density in driven:
            q[block] = density
        return q

    # ------------------------------------------------------------------ state access

    @property
    def P(self) -> np.ndarray:
        """The error-state covariance: one C-contiguous buffer the kernels update in place,
        so assigning copies into it (views of it stay valid)."""
        return self._P

    @P.setter
    def P(self, value) -> None:
        if getattr(self, "_P", None) is None:
            self._P = np.array(value, dtype=float, order="C")
        else:
            self._P[...] = value

    @property
    def q(self) -> np.ndarray:
        return self.xn[NQ]

    def state14(self) -> np.ndarray:
        return self.xn[:NX]

    def gate(self, dof: int) -> float:
        g = self._gate.get(dof)
        if g is None:
            g = self._gate[dof] = chi2_ppf(self.gate_p, dof)
        return g

    def initialise(self, t_s: float, q: np.ndarray, *, depth_m: float = 0.0, temperature_c: float = 20.0,
                   sd: dict | None = None, biases: tuple | None = None) -> None:
        """Start from attitude q at rest; ``sd`` overrides the initial standard deviations.
        What the model mode carries between steps (its dnu/dt, Jacobian and columns) is
        cleared too: after a reset it belongs to the state that was given up. Only the
        thrusters' lagged forces, which the vehicle's and not the filter's, are kept."""
        est = self.cfg.estimator
        force_n = self.force_n.copy()
        self._carry[:] = 0.0
        self.force_n[:] = force_n
        self._carry[lay.CARRY_JAC_AGE] = math.inf
        self.xn[:] = 0.0
        self.xn[NQ] = q / np.linalg.norm(q)
        self.xn[_DEPTH_NOM] = depth_m
        self.xn[IT] = temperature_c
        if biases is not None:
            self.xn[NBG], self.xn[NBA], self.xn[NBM] = biases[:3]
            if len(biases) > 3:
                self.xn[NTG], self.xn[NZ0], self.xn[NSI] = biases[3:6]
        s = dict(v=est.initial_velocity_sd_m_s, w=0.05, r=0.0, z=est.initial_depth_sd_m,
                 tilt=math.radians(est.initial_tilt_sd_deg), yaw=math.pi,
                 T=1.0, bg=est.gyro_bias_sd_rad_s, ba=est.accel_bias_sd_m_s2, d=self.sd_d,
                 bm=est.mag_bias_sd_ut, dw=self.sd_dw, tg=self.sd_tg, si=self.sd_si,
                 tz=math.radians(est.tcm2_tilt_zero_sd_deg), ku=est.surge_inertia_sd)
        s.update(sd or {})
        P = np.zeros((NE, NE))
        d = np.diagonal(P).copy()
        d[EV], d[EW], d[ER], d[_DEPTH_ERR] = s["v"] ** 2, s["w"] ** 2, max(s["r"], 1e-3) ** 2, s["z"] ** 2
        d[ET], d[EBG], d[EBA], d[ED] = s["T"] ** 2, s["bg"] ** 2, s["ba"] ** 2, s["d"] ** 2
        d[EBM] = s["bm"] ** 2
        d[EDW] = s["dw"] ** 2
        d[ETG] = s["tg"] ** 2
        d[EZ0] = self._depth_zero_var
        d[ESI] = s["si"] ** 2
        d[ETZ] = s["tz"] ** 2
        d[EKU] = s["ku"] ** 2
        P[np.diag_indices(NE)] = d
        # Attitude: tilt and heading sds given in NED axes, mapped into the {B} rotation vector.
        R = quat_to_rot(self.xn[NQ])
        P[ETH, ETH] = _symmetric(R.T @ np.diag([s["tilt"] ** 2, s["tilt"] ** 2, s["yaw"] ** 2]) @ R)
        self.P = P
        self.t = t_s
        self.force_n[:] = 0.0
        self._carry[lay.CARRY_JAC_AGE] = math.inf   # no model Jacobian yet
        self.nu_dot[:] = 0.0

    # ------------------------------------------------------------------ predict

    def predict_kinematic(self, t_s: float, rate_body_rad_s, specific_force_m_s2, clipped=(False,) * 3,
                          accel_clipped=False) -> None:
        """IMU-driven step to ``t_s``: attitude from the gyro less b_g (exact exponential),
        body velocity from the specific force less b_a plus gravity, position from R v.

            dv/dt = f(r_a) - w x (w x r_a) + g R^T e_z - w x v,   dr/dt = R v,
            q <- q (x) exp(w dt)

        The error dynamics (A) are those of the same equations (ekf/kernels/propagation.py predict_kinematic)."""
        dt = t_s - self.t
        if dt <= 0.0:
            return
        m0, m1, m2 = _floats(rate_body_rad_s)
        s0, s1, s2 = _floats(specific_force_m_s2)
        prop.predict_kinematic_mem(self.par, self._mem, dt, m0, m1, m2, s0, s1, s2, _mask3(clipped),
                                 bool(accel_clipped))
        self.t = t_s

    def set_thrust(self, force_cmd_n, dt: float) -> None:
        """First-order thruster lag (ICD 1, time constant): the model's input follows the
        static thrust of THRUST_CMD as F <- F + (1 - exp(-dt/tau)) (F_cmd - F)."""
        f0, f1, f2, f3, f4 = (float(f) for f in force_cmd_n)
        prop.thrust_lag(self.par, self._carry, f0, f1, f2, f3, f4, float(dt))

    def predict_model(self, t_s: float, force_cmd_n) -> None:
        """Vehicle-dynamics step to ``t_s`` (docs/models.md 2, the paper's first-order Euler step)
        with the thrust command through the thruster lag (:meth:`set_thrust`):
        nu += dt (nu_dot(nu, q, F (1 + g)) + [d; d_w]), r += dt R v, q <- q (x) exp(w dt),
        d <- exp(-dt/tau_d) d, d_w <- exp(-dt/tau_dw) d_w.  Error dynamics, F = I + A dt:

            d(dnu)/dt = J_nu dnu + J_q Xi(q) dth + [dd; dd_w] + M^-1 B_thr diag(F) dg
                                                                (VehicleModel.nu_dot_jacobian)
            d(dr)/dt  = R dv - R S(v) dth,   d(dth)/dt = -S(w) dth + dw,   dd: Gauss-Markov

        The model Jacobian (and d's force-scaled spread) is re-linearised every
        ``model_jacobian_every`` steps: it changes on the vehicle's time scales, not 10 ms.
        The step is ekf/kernels/propagation.py predict_model."""
        dt = t_s - self.t
        if dt <= 0.0:
            return
        f0, f1, f2, f3, f4 = force_cmd_n
        prop.predict_model_mem(self.par, self._mem, dt, f0, f1, f2, f3, f4)
        self.t = t_s

    def _relinearise(self) -> None:
        """Model Jacobian blocks of A and the model-error spread, at the current state."""
        prop.relinearise_mem(self.par, self._mem)

    def enter_model_mode(self) -> None:
        """Kinematic -> model: the model-error states start again from zero (its meaning
        changed while the thrust was unknown) and the model is re-linearised at the current
        state: A's model blocks, the cached Jacobian (the first accelerometer update needs
        it) and the model-error spread, all from now, not from the last model-mode stint."""
        for nom, err, sd in ((ND, ED, self.sd_d), (NDW, EDW, self.sd_dw)):
            self.xn[nom] = 0.0
            self.P[err, :] = 0.0
            self.P[:, err] = 0.0
            self.P[err, err] = np.eye(3) * sd ** 2
        self._relinearise()
        self.mode = "model"

    def enter_kinematic_mode(self) -> None:
        self.mode = "kinematic"

    # ------------------------------------------------------------------ update machinery

    def _to_error(self, H14: np.ndarray) -> np.ndarray:
        """A 14-state Jacobian (rows x 14, q in raw components) as rows x NE (error state)."""
        H = np.zeros((H14.shape[0], NE))
        H[:, 0:9] = H14[:, 0:9]
        H[:, ETH] = H14[:, IQ] @ quat_tangent(self.xn[NQ])
        H[:, ET] = H14[:, IT]
        return H

    def _views(self, m: int) -> tuple:
        """(H, y, R, S, L, W) of an m-row update: views into the work array the kernels fill
        (ekf/kernels/updates.py fuse: S = L L^T, W = L^-1 H P once fused, H P if not)."""
        v = self._fuse_views.get(m)
        if v is None:
            w = self._work
            v = self._fuse_views[m] = (
                w[lay.WORK_H:lay.WORK_H + m * NE].reshape(m, NE), w[lay.WORK_Y:lay.WORK_Y + m], w[lay.WORK_R:lay.WORK_R + m],
                w[lay.WORK_S:lay.WORK_S + m * m].reshape(m, m), w[lay.WORK_L:lay.WORK_L + m * m].reshape(m, m),
                w[lay.WORK_W:lay.WORK_W + m * NE].reshape(m, NE))
        return v

    @property
    def _m(self) -> int:
        """Rows of the last update (0: none yet); the kernel keeps it (ekf/kernels/layout.py CARRY_LAST_ROWS)."""
        return int(self._carry[lay.CARRY_LAST_ROWS])

    @property
    def _fused(self) -> bool:
        return bool(self._carry[lay.CARRY_LAST_FUSED])

    # filterpy's y, S, S^-1 and gain of the last update, read from the work array the kernel
    # left them in (S^-1 and K computed when read: no 100 Hz code needs them). filterpy's
    # __init__ sets them; until the first update they are those values.

    @property
    def y(self) -> np.ndarray:
        return self._views(self._m)[1] if self._m else self._y0

    @y.setter
    def y(self, value) -> None:
        self._y0 = value

    @property
    def S(self) -> np.ndarray:
        return self._views(self._m)[3] if self._m else self._S0

    @S.setter
    def S(self, value) -> None:
        self._S0 = value

    @property
    def SI(self) -> np.ndarray:
        return np.linalg.inv(self._views(self._m)[3]) if self._m else self._SI0

    @SI.setter
    def SI(self, value) -> None:
        self._SI0 = value

    @property
    def K(self) -> np.ndarray:
        """K = P H^T S^-1 of the last update (fused or not)."""
        if not self._m:
            return self._K0
        _, _, _, S, L, W = self._views(self._m)
        HP = L @ W if self._fused else W
        return np.linalg.solve(S, HP).T

    @K.setter
    def K(self, value) -> None:
        self._K0 = value

    @property
    def mahalanobis(self) -> float:
        """sqrt(y^T S^-1 y) of the last update (filterpy's name)."""
        y = np.asarray(self.y, dtype=float).reshape(-1)
        return math.sqrt(float(y @ self.SI @ y))

    def fuse(self, sensor: str, y: np.ndarray, H: np.ndarray, Rdiag: np.ndarray, *, gate: bool = True,
             gate_scale: float = 1.0) -> Innovation:
        """Kalman update with innovation y = z - h(x), Jacobian H (error state), diagonal R
        (up to 7 rows; ekf/kernels/updates.py fuse).

        Chi-square gate: NIS = y^T S^-1 y against chi2.ppf(gate_probability, dim); a rejected
        measurement leaves the state untouched. The covariance update is the short form
        P - K S K^T (cheaper than Joseph; the PD guard in the estimator checks), P kept exactly
        symmetric."""
        m = len(y)
        if not 1 <= m <= lay.IMU_ROWS:
            raise ValueError(f"fuse: {m} rows, expected 1..{lay.IMU_ROWS}")
        Hw, yw, Rw = self._views(m)[:3]
        Hw[:] = H
        yw[:] = y
        Rw[:] = Rdiag
        return _record(self, sensor, *upd.update(upd.UPDATE_FUSE, self.par, self._mem,
                                                   float(gate_scale), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, m, bool(gate)))

    def inject(self, dx: np.ndarray) -> None:
        """Nominal <- nominal (+) error: additive except q <- q (x) exp(dtheta)."""
        upd.inject(self.xn, np.ascontiguousarray(dx, dtype=float))

    # ------------------------------------------------------------------ measurements

    def update_imu(self, rate_body_rad_s, specific_force_m_s2, temperature_c, *, gyro_ok=(True,) * 3,
                   accel_ok=(True,) * 3) -> Innovation:
        """Model mode: gyro, accelerometer and temperature of one conversion as one measurement.

            w_m = w + b_g,   a_m = f(r_a; nu, dnu/dt, q) + b_a,   T_m = T     [4.1, 4.2]

        dnu/dt is the process model's (so the accelerometer's Jacobian is chained through
        d nu_dot/dx, SensorModels.chain, and dh/dd = dh/d(dv/dt)); a clipped or missing axis
        is left out (ekf/kernels/updates.py imu_rows, fuse)."""
        mask = 0
        m0 = m1 = m2 = s0 = s1 = s2 = t = 0.0
        if rate_body_rad_s is not None:
            m0, m1, m2 = rate_body_rad_s.tolist() if type(rate_body_rad_s) is np.ndarray else rate_body_rad_s
            mask = 7 if type(gyro_ok) is tuple and gyro_ok == _ALL3 else _mask3(gyro_ok)
        if specific_force_m_s2 is not None:
            s0, s1, s2 = (specific_force_m_s2.tolist() if type(specific_force_m_s2) is np.ndarray
                          else specific_force_m_s2)
            mask |= 56 if type(accel_ok) is tuple and accel_ok == _ALL3 else _mask3(accel_ok) << 3
        if temperature_c is not None:
            t = temperature_c
            mask |= 64
        args = (upd.UPDATE_IMU, self.par, self._mem, m0, m1, m2, s0, s1, s2, t, mask, False)
        m, nis, thr, ok = upd.update(*args)
        if m < 0:   # no model Jacobian since the initialisation
            self._relinearise()
            m, nis, thr, ok = upd.update(*args)
        if m == 0:
            return Innovation("imu", 0.0, 0.0, True)
        return _record(self, "imu", m, nis, thr, ok)

    def update_temperature(self, temperature_c: float) -> None:
        """Kinematic mode: T is decoupled from the rest, a scalar Kalman update on its own."""
        upd.update_temperature_mem(self.par, self._mem, float(temperature_c))

    def update_depth(self, depth_m: float) -> Innovation:
        """depth_m = r_z + [R(q) r_d]_z + z_0 (ekf/sensors.py depth, ekf/kernels/updates.py depth_rows)."""
        return _record(self, "depth", *upd.update(upd.UPDATE_DEPTH, self.par, self._mem,
                                                    float(depth_m), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False))

    def update_depth_at_surface(self, depth_m: float) -> Innovation:
        """A reading near the surface's zero, censored: a gauge reads zero out of the water
        however high it is (ekf/kernels/censored_depth.py gauge_posterior, depth_surface_rows). Not gated;
        the Innovation is the reading's own (y = depth_m - mu against S = H P H^T + R)."""
        mu, s2, r_var = depth_gauge.depth_prediction(self.par, self.xn, self._P, self._work, float(depth_m))
        depth_gauge.depth_surface_rows(self._work, mu, s2, float(depth_m), r_var)
        upd.update(upd.UPDATE_FUSE, self.par, self._mem, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1, False)
        nis = (float(depth_m) - mu) ** 2 / (s2 + r_var)
        inn = self.last_innovation["depth"] = Innovation("depth", nis, nis / self.gate(1), True)
        return inn

    def update_magnetometer(self, field_body_ut, *, hard_iron_only: bool = False) -> Innovation:
        """B_m = (I + E) R(q)^T B_I + b_m (site field, declination included), uT: the vector
        form, with the residual soft iron E and hard iron b_m states, R = r_mag per axis
        (ekf/kernels/updates.py magnetometer_rows). ``hard_iron_only``: the reading corrects
        b_m alone, the attitude and the rest held as they are with their uncertainty
        (a Schmidt update, ekf/kernels/updates.py fuse)."""
        b0, b1, b2 = _floats(field_body_ut)
        return _record(self, "magnetometer", *upd.update(
            upd.UPDATE_MAGNETOMETER, self.par, self._mem,
            float(b0), float(b1), float(b2), 0.0, 0.0, 0.0, 0.0, 0, bool(hard_iron_only)))

    def update_inclinometer(self, pitch_rad: float, roll_rad: float) -> Innovation:
        """Acceleration-compensated inclinometer (model mode): roll and pitch as the direction
        of the modelled specific force at r_c (ekf/sensors.py tcm2_inclinometer), chained
        through the process model, y wrapped to [-pi, pi), R = tilt_noise_deg^2 per angle
        (ekf/kernels/updates.py inclinometer_rows)."""
        args = (upd.UPDATE_INCLINOMETER, self.par, self._mem,
                float(pitch_rad), float(roll_rad), 0.0, 0.0, 0.0, 0.0, 0.0, 0, False)
        r = upd.update(*args)
        if r[0] < 0:   # no model Jacobian since the initialisation
            self._relinearise()
            r = upd.update(*args)
        return _record(self, "inclinometer", *r)

    def update_euler(self, heading_mag_rad: float | None, pitch_rad: float | None,
                     roll_rad: float | None) -> Innovation:
        """The plain option: the TCM2's own heading (magnetic), pitch and roll as Z-Y-X Euler
        angles of the module (ekf/sensors.py tcm2_euler), accelerations ignored."""
        h, H14 = self.sensors.tcm2_euler(self.xn[:NX])
        H = self._to_error(H14)
        tc = self.cfg.sensors.tcm2
        sh, st = math.radians(tc.heading_noise_deg), math.radians(tc.tilt_noise_deg)
        z, rows, R = [], [], []
        for i, (val, sd) in enumerate(((heading_mag_rad, sh), (pitch_rad, st), (roll_rad, st))):
            if val is not None:
                z.append(val - h[i])
                rows.append(i)
                R.append(sd * sd)
        if not rows:
            return Innovation("euler", 0.0, 0.0, True)
        y = wrap_pi(np.array(z))
        return self.fuse("euler", y, H[rows], np.array(R))

    def update_velocity(self, sensor: str, v_body_m_s, sd_m_s: float, gate: bool = True) -> Innovation:
        """Pseudo-measurement of the body velocity (zero at rest, bounded motion)."""
        v0, v1, v2 = _floats(v_body_m_s)
        return _record(self, sensor, *upd.update(
            upd.UPDATE_VELOCITY, self.par, self._mem,
            float(v0), float(v1), float(v2), float(sd_m_s), 0.0, 0.0, 0.0, 0, bool(gate)))

    def update_position(self, sensor: str, r_ned_m, sd_m: float, axes=(0, 1, 2), gate: bool = True) -> Innovation:
        """Pseudo-measurement of the position (bounded motion about a point)."""
        H = np.zeros((len(axes), NE))
        for i, a in enumerate(axes):
            H[i, lay.ERR_POSITION + a] = 1.0
        y = np.asarray(r_ned_m, dtype=float)[list(axes)] - self.xn[[lay.NOM_POSITION + a for a in axes]]
        return self.fuse(sensor, y, H, np.full(len(axes), sd_m * sd_m), gate=gate)

    def update_zero_rate(self, rate_body_rad_s, sd_rad_s: float) -> Innovation:
        """At rest the true rate is zero: the gyro reading is its bias (w_m = 0 + b_g; in model
        mode w is a state, w_m = w + b_g)."""
        m0, m1, m2 = _floats(rate_body_rad_s)
        return _record(self, "zero_rate", *upd.update(
            upd.UPDATE_ZERO_RATE, self.par, self._mem,
            float(m0), float(m1), float(m2), float(sd_rad_s), 0.0, 0.0, 0.0, 0, self.mode == "model"))

    # ------------------------------------------------------------------ heading reset

    def set_heading(self, yaw_rad: float, sd_rad: float) -> None:
        """Replace the yaw (true heading) keeping roll and pitch; used when the heading is
        still unknown (start, reset) and the first magnetometer reading arrives."""
        roll, pitch, _ = euler_from_quat(self.xn[NQ])
        self.xn[NQ] = quat_from_euler(roll, pitch, yaw_rad)
        R = quat_to_rot(self.xn[NQ])
        Pth = self.P[ETH, ETH]
        # keep the tilt covariance (NED axes), set the heading one, no cross terms
        Pn = R @ Pth @ R.T
        Pn[2, :] = 0.0
        Pn[:, 2] = 0.0
        Pn[2, 2] = sd_rad * sd_rad
        self.P[ETH, :] = 0.0
        self.P[:, ETH] = 0.0
        self.P[ETH, ETH] = _symmetric(R.T @ Pn @ R)

    def reopen_hard_iron(self, sd_ut: float) -> None:
        """A new hard iron (a magnet or battery placed near the TCM2): b_m's covariance back to
        a wide prior, its cross terms cleared, the estimate kept (ekf/compass.py)."""
        self.P[EBM, :] = 0.0
        self.P[:, EBM] = 0.0
        self.P[EBM, EBM] = np.eye(3) * sd_ut * sd_ut

    def hard_iron_sd_ut(self) -> float:
        """The largest sd of the hard-iron state b_m."""
        return math.sqrt(max(float(self.P[EBM, EBM].diagonal().max()), 0.0))

    def down_body(self) -> np.ndarray:
        """k = R^T e_z: the NED down axis in {B}."""
        return quat_to_rot(self.xn[NQ])[2].copy()

    def set_site_field(self, field_ned_ut) -> None:
        """The site field B_I the magnetometer model uses (NED, declination included)."""
        lay.set_site_field(self.par, field_ned_ut)

    def heading_sd_rad(self) -> float:
        """sd of the rotation about NED down (the heading), from the {B} rotation-vector block."""
        R = quat_to_rot(self.xn[NQ])
        d = R[2]  # down in {B} is R^T e_z; rotation about down = e_z^T R dth
        return math.sqrt(max(float(d @ self.P[ETH, ETH] @ d), 0.0))

    # ------------------------------------------------------------------ outputs

    def euler_rad_and_sd(self) -> tuple[np.ndarray, np.ndarray]:
        """Z-Y-X Euler angles (rad, yaw true heading in (-pi, pi]) and their sds from the dtheta
        block (ekf/kernels/outputs.py euler_and_sd)."""
        out = np.empty(6)
        outputs.euler_and_sd(self.xn, self._P, out)
        return out[0:3], out[3:6]

    def euler_deg_and_sd(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`euler_rad_and_sd` in degrees, yaw 0..360."""
        e, sd = self.euler_rad_and_sd()
        e = e * lay.DEG_PER_RAD
        e[2] %= 360.0
        return e, sd * lay.DEG_PER_RAD

    def euler_rad(self) -> tuple[float, float, float]:
        """Z-Y-X Euler angles in rad (yaw in (-pi, pi]), without the Jacobian work."""
        return outputs.euler_rad(self.xn)

    def euler_deg(self) -> tuple[float, float, float]:
        """:meth:`euler_rad` in degrees (yaw 0..360)."""
        return outputs.euler_deg(self.xn)

    def healthy(self) -> str:
        """'' if the state and covariance are finite, the covariance has a positive diagonal
        and q is unit; else the reason (the estimator then resets). Symmetry is not checked
        here: the kernels keep P exactly symmetric."""
        return _HEALTH[outputs.health(self.xn, self._P)]


def attitude_from_gravity_and_field(specific_force_m_s2, field_body_ut, declination_rad: float,
                                    field_ned_ut=None) -> np.ndarray:
    """q from a specific force at rest (reads -g along down) and, when given, the
    magnetometer (tilt-compensated heading, magnetic + declination = true)."""
    f = np.asarray(specific_force_m_s2, dtype=float)
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    yaw = 0.0
    if field_body_ut is not None:
        yaw = tilt_compensated_heading(field_body_ut, roll, pitch) + declination_rad
    return quat_from_euler(roll, pitch, yaw)


def tilt_compensated_heading(field_body_ut, roll_rad: float, pitch_rad: float) -> float:
    """Magnetic heading from a body-frame field and roll/pitch: level the field, atan2."""
    bx, by, bz = (float(b) for b in field_body_ut)
    cr, sr, cp, sp = math.cos(roll_rad), math.sin(roll_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    # R_y(pitch) R_x(roll) b: the field in the levelled (yaw-only) frame
    xh = cp * bx + sp * sr * by + sp * cr * bz
    yh = cr * by - sr * bz
    return math.atan2(-yh, xh)
