"""MAVProxy, as a pilot runs it, against the bridge with the vehicle file's settings: it
downloads the parameters, sets an integer one the way it sets every parameter of an ArduPilot
vehicle (REAL32), shows the reason of a refusal, and raises no false alarm at connect or when
the thrusters are enabled ("fence breach", "Arming checks disabled")."""
from __future__ import annotations

import socket
import sys
import time

import pytest

pexpect = pytest.importorskip("pexpect")
pytest.importorskip("MAVProxy")

from conftest import free_port  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from tools.ground_station import BridgeHarness  # noqa: E402

FALSE_ALARMS = ("fence breach", "Arming checks disabled", "Failed to set SR0_EXTRA1")


def test_mavproxy_sets_an_integer_parameter_and_hears_refusals(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    with BridgeHarness(load_config(), endpoints=[f"udpin:127.0.0.1:{port}"], workdir=tmp_path,
                       zenoh_port=free_port()) as h:
        h.source.thrusters_enabled = False            # the pilot enables them after connecting
        child = pexpect.spawn(sys.executable, ["-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{port}",
                                               "--no-state", "--nowait"],
                              encoding="utf-8", timeout=15, cwd=str(tmp_path))
        try:
            child.expect(r"Received (\d+) parameters")
            assert int(child.match.group(1)) == h.bridge.params.count
            seen = child.before
            h.source.thrusters_enabled = True
            child.expect("ARMED")
            seen += child.before
            child.sendline("param set SR0_EXTRA1 5")
            deadline = time.monotonic() + 5.0
            while h.bridge.cfg.mavlink.attitude_rate_hz != 5.0 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert h.bridge.cfg.mavlink.attitude_rate_hz == 5.0
            child.sendline("param fetch SR0_EXTRA1")
            child.expect(r"SR0_EXTRA1 = 5\.0")
            seen += child.before
            child.sendline("param set SYSID_THISMAV 7")
            child.expect("SYSID_THISMAV: read-only")           # the bridge's STATUSTEXT, as MAVProxy prints it
            seen += child.before
            assert h.bridge.params.rejects["read-only"] >= 1 and h.bridge.cfg.mavlink.system_id == 1
        finally:
            child.terminate(force=True)
    for alarm in FALSE_ALARMS:
        assert alarm not in seen, alarm
