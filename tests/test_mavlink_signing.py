"""MAVLink 2 signing on and off: what is signed, what is refused and counted."""
from __future__ import annotations

import socket
import time

import pytest

from conftest import free_port
from gateway.contract.config import load_config
from gateway.services.mavlink import mavlink as mav
from tools.ground_station import BridgeHarness, GroundStation

UDP = socket.SOCK_DGRAM
KEY = bytes(range(100, 132))
R = mav.MAV_PARAM_TYPE_REAL32


@pytest.fixture(scope="module")
def signed(tmp_path_factory):
    d = tmp_path_factory.mktemp("signed")
    (d / "gcs.key").write_text(KEY.hex() + "\n")
    (d / "gcs.key").chmod(0o600)
    port = free_port(UDP)
    h = BridgeHarness(load_config(), endpoints=[f"udpin:127.0.0.1:{port}"], workdir=d, zenoh_port=free_port(),
                      signing_key_file=str(d / "gcs.key"))
    h.udp = port
    yield h
    h.close()


def test_signed_gcs_changes_things_and_everything_sent_is_signed(signed):
    g = GroundStation(f"udpout:127.0.0.1:{signed.udp}", key=KEY)
    try:
        hb = g.wait("HEARTBEAT", 3.0, cond=lambda m: m.get_srcSystem() == 1)
        assert hb.get_header().incompat_flags & mav.MAVLINK_IFLAG_SIGNED and hb._signed  # verified by the GCS
        assert g.set_param("KMB_DPT_NSE", 0.02, R).param_value == pytest.approx(0.02)
        assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HOME_POSITION, 1e6).result == \
            mav.MAV_RESULT_ACCEPTED
        assert signed.bridge.cfg.sensors.depth.noise_m == 0.02
    finally:
        g.close()


def test_unsigned_and_wrongly_signed_are_refused_and_counted(signed):
    before = dict(signed.bridge.security.refused)
    value = signed.bridge.cfg.sensors.depth.noise_m
    for key, why in ((None, "unsigned"), (bytes(32), "bad_signature")):
        g = GroundStation(f"udpout:127.0.0.1:{signed.udp}", key=key, verify=False)
        try:
            assert g.wait("ATTITUDE", 3.0) is not None                # telemetry still flows
            assert len(g.params()) == signed.bridge.params.count      # read-only requests answered
            assert g.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == \
                mav.MAV_RESULT_ACCEPTED
            assert g.set_param("KMB_DPT_NSE", 0.5, R).param_value == pytest.approx(value)   # refused
            assert g.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 1e5).result == \
                mav.MAV_RESULT_DENIED
            g.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_ALL, 50, 1)
            g.mav.mission_clear_all_send(1, 1, 0)
            assert g.wait("MISSION_ACK").type == mav.MAV_MISSION_DENIED
        finally:
            g.close()
        assert signed.bridge.security.refused[why] - before.get(why, 0) == 4, why
    assert signed.bridge.cfg.sensors.depth.noise_m == value
    assert signed.bridge.sched.interval_s(mav.MAVLINK_MSG_ID_ATTITUDE) == pytest.approx(0.1)


def test_a_replayed_signed_packet_is_refused_even_from_another_address(signed):
    enc = mav.MAVLink(None, 255, 190)
    enc.signing.secret_key = KEY
    enc.signing.sign_outgoing = True
    enc.signing.timestamp = int((time.time() - 1420070400) * 1e5) + 10_000_000
    packet = mav.MAVLink_param_set_message(1, 1, b"KMB_DPT_LATENCY", 0.002, R).pack(enc)
    before = signed.bridge.security.refused["bad_signature"]
    for _ in range(2):
        with socket.socket(socket.AF_INET, UDP) as s:               # a fresh source port each time
            s.sendto(packet, ("127.0.0.1", signed.udp))
            time.sleep(0.2)
    assert signed.bridge.cfg.sensors.depth.latency_s == pytest.approx(0.002)   # the first one acted
    assert signed.bridge.security.refused["bad_signature"] == before + 1       # the replay did not
    # A forgery with a time stamp far ahead must not lock the real GCS out of its own stream.
    forger = mav.MAVLink(None, 255, 190)
    forger.signing.secret_key = bytes(32)
    forger.signing.sign_outgoing = True
    forger.signing.timestamp = enc.signing.timestamp + 10**9
    forged = mav.MAVLink_param_set_message(1, 1, b"KMB_DPT_LATENCY", 0.009, R).pack(forger)
    genuine = mav.MAVLink_param_set_message(1, 1, b"KMB_DPT_LATENCY", 0.003, R).pack(enc)
    with socket.socket(socket.AF_INET, UDP) as s:
        for p in (forged, genuine):
            s.sendto(p, ("127.0.0.1", signed.udp))
            time.sleep(0.2)
    assert signed.bridge.cfg.sensors.depth.latency_s == pytest.approx(0.003)


def test_signing_off_nothing_is_signed(tmp_path):
    port = free_port(UDP)
    with BridgeHarness(load_config(), endpoints=[f"udpin:127.0.0.1:{port}"], workdir=tmp_path,
                       zenoh_port=free_port()) as h:
        g = GroundStation(f"udpout:127.0.0.1:{port}")
        try:
            hb = g.wait("HEARTBEAT", 3.0, cond=lambda m: m.get_srcSystem() == 1)
            assert hb.get_header().incompat_flags & mav.MAVLINK_IFLAG_SIGNED == 0
            assert g.set_param("KMB_DPT_NSE", 0.03, R).param_value == pytest.approx(0.03)
        finally:
            g.close()
        assert not h.bridge.security.signing and not h.bridge.security.refused
