"""The simulator's arm-rig scenario: the paper's section 5 test rig (docs/models.md section 4).

A sensor plate carried by an arm through a 2 m^3 workspace (a 1.26 m cube) with large,
smooth rotations (roll to +/-130 deg, pitch through +/-90 deg, yaw all round), the arm
reporting its pose at 1.1 kHz with 0.5 mm position quantisation (poses.csv), the MotionPak
through ADC1 at 100 Hz (can.log) and the TCM2 at 10 Hz (tcm2.log). The unit's sensor
errors are known and written out (arm_rig.json): biases and full sensitivity matrices
larger than the vehicle's own perturbation (a unit straight off the shelf), a temperature
ramp so that the temperature coefficient can be fitted, and the MotionPak's lever arm from
the plate origin.

The motion is analytic (sums of sinusoids in position and in Z-Y-X Euler angles), so the
truth has exact derivatives: w from the Euler rates, dw/dt by a central difference of
that analytic w (h = 1 us, error ~1e-10), the plate's acceleration analytically. The plate
origin plays the vehicle's centre of mass in the state x = [v, w, r, q, T], with
nu_dot = [R^T a_W - w x v, dw/dt], and the simulator's sensor error model (tools/sim/sensors.py:
noise, bias drift, ADC counts) and frame encoders (tools/emulators/frames.py) make the
captures, with the truth configuration's calibration = this rig's unit.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gateway.contract import icd
from gateway.contract.config import Config, load_config
from tools.calibration.kinematics import euler_from_quats, quats_from_euler, to_body
from tools.emulators.frames import AdcConversion, encode_conversion, encode_heartbeat, tcm2_end_of_line_s, tcm2_line
from tools.sim.sensors import MotionPakAdc, Tcm2Module
from tools.sim.truth import SensorExtras, TruthParams

POSE_RATE_HZ = 1100.0
POSITION_TICK_M = 0.0005          # the paper's WAM: 0.5 mm per encoder tick
WORKSPACE_SIDE_M = 2.0 ** (1 / 3)  # 2 m^3
CENTRE_W_M = (0.8, 0.0, -1.2)     # workspace centre in the arm's world frame (Z down: above the base)
T_START_S = 1_700_000_000.0       # the captures' epoch, as tools/sim/run.py (T0_S)
SENSOR_PHASE_S = 0.00037          # MotionPak conversions are not on the arm's clock ticks
RAMP_C = 6.0                      # temperature ramp over the run (fits the temperature coefficient)
RIG_LEVER_ARM_M = (0.12, -0.07, 0.09)  # MotionPak from the plate origin, plate frame


@dataclass(frozen=True)
class RigErrors:
    """Half-widths of the unit's errors drawn for the rig (uniform)."""
    scale: float = 0.03                 # 3 % of scale
    misalignment: float = 0.015         # ~0.9 deg
    accel_bias_m_s2: float = 0.3        # ~30 mg
    gyro_bias_rad_s: float = 0.02       # ~1 deg/s
    accel_temp_coeff_m_s2_per_c: float = 0.005
    gyro_temp_coeff_rad_s_per_c: float = 2e-4


@dataclass
class Motion:
    """Sums of sinusoids: position (m, {W}) and Euler angles (rad); amplitudes, rad/s, phases."""
    pos: list = field(default_factory=list)     # per axis [(A, omega, phi), ...]
    eul: list = field(default_factory=list)     # roll, pitch, yaw
    pos_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    eul_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def _eval(terms, offset, t, k):
        out = np.zeros((len(t), 3)) + (offset if k == 0 else 0.0)
        for i, axis in enumerate(terms):
            for A, w, phi in axis:
                ph = w * t + phi
                out[:, i] += A * w ** k * (np.sin, np.cos, lambda x: -np.sin(x), lambda x: -np.cos(x))[k % 4](ph)
        return out

    def position(self, t, k=0):
        return self._eval(self.pos, self.pos_offset, np.atleast_1d(t), k)

    def euler(self, t, k=0):
        return self._eval(self.eul, self.eul_offset, np.atleast_1d(t), k)

    def rate_body(self, t):
        """w in {B} from the Z-Y-X Euler rates (smooth everywhere, pitch +/-90 included)."""
        e, de = self.euler(t), self.euler(t, 1)
        r, p = e[:, 0], e[:, 1]
        dr, dp, dy = de[:, 0], de[:, 1], de[:, 2]
        return np.column_stack([dr - dy * np.sin(p),
                                dp * np.cos(r) + dy * np.sin(r) * np.cos(p),
                                -dp * np.sin(r) + dy * np.cos(r) * np.cos(p)])

    def rate_dot_body(self, t, h=1e-6):
        return (self.rate_body(np.asarray(t) + h) - self.rate_body(np.asarray(t) - h)) / (2 * h)

    def quat(self, t):
        return quats_from_euler(self.euler(t))


