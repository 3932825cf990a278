"""A fleet at the surface: two simulated vehicles, each with its own Zenoh prefix and MAVLink
system id, through one `kambara router`. A ground station on one UDP port (as QGroundControl
listens on 14550) sees both vehicles with no cross-talk, a parameter set on one leaves the
other alone, and `kambara status` on the router shows both."""
from __future__ import annotations

import dataclasses
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from conftest import free_port
from gateway.contract.bus import Bus
from gateway.contract.config import load_config
from gateway.services.mavlink import mavlink as mav
from tools.ground_station import BridgeHarness
from gateway.contract.service_kinds import ParamChange

REPO = Path(__file__).resolve().parents[1]
FLEET = {"kambara/alpha": 1, "kambara/bravo": 2}


class UdpGcs:
    """A ground station on one UDP port that, like QGroundControl's UDP link, learns every
    vehicle's address from what it receives and sends each message to all of them."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.enc = mav.MAVLink(None, 255, 190)
        self.addrs: dict[int, tuple[str, int]] = {}
        self.got: list = []

    def send(self, msg) -> None:
        buf = msg.pack(self.enc)
        for a in set(self.addrs.values()):
            self.sock.sendto(buf, a)

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 0.5
                self.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.addrs[m.get_srcSystem()] = addr
                    self.got.append(m)

    def of(self, mtype: str, sysid: int) -> list:
        return [m for m in self.got if m.get_type() == mtype and m.get_srcSystem() == sysid]


def test_two_vehicles_one_router_one_ground_station(tmp_path):
    gcs = UdpGcs()
    base = load_config()
    vehicles = {}
    router = None
    try:
        for i, (prefix, sysid) in enumerate(FLEET.items()):
            cfg = base.replace(zenoh=dataclasses.replace(base.zenoh, prefix=prefix))
            port = free_port()
            h = BridgeHarness(cfg, endpoints=[f"udpout:127.0.0.1:{gcs.port}"], workdir=tmp_path / prefix,
                              zenoh_port=port, source_mode="client", system_id=sysid)
            h.source.mode = "model" if sysid == 1 else "kinematic"   # tell their telemetry apart
            vehicles[sysid] = (h, port)
        router_port = free_port()
        router = subprocess.Popen(
            [sys.executable, "-m", "gateway.cli", "router", "--listen", f"tcp/127.0.0.1:{router_port}",
             *[a for _, (_, p) in vehicles.items() for a in ("--connect", f"tcp/127.0.0.1:{p}")]],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        gcs.pump(2.5)
        assert set(gcs.addrs) == {1, 2}                                   # two vehicles on one port
        for sysid, (h, _) in vehicles.items():
            hb = gcs.of("HEARTBEAT", sysid)[-1]
            assert hb.type == mav.MAV_TYPE_SUBMARINE
            ekf = gcs.of("EKF_STATUS_REPORT", sysid)[-1]
            kinematic = bool(ekf.flags & mav.EKF_CONST_POS_MODE)
            assert kinematic == (sysid == 2)                             # each its own estimator
            assert len(h.bridge.gcs) == 1

        # a surface client on the router sees each vehicle's parameter changes under its prefix
        surface = Bus.open(base.zenoh, mode="client", connect=[f"tcp/127.0.0.1:{router_port}"], listen=[])
        changes: dict[str, list] = {p: [] for p in FLEET}
        lock = threading.Lock()
        for prefix in FLEET:
            def on_change(key, msg, _s, prefix=prefix):
                if isinstance(msg, ParamChange):
                    with lock:
                        changes[prefix].append(msg)
            Bus(surface.session, prefix).subscribe_any("params", on_change)
        time.sleep(0.5)
        gcs.got.clear()
        gcs.send(mav.MAVLink_param_set_message(2, 1, b"SR0_EXTRA1", 5.0, mav.MAV_PARAM_TYPE_REAL32))
        gcs.pump(1.5)
        h1, h2 = vehicles[1][0], vehicles[2][0]
        assert h2.bridge.cfg.mavlink.attitude_rate_hz == 5.0
        assert h1.bridge.cfg.mavlink.attitude_rate_hz == base.mavlink.attitude_rate_hz   # left alone
        assert [m.param_value for m in gcs.of("PARAM_VALUE", 2)] == [5.0]
        assert gcs.of("PARAM_VALUE", 1) == [] and gcs.of("STATUSTEXT", 1) == []
        with lock:
            assert [(c.name, c.value) for c in changes["kambara/bravo"]] == [("SR0_EXTRA1", 5.0)]
            assert changes["kambara/alpha"] == []
        surface.close()

        # `kambara status` on the router: both vehicles, each with its own bridge and state
        r = subprocess.run([sys.executable, "-m", "gateway.cli", "status", "--connect",
                            f"tcp/127.0.0.1:{router_port}", *[a for p in FLEET for a in ("--prefix", p)],
                            "--interval", "2.5", "--count", "1"],
                           cwd=REPO, capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        alpha, bravo = r.stdout.split("prefix kambara/bravo")
        assert "prefix kambara/alpha" in alpha, r.stdout
        assert "bridge (MAVLink system 1): 1 GCS connected" in alpha and "mode model" in alpha, r.stdout
        assert "bridge (MAVLink system 2): 1 GCS connected" in bravo and "mode kinematic" in bravo
    finally:
        if router is not None:
            router.terminate()
            router.wait(5)
        for h, _ in vehicles.values():
            h.close()
        gcs.sock.close()
