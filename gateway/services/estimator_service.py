"""The estimator as a Zenoh service: driver samples in, vehicle state and health out.

    run(cfg, bus, stop)   # blocks until ``stop`` (threading.Event) is set

Subscribes to ``<prefix>/sensors/{motionpak,depth,tcm2,thrust}`` (gateway.contract.schema samples),
hands them in arrival order to ekf.estimator.Estimator (the same object ``kambara replay``
runs), and publishes

- ``<prefix>/state`` — :class:`gateway.contract.schema.VehicleState` with every MotionPak
  conversion (the IMU rate), as soon as it arrives: the fused state carried forward to that
  conversion's time ``t_s`` by the output predictor (ekf/output_predictor.py; the whole
  state, Euler angles, the fused state's standard deviations and biases, mode);
- ``<prefix>/state/delayed`` — :class:`gateway.contract.schema.DelayedVehicleState`, the fused state
  itself after every fused conversion, ``estimator.reorder_window_s`` later (with
  ``estimator.output_predictor = false`` this is what ``<prefix>/state`` carries instead);
- ``<prefix>/estimator/health`` — :class:`gateway.contract.schema.EstimatorHealth` at 1 Hz (wall
  clock): innovation test ratios per sensor (1 = at the gate), fused and gated counts,
  late drops, resets with the last reason, per-sensor freshness, mode.

It also subscribes to ``<prefix>/params`` (ParamChange, from the MAVLink bridge) and applies
each change live with ``Estimator.retune`` (state and covariance kept).

Zenoh callbacks check and enqueue; one worker (this function's thread) runs the filter,
so samples are never processed concurrently and a slow step cannot block Zenoh. A sample that
makes the estimator raise is counted and logged (rate-limited), never fatal. The output
predictor steps in the callback of each MotionPak sample (under a lock it shares with the
worker's fused states): the current state does not wait behind a TCM2 update, a health report
or a checkpoint in the worker. The checkpoint's file is written and fsynced by a thread of its
own. The interpreter switches threads every 0.5 ms (``sys.setswitchinterval``) rather than 5:
the callback gets the GIL from the worker that soon.

The edge. Every sample is checked on receipt: the schema's types, shapes and finite numbers
(gateway/contract/schema.py), the vehicle's physical limits and the window of this clock its sensor
time must lie in (gateway/services/validation.py). A refused sample never reaches the filter; it is
counted per ``<kind>/<reason>`` in EstimatorHealth.input_rejected and logged rate-limited.

The state. A state faster than ``validation.max_speed_m_s`` or further than
``max_range_m`` from the origin is published with ``valid = False`` (and the reason), and
the filter is reset. ``reset_storm_n`` resets within ``reset_storm_window_s`` mean an input
the checks let through still breaks the filter: the inputs are set aside one at a time
(thrust, then depth, then TCM2; the MotionPak drives the state and is never set aside) until
the resets stop, each for ``quarantine_s``, reported in EstimatorHealth.quarantined.

Restarts. Given a checkpoint file (``kambara run`` gives one), the state is written there
every second and a new process resumes from it (gateway/services/checkpoint.py): position, heading
and biases continue, their sds grown for the gap, and the restart counts as a reset.
EstimatorHealth.started says which: a resume and its gap, or a cold start and why.
"""
from __future__ import annotations

import logging
import math
import os
import queue
import sys
import threading
import time
from collections import deque

from ekf.estimator import Estimator, warm_up
from ekf.output_predictor import PredictedStates
from gateway.contract.config import Config
from gateway.contract.service_kinds import ParamChange
from gateway.services.mavlink.params import DEFS, apply_change
from gateway.contract.schema import (DelayedVehicleState, DepthSample, MotionPakSample, Tcm2Sample, ThrustSample,
                                     VehicleState)
from gateway.services.validation import Limits, Rejections, implausible, stale_or_future

log = logging.getLogger(__name__)
INPUTS = (MotionPakSample, DepthSample, Tcm2Sample, ThrustSample)
HEALTH_PERIOD_S = 1.0
QUARANTINE_ORDER = (ThrustSample, DepthSample, Tcm2Sample)
MAVLINK_KEYS = frozenset((d.name, d.key) for d in DEFS if not d.readonly)


