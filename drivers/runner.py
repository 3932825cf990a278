"""Driver loops: CAN (python-can) and TCM2 (pyserial) in, samples on Zenoh out.

``run_can(cfg, bus, stop, can_bus=None)`` and ``run_tcm2(cfg, bus, stop, port=None)`` block
until ``stop`` (a threading.Event) is set. Nothing raises out of a loop: a bad frame or line
is a counted reject (the decoders), a transport error is counted, logged at a limited rate
and the transport reopened. Each driver publishes :class:`DriverHealth` at 1 Hz on
``<prefix>/health/<name>`` and holds a liveliness token ``<prefix>/alive/<name>``.

CAN: the bus is ``can.Bus(interface=cfg.can.interface, channel=cfg.can.channel,
bitrate=cfg.can.bitrate)`` unless one is given. The decoder's clock is the frames' receive
timestamps; while the bus is quiet it is extrapolated from the last frame with the monotonic
clock (so partial conversions expire and a lost ADC1 is reported live too, whatever clock
the timestamps are on). A put on ``<prefix>/cmd/depth/zero`` retakes the depth surface zero.

TCM2: opens ``port`` (default ``cfg.sensors.tcm2.port``) at ``cfg.sensors.tcm2.baudrate``
8N1, sends the ICD start-up sequence (gateway.contract.icd.tcm2_startup_commands) one command at a
time, each reply checked (``:`` expected; ``:E<err>`` or no reply within
``restart_silence_s`` fails the attempt), and sends it again after ``restart_silence_s``
without a word. Lines are stamped at the arrival of their LF. The first line after opening
or flushing the port that starts with neither ``$`` nor ``:`` is the tail of a word that was
in flight: counted as ``leading_fragments``, not as a reject. When the port goes away
(read or write raises, e.g. the pty master closed) the driver reports ``connected=False``
and retries every ``reconnect_interval_s`` until it opens again, then restarts the module.
"""
from __future__ import annotations

import math
import sys
import termios
import threading
import time
from collections import deque

import can
import serial

from gateway.contract import icd
from drivers.base import Counters, DriverRuntime, health, log
from drivers.can_decoder import CanDecoder
from drivers.tcm2 import Tcm2Parser
from gateway.contract.config import Config

DEPTH_ZERO_KEY = "cmd/depth/zero"
_POLL_S = 0.02          # how long a CAN read waits before the loop looks at time and stop
# ... and a TCM2 read: a word comes every 0.1 s or so and a read returns at its first byte, so
# a longer wait only spares the idle wake-ups; the reply and silence checks work in seconds.
_SERIAL_POLL_S = 0.1
_MAX_LINE = 256         # a TCM2 line longer than this has lost its LF
# Bytes before a word's expected end at which the reader reads each byte again: consecutive
# words differ by a digit or a sign here and there, rarely by more.
_WORD_END_MARGIN = 8
# What a port that went away raises: pyserial's own errors and OSError, but tcflush
# (reset_input_buffer, at every start-up) raises a bare termios.error, not an OSError.
_PORT_ERRORS = (serial.SerialException, OSError, termios.error)


def _publish(bus, c: Counters, samples) -> int:
    n = 0
    for s in samples:
        try:
            bus.publish(s)
            n += 1
        except Exception as e:  # a bus hiccup must not stop decoding
            c.reject("publish_error", f"{type(s).__name__}: {e}")
    return n


# ============================================================================ CAN

