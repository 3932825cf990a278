"""MAVLink bridge bench: messages per second sustained, and state-on-Zenoh -> MAVLink latency.

The bridge runs in its own process (its own Zenoh peer), as in service. This process publishes
VehicleState on a second Zenoh peer and receives the bridge's MAVLink on a UDP socket.

1. Throughput: every state-driven message (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
   GLOBAL_POSITION_INT, ODOMETRY, VFR_HUD) set to "every state" with SET_MESSAGE_INTERVAL, states
   published as fast as this process can; MAVLink messages received per second.
   Baseline: pymavlink alone packing ATTITUDE and sending it over UDP in a loop (the ceiling of
   any pymavlink bridge on this machine); ratio = bridge / baseline.
2. Latency: states at 100 Hz, each carrying its sequence number in the roll angle; time from the
   publish call to the ATTITUDE datagram arriving, p50 and p99.
   Baseline: the same VehicleState from publish to a Zenoh subscriber in another process (what the
   transport alone costs); ratio = bridge / baseline.

    .venv/bin/python bench/bench_mavlink.py [--seconds 5]
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing as mp
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.services.mavlink import mavlink as mav  # noqa: E402  (sets MAVLINK20)

STATE_MSGS = (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
              mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
              mav.MAVLINK_MSG_ID_ODOMETRY, mav.MAVLINK_MSG_ID_VFR_HUD)


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bridge_proc(zenoh_ep: str, udp_port: int, workdir: str, stop, ready) -> None:
    from gateway.contract.bus import Bus
    from gateway.contract.config import load_config
    from gateway.services.mavlink.bridge import Bridge
    cfg = load_config()
    cfg = cfg.replace(mavlink=dataclasses.replace(cfg.mavlink, endpoints=(f"udpout:127.0.0.1:{udp_port}",),
                                                  params_file=f"{workdir}/p.toml"))
    bus = Bus.open(cfg.zenoh, listen=[zenoh_ep])
    b = Bridge(cfg, bus).open()
    ready.set()
    while not stop.is_set():
        b.step()
    b.close()
    bus.close()


def _zenoh_echo_proc(zenoh_ep: str, udp_port: int, stop, ready) -> None:
    """Baseline: a Zenoh subscriber that forwards the roll of each state to a UDP socket."""
    from gateway.contract.bus import Bus
    from gateway.contract.config import load_config
    from gateway.contract.schema import VehicleState
    cfg = load_config()
    bus = Bus.open(cfg.zenoh, listen=[zenoh_ep])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus.subscribe(VehicleState, lambda st: s.sendto(repr(st.euler_rad[0]).encode(), ("127.0.0.1", udp_port)))
    ready.set()
    stop.wait()
    bus.close()


ROLL_TAG_RAD = 1e-4   # 10 000 states in one radian, each well apart in float32


def _state(k: int, roll_rad: float):
    from gateway.contract.schema import VehicleState
    return VehicleState(time.time(), [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0], [roll_rad, 0.0, math.pi / 2],
                        [0.5, 0.0, 0.0], [0.0, 0.0, 0.01], 20.0, [0.1] * 3, [0.002] * 3, [0.01] * 3, [0.001] * 3)


class Receiver(threading.Thread):
    def __init__(self, port: int, parse: bool = True):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.parse = parse
        self.count = 0
        self.arrivals: list[tuple[float, object]] = []
        self.keep = False
        self.stop = threading.Event()
        self.addr = None

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, self.addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            t = time.monotonic()
            if not self.parse:
                self.arrivals.append((t, data))
                continue
            for m in self.parser.parse_buffer(data) or []:
                self.count += 1
                if self.keep and m.get_type() == "ATTITUDE":
                    self.arrivals.append((t, m.roll))


def command(sock: socket.socket, addr, cmd: int, *p: float) -> None:
    enc = mav.MAVLink(None, 255, 190)
    args = list(p) + [0.0] * (7 - len(p))
    sock.sendto(mav.MAVLink_command_long_message(1, 1, cmd, 0, *args).pack(enc), addr)


def baseline_pymavlink(seconds: float) -> float:
    port = free_port(socket.SOCK_DGRAM)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mav.MAVLink(None, 1, 1)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        tx.sendto(mav.MAVLink_attitude_message(n, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(enc), ("127.0.0.1", port))
        n += 1
        if n % 64 == 0:   # keep the socket buffer drained, as a receiver would
            rx.setblocking(False)
            try:
                while True:
                    rx.recv(65536)
            except BlockingIOError:
                pass
    return n / (time.perf_counter() - t0)


def percentiles(lat_s: list[float]) -> tuple[float, float]:
    a = np.asarray(lat_s) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def _publish_paced(bus, n: int, rate_hz: float = 100.0) -> dict[int, float]:
    """Publish n states at rate_hz, roll i * ROLL_TAG_RAD tagging state i; returns i -> send time."""
    sent: dict[int, float] = {}
    start = time.monotonic()
    for i in range(n):
        due = start + i / rate_hz
        while time.monotonic() < due:
            time.sleep(max(0.0, due - time.monotonic()) / 2)
        sent[i] = time.monotonic()
        bus.publish(_state(i, i * ROLL_TAG_RAD))
    return sent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args(argv)

    from gateway.contract.bus import Bus
    from gateway.contract.config import load_config
    import tempfile

    cfg = load_config()
    ctx = mp.get_context("spawn")
    workdir = tempfile.mkdtemp()

    # ------------------------------------------------------------ the bridge
    zenoh_ep = f"tcp/127.0.0.1:{free_port()}"
    udp_port = free_port(socket.SOCK_DGRAM)
    rx = Receiver(udp_port)
    rx.start()
    stop, ready = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_bridge_proc, args=(zenoh_ep, udp_port, workdir, stop, ready))
    proc.start()
    ready.wait(20)
    bus = Bus.open(cfg.zenoh, connect=[zenoh_ep])
    time.sleep(0.5)
    while rx.addr is None:
        time.sleep(0.05)
    for mid in STATE_MSGS:
        command(rx.sock, rx.addr, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 100)  # 10 kHz: every state
    time.sleep(0.3)

    # throughput: offered state rates stepped up. The bridge sends the due messages once per
    # loop pass from the newest state, so above its pass rate states coalesce (no backlog);
    # "kept up" = its output stopped within 0.3 s of the last state (nothing queued behind).
    sweep = []
    for rate in (250, 500, 1000, 2000, 4000, 8000):
        c0, t0 = rx.count, time.monotonic()
        k = 0
        while time.monotonic() - t0 < args.seconds / 2:
            wait = t0 + k / rate - time.monotonic()
            if wait > 0:
                time.sleep(wait)                # sleeping leaves the GIL to the receiver thread
            bus.publish(_state(k, 0.0))
            k += 1
        t_end = time.monotonic()
        last, lag = -1, 0.0
        while rx.count != last:
            last = rx.count
            time.sleep(0.1)
        lag = time.monotonic() - t_end - 0.1
        # everything the bridge sent for this level, over the time the states were offered
        sweep.append((k / (t_end - t0), (rx.count - c0) / (t_end - t0), lag))
        if lag > 0.3:
            break
    kept = [s for s in sweep if s[2] <= 0.3]
    msgs = max(s[1] for s in kept) if kept else 0.0

    # latency: 100 Hz, sequence number in the roll
    rx.keep = True
    n = int(args.seconds * 100)
    sent = _publish_paced(bus, n)
    time.sleep(0.5)
    rx.keep = False
    lat = []
    for t, roll in rx.arrivals:
        i = int(round(roll / ROLL_TAG_RAD))
        if i in sent:
            lat.append(t - sent.pop(i))
    p50, p99 = percentiles(lat)
    stop.set()
    proc.join(5)
    bus.close()
    rx.stop.set()

    # ------------------------------------------------------------ baselines
    base_rate = baseline_pymavlink(min(2.0, args.seconds))
    zenoh_ep = f"tcp/127.0.0.1:{free_port()}"
    udp_port = free_port(socket.SOCK_DGRAM)
    erx = Receiver(udp_port, parse=False)
    erx.start()
    stop, ready = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_zenoh_echo_proc, args=(zenoh_ep, udp_port, stop, ready))
    proc.start()
    ready.wait(20)
    bus = Bus.open(cfg.zenoh, connect=[zenoh_ep])
    time.sleep(0.5)
    sent = _publish_paced(bus, n)
    time.sleep(0.5)
    blat = []
    for t, data in erx.arrivals:
        i = int(round(float(data) / ROLL_TAG_RAD))
        if i in sent:
            blat.append(t - sent.pop(i))
    b50, b99 = percentiles(blat)
    stop.set()
    proc.join(5)
    bus.close()
    erx.stop.set()

    cpus = os.cpu_count()
    print(f"machine: {cpus} CPUs; bridge in its own process, publisher and receiver in this one")
    for offered, out, lag in sweep:
        print(f"  offered {offered:6.0f} states/s -> {out:7.0f} msg/s out ({out / len(STATE_MSGS):5.0f} state "
              f"batches/s), output ended {lag:4.2f} s after the input")
    print(f"throughput: {msgs:8.0f} MAVLink msg/s sustained (6 state-driven messages per loop pass, "
          f"from the newest state)")
    print(f"baseline  : {base_rate:8.0f} msg/s pymavlink pack+sendto alone  ratio bridge/baseline = "
          f"{msgs / base_rate:.2f}")
    print(f"latency   : state publish -> ATTITUDE received  p50 {p50:6.2f} ms  p99 {p99:6.2f} ms "
          f"({len(lat)}/{n} matched)")
    print(f"baseline  : state publish -> Zenoh subscriber   p50 {b50:6.2f} ms  p99 {b99:6.2f} ms "
          f"({len(blat)}/{n})  ratio p50 {p50 / b50:.2f}, p99 {p99 / b99:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
