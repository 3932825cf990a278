"""Typed, versioned messages on the Zenoh bus: one dataclass per kind.

A message travels as JSON (UTF-8) with the Zenoh encoding
``application/json;kambara.<Kind>/<version>`` so that any language can decode it, and the
JSON Schema of each kind (generated from the dataclass, see :func:`json_schema`) is what
MCAP recordings and docs/zenoh.md carry. The high-rate kinds (``PACKED``: the samples and
the state) travel packed instead, ``application/octet-stream;kambara.<Kind>/<version>``, in
the fixed binary layout of gateway/contract/packed.py; a receiver takes either encoding
(:meth:`Message.from_bytes`), and :meth:`Message.to_bytes` stays the JSON form. SI units,
named in the fields; times are sensor times in seconds on the capture/receive clock (``t_s``).

Changing a kind's fields or units means bumping its ``VERSION``; decoders refuse other
versions (reason ``version``: a peer of another release is refused, never misread). A kind may
keep converters from its older versions (``OLDER``) for what was recorded: :func:`from_recorded`
reads an old recording in this version's fields and units, the bus never does.
"""
from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

from gateway.contract.packed import Layout, PackedError

Vec3 = list[float]


class SchemaError(ValueError):
    """A payload does not decode as the kind and version it claims. ``reason`` is a short
    name for counting (encoding, version, json, missing, type, shape, non_finite)."""

    def __init__(self, text: str, reason: str = "type"):
        super().__init__(text)
        self.reason = reason


@dataclass
class Message:
    KIND: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    KEY: ClassVar[str] = ""  # key suffix under the configured prefix; may hold {name}
    SHAPES: ClassVar[dict[str, int]] = {}  # list fields of a fixed length
    # Older versions a recording may hold: version -> its fields (a dict) in this version's.
    OLDER: ClassVar[dict[int, Callable[[dict[str, Any]], dict[str, Any]]]] = {}
    PACKED: ClassVar[bool] = False   # on the bus in the packed layout (gateway/contract/packed.py)

    @classmethod
    def schema_name(cls) -> str:
        return f"kambara.{cls.__name__}/{cls.VERSION}"

    @classmethod
    def encoding(cls) -> str:
        """The JSON encoding (what MCAP and the JSON Schema describe)."""
        return f"application/json;{cls.schema_name()}"

    @classmethod
    def packed_encoding(cls) -> str:
        return f"{PACKED_MIME};{cls.schema_name()}"

    @classmethod
    def wire_encoding(cls) -> str:
        """The encoding this kind is published with: packed for the PACKED kinds."""
        return cls.packed_encoding() if cls.PACKED else cls.encoding()

    @classmethod
    def layout(cls) -> Layout:
        lay = _LAYOUTS.get(cls)
        if lay is None:
            lay = _LAYOUTS[cls] = Layout(cls)
        return lay

    def to_wire(self) -> bytes:
        """The payload in :meth:`wire_encoding`."""
        return self.layout().pack(self) if self.PACKED else self.to_bytes()

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def to_bytes(self) -> bytes:
        # allow_nan=False: a NaN on the bus is a bug upstream, not something to forward.
        # The fields as they are when they are all JSON's own types (the common case: ~3x
        # cheaper than to_dict's walk, the same bytes); numpy values take the walk.
        try:
            text = json.dumps(self.__dict__, separators=(",", ":"), allow_nan=False)
        except TypeError:
            text = json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False)
        except ValueError:
            raise ValueError("non-finite value in a message") from None
        return text.encode()

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        names = {f.name for f in dataclasses.fields(cls)}
        missing = [n for n in names if n not in d and _required(cls, n)]
        if missing:
            raise SchemaError(f"{cls.schema_name()}: missing field {missing[0]}", "missing")
        values = {k: v for k, v in d.items() if k in names}
        _check_types(cls, values)
        return cls(**values)

    @classmethod
    def from_bytes(cls, payload: bytes, encoding: str | None = None):
        """A message from its payload in ``encoding`` (JSON when None; packed when it is the
        kind's packed encoding)."""
        if encoding is not None and encoding != cls.encoding():
            if encoding == cls.packed_encoding():
                try:
                    return cls(**cls.layout().unpack(payload))
                except PackedError as e:
                    raise SchemaError(str(e), e.reason) from None
            version = _version_in(cls, encoding)
            if version is not None:
                raise SchemaError(f"{cls.__name__} version {version} received, this build reads version "
                                  f"{cls.VERSION} only: a peer of another release?", "version")
            raise SchemaError(f"expected encoding {cls.encoding()}, got {encoding}", "encoding")
        return cls.from_dict(cls._json(payload))

    @classmethod
    def from_recorded(cls, payload: bytes, version: int):
        """A message recorded as ``version`` of this kind, in this version's fields and units
        (``OLDER`` converts an older one)."""
        if version == cls.VERSION:
            return cls.from_bytes(payload)
        if version not in cls.OLDER:
            raise SchemaError(f"{cls.__name__} version {version} recorded, this build reads version {cls.VERSION}"
                              f"{' and ' + ', '.join(map(str, sorted(cls.OLDER))) if cls.OLDER else ''}", "version")
        return cls.from_dict(cls.OLDER[version](cls._json(payload)))

    @classmethod
    def _json(cls, payload: bytes) -> dict[str, Any]:
        try:
            # parse_constant: Python's json reads NaN/Infinity by default; a foreign or buggy
            # publisher's NaN must be refused here, as to_bytes refuses to write one.
            d = json.loads(payload, parse_constant=_non_finite)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise SchemaError(f"{cls.schema_name()}: {e}", "json") from None
        if not isinstance(d, dict):
            raise SchemaError(f"{cls.schema_name()}: expected a JSON object, got {type(d).__name__}", "json")
        return d


