"""Kambara process model, docs/models.md section 2 (the paper's [3.1]-[3.6]), two discretisations
and their Jacobians.

Continuous model, nu = [v, w], x = [v, w, r, q, T] (ekf/state.py):

    M dnu/dt = tau_thr(u) - C_RB(nu) nu - C_A(nu) nu - D(nu) nu - D_lin nu + g(q)   [3.3, 3.4]
    dr/dt = R(q) v,  dq/dt = 1/2 q (x) [0, w],  dT/dt = 0                         [3.1, 3.2]

with M = M_RB + M_A. The two Coriolis terms are evaluated together from the generalised
momentum p = M nu = [p1, p2] (Kirchhoff form): with M_RB block-diagonal about the centre of
mass, p1 = m v + a1 and p2 = I_B w + a2, so

    C_RB nu + C_A nu = [m w x v + w x a1 ; w x I_B w + v x a1 + w x a2] = [w x p1 ; w x p2 + v x p1]

(v x m v = 0). tests/test_models_dynamics.py checks this against docs/models.md's separate terms.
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

All parameters come from the configuration; g is gateway.contract.icd.G. One implementation: dnu/dt and
its Jacobian are ekf/kernels/models.py's compiled nu_dot and nu_dot_jacobian (the filter's
kernels call them too), on the parameter vector this class packs once (:meth:`pack`).
"""
from __future__ import annotations

import math

import numpy as np

from gateway.contract.icd import G, thruster_geometry
from ekf.kernels import model_step, models
from ekf.kernels import quaternion as kq
from ekf.kernels.layout import (PAR_BUOYANCY, PAR_BUOYANCY_CENTRE, PAR_DRAG_LINEAR, PAR_DRAG_QUADRATIC, PAR_GRAVITY,
                                PAR_MASS, PAR_MASS_INV, PAR_MASS_INV_THRUST, PAR_NET_WEIGHT, PAR_NUDOT_Q_MAP,
                                PAR_RESTORING_MAP, PAR_SIZE, PAR_THRUST_MAP)
from ekf.quat import quat_to_rot, rotate_jacobian, skew
from ekf.state import IQ, IR, IT, IV, IW, NX
from gateway.contract.config import Config

