"""Soak: `kambara run --sim --record` for --duration seconds under a fault injector.

    sudo python bench/bench_soak.py --duration 3600 [--period 10]

It runs in its own network and mount namespace (``unshare -nm``, so root; the stack's fixed
ports 7447 and 14550 are private to it) with the recording on a small tmpfs, and cycles,
one fault every ``--period`` seconds, through:

- bad samples from a tether client: a null thrust and depth, 200 thrusts of 1e9 N, depths of
  +/-1e6 m, a MotionPak sample 1e6 s in the future, and a ParamChange of vehicle.mass_kg;
- a flood: 20000 undecodable thrust payloads as fast as the client can put them;
- SIGKILL, then SIGSTOP (SIGCONT after 5 s), of each component in turn;
- a full disk: the recording's file system filled, then freed a period later.

It prints, per minute, the states received and the worst state age (wall clock less the
state's sensor time, at arrival), and at the end: resets, restarts and hangs per component,
the largest RSS of each, how long each hang took to be caught, every refused sample counted by
the estimator beside what was injected, and the STATUSTEXTs a ground station received.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
COMPONENTS = ("can", "tcm2", "estimator", "bridge", "recorder", "world")
NS_FLAG = "KAMBARA_SOAK_IN_NS"


def _reexec_in_namespace(args) -> int:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        print("bench_soak: needs root and unshare (a private network and mount namespace)", file=sys.stderr)
        return 2
    rec = Path(tempfile.mkdtemp(prefix="kambara-soak-"))
    inner = (f"ip link set lo up && mount -t tmpfs -o size={args.disk_mb}m tmpfs {rec} && "
             f"exec {sys.executable} {Path(__file__).resolve()} --rec {rec} " + " ".join(sys.argv[1:]))
    return subprocess.call(["unshare", "-nm", "sh", "-c", inner], env=dict(os.environ, **{NS_FLAG: "1"}))


class Totals:
    """Counters of the estimator, which restarts from zero: the last report of each life
    (told apart by EstimatorHealth.started, which names its start and its gap), summed."""

    def __init__(self):
        self.lives: dict[str, dict] = {}

    def update(self, life: str, now: dict) -> None:
        self.lives[life] = dict(now)

    def total(self) -> Counter:
        out: Counter = Counter()
        for counts in self.lives.values():
            out.update(counts)
        return out


class Monitor:
    def __init__(self, bus):
        from gateway.contract.schema import DriverHealth, EstimatorHealth, VehicleState
        from gateway.contract.service_kinds import ServiceEvent, ServiceHealth
        self.t0 = time.monotonic()
        self.lock = threading.Lock()
        self.per_minute: dict[int, list] = defaultdict(lambda: [0, 0.0])   # states, worst age
        self.worst_age = 0.0
        self.last_state_rx = None
        self.longest_gap = (0.0, 0.0)          # s without a current state, at (bench time)
        self.rejected = Totals()
        self.resets = {"resets": 0, "invalid_states": Totals()}
        self.events: list = []
        self.service = None
        self.rss: dict[str, int] = defaultdict(int)
        self.recorder = None
        bus.subscribe(VehicleState, self.on_state)
        bus.subscribe(EstimatorHealth, self.on_estimator)
        bus.subscribe(ServiceHealth, self.on_service)
        bus.subscribe(ServiceEvent, self.on_event)
        bus.subscribe(DriverHealth, self.on_driver, name="recorder")

    def on_state(self, st) -> None:
        now = time.monotonic()
        age = time.time() - st.t_s
        with self.lock:
            m = self.per_minute[int((now - self.t0) // 60)]
            m[0] += 1
            m[1] = max(m[1], age)
            self.worst_age = max(self.worst_age, age)
            if age < 0.5 and st.valid:   # current: the gap since the last current state
                if self.last_state_rx is not None and now - self.last_state_rx > self.longest_gap[0]:
                    self.longest_gap = (now - self.last_state_rx, self.last_state_rx - self.t0)
                self.last_state_rx = now

    def on_estimator(self, h) -> None:
        with self.lock:
            self.rejected.update(h.started, h.input_rejected)
            self.resets["resets"] = max(self.resets["resets"], h.resets)   # a resume carries the count on
            self.resets["invalid_states"].update(h.started, {"n": h.invalid_states})

    def on_service(self, h) -> None:
        with self.lock:
            self.service = h
        for name, c in h.components.items():
            pid = c.get("pid")
            if pid:
                try:
                    with open(f"/proc/{pid}/status") as f:
                        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
                    self.rss[name] = max(self.rss[name], kb)
                except (OSError, StopIteration, ValueError):
                    pass

    def on_event(self, ev) -> None:
        with self.lock:
            self.events.append((time.monotonic() - self.t0, ev))

    def on_driver(self, h) -> None:
        self.recorder = h

    def pid(self, name: str) -> int | None:
        with self.lock:
            c = (self.service.components if self.service else {}).get(name, {})
        return c.get("pid")


class Gcs(threading.Thread):
    """A ground station on the bridge's default endpoint: counts STATUSTEXTs."""

    def __init__(self):
        super().__init__(daemon=True)
        from pymavlink import mavutil
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:14550", source_system=255, source_component=190)
        self.texts: list[str] = []
        self.stop = threading.Event()

    def run(self) -> None:
        last_hb = 0.0
        while not self.stop.is_set():
            if time.monotonic() - last_hb > 1.0:
                last_hb = time.monotonic()
                try:
                    self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)
                except OSError:
                    pass
            m = self.conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
            if m is not None:
                self.texts.append(m.text)


