"""The estimator's two outputs give the same rows: tuples to ``on_state`` (the live service)
and a StateRows block (the replay), whether pushed one by one or with ``push_many`` in
chunks; and the per-row guard behind the compiled screen decides as the numpy sum did."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest

from conftest import FIXTURES
from ekf import conversion
from ekf import estimator as est_mod
from ekf.estimator import Estimator, StateRows
from gateway.contract.config import load_config
from tools.replay import Replay, merged_captures


def _samples(cfg, fixture):
    rep = Replay(cfg)
    out = []
    rep.est.push_many = out.extend
    rep.run_events(merged_captures(fixture / "can.log", fixture / "tcm2.log"))
    return out


def test_tuples_and_block_and_chunks_agree():
    cfg = load_config()
    samples = _samples(cfg, FIXTURES / "faults_20s")
    rows = []
    one = Estimator(cfg, on_state=rows.append)
    for s in samples:
        one.push(s)
    one.flush()
    sink = StateRows(capacity=100)            # grows on the way
    chunked = Estimator(cfg, rows=sink)
    rng = random.Random(2)
    k = 0
    while k < len(samples):
        n = rng.randint(1, 400)
        chunked.push_many(samples[k:k + n])
        k += n
    chunked.flush()
    assert len(rows) == len(sink) > 1500
    assert np.array_equal(np.array(rows), sink.values())
    assert one.summary() == chunked.summary()
    assert chunked.row is None and chunked.vehicle_state() is None   # the block holds the rows
    assert one.vehicle_state().t_s == rows[-1][0]


def _emitting_estimator():
    cfg = load_config()
    est = Estimator(cfg, on_state=lambda r: None)
    est.ekf.initialise(0.0, np.array([1.0, 0.0, 0.0, 0.0]))
    est.initialised = True
    est._held[conversion.HELD_CHECK_AGE] = 0   # a row between the periodic full checks
    return est


@pytest.mark.parametrize("poke, resets", [
    (lambda ekf: ekf.xn.__setitem__(20, 1e301), False),          # huge but finite, the sum too
    (lambda ekf: ekf.xn.__setitem__(slice(20, 23), (1.5e308, 1.5e308, -1e308)), True),   # the sum overflows
    (lambda ekf: ekf.xn.__setitem__(3, math.inf), True),
    (lambda ekf: ekf.P.__setitem__((30, 30), math.nan), True),
    (lambda ekf: ekf.P.__setitem__((12, 12), 0.0), True),
    (lambda ekf: ekf.P.__setitem__((5, 7), math.nan), False),    # off the diagonal: the periodic check's
])
def test_row_guard_decides_as_the_numpy_sum(poke, resets):
    est = _emitting_estimator()
    poke(est.ekf)
    with np.errstate(all="ignore"):
        assert est_mod._not_finite_or_pd(est.ekf.xn, est.ekf.P.diagonal()) == resets
        est._emit(1.0)
    assert est.counts.resets == int(resets)
    assert (est.row is None) == resets
