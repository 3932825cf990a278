"""TCM2 words in the compiled sample loop (ekf/sample_loop.py release_tcm2): the words the
heading logic has nothing to decide about are taken there, the others by Python
(ekf/estimator.py Estimator._tcm2), and a replay gives the same state, bit for bit, and the same
counts as with every word in Python, through the compass guard's disturbances, its
re-learning and the gate's refusals."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from ekf.compass import CompassGuard
from ekf.estimator import Estimator, StateRows
from gateway.contract.config import load_config
from tests.conftest import FIXTURES, SHARED
from tools.replay import Replay, replay_files

BROAD_MAGNET = SHARED / "data" / "broad" / "32_disturbed_attached_magnet_1cm"


def _replay_rows(monkeypatch, cfg, can, tcm2, in_loop: bool):
    """(state rows, summary, compass guard counts and state, words the loop took) of a replay."""
    from tools.captures import read_capture
    taken = []
    with monkeypatch.context() as m:
        if not in_loop:
            m.setattr(Estimator, "_tcm2_in_loop", lambda self: False)
        orig = CompassGuard.passed
        m.setattr(CompassGuard, "passed", lambda self, t: (taken.append(t), orig(self, t)))
        sink = StateRows()
        rep = Replay(cfg, sink=sink)
        for chunk in read_capture(can, tcm2):
            rep.feed_chunk(chunk)
        rep.finish()
    return sink.values().copy(), rep.summary(), dict(rep.est.compass.counts), rep.est.compass.state, taken


@pytest.mark.parametrize("name", ["faults_20s", "manoeuvre_20s", "survey_15s"])
def test_the_loop_takes_the_words_and_changes_nothing(name, monkeypatch, tmp_path):
    logging.disable(logging.WARNING)
    try:
        cfg = load_config()
        fx = FIXTURES / name
        outs = {}
        for in_loop in (True, False):
            with monkeypatch.context() as m:
                if not in_loop:
                    m.setattr(Estimator, "_tcm2_in_loop", lambda self: False)
                taken = []
                orig = CompassGuard.passed
                m.setattr(CompassGuard, "passed", lambda self, t: (taken.append(t), orig(self, t)))
                out = tmp_path / f"{in_loop}.csv"
                s = replay_files(cfg, fx / "can.log", fx / "tcm2.log", out, progress=False)
                s.pop("wall_s"), s.pop("speed_x_real_time")
                outs[in_loop] = (out.read_bytes(), s, taken)
    finally:
        logging.disable(logging.NOTSET)
    (csv_loop, s_loop, taken_loop), (csv_py, s_py, taken_py) = outs[True], outs[False]
    assert csv_loop == csv_py
    assert s_loop == s_py
    words = s_py["estimator"]["fused"].get("magnetometer", 0)
    assert taken_py == [] and len(taken_loop) >= 0.9 * words > 50


@pytest.mark.skipif(not BROAD_MAGNET.is_dir(), reason="BROAD data not in ../shared/data")
def test_a_magnet_on_the_compass_goes_through_python_and_back(monkeypatch):
    """BROAD trial 32 (a magnet 1 cm from the magnetometer): the guard's disturbance and its
    re-learning are Python's, the undisturbed stretches the loop's, the state the same."""
    cfg = load_config(FIXTURES / "broad-rig.toml")
    logging.disable(logging.WARNING)
    try:
        runs = {k: _replay_rows(monkeypatch, cfg, BROAD_MAGNET / "can.log", BROAD_MAGNET / "tcm2.log", k)
                for k in (True, False)}
    finally:
        logging.disable(logging.NOTSET)
    rows_loop, s_loop, counts_loop, state_loop, taken_loop = runs[True]
    rows_py, s_py, counts_py, state_py, taken_py = runs[False]
    assert len(rows_loop) > 10000 and np.array_equal(rows_loop, rows_py, equal_nan=True)
    assert s_loop == s_py and counts_loop == counts_py and state_loop == state_py
    assert counts_py.get("relearns", 0) >= 1 and sum(v for k, v in counts_py.items() if k.startswith("disturbed_")) > 10
    fused = s_py["estimator"]["fused"]["magnetometer"]
    assert taken_py == [] and 0.3 * fused < len(taken_loop) < fused   # both paths took words
