"""Live TCM2 module on a pseudo-terminal, answering the ICD's commands (ICD section 2).

``Tcm2Device(cfg, events, speed=1.0)``; ``.port`` is a stable path (a symlink to the current
pty slave, so it survives unplug/replug) for the driver to open; ``start()`` / ``stop()``.

- Commands (CR-terminated; LF ignored): ``h`` (standby), ``go`` (continuous output), ``s?``
  (one word now), ``ec|ep|er|ex|ey|ez|et=e|d`` (fields), ``ed=e|d`` (distortion alarm),
  ``sdo=t|n`` (standard / NMEA word), ``clock=N`` (1-30 Hz), ``cc``, ``mpcal=e|d``, ``lc?``
  (``:lc=H<n>V<n>M<n.n>``). Replies ``:`` on success, ``:E010`` to an unknown command,
  ``:E040`` to a bad parameter, each CR LF terminated.
- Output: every byte is paced at the configured baud rate (10 bits a byte, 8N1), so a word
  ends ``(len + 2) * 10 / baud`` s after it started and replies queue behind a word in flight.
- Words: from the simulator's events ``("tcm2", t_end_of_line_s, Tcm2Reading, text)`` (other
  kinds skipped). While streaming at the events' own rate the word's last byte leaves at its
  event time (mapped to wall time: ``wall_start + (t - t_0) / speed``); with the standard
  settings the event's ``text`` is sent as given (it may carry an injected corruption), with
  others the word is rebuilt from the reading (tools.emulators.frames.tcm2_line). At another
  ``clock`` the latest reading is sent every 1/clock s. ``ed=d`` clears the E001 bit.
- ``hold_until_go=True`` (replaying a capture): the events' clock starts at the first ``go``,
  so no word is lost before the host has started the module. ``streaming=False``: the module
  powers up in standby.
- Faults: ``unplug()`` closes the pty (the driver's reads fail, the path dangles),
  ``replug(reset=False)`` opens a new one behind the same path (``reset=True``: power-on
  state, in standby); ``mute(seconds)`` makes the module send and answer nothing;
  ``halt()`` puts it in standby as if it had reset.
"""
from __future__ import annotations

import dataclasses
import errno
import os
import select
import tempfile
import threading
import time
import tty
from pathlib import Path
from typing import Iterable

from gateway.contract import icd
from tools.emulators.background import BackgroundThread
from tools.emulators.frames import Tcm2Reading, tcm2_line

_LC_REPLY = ":lc=H9V9M0.8"   # a plausible last-calibration score
_ON_OFF = {"e": True, "d": False}


