"""The compass guard (ekf/compass.py): a field that is not the site's is held out, a lasting one
is learned as a new hard iron, and on real data with a magnet the heading stays better than
the gyro alone and the published AHRS filters."""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from ekf.compass import DISTURBED, OK, RELEARNING, CompassGuard
from gateway.contract.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench import score_broad  # noqa: E402

FIELD_NED = np.array([20.0, 5.0, -50.0])   # |B| 54.1 uT, dip -67.5 deg (up: southern hemisphere)


def _guard(**kw):
    est = dataclasses.replace(load_config().estimator, **kw)
    return CompassGuard(est, FIELD_NED)


def _body(field_ned, yaw_rad):
    """The NED field seen by a level vehicle heading yaw_rad (R^T B)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([c * field_ned[0] + s * field_ned[1], -s * field_ned[0] + c * field_ned[1], field_ned[2]])


DOWN = np.array([0.0, 0.0, 1.0])


def test_checks_norm_and_dip_against_the_site_field():
    g = _guard(mag_norm_tolerance=0.05, mag_dip_tolerance_deg=3.0)
    assert g.norm_ut == pytest.approx(float(np.linalg.norm(FIELD_NED)))
    for yaw in np.radians([0.0, 77.0, 190.0, -45.0]):
        assert g.check(_body(FIELD_NED, yaw), np.zeros(3), DOWN) == ""
        assert g.check(_body(FIELD_NED * 1.08, yaw), np.zeros(3), DOWN) == "norm"
        # the same norm, the field turned 5 deg towards the vertical: only the dip tells
        tilt = math.radians(5.0)
        h, v = math.hypot(*FIELD_NED[:2]), FIELD_NED[2]
        ang = math.atan2(v, h) - tilt
        n = float(np.linalg.norm(FIELD_NED))
        steeper = np.array([*(FIELD_NED[:2] / h * n * math.cos(ang)), n * math.sin(ang)])
        assert g.check(_body(steeper, yaw), np.zeros(3), DOWN) == "dip"
        # a known hard iron is removed before the checks
        hard = np.array([6.0, -4.0, 3.0])
        assert g.check(_body(FIELD_NED, yaw) + hard, hard, DOWN) == ""
    # an unknown one shows at a heading where it adds to the field's norm or dip (at others
    # only the innovation can tell: the gate's part)
    assert g.check(_body(FIELD_NED, 0.0) + hard, np.zeros(3), DOWN) == "dip"


def test_a_lasting_disturbance_becomes_a_relearn_and_a_passing_one_does_not():
    g = _guard(mag_relearn_after_s=3.0)
    t = 0.0
    for k in range(100):                    # isolated failures, one in five words
        assert not g.outcome(t, "norm" if k % 5 == 0 else "")
        t += 0.1
    assert g.counts["relearns"] == 0 and g.counts["disturbed_norm"] == 20
    for k in range(40):                     # then every word fails
        if g.outcome(t, "dip"):
            break
        assert g.state == DISTURBED
        t += 0.1
    assert g.state == RELEARNING and g.counts["relearns"] == 1
    assert 15 <= k <= 30                    # within 3 s of failing words (3 in 4 of the window)
    # mid-dive: learned against the held heading, so a small sd is not enough before a turn
    assert g.hold_heading
    yaw0 = math.radians(170.0)
    assert not g.relearned(0.5, yaw0) and not g.relearned(0.5, yaw0 + math.radians(25.0))
    g.restart_relearning()                  # a refused reading: the turn counts again
    assert not g.relearned(0.5, -yaw0) and not g.relearned(0.5, -yaw0 - math.radians(25.0))
    assert not g.relearned(2.0, -yaw0 - math.radians(35.0)) and g.state == RELEARNING
    assert g.relearned(0.5, -yaw0 + math.radians(10.0)) and g.state == OK   # turned 35 deg (across +/-180)
    g.start_relearning("norm")              # a start beside a magnet: no heading to hold
    assert not g.hold_heading and g.relearned(0.5) and g.state == OK


def test_the_site_field_from_the_first_readings():
    g = _guard(site_field_from_start_s=2.0, site_field_start_tolerance=0.1)
    local = FIELD_NED * 0.95                # the rig's field, 5 % weaker
    for k in range(25):
        learned = g.learn_start(k * 0.1, _body(local, 0.3 * k), np.zeros(3), DOWN)
    assert learned is None and g.counts["site_field_learned"] == 1
    assert g.norm_ut == pytest.approx(0.95 * float(np.linalg.norm(FIELD_NED)), rel=1e-9)
    assert g.check(_body(local, 1.0), np.zeros(3), DOWN) == ""
    far = _guard(site_field_from_start_s=2.0, site_field_start_tolerance=0.1)
    for k in range(25):                     # a start beside a magnet: 30 % off, refused
        far.learn_start(k * 0.1, _body(FIELD_NED * 1.3, 0.0), np.zeros(3), DOWN)
    assert far.counts["site_field_refused"] == 1 and far.norm_ut == pytest.approx(float(np.linalg.norm(FIELD_NED)))


def _replay_heading(cfg, events_or_trial):
    from tools.replay import Replay
    rep = Replay(cfg)
    rep.run_events(events_or_trial)
    return np.asarray(rep.rows), rep.summary()


OFF = {"mag_norm_tolerance": 10.0, "mag_dip_tolerance_deg": 180.0, "mag_relearn_after_s": 1e5}


def _manoeuvre_with_magnet(t_s):
    """150 s of the manoeuvre with a magnet beside the TCM2 from t_s on (a new 9 uT hard iron)."""
    from tools.faults import Fault
    from tools.sim.run import simulate
    logging.disable(logging.WARNING)
    try:
        return simulate("manoeuvre", seed=3, duration_s=150.0,
                        extra_faults=[Fault("magnet", t_s, 300.0, {"field_body_ut": [7.0, -5.0, 2.0]})])
    finally:
        logging.disable(logging.NOTSET)


@pytest.fixture(scope="module")
def magnet_run():
    return _manoeuvre_with_magnet(60.0)


def _yaw_errors(out, rows, after_s):
    from bench.bench_estimator import errors, match
    cfg = load_config()
    T, R = match(rows, out.truth, out.t0_s)
    e, Tm = errors(T, R, out.t0_s, cfg.sensors.depth.position_m, after_s=after_s)
    return e["yaw"]


def test_a_magnet_mid_dive_is_held_out_then_learned(magnet_run):
    cfg = load_config()
    rows, summary = _replay_heading(cfg, magnet_run.events)
    guard = summary["estimator"]["compass"]
    held = sum(v for k, v in guard.items() if k.startswith("disturbed_"))
    assert guard["relearns"] >= 1 and held >= 20, guard
    err, sd = _yaw_errors(magnet_run, rows, 60.0)
    rms = float(np.sqrt(np.mean(err ** 2)))
    off_rows, off_summary = _replay_heading(cfg.replace(estimator=dataclasses.replace(cfg.estimator, **OFF)),
                                            magnet_run.events)
    off_err, _ = _yaw_errors(magnet_run, off_rows, 60.0)
    off_rms = float(np.sqrt(np.mean(off_err ** 2)))
    assert off_summary["estimator"]["compass"].get("relearns", 0) == 0
    # fused as it comes, the magnet turns the heading by degrees; held out and learned, not
    assert rms < 1.5 and off_rms > 2.0 * rms, (rms, off_rms)
    assert np.mean(np.abs(err) <= 2.0 * sd) >= 0.9


@pytest.mark.skipif(not score_broad.trials(), reason="../shared/data/broad not present")
@pytest.mark.parametrize("trial", ["32", "36"])
def test_broad_attached_magnet_heading_beats_the_gyro_and_every_ahrs(trial, tmp_path):
    """Real data: BROAD's trials with a magnet fixed to the IMU for the middle of the run."""
    tr = next(t for t in score_broad.trials() if t.name.startswith(trial))
    logging.disable(logging.WARNING)
    try:
        score, summary = score_broad.replay_trial(tr, out_dir=tmp_path)
    finally:
        logging.disable(logging.NOTSET)
    anchors = json.loads((tr / "anchors.json").read_text())
    heading = {k: v["heading_rmse_deg"] if isinstance(v, dict) else v[1] for k, v in anchors.items()
               if k != "tcm2_raw"}
    assert summary["estimator"]["compass"]["relearns"] >= 1
    assert score["heading_rmse_deg"] < min(heading.values()), (score, heading)


