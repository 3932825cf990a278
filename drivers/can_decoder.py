"""The one place a CAN frame becomes a sample: ``CanDecoder(cfg).feed(msg) -> [Message]``.

Pure (no I/O): frames in (``can.Message`` with its receive ``timestamp``), samples out, so
the live runner, the replay and the calibration tool all decode the same way. Frames are
decoded through the project's DBC (gateway.contract.icd.database()): its layout is turned into a
``struct`` format at start-up (:func:`struct_layout`; cantools' own decode for a frame whose
layout is not plain, or with ``frame_decoder="cantools"``), and the signals go by id to the
MotionPak, depth and thrust logic (documented in :mod:`drivers.motionpak`,
:mod:`drivers.depth`, :mod:`drivers.thrust`); the ADC1 heartbeat is tracked here.

That logic is one compiled state machine, drivers/can_kernel.py. The live driver calls it a
frame at a time (:meth:`CanDecoder.feed`, a few microseconds); the replay hands it a whole
capture (:meth:`CanDecoder.feed_frames` on tools.captures.read_can_frames arrays, the DBC
layout applied to all frames at once by :func:`drivers.can_kernel.unpack`), which is what
makes the 500x real-time replay possible. Same code, same samples, same counts.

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

import contextlib
import gc
import math
import operator
import struct

import can
import cantools
import numpy as np

from drivers import can_kernel as ck
from drivers import depth, motionpak, thrust
from gateway.contract import icd
from drivers.base import Counters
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
    """One frame id's decoding in Python (a frame at a time): the DBC length, and a function
    bytes -> the raw signals in ``_WANT`` order (struct + reorder, or cantools when the layout
    is not plain)."""
    __slots__ = ("length", "values", "plain")

    def __init__(self, mdef, want: tuple[str, ...], use_struct: bool):
        self.length = mdef.length
        layout = struct_layout(mdef) if use_struct else None
        self.plain = layout is not None
        if layout is not None:
            st, names = layout
            ix = [names.index(n) for n in want]
            # itemgetter of one index gives a scalar: ask for it twice to keep a tuple.
            pick = operator.itemgetter(*(ix if len(ix) > 1 else ix * 2))
            unpack = st.unpack
            self.values = lambda data: pick(unpack(data))
        else:
            def values(data, _decode=mdef.decode):
                sig = _decode(bytes(data), decode_choices=False, scaling=False)
                return tuple(int(sig[n]) for n in want)
            self.values = values


def _signal_layout(mdef, want: tuple[str, ...]) -> list[tuple[int, int, int]]:
    """(byte offset, bytes, signed) of each wanted signal of a plain DBC message."""
    sig = {s.name: s for s in mdef.signals}
    return [(sig[n].start // 8, sig[n].length // 8, int(bool(sig[n].is_signed))) for n in want]


_NO_SIGNALS = (0,) * 7
# The kernel's compiled entry (numba's dispatcher would look up the argument types on every
# call, a good part of a live frame's cost; the types are fixed here). With NUMBA_DISABLE_JIT
# (the mutation bench) ``run`` is the Python function itself.
_run = next(iter(ck.run.overloads.values())).entry_point if hasattr(ck.run, "overloads") else ck.run
_SAMPLE = {ck.O_MP: motionpak.sample, ck.O_DEPTH: depth.sample, ck.O_THRUST: thrust.sample}
_ROWS_MAX = 16  # output rows up to this many are made samples a row at a time, more by columns
_REASONS = {ck.RESTART_STATUS_BIT: "status bit2 (first conversion after node start)",
            ck.RESTART_BOOT_UP: "heartbeat boot-up"}
_ODD_KIND = ((ck.KIND_ERROR, "is_error_frame"), (ck.KIND_REMOTE, "is_remote_frame"),
             (ck.KIND_EXTENDED, "is_extended_id"))


class CanDecoder:
    def __init__(self, cfg: Config, apply_calibration: bool = True, name: str = "can",
                 frame_decoder: str = "struct"):
        """``frame_decoder``: "struct" (the DBC's layout as a struct format, derived at start-up)
        or "cantools" (cantools' own decode of every frame, the slower reference)."""
        self.cfg = cfg
        self.counters = Counters(name)
        if frame_decoder not in ("struct", "cantools"):
            raise ValueError(f"frame_decoder {frame_decoder!r}: expected 'struct' or 'cantools'")
        db = icd.database()
        self._defs = {fid: db.get_message_by_frame_id(fid) for fid in _WANT}
        self._frames = {fid: _Frame(m, _WANT[fid], frame_decoder == "struct") for fid, m in self._defs.items()}
        # The plain frames' layout for unpacking a whole capture at once (ck.unpack); the
        # others are decoded a frame at a time in Python.
        plain = [fid for fid in _WANT if self._frames[fid].plain]
        self._lay_id = np.array(plain, dtype=np.int64)
        self._lay_len = np.array([self._defs[f].length for f in plain], dtype=np.int64)
        self._lay = np.zeros((len(plain), 7, 3), dtype=np.int64)
        for j, fid in enumerate(plain):
            for s, row in enumerate(_signal_layout(self._defs[fid], _WANT[fid])):
                self._lay[j, s] = row
        self._not_plain = [fid for fid in _WANT if not self._frames[fid].plain]
        self.hb_timeout_s = cfg.icd.heartbeat_timeout_s
        self.zero_max_m = cfg.sensors.depth.surface_zero_max_m

        params, params_i = np.zeros(ck.PARAM_SIZE), np.zeros(ck.IPARAM_SIZE, dtype=np.int64)
        motionpak.kernel_params(cfg, params, params_i, apply_calibration)
        depth.kernel_params(cfg, params, params_i, apply_calibration)
        thrust.kernel_params(cfg, params, params_i)
        params[ck.PARAM_HB_TIMEOUT] = self.hb_timeout_s
        ids = (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX, icd.DEPTH, icd.THRUST_CMD, icd.ADC1_HEARTBEAT)
        for j, fid in enumerate(ids):
            params_i[ck.IPARAM_ID_GYRO + j] = fid
            params_i[ck.IPARAM_LEN_GYRO + j] = self._defs[fid].length
        params_i[ck.IPARAM_ST_CLIPPED] = icd.STATUS_CLIPPED
        params_i[ck.IPARAM_ST_REF_FAULT] = icd.STATUS_REF_FAULT
        params_i[ck.IPARAM_ST_FIRST] = icd.STATUS_FIRST
        params_i[ck.IPARAM_COUNT_MAX] = icd.COUNT_MAX
        params_i[ck.IPARAM_NMT_BOOT_UP] = icd.NMT_BOOT_UP
        params_i[ck.IPARAM_NMT_OPERATIONAL] = icd.NMT_OPERATIONAL
        params_i[ck.IPARAM_NMT_PRE_OPERATIONAL] = icd.NMT_PRE_OPERATIONAL
        assert icd.SEQ_MODULO == ck.SEQ_MODULO
        state, state_f = np.zeros(ck.S_SIZE, dtype=np.int64), np.zeros(ck.F_SIZE)
        state_f[ck.F_MP_NOW] = state_f[ck.F_NOW] = -math.inf
        state[ck.S_NODE_STATE] = ck.N_UNKNOWN
        # state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events,
        # events_f, counts (drivers/can_kernel.py); the tables and outputs grow as needed.
        self._B = [state, state_f, params, params_i,
                   np.zeros((8, ck.CONV_WIDTH), dtype=np.int64), np.zeros(8),
                   np.zeros((ck.RECENT_KEEP, ck.RECENT_WIDTH), dtype=np.int64), np.zeros(ck.RECENT_KEEP),
                   np.zeros((16, ck.O_WIDTH), dtype=np.int64), np.zeros((16, ck.OF_WIDTH)),
                   np.zeros((32, ck.E_WIDTH), dtype=np.int64), np.zeros((32, ck.EF_WIDTH)),
                   np.zeros((ck.C_ROWS, len(ck.COUNTERS)), dtype=np.int64)]
        # One frame's input (the live path), reused: id, kind, DLC and the signals are views of
        # one array, filled with one assignment.
        self._one_t = np.zeros(1)
        self._one_x = np.zeros(10, dtype=np.int64)
        x = self._one_x
        self._one_id, self._one_kind, self._one_dlc, self._one_v = x[0:1], x[1:2], x[2:3], x[3:].reshape(1, 7)
        self._undecodable = ""

    # ------------------------------------------------------------------ API

    def feed(self, msg: can.Message) -> list[Message]:
        """Decode one received frame; returns the samples it completes (maybe none)."""
        t = msg.timestamp
        if (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or getattr(msg, "is_fd", False)
                or not isinstance(t, (int, float)) or not math.isfinite(t)):
            return self._odd(msg)
        return self._one(t, msg.arbitration_id, ck.KIND_DATA, msg.data)

    def feed_frame(self, t: float, frame_id: int, data) -> list[Message]:
        """:meth:`feed` for a classic data frame with a standard id given as its fields."""
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            self.counters.inc("frames")
            self.counters.reject("bad_timestamp", repr(t))
            return []
        return self._one(t, frame_id, ck.KIND_DATA, data)

    def feed_frames(self, t: np.ndarray, frame_id: np.ndarray, kind: np.ndarray, dlc: np.ndarray,
                    data: np.ndarray, arrays: bool = False) -> tuple[list[Message], np.ndarray]:
        """Many frames at once (a capture, tools.captures.read_can_frames): receive times,
        ids, kinds (drivers.can_kernel K_*: data, error, remote, extended, FD, bad timestamp),
        DLCs and the bytes (N x 8). Returns the samples, in the order :meth:`feed` one frame at
        a time would have given them, and for each the index of the frame that released it.
        ``arrays``: the samples as the kernel's output rows instead, (O, OF)
        (drivers/can_kernel.py O_*; what the sample objects are built from)."""
        n = len(t)
        FT = np.require(t, np.float64, "CW")
        FID, FK, FDLC = (np.require(a, np.int64, "CW") for a in (frame_id, kind, dlc))
        FV = np.zeros((n, 7), dtype=np.int64)
        ck.unpack(FID, FK, FDLC, np.require(data, np.uint8, "CW"), self._lay_id, self._lay_len, self._lay, FV)
        for fid in self._not_plain:  # cantools, a frame at a time
            fr = self._frames[fid]
            for i in np.flatnonzero((FID == fid) & (FK == ck.KIND_DATA) & (FDLC == fr.length)).tolist():
                FV[i, :len(_WANT[fid])] = fr.values(bytes(data[i, :fr.length]))
        self._reserve(n)
        i = 0
        while True:
            i = _run(ck.OP_FRAMES, 0.0, i, FT, FID, FK, FDLC, FV, *self._B)
            if i >= n:
                break
            self._grow()
        with gc_paused():
            return self._drain(frames=True, arrays=arrays)

    def tick(self, now: float) -> list[Message]:
        """Advance the frame clock without a frame: expire partial conversions, detect node loss."""
        if not math.isfinite(now):
            return []
        return self._op(ck.OP_TICK, float(now))

    def flush(self) -> list[Message]:
        """End of input: publish every pending conversion (partial) and count the missing ones."""
        out = self._op(ck.OP_FLUSH, 0.0)
        self.counters.inc("published", len(out))
        return out

    def zero_depth(self) -> None:
        """Take the depth surface zero again (the ``cmd/depth/zero`` command)."""
        state, state_f = self._B[0], self._B[1]
        state_f[ck.F_D_ZERO_SUM] = 0.0
        state[ck.S_D_ZERO_N] = 0
        state[ck.S_D_ZERO_EST] = 0
        self.counters.inc("depth_zero_commands")

    @property
    def node_state(self) -> str:
        return ck.NODE_STATES[int(self._B[0][ck.S_NODE_STATE])]

    @property
    def node_lost(self) -> bool:
        return bool(self._B[0][ck.S_NODE_LOST])

    @property
    def depth_zero_m(self) -> float:
        return float(self._B[1][ck.F_D_ZERO_M])

    @property
    def depth_zero_established(self) -> bool:
        return bool(self._B[0][ck.S_D_ZERO_EST])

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
                "depth_zero_m": self.depth_zero_m, "depth_zero_established": self.depth_zero_established}

    # ------------------------------------------------------------------ internals

    def _odd(self, msg: can.Message) -> list[Message]:
        """Frames that are not classic standard-id data frames, and bad timestamps: counted."""
        t = msg.timestamp
        if not isinstance(t, (int, float)) or not math.isfinite(t):
            self.counters.inc("frames")
            self.counters.reject("bad_timestamp", repr(t))
            return []
        kind = next((kd for kd, attr in _ODD_KIND if getattr(msg, attr)), ck.KIND_FD)
        return self._one(t, msg.arbitration_id, kind, b"")

    def _one(self, t, fid: int, kind: int, data) -> list[Message]:
        """One frame through the kernel."""
        fr = self._frames.get(fid) if kind == ck.KIND_DATA else None
        v = _NO_SIGNALS
        if fr is not None and len(data) == fr.length:
            try:
                v = (fr.values(data) + _NO_SIGNALS)[:7]
            except (cantools.database.DecodeError, ValueError, KeyError, struct.error) as e:  # pragma: no cover
                kind = ck.KIND_UNDECODABLE
                self._undecodable = f"0x{fid:03X}: {e}"
        self._one_t[0] = t
        # (the heartbeat's itemgetter gives its one signal twice: the kernel reads the first)
        self._one_x[:] = (fid if -(1 << 63) <= fid < (1 << 63) else -1, kind, len(data)) + v
        while _run(ck.OP_FRAMES, 0.0, 0, self._one_t, self._one_id, self._one_kind, self._one_dlc,
                     self._one_v, *self._B) < 1:
            self._grow()
        out = self._drain()
        if type(t) is not float:  # ThrustSample carries the receive time as given
            for s in out:
                if type(s).__name__ == "ThrustSample":
                    s.t_s = t
        return out

    def _op(self, op: int, now: float) -> list[Message]:
        while _run(op, now, 0, self._one_t, self._one_id, self._one_kind, self._one_dlc, self._one_v,
                     *self._B) < 1:
            self._grow()
        return self._drain()

    def _reserve(self, n_frames: int) -> None:
        """Output room for n frames (a sample each at most, plus what is pending)."""
        B, state = self._B, self._B[0]
        need = int((0 if state[ck.S_CLEAR] else state[ck.S_NOUT]) + n_frames + state[ck.S_NP] + 3)
        if B[8].shape[0] < need:
            B[8], B[9] = _grown(B[8], need), _grown(B[9], need)

    def _grow(self) -> None:
        """Double what the kernel found too small for its next step (ck._room)."""
        B, state = self._B, self._B[0]
        nt, window = int(state[ck.S_NT]), int(B[3][ck.IPARAM_WINDOW])
        for j, m in ((4, nt + window + 2), (8, state[ck.S_NOUT] + state[ck.S_NP] + 3),
                     (10, state[ck.S_NEV] + nt + window + ck.EV_MARGIN)):
            if B[j].shape[0] < m:
                rows = max(2 * B[j].shape[0], int(m))
                B[j], B[j + 1] = _grown(B[j], rows), _grown(B[j + 1], rows)

    def _drain(self, frames: bool = False, arrays: bool = False):
        """Counters, events and samples out of the kernel's arrays (which the next call empties).
        ``arrays``: the samples as output rows (O, OF), copies."""
        B = self._B
        state = B[0]
        n_touched, n, n_ev = state[ck.S_NORD:ck.S_NEV + 1].tolist()
        state[ck.S_CLEAR] = 1
        if n_touched:  # the counters touched, in the order they were first touched (the Counter's key order)
            counts, names = self.counters.counts, ck.COUNTERS
            codes, incs = B[12][2:4, :n_touched].tolist()
            for code, x in zip(codes, incs):
                counts[names[code]] += x
        if n_ev:
            self._events(n_ev)
        if n == 0:
            if arrays:
                return (B[8][:0].copy(), B[9][:0].copy()), np.zeros(0, dtype=np.int64)
            return ([], np.zeros(0, dtype=np.int64)) if frames else []
        O, OF = B[8][:n], B[9][:n]
        if arrays:
            return (O.copy(), OF.copy()), O[:, ck.O_FRAME].copy()
        kinds = O[:, ck.O_KIND]
        if n < _ROWS_MAX:  # a few (the live driver): a row at a time
            out = [_SAMPLE[o[0]](o, f) for o, f in zip(O.tolist(), OF.tolist())]
        elif not kinds.any():  # MotionPak only: a column at a time
            out = motionpak.samples(O, OF)
        else:
            rows = [np.flatnonzero(kinds == kd) for kd in (ck.O_MP, ck.O_DEPTH, ck.O_THRUST)]
            its = tuple(iter(mod.samples(O[r], OF[r])).__next__ for mod, r in zip((motionpak, depth, thrust), rows))
            out = [its[kd]() for kd in kinds.tolist()]
        if frames:
            return out, O[:, ck.O_FRAME].copy()
        return out

    def _events(self, n: int) -> None:
        """The kernel's rejects (counted by reason, last error) and notes (logged), in order."""
        c = self.counters
        for (code, _i, a, b, cc, d, e, f, _g), (x, y) in zip(self._B[10][:n].tolist(), self._B[11][:n].tolist()):
            if code == ck.E_GAP:
                c.note("gap", f"conversion {a} lost")
            elif code == ck.E_GAP_DIRECT:
                c.note("gap", f"{a}+ conversions lost before seq {b}")
            elif code == ck.E_MP_DUPLICATE:
                c.reject("duplicate_frame", f"0x{a:03X} seq {b} twice")
            elif code == ck.E_MP_LATE:
                c.reject("late_frame", f"0x{a:03X} seq {b} after its conversion was published")
            elif code == ck.E_RESTART:
                c.note("restart", f"ADC1 restart ({_REASONS[a]}): seq tracking resynchronised")
            elif code == ck.E_ADC1_LOST:
                c.note("adc1", f"ADC1 lost: no heartbeat for {x:.1f} s")
            elif code == ck.E_ADC1_BACK:
                c.note("adc1", "ADC1 heartbeat back")
            elif code == ck.E_UNKNOWN_ID:
                c.reject("unknown_id", f"0x{a:03X}")
            elif code == ck.E_BAD_DLC:
                c.reject("bad_dlc", f"0x{a:03X} with {b} bytes (DBC: {cc})")
            elif code == ck.E_HB_BAD_STATE:
                c.reject("heartbeat_bad_state", f"NMT state 0x{a:02X}")
            elif code == ck.E_D_BAD_EXCITATION:
                c.reject("bad_excitation", f"DEPTH seq {a}: excitation {x:.4f} V")
            elif code == ck.E_D_DUPLICATE:
                c.reject("duplicate_frame", f"DEPTH seq {a} twice")
            elif code == ck.E_D_LATE:
                c.reject("late_frame", f"DEPTH seq {a} after seq {b}")
            elif code == ck.E_T_OUT_OF_RANGE:
                c.reject("thrust_out_of_range", f"THRUST_CMD seq {a} demands {[b, cc, d, e, f]}")
            elif code == ck.E_ZERO_REFUSED:
                c.note("zero", f"surface zero refused: the reading is {x:.3f} m deep "
                               f"(> {self.zero_max_m} m); keeping zero {y:.3f} m")
            elif code == ck.E_BAD_TS:
                c.reject("bad_timestamp", repr(x))
            elif code == ck.E_ERROR_FRAME:
                c.reject("error_frame")
            elif code == ck.E_REMOTE:
                c.reject("remote_frame", f"0x{a:X}")
            elif code == ck.E_EXTENDED:
                c.reject("extended_id", f"0x{a:08X}")
            elif code == ck.E_FD:
                c.reject("fd_frame", f"0x{a:03X}")
            elif code == ck.E_UNDECODABLE:  # pragma: no cover (plain layouts and cantools decode any DLC-right frame)
                c.reject("undecodable", self._undecodable)


def _grown(a: np.ndarray, rows: int) -> np.ndarray:
    out = np.zeros((rows,) + a.shape[1:], dtype=a.dtype)
    out[:a.shape[0]] = a
    return out


@contextlib.contextmanager
def gc_paused():
    """No cyclic garbage collection while a batch of samples is built: they hold no reference
    cycles (refcounting frees them), but every few hundred new objects the collector would
    walk the young ones, and now and then everything alive (measured: half the batch decode
    of a capture). Restores the collector's previous state; other threads see it paused too,
    for the tens of milliseconds a chunk takes."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def decode_capture(can_dec: CanDecoder, tcm2, chunk) -> list[Message]:
    """The samples of one chunk of merged captures (tools.captures.read_capture), in the order
    feeding its frames and lines one by one would give them: the CAN frames through
    :meth:`CanDecoder.feed_frames`, the TCM2 lines through ``tcm2.feed`` (drivers.tcm2.Tcm2Parser),
    line j before frame ``chunk.tcm2_pos[j]`` (``tcm2.feed_many``). No flush: call
    ``can_dec.flush()`` after the last chunk.

    The replay's loop, with tools.captures.read_capture::

        for chunk in read_capture(can_path, tcm2_path):
            for s in decode_capture(can, tcm2, chunk):
                estimator.push(s)
        for s in can.flush():
            estimator.push(s)
    """
    with gc_paused():
        can_out, words, cut = _decode(can_dec, tcm2, chunk, arrays=False)
        if not words:
            return can_out
        out, k0 = [], 0
        for c, s in zip(cut, words):
            out += can_out[k0:c]
            out.append(s)
            k0 = c
        out += can_out[k0:]
        return out


def decode_capture_arrays(can_dec: CanDecoder, tcm2, chunk) -> tuple[tuple[np.ndarray, np.ndarray], list, list]:
    """:func:`decode_capture` with the CAN samples left as the kernel's output rows: ((O, OF),
    the TCM2 samples, and for each the CAN row it goes before). For a consumer of columns
    (tools/replay.py rows_from_decoder): no sample object per CAN sample."""
    with gc_paused():
        return _decode(can_dec, tcm2, chunk, arrays=True)


def _decode(can_dec: CanDecoder, tcm2, chunk, arrays: bool):
    """The CAN samples (objects, or (O, OF) given ``arrays``), the TCM2 samples, and the CAN
    sample index each TCM2 one goes before."""
    fr = chunk.frames
    if len(fr.t):
        can_out, at = can_dec.feed_frames(fr.t, fr.fid, fr.kind, fr.dlc, fr.data, arrays=arrays)
    else:
        can_out = (np.zeros((0, ck.O_WIDTH), np.int64), np.zeros((0, ck.OF_WIDTH))) if arrays else []
        at = np.zeros(0, dtype=np.int64)
    if not chunk.tcm2_t:
        return can_out, [], []
    words = [(p, s) for p, s in zip(chunk.tcm2_pos.tolist(), tcm2.feed_many(chunk.tcm2_t, chunk.tcm2_text))
             if s is not None]
    # Line j was received before frame pos[j]: its sample goes before the first CAN sample
    # that frame (or a later one) released.
    cut = np.searchsorted(at, [p for p, _ in words], side="left").tolist() if words else []
    return can_out, [s for _, s in words], cut
