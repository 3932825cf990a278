"""A parameter set over MAVLink reaches the running estimator and applies live: the filter
takes the new value, keeps its state and covariance, and the gate behaves by the new value."""
import math
import time

import numpy as np

from conftest import FIXTURES
from gateway.services.estimator_service import EstimatorService
from gateway.contract.service_kinds import ParamChange
from gateway.services.mavlink.params import apply_change
from tools.replay import Replay
from tools.captures import read_can_log, read_serial_log


def _run_fixture(rep, fixture):
    events = [("can", m.timestamp, m) for m in read_can_log(fixture / "can.log")]
    events += [("tcm2", t, None, text) for t, text in read_serial_log(fixture / "tcm2.log")]
    events.sort(key=lambda e: e[1])
    rep.run_events(events)


def _change(key, value, name="KMB_TEST"):
    return ParamChange(t_s=time.time(), name=name, key=key, value=value, previous=0.0, source="test",
                       persisted=False)


def test_retune_keeps_state_and_changes_what_the_key_drives(cfg):
    rep = Replay(cfg)
    _run_fixture(rep, FIXTURES / "survey_15s")
    est = rep.est
    x, P, counts = est.ekf.xn.copy(), est.ekf.P.copy(), est.counts
    gate_before = est.ekf.gate_p
    changed = est.retune(apply_change(cfg, _change("estimator.gate_probability", 0.99)))
    assert "gate_p" in changed and est.ekf.gate_p == 0.99 != gate_before
    assert np.array_equal(est.ekf.xn, x) and np.array_equal(est.ekf.P, P) and est.counts is counts
    # The declination drives the estimator's heading output, nothing in the filter state.
    changed = est.retune(apply_change(est.cfg, _change("site.declination_deg", 5.0)))
    assert math.isclose(est.decl, math.radians(5.0)) and "decl" in changed
    assert np.array_equal(est.ekf.xn, x)
    # Noise densities reach the process noise.
    q_before = est.ekf.q_gyro
    est.retune(apply_change(est.cfg, _change("sensors.motionpak.gyro_noise_density_rad_s_sqrt_hz", 0.001)))
    assert math.isclose(est.ekf.q_gyro, q_before * 4.0)


def test_param_change_on_zenoh_is_applied_by_the_service(cfg, zenoh_pair):
    a, b, _ = zenoh_pair
    svc = EstimatorService(cfg, b)
    svc.subscribe()
    time.sleep(0.3)
    a.publish(_change("estimator.gate_probability", 0.995, "KMB_EST_GATE_P"))
    a.publish(_change("estimator.no_such_key", 1.0))  # not a MAVLink parameter: refused, counted, not fatal
    deadline = time.time() + 5.0
    while svc.params_applied + svc.rejections.total() < 2 and time.time() < deadline:
        try:
            svc.handle(svc.inbox.get(timeout=0.1))
        except Exception:
            pass
    assert svc.params_applied == 1 and svc.rejections.counts["params/not_a_mavlink_parameter"] == 1
    assert svc.est.ekf.gate_p == 0.995 and svc.cfg.estimator.gate_probability == 0.995


def test_a_retune_that_raises_is_counted_and_the_service_keeps_its_config(cfg):
    from gateway.contract.service_kinds import ParamChange

    class _NoBus:
        def publish(self, msg, **names):
            pass

    svc = EstimatorService(cfg, _NoBus())

    def broken(new_cfg):
        raise RuntimeError("retune bug")
    svc.est.retune = broken
    before = cfg.estimator.process_noise_scale
    svc.handle(ParamChange(0.0, "KMB_EST_Q_SCALE", "estimator.process_noise_scale", before * 2, before, "t", False))
    assert svc.errors == 1 and svc.params_applied == 0
    assert svc.cfg.estimator.process_noise_scale == before


def test_a_retune_keeps_the_compass_guards_state_and_takes_its_tolerances():
    import dataclasses
    from ekf.compass import RELEARNING
    from ekf.estimator import Estimator
    from gateway.contract.config import load_config
    cfg = load_config()
    est = Estimator(cfg)
    est.compass.start_relearning("norm")
    est.compass.set_field(est.compass.field_ned_ut * 0.97)   # as if learned at the start
    learned = est.compass.norm_ut
    new = cfg.replace(estimator=dataclasses.replace(cfg.estimator, mag_norm_tolerance=0.03))
    changed = est.retune(new)
    assert "compass.norm_tol" in changed
    assert est.compass.norm_tol == 0.03 and est.compass.state == RELEARNING
    assert est.compass.counts["relearns"] == 1 and est.compass.norm_ut == learned
