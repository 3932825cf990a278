"""The compass calibration carried from one dive to the next (gateway/services/compass_keep.py):
the algebra against the drivers' inversion, the refusals, the overlay as a configuration,
and a simulated dive with turns that learns the truth vehicle's hard iron."""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from drivers.tcm2 import Tcm2Parser
from ekf.filter import EBM, ESI, NBM, NSI, KambaraEKF
from gateway.contract.config import load_config
from gateway.services import compass_keep as compass


def _filter_with_residuals(cfg, b_m, e, sd_bm=0.05, sd_e=0.001):
    ekf = KambaraEKF(cfg)
    ekf.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    ekf.xn[NBM] = b_m
    ekf.xn[NSI] = e
    ekf.P[EBM, EBM] = np.eye(3) * sd_bm ** 2
    ekf.P[ESI, ESI] = np.eye(6) * sd_e ** 2
    return cfg, ekf


def _drivers_field(cfg, module_reading_ut):
    """What the TCM2 driver publishes for a reading already in {B} (the inversion it applies)."""
    p = Tcm2Parser(cfg)
    return p.soft_inv @ (np.asarray(module_reading_ut) - p.hard)


@pytest.mark.parametrize("soft", [np.eye(3), np.array([[1.03, 0.01, -0.02], [0.01, 0.98, 0.015], [-0.02, 0.015, 1.01]])])
def test_new_calibration_removes_the_learned_residual(tmp_path, soft):
    base = load_config()
    cfg = base.replace(calibration=dataclasses.replace(base.calibration, mag_hard_iron_ut=np.array([3.0, -2.0, 1.5]),
                                                       mag_soft_iron=soft))
    b_m = np.array([0.8, -1.3, 0.4])
    e = np.array([0.012, -0.008, 0.004, 0.003, -0.005, 0.002])   # xx yy zz xy xz yz
    cfg, ekf = _filter_with_residuals(cfg, b_m, e)
    fit = compass.fit_from_filter(cfg, ekf)
    E = np.array([[e[0], e[3], e[4]], [e[3], e[1], e[5]], [e[4], e[5], e[2]]])
    rng = np.random.default_rng(3)
    path = tmp_path / "compass.toml"
    path.write_text(compass.compass_toml(fit, "kambara"))
    new_cfg = load_config(path)
    for _ in range(20):
        b = rng.normal(size=3) * 30.0            # the earth's field in {B}, uT
        # the module reads what the old calibration plus the filter's residuals say it reads
        v = soft @ ((np.eye(3) + E) @ b + b_m) + cfg.calibration.mag_hard_iron_ut
        # the old calibration leaves the residual; the new one leaves (almost) none
        assert np.abs(_drivers_field(cfg, v) - b).max() > 0.3
        err = np.abs(_drivers_field(new_cfg, v) - b).max()
        # exact for S = I; the symmetrisation of S (I + E) costs second order in (S - I) E
        assert err < (1e-9 if np.array_equal(soft, np.eye(3)) else 0.02), err
    assert new_cfg.estimator.mag_bias_sd_ut == pytest.approx(0.05)
    assert new_cfg.estimator.mag_soft_iron_sd == pytest.approx(0.001)
    # everything else is the configuration it extends
    assert new_cfg.vehicle.mass_kg == base.vehicle.mass_kg
    assert new_cfg.estimator.gate_probability == base.estimator.gate_probability


def test_refuses_a_dive_that_did_not_turn():
    cfg = load_config()
    _, ekf = _filter_with_residuals(cfg, np.zeros(3), np.zeros(6), sd_bm=1.5)
    fit = compass.fit_from_filter(cfg, ekf)
    with pytest.raises(compass.CompassCalError, match="did not turn enough"):
        compass.check(fit, fused_magnetometer=500)
    _, ekf = _filter_with_residuals(cfg, np.zeros(3), np.zeros(6), sd_bm=0.05)
    with pytest.raises(compass.CompassCalError, match="no magnetometer"):
        compass.check(compass.fit_from_filter(cfg, ekf), fused_magnetometer=0)
    ekf.xn[NBM] = np.nan
    with pytest.raises(compass.CompassCalError, match="not finite"):
        compass.check(compass.fit_from_filter(cfg, ekf), fused_magnetometer=10)


def _replay_cli(*argv):
    import argparse
    from tools import replay
    ap = argparse.ArgumentParser()
    replay.add_arguments(ap)
    return replay.run(ap.parse_args([str(a) for a in argv]))


