"""Property-based (hypothesis): random, truncated and mutated input never crashes the TCM2
parser or the CAN decoder, and never comes out as a wrong value marked valid."""
from __future__ import annotations

import math

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import drivers_synth as syn
from gateway.contract import icd
from drivers.can_decoder import CanDecoder
from drivers.tcm2 import Tcm2Parser
from gateway.contract.config import load_config
from gateway.contract.schema import DepthSample, MotionPakSample, ThrustSample
from tools.emulators.frames import AdcConversion, Tcm2Reading, encode_conversion, tcm2_line

CFG = load_config()
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

readings = st.builds(
    lambda h, p, r, b, t, e: Tcm2Reading(0.0, h, p, r, np.array(b), t, e),
    st.floats(0, 359.9), st.floats(-49.9, 49.9), st.floats(-49.9, 49.9),
    st.lists(st.floats(-99, 99), min_size=3, max_size=3), st.floats(-20, 60),
    st.sampled_from([0, 0x001, 0x002, 0x004, 0x010]))
fields = st.sets(st.sampled_from(list(icd.TCM2_FIELDS)), min_size=1).map(
    lambda s: "".join(k for k in icd.TCM2_FIELDS if k in s))


def _word_values(line: str) -> dict:
    """Reference parse of a well-formed word (independent of the parser): letter -> float."""
    body = line[1:line.index("*")]
    out, i = {}, 0
    while i < len(body):
        k = body[i]
        j = i + 1
        while j < len(body) and body[j] not in icd.TCM2_FIELDS + "E":
            j += 1
        out[k] = body[i + 1:j]
        i = j
    return {k: (int(v, 16) if k == "E" else float(v)) for k, v in out.items()}


def _check_sample(s, line):
    """Whatever is valid equals what the (checksum-correct) line says."""
    body, cs = line[1:line.index("*")], line[line.index("*") + 1:]
    assert icd.tcm2_checksum(body) == cs
    v = _word_values(line)
    if s.heading_valid:
        assert s.heading_mag_rad == math.radians(v["C"]) and not (v.get("E", 0) & 0xC07)
    if s.tilt_valid:
        assert (s.pitch_rad, s.roll_rad) == (math.radians(v["P"]), math.radians(v["R"])) and not (v.get("E", 0) & 0xC02)
        assert abs(s.pitch_rad) <= math.radians(CFG.sensors.tcm2.tilt_range_deg)
    if s.field_valid:
        assert s.field_body_ut == [v["X"], v["Y"], v["Z"]] and not (v.get("E", 0) & 0xC04)


@SETTINGS
@given(readings, fields)
def test_tcm2_valid_words_decode_exactly(r, f):
    line = tcm2_line(r, fields=f)
    s = Tcm2Parser(CFG).feed(1.0, line)
    assert s is not None
    _check_sample(s, line)


@SETTINGS
@given(readings, st.data())
def test_tcm2_single_byte_mutation_never_passes(r, data):
    line = tcm2_line(r)
    i = data.draw(st.integers(0, len(line) - 1))
    b = data.draw(st.integers(0, 255).filter(lambda b: b != ord(line[i])))
    bad = line[:i] + chr(b) + line[i + 1:]
    p = Tcm2Parser(CFG)
    s = p.feed(1.0, bad)
    # XOR detects every single-byte change of the body; a changed '$', '*' or digit of the
    # checksum breaks the framing or the match. Only a CR/LF at the very end is stripped.
    if s is not None:
        assert bad.rstrip("\r\n") == line
    # Exactly one outcome: a sample, a reject by reason, or (a leading ':') a reply.
    assert sum(p.counters.rejects.values()) + p.counters.counts["replies"] + (s is not None) == 1


@SETTINGS
@given(readings, st.data())
def test_tcm2_truncated_and_random(r, data):
    line = tcm2_line(r)
    cut = data.draw(st.integers(0, len(line) - 1))
    p = Tcm2Parser(CFG)
    assert p.feed(1.0, line[:cut]) is None
    junk = data.draw(st.text(alphabet=st.characters(min_codepoint=0, max_codepoint=255), max_size=80))
    s = p.feed(data.draw(st.floats(allow_nan=True, allow_infinity=True)), junk)
    if s is not None:
        _check_sample(s, junk.rstrip("\r\n"))
        assert math.isfinite(s.t_s)
        s.to_bytes()  # serialisable (no NaN)


# ------------------------------------------------------------------------------- CAN

def _reference(msg) -> dict:
    """The ICD decoding of a frame's bytes (little-endian, as the DBC says), by id."""
    d = bytes(msg.data)
    i16 = lambda k: int.from_bytes(d[k:k + 2], "little", signed=True)  # noqa: E731
    return {"g": [i16(0), i16(2), i16(4)], "seq": d[6], "status": d[7]}


frames = st.builds(
    lambda fid, data, t, ext: can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=ext),
    st.sampled_from([icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX, icd.DEPTH, icd.THRUST_CMD, icd.ADC1_HEARTBEAT, 0x123]),
    st.binary(min_size=0, max_size=8), st.floats(1e9, 1e9 + 100), st.booleans())


@SETTINGS
@given(st.lists(frames, max_size=60))
def test_can_random_frames_never_crash_and_stay_consistent(msgs):
    dec = CanDecoder(CFG)
    out = []
    for m in sorted(msgs, key=lambda m: m.timestamp):
        out += dec.feed(m)
    out += dec.flush()
    for s in out:
        s.to_bytes()
        if isinstance(s, ThrustSample):
            assert all(-100 <= d <= 100 for d in s.demand_pct)
            if not s.enabled or s.emergency_stop:
                assert s.force_n == [0.0] * 5
        if isinstance(s, MotionPakSample) and s.valid:
            assert s.vref_v is None or CFG.icd.vref_min_v <= s.vref_v <= CFG.icd.vref_max_v
        if isinstance(s, DepthSample) and s.valid:
            assert not s.clipped and s.excitation_v > 0
    assert dec.counters.counts["frames"] == len(msgs)


@SETTINGS
@given(st.integers(0, 255), st.data())
def test_can_mutated_conversions_never_publish_wrong_values_as_valid(seq0, data):
    """Real conversions, then frames dropped, duplicated, swapped, truncated or bit-flipped:
    every published MotionPak value equals the ICD decoding of a frame that carried it, and
    a conversion is valid only if its frames say no fault."""
    convs = [AdcConversion(syn.T0 + k * 0.01, (seq0 + k) % 256, syn.conversion_counts(CFG, k * 0.01))
             for k in range(12)]
    msgs = [m for c in convs for m in encode_conversion(c, 0.0008)]
    n_mut = data.draw(st.integers(0, 8))
    for _ in range(n_mut):
        i = data.draw(st.integers(0, len(msgs) - 1))
        op = data.draw(st.sampled_from(["drop", "dup", "swap", "truncate", "flip"]))
        m = msgs[i]
        if op == "drop":
            msgs.pop(i)
        elif op == "dup":
            msgs.insert(i, can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, data=bytes(m.data),
                                       is_extended_id=False))
        elif op == "swap" and i + 1 < len(msgs):
            msgs[i], msgs[i + 1] = msgs[i + 1], msgs[i]
        elif op == "truncate":
            m.data = bytearray(bytes(m.data)[:data.draw(st.integers(0, 7))])
            m.dlc = len(m.data)
        elif op == "flip" and len(m.data):
            j, bit = data.draw(st.integers(0, len(m.data) - 1)), data.draw(st.integers(0, 7))
            m.data = bytearray(m.data)
            m.data[j] ^= 1 << bit
        if not msgs:
            return
    delivered = {}
    for m in msgs:
        if m.arbitration_id == icd.MP_GYRO and len(m.data) == 8:
            ref = _reference(m)
            delivered.setdefault(ref["seq"], []).append(ref)
    dec = CanDecoder(CFG)
    out = [s for m in msgs for s in dec.feed(m)] + dec.flush()
    lsb = 5.0 / 32768 / CFG.icd.gyro_v_per_rad_s
    for s in out:
        if isinstance(s, MotionPakSample) and s.rate_body_rad_s is not None:
            counts = [round(v / lsb) for v in s.rate_body_rad_s]
            cands = delivered.get(s.seq, [])
            assert any(c["g"] == counts for c in cands), (s.seq, counts, cands)
            if s.valid:
                assert any(c["g"] == counts and not c["status"] & icd.STATUS_REF_FAULT for c in cands)
    # Counts add up: every frame is accounted for.
    assert dec.counters.counts["frames"] == len(msgs)
