"""The estimator on short simulated captures (tools/sim) and on hand-made sample streams:
errors vs truth, gating counters vs injected spikes, the reorder buffer and late drops,
the NaN guard, and mode switching when the thrust goes away."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ekf.estimator import Estimator
from ekf.kernels import layout as lay
from ekf.quat import euler_from_quat
from gateway.contract.config import load_config
from gateway.contract.schema import DepthSample, MotionPakSample, Tcm2Sample, ThrustSample
from tools.faults import Fault
from tools.replay import Replay
from tools.sim.run import simulate
from tools.sim.scenarios import surface_depth_m
from tools.sim.truth import Perturbation, transducer_depth_m

G = 9.80665


def _errors(rows, truth, t0, after_s):
    """Per-quantity errors (truth - estimate) and the estimate's sds, matched by sample index."""
    R = lay.row_in_degrees(np.array(rows))
    T = np.array(truth)
    kt = np.round((T[:, 0] - t0) * 100).astype(int)
    pos = {k: i for i, k in enumerate(np.round((R[:, 0] - t0) * 100).astype(int))}
    pairs = [(i, pos[k]) for i, k in enumerate(kt) if k in pos and T[i, 0] - t0 >= after_s]
    T = T[[a for a, _ in pairs]]
    R = R[[b for _, b in pairs]]
    eul = np.degrees(np.array([euler_from_quat(q) for q in T[:, 4:8]]))
    e = {}
    for j, n in enumerate(("roll", "pitch", "yaw")):
        e[n] = (((eul[:, j] - R[:, lay.ROW_EULER + j] + 180.0) % 360.0) - 180.0, R[:, lay.ROW_SD_EULER + j])
    e["depth"] = (T[:, 3] - R[:, lay.ROW_POSITION + 2], R[:, lay.ROW_SD_POSITION + 2])
    for j, n in enumerate("uvw"):
        e[n] = (T[:, 8 + j] - R[:, lay.ROW_VELOCITY + j], R[:, lay.ROW_SD_VELOCITY + j])
    return e


def _rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


@pytest.fixture(scope="module")
def survey():
    """60 s of the survey scenario (dive and the start of the first leg), replayed once."""
    out = simulate("survey", seed=3, duration_s=60.0)
    rep = Replay(load_config())
    rep.run_events(out.events)
    return out, rep


def test_filter_tracks_truth_on_a_short_survey(survey):
    out, rep = survey
    e = _errors(rep.rows, out.truth, out.t0_s, after_s=20.0)
    # Stated bounds for a 60 s run (the bench's full-length targets are tighter).
    assert _rms(e["roll"][0]) < 0.2 and _rms(e["pitch"][0]) < 0.2
    assert _rms(e["depth"][0]) < 0.02
    for n in "uvw":
        assert _rms(e[n][0]) < 0.15, n   # model-limited in the first minute (docs/estimator.md)
    # Heading before the first turn is limited by the unknown hard iron: within its sd.
    yaw, sd = e["yaw"]
    assert _rms(yaw) < 4.0
    assert np.mean(np.abs(yaw) <= 2 * sd) > 0.8
    s = rep.est.summary()
    assert s["resets"] == 0 and s["late_dropped"] == 0
    assert s["time_in_mode_s"]["model"] > 50.0


def test_the_position_sd_carries_a_velocity_error_no_sensor_sees(survey):
    """sd_x^2 = P_xx + (velocity_drift_sd_m_s (t - start))^2: the dead-reckoned position grows
    a consider term no update can shrink (currents, the model's slow errors)."""
    out, rep = survey
    R = np.array(rep.rows)
    est = rep.est
    drift = load_config().estimator.velocity_drift_sd_m_s * (R[-1, 0] - R[0, 0])
    P = est.ekf.P
    sd_x, sd_y, ex, ey = lay.ROW_SD_POSITION, lay.ROW_SD_POSITION + 1, lay.ERR_POSITION, lay.ERR_POSITION + 1
    assert R[-1, sd_x] == pytest.approx(math.sqrt(P[ex, ex] + drift ** 2), rel=1e-9)
    assert R[-1, sd_y] == pytest.approx(math.sqrt(P[ey, ey] + drift ** 2), rel=1e-9)
    assert drift > 0.5 and R[-1, sd_x] > drift


def test_rows_are_finite_and_one_per_conversion(survey):
    out, rep = survey
    R = np.array(rep.rows)
    assert np.isfinite(R).all()
    assert len(R) == rep.est.counts.conversions == rep.pushed["MotionPakSample"]
    q = R[:, 4:8]
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    assert np.all(np.diff(R[:, 0]) > 0)


