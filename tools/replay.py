"""``kambara replay``: the drivers' decoders and the estimator over captures in the ICD's
formats (ICD 4), as fast as the CPU allows, to a state CSV.

    kambara replay --can can.log --tcm2 tcm2.log [--config FILE] --out state.csv [--summary s.json]
    kambara replay --mcap RECORDING [--config FILE] --out state.csv   # a `kambara record` file or dir

The CAN and serial captures are merged on their receive timestamps and fed, in that order,
to the same decoders the live drivers use (drivers.can_decoder.CanDecoder,
drivers.tcm2.Tcm2Parser; a chunk of the captures at a time) and the same estimator the
service runs (ekf/estimator.py). One row per MotionPak conversion, header
:data:`ekf.estimator.STATE_COLUMNS`, written in blocks by a compiled formatter that gives
the bytes of ``ROW_FORMAT % row`` for the row in degrees (ekf/kernels/layout.py
row_in_degrees: the rows are SI, the CSV is where the angles become degrees).

Bad input: a missing file stops the replay. A line that is not in the capture format (cut,
NaN, bad hex, not ASCII) or whose receive time jumps away from both its neighbours is counted
and skipped (summary ``skipped_lines``, the first few named); with ``--strict`` the first one
stops the replay with the file and line named (tools.captures.CaptureError), once the rows
before it are written (a bad serial line: up to the last good one, CAN frames after it left
out). Frames and words that are in the format but corrupt (checksum, DLC, lost conversions,
out-of-range values) are counted by the decoders and the estimator; decoded samples outside
the vehicle's physical limits (gateway/services/validation.py, as the live service) are refused and
counted (``rejected_samples``); all of it in the summary (printed, and written as JSON with
--summary).
"""
from __future__ import annotations

import heapq
import itertools
import json
import math
import os
import re
import struct
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numba
import numpy as np

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)
from ekf.estimator import STATE_COLUMNS, Estimator, StateRows
from ekf.kernels.layout import (DEPTH_CLIPPED, DEPTH_SAMPLE, DEPTH_VALID, IMU_SAMPLE, KIND_DEPTH, KIND_IMU, KIND_THRUST,
                                SAMPLE_FLAGS, SAMPLE_KIND, SAMPLE_T, SAMPLE_WIDTH, THRUST_ON, THRUST_SAMPLE,
                                row_in_degrees)
from drivers import can_kernel as ck
from ekf import conversion as cv
from gateway.contract.config import Config, load_config
from gateway.services.validation import Limits, implausible, stale_or_future

ROW_FORMAT = ",".join(["%.6f"] + ["%.6f"] * 3 + ["%.8f"] * 4 + ["%.4f"] * 3 + ["%.5f"] * 3 + ["%.6f"] * 3
                      + ["%.3f"] + ["%.5f"] * 3 + ["%.4f"] * 3 + ["%.5f"] * 3)
# ROW_FORMAT's decimals per column, for the compiled writer (_format_rows).
_DECIMALS = np.array([int(d) for d in re.findall(r"%\.(\d)f", ROW_FORMAT)], dtype=np.int64)
assert ",".join(f"%.{d}f" for d in _DECIMALS) == ROW_FORMAT and len(_DECIMALS) == len(STATE_COLUMNS)
assert 1 <= _DECIMALS.min() and _DECIMALS.max() <= 8   # _format_rows' exactness bound
# Constants of _format_rows (numba freezes global arrays into the compiled code).
_POW10 = np.array([10.0 ** k for k in range(17)])
_UPOW10 = np.array([10 ** k for k in range(17)], dtype=np.uint64)
_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), dtype=np.uint8).copy()   # "00".."99"
U64 = numba.uint64   # unsigned digit arithmetic: numba mixes signed and unsigned 64-bit ints as floats
_CSV_BLOCK_ROWS = 2048
_PUSH_BATCH = 256   # decoded samples the replay hands the estimator at a time
# A chunk's decoded rows handed over this many at a time, the CSV written between: the
# estimator's row block (_CSV_BLOCK_ROWS) then holds a slice's rows and its reorder buffer
# without growing (a chunk is minutes of rows).
_PUSH_ROWS = _CSV_BLOCK_ROWS - 64
_ROW_STRUCT = struct.Struct(f"={len(STATE_COLUMNS)}d")
_MAX_CHARS = 28   # a value: sign, 16 integer digits (< 2**53), point, 8 decimals; its separator