def test_a_dive_with_turns_learns_the_truth_hard_iron(tmp_path, capsys):
    """`kambara replay --compass-out` on 60 s of the manoeuvre (its heading steps, the
    compass swing, are its first 10 s after the surface hold): the learned calibration about halves
    the error of the nominal one against the truth vehicle's (the simulator draws +/-1 uT per
    axis, ICD section 5), and the overlay loads as the next dive's configuration."""
    from tools.sim.cli import write_outputs
    from tools.sim.run import Simulation
    logging.disable(logging.WARNING)
    try:
        sim = Simulation("manoeuvre", 4, 60.0)
        write_outputs(sim, tmp_path)
        rc = _replay_cli("--can", tmp_path / "can.log", "--tcm2", tmp_path / "tcm2.log", "--out",
                         tmp_path / "state.csv", "--no-progress", "--compass-out", tmp_path / "compass.toml")
    finally:
        logging.disable(logging.NOTSET)
    assert rc == 0, capsys.readouterr().err
    cfg = load_config()
    warm = load_config(tmp_path / "compass.toml")
    truth_h = np.asarray(sim.params.cfg.calibration.mag_hard_iron_ut)
    before = np.abs(truth_h - cfg.calibration.mag_hard_iron_ut)[:2].max()
    error = np.abs(truth_h - warm.calibration.mag_hard_iron_ut)
    # one 60 s run: about half the error, and every axis inside 2 of the sds it writes
    assert before > 0.5 and error[:2].max() < 0.55 * before, (before, error, truth_h, warm.calibration.mag_hard_iron_ut)
    assert np.all(error < 2.0 * warm.estimator.mag_bias_sd_ut), error
    assert warm.estimator.mag_bias_sd_ut < 0.5 * cfg.estimator.mag_bias_sd_ut


def test_a_dive_without_turns_writes_no_calibration(tmp_path, capsys):
    """The 15 s survey fixture holds one heading: refused with the reason, nothing written."""
    from pathlib import Path
    fx = Path(__file__).resolve().parents[1] / "fixtures" / "survey_15s"
    logging.disable(logging.WARNING)
    try:
        rc = _replay_cli("--can", fx / "can.log", "--tcm2", fx / "tcm2.log", "--out", tmp_path / "state.csv",
                         "--no-progress", "--compass-out", tmp_path / "compass.toml")
    finally:
        logging.disable(logging.NOTSET)
    assert rc == 1 and "did not turn enough" in capsys.readouterr().err
    assert not (tmp_path / "compass.toml").exists() and (tmp_path / "state.csv").stat().st_size > 0


def test_the_live_estimator_keeps_what_it_learned_and_the_next_start_applies_it(tmp_path, zenoh_pair, caplog):
    """estimator.compass_file: the estimator service, at its stop, writes the calibration its
    run learned (60 s of the manoeuvre, which turns), and `kambara run` starts the next run
    with it (gateway/services/service.py with_kept_compass): the truth vehicle's hard iron, narrower
    priors, nothing else changed. A run that learned nothing keeps the file as it was; a file
    that is not a compass overlay is logged and left out."""
    from gateway.contract.config import load_raw
    from gateway.services.estimator_service import EstimatorService
    from gateway.services.service import with_kept_compass
    from tools.replay import decode_events
    from tools.sim.run import Simulation
    keep = tmp_path / "state" / "compass.toml"
    base = load_config()
    cfg = base.replace(estimator=dataclasses.replace(base.estimator, compass_file=str(keep)))
    sim = Simulation("manoeuvre", 4, 60.0)
    svc = EstimatorService(cfg, zenoh_pair[0])
    logging.disable(logging.WARNING)
    try:
        for s in decode_events(cfg, sim.events()):
            svc.handle(s)
    finally:
        logging.disable(logging.NOTSET)
    assert svc.errors == 0 and svc.est.counts.conversions > 5000
    with caplog.at_level(logging.INFO):
        svc.keep_compass()
    assert "compass calibration kept in" in caplog.text
    fit = compass.learned(cfg, svc.est.ekf, svc.est.counts.fused["magnetometer"])
    tables = load_raw(load_config().source)
    tables["estimator"]["compass_file"] = str(keep)
    _, warm = with_kept_compass(tables, cfg)
    np.testing.assert_allclose(warm.calibration.mag_hard_iron_ut, fit.hard_iron_ut, atol=1e-6)
    truth_h = np.asarray(sim.params.cfg.calibration.mag_hard_iron_ut)
    assert np.abs(truth_h - warm.calibration.mag_hard_iron_ut)[:2].max() < \
        0.4 * np.abs(truth_h - cfg.calibration.mag_hard_iron_ut)[:2].max()
    assert warm.estimator.mag_bias_sd_ut < 0.5 * cfg.estimator.mag_bias_sd_ut
    assert (warm.vehicle.mass_kg, warm.site.field_ut, warm.estimator.gate_probability) == \
        (cfg.vehicle.mass_kg, cfg.site.field_ut, cfg.estimator.gate_probability)   # nothing else
    # a run that learned nothing (no magnetometer reading fused) leaves the file alone
    written = keep.read_text()
    idle = EstimatorService(cfg, zenoh_pair[0])
    with caplog.at_level(logging.INFO):
        idle.keep_compass()
    assert "compass calibration not kept: no magnetometer" in caplog.text and keep.read_text() == written
    # not an overlay: logged, the configured calibration stands
    keep.write_text("[calibration]\nmag_hard_iron_ut = [1.0, 2.0]\n")
    with caplog.at_level(logging.WARNING):
        same_tables, same = with_kept_compass(tables, cfg)
    assert "not applied" in caplog.text and same is cfg and same_tables is tables
