"""Kambara process model, MODELS.md section 2 (the paper's [3.1]-[3.6]), two discretisations
and their Jacobians.

Continuous model, nu = [v, w], x = [v, w, r, q, T] (ekf/state.py):

    M dnu/dt = tau_thr(u) - C_RB(nu) nu - C_A(nu) nu - D(nu) nu - D_lin nu + g(q)   [3.3, 3.4]
    dr/dt = R(q) v,  dq/dt = 1/2 q (x) [0, w],  dT/dt = 0                         [3.1, 3.2]

with M = M_RB + M_A. The two Coriolis terms are evaluated together from the generalised
momentum p = M nu = [p1, p2] (Kirchhoff form): with M_RB block-diagonal about the centre of
mass, p1 = m v + a1 and p2 = I_B w + a2, so

    C_RB nu + C_A nu = [m w x v + w x a1 ; w x I_B w + v x a1 + w x a2] = [w x p1 ; w x p2 + v x p1]

(v x m v = 0). tests/test_models_dynamics.py checks this against MODELS.md's separate terms.
Both are skew-symmetric in nu, so they do no work: energy only leaves through drag.

Discretisations (``method``):
- "euler": the paper's first-order step [3.1 step (4)], x_{k+1} = x_k + dt f(x_k, u_k), the
  quaternion renormalised. The paper calls it a "backward Euler approximation": the backward
  difference (x_{k+1} - x_k)/dt for dx/dt with f evaluated at k, i.e. explicit, as a Kalman
  predict needs. Its Jacobian is exact.
- "rk4": classical RK4 on (nu, r) together with the attitude increment theta in {B}
  (q = q_k (x) exp(theta), a Runge-Kutta-Munthe-Kaas step): dtheta/dt = dexp^-1_theta(w)
  = w + 1/2 theta x w + 1/12 theta x (theta x w) (higher terms are O(dt^4 w), below the
  method's order). For a constant rate this is exactly q_{k+1} = q_k (x) exp(w dt / 2) in
  quaternion-exponential notation (quat_exp takes the rotation vector, w dt). 4th order; the
  quaternion stays unit (renormalised after the exponential). Its Jacobian is the Taylor
  series of the continuous Jacobian A at x_k, F = I + A dt + (A dt)^2/2 + (A dt)^3/6, which
  differs from the exact step derivative by O(dt^2) (the change of A along the step); see
  tests for the measured agreement.

Both steps first normalise the incoming q (its radial part carries no attitude), so their
Jacobians have zero columns in the radial direction of q and zero rows in the radial
direction of q_{k+1}.

All parameters come from the configuration; g is drivers.icd.G.
"""
from __future__ import annotations

import math

import numpy as np

from drivers.icd import G, thruster_geometry
from ekf.quat import quat_exp, quat_to_rot, rotate_jacobian, skew
from ekf.state import IQ, IR, IT, IV, IW, NX
from gateway.config import Config

_I14 = np.eye(NX)


def _k_body(q) -> tuple[float, float, float]:
    """k = R(q)^T e_z, the inertial down axis in {B} (the third row of R(q))."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    return 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)


def _k_body_jacobian(q) -> np.ndarray:
    """d(R(q)^T e_z)/dq, 3x4."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    return np.array([[-2 * y, 2 * z, -2 * w, 2 * x], [2 * x, 2 * w, 2 * z, 2 * y], [0.0, -4 * x, -4 * y, 0.0]])