def rows_from_decoder(O: np.ndarray, OF: np.ndarray) -> np.ndarray:
    """Sample rows (ekf/kernels/layout.py SAMPLE) of the CAN decoder's output arrays (drivers/can_kernel.py O_*,
    OF; calibrated), in their order: the values the drivers' sample objects would carry
    (drivers/motionpak.py, depth.py, thrust.py samples)."""
    n = len(O)
    rows = np.zeros((n, SAMPLE_WIDTH))
    kind = O[:, ck.O_KIND]
    rows[:, SAMPLE_T] = OF[:, 0]
    mp, dp, th = kind == ck.O_MP, kind == ck.O_DEPTH, kind == ck.O_THRUST
    rows[mp, SAMPLE_KIND], rows[dp, SAMPLE_KIND], rows[th, SAMPLE_KIND] = KIND_IMU, KIND_DEPTH, KIND_THRUST
    # conversion: frames present (mask bits gyro 1, accel 2, aux 4), validity, clipped axes
    m = O[mp, ck.O_MP_MASK]
    fl = np.where(O[mp, ck.O_MP_VALID] != 0, cv.CONV_VALID, 0)
    fl |= np.where(m & 1, cv.CONV_GYRO | (O[mp, ck.O_MP_GCLIP] << cv.CONV_GYRO_CLIP_SHIFT), 0)
    fl |= np.where(m & 2, cv.CONV_ACCEL | (O[mp, ck.O_MP_ACLIP] << cv.CONV_ACCEL_CLIP_SHIFT), 0)
    fl |= np.where(m & 4, cv.CONV_TEMP, 0)
    rows[mp, SAMPLE_FLAGS] = fl
    rows[mp, IMU_SAMPLE.slice("gyro")] = np.where((m & 1)[:, None] != 0, OF[mp, 1:4], 0.0)
    rows[mp, IMU_SAMPLE.slice("specific_force")] = np.where((m & 2)[:, None] != 0, OF[mp, 4:7], 0.0)
    rows[mp, IMU_SAMPLE.slice("temperature")] = np.where((m & 4)[:, None] != 0, OF[mp, 7:8], 0.0)
    rows[dp, SAMPLE_FLAGS] = np.where(O[dp, ck.O_D_VALID] != 0, DEPTH_VALID, 0) | np.where(O[dp, ck.O_D_CLIPPED] != 0,
                                                                                 DEPTH_CLIPPED, 0)
    rows[dp, DEPTH_SAMPLE.slice("depth")] = OF[dp, 1:2]
    rows[th, SAMPLE_FLAGS] = np.where((O[th, ck.O_T_ENABLED] != 0) & (O[th, ck.O_T_ESTOP] == 0), THRUST_ON, 0)
    rows[th, THRUST_SAMPLE.slice("force")] = OF[th, 1:6]
    return rows


