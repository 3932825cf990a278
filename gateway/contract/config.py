"""Vehicle configuration: one TOML file per vehicle, loaded into typed, validated objects.

The nominal Kambara file ships as ``gateway/vehicles/kambara.toml``. A file is either
complete, or starts with ``extends = "kambara"`` (or a path to another file) and then
overrides only the keys it names; a calibration written by ``kambara calibrate`` is such a
file. Every key is checked: a missing, unknown, mistyped or out-of-range key raises
:class:`ConfigError` naming the dotted key and the offending value.

Adding a parameter: add a field to the section's dataclass with ``param(...)`` (its range
and unit) and the key to ``kambara.toml``. No parameter lives anywhere else.
"""
from __future__ import annotations

import argparse

import dataclasses
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

VEHICLES_DIR = Path(__file__).parents[1] / "vehicles"
NOMINAL = "kambara"


class ConfigError(ValueError):
    """A configuration key is missing, unknown, mistyped or out of range."""


def param(lo: float = -math.inf, hi: float = math.inf, shape: tuple[int, ...] | None = None, **kw):
    """Declare a configuration key with its allowed range (inclusive) and array shape."""
    return field(metadata={"range": (lo, hi), "shape": shape}, **kw)


Vec = np.ndarray  # arrays are stored as read-only float numpy arrays


@dataclass(frozen=True)
class Vehicle:
    name: str
    mass_kg: float = param(1.0, 10000.0)
    inertia_kg_m2: Vec = param(-1e4, 1e4, (3, 3))
    displacement_m3: float = param(1e-3, 100.0)
    water_density_kg_m3: float = param(900.0, 1100.0)
    centre_of_buoyancy_m: Vec = param(-5.0, 5.0, (3,))
    added_mass: Vec = param(-1e5, 1e5, (6, 6))
    drag_quadratic: Vec = param(-1e5, 1e5, (6, 6))
    drag_linear: Vec = param(0.0, 1e5, (6,))


@dataclass(frozen=True)
class ThrusterUnit:
    name: str
    position_m: Vec = param(-5.0, 5.0, (3,))
    direction: Vec = param(-1.0, 1.0, (3,))


@dataclass(frozen=True)
class Thrusters:
    forward_thrust_n: float = param(0.0, 1e4)
    reverse_thrust_n: float = param(0.0, 1e4)
    time_constant_s: float = param(0.0, 10.0)
    unit: tuple[ThrusterUnit, ...]


@dataclass(frozen=True)
class Icd:
    adc_full_scale_v: float = param(0.1, 100.0)
    gyro_v_per_rad_s: float = param(1e-4, 1e3)
    accel_v_per_m_s2: float = param(1e-4, 1e3)
    temperature_offset_v: float = param(-10.0, 10.0)
    temperature_v_per_c: float = param(1e-5, 10.0)
    vref_nominal_v: float = param(0.1, 10.0)
    vref_min_v: float = param(0.0, 10.0)
    vref_max_v: float = param(0.0, 10.0)
    depth_full_scale_pa: float = param(1e3, 1e8)
    depth_excitation_divider: float = param(0.1, 100.0)
    heartbeat_timeout_s: float = param(0.1, 60.0)


@dataclass(frozen=True)
class MotionPak:
    lever_arm_m: Vec = param(-5.0, 5.0, (3,))
    latency_s: float = param(0.0, 1.0)
    rate_hz: float = param(1.0, 10000.0)
    gyro_noise_density_rad_s_sqrt_hz: float = param(0.0, 1.0)
    gyro_bias_instability_rad_s: float = param(0.0, 1.0)
    gyro_bias_random_walk_rad_s2_sqrt_hz: float = param(0.0, 1.0)
    accel_noise_density_m_s2_sqrt_hz: float = param(0.0, 10.0)
    accel_bias_instability_m_s2: float = param(0.0, 10.0)
    accel_bias_random_walk_m_s3_sqrt_hz: float = param(0.0, 10.0)
    temperature_noise_c: float = param(0.0, 10.0)
    group_timeout_s: float = param(0.001, 1.0)  # wait this long for a conversion's missing frames


