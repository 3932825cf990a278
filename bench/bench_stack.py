"""The whole onboard stack at nominal rates (`kambara run --sim`), run twice in one
invocation: the baseline (today's design) and this tree. Per component and in total: CPU
(% of one core), resident memory (RSS, and PSS: shared pages split among the processes that
share them, so the sum is what the stack takes); the age of the state on Zenoh and of the
MAVLink ATTITUDE and ODOMETRY at 50, 25 and 10 Hz requested.

    .venv/bin/python bench/bench_stack.py [--seconds 90] [--baseline-tree DIR] [--record]

Baseline: by default this tree with ``estimator.output_predictor = false`` (the fused state
on the reorder window's horizon as ``<prefix>/state``), ``service.fork_server = false``
(every component a fresh interpreter) and ``service.realtime_priority = 0`` (every process at
normal scheduling); ``--baseline-tree DIR`` runs another checkout's
``kambara run`` instead (e.g. a ``git worktree`` of the commit before a change).

CPU and memory come from /proc (utime+stime, VmRSS, Pss of smaps_rollup) of the supervisor
and each component process, sampled every second after start-up. "stack" is everything that
runs on the vehicle; "world" (the simulator and its ADC1/TCM2 emulators, the hardware's
stand-in) is shown apart and left out of the stack's total.

Ages. A state's ``t_s`` is the sensor time of its MotionPak conversion: the receive time of
the conversion's first CAN frame less ``motionpak.latency_s`` (the emulator sends a
conversion's three frames in one burst, so first and last frame are within microseconds).
age = arrival (wall clock) - (t_s + latency_s). A MAVLink datagram's arrival is the kernel's
receive time of the bench's socket (SO_TIMESTAMPNS), what a ground station's network card sees:
this process's own wake-up and GIL waits (tens of ms at the tail on a loaded machine) are not
the bridge's. A Zenoh sample's arrival is when this process's callback runs. ATTITUDE carries
the state's body rates unchanged (float32), so each is matched to its VehicleState (this bench
subscribes to the state too); ODOMETRY carries the state's t_s as time_usec. The rate is asked
for with MAV_CMD_SET_MESSAGE_INTERVAL, as a ground station does.

Hops. Zenoh stamps each sample with its publisher's clock at the put (HLC, this machine's wall
clock), so the age splits into: CAN frame -> MotionPakSample put (the CAN driver), -> state put
(the hub's hop and the estimator), -> arrival (the hub's hop and the receiving process).

Memory over the run: the summed RSS and PSS at the end of each minute; growth from the second
minute to the last (``--only new --seconds 3600`` is the one-hour soak's figure, without
bench_soak's fault injector). Queues: the largest depth each one reports in its health
(EstimatorHealth.queue_depth: the estimator's inbox and reorder buffer; DriverHealth.extra
"*_depth": the MAVLink bridge's inbox, the recorder's queue) per minute, first minute beside
the last.

Targets: state on Zenoh p99 <= 2 ms; ATTITUDE and ODOMETRY p99 <=
15 ms at any rate up to 50 Hz; the stack <= 10 % of one core and <= 250 MB.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import struct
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
from gateway.contract.schema import DriverHealth, EstimatorHealth, MotionPakSample, VehicleState  # noqa: E402
from gateway.contract.service_kinds import ServiceHealth  # noqa: E402
from gateway.services.supervisor import set_realtime  # noqa: E402

TARGET_STATE_P99_MS = 2.0
TARGET_MAVLINK_P99_MS = 15.0
TARGET_CPU_PCT = 10.0
TARGET_MEM_MB = 250.0
RATES_HZ = (50.0, 25.0, 10.0)
CLK_TCK = os.sysconf("SC_CLK_TCK")
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)   # Linux's; Python does not export it
BASELINE_OVERLAY = ('extends = "kambara"\n\n[estimator]\noutput_predictor = false\n\n[service]\nfork_server = false\n'
                    'realtime_priority = 0\n')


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
    """(VmRSS, Pss) in kB."""
    rss = pss = 0.0
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = float(line.split()[1])
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                pss = float(line.split()[1])
    except OSError:
        pass
    return rss, pss


def descendants(root: int) -> list[int]:
    """Every process below ``root`` (from /proc's parent pids)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def pct(a, q) -> float:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if len(a) else float("nan")


class Gcs:
    """The bench's ground station: a UDP socket the bridge sends to (udpout), which asks for
    message rates with SET_MESSAGE_INTERVAL once it knows the bridge's address."""

    def __init__(self):
        from pymavlink.dialects.v20 import common as mav
        self.mav = mav
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.port = self.sock.getsockname()[1]
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self.peer = None

    def recv(self, timeout: float):
        """(the datagram's kernel receive time, its messages)."""
        self.sock.settimeout(timeout)
        try:
            data, anc, _, self.peer = self.sock.recvmsg(65536, socket.CMSG_SPACE(16))
        except socket.timeout:
            return time.time(), []
        t = time.time()
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
                sec, ns = struct.unpack("qq", raw[:16])
                t = sec + ns * 1e-9
        return t, self.parser.parse_buffer(data) or []

    def drain(self) -> None:
        self.sock.setblocking(False)
        try:
            while True:
                _, self.peer = self.sock.recvfrom(65536)
        except BlockingIOError:
            pass

    def set_rate(self, msgid: int, hz: float) -> None:
        mav = self.mav
        m = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msgid, 1e6 / hz,
                                             0, 0, 0, 0, 0)
        self.sock.sendto(m.pack(self.enc), self.peer)