PACKED_MIME = "application/octet-stream"
_LAYOUTS: dict[type, Layout] = {}


def _version_in(cls: type[Message], encoding: str) -> int | None:
    """The version in ``encoding`` when it names another version of ``cls``, else None."""
    mime, _, schema = encoding.partition(";")
    prefix = f"kambara.{cls.__name__}/"
    tail = schema[len(prefix):] if mime in ("application/json", PACKED_MIME) and schema.startswith(prefix) else ""
    return int(tail) if tail.isdigit() and int(tail) != cls.VERSION else None


def parse_schema_name(name: str) -> tuple[str, int] | None:
    """(class name, version) of a schema name ``kambara.<Kind>/<version>``, else None."""
    head, _, version = name.partition("/")
    if not head.startswith("kambara.") or not version.isdigit():
        return None
    return head[len("kambara."):], int(version)


def _non_finite(name: str):
    raise SchemaError(f"non-finite number {name} in a message", "non_finite")


_CHECKERS: dict[type, list] = {}


def _checkers(cls: type) -> list:
    """Per field of ``cls``: (name, the fast test of its value, its type), built once."""
    c = _CHECKERS.get(cls)
    if c is None:
        hints = typing.get_type_hints(cls)
        c = _CHECKERS[cls] = [(f.name, _fast(hints[f.name]), hints[f.name]) for f in dataclasses.fields(cls)]
    return c


def _is_num(v: Any) -> bool:
    t = type(v)
    return (t is float and v - v == 0.0) or t is int   # v - v is nan for inf and nan


