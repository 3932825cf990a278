"""The packed layout of a message kind: its fields as fixed little-endian binary.

The high-rate kinds (the samples at 20-100 Hz and the state) travel packed on the bus: a
JSON text of them costs the publisher a float-to-text conversion of every number and each
receiver a parse and a type check, 10-30 us a message in Python, and about three times the
bytes. The JSON Schemas stay what MCAP, Foxglove and the surface tools see: the recorder
writes the JSON form, and :mod:`gateway.contract.schema` decodes either encoding.

The layout follows the dataclass's fields in declaration order (docs/zenoh.md prints it
per kind, tools/zenoh_doc.py), with no padding, little-endian:

1. the numbers: a ``float`` is a float64, an ``int`` an int64, a list of SHAPES[name] of
   them that many; an optional (``| None``) field that is None is written as zeros;
2. one uint32 of flags, bit 0 first, in field order: an optional field's presence bit
   (1: present), then a ``bool`` field's value, a ``list[bool]``'s values in order; the
   unused high bits are 0;
3. each ``str`` field: a uint16 byte count and its UTF-8 bytes.

A payload is refused (:class:`PackedError`, with the reason a receiver counts) when its
length is not the layout's, a flag bit above the layout's is set, a number is not finite or
a text is not UTF-8.
"""
from __future__ import annotations

import dataclasses
import math
import struct
import types
import typing
from dataclasses import dataclass

FLAGS = "I"
TEXT_LEN = struct.Struct("<H")


class PackedError(ValueError):
    """A payload that is not a packed message of its kind; ``reason`` names why."""

    def __init__(self, text: str, reason: str):
        super().__init__(text)
        self.reason = reason


@dataclass(frozen=True)
class Slot:
    """One field's place in the layout."""
    name: str
    kind: str               # "f" float64, "q" int64, "?" flag bit(s), "s" text
    n: int                  # values (0: a scalar)
    optional: bool
    index: int              # first number (kind f, q) or first flag bit (kind ?)
    bit: int                # presence bit when optional, else -1