class Replay:
    """Decoders + estimator. Feed receive-ordered events, collect rows (or stream them)."""

    def __init__(self, cfg: Config, on_row: Callable[[tuple], None] | None = None, sink: StateRows | None = None,
                 on_flush: Callable[[], None] | None = None):
        """Rows to ``on_row`` (tuples), else into ``sink`` (Estimator's ``rows``), else :attr:`rows`.
        ``on_flush``: called whenever the sink may be emptied (after each slice of a chunk)."""
        from drivers.can_decoder import CanDecoder
        from drivers.tcm2 import Tcm2Parser
        self.cfg = cfg
        self.rows: list[tuple] = []
        if sink is not None:
            self.est = Estimator(cfg, rows=sink)
        else:
            self.est = Estimator(cfg, on_state=on_row if on_row is not None else self.rows.append)
        self.can = CanDecoder(cfg)
        self.tcm2 = Tcm2Parser(cfg)
        self.pushed: Counter = Counter()   # samples handed to the estimator, by kind
        self.limits = Limits.from_config(cfg)
        self.rejected: Counter = Counter()  # samples refused as implausible, "<kind>/<reason>"
        self._queue: list = []
        self.on_flush = on_flush

    def plausible(self, samples) -> list:
        """The samples within the vehicle's limits (gateway/services/validation.py); the rest counted."""
        lim = self.limits
        out = []
        for s in samples:
            why = implausible(s, lim)
            if why is None:
                out.append(s)
            else:
                self.rejected[f"{type(s).KIND}/{why}"] += 1
        return out

    def plausible_rows(self, rows: np.ndarray, before) -> tuple[np.ndarray, object]:
        """:meth:`plausible` of decoded rows (the CAN samples of a chunk), and the TCM2
        positions ``before`` moved to match the rows kept."""
        lim = self.limits
        kind = rows[:, SAMPLE_KIND]
        force, depth = rows[:, THRUST_SAMPLE.slice("force")], rows[:, DEPTH_SAMPLE.slice("depth")]
        gyro, accel = rows[:, IMU_SAMPLE.slice("gyro")], rows[:, IMU_SAMPLE.slice("specific_force")]
        th = (kind == KIND_THRUST) & ((force < lim.thrust_min_n) | (force > lim.thrust_max_n)).any(axis=1)
        dp = (kind == KIND_DEPTH) & ~((depth >= lim.depth_min_m) & (depth <= lim.depth_max_m)).all(axis=1)
        rate = (kind == KIND_IMU) & ~(np.abs(gyro) <= lim.rate_max_rad_s).all(axis=1)
        sf = (kind == KIND_IMU) & ~rate & ~(np.abs(accel) <= lim.specific_force_max_m_s2).all(axis=1)
        bad = th | dp | rate | sf
        if not bad.any():
            return rows, before
        for name, m in (("thrust/thrust_range", th), ("depth/depth_range", dp), ("motionpak/rate_range", rate),
                        ("motionpak/specific_force_range", sf)):
            if m.any():
                self.rejected[name] += int(m.sum())
        if len(before):
            gone = np.concatenate([[0], np.cumsum(bad)])
            before = np.asarray(before, dtype=np.int64) - gone[np.asarray(before, dtype=np.int64)]
        return rows[~bad], before

    def _decoded(self, samples) -> None:
        """Samples from the decoders: checked, counted, and pushed a batch at a time (:meth:`drain`)."""
        samples = self.plausible(samples)
        pushed = self.pushed
        for kind, n in Counter(map(type, samples)).items():   # first seen first, as one by one
            pushed[kind.__name__] += n
        self._queue += samples
        if len(self._queue) >= _PUSH_BATCH:
            self.drain()

    def drain(self) -> None:
        """Push what the decoders gave so far (Estimator.push_many)."""
        batch, self._queue = self._queue, []
        if batch:
            self.est.push_many(batch)

    def feed_can(self, msg) -> None:
        self._decoded(self.can.feed(msg))

    def feed_can_frame(self, t_s: float, frame_id: int, data) -> None:
        """:meth:`feed_can` for a classic standard-id data frame given as its fields."""
        out = self.can.feed_frame(t_s, frame_id, data)
        if out:
            self._decoded(out)

    def feed_chunk(self, chunk) -> None:
        """A tools.captures.read_capture chunk, through the compiled decoders, its samples
        pushed at once: the CAN ones as the decoder's rows, no sample objects
        (drivers.can_decoder.decode_capture_arrays, rows_from_decoder)."""
        from drivers.can_decoder import decode_capture_arrays
        self.drain()
        (O, OF), tcm2, before = decode_capture_arrays(self.can, self.tcm2, chunk)
        rows, before = self.plausible_rows(rows_from_decoder(O, OF), before)
        if tcm2:
            keep = self.plausible(tcm2)
            if len(keep) < len(tcm2):
                before = [b for s, b in zip(tcm2, before) if implausible(s, self.limits) is None]
                tcm2 = keep
        self._count_kinds(rows[:, SAMPLE_KIND], tcm2, before)
        if self.on_flush is None:
            self.est.push_decoded(rows, tcm2, before)
            return
        # _PUSH_ROWS rows at a time; TCM2 word k goes with the slice holding CAN row before[k]
        # (the last slice: those after every row), before[k] made relative to it.
        before = np.asarray(before, dtype=np.int64)
        k = 0
        for a in range(0, max(len(rows), 1), _PUSH_ROWS):
            b = a + _PUSH_ROWS
            hi = len(before) if b >= len(rows) else int(np.searchsorted(before, b, side="left"))
            self.est.push_decoded(rows[a:b], tcm2[k:hi], before[k:hi] - a)
            k = hi
            self.on_flush()

    def _count_kinds(self, kinds: np.ndarray, tcm2: list, before: list) -> None:
        """:attr:`pushed` of a chunk of rows and TCM2 samples, kinds first seen first (as
        counting the objects in order would)."""
        pushed = self.pushed
        names = {KIND_IMU: "MotionPakSample", KIND_DEPTH: "DepthSample", KIND_THRUST: "ThrustSample"}
        first = {}
        for kind in names:
            hit = np.flatnonzero(kinds == kind)
            if len(hit):
                first[names[kind]] = (int(hit[0]), len(hit))
        if tcm2:
            first["Tcm2Sample"] = (int(before[0]) - 0.5, len(tcm2))
        for name, (_, n) in sorted(first.items(), key=lambda kv: kv[1][0]):
            pushed[name] += n

    def feed_tcm2(self, t_s: float, text: str) -> None:
        s = self.tcm2.feed(t_s, text)
        if s is not None:
            self._decoded((s,))

    def finish(self) -> None:
        self._decoded(self.can.flush())
        self.drain()
        self.est.flush()

    def run_events(self, events: Iterable[tuple]) -> None:
        """Simulator-style events: ("can", t, can.Message) and ("tcm2", t_eol, reading, text)."""
        feed_can, feed_tcm2 = self.feed_can, self.feed_tcm2
        for ev in events:
            if ev[0] == "can":
                feed_can(ev[2])
            else:
                feed_tcm2(ev[1], ev[3])
        self.finish()

    def summary(self) -> dict:
        cc, tc = self.can.counters, self.tcm2.counters
        est = self.est.summary()
        return {
            "rows": est["conversions"],
            "can": {"frames": cc.counts.get("frames", 0), "lost_conversions": cc.counts.get("mp_gaps", 0),
                    "rejected": dict(cc.rejects), "counts": dict(cc.counts)},
            "tcm2": {"lines": tc.counts.get("lines", 0), "words": tc.counts.get("words", 0),
                     "rejected_words": sum(tc.rejects.values()), "rejected": dict(tc.rejects),
                     "counts": dict(tc.counts)},
            "estimator": est,
            "samples": dict(self.pushed),
            "rejected_samples": dict(self.rejected),
        }


