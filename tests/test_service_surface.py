"""Surface tools against small publishers: `kambara echo` prints decoded messages,
`kambara status` shows driver rates and counters, estimator, supervisor and GCS links."""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import free_port
from gateway.contract.config import load_config
from gateway.contract.bus import Bus
from gateway.contract.service_kinds import GcsLink
from gateway.contract.schema import DriverHealth, EstimatorHealth, MotionPakSample
from gateway.contract.service_kinds import ServiceEvent, ServiceHealth
from gateway.services.surface import StatusModel

REPO = Path(__file__).resolve().parents[1]
P = "kambara/kambara"


def _mp(i: int) -> MotionPakSample:
    return MotionPakSample(t_s=500.0 + 0.02 * i, seq=i % 256, rate_body_rad_s=[0.01, -0.02, 0.03 * (i % 7)],
                           specific_force_body_m_s2=[0.0, 0.0, -9.81], temperature_c=22.0, vref_v=2.5,
                           gyro_clipped=[False] * 3, accel_clipped=[False] * 3, valid=True, partial=False)


def _health(i: int, name: str = "can", published_per_s: int = 100) -> DriverHealth:
    return DriverHealth(t_s=1000.0 + i, driver=name, connected=True, frames_seen=3 * published_per_s * i,
                        published=published_per_s * i, gaps=2, rejects={"late_frame": 4, "bad_dlc": 0})


def test_status_model_shows_every_part():
    m = StatusModel(P)
    for i in range(3):
        m.on_sample(f"{P}/health/can", _health(i), now=10.0 + i)
    m.on_sample(f"{P}/health/mavlink", DriverHealth(
        t_s=1002.0, driver="mavlink", connected=True, frames_seen=50, published=900, gaps=0, rejects={},
        extra={"gcs": 1, "load_pct": 3.5, "links": {"udpout:127.0.0.1:14550": {
            "peers": 1, "rx_bytes": 1200, "tx_bytes": 80000, "tx_dropped": 0, "errors": 0}}}), now=12.0)
    m.on_sample(f"{P}/mavlink/links", GcsLink(t_s=1001.0, endpoint="udpout:127.0.0.1:14550", peer="127.0.0.1:14550",
                                              system_id=255, component_id=190, connected=True,
                                              event="connected", gcs_connected=1), now=11.0)
    m.on_sample(f"{P}/estimator/health", EstimatorHealth(
        t_s=1002.0, mode="model", test_ratios={"depth": 0.42, "tcm2": 1.7}, fused={"depth": 40, "tcm2": 20},
        rejected={"tcm2": 3}, late_dropped=1, resets=0, sensors_ok={"depth": True, "tcm2": False}), now=12.0)
    m.on_sample(f"{P}/service/health", ServiceHealth(t_s=1002.0, uptime_s=12.0, sim=True, components={
        "can": {"state": "running", "pid": 4242, "restarts": 2, "up_s": 3.5, "last_exit": -9}}), now=12.0)
    m.on_sample(f"{P}/service/event", ServiceEvent(t_s=1001.5, severity=3, component="can", event="exited",
                                                   text="can died (signal 9), retry 0.5s", exit_code=-9), now=11.5)
    for i in range(101):
        m.on_sample(f"{P}/sensors/motionpak", _mp(i), now=11.0 + 0.01 * i)
    m.on_alive(f"{P}/alive/can", True)
    m.on_alive(f"{P}/alive/tcm2", True)
    m.on_alive(f"{P}/alive/tcm2", False)
    text = m.render(now=12.0)
    can_line = next(l for l in text.splitlines() if l.strip().startswith("can ") and "samples/s" in l)
    assert "100.0 samples/s" in can_line and "frames 600" in can_line and "gaps 2" in can_line
    assert "late_frame=4" in can_line and "bad_dlc" not in can_line           # zero counters hidden
    assert "sensors/motionpak 100.0" in text
    assert re.search(r"sensors  depth ok  tcm2 LOST  compass ok\n", text)
    assert re.search(r"\n  tcm2\s+1.70\s+20\s+3\n", text)
    assert "mode model" in text and "late dropped 1" in text
    assert re.search(r"can\s+running\s+4242\s+2\s+3.5\s+signal 9", text)
    assert "1 GCS connected" in text and "tx 80000 B" in text and "connected (1 connected)" in text
    assert "[3] can died (signal 9), retry 0.5s" in text
    assert "alive: can\n" in text


def test_status_says_only_what_a_pilot_can_act_on():
    # The estimator's own keys with every sensor up: update kinds (magnetometer, inclinometer,
    # velocity_prior, ...) are counters, not lost sensors; no ratio yet is "-", not "nan"; a
    # component that never exited has no "last exit None".
    from ekf.estimator import SENSORS
    m = StatusModel(P)
    m.on_sample(f"{P}/estimator/health", EstimatorHealth(
        t_s=1.0, mode="kinematic", test_ratios={"imu": 0.3, "magnetometer": 0.8},
        fused={k: 5 for k in SENSORS}, rejected={}, late_dropped=0, resets=0,
        sensors_ok={"imu": True, "depth": True, "tcm2": True, "thrust": False}), now=1.0)
    m.on_sample(f"{P}/service/health", ServiceHealth(t_s=1.0, uptime_s=1.0, sim=True, components={
        "bridge": {"state": "running", "pid": 7, "restarts": 0, "up_s": 1.0, "last_exit": None}}), now=1.0)
    m.on_alive(f"{P}/alive/bridge", True)
    text = m.render(now=1.0)
    assert "LOST" not in text and "nan" not in text and "None" not in text
    assert "thrust none (kinematic)" in text
    assert re.search(r"\n  velocity_prior\s+-\s+5\s+0\n", text)
    assert re.search(r"\n  magnetometer\s+0.80\s+5\s+0\n", text)


