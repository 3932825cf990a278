"""Each component's output count on a shared page: the supervisor's hang watch without a
message of its own.

A component's heartbeat is its own output (gateway/services/supervisor.py, "Liveness").
Watching it by subscription would route the whole data flow (some 350 messages a second)
to the supervisor's Zenoh session and through a Python callback there. Instead each component counts what it publishes on its progress keys into its slot of a small
file-backed shared mapping (one little-endian uint64 a component, written by that component
only), and the supervisor reads the counts in its own loop: no message, no routing, no wake-up.

A count is published after the Zenoh put has returned, so it means what the subscription
meant: the component handed its output to its session. The supervisor zeroes a slot before
it starts the slot's process, so a new process counts from 0.
"""
from __future__ import annotations

import mmap
import os
import struct
import tempfile

_COUNT = struct.Struct("<Q")


class ProgressBoard:
    """The supervisor's side: one counter per component name."""

    def __init__(self, names, directory: str | None = None):
        self.slots = {name: i for i, name in enumerate(names)}
        fd, self.path = tempfile.mkstemp(prefix="kambara-progress-", dir=directory)
        try:
            size = max(mmap.PAGESIZE, _COUNT.size * len(self.slots))
            os.ftruncate(fd, size)
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)

    def count(self, name: str) -> int:
        return _COUNT.unpack_from(self._mm, _COUNT.size * self.slots[name])[0]

    def zero(self, name: str) -> None:
        _COUNT.pack_into(self._mm, _COUNT.size * self.slots[name], 0)

    def close(self) -> None:
        self._mm.close()
        try:
            os.unlink(self.path)
        except OSError:
            pass


class ProgressCounter:
    """A component's side: ``tick()`` after each output on a progress key."""

    def __init__(self, path: str, slot: int):
        with open(path, "r+b") as f:
            self._mm = mmap.mmap(f.fileno(), 0)
        self._offset = _COUNT.size * slot
        self.n = 0

    def tick(self) -> None:
        self.n += 1
        _COUNT.pack_into(self._mm, self._offset, self.n)
