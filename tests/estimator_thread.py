"""The estimator service in a thread of the test process, on the Zenoh pair of
tests/conftest.py, and recorded samples moved onto its clock."""
from __future__ import annotations

import dataclasses
import threading
import time

from gateway.contract.schema import EstimatorHealth, VehicleState
from gateway.services import estimator_service


def start_service(cfg, svc_bus, drv_bus, settle_s: float = 0.5):
    """estimator_service.run on ``svc_bus`` in a daemon thread, and what it publishes as seen
    from ``drv_bus``: returns (states, health, stop, thread) once it has had ``settle_s``."""
    states: list[VehicleState] = []
    health: list[EstimatorHealth] = []
    drv_bus.subscribe(VehicleState, states.append)
    drv_bus.subscribe(EstimatorHealth, health.append)
    stop = threading.Event()
    th = threading.Thread(target=estimator_service.run, args=(cfg, svc_bus, stop), daemon=True)
    th.start()
    time.sleep(settle_s)
    return states, health, stop, th


def on_service_clock(samples: list, speedup: float = 2.0) -> list:
    """The samples shifted in time so that, sent from now at ``speedup`` x real time, each is
    on the service's clock when it is sent (the service refuses sensor times outside a window
    of its clock): at 2x they start half their span in the past."""
    span = samples[-1].t_s - samples[0].t_s
    shift = time.time() - samples[0].t_s - span * (1.0 - 1.0 / speedup)
    return [dataclasses.replace(s, t_s=s.t_s + shift) for s in samples]