def test_depth_spikes_are_gated_and_counted():
    spikes = [Fault("depth_spike", 25.0, 0.0, {"magnitude_m": 2.0}),
              Fault("depth_spike", 31.0, 0.0, {"magnitude_m": -1.5}),
              Fault("depth_spike", 37.0, 0.0, {"magnitude_m": 3.0})]
    out = simulate("survey", seed=4, duration_s=45.0, faults=spikes)
    rep = Replay(load_config())
    rep.run_events(out.events)
    injected = sum(1 for f in out.fault_log if f["kind"] == "depth_spike" and f["event"] != "scheduled")
    assert injected == 3
    assert rep.est.counts.rejected["depth"] == 3
    e = _errors(rep.rows, out.truth, out.t0_s, after_s=20.0)
    assert np.max(np.abs(e["depth"][0])) < 0.05   # the spikes never pulled the state


def test_leaving_the_water_and_coming_back_is_fused_not_gated():
    """Thrusters disabled for 30 s early in the dive: the buoyant vehicle rises 3.4 m out of
    the water (the simulator has no free surface), the gauge reads zero, and it dives back in
    at 42.7 s. The censored update (ekf/kernels/censored_depth.py gauge_posterior) keeps the depth sd as wide
    as the flight left it, so the readings as it re-enters are fused; pinning the state to zero
    at the first reading, as before, collapsed the sd and gated the 9 readings after it."""
    cfg = load_config()
    out = simulate("survey", seed=4, duration_s=50.0, faults=[Fault("thrusters_disabled", 4.0, 30.0)])
    rep = Replay(cfg)
    rep.run_events(out.events)
    transducer_m = transducer_depth_m(out.truth, cfg.sensors.depth.position_m)
    assert transducer_m.min() < -3.0 and transducer_m[-1] > 1.0    # out of the water, and back
    c = rep.est.counts
    assert c.rejected["depth"] == 0 and c.fused["depth_gate_recoveries"] == 0
    assert c.fused["depth_censored"] > 5 and c.skipped["depth_at_surface"] > 300
    e, sd = _errors(rep.rows, out.truth, out.t0_s, after_s=44.0)["depth"]
    assert np.max(np.abs(e)) < 0.03


@pytest.fixture(scope="module")
def light_water_survey():
    """60 s of the survey in water 0.1 % lighter than configured, nothing else perturbed."""
    cfg = load_config()
    light = cfg.replace(vehicle=dataclasses.replace(cfg.vehicle, water_density_kg_m3=cfg.vehicle.water_density_kg_m3 * 0.999))
    return simulate("survey", seed=2, duration_s=60.0, cfg=light, perturbation=Perturbation.none())


@pytest.mark.parametrize("scale_sd, inside", [(None, True), (0.0, False)])
def test_the_depth_sd_carries_the_water_density_error(light_water_survey, scale_sd, inside):
    """Depth is pressure over the configured water density: water 0.1 % lighter than
    configured (half fresh water's +/-0.2 % over 4-30 degC) reads 0.1 % shallow at every
    depth, which no update can see. estimator.depth_scale_sd (0.2 %/sqrt(3)) puts it in sd_z
    as a consider term: at 5 m the error (5 mm, plus the surface zero's) is inside 2 sd;
    without it (0), sd_z is the surface zero's 3 mm alone and the error is outside."""
    cfg, out = load_config(), light_water_survey
    est_cfg = cfg if scale_sd is None else cfg.replace(estimator=dataclasses.replace(cfg.estimator, depth_scale_sd=scale_sd))
    rep = Replay(est_cfg)
    rep.run_events(out.events)
    e, sd = _errors(rep.rows, out.truth, out.t0_s, after_s=40.0)["depth"]
    assert 0.004 < np.mean(e) < 0.012                     # 0.1 % of ~5 m, the estimate shallow
    assert (np.mean(np.abs(e) <= 2 * sd) > 0.9) == inside


# ---------------------------------------------------------------------- synthetic streams

def _imu(t, seq, rate=(0.0, 0.0, 0.0), f=(0.0, 0.0, -G)):
    return MotionPakSample(t_s=t, seq=seq % 256, rate_body_rad_s=list(rate), specific_force_body_m_s2=list(f),
                           temperature_c=20.0, vref_v=2.5, gyro_clipped=[False] * 3, accel_clipped=[False] * 3,
                           valid=True, partial=False)