def _fast(tp: Any):
    """A predicate that is True for a value of type ``tp`` (the common case, cheaply); a
    False sends the value to :func:`_type_error` for the reason."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = _fast(next(a for a in args if a is not type(None)))
        return (lambda v: v is None or inner(v)) if type(None) in args else inner
    if origin is list:
        if args[0] is float:
            return lambda v: type(v) is list and all(map(_is_num, v))
        item = _fast(args[0])
        return lambda v: type(v) is list and all(map(item, v))
    if origin is dict:
        return lambda v: _type_error(tp, v) is None
    if tp is float:
        return _is_num
    if tp is int:
        return lambda v: type(v) is int
    if tp is bool:
        return lambda v: type(v) is bool
    if tp is str:
        return lambda v: type(v) is str
    return lambda v: True


def _check_types(cls: type, values: dict) -> None:
    """Each value of its field's type (JSON's forms: an int is a float, a bool is neither),
    its numbers finite (a large JSON literal reads as inf), a list the length SHAPES gives."""
    shapes = cls.SHAPES
    for name, ok, tp in _checkers(cls):
        if name not in values:
            continue
        v = values[name]
        if ok(v) and (name not in shapes or v is None or len(v) == shapes[name]):
            continue
        text, reason = _type_error(tp, v) or (f"expected {shapes[name]} values, got {len(v)}", "shape")
        raise SchemaError(f"{cls.schema_name()}: field {name} = {_short(v)}: {text}", reason)


def _type_error(tp: Any, v: Any) -> tuple[str, str] | None:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return None
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _type_error(inner, v)
    if origin is list:
        if not isinstance(v, list):
            return "expected a list", "type"
        for x in v:
            why = _type_error(args[0], x)
            if why is not None:
                return why
        return None
    if origin is dict:
        if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
            return "expected an object", "type"
        for x in v.values():
            why = _type_error(args[1], x)
            if why is not None:
                return why
        return None
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return "expected a number", "type"
        return None if math.isfinite(v) else ("not finite", "non_finite")
    if tp is int:
        return None if isinstance(v, int) and not isinstance(v, bool) else ("expected an integer", "type")
    if tp is bool:
        return None if isinstance(v, bool) else ("expected true or false", "type")
    if tp is str:
        return None if isinstance(v, str) else ("expected a string", "type")
    return None


def _short(v: Any) -> str:
    text = json.dumps(v, default=str)
    return text if len(text) <= 40 else text[:37] + "..."


def _required(cls: type, name: str) -> bool:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _plain(v: Any) -> Any:
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError("non-finite value in a message")
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


# ----------------------------------------------------------------------------- samples

@dataclass
class MotionPakSample(Message):
    """One ADC1 conversion of the MotionPak (100 Hz), calibrated, in {B}."""
    KIND: ClassVar[str] = "motionpak"
    KEY: ClassVar[str] = "sensors/motionpak"
    PACKED: ClassVar[bool] = True
    SHAPES: ClassVar[dict[str, int]] = {"rate_body_rad_s": 3, "specific_force_body_m_s2": 3,
                                        "gyro_clipped": 3, "accel_clipped": 3}
    t_s: float                              # sensor time: receive time less latency
    seq: int                                # ADC1 conversion counter, 0..255
    rate_body_rad_s: Vec3 | None            # None when the MP_GYRO frame was lost
    specific_force_body_m_s2: Vec3 | None   # None when the MP_ACCEL frame was lost
    temperature_c: float | None             # None when the MP_AUX frame was lost
    vref_v: float | None
    gyro_clipped: list[bool]                # per axis: the channel was at ADC full scale
    accel_clipped: list[bool]
    valid: bool                             # False: reference fault (status bit1 / vref)
    partial: bool                           # a frame of the conversion never came
    restart: bool = False                   # first conversion after an ADC1 start


@dataclass
class DepthSample(Message):
    """Depth transducer (20 Hz): depth of the transducer below the surface zero."""
    KIND: ClassVar[str] = "depth"
    KEY: ClassVar[str] = "sensors/depth"
    PACKED: ClassVar[bool] = True
    t_s: float
    seq: int
    depth_m: float              # transducer depth below the surface zero, bias removed
    pressure_pa: float          # gauge pressure before the surface zero
    excitation_v: float
    valid: bool
    clipped: bool = False


@dataclass
class Tcm2Sample(Message):
    """One TCM2 output word (10 Hz). The module's angles (degrees on its wire) in radians."""
    KIND: ClassVar[str] = "tcm2"
    KEY: ClassVar[str] = "sensors/tcm2"
    VERSION: ClassVar[int] = 2
    SHAPES: ClassVar[dict[str, int]] = {"field_body_ut": 3}
    t_s: float
    heading_mag_rad: float | None   # magnetic, 0..2 pi; None when the field is disabled or the word says invalid
    pitch_rad: float | None         # positive bow up
    roll_rad: float | None          # positive starboard down
    field_body_ut: Vec3 | None      # magnetometer in {B} (module rotation and iron applied)
    temperature_c: float | None
    error_code: int = 0             # the E field, 0 when absent
    flags: list[str] = field(default_factory=list)  # named E bits (magnetic_distortion, ...)
    heading_valid: bool = True
    tilt_valid: bool = True
    field_valid: bool = True


