"""The output predictor (ekf/output_predictor.py): the fused state carried forward to the
newest conversion with the IMU, and corrected towards the fused state without jumps.

Synthetic motion with an exact IMU: constant body rates and body velocity (a helix), the
accelerometer at a lever arm, gravity; the fused state is the truth 100 ms late."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ekf.output_predictor import MAX_GAP_S, OutputPredictor
from ekf.quat import euler_from_quat, quat_conj, quat_exp, quat_mult, quat_to_rot

G = 9.81
DT = 0.01
DELAY_S = 0.1
NO_BIAS = np.zeros(3)
NO_BIAS.flags.writeable = False


class Helix:
    """Truth of a body turning at w_b (rad/s, body) while moving at v_b (m/s, body)."""

    def __init__(self, w_b, v_b, q0, r_a, alpha=0.0):
        """``alpha``: angular acceleration along w_b's axis, rad/s^2 (w = w_b + alpha t u)."""
        self.w_b, self.v_b = np.array(w_b, float), np.array(v_b, float)
        self.u = self.w_b / np.linalg.norm(self.w_b)
        self.alpha = alpha
        self.q0, self.r_a = np.array(q0, float) / np.linalg.norm(q0), np.array(r_a, float)
        self._fine = 1e-4
        self._r = {0: np.zeros(3)}

    def w(self, t):
        return self.w_b + self.alpha * t * self.u

    def q(self, t):
        return quat_mult(self.q0, quat_exp(self.w_b * t + 0.5 * self.alpha * t * t * self.u))

    def v_ned(self, t):
        return quat_to_rot(self.q(t)) @ self.v_b

    def r_ned(self, t):
        """Position by fine trapezoidal integration (memoised on the 10 ms grid)."""
        k = int(round(t / DT))
        if k not in self._r:
            r = self.r_ned((k - 1) * DT)
            n = int(round(DT / self._fine))
            ts = (k - 1) * DT + self._fine * np.arange(n + 1)
            vs = np.array([self.v_ned(x) for x in ts])
            self._r[k] = r + np.trapezoid(vs, dx=self._fine, axis=0)
        return self._r[k]

    def imu(self, t, b_g=NO_BIAS, b_a=NO_BIAS):
        w = self.w(t)
        R = quat_to_rot(self.q(t))
        f = (np.cross(w, self.v_b) + np.cross(self.alpha * self.u, self.r_a) + np.cross(w, np.cross(w, self.r_a))
             - G * R.T @ np.array([0.0, 0.0, 1.0]))
        return w + b_g, f + b_a


def fused_args(h: Helix, t, b_g=NO_BIAS, b_a=NO_BIAS, dr=NO_BIAS, dq=None):
    q = h.q(t) if dq is None else quat_mult(h.q(t), dq)
    return t, q, quat_to_rot(q).T @ h.v_ned(t), h.r_ned(t) + dr, b_g, b_a


def run(h, n, p, t_fused_from=0, b_g=NO_BIAS, b_a=NO_BIAS, fused_kw=None):
    """n conversions; the fused state (truth, or truth with fused_kw's offsets) 100 ms late."""
    lag = int(round(DELAY_S / DT))
    outs = []
    for k in range(n):
        t = k * DT
        p.imu(t, *h.imu(t, b_g, b_a))
        if k - lag >= t_fused_from:
            p.fused(*fused_args(h, (k - lag) * DT, b_g, b_a, **(fused_kw or {})))
        outs.append((t, p.aligned, p.q.copy(), p.v_ned.copy(), p.r_ned.copy()))
    return outs


