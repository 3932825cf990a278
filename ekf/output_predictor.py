"""The output predictor: the fused state carried forward to the newest MotionPak conversion.

The filter fuses on a delayed horizon (``estimator.reorder_window_s`` behind the newest
sample) so that the TCM2's late words go in in sensor-time order. What the vehicle steers on
must be current, so, as PX4's EKF2 and ArduPilot's EKF3 do, a second, IMU-only state runs
at the head of the data ("the output state"):

- every conversion advances it with the kinematic-mode mean equations of the filter
  (docs/models.md [3.1, 3.2] and the accelerometer [4.1] solved for the acceleration; the same
  as ekf/kernels/propagation.py predict_kinematic without its covariance), with the fused state's
  gyro and accelerometer biases:

      w = w_m - b_g,   f = a_m - b_a - dw/dt x r_a - w x (w x r_a)

  (dw/dt from successive conversions: its integral over the horizon is the change of w, so
  the gyro's noise does not add up in it). A clipped axis (the shock of a knock) is held
  at its last unclipped reading rather than integrated, as the filter leaves it out;
      q <- q (x) exp(w_mean dt / 2) (the exact exponential at the step's mean rate),
      dv_I/dt = R(q) f + g e_z,  dr/dt = v_I

  (velocity carried in NED, v_I = R(q) v, so the correction below is frame-free);
- every fused state at t_d is compared with the output state the predictor had at t_d
  (kept in a buffer over the horizon), and the error is fed back as a complementary filter
  rather than copied, so the output does not jump when a late measurement moves the fused
  state (EKF2 ``calculateOutputStates``):

      attitude:  dth = 2 sgn(e_w) e_xyz,  e = q_out(t_d)^-1 (x) q_fused(t_d);
                 w_corr = dth / (2 max(t - t_d, dt))      added to the gyro until the next fusion
      v, r:      e_v = v_fused - v_out(t_d),  k = dt_fuse / tau;
                 dv = k e_v + 0.1 k^2 sum(e_v)            added to the whole buffer and the output

  (k: ``estimator.output_velocity_tau_s`` / ``output_position_tau_s``; the integral term
  removes a steady offset from an accelerometer bias the fused state has not learned yet).

A reset of the filter, a gap in the conversions longer than ``MAX_GAP_S``, a start, or a step
of the fused state beyond ``STEP_RAD`` / ``STEP_M`` (its heading seeded from the first field,
a depth fix after a lock-out: a discontinuity, not a drift to be smoothed; EKF2 applies its
resets to the output the same way) re-aligns the output on the fused state, integrated
forward over the conversions it has not fused yet.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from ekf.kernels import layout as lay
from ekf.quat import euler_from_quat, quat_exp, quat_mult, quat_normalize, quat_to_rot

MAX_GAP_S = 0.1        # a longer gap between conversions: re-align rather than integrate across it
STEP_RAD = math.radians(5.0)   # fused attitude this far from the output's: a step, taken at once
STEP_M = 0.5                   # and position
_BUFFER_S = 2.0        # output states kept for the fused horizon (far more than the reorder window)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (np.cross costs ~10x as much on vectors this small)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _exp_step(q: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    """q (x) exp(w dt / 2) [3.2] (quat_exp takes the rotation vector w dt), renormalised."""
    return quat_normalize(quat_mult(q, quat_exp(w * dt)))


class OutputPredictor:
    """``imu(t, w_m, a_m)`` for every conversion in arrival order, ``fused(t_d, ...)`` for
    every fused state; :attr:`q`, :attr:`v_ned`, :attr:`r_ned`, :attr:`w_body` are the
    output at :attr:`t` once :attr:`aligned`."""

    def __init__(self, g_m_s2: float, lever_arm_m, tau_vel_s: float, tau_pos_s: float):
        self.g = float(g_m_s2)
        self.r_a = np.asarray(lever_arm_m, dtype=float)
        self.tau_vel_s, self.tau_pos_s = float(tau_vel_s), float(tau_pos_s)
        self.b_g = np.zeros(3)
        self.b_a = np.zeros(3)
        self.w_corr = np.zeros(3)
        self._v_integ = np.zeros(3)
        self._r_integ = np.zeros(3)
        self._raw: deque = deque()     # (t, w_m, a_m) of every conversion within _BUFFER_S
        # (t, q, v_ned, r_ned) after each conversion, v and r less the corrections applied so
        # far (_dv, _dr): adding the running sums gives every entry its corrections in O(1)
        self._out: deque = deque()
        self._dv = np.zeros(3)
        self._dr = np.zeros(3)
        self._t_fused: float | None = None
        self.aligned = False
        self.t = -math.inf
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.v_ned = np.zeros(3)
        self.r_ned = np.zeros(3)
        self.w_body = np.zeros(3)
        self.realignments = 0
        self._held = np.zeros(6)       # the last unclipped gyro and accelerometer readings
        self._have_w = False           # w_body holds the last conversion's rate (for dw/dt)

    def reset(self) -> None:
        """Forget the output (a filter reset): the next fused state aligns it again."""
        self.aligned = False
        self._out.clear()
        self._t_fused = None
        self.w_corr[:] = 0.0
        self._v_integ[:] = 0.0
        self._r_integ[:] = 0.0

    # ------------------------------------------------------------------ the head

    def imu(self, t: float, w_m, a_m, clipped=None) -> bool:
        """A conversion at sensor time ``t`` (``clipped``: six flags, gyro then accelerometer
        axes): advance the output to it. True when aligned."""
        m = np.concatenate([np.asarray(w_m, dtype=float), np.asarray(a_m, dtype=float)])
        if clipped is not None and any(clipped):
            m = np.where(np.asarray(clipped, dtype=bool), self._held, m)
        self._held = m
        w_m, a_m = m[:3], m[3:]
        if not t > self.t:      # a repeat or an older conversion is not the head
            return self.aligned and t == self.t
        raw = self._raw
        raw.append((t, w_m, a_m))
        while raw and raw[0][0] < t - _BUFFER_S:
            raw.popleft()
        if self.aligned and t - self.t > MAX_GAP_S:
            self.reset()
            self.realignments += 1
        if not self.aligned:
            self.t = t
            return False
        self._step(t, w_m, a_m, self.w_corr)
        return True

    def _step(self, t: float, w_m: np.ndarray, a_m: np.ndarray, w_corr: np.ndarray) -> None:
        dt = t - self.t
        w = w_m - self.b_g
        r_a = self.r_a
        dw_dt = (w - self.w_body) / dt if self._have_w else np.zeros(3)
        f = a_m - self.b_a - _cross(dw_dt, r_a) - _cross(w, _cross(w, r_a))
        # the attitude first (at the interval's mean rate), as the conversion at t measures f
        # in the body frame of time t
        w_mean = 0.5 * (w + self.w_body) if self._have_w else w
        self.q = _exp_step(self.q, w_mean + w_corr, dt)
        a_ned = quat_to_rot(self.q) @ f
        a_ned[2] += self.g
        v0 = self.v_ned
        v1 = v0 + a_ned * dt
        self.r_ned = self.r_ned + 0.5 * (v0 + v1) * dt
        self.v_ned = v1
        self.w_body = w
        self._have_w = True
        self.t = t
        out = self._out
        out.append((t, self.q, self.v_ned - self._dv, self.r_ned - self._dr))
        while out and out[0][0] < t - _BUFFER_S:
            out.popleft()

    # ------------------------------------------------------------------ the horizon

    def fused(self, t_d: float, q, v_body, r_ned, b_g, b_a) -> None:
        """The fused state at ``t_d``: correct the output towards it (or align on it)."""
        q = np.asarray(q, dtype=float)
        self.b_g = np.asarray(b_g, dtype=float)
        self.b_a = np.asarray(b_a, dtype=float)
        v_ned = quat_to_rot(q) @ np.asarray(v_body, dtype=float)
        r_ned = np.asarray(r_ned, dtype=float)
        dt_fuse = t_d - self._t_fused if self._t_fused is not None else 0.0
        self._t_fused = t_d
        if not self.aligned:
            self._align(t_d, q, v_ned, r_ned)
            return
        out = self._out
        while len(out) > 1 and out[1][0] <= t_d:
            out.popleft()
        if not out or out[0][0] > t_d:      # the horizon fell out of the buffer: start again
            self.reset()
            self.realignments += 1
            self._align(t_d, q, v_ned, r_ned)
            return
        _, q_d, v_d, r_d = out[0]
        v_d, r_d = v_d + self._dv, r_d + self._dr
        e = quat_mult(np.array([q_d[0], -q_d[1], -q_d[2], -q_d[3]]), q)
        dth = (2.0 if e[0] >= 0.0 else -2.0) * e[1:]
        if dth @ dth > STEP_RAD ** 2 or np.abs(r_ned - r_d).max() > STEP_M:
            # a step of the fused state, not a drift: its heading seeded from the first field
            # (a start, up to 180 deg), a depth fix after a lock-out: the output takes it at once
            self.reset()
            self.realignments += 1
            self._align(t_d, q, v_ned, r_ned)
            return
        self.w_corr = dth / (2.0 * max(self.t - t_d, dt_fuse, 1e-3))
        if dt_fuse <= 0.0:
            return
        dv = self._gain(v_ned - v_d, self._v_integ, dt_fuse, self.tau_vel_s)
        dr = self._gain(r_ned - r_d, self._r_integ, dt_fuse, self.tau_pos_s)
        self._dv = self._dv + dv
        self._dr = self._dr + dr
        self.v_ned = self.v_ned + dv
        self.r_ned = self.r_ned + dr

    @staticmethod
    def _gain(err: np.ndarray, integ: np.ndarray, dt_fuse: float, tau_s: float) -> np.ndarray:
        k = dt_fuse / min(max(tau_s, dt_fuse), 10.0)
        integ += err
        return err * k + integ * (0.1 * k * k)

    def _align(self, t_d: float, q: np.ndarray, v_ned: np.ndarray, r_ned: np.ndarray) -> None:
        """The output := the fused state at t_d, then every later conversion integrated."""
        self.q, self.v_ned, self.r_ned, self.t = q, v_ned, r_ned, t_d
        at = [w_m for tk, w_m, _ in self._raw if tk <= t_d]
        self._have_w = bool(at)
        if at:
            self.w_body = at[-1] - self.b_g
        self._out.clear()
        self._dv, self._dr = np.zeros(3), np.zeros(3)
        self._out.append((t_d, q, v_ned, r_ned))
        self.w_corr = np.zeros(3)
        self.aligned = True
        for tk, w_m, a_m in list(self._raw):
            if tk > t_d and tk - self.t <= MAX_GAP_S:
                self._step(tk, w_m, a_m, self.w_corr)

    def body_velocity(self) -> np.ndarray:
        return quat_to_rot(self.q).T @ self.v_ned


class PredictedStates:
    """An :class:`ekf.estimator.Estimator` and its output predictor, for a consumer that
    pushes samples one at a time (the live service, ``kambara replay --predicted-out``):
    :meth:`imu` with every MotionPak sample before it is pushed, :meth:`fused` from the
    estimator's ``on_state``; :meth:`row` (:data:`ekf.estimator.STATE_COLUMNS`) and
    :meth:`vehicle_state` are the output at the newest conversion."""

    def __init__(self, est):
        cfg = est.cfg
        self.est = est
        self.predictor = OutputPredictor(float(est.ekf.par[lay.PAR_GRAVITY]), cfg.sensors.motionpak.lever_arm_m,
                                         cfg.estimator.output_velocity_tau_s, cfg.estimator.output_position_tau_s)
        self._resets = est._counts.resets
        self._temperature_c = math.nan
        self._fused_row: tuple | None = None
        self._mode = est.mode
        self._sd_rate = [0.0, 0.0, 0.0]

    def imu(self, s) -> bool:
        """A MotionPak sample (gateway.contract.schema.MotionPakSample): True when there is an output
        at its time. A sample without both triads is not integrated (the next one bridges it)."""
        if self.est._counts.resets != self._resets:   # the fused state went: so does the output
            self._resets = self.est._counts.resets
            self.predictor.reset()
        if not s.valid or s.rate_body_rad_s is None or s.specific_force_body_m_s2 is None:
            return False
        if s.temperature_c is not None:
            self._temperature_c = s.temperature_c
        return self.predictor.imu(s.t_s, s.rate_body_rad_s, s.specific_force_body_m_s2,
                                  (*s.gyro_clipped, *s.accel_clipped))

    def fused(self) -> None:
        """The estimator emitted a row (``est.row``, its state ``est.ekf.xn``)."""
        est, p = self.est, self.predictor
        if est._counts.resets != self._resets:    # a reset (or a resume) restarted the fused state
            self._resets = est._counts.resets
            p.reset()
        row, xn = est.row, est.ekf.xn
        if row is None:
            return
        # what the output takes from the fused state, copied: the output may be read from
        # another thread than the one that fuses (gateway/estimator_service.py)
        d = est.ekf.P.diagonal()
        self._fused_row, self._mode = row, est.mode
        self._sd_rate = np.sqrt(d[lay.ERROR.slice("rate")]).tolist()
        p.fused(row[lay.ROW_T], xn[lay.NOMINAL.slice("quaternion")], xn[lay.NOMINAL.slice("velocity")],
                xn[lay.NOMINAL.slice("position")], xn[lay.NOMINAL.slice("gyro_bias")],
                xn[lay.NOMINAL.slice("accel_bias")])

    def row(self) -> tuple:
        """The output as a state row (ekf/kernels/layout.py ROW, SI): the predicted t, position,
        attitude, velocity, rates (gyro less bias), temperature (the sample's); the fused sds."""
        p = self.predictor
        out = np.array(self._fused_row, dtype=float)
        out[lay.ROW_T] = p.t
        out[lay.ROW.slice("position")] = p.r_ned
        out[lay.ROW.slice("quaternion")] = p.q
        out[lay.ROW.slice("euler")] = euler_from_quat(p.q)
        out[lay.ROW.slice("velocity")] = p.body_velocity()
        out[lay.ROW.slice("rate")] = p.w_body
        if math.isfinite(self._temperature_c):
            out[lay.ROW_TEMPERATURE] = self._temperature_c
        return tuple(out.tolist())

    def vehicle_state(self):
        """:meth:`row` as a gateway.contract.schema.VehicleState (the fused state's mode, biases, rate sds)."""
        from ekf.estimator import state_message
        p = self.predictor
        return state_message(self.row(), self._sd_rate, self._mode, p.b_g.tolist(), p.b_a.tolist())