def _tcm2_from_version_1(d: dict[str, Any]) -> dict[str, Any]:
    """Version 1 carried the module's angles in degrees."""
    d = dict(d)
    for old, new in (("heading_mag_deg", "heading_mag_rad"), ("pitch_deg", "pitch_rad"), ("roll_deg", "roll_rad")):
        if old in d:
            v = d.pop(old)
            d[new] = math.radians(v) if _is_num(v) else v
    return d


Tcm2Sample.OLDER = {1: _tcm2_from_version_1}


@dataclass
class ThrustSample(Message):
    """THRUST_CMD (20 Hz) through the thrust model: the five thruster forces."""
    KIND: ClassVar[str] = "thrust"
    KEY: ClassVar[str] = "sensors/thrust"
    PACKED: ClassVar[bool] = True
    SHAPES: ClassVar[dict[str, int]] = {"demand_pct": 5, "force_n": 5}
    t_s: float
    seq: int
    demand_pct: list[int]       # t1..t5 as sent
    force_n: list[float]        # static thrust per thruster, 0 when disabled or stopped
    enabled: bool
    emergency_stop: bool


@dataclass
class DriverHealth(Message):
    """Per-driver health at 1 Hz."""
    KIND: ClassVar[str] = "driver_health"
    KEY: ClassVar[str] = "health/{name}"
    t_s: float                  # wall-clock time of the report
    driver: str
    connected: bool
    frames_seen: int            # frames or lines read
    published: int              # samples published
    gaps: int                   # lost conversions (seq gaps) or words
    rejects: dict[str, int]     # reason -> count
    last_error: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- state

@dataclass
class StateFields(Message):
    """The fields of a vehicle state: :class:`VehicleState`, :class:`DelayedVehicleState`."""
    VERSION: ClassVar[int] = 3
    PACKED: ClassVar[bool] = True
    SHAPES: ClassVar[dict[str, int]] = {
        "position_ned_m": 3, "quaternion_wxyz": 4, "euler_rad": 3, "velocity_body_m_s": 3, "rate_body_rad_s": 3,
        "sd_position_m": 3, "sd_euler_rad": 3, "sd_velocity_body_m_s": 3, "sd_rate_body_rad_s": 3,
        "gyro_bias_rad_s": 3, "accel_bias_m_s2": 3}
    t_s: float                          # sensor time of the MotionPak conversion the state is at
    position_ned_m: Vec3                # centre of mass; x,y from the start, z depth
    quaternion_wxyz: list[float]        # {B} to NED, scalar first
    euler_rad: Vec3                     # Z-Y-X roll, pitch, yaw; yaw the true heading in -pi..pi
    velocity_body_m_s: Vec3             # u, v, w
    rate_body_rad_s: Vec3               # p, q, r
    temperature_c: float
    sd_position_m: Vec3                 # one standard deviation of the same quantities
    sd_euler_rad: Vec3
    sd_velocity_body_m_s: Vec3
    sd_rate_body_rad_s: Vec3
    mode: str = "model"                 # model | kinematic (no thrust) | ...
    gyro_bias_rad_s: Vec3 = field(default_factory=lambda: [0.0, 0.0, 0.0])
    accel_bias_m_s2: Vec3 = field(default_factory=lambda: [0.0, 0.0, 0.0])
    valid: bool = True                  # False: implausible numbers, never to navigate on
    invalid_reason: str = ""            # why not valid (speed, range, depth)


