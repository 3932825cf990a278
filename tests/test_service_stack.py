"""The whole onboard stack in --sim for about 30 s, as a user runs it (`kambara run --sim`
in its own process group), with every consumer a separate process or a real client:

- a Zenoh subscriber in another process sees every key at its rate;
- a pymavlink ground station sees the vehicle (HEARTBEAT, ATTITUDE at its rate);
- a surface client through `kambara router` receives the state;
- the CAN driver, SIGKILLed, is restarted (ServiceEvent, ServiceHealth) and its data resumes;
- SIGTERM ends everything within 2 s, exit code 0;
- the MCAP recording (`--record`) holds all of it and reads back.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader
from pymavlink import mavutil

from conftest import free_port
from gateway.contract.bus import Bus
from gateway.contract.service_kinds import GcsLink
from gateway.services.recorder import read_mcap
from gateway.contract.schema import VehicleState
from gateway.contract.service_kinds import ServiceEvent, ServiceHealth

REPO = Path(__file__).resolve().parents[1]
P = "kambara/kambara"

# key -> nominal rate (Hz): ICD section 1-2 and the components' health periods
RATES = {"sensors/motionpak": 100.0, "sensors/depth": 20.0, "sensors/thrust": 20.0, "sensors/tcm2": 10.0,
         "state": 100.0, "estimator/health": 1.0, "health/can": 1.0, "health/tcm2": 1.0,
         "health/mavlink": 1.0, "service/health": 1.0}

SUBSCRIBER = textwrap.dedent("""
    import json, sys, time, zenoh
    from gateway.contract.config import load_config
    from gateway.contract.bus import Bus
    cfg = load_config()
    bus = Bus.open(cfg.zenoh, mode="client", connect=[sys.argv[1]], listen=[])
    seen = {}
    def on(sample):
        k = str(sample.key_expr)[len(bus.prefix) + 1:]
        seen.setdefault(k, []).append(time.monotonic())
    bus.session.declare_subscriber(bus.prefix + "/**", on)
    time.sleep(float(sys.argv[2]))
    print(json.dumps({k: (len(v) - 1) / (v[-1] - v[0]) if len(v) > 1 else 0.0 for k, v in seen.items()}))
    bus.close()
