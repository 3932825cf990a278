"""Synthetic sensor streams with known values for the driver tests and bench (no simulator
needed): conversions through the emulators' encoders (tools.emulators.frames) from exact SI
values through the nominal ICD transfer, so a decoded value can be compared with what went in.
"""
from __future__ import annotations

import math

import numpy as np

from gateway.contract import icd
from tools.emulators.frames import (AdcConversion, Tcm2Reading, encode_conversion, encode_heartbeat,
                                    encode_thrust, tcm2_end_of_line_s, tcm2_line)

T0 = 1_700_000_000.0


def truth_at(t_rel: float) -> dict:
    """Smooth, known motion: body rates, specific force, depth, thrust demand, TCM2 angles."""
    w = 2 * math.pi * 0.2
    return {
        "rate": np.array([0.3 * math.sin(w * t_rel), 0.2 * math.cos(w * t_rel), 0.1]),
        "force": np.array([0.5 * math.sin(w * t_rel), 0.2, -9.80665 + 0.3 * math.cos(w * t_rel)]),
        "temp": 20.0 + 0.1 * t_rel,
        "depth": 2.0 + 0.5 * math.sin(w * t_rel),   # m below the surface, after the first second
        "demand": np.array([round(60 * math.sin(w * t_rel)), -40, 25, 25, -100]),
        "heading": (30.0 + 10.0 * t_rel) % 360.0,
        "pitch": 5.0 * math.sin(w * t_rel),
        "roll": -3.0,
        "field": np.array([20.0, -5.0, -50.0]),
    }


def conversion_counts(cfg, t_rel: float, depth_m: float | None = None) -> np.ndarray:
    c = cfg.icd
    tr = truth_at(t_rel)
    d = (0.0 if t_rel < 1.5 else tr["depth"]) if depth_m is None else depth_m
    p_pa = d * cfg.vehicle.water_density_kg_m3 * icd.G
    counts = np.zeros(10, dtype=np.int64)
    counts[0:3] = icd.gyro_rad_s_to_counts(tr["rate"], c)
    counts[3:6] = icd.accel_m_s2_to_counts(tr["force"], c)
    counts[6] = icd.temperature_c_to_counts(tr["temp"], c)
    counts[7] = icd.volts_to_counts(c.vref_nominal_v, c)
    counts[8] = icd.volts_to_counts(icd.depth_pressure_volts(p_pa, c.vref_nominal_v, c), c)
    counts[9] = icd.volts_to_counts(c.vref_nominal_v, c)
    return counts


def events(cfg, duration_s: float, t0: float = T0, thrust: bool = True, tcm2: bool = True,
           heartbeat: bool = True):
    """Time-ordered ("can", t, msg) and ("tcm2", t_eol, reading, text) events, as the simulator makes them."""
    lat = cfg.sensors.motionpak.latency_s
    ev = []
    n = int(round(duration_s * cfg.sensors.motionpak.rate_hz))
    if heartbeat:
        ev.append(("can", t0 - 0.05, encode_heartbeat(t0 - 0.05, icd.NMT_BOOT_UP)))
        for k in range(int(duration_s) + 1):
            ev.append(("can", t0 + k + 0.005, encode_heartbeat(t0 + k + 0.005, icd.NMT_OPERATIONAL)))
    for k in range(n):
        t = k / cfg.sensors.motionpak.rate_hz
        conv = AdcConversion(t0 + t, k % 256, conversion_counts(cfg, t), first=(k == 0))
        ev += [("can", m.timestamp, m) for m in encode_conversion(conv, lat)]
    if thrust:
        for k in range(int(round(duration_s * 20))):
            t = k / 20.0
            m = encode_thrust(t0 + t + 0.002, k % 256, truth_at(t)["demand"], enabled=True)
            ev.append(("can", m.timestamp, m))
    if tcm2:
        for k in range(int(round(duration_s * cfg.sensors.tcm2.rate_hz))):
            t = k / cfg.sensors.tcm2.rate_hz
            tr = truth_at(t)
            r = Tcm2Reading(t0 + t, tr["heading"], tr["pitch"], tr["roll"], tr["field"], tr["temp"], 0)
            line = tcm2_line(r)
            ev.append(("tcm2", tcm2_end_of_line_s(r, line), r, line))
    ev.sort(key=lambda e: e[1])
    return ev


def can_messages(evs):
    return [e[2] for e in evs if e[0] == "can"]
