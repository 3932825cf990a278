"""The one place a CAN frame becomes a sample: ``CanDecoder(cfg).feed(msg) -> [Message]``.

Pure (no I/O): frames in (``can.Message`` with its receive ``timestamp``), samples out, so
the live runner, the replay and the calibration tool all decode the same way. Frames are
decoded through the project's DBC (gateway.contract.icd.database()): its layout is turned into a
``struct`` format at start-up (:func:`struct_layout`; cantools' own decode for a frame whose
layout is not plain, or with ``frame_decoder="cantools"``), then handed by id to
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
import operator
import struct

import can
import cantools

from gateway.contract import icd
from drivers.base import Counters
from reference_decoders.depth import DepthDecoder
from reference_decoders.motionpak import MotionPakAssembler
from reference_decoders.thrust import ThrustDecoder
from gateway.contract.config import Config
from gateway.contract.schema import Message

NMT_NAMES = {icd.NMT_BOOT_UP: "boot_up", icd.NMT_OPERATIONAL: "operational",
             icd.NMT_PRE_OPERATIONAL: "pre_operational"}
_FRAME_KEY = {fid: f"frames_0x{fid:03X}" for fid in
              (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX, icd.DEPTH, icd.THRUST_CMD, icd.ADC1_HEARTBEAT)}
# The raw signals each frame handler takes, in this order.
_WANT = {icd.MP_GYRO: ("gyro_x", "gyro_y", "gyro_z", "seq", "status"),
         icd.MP_ACCEL: ("accel_x", "accel_y", "accel_z", "seq", "status"),
         icd.MP_AUX: ("temperature", "vref", "seq", "status"),
         icd.DEPTH: ("seq", "pressure", "excitation", "status"),
         icd.THRUST_CMD: ("t1", "t2", "t3", "t4", "t5", "seq", "flags"),
         icd.ADC1_HEARTBEAT: ("nmt_state",)}
_INT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
              (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


def struct_layout(mdef) -> tuple[struct.Struct, tuple[str, ...]] | None:
    """The DBC message as a ``struct`` format (and the signal names in its field order), or
    None if it is not expressible so (a signal not byte-aligned little-endian integer of
    8/16/32/64 bits). Decoding with it gives the raw values cantools gives with
    ``scaling=False`` (tests/test_drivers_dbc.py checks on random frames); it costs a tenth."""
    by_byte = {}
    for sig in mdef.signals:
        code = _INT_CODES.get((sig.length, bool(sig.is_signed)))
        if (code is None or sig.byte_order != "little_endian" or sig.start % 8 or sig.multiplexer_ids
                or sig.is_multiplexer or sig.start // 8 in by_byte):
            return None
        by_byte[sig.start // 8] = (code, sig.length // 8, sig.name)
    fmt, names, b = "<", [], 0
    while b < mdef.length:
        if b in by_byte:
            code, n, name = by_byte[b]
            if any(k in by_byte for k in range(b + 1, b + n)):
                return None  # overlapping signals
            fmt, b = fmt + code, b + n
            names.append(name)
        else:
            fmt, b = fmt + "x", b + 1
    if b != mdef.length:
        return None  # the last signal runs past the frame
    return struct.Struct(fmt), tuple(names)


class _Frame:
    """One frame id's decoding: the DBC length, and a function bytes -> the raw signals in
    ``_WANT`` order (struct + reorder, or cantools when the layout is not plain)."""
    __slots__ = ("length", "values", "key", "unpack", "pick")

    def __init__(self, mdef, want: tuple[str, ...], use_struct: bool):
        self.length = mdef.length
        self.key = _FRAME_KEY[mdef.frame_id]
        layout = struct_layout(mdef) if use_struct else None
        self.unpack = self.pick = None
        if layout is not None:
            st, names = layout
            ix = [names.index(n) for n in want]
            # itemgetter of one index gives a scalar: ask for it twice to keep a tuple.
            self.pick = pick = operator.itemgetter(*(ix if len(ix) > 1 else ix * 2))
            self.unpack = unpack = st.unpack
            self.values = lambda data: pick(unpack(data))
        else:
            def values(data, _decode=mdef.decode):
                sig = _decode(bytes(data), decode_choices=False, scaling=False)
                return tuple(int(sig[n]) for n in want)
            self.values = values


class CanDecoder:
    def __init__(self, cfg: Config, apply_calibration: bool = True, name: str = "can",
                 frame_decoder: str = "struct"):
        """``frame_decoder``: "struct" (the DBC's layout as a struct format, derived at start-up)
        or "cantools" (cantools' own decode of every frame, the slower reference)."""
        self.cfg = cfg
        self.counters = Counters(name)
        self.motionpak = MotionPakAssembler(cfg, self.counters, apply_calibration)
        self.depth = DepthDecoder(cfg, self.counters, apply_calibration)
        self.thrust = ThrustDecoder(cfg, self.counters)
        if frame_decoder not in ("struct", "cantools"):
            raise ValueError(f"frame_decoder {frame_decoder!r}: expected 'struct' or 'cantools'")
        db = icd.database()
        self._defs = {fid: db.get_message_by_frame_id(fid) for fid in _WANT}
        self._frames = {fid: _Frame(m, _WANT[fid], frame_decoder == "struct") for fid, m in self._defs.items()}
        self.hb_timeout_s = cfg.icd.heartbeat_timeout_s
        self.node_state = "unknown"
        self.node_lost = False
        self._hb_last_t: float | None = None
        self._first_t: float | None = None
        self._now = -math.inf

    # ------------------------------------------------------------------ API

    def feed(self, msg: can.Message) -> list[Message]:
        """Decode one received frame; returns the samples it completes (maybe none)."""
        t = msg.timestamp
        if (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or getattr(msg, "is_fd", False)
                or not isinstance(t, (int, float)) or not math.isfinite(t)):
            return self._odd(msg)
        self.counters.counts["frames"] += 1
        return self._frame(t, msg.arbitration_id, msg.data)

    def feed_frame(self, t: float, frame_id: int, data) -> list[Message]:
        """:meth:`feed` for a classic data frame with a standard id given as its fields (the
        replay reads these straight from a capture, tools.captures.read_can_records)."""
        self.counters.counts["frames"] += 1
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            self.counters.reject("bad_timestamp", repr(t))
            return []
        return self._frame(t, frame_id, data)

    def _odd(self, msg: can.Message) -> list[Message]:
        """Frames that are not classic standard-id data frames, and bad timestamps: counted."""
        c = self.counters
        c.inc("frames")
        t = msg.timestamp
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            c.reject("bad_timestamp", repr(t))
            return []
        if msg.is_error_frame:
            c.reject("error_frame")
        elif msg.is_remote_frame:
            c.reject("remote_frame", f"0x{msg.arbitration_id:X}")
        elif msg.is_extended_id:
            c.reject("extended_id", f"0x{msg.arbitration_id:08X}")
        else:
            c.reject("fd_frame", f"0x{msg.arbitration_id:03X}")
        return self._after(t, [])

    def _frame(self, t: float, fid: int, data) -> list[Message]:
        fr = self._frames.get(fid)
        if fr is None:
            self.counters.reject("unknown_id", f"0x{fid:03X}")
            return self._after(t, [])
        if len(data) != fr.length:
            self.counters.reject("bad_dlc", f"0x{fid:03X} with {len(data)} bytes (DBC: {fr.length})")
            return self._after(t, [])
        try:
            v = fr.pick(fr.unpack(data)) if fr.unpack is not None else fr.values(data)
        except (cantools.database.DecodeError, ValueError, KeyError, struct.error) as e:  # pragma: no cover
            self.counters.reject("undecodable", f"0x{fid:03X}: {e}")
            return self._after(t, [])
        if self._first_t is None:
            self._first_t = t
        self.counters.counts[fr.key] += 1
        if fid == icd.MP_GYRO or fid == icd.MP_ACCEL:
            out = self.motionpak.add(fid, v[3], v[:3], v[4], t)
            return self._after(t, out, released=True)
        if fid == icd.MP_AUX:
            out = self.motionpak.add(fid, v[2], v[:2], v[3], t)
            return self._after(t, out, released=True)
        out: list[Message] = []
        if fid == icd.DEPTH:
            seq = v[0]
            conv = self.motionpak.conversion(seq, t)
            s = self.depth.add(seq, v[1], v[2], v[3], t, conv[0] if conv else None, conv[1] if conv else None)
            if s is not None:
                out.append(s)
        elif fid == icd.THRUST_CMD:
            s = self.thrust.add(list(v[:5]), v[5], v[6], t)
            if s is not None:
                out.append(s)
        elif fid == icd.ADC1_HEARTBEAT:
            out += self._heartbeat(v[0], t)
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
            self.counters.counts["published"] += len(out)
        return out