class Tcm2Device(BackgroundThread):
    def __init__(self, cfg, events: Iterable | None = None, speed: float = 1.0, *, streaming: bool = True,
                 hold_until_go: bool = False):
        t = cfg.sensors.tcm2
        self.byte_s = 10.0 / t.baudrate
        self.events_rate_hz = t.rate_hz
        self.events = events if events is not None else []
        self.speed = speed
        self.hold_until_go = hold_until_go  # replay: the events' clock starts at the first 'go'
        self._dir = tempfile.mkdtemp(prefix="tcm2-")
        self.port = str(Path(self._dir) / "tty")
        self.power_on_streaming = streaming
        self._reset_state(streaming)
        self._master = self._slave = None
        self._lock = threading.Lock()
        self._init_thread("tcm2-device")
        self._mute_until = 0.0
        self.commands: list[str] = []     # every command received, in order
        self.words_sent = 0
        self.overflows = 0
        self.connects = 0
        self._open_pty()

    # ------------------------------------------------------------------ state

    def _reset_state(self, streaming: bool) -> None:
        self.streaming = streaming
        self.fields = set(icd.TCM2_FIELDS)
        self.distortion_alarm = True
        self.sdo = "t"
        self.clock_hz = self.events_rate_hz
        self.calibrating = False
        self._out = bytearray()
        self._next_byte_t = 0.0
        self._rx = bytearray()
        self._last_reading: Tcm2Reading | None = None
        self._next_tick = None

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)                   # no echo, no line editing: a serial line
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        link_tmp = self.port + ".new"
        if os.path.lexists(link_tmp):
            os.unlink(link_tmp)
        os.symlink(os.ttyname(slave), link_tmp)
        os.replace(link_tmp, self.port)     # atomic: the path always names one pty
        self.connects += 1

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    # ------------------------------------------------------------------ control

    def stop(self) -> None:
        super().stop()
        with self._lock:
            self._close_pty()
        for p in (self.port, self.port + ".new"):
            try:
                os.unlink(p)
            except OSError:
                pass
        try:
            os.rmdir(self._dir)
        except OSError:
            pass

    def unplug(self) -> None:
        with self._lock:
            self._close_pty()
            self._out.clear()

    def replug(self, reset: bool = False) -> None:
        with self._lock:
            if self._master is not None:
                self._close_pty()
            if reset:
                self._reset_state(False)  # power-on: standby until the host says go
            self._open_pty()

    def mute(self, seconds: float) -> None:
        self._mute_until = time.monotonic() + seconds

    def halt(self) -> None:
        with self._lock:
            self.streaming = False

    @property
    def connected(self) -> bool:
        return self._master is not None

    # ------------------------------------------------------------------ commands

    def _reply(self, text: str) -> None:
        self._send(text)

    def _command(self, cmd: str) -> None:
        self.commands.append(cmd)
        if not cmd:
            return
        if cmd == "h":
            self.streaming = False
            return self._reply(icd.TCM2_REPLY_OK)
        if cmd == "go":
            self.streaming = True
            self._next_tick = None
            return self._reply(icd.TCM2_REPLY_OK)
        if cmd == "s?":
            if self._last_reading is not None:
                return self._send(self._word(self._last_reading, None))
            return self._reply(icd.tcm2_error_reply(icd.TCM2_ERR_INVALID_COMMAND))
        if cmd in ("cc", "lc?") or cmd.startswith("mpcal="):
            if cmd == "lc?":
                return self._reply(_LC_REPLY)
            if cmd.startswith("mpcal="):
                v = cmd.split("=", 1)[1]
                if v not in _ON_OFF:
                    return self._reply(icd.tcm2_error_reply(icd.TCM2_ERR_INVALID_PARAMETER))
                self.calibrating = _ON_OFF[v]
            return self._reply(icd.TCM2_REPLY_OK)
        if "=" in cmd:
            key, value = cmd.split("=", 1)
            letter = next((k for k, c in icd.TCM2_FIELD_COMMANDS.items() if c == key), None)
            if letter is not None or key == "ed":
                if value not in _ON_OFF:
                    return self._reply(icd.tcm2_error_reply(icd.TCM2_ERR_INVALID_PARAMETER))
                if key == "ed":
                    self.distortion_alarm = _ON_OFF[value]
                elif _ON_OFF[value]:
                    self.fields.add(letter)
                else:
                    self.fields.discard(letter)
                return self._reply(icd.TCM2_REPLY_OK)
            if key == "sdo":
                if value not in ("t", "n"):
                    return self._reply(icd.tcm2_error_reply(icd.TCM2_ERR_INVALID_PARAMETER))
                self.sdo = value
                return self._reply(icd.TCM2_REPLY_OK)
            if key == "clock":
                try:
                    hz = int(value)
                except ValueError:
                    hz = 0
                if not icd.TCM2_CLOCK_MIN_HZ <= hz <= icd.TCM2_CLOCK_MAX_HZ:
                    return self._reply(icd.tcm2_error_reply(icd.TCM2_ERR_INVALID_PARAMETER))
                self.clock_hz = hz
                self._next_tick = None
                return self._reply(icd.TCM2_REPLY_OK)
        return self._reply(icd.tcm2_error_reply(icd.TCM2_ERR_INVALID_COMMAND))

    # ------------------------------------------------------------------ output

    def _standard(self) -> bool:
        return self.sdo == "t" and self.fields == set(icd.TCM2_FIELDS) and self.distortion_alarm

    def _word(self, reading: Tcm2Reading, text: str | None) -> str:
        if text is not None and self._standard():
            return text
        if not self.distortion_alarm and reading.error_code & icd.TCM2_ERR_MAGNETIC_DISTORTION:
            reading = dataclasses.replace(reading,
                                          error_code=reading.error_code & ~icd.TCM2_ERR_MAGNETIC_DISTORTION)
        fields = "".join(k for k in icd.TCM2_FIELDS if k in self.fields)
        return tcm2_line(reading, fields=fields, sdo=self.sdo)

    def _send(self, line: str) -> None:
        now = time.monotonic()
        if not self._out:
            self._next_byte_t = max(self._next_byte_t, now)
        self._out += line.encode("latin-1") + b"\r\n"

    def _pump(self, now: float) -> None:
        """Write the bytes that are due at the baud rate."""
        if not self._out or self._master is None:
            return
        n = min(len(self._out), int((now - self._next_byte_t) / self.byte_s) + 1)
        if n <= 0:
            return
        try:
            written = os.write(self._master, bytes(self._out[:n]))
        except BlockingIOError:
            written = 0
        except OSError as e:
            if e.errno in (errno.EIO, errno.EBADF):
                written = n  # nobody listening: the bytes go nowhere
            else:
                raise
        if written == 0:
            # The driver is not reading (the pty buffer is full): drop this line, like a UART.
            self.overflows += 1
            cut = self._out.find(b"\n")
            del self._out[:cut + 1 if cut >= 0 else len(self._out)]
            return
        del self._out[:written]
        self._next_byte_t += written * self.byte_s

    # ------------------------------------------------------------------ loop

    def _run(self) -> None:
        it = iter(self.events)
        pending = self._next_event(it)
        t0 = wall0 = None
        while not self._stop.is_set():
            now = time.monotonic()
            next_due = now + 0.01
            with self._lock:
                muted = now < self._mute_until
                # Events: keep the latest reading; stream the event's own word when due.
                while pending is not None and not (self.hold_until_go and t0 is None and not self.streaming):
                    _, t_eol, reading, text = pending
                    if t0 is None:
                        t0, wall0 = t_eol, now
                    due_eol = wall0 + (t_eol - t0) / self.speed
                    word = self._word(reading, text)
                    start = due_eol - (len(word) + 2) * self.byte_s
                    if now < start:
                        next_due = min(next_due, start)
                        break
                    self._last_reading = reading
                    if self.streaming and not muted and self._master is not None and \
                            self.clock_hz == self.events_rate_hz:
                        self._send(word)
                        self._next_byte_t = max(start, self._next_byte_t)
                        self.words_sent += 1
                    pending = self._next_event(it)
                # Another clock: the latest reading every 1/clock s.
                if self.streaming and not muted and self.clock_hz != self.events_rate_hz \
                        and self._last_reading is not None:
                    if self._next_tick is None or now >= self._next_tick:
                        self._next_tick = (self._next_tick or now) + 1.0 / self.clock_hz
                        self._send(self._word(self._last_reading, None))
                        self.words_sent += 1
                self._pump(now)
                master = self._master
            # Commands, or sleep until the next byte or event is due.
            wait = max(0.0, min(next_due - time.monotonic(), 0.002 if self._out else 0.01))
            if master is None:
                self._stop.wait(wait)
                continue
            try:
                r, _, _ = select.select([master], [], [], wait)
            except (OSError, ValueError):
                continue
            if not r:
                continue
            with self._lock:
                if self._master != master:
                    continue
                try:
                    data = os.read(master, 256)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if not data:
                    continue
                if time.monotonic() < self._mute_until:
                    continue
                self._rx += data
                while True:
                    i = self._rx.find(b"\r")
                    if i < 0:
                        break
                    cmd = bytes(self._rx[:i]).decode("latin-1").replace("\n", "").strip()
                    del self._rx[:i + 1]
                    self._command(cmd)
                if len(self._rx) > 256:
                    self._rx.clear()

    @staticmethod
    def _next_event(it):
        for ev in it:
            if ev and ev[0] == "tcm2":
                return ev
        return None
