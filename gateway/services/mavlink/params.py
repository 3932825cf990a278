"""MAVLink parameters: the gateway's run-time tunables, mapped to configuration keys.

Names: ArduSub's where the meaning is the same (a GCS shows ArduSub's description, units and
range for those): SYSID_THISMAV, SYSID_MYGCS, COMPASS_DEC (radians, site.declination_deg in
degrees), SR0_* stream rates. Everything without an exact ArduSub equivalent is ``KMB_*`` so
that a GCS does not attach ArduSub's (wrong) metadata to it.

Encoding: ArduPilot's "C cast" (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST): param_value is
the number as a float whatever param_type says, which is what QGroundControl, MAVProxy and MAVSDK
send to and expect from an ArduPilot autopilot.

A PARAM_SET of any param_type is cast to the parameter's own type, as ArduPilot does. It is
refused (answered with the current value, a STATUSTEXT naming the parameter and the reason,
counted, logged) when the name is unknown (no PARAM_VALUE: there is no current value), the
parameter is read-only, the value is not finite, not an integer for an integer type, out of the
configuration's range, or the resulting configuration fails its cross-checks. An accepted set is
applied live: the new Config goes to the bridge's own users (stream rates, timeouts), a
:class:`~gateway.contract.service_kinds.ParamChange` goes out on ``<prefix>/params`` for the estimator
and drivers (:func:`apply_change`), and the value is written to the overlay file
(``mavlink.params_file``), a configuration file that ``extends`` the vehicle file, re-read at
start-up (and usable as ``--config`` by every service).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import time
import tomllib
import typing
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np

from gateway.contract.config import Config, ConfigError, from_dict, write_text_atomic

from . import mavlink as mav
from .ardusub import ARDUSUB_DEFS
from gateway.contract.service_kinds import ParamChange
from .paramdef import INT16, INT_LIMITS, REAL32, ParamDef

log = logging.getLogger(__name__)

# The gateway's own parameters; ardusub.ARDUSUB_DEFS adds the ArduSub ones ground stations read.
GATEWAY_DEFS: tuple[ParamDef, ...] = (
    ParamDef("SYSID_THISMAV", "mavlink.system_id", INT16, readonly=True,
             doc="MAVLink system id of the vehicle (change it in the vehicle file)"),
    ParamDef("SYSID_MYGCS", "mavlink.gcs_system_ids[0]", INT16, readonly=True,
             doc="first ground-station system id allowed to change anything"),
    ParamDef("COMPASS_DEC", "site.declination_deg", scale=math.pi / 180.0, doc="magnetic declination, rad"),
    ParamDef("SR0_RAW_SENS", "mavlink.raw_sensors_rate_hz", INT16, doc="SCALED_IMU, SCALED_PRESSURE, Hz"),
    ParamDef("SR0_EXT_STAT", "mavlink.extended_status_rate_hz", INT16, doc="SYS_STATUS, Hz"),
    ParamDef("SR0_POSITION", "mavlink.position_rate_hz", INT16, doc="GLOBAL/LOCAL_POSITION, ODOMETRY, Hz"),
    ParamDef("SR0_EXTRA1", "mavlink.attitude_rate_hz", INT16, doc="ATTITUDE, ATTITUDE_QUATERNION, Hz"),
    ParamDef("SR0_EXTRA2", "mavlink.hud_rate_hz", INT16, doc="VFR_HUD, Hz"),
    ParamDef("SR0_EXTRA3", "mavlink.extra3_rate_hz", INT16, doc="SYSTEM_TIME, EKF_STATUS_REPORT, BATTERY_STATUS, Hz"),
    ParamDef("KMB_LINK_TMO", "mavlink.link_timeout_s", doc="GCS silent this long: link lost, s"),
    ParamDef("KMB_EST_REORDER", "estimator.reorder_window_s", doc="measurement reorder window, s"),
    ParamDef("KMB_EST_GATE_P", "estimator.gate_probability", doc="chi-square gate probability"),
    ParamDef("KMB_EST_THR_OLD", "estimator.thrust_stale_s", doc="THRUST_CMD older than this: kinematic mode, s"),
    ParamDef("KMB_EST_LOST_S", "estimator.sensor_lost_s", doc="sensor silent this long: lost, s"),
    ParamDef("KMB_EST_Q_SCALE", "estimator.process_noise_scale", doc="process noise scale"),
    ParamDef("KMB_MP_GYR_NSD", "sensors.motionpak.gyro_noise_density_rad_s_sqrt_hz", doc="rad/s/sqrt(Hz)"),
    ParamDef("KMB_MP_GYR_BINS", "sensors.motionpak.gyro_bias_instability_rad_s", doc="rad/s"),
    ParamDef("KMB_MP_GYR_BRW", "sensors.motionpak.gyro_bias_random_walk_rad_s2_sqrt_hz", doc="rad/s^2/sqrt(Hz)"),
    ParamDef("KMB_MP_ACC_NSD", "sensors.motionpak.accel_noise_density_m_s2_sqrt_hz", doc="m/s^2/sqrt(Hz)"),
    ParamDef("KMB_MP_ACC_BINS", "sensors.motionpak.accel_bias_instability_m_s2", doc="m/s^2"),
    ParamDef("KMB_MP_ACC_BRW", "sensors.motionpak.accel_bias_random_walk_m_s3_sqrt_hz", doc="m/s^3/sqrt(Hz)"),
    ParamDef("KMB_MP_TEMP_NSE", "sensors.motionpak.temperature_noise_c", doc="degC"),
    ParamDef("KMB_MP_LATENCY", "sensors.motionpak.latency_s", doc="conversion-to-bus latency, s"),
    ParamDef("KMB_DPT_NSE", "sensors.depth.noise_m", doc="depth noise, m"),
    ParamDef("KMB_DPT_LATENCY", "sensors.depth.latency_s", doc="s"),
    ParamDef("KMB_DPT_BIAS", "calibration.depth_bias_m", doc="depth transducer bias, m"),
    ParamDef("KMB_TCM_HDG_NSE", "sensors.tcm2.heading_noise_deg", doc="deg"),
    ParamDef("KMB_TCM_TLT_NSE", "sensors.tcm2.tilt_noise_deg", doc="deg"),
    ParamDef("KMB_TCM_FLD_NSE", "sensors.tcm2.field_noise_ut", doc="uT"),
    ParamDef("KMB_TCM_LATENCY", "sensors.tcm2.latency_s", doc="s"),
    ParamDef("KMB_SITE_FIELD", "site.field_ut", doc="earth field strength, uT"),
    ParamDef("KMB_SITE_INCL", "site.inclination_deg", doc="field inclination, deg (down positive)"),
)
DEFS: tuple[ParamDef, ...] = GATEWAY_DEFS + ARDUSUB_DEFS
assert all(len(d.name) <= 16 for d in DEFS) and len({d.name for d in DEFS}) == len(DEFS)

_INDEX = re.compile(r"^(\w+)\[(\d+)\]$")


# ----------------------------------------------------------------------------- config access

def config_to_raw(obj: Any) -> Any:
    """A Config (or section) as the plain tables TOML would give."""
    if dataclasses.is_dataclass(obj):
        return {f.name: config_to_raw(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.name != "source"}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (tuple, list)):
        return [config_to_raw(x) for x in obj]
    return obj


def get_key(cfg: Config, key: str) -> Any:
    obj: Any = cfg
    for part in key.split("."):
        m = _INDEX.match(part)
        obj = getattr(obj, m.group(1))[int(m.group(2))] if m else getattr(obj, part)
    return obj


def key_range(key: str) -> tuple[float, float, type]:
    """(lo, hi, python type) of a configuration key, from its dataclass declaration."""
    cls: Any = Config
    lo, hi, tp = -math.inf, math.inf, float
    for part in key.split("."):
        m = _INDEX.match(part)
        name = m.group(1) if m else part
        f = {f.name: f for f in dataclasses.fields(cls)}[name]
        tp = typing.get_type_hints(cls)[name]
        lo, hi = f.metadata.get("range", (-math.inf, math.inf))
        if m:  # an element of a tuple: MAVLink ids
            tp, lo, hi = typing.get_args(tp)[0], 1, 255
        cls = tp
    return lo, hi, tp


def with_key(cfg: Config, key: str, value: Any) -> Config:
    """A validated copy of cfg with one key changed (ConfigError when the result is invalid)."""
    parts = key.split(".")

    def rec(obj: Any, i: int) -> Any:
        name = parts[i]
        if i == len(parts) - 1:
            if _INDEX.match(name):
                raise ConfigError(f"{key}: list elements cannot be set")
            old = getattr(obj, name)
            return dataclasses.replace(obj, **{name: type(old)(value)})
        return dataclasses.replace(obj, **{name: rec(getattr(obj, name), i + 1)})

    new = rec(cfg, 0)
    return from_dict(config_to_raw(new), source=cfg.source)  # range and cross-key checks


def apply_change(cfg: Config, change: ParamChange) -> Config:
    """For the other services: cfg with a ParamChange from ``<prefix>/params`` applied."""
    return with_key(cfg, change.key, change.value)


# ----------------------------------------------------------------------------- overlay TOML

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"non-finite value {v}")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {v!r} to TOML")


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        path = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, path))
        else:
            out[path] = v
    return out


def write_overlay(path: Path, extends: str, values: dict[str, Any]) -> None:
    """Write {dotted key: value} as a TOML file that extends ``extends``, atomically."""
    tables: dict[str, list[tuple[str, Any]]] = {}
    for key, v in sorted(values.items()):
        table, _, name = key.rpartition(".")
        tables.setdefault(table, []).append((name, v))
    lines = ["# Parameters set over MAVLink (kambara bridge). A configuration file: it extends the",
             "# vehicle file below and overrides only these keys. Edit with care; the bridge rewrites it.",
             f"extends = {_toml_value(extends)}", ""]
    for table, items in tables.items():
        lines.append(f"[{table}]")
        lines += [f"{name} = {_toml_value(v)}" for name, v in items]
        lines.append("")
    write_text_atomic(path, "\n".join(lines))


# ----------------------------------------------------------------------------- the table

class Params:
    def __init__(self, cfg: Config, *, overlay: str | Path | None = None,
                 publish: Callable[[ParamChange], None] | None = None,
                 on_change: Callable[[Config, ParamDef], None] | None = None):
        self.cfg = cfg
        self.defs = DEFS
        self.by_name = {d.name: i for i, d in enumerate(DEFS)}
        self.by_key = {d.key: d for d in DEFS if d.fn is None}
        self.publish = publish
        self.on_change = on_change
        self.rejects: Counter[str] = Counter()
        self.sets = 0
        path = overlay if overlay is not None else cfg.mavlink.params_file
        self.overlay = Path(os.path.expanduser(str(path))) if path else None
        self._persisted: dict[str, Any] = {}
        self._extends = "kambara"
        self._load_overlay()

    @property
    def count(self) -> int:
        return len(self.defs)

    # ------------------------------------------------------------- values

    def value(self, d: ParamDef) -> float:
        try:
            v = d.fn(self.cfg) if d.fn is not None else float(get_key(self.cfg, d.key)) * d.scale
        except IndexError:  # SYSID_MYGCS with no GCS configured (a read-only bridge)
            v = 0.0
        return float(round(v)) if d.ptype in INT_LIMITS else v

    def param_value(self, index: int):
        d = self.defs[index]
        return mav.MAVLink_param_value_message(d.name.encode(), self.value(d), d.ptype, self.count, index)

    def lookup(self, name: str | bytes, index: int = -1) -> int | None:
        """PARAM_REQUEST_READ semantics: by index when index >= 0, else by name."""
        if index >= 0:
            return index if index < self.count else None
        if isinstance(name, bytes):
            name = name.decode(errors="replace")
        return self.by_name.get(name.rstrip("\x00"))

    # ------------------------------------------------------------- set

    def check(self, d: ParamDef, value: float, ptype: int) -> tuple[Any, str]:
        """(configuration value, "") when acceptable, else (None, reason)."""
        # param_type is not checked: as ArduPilot, the value is cast to the stored type (MAVProxy
        # sends every PARAM_SET as REAL32), so only the value itself can be refused.
        if d.readonly:
            return None, "read-only"
        if not math.isfinite(value):
            return None, "not finite"
        if d.ptype == REAL32:
            # The wire carried a float32: keep its shortest decimal (0.999, not 0.99900001287).
            value = float(np.format_float_positional(np.float32(value), unique=True, trim="-"))
        lo, hi, tp = key_range(d.key)
        if d.ptype in INT_LIMITS:
            lo_t, hi_t = INT_LIMITS[d.ptype]
            if value != round(value):
                return None, "not an integer"
            lo, hi = max(lo, lo_t / d.scale), min(hi, hi_t / d.scale)
            value = float(round(value))
        cv = value / d.scale
        if tp is int:
            cv = int(round(cv))
        # A float32 on the wire: accept the value that rounds to the range limit.
        tol = 1e-6 * max(1.0, abs(lo) if math.isfinite(lo) else 0.0, abs(hi) if math.isfinite(hi) else 0.0)
        if not lo - tol <= cv <= hi + tol:
            return None, f"out of range [{lo * d.scale:g}, {hi * d.scale:g}]"
        return min(max(cv, lo), hi), ""

    def set(self, name: str | bytes, value: float, ptype: int, *, source: str,
            authorized: str = "") -> tuple[int | None, str]:
        """Apply a PARAM_SET. Returns (index or None when unknown, reason refused or '')."""
        idx = self.lookup(name)
        shown = name.decode(errors="replace") if isinstance(name, bytes) else name
        if idx is None:
            self._refuse(shown, "unknown", source, value)
            return None, "unknown"
        d = self.defs[idx]
        if authorized:
            self._refuse(d.name, authorized, source, value)
            return idx, authorized
        cv, why = self.check(d, value, ptype)
        if why:
            self._refuse(d.name, why, source, value)
            return idx, why
        previous = get_key(self.cfg, d.key)
        try:
            new = with_key(self.cfg, d.key, cv)
        except ConfigError as e:
            self._refuse(d.name, f"configuration: {e}", source, value)
            return idx, "configuration"
        self.cfg = new
        self.sets += 1
        self._persisted[d.key] = get_key(new, d.key)
        persisted = self._save()
        log.info("param %s = %s (%s = %r, was %r) from %s", d.name, value, d.key, cv, previous, source)
        self._announce(d, previous, source, persisted)
        return idx, ""

    def _refuse(self, name: str, why: str, source: str, value: float) -> None:
        self.rejects[why.split(":")[0]] += 1
        n = sum(self.rejects.values())
        if n <= 20 or n % 100 == 0:  # rate-limited: a fuzzing GCS must not flood the log
            log.warning("PARAM_SET %s = %r refused (%s) from %s [%d refused]", name, value, why, source, n)

    def _announce(self, d: ParamDef, previous: Any, source: str, persisted: bool) -> None:
        if self.on_change is not None:
            self.on_change(self.cfg, d)
        if self.publish is not None:
            try:
                self.publish(ParamChange(time.time(), d.name, d.key, float(get_key(self.cfg, d.key)),
                                         float(previous), source, persisted))
            except Exception as e:  # noqa: BLE001 - the bus must not take the bridge down
                log.warning("publishing the change of %s failed: %s", d.name, e)

    # ------------------------------------------------------------- persistence

    def _load_overlay(self) -> None:
        src = Path(self.cfg.source) if self.cfg.source else None
        if src is not None and src.exists() and (self.overlay is None or src.resolve() != self.overlay.resolve()):
            self._extends = str(src.resolve())
        if self.overlay is None or not self.overlay.exists():
            return
        try:
            raw = tomllib.loads(self.overlay.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            log.error("parameter overlay %s unreadable (%s): starting from the vehicle file", self.overlay, e)
            return
        ext = raw.pop("extends", None)
        if isinstance(ext, str) and self._extends == "kambara" and src is not None and \
                src.resolve() == self.overlay.resolve():
            self._extends = ext  # the bridge was started on the overlay itself
        for key, v in _flatten(raw).items():
            d = self.by_key.get(key)
            if d is None or d.readonly:
                self._persisted[key] = v  # kept as written, not a parameter
                log.info("overlay %s: %s is not a settable parameter, kept but not applied", self.overlay, key)
                continue
            try:
                previous = get_key(self.cfg, key)
                self.cfg = with_key(self.cfg, key, v)
            except (ConfigError, TypeError, ValueError) as e:
                log.error("overlay %s: %s = %r refused: %s", self.overlay, key, v, e)
                continue
            self._persisted[key] = get_key(self.cfg, key)
            self._announce(d, previous, f"overlay {self.overlay}", True)

    def _save(self) -> bool:
        if self.overlay is None:
            return False
        try:
            write_overlay(self.overlay, self._extends, self._persisted)
            return True
        except (OSError, ValueError) as e:
            log.error("cannot write the parameter overlay %s: %s", self.overlay, e)
            return False

    def announce_all(self) -> None:
        """Publish every persisted value again (for a service that started after the bridge)."""
        for key in list(self._persisted):
            d = self.by_key.get(key)
            if d is not None and not d.readonly:
                self._announce(d, get_key(self.cfg, key), f"overlay {self.overlay}", True)