@dataclass(frozen=True)
class Depth:
    position_m: Vec = param(-5.0, 5.0, (3,))
    latency_s: float = param(0.0, 1.0)
    rate_hz: float = param(0.1, 1000.0)
    noise_m: float = param(0.0, 10.0)
    surface_zero_samples: int = param(1, 10000)  # samples averaged into the surface zero
    surface_zero_max_m: float = param(0.0, 100.0)  # a larger start reading is refused as a zero


@dataclass(frozen=True)
class Tcm2:
    position_m: Vec = param(-5.0, 5.0, (3,))
    rotation_body_from_module: Vec = param(-1.0, 1.0, (3, 3))
    latency_s: float = param(0.0, 1.0)
    rate_hz: float = param(0.1, 100.0)
    heading_noise_deg: float = param(0.0, 90.0)
    tilt_noise_deg: float = param(0.0, 90.0)
    field_noise_ut: float = param(0.0, 100.0)
    tilt_range_deg: float = param(1.0, 90.0)
    port: str
    baudrate: int = param(300, 4_000_000)
    restart_silence_s: float = param(0.05, 60.0)
    reconnect_interval_s: float = param(0.01, 60.0)
    module_delay_s: float = param(0.0, 1.0)  # measurement to first byte; the wire time is added per word


@dataclass(frozen=True)
class Sensors:
    motionpak: MotionPak
    depth: Depth
    tcm2: Tcm2


@dataclass(frozen=True)
class Calibration:
    """Per-unit sensor errors, docs/models.md section 3: reading = S true + k T + b."""
    accel_sensitivity: Vec = param(-10.0, 10.0, (3, 3))
    accel_temp_coeff_m_s2_per_c: Vec = param(-10.0, 10.0, (3,))
    accel_bias_m_s2: Vec = param(-50.0, 50.0, (3,))
    gyro_sensitivity: Vec = param(-10.0, 10.0, (3, 3))
    gyro_temp_coeff_rad_s_per_c: Vec = param(-1.0, 1.0, (3,))
    gyro_bias_rad_s: Vec = param(-5.0, 5.0, (3,))
    depth_bias_m: float = param(-100.0, 100.0)
    mag_hard_iron_ut: Vec = param(-1000.0, 1000.0, (3,))
    mag_soft_iron: Vec = param(-10.0, 10.0, (3, 3))


@dataclass(frozen=True)
class Site:
    field_ut: float = param(1.0, 100.0)
    inclination_deg: float = param(-90.0, 90.0)
    declination_deg: float = param(-180.0, 180.0)
    latitude_deg: float = param(-90.0, 90.0)
    longitude_deg: float = param(-180.0, 180.0)
    altitude_m: float = param(-1000.0, 10000.0)

    @property
    def field_ned_ut(self) -> np.ndarray:
        """The earth's field B_I in NED, uT, from strength, inclination and declination."""
        inc, dec = math.radians(self.inclination_deg), math.radians(self.declination_deg)
        h = self.field_ut * math.cos(inc)
        # Magnetic north is `dec` east of true north; inclination positive down.
        return np.array([h * math.cos(dec), h * math.sin(dec), self.field_ut * math.sin(inc)])


@dataclass(frozen=True)
class Can:
    interface: str
    channel: str
    bitrate: int = param(10_000, 1_000_000)


@dataclass(frozen=True)
class Zenoh:
    mode: str
    connect: tuple[str, ...]
    listen: tuple[str, ...]
    multicast_scouting: bool
    prefix: str
    connect_timeout_ms: int = param(1, 600_000)


