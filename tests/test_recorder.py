"""MCAP recording: every message with its JSON schema, read back equal; rotation; a killed
recorder loses at most flush_s; the Zenoh callback never blocks."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from mcap.reader import make_reader

from gateway.services.recorder import McapRecorder, read_mcap
from gateway.contract.schema import DriverHealth, MotionPakSample, Tcm2Sample, VehicleState, json_schema

REPO = Path(__file__).resolve().parents[1]


def _mp(i: int) -> MotionPakSample:
    return MotionPakSample(t_s=1000.0 + i * 0.01, seq=i % 256, rate_body_rad_s=[0.001 * i, 0.0, -0.002],
                           specific_force_body_m_s2=[0.0, 0.1, -9.8], temperature_c=21.5, vref_v=2.5,
                           gyro_clipped=[False] * 3, accel_clipped=[False] * 3, valid=True, partial=False)


def _state(i: int) -> VehicleState:
    z3 = [0.0, 0.0, 0.0]
    return VehicleState(t_s=1000.0 + i * 0.01, position_ned_m=[i * 0.1, 0.0, 2.0], quaternion_wxyz=[1, 0, 0, 0],
                        euler_rad=[0.0, 0.0, 0.17 + 0.01 * i], velocity_body_m_s=[0.5, 0, 0], rate_body_rad_s=z3,
                        temperature_c=20.0, sd_position_m=[0.1] * 3, sd_euler_rad=[0.0035] * 3,
                        sd_velocity_body_m_s=[0.01] * 3, sd_rate_body_rad_s=[0.001] * 3)


def test_records_every_message_with_schemas_and_reads_back(cfg, zenoh_pair, tmp_path):
    pub, sub, _ = zenoh_pair
    rec = McapRecorder(tmp_path, cfg.recorder).start()
    s = sub.session.declare_subscriber(f"{sub.prefix}/**", rec.zenoh_handler)
    time.sleep(0.3)
    sent = []
    for i in range(200):
        for m, names in ((_mp(i), {}), (_state(i), {})):
            pub.publish(m, **names)
            sent.append(m)
        if i % 50 == 0:
            h = DriverHealth(t_s=float(i), driver="can", connected=True, frames_seen=i, published=i, gaps=0,
                             rejects={"bad_dlc": 1})
            pub.publish(h, name="can")
            sent.append(h)
        time.sleep(0.001)
    pub.session.put(f"{pub.prefix}/misc/note", b"not a kambara message")   # unknown encoding
    time.sleep(0.5)
    s.undeclare()
    rec.close()
    assert rec.stats.dropped == 0 and rec.stats.errors == 0
    assert rec.stats.written == rec.stats.received == len(sent) + 1

    got = list(read_mcap(tmp_path))
    kambara = [r for r in got if r.msg is not None]
    assert [r.msg for r in kambara] == sent               # same messages, same order, equal fields
    assert {r.key for r in kambara} == {f"{pub.prefix}/sensors/motionpak", f"{pub.prefix}/state",
                                        f"{pub.prefix}/health/can"}
    other = [r for r in got if r.msg is None]
    assert len(other) == 1 and other[0].data == b"not a kambara message"
    assert all(0 < r.log_time_s - r.publish_time_s < 1.0 for r in kambara)  # Zenoh HLC time kept

    # What Foxglove reads: a finished file with summary, jsonschema schemas and json channels.
    (path,) = rec.paths
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(sent) + 1
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"kambara.MotionPakSample/1", "kambara.VehicleState/3", "kambara.DriverHealth/1"}
    sch = schemas["kambara.VehicleState/3"]
    assert sch.encoding == "jsonschema" and json.loads(sch.data) == json_schema(VehicleState)
    enc = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert enc.pop(f"{pub.prefix}/misc/note") == "zenoh/bytes"     # kept as it came
    assert set(enc.values()) == {"json"}


def test_rotates_by_size_and_reads_the_directory(cfg, tmp_path):
    rc = dataclasses.replace(cfg.recorder, rotate_size_mb=0.02, flush_s=0.05)
    rec = McapRecorder(tmp_path, rc).start()
    for i in range(3000):
        m = _mp(i)
        rec.offer("kambara/kambara/sensors/motionpak", m.encoding(), m.to_bytes())
        if i % 100 == 0:
            time.sleep(0.06)   # let flushes (and so rotation checks) happen
    rec.close(3.0)
    assert rec.stats.written == 3000 and rec.stats.files >= 3
    sizes = [p.stat().st_size for p in rec.paths]
    assert max(sizes[:-1]) < 0.02e6 + 40e3         # rotated within one flush of the limit
    back = [r.msg for r in read_mcap(tmp_path)]
    assert back == [_mp(i) for i in range(3000)]


def test_killed_recorder_loses_at_most_flush_s(tmp_path):
    # A recorder fed at 200 Hz in its own process, SIGKILLed: the cut file still reads,
    # up to within flush_s (0.5 s nominal) + a margin of the kill.
    script = textwrap.dedent(f"""
        import time, json
        from gateway.contract.config import load_config
        from gateway.services.recorder import McapRecorder
        rec = McapRecorder({str(tmp_path)!r}, load_config().recorder).start()
        print("ready", flush=True)
        while True:
            t = time.time()
            rec.offer("k/tick", "application/json", json.dumps({{"t": t}}).encode())
            time.sleep(0.005)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, cwd=REPO)
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(2.3)
    t_kill = time.time()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    got = list(read_mcap(tmp_path))
    ts = [json.loads(r.data)["t"] for r in got]
    assert len(ts) > 200
    assert t_kill - ts[-1] < 0.5 + 0.3
    assert all(b > a for a, b in zip(ts, ts[1:]))        # nothing garbled before the cut


