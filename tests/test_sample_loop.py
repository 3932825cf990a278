"""The compiled sample loop's inputs and its robustness (ekf/sample_loop.py):

- the rows the replay builds from the CAN decoder's arrays (rows_from_decoder) are the rows of
  the sample objects the same decoder gives (Estimator._row_of), TCM2 words in the same places,
  on fixtures with lost frames, clipped axes, reference faults and restarts;
- a sample with a non-finite sensor time is counted and dropped, and the rest is fused as if
  it had not come (before, it held the reorder buffer up for good); a TCM2 word dropped late
  or for its time leaves nothing behind.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import FIXTURES
from drivers.can_decoder import CanDecoder, decode_capture, decode_capture_arrays
from drivers.tcm2 import Tcm2Parser
from ekf.kernels import layout as lay
from ekf.estimator import Estimator, StateRows
from tools.replay import rows_from_decoder
from gateway.contract.config import load_config
from gateway.contract.schema import Tcm2Sample
from tools.captures import read_capture


def _samples(cfg, name):
    """A fixture's samples as the batch decoders give them, the CAN decoder flushed."""
    d = FIXTURES / name
    can, tcm2 = CanDecoder(cfg), Tcm2Parser(cfg)
    return [s for ch in read_capture(d / "can.log", d / "tcm2.log") for s in decode_capture(can, tcm2, ch)] + \
        can.flush()


@pytest.mark.parametrize("name", ["faults_20s", "manoeuvre_20s"])
def test_decoder_rows_are_the_sample_objects_rows(name):
    cfg = load_config()
    d = FIXTURES / name
    chunks = list(read_capture(d / "can.log", d / "tcm2.log"))
    can, tcm2 = CanDecoder(cfg), Tcm2Parser(cfg)
    objects = [s for ch in chunks for s in decode_capture(can, tcm2, ch)]
    can, tcm2 = CanDecoder(cfg), Tcm2Parser(cfg)
    est = Estimator(cfg)
    from_arrays = []
    for ch in chunks:
        (O, OF), words, before = decode_capture_arrays(can, tcm2, ch)
        rows = rows_from_decoder(O, OF)
        tcm2_rows = np.array([est._row_of(s) for s in words]).reshape(-1, lay.SAMPLE_WIDTH)
        from_arrays.append(np.insert(rows, np.asarray(before, dtype=np.int64), tcm2_rows, axis=0))
    got = np.concatenate(from_arrays)
    ref = Estimator(cfg)
    want = np.array([ref._row_of(s) for s in objects])
    kinds = want[:, lay.SAMPLE_KIND]
    assert len(got) == len(want) > 2000
    assert {lay.KIND_IMU, lay.KIND_DEPTH, lay.KIND_THRUST, lay.KIND_TCM2} <= set(kinds.tolist())
    np.testing.assert_array_equal(got, want)            # TCM2 refs count up the same way in both
    if name == "faults_20s":                            # the fixture has lost frames and faults
        flags = want[kinds == lay.KIND_IMU, lay.SAMPLE_FLAGS].astype(int)
        assert (flags & 1 == 0).sum() > 5 and (flags & 2 == 0).sum() > 0


def test_non_finite_sample_time_is_counted_and_dropped():
    cfg = load_config()
    samples = _samples(cfg, "survey_15s")

    def rows_of(pushed):
        sink = StateRows()
        est = Estimator(cfg, rows=sink)
        for s in pushed:
            est.push(s)
        est.flush()
        return sink.values().copy(), est

    clean, _ = rows_of(samples)
    bad = [Tcm2Sample(t_s=x, heading_mag_rad=0.0, pitch_rad=0.0, roll_rad=0.0, field_body_ut=[20.0, 0.0, 40.0],
                      temperature_c=20.0) for x in (math.nan, math.inf, samples[0].t_s)]
    dirty = samples[:500] + bad[:1] + samples[500:900] + bad[1:] + samples[900:]   # the last 5 s late
    got, est = rows_of(dirty)
    assert est.counts.skipped["bad_time"] == 2 and est.counts.late_dropped == 1
    assert not est._objects                              # nothing kept for the dropped words
    np.testing.assert_array_equal(got, clean)


def test_depth_lock_out_reopens_the_gate_after_ten_rejections():
    """A depth step the gate rejects (the transducer's zero shifted by 2 m): the loop counts
    each rejection, and the tenth in a row hands the reading to Python, which widens the depth
    variance to the innovation and fuses it; the state then follows the new readings."""
    cfg = load_config()
    samples = _samples(cfg, "survey_15s")
    t_step = samples[0].t_s + 8.0

    def final_depth(pushed):
        sink = StateRows()
        est = Estimator(cfg, rows=sink)
        est.push_many(pushed)
        est.flush()
        return sink.values()[-1, 3], est

    clean_z, _ = final_depth(samples)
    for s in samples:
        if type(s).__name__ == "DepthSample" and s.t_s > t_step:
            s.depth_m += 2.0
    z, est = final_depth(samples)
    c = est.counts
    n = cfg.estimator.depth_gate_recovery_n
    assert c.fused["depth_gate_recoveries"] >= 1
    # the N-th rejection of a run is not counted as one: it is fused after the recovery
    assert c.rejected["depth"] == (n - 1) * c.fused["depth_gate_recoveries"]
    assert est.ekf.last_innovation["depth"].accepted       # the fused reading after the recovery
    assert abs(z - clean_z - 2.0) < 0.1                    # z follows the shifted readings


@pytest.mark.parametrize("chunk_bytes", [1500, 40_000])
def test_replay_rows_do_not_depend_on_where_the_chunks_end(chunk_bytes):
    """The replay's path (Replay.feed_chunk: decoder rows, TCM2 words placed among them, one
    loop call per chunk) gives the rows of the sample objects pushed one at a time, however
    small the chunks (a few frames each: the reorder buffer carries across every boundary)."""
    from tools.replay import Replay
    cfg = load_config()
    d = FIXTURES / "faults_20s"
    sink = StateRows()
    rep = Replay(cfg, sink=sink)
    for ch in read_capture(d / "can.log", d / "tcm2.log", chunk_bytes=chunk_bytes):
        rep.feed_chunk(ch)
    rep.finish()
    rows = []
    one = Estimator(cfg, on_state=rows.append)
    for s in _samples(cfg, "faults_20s"):
        one.push(s)
    one.flush()
    assert len(rows) == len(sink) > 1500
    np.testing.assert_array_equal(sink.values(), np.array(rows))
    assert rep.est.summary() == one.summary()