class Layout:
    """The packed layout of one dataclass message kind (see the module's text)."""

    def __init__(self, cls: type):
        hints = typing.get_type_hints(cls)
        shapes = getattr(cls, "SHAPES", {})
        slots, fmt, nums, bits = [], "<", 0, 0
        for f in dataclasses.fields(cls):
            tp, optional = _unoptional(hints[f.name])
            origin, args = typing.get_origin(tp), typing.get_args(tp)
            item, n = (args[0], shapes[f.name]) if origin is list else (tp, 0)
            if origin is list and f.name not in shapes:
                raise TypeError(f"{cls.__name__}.{f.name}: a list needs its length in SHAPES to be packed")
            kind = {float: "f", int: "q", bool: "?", str: "s"}.get(item)
            if kind is None or (kind == "s" and n) or (optional and kind in "?s"):
                raise TypeError(f"{cls.__name__}.{f.name}: {hints[f.name]} has no packed form")
            bit = -1
            if optional:
                bit, bits = bits, bits + 1
            if kind in "fq":
                slots.append(Slot(f.name, kind, n, optional, nums, bit))
                fmt += ("d" if kind == "f" else "q") * max(n, 1)
                nums += max(n, 1)
            elif kind == "?":
                slots.append(Slot(f.name, kind, n, optional, bits, bit))
                bits += max(n, 1)
            else:
                slots.append(Slot(f.name, kind, n, optional, -1, bit))
        if bits > 32:
            raise TypeError(f"{cls.__name__}: {bits} flag bits, the layout has 32")
        self.name = cls.__name__
        self.slots = tuple(slots)
        self.fixed = struct.Struct(fmt + FLAGS)
        self.flag_bits = bits
        self._texts = tuple(s for s in slots if s.kind == "s")
        self._floats = tuple(i for s in slots if s.kind == "f" for i in range(s.index, s.index + max(s.n, 1)))

    def pack(self, msg) -> bytes:
        values = msg.__dict__
        nums: list = []
        flags = 0
        texts = []
        for s in self.slots:
            v = values[s.name]
            if s.optional:
                if v is None:
                    nums.extend((0,) * max(s.n, 1))
                    continue
                flags |= 1 << s.bit
            if s.kind == "?":
                if s.n:
                    if len(v) != s.n:
                        raise ValueError(f"{self.name}.{s.name}: {len(v)} values, the layout has {s.n}")
                    for i, b in enumerate(v):
                        if b:
                            flags |= 1 << (s.index + i)
                elif v:
                    flags |= 1 << s.index
            elif s.kind == "s":
                texts.append(v.encode())
            elif s.n:
                if len(v) != s.n:
                    raise ValueError(f"{self.name}.{s.name}: {len(v)} values, the layout has {s.n}")
                nums.extend(v)
            else:
                nums.append(v)
        try:
            total = sum(nums)
        except TypeError:
            raise ValueError(f"{self.name}: a field that is not a number where the layout has one") from None
        if total - total != 0:   # inf or nan somewhere (or a sum that overflowed: look)
            bad = [self._field_of(i) for i in self._floats if not math.isfinite(nums[i])]
            if bad:
                raise ValueError(f"non-finite value in a message ({self.name}.{bad[0]})")
        try:
            out = self.fixed.pack(*nums, flags)
        except struct.error as e:
            raise ValueError(f"{self.name}: {e}") from None
        for t in texts:
            out += TEXT_LEN.pack(len(t)) + t
        return out

    def unpack(self, payload: bytes) -> dict:
        """The fields of a packed payload (PackedError when it is not one)."""
        size = self.fixed.size
        if len(payload) < size:
            raise PackedError(f"{self.name}: {len(payload)} bytes, the packed layout has at least {size}", "binary")
        values = self.fixed.unpack_from(payload)
        flags = values[-1]
        if flags >> self.flag_bits:
            raise PackedError(f"{self.name}: flag bits {flags:#x} beyond the layout's {self.flag_bits}", "binary")
        total = sum(values)
        if total - total != 0:
            bad = [self._field_of(i) for i in self._floats if not math.isfinite(values[i])]
            if bad:
                raise PackedError(f"{self.name}: field {bad[0]} is not finite", "non_finite")
        out = {}
        for s in self.slots:
            if s.optional and not flags >> s.bit & 1:
                out[s.name] = None
            elif s.kind == "?":
                out[s.name] = [bool(flags >> (s.index + i) & 1) for i in range(s.n)] if s.n \
                    else bool(flags >> s.index & 1)
            elif s.kind != "s":
                out[s.name] = list(values[s.index:s.index + s.n]) if s.n else values[s.index]
        at = size
        for s in self._texts:
            if at + TEXT_LEN.size > len(payload):
                raise PackedError(f"{self.name}: the payload ends before field {s.name}", "binary")
            (n,) = TEXT_LEN.unpack_from(payload, at)
            at += TEXT_LEN.size
            raw = payload[at:at + n]
            at += n
            if len(raw) != n:
                raise PackedError(f"{self.name}: field {s.name} cut short", "binary")
            try:
                out[s.name] = raw.decode()
            except UnicodeDecodeError:
                raise PackedError(f"{self.name}: field {s.name} is not UTF-8", "binary") from None
        if at != len(payload):
            raise PackedError(f"{self.name}: {len(payload) - at} bytes after the last field", "binary")
        return out

    def _field_of(self, index: int) -> str:
        return next(s.name for s in self.slots if s.kind in "fq" and s.index <= index < s.index + max(s.n, 1))

    def rows(self) -> list[tuple[str, str, str]]:
        """(where, field, form) per slot, for the docs: byte offsets, then flag bits, then texts."""
        out = []
        for s in self.slots:
            if s.kind in "fq":
                form = ("float64" if s.kind == "f" else "int64") + (f" x {s.n}" if s.n else "")
                out.append((f"bytes {8 * s.index}-{8 * (s.index + max(s.n, 1)) - 1}", s.name, form))
        out.append((f"bytes {self.fixed.size - 4}-{self.fixed.size - 1}", "(flags)", "uint32"))
        for s in self.slots:
            if s.optional:
                out.append((f"flag bit {s.bit}", s.name, "present"))
            if s.kind == "?":
                where = f"flag bit {s.index}" if not s.n else f"flag bits {s.index}-{s.index + s.n - 1}"
                out.append((where, s.name, "bool" + (f" x {s.n}" if s.n else "")))
        for s in self._texts:
            out.append(("after the flags", s.name, "uint16 length + UTF-8"))
        return out


def _unoptional(tp) -> tuple[object, bool]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return inner[0], type(None) in args
    return tp, False