def bad_samples(bus, injected: Counter) -> None:
    import dataclasses
    import zenoh
    from gateway.contract.service_kinds import ParamChange
    from gateway.contract.schema import DepthSample, MotionPakSample, ThrustSample
    now = time.time()
    thrust = ThrustSample(t_s=now, seq=0, demand_pct=[0] * 5, force_n=[0.0] * 5, enabled=True, emergency_stop=False)
    depth = DepthSample(t_s=now, seq=0, depth_m=1.0, pressure_pa=1e4, excitation_v=5.0, valid=True)
    mp = MotionPakSample(t_s=now + 1e6, seq=0, rate_body_rad_s=[0.0] * 3, specific_force_body_m_s2=[0.0, 0.0, -9.8],
                         temperature_c=20.0, vref_v=2.5, gyro_clipped=[False] * 3, accel_clipped=[False] * 3,
                         valid=True, partial=False)

    def raw(kind, d):
        bus.session.put(f"{bus.prefix}/{kind.KEY}", json.dumps(d).encode(), encoding=zenoh.Encoding(kind.encoding()))
    raw(ThrustSample, thrust.to_dict() | {"force_n": None, "enabled": "yes"})
    raw(DepthSample, depth.to_dict() | {"depth_m": None})
    injected.update({"thrust/type": 1, "depth/type": 1})
    for _ in range(200):
        bus.publish(dataclasses.replace(thrust, force_n=[1e9] * 5))
    injected["thrust/thrust_range"] += 200
    for d in (1e6, -1e6):
        bus.publish(dataclasses.replace(depth, depth_m=d))
    injected["depth/depth_range"] += 2
    bus.publish(mp)
    injected["motionpak/time_future"] += 1
    bus.publish(ParamChange(t_s=now, name="KMB_MASS", key="vehicle.mass_kg", value=1.0, previous=118.0,
                            source="soak bench", persisted=False))
    injected["params (refused by the hub)"] += 1


def flood(bus, injected: Counter, n: int = 20000) -> None:
    import zenoh
    from gateway.contract.schema import ThrustSample
    key, enc = f"{bus.prefix}/{ThrustSample.KEY}", zenoh.Encoding(ThrustSample.encoding())
    for _ in range(n):   # BLOCK: each one delivered, so the count can be compared
        bus.session.put(key, b"{", encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK)
    injected["thrust/json"] += n