def run_can(cfg: Config, bus, stop: threading.Event, can_bus: can.BusABC | None = None,
            name: str = "can") -> None:
    # Threads switch every 0.5 ms, not 5: a frame read while the health thread or a Zenoh
    # callback holds the GIL is decoded and published that much sooner.
    sys.setswitchinterval(0.0005)
    dec = CanDecoder(cfg, name=name)
    c = dec.counters
    lock = threading.Lock()
    st = {"connected": can_bus is not None, "published": 0}
    own = can_bus is None
    zero_req = threading.Event()

    def snapshot():
        with lock:
            return health(name, st["connected"] and not dec.node_lost, c, frames_seen=dec.frames_seen,
                          published=st["published"], gaps=dec.gaps,
                          extra={"bus_open": st["connected"], **dec.health_extra()})

    sub = None
    try:
        sub = bus.session.declare_subscriber(f"{bus.prefix}/{DEPTH_ZERO_KEY}", lambda _s: zero_req.set())
    except Exception as e:
        log.warning("%s: no depth-zero command subscriber: %s", name, e)
    rt = DriverRuntime(name, bus, snapshot).start()
    if can_bus is not None:
        c.note("open", f"reading {getattr(can_bus, 'channel_info', 'the given CAN bus')}", level=20)
    last_ts = last_mono = None
    try:
        while not stop.is_set():
            if can_bus is None:
                try:
                    can_bus = can.Bus(interface=cfg.can.interface, channel=cfg.can.channel,
                                      bitrate=cfg.can.bitrate)
                    st["connected"] = True
                    c.inc("bus_opened")
                    c.note("open", f"{cfg.can.interface}:{cfg.can.channel} open", level=20)
                except Exception as e:
                    c.reject("bus_open_failed", f"{cfg.can.interface}:{cfg.can.channel}: {e}")
                    stop.wait(1.0)
                    continue
            try:
                msg = can_bus.recv(timeout=_POLL_S)
            except Exception as e:  # can.CanError, OSError (interface down) ...
                c.reject("bus_error", str(e))
                with lock:
                    st["connected"] = False
                if own:
                    _shutdown(can_bus)
                    can_bus = None
                stop.wait(0.5)
                continue
            with lock:
                st["connected"] = True
                try:
                    if zero_req.is_set():
                        zero_req.clear()
                        dec.zero_depth()
                    if msg is not None:
                        samples = dec.feed(msg)
                        if isinstance(msg.timestamp, (int, float)) and math.isfinite(msg.timestamp):
                            # A frame with a bad stamp (rejected) must not stop the quiet-bus clock.
                            last_ts, last_mono = msg.timestamp, time.monotonic()
                    elif last_ts is not None:
                        samples = dec.tick(last_ts + (time.monotonic() - last_mono))
                    else:
                        samples = []
                except Exception as e:  # a decoder bug: count it, keep the loop
                    c.reject("internal_error", repr(e))
                    samples = []
                st["published"] += _publish(bus, c, samples)
    finally:
        with lock:
            st["published"] += _publish(bus, c, dec.flush())
        if own and can_bus is not None:
            _shutdown(can_bus)
        rt.stop()
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:
                pass


def _shutdown(can_bus) -> None:
    try:
        can_bus.shutdown()
    except Exception:
        pass


# ============================================================================ TCM2

class _LineReader:
    """Bytes from the port -> (end-of-line time, text) per LF-terminated line.

    A word's bytes come one at a time at the baud rate (about a millisecond apart at 9600),
    and a read returns at the first: reading each as it comes would wake the driver some 50
    times a word. Once a word has begun, the reader instead sleeps through the part of it
    that is sure to come yet (the shortest of the last words' lengths, less
    _WORD_END_MARGIN bytes), then reads byte by byte again, so the LF is still stamped when
    it arrives. A word that much shorter than the last ones ends within the sleep; its LF is
    then stamped at the read after it (counted as ``late_stamps``)."""

    def __init__(self, ser: serial.Serial, c: Counters, byte_s: float = 0.0):
        self.ser, self.c = ser, c
        self.byte_s = byte_s
        self.buf = bytearray()
        self.fresh = True   # the next line may be the tail of a word already in flight
        self.dropping = False  # an overlong line was cut: its rest, up to the LF, is dropped too
        self.word_lens: deque[int] = deque(maxlen=4)   # the last words' lengths, CR LF included
        self.quiet_until = 0.0   # time.time() until which the word in flight needs no read
        self.reads = 0

    def restart(self) -> None:
        self.buf.clear()
        self.fresh = True
        self.dropping = False
        self.quiet_until = 0.0

    def poll(self) -> list[tuple[float, str]]:
        slept = self.quiet_until - time.time()
        if slept > 0:
            time.sleep(slept)
        data = self.ser.read(max(1, self.ser.in_waiting))  # blocks up to the port timeout
        t = time.time()
        self.reads += 1
        if not data:
            self.quiet_until = 0.0
            return []
        lf_in_sleep = slept > 0 and b"\n" in data
        self.buf += data
        out = []
        while True:
            i = self.buf.find(b"\n")
            if i < 0:
                break
            line = bytes(self.buf[:i]).rstrip(b"\r")
            del self.buf[:i + 1]
            if self.dropping:
                self.dropping = False  # the rest of the overlong line: already counted
                continue
            if self.fresh:
                self.fresh = False
                if not line.startswith((b"$", b":")):
                    # Opened (or flushed) in the middle of a word: its tail, not a corrupt line.
                    self.c.inc("leading_fragments")
                    continue
            out.append((t, line.decode("latin-1")))
            if line.startswith(b"$"):
                self.word_lens.append(i + 1)
                if lf_in_sleep:
                    self.c.inc("late_stamps")
        if len(self.buf) > _MAX_LINE:
            self.c.reject("overlong_line", f"{len(self.buf)} bytes without LF")
            self.buf.clear()
            self.dropping = True
        self.quiet_until = 0.0
        if self.byte_s > 0 and self.word_lens and self.buf[:1] == b"$" and not self.dropping:
            still = min(self.word_lens) - len(self.buf) - _WORD_END_MARGIN
            if still > 0:
                self.quiet_until = t + still * self.byte_s
        return out