@pytest.mark.parametrize("w_b,v_b,q0,r_a,alpha", [
    ((0.0, 0.0, 0.3), (0.8, 0.0, 0.0), (1, 0, 0, 0), (0.2, 0.0, 0.1), 0.0),
    ((0.1, -0.05, -0.4), (0.5, 0.2, -0.1), (0.9, 0.1, -0.3, 0.2), (-0.1, 0.3, -0.2), 0.0),
    # speeding up its turn: the accelerometer at the lever arm feels dw/dt x r_a too
    ((0.0, 0.2, -0.1), (0.4, 0.0, 0.2), (0.8, -0.2, 0.1, 0.4), (0.2, 0.0, -0.3), 0.3),
])
def test_the_output_is_at_the_newest_conversion(w_b, v_b, q0, r_a, alpha):
    h = Helix(w_b, v_b, q0, r_a, alpha)
    b_g, b_a = np.array([0.01, -0.02, 0.005]), np.array([0.05, 0.1, -0.08])
    p = OutputPredictor(G, r_a, 0.25, 0.25)
    outs = run(h, 300, p, b_g=b_g, b_a=b_a)
    assert not outs[5][1] and outs[20][1]   # aligned at the first fused state, 100 ms in
    for t, _, q, v, r in outs[20:]:
        ang = 2 * math.degrees(math.acos(min(1.0, abs(float(q @ h.q(t))))))
        assert ang < 1e-4, t
        assert np.linalg.norm(v - h.v_ned(t)) < 1e-3
        assert np.linalg.norm(r - h.r_ned(t)) < 5e-4
    # without the predictor the state is the fused one, 100 ms old: metres of turn and travel
    t = 2.99
    assert np.linalg.norm(h.r_ned(t - DELAY_S) - h.r_ned(t)) > 0.04


def test_a_late_measurement_moves_the_output_smoothly():
    """The fused position jumps 0.5 m north and the yaw 4 deg: the output follows within
    ~1 s, at most a few percent of the step per conversion."""
    h = Helix((0.0, 0.0, 0.2), (0.6, 0.0, 0.0), (1, 0, 0, 0), (0.0, 0.0, 0.0))
    p = OutputPredictor(G, (0, 0, 0), 0.25, 0.25)
    run(h, 100, p)
    step = np.array([0.5, 0.0, 0.0])
    dq = quat_exp(np.radians([0.0, 0.0, 4.0]))
    lag = int(round(DELAY_S / DT))
    prev_r, prev_yaw, jumps_r, jumps_yaw = None, None, [], []
    for k in range(100, 400):
        t = k * DT
        p.imu(t, *h.imu(t))
        p.fused(*fused_args(h, (k - lag) * DT, dr=step, dq=dq))
        off_r = p.r_ned - h.r_ned(t)
        off_yaw = math.degrees(euler_from_quat(quat_mult(quat_conj(h.q(t)), p.q))[2])
        if prev_r is not None:
            jumps_r.append(np.linalg.norm(off_r - prev_r))
            jumps_yaw.append(abs(off_yaw - prev_yaw))
        prev_r, prev_yaw = off_r, off_yaw
    assert max(jumps_r) < 0.05 * 0.5          # no conversion moves it by more than 5 % of the step
    assert max(jumps_yaw) < 0.1 * 4.0
    assert np.linalg.norm(prev_r - step) < 0.05 * 0.5     # and after 3 s it is there (the PI overshoots a little)
    assert abs(prev_yaw - 4.0) < 0.05


def test_a_gap_or_a_reset_realigns_on_the_fused_state():
    h = Helix((0.0, 0.1, 0.0), (0.3, 0.0, 0.1), (1, 0, 0, 0), (0, 0, 0))
    p = OutputPredictor(G, (0, 0, 0), 0.25, 0.25)
    run(h, 50, p)
    assert p.aligned
    t = 49 * DT + MAX_GAP_S + 0.05
    p.imu(t, *h.imu(t))
    assert not p.aligned and p.realignments == 1
    p.fused(*fused_args(h, t))
    assert p.aligned and np.linalg.norm(p.r_ned - h.r_ned(round(t / DT) * DT)) < 1e-3
    p.reset()
    assert not p.aligned
    assert p.imu(t + DT, *h.imu(t + DT)) is False


class _Bus:
    def __init__(self):
        self.msgs = []

    def publish(self, msg, **names):
        self.msgs.append(msg)