def test_a_start_beside_a_magnet_learns_it_as_hard_iron():
    """The magnet is there from the first reading: the seed fails the guard, so the heading is
    seeded wide and the hard iron is learned at once; after the compass swing the heading is
    as good as the undisturbed filter's (0.3-1 deg)."""
    out = _manoeuvre_with_magnet(0.0)
    rows, summary = _replay_heading(load_config(), out.events)
    guard = summary["estimator"]["compass"]
    assert guard["relearns"] == 1 and guard["state"] == OK, guard
    err, _ = _yaw_errors(out, rows, 60.0)
    assert float(np.sqrt(np.mean(err ** 2))) < 1.5


def test_an_earth_fixed_disturbance_mid_dive_cannot_turn_the_heading():
    """A field fixed to the earth (a hull alongside: 15 uT east for 60 s) fits a hard iron
    until the vehicle turns: learned against the gyro's held heading, every turn refuses it
    again, so the heading runs on the gyro through it (the manoeuvre's turns put the gyro's
    scale error into it: up to 12 deg, against an sd growing to 6), and the published sd
    covers the error through it and after; learned jointly, the heading was turned with an
    sd of tenths of a degree."""
    from tools.faults import Fault
    from tools.sim.run import simulate
    logging.disable(logging.WARNING)
    try:
        out = simulate("manoeuvre", seed=5, duration_s=150.0,
                       extra_faults=[Fault("mag_disturbance", 50.0, 60.0, {"field_ned_ut": [0.0, 15.0, 0.0]})])
    finally:
        logging.disable(logging.NOTSET)
    rows, summary = _replay_heading(load_config(), out.events)
    guard = summary["estimator"]["compass"]
    assert guard["relearns"] >= 1 and guard.get("relearn_restarts", 0) >= 1, guard
    err, sd = _yaw_errors(out, rows, 50.0)
    assert np.mean(np.abs(err) <= 2.0 * sd) >= 0.85, np.mean(np.abs(err) <= 2.0 * sd)
    late = err[-3000:]                      # the last 30 s: the field back, the heading found again
    assert float(np.max(np.abs(late))) < 2.0 and np.mean(np.abs(late) <= 2.0 * sd[-3000:]) >= 0.95
