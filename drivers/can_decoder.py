"""The one place a CAN frame becomes a sample: ``CanDecoder(cfg).feed(msg) -> [Message]``.

Pure (no I/O): frames in (``can.Message`` with its receive ``timestamp``), samples out, so
the live runner, the replay and the calibration tool all decode the same way. Frames are
decoded through the project's DBC (cantools, drivers.icd.database()), then handed by id to
:mod:`drivers.motionpak`, :mod:`drivers.depth` and :mod:`drivers.thrust`; the ADC1
heartbeat is tracked here.

Everything time-dependent (conversion grouping, gap expiry, node loss) runs on the frames'
receive timestamps, never on the wall clock: :meth:`CanDecoder.tick` advances that clock
when the bus is quiet (the runner extrapolates it), :meth:`CanDecoder.flush` ends a capture.

Heartbeat: boot-up (0x00) restarts seq tracking at once (see drivers.motionpak); no
heartbeat for ``icd.heartbeat_timeout_s`` (counted from the last heartbeat, or from the
first frame if none came yet) reports the node lost until the next heartbeat.

Rejected (counted by reason, logged at a limited rate, never raised): error, remote,
extended-id and FD frames, unknown ids, a DLC other than the DBC's, a non-finite
timestamp, plus the per-device reasons of the device modules.
"""
from __future__ import annotations

import math

import can
import cantools

from drivers import icd
from drivers.base import Counters
from drivers.depth import DepthDecoder
from drivers.motionpak import MotionPakAssembler
from drivers.thrust import ThrustDecoder
from gateway.config import Config
from gateway.schema import Message

NMT_NAMES = {icd.NMT_BOOT_UP: "boot_up", icd.NMT_OPERATIONAL: "operational",
             icd.NMT_PRE_OPERATIONAL: "pre_operational"}
_MP_SIGNALS = {icd.MP_GYRO: ("gyro_x", "gyro_y", "gyro_z"), icd.MP_ACCEL: ("accel_x", "accel_y", "accel_z"),
               icd.MP_AUX: ("temperature", "vref")}
_FRAME_KEY = {fid: f"frames_0x{fid:03X}" for fid in
              (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX, icd.DEPTH, icd.THRUST_CMD, icd.ADC1_HEARTBEAT)}


