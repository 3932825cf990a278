"""The simulated motion controller: a small autopilot on depth, heading and speed set-points
(plus roll and pitch, held level or excited), thrust allocation to the five thrusters, and
the demands it would put in THRUST_CMD.

It knows only the *nominal* configuration (as the real controller would), so it works on a
truth vehicle whose parameters differ. It is deliberately simple: PD on attitude, PI on
speed, PID on depth, with the nominal net buoyancy and surge drag as feed-forward.

Generalised demand tau = [X, Z, K, M, N] (surge force, heave force, roll, pitch, yaw moments,
{B}); allocation solves B f = tau with B from the thruster geometry (ICD section 1):
each thruster i contributes d_i F_i and p_i x d_i F_i (docs/models.md section 2, tau_thr).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gateway.contract import icd
from ekf.quat import euler_from_quat, quat_to_rot
from gateway.contract.config import Config

_ROWS = (0, 2, 3, 4, 5)  # X, Z, K, M, N of the 6-vector [X Y Z K M N]; the vehicle cannot sway


def _clamp(v: float, lo: float, hi: float) -> float:
    """float(np.clip(v, lo, hi)) for one number, without numpy's per-call cost (20 Hz, 5 a call)."""
    return float(min(max(v, lo), hi))


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class SetPoint:
    """What the autopilot is asked to hold. depth of the centre of mass (m, NED z), heading
    true (rad), surge speed (m/s), roll and pitch (rad). ``demand_pct`` overrides the
    autopilot with scripted thruster demands (percent, 5)."""
    depth_m: float = 0.0
    heading_rad: float = 0.0
    speed_m_s: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    demand_pct: tuple | None = None
    enabled: bool = True


@dataclass
class Gains:
    # Natural frequencies / damping chosen for the nominal inertias (M + M_A): slow and calm.
    depth_pole: float = 0.35       # rad/s: PID with a triple pole at -a (kp 3a^2 m, kd 3a m, ki a^3 m)
    speed_kp: float = 150.0        # N/(m/s)
    speed_ki: float = 30.0         # N/(m s)
    att_wn: float = 1.2            # roll/pitch
    att_zeta: float = 0.9
    yaw_wn: float = 0.8
    yaw_zeta: float = 1.0
    yaw_rate_max: float = 0.25     # rad/s, the heading error is turned into a bounded rate
    yaw_ki: float = 0.1            # 1/s, integral of the heading error (thruster mismatch)
    integral_limit_n: float = 40.0
    depth_rate_max: float = 0.25   # m/s, the depth reference moves toward the set-point this fast


