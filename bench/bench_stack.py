"""The whole onboard stack at nominal rates (`kambara run --sim`): CPU (% of one core) and
peak memory per component and in total, and the end-to-end latency from a CAN frame's
arrival to the MAVLink ATTITUDE that reflects it (p50, p99).

    .venv/bin/python bench/bench_stack.py [--seconds 180] [--record]

CPU and memory come from /proc (utime+stime, VmRSS, VmHWM) of the supervisor and each
component process, sampled every second after start-up. "stack" is everything that runs
on the vehicle; "world" (the simulator and its ADC1/TCM2 emulators, the hardware's
stand-in) is shown apart and left out of the stack's total.

Latency: the ATTITUDE carries the state's body rates unchanged (float32), so each ATTITUDE
is matched to the VehicleState it was built from (the bench subscribes to the state too),
and the state's ``t_s`` is the sensor time of the MotionPak conversion it fused: the
kernel receive time of that conversion's first CAN frame less the configured latency.
latency = ATTITUDE arrival (bench's UDP socket, wall clock) - (t_s + motionpak.latency_s).
The state's own latency (Zenoh, bench as a client of the vehicle's hub) is shown too.

The estimator holds every sample ``estimator.reorder_window_s`` (100 ms) to fuse the late
TCM2 words in sensor-time order, so that window is the floor of the latency; the breakdown
shows the driver's part and the state's.

Ratios are to budgets of the vehicle computer (2 cores): the stack within one core
(CPU_BUDGET_PCT), 1 GB of memory (MEM_BUDGET_MB), and frame to ATTITUDE at p99 within the
reorder window + 20 ms (LATENCY_MARGIN_S); below 1 is within the budget.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gateway.contract.bus import Bus  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from gateway.contract.schema import MotionPakSample, VehicleState  # noqa: E402
from gateway.contract.service_kinds import ServiceHealth  # noqa: E402

CPU_BUDGET_PCT = 100.0
MEM_BUDGET_MB = 1024.0
LATENCY_MARGIN_S = 0.020     # beyond the estimator's reorder window: two MotionPak periods
CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _key(*values: float) -> tuple:
    """ATTITUDE carries the state's values as float32: match on them."""
    return tuple(np.float32(values).tolist())


def cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(f[11]) + int(f[12])) / CLK_TCK


