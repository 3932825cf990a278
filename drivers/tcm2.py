"""TCM2 output word -> :class:`Tcm2Sample`. Pure: ``Tcm2Parser(cfg).feed(t_eol_s, text)``.

Word (ICD section 2): ``$C<hdg>P<pitch>R<roll>X<Bx>Y<By>Z<Bz>T<temp>[E<err>]*<cs>``; a disabled
field is left out, the letters keep their order. Also accepted: the NMEA form of ``sdo=n``,
``$HCHDM,<hdg>,M*cs`` (heading only).

- Checksum: XOR of the bytes between ``$`` and ``*``, two upper-case hex digits; a word
  that fails it, or any other framing, syntax or range check, is rejected (None) and counted
  by reason in ``counters.rejects``. Replies to commands (``:...``) are not words: they are
  counted (``replies``), kept in ``last_reply`` and return None without a reject.
- E code -> named flags (gateway.contract.icd.tcm2_error_flags). What each flag invalidates, and an
  invalid quantity is published as None with its ``*_valid`` False:
    inclinometer_out_of_range -> heading and tilt (the ICD says so);
    magnetometer_out_of_range -> field and heading (heading comes from the field);
    magnetic_distortion       -> heading (the field is measured right, but is not the
                                 earth's alone; consumers see the flag);
    eeprom1/2_error           -> everything (calibration storage is suspect);
    invalid_command/parameter -> nothing (about a command, not the measurement).
  Pitch or roll beyond ``sensors.tcm2.tilt_range_deg`` without the E bit also marks tilt
  (and heading) invalid: the module's inclinometer does not measure there.
- Angles: the word's degrees published in radians (``heading_mag_rad`` magnetic, 0..2 pi;
  ``pitch_rad``, ``roll_rad``); the range checks above are on the word's own degrees.
- A field left out is None and not valid. ``tilt_valid`` needs both pitch and roll (one of
  them alone is still published), the field needs all three axes.
- Field to {B}: v_B = R_BC v_C (``rotation_body_from_module``), then the iron calibration
  inverted (docs/models.md section 3, B_m = soft B + hard, in {B}): B = soft^-1 (v_B - hard).
- Time: the module samples, then sends; the end-of-line time is the receive time of the
  last byte. ``t_s`` = end-of-line time - the word's own wire time ((len + 2) bytes of 10
  bits at ``sensors.tcm2.baudrate``) - ``sensors.tcm2.module_delay_s``. (A fixed
  ``latency_s`` would be off by up to ~10 ms: words vary from ~35 to ~50 characters.)

:meth:`Tcm2Parser.feed_many` parses many lines in one call (the replay): the same checks
line by line, the field rotations of all words as one stacked numpy product (row for row the
product ``feed`` makes); ``feed`` is ``feed_many`` of one line.
"""
from __future__ import annotations

import functools
import math
import operator
import re

import numpy as np

from gateway.contract import icd
from drivers.base import Counters
from gateway.contract.config import Config
from gateway.contract.schema import Tcm2Sample

_NUM = r"[+-]?\d{1,4}(?:\.\d{1,3})?"
_WORD = re.compile("".join(f"(?:{k}(?P<{k}>{_NUM}))?" for k in icd.TCM2_FIELDS)
                   + r"(?:E(?P<E>[0-9A-Fa-f]{3}))?")
_NMEA = re.compile(rf"{icd.NMEA_HEADING_TALKER},(?P<C>{_NUM}),M")
_FRAME = re.compile(r"\$(?P<body>[^$*]*)\*(?P<cs>[0-9A-F]{2})")

_KNOWN_ERROR_BITS = sum(icd.TCM2_ERROR_BITS)


def _radians(deg: float | None) -> float | None:
    return None if deg is None else math.radians(deg)


_xor_bytes = functools.partial(functools.reduce, operator.xor)

# What each E flag invalidates: (heading, tilt, field).
_INVALIDATES = {
    "inclinometer_out_of_range": (True, True, False),
    "magnetometer_out_of_range": (True, False, True),
    "magnetic_distortion": (True, False, False),
    "eeprom1_error": (True, True, True),
    "eeprom2_error": (True, True, True),
}