def fill_disk(rec: Path) -> Path:
    st = os.statvfs(rec)
    filler = rec / "filler.bin"
    with open(filler, "wb") as f:
        try:
            os.posix_fallocate(f.fileno(), 0, st.f_bavail * st.f_frsize)
        except OSError:
            pass
    return filler


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=3600.0, help="seconds of soak (default one hour)")
    p.add_argument("--period", type=float, default=10.0, help="seconds between faults")
    p.add_argument("--disk-mb", type=int, default=128,
                   help="size of the recording's tmpfs (above recorder.min_free_mb, to resume after)")
    p.add_argument("--rec", help=argparse.SUPPRESS)
    args = p.parse_args()
    if not os.environ.get(NS_FLAG):
        return _reexec_in_namespace(args)
    from gateway.contract.bus import Bus
    from gateway.contract.config import load_config
    import gateway.contract.service_kinds  # noqa: F401  (registers the services' kinds)
    rec, log_path = Path(args.rec), Path(tempfile.mkdtemp(prefix="kambara-soak-log-")) / "stack.log"
    stack = subprocess.Popen([sys.executable, "-m", "gateway.cli", "run", "--sim", "--record", str(rec)],
                             cwd=REPO, process_group=0, stderr=open(log_path, "w"))
    time.sleep(3.0)
    cfg = load_config()
    bus = Bus.open(cfg.zenoh, mode="client", connect=["tcp/127.0.0.1:7447"], listen=[])
    mon, gcs = Monitor(bus), Gcs()
    gcs.start()
    injected: Counter = Counter()
    faults = ["bad samples", "flood"] + [f"kill {c}" for c in COMPONENTS] + [f"stop {c}" for c in COMPONENTS] + \
        ["full disk"]
    hang_caught: list[tuple[str, float | None]] = []
    done_faults: Counter = Counter()
    filler = None
    t_end = time.monotonic() + args.duration
    k = 0
    print(f"soak: {args.duration:.0f} s, a fault every {args.period:.0f} s; stack log {log_path}", flush=True)
    time.sleep(min(args.period, 10.0))    # the stack settles before the first fault
    try:
        while time.monotonic() < t_end and stack.poll() is None:
            fault = faults[k % len(faults)]
            k += 1
            if filler is not None:
                filler.unlink()
                filler = None
            what, _, comp = fault.partition(" ")
            t_fault = time.monotonic() - mon.t0
            if fault == "bad samples":
                bad_samples(bus, injected)
            elif fault == "flood":
                flood(bus, injected)
            elif fault == "full disk":
                filler = fill_disk(rec)
            else:
                pid = mon.pid(comp)
                if pid is None:
                    continue
                os.kill(pid, signal.SIGKILL if what == "kill" else signal.SIGSTOP)
                if what == "stop":
                    time.sleep(min(5.0, args.period))
                    try:
                        os.kill(pid, signal.SIGCONT)
                    except ProcessLookupError:
                        pass
                    caught = [t - t_fault for t, ev in mon.events
                              if ev.component == comp and ev.event == "hung" and t >= t_fault]
                    hang_caught.append((comp, caught[0] if caught else None))
            done_faults[fault] += 1
            time.sleep(max(0.0, min(args.period - (time.monotonic() - mon.t0 - t_fault), t_end - time.monotonic())))
    finally:
        if filler is not None:
            filler.unlink()
        time.sleep(2.0)   # the last health reports
        stack.send_signal(signal.SIGTERM)
        code = stack.wait(10)
        gcs.stop.set()
        bus.close()
    report(mon, gcs, injected, hang_caught, done_faults, code, log_path)
    return 0


def report(mon: Monitor, gcs: Gcs, injected: Counter, hang_caught, done_faults, code: int, log_path: Path) -> None:
    print("\nminute  states  worst age s")
    for m in sorted(mon.per_minute):
        n, age = mon.per_minute[m]
        print(f"{m:6d}  {n:6d}  {age:11.3f}")
    print(f"\nworst state age {mon.worst_age:.3f} s; longest time without a current state "
          f"{mon.longest_gap[0]:.2f} s (at {mon.longest_gap[1]:.0f} s)")
    print(f"estimator resets {mon.resets['resets']} (a resume after a restart counts as one), "
          f"invalid states {mon.resets['invalid_states'].total()['n']}")
    comps = mon.service.components if mon.service else {}
    print("\ncomponent   restarts  hangs  max RSS MB")
    for name in COMPONENTS:
        c = comps.get(name, {})
        print(f"{name:<11} {c.get('restarts', 0):8d} {c.get('hangs', 0):6d} {mon.rss.get(name, 0) / 1024:11.1f}")
    print("\nhangs (SIGSTOP) caught after: " + ", ".join(
        f"{c} {'%.2f s' % t if t is not None else 'NOT CAUGHT'}" for c, t in hang_caught))
    print("\nrefused by the estimator vs injected:")
    got = mon.rejected.total()
    for key in sorted(set(got) | set(injected)):
        print(f"  {key:<32} {got.get(key, 0):8d} / {injected.get(key, 0)}")
    applied = log_path.read_text(errors="replace").count("vehicle.mass_kg") if log_path.exists() else 0
    print(f"  vehicle.mass_kg mentions in the stack log (a ParamChange applied or refused there): {applied}")
    kinds = Counter(ev.event for _, ev in mon.events)
    print(f"\nservice events {dict(kinds)}")
    disk = [ev.text for _, ev in mon.events if ev.component == "recorder" and ev.event in ("disk_full", "resumed")]
    print(f"recorder: {disk}")
    print(f"STATUSTEXT at the GCS: {len(gcs.texts)}; e.g. {sorted(set(gcs.texts))[:8]}")
    print(f"faults injected {dict(done_faults)}; stack exit code {code}")


if __name__ == "__main__":
    sys.exit(main())
