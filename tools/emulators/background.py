"""The start()/stop() the emulators (Adc1Node, Tcm2Device) and tools.state_source.StateSource
share: one daemon thread running the object's ``_run()`` until its ``_stop`` event is set."""
from __future__ import annotations

import threading
from typing import Self

STOP_JOIN_TIMEOUT_S = 2.0  # how long stop() waits for the loop to see _stop (a daemon: it dies with us)


class BackgroundThread:
    """Mixin: call ``_init_thread(name)`` in ``__init__``, implement ``_run()`` so that it
    returns soon after ``self._stop`` is set (wait on it rather than sleeping)."""

    _stop: threading.Event
    _thread: threading.Thread | None

    def _init_thread(self, name: str) -> None:
        self._thread_name = name
        self._stop = threading.Event()
        self._thread = None

    def _run(self) -> None:  # pragma: no cover - every user overrides it
        raise NotImplementedError

    def start(self) -> Self:
        self._thread = threading.Thread(target=self._run, name=self._thread_name, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=STOP_JOIN_TIMEOUT_S)