def decode_events(cfg: Config, events: Iterable[tuple]) -> list:
    """Simulator-style events through the drivers' decoders: the samples, in decode order
    (what the drivers would publish), without the estimator."""
    from drivers.can_decoder import CanDecoder
    from drivers.tcm2 import Tcm2Parser
    can, tcm = CanDecoder(cfg), Tcm2Parser(cfg)
    out: list = []
    for ev in events:
        if ev[0] == "can":
            out += can.feed(ev[2])
        else:
            x = tcm.feed(ev[1], ev[3])
            if x is not None:
                out.append(x)
    return out + can.flush()


def merged_captures(can_path, tcm2_path) -> Iterable[tuple]:
    """The two captures as one receive-time-ordered stream of ("can", t, msg) / ("tcm2", t, None, text)."""
    from tools.captures import read_can_log, read_serial_log
    streams = []
    if can_path is not None:
        streams.append((("can", m.timestamp, m) for m in read_can_log(can_path)))
    if tcm2_path is not None:
        streams.append((("tcm2", t, None, text) for t, text in read_serial_log(tcm2_path)))
    return heapq.merge(*streams, key=lambda e: e[1])


def merged_records(can_path, tcm2_path) -> Iterator[tuple]:
    """The replay's form of :func:`merged_captures`: ``(t, frame_id, data, msg)`` CAN records
    (tools.captures.read_can_records) and ``(t, None, text, None)`` TCM2 lines, in the same
    order (heapq.merge's: the smaller receive time first, CAN first on a tie)."""
    from tools.captures import read_can_records, read_serial_log
    can_it = read_can_records(can_path) if can_path is not None else iter(())
    tcm_it = read_serial_log(tcm2_path) if tcm2_path is not None else iter(())
    nxt = next(tcm_it, None)
    for rec in can_it:
        t = rec[0]
        while nxt is not None and nxt[0] < t:
            yield nxt[0], None, nxt[1], None
            nxt = next(tcm_it, None)
        yield rec
    while nxt is not None:
        yield nxt[0], None, nxt[1], None
        nxt = next(tcm_it, None)