@dataclass(frozen=True)
class Estimator:
    reorder_window_s: float = param(0.0, 5.0)
    # ekf/output_predictor.py: the state published at the newest conversion, not the horizon's
    output_predictor: bool
    output_velocity_tau_s: float = param(0.01, 10.0)
    output_position_tau_s: float = param(0.01, 10.0)
    gate_probability: float = param(0.5, 1.0)
    thrust_stale_s: float = param(0.01, 60.0)
    sensor_lost_s: float = param(0.05, 600.0)
    process_noise_scale: float = param(1e-6, 1e6)
    # ekf/filter.py, ekf/estimator.py, docs/estimator.md
    tcm2_fusion: str                                                # "vector" | "euler"
    compass_file: str    # "": off; else the compass calibration `kambara run` keeps between runs
    imu_gate_scale: float = param(1.0, 1e6)
    temperature_random_walk_c_sqrt_s: float = param(0.0, 10.0)
    model_accel_noise_m_s2_sqrt_hz: float = param(0.0, 100.0)
    model_angular_accel_noise_rad_s2_sqrt_hz: float = param(0.0, 100.0)
    model_accel_error_sd_m_s2: float = param(0.0, 100.0)
    model_accel_error_tau_s: float = param(0.01, 1e5)
    model_angular_accel_error_sd_rad_s2: float = param(0.0, 100.0)
    model_angular_accel_error_tau_s: float = param(0.01, 1e5)
    thrust_gain_sd: float = param(0.0, 10.0)
    surge_inertia_sd: float = param(0.0, 1.0)
    mag_soft_iron_sd: float = param(1e-6, 1.0)
    model_jacobian_every: int = param(1, 1000)
    model_relative_error: float = param(0.0, 10.0)
    gyro_scale_sd: float = param(0.0, 1.0)
    accel_scale_sd: float = param(0.0, 1.0)
    mag_model_error_ut: float = param(0.0, 100.0)
    clipped_rate_sd_rad_s: float = param(0.0, 100.0)
    clipped_rate_excess_rad_s: float = param(0.0, 100.0)
    initial_velocity_sd_m_s: float = param(1e-4, 100.0)
    initial_depth_sd_m: float = param(1e-4, 1000.0)
    initial_tilt_sd_deg: float = param(1e-3, 90.0)
    seed_heading_sd_deg: float = param(1e-3, 180.0)
    disturbed_seed_heading_sd_deg: float = param(1e-3, 180.0)
    gyro_bias_sd_rad_s: float = param(1e-7, 1.0)
    accel_bias_sd_m_s2: float = param(1e-6, 10.0)
    mag_bias_sd_ut: float = param(1e-4, 100.0)
    mag_bias_random_walk_ut_sqrt_s: float = param(0.0, 100.0)
    rest_window_s: float = param(0.02, 60.0)
    rest_rate_rad_s: float = param(0.0, 10.0)
    rest_accel_m_s2: float = param(0.0, 10.0)
    zero_velocity_sd_m_s: float = param(1e-5, 10.0)
    velocity_prior_sd_m_s: float = param(1e-3, 100.0)
    velocity_prior_interval_s: float = param(0.01, 1e5)
    euler_sd_every: int = param(1, 1000)
    fuse_time_tolerance_s: float = param(0.0, 0.1)
    depth_gate_recovery_n: int = param(2, 100000)
    depth_scale_sd: float = param(0.0, 0.1)
    velocity_drift_sd_m_s: float = param(0.0, 10.0)
    gravity_reference_sd_m_s2: float = param(0.0, 100.0)
    tcm2_tilt_zero_sd_deg: float = param(1e-4, 10.0)
    mag_norm_tolerance: float = param(0.0, 10.0)
    mag_dip_tolerance_deg: float = param(0.0, 180.0)
    mag_relearn_after_s: float = param(0.1, 1e5)
    mag_relearn_sd_ut: float = param(0.01, 1000.0)
    mag_relearned_sd_ut: float = param(0.001, 1000.0)
    mag_relearn_turn_deg: float = param(0.0, 360.0)
    site_field_from_start_s: float = param(0.0, 1e5)
    site_field_start_tolerance: float = param(0.0, 1.0)
    gravity_reference_dynamic_gain: float = param(0.0, 100.0)