_I14 = np.eye(NX)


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
        basis = np.eye(4)
        self._jq_map = np.stack([(self._minv_gk @ _k_body_jacobian(e)).ravel() for e in basis], axis=1)
        self.par = np.zeros(PAR_SIZE)                 # the kernels' parameters (model section)
        self.pack(self.par)

    def pack(self, par: np.ndarray) -> None:
        """The model section of the kernels' parameter vector (ekf/kernels/layout.py PARAMS)."""
        par[PAR_GRAVITY] = G
        for off, a in ((PAR_MASS, self.M), (PAR_MASS_INV, self.M_inv), (PAR_MASS_INV_THRUST, self._minv_b),
                       (PAR_THRUST_MAP, self.B_thr), (PAR_DRAG_QUADRATIC, self.D_quad), (PAR_DRAG_LINEAR, self.D_lin),
                       (PAR_BUOYANCY_CENTRE, self.r_b), (PAR_RESTORING_MAP, self.G_k), (PAR_NUDOT_Q_MAP, self._jq_map)):
            a = a.ravel()
            par[off:off + a.size] = a
        par[PAR_NET_WEIGHT] = self.weight_n - self.buoyancy_n
        par[PAR_BUOYANCY] = self.buoyancy_n

    # ------------------------------------------------------------------ continuous model

    def tau_thrusters(self, force_n) -> np.ndarray:
        """Generalised thruster force [F; moment] in {B} from the five forces (N)."""
        return self.B_thr @ np.asarray(force_n, dtype=float)

    def nu_dot(self, nu, q, force_n, tau_ext=None) -> np.ndarray:
        """dnu/dt = M^-1 (tau_thr(u) - C nu - D nu + g(q) + tau_ext), (6,) (ekf/kernels/models.py
        nu_dot); ``tau_ext``: a generalised force no model holds (the simulator's truth only)."""
        out = np.empty(6)
        models.nu_dot(self.par, _vector(nu), _vector(q), _vector(force_n), out)
        return out if tau_ext is None else out + self.M_inv @ np.asarray(tau_ext, dtype=float)

    def nu_dot_jacobian(self, nu, q, force_n=None) -> tuple[np.ndarray, np.ndarray]:
        """(d nu_dot/d nu 6x6, d nu_dot/d q 6x4) (ekf/kernels/models.py nu_dot_jacobian).
        (d nu_dot/d u = M^-1 B_thr, constant.)"""
        j_nu, j_q = np.empty((6, 6)), np.empty((6, 4))
        models.nu_dot_jacobian(self.par, _vector(nu), _vector(q), j_nu, j_q)
        return j_nu, j_q

    @property
    def nu_dot_input_jacobian(self) -> np.ndarray:
        """d nu_dot / d force_n = M^-1 B_thr, 6x5 (constant)."""
        return self._minv_b

    @property
    def nu_dot_q_map(self) -> np.ndarray:
        """The (24 x 4) map of d nu_dot/dq (linear in q): d nu_dot/dq = (map @ q).reshape(6, 4)."""
        return self._jq_map

    def f(self, x, force_n) -> np.ndarray:
        """dx/dt (14,) [3.1]-[3.4]."""
        x = np.asarray(x, dtype=float)
        out = np.empty(NX)
        q = x[IQ]
        out[:6] = self.nu_dot(x[:6], q, force_n)
        qt = q.tolist()
        out[IR] = _rotate(qt, x[IV].tolist())
        out[IQ] = [0.5 * c for c in _qdot(qt, x[IW].tolist())]
        out[IT] = 0.0   # temperature random walk: the noise is the filter's
        return out

    def jacobian(self, x, force_n) -> np.ndarray:
        """Continuous Jacobian A = df/dx, 14x14."""
        x = np.asarray(x, dtype=float)
        A = np.zeros((NX, NX))
        A[:6, :6], A[:6, IQ] = self.nu_dot_jacobian(x[:6], x[IQ], force_n)
        q = x[IQ]
        qw, qx, qy, qz = q.tolist()
        hw0, hw1, hw2 = (0.5 * x[IW]).tolist()
        # dr/dt = R(q) v: d/dv = R(q), d/dq = rotate_jacobian(q, v); dq/dt = 1/2 q (x) [0, w]:
        # d/dw = 1/2 Xi(q) (= quat_tangent), d/dq = 1/2 Omega(w).
        A[IR, IV] = quat_to_rot(q)
        A[IR, IQ] = rotate_jacobian(q, x[IV])
        A[IQ, IW] = 0.5 * np.array([[-qx, -qy, -qz], [qw, -qz, qy], [qz, qw, -qx], [-qy, qx, qw]])
        A[IQ, IQ] = [[0.0, -hw0, -hw1, -hw2], [hw0, 0.0, hw2, -hw1], [hw1, -hw2, 0.0, hw0], [hw2, hw1, -hw0, 0.0]]
        return A

    # ------------------------------------------------------------------ discrete steps

    def step(self, x, force_n, dt: float, method: str = "rk4", tau_ext=None) -> np.ndarray:
        """x_{k+1} from x_k with the thruster forces (and ``tau_ext``, a generalised force no
        model holds, as in :meth:`nu_dot`) held over dt (zero-order hold)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(force_n, dtype=float)
        q0 = x[IQ] / _quat_norm(x[IQ])
        nu0 = x[:6]
        out = np.empty(NX)
        out[IT] = x[IT]
        if tau_ext is not None:
            u_acc = self._minv_b @ u + self.M_inv @ np.asarray(tau_ext, dtype=float)
        else:
            u_acc = self._minv_b @ u
        if method == "euler":
            if tau_ext is not None:
                raise ValueError("tau_ext needs method 'rk4'")
            d = self.f(np.concatenate([nu0, x[IR], q0, x[IT:]]), u)
            out[:9] = x[:9] + dt * d[:9]
            qn = q0 + dt * d[IQ]
            out[IQ] = qn / math.sqrt(float(qn @ qn))
            return out
        if method != "rk4":
            raise ValueError(f"unknown integration method {method!r}: expected 'rk4' or 'euler'")
        model_step.rk4_step(self.par, _vector(nu0), _vector(x[IR]), q0, u_acc, dt, out)
        return out

    def step_jacobian(self, x, force_n, dt: float, method: str = "rk4") -> np.ndarray:
        """d x_{k+1} / d x_k, 14x14 (see the module docstring for each method's accuracy)."""
        x = np.asarray(x, dtype=float)
        qin = x[IQ]
        nin = _quat_norm(qin)
        q0 = qin / nin
        xh = x.copy()
        xh[IQ] = q0
        Ah = self.jacobian(xh, force_n) * dt
        qt = q0.tolist()
        w = x[IW].tolist()
        if method == "euler":
            F = _I14 + Ah
            qn = q0 + (0.5 * dt) * np.array(_qdot(qt, w))
        elif method == "rk4":
            F = _I14 + Ah + (Ah @ Ah) @ (0.5 * _I14 + Ah / 6.0)
            # q_{k+1} to O(dt^2): enough for the output projection
            qn = np.array(_qmul_exp(qt, (w[0] * dt, w[1] * dt, w[2] * dt)))
        else:
            raise ValueError(f"unknown integration method {method!r}: expected 'rk4' or 'euler'")
        # Input normalisation q0 = q/|q|: d q0/dq = (I - q0 q0^T)/|q|; output likewise at q_{k+1}.
        fq = F[:, IQ]                      # views: updated in place
        fq -= np.outer(fq @ q0, q0)
        if nin != 1.0:
            fq /= nin
        nn = math.sqrt(float(qn @ qn))
        n = qn / nn
        fq = F[IQ, :]
        fq -= np.outer(n, n @ fq)
        fq /= nn
        return F

    # ------------------------------------------------------------------ energy (tests, tools)

    def kinetic_energy(self, nu) -> float:
        """0.5 nu^T M nu (rigid body plus added mass), J."""
        nu = np.asarray(nu, dtype=float)
        return 0.5 * float(nu @ self.M @ nu)

    def potential_energy(self, x) -> float:
        """U with dU/dt = -nu^T g(q): -(m g - rho g V) z + rho g V [R(q) r_b]_z, J (z down)."""
        x = np.asarray(x, dtype=float)
        k = np.array(kq.down_axis(_vector(x[IQ])))
        return -(self.weight_n - self.buoyancy_n) * float(x[8]) + self.buoyancy_n * float(k @ self.r_b)


def _quat_norm(q: np.ndarray) -> float:
    n = math.sqrt(float(q @ q))
    if not 1e-6 < n < 1e6:   # also catches NaN
        raise ValueError(f"state quaternion {q.tolist()} has norm {n}: not an attitude")
    return n


def _vector(v) -> np.ndarray:
    """A state or input as the kernels take it: float64, C-contiguous (no copy if it is)."""
    return np.ascontiguousarray(v, dtype=float)


def _rotate(q, v) -> tuple[float, float, float]:
    """R(q) v, floats (R from ekf/kernels/quaternion.py rotation_matrix)."""
    r = kq.rotation_matrix(_vector(q))
    a, b, c = v
    return r[0] * a + r[1] * b + r[2] * c, r[3] * a + r[4] * b + r[5] * c, r[6] * a + r[7] * b + r[8] * c


def _qmul_exp(p, theta) -> list:
    """p (x) exp(theta), floats (ekf/kernels/quaternion.py times_exp; rotation vector theta, rad)."""
    return list(kq.times_exp(_vector(p), float(theta[0]), float(theta[1]), float(theta[2])))


def _qdot(q, w) -> list:
    """q (x) [0, w], floats (dq/dt = 1/2 of it)."""
    qw, qx, qy, qz = q
    w0, w1, w2 = w
    return [-qx * w0 - qy * w1 - qz * w2, qw * w0 + qy * w2 - qz * w1,
            qw * w1 + qz * w0 - qx * w2, qw * w2 + qx * w1 - qy * w0]
