"""End to end: the simulator's events through the live emulators (ADC1 node on a python-can
virtual bus, TCM2 on a pseudo-terminal at 9600 baud) into the real drivers, published on
Zenoh, and received by a subscriber in ANOTHER PROCESS over tcp/127.0.0.1: every sample kind
at its rate, with the values an offline decode of the same events gives, monotonic sensor
times, declared encodings, Zenoh timestamps, 1 Hz health and a liveliness token per driver."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import uuid

import can
import numpy as np
import pytest

from conftest import REPO, free_port
from drivers.can_decoder import CanDecoder
from drivers.runner import run_can, run_tcm2
from drivers.tcm2 import Tcm2Parser
from gateway.contract.bus import Bus
from gateway.contract.schema import DepthSample, DriverHealth, MotionPakSample, Tcm2Sample, ThrustSample
from tools.emulators.adc1_node import Adc1Node
from tools.emulators.tcm2_device import Tcm2Device

LISTEN_S = 6.5     # the subscriber's window
SIM_S = 5.5        # simulated seconds streamed in real time


def _reference(cfg, events):
    dec, p = CanDecoder(cfg), Tcm2Parser(cfg)
    out = {MotionPakSample: [], DepthSample: [], ThrustSample: [], Tcm2Sample: []}
    for ev in events:
        ss = dec.feed(ev[2]) if ev[0] == "can" else [s for s in [p.feed(ev[1], ev[3])] if s]
        for s in ss:
            out[type(s)].append(s)
    for s in dec.flush():
        out[type(s)].append(s)
    return out


def test_emulators_drivers_zenoh_subscriber_in_another_process(cfg):
    from tools.sim.run import simulate
    prefix = f"e2e{uuid.uuid4().hex[:8]}/kambara"
    cfg = cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, prefix=prefix))
    events = simulate("survey", 11, SIM_S).events
    ref = _reference(cfg, events)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus.open(cfg.zenoh, listen=[endpoint])
    probe = subprocess.Popen([sys.executable, str(REPO / "tests" / "drivers_probe.py"), endpoint, prefix,
                              str(LISTEN_S)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    channel = f"e2e-{uuid.uuid4().hex[:8]}"
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    dev = node = None
    threads = []
    try:
        assert probe.stdout.readline().strip() == "ready"
        dev = Tcm2Device(cfg, events).start()
        threads = [threading.Thread(target=run_can, args=(cfg, bus, stop, rx), daemon=True),
                   threading.Thread(target=run_tcm2, args=(cfg, bus, stop, dev.port), daemon=True)]
        for th in threads:
            th.start()
        node = Adc1Node(tx, events).start()
        out, _ = probe.communicate(timeout=LISTEN_S + 15)
    finally:
        stop.set()
        for x in (node, dev):
            if x is not None:
                x.stop()
        for th in threads:
            th.join(timeout=5)
        tx.shutdown()
        rx.shutdown()
        bus.close()
        if probe.poll() is None:
            probe.kill()
    res = json.loads(out.strip().splitlines()[-1])
    keys = res["keys"]

    rates = {MotionPakSample: 100.0, DepthSample: 20.0, ThrustSample: 20.0, Tcm2Sample: 10.0}
    for kind, hz in rates.items():
        k = keys[f"{prefix}/{kind.KEY}"]
        assert k["encodings"] == [kind.wire_encoding()] and k["bad"] == 0
        assert k["zenoh_ts"] == len(k["samples"])           # Zenoh timestamping on
        t = np.array([s["t_s"] for s in k["samples"]])
        assert np.all(np.diff(t) > 0), kind.__name__        # monotonic sensor times
        rate = (len(t) - 1) / (t[-1] - t[0])
        assert rate == pytest.approx(hz, rel=0.03), kind.__name__

    def got(kind):
        return [kind.from_dict(s) for s in keys[f"{prefix}/{kind.KEY}"]["samples"]]
    # CAN: every sample, bit for bit what the offline decoder makes of the same frames.
    for kind in (MotionPakSample, DepthSample, ThrustSample):
        g, r = got(kind), ref[kind]
        assert len(g) == len(r), kind.__name__
        strip = lambda s: {k: v for k, v in s.to_dict().items() if k != "t_s"}  # noqa: E731 (wall-clock times)
        assert [strip(s) for s in g] == [strip(s) for s in r], kind.__name__
    assert any(s.valid and s.depth_m > 0.05 for s in got(DepthSample))
    # TCM2: from the first word after the driver's start-up, every word, values as sent.
    g, r = got(Tcm2Sample), ref[Tcm2Sample]
    assert len(g) >= len(r) - 3
    first = next(i for i, s in enumerate(r) if s.heading_mag_rad == g[0].heading_mag_rad
                 and s.field_body_ut == g[0].field_body_ut)
    strip = lambda s: {k: v for k, v in s.to_dict().items() if k != "t_s"}  # noqa: E731
    assert [strip(s) for s in g] == [strip(s) for s in r[first:first + len(g)]]
    # Health at 1 Hz per driver, liveliness tokens.
    for name in ("can", "tcm2"):
        h = [DriverHealth.from_dict(s) for s in keys[f"{prefix}/health/{name}"]["samples"]]
        assert len(h) >= LISTEN_S - 2
        assert h[-1].connected and h[-1].frames_seen > 0 and not h[-1].rejects
    assert f"{prefix}/alive/can" in res["alive"] and f"{prefix}/alive/tcm2" in res["alive"]