def mem_kb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) in kB."""
    rss = hwm = 0.0
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = float(line.split()[1])
            elif line.startswith("VmHWM:"):
                hwm = float(line.split()[1])
    except OSError:
        pass
    return rss, hwm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=180.0, help="measurement window after start-up")
    ap.add_argument("--record", action="store_true", help="with --record (MCAP) as well")
    ap.add_argument("--without", action="append", default=[], help="leave a component out (kambara run --without)")
    args = ap.parse_args()
    cfg = load_config()
    zep = f"tcp/127.0.0.1:{free_port()}"
    mport = free_port(socket.SOCK_DGRAM)
    rec = tempfile.mkdtemp(prefix="bench-stack-")
    cmd = [sys.executable, "-m", "gateway.cli", "run", "--sim", "--zenoh-listen", zep,
           "--mavlink", f"udpout:127.0.0.1:{mport}"] + (["--record", rec] if args.record else []) + \
        [a for w in args.without for a in ("--without", w)]
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", mport))
    gcs.settimeout(0.2)
    stack = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.DEVNULL, process_group=0)
    try:
        run(args, cfg, stack, zep, gcs)
    finally:
        stack.send_signal(signal.SIGTERM)
        stack.wait(10)


def run(args, cfg, stack, zep, gcs) -> None:
    from pymavlink.dialects.v20 import common as mav
    bus = None
    for _ in range(100):
        try:
            bus = Bus.open(cfg.zenoh, mode="client", connect=[zep], listen=[])
            break
        except Exception:
            time.sleep(0.2)
    health: list[ServiceHealth] = []
    bus.subscribe(ServiceHealth, health.append)
    states: dict[tuple, tuple[float, float]] = {}   # float32 roll, pitch, rates -> (t_s, arrival)
    lock = threading.Lock()
    lat_sample: list[float] = []
    measuring = threading.Event()

    def on_state(s: VehicleState) -> None:
        key = _key(math.radians(s.euler_deg[0]), math.radians(s.euler_deg[1]), *s.rate_body_rad_s)
        with lock:
            states[key] = (s.t_s, time.time())

    def on_sample(m: MotionPakSample) -> None:
        if measuring.is_set():
            lat_sample.append(time.time() - m.t_s)

    bus.subscribe(VehicleState, on_state)
    bus.subscribe(MotionPakSample, on_sample)
    t0 = time.monotonic()
    while not (health and len(health[-1].components) >= 5 - len(args.without) and
               all(c["state"] == "running" for c in health[-1].components.values())):
        if time.monotonic() - t0 > 60:
            raise SystemExit("the stack did not start")
        time.sleep(0.2)
    time.sleep(5.0)   # imports done, filters converged
    pids = {name: c["pid"] for name, c in health[-1].components.items()}
    pids["supervisor"] = stack.pid
    print(f"stack up in {time.monotonic() - t0:.1f} s; measuring {args.seconds:.0f} s "
          f"({', '.join(f'{n} {p}' for n, p in sorted(pids.items()))})")

    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    lat_att, lat_state, n_att, unmatched = [], [], 0, 0
    pending: list[tuple[float, tuple]] = []    # ATTITUDE that came before the bench saw its state
    lag = cfg.sensors.motionpak.latency_s
    gcs.setblocking(False)
    try:
        while gcs.recv(65536):   # what queued up during start-up is not latency
            pass
    except BlockingIOError:
        pass
    gcs.settimeout(0.2)
    measuring.set()
    c0 = {n: cpu_s(p) for n, p in pids.items()}
    w0 = time.monotonic()
    peak_total_kb = {"stack": 0.0, "world": 0.0}
    next_sample = w0
    while time.monotonic() - w0 < args.seconds:
        try:
            data = gcs.recv(65536)
            t_rx = time.time()
        except socket.timeout:
            data = b""
        for m in (parser.parse_buffer(data) or []) if data else []:
            if m.get_type() == "ATTITUDE":
                n_att += 1
                pending.append((t_rx, _key(m.roll, m.pitch, m.rollspeed, m.pitchspeed, m.yawspeed)))
        still = []
        for t_a, key in pending:
            with lock:
                hit = states.get(key)
            if hit is not None:
                lat_att.append(t_a - (hit[0] + lag))
                lat_state.append(hit[1] - (hit[0] + lag))
            elif time.time() - t_a < 0.5:
                still.append((t_a, key))
            else:
                unmatched += 1
        pending = still
        if time.monotonic() >= next_sample:
            next_sample += 1.0
            tot = {"stack": 0.0, "world": 0.0}
            for n, p in pids.items():
                tot["world" if n == "world" else "stack"] += mem_kb(p)[0]
            for k in tot:
                peak_total_kb[k] = max(peak_total_kb[k], tot[k])
            with lock:   # keep the match table small
                if len(states) > 5000:
                    for k in list(states)[:-2000]:
                        del states[k]
    wall = time.monotonic() - w0
    measuring.clear()
    restarts = {n: c["restarts"] for n, c in health[-1].components.items() if c["restarts"]}
    bus.close()

    print(f"\n{'component':<12}{'CPU % core':>11}{'RSS MB':>9}{'peak MB':>9}")
    total_cpu = world_cpu = 0.0
    for n, p in sorted(pids.items()):
        c1 = cpu_s(p)
        pct = 100.0 * (c1 - c0[n]) / wall if c1 is not None and c0[n] is not None else float("nan")
        rss, hwm = mem_kb(p)
        print(f"{n:<12}{pct:>11.1f}{rss / 1024:>9.1f}{hwm / 1024:>9.1f}")
        if n == "world":
            world_cpu += pct
        else:
            total_cpu += pct
    stack_mb = peak_total_kb["stack"] / 1024
    print(f"{'stack':<12}{total_cpu:>11.1f}{'':>9}{stack_mb:>9.1f}   (peak of the summed RSS, world excluded)")
    print(f"{'world (sim)':<12}{world_cpu:>11.1f}{'':>9}{peak_total_kb['world'] / 1024:>9.1f}")
    print(f"\nCPU   {total_cpu:.1f} % of one core   ratio vs {CPU_BUDGET_PCT:.0f} % budget: "
          f"{total_cpu / CPU_BUDGET_PCT:.2f}")
    print(f"memory peak {stack_mb:.0f} MB   ratio vs {MEM_BUDGET_MB:.0f} MB budget: {stack_mb / MEM_BUDGET_MB:.2f}")
    window_ms = cfg.estimator.reorder_window_s * 1e3
    budget_ms = window_ms + LATENCY_MARGIN_S * 1e3
    if lat_att:
        a, st = np.array(lat_att) * 1e3, np.array(lat_state) * 1e3
        d = (np.array(lat_sample) - lag) * 1e3
        p50, p99 = np.percentile(a, [50, 99])
        print(f"\nCAN frame -> MAVLink ATTITUDE: p50 {p50:.1f} ms  p99 {p99:.1f} ms  max {a.max():.1f} ms "
              f"({len(a)} of {n_att} ATTITUDE matched to their state, {unmatched} not)")
        print(f"  of which  CAN frame -> MotionPakSample on Zenoh (driver): p50 {np.percentile(d, 50):.2f} ms"
              f"  p99 {np.percentile(d, 99):.2f} ms")
        print(f"            CAN frame -> VehicleState on Zenoh: p50 {np.percentile(st, 50):.1f} ms  p99 "
              f"{np.percentile(st, 99):.1f} ms  (estimator.reorder_window_s = {window_ms:.0f} ms holds "
              f"every sample that long, for the TCM2's {cfg.sensors.tcm2.latency_s * 1e3:.0f} ms)")
        print(f"  ratio p99 vs budget (reorder window + {LATENCY_MARGIN_S * 1e3:.0f} ms = {budget_ms:.0f} ms): "
              f"{p99 / budget_ms:.2f};  processing beyond the window p50 {p50 - window_ms:.1f} ms "
              f"p99 {p99 - window_ms:.1f} ms")
    else:
        print(f"no ATTITUDE matched a state ({n_att} received)")
    if restarts:
        print(f"restarts during the run: {json.dumps(restarts)}")


if __name__ == "__main__":
    main()