def measure(tree: Path, config: str | None, args, label: str) -> dict:
    cfg = load_config()
    zep = f"tcp/127.0.0.1:{free_port()}"
    gcs = Gcs()
    rec = tempfile.mkdtemp(prefix="bench-stack-")
    cmd = [sys.executable, "-m", "gateway.cli", "run", "--sim", "--zenoh-listen", zep,
           "--mavlink", f"udpout:127.0.0.1:{gcs.port}"] + (["--config", config] if config else []) + \
        (["--record", rec] if args.record else []) + [a for w in args.without for a in ("--without", w)]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    stack = subprocess.Popen(cmd, cwd=tree, env=env, stderr=subprocess.DEVNULL, process_group=0,
                             preexec_fn=normal_scheduling)   # the stack sets its own (service.realtime_priority)
    try:
        return _measure(args, cfg, stack, zep, gcs, label)
    finally:
        stack.send_signal(signal.SIGTERM)
        stack.wait(10)


def normal_scheduling() -> None:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def connect(cfg, zep: str) -> Bus:
    """A client session on the stack's hub, once it listens."""
    for _ in range(100):
        try:
            return Bus.open(cfg.zenoh, mode="client", connect=[zep], listen=[])
        except Exception:
            time.sleep(0.2)
    raise SystemExit(f"no Zenoh hub on {zep}")


def wait_running(health: list, n: int, label: str, timeout_s: float = 90.0) -> float:
    """Until the last ServiceHealth shows ``n`` components running; the seconds it took."""
    t0 = time.monotonic()
    while not (health and len(health[-1].components) >= n and
               all(c["state"] == "running" for c in health[-1].components.values())):
        if time.monotonic() - t0 > timeout_s:
            raise SystemExit(f"{label}: the stack did not start")
        time.sleep(0.2)
    return time.monotonic() - t0


