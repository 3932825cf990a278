"""MotionPak over ADC1: the three frames of a conversion (MP_GYRO, MP_ACCEL, MP_AUX) grouped by
``seq`` into one calibrated :class:`MotionPakSample` in {B}. Pure: frames in, samples out.

What the ICD leaves to the driver, decided here:

- Grouping. Frames of one conversion share ``seq``; the bus may reorder or drop them. A
  conversion is published as soon as its three frames are in. One still missing a frame
  ``group_timeout_s`` after its first frame arrived (timed on the frames' own receive
  timestamps, so replay behaves as live) is published with ``partial=True`` and ``None`` for
  the lost frame's quantities. Samples leave strictly in conversion order: a complete
  conversion waits behind an older unresolved one (at most ``group_timeout_s``), so sensor
  times are monotonic downstream.
- Gaps. A conversion none of whose frames ever came is one gap, counted exactly, including
  across the 255 -> 0 wrap. Beyond one wrap (an outage of more than 2.56 s) the number of
  wraps is taken from the elapsed receive time. A conversion whose frames come after a later
  conversion's (reordering) is not a gap if it comes within ``group_timeout_s``.
- Late and duplicate frames (after their conversion was published, or twice) are rejected
  and counted, never merged into a later conversion.
- Restart (status bit2, or the heartbeat's boot-up, see :mod:`drivers.can_decoder`): what
  is pending is published, missing conversions are counted as gaps, and seq tracking starts
  again from the next frame without counting a gap; the first conversion carries
  ``restart=True``. A restart without either sign looks like lost data and is counted so.
- Validity: status bit1 in any frame, or the reference monitor outside 2.45-2.55 V, makes
  the conversion invalid (``valid=False``, values still shown). So does a temperature channel
  at full scale, or an unknown temperature when the calibration needs one.
- Clipping: an axis is clipped when its channel is at full scale (+/-32767, -32768); status
  bit0 without such a channel marks the whole frame clipped (counted as inconsistent). After
  calibration an output axis is clipped when it depends (through S^-1) on a clipped channel.
- Calibration (MODELS.md section 3, reading = S true + k T + b): true = S^-1 (reading - k T - b),
  T the MotionPak temperature of the same conversion (else the last one seen).
- Sample time = earliest receive timestamp of the conversion's frames - ``latency_s``
  (GYRO is sent first, at sample time + latency).
"""
from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from gateway.contract import icd
from drivers.base import Counters
from gateway.contract.config import Config
from gateway.contract.schema import MotionPakSample

GYRO, ACCEL, AUX = 0, 1, 2
FRAME_KIND = {icd.MP_GYRO: GYRO, icd.MP_ACCEL: ACCEL, icd.MP_AUX: AUX}
_NO_CLIP = (False, False, False)  # shared "no axis clipped" (copied into each sample as a list)
_RECENT_KEEP = 64  # published conversions remembered (late/duplicate detection, depth cross-check)


def seq_advance(last_seq: int, last_t: float, seq: int, t: float, period_s: float) -> int:
    """Conversions from ``last_seq`` forward to ``seq`` (1 = the next one), 8-bit wrap resolved.

    ``(seq - last_seq) mod 256`` plus as many whole wraps as the elapsed receive time says.
    """
    d = (seq - last_seq) % icd.SEQ_MODULO
    dt = t - last_t
    if period_s > 0 and math.isfinite(dt) and dt > 0:
        d += icd.SEQ_MODULO * max(0, round((dt / period_s - d) / icd.SEQ_MODULO))
    return d


