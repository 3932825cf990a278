"""The layouts of the arrays the compiled kernels share, each declared once: the nominal
state, the error state (what the covariance is over), the parameter vector, what the filter
carries between calls, the work array, the one buffer Python passes, and the estimator's
output row. Every field has its name, size, unit and meaning here; the index constants the
kernels use (numba compiles module-level ints in as constants) are what the declaration
returns, and the Python side (ekf/filter.py, ekf/estimator.py, tools/replay.py) reads names,
slices and columns from the same :class:`Layout` objects.

Units are SI with angles in radians throughout, the Zenoh messages included; only an edge that
must speak degrees (the replay's CSV) converts, using the row layout's ``unit``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)

jit = numba.njit(cache=True)
DEG_PER_RAD = 180.0 / math.pi


# A small helper the kernels call with constant ints: inlined into each caller by numba
# itself (its IR), so it is typed there, not compiled once per constant (Literal[int] types)
# nor compiled or loaded on its own (a cached entry costs ~3 ms to load at every start).
inlined = numba.njit(inline="always", cache=True)


@dataclass(frozen=True)
class Field:
    name: str
    offset: int
    size: int
    unit: str
    doc: str
    columns: tuple[str, ...] = ()   # per-element names (output row); default name_0.. or name

    @property
    def slice(self) -> slice:
        return slice(self.offset, self.offset + self.size)


class Layout:
    """Consecutive named fields in a flat float64 vector. ``add`` declares a field and returns
    its offset (the module constant the kernels use). ``start`` places the first field past
    the start of the vector, for a layout that overlays another's tail (the sample row's values,
    which each kind of sample reads its own way); ``size`` is the offset past the last field."""

    def __init__(self, title: str, start: int = 0):
        self.title = title
        self.start = self.size = start
        self.fields: dict[str, Field] = {}

    def add(self, name: str, size: int = 1, unit: str = "", doc: str = "", columns: tuple[str, ...] = ()) -> int:
        if name in self.fields:
            raise ValueError(f"{self.title}: field {name!r} declared twice")
        if columns and len(columns) != size:
            raise ValueError(f"{self.title}: {name!r} has {size} elements but {len(columns)} column names")
        f = Field(name, self.size, size, unit, doc, tuple(columns))
        self.fields[name] = f
        self.size += size
        return f.offset

    def __getitem__(self, name: str) -> Field:
        return self.fields[name]

    def slice(self, name: str) -> slice:
        return self.fields[name].slice

    def columns(self) -> list[str]:
        """One name per element, in order."""
        out = []
        for f in self.fields.values():
            if f.columns:
                out += f.columns
            elif f.size == 1:
                out.append(f.name)
            else:
                out += [f"{f.name}_{i}" for i in range(f.size)]
        return out

    def units(self) -> list[str]:
        """The unit of each element, in order."""
        return [f.unit for f in self.fields.values() for _ in range(f.size)]


# ---------------------------------------------------------------- nominal state
NOMINAL = Layout("nominal state")
# The 14 of the paper's state [3.1] (ekf/state.py), then the filter's additions (ekf/filter.py).
NOM_VELOCITY = NOMINAL.add("velocity", 3, "m/s", "v: velocity of the centre of mass, {B}")
NOM_RATE = NOMINAL.add("rate", 3, "rad/s", "w: angular velocity, {B}")
NOM_POSITION = NOMINAL.add("position", 3, "m", "r: position of the centre of mass, NED")
NOM_QUATERNION = NOMINAL.add("quaternion", 4, "", "q: attitude wxyz, {B} to NED")
NOM_TEMPERATURE = NOMINAL.add("temperature", 1, "degC", "T: sensor package temperature")
VEHICLE_STATE_SIZE = NOMINAL.size   # the paper's x: what the models take
NOM_GYRO_BIAS = NOMINAL.add("gyro_bias", 3, "rad/s", "b_g")
NOM_ACCEL_BIAS = NOMINAL.add("accel_bias", 3, "m/s^2", "b_a")
NOM_ACCEL_ERROR = NOMINAL.add("model_accel_error", 3, "m/s^2", "d: the model's linear acceleration error, {B}")
NOM_MAG_BIAS = NOMINAL.add("mag_bias", 3, "uT", "b_m: residual hard iron, {B}")
NOM_ANGULAR_ERROR = NOMINAL.add("model_angular_error", 3, "rad/s^2", "d_w: the model's angular acceleration error")
NOM_THRUST_GAIN = NOMINAL.add("thrust_gain", 5, "", "g_1..5: relative static-thrust errors")
NOM_DEPTH_ZERO = NOMINAL.add("depth_zero", 1, "m", "z_0: the depth reading's zero offset")
NOM_SOFT_IRON = NOMINAL.add("soft_iron", 6, "", "e_si: residual soft iron E (xx, yy, zz, xy, xz, yz)")
NOM_TILT_ZERO = NOMINAL.add("tilt_zero", 2, "rad", "z_tilt: the inclinometer's zero (pitch, roll)")
NOM_SURGE_INERTIA = NOMINAL.add("surge_inertia", 1, "", "k_u: relative error of the surge inertia m + X_udot")
NOM_SIZE = NOMINAL.size

# ---------------------------------------------------------------- error state
# q's four numbers are a rotation vector dtheta in {B} here (q = q_hat (x) exp(dtheta)); the
# rest are the nominal fields one for one. P is over this layout.
ERROR = Layout("error state")
ERR_VELOCITY = ERROR.add("velocity", 3, "m/s", "dv")
ERR_RATE = ERROR.add("rate", 3, "rad/s", "dw")
ERR_POSITION = ERROR.add("position", 3, "m", "dr")
ERR_ATTITUDE = ERROR.add("attitude", 3, "rad", "dtheta: rotation vector in {B}")
ERR_TEMPERATURE = ERROR.add("temperature", 1, "degC", "dT")
ERR_GYRO_BIAS = ERROR.add("gyro_bias", 3, "rad/s", "db_g")
ERR_ACCEL_BIAS = ERROR.add("accel_bias", 3, "m/s^2", "db_a")
ERR_ACCEL_ERROR = ERROR.add("model_accel_error", 3, "m/s^2", "dd")
ERR_MAG_BIAS = ERROR.add("mag_bias", 3, "uT", "db_m")
ERR_ANGULAR_ERROR = ERROR.add("model_angular_error", 3, "rad/s^2", "dd_w")
ERR_THRUST_GAIN = ERROR.add("thrust_gain", 5, "", "dg")
ERR_DEPTH_ZERO = ERROR.add("depth_zero", 1, "m", "dz_0")
ERR_SOFT_IRON = ERROR.add("soft_iron", 6, "", "de_si")
ERR_TILT_ZERO = ERROR.add("tilt_zero", 2, "rad", "dz_tilt")
ERR_SURGE_INERTIA = ERROR.add("surge_inertia", 1, "", "dk_u")
ERR_SIZE = ERROR.size
ERR_DYNAMIC = ERR_TEMPERATURE   # error states whose rows of F are not diagonal (v, w, r, theta)
IMU_ROWS = 7                    # gyro (3), accelerometer (3), temperature: the largest measurement
assert NOMINAL.columns()[VEHICLE_STATE_SIZE:] == ERROR.columns()[ERR_GYRO_BIAS:]   # inject's 1:1 tail

# ---------------------------------------------------------------- parameter vector
PARAMS = Layout("parameters")
# Vehicle model (ekf/dynamics.py VehicleModel, docs/models.md 2), matrices row major.
PAR_GRAVITY = PARAMS.add("gravity", 1, "m/s^2", "g")
PAR_MASS = PARAMS.add("mass_matrix", 36, "kg, kg m, kg m^2", "M = M_RB + M_A [3.3]")
PAR_MASS_INV = PARAMS.add("mass_matrix_inverse", 36, "", "M^-1")
PAR_MASS_INV_THRUST = PARAMS.add("mass_inverse_thrust_map", 30, "", "M^-1 B_thr, 6x5")
PAR_THRUST_MAP = PARAMS.add("thrust_map", 30, "m", "B_thr, 6x5: tau_thr = B_thr F (ICD 1)")
PAR_DRAG_QUADRATIC = PARAMS.add("drag_quadratic", 36, "", "D: D(nu) nu = Diag(|nu|) D nu [3.4]")
PAR_DRAG_LINEAR = PARAMS.add("drag_linear", 6, "", "D_lin (diagonal)")
PAR_NET_WEIGHT = PARAMS.add("net_weight", 1, "N", "m g - rho g V")
PAR_BUOYANCY = PARAMS.add("buoyancy", 1, "N", "rho g V")
PAR_BUOYANCY_CENTRE = PARAMS.add("buoyancy_centre", 3, "m", "r_b")
PAR_RESTORING_MAP = PARAMS.add("restoring_map", 18, "N, N m", "g(q) = G_k k, k = R^T e_z [3.5, 3.6], 6x3")
PAR_NUDOT_Q_MAP = PARAMS.add("nu_dot_q_map", 96, "", "d nu_dot/dq = (map q) as 6x4; the map is 24x4")
# Sensor models (ekf/sensors.py SensorModels, docs/models.md 3).
PAR_ACCEL_SENSITIVITY = PARAMS.add("accel_sensitivity", 9, "", "S_a [4.1]")
PAR_ACCEL_TEMP_COEFF = PARAMS.add("accel_temp_coeff", 3, "m/s^2/degC", "k_a")
PAR_ACCEL_BIAS = PARAMS.add("accel_bias", 3, "m/s^2", "b_a (calibration)")
PAR_ACCEL_LEVER_ARM = PARAMS.add("accel_lever_arm", 3, "m", "r_a: MotionPak position")
PAR_DEPTH_POSITION = PARAMS.add("depth_position", 3, "m", "r_d: depth transducer position")
PAR_DEPTH_BIAS = PARAMS.add("depth_bias", 1, "m", "b_d")
PAR_TCM2_POSITION = PARAMS.add("tcm2_position", 3, "m", "r_c: TCM2 position")
PAR_TCM2_ROTATION = PARAMS.add("tcm2_rotation", 9, "", "R_BC: TCM2 module axes to {B}")
PAR_SITE_FIELD = PARAMS.add("site_field", 3, "uT", "B_I: site field, NED")
PAR_SOFT_IRON = PARAMS.add("soft_iron", 9, "", "soft iron (3x3, calibration)")
PAR_HARD_IRON = PARAMS.add("hard_iron", 3, "uT", "hard iron (calibration)")
# Filter (ekf/filter.py KambaraEKF): noises, time constants, gates.
PAR_NOISE_MODEL_MODE = PARAMS.add("noise_model_mode", ERR_SIZE, "per s", "continuous process-noise diagonal, model mode")
PAR_NOISE_KINEMATIC_MODE = PARAMS.add("noise_kinematic_mode", ERR_SIZE, "per s", "the same, kinematic mode")
PAR_GYRO_NOISE = PARAMS.add("gyro_noise", 1, "rad^2/s", "gyro white-noise density^2")
PAR_ACCEL_NOISE = PARAMS.add("accel_noise", 1, "m^2/s^3", "accelerometer white-noise density^2")
PAR_CLIPPED_RATE_VAR = PARAMS.add("clipped_rate_var", 1, "rad^2/s^2", "clipped-rate variance")
PAR_CLIPPED_RATE_EXCESS = PARAMS.add("clipped_rate_excess", 1, "rad/s", "expected rate beyond a clipped gyro axis's bound")
PAR_GYRO_SCALE_VAR = PARAMS.add("gyro_scale_var", 1, "", "gyro scale sd^2 (rate-proportional attitude noise)")
PAR_ACCEL_TURN_VAR = PARAMS.add("accel_turn_var", 1, "m^2/s^4", "(accelerometer scale/misalignment sd g)^2")
PAR_GYRO_SAMPLE_VAR = PARAMS.add("gyro_sample_var", 1, "rad^2/s^2", "kinematic mode: w's white part over one sample")
PAR_ACCEL_ERROR_TAU = PARAMS.add("accel_error_tau", 1, "s", "d's correlation time")
PAR_ANGULAR_ERROR_TAU = PARAMS.add("angular_error_tau", 1, "s", "d_w's correlation time")
PAR_ACCEL_ERROR_FLOOR_VAR = PARAMS.add("accel_error_floor_var", 1, "m^2/s^4", "d's floor variance")
PAR_ANGULAR_ERROR_FLOOR_VAR = PARAMS.add("angular_error_floor_var", 1, "rad^2/s^4", "d_w's floor variance")
PAR_MODEL_RELATIVE_ERROR = PARAMS.add("model_relative_error", 1, "", "force-scaled spread of d, d_w")
PAR_JACOBIAN_EVERY = PARAMS.add("jacobian_every", 1, "steps", "re-linearise the model every this many steps")
PAR_THRUSTER_TAU = PARAMS.add("thruster_tau", 1, "s", "thruster time constant")
PAR_IMU_VAR = PARAMS.add("imu_var", IMU_ROWS, "", "R of one conversion (gyro, accelerometer, temperature)")
PAR_TEMPERATURE_VAR = PARAMS.add("temperature_var", 1, "degC^2", "kinematic mode's scalar temperature update")
PAR_DEPTH_VAR = PARAMS.add("depth_var", 1, "m^2", "depth reading variance")
PAR_MAG_VAR = PARAMS.add("mag_var", 1, "uT^2", "magnetometer variance per axis")
PAR_TILT_VAR = PARAMS.add("tilt_var", 1, "rad^2", "inclinometer variance per angle")
PAR_IMU_GATE_SCALE = PARAMS.add("imu_gate_scale", 1, "", "the IMU update's gate is this times the chi-square gate")
PAR_GRAVITY_REF_SD = PARAMS.add("gravity_ref_sd", 1, "m/s^2", "kinematic mode: the gravity reference's sd floor")
PAR_GRAVITY_REF_GAIN = PARAMS.add("gravity_ref_gain", 1, "", "its sd grows by this times the non-gravity acceleration")
PAR_GATE = PARAMS.add("gate", IMU_ROWS, "", "chi2.ppf(gate_probability, m), m = 1..7")
PAR_SIZE = PARAMS.size


def site_field(par: np.ndarray) -> np.ndarray:
    """The site field B_I (NED, uT) the magnetometer model uses: a copy."""
    return par[PARAMS.slice("site_field")].copy()


def set_site_field(par: np.ndarray, field_ned_ut) -> None:
    """Replace the site field B_I (NED, uT, declination included) in ``par``."""
    par[PARAMS.slice("site_field")] = np.asarray(field_ned_ut, dtype=float)


# ---------------------------------------------------------------- carried between calls
CARRY = Layout("model-mode state between steps")
CARRY_FORCE = CARRY.add("force", 5, "N", "thruster forces after the first-order lag")
CARRY_NUDOT = CARRY.add("nu_dot", 6, "m/s^2, rad/s^2", "dnu/dt of the process model at the current state")
CARRY_THRUST_GAIN_ROWS = CARRY.add("thrust_gain_rows", 30, "", "d nu_dot / d g_i at the current thrust, 5 rows of 6")
CARRY_SURGE_INERTIA_COLUMN = CARRY.add("surge_inertia_column", 6, "m/s^2, rad/s^2", "c = d nu_dot / d k_u at the current state")
CARRY_JAC_NU = CARRY.add("jacobian_nu", 36, "", "cached d nu_dot / d nu (6x6)")
CARRY_JAC_Q = CARRY.add("jacobian_q", 24, "", "cached d nu_dot / d q (6x4)")
CARRY_ACCEL_ERROR_VAR = CARRY.add("accel_error_var", 3, "m^2/s^4", "d's variance per axis (force-scaled)")
CARRY_ANGULAR_ERROR_VAR = CARRY.add("angular_error_var", 3, "rad^2/s^4", "d_w's variance per axis")
CARRY_JAC_AGE = CARRY.add("jacobian_age", 1, "steps", "since the last re-linearisation; inf: none yet")
CARRY_CLIP_RUN = CARRY.add("clip_run", 3, "steps", "kinematic steps in a row each gyro axis has been clipped")
CARRY_LAST_ROWS = CARRY.add("last_rows", 1, "", "rows of the last update (0: none yet), for filterpy's y, S, K")
CARRY_LAST_FUSED = CARRY.add("last_fused", 1, "", "and whether it was fused (0/1)")
CARRY_SIZE = CARRY.size

# ---------------------------------------------------------------- work array
WORK = Layout("work array")
WORK_FP = WORK.add("transition_times_covariance", ERR_DYNAMIC * ERR_SIZE, "", "F_a P, the predict's non-diagonal rows")
WORK_H = WORK.add("h", IMU_ROWS * ERR_SIZE, "", "H (m x ERR_SIZE)")
WORK_Y = WORK.add("y", IMU_ROWS, "", "innovation y")
WORK_R = WORK.add("r", IMU_ROWS, "", "diagonal of R")
WORK_S = WORK.add("s", IMU_ROWS * IMU_ROWS, "", "S = H P H^T + R (m x m)")
WORK_L = WORK.add("l", IMU_ROWS * IMU_ROWS, "", "its Cholesky factor, S = L L^T (lower)")
WORK_Z = WORK.add("z", IMU_ROWS, "", "L^-1 y (nis = |L^-1 y|^2)")
WORK_W = WORK.add("w", IMU_ROWS * ERR_SIZE, "", "H P, then L^-1 H P: K = W^T L^-1, K S K^T = W^T W")
WORK_DX = WORK.add("dx", ERR_SIZE, "", "the error-state correction K y")
WORK_HX = WORK.add("h_x", 3 * VEHICLE_STATE_SIZE, "", "a sensor model's d h / d x (rows x 14)")
WORK_HN = WORK.add("h_nudot", 3 * 6, "", "its d h / d nu_dot")
WORK_H14 = WORK.add("h_chained", 3 * VEHICLE_STATE_SIZE, "", "chained / 14-state Jacobian")
WORK_PREDICTED = WORK.add("predicted", 3, "", "the model's predicted reading")
WORK_SIZE = WORK.size

# ---------------------------------------------------------------- one buffer for Python
# A call from Python costs ~0.05 us per array argument and runs several times a conversion,
# so KambaraEKF keeps its arrays as views of one buffer and calls the *_mem entries.
MEM = Layout("filter buffer")
MEM_NOMINAL = MEM.add("nominal", NOM_SIZE)
MEM_COVARIANCE = MEM.add("covariance", ERR_SIZE * ERR_SIZE)
MEM_TRANSITION = MEM.add("transition", ERR_SIZE * ERR_SIZE)
MEM_A_MODEL = MEM.add("a_model", ERR_SIZE * ERR_SIZE)
MEM_A_KINEMATIC = MEM.add("a_kinematic", ERR_SIZE * ERR_SIZE)
MEM_CARRY = MEM.add("carry", CARRY_SIZE)
MEM_WORK = MEM.add("work", WORK_SIZE)
MEM_SIZE = MEM.size


@jit
def unpack(mem):
    """(xn, P, F, A_model, A_kin, carry, work): the views of the buffer (MEM layout)."""
    n2 = ERR_SIZE * ERR_SIZE
    return (mem[MEM_NOMINAL:MEM_NOMINAL + NOM_SIZE], mem[MEM_COVARIANCE:MEM_COVARIANCE + n2].reshape((ERR_SIZE, ERR_SIZE)),
            mem[MEM_TRANSITION:MEM_TRANSITION + n2].reshape((ERR_SIZE, ERR_SIZE)),
            mem[MEM_A_MODEL:MEM_A_MODEL + n2].reshape((ERR_SIZE, ERR_SIZE)),
            mem[MEM_A_KINEMATIC:MEM_A_KINEMATIC + n2].reshape((ERR_SIZE, ERR_SIZE)),
            mem[MEM_CARRY:MEM_CARRY + CARRY_SIZE], mem[MEM_WORK:MEM_WORK + WORK_SIZE])


# ---------------------------------------------------------------- a sample as a row
# The sample loop's input (ekf/sample_loop.py): one row per driver sample, built by
# tools/replay.py rows_from_decoder from the CAN decoder's arrays and by ekf/estimator.py from
# sample objects. The values start at SAMPLE_VALUES; each kind's layout names its own.
SAMPLE = Layout("sample row")
SAMPLE_T = SAMPLE.add("t", 1, "s", "sensor time")
SAMPLE_KIND = SAMPLE.add("kind", 1, "", "KIND_* below: the release order of simultaneous samples")
SAMPLE_FLAGS = SAMPLE.add("flags", 1, "", "bits: a conversion's ekf/conversion.py CONV_*, a depth reading's "
                          "DEPTH_*, a thrust command's THRUST_ON")
SAMPLE_REF = SAMPLE.add("ref", 1, "", "TCM2: the key of the sample object Python keeps aside")
IMU_SAMPLE = Layout("a MotionPak conversion's values", start=SAMPLE.size)
SAMPLE_GYRO = IMU_SAMPLE.add("gyro", 3, "rad/s", "angular rate, {B}")
SAMPLE_SPECIFIC_FORCE = IMU_SAMPLE.add("specific_force", 3, "m/s^2", "specific force, {B}")
SAMPLE_TEMPERATURE = IMU_SAMPLE.add("temperature", 1, "degC", "sensor package temperature")
DEPTH_SAMPLE = Layout("a depth reading's values", start=SAMPLE.size)
SAMPLE_DEPTH = DEPTH_SAMPLE.add("depth", 1, "m", "transducer depth below the surface zero, bias removed")
THRUST_SAMPLE = Layout("a THRUST_CMD's values", start=SAMPLE.size)
SAMPLE_FORCE = THRUST_SAMPLE.add("force", 5, "N", "static thrust per thruster (0: disabled or stopped)")
TCM2_SAMPLE = Layout("a TCM2 word's values", start=SAMPLE.size)
SAMPLE_FIELD = TCM2_SAMPLE.add("field", 3, "uT", "magnetometer, {B} (TCM2_FIELD set)")
SAMPLE_PITCH = TCM2_SAMPLE.add("pitch", 1, "rad", "the module's pitch (TCM2_TILT set)")
SAMPLE_ROLL = TCM2_SAMPLE.add("roll", 1, "rad", "the module's roll (TCM2_TILT set)")
SAMPLE_VALUES = SAMPLE.add("values", max(k.size for k in (IMU_SAMPLE, DEPTH_SAMPLE, THRUST_SAMPLE, TCM2_SAMPLE))
                           - SAMPLE.size,
                           "", "the kind's values, as its layout above says")
SAMPLE_WIDTH = SAMPLE.size
# The kinds, in release order of simultaneous samples: thrust first (it is an input), then
# the conversion, the depth, the TCM2 (its sample object kept aside too, by SAMPLE_REF).
KIND_THRUST, KIND_IMU, KIND_DEPTH, KIND_TCM2 = range(4)
DEPTH_VALID, DEPTH_CLIPPED = 1, 2   # a depth reading's flags
THRUST_ON = 1                       # a thrust command's flag: enabled and not emergency-stopped
TCM2_FIELD, TCM2_TILT = 1, 2        # a TCM2 word's flags: a valid field (all three axes); valid pitch and roll

# ---------------------------------------------------------------- the estimator's output row
# One row per MotionPak conversion (ekf/conversion.py row_values), SI, as the VehicleState
# message carries it: the replay's CSV converts the "rad" fields to degrees at its edge.
ROW = Layout("state row")
ROW_T = ROW.add("t", 1, "s", "sensor time", ("t",))
ROW_POSITION = ROW.add("position", 3, "m", "r, NED", ("x", "y", "z"))
ROW_QUATERNION = ROW.add("quaternion", 4, "", "q wxyz", ("qw", "qx", "qy", "qz"))
ROW_EULER = ROW.add("euler", 3, "rad", "Z-Y-X roll, pitch, yaw; yaw in (-pi, pi] (0..360 in degrees)",
                    ("roll", "pitch", "yaw"))
ROW_VELOCITY = ROW.add("velocity", 3, "m/s", "v, {B}", ("u", "v", "w"))
ROW_RATE = ROW.add("rate", 3, "rad/s", "w, {B}", ("p", "q", "r"))
ROW_TEMPERATURE = ROW.add("temperature", 1, "degC", "T", ("temp_c",))
ROW_SD_POSITION = ROW.add("sd_position", 3, "m", "sd of r (with the consider terms)", ("sd_x", "sd_y", "sd_z"))
ROW_SD_EULER = ROW.add("sd_euler", 3, "rad", "sd of roll, pitch, yaw", ("sd_roll", "sd_pitch", "sd_yaw"))
ROW_SD_VELOCITY = ROW.add("sd_velocity", 3, "m/s", "sd of v", ("sd_u", "sd_v", "sd_w"))
ROW_SIZE = ROW.size
ROW_YAW = ROW_EULER + 2
ROW_ANGLE_COLUMNS = np.array([i for i, u in enumerate(ROW.units()) if u == "rad"], dtype=np.int64)


def row_columns_in_degrees() -> list[str]:
    """The row's column names with the angles in degrees ("<name>_deg"): the replay CSV's
    header."""
    return [c + "_deg" if u == "rad" else c for c, u in zip(ROW.columns(), ROW.units())]


def row_in_degrees(values) -> np.ndarray:
    """A copy of one row or a block of rows (ROW, SI) with the angles ("rad" fields) in
    degrees and yaw in 0..360: the units of the replay's CSV, the edge that speaks degrees."""
    out = np.array(values, dtype=float)
    out[..., ROW_ANGLE_COLUMNS] *= DEG_PER_RAD
    with np.errstate(invalid="ignore"):   # a non-finite yaw stays NaN, as Python's % leaves it
        out[..., ROW_YAW] %= 360.0
    return out


def row_from_degrees(values) -> np.ndarray:
    """The inverse of row_in_degrees: rows read back from the replay's CSV, in SI (yaw stays
    in 0..2 pi)."""
    out = np.array(values, dtype=float)
    out[..., ROW_ANGLE_COLUMNS] /= DEG_PER_RAD
    return out