class CanDecoder:
    def __init__(self, cfg: Config, apply_calibration: bool = True, name: str = "can"):
        self.cfg = cfg
        self.counters = Counters(name)
        self.motionpak = MotionPakAssembler(cfg, self.counters, apply_calibration)
        self.depth = DepthDecoder(cfg, self.counters, apply_calibration)
        self.thrust = ThrustDecoder(cfg, self.counters)
        db = icd.database()
        self._defs = {fid: db.get_message_by_frame_id(fid) for fid in
                      (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX, icd.DEPTH, icd.THRUST_CMD, icd.ADC1_HEARTBEAT)}
        self.hb_timeout_s = cfg.icd.heartbeat_timeout_s
        self.node_state = "unknown"
        self.node_lost = False
        self._hb_last_t: float | None = None
        self._first_t: float | None = None
        self._now = -math.inf

    # ------------------------------------------------------------------ API

    def feed(self, msg: can.Message) -> list[Message]:
        """Decode one received frame; returns the samples it completes (maybe none)."""
        c = self.counters
        c.inc("frames")
        t = msg.timestamp
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            c.reject("bad_timestamp", repr(t))
            return []
        if msg.is_error_frame:
            c.reject("error_frame")
            return self._after(t, [])
        if msg.is_remote_frame:
            c.reject("remote_frame", f"0x{msg.arbitration_id:X}")
            return self._after(t, [])
        if msg.is_extended_id:
            c.reject("extended_id", f"0x{msg.arbitration_id:08X}")
            return self._after(t, [])
        if getattr(msg, "is_fd", False):
            c.reject("fd_frame", f"0x{msg.arbitration_id:03X}")
            return self._after(t, [])
        fid = msg.arbitration_id
        mdef = self._defs.get(fid)
        if mdef is None:
            c.reject("unknown_id", f"0x{fid:03X}")
            return self._after(t, [])
        data = bytes(msg.data)
        if len(data) != mdef.length:
            c.reject("bad_dlc", f"0x{fid:03X} with {len(data)} bytes (DBC: {mdef.length})")
            return self._after(t, [])
        try:
            sig = mdef.decode(data, decode_choices=False, scaling=False)
        except (cantools.database.DecodeError, ValueError, KeyError) as e:  # pragma: no cover - length checked
            c.reject("undecodable", f"0x{fid:03X}: {e}")
            return self._after(t, [])
        if self._first_t is None:
            self._first_t = t
        c.inc(_FRAME_KEY[fid])
        out: list[Message] = []
        if fid in _MP_SIGNALS:
            counts = tuple(int(sig[s]) for s in _MP_SIGNALS[fid])
            out += self.motionpak.add(fid, int(sig["seq"]), counts, int(sig["status"]), t)
            return self._after(t, out, released=True)
        elif fid == icd.DEPTH:
            seq, status = int(sig["seq"]), int(sig["status"])
            conv = self.motionpak.conversion(seq, t)
            s = self.depth.add(seq, int(sig["pressure"]), int(sig["excitation"]), status, t,
                               conv[0] if conv else None, conv[1] if conv else None)
            if s is not None:
                out.append(s)
        elif fid == icd.THRUST_CMD:
            s = self.thrust.add([int(sig[f"t{i}"]) for i in range(1, 6)], int(sig["seq"]), int(sig["flags"]), t)
            if s is not None:
                out.append(s)
        elif fid == icd.ADC1_HEARTBEAT:
            out += self._heartbeat(int(sig["nmt_state"]), t)
        return self._after(t, out)

    def tick(self, now: float) -> list[Message]:
        """Advance the frame clock without a frame: expire partial conversions, detect node loss."""
        if not math.isfinite(now):
            return []
        return self._after(now, [])

    def flush(self) -> list[Message]:
        """End of input: publish every pending conversion (partial) and count the missing ones."""
        out = self.motionpak.flush()
        self.counters.inc("published", len(out))
        return out

    def zero_depth(self) -> None:
        """Take the depth surface zero again (the ``cmd/depth/zero`` command)."""
        self.depth.zero()

    @property
    def frames_seen(self) -> int:
        return self.counters.counts["frames"]

    @property
    def published(self) -> int:
        return self.counters.counts["published"]

    @property
    def gaps(self) -> int:
        return self.counters.counts["mp_gaps"]

    def health_extra(self) -> dict:
        """Per-device counts and the ADC1 node state, for DriverHealth.extra."""
        return {"adc1": self.node_state, "adc1_lost": self.node_lost, **dict(self.counters.counts),
                "depth_zero_m": self.depth.zero_m, "depth_zero_established": self.depth.zero_established}

    # ------------------------------------------------------------------ internals

    def _heartbeat(self, state: int, t: float) -> list[Message]:
        c = self.counters
        c.inc("heartbeats")
        self._hb_last_t = t if self._hb_last_t is None else max(self._hb_last_t, t)
        if self.node_lost:
            self.node_lost = False
            c.inc("adc1_recovered")
            c.note("adc1", "ADC1 heartbeat back")
        name = NMT_NAMES.get(state)
        if name is None:
            c.reject("heartbeat_bad_state", f"NMT state 0x{state:02X}")
            return []
        self.node_state = name
        if state == icd.NMT_BOOT_UP:
            self.depth.resync()
            return self.motionpak.boot_up()
        return []

    def _after(self, t: float, out: list[Message], released: bool = False) -> list[Message]:
        if t > self._now:
            self._now = t
        if not released:  # a MotionPak frame has just released what it could
            out += self.motionpak.tick(self._now)
        ref = self._hb_last_t if self._hb_last_t is not None else self._first_t
        if ref is not None and not self.node_lost and self._now - ref > self.hb_timeout_s:
            self.node_lost = True
            self.node_state = "lost"
            self.counters.inc("adc1_lost")
            self.counters.note("adc1", f"ADC1 lost: no heartbeat for {self._now - ref:.1f} s")
        if out:
            self.counters.inc("published", len(out))
        return out