class _Tcm2Link:
    """One open port: the start-up handshake, then the word stream."""

    def __init__(self, cfg: Config, ser: serial.Serial, parser: Tcm2Parser, st: dict):
        self.ser, self.parser, self.c, self.st = ser, parser, parser.counters, st
        self.silence_s = cfg.sensors.tcm2.restart_silence_s
        self.commands = icd.tcm2_startup_commands(cfg.sensors.tcm2.rate_hz)
        self.reader = _LineReader(ser, self.c, byte_s=10.0 / cfg.sensors.tcm2.baudrate)   # 8N1: 10 bits
        self.cmd_i = None           # index of the command awaiting its reply; None when not starting
        self.sent_t = 0.0
        self.retry_at = 0.0         # after a failed attempt, the next one
        self.last_word = time.monotonic()

    def send(self, text: str) -> None:
        self.ser.write((text + icd.TCM2_CMD_END).encode("ascii"))
        self.sent_t = time.monotonic()

    def begin(self) -> None:
        self.c.inc("startups")
        self.st["state"] = "starting"
        self.cmd_i = 0
        self.ser.reset_input_buffer()
        self.reader.restart()
        self.send(self.commands[0])

    def fail(self, reason: str, detail: str) -> None:
        self.c.reject(reason, detail)
        self.cmd_i = None
        self.st["state"] = "start_failed"
        self.retry_at = time.monotonic() + self.silence_s

    def reply(self, text: str) -> None:
        self.st["last_reply"] = text
        if self.cmd_i is None:
            self.c.inc("unsolicited_replies")
            return
        cmd = self.commands[self.cmd_i]
        if text != icd.TCM2_REPLY_OK:
            self.fail("startup_error_reply", f"{cmd!r} answered {text!r}")
            return
        self.cmd_i += 1
        if self.cmd_i == len(self.commands):
            self.cmd_i = None
            self.st["state"] = "streaming"
            self.c.inc("startups_ok")
            self.last_word = time.monotonic()
        else:
            self.send(self.commands[self.cmd_i])

    def step(self, bus) -> int:
        """Read what came, publish the words; returns the number published."""
        published = 0
        for t, text in self.reader.poll():
            if text.startswith(icd.TCM2_REPLY_OK):
                self.parser.counters.inc("replies")
                self.reply(text)
                continue
            sample = self.parser.feed(t, text)
            if sample is not None:
                self.last_word = time.monotonic()
                published += _publish(bus, self.c, [sample])
        now = time.monotonic()
        if self.cmd_i is not None:
            if now - self.sent_t > self.silence_s:
                self.fail("startup_no_reply", f"no reply to {self.commands[self.cmd_i]!r}")
        elif self.st["state"] == "start_failed":
            if now >= self.retry_at:
                self.begin()
        elif now - self.last_word > self.silence_s:
            self.c.inc("silence_restarts")
            self.c.note("silence", f"no word for {now - self.last_word:.1f} s: resending the start-up sequence")
            self.begin()
        return published


def run_tcm2(cfg: Config, bus, stop: threading.Event, port: str | None = None, name: str = "tcm2") -> None:
    tc = cfg.sensors.tcm2
    port = port or tc.port
    parser = Tcm2Parser(cfg, name=name)
    c = parser.counters
    st = {"connected": False, "state": "disconnected", "last_reply": "", "published": 0}
    lock = threading.Lock()

    def snapshot():
        with lock:
            return health(name, st["connected"], c, frames_seen=c.counts["lines"], published=st["published"],
                          gaps=0, extra={"state": st["state"], "port": port, "last_reply": st["last_reply"],
                                         **dict(c.counts)})

    rt = DriverRuntime(name, bus, snapshot).start()
    ser = None
    try:
        while not stop.is_set():
            try:
                ser = serial.Serial(port, baudrate=tc.baudrate, bytesize=serial.EIGHTBITS,
                                    parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                                    timeout=_SERIAL_POLL_S, write_timeout=1.0, xonxoff=False, rtscts=False)
            except (serial.SerialException, OSError, ValueError) as e:
                with lock:
                    st["connected"], st["state"] = False, "disconnected"
                c.note("open", f"cannot open {port}: {e}")
                c.inc("open_failures")
                c.last_error = f"cannot open {port}: {e}"
                stop.wait(tc.reconnect_interval_s)
                continue
            with lock:
                st["connected"] = True
                c.inc("connects")
            c.note("open", f"{port} open", level=20)
            try:
                link = _Tcm2Link(cfg, ser, parser, st)
                with lock:
                    link.begin()
                while not stop.is_set():
                    try:
                        n = link.step(bus)  # blocks up to _SERIAL_POLL_S in the read
                    except _PORT_ERRORS:
                        raise
                    except Exception as e:  # a parser bug must not end the driver
                        c.reject("internal_error", repr(e))
                        n = 0
                    with lock:
                        st["published"] += n
            except _PORT_ERRORS as e:
                c.reject("port_lost", f"{port}: {e}")
                c.inc("disconnects")
            finally:
                with lock:
                    st["connected"], st["state"] = False, "disconnected"
                try:
                    ser.close()
                except Exception:
                    pass
                ser = None
            stop.wait(tc.reconnect_interval_s)
    finally:
        rt.stop()
