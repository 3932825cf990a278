"""Small stand-in components for the supervisor tests (run in child processes)."""
from __future__ import annotations

import os
import signal
import time

from gateway.contract.schema import DriverHealth


def ticker(cfg, bus, stop, name: str = "ticker", rate_hz: float = 50.0) -> None:
    """Publish a DriverHealth with a counter at rate_hz until stop."""
    n = 0
    while not stop.wait(1.0 / rate_hz):
        n += 1
        bus.publish(DriverHealth(t_s=time.time(), driver=name, connected=True, frames_seen=n,
                                 published=n, gaps=0, rejects={}, extra={"pid": os.getpid()}),
                    name=name)


def crasher(cfg, bus, stop, after_s: float = 0.3) -> None:
    """Run for after_s, then raise (a crashing driver)."""
    stop.wait(after_s)
    if not stop.is_set():
        raise RuntimeError("simulated driver crash")


def stubborn(cfg, bus, stop) -> None:
    """Ignore SIGTERM (a wedged component): only SIGKILL ends it."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    while True:
        time.sleep(0.05)


def scheduling(cfg, bus, stop, name: str = "sched") -> None:
    """Publish, until stop, how this component is scheduled: its main thread's policy and
    priority, and those of a thread it starts (threads inherit the policy)."""
    import threading
    seen = {}
    t = threading.Thread(target=lambda: seen.update(policy=os.sched_getscheduler(0),
                                                    priority=os.sched_getparam(0).sched_priority))
    t.start()
    t.join()
    extra = {"policy": os.sched_getscheduler(0), "priority": os.sched_getparam(0).sched_priority,
             "thread_policy": seen["policy"], "thread_priority": seen["priority"]}
    while not stop.wait(0.05):
        bus.publish(DriverHealth(t_s=time.time(), driver=name, connected=True, frames_seen=0,
                                 published=0, gaps=0, rejects={}, extra=extra), name=name)