class ImuCalibration:
    """true = S^-1 (reading - k T - b) per instrument (MODELS.md section 3)."""

    def __init__(self, cfg: Config, apply: bool = True):
        cal = cfg.calibration
        eye, zero = np.eye(3), np.zeros(3)
        self.gyro_Sinv = np.linalg.inv(cal.gyro_sensitivity) if apply else eye
        self.gyro_k = np.array(cal.gyro_temp_coeff_rad_s_per_c) if apply else zero
        self.gyro_b = np.array(cal.gyro_bias_rad_s) if apply else zero
        self.accel_Sinv = np.linalg.inv(cal.accel_sensitivity) if apply else eye
        self.accel_k = np.array(cal.accel_temp_coeff_m_s2_per_c) if apply else zero
        self.accel_b = np.array(cal.accel_bias_m_s2) if apply else zero
        # Which readings each output axis depends on (for clipping after the inversion).
        self.gyro_dep = np.abs(self.gyro_Sinv) > 1e-12
        self.accel_dep = np.abs(self.accel_Sinv) > 1e-12

        self._identity = {
            "gyro": bool(np.array_equal(self.gyro_Sinv, eye) and not self.gyro_k.any() and not self.gyro_b.any()),
            "accel": bool(np.array_equal(self.accel_Sinv, eye) and not self.accel_k.any() and not self.accel_b.any())}
        self._needs_t = {"gyro": bool(self.gyro_k.any()), "accel": bool(self.accel_k.any())}

    def needs_temperature(self, which: str) -> bool:
        return self._needs_t[which]

    def correct(self, which: str, reading: list[float], temp_c: float | None) -> list[float]:
        """true = S^-1 (reading - k T - b); the nominal unit (identity, zeros) passes through."""
        if self._identity[which]:
            return reading
        if which == "gyro":
            Sinv, k, b = self.gyro_Sinv, self.gyro_k, self.gyro_b
        else:
            Sinv, k, b = self.accel_Sinv, self.accel_k, self.accel_b
        return (Sinv @ (np.array(reading) - k * (temp_c or 0.0) - b)).tolist()

    def gyro(self, w_m, temp_c: float | None) -> np.ndarray:
        return np.asarray(self.correct("gyro", list(map(float, w_m)), temp_c))

    def accel(self, a_m, temp_c: float | None) -> np.ndarray:
        return np.asarray(self.correct("accel", list(map(float, a_m)), temp_c))


def _rail(count: int) -> bool:
    """At full scale: +/-32767 or -32768 (gateway.contract.icd.at_full_scale, for one int)."""
    return count >= icd.COUNT_MAX or count <= -icd.COUNT_MAX


class _Conv:
    __slots__ = ("index", "seq", "t_first", "frames", "restart", "mask")

    def __init__(self, index: int, seq: int, t: float, restart: bool):
        self.index, self.seq, self.t_first, self.restart = index, seq, t, restart
        self.frames: list = [None, None, None]  # (counts tuple, status) per GYRO, ACCEL, AUX
        self.mask = 0                           # bit k: frames[k] is in

    @property
    def complete(self) -> bool:
        return self.mask == 7


