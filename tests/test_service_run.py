"""`kambara run` as a command: exit codes, JSON logs, SIGINT, and a hub that requires
user-password authentication on the tether while its own components still get in."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from conftest import free_port
from gateway.contract.bus import Bus
from gateway.contract.config import load_config
from gateway.contract.schema import MotionPakSample, Tcm2Sample

REPO = Path(__file__).resolve().parents[1]


def test_bad_configuration_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "kambara"\n[service]\nstop_timeout_s = 5.0\n')
    r = subprocess.run([sys.executable, "-m", "gateway.cli", "run", "--config", str(bad)], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "service.stop_timeout_s" in r.stderr


def test_endpoint_in_use_exits_1():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "gateway.cli", "run", "--sim", "--zenoh-listen",
                            f"tcp/127.0.0.1:{port}"], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "cannot open the Zenoh hub" in r.stderr


def test_authenticated_hub_json_logs_and_sigint(tmp_path):
    (tmp_path / "users.txt").write_text("surface:tether-pass\n")
    (tmp_path / "surface.cred").write_text("surface:tether-pass\n")
    (tmp_path / "vehicle.toml").write_text('extends = "kambara"\n[tether]\ndictionary_file = "users.txt"\n')
    (tmp_path / "surface.toml").write_text('extends = "kambara"\n[zenoh]\nconnect_timeout_ms = 500\n'
                                           '[tether]\ncredentials_file = "surface.cred"\n')
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "gateway.cli", "run", "--sim", "--config",
                             str(tmp_path / "vehicle.toml"), "--zenoh-listen", ep, "--without", "estimator",
                             "--without", "bridge", "--log-format", "json"],
                            cwd=REPO, stderr=subprocess.PIPE, text=True, process_group=0)
    try:
        from gateway.services.router import tether_extra
        surface = load_config(tmp_path / "surface.toml")
        bus = None
        for _ in range(40):
            try:
                bus = Bus.open(surface.zenoh, mode="client", connect=[ep], listen=[],
                               extra=tether_extra(surface))
                break
            except Exception:
                time.sleep(0.25)
        assert bus is not None
        got: list[MotionPakSample] = []
        words: list[Tcm2Sample] = []
        bus.subscribe(MotionPakSample, got.append)
        bus.subscribe(Tcm2Sample, words.append)
        t_end = time.monotonic() + 20
        # the components authenticated; the TCM2 driver has opened its port (and logged it)
        while (len(got) < 100 or not words) and time.monotonic() < t_end:
            time.sleep(0.1)
        bus.close()
        assert len(got) >= 100 and words
        try:   # the same client without its credentials
            Bus.open(surface.zenoh, mode="client", connect=[ep], listen=[]).close()
            refused = False
        except Exception:
            refused = True
        assert refused
    finally:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        stop_s = time.monotonic() - t0
    assert proc.returncode == 0 and stop_s < 2.0
    records = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert len(records) >= 5
    assert {"service", "can", "tcm2", "world"} <= {r["component"] for r in records}
    assert all({"t", "level", "logger", "component", "pid", "msg"} <= set(r) for r in records)
    assert any(r["msg"] == "SIGINT: stopping" for r in records)
    assert not [l for l in err.splitlines() if l.strip() and not l.startswith("{")
                and "WARN" not in l], "non-JSON log lines"