def make_motion(rng: np.random.Generator, duration_s: float) -> Motion:
    """A hand-guided-looking path: slow, large, all axes excited, within the workspace."""
    half = 0.5 * WORKSPACE_SIDE_M * 0.92
    pos = []
    for _ in range(3):
        amps = rng.uniform(0.5, 1.0, 3)
        amps *= half / amps.sum()
        pos.append([(a, 2 * math.pi * rng.uniform(0.04, 0.25), rng.uniform(0, 2 * math.pi)) for a in amps])
    # Angles: roll to ~130 deg, pitch to ~100 deg (through +/-90), yaw to ~180 deg.
    # One dominant term per angle (the small second one cannot cancel it): pitch passes
    # +/-90 deg within one period of its main term (< 25 s).
    eul = []
    for amps, (f_lo, f_hi) in (((1.7, 0.6), (0.05, 0.15)), ((1.65, 0.1), (0.04, 0.12)), ((2.6, 0.5), (0.03, 0.08))):
        eul.append([(ai, 2 * math.pi * rng.uniform(f_lo, f_hi), rng.uniform(0, 2 * math.pi)) for ai in amps])
    m = Motion(pos=pos, eul=eul, pos_offset=np.array(CENTRE_W_M))
    # Keep the gyro within its rated +/-100 deg/s: slow the whole motion down if needed.
    t = np.linspace(0.0, duration_s, int(duration_s * 50) + 2)
    peak = np.abs(m.rate_body(t)).max()
    limit = math.radians(80.0)
    if peak > limit:
        k = limit / peak
        m = Motion(pos=[[(A, w * k, p) for A, w, p in ax] for ax in pos],
                   eul=[[(A, w * k, p) for A, w, p in ax] for ax in eul], pos_offset=m.pos_offset)
    return m


def rig_truth(cfg: Config, rng: np.random.Generator, errors: RigErrors = RigErrors(),
              lever_arm_m=RIG_LEVER_ARM_M) -> TruthParams:
    """The rig's unit: known S, k, b about identity/zero, the lever arm from the plate origin."""
    def u(half, size):
        return rng.uniform(-1.0, 1.0, size) * half

    def sens():
        return np.eye(3) + np.diag(u(errors.scale, 3)) + (1.0 - np.eye(3)) * u(errors.misalignment, (3, 3))

    cal = dataclasses.replace(
        cfg.calibration, accel_sensitivity=sens(), accel_bias_m_s2=u(errors.accel_bias_m_s2, 3),
        accel_temp_coeff_m_s2_per_c=u(errors.accel_temp_coeff_m_s2_per_c, 3), gyro_sensitivity=sens(),
        gyro_bias_rad_s=u(errors.gyro_bias_rad_s, 3), gyro_temp_coeff_rad_s_per_c=u(errors.gyro_temp_coeff_rad_s_per_c, 3))
    mp, tc = cfg.sensors.motionpak, cfg.sensors.tcm2
    r = np.asarray(lever_arm_m, float)
    # The TCM2 sits on the plate where it sits relative to the MotionPak on the vehicle.
    sensors = dataclasses.replace(
        cfg.sensors, motionpak=dataclasses.replace(mp, lever_arm_m=r),
        tcm2=dataclasses.replace(tc, position_m=r + (np.asarray(tc.position_m) - np.asarray(mp.lever_arm_m))))
    extras = SensorExtras(depth_zero_offset_pa=0.0, excitation_v=cfg.icd.vref_nominal_v, vref_v=cfg.icd.vref_nominal_v)
    return TruthParams(cfg.replace(calibration=cal, sensors=sensors), np.ones(len(cfg.thrusters.unit)), extras)


