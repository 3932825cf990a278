"""The estimator's reorder buffer (ekf/sample_loop.py push, releasable, pop: what its compiled
loop runs) releases samples in the order of a heap keyed on (sensor time, kind priority,
arrival), each once the newest sensor time is the window ahead: random arrival jitter, ties in
time and priority, samples older than everything already released, a buffer that has to
compact and one that fills."""
from __future__ import annotations

import heapq
import itertools
import random

import numpy as np

from ekf import conversion as cv
from ekf import sample_loop as sl
from ekf.kernels import layout as lay
from gateway.contract.config import load_config

KINDS = (lay.KIND_THRUST, lay.KIND_IMU, lay.KIND_DEPTH, lay.KIND_TCM2)


def _heap_order(samples, window_s):
    """The reference, the heap the estimator once held: the samples (indices) it releases, how
    many after each push, and the rest in flush order."""
    heap, tick, newest, released, counts = [], itertools.count(), -float("inf"), [], []
    for i, (kind, t) in enumerate(samples):
        heapq.heappush(heap, (t, kind, next(tick), i))
        newest = max(newest, t)
        while heap and heap[0][0] <= newest - window_s:
            released.append(heapq.heappop(heap)[3])
        counts.append(len(released))
    return released, counts, [e[3] for e in sorted(heap)]


def _buffer_order(samples, ec, capacity):
    es, rb, out = cv.state_vector(), np.zeros((capacity, lay.SAMPLE_WIDTH)), np.zeros(lay.SAMPLE_WIDTH)
    released, counts, full = [], [], 0
    for i, (kind, t) in enumerate(samples):
        row = np.zeros(lay.SAMPLE_WIDTH)
        row[lay.SAMPLE_T], row[lay.SAMPLE_KIND], row[lay.SAMPLE_REF] = t, kind, i
        while not sl.push(es, rb, row):      # as the estimator does on STOP_FULL
            rb = np.concatenate([rb, np.zeros_like(rb)])
            full += 1
        while sl.releasable(ec, es, rb, False):
            sl.pop(es, rb, out)
            released.append(int(out[lay.SAMPLE_REF]))
        counts.append(len(released))
    rest = []
    while sl.releasable(ec, es, rb, True):
        sl.pop(es, rb, out)
        rest.append(int(out[lay.SAMPLE_REF]))
    return released, counts, rest, full


def test_release_order_and_timing_equal_a_heaps():
    rng = random.Random(11)
    samples = []
    for k in range(3000):
        t = round(k * 0.004 + rng.choice((0.0, 0.0, 0.0, rng.uniform(-0.3, 0.05))), 3)   # ties on a 1 ms grid
        samples.append((rng.choice(KINDS), t))
    cfg = load_config()
    ec = cv.config_vector(cfg, cfg.sensors.motionpak.rate_hz)
    ref_released, ref_counts, ref_rest = _heap_order(samples, cfg.estimator.reorder_window_s)
    for capacity in (16, 4096):            # 16: compacts and grows on the way
        released, counts, rest, full = _buffer_order(samples, ec, capacity)
        assert counts == ref_counts
        assert released == ref_released
        assert rest == ref_rest
        assert (full > 0) == (capacity == 16)
    times = [samples[i][1] for i in released]
    assert sum(a > b for a, b in zip(times, times[1:])) > 100   # late ones did come out late
