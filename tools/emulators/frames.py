"""ICD encoders: one ADC1 conversion -> its CAN frames, the motion controller's THRUST_CMD,
the ADC1 heartbeat, and one TCM2 reading -> its output word. The frame layout comes from the
DBC through cantools (gateway.contract.icd.database()), the TCM2 word from gateway.contract.icd; nothing here
knows a byte offset.

Timestamps of the returned ``can.Message`` are *receive* times: the conversion's sample time
plus the conversion-to-bus latency, then one frame slot apart (a 64-bit-payload frame is
about 0.25 ms at 500 kbit/s), in the ICD's order GYRO, ACCEL, AUX (, DEPTH).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import can
import numpy as np

from gateway.contract import icd

FRAME_SPACING_S = 0.25e-3  # one classic frame with 8 data bytes on a 500 kbit/s bus (~125 bits + stuffing)
CHANNEL = "can0"

_MP_SIGNALS = {
    icd.MP_GYRO: ("MP_GYRO", ("gyro_x", "gyro_y", "gyro_z")),
    icd.MP_ACCEL: ("MP_ACCEL", ("accel_x", "accel_y", "accel_z")),
    icd.MP_AUX: ("MP_AUX", ("temperature", "vref")),
    icd.DEPTH: ("DEPTH", ("pressure", "excitation")),
}


@dataclass
class AdcConversion:
    """One simultaneous conversion of ADC1's ten channels (order: gateway.contract.icd.ADC_CHANNELS)."""
    t_s: float                  # sample time (s)
    seq: int                    # 0..255
    counts: np.ndarray          # 10 int16 counts
    first: bool = False         # first conversion after the node started (status bit2)
    ref_fault: bool = False     # reference out of range: the conversion is invalid (status bit1)

    def __post_init__(self):
        self.counts = np.asarray(self.counts, dtype=np.int64)
        if self.counts.shape != (len(icd.ADC_CHANNELS),):
            raise ValueError(f"AdcConversion needs {len(icd.ADC_CHANNELS)} counts, got {self.counts.shape}")
        if not 0 <= self.seq < icd.SEQ_MODULO:
            raise ValueError(f"seq must be 0..255, got {self.seq}")


def frame_status(counts: np.ndarray, frame_id: int, first: bool, ref_fault: bool,
                 full_scale: np.ndarray | None = None) -> int:
    """ICD status byte of one frame: bit0 a channel *of this frame* at full scale."""
    fs = icd.at_full_scale(counts) if full_scale is None else full_scale
    status = 0
    if any(fs[c] for c in icd.ADC_FRAME_CHANNELS[frame_id]):
        status |= icd.STATUS_CLIPPED
    if ref_fault:
        status |= icd.STATUS_REF_FAULT
    if first:
        status |= icd.STATUS_FIRST
    return status


def _message(t_s: float, frame_id: int, data: bytes) -> can.Message:
    return can.Message(timestamp=t_s, arbitration_id=frame_id, is_extended_id=False, data=data,
                       channel=CHANNEL)


def frame_ids(seq: int) -> tuple[int, ...]:
    """The frames a conversion with this seq produces, in bus order."""
    ids = (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX)
    return ids + (icd.DEPTH,) if seq % icd.DEPTH_EVERY_SEQ == 0 else ids


def encode_conversion(conv: AdcConversion, latency_s: float, spacing_s: float = FRAME_SPACING_S
                      ) -> list[can.Message]:
    """MP_GYRO, MP_ACCEL, MP_AUX (and DEPTH when seq % 5 == 0), receive-timestamped."""
    counts = np.clip(conv.counts, icd.COUNT_MIN, icd.COUNT_MAX)
    full_scale = icd.at_full_scale(counts)
    c = counts.tolist()
    out = []
    for k, frame_id in enumerate(frame_ids(conv.seq)):
        name, signals = _MP_SIGNALS[frame_id]
        values = {s: c[ch] for s, ch in zip(signals, icd.ADC_FRAME_CHANNELS[frame_id])}
        if frame_id in (icd.MP_AUX, icd.DEPTH):
            values["spare"] = 0
        values["seq"] = conv.seq
        values["status"] = frame_status(counts, frame_id, conv.first, conv.ref_fault, full_scale)
        # Every value is in its signal's range by construction (clipped int16, uint8 seq, 3 status bits).
        data = _dbc_message(name).encode(values, scaling=False, strict=False)
        out.append(_message(conv.t_s + latency_s + k * spacing_s, frame_id, data))
    return out


@functools.cache
def _dbc_message(name: str):
    return icd.database().get_message_by_name(name)


def encode_thrust(t_s: float, seq: int, demand_pct, enabled: bool = True, estop: bool = False,
                  allow_invalid: bool = False) -> can.Message:
    """THRUST_CMD: t1..t5 int8 percent, seq, flags (bit0 enabled, bit1 e-stop).

    Demands are rounded to whole percent. Outside -100..100 is invalid on the wire: refused
    unless ``allow_invalid`` (fault injection), then saturated to int8.
    """
    pct = [int(round(float(d))) for d in demand_pct]
    if len(pct) != 5:
        raise ValueError(f"THRUST_CMD carries 5 demands, got {len(pct)}")
    if not allow_invalid and any(not icd.THRUST_PCT_MIN <= p <= icd.THRUST_PCT_MAX for p in pct):
        raise ValueError(f"thrust demand outside -100..100 %: {pct}")
    pct = [min(127, max(-128, p)) for p in pct]
    flags = (icd.FLAG_ENABLED if enabled else 0) | (icd.FLAG_ESTOP if estop else 0)
    values = {f"t{i + 1}": p for i, p in enumerate(pct)}
    values.update(seq=seq % icd.SEQ_MODULO, flags=flags)
    data = icd.database().get_message_by_name("THRUST_CMD").encode(values, scaling=False, strict=not allow_invalid)
    return _message(t_s, icd.THRUST_CMD, data)


def encode_heartbeat(t_s: float, nmt: int = icd.NMT_OPERATIONAL) -> can.Message:
    """ADC1_HEARTBEAT, DLC 1: 0x05 operational, 0x7F pre-operational, 0x00 boot-up."""
    data = icd.database().get_message_by_name("ADC1_HEARTBEAT").encode({"nmt_state": nmt}, scaling=False)
    return _message(t_s, icd.ADC1_HEARTBEAT, data)


# ------------------------------------------------------------------------ TCM2

@dataclass
class Tcm2Reading:
    """What the module measured at ``t_s`` (its sample time), in its own conventions."""
    t_s: float
    heading_deg: float          # magnetic, 0..359.9
    pitch_deg: float            # bow up positive
    roll_deg: float             # starboard down positive
    field_ut: np.ndarray = field(default_factory=lambda: np.zeros(3))  # module axes
    temperature_c: float = 20.0
    error_code: int = 0         # E<err>, 0 = none


def _q(v: float, res: float) -> float:
    """Round to the module's resolution, never printing -0.0."""
    r = round(round(v / res) * res, 6)
    return r + 0.0


def tcm2_line(reading: Tcm2Reading, fields: str = icd.TCM2_FIELDS, sdo: str = "t") -> str:
    """The output word (no CR LF): ``$C..P..R..X..Y..Z..T..[E..]*cs``, or NMEA ``$HCHDM`` for sdo=n.

    ``fields`` holds the enabled field letters; a disabled field is left out of the word.
    """
    if sdo == "n":
        return icd.tcm2_format_nmea(reading.heading_deg)
    if sdo != "t":
        raise ValueError(f"sdo must be 't' or 'n', got {sdo!r}")
    bx, by, bz = (float(b) for b in reading.field_ut)
    values = {"C": icd.wrap_heading_deg(reading.heading_deg), "P": _q(reading.pitch_deg, 0.1),
              "R": _q(reading.roll_deg, 0.1), "X": _q(bx, 0.01), "Y": _q(by, 0.01), "Z": _q(bz, 0.01),
              "T": _q(reading.temperature_c, 0.1)}
    unknown = set(fields) - set(icd.TCM2_FIELDS)
    if unknown:
        raise ValueError(f"unknown TCM2 field letters {sorted(unknown)}")
    return icd.tcm2_format_word({k: v for k, v in values.items() if k in fields}, reading.error_code)


def tcm2_wire_time_s(line: str) -> float:
    """Time the word (plus CR LF) takes at 9600 baud 8N1."""
    return (len(line) + 2) * icd.TCM2_BAUD_S_PER_BYTE


def tcm2_end_of_line_s(reading: Tcm2Reading, line: str) -> float:
    """Receive time of the word's last byte: sample time + (len(word)+2)*10/9600 s."""
    return reading.t_s + tcm2_wire_time_s(line)


