"""A restarted estimator resumes from its checkpoint: position, heading and biases continue
with their sds grown for the gap, and the restart is counted as a reset; without one it says
it started cold (and starts at the origin, as before)."""
from __future__ import annotations

import math
import re

import numpy as np

from gateway.services.estimator_service import EstimatorService
from gateway.contract.schema import VehicleState
from tools.replay import decode_events
from tools.sim.run import simulate


class _Bus:
    def __init__(self):
        self.msgs = []

    def publish(self, msg, **names):
        self.msgs.append(msg)


def _feed(svc, samples):
    for s in samples:
        svc.clock = lambda t=s.t_s: t
        svc.receive(s)
        while not svc.inbox.empty():
            svc.handle(svc.inbox.get())


def _states(svc):
    return [m for m in svc.bus.msgs if isinstance(m, VehicleState)]


def test_a_restart_resumes_from_the_checkpoint(cfg, tmp_path):
    samples = decode_events(cfg, simulate("survey", seed=3, duration_s=14.0).events)
    t0 = samples[0].t_s
    first = [s for s in samples if s.t_s < t0 + 10.0]
    later = [s for s in samples if s.t_s >= t0 + 11.0]          # a 1 s gap: the restart
    ref = EstimatorService(cfg, _Bus())                          # the estimator that never stopped
    _feed(ref, samples)
    path = tmp_path / "ck.npz"
    a = EstimatorService(cfg, _Bus(), checkpoint_file=str(path))
    _feed(a, first)
    a.save_checkpoint()
    last = _states(a)[-1]
    b = EstimatorService(cfg, _Bus(), checkpoint_file=str(path))
    _feed(b, later)
    resumed = _states(b)
    st = resumed[0]
    truth = next(s for s in _states(ref) if s.t_s >= st.t_s)
    # the gap: 1 s of samples, and the reorder window the first estimator still held
    assert re.fullmatch(r"resumed from the checkpoint after a 1\.[01]\d s gap", b.started), b.started
    assert b.est.counts.resets == 1
    assert b.est.counts.last_reset_reason == b.started
    moved = math.dist(last.position_ned_m, truth.position_ned_m)
    assert moved > 0.3                                           # it did move in the gap
    assert math.dist(st.position_ned_m[:2], truth.position_ned_m[:2]) < 0.3 + 0.6 * moved
    assert st.sd_position_m[0] > last.sd_position_m[0] + 0.5     # grown by ~ (speed + 0.5 m/s) * 1 s
    yaw_err = math.remainder(st.euler_rad[2] - truth.euler_rad[2], 2 * math.pi)
    assert abs(yaw_err) < math.radians(3) and st.sd_euler_rad[2] < math.radians(10)   # not 0 +/- 180 deg
    assert np.allclose(st.gyro_bias_rad_s, last.gyro_bias_rad_s, atol=1e-4)
    # and it keeps going: still with the reference a few seconds on
    end = resumed[-1]
    ref_end = next(s for s in _states(ref) if s.t_s >= end.t_s)
    assert math.dist(end.position_ned_m[:2], ref_end.position_ned_m[:2]) < 1.0
    b.publish_health()
    assert b.bus.msgs[-1].started == b.started and b.bus.msgs[-1].resets == 1


def test_without_a_checkpoint_it_says_cold_start(cfg, tmp_path):
    samples = decode_events(cfg, simulate("survey", seed=3, duration_s=2.0).events)
    svc = EstimatorService(cfg, _Bus(), checkpoint_file=str(tmp_path / "none.npz"))
    _feed(svc, samples)
    assert svc.started == f"cold start: no checkpoint at {tmp_path / 'none.npz'}"
    assert svc.est.counts.resets == 0 and len(_states(svc)) > 100
    old = tmp_path / "old.npz"
    svc.save_checkpoint()
    svc.checkpoint_file = str(old)
    svc.save_checkpoint()
    late = decode_events(cfg, simulate("survey", seed=3, duration_s=2.0, t0_s=samples[0].t_s + 600).events)
    again = EstimatorService(cfg, _Bus(), checkpoint_file=str(old))
    _feed(again, late)
    assert again.started.startswith("cold start: checkpoint") and "s old" in again.started
    assert abs(_states(again)[-1].position_ned_m[0]) < 0.5 and again.est.counts.resets == 0