def _tcm2(t, cfg):
    b = cfg.site.field_ned_ut   # level, heading north: the body reads the NED field
    return Tcm2Sample(t_s=t, heading_mag_rad=0.0, pitch_rad=0.0, roll_rad=0.0, field_body_ut=list(b),
                      temperature_c=20.0)


def _thrust(t, seq, force_n=(0.0,) * 5):
    return ThrustSample(t_s=t, seq=seq, demand_pct=[0] * 5, force_n=list(force_n), enabled=True, emergency_stop=False)


def _depth(t, seq, d=1.0):
    return DepthSample(t_s=t, seq=seq, depth_m=d, pressure_pa=0.0, excitation_v=2.5, valid=True)


def test_a_vehicle_floating_at_rest_keeps_its_depth():
    """60 s at the surface, at rest, thrust zero, the gauge reading zero: the readings say only
    "here or above" (skipped with the state above them, censored below), and the rest aids keep
    the model's buoyant rise out of the state: the transducer stays within 1 cm of the surface
    with a depth sd under 2 cm."""
    cfg = load_config()
    rows = []
    est = Estimator(cfg, on_state=rows.append)
    for k in range(6000):
        t = 0.01 * (k + 1)
        est.push(_imu(t, k))
        if k % 5 == 0:
            est.push(_depth(t + 0.0005, k, 0.0))
        if k % 10 == 5:
            est.push(_tcm2(t - 0.055, cfg))
        if k % 10 == 0:
            est.push(_thrust(t, k))
    est.flush()
    last = rows[-1]
    z, sd_z = last[lay.ROW_POSITION + 2], last[lay.ROW_SD_POSITION + 2]
    assert abs(z - surface_depth_m(cfg)) < 0.01 and sd_z < 0.02, (z, sd_z)
    c = est.counts
    assert c.skipped["depth_at_surface"] > 1000 and c.rejected["depth"] == 0 and est.mode == "model"


@pytest.mark.parametrize("in_loop", [True, False])
def test_reorder_buffer_fuses_in_sensor_time_and_drops_late(in_loop, monkeypatch):
    """Rows and TCM2 words in sensor-time order, the words taken by the compiled sample loop
    (in_loop) or, with that path closed, by Python."""
    if not in_loop:
        monkeypatch.setattr(Estimator, "_tcm2_in_loop", lambda self: False)
    cfg = load_config()
    fused = []                             # (sensor time, filter time before it) of each row and TCM2 word
    row_times = set()
    est = Estimator(cfg, on_state=lambda row: (fused.append((row[0], row[0])), row_times.add(row[0])))
    orig, orig_passed = est._tcm2, est.compass.passed

    def spy(s):
        fused.append((s.t_s, est.ekf.t))
        orig(s)

    def spy_loop(t):                       # a word the loop took (its filter time is not Python's to see)
        fused.append((t, None))
        orig_passed(t)
    est._tcm2 = spy
    est.compass.passed = spy_loop
    # IMU at 100 Hz; TCM2 samples pushed 55 ms after their sample time (as they arrive).
    for k in range(300):
        t = 100.0 + 0.01 * k
        est.push(_imu(t, k))
        if k % 10 == 6:
            est.push(_tcm2(t - 0.055, cfg))
        if k % 5 == 0:
            est.push(_depth(t + 0.0005, k))
    est.push(_depth(100.5, 0))          # 2.5 s late: older than the window
    est.flush()
    assert est.counts.late_dropped == 1
    times = [t for t, _ in fused]
    assert times == sorted(times)          # rows and TCM2 words went in sensor-time order
    # nothing later was fused before a word: the filter at the word's time when Python takes it
    assert all(before is None or before <= t + 1e-9 for t, before in fused)
    rows = [t for t, b in fused if b == t and t in row_times]
    assert len(rows) == 300 and len(times) == 300 + 30
    assert (sum(1 for _, b in fused if b is None) >= 25) == in_loop   # the first seeds the heading in Python
    assert est.counts.fused["magnetometer"] > 20 and est.counts.fused["depth"] > 50


@pytest.mark.parametrize("window_s", [0.1, 0.25])
def test_health_reports_what_the_reorder_window_holds(window_s):
    """queue_depth["reorder"] is the number of samples held for the window: everything newer
    than the newest sensor time less the window, at 100 Hz IMU plus 20 Hz depth."""
    cfg = load_config()
    cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, reorder_window_s=window_s))
    est = Estimator(cfg, on_state=lambda row: None)
    for k in range(200):
        t = 50.0 + 0.01 * k
        est.push(_imu(t, k))
        if k % 5 == 0:
            est.push(_depth(t + 0.0005, k))
    held = est.health(0.0).queue_depth["reorder"]
    expect = round(window_s / 0.01) * (1 + 1 / 5)
    assert abs(held - expect) <= 2, (held, expect)
    est.flush()
    assert est.health(0.0).queue_depth["reorder"] == 0