@dataclass
class ArmRigOutput:
    events: list                  # ("can", t_receive, can.Message) / ("tcm2", t_end_of_line, Tcm2Reading, text)
    poses: np.ndarray             # N x 7: t, x, y, z, roll_deg, pitch_deg, yaw_deg
    truth: np.ndarray             # M x 14 (ICD truth CSV columns) at the MotionPak times
    truth_params: TruthParams
    motion: Motion
    faults: list = field(default_factory=list)
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        cal = self.truth_params.cfg.calibration
        mp = self.truth_params.cfg.sensors.motionpak
        return {
            "scenario": "arm_rig", "convention": "reading = S true + k T + b (docs/models.md section 3)",
            "accel_sensitivity": np.asarray(cal.accel_sensitivity).tolist(),
            "accel_bias_m_s2": np.asarray(cal.accel_bias_m_s2).tolist(),
            "accel_temp_coeff_m_s2_per_c": np.asarray(cal.accel_temp_coeff_m_s2_per_c).tolist(),
            "gyro_sensitivity": np.asarray(cal.gyro_sensitivity).tolist(),
            "gyro_bias_rad_s": np.asarray(cal.gyro_bias_rad_s).tolist(),
            "gyro_temp_coeff_rad_s_per_c": np.asarray(cal.gyro_temp_coeff_rad_s_per_c).tolist(),
            "lever_arm_m": np.asarray(mp.lever_arm_m).tolist(),
            "tcm2_position_on_plate_m": np.asarray(self.truth_params.cfg.sensors.tcm2.position_m).tolist(),
            **self.info,
        }


def simulate(cfg: Config | None = None, seed: int = 0, duration_s: float = 120.0,
             errors: RigErrors = RigErrors(), lever_arm_m=RIG_LEVER_ARM_M, temperature_ramp_c: float = RAMP_C,
             tcm2: bool = True, t0_s: float = T_START_S, truth_rate_hz: float | None = None) -> ArmRigOutput:
    """The rig run: events (CAN, TCM2), the arm's poses, truth rows (at ``truth_rate_hz``, by
    default at the MotionPak's conversions) and the unit's known errors."""
    cfg = cfg or load_config()
    if not duration_s > 1.0:
        raise ValueError(f"arm_rig: duration {duration_s} s is too short")
    ss = np.random.SeedSequence([seed, 0xA4A])
    r_motion, r_unit, r_adc, r_tcm = (np.random.default_rng(s) for s in ss.spawn(4))
    motion = make_motion(r_motion, duration_s)
    truth = rig_truth(cfg, r_unit, errors, lever_arm_m)
    t0, t1 = t0_s, t0_s + duration_s
    T0_c = 20.0

    def temperature(t):
        return T0_c + temperature_ramp_c * (np.asarray(t) - t0) / duration_s

    def state(t):
        """x (N x 14) and nu_dot (N x 6) of the plate origin at times t."""
        t = np.atleast_1d(np.asarray(t, float)) - t0
        q = motion.quat(t)
        v = to_body(q, motion.position(t, 1))
        w = motion.rate_body(t)
        nu_dot = np.column_stack([to_body(q, motion.position(t, 2)) - np.cross(w, v), motion.rate_dot_body(t)])
        x = np.column_stack([v, w, motion.position(t), q, temperature(t + t0)])
        return x, nu_dot

    # Arm poses at 1.1 kHz, position quantised to the encoder tick.
    tp = t0 + np.arange(int(duration_s * POSE_RATE_HZ) + 1) / POSE_RATE_HZ
    pos = np.round(motion.position(tp - t0) / POSITION_TICK_M) * POSITION_TICK_M
    eul = np.degrees(euler_from_quats(motion.quat(tp - t0)))
    poses = np.column_stack([tp, pos, eul])

    events = []
    mp = cfg.sensors.motionpak
    adc = MotionPakAdc(cfg, truth, r_adc)
    ts = t0 + SENSOR_PHASE_S + np.arange(int((duration_s - SENSOR_PHASE_S) * mp.rate_hz) + 1) / mp.rate_hz
    X, ND = state(ts)
    events.append(("can", ts[0] - 0.05, encode_heartbeat(ts[0] - 0.05, icd.NMT_BOOT_UP)))
    next_hb = ts[0] + 0.005
    for k, t in enumerate(ts):
        while next_hb <= t:
            events.append(("can", next_hb, encode_heartbeat(next_hb, icd.NMT_OPERATIONAL)))
            next_hb += 1.0
        conv: AdcConversion = adc.sample(float(t), k % icd.SEQ_MODULO, X[k], ND[k], first=(k == 0))
        for msg in encode_conversion(conv, mp.latency_s):
            events.append(("can", msg.timestamp, msg))
    if tcm2:
        tc = cfg.sensors.tcm2
        mod = Tcm2Module(truth.cfg, truth, r_tcm)
        tt = t0 + 0.013 + np.arange(int((duration_s - 0.013) * tc.rate_hz) + 1) / tc.rate_hz
        Xt, NDt = state(tt)
        for k, t in enumerate(tt):
            reading = mod.sample(float(t), Xt[k], NDt[k])
            line = tcm2_line(reading)
            t_end = tcm2_end_of_line_s(reading, line) + tc.module_delay_s
            if t_end <= t1:
                events.append(("tcm2", t_end, reading, line))
    events.sort(key=lambda e: e[1])
    if truth_rate_hz:
        tt = t0 + np.arange(int(duration_s * truth_rate_hz) + 1) / truth_rate_hz
        Xr, _ = state(tt)
    else:
        tt, Xr = ts, X
    truth_rows = np.column_stack([tt, Xr[:, 6:9], Xr[:, 9:13], Xr[:, 0:3], Xr[:, 3:6]])
    w_all = motion.rate_body(ts - t0)
    info = {"duration_s": duration_s, "seed": seed, "pose_rate_hz": POSE_RATE_HZ,
            "position_tick_m": POSITION_TICK_M, "workspace_m": [float(np.ptp(pos[:, i])) for i in range(3)],
            "temperature_c": [float(temperature(t0)), float(temperature(t1))],
            "peak_rate_deg_s": float(np.degrees(np.abs(w_all).max())),
            "pitch_range_deg": [float(eul[:, 1].min()), float(eul[:, 1].max())]}
    return ArmRigOutput(events=events, poses=poses, truth=truth_rows, truth_params=truth, motion=motion, info=info)


