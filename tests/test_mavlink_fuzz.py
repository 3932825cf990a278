"""Bad input: random and mutated MAVLink never crashes the bridge or changes its parameters."""
from __future__ import annotations

import dataclasses
import math
import socket
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import free_port
from gateway.contract.config import load_config
from gateway.services.mavlink import mavlink as mav
from gateway.services.mavlink.bridge import Bridge
from tools.ground_station import BridgeHarness, GroundStation
from gateway.services.mavlink.params import DEFS, INT_LIMITS, Params, get_key, key_range

UDP = socket.SOCK_DGRAM
MESSAGE_CLASSES = sorted({c for c in mav.mavlink_map.values()}, key=lambda c: c.id)


def random_message(rng: np.random.Generator):
    """Any message of the dialect with random field values (NaN and inf included)."""
    cls = MESSAGE_CLASSES[rng.integers(len(MESSAGE_CLASSES))]
    args = []
    for ftype, n in zip(cls.fieldtypes, cls.array_lengths):
        count = max(1, n)
        if ftype == "char":
            args.append(bytes(rng.integers(0, 256, count, dtype=np.uint8)))
            continue
        if ftype in ("float", "double"):
            vals = [float(rng.choice([np.nan, np.inf, -np.inf, 0.0, rng.normal() * 10 ** rng.integers(-3, 12)]))
                    for _ in range(count)]
        else:
            bits = int("".join(c for c in ftype if c.isdigit()) or 8)
            lo, hi = (0, 2 ** bits - 1) if ftype.startswith("u") else (-2 ** (bits - 1), 2 ** (bits - 1) - 1)
            vals = [int(rng.integers(lo, hi, endpoint=True, dtype=np.int64)) if bits < 64 else 0 for _ in range(count)]
        args.append(vals if n else vals[0])
    return cls(*args)


def snapshot(cfg) -> dict[str, float]:
    return {d.key: get_key(cfg, d.key) for d in DEFS if d.fn is None}


def test_seeded_fuzz_over_udp(tmp_path):
    port = free_port(UDP)
    with BridgeHarness(load_config(), endpoints=[f"udpin:127.0.0.1:{port}"], workdir=tmp_path,
                       zenoh_port=free_port(), state_rate_hz=50.0) as h:
        before = snapshot(h.bridge.cfg)
        rng = np.random.default_rng(20240605)
        stranger = mav.MAVLink(None, srcSystem=42, srcComponent=1)   # not a configured GCS
        gcs_enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        valid = [mav.MAVLink_param_set_message(1, 1, b"KMB_EST_GATE_P", 0.95, mav.MAV_PARAM_TYPE_REAL32),
                 mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
                 mav.MAVLink_param_request_list_message(1, 1)]
        kinds = {"random": 0, "mutated": 0, "stranger": 0}
        with socket.socket(socket.AF_INET, UDP) as s:
            for i in range(3000):
                r = rng.random()
                if r < 0.3:
                    data = bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8))
                    kinds["random"] += 1
                elif r < 0.7:
                    # a GCS packet with bits flipped, bytes dropped or spliced: the CRC must catch it
                    buf = bytearray(valid[int(rng.integers(len(valid)))].pack(gcs_enc))
                    for _ in range(int(rng.integers(1, 4))):
                        op = rng.integers(3)
                        j = int(rng.integers(1, len(buf)))   # keep the start marker: parse the rest
                        if op == 0:
                            buf[j] ^= 1 << int(rng.integers(8))
                        elif op == 1:
                            del buf[j:j + int(rng.integers(1, 8))]
                        else:
                            buf[j:j] = bytes(rng.integers(0, 256, int(rng.integers(1, 8)), dtype=np.uint8))
                    data = bytes(buf)
                    kinds["mutated"] += 1
                else:
                    # well-formed packets of any type with any values, from a non-GCS system
                    try:
                        data = random_message(rng).pack(stranger)
                    except Exception:  # noqa: BLE001 - a value pymavlink cannot pack: skip
                        continue
                    kinds["stranger"] += 1
                s.sendto(data, ("127.0.0.1", port))
                if i % 50 == 0:
                    time.sleep(0.005)     # let the bridge keep up (UDP drops are not the point)
        time.sleep(0.5)
        assert h.thread.is_alive()
        assert snapshot(h.bridge.cfg) == before
        assert h.bridge.counts["bad_data"] > 500 and h.bridge.counts["handler_error"] == 0
        g = GroundStation(f"udpout:127.0.0.1:{port}")
        try:
            assert g.wait("ATTITUDE", 3.0) is not None
            assert g.read_param("KMB_EST_GATE_P").param_value == pytest.approx(before["estimator.gate_probability"])
            assert g.command(mav.MAV_CMD_REQUEST_MESSAGE, 148).result == mav.MAV_RESULT_ACCEPTED
        finally:
            g.close()
        assert min(kinds.values()) > 500


class _Link:
    endpoint = "fake"

    def __init__(self):
        self.out = 0

    def write(self, data, peer=None):
        self.out += 1

    def read(self, obj):
        return [("peer", obj)]


@pytest.fixture(scope="module")
def bridge(tmp_path_factory):
    cfg = load_config()
    cfg = cfg.replace(mavlink=dataclasses.replace(
        cfg.mavlink, endpoints=(), params_file=str(tmp_path_factory.mktemp("fz") / "p.toml")))
    b = Bridge(cfg)
    b.links = [_Link()]
    return b


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.binary(min_size=0, max_size=300), min_size=1, max_size=5))
def test_any_bytes_through_the_parser_and_handlers(bridge, chunks):
    before = snapshot(bridge.cfg)
    for c in chunks:
        bridge._read(bridge.links[0], c)
    assert snapshot(bridge.cfg) == before
    assert bridge.counts["handler_error"] == 0


@settings(max_examples=300, deadline=None)
@given(name=st.one_of(st.sampled_from([d.name for d in DEFS]), st.text(max_size=20)),
       value=st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.integers(-2**40, 2**40)),
       ptype=st.integers(0, 12))
def test_param_set_either_refused_unchanged_or_valid(name, value, ptype):
    cfg = load_config()
    cfg = cfg.replace(mavlink=dataclasses.replace(cfg.mavlink, params_file=""))
    p = Params(cfg)
    before = snapshot(p.cfg)
    idx, why = p.set(name, float(value), ptype, source="hypothesis")
    if why:
        assert snapshot(p.cfg) == before
        return
    d = DEFS[idx]
    v = get_key(p.cfg, d.key)
    lo, hi, _ = key_range(d.key)
    assert math.isfinite(v) and lo <= v <= hi and not d.readonly     # any param_type: cast
    if d.ptype in INT_LIMITS:
        assert float(value) == round(float(value))
    assert {k: x for k, x in snapshot(p.cfg).items() if k != d.key} == {k: x for k, x in before.items() if k != d.key}