def _measure(args, cfg, stack, zep, gcs: Gcs, label: str) -> dict:
    mav = gcs.mav
    bus = connect(cfg, zep)
    health: list[ServiceHealth] = []
    bus.subscribe(ServiceHealth, health.append)
    queues: dict[int, dict[str, int]] = {}   # minute -> queue -> the largest depth reported in it

    def on_queues(depths: dict[str, int]) -> None:
        if measuring.is_set():
            m = queues.setdefault(int((time.monotonic() - w0) // 60), {})
            for q, n in depths.items():
                m[q] = max(m.get(q, 0), int(n))

    bus.subscribe(EstimatorHealth, lambda h: on_queues({f"estimator {k}": v for k, v in h.queue_depth.items()}))
    bus.subscribe(DriverHealth, lambda h: on_queues({f"{h.driver} {k.removesuffix('_depth')}": v
                                                     for k, v in h.extra.items() if k.endswith("depth")}))
    states: dict[tuple, tuple[float, float]] = {}   # float32 roll, pitch, rates -> (t_s, arrival)
    lock = threading.Lock()
    lat_sample: list[float] = []
    lat_state: list[float] = []
    put_sample: list[float] = []   # CAN frame -> the put of its MotionPakSample (Zenoh's stamp)
    put_state: list[float] = []
    measuring = threading.Event()
    lag = cfg.sensors.motionpak.latency_s

    def put_s(sample) -> float:
        ts = sample.timestamp
        return ts.get_time().timestamp() if ts is not None else math.nan

    def on_state(_key_expr: str, s: VehicleState | None, sample) -> None:
        now = time.time()
        if not isinstance(s, VehicleState):
            return
        key = _key(s.euler_rad[0], s.euler_rad[1], *s.rate_body_rad_s)
        with lock:
            states[key] = (s.t_s, now)
        if measuring.is_set():
            lat_state.append(now - (s.t_s + lag))
            put_state.append(put_s(sample) - (s.t_s + lag))

    def on_sample(_key_expr: str, m: MotionPakSample | None, sample) -> None:
        now = time.time()
        if measuring.is_set() and isinstance(m, MotionPakSample):
            lat_sample.append(now - (m.t_s + lag))
            put_sample.append(put_s(sample) - (m.t_s + lag))

    bus.subscribe_any(VehicleState.KEY, on_state)
    bus.subscribe_any(MotionPakSample.KEY, on_sample)
    up_s = wait_running(health, 5 - len(args.without), label)
    time.sleep(5.0)   # imports done, filters converged
    pids = {name: c["pid"] for name, c in health[-1].components.items()}
    pids["supervisor"] = stack.pid
    for pid in descendants(stack.pid):   # a process that is no component: the fork server
        if pid not in pids.values():
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            pids[cmd[2].decode().rsplit(".", 1)[-1] if len(cmd) > 2 else str(pid)] = pid
    print(f"[{label}] stack up in {up_s:.1f} s; measuring {args.seconds:.0f} s "
          f"({', '.join(f'{n} {p}' for n, p in sorted(pids.items()))})", flush=True)

    att: dict[float, list[float]] = {hz: [] for hz in RATES_HZ}
    odo: dict[float, list[float]] = {hz: [] for hz in RATES_HZ}
    unmatched = 0
    pending: list[tuple[float, float, tuple]] = []    # ATTITUDE that came before the bench saw its state
    gcs.drain()
    c0 = {n: cpu_s(p) for n, p in pids.items()}
    w0 = time.monotonic()
    measuring.set()
    peak = {"stack": [0.0, 0.0], "world": [0.0, 0.0]}
    per_minute: dict[int, list[float]] = {}   # the stack's RSS, PSS (kB) at the end of each minute
    next_sample = w0
    seg_s = args.seconds / len(RATES_HZ)
    seg = -1
    while time.monotonic() - w0 < args.seconds:
        k = min(len(RATES_HZ) - 1, int((time.monotonic() - w0) / seg_s))
        if k != seg and gcs.peer is not None:
            seg = k
            for mid in (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_ODOMETRY):
                gcs.set_rate(mid, RATES_HZ[seg])
            settle = time.monotonic() + 0.5
        t_rx, msgs = gcs.recv(0.2)
        if seg >= 0 and time.monotonic() >= settle:
            hz = RATES_HZ[seg]
            for m in msgs:
                typ = m.get_type()
                if typ == "ATTITUDE":
                    pending.append((hz, t_rx, _key(m.roll, m.pitch, m.rollspeed, m.pitchspeed, m.yawspeed)))
                elif typ == "ODOMETRY":
                    odo[hz].append(t_rx - (m.time_usec * 1e-6 + lag))
        still = []
        for hz, t_a, key in pending:
            with lock:
                hit = states.get(key)
            if hit is not None:
                att[hz].append(t_a - (hit[0] + lag))
            elif time.time() - t_a < 0.5:
                still.append((hz, t_a, key))
            else:
                unmatched += 1
        pending = still
        if time.monotonic() >= next_sample:
            next_sample += 1.0
            tot = {"stack": [0.0, 0.0], "world": [0.0, 0.0]}
            for n, p in pids.items():
                rss, pss = mem_kb(p)
                t = tot["world" if n == "world" else "stack"]
                t[0] += rss
                t[1] += pss
            for k2 in tot:
                peak[k2] = [max(a, b) for a, b in zip(peak[k2], tot[k2])]
            minute = int((time.monotonic() - w0) // 60)
            per_minute[minute] = tot["stack"]          # the minute's last sample
            with lock:   # keep the match table small
                if len(states) > 5000:
                    for k2 in list(states)[:-2000]:
                        del states[k2]
    wall = time.monotonic() - w0
    measuring.clear()
    restarts = {n: c["restarts"] for n, c in health[-1].components.items() if c["restarts"]}
    bus.close()
    procs = {}
    for n, p in sorted(pids.items()):
        c1 = cpu_s(p)
        cpu = 100.0 * (c1 - c0[n]) / wall if c1 is not None and c0[n] is not None else float("nan")
        rss, pss = mem_kb(p)
        procs[n] = (cpu, rss / 1024, pss / 1024)
    return {"procs": procs, "peak_mb": {k: [v / 1024 for v in peak[k]] for k in peak},
            "per_minute_mb": {m: [v / 1024 for v in t] for m, t in sorted(per_minute.items())},
            "state_ms": np.array(lat_state) * 1e3, "sample_ms": np.array(lat_sample) * 1e3,
            "state_put_ms": np.array(put_state) * 1e3, "sample_put_ms": np.array(put_sample) * 1e3,
            "att_ms": {hz: np.array(v) * 1e3 for hz, v in att.items()},
            "odo_ms": {hz: np.array(v) * 1e3 for hz, v in odo.items()},
            "unmatched": unmatched, "restarts": restarts, "queues": queues}


def report(results: dict[str, dict]) -> None:
    labels = list(results)
    names = sorted({n for r in results.values() for n in r["procs"]})
    head = "".join(f"{lb + ' CPU %':>16}{'RSS MB':>9}{'PSS MB':>9}" for lb in labels)
    print(f"\n{'component':<12}{head}")
    tot = {}
    for n in names:
        line = f"{n:<12}"
        for lb in labels:
            cpu, rss, pss = results[lb]["procs"].get(n, (float("nan"),) * 3)
            line += f"{cpu:>16.1f}{rss:>9.1f}{pss:>9.1f}"
            if n != "world" and math.isfinite(cpu):
                t = tot.setdefault(lb, [0.0, 0.0, 0.0])
                t[0] += cpu
        print(line)
    line = f"{'stack':<12}"
    for lb in labels:
        pk = results[lb]["peak_mb"]["stack"]
        line += f"{tot.get(lb, [math.nan])[0]:>16.1f}{pk[0]:>9.1f}{pk[1]:>9.1f}"
    print(line + "   (stack: world excluded; memory the peak of the 1 s sums)")
    for lb in labels:
        r = results[lb]
        cpu, (rss, pss) = tot.get(lb, [math.nan])[0], r["peak_mb"]["stack"]
        print(f"  {lb:<9} CPU {cpu:.1f} % of one core (target <= {TARGET_CPU_PCT:.0f}: ratio "
              f"{cpu / TARGET_CPU_PCT:.2f}); memory RSS {rss:.0f} MB, PSS {pss:.0f} MB (target <= "
              f"{TARGET_MEM_MB:.0f}: ratio RSS {rss / TARGET_MEM_MB:.2f}, PSS {pss / TARGET_MEM_MB:.2f})")
        pm = r["per_minute_mb"]
        if len(pm) >= 3:   # a soak's figure: growth from minute 5 (the second of a short run) to the last
            m0 = 5 if max(pm) >= 10 else min(pm) + 1
            first, last = pm[m0], pm[max(pm)]
            print(f"  {lb:<9} memory over the run: minute {m0} RSS {first[0]:.0f} PSS {first[1]:.0f} MB, minute "
                  f"{max(pm)} RSS {last[0]:.0f} PSS {last[1]:.0f} MB: growth RSS {100 * (last[0] / first[0] - 1):+.1f} %"
                  f", PSS {100 * (last[1] / first[1] - 1):+.1f} % (target <= 5 %)")
        qs = r.get("queues", {})
        if qs:   # the largest depth each queue reported, in the first minute measured and in the last
            names_q = sorted({q for m in qs.values() for q in m})
            a, b = qs[min(qs)], qs[max(qs)]
            grew = [q for q in names_q if b.get(q, 0) > max(2 * a.get(q, 0), 10)]
            print(f"  {lb:<9} queues, largest depth in minute {min(qs)} / {max(qs)} / the run: " + ", ".join(
                f"{q} {a.get(q, 0)}/{b.get(q, 0)}/{max(m.get(q, 0) for m in qs.values())}" for q in names_q)
                + (f": GROWING {', '.join(grew)}" if grew else ": none grows"))
    print(f"\n{'age, ms':<34}" + "".join(f"{lb + ' p50':>14}{'p99':>8}" for lb in labels))

    def row(title, pick, target=None):
        line = f"{title:<34}"
        for lb in labels:
            a = pick(results[lb])
            line += f"{pct(a, 50):>14.1f}{pct(a, 99):>8.1f}"
        if target is not None:
            a = pick(results[labels[-1]])
            line += f"   {labels[-1]} p99 vs {target:g} ms: {pct(a, 99) / target:.2f}"
        print(line)

    row("CAN frame -> MotionPakSample put", lambda r: r.get("sample_put_ms", []))
    row("CAN frame -> MotionPakSample", lambda r: r["sample_ms"])
    row("CAN frame -> state put", lambda r: r.get("state_put_ms", []))
    row("CAN frame -> state on Zenoh", lambda r: r["state_ms"], TARGET_STATE_P99_MS)
    for hz in RATES_HZ:
        row(f"CAN frame -> ATTITUDE at {hz:.0f} Hz", lambda r, hz=hz: r["att_ms"][hz], TARGET_MAVLINK_P99_MS)
        row(f"CAN frame -> ODOMETRY at {hz:.0f} Hz", lambda r, hz=hz: r["odo_ms"][hz], TARGET_MAVLINK_P99_MS)
    for lb in labels:
        r = results[lb]
        n = {hz: (len(r["att_ms"][hz]), len(r["odo_ms"][hz])) for hz in RATES_HZ}
        print(f"  {lb}: ATTITUDE/ODOMETRY received per rate {n}, {r['unmatched']} ATTITUDE not matched"
              + (f"; restarts during the run: {json.dumps(r['restarts'])}" if r["restarts"] else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=90.0, help="measurement window per stack after start-up")
    ap.add_argument("--baseline-tree", help="the baseline is this checkout's kambara run (default: this tree "
                                            "with estimator.output_predictor = false)")
    ap.add_argument("--only", choices=("baseline", "new"), help="run one of the two")
    ap.add_argument("--record", action="store_true", help="with --record (MCAP) as well")
    ap.add_argument("--without", action="append", default=[], help="leave a component out (kambara run --without)")
    ap.add_argument("--subscriber-priority", type=int, default=None,
                    help="SCHED_FIFO of this bench's subscriber, as a controller on the vehicle would run "
                         "(default: service.realtime_priority; 0: normal scheduling)")
    args = ap.parse_args()
    prio = load_config().service.realtime_priority if args.subscriber_priority is None else args.subscriber_priority
    why = set_realtime(prio)   # before any Bus opens: Zenoh's threads inherit it
    print(f"subscriber: {'SCHED_FIFO ' + str(prio) if prio > 0 and not why else 'normal scheduling'}")
    with tempfile.TemporaryDirectory() as d:
        overlay = Path(d) / "baseline.toml"
        overlay.write_text(BASELINE_OVERLAY)
        runs = {"baseline": (Path(args.baseline_tree).resolve(), None) if args.baseline_tree else (REPO, str(overlay)),
                "new": (REPO, None)}
        results = {}
        for label, (tree, config) in runs.items():
            if args.only in (None, label):
                results[label] = measure(tree, config, args, label)
        report(results)


if __name__ == "__main__":
    main()
