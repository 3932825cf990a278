"""The estimator as a Zenoh service: driver samples in, vehicle state and health out.

    run(cfg, bus, stop)   # blocks until ``stop`` (threading.Event) is set

Subscribes to ``<prefix>/sensors/{motionpak,depth,tcm2,thrust}`` (gateway.schema samples),
hands them in arrival order to ekf.estimator.Estimator (the same object ``kambara replay``
runs), and publishes

- ``<prefix>/state`` — :class:`gateway.schema.VehicleState` after every fused MotionPak
  conversion (the IMU rate): the whole state, Euler angles, standard deviations, biases,
  mode, and the sensor time of the conversion (``t_s``);
- ``<prefix>/estimator/health`` — :class:`gateway.schema.EstimatorHealth` at 1 Hz (wall
  clock): innovation test ratios per sensor (1 = at the gate), fused and gated counts,
  late drops, resets with the last reason, per-sensor freshness, mode.

It also subscribes to ``<prefix>/params`` (ParamChange, from the MAVLink bridge) and applies
each change live with ``Estimator.retune`` (state and covariance kept).

Zenoh callbacks only enqueue; one worker (this function's thread) runs the filter, so
samples are never processed concurrently and a slow step cannot block Zenoh. A sample that
makes the estimator raise is counted and logged (rate-limited), never fatal.
"""
from __future__ import annotations

import logging
import queue
import threading
import time

from ekf.estimator import Estimator, warm_up
from gateway.config import Config
from gateway.mavlink.messages import ParamChange
from gateway.mavlink.params import apply_change
from gateway.schema import DepthSample, MotionPakSample, Tcm2Sample, ThrustSample

log = logging.getLogger(__name__)
INPUTS = (MotionPakSample, DepthSample, Tcm2Sample, ThrustSample)
HEALTH_PERIOD_S = 1.0


class EstimatorService:
    """The service's state, separated from ``run`` so tests can drive it step by step."""

    def __init__(self, cfg: Config, bus):
        self.cfg, self.bus = cfg, bus
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.est = Estimator(cfg, on_state=self._on_row)
        self.published = 0
        self.errors = 0
        self.params_applied = 0
        self._last_err_log = 0.0

    def subscribe(self) -> None:
        for kind in INPUTS:
            self.bus.subscribe(kind, self.inbox.put)
        # Parameters set over MAVLink arrive as ParamChange; the worker applies them between
        # samples (never concurrently with a filter step).
        self.bus.subscribe(ParamChange, self.inbox.put)

    def apply_param(self, change) -> None:
        try:
            cfg = apply_change(self.cfg, change)
        except Exception as e:  # the bridge validated it; a stale or foreign key is logged only
            self._error(f"parameter {change.name} ({change.key}) = {change.value} not applied: {e}")
            return
        try:
            changed = self.est.retune(cfg)
        except Exception as e:  # the worker must outlive it: a restart would lose the state
            self._error(f"parameter {change.name} ({change.key}) = {change.value}: retune failed: {e!r}")
            return
        self.cfg = cfg
        self.params_applied += 1
        log.info("parameter %s (%s) = %s applied live (%d filter values changed)",
                 change.name, change.key, change.value, len(changed))

    def _on_row(self, row) -> None:
        msg = self.est.vehicle_state()
        if msg is None:
            return
        try:
            self.bus.publish(msg)
            self.published += 1
        except Exception as e:  # a bus hiccup must not kill the filter
            self._error(f"publish failed: {e}")

    def _error(self, text: str) -> None:
        self.errors += 1
        now = time.monotonic()
        if now - self._last_err_log > 5.0:
            self._last_err_log = now
            log.warning("estimator service: %s (%d errors so far)", text, self.errors)

    def handle(self, sample) -> None:
        if isinstance(sample, ParamChange):
            self.apply_param(sample)
            return
        try:
            self.est.push(sample)
        except Exception as e:  # never crash the loop on one bad sample
            self._error(f"{type(sample).__name__} at t={getattr(sample, 't_s', '?')}: {e!r}")

    def keep_compass(self) -> None:
        """At stop: the compass calibration this run learned to estimator.compass_file, for
        the next start (gateway/service.py with_kept_compass), when the run calibrated it."""
        path = self.cfg.estimator.compass_file
        if not path:
            return
        from tools.calibration import compass
        try:
            fit = compass.learned(self.cfg, self.est.ekf, self.est.counts.fused.get("magnetometer", 0))
            compass.write(fit, path, self.cfg.source or "kambara", by="the live estimator (kambara run)")
        except compass.CompassCalError as e:
            log.info("compass calibration not kept: %s", e)
            return
        except OSError as e:
            self._error(f"compass calibration not written to {path}: {e}")
            return
        log.info("compass calibration kept in %s: residual hard iron %s uT folded in (sd %s)", path,
                 [round(float(v), 3) for v in fit.residual_hard_ut], [round(float(v), 3) for v in fit.sd_hard_ut])

    def publish_health(self) -> None:
        h = self.est.health(time.time())
        try:
            self.bus.publish(h)
        except Exception as e:
            self._error(f"health publish failed: {e}")


def run(cfg: Config, bus, stop: threading.Event) -> None:
    """Run the estimator service on ``bus`` until ``stop`` is set."""
    warm_up(cfg)   # the kernels loaded before the first sample, not while samples queue
    svc = EstimatorService(cfg, bus)
    token = None
    try:
        token = bus.liveliness_token("estimator")
    except Exception as e:  # liveliness is a nicety
        log.debug("no liveliness token: %s", e)
    svc.subscribe()
    next_health = time.monotonic() + HEALTH_PERIOD_S
    get = svc.inbox.get
    try:
        while not stop.is_set():
            timeout = max(0.0, min(0.1, next_health - time.monotonic()))
            try:
                svc.handle(get(timeout=timeout))
                # drain what is queued (bounded) before looking at the clock again
                for _ in range(1000):
                    svc.handle(svc.inbox.get_nowait())
            except queue.Empty:
                pass
            if time.monotonic() >= next_health:
                svc.publish_health()
                next_health += HEALTH_PERIOD_S
    finally:
        svc.keep_compass()
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass
