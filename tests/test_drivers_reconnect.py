"""Live transports: the TCM2 emulator's command set, the driver's start-up checks, silence
restart, unplug/replug without restarting anything; the ADC1 node going quiet and back."""
from __future__ import annotations

import dataclasses
import threading
import time
import uuid

import can
import pytest
import serial

import drivers_synth as syn
from gateway.contract import icd
from drivers.runner import run_can, run_tcm2
from drivers.tcm2 import Tcm2Parser
from gateway.contract.bus import Bus
from gateway.contract.schema import DriverHealth, MotionPakSample, Tcm2Sample
from tools.emulators.adc1_node import Adc1Node
from tools.emulators.tcm2_device import Tcm2Device


def _wait(cond, timeout=5.0, step=0.02):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return False


class Rig:
    """The TCM2 driver on an emulated module; collects samples and health in-process."""

    def __init__(self, cfg, events, **dev_kw):
        self.cfg = cfg
        self.dev = Tcm2Device(cfg, events, **dev_kw).start()
        self.bus = Bus.open(cfg.zenoh)
        self.words, self.health = [], []
        self.bus.subscribe(Tcm2Sample, self.words.append)
        self.bus.subscribe(DriverHealth, self.health.append)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=run_tcm2, args=(cfg, self.bus, self.stop, self.dev.port), daemon=True)
        self.thread.start()

    def last(self):
        return self.health[-1] if self.health else None

    def close(self):
        self.stop.set()
        self.thread.join(timeout=5)
        self.dev.stop()
        time.sleep(0.1)
        self.bus.close()


@pytest.fixture
def tcm2_events(cfg):
    return syn.events(cfg, 30.0, thrust=False, heartbeat=False)


def test_unplug_and_replug_reconnects_in_the_same_process(cfg, tcm2_events):
    rig = Rig(cfg, tcm2_events)
    try:
        assert _wait(lambda: len(rig.words) >= 5)
        assert rig.dev.commands[:12] == icd.tcm2_startup_commands(cfg.sensors.tcm2.rate_hz)
        rig.dev.unplug()
        assert _wait(lambda: rig.last() is not None and not rig.last().connected, timeout=3)
        n = len(rig.words)
        time.sleep(0.5)
        assert len(rig.words) == n  # nothing while unplugged
        rig.dev.replug(reset=True)  # power-cycled: in standby until the driver starts it again
        assert _wait(lambda: len(rig.words) >= n + 5, timeout=5)
        assert _wait(lambda: rig.last().connected)
        h = rig.last()
        assert rig.thread.is_alive()
        assert h.extra["connects"] == 2 and h.extra["disconnects"] == 1 and h.extra["startups_ok"] == 2
        assert h.rejects.get("port_lost") == 1 and set(h.rejects) <= {"port_lost", "framing"}
        assert rig.dev.commands.count("go") == 2
    finally:
        rig.close()


def test_silence_resends_the_start_up_sequence(cfg, tcm2_events):
    rig = Rig(cfg, tcm2_events)
    try:
        assert _wait(lambda: len(rig.words) >= 3)
        rig.dev.halt()  # the module fell back to standby (as after a brown-out)
        t_halt = time.monotonic()
        n = len(rig.dev.commands)
        assert _wait(lambda: rig.dev.commands.count("go") == 2, timeout=4)
        waited = time.monotonic() - t_halt
        assert cfg.sensors.tcm2.restart_silence_s * 0.9 < waited < cfg.sensors.tcm2.restart_silence_s + 1.0
        assert rig.dev.commands[n:n + 12] == icd.tcm2_startup_commands(cfg.sensors.tcm2.rate_hz)
        k = len(rig.words)
        assert _wait(lambda: len(rig.words) >= k + 3)
        assert _wait(lambda: rig.last().extra.get("silence_restarts") == 1)
    finally:
        rig.close()


def test_every_reply_is_checked(cfg, tcm2_events):
    # A module that refuses clock=50 (outside its 1-30 Hz): the attempt fails at that reply,
    # never reaches 'go', and is retried after the silence time.
    bad = cfg.replace(sensors=dataclasses.replace(cfg.sensors, tcm2=dataclasses.replace(cfg.sensors.tcm2, rate_hz=50.0)))
    rig = Rig(bad, tcm2_events, streaming=False)
    try:
        assert _wait(lambda: rig.dev.commands.count("clock=50") >= 2, timeout=4)
        assert "go" not in rig.dev.commands and not rig.words
        assert _wait(lambda: rig.last() is not None and rig.last().rejects.get("startup_error_reply", 0) >= 1)
        assert "':E040'" in rig.last().last_error
    finally:
        rig.close()


def test_emulator_command_set(cfg, tcm2_events):
    dev = Tcm2Device(cfg, tcm2_events, streaming=False).start()
    ser = serial.Serial(dev.port, 9600, timeout=0.5)
    parser = Tcm2Parser(cfg)

    def ask(cmd):
        ser.write(cmd.encode() + b"\r")
        return ser.readline().decode("latin-1").rstrip("\r\n")
    try:
        time.sleep(0.3)  # a reading exists for s?
        for cmd in ("h", "ec=e", "ep=e", "ed=e", "sdo=t", "clock=10", "cc", "mpcal=e", "mpcal=d"):
            assert ask(cmd) == ":", cmd
        assert ask("lc?").startswith(":lc=H")
        assert ask("bogus") == ":E010" and ask("ec=x") == ":E040" and ask("clock=99") == ":E040"
        assert ask("sdo=q") == ":E040"
        s = parser.feed(0.0, ask("s?"))
        assert s is not None and s.heading_valid and s.tilt_valid
        assert ask("ec=d") == ":" and ask("ez=d") == ":"
        s = parser.feed(0.0, ask("s?"))
        assert s.heading_mag_rad is None and s.field_body_ut is None and s.pitch_rad is not None
        assert ask("sdo=n") == ":"
        assert ask("s?").startswith("$HCHDM,")
        assert ask("sdo=t") == ":" and ask("ec=e") == ":" and ask("ez=e") == ":"
        # Streaming at clock=5: the latest reading every 0.2 s; words paced at 9600 baud.
        assert ask("clock=5") == ":" and ask("go") == ":"
        ser.reset_input_buffer()
        ser.readline()
        t0 = time.monotonic()
        lines = [ser.readline() for _ in range(5)]
        dt = time.monotonic() - t0
        assert all(parser.feed(0.0, ln.decode().rstrip("\r\n")) for ln in lines)
        assert dt == pytest.approx(1.0, abs=0.15)
        ser.write(b"h\r")
        time.sleep(0.2)
        ser.reset_input_buffer()
        assert ser.readline() == b""   # halted: nothing
    finally:
        ser.close()
        dev.stop()


def test_adc1_node_going_quiet_is_reported_and_recovers(cfg):
    fast = cfg.replace(icd=dataclasses.replace(cfg.icd, heartbeat_timeout_s=0.5))
    evs = syn.events(cfg, 2.5, thrust=False, tcm2=False)
    n_conv = 250
    # Heartbeats every 0.2 s so that 0.5 s means lost.
    from tools.emulators.frames import encode_heartbeat
    evs += [("can", syn.T0 + 0.1 + 0.2 * k, encode_heartbeat(syn.T0 + 0.1 + 0.2 * k)) for k in range(13)]
    evs.sort(key=lambda e: e[1])
    channel = f"quiet-{uuid.uuid4().hex[:8]}"
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    bus = Bus.open(fast.zenoh)
    health, mp = [], []
    bus.subscribe(DriverHealth, health.append)
    bus.subscribe(MotionPakSample, mp.append)
    stop = threading.Event()
    th = threading.Thread(target=run_can, args=(fast, bus, stop, rx), daemon=True)
    th.start()
    node = Adc1Node(tx, evs).start()
    try:
        assert _wait(lambda: len(mp) > 50)
        node.mute(1.2)
        # (health is 1 Hz: the lost state may fall between two reports; its counters do not)
        assert _wait(lambda: health and health[-1].extra.get("adc1_lost") == 1, timeout=3)
        assert _wait(lambda: health[-1].extra.get("adc1_recovered") == 1 and health[-1].connected, timeout=3)
        assert health[-1].extra["adc1"] == "operational"
        node.wait(6)
        time.sleep(0.2)
    finally:
        stop.set()
        node.stop()
        th.join(timeout=5)
        tx.shutdown()
        rx.shutdown()
        time.sleep(0.1)
        bus.close()
    h = health[-1]
    assert h.extra["adc1_lost"] == 1 and h.extra["adc1_recovered"] == 1
    # What went missing while muted is counted as gaps, exactly what the node dropped.
    assert h.gaps == h.extra["mp_gaps"] > 90            # ~1.2 s of conversions
    assert len(mp) + h.gaps == n_conv                   # published + lost = what the node made


def test_port_lost_during_start_up_flush_reconnects(cfg, tcm2_events, monkeypatch):
    """tcflush on a port that just went away raises termios.error (not an OSError): the driver
    must treat it as a lost port and reconnect, not end its thread."""
    import termios
    real = serial.Serial.reset_input_buffer
    calls = []

    def flaky(self):
        calls.append(1)
        if len(calls) == 1:
            raise termios.error(5, "Input/output error")
        return real(self)

    monkeypatch.setattr(serial.Serial, "reset_input_buffer", flaky)
    rig = Rig(cfg, tcm2_events)
    try:
        assert _wait(lambda: len(rig.words) >= 3, timeout=8)
        assert rig.thread.is_alive()
        assert _wait(lambda: rig.last() is not None and rig.last().extra.get("connects") == 2)
        assert rig.last().rejects.get("port_lost") == 1
    finally:
        rig.close()


def test_frame_with_bad_timestamp_does_not_stop_the_quiet_bus_clock(cfg):
    """After a rejected NaN-stamped frame the decoder's clock still runs on a quiet bus: a
    partial conversion is published live after group_timeout_s, not only at shutdown."""
    from tools.emulators.frames import AdcConversion, encode_conversion

    class _Bus:  # the Zenoh side, in-process
        prefix = "test"
        def __init__(self):
            self.msgs = []
        def publish(self, msg, **_):
            self.msgs.append(msg)
        def liveliness_token(self, _name):
            return None

    gyro = encode_conversion(AdcConversion(time.time(), 3, syn.conversion_counts(cfg, 0.0)),
                             cfg.sensors.motionpak.latency_s)[0]
    bad = can.Message(timestamp=float("nan"), arbitration_id=icd.MP_ACCEL, data=bytes(8), is_extended_id=False)

    class _Can(can.BusABC):
        def __init__(self):
            self.queue = [gyro, bad]
            super().__init__(channel="fake")
        def _recv_internal(self, timeout):
            if self.queue:
                return self.queue.pop(0), False
            time.sleep(timeout or 0)
            return None, False
        def send(self, msg, timeout=None):
            pass

    zbus, stop = _Bus(), threading.Event()
    th = threading.Thread(target=run_can, args=(cfg, zbus, stop, _Can()), daemon=True)
    th.start()
    try:
        assert _wait(lambda: any(isinstance(m, MotionPakSample) for m in zbus.msgs),
                     timeout=cfg.sensors.motionpak.group_timeout_s + 2.0)
    finally:
        stop.set()
        th.join(timeout=5)
    (s,) = [m for m in zbus.msgs if isinstance(m, MotionPakSample)]
    assert s.partial and s.specific_force_body_m_s2 is None