class VehicleModel:
    """Newton-Euler model of Kambara, parameters from ``cfg.vehicle`` and ``cfg.thrusters``."""

    def __init__(self, cfg: Config):
        veh = cfg.vehicle
        self.mass_kg = float(veh.mass_kg)
        self.inertia_kg_m2 = np.array(veh.inertia_kg_m2, dtype=float)
        self.added_mass = np.array(veh.added_mass, dtype=float)
        m_rb = np.zeros((6, 6))
        m_rb[:3, :3] = self.mass_kg * np.eye(3)
        m_rb[3:, 3:] = self.inertia_kg_m2
        self.M_RB = m_rb
        self.M = m_rb + self.added_mass                      # M = M_RB + M_A [3.3]
        self.M_inv = np.linalg.inv(self.M)
        self.D_quad = np.array(veh.drag_quadratic, dtype=float)
        self.D_lin = np.array(veh.drag_linear, dtype=float)
        self.r_b = np.array(veh.centre_of_buoyancy_m, dtype=float)
        self.weight_n = self.mass_kg * G                                       # m g
        self.buoyancy_n = veh.water_density_kg_m3 * G * veh.displacement_m3   # rho g V
        # g(q) = [f_g + f_b ; r_b x f_b] = Gk k with k = R^T e_z [3.5, 3.6]:
        # f_g + f_b = (m g - rho g V) k,  r_b x f_b = -rho g V S(r_b) k.
        gk = np.zeros((6, 3))
        gk[:3] = (self.weight_n - self.buoyancy_n) * np.eye(3)
        gk[3:] = -self.buoyancy_n * skew(self.r_b)
        self.G_k = gk
        self._minv_gk = self.M_inv @ gk
        # tau_thr(u) = sum_i [d_i F_i ; p_i x d_i F_i] (ICD section 1, "Thrusters").
        pos, dirs = thruster_geometry(cfg)
        self.B_thr = np.vstack([dirs.T, np.cross(pos, dirs).T])   # 6x5
        self._minv_b = self.M_inv @ self.B_thr
        self._M_list = self.M.tolist()

    # ------------------------------------------------------------------ continuous model

    def tau_thrusters(self, force_n) -> np.ndarray:
        """Generalised thruster force [F; moment] in {B} from the five forces (N)."""
        return self.B_thr @ np.asarray(force_n, dtype=float)

    def _rest_force(self, nu: np.ndarray, q) -> np.ndarray:
        """-C(nu) nu - D(nu) nu - D_lin nu + g(q): everything but the thrusters."""
        p = self.M @ nu
        p0, p1, p2, p3, p4, p5 = p.tolist()
        v0, v1, v2, w0, w1, w2 = nu.tolist()
        dq = self.D_quad @ nu
        k0, k1, k2 = _k_body(q)
        gk = self.G_k
        wb, bb = gk[0, 0], self.buoyancy_n
        rb0, rb1, rb2 = self.r_b.tolist()
        # C nu = [w x p1 ; w x p2 + v x p1]
        c = np.array([
            w1 * p2 - w2 * p1,
            w2 * p0 - w0 * p2,
            w0 * p1 - w1 * p0,
            w1 * p5 - w2 * p4 + v1 * p2 - v2 * p1,
            w2 * p3 - w0 * p5 + v2 * p0 - v0 * p2,
            w0 * p4 - w1 * p3 + v0 * p1 - v1 * p0,
        ])
        # g(q): net weight along k, buoyancy moment r_b x (-rho g V k)
        grav = np.array([
            wb * k0, wb * k1, wb * k2,
            -bb * (rb1 * k2 - rb2 * k1), -bb * (rb2 * k0 - rb0 * k2), -bb * (rb0 * k1 - rb1 * k0),
        ])
        # D(nu) nu = Diag(|nu|) D nu  [3.4, "Hydrodynamic drag"], plus the linear term
        return grav - c - np.abs(nu) * dq - self.D_lin * nu

    def nu_dot(self, nu, q, force_n) -> np.ndarray:
        """dnu/dt = M^-1 (tau_thr(u) - C nu - D nu + g(q)), (6,)."""
        nu = np.asarray(nu, dtype=float)
        return self.M_inv @ self._rest_force(nu, q) + self._minv_b @ np.asarray(force_n, dtype=float)

    def nu_dot_jacobian(self, nu, q, force_n=None) -> tuple[np.ndarray, np.ndarray]:
        """(d nu_dot/d nu 6x6, d nu_dot/d q 6x4). (d nu_dot/d u = M^-1 B_thr, constant.)"""
        nu = np.asarray(nu, dtype=float)
        p = self.M @ nu
        v, w = nu[:3], nu[3:]
        sw, sv = skew(w), skew(v)
        # d(C nu)/d nu = [[S(w), 0], [S(v), S(w)]] M + [[0, -S(p1)], [-S(p1), -S(p2)]]
        jc = np.empty((6, 6))
        M = self.M
        jc[:3] = sw @ M[:3]
        jc[3:] = sv @ M[:3] + sw @ M[3:]
        sp1 = skew(p[:3])
        jc[:3, 3:] -= sp1
        jc[3:, :3] -= sp1
        jc[3:, 3:] -= skew(p[3:])
        # d(Diag(|nu|) D nu)/d nu = Diag(sign(nu) D nu) + Diag(|nu|) D
        jd = np.abs(nu)[:, None] * self.D_quad
        jd[np.diag_indices(6)] += np.sign(nu) * (self.D_quad @ nu) + self.D_lin
        j_nu = -self.M_inv @ (jc + jd)
        j_q = self._minv_gk @ _k_body_jacobian(q)
        return j_nu, j_q

    @property
    def nu_dot_input_jacobian(self) -> np.ndarray:
        """d nu_dot / d force_n = M^-1 B_thr, 6x5 (constant)."""
        return self._minv_b

    def f(self, x, force_n) -> np.ndarray:
        """dx/dt (14,) [3.1]-[3.4]."""
        x = np.asarray(x, dtype=float)
        out = np.empty(NX)
        q = x[IQ]
        out[:6] = self.nu_dot(x[:6], q, force_n)
        out[IR] = quat_to_rot(q) @ x[IV]
        qw, qx, qy, qz = q.tolist()
        w0, w1, w2 = x[IW].tolist()
        # dq/dt = 1/2 q (x) [0, w]
        out[9] = 0.5 * (-qx * w0 - qy * w1 - qz * w2)
        out[10] = 0.5 * (qw * w0 + qy * w2 - qz * w1)
        out[11] = 0.5 * (qw * w1 + qz * w0 - qx * w2)
        out[12] = 0.5 * (qw * w2 + qx * w1 - qy * w0)
        out[IT] = 0.0   # temperature random walk: the noise is the filter's
        return out

    def jacobian(self, x, force_n) -> np.ndarray:
        """Continuous Jacobian A = df/dx, 14x14."""
        x = np.asarray(x, dtype=float)
        q = x[IQ]
        A = np.zeros((NX, NX))
        j_nu, j_q = self.nu_dot_jacobian(x[:6], q, force_n)
        A[:6, :6] = j_nu
        A[:6, IQ] = j_q
        A[IR, IV] = quat_to_rot(q)
        A[IR, IQ] = rotate_jacobian(q, x[IV])
        qw, qx, qy, qz = q.tolist()
        w0, w1, w2 = x[IW].tolist()
        # d(1/2 q (x) [0,w])/dw = 1/2 Xi(q);  d/dq = 1/2 Omega(w)
        A[IQ, IW] = 0.5 * np.array([[-qx, -qy, -qz], [qw, -qz, qy], [qz, qw, -qx], [-qy, qx, qw]])
        A[IQ, IQ] = 0.5 * np.array([[0.0, -w0, -w1, -w2], [w0, 0.0, w2, -w1], [w1, -w2, 0.0, w0],
                                    [w2, w1, -w0, 0.0]])
        return A

    # ------------------------------------------------------------------ discrete steps

    def step(self, x, force_n, dt: float, method: str = "rk4") -> np.ndarray:
        """x_{k+1} from x_k with the thruster forces held over dt (zero-order hold)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(force_n, dtype=float)
        q0 = x[IQ] / math.sqrt(float(x[IQ] @ x[IQ]))
        nu0 = x[:6]
        out = np.empty(NX)
        out[IT] = x[IT]
        if method == "euler":
            d = self.f(np.concatenate([nu0, x[IR], q0, x[IT:]]), u)
            out[:9] = x[:9] + dt * d[:9]
            qn = q0 + dt * d[IQ]
            out[IQ] = qn / math.sqrt(float(qn @ qn))
            return out
        if method != "rk4":
            raise ValueError(f"unknown integration method {method!r}: expected 'rk4' or 'euler'")
        h2 = 0.5 * dt
        k1n, k1r, k1t = self._stage(nu0, q0, None, u)
        k2n, k2r, k2t = self._stage(nu0 + h2 * k1n, q0, h2 * k1t, u)
        k3n, k3r, k3t = self._stage(nu0 + h2 * k2n, q0, h2 * k2t, u)
        k4n, k4r, k4t = self._stage(nu0 + dt * k3n, q0, dt * k3t, u)
        s = dt / 6.0
        out[:6] = nu0 + s * (k1n + 2.0 * (k2n + k3n) + k4n)
        out[IR] = x[IR] + s * (k1r + 2.0 * (k2r + k3r) + k4r)
        theta = s * (k1t + 2.0 * (k2t + k3t) + k4t)
        qn = _qmul(q0, quat_exp(theta))
        out[IQ] = qn / math.sqrt(float(qn @ qn))
        return out

    def _stage(self, nu, q0, theta, u):
        """One RK4 stage in (nu, r, theta): (nu_dot, r_dot, theta_dot)."""
        w = nu[3:]
        if theta is None:
            q, thd = q0, w
        else:
            q = _qmul(q0, quat_exp(theta))
            tw = np.array([theta[1] * w[2] - theta[2] * w[1], theta[2] * w[0] - theta[0] * w[2],
                           theta[0] * w[1] - theta[1] * w[0]])
            ttw = np.array([theta[1] * tw[2] - theta[2] * tw[1], theta[2] * tw[0] - theta[0] * tw[2],
                            theta[0] * tw[1] - theta[1] * tw[0]])
            thd = w + 0.5 * tw + ttw / 12.0      # dexp^-1_theta(w), truncated at O(theta^2)
        nd = self.M_inv @ self._rest_force(nu, q) + self._minv_b @ u
        rd = quat_to_rot(q) @ nu[:3]
        return nd, rd, thd

    def step_jacobian(self, x, force_n, dt: float, method: str = "rk4") -> np.ndarray:
        """d x_{k+1} / d x_k, 14x14 (see the module docstring for each method's accuracy)."""
        x = np.asarray(x, dtype=float)
        qin = x[IQ]
        nin = math.sqrt(float(qin @ qin))
        q0 = qin / nin
        xh = x.copy()
        xh[IQ] = q0
        A = self.jacobian(xh, force_n)
        Ah = A * dt
        if method == "euler":
            F = _I14 + Ah
            qn = q0 + dt * self.f(xh, force_n)[IQ]
        elif method == "rk4":
            A2 = Ah @ Ah
            F = _I14 + Ah + A2 @ (0.5 * _I14 + Ah / 6.0)
            qn = _qmul(q0, quat_exp(x[IW] * dt))   # q_{k+1} to O(dt^2): enough for the projection
        else:
            raise ValueError(f"unknown integration method {method!r}: expected 'rk4' or 'euler'")
        # Input normalisation q0 = q/|q| and output normalisation, (I - n n^T)/|q|.
        F[:, IQ] = F[:, IQ] @ ((np.eye(4) - np.outer(q0, q0)) / nin)
        nn = math.sqrt(float(qn @ qn))
        n = qn / nn
        F[IQ, :] = ((np.eye(4) - np.outer(n, n)) / nn) @ F[IQ, :]
        return F

    # ------------------------------------------------------------------ energy (tests, tools)

    def kinetic_energy(self, nu) -> float:
        """0.5 nu^T M nu (rigid body plus added mass), J."""
        nu = np.asarray(nu, dtype=float)
        return 0.5 * float(nu @ self.M @ nu)

    def potential_energy(self, x) -> float:
        """U with dU/dt = -nu^T g(q): -(m g - rho g V) z + rho g V [R(q) r_b]_z, J (z down)."""
        x = np.asarray(x, dtype=float)
        k = np.array(_k_body(x[IQ]))
        return -(self.weight_n - self.buoyancy_n) * float(x[8]) + self.buoyancy_n * float(k @ self.r_b)


def _qmul(p, q) -> np.ndarray:
    pw, px, py, pz = p.tolist()
    qw, qx, qy, qz = q.tolist()
    return np.array([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ])