class MotionPakAssembler:
    """Frames (already decoded to counts) in, :class:`MotionPakSample` out, in conversion order."""

    def __init__(self, cfg: Config, counters: Counters, apply_calibration: bool = True):
        mp = cfg.sensors.motionpak
        self.icd = cfg.icd
        self.period_s = 1.0 / mp.rate_hz
        self.timeout_s = mp.group_timeout_s
        self.latency_s = mp.latency_s
        # How many conversions back a frame may still belong to (reordering within the timeout).
        self.window = max(2, math.ceil(self.timeout_s / self.period_s) + 1)
        self.cal = ImuCalibration(cfg, apply_calibration)
        # The nominal transfers of gateway.contract.icd are linear (affine for temperature): their
        # slopes once here, so a conversion costs a few multiplications.
        self._k_gyro = float(icd.gyro_counts_to_rad_s(1, cfg.icd))
        self._k_accel = float(icd.accel_counts_to_m_s2(1, cfg.icd))
        self._k_volt = float(icd.counts_to_volts(1, cfg.icd))
        self._t0_c = icd.temperature_counts_to_c(0, cfg.icd)
        self._k_temp = icd.temperature_counts_to_c(1, cfg.icd) - self._t0_c
        self.c = counters
        self._pending: dict[int, _Conv] = {}
        self._missing: dict[int, float] = {}            # index -> receive time it was found missing
        self._recent: OrderedDict[int, tuple] = OrderedDict()  # index -> (seq, mask, t_first, valid, restart)
        self._last_index: int | None = None
        self._last_seq = 0
        self._last_t = 0.0
        self._fresh = 0                                  # base for indices after a resync
        self._booted = False                             # a boot-up heartbeat announced the restart
        self._now = -math.inf
        self.last_temperature_c: float | None = None

    # ------------------------------------------------------------------ input

    def add(self, frame_id: int, seq: int, counts: tuple, status: int, t: float) -> list[MotionPakSample]:
        kind = FRAME_KIND[frame_id]
        if t > self._now:
            self._now = t
        out: list[MotionPakSample] = []
        idx = self._locate(seq, t)
        first = bool(status & icd.STATUS_FIRST)
        if idx is not None and first and not self._is_restart(idx):
            idx = None  # bit2 on what looked like a known conversion: the node started again
        if idx is None:
            if first and not self._booted:
                out += self.resync("status bit2 (first conversion after node start)")
            idx = self._new_index(seq, t)
            restart = first or self._booted
            self._booted = False
            self._pending[idx] = _Conv(idx, seq, t, restart)
            self.c.counts["mp_conversions_started"] += 1
        elif idx in self._missing:
            del self._missing[idx]
            self.c.inc("mp_conversions_reordered")
            self._pending[idx] = _Conv(idx, seq, t, first)
        elif idx in self._recent:
            mask = self._recent[idx][1]
            if mask & (1 << kind):
                self.c.reject("duplicate_frame", f"0x{frame_id:03X} seq {seq} twice")
            else:
                self.c.reject("late_frame", f"0x{frame_id:03X} seq {seq} after its conversion was published")
            return out + self._release()
        conv = self._pending[idx]
        if conv.frames[kind] is not None:
            self.c.reject("duplicate_frame", f"0x{frame_id:03X} seq {seq} twice")
            return out + self._release()
        conv.frames[kind] = (counts, status)
        conv.mask |= 1 << kind
        if t < conv.t_first:
            conv.t_first = t
        if out:
            return out + self._release()
        return self._release()

    def tick(self, now: float) -> list[MotionPakSample]:
        """Advance time without a frame (live: nothing on the bus)."""
        self._now = max(self._now, now)
        return self._release()

    def flush(self) -> list[MotionPakSample]:
        """Publish everything pending (end of a capture); missing conversions become gaps."""
        return self._release(math.inf)

    def resync(self, reason: str) -> list[MotionPakSample]:
        """ADC1 restarted: publish what is pending, then track seq afresh from the next frame."""
        out = self.flush()
        self.c.inc("adc1_restarts")
        self.c.note("restart", f"ADC1 restart ({reason}): seq tracking resynchronised")
        if self._last_index is not None:
            self._fresh = self._last_index + 2 * icd.SEQ_MODULO
        self._last_index = None
        self._recent.clear()
        return out

    def boot_up(self) -> list[MotionPakSample]:
        """The heartbeat said boot-up: resync now; the next conversion is the first one."""
        out = self.resync("heartbeat boot-up")
        self._booted = True
        return out

    def conversion(self, seq: int, t: float) -> tuple[bool, float] | None:
        """(valid, sample time) of the conversion with this seq if seen recently (for DEPTH)."""
        idx = self._locate(seq, t)
        if idx is None:
            return None
        if idx in self._recent:
            return self._recent[idx][3], self._recent[idx][2] - self.latency_s
        conv = self._pending.get(idx)
        if conv is None:
            return None
        ok = not any(f is not None and f[1] & icd.STATUS_REF_FAULT for f in conv.frames)
        return ok, conv.t_first - self.latency_s

    # ------------------------------------------------------------------ seq tracking

    def _is_restart(self, idx: int) -> bool:
        if idx in self._pending:
            return self._pending[idx].restart
        if idx in self._recent:
            return self._recent[idx][4]
        return False

    def _time_of(self, idx: int) -> float:
        if idx in self._pending:
            return self._pending[idx].t_first
        if idx in self._recent:
            return self._recent[idx][2]
        return self._missing.get(idx, -math.inf)

    def _locate(self, seq: int, t: float) -> int | None:
        """The index of a known (pending, missing or recently published) conversion, or None."""
        if self._last_index is None:
            return None
        back = (self._last_seq - seq) % icd.SEQ_MODULO
        if back > self.window:
            return None
        idx = self._last_index - back
        if idx in self._pending or idx in self._missing or idx in self._recent:
            # The same seq a wrap later is another conversion.
            if abs(t - self._time_of(idx)) < 0.5 * icd.SEQ_MODULO * self.period_s:
                return idx
        return None

    def _new_index(self, seq: int, t: float) -> int:
        if self._last_index is None:
            idx = self._fresh + seq
        else:
            adv = seq_advance(self._last_seq, self._last_t, seq, t, self.period_s)
            if adv == 0:  # same seq, no time passed, not known: only after timestamps ran backwards
                adv = icd.SEQ_MODULO
            idx = self._last_index + adv
            lost = adv - 1
            # Recent ones may still come (reordering); older ones are gone for good.
            for j in range(max(self._last_index + 1, idx - self.window), idx):
                self._missing[j] = t
            direct = max(0, lost - self.window)
            if direct:
                self.c.inc("mp_gaps", direct)
                self.c.note("gap", f"{direct}+ conversions lost before seq {seq}")
        self._last_index, self._last_seq, self._last_t = idx, seq, t
        return idx

    # ------------------------------------------------------------------ output

    def _release(self, now: float | None = None) -> list[MotionPakSample]:
        now = self._now if now is None else now
        out = []
        pending, missing = self._pending, self._missing
        while pending or missing:
            if missing:
                head = min(missing)
                if pending:
                    head_p = min(pending)
                    if head_p < head:
                        head = head_p
            else:
                head = min(pending)
            if head in missing:
                if now - missing[head] > self.timeout_s:
                    del missing[head]
                    self.c.inc("mp_gaps")
                    self.c.note("gap", f"conversion {head % icd.SEQ_MODULO} lost")
                    continue
                break
            conv = pending[head]
            if conv.mask == 7 or now - conv.t_first > self.timeout_s:
                del pending[head]
                out.append(self._sample(conv))
                continue
            break
        return out

    def _sample(self, conv: _Conv) -> MotionPakSample:
        c, icd_cfg = self.c, self.icd
        counts = c.counts
        g, a, x = conv.frames
        partial = conv.mask != 7
        valid = True
        if ((g is not None and g[1] & icd.STATUS_REF_FAULT) or (a is not None and a[1] & icd.STATUS_REF_FAULT)
                or (x is not None and x[1] & icd.STATUS_REF_FAULT)):
            valid = False
            counts["mp_ref_faults"] += 1
        temp_c = vref_v = None
        temp_ok = False
        if x is not None:
            (tc, vc), status = x[0][:2], x[1]
            vref_v = vc * self._k_volt
            temp_c = self._t0_c + tc * self._k_temp
            rail = [_rail(tc), _rail(vc)]
            if status & icd.STATUS_CLIPPED and not any(rail):
                counts["mp_status_clip_inconsistent"] += 1
                rail = [True, True]
            if not icd.vref_ok(vref_v, icd_cfg):
                valid = False
                counts["mp_vref_faults"] += 1
            if rail[0]:
                valid = False  # temperature at a rail: a fault, not a temperature
                counts["mp_temperature_clipped"] += 1
            else:
                temp_ok = True
                self.last_temperature_c = temp_c
        temp_for_cal = temp_c if temp_ok else self.last_temperature_c
        rate, gclip, bad_g = self._triad(g, self._k_gyro, "gyro", temp_for_cal)
        force, aclip, bad_a = self._triad(a, self._k_accel, "accel", temp_for_cal)
        if bad_g or bad_a:
            valid = False  # cannot compensate without a temperature
        if gclip is not _NO_CLIP and any(gclip):
            counts["mp_gyro_clipped_conversions"] += 1
        if aclip is not _NO_CLIP and any(aclip):
            counts["mp_accel_clipped_conversions"] += 1
        if partial:
            counts["mp_partial_conversions"] += 1
            counts["mp_frames_missing"] += 3 - bin(conv.mask).count("1")
        counts["mp_conversions"] += 1
        if not valid:
            counts["mp_invalid_conversions"] += 1
        self._recent[conv.index] = (conv.seq, conv.mask, conv.t_first, valid, conv.restart)
        while len(self._recent) > _RECENT_KEEP:
            self._recent.popitem(last=False)
        return MotionPakSample(
            t_s=conv.t_first - self.latency_s, seq=conv.seq, rate_body_rad_s=rate,
            specific_force_body_m_s2=force, temperature_c=temp_c, vref_v=vref_v,
            gyro_clipped=list(gclip) if gclip is _NO_CLIP else gclip,
            accel_clipped=list(aclip) if aclip is _NO_CLIP else aclip, valid=valid, partial=partial,
            restart=conv.restart)

    def _triad(self, frame, scale: float, which: str, temp_c: float | None):
        """(calibrated value or None, clipped per output axis, "needs a temperature it has not")."""
        if frame is None:
            return None, _NO_CLIP, False
        counts, status = frame
        n0, n1, n2 = counts
        cmax = icd.COUNT_MAX
        raw_clip = None
        if n0 >= cmax or n0 <= -cmax or n1 >= cmax or n1 <= -cmax or n2 >= cmax or n2 <= -cmax:
            raw_clip = [_rail(n) for n in counts]
        elif status & icd.STATUS_CLIPPED:
            self.c.counts["mp_status_clip_inconsistent"] += 1
            raw_clip = [True, True, True]
        cal = self.cal
        bad = cal.needs_temperature(which) and temp_c is None
        value = cal.correct(which, [n0 * scale, n1 * scale, n2 * scale], temp_c)
        if raw_clip is None:
            return value, _NO_CLIP, bad
        dep = cal.gyro_dep if which == "gyro" else cal.accel_dep
        return value, [bool(b) for b in (dep & np.array(raw_clip)[None, :]).any(axis=1)], bad