@pytest.mark.parametrize("predictor", [True, False])
def test_the_service_publishes_the_current_state_and_the_fused_one_apart(cfg, predictor):
    """With the predictor each MotionPak sample is answered at once by a state at its own
    sensor time, the fused state going out on state/delayed a reorder window later; without
    it the state is the fused one, as before."""
    import dataclasses

    from gateway.contract.schema import DelayedVehicleState, MotionPakSample, VehicleState
    from gateway.services.estimator_service import EstimatorService
    from tools.replay import decode_events
    from tools.sim.run import simulate
    cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, output_predictor=predictor))
    samples = decode_events(cfg, simulate("manoeuvre", seed=5, duration_s=8.0).events)
    svc = EstimatorService(cfg, _Bus())
    fused_kind = DelayedVehicleState if predictor else VehicleState
    lags, answered, imu = [], 0, 0     # lags: newest conversion less the fused state's time
    for s in samples:
        svc.clock = lambda t=s.t_s: t
        n = len(svc.bus.msgs)
        svc.receive(s)
        if isinstance(s, MotionPakSample):
            imu += 1
            now = svc.bus.msgs[n:]
            if now:
                answered += 1
                assert type(now[-1]) is VehicleState and now[-1].t_s == s.t_s   # at once, at its time
        n = len(svc.bus.msgs)
        while not svc.inbox.empty():
            svc.handle(svc.inbox.get())
        if isinstance(s, MotionPakSample):
            lags += [s.t_s - m.t_s for m in svc.bus.msgs[n:] if type(m) is fused_kind]
    delayed = [m for m in svc.bus.msgs if type(m) is DelayedVehicleState]
    window = cfg.estimator.reorder_window_s
    if predictor:
        assert answered >= imu - 20 and delayed        # every conversion after the first fused one
        assert min(lags) >= window - 0.011             # the fused state: a window behind
    else:
        assert answered == 0 and not delayed           # the state comes from the worker, fused
        assert min(lags) >= window - 0.011


def test_replay_writes_the_predicted_state_beside_the_fused_one(tmp_path):
    """kambara replay --predicted-out: the same columns, a row per conversion at its own time;
    --out stays the fused state, the same bytes as without the option."""
    from pathlib import Path

    from gateway.cli import main
    fx = Path(__file__).resolve().parents[1] / "fixtures" / "manoeuvre_20s"
    args = ["replay", "--can", str(fx / "can.log"), "--tcm2", str(fx / "tcm2.log"), "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "plain.csv")]) == 0
    assert main([*args, "--out", str(tmp_path / "fused.csv"), "--predicted-out", str(tmp_path / "pred.csv")]) == 0
    assert (tmp_path / "plain.csv").read_bytes() == (tmp_path / "fused.csv").read_bytes()
    fused = (tmp_path / "fused.csv").read_text().splitlines()
    pred = (tmp_path / "pred.csv").read_text().splitlines()
    assert pred[0] == fused[0]
    t_f = [float(r.split(",")[0]) for r in fused[1:]]
    t_p = [float(r.split(",")[0]) for r in pred[1:]]
    assert len(t_f) - 20 <= len(t_p) <= len(t_f) and set(t_p) <= set(t_f)
    f = np.array([[float(x) for x in r.split(",")] for r in fused[1:]])
    p = np.array([[float(x) for x in r.split(",")] for r in pred[1:]])
    at = {t: k for k, t in enumerate(t_f)}
    same = f[[at[t] for t in t_p]]
    # after the start (heading seeded, filter converging): the same vehicle as the fused state
    # at the same time, within what 0.1 s more of measurements teaches the filter
    on = p[:, 0] - t_f[0] > 5.0
    assert np.abs(p[on, 1:4] - same[on, 1:4]).max() < 0.25
    assert np.abs((p[on, 8:11] - same[on, 8:11] + 180.0) % 360.0 - 180.0).max() < 1.0
    assert np.abs(p[on, 11:14] - same[on, 11:14]).max() < 0.1