def test_nan_guard_resets_reports_and_recovers():
    cfg = load_config()
    rows = []
    est = Estimator(cfg, on_state=rows.append)
    k = 0
    for k in range(200):
        t = 10.0 + 0.01 * k
        est.push(_imu(t, k))
        if k % 10 == 0:
            est.push(_tcm2(t, cfg))
    est.ekf.P[3, 3] = math.nan        # something upstream went wrong
    for k in range(200, 600):
        t = 10.0 + 0.01 * k
        est.push(_imu(t, k))
        if k % 10 == 0:
            est.push(_tcm2(t, cfg))
    est.flush()
    assert est.counts.resets == 1
    assert "non-finite" in est.counts.last_reset_reason
    R = np.array(rows)
    assert np.isfinite(R).all()                      # nothing non-finite was published
    assert abs(R[-1, 8]) < 0.5 and abs(R[-1, 9]) < 0.5   # level again
    assert min(abs(R[-1, 10]), 360 - R[-1, 10]) < 2.0    # heading north again
    assert est.health(0.0).resets == 1


def test_mode_follows_the_thrust_command():
    """Thrusters disabled for a window, then THRUST_CMD silent: kinematic mode both times."""
    out = simulate("survey", seed=5, duration_s=40.0,
                   faults=[Fault("thrusters_disabled", 15.0, 5.0)])
    cfg = load_config()
    rep = Replay(cfg)
    modes = []
    est = rep.est
    orig = est._emitted

    def emitted(status, t, block, i):   # every row goes through here
        orig(status, t, block, i)
        modes.append((t - out.t0_s, est.mode))
    est._emitted = emitted
    silent_from = out.t0_s + 30.0
    events = [e for e in out.events if not (e[0] == "can" and e[2].arbitration_id == 0x210 and e[1] > silent_from)]
    rep.run_events(events)
    m = dict((round(t, 2), mo) for t, mo in modes)
    assert m[10.0] == "model"
    assert m[17.0] == "kinematic"          # disabled
    assert m[25.0] == "model"              # enabled again
    assert m[35.0] == "kinematic"          # silent longer than thrust_stale_s
    assert est.counts.mode_changes >= 4
    assert est.health(0.0).mode == "kinematic"
    R = np.array(rep.rows)
    assert np.isfinite(R).all()
    e = _errors(rep.rows, out.truth, out.t0_s, after_s=20.0)
    assert _rms(e["roll"][0]) < 0.3 and _rms(e["pitch"][0]) < 0.3 and _rms(e["depth"][0]) < 0.03


def test_tcm2_euler_option_runs():
    cfg = load_config()
    cfg = cfg.replace(estimator=dataclasses.replace(cfg.estimator, tcm2_fusion="euler"))
    out = simulate("survey", seed=6, duration_s=30.0)
    rep = Replay(cfg)
    rep.run_events(out.events)
    assert rep.est.counts.fused["euler"] > 200
    assert "magnetometer" not in rep.est.counts.fused
    e = _errors(rep.rows, out.truth, out.t0_s, after_s=15.0)
    assert _rms(e["roll"][0]) < 0.5 and _rms(e["pitch"][0]) < 0.5



def test_entering_model_mode_linearises_the_model_at_the_current_state():
    """The first model-mode steps propagate P with the model Jacobian of now: before the fix
    the estimator set only the cached Jacobian, so A's model blocks stayed zero (or those of
    the last model-mode stint) until the scheduled re-linearisation, model_jacobian_every
    steps later."""
    cfg = load_config()
    est = Estimator(cfg)
    ekf = est.ekf
    ekf.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    est.initialised = True
    ekf.xn[0] = 1.0   # surging at 1 m/s: quadratic drag gives a non-zero d nu_dot / d v
    est.push(_thrust(0.0, 0))
    est.flush()                        # the command taken (ekf/sample_loop.py), nothing else
    est._update_mode(0.0)
    assert est.mode == "model" and cfg.estimator.model_jacobian_every > 1
    ekf.predict_model(0.01, (0.0,) * 5)
    j_nu, _ = ekf.model.nu_dot_jacobian(np.r_[1.0, np.zeros(5)], np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(5))
    assert j_nu[0, 0] < -1.0
    np.testing.assert_allclose(ekf._A_model[0:6, 0:6], j_nu, rtol=1e-12, atol=1e-12)