def write_poses(path, poses: np.ndarray) -> int:
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write("t,x,y,z,roll_deg,pitch_deg,yaw_deg\n")
        for r in poses:
            f.write(f"{r[0]:.6f},{r[1]:.4f},{r[2]:.4f},{r[3]:.4f},{r[4]:.6f},{r[5]:.6f},{r[6]:.6f}\n")
    return len(poses)


def write_outputs(out: ArmRigOutput, out_dir) -> dict:
    """can.log, tcm2.log, poses.csv, truth.csv, faults.json, truth_params.json, arm_rig.json."""
    from tools.captures import write_can_log, write_serial_log, write_truth
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    n_can = write_can_log(d / "can.log", (e[2] for e in out.events if e[0] == "can"))
    n_tcm = write_serial_log(d / "tcm2.log", ((e[1], e[3]) for e in out.events if e[0] == "tcm2"))
    n_pose = write_poses(d / "poses.csv", out.poses)
    write_truth(d / "truth.csv", out.truth)
    (d / "faults.json").write_text(json.dumps({"scenario": "arm_rig", "log": out.faults, "counts": {}}) + "\n")
    (d / "truth_params.json").write_text(json.dumps(out.truth_params.summary(), indent=1) + "\n")
    (d / "arm_rig.json").write_text(json.dumps(out.summary(), indent=1) + "\n")
    return {"can_frames": n_can, "tcm2_lines": n_tcm, "poses": n_pose}


# ------------------------------------------------------------------ the simulator's registry and CLI

def scenario(cfg: Config, seed: int, duration_s: float):
    """Registry entry (tools/sim/scenarios.SCENARIOS): the rig is kinematic, not a vehicle run."""
    raise ValueError("arm_rig is the arm test rig (kinematic, no vehicle dynamics): run it with "
                     "`kambara sim --scenario arm_rig` or tools.sim.arm_rig.simulate()")


def run_cli(args) -> int:
    """`kambara sim --scenario arm_rig ...`: the rig's captures, poses.csv and its truth."""
    import sys
    import time
    if getattr(args, "faults", None) or getattr(args, "disable", None):
        print("kambara sim: the arm_rig scenario takes no faults (--faults, --disable)", file=sys.stderr)
        return 2
    cfg = load_config(args.config)
    errors = RigErrors(**{f.name: 0.0 for f in dataclasses.fields(RigErrors)}) if args.no_perturb else RigErrors()
    t = time.perf_counter()
    try:
        out = simulate(cfg, args.seed, args.duration, errors=errors, t0_s=args.t0, truth_rate_hz=args.truth_rate)
    except ValueError as e:
        print(f"kambara sim: {e}", file=sys.stderr)
        return 2
    n = write_outputs(out, args.out)
    print(f"arm_rig seed {args.seed}: {args.duration:.1f} s in {time.perf_counter() - t:.2f} s -> {args.out} "
          f"({n['poses']} poses, {n['can_frames']} CAN frames, {n['tcm2_lines']} TCM2 lines)")
    return 0