def _state_from_version_2(d: dict[str, Any]) -> dict[str, Any]:
    """Version 2 carried the Euler angles and their sds in degrees (yaw 0..360)."""
    d = dict(d)
    euler, sd = d.pop("euler_deg", None), d.pop("sd_euler_deg", None)
    if isinstance(euler, list) and all(map(_is_num, euler)):
        d["euler_rad"] = [math.radians(a) for a in euler]
        if len(euler) == 3:
            d["euler_rad"][2] = math.remainder(d["euler_rad"][2], 2.0 * math.pi)
    if isinstance(sd, list) and all(map(_is_num, sd)):
        d["sd_euler_rad"] = [math.radians(a) for a in sd]
    return d


StateFields.OLDER = {2: _state_from_version_2}


@dataclass
class VehicleState(StateFields):
    """The estimator's vehicle state at the IMU rate. ``valid`` False: the filter's numbers
    are implausible (``invalid_reason`` says which); shown, never to be navigated on."""
    KIND: ClassVar[str] = "state"
    KEY: ClassVar[str] = "state"


@dataclass
class DelayedVehicleState(StateFields):
    """The fused state on the estimator's delayed horizon: every MotionPak conversion once
    fused, ``estimator.reorder_window_s`` behind the newest sample. ``state`` is this state
    carried forward to the newest conversion (ekf/output_predictor.py); same fields."""
    KIND: ClassVar[str] = "state_delayed"
    KEY: ClassVar[str] = "state/delayed"


@dataclass
class EstimatorHealth(Message):
    """The estimator's health at 1 Hz."""
    KIND: ClassVar[str] = "estimator_health"
    KEY: ClassVar[str] = "estimator/health"
    VERSION: ClassVar[int] = 2
    t_s: float
    mode: str
    test_ratios: dict[str, float]       # per sensor: innovation test ratio (1 = at the gate)
    fused: dict[str, int]
    rejected: dict[str, int]            # gated measurements per sensor
    late_dropped: int                   # older than the reorder window
    resets: int
    sensors_ok: dict[str, bool]         # per sensor: seen within sensor_lost_s
    last_reset_reason: str = ""
    compass: str = "ok"                 # ok | disturbed (heading on the gyro) | relearning (hard iron)
    compass_events: dict[str, int] = field(default_factory=dict)   # ekf/compass.py counts
    input_rejected: dict[str, int] = field(default_factory=dict)  # refused at the edge: "<kind>/<reason>" -> count
    quarantined: list[str] = field(default_factory=list)   # inputs set aside after a reset storm
    invalid_states: int = 0             # states published with valid = False
    started: str = ""                   # how this process started: resumed from a checkpoint, or cold and why
    queue_depth: dict[str, int] = field(default_factory=dict)   # at the report: "inbox" (samples not yet fused), "reorder" (held for the window)


KINDS: dict[str, type[Message]] = {
    c.KIND: c for c in (MotionPakSample, DepthSample, Tcm2Sample, ThrustSample, DriverHealth,
                        VehicleState, DelayedVehicleState, EstimatorHealth)
}


def register(cls: type[Message]) -> type[Message]:
    """Class decorator for kinds defined elsewhere (e.g. the MAVLink bridge's link events)."""
    KINDS[cls.KIND] = cls
    return cls


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a kind, generated from its dataclass fields."""
    hints = typing.get_type_hints(cls)
    props = {f.name: _type_schema(hints[f.name]) for f in dataclasses.fields(cls)}
    required = [f.name for f in dataclasses.fields(cls) if _required(cls, f.name)]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": cls.schema_name(),
            "type": "object", "properties": props, "required": required}


def _type_schema(tp: Any) -> dict[str, Any]:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        kinds = [_type_schema(a) for a in args if a is not type(None)]
        return {"anyOf": kinds + [{"type": "null"}]} if type(None) in args else {"anyOf": kinds}
    if origin is list:
        return {"type": "array", "items": _type_schema(args[0])}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1])}
    return {float: {"type": "number"}, int: {"type": "integer"}, bool: {"type": "boolean"},
            str: {"type": "string"}}.get(tp, {})