@dataclass
class Autopilot:
    cfg: Config
    gains: Gains = field(default_factory=Gains)

    def __post_init__(self):
        v = self.cfg.vehicle
        P, D = icd.thruster_geometry(self.cfg)
        B6 = np.vstack([D.T, np.cross(P, D).T])  # 6x5: column i = [d_i ; p_i x d_i]
        self.B = B6[list(_ROWS), :]
        self.B_inv = np.linalg.inv(self.B)
        M = np.asarray(v.added_mass) + np.diag([v.mass_kg] * 3 + list(np.diag(v.inertia_kg_m2)))
        self.m_eff = np.diag(M)  # surge, sway, heave, roll, pitch, yaw
        # Nominal net weight (positive: sinks) and righting arm come from the configuration.
        self.net_weight_n = (v.mass_kg - v.water_density_kg_m3 * v.displacement_m3) * icd.G
        self.drag_surge = float(np.asarray(v.drag_quadratic)[0, 0])
        self.drag_heave = float(np.asarray(v.drag_quadratic)[2, 2])
        # Righting moment of the buoyancy at r_b: r_b x f_b = -rho g V r_b x k, k = R^T e_z
        # (docs/models.md 2, g(q)); the roll/pitch loops cancel it (nominal) to hold a tilt set-point.
        self.buoyancy_n = v.water_density_kg_m3 * v.displacement_m3 * icd.G
        self.r_b = np.asarray(v.centre_of_buoyancy_m, dtype=float)
        self.z_int = 0.0
        self.u_int = 0.0
        self.psi_int = 0.0
        self.z_ref: float | None = None

    def reset(self):
        self.z_int = self.u_int = self.psi_int = 0.0
        self.z_ref = None

    def forces(self, x: np.ndarray, sp: SetPoint, dt: float) -> np.ndarray:
        """Thruster forces (N, 5) wanted for state x (truth, as if perfectly navigated)."""
        g = self.gains
        v, w, r, q = x[0:3], x[3:6], x[6:9], x[9:13]
        roll, pitch, yaw = euler_from_quat(q)
        R = quat_to_rot(q)
        w_inertial_z = float(R[2] @ v)  # NED down rate of the centre of mass

        # Depth: PID with the nominal net weight as feed-forward, in {I} then mapped into {B}.
        m_z, a = self.m_eff[2], g.depth_pole
        kp, kd, ki = 3 * a * a * m_z, 3 * a * m_z, a ** 3 * m_z
        # The depth reference ramps toward the set-point (no thruster saturation on a big step).
        if self.z_ref is None:
            self.z_ref = float(r[2])
        step = g.depth_rate_max * dt
        z_rate = _clamp(sp.depth_m - self.z_ref, -step, step)
        self.z_ref += z_rate
        z_rate /= dt
        e_z = self.z_ref - r[2]
        lim = g.integral_limit_n / ki
        if abs(e_z) < 0.3:  # integrate near the reference only (no wind-up while lagging a ramp)
            self.z_int = _clamp(self.z_int + e_z * dt, -lim, lim)
        drag_ff = self.drag_heave * z_rate * abs(z_rate)
        f_down = drag_ff + kp * e_z - kd * (w_inertial_z - z_rate) + ki * self.z_int - self.net_weight_n

        # Speed: PI plus drag feed-forward.
        e_u = sp.speed_m_s - v[0]
        self.u_int = _clamp(self.u_int + e_u * dt, -g.integral_limit_n / g.speed_ki, g.integral_limit_n / g.speed_ki)
        f_x = self.drag_surge * sp.speed_m_s * abs(sp.speed_m_s) + g.speed_kp * e_u + g.speed_ki * self.u_int

        # Attitude: PD on roll, pitch; heading error -> bounded yaw rate -> moment.
        def pd(wn, zeta, inertia, err, rate):
            return inertia * (wn ** 2 * err - 2 * zeta * wn * rate)

        # Hold the tilt set-point against the buoyancy's righting moment *at the set-point*
        # (the vehicle keeps its natural stiffness about it).
        sr, cr = math.sin(sp.roll_rad), math.cos(sp.roll_rad)
        st, ct = math.sin(sp.pitch_rad), math.cos(sp.pitch_rad)
        righting = -self.buoyancy_n * np.cross(self.r_b, [-st, sr * ct, cr * ct])
        k = pd(g.att_wn, g.att_zeta, self.m_eff[3], wrap_pi(sp.roll_rad - roll), w[0]) - righting[0]
        m = pd(g.att_wn, g.att_zeta, self.m_eff[4], wrap_pi(sp.pitch_rad - pitch), w[1]) - righting[1]
        e_psi = wrap_pi(sp.heading_rad - yaw)
        # Integrate only near the set-point (no wind-up through a turn).
        self.psi_int = _clamp(self.psi_int + (e_psi * dt if abs(e_psi) < 0.2 else 0.0), -0.5, 0.5)
        rate_cmd = _clamp(g.yaw_wn / (2 * g.yaw_zeta) * e_psi + g.yaw_ki * self.psi_int, -g.yaw_rate_max,
                          g.yaw_rate_max)
        n = self.m_eff[5] * 2 * g.yaw_zeta * g.yaw_wn * (rate_cmd - w[2])

        # The heave force wanted in {I} z, expressed along the body's Z (the vertical thrusters).
        c = max(R[2, 2], 0.3)
        tau = np.array([f_x, f_down / c, k, m, n])
        return self.B_inv @ tau

    def demand_pct(self, x: np.ndarray, sp: SetPoint, dt: float) -> np.ndarray:
        """THRUST_CMD demands (whole percent, -100..100) for the set-point."""
        if sp.demand_pct is not None:
            self.z_ref = float(x[8])  # resume from where the scripted thrust left the vehicle
            return np.clip(np.round(np.asarray(sp.demand_pct, dtype=float)), -100, 100)
        f = self.forces(x, sp, dt)
        return np.clip(np.round(100.0 * icd.demand_from_thrust(f, self.cfg.thrusters)), -100, 100)
