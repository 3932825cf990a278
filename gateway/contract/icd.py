"""The ICD's wire contract in one place: frame layout (through the DBC and cantools), ADC
counts and volts, the nominal transfers, the depth formula, the thrust model and the TCM2
word. Used both ways: the drivers decode with it, the simulator's emulators encode with it.

SI values inside; ICD units (counts, volts, percent, degrees, uT) only at this boundary.
"""
from __future__ import annotations

import functools
from pathlib import Path

import cantools
import numpy as np

from gateway.contract.config import Config, Icd, Thrusters

G = 9.80665  # m/s^2, the ICD's g
DBC_PATH = Path(__file__).with_name("kambara-can.dbc")

# CAN identifiers (ICD section 1); the DBC is the source, these are checked against it in tests.
MP_GYRO, MP_ACCEL, MP_AUX, DEPTH, THRUST_CMD, ADC1_HEARTBEAT = 0x181, 0x281, 0x381, 0x481, 0x210, 0x701
STATUS_CLIPPED, STATUS_REF_FAULT, STATUS_FIRST = 0x01, 0x02, 0x04
FLAG_ENABLED, FLAG_ESTOP = 0x01, 0x02
NMT_OPERATIONAL, NMT_PRE_OPERATIONAL, NMT_BOOT_UP = 0x05, 0x7F, 0x00
COUNT_MIN, COUNT_MAX = -32768, 32767
# ADC1's ten channels in conversion order (ICD section 1) and the frame that carries each.
ADC_CHANNELS = ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z",
                "temperature", "vref", "pressure", "excitation")
ADC_FRAME_CHANNELS = {MP_GYRO: (0, 1, 2), MP_ACCEL: (3, 4, 5), MP_AUX: (6, 7), DEPTH: (8, 9)}
DEPTH_EVERY_SEQ = 5          # DEPTH is sent on every conversion with seq % 5 == 0
SEQ_MODULO = 256             # seq is uint8, wraps 255 -> 0
THRUST_PCT_MIN, THRUST_PCT_MAX = -100, 100
NMEA_HEADING_TALKER = "HCHDM"  # sdo=n: $HCHDM,<hdg>,M*cs


@functools.cache
def database() -> cantools.database.Database:
    """The project's DBC (written from ICD section 1)."""
    return cantools.database.load_file(str(DBC_PATH))


# ---------------------------------------------------------------- counts and volts

def counts_to_volts(counts, icd: Icd):
    """V = counts * 5.0 / 32768 (ICD section 1)."""
    return np.asarray(counts, dtype=float) * icd.adc_full_scale_v / 32768.0


def volts_to_counts(volts, icd: Icd) -> np.ndarray:
    """Inverse transfer with the ADC's rounding and saturation (int16)."""
    c = np.round(np.asarray(volts, dtype=float) * 32768.0 / icd.adc_full_scale_v)
    return np.clip(c, COUNT_MIN, COUNT_MAX).astype(np.int64)


def at_full_scale(counts) -> np.ndarray:
    """+/-32767 and -32768 are full scale (status bit0)."""
    c = np.asarray(counts)
    return (c >= COUNT_MAX) | (c <= -COUNT_MAX)


# ---------------------------------------------------------------- MotionPak nominal transfer

def gyro_counts_to_rad_s(counts, icd: Icd) -> np.ndarray:
    """Nominal reading: 25 mV per deg/s (before the unit's calibration)."""
    return counts_to_volts(counts, icd) / icd.gyro_v_per_rad_s


def gyro_rad_s_to_counts(rate_rad_s, icd: Icd) -> np.ndarray:
    return volts_to_counts(np.asarray(rate_rad_s) * icd.gyro_v_per_rad_s, icd)


def accel_counts_to_m_s2(counts, icd: Icd) -> np.ndarray:
    """Nominal reading: 1.25 V per g, specific force (reads -1 g on Z at rest level)."""
    return counts_to_volts(counts, icd) / icd.accel_v_per_m_s2


def accel_m_s2_to_counts(f_m_s2, icd: Icd) -> np.ndarray:
    return volts_to_counts(np.asarray(f_m_s2) * icd.accel_v_per_m_s2, icd)


def temperature_counts_to_c(counts, icd: Icd) -> float:
    """V = 0.5 V + 10 mV per deg C."""
    return float((counts_to_volts(counts, icd) - icd.temperature_offset_v) / icd.temperature_v_per_c)


def temperature_c_to_counts(temp_c: float, icd: Icd) -> int:
    return int(volts_to_counts(icd.temperature_offset_v + temp_c * icd.temperature_v_per_c, icd))


def vref_ok(vref_v: float, icd: Icd) -> bool:
    """The reference monitor must read 2.45-2.55 V; outside is a reference fault."""
    return icd.vref_min_v <= vref_v <= icd.vref_max_v


# ---------------------------------------------------------------- depth transducer

def depth_gauge_pressure_pa(pressure_v, excitation_v, icd: Icd):
    """p = 5 bar * (V_p * 5.0 / (2 * V_exc) - 0.5) / 4.0, ratiometric on the excitation.

    The ICD's 5.0 is the nominal excitation: V_p * 5/(2 V_exc) rescales the output to what
    a nominal 5 V excitation would give (ch9 reads the excitation through a 1:2 divider).
    """
    nominal_exc = 2.0 * icd.vref_nominal_v  # 5.0 V
    ratio = np.asarray(pressure_v) * nominal_exc / (icd.depth_excitation_divider * np.asarray(excitation_v))
    return icd.depth_full_scale_pa * (ratio - 0.5) / 4.0


def depth_pressure_volts(pressure_pa, excitation_v, icd: Icd):
    """Inverse of :func:`depth_gauge_pressure_pa`: the output volts for a gauge pressure."""
    ratio = 4.0 * np.asarray(pressure_pa) / icd.depth_full_scale_pa + 0.5
    return ratio * icd.depth_excitation_divider * np.asarray(excitation_v) / (2.0 * icd.vref_nominal_v)


def pressure_to_depth_m(pressure_pa, density_kg_m3: float):
    return np.asarray(pressure_pa) / (density_kg_m3 * G)


# ---------------------------------------------------------------- thrusters

def thrust_from_demand(demand, th: Thrusters) -> np.ndarray:
    """Static thrust model: c in [-1, 1], F = F_fwd c|c| (c >= 0), F_rev c|c| (c < 0)."""
    c = np.clip(np.asarray(demand, dtype=float), -1.0, 1.0)
    return np.where(c >= 0, th.forward_thrust_n, th.reverse_thrust_n) * c * np.abs(c)


def demand_from_thrust(force_n, th: Thrusters) -> np.ndarray:
    """Inverse of the static model (saturating at +/-1)."""
    f = np.asarray(force_n, dtype=float)
    c = np.where(f >= 0, np.sqrt(np.abs(f) / th.forward_thrust_n), -np.sqrt(np.abs(f) / th.reverse_thrust_n))
    return np.clip(c, -1.0, 1.0)