def test_offer_never_blocks_the_data_path(cfg, tmp_path):
    rc = dataclasses.replace(cfg.recorder, queue_max=10)
    rec = McapRecorder(tmp_path, rc)              # writer not started: the queue fills at once
    payload = _mp(0).to_bytes()
    t = time.perf_counter()
    for _ in range(2000):
        rec.offer("k", "application/json", payload)
    total_s = time.perf_counter() - t
    assert rec.stats.received == 2000 and rec.stats.dropped == 1990
    assert rec.queue_depth == 10                  # the bound, reported (DriverHealth.extra)
    # 1990 offers into a full queue: one that waited even 1 ms each would take 2 s. (A bound
    # on the single worst call flaked on a loaded host: one preemption is not blocking.)
    assert total_s < 1.0


def test_a_writer_that_fails_is_counted_and_ends_the_recording(cfg, tmp_path):
    # The file system failing when the file opens (not a full disk, which the recorder waits
    # out: tests/test_recorder_full_disk.py) must not let the writer thread die with
    # errors == 0 while record() goes on "recording" nothing, never restarted by `run --record`.
    import errno
    import threading

    from gateway.services import recorder as recorder_mod

    def no_space(self):
        raise OSError(errno.EIO, "Input/output error")

    class _Sub:
        def undeclare(self):
            pass

    class _Session:
        def declare_subscriber(self, key, handler):
            handler_box.append(handler)
            return _Sub()

    class _Bus:
        prefix = "kambara/test"
        session = _Session()

    handler_box: list = []
    orig_open = McapRecorder._open
    McapRecorder._open = no_space
    try:
        stop = threading.Event()
        threading.Timer(0.3, lambda: handler_box[0](_Sample())).start()
        t0 = time.monotonic()
        stats = recorder_mod.record(cfg, _Bus(), stop, str(tmp_path), duration_s=10.0)
    finally:
        McapRecorder._open = orig_open
    assert stats.errors == 1 and stats.written == 0
    assert time.monotonic() - t0 < 3.0 and not stop.is_set()


class _Sample:
    key_expr = "kambara/test/state"
    encoding = "application/json"
    timestamp = None

    class payload:
        @staticmethod
        def to_bytes():
            return b"{}"


def test_a_recording_of_older_versions_reads_in_radians(tmp_path, caplog):
    """A file recorded before the state and the TCM2 sample carried radians
    (kambara.VehicleState/2, degrees, yaw 0..360; kambara.Tcm2Sample/1) reads back in this
    version's fields, as the replay of a recording needs; a version with no converter is kept
    undecoded (msg None, its bytes) with one warning, not silently dropped or misread."""
    import math

    import pytest
    from mcap.writer import Writer
    old = {"t_s": 5.0, "position_ned_m": [1.0, 2.0, 3.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0],
           "euler_deg": [10.0, -20.0, 250.0], "velocity_body_m_s": [0.5, 0.0, 0.0], "rate_body_rad_s": [0.0] * 3,
           "temperature_c": 20.0, "sd_position_m": [0.1] * 3, "sd_euler_deg": [0.5, 0.25, 2.0],
           "sd_velocity_body_m_s": [0.01] * 3, "sd_rate_body_rad_s": [0.001] * 3, "mode": "model"}
    path = tmp_path / "old.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        for version in (2, 1):
            sid = w.register_schema(name=f"kambara.VehicleState/{version}", encoding="jsonschema", data=b"{}")
            ch = w.register_channel(topic=f"kambara/kambara/state/v{version}", message_encoding="json",
                                    schema_id=sid)
            for k in range(2):
                w.add_message(ch, log_time=k, publish_time=k, data=json.dumps(old | {"t_s": 5.0 + k}).encode())
        sid = w.register_schema(name="kambara.Tcm2Sample/1", encoding="jsonschema", data=b"{}")
        ch = w.register_channel(topic="kambara/kambara/sensors/tcm2", message_encoding="json", schema_id=sid)
        w.add_message(ch, log_time=9, publish_time=9, data=json.dumps(
            {"t_s": 7.0, "heading_mag_deg": 300.0, "pitch_deg": 5.0, "roll_deg": -3.0,
             "field_body_ut": [20.0, 1.0, 40.0], "temperature_c": 21.0}).encode())
        w.finish()
    recs = list(read_mcap(path))
    v2 = [r.msg for r in recs if r.key.endswith("v2")]
    assert [m.t_s for m in v2] == [5.0, 6.0] and all(isinstance(m, VehicleState) for m in v2)
    assert v2[0].euler_rad == pytest.approx([math.radians(10.0), math.radians(-20.0), math.radians(-110.0)])
    assert v2[0].sd_euler_rad == pytest.approx([math.radians(a) for a in (0.5, 0.25, 2.0)])
    v1 = [r for r in recs if r.key.endswith("v1")]
    assert len(v1) == 2 and all(r.msg is None and json.loads(r.data)["euler_deg"] for r in v1)
    warnings = [r.getMessage() for r in caplog.records if "kambara.VehicleState/1" in r.getMessage()]
    assert len(warnings) == 1 and "this build reads version 3 and 2" in warnings[0]
    assert [r.msg.t_s for r in read_mcap(path, kinds=(VehicleState,)) if r.msg] == [5.0, 6.0]
    (tcm2,) = [r.msg for r in read_mcap(path, kinds=(Tcm2Sample,))]
    assert (tcm2.heading_mag_rad, tcm2.pitch_rad, tcm2.roll_rad) == \
        pytest.approx((5.235987756, 0.087266463, -0.052359878), abs=1e-9)