def _last_time(path) -> float | None:
    """Timestamp of a capture's last line (for the progress bar's total), or None."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            n = f.tell()
            f.seek(max(0, n - 4096))
            tail = f.read().decode("latin-1").strip().splitlines()
        for line in reversed(tail):
            if line.startswith("("):
                return float(line[1:line.index(")")])
    except (OSError, ValueError):
        return None
    return None


# ---------------------------------------------------------------------- state CSV

@numba.njit(cache=True, error_model="numpy")
def _format_rows(block, decimals, out):
    """Rows of ``block`` as ROW_FORMAT lines (``"%.<k>f" % v`` per value) into the bytes
    ``out``: (bytes written, rows done). It stops before the first row with a value whose
    bytes it cannot promise (|v| >= 2**53, NaN, inf, or a decimal within 1e-7 of a rounding
    tie): the caller formats that row with ``%``.

    Exact: with a = |v| = i + f, i = floor(a) and f = a - i are exact in binary, and
    f * 10**k is one rounding from the true value (error < 10**k * 2**-53 < 2e-8 for k <= 8),
    so away from a tie the correctly rounded decimal of a (what Python prints) is i and
    round(f * 10**k). One flat loop: helpers taking the arrays cost ~2x (reference counts)."""
    one, two, hundred = U64(1), U64(2), U64(100)
    pos = 0
    m = block.shape[1]
    for row in range(block.shape[0]):
        start = pos
        for j in range(m):
            v = block[row, j]
            k = decimals[j]
            if not abs(v) < 9007199254740992.0:
                return start, row
            a = abs(v)
            fi = math.floor(a)
            y = (a - fi) * _POW10[k]
            fn = math.floor(y)
            r = y - fn
            if abs(r - 0.5) < 1e-7:
                return start, row
            i, n = U64(fi), U64(fn)
            if r > 0.5:
                n += one
            if n >= _UPOW10[k]:              # f rounds up to 1
                n = U64(0)
                i += one
            out[pos] = 45                    # '-', kept only for a negative v, -0.0 too (as %)
            if math.copysign(1.0, v) < 0.0:
                pos += 1
            digits = 1
            while digits < 16 and i >= _UPOW10[digits]:
                digits += 1
            for part in range(2):            # the integer digits, '.', the k decimals (zero-padded), ','
                x, count = (i, digits) if part == 0 else (n, k)
                pos += count
                p = pos - 1
                for _ in range(count >> 1):  # two digits at a time from the right
                    q = x // hundred
                    d = (x - q * hundred) * two
                    out[p] = _PAIRS[d + one]
                    out[p - 1] = _PAIRS[d]
                    p -= 2
                    x = q
                if count & 1:
                    out[p] = U64(48) + x
                out[pos] = 46 if part == 0 else (44 if j < m - 1 else 10)   # '.', then ',' or '\n'
                pos += 1
    return pos, block.shape[0]


class StateCsv:
    """The state CSV (header :data:`STATE_COLUMNS`, rows ``ROW_FORMAT % row_in_degrees(row)``) written in
    blocks of rows by the compiled formatter (the same bytes as ``%``; ~5x cheaper); None:
    count only. The estimator writes into :attr:`sink` (``Estimator(rows=...)``): call
    :meth:`flush` now and then and :meth:`close` at the end."""

    def __init__(self, out_path):
        self.rows = 0
        self.sink = StateRows(_CSV_BLOCK_ROWS)
        self._f = open(out_path, "wb") if out_path is not None else None
        if self._f is not None:
            self._f.write((",".join(STATE_COLUMNS) + "\n").encode())
        self._buf = np.empty(_CSV_BLOCK_ROWS * len(STATE_COLUMNS) * _MAX_CHARS, dtype=np.uint8)

    def flush(self) -> None:
        """Write the sink's rows and empty it."""
        self.write_values(self.sink.values())
        self.sink.clear()

    def write_rows(self, rows: list[tuple]) -> None:
        """Rows given as tuples (an ``on_state`` consumer's)."""
        for k in range(0, len(rows), _CSV_BLOCK_ROWS):
            part = rows[k:k + _CSV_BLOCK_ROWS]
            # struct packs the floats (np.float64 too) exactly, ~3x cheaper than np.array(rows).
            values = np.frombuffer(b"".join(itertools.starmap(_ROW_STRUCT.pack, part)), dtype=np.float64)
            self.write_values(values.reshape(len(part), len(STATE_COLUMNS)))

    def write_values(self, values: np.ndarray) -> None:
        """Rows given as a float64 block (the estimator's: SI, ekf/kernels/layout.py ROW); the
        CSV has the angles in degrees (row_in_degrees), the one edge that converts."""
        self.rows += len(values)
        if self._f is None:
            return
        for k in range(0, len(values), _CSV_BLOCK_ROWS):
            self._write_block(row_in_degrees(values[k:k + _CSV_BLOCK_ROWS]))

    def _write_block(self, block: np.ndarray) -> None:
        done = 0
        while done < len(block):
            n, k = _format_rows(block[done:], _DECIMALS, self._buf)
            self._f.write(self._buf[:n])
            done += k
            if done < len(block):          # a value the formatter leaves to Python
                self._f.write((ROW_FORMAT % tuple(block[done].tolist()) + "\n").encode())
                done += 1

    def close(self) -> None:
        self.flush()
        if self._f is not None:
            self._f.close()


def write_state_csv(rows: list[tuple] | StateRows, out_path) -> None:
    """Rows of :data:`STATE_COLUMNS` values (tuples, or a StateRows) to a state CSV, as
    ``kambara replay`` writes it."""
    out = StateCsv(out_path)
    try:
        if isinstance(rows, StateRows):
            out.write_values(rows.values())
        else:
            out.write_rows(rows)
    finally:
        out.close()


def replay_files(cfg: Config, can_path, tcm2_path, out_path=None, *, progress: bool | None = None,
                 on_finish: Callable[["Replay"], None] | None = None, strict: bool = False) -> dict:
    """Replay two capture files; write the CSV (if ``out_path``) and return the summary.
    The captures are read and decoded a chunk at a time (tools.captures.read_capture,
    drivers.can_decoder.decode_capture, compiled), each chunk's samples pushed together.
    Bad lines are counted and skipped, or with ``strict`` raise at the first."""
    from tools.captures import Skipped, read_capture
    for p in (can_path, tcm2_path):
        if p is not None and not Path(p).is_file():
            raise FileNotFoundError(f"capture not found: {p}")
    out = StateCsv(out_path)
    rep = Replay(cfg, sink=out.sink, on_flush=out.flush)
    ends = [t for t in (_last_time(can_path) if can_path else None, _last_time(tcm2_path) if tcm2_path else None)
            if t is not None]
    t_end = max(ends) if ends else None
    bar = None
    wall0 = time.perf_counter()
    t0 = t_last = None
    skipped = None if strict else Skipped()
    try:
        for chunk in read_capture(can_path, tcm2_path, skipped=skipped):
            rep.feed_chunk(chunk)
            out.flush()
            if chunk.last_t is None:
                continue
            t0 = chunk.first_t if t0 is None else t0
            t_last = chunk.last_t
            if bar is None and t_end is not None and progress is not False:
                from tqdm import tqdm   # not imported when no bar is shown (start-up)
                bar = tqdm(total=round(t_end - t0, 1), unit="s", desc="replay", leave=False,
                           disable=None if progress is None else False)   # None: a bar on a terminal only
            if bar is not None:
                bar.n = round(t_last - t0, 1)
                bar.refresh()
        rep.finish()
        if on_finish is not None:
            on_finish(rep)
    finally:
        if bar is not None:
            bar.close()
        out.close()
    wall = time.perf_counter() - wall0
    s = rep.summary()
    span = (t_last - t0) if t0 is not None and t_last is not None else 0.0
    s["rows_written"] = out.rows
    s["skipped_lines"] = dict(skipped.counts) if skipped is not None else {}
    s["skipped_first"] = [str(e) for e in skipped.first] if skipped is not None else []
    s["capture_span_s"] = round(span, 3)
    s["wall_s"] = round(wall, 3)
    s["speed_x_real_time"] = round(span / wall, 1) if wall > 0 else None
    return s


def replay_mcap(cfg: Config, mcap_path, out_path=None, *, on_finish: Callable[["Replay"], None] | None = None) -> dict:
    """Replay a ``kambara record`` MCAP recording (a file or a directory of rotated files).

    The recorded samples are already the drivers' output, so only the estimator runs again
    (with ``cfg``, which may differ from the configuration the vehicle ran): the same
    Estimator the service runs, fed in recorded (arrival) order through its reorder buffer.
    """
    from gateway.services.recorder import read_mcap
    from gateway.contract.schema import DepthSample, MotionPakSample, Tcm2Sample, ThrustSample
    if not Path(mcap_path).exists():
        raise FileNotFoundError(f"recording not found: {mcap_path}")
    out = StateCsv(out_path)
    rep = Replay(cfg, sink=out.sink)
    wall0 = time.perf_counter()
    times = []
    try:
        for k, r in enumerate(read_mcap(mcap_path, kinds=(MotionPakSample, DepthSample, Tcm2Sample, ThrustSample))):
            if k & 4095 == 0:
                out.flush()
            if r.msg is None:
                rep.pushed["undecodable"] += 1
                continue
            # stamped after the recorder had it: a corrupt time (past ones are a replayed capture's)
            why = implausible(r.msg, rep.limits) or (
                "time_future" if stale_or_future(r.msg.t_s, r.log_time_s, rep.limits) == "time_future" else None)
            if why is not None:
                rep.rejected[f"{type(r.msg).KIND}/{why}"] += 1
                continue
            rep.pushed[type(r.msg).__name__] += 1
            times.append(r.msg.t_s)
            rep._queue.append(r.msg)        # pushed _PUSH_BATCH at a time (Replay.drain)
            if len(rep._queue) >= _PUSH_BATCH:
                rep.drain()
        rep.drain()
        rep.est.flush()
        if on_finish is not None:
            on_finish(rep)
    finally:
        out.close()
    wall = time.perf_counter() - wall0
    s = rep.summary()
    span = (max(times) - min(times)) if times else 0.0
    s.update(rows_written=out.rows, capture_span_s=round(span, 3), wall_s=round(wall, 3),
             speed_x_real_time=round(span / wall, 1) if wall > 0 else None)
    return s


def format_summary(s: dict) -> str:
    e = s["estimator"]
    lines = [
        f"rows {s['rows_written']}  capture {s['capture_span_s']:.1f} s  wall {s['wall_s']:.2f} s  "
        f"({s['speed_x_real_time']}x real time)",
        f"CAN: {s['can']['frames']} frames, lost conversions {s['can']['lost_conversions']}, "
        f"rejected {s['can']['rejected'] or 0}",
        f"TCM2: {s['tcm2']['lines']} lines, {s['tcm2']['words']} words, rejected {s['tcm2']['rejected_words']} "
        f"{s['tcm2']['rejected'] or ''}",
        *([f"skipped lines {s['skipped_lines']}: " + "; ".join(s.get('skipped_first', []))]
          if s.get("skipped_lines") else []),
        *([f"refused samples {s['rejected_samples']}"] if s.get("rejected_samples") else []),
        f"estimator: fused {e['fused']}",
        f"  gated {e['gated'] or 0}, skipped (flagged invalid) {e['skipped_invalid'] or 0}",
        f"  late dropped {e['late_dropped']}, resets {e['resets']}"
        + (f" (last: {e['last_reset_reason']})" if e['last_reset_reason'] else "")
        + f", mode time {e['time_in_mode_s']}",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------- CLI

def add_arguments(p) -> None:
    p.add_argument("--can", help="CAN capture, candump -l text (ICD 4)")
    p.add_argument("--tcm2", help="TCM2 serial capture, '(t) text' lines (ICD 4)")
    p.add_argument("--mcap", help="instead of --can/--tcm2: a `kambara record` MCAP file or directory")
    p.add_argument("--config", default=None, help="vehicle configuration TOML (default: the nominal Kambara)")
    p.add_argument("--out", required=True, help="state CSV to write")
    p.add_argument("--summary", default=None, help="also write the summary as JSON here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--strict", action="store_true",
                   help="stop at the first bad capture line (default: count it, skip it, go on)")
    p.add_argument("--predicted-out", default=None,
                   help="also write the state the live service publishes (the fused state carried forward to "
                        "every conversion by the output predictor, tools/predicted_replay.py), same columns")
    p.add_argument("--compass-out", default=None,
                   help="also write the compass calibration this dive learned, as a config overlay "
                        "for the next one (gateway/services/compass_keep.py)")


def run(args) -> int:
    from tools.captures import CaptureError
    if (args.mcap is None) == (args.can is None and args.tcm2 is None) or (args.mcap is None and not args.can):
        print("kambara replay: give --can (and --tcm2), or --mcap", file=sys.stderr)
        return 2
    cfg = load_config(args.config)
    ended: list[Replay] = []
    try:
        if args.mcap is not None:
            s = replay_mcap(cfg, args.mcap, args.out, on_finish=ended.append)
        else:
            s = replay_files(cfg, args.can, args.tcm2, args.out, progress=False if args.no_progress else None,
                             on_finish=ended.append, strict=args.strict)
    except (FileNotFoundError, IsADirectoryError, PermissionError) as e:
        print(f"kambara replay: {e}", file=sys.stderr)
        return 1
    except CaptureError as e:
        kept = f"; {args.out} holds the rows before it" if args.mcap is None else ""
        print(f"kambara replay: bad capture: {e}{kept}", file=sys.stderr)
        return 1
    print(format_summary(s))
    if args.predicted_out:
        from tools.predicted_replay import write_predicted
        n = write_predicted(cfg, args.predicted_out, can_path=args.can, tcm2_path=args.tcm2, mcap_path=args.mcap)
        print(f"predicted state: {n} rows in {args.predicted_out}")
    if args.summary:
        Path(args.summary).write_text(json.dumps(s, indent=2, default=_plain) + "\n")
    if args.compass_out:
        return _write_compass(cfg, ended[0], args.config or "kambara", args.compass_out)
    return 0


def _write_compass(cfg: Config, rep: "Replay", extends: str, path: str) -> int:
    """--compass-out: the learned hard/soft iron as an overlay, or why this dive cannot say."""
    from gateway.services import compass_keep as compass
    try:
        fit = compass.learned(cfg, rep.est.ekf, rep.est.counts.fused.get("magnetometer", 0))
    except compass.CompassCalError as e:
        print(f"kambara replay: no compass calibration written: {e}", file=sys.stderr)
        return 1
    compass.write(fit, path, extends)
    print(f"compass calibration written to {path}: residual hard iron "
          f"{[round(float(v), 3) for v in fit.residual_hard_ut]} uT folded in (sd "
          f"{[round(float(v), 3) for v in fit.sd_hard_ut]})")
    return 0


def _plain(o):
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)