def thruster_geometry(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(positions 5x3, directions 5x3) in {B}."""
    P = np.array([u.position_m for u in cfg.thrusters.unit])
    D = np.array([u.direction for u in cfg.thrusters.unit])
    return P, D


# ---------------------------------------------------------------- TCM2 word

TCM2_FIELDS = "CPRXYZT"  # heading, pitch, roll, Bx, By, Bz, temperature, in word order
TCM2_FIELD_NAMES = {"C": "heading", "P": "pitch", "R": "roll", "X": "bx", "Y": "by", "Z": "bz", "T": "temp"}
TCM2_FIELD_FORMATS = {"C": "{:.1f}", "P": "{:.1f}", "R": "{:.1f}", "X": "{:.2f}", "Y": "{:.2f}", "Z": "{:.2f}",
                      "T": "{:.1f}"}
# E code, digit 3 (last) bits, digit 2 bits, digit 1 bits (ICD section 2).
TCM2_ERROR_BITS = {
    0x001: "magnetic_distortion", 0x002: "inclinometer_out_of_range", 0x004: "magnetometer_out_of_range",
    0x010: "invalid_command", 0x040: "invalid_parameter",
    0x400: "eeprom2_error", 0x800: "eeprom1_error",
}
TCM2_BAUD_S_PER_BYTE = 10.0 / 9600.0  # 8N1: 10 bits a byte


def tcm2_checksum(body: str) -> str:
    """XOR of every byte after '$' and before '*', two upper-case hex digits."""
    x = 0
    for b in body.encode("latin-1"):
        x ^= b
    return f"{x:02X}"


def tcm2_error_flags(code: int) -> list[str]:
    return [name for bit, name in TCM2_ERROR_BITS.items() if code & bit]


def tcm2_format_word(values: dict[str, float], error_code: int = 0) -> str:
    """``$C..P..R..X..Y..Z..T..[E..]*cs`` (without CR LF) from the fields given (letter -> value)."""
    body = "".join(k + TCM2_FIELD_FORMATS[k].format(values[k]) for k in TCM2_FIELDS if k in values)
    if error_code:
        body += f"E{error_code:03X}"
    return f"${body}*{tcm2_checksum(body)}"


def tcm2_format_nmea(heading_deg: float) -> str:
    """sdo=n output: ``$HCHDM,<hdg>,M*cs`` (heading only, NMEA 0183 checksum, no CR LF)."""
    body = f"{NMEA_HEADING_TALKER},{wrap_heading_deg(heading_deg):.1f},M"
    return f"${body}*{tcm2_checksum(body)}"


def wrap_heading_deg(h: float) -> float:
    """0.0 <= h < 360.0 at the module's 0.1 deg resolution."""
    h = round(h % 360.0, 1)
    return 0.0 if h >= 360.0 else h


# ---------------------------------------------------------------- driver-side plausibility
# The transducer's output span (ICD: "ratiometric 0.5-4.5 V"); a reading beyond it by more
# than the margin (after the ratiometric rescale) is out of range, not a depth.
DEPTH_OUTPUT_MIN_V, DEPTH_OUTPUT_MAX_V, DEPTH_OUTPUT_MARGIN_V = 0.5, 4.5, 0.1
DEPTH_SLOTS_PER_WRAP = len(range(0, SEQ_MODULO, DEPTH_EVERY_SEQ))  # 52 DEPTH frames per seq wrap

# ---------------------------------------------------------------- TCM2 commands (ICD section 2)
TCM2_CMD_END = "\r"                       # every command ends with CR
TCM2_REPLY_OK = ":"                       # success; ":<param>=<value>" to a query
TCM2_ERR_INVALID_COMMAND = 0x010          # E code digit 2 bit0
TCM2_ERR_INVALID_PARAMETER = 0x040        # E code digit 2 bit2
TCM2_ERR_MAGNETIC_DISTORTION = 0x001      # E code digit 3 bit0, the one ed=d (alarm off) clears
TCM2_FIELD_COMMANDS = {"C": "ec", "P": "ep", "R": "er", "X": "ex", "Y": "ey", "Z": "ez", "T": "et"}
TCM2_CLOCK_MIN_HZ, TCM2_CLOCK_MAX_HZ = 1, 30  # clock=N accepted range (emulator; the ICD sets 10)


def tcm2_error_reply(code: int) -> str:
    """``:E<err>`` reply to a bad command (three hex digits)."""
    return f":E{code:03X}"


def tcm2_startup_commands(rate_hz: float) -> list[str]:
    """The ICD's start-up sequence: h, the field enables, ed=e, sdo=t, clock=<rate>, go."""
    return (["h"] + [f"{TCM2_FIELD_COMMANDS[k]}=e" for k in TCM2_FIELDS]
            + ["ed=e", "sdo=t", f"clock={int(round(rate_hz))}", "go"])
