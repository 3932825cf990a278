"""The estimator service on a real Zenoh pair (loopback, explicit endpoints): driver samples
in, VehicleState at the IMU rate and EstimatorHealth at 1 Hz out, and late drops exactly
where Zenoh delivered a sample later than the reorder window allows."""
from __future__ import annotations

import heapq
import itertools
import math
import time

import numpy as np

from gateway.services import estimator_service
from estimator_thread import on_service_clock, start_service
from ekf.kernels import layout as lay
from gateway.contract.schema import DepthSample, MotionPakSample, Tcm2Sample, ThrustSample
from tools.replay import decode_events
from tools.sim.run import simulate


def _samples(cfg, duration_s):
    return decode_events(cfg, simulate("survey", seed=8, duration_s=duration_s).events)


_KIND = {ThrustSample: lay.KIND_THRUST, MotionPakSample: lay.KIND_IMU, DepthSample: lay.KIND_DEPTH, Tcm2Sample: lay.KIND_TCM2}


def _late(arrivals, window_s):
    """The reference for what the service received (kind, sample time, in its arrival order):
    released in (time, kind, arrival) order once the newest time is the window ahead (the
    last window stays buffered: the service does not flush), a sample older than one already
    released (after the first conversion, the start) is late."""
    heap, tick, newest, started, last, late = [], itertools.count(), -float("inf"), False, -float("inf"), 0

    def release(entry):
        nonlocal started, last, late
        t, kind = entry[0], entry[1]
        if started and t < last - 1e-9:
            late += 1
            return
        last = max(last, t) if started else t
        started = started or kind == lay.KIND_IMU
    for kind, t in arrivals:
        heapq.heappush(heap, (t, _KIND[kind], next(tick)))
        newest = max(newest, t)
        while heap and heap[0][0] <= newest - window_s:
            release(heapq.heappop(heap))
    return late


def test_service_publishes_state_and_health(cfg, zenoh_pair, monkeypatch):
    svc_bus, drv_bus, _ = zenoh_pair
    arrivals, services = [], []    # what the service received, in its order (Zenoh's delivery)
    handle = estimator_service.EstimatorService.handle

    def spy(self, sample):
        arrivals.append((type(sample), sample.t_s))
        services.append(self)
        handle(self, sample)
    monkeypatch.setattr(estimator_service.EstimatorService, "handle", spy)
    samples = _samples(cfg, 6.0)
    states, health, stop, th = start_service(cfg, svc_bus, drv_bus)
    # Paced at 2x real time: Zenoh keeps order per key, not across keys, so a burst (or a
    # publisher falling behind on a loaded machine and catching up) would mix the sensors by
    # more than the reorder window (live data comes at 1x).
    samples = on_service_clock(samples)
    wall0, t0 = time.monotonic(), samples[0].t_s
    # and one depth reading again 1 s after it was due: late by any reorder window
    stale = next(s for s in samples if isinstance(s, DepthSample) and s.t_s > t0 + 2.0)
    for s in samples:
        lag = (s.t_s - t0) / 2.0 - (time.monotonic() - wall0)
        if lag > 0:
            time.sleep(lag)
        drv_bus.publish(s)
        if stale is not None and s.t_s > stale.t_s + 1.0:
            drv_bus.publish(stale)
            stale = None
    n_imu = sum(isinstance(s, MotionPakSample) for s in samples)
    deadline = time.monotonic() + 10.0
    # the states come from the receiving threads at once, the fusion every 20 ms: wait for
    # the worker to have taken every sample too
    while time.monotonic() < deadline and (len(states) < n_imu - 20 or not health
                                           or len(arrivals) < len(samples) + 1):
        time.sleep(0.1)
    stop.set()
    th.join(timeout=5.0)
    assert not th.is_alive()
    # one state per conversion, less the last reorder window still buffered
    assert n_imu - 20 <= len(states) <= n_imu
    last = states[-1]
    assert last.mode in ("model", "kinematic")
    assert np.isfinite(last.quaternion_wxyz).all() and abs(np.linalg.norm(last.quaternion_wxyz) - 1) < 1e-9
    assert all(sd > 0 for sd in last.sd_euler_rad)
    assert abs(last.euler_rad[0]) < math.radians(5) and abs(last.euler_rad[1]) < math.radians(5)
    ts = [s.t_s for s in states]
    assert ts == sorted(ts)
    h = health[-1]
    # Late drops: none when the publisher keeps pace; when the host stalls it past the window
    # (the last reorder window of wall clock is 50 ms at 2x), exactly those Zenoh delivered late.
    assert h.fused.get("imu", 0) > 100 and h.resets == 0
    late = services[-1].est.counts.late_dropped
    assert len(arrivals) == len(samples) + 1 and late >= 1 and late == _late(arrivals, cfg.estimator.reorder_window_s)
    assert set(h.sensors_ok) >= {"imu", "depth", "tcm2"}
    assert 0 <= h.queue_depth["inbox"] < 50 and 0 <= h.queue_depth["reorder"] < 50   # drained, not growing
    # test ratios of the updates the compiled loop runs (ekf/conversion.py L_*) and Python's
    assert {"imu", "depth", "magnetometer"} <= set(h.test_ratios) and 0 < h.test_ratios["imu"] < 1


def test_fused_state_is_put_only_while_someone_reads_it(cfg, zenoh_pair):
    """With the output predictor, <prefix>/state/delayed (the fused state) is built and put only
    while a subscriber matches it; without the predictor the fused state is <prefix>/state and
    goes out at every conversion, read or not."""
    import dataclasses
    from gateway.contract.schema import DelayedVehicleState
    svc_bus, reader, _ = zenoh_pair
    samples = _samples(cfg, 6.0)
    half = len(samples) // 2
    svc = estimator_service.EstimatorService(cfg, svc_bus)
    for s in samples[:half]:
        svc.handle(s)        # the fusion only: no output predictor step, no state of its own
    first = svc.est.counts.conversions
    assert first > 250 and svc.published == 0 and svc.errors == 0
    got = []
    reader.subscribe(DelayedVehicleState, got.append)
    deadline = time.monotonic() + 5.0
    while not svc_bus.subscribed(DelayedVehicleState) and time.monotonic() < deadline:
        time.sleep(0.05)
    for s in samples[half:]:
        svc.handle(s)
    second = svc.est.counts.conversions - first
    deadline = time.monotonic() + 5.0
    while len(got) < svc.published and time.monotonic() < deadline:
        time.sleep(0.05)
    assert second > 250 and svc.published >= second - 2 and len(got) == svc.published
    assert got[-1].t_s == svc.est.vehicle_state().t_s
    plain = cfg.replace(estimator=dataclasses.replace(cfg.estimator, output_predictor=False))
    svc = estimator_service.EstimatorService(plain, svc_bus)
    for s in samples[:half]:
        svc.handle(s)
    assert svc.published >= svc.est.counts.conversions - 2 > 250