@dataclass(frozen=True)
class Mavlink:
    system_id: int = param(1, 254)
    component_id: int = param(1, 255)
    endpoints: tuple[str, ...]
    gcs_system_ids: tuple[int, ...]
    signing_key_file: str
    heartbeat_rate_hz: float = param(0.1, 50.0)
    # Stream rates by ArduPilot stream group (SR0_* parameters); 0 stops a group.
    attitude_rate_hz: float = param(0.0, 200.0)         # EXTRA1: ATTITUDE, ATTITUDE_QUATERNION
    position_rate_hz: float = param(0.0, 200.0)         # POSITION: GLOBAL/LOCAL_POSITION, ODOMETRY
    raw_sensors_rate_hz: float = param(0.0, 200.0)      # RAW_SENS: SCALED_IMU, SCALED_PRESSURE
    extended_status_rate_hz: float = param(0.0, 50.0)   # EXT_STAT: SYS_STATUS
    hud_rate_hz: float = param(0.0, 200.0)              # EXTRA2: VFR_HUD
    extra3_rate_hz: float = param(0.0, 50.0)            # EXTRA3: SYSTEM_TIME, EKF_STATUS_REPORT, ...
    link_timeout_s: float = param(0.5, 600.0)           # a GCS silent this long is reported lost
    state_timeout_s: float = param(0.01, 60.0)          # older state is not forwarded
    surface_pressure_pa: float = param(50_000.0, 120_000.0)  # SCALED_PRESSURE absolute = this + gauge
    battery_capacity_mah: float = param(0.0, 1e7)       # BATT_CAPACITY: the pack fitted; 0 = not given
    params_file: str                                    # overlay TOML of parameters set over MAVLink
    tlog_file: str                                      # "": no telemetry log


@dataclass(frozen=True)
class Service:
    """`kambara run` supervision (gateway/services/supervisor.py)."""
    sim_listen: tuple[str, ...]             # Zenoh listen endpoints of `run --sim`
    restart_backoff_s: float = param(0.01, 60.0)      # first restart delay, doubled per crash
    restart_backoff_max_s: float = param(0.01, 3600.0)
    restart_stable_s: float = param(0.1, 3600.0)      # up this long: the back-off starts over
    stop_timeout_s: float = param(0.1, 1.8)           # SIGTERM to SIGKILL (whole stop < 2 s)
    health_rate_hz: float = param(0.1, 10.0)
    log_format: str                          # text | json (one JSON object a line)
    hang_fast_s: float = param(0.1, 60.0)    # output that flowed stops this long: hung, restarted
    hang_s: float = param(1.1, 600.0)        # no output at all (not even 1 Hz health) this long: hung
    checkpoint_max_age_s: float = param(0.0, 86400.0)  # an older estimator checkpoint is not resumed from
    fork_server: bool                        # components forked from a process that imported them


@dataclass(frozen=True)
class Recorder:
    """MCAP recording (gateway/services/recorder.py)."""
    key_expr: str                            # under the prefix; "**" is everything
    rotate_size_mb: float = param(0.001, 1e6)
    rotate_s: float = param(1.0, 1e6)
    flush_s: float = param(0.05, 1.0)        # chunk flushed and fsynced: a crash loses < this
    queue_max: int = param(10, 10_000_000)   # messages; beyond it they are dropped and counted
    compression: str                         # zstd | lz4 | none
    min_free_mb: float = param(0.0, 1e6)     # after a full disk, recording resumes with this much free


@dataclass(frozen=True)
class Tether:
    """Zenoh link security across the tether (gateway/services/router.py). Empty string: off.
    Relative paths are relative to the configuration file."""
    credentials_file: str                    # one line "user:password" this side presents
    dictionary_file: str                     # zenoh usrpwd dictionary this side requires
    tls_root_ca_certificate: str             # CA of the other side's certificate (tls/ endpoints)
    tls_certificate: str                     # this side's certificate and key (tls/ endpoints)
    tls_private_key: str
    tls_mtls: bool                           # also require the other side's certificate
    router_listen: tuple[str, ...]           # `kambara router` endpoints
    router_connect: tuple[str, ...]


@dataclass(frozen=True)
class Validation:
    """What a receiver refuses (gateway/services/validation.py) and how the estimator service
    defends the state (gateway/services/estimator_service.py)."""
    sample_future_s: float = param(0.01, 3600.0)   # a sensor time further ahead of the clock is refused
    sample_past_s: float = param(0.1, 3600.0)      # ... and one further behind
    reset_storm_n: int = param(2, 1000)            # this many resets within
    reset_storm_window_s: float = param(0.1, 3600.0)  # this long: an input is bad, quarantine it
    quarantine_s: float = param(1.0, 86400.0)      # an input set aside this long, then tried again
    max_speed_m_s: float = param(0.1, 1000.0)      # a state faster than this is published invalid
    max_range_m: float = param(1.0, 1e7)           # ... and one further than this from the origin
    max_state_age_s: float = param(0.01, 60.0)     # surface tools: a state older (by its t_s) is stale


@dataclass(frozen=True)
class Config:
    vehicle: Vehicle
    thrusters: Thrusters
    icd: Icd
    sensors: Sensors
    calibration: Calibration
    site: Site
    can: Can
    zenoh: Zenoh
    estimator: Estimator
    mavlink: Mavlink
    service: Service
    recorder: Recorder
    tether: Tether
    validation: Validation
    source: str = ""  # where it was loaded from (not a TOML key)

    def replace(self, **sections: Any) -> "Config":
        """A copy with whole sections replaced (dataclasses.replace on the root)."""
        return dataclasses.replace(self, **sections)


# --------------------------------------------------------------------------- loading

_NOT_KEYS = {"source"}


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in _NOT_KEYS}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key {where + '.' if where else ''}{unknown[0]} = {data[unknown[0]]!r}")
    values = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name not in data:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise ConfigError(f"missing key {key}")
        values[name] = _value(hints[name], data[name], key, f.metadata)
    return cls(**values)


