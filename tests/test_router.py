"""The surface router and tether security on loopback: with the credentials (user-password,
or TLS with the right CA) a surface client receives the vehicle's state through the
router; without them it gets no session, or a session with nothing in it."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gateway.contract.bus import Bus
from gateway.contract.config import ConfigError, load_config
from gateway.services.router import open_router, tether_extra
from gateway.contract.schema import VehicleState
from conftest import free_port

REPO = Path(__file__).resolve().parents[1]


def _state(i: int) -> VehicleState:
    z = [0.0, 0.0, 0.0]
    return VehicleState(t_s=float(i), position_ned_m=[0.0, 0.0, 1.0], quaternion_wxyz=[1, 0, 0, 0],
                        euler_rad=[0.0, 0.0, math.remainder(i * 0.01, 2 * math.pi)], velocity_body_m_s=z,
                        rate_body_rad_s=z, temperature_c=20.0, sd_position_m=z, sd_euler_rad=z, sd_velocity_body_m_s=z,
                        sd_rate_body_rad_s=z)


def _config(tmp: Path, name: str, **tether) -> Path:
    # A short connect timeout: a refused client fails in 0.5 s instead of the nominal 2 s.
    lines = ['extends = "kambara"', "[zenoh]", "connect_timeout_ms = 500", "[tether]"] + \
        [f"{k} = {json.dumps(v)}" for k, v in tether.items()]
    p = tmp / f"{name}.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


class Vehicle:
    """A stand-in vehicle: a peer listening on the 'tether', publishing the state at 50 Hz."""

    def __init__(self, cfg, endpoint: str):
        self.bus = Bus.open(cfg.zenoh, listen=[endpoint])
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        i = 0
        while not self.stop.wait(0.02):
            self.bus.publish(_state(i))
            i += 1

    def close(self):
        self.stop.set()
        self.thread.join()
        self.bus.close()


def _receive(cfg, endpoint: str, mode: str = "client", seconds: float = 1.0, extra=None):
    """States received by a surface session in `seconds`; None if it could not open."""
    try:
        bus = Bus.open(cfg.zenoh, mode=mode, connect=[endpoint], listen=[],
                       extra=tether_extra(cfg, require=False) if extra is None else extra)
    except Exception:
        return None
    got: list[VehicleState] = []
    bus.subscribe(VehicleState, got.append)
    time.sleep(seconds)
    bus.close()
    return got


def test_usrpwd_router_passes_state_only_with_credentials(cfg, tmp_path):
    (tmp_path / "users.txt").write_text("surface:s3cret-surface\n")
    (tmp_path / "surface.cred").write_text("# user:password\nsurface:s3cret-surface\n")
    (tmp_path / "wrong.cred").write_text("surface:guess\n")
    router_cfg = _config(tmp_path, "router", dictionary_file="users.txt")    # relative to the file
    good = load_config(_config(tmp_path, "good", credentials_file="surface.cred"))
    wrong = load_config(_config(tmp_path, "wrong", credentials_file="wrong.cred"))
    none = load_config(_config(tmp_path, "none"))
    vehicle_ep, router_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    vehicle = Vehicle(cfg, vehicle_ep)
    router = subprocess.Popen([sys.executable, "-m", "gateway.cli", "router", "--config", str(router_cfg),
                               "--listen", router_ep, "--connect", vehicle_ep], cwd=REPO)
    try:
        got = None
        for _ in range(20):          # until the router is up
            got = _receive(good, router_ep, seconds=1.0)
            if got:
                break
            time.sleep(0.2)
        assert got and len(got) >= 20                            # ~50 Hz through the router
        assert all(isinstance(m, VehicleState) for m in got)
        assert _receive(wrong, router_ep) is None                # refused: no session
        assert _receive(none, router_ep) is None                 # no credentials: no session
        assert _receive(none, router_ep, mode="peer") == []      # a peer opens, but gets nothing
        # The surface tool itself: with the credentials it prints the state, without it fails.
        ok = subprocess.run([sys.executable, "-m", "gateway.cli", "echo", "state", "--config",
                             str(tmp_path / "good.toml"), "--connect", router_ep, "--count", "3"],
                            cwd=REPO, capture_output=True, text=True, timeout=30)
        assert ok.returncode == 0, ok.stderr
        lines = ok.stdout.splitlines()
        assert len(lines) == 3 and all(l.startswith("state {") for l in lines)
        assert VehicleState.from_dict(json.loads(lines[0].split(" ", 1)[1]))
        bad = subprocess.run([sys.executable, "-m", "gateway.cli", "echo", "state", "--connect", router_ep,
                              "--config", str(tmp_path / "none.toml"), "--count", "1"],
                             cwd=REPO, capture_output=True, text=True, timeout=30)
        assert bad.returncode == 1 and "cannot connect" in bad.stderr and bad.stdout == ""
    finally:
        router.terminate()
        router.wait(5)
        vehicle.close()
    assert router.returncode == 0


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_tls_router_needs_the_ca(cfg, tmp_path):
    # A test CA and a router certificate for localhost, made now (nothing kept in the repo).
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
             "-days", "1", "-subj", "/CN=kambara-test-ca", cwd=tmp_path)
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", "router.key", "-out", "router.csr",
             "-subj", "/CN=localhost", cwd=tmp_path)
    (tmp_path / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "router.pem", "-days", "1", "-extfile", "san.cnf", cwd=tmp_path)
    router_cfg = load_config(_config(tmp_path, "router", tls_certificate="router.pem",
                                     tls_private_key="router.key"))
    client_cfg = load_config(_config(tmp_path, "client", tls_root_ca_certificate="ca.pem"))
    none = load_config(_config(tmp_path, "none"))
    port = free_port()
    vehicle_ep, tls_ep = f"tcp/127.0.0.1:{free_port()}", f"tls/localhost:{port}"
    vehicle = Vehicle(cfg, vehicle_ep)
    router = open_router(router_cfg, listen=[tls_ep], connect=[vehicle_ep])
    try:
        time.sleep(0.5)
        got = _receive(client_cfg, tls_ep)
        assert got and len(got) >= 20
        assert _receive(none, tls_ep) is None                         # no CA: the handshake fails
        assert _receive(none, f"tcp/127.0.0.1:{port}") is None        # plain TCP to the TLS port
    finally:
        router.close()
        vehicle.close()


def test_tether_config_errors(tmp_path):
    (tmp_path / "bad.cred").write_text("no-colon-here\n")
    with pytest.raises(ConfigError, match="user:password"):
        tether_extra(load_config(_config(tmp_path, "a", credentials_file="bad.cred")))
    with pytest.raises(ConfigError, match="file not found"):
        tether_extra(load_config(_config(tmp_path, "b", dictionary_file="missing.txt")))
    with pytest.raises(ConfigError, match="go together"):
        tether_extra(load_config(_config(tmp_path, "c", tls_certificate="x.pem")))