def test_the_bridge_is_announced_once():
    import dataclasses

    from gateway.contract.config import load_config
    from gateway.services.mavlink.bridge import Bridge
    ep = f"tcp/127.0.0.1:{free_port()}"
    c = load_config()
    c = c.replace(mavlink=dataclasses.replace(c.mavlink, endpoints=(), params_file=""))
    vehicle = Bus.open(c.zenoh, listen=[ep])
    surface = Bus.open(c.zenoh, connect=[ep])
    try:
        b = Bridge(c, vehicle).open()
        try:
            names: set[str] = set()
            deadline = time.monotonic() + 5.0
            while not names and time.monotonic() < deadline:
                replies = surface.session.liveliness().get(f"{surface.prefix}/alive/**", timeout=1.0)
                names = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
            assert names == {"bridge"}           # the supervisor's component name: one entry
        finally:
            b.close()
    finally:
        surface.close()
        vehicle.close()


@pytest.fixture
def publisher(cfg):
    """A peer listening on a free port, publishing MotionPak at 50 Hz and health/can at 2 Hz."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus.open(cfg.zenoh, listen=[ep])
    token = bus.liveliness_token("can")
    stop = threading.Event()
    sent: list[MotionPakSample] = []

    def loop():
        i = 0
        while not stop.wait(0.02):
            m = _mp(i)
            bus.publish(m)
            sent.append(m)
            if i % 25 == 0:
                bus.publish(_health(i // 25, published_per_s=50), name="can")
            i += 1

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    yield ep, sent
    stop.set()
    t.join()
    token.undeclare()
    bus.close()


def _kambara(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "gateway.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def test_echo_prints_decoded_messages(publisher):
    ep, sent = publisher
    r = _kambara("echo", "sensors/*", "--connect", ep, "--count", "20")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 20 and all(l.startswith("sensors/motionpak {") for l in lines)
    got = [MotionPakSample.from_dict(json.loads(l.split(" ", 1)[1])) for l in lines]
    by_t = {m.t_s: m for m in sent}
    assert all(by_t[g.t_s] == g for g in got)                           # decoded, field for field
    r = _kambara("echo", "health/can", "--connect", ep, "--count", "1", "--raw")
    assert r.returncode == 0 and json.loads(r.stdout.split(" ", 1)[1])["driver"] == "can"


def test_status_command_shows_rates_and_counters(publisher):
    ep, _ = publisher
    r = _kambara("status", "--connect", ep, "--count", "2", "--interval", "1.2")
    assert r.returncode == 0, r.stderr
    last = r.stdout.split("-" * 78)[-1]
    rate = float(re.search(r"sensors/motionpak ([\d.]+)", last).group(1))
    assert 40.0 < rate < 55.0                                             # published at 50 Hz
    assert re.search(r"can\s+up\s+50.0 samples/s", last)                        # from health/can counters
    assert "alive: can" in last


def test_record_command_writes_what_it_receives(publisher, tmp_path):
    from gateway.services.recorder import read_mcap
    ep, sent = publisher
    r = _kambara("record", "--out", str(tmp_path), "--connect", ep, "--duration", "2")
    assert r.returncode == 0, r.stderr
    recs = list(read_mcap(tmp_path))
    mp = [x.msg for x in recs if isinstance(x.msg, MotionPakSample)]
    assert 80 <= len(mp) <= 110                                      # 2 s at 50 Hz
    by_t = {m.t_s: m for m in sent}
    assert all(by_t[m.t_s] == m for m in mp)
    assert any(isinstance(x.msg, DriverHealth) for x in recs)


def test_status_judges_the_state_by_its_sensor_time():
    """A state that arrives now but was computed 10 s ago (an estimator after a hang) is shown
    stale, an invalid one invalid; arrival time alone would call both current."""
    from tools.state_source import StateSource
    wall = [5000.0]
    m = StatusModel(P, max_state_age_s=1.0, wall_clock=lambda: wall[0])
    st = StateSource(load_config(), bus=None).state(0.0)
    wall[0] = st.t_s + 0.1
    st.euler_rad = [math.radians(10.0), math.radians(-20.0), math.radians(-110.0)]
    m.on_sample(f"{P}/state", st, now=20.0)
    assert re.search(r"age 0.10 s current", m.render(now=20.0))
    assert "rpy   10.00  -20.00  250.00 deg" in m.render(now=20.0)   # a person reads degrees, heading 0..360
    wall[0] = st.t_s + 10.0
    m.on_sample(f"{P}/state", st, now=20.0)
    assert re.search(r"age 10.00 s STALE", m.render(now=20.0))
    st.valid, st.invalid_reason = False, "speed 1e+09 m/s above 10.0"
    m.on_sample(f"{P}/state", st, now=20.0)
    assert "INVALID (speed 1e+09 m/s above 10.0)" in m.render(now=20.0)