""")


def _wait(pred, timeout_s: float, step: float = 0.1):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return None


@pytest.mark.slow
def test_whole_stack_in_sim(tmp_path):
    zport, mport = free_port(), free_port(socket.SOCK_DGRAM)
    zenoh_ep, rec_dir = f"tcp/127.0.0.1:{zport}", tmp_path / "rec"
    stack = subprocess.Popen([sys.executable, "-m", "gateway.cli", "run", "--sim", "--zenoh-listen", zenoh_ep,
                              "--mavlink", f"udpout:127.0.0.1:{mport}", "--record", str(rec_dir)],
                             cwd=REPO, process_group=0, stderr=open(tmp_path / "stack.log", "w"))
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{mport}", source_system=255, source_component=190)
    router, pids = None, set()
    try:
        from gateway.contract.config import load_config
        cfg = load_config()
        bus = _wait(lambda: _try_open(cfg, zenoh_ep), 20)
        assert bus, "the stack's Zenoh endpoint never came up"
        health: list[ServiceHealth] = []
        events: list[ServiceEvent] = []
        arrivals: dict[str, list[float]] = defaultdict(list)
        bus.subscribe(ServiceHealth, health.append)
        bus.subscribe(ServiceEvent, events.append)
        links: list[GcsLink] = []
        bus.subscribe(GcsLink, links.append)
        bus.subscribe_any("sensors/motionpak", lambda k, m, s: arrivals["motionpak"].append(time.monotonic()))
        # Everything running and the state flowing, then measure the rates for 8 s.
        assert _wait(lambda: health and all(c["state"] == "running" for c in health[-1].components.values())
                     and len(health[-1].components) == 6, 30), health[-1:] or "no service/health"
        assert _wait(lambda: len(arrivals["motionpak"]) > 100, 20)
        sub = subprocess.run([sys.executable, "-c", SUBSCRIBER, zenoh_ep, "8"], cwd=REPO, capture_output=True,
                             text=True, timeout=40)
        assert sub.returncode == 0, sub.stderr[-2000:]
        rates = json.loads(sub.stdout)

        # The ground station: heartbeats from the vehicle, ATTITUDE at attitude_rate_hz.
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None and hb.get_srcSystem() == 1 and hb.type == mavutil.mavlink.MAV_TYPE_SUBMARINE
        # Our heartbeat back (udpin answers the address it heard from): the bridge counts a GCS.
        gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        while gcs.recv_match(blocking=False) is not None:   # what queued up since the start
            pass
        t_end, att = time.monotonic() + 3.0, []
        while time.monotonic() < t_end:
            m = gcs.recv_match(type="ATTITUDE", blocking=True, timeout=0.5)
            if m is not None:
                att.append(m)
            if not len(att) % 10:
                gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                       0, 0, 0)
        assert 8.0 * 3 <= len(att) <= 12.0 * 3
        assert _wait(lambda: links, 3) and links[0].connected and links[0].system_id == 255

        # A surface client through the router.
        rport = free_port()
        router = subprocess.Popen([sys.executable, "-m", "gateway.cli", "router", "--listen",
                                   f"tcp/127.0.0.1:{rport}", "--connect", zenoh_ep], cwd=REPO)
        surface = _wait(lambda: _try_open(cfg, f"tcp/127.0.0.1:{rport}"), 15)
        states: list[VehicleState] = []
        surface.subscribe(VehicleState, states.append)
        assert _wait(lambda: len(states) >= 50, 10)
        surface.close()

        # Kill the CAN driver: restarted, MotionPak data resumes, the rest kept running.
        comps = health[-1].components
        pids = {c["pid"] for h in health for c in h.components.values() if c["pid"]}
        pid, others = comps["can"]["pid"], {n: c["pid"] for n, c in comps.items() if n != "can"}
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        assert _wait(lambda: any(e.component == "can" and e.event == "exited" and e.exit_code == -9
                                 for e in events), 5)
        assert _wait(lambda: [t for t in arrivals["motionpak"] if t > t_kill + 0.5], 20)
        resumed = next(t for t in arrivals["motionpak"] if t > t_kill + 0.5) - t_kill
        assert resumed < 8.0
        assert _wait(lambda: health[-1].components["can"]["pid"] not in (None, pid), 5)
        now = health[-1].components
        assert now["can"]["restarts"] == 1 and now["can"]["state"] == "running"
        assert {n: c["pid"] for n, c in now.items() if n != "can"} == others
        bus.close()
    finally:
        # SIGTERM: everything ends within 2 s.
        t0 = time.monotonic()
        stack.send_signal(signal.SIGTERM)
        try:
            code = stack.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(stack.pid, signal.SIGKILL)
            code = None
        stop_s = time.monotonic() - t0
        if router is not None:
            router.terminate()
            router.wait(5)
        gcs.close()
    log = (tmp_path / "stack.log").read_text()
    assert code == 0, log[-3000:]
    assert stop_s < 2.0
    pids |= {c["pid"] for h in health for c in h.components.values() if c["pid"]}
    assert len(pids) >= 7 and not [p for p in pids if _running(p)]     # no component left behind

    for key, nominal in RATES.items():
        assert key in rates, f"{key} never seen by the subscriber; saw {sorted(rates)}"
        assert 0.85 * nominal < rates[key] < 1.15 * nominal, (key, rates[key])

    # The recording: every key, finished files that read back.
    recs = list(read_mcap(rec_dir))
    keys = {r.key[len(P) + 1:] for r in recs}
    assert set(RATES) | {"service/event", "mavlink/links"} <= keys, keys
    assert all(r.msg is not None for r in recs if not r.key.endswith("/cmd/depth/zero"))
    n_mp = sum(r.key.endswith("sensors/motionpak") for r in recs)
    span = recs[-1].log_time_s - recs[0].log_time_s
    assert n_mp > 0.8 * 100.0 * (span - 4.0)          # minus the CAN driver's restart
    for f in rec_dir.glob("*.mcap"):
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary() is not None   # finished (summary written)


def _try_open(cfg, ep):
    try:
        return Bus.open(cfg.zenoh, mode="client", connect=[ep], listen=[])
    except Exception:
        return None


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"
