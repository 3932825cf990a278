"""What every driver shares: counters by reason, rate-limited logging, and the runtime part
(health at 1 Hz on ``<prefix>/health/<name>``, a liveliness token on ``<prefix>/alive/<name>``).

The decoders (pure, no I/O) only use :class:`Counters`; :class:`DriverRuntime` is for the
runners in :mod:`drivers.runner`.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Any, Callable

from gateway.contract.schema import DriverHealth

log = logging.getLogger("drivers")


class RateLimitedLog:
    """At most one log line per key per ``interval_s``; the suppressed count goes in the next one."""

    def __init__(self, logger: logging.Logger = log, interval_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic):
        self._log, self._interval, self._clock = logger, interval_s, clock
        self._last: dict[str, float] = {}
        self._suppressed: Counter = Counter()

    def __call__(self, key: str, msg: str, *args, level: int = logging.WARNING) -> None:
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self._interval:
            self._suppressed[key] += 1
            return
        self._last[key] = now
        n = self._suppressed.pop(key, 0)
        if n:
            msg += f" (and {n} more like it)"
        self._log.log(level, msg, *args)


class Counters:
    """Event counts and rejects by reason; every reject is logged at a limited rate.

    ``counts`` holds events (frames seen, conversions, gaps ...), ``rejects`` the reasons a
    frame or line was not turned into a sample. ``last_error`` is the latest reject text.
    """

    def __init__(self, name: str, logger: logging.Logger = log):
        self.name = name
        self.counts: Counter = Counter()
        self.rejects: Counter = Counter()
        self.last_error = ""
        self._rl = RateLimitedLog(logger)

    def inc(self, key: str, n: int = 1) -> None:
        self.counts[key] += n

    def reject(self, reason: str, detail: str = "") -> None:
        self.rejects[reason] += 1
        self.last_error = f"{reason}: {detail}" if detail else reason
        self._rl(reason, "%s: rejected (%s) %s", self.name, reason, detail)

    def note(self, key: str, msg: str, level: int = logging.WARNING) -> None:
        """Log a notable event (not a reject) at a limited rate."""
        self._rl(key, "%s: %s", self.name, msg, level=level)

    def __getitem__(self, key: str) -> int:
        return self.rejects[key] if key in self.rejects else self.counts[key]

    def as_dict(self) -> dict[str, Any]:
        return {"counts": dict(self.counts), "rejects": dict(self.rejects), "last_error": self.last_error}


class DriverRuntime:
    """Health publishing (1 Hz, from a small thread) and the liveliness token of one driver.

    ``snapshot`` is called under no lock of ours: it must return a consistent
    :class:`DriverHealth` by itself (the runners build it from plain ints).
    """

    def __init__(self, name: str, bus, snapshot: Callable[[], DriverHealth], period_s: float = 1.0):
        self.name, self.bus, self._snapshot, self._period = name, bus, snapshot, period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._token = None
        self.reports = 0

    def start(self) -> "DriverRuntime":
        try:
            self._token = self.bus.liveliness_token(self.name)
        except Exception as e:  # a bus without liveliness must not stop the driver
            log.warning("%s: no liveliness token: %s", self.name, e)
        self._thread = threading.Thread(target=self._run, name=f"health-{self.name}", daemon=True)
        self._thread.start()
        return self

    def publish_now(self) -> None:
        try:
            self.bus.publish(self._snapshot(), name=self.name)
            self.reports += 1
        except Exception as e:  # health must never take the driver down
            log.warning("%s: health not published: %s", self.name, e)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self.publish_now()
            next_t += self._period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.publish_now()  # the final counts
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None


def health(name: str, connected: bool, counters: Counters, *, frames_seen: int, published: int,
           gaps: int, extra: dict[str, Any] | None = None) -> DriverHealth:
    return DriverHealth(t_s=time.time(), driver=name, connected=connected, frames_seen=frames_seen,
                        published=published, gaps=gaps, rejects=dict(counters.rejects),
                        last_error=counters.last_error, extra=dict(extra or {}))