def _value(tp: Any, raw: Any, key: str, meta: Any) -> Any:
    lo, hi = meta.get("range", (-math.inf, math.inf))
    shape = meta.get("shape")
    if dataclasses.is_dataclass(tp):
        return _build(tp, raw, key)
    origin = typing.get_origin(tp)
    if origin is tuple:
        (item,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        if not isinstance(raw, list):
            raise ConfigError(f"{key} = {raw!r}: expected a list")
        return tuple(_value(item, r, f"{key}[{i}]", {}) for i, r in enumerate(raw))
    if tp is np.ndarray:
        try:
            arr = np.array(raw, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{key} = {raw!r}: expected numbers of shape {shape}") from None
        if shape is not None and arr.shape != shape:
            raise ConfigError(f"{key} = {raw!r}: expected shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr < lo) or np.any(arr > hi):
            raise ConfigError(f"{key} = {raw!r}: out of range [{lo}, {hi}]")
        arr.setflags(write=False)
        return arr
    if tp is bool:
        if not isinstance(raw, bool):
            raise ConfigError(f"{key} = {raw!r}: expected true or false")
        return raw
    if tp is str:
        if not isinstance(raw, str):
            raise ConfigError(f"{key} = {raw!r}: expected a string")
        return raw
    if tp in (int, float):
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or (tp is int and not isinstance(raw, int)):
            raise ConfigError(f"{key} = {raw!r}: expected {'an integer' if tp is int else 'a number'}")
        if not math.isfinite(raw) or not lo <= raw <= hi:
            raise ConfigError(f"{key} = {raw!r}: out of range [{lo}, {hi}]")
        return tp(raw)
    raise ConfigError(f"{key}: unsupported type {tp}")  # pragma: no cover - a dataclass bug


def write_text_atomic(path: Path, text: str) -> None:
    """``text`` to ``path``, whole or not at all: a new file renamed over the old one (the
    directory made if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def _resolve(name_or_path: str | Path, relative_to: Path | None = None) -> Path:
    p = Path(name_or_path)
    if p.suffix != ".toml" and (VEHICLES_DIR / f"{p}.toml").exists():
        return VEHICLES_DIR / f"{p}.toml"
    if not p.is_absolute() and relative_to is not None and (relative_to / p).exists():
        return relative_to / p
    return p


def load_raw(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """The merged TOML tables of a file and the files it extends (no validation)."""
    p = _resolve(path)
    if p.resolve() in _seen:
        raise ConfigError(f"{p}: 'extends' loops back to itself")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"configuration file not found: {p}") from None
    except UnicodeDecodeError as e:   # TOML is UTF-8
        raise ConfigError(f"{p}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start})") from None
    except (IsADirectoryError, PermissionError) as e:
        raise ConfigError(f"{p}: cannot read the configuration ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: {e}") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    return _merge(load_raw(_resolve(parent, p.parent), _seen + (p.resolve(),)), data)


def from_dict(data: dict, source: str = "") -> Config:
    """Validate plain tables (as TOML gives them) into a :class:`Config`."""
    cfg = _build(Config, data, "")
    _check(cfg)
    return dataclasses.replace(cfg, source=source)


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a vehicle configuration; None loads the nominal Kambara."""
    p = _resolve(path if path is not None else NOMINAL)
    return from_dict(load_raw(p), source=str(p))


def _check(cfg: Config) -> None:
    """Cross-key checks that a per-key range cannot express."""
    v = cfg.vehicle
    for key, mat in (("vehicle.inertia_kg_m2", v.inertia_kg_m2), ("vehicle.added_mass", v.added_mass)):
        if not np.allclose(mat, mat.T) or np.linalg.eigvalsh(mat).min() <= 0:
            raise ConfigError(f"{key} = {mat.tolist()}: must be symmetric positive definite")
    if np.linalg.eigvalsh((v.drag_quadratic + v.drag_quadratic.T) / 2).min() < 0:
        raise ConfigError(f"vehicle.drag_quadratic = {v.drag_quadratic.tolist()}: must be positive semi-definite")
    for i, u in enumerate(cfg.thrusters.unit):
        if abs(np.linalg.norm(u.direction) - 1.0) > 1e-6:
            raise ConfigError(f"thrusters.unit[{i}].direction = {u.direction.tolist()}: must be a unit vector")
    if len(cfg.thrusters.unit) != 5:
        raise ConfigError(f"thrusters.unit: THRUST_CMD carries five demands, got {len(cfg.thrusters.unit)} units")
    R = cfg.sensors.tcm2.rotation_body_from_module
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ConfigError(f"sensors.tcm2.rotation_body_from_module = {R.tolist()}: must be a rotation matrix")
    for key in ("accel_sensitivity", "gyro_sensitivity", "mag_soft_iron"):
        m = getattr(cfg.calibration, key)
        if abs(np.linalg.det(m)) < 1e-3:
            raise ConfigError(f"calibration.{key} = {m.tolist()}: singular")
    if cfg.icd.vref_min_v >= cfg.icd.vref_max_v:
        raise ConfigError(f"icd.vref_min_v = {cfg.icd.vref_min_v}: must be below icd.vref_max_v")
    if cfg.zenoh.mode not in ("peer", "client", "router"):
        raise ConfigError(f"zenoh.mode = {cfg.zenoh.mode!r}: expected peer, client or router")
    if cfg.service.log_format not in ("text", "json"):
        raise ConfigError(f"service.log_format = {cfg.service.log_format!r}: expected text or json")
    if cfg.service.restart_backoff_s > cfg.service.restart_backoff_max_s:
        raise ConfigError(f"service.restart_backoff_s = {cfg.service.restart_backoff_s}: above restart_backoff_max_s")
    if cfg.recorder.compression not in ("zstd", "lz4", "none"):
        raise ConfigError(f"recorder.compression = {cfg.recorder.compression!r}: expected zstd, lz4 or none")


def finite_float(text: str) -> float:
    """argparse type: a finite number (float() also takes nan and inf, which no option means)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number")
    return v


def toml_number(x: float) -> str:
    """A fitted or learned number as TOML: 10 significant digits, always a float."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"a fitted value is not finite: {x}")
    s = f"{x:.10g}"
    return s if any(c in s for c in ".eE") else s + ".0"


def toml_array(a) -> str:
    """A vector or matrix of numbers as a TOML array (of arrays), each by toml_number."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        return "[" + ", ".join(toml_number(v) for v in a) + "]"
    return "[" + ", ".join(toml_array(r) for r in a) + "]"