class EstimatorService:
    """The service's state, separated from ``run`` so tests can drive it step by step."""

    def __init__(self, cfg: Config, bus, clock=time.time, checkpoint_file: str = ""):
        self.cfg, self.bus, self.clock = cfg, bus, clock
        self.checkpoint_file = checkpoint_file
        self._resume_pending = True
        self.started = ""
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.est = Estimator(cfg, on_state=self._on_row)
        self.predicted = PredictedStates(self.est) if cfg.estimator.output_predictor else None
        self._fused_valid: tuple[bool, str] = (True, "")   # the last fused state's plausibility
        # The output predictor runs in the receiving (Zenoh) thread, the fusion in the worker.
        self._predict_lock = threading.Lock()
        self._ck_cond = threading.Condition()
        self._ck_data: bytes | None = None
        self._ck_thread: threading.Thread | None = None
        self.limits = Limits.from_config(cfg)
        self.rejections = Rejections(log, "estimator service")
        self.quarantine: dict[type, float] = {}   # kind -> clock time it is taken again
        self._resets_seen = 0
        self._reset_times: deque = deque()
        self.published = 0
        self.invalid_states = 0
        self.errors = 0
        self.params_applied = 0
        self._last_err_log = 0.0

    def subscribe(self) -> None:
        for kind in INPUTS:
            self.bus.subscribe(kind, self.receive, on_error=self._undecodable)
        # Parameters set over MAVLink arrive as ParamChange; the worker applies them between
        # samples (never concurrently with a filter step).
        self.bus.subscribe(ParamChange, self.inbox.put)

    def apply_param(self, change) -> None:
        # Only the MAVLink parameters may change live (the hub lets only the bridge publish
        # them; this is the second check, for a hub without it or a bridge gone wrong).
        if (change.name, change.key) not in MAVLINK_KEYS:
            self.rejections.add("params", "not_a_mavlink_parameter", f"{change.name} ({change.key})")
            return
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

    # ------------------------------------------------------------------ the edge

    def receive(self, sample) -> None:
        """A decoded sample from the bus (a Zenoh thread): checked, then queued or refused."""
        kind = type(sample)
        name = kind.KIND
        if kind in self.quarantine:
            self.rejections.add(name, "quarantined")
            return
        why = implausible(sample, self.limits) or stale_or_future(sample.t_s, self.clock(), self.limits)
        if why is not None:
            self.rejections.add(name, why, f"t_s={sample.t_s!r}")
            return
        if self.predicted is not None and kind is MotionPakSample:
            try:
                with self._predict_lock:
                    self._predict(sample)   # here, not behind the worker: the current state at once
            except Exception as e:  # the fused state must outlive a predictor fault
                self._error(f"output predictor at t={sample.t_s}: {e!r}")
        self.inbox.put(sample)

    def _undecodable(self, key: str, e: Exception) -> None:
        self.rejections.add(key.rsplit("/", 1)[-1], getattr(e, "reason", "undecodable"), str(e))

    def _check_resets(self) -> None:
        """A reset storm sets the next input aside; a quarantine that has run out ends."""
        now = self.clock()
        for kind, until in list(self.quarantine.items()):
            if now >= until:
                del self.quarantine[kind]
                log.warning("estimator service: %s samples taken again after %.0f s of quarantine",
                            kind.KIND, self.cfg.validation.quarantine_s)
        resets = self.est._counts.resets   # the Python-side count (no fold of the compiled ones)
        if resets == self._resets_seen:
            return
        v = self.cfg.validation
        times = self._reset_times
        times.extend([now] * (resets - self._resets_seen))
        self._resets_seen = resets
        while times and times[0] < now - v.reset_storm_window_s:
            times.popleft()
        if len(times) < v.reset_storm_n:
            return
        times.clear()
        kind = next((k for k in QUARANTINE_ORDER if k not in self.quarantine), None)
        if kind is None:
            self._error(f"{v.reset_storm_n} resets within {v.reset_storm_window_s} s with every aiding input "
                        "set aside: the MotionPak's samples are breaking the filter")
            return
        self.quarantine[kind] = now + v.quarantine_s
        log.error("estimator service: %d resets within %.1f s (last: %s): %s samples quarantined for %.0f s",
                  v.reset_storm_n, v.reset_storm_window_s, self.est._counts.last_reset_reason, kind.KIND,
                  v.quarantine_s)

    def _implausible_state(self, msg) -> str:
        v = self.cfg.validation
        speed = math.sqrt(sum(x * x for x in msg.velocity_body_m_s))
        if not speed <= v.max_speed_m_s:
            return f"speed {speed:.3g} m/s above {v.max_speed_m_s}"
        horizontal = math.hypot(msg.position_ned_m[0], msg.position_ned_m[1])
        if not horizontal <= v.max_range_m:
            return f"position {horizontal:.3g} m from the origin, beyond {v.max_range_m}"
        if not self.limits.depth_min_m <= msg.position_ned_m[2] <= self.limits.depth_max_m:
            return f"depth {msg.position_ned_m[2]:.3g} m outside the transducer's range"
        return ""

    # ------------------------------------------------------------------ the state

    def _start(self) -> bool:
        """The filter's first start: resume from the checkpoint if there is one to resume
        from. True when it did (the start's own row, at the origin, is then not published)."""
        self._resume_pending = False
        from gateway.services import checkpoint
        if not self.checkpoint_file:
            self.started = "cold start (no checkpoint file)"
            return False
        ck, why = checkpoint.load(self.checkpoint_file, self.est.ekf.t, self.cfg.service.checkpoint_max_age_s)
        if ck is not None:
            why = checkpoint.resume(self.est, ck, self.cfg)
        if ck is None or not why.startswith("resumed"):
            self.started = f"cold start: {why}"
            log.warning("estimator: %s", self.started)
            return False
        self.started = why
        self._resets_seen = self.est._counts.resets   # the restart is one reset, not a storm
        log.warning("estimator: %s (resets %d)", why, self.est._counts.resets)
        return True

    def save_checkpoint(self) -> None:
        """The state to the checkpoint file, now."""
        if not self.checkpoint_file:
            return
        from gateway.services import checkpoint
        data = checkpoint.encode(self.est)
        if data is not None:
            self._write_checkpoint(data)

    def _write_checkpoint(self, data: bytes) -> None:
        from gateway.services import checkpoint
        try:
            checkpoint.write(data, self.checkpoint_file)
        except OSError as e:
            self._error(f"checkpoint not written to {self.checkpoint_file}: {e}")

    def queue_checkpoint(self) -> None:
        """The state encoded here; written (and fsynced) by the checkpoint thread, the newest
        only: a disk that stalls delays the file, never a sample."""
        if not self.checkpoint_file:
            return
        from gateway.services import checkpoint
        data = checkpoint.encode(self.est)
        if data is None:
            return
        if self._ck_thread is None:
            self._ck_thread = threading.Thread(target=self._write_checkpoints, name="checkpoint", daemon=True)
            self._ck_thread.start()
        with self._ck_cond:
            self._ck_data = data
            self._ck_cond.notify()

    def _write_checkpoints(self) -> None:
        while True:
            with self._ck_cond:
                while self._ck_data is None:
                    self._ck_cond.wait()
                data, self._ck_data = self._ck_data, None
            self._write_checkpoint(data)

    def _on_row(self, row) -> None:
        if self._resume_pending and self.est.initialised and self._start():
            return
        # With the predictor, the fused state goes out on its own key; built as that kind at
        # once (one message a conversion, not a VehicleState and a copy of it).
        msg = self.est.vehicle_state(DelayedVehicleState if self.predicted is not None else VehicleState)
        if msg is None:
            return
        if not all(math.isfinite(x) for x in row):
            self.invalid_states += 1
            self.est.reset("non-finite state row")
            return
        why = self._implausible_state(msg)
        if why:
            msg.valid, msg.invalid_reason = False, why
            self.invalid_states += 1
            self.est.reset(f"implausible state: {why}")
        if self.predicted is not None:
            with self._predict_lock:
                self._fused_valid = (msg.valid, msg.invalid_reason)
                if msg.valid:
                    self.predicted.fused()
                else:   # the filter was reset, and the output with it: tell the state's readers
                    self.predicted.predictor.reset()
                    self._publish(VehicleState(**vars(msg)))
        self._publish(msg)

    def _predict(self, sample: MotionPakSample) -> None:
        """The output predictor at a new conversion: its state published at once."""
        if not self.predicted.imu(sample) or not self.est.initialised or self._resume_pending:
            return
        msg = self.predicted.vehicle_state()
        msg.valid, msg.invalid_reason = self._fused_valid
        self._publish(msg)

    def _publish(self, msg) -> None:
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
        self._check_resets()

    def keep_compass(self) -> None:
        """At stop: the compass calibration this run learned to estimator.compass_file, for
        the next start (gateway/services/service.py with_kept_compass), when the run calibrated it."""
        path = self.cfg.estimator.compass_file
        if not path:
            return
        from gateway.services import compass_keep as compass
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
        self._check_resets()   # a quarantine also ends while its input is the only one left
        h = self.est.health(time.time())
        h.input_rejected = dict(self.rejections.counts)
        h.quarantined = sorted(k.KIND for k in self.quarantine)
        h.invalid_states = self.invalid_states
        h.started = self.started
        h.queue_depth["inbox"] = self.inbox.qsize()
        try:
            self.bus.publish(h)
        except Exception as e:
            self._error(f"health publish failed: {e}")


def _fusion_behind_the_path() -> None:
    """Under SCHED_FIFO (service.realtime_priority) this thread, the fusion worker, goes one
    priority below the Zenoh threads that run the output predictor and publish the state:
    a conversion's state does not wait for a fusion step on the same core."""
    if not hasattr(os, "SCHED_FIFO") or os.sched_getscheduler(0) & 0xFF != os.SCHED_FIFO:
        return
    priority = os.sched_getparam(0).sched_priority
    if priority > 1:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority - 1))


def run(cfg: Config, bus, stop: threading.Event, checkpoint: str = "") -> None:
    """Run the estimator service on ``bus`` until ``stop`` is set (``checkpoint``: the file
    to keep its state in and resume from, gateway/services/checkpoint.py)."""
    warm_up(cfg)   # the kernels loaded before the first sample, not while samples queue
    sys.setswitchinterval(0.0005)
    _fusion_behind_the_path()
    svc = EstimatorService(cfg, bus, checkpoint_file=checkpoint)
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
                svc.queue_checkpoint()
                next_health += HEALTH_PERIOD_S
    finally:
        svc.keep_compass()
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass
