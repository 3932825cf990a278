"""Readers and writers for the ICD's capture formats (ICD section 4).

- CAN capture: candump ``-l`` text, ``(1700000000.123456) can0 181#2EFB0000FF7F1104``.
  Read here, not through python-can's ``CanutilsLogReader`` (what ``can.LogReader`` picks
  for ``.log``): that one costs ~8 us a line, raises bare ``ValueError``/``IndexError`` on a
  bad line and silently accepts odd hex digits or more than 8 data bytes. :func:`read_can_log`
  checks every line against candump's form (one regex over a chunk of lines), names the file
  and line of a bad one, and makes the same ``can.Message`` python-can would (the test
  compares them); :func:`read_can_records` skips the ``can.Message`` for the replay, and
  :func:`read_can_frames` gives whole arrays (a compiled parse of the common line form,
  drivers/capture_kernel.py; the regex for the rest) for the replay's batch decode;
  :func:`read_capture` merges them with the serial capture on receive time. Written here (not
  with python-can's writer, which appends `` R``/`` T`` and clamps decreasing timestamps) so
  the file is candump's own form.
- Serial capture: ``(<seconds>) <text>``, the text without its CR LF, every byte outside
  printable ASCII written as ``\\xHH``. The backslash itself is also written ``\\x5C`` so
  that a round trip is exact (a literal ``\\x41`` in the text would otherwise read back as
  ``A``). Text is a ``str`` with one character per received byte (latin-1).
- Truth: CSV ``t,x,y,z,qw,qx,qy,qz,u,v,w,p,q,r`` (s, NED m of the centre of mass, quaternion
  {B}->{I} scalar first, body velocity m/s, body rate rad/s).
"""
from __future__ import annotations

import csv
import math
import re
from typing import Iterable, Iterator, NamedTuple

import can
import numpy as np

TRUTH_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "u", "v", "w", "p", "q", "r")
# Fixed decimals per column: 0.1 ms, 0.1 mm, 1e-7 in q, 10 um/s, 1 urad/s. Deterministic text.
_TRUTH_FORMAT = ("{:.6f}", "{:.4f}", "{:.4f}", "{:.4f}", "{:.7f}", "{:.7f}", "{:.7f}", "{:.7f}",
                 "{:.5f}", "{:.5f}", "{:.5f}", "{:.6f}", "{:.6f}", "{:.6f}")
_TRUTH_LINE = ",".join(_TRUTH_FORMAT)   # one format call a row (the simulator writes 100 a second)
DEFAULT_CHANNEL = "can0"


class CaptureError(ValueError):
    """A capture file has a line that is not in the ICD's format (names file and line).
    ``code`` is a short name for counting (not_ascii, malformed, bad_escape, time_jump)."""

    def __init__(self, path, line_no: int, reason: str, line: str = "", code: str = "malformed"):
        self.path, self.line_no, self.reason, self.code = str(path), line_no, reason, code
        shown = line.rstrip("\n")
        if len(shown) > 80:
            shown = shown[:77] + "..."
        super().__init__(f"{path}:{line_no}: {reason}" + (f": {shown!r}" if shown else ""))


# ------------------------------------------------------------------------ CAN (candump -l)

# One candump -l line: (seconds) interface id#data [R|T]; 3 hex digits for a standard id,
# 8 for an extended one (CAN_ERR_FLAG marks an error frame), 0-8 data bytes.
_CAN_LINE_RE = (r"\((\d+(?:\.\d+)?)\) (\S+) ([0-9A-Fa-f]{3}(?:[0-9A-Fa-f]{5})?)#((?:[0-9A-Fa-f]{2}){0,8})"
                r"(?: ([RT]))?")
_CAN_LINE = re.compile(_CAN_LINE_RE)
_CAN_LINES = re.compile("^" + _CAN_LINE_RE + "\r?$", re.MULTILINE)
_CAN_ERR_FLAG, _CAN_ERR_BUSERROR = 0x20000000, 0x00000080   # linux/can.h, as python-can reads them
_CHUNK_BYTES = 1 << 20
# A record this far (s) from both its neighbours, which agree with each other, is a corrupt
# stamp (one frame at t = 1e12 would otherwise make every later sample late in the replay).
TIME_JUMP_S = 1.0


class Skipped:
    """Bad lines a lenient reader skipped: counted by reason, the first few kept to report
    (CaptureError each). Readers given ``skipped=None`` are strict: the first one raises."""
    KEEP = 5

    def __init__(self):
        self.counts: dict[str, int] = {}
        self.first: list[CaptureError] = []

    def add(self, e: "CaptureError") -> None:
        self.counts[e.code] = self.counts.get(e.code, 0) + 1
        if len(self.first) < self.KEEP:
            self.first.append(e)

    def total(self) -> int:
        return sum(self.counts.values())


def time_spikes(t: np.ndarray, prev: float = math.nan) -> np.ndarray:
    """Which of the receive times ``t`` (file order; ``prev`` the one before them) are each
    more than TIME_JUMP_S from both neighbours while the neighbours agree: a stamp that is
    corrupt, not a gap in the capture (after a real gap the times stay on the new clock)."""
    if len(t) < 2:
        return np.zeros(len(t), dtype=bool)
    before = np.concatenate([[prev], t[:-1]])
    after = np.concatenate([t[1:], [math.nan]])
    with np.errstate(invalid="ignore"):
        return (np.abs(t - before) > TIME_JUMP_S) & (np.abs(after - t) > TIME_JUMP_S) & \
            (np.abs(after - before) <= TIME_JUMP_S)


def _can_message(t: float, ch: str, ident: str, data: str, rt: str) -> can.Message:
    """The can.Message python-can's CanutilsLogReader makes of the same line."""
    can_id = int(ident, 16)
    if can_id & _CAN_ERR_FLAG and can_id & _CAN_ERR_BUSERROR:
        return can.Message(timestamp=t, is_error_frame=True)
    raw = bytearray.fromhex(data)
    return can.Message(timestamp=t, arbitration_id=can_id & 0x1FFFFFFF, is_extended_id=len(ident) > 3,
                       is_remote_frame=False, is_rx=rt != "T", dlc=len(raw), data=raw,
                       channel=int(ch) if ch.isdigit() else ch)


def _can_fields(path) -> Iterator[tuple]:
    """(timestamp string, interface, id hex, data hex, 'R'/'T'/'') per frame line, file order.

    Parsed a chunk of lines at a time with one multi-line regex (the common case: every line
    matches); a chunk with a blank, odd or non-ASCII line goes line by line, so the frames
    before a bad line are still yielded and the error names its line (CaptureError).
    """
    line_no = 0
    with open(path, "rb") as f:
        while True:
            chunk = f.readlines(_CHUNK_BYTES)
            if not chunk:
                return
            try:
                text = b"".join(chunk).decode("ascii")
            except UnicodeDecodeError:
                text = None
            if text is not None:
                found = _CAN_LINES.findall(text)
                if len(found) == len(chunk):
                    yield from found
                    line_no += len(chunk)
                    continue
            for raw in chunk:  # the slow path: find what is wrong, and where
                line_no += 1
                try:
                    line = raw.decode("ascii")
                except UnicodeDecodeError as e:
                    raise CaptureError(path, line_no, f"not ASCII text ({e.reason})") from e
                stripped = line.strip()
                if not stripped:
                    continue  # blank lines are skipped, as python-can does
                m = _CAN_LINE.fullmatch(stripped)
                if m is None:
                    raise CaptureError(path, line_no,
                                       "not a candump -l line '(<seconds>) <if> <hex id>#<0-8 hex bytes>'", line)
                yield m.groups(default="")


def read_can_log(path) -> Iterator[can.Message]:
    """The frames of a candump ``-l`` file, in file order, ``timestamp`` = receive time (s).

    The same messages python-can's ``CanutilsLogReader`` makes of the file, but only of lines
    in candump's own form: a malformed line raises :class:`CaptureError` with the file and
    line number (the frames before it are yielded first).
    """
    for ts, ch, ident, data, rt in _can_fields(path):
        yield _can_message(float(ts), ch, ident, data, rt)


def read_can_records(path) -> Iterator[tuple]:
    """The replay's form of :func:`read_can_log`: ``(t_s, frame_id, data, None)`` for a
    classic standard-id data frame (nearly all of them), ``(t_s, None, None, can.Message)``
    for anything else (extended id, error frame). No can.Message is built for the former:
    ``drivers.can_decoder.CanDecoder.feed_frame`` takes the fields directly."""
    fromhex = bytes.fromhex
    for ts, ch, ident, data, rt in _can_fields(path):
        if len(ident) == 3:
            yield float(ts), int(ident, 16), fromhex(data), None
        else:
            t = float(ts)
            yield t, None, None, _can_message(t, ch, ident, data, rt)


class CanFrames(NamedTuple):
    """Frames of a capture as arrays (the input of drivers.can_decoder.CanDecoder.feed_frames)."""
    t: np.ndarray       # receive time, s (float64)
    fid: np.ndarray     # identifier (int64): 11-bit, or 29-bit for an extended frame
    kind: np.ndarray    # drivers.can_kernel K_*: data (standard id), error frame, extended id, bad timestamp
    dlc: np.ndarray     # data bytes (int64)
    data: np.ndarray    # N x 8 bytes, zero-padded (uint8)


_FRAME_CHUNK_BYTES = 16 << 20


def read_can_frames(path, chunk_bytes: int = _FRAME_CHUNK_BYTES, skipped: Skipped | None = None) -> Iterator[CanFrames]:
    """The frames of a candump ``-l`` file as arrays, a chunk of lines at a time, file order:
    the same frames :func:`read_can_records` yields (the same floats), a malformed line a
    :class:`CaptureError` naming it, raised once the frames before it are given (a log cut
    off mid-line by a power loss still gives everything up to its last line). Given
    ``skipped``, a bad line (and a frame whose stamp is a :func:`time_spikes` spike) is
    counted there and left out instead."""
    from drivers import can_kernel as ck
    from drivers import capture_kernel as kk
    line_no = 0
    prev_t = math.nan
    rest = b""
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk_bytes)
            buf = rest + block
            if block:
                cut = buf.rfind(b"\n") + 1
                if cut == 0:  # no line end yet: read on
                    rest = buf
                    continue
                buf, rest = buf[:cut], buf[cut:]
            elif not buf:
                return
            else:
                rest = b""
            n_max = buf.count(b"\n") + 1
            FT, FID, FDLC = np.zeros(n_max), np.zeros(n_max, dtype=np.int64), np.zeros(n_max, dtype=np.int64)
            DATA = np.zeros((n_max, 8), dtype=np.uint8)
            SLOW, LS, LE = (np.zeros(n_max, dtype=np.int64) for _ in range(3))
            n = kk.parse_candump(np.frombuffer(buf, dtype=np.uint8), kk.POW10, FT, FID, FDLC, DATA, SLOW, LS, LE)
            KIND = np.zeros(n, dtype=np.int64)
            keep = None
            bad = None
            for r in np.flatnonzero(SLOW[:n]).tolist():  # the rest: candump's regex, as read_can_log
                raw = buf[LS[r]:LE[r]]
                try:
                    line = raw.decode("ascii")
                except UnicodeDecodeError as e:
                    bad = CaptureError(path, line_no + r + 1, f"not ASCII text ({e.reason})", code="not_ascii")
                    bad.__cause__ = e
                    line = None
                stripped = line.strip() if line is not None else "-"
                m = _CAN_LINE.fullmatch(stripped) if line is not None and stripped else None
                if line is not None and stripped and m is None:
                    bad = CaptureError(path, line_no + r + 1,
                                       "not a candump -l line '(<seconds>) <if> <hex id>#<0-8 hex bytes>'", line)
                if bad is not None and skipped is not None:
                    skipped.add(bad)
                    bad = None
                elif bad is not None:
                    n = r
                    break
                if m is None:  # blank lines are skipped, as python-can does; bad ones counted
                    keep = np.ones(n, dtype=bool) if keep is None else keep
                    keep[r] = False
                    continue
                ts, ch, ident, data, rt = m.groups(default="")
                t = float(ts)
                if len(ident) == 3:
                    raw_data = bytes.fromhex(data)
                    FID[r], KIND[r] = int(ident, 16), ck.KIND_DATA
                else:  # what read_can_log's can.Message says (an error frame has no id or data)
                    msg = _can_message(t, ch, ident, data, rt)
                    raw_data = bytes(msg.data)
                    FID[r], KIND[r] = msg.arbitration_id, ck.KIND_ERROR if msg.is_error_frame else ck.KIND_EXTENDED
                FT[r], FDLC[r] = t, len(raw_data)
                DATA[r, :] = 0
                DATA[r, :len(raw_data)] = np.frombuffer(raw_data, dtype=np.uint8)
                if not math.isfinite(t):
                    KIND[r] = ck.KIND_BAD_TS
            KIND = KIND[:n]
            if keep is not None:
                keep = keep[:n]
            spikes = time_spikes(FT[:n] if keep is None else FT[:n][keep], prev_t)
            if spikes.any():
                rows = np.flatnonzero(keep if keep is not None else np.ones(n, dtype=bool))[spikes]
                jump = CaptureError(path, line_no + int(rows[0]) + 1, f"a receive time {TIME_JUMP_S} s or more away "
                                    f"from both neighbours ({FT[rows[0]]!r})", code="time_jump")
                if skipped is None:
                    bad, n = jump, int(rows[0])
                    KIND = KIND[:n]
                    keep = keep[:n] if keep is not None else None
                else:
                    for r in rows.tolist():
                        skipped.add(CaptureError(path, line_no + r + 1, jump.reason.split(" (")[0] + f" ({FT[r]!r})",
                                                 code="time_jump"))
                    keep = np.ones(n, dtype=bool) if keep is None else keep
                    keep[rows] = False
            line_no += n
            if keep is None:
                frames = CanFrames(FT[:n], FID[:n], KIND, FDLC[:n], DATA[:n])
            else:
                frames = CanFrames(FT[:n][keep], FID[:n][keep], KIND[keep], FDLC[:n][keep], DATA[:n][keep])
            if len(frames.t):
                prev_t = float(frames.t[-1])
            yield frames
            if bad is not None:
                raise bad
            if not block:
                return


class CaptureChunk(NamedTuple):
    """A stretch of the merged captures: CAN frames, and the serial lines that come among them
    (line j is received before frame ``tcm2_pos[j]``; == the frame count: after them all)."""
    frames: CanFrames
    tcm2_t: list
    tcm2_text: list
    tcm2_pos: np.ndarray

    @property
    def first_t(self) -> float | None:
        """Receive time of the chunk's first record in merged order (None if empty)."""
        if self.tcm2_t and (self.tcm2_pos[0] == 0 or not len(self.frames.t)):
            return self.tcm2_t[0]
        return float(self.frames.t[0]) if len(self.frames.t) else None

    @property
    def last_t(self) -> float | None:
        """Receive time of the chunk's last record in merged order (None if empty)."""
        n = len(self.frames.t)
        if self.tcm2_t and self.tcm2_pos[-1] == n:
            return self.tcm2_t[-1]
        return float(self.frames.t[-1]) if n else None


def read_capture(can_path, tcm2_path, chunk_bytes: int = _FRAME_CHUNK_BYTES,
                 skipped: Skipped | None = None) -> Iterator[CaptureChunk]:
    """The CAN and serial captures merged on receive time, in chunks (what the replay decodes,
    drivers.can_decoder.decode_capture): the order of tools.replay.merged_records (the smaller
    receive time first, CAN first on a tie), as arrays of frames with the lines placed among
    them. Either path may be None. A bad line in either capture: the chunks up to it (a bad
    serial line: the frames received up to the last line before it), then its CaptureError;
    given ``skipped``, bad lines are counted there and left out (read_can_frames,
    read_serial_log)."""
    from drivers import capture_kernel as kk
    lines, serial_error = [], None
    try:
        lines.extend(read_serial_log(tcm2_path, skipped) if tcm2_path is not None else ())
    except CaptureError as e:
        serial_error = e
    t_cut = lines[-1][0] if lines else -math.inf   # no frame after it when the serial capture broke
    tcm_t = np.array([t for t, _ in lines], dtype=np.float64)
    texts = [x for _, x in lines]
    j = 0
    last = None
    try:
        for fr in (read_can_frames(can_path, chunk_bytes, skipped) if can_path is not None else ()):
            if serial_error is not None and len(fr.t) and fr.t[-1] > t_cut:
                k = int(np.searchsorted(fr.t, t_cut, side="right"))
                fr = CanFrames(*(a[:k] for a in fr))
                if not len(fr.t):
                    break
            pos = np.zeros(len(lines) - j, dtype=np.int64)
            j1 = kk.merge_positions(np.ascontiguousarray(fr.t), tcm_t, j, pos)
            if last is not None:
                yield last
            last = CaptureChunk(fr, tcm_t[j:j1].tolist(), texts[j:j1], pos[:j1 - j])
            j = j1
    except CaptureError:   # a bad CAN line: what came before it, then the error
        if last is not None:
            yield last
        raise
    if last is not None:
        if j < len(lines):  # the lines after the last frame go after it
            n = len(last.frames.t)
            last = last._replace(tcm2_t=last.tcm2_t + tcm_t[j:].tolist(), tcm2_text=last.tcm2_text + texts[j:],
                                 tcm2_pos=np.concatenate([last.tcm2_pos, np.full(len(lines) - j, n, dtype=np.int64)]))
        yield last
    elif lines or can_path is not None:
        empty = CanFrames(np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
                          np.zeros(0, dtype=np.int64), np.zeros((0, 8), dtype=np.uint8))
        yield CaptureChunk(empty, tcm_t.tolist(), texts, np.zeros(len(lines), dtype=np.int64))
    if serial_error is not None:
        raise serial_error


def can_log_line(msg: can.Message, channel: str = DEFAULT_CHANNEL) -> str:
    """One candump ``-l`` line (without newline) for a classic CAN frame."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"({msg.timestamp:.6f}) {channel} {ident}#{bytes(msg.data).hex().upper()}"


def write_can_log(path, msgs: Iterable[can.Message], channel: str = DEFAULT_CHANNEL) -> int:
    """Write frames in candump ``-l`` form; returns the number written."""
    n = 0
    with open(path, "w", encoding="ascii", newline="\n") as f:
        for msg in msgs:
            f.write(can_log_line(msg, channel) + "\n")
            n += 1
    return n


# ------------------------------------------------------------------------ serial capture

_HEX = re.compile(r"\\x([0-9A-Fa-f]{2})")
_SERIAL_LINE = re.compile(r"^\((-?\d+(?:\.\d+)?)\) (.*)$", re.DOTALL)


def escape_serial(text: str | bytes) -> str:
    """Bytes outside printable ASCII (and the backslash) as ``\\xHH``."""
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).decode("latin-1")
    out = []
    for ch in text:
        o = ord(ch)
        if o > 0xFF:
            raise ValueError(f"serial text holds a character that is not a byte: {ch!r}")
        out.append(ch if 0x20 <= o <= 0x7E and ch != "\\" else f"\\x{o:02X}")
    return "".join(out)


def unescape_serial(text: str) -> str:
    return _HEX.sub(lambda m: chr(int(m.group(1), 16)), text)


def serial_log_line(t_s: float, text: str | bytes) -> str:
    return f"({t_s:.6f}) {escape_serial(text)}"


def read_serial_log(path, skipped: Skipped | None = None) -> Iterator[tuple[float, str]]:
    """``(t_s, text)`` per line; text has one character per byte (latin-1), no CR LF. A bad
    line raises :class:`CaptureError` naming it, or, given ``skipped``, is counted there and
    left out (as is a line whose stamp is a :func:`time_spikes` spike: one line held back to
    see the next)."""
    held: list = []   # (t, text, line_no) not yet given: a line is judged by its neighbours
    lines = _serial_lines(path, skipped)
    while True:
        try:
            rec = next(lines, None)
        except CaptureError:   # strict: the lines before the bad one first
            for t, text, _ in held:
                yield t, text
            raise
        if rec is None:
            break
        held.append(rec)
        if len(held) < 3:
            continue
        (t0, x0, n0), (t1, x1, n1), (t2, _, _) = held
        if abs(t1 - t0) > TIME_JUMP_S and abs(t2 - t1) > TIME_JUMP_S and abs(t2 - t0) <= TIME_JUMP_S:
            e = CaptureError(path, n1, f"a receive time {TIME_JUMP_S} s or more away from both neighbours ({t1!r})",
                             code="time_jump")
            if skipped is None:
                yield t0, x0
                raise e
            skipped.add(e)
            del held[1]
            continue
        yield t0, x0
        del held[0]
    for t, text, _ in held:
        yield t, text


def _serial_lines(path, skipped: Skipped | None) -> Iterator[tuple[float, str, int]]:
    with open(path, "rb") as f:
        for line_no, raw in enumerate(f, 1):
            try:
                line = raw.decode("ascii")
            except UnicodeDecodeError as e:
                bad = CaptureError(path, line_no, f"not ASCII text ({e.reason})", code="not_ascii")
                if skipped is None:
                    raise bad from e
                skipped.add(bad)
                continue
            body = line[:-1] if line.endswith("\n") else line
            if body.endswith("\r"):  # a raw CR is never text (it would be \x0D)
                body = body[:-1]
            if not body.strip():
                continue
            m = _SERIAL_LINE.match(body)
            bad = None
            if not m:
                bad = CaptureError(path, line_no, "not a serial capture line '(<seconds>) <text>'", line)
            elif re.search(r"\\(?!x[0-9A-Fa-f]{2})", m.group(2)):
                bad = CaptureError(path, line_no, "a backslash that is not a \\xHH escape", line, code="bad_escape")
            if bad is not None:
                if skipped is None:
                    raise bad
                skipped.add(bad)
                continue
            yield float(m.group(1)), unescape_serial(m.group(2)), line_no


def write_serial_log(path, lines: Iterable[tuple[float, str | bytes]]) -> int:
    n = 0
    with open(path, "w", encoding="ascii", newline="\n") as f:
        for t_s, text in lines:
            f.write(serial_log_line(t_s, text) + "\n")
            n += 1
    return n


# ------------------------------------------------------------------------ truth CSV

def truth_row_text(row) -> str:
    if len(row) != len(TRUTH_COLUMNS):
        raise ValueError(f"a truth row has {len(TRUTH_COLUMNS)} values, got {len(row)}")
    return _TRUTH_LINE.format(*map(float, row))


def write_truth(path, rows: Iterable) -> int:
    """Rows of 14 numbers in TRUTH_COLUMNS order."""
    n = 0
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write(",".join(TRUTH_COLUMNS) + "\n")
        for row in rows:
            f.write(truth_row_text(row) + "\n")
            n += 1
    return n


def read_truth(path) -> dict[str, np.ndarray]:
    """Column name -> float array. Raises :class:`CaptureError` on a bad header or row."""
    try:
        return _read_truth(path)
    except UnicodeDecodeError as e:
        raise CaptureError(path, 0, f"not ASCII text ({e.reason})", code="not_ascii") from None


def _read_truth(path) -> dict[str, np.ndarray]:
    with open(path, "r", encoding="ascii", newline="") as f:
        reader = csv.reader(f)
        try:
            return _truth_rows(path, reader)
        except csv.Error as e:   # a line beyond the csv module's field limit (128 kB), a NUL
            raise CaptureError(path, reader.line_num, f"not a CSV line ({e})") from None


def _truth_rows(path, reader) -> dict[str, np.ndarray]:
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != TRUTH_COLUMNS:
        raise CaptureError(path, 1, f"truth header must be {','.join(TRUTH_COLUMNS)}", ",".join(header or []))
    rows = []
    for row in reader:
        if not row:
            continue
        if len(row) != len(TRUTH_COLUMNS):
            raise CaptureError(path, reader.line_num, f"expected {len(TRUTH_COLUMNS)} values", ",".join(row))
        try:
            rows.append([float(v) for v in row])
        except ValueError as e:
            raise CaptureError(path, reader.line_num, f"not a number ({e})", ",".join(row)) from e
    a = np.array(rows, dtype=float).reshape(-1, len(TRUTH_COLUMNS))
    return {name: a[:, i].copy() for i, name in enumerate(TRUTH_COLUMNS)}


def truth_array(truth: dict[str, np.ndarray]) -> np.ndarray:
    """N x 14 array in TRUTH_COLUMNS order (from :func:`read_truth`)."""
    return np.column_stack([truth[c] for c in TRUTH_COLUMNS])
