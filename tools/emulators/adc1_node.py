"""Live ADC1 node (and motion controller): the simulator's CAN events onto a python-can bus,
paced in real time.

``Adc1Node(can_bus, events, speed=1.0)``: ``events`` is the simulator's time-ordered stream
(``("can", t_receive_s, can.Message)``; other kinds are skipped), a list or a generator.
Frame k goes out at ``wall_start + (t_k - t_0) / speed``; frames that fall due together
(a conversion's three frames, 0.25 ms apart) go out in one burst in their order. The bus
stamps them (virtual: ``time.time()`` at send; socketcan: kernel receive time), as the
hardware would. ``mute(seconds)`` drops frames for a while (a node that goes quiet).
"""
from __future__ import annotations

import copy
import threading
import time
from typing import Iterable

import can

from tools.emulators.background import BackgroundThread


class Adc1Node(BackgroundThread):
    def __init__(self, can_bus: can.BusABC, events: Iterable, speed: float = 1.0):
        if speed <= 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.bus, self.events, self.speed = can_bus, events, speed
        self.sent = 0
        self.dropped = 0
        self.errors = 0
        self.done = threading.Event()
        self._mute_until = 0.0
        self._init_thread("adc1-node")

    def wait(self, timeout: float | None = None) -> bool:
        """Until every event was sent (or stop); True if done."""
        return self.done.wait(timeout)

    def mute(self, seconds: float) -> None:
        self._mute_until = time.monotonic() + seconds

    def _run(self) -> None:
        try:
            t0 = wall0 = None
            for ev in self.events:
                if self._stop.is_set():
                    return
                if not ev or ev[0] != "can":
                    continue
                t_ev, msg = ev[1], ev[2]
                if t0 is None:
                    t0, wall0 = t_ev, time.monotonic()
                due = wall0 + (t_ev - t0) / self.speed
                delay = due - time.monotonic()
                if delay > 0.0005 and self._stop.wait(delay):
                    return
                if time.monotonic() < self._mute_until:
                    self.dropped += 1
                    continue
                out = copy.copy(msg)
                out.timestamp = time.time()
                try:
                    self.bus.send(out)
                    self.sent += 1
                except can.CanError:
                    self.errors += 1
        finally:
            self.done.set()