class Tcm2Parser:
    def __init__(self, cfg: Config, apply_calibration: bool = True, name: str = "tcm2"):
        t = cfg.sensors.tcm2
        self.byte_s = 10.0 / t.baudrate  # 8N1
        self.module_delay_s = t.module_delay_s
        self.tilt_range_deg = t.tilt_range_deg
        self.R_bc = np.array(t.rotation_body_from_module, dtype=float)
        cal = cfg.calibration
        self.soft_inv = np.linalg.inv(cal.mag_soft_iron) if apply_calibration else np.eye(3)
        self.hard = np.array(cal.mag_hard_iron_ut) if apply_calibration else np.zeros(3)
        self.counters = Counters(name)
        self.last_reply: str | None = None

    def feed(self, t_s: float, text: str | bytes) -> Tcm2Sample | None:
        """One received line (its end-of-line time): the sample, or None (counted)."""
        return self.feed_many((t_s,), (text,))[0]

    def feed_many(self, times, texts) -> list[Tcm2Sample | None]:
        """:meth:`feed` of each line in turn (the same counts, in the same order)."""
        words = [self._word(t, x) for t, x in zip(times, texts)]
        raw = [w[2] for w in words if w is not None and w[2] is not None]
        if raw:
            # Field to {B}: v_B = R_BC v_C, then B = soft^-1 (v_B - hard) (docs/models.md section 3).
            v_b = np.matmul(self.R_bc, np.array(raw, dtype=float)[:, :, None])[:, :, 0]
            fields = iter(np.matmul(self.soft_inv, (v_b - self.hard)[:, :, None])[:, :, 0].tolist())
        out = []
        for w in words:
            if w is None:
                out.append(None)
                continue
            kw, t_s, xyz = w
            out.append(Tcm2Sample(t_s=t_s, field_body_ut=next(fields) if xyz is not None else None, **kw))
        return out

    def _word(self, t_s, text):
        """Checks and counts one line: None, or (the sample's fields but the magnetic field,
        sample time, the module-frame field or None)."""
        c = self.counters
        c.inc("lines")
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).decode("latin-1")
        text = text.rstrip("\r\n")
        if not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            c.reject("bad_timestamp", repr(t_s))
            return None
        if not text:
            c.reject("empty")
            return None
        if text.startswith(":"):
            c.inc("replies")
            self.last_reply = text
            return None
        if not (text.isascii() and text.isprintable()):  # (for ASCII: every byte in 0x20..0x7E)
            c.reject("non_ascii", repr(text[:60]))
            return None
        m = _FRAME.fullmatch(text)
        if m is None:
            c.reject("framing", repr(text[:60]))
            return None
        body, cs = m.group("body", "cs")
        if f"{_xor_bytes(body.encode('latin-1'), 0):02X}" != cs:  # icd.tcm2_checksum
            c.reject("checksum", f"{text[:60]!r} (computed {icd.tcm2_checksum(body)})")
            return None
        f = (_NMEA.fullmatch(body) if body.startswith(icd.NMEA_HEADING_TALKER) else None) or _WORD.fullmatch(body)
        g = f.groupdict() if f is not None else None
        if g is None or not any(v is not None for v in g.values()):
            c.reject("syntax", repr(text[:60]))
            return None
        num = {k: float(v) for k, v in g.items() if k != "E" and v is not None}
        e = g.get("E")
        code = int(e, 16) if e else 0
        heading, pitch, roll = num.get("C"), num.get("P"), num.get("R")
        if heading is not None and not 0.0 <= heading < 360.0:
            c.reject("out_of_range", f"heading {heading}")
            return None
        if (pitch is not None and abs(pitch) > 90.0) or (roll is not None and abs(roll) > 90.0):
            c.reject("out_of_range", f"pitch/roll {pitch}/{roll}")
            return None
        flags = icd.tcm2_error_flags(code) if code else []
        if code & ~_KNOWN_ERROR_BITS:
            c.inc("tcm2_unknown_error_bits")
        bad_h = bad_t = bad_f = False
        for name in flags:
            h, tl, fl = _INVALIDATES.get(name, (False, False, False))
            bad_h, bad_t, bad_f = bad_h or h, bad_t or tl, bad_f or fl
            c.inc(f"tcm2_{name}")
        tr = self.tilt_range_deg
        if (pitch is not None and abs(pitch) > tr) or (roll is not None and abs(roll) > tr):
            bad_h = bad_t = True
            c.inc("tcm2_tilt_beyond_range")
        xyz = None
        if "X" in num and "Y" in num and "Z" in num and not bad_f:
            xyz = (num["X"], num["Y"], num["Z"])
        heading_ok = heading is not None and not bad_h
        tilt_ok = pitch is not None and roll is not None and not bad_t
        c.inc("words")
        if not (heading_ok and tilt_ok and xyz is not None):
            c.inc("words_with_invalid_fields")
        # The word's degrees become the bus's radians here, at the edge.
        return ({"heading_mag_rad": _radians(heading) if heading_ok else None,
                 "pitch_rad": None if bad_t else _radians(pitch), "roll_rad": None if bad_t else _radians(roll),
                 "temperature_c": num.get("T"), "error_code": code, "flags": flags,
                 "heading_valid": heading_ok, "tilt_valid": tilt_ok, "field_valid": xyz is not None},
                t_s - (len(text) + 2) * self.byte_s - self.module_delay_s, xyz)

    @property
    def gaps(self) -> int:
        return 0  # the word carries no counter: lost words show as rejects or as silence
